# examples/dvrl.py: DVRL (A2C with an AESMC world model trained jointly, "task-aware") on the Branching
# Sprites Game. Same env, batch sizes and A2C settings as a2c.yaml, so the two compare directly. Costlier
# than a2c.py per frame: every update re-filters its batch with gradients and back-propagates through it.
env:
  id: swb/BranchingSpritesGame-v0
  num_envs: 4
  batched: parallel              # parallel (ParallelEnv, spawned workers) | serial (SerialEnv, in process)
  max_steps: 100                 # episode length (the game truncates, never terminates)
  image_size: null               # null: the world model's; any other value must equal it
  observable: false              # true: hidden sprites drawn hollow (the fully observable game)
  external: null                 # an env that is not the package's: its options (README "Your own env")
  seed: 0
model:                           # the AESMC world model, trained with the agent
  preset: sprites                # sprites: AESMCConfig.matched_to(SWBConfig.sprites()) (64 px) | tiny: AESMCConfig.tiny() (32 px, smoke runs)
  checkpoint: null               # start from this AESMC model.pt (pretrain.py model.kind=aesmc); wins over preset
  overrides: {}                  # AESMCConfig fields for the preset, e.g. +model.overrides.num_actions=9
  num_particles: 10              # K, in collection and in the update
  alpha: 1.0                     # resampling alpha of the filter (1: plain resampling, as DVRL)
agent:                           # actor and critic: AESMCBeliefEncoder -> MLP, one each
  embedding_dim: 128
  hidden_dim: 128
  aggregation: mean              # mean | weighted: how the encoder pools the particles
collector:
  frames_per_batch: 80           # num_envs x 20 steps per update (the re-filtered, back-propagated window)
  total_frames: 100_000
  num_workers: 1                 # collector processes: 1 = one stock Collector here; W > 1: TorchRL's
                                 # MultiSync/MultiAsyncCollector, W worker processes of env.num_envs // W envs
                                 # each (W must divide env.num_envs), each with its own belief transform
  sync: true                     # true: MultiSyncCollector (every batch after the last update); false:
                                 # MultiAsyncCollector (workers collect while this process trains; a batch
                                 # is one worker's frames_per_batch): refused by dvrl, whose update
                                 # re-filters every batch with the weights that collected it
optim:
  lr: 0.0003                     # Adam, actor + critic
  world_model_lr: null           # Adam, world model; null: lr
  eps: 1.0e-5
  max_grad_norm: 0.5             # clip of the actor's and critic's gradients (as a2c.yaml)
  world_model_max_grad_norm: 10.0  # separate clip of the world model's gradients (as pretrain's grad_clip)
loss:
  gamma: 0.99
  gae_lambda: 0.95
  average_gae: true              # normalise advantages per batch
  critic_coeff: 0.5
  entropy_coeff: 0.01
  loss_critic_type: l2
  elbo_coeff: 1.0                # lambda of lambda * (-ELBO); 0: only the RL loss trains the world model
  elbo_per_pixel: true           # lambda multiplies the ELBO per pixel value (ELBO / 3 S^2); false: per frame
logger:
  backend: csv                   # csv | tensorboard | wandb (`pip install "torchrl_swb[tensorboard]"` or [wandb]) | none
  out: outputs/dvrl/${now:%Y-%m-%d_%H-%M-%S}
  exp_name: dvrl
  test_interval: 10_000          # frames between evaluations (also one at 0 and one at the end)
  num_test_episodes: 4           # greedy episodes per evaluation (a SerialEnv of that many)
  checkpoint_interval: 20_000    # frames between checkpoints (also one at the end)
  checkpoint_minutes: 10         # ... and every this many minutes of wall clock (0: never by time)
  pictures: true                 # the belief picture of an evaluation episode to the logger (animation + strip)
  progress: true
resume: false                    # true: continue the run in logger.out from its checkpoint.pt (same settings)
threads: 2                       # torch threads; use 1 when another job shares the 2 cores

hydra:
  run:
    dir: ${logger.out}/hydra
  job:
    chdir: false
  help:                          # `swb-dvrl --help` and `python examples/dvrl.py --help`: plain text
    template: |-
      swb-dvrl: DVRL, the paper's task-aware baseline: A2C whose AESMC world model (an unstructured
      belief, capacity matched to SWB) is trained jointly with the agent, the reward loss plus
      loss.elbo_coeff * -ELBO. ParallelEnv of the game -> DVRLTransform (K particles per env) -> RewardSum,
      StepCounter; Collector -> DVRLLoss (re-filter the batch with gradients, GAE, A2CLoss) -> one Adam step.
      At every evaluation the mean reward and the belief picture of one episode (observations above the
      belief's reconstruction) go to the logger. Writes summary.json, checkpoint.pt (resumable),
      world_model.pt and logs/ into logger.out.

      Options (KEY=VALUE, hydra overrides; the defaults are examples/dvrl.yaml's, [now] as set):
        env.id=ID                     the game [${env.id}]
        env.num_envs=N                training envs [${env.num_envs}]
        env.batched=KIND              parallel (ParallelEnv) | serial (SerialEnv) [${env.batched}]
        env.max_steps=T               episode length [${env.max_steps}]
        env.observable=BOOL           hidden sprites drawn hollow [${env.observable}]
        model.preset=NAME             sprites (matched to SWB) | tiny [${model.preset}]
        model.checkpoint=FILE         start from an AESMC model.pt [${model.checkpoint}]
        model.num_particles=K         particles of the belief [${model.num_particles}]
        loss.elbo_coeff=L             weight of -ELBO in the loss [${loss.elbo_coeff}]
        collector.frames_per_batch=F  frames per update [${collector.frames_per_batch}]
        collector.total_frames=F      frames in all [${collector.total_frames}]
        collector.num_workers=W       collector worker processes [${collector.num_workers}]
        collector.sync=BOOL           sync (true) or async (false) workers [${collector.sync}]
        optim.lr=LR                   Adam learning rate [${optim.lr}]
        logger.backend=KIND           csv | tensorboard | wandb | none [${logger.backend}]
        logger.out=DIR                where it writes (default: a dated folder)
        logger.test_interval=F        frames between evaluations [${logger.test_interval}]
        logger.pictures=BOOL          belief picture of an evaluation episode to the logger [${logger.pictures}]
        resume=BOOL                   continue the run in logger.out [${resume}]
        threads=N                     torch threads [${threads}]

      Examples:
        swb-dvrl
        swb-dvrl logger.out=RUN resume=true
        swb-dvrl model.checkpoint=outputs/aesmc/model.pt
        python examples/dvrl.py env.observable=true          (the same job, from a checkout)

      swb-dvrl --cfg job prints the whole config; --hydra-help lists hydra's own flags.
