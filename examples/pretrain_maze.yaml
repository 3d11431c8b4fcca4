# examples/pretrain_maze.yaml: SWB on the 2D Maze Game (seed appendix C and its hyper-parameter table:
# N = 8, G = 16, background module on, the agent's 5 moves as an action input to the dynamics).
#   python examples/pretrain.py --config-name pretrain_maze [key=value ...]
# Everything not set here is examples/pretrain.yaml's (hydra merges the two; overrides add to its list).
defaults:
  - pretrain
  - _self_
data:
  path: data/maze_train
  env_id: swb/Maze-v0
  num_episodes: 500
  max_steps: 100                 # hidden phases last 25-40 steps: episodes hold several cycles
model:
  preset: maze
  overrides:
    prior_velocity_max: 0.5      # objects step one cell (10 px = 0.31 of the [-1, 1] frame) per step
    prior_velocity_max_std: 0.2
    background_grid: 8           # a spatial z^bg [4, 8, 8]: a new random maze each episode (16 numbers did not hold it)
    background_dim: 256
train:
  seq_len: 60                    # a training sequence must hold a vanish -> return (visible 15-30, hidden 25-40 steps):
                                 # 79 % of 60-step windows hold one for some enemy, 2.5 % of pretrain.yaml's 30-step ones
  space_iterations: 850
  space_background_iterations: 250   # the walls to the background first, else the cells draw them
test_overrides:                  # pretrain.yaml's sprite switches that do not hold here, and the maze's own
                                 # (chosen on validation seeds 30000+, docs/experiments/pretraining_maze.md)
  wrap_x: false                  # no wrap-around: a maze has walls
  clamp_position: true           # ... so an imagined enemy stays in the frame (the learned prior took hidden files to x, y ~ 25)
  match_distance_scale_hidden: 1.0   # isotropic (one number: both axes) and wide: after 25-40 steps of random walk an enemy may be anywhere
  reentry_velocity_std: 1.0      # ... and its return is scored under std >= 1 from where it was imagined
  match_unclaimed_bonus: 5.0     # hidden and free files propose the slots no visible file explains
  imagination_velocity_std: 0.0  # the learned prior imagines a hidden enemy (no constant-velocity walk)
  max_hidden_steps: 80           # hidden phases last 25-40 steps (docs/reliability.md)
motion:                          # motion.iterations=6000: the step motion prior of checkpoints/maze_motion.pt (hidden
                                 # enemies imagined along the corridors; docs/experiments/imagination.md), ~30 min more
  kind: step                     # a mixture over every hidden step (the enemies turn at every junction)
  branches: 5                    # mixture components
  context: 16                    # a 16 x 16 crop of the rendered background around the file ...
  context_size: 0.35             # ... 0.35 of the image wide (about two cells)
  what: true                     # and the file's what (the agent, which stands still on blocked moves, looks different)
  episodes: 500
  window: 40
  bridge: 0                      # an enemy jumps a cell a step: no interpolated gaps (they would cut through walls)
out: outputs/pretrain_maze
