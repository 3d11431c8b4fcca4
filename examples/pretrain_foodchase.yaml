# examples/pretrain_foodchase.yaml: SWB on 3D Food Chase (MuJoCo; seed appendix C and its hyper-parameter table:
# N = 8, G = 16, background module on, the agent's 9 accelerations as an action input to the dynamics).
#   python examples/pretrain.py --config-name pretrain_foodchase [key=value ...]
# Everything not set here is examples/pretrain.yaml's (hydra merges the two; overrides add to its list).
defaults:
  - pretrain
  - _self_
data:
  path: data/foodchase_train
  env_id: swb/FoodChase3D-v0
  num_episodes: 500
  max_steps: 100                 # hidden phases last 10-25 steps: episodes hold several cycles
model:
  preset: foodchase
  overrides:                     # movers advance 0.05 m a step: pretrain.yaml's velocity bound 0.2 holds
    sigma: 0.05                  # the paper's 0.1 halved: the objects here cover ~25-50 pixels (docs/experiments/pretraining_foodchase.md)
    prior_velocity_init_std: 0.1 # 0.01 made a file hopping between objects cost ~1e5 nats under the untrained matcher
    background_posterior_reads_state: false  # the fixed room, inferred from each frame (with z^bg_{t-1} it drifted)
train:
  space_iterations: 850
  space_background_iterations: 250   # the room to the background first (without it: the background drew
                                     # the room, every cell turned off, the small movers were drawn by nothing)
  space_kl_warmup_iterations: 500    # the cells' KL ramped 0 -> 1 over the 600 foreground steps (without it
                                     # every presence fell to the prior and no cell drew an object)
  visibility_warmup_iterations: 100  # the first ELBO steps: visible iff matched (without it every file turned off)
test_overrides:                  # pretrain.yaml's sprite switches that do not hold here
  wrap_x: false                  # no wrap-around: the room has walls
  max_hidden_steps: 50           # over 200 steps the filter broke down without it (docs/reliability.md); pretrain.yaml clamps positions
  match_distance_scale_hidden: 0.15  # isotropic (one number: both axes): the movers turn along both axes
  imagination_velocity_std: 0.0  # the learned prior imagines a hidden mover (no constant-velocity walk)
out: outputs/pretrain_foodchase
