# examples/ppo.py: PPO (clipped) on the SWB belief of the Branching Sprites Game. Sized for a 2-core CPU
# (measured: env + belief ~170 frames/s at K = 10, sprites model, 4 envs, 1 thread; a whole training
# run ~30 frames/s on the shared, loaded machine, so the default 100k frames take about an hour).
env:
  id: swb/BranchingSpritesGame-v0
  num_envs: 4
  batched: parallel              # parallel (ParallelEnv, spawned workers) | serial (SerialEnv, in process)
  max_steps: 100                 # episode length (the game truncates, never terminates)
  image_size: null               # null: the world model's; any other value must equal it
  observable: false              # true: hidden sprites drawn hollow (the fully observable game)
  seed: 0
  cache: null                    # a belief cache folder (torchrl_swb.game.record_belief_cache; benchmarks/rl.py writes
                                 # them): training replays it (the game's actions change nothing), evaluation stays live
  external: null                 # an env that is not the package's: its options (README "Your own env"), e.g.
                                 # examples/a2c_minigrid.yaml
  cache_episodes: null           # train on the cache's first this many episodes (null: all)
agent:
  input: belief                  # belief (the world model's, through a BeliefEncoder) | oracle (the game's true state:
                                 # the ceiling a perfect belief gives; no world model) | lstm (a2c only: the frames
                                 # through a CNN -> LSTM, torchrl_swb.baselines.pixel_lstm; no world model)
world_model:
  checkpoint: null               # a model.pt of examples/pretrain.py (wins over `pretrained`)
  pretrained: branching_sprites  # a shipped name for SWBWorldModel.from_pretrained
  random_init: false             # true: an UNTRAINED model, for smoke tests only
  random_init_preset: sprites    # sprites (64 px) | tiny (32 px); only with random_init
  num_particles: 10              # K
  num_files: null                # N at run time; null: the model's
  isolated: true                 # one filter step per env, bit for bit a single env's; false: one batched step (~3x faster)
model:                           # actor and critic: BeliefEncoder -> MLP, one each
  embedding_dim: 128
  hidden_dim: 128
collector:
  frames_per_batch: 400          # num_envs x 100 steps (one episode per env) per batch
  total_frames: 100_000
  num_workers: 1                 # collector processes: 1 = one stock Collector here; W > 1: TorchRL's
                                 # MultiSync/MultiAsyncCollector, W worker processes of env.num_envs // W envs
                                 # each (W must divide env.num_envs), each with its own belief transform
  sync: true                     # true: MultiSyncCollector (every batch after the last update); false:
                                 # MultiAsyncCollector (workers collect while this process trains; a batch
                                 # is one worker's frames_per_batch; with num_workers=1 too: one worker)
optim:
  lr: 0.0003
  eps: 1.0e-5
  max_grad_norm: 0.5
loss:
  gamma: 0.99
  gae_lambda: 0.95
  average_gae: false             # the loss normalises advantages per minibatch instead
  normalize_advantage: true
  clip_epsilon: 0.2
  ppo_epochs: 4                  # passes over each batch
  mini_batch_size: 100           # must divide collector.frames_per_batch
  critic_coeff: 0.5
  entropy_coeff: 0.01
  loss_critic_type: l2
logger:
  backend: csv                   # csv | tensorboard | wandb (`pip install "torchrl_swb[tensorboard]"` or [wandb]) | none
  out: outputs/ppo/${now:%Y-%m-%d_%H-%M-%S}
  exp_name: ppo_swb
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
  help:                          # `swb-ppo --help` and `python examples/ppo.py --help`: plain text
    template: |-
      swb-ppo: PPO (clipped) on the Structured World Belief of the Branching Sprites Game: the agent
      reads the belief, never the frame. TorchRL's stock recipe: a ParallelEnv of the game -> SWBTransform
      (a frozen world model, K particles per env) -> RewardSum, StepCounter; actor and critic each encode
      the belief; Collector -> GAE -> ClipPPOLoss on minibatches,
      loss.ppo_epochs passes over each batch.
      At every evaluation (greedy episodes) the mean reward and the belief picture of one episode go
      to the logger. Writes summary.json, checkpoint.pt (resumable) and logs/ (the TorchRL logger's
      files) into logger.out.

      Options (KEY=VALUE, hydra overrides; the defaults are examples/ppo.yaml's, [now] as set):
        env.id=ID                     the game [${env.id}]
        env.num_envs=N                training envs [${env.num_envs}]
        env.batched=KIND              parallel (ParallelEnv) | serial (SerialEnv) [${env.batched}]
        env.max_steps=T               episode length [${env.max_steps}]
        env.observable=BOOL           hidden sprites drawn hollow [${env.observable}]
        env.cache=DIR                 train on a belief cache (evaluation live) [${env.cache}]
        agent.input=KIND              belief | oracle (the true state) | lstm (pixels, a2c) [${agent.input}]
        world_model.pretrained=NAME   a shipped world model [${world_model.pretrained}]
        world_model.checkpoint=FILE   a model.pt of swb-pretrain (wins when set) [${world_model.checkpoint}]
        world_model.num_particles=K   particles of the belief [${world_model.num_particles}]
        world_model.isolated=BOOL     per-env filter steps (false: one batched step) [${world_model.isolated}]
        world_model.random_init=BOOL  an untrained model (smoke tests only) [${world_model.random_init}]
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
        loss.mini_batch_size=M        minibatch size (divides frames_per_batch) [${loss.mini_batch_size}]
        loss.ppo_epochs=E             passes over each batch [${loss.ppo_epochs}]

      Examples:
        swb-ppo world_model.checkpoint=outputs/pretrain/model.pt
        swb-ppo logger.out=RUN resume=true
        python examples/ppo.py env.observable=true          (the same job, from a checkout)

      swb-ppo --cfg job prints the whole config; --hydra-help lists hydra's own flags.
