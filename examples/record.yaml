# examples/record.py: record random-policy episodes of a package env, then draw one.
env:
  id: swb/BranchingSprites-NoSpawn2-v0
  max_steps: 50          # T, steps per episode
  image_size: 64
  segments: false        # also store gt_segments [J, S, S, 3] (large)
  num_envs: 2            # ParallelEnv workers
record:
  num_episodes: 8
  out: outputs/demo/dataset
  seed: 0
  overwrite: true
  progress: true
viz:
  enabled: true
  episode: 0
  out: outputs/demo/episode0   # writes episode0.png (strip) and episode0.gif
  every: 5

hydra:
  run:
    dir: outputs/hydra/record/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
