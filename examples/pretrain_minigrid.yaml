# examples/pretrain_minigrid.yaml: SWB on an env nobody here wrote, MiniGrid's Dynamic Obstacles (pip install
# "torchrl_swb[minigrid]"), drawn top-down at 64 x 64 (8-pixel tiles: the agent, the goal, 4 randomly moving
# obstacles) with every frame blanked with probability 0.5 (DVRL's flicker): what moves meanwhile must be imagined.
#   python examples/pretrain.py --config-name pretrain_minigrid [key=value ...]
# Everything not set here is pretrain_maze.yaml's and pretrain.yaml's (hydra merges them).
defaults:
  - pretrain_maze
  - _self_
data:
  path: data/minigrid_train
  env_id: minigrid:MiniGrid-Dynamic-Obstacles-8x8-v0   # "module:id": gymnasium imports minigrid, which registers it
  num_episodes: 1000
  max_steps: 50
  action_probs: [0.45, 0.45, 0.1]  # left, right, forward: walking into an obstacle or a wall ends the episode
                                   # (uniform actions: median 4 steps; these: 14.5)
  external:
    wrappers:
      - _target_: minigrid.wrappers.RGBImgObsWrapper   # the whole grid as an image, 8 pixels a cell
        tile_size: 8
    make_kwargs:
      highlight: false             # no shading of the agent's view cone (the picture is top-down, all of it seen)
    flicker: 0.5
    ground_truth:                  # for the tracking figures only (the model never reads it)
      _target_: torchrl_swb.external.MiniGridObjects
      num_obstacles: 4
model:
  preset: maze
  overrides:
    num_actions: 3                 # MiniGrid's left, right, forward
    prior_velocity_max: 0.5        # an object steps one cell (8 px = 0.25 of the [-1, 1] frame)
    background_posterior_reads_state: false  # a fixed room, inferred from each frame: with z^bg_{t-1} the untrained
                                   # recursion grew to 8e18 over 26 steps of blank and drawn frames (NaN weights)
train:
  seq_len: 12                      # episodes are short (they end on a collision); flicker hides 1-3 steps at a time
  max_minutes: 50
eval:
  steps: 30
  min_steps: 10                    # held-out episodes end early too: kept when they last >= 10 steps
out: outputs/pretrain_minigrid
