# examples/pretrain_pong.yaml: SWB on flickering Atari Pong (pip install "torchrl_swb[atari]"; ale-py ships the ROM):
# the 160 x 160 playfield below the score, area-resized to 64 x 64 (the ball, 2 x 4 screen pixels, becomes a dim
# ~1-pixel dot), every frame blanked with probability 0.5 (DVRL's flicker).
#   python examples/pretrain.py --config-name pretrain_pong [key=value ...]
# Everything not set here is pretrain_maze.yaml's and pretrain.yaml's (hydra merges them).
defaults:
  - pretrain_maze
  - _self_
data:
  path: data/pong_train
  env_id: ale_py:ALE/Pong-v5       # "module:id": gymnasium imports ale_py, which registers the ALE ids
  num_episodes: 500
  max_steps: 100                   # of a game's ~800+ steps (frameskip 4): the first 100
  external:
    crop: [34, 0, 160, 160]        # (top, left, height, width): the playfield, square
    flicker: 0.5
    ground_truth:                  # ball, right (agent's) paddle, left paddle from the RAM, for the figures only
      _target_: torchrl_swb.external.PongObjects
      crop: [34, 0, 160, 160]
model:
  preset: maze
  overrides:
    num_actions: 6                 # Pong-v5's actions
    background_grid: 0               # a vector z^bg (as Food Chase): the room is fixed; the maze's spatial map (8 x 8)
    background_dim: 16             # drew the moving agent / paddles and ball itself, so no file took them (own_env.md)
    background_posterior_reads_state: false  # a fixed room, inferred from each frame: with z^bg_{t-1} the untrained
                                   # recursion grew to 8e18 over 26 steps of blank and drawn frames (NaN weights)
train:
  seq_len: 30
  max_minutes: 50
eval:
  steps: 50
out: outputs/pretrain_pong
