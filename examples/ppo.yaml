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
world_model:
  checkpoint: null               # a model.pt of examples/pretrain.py (wins over `pretrained`)
  pretrained: branching_sprites  # a shipped name for SWBWorldModel.from_pretrained
  random_init: false             # true: an UNTRAINED model, for smoke tests only
  random_init_preset: sprites    # sprites (64 px) | tiny (32 px); only with random_init
  num_particles: 10              # K
  num_files: null                # N at run time; null: the model's
model:                           # actor and critic: BeliefEncoder -> MLP, one each
  embedding_dim: 128
  hidden_dim: 128
collector:
  frames_per_batch: 400          # num_envs x 100 steps (one episode per env) per batch
  total_frames: 100_000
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
  backend: csv                   # csv | tensorboard (needs `pip install tensorboard`) | none
  out: outputs/ppo/${now:%Y-%m-%d_%H-%M-%S}
  exp_name: ppo_swb
  test_interval: 10_000          # frames between evaluations (also one at 0 and one at the end)
  num_test_episodes: 4           # greedy episodes per evaluation (a SerialEnv of that many)
  checkpoint_interval: 20_000    # frames between checkpoints (also one at the end)
  checkpoint_minutes: 10         # ... and every this many minutes of wall clock (0: never by time)
  progress: true
resume: false                    # true: continue the run in logger.out from its checkpoint.pt (same settings)
threads: 2                       # torch threads; use 1 when another job shares the 2 cores

hydra:
  run:
    dir: ${logger.out}/hydra
  job:
    chdir: false
