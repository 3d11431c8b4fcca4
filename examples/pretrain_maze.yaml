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
  space_iterations: 850
  space_background_iterations: 250   # the walls to the background first, else the cells draw them
out: outputs/pretrain_maze
