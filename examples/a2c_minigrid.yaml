# examples/a2c_minigrid.yaml: A2C on the SWB belief of flickering MiniGrid Dynamic Obstacles (pip install
# "torchrl_swb[minigrid]"), the worked example of README "Your own env"; the env of examples/pretrain_minigrid.yaml
# (its ground-truth reader is not given to the agent).
#   python examples/a2c.py --config-name a2c_minigrid [key=value ...]      (agent.input=lstm: the pixel LSTM row)
defaults:
  - a2c
  - _self_
env:
  id: minigrid:MiniGrid-Dynamic-Obstacles-8x8-v0
  max_steps: 50                  # the goal is 12 moves away; walking into an obstacle or a wall ends the episode (-1)
  external:
    wrappers:
      - _target_: minigrid.wrappers.RGBImgObsWrapper
        tile_size: 8
    make_kwargs:
      highlight: false
    flicker: 0.5
world_model:
  pretrained: minigrid_dynamic_obstacles
logger:
  exp_name: a2c_minigrid
  out: outputs/a2c_minigrid/${now:%Y-%m-%d_%H-%M-%S}
