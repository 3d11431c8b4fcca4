# examples/track_minigrid.yaml: track held-out flickering MiniGrid episodes with the shipped minigrid_dynamic_obstacles
# model (README "Your own env"; the env of examples/pretrain_minigrid.yaml, its ground-truth reader for the figures).
#   python examples/track.py --config-name track_minigrid [filter.num_particles=1 ...]
defaults:
  - track
  - _self_
model:
  pretrained: minigrid_dynamic_obstacles
env:
  id: minigrid:MiniGrid-Dynamic-Obstacles-8x8-v0
  episodes: 50
  steps: 30
  min_steps: 10
  action_probs: [0.45, 0.45, 0.1]
  external:
    wrappers:
      - _target_: minigrid.wrappers.RGBImgObsWrapper
        tile_size: 8
    make_kwargs:
      highlight: false
    flicker: 0.5
    ground_truth:
      _target_: torchrl_swb.external.MiniGridObjects
      num_obstacles: 4
figures:
  min_gap: 2                     # flicker hides an object 1-3 steps at a time (10 in a row: p = 0.001)
out: outputs/track_minigrid
