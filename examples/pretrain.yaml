# examples/pretrain.py: pretrain the SWB world model on random-policy Branching Sprites episodes.
data:
  path: data/nospawn2_train      # recorded first if missing
  env_id: swb/BranchingSprites-NoSpawn2-v0
  num_episodes: 1000
  max_steps: 50
  num_envs: 2
  seed: 1000                     # held-out evaluation uses reset seeds 10000+ (never these)
  action_probs: null             # the random policy's action probabilities (null: uniform), recording and held-out
  external: null                 # an env that is not the package's (env_id a gymnasium id / module:id / {_target_: ...}):
                                 # {pixels, crop, flicker, wrappers, ground_truth, make_kwargs} (torchrl_swb.external.make_pixel_gym)
model:
  kind: swb                      # swb | aesmc (the unstructured baseline, capacity matched to the preset)
  preset: sprites                # sprites | maze | foodchase | tiny
  init: null                     # a model file: start from its weights (fine-tuning; same architecture), this run's config
  overrides:                     # any SWBConfig field; a new one on the command line: +model.overrides.num_files=4
    # departures from the paper that measured better here (docs/experiments/pretraining_sprites.md; docs/ARCHITECTURE.md)
    visibility_signal: flip      # z^vis learning signal from re-rendering with it flipped
    null_slot_invisible: true    # matched to the null slot => invisible
    match_collision_penalty: 30  # nats per pair of visible files on one slot or closer than the radius
    match_collision_radius: 0.1
    prior_velocity_init_std: 0.01
    slot_nms_radius: 0.25        # one slot per sprite: cells within 0.25 of a stronger cell are no slots
    match_exclusive: true        # a slot drawn by several files goes to one; the others get the null slot
    prior_velocity_max: 0.2      # the prior's velocity mean stays within (-0.2, 0.2) per axis
    prior_velocity_max_std: 0.1  # ... and its std below 0.1
    new_id_log_prior: -20        # the id prior p(i): a new id (a birth) costs 20 nats, a carried id nothing
test_overrides:                  # the trained model's FilterConfig (inference settings; docs/experiments/pretraining_sprites.md)
  hidden_lineage: own            # hidden files keep their own particle's lineage at test (K imagined trajectories)
  match_distance_scale: 0.5      # match proposal of a visible file: -d^2 / (2 0.5^2) from where it is predicted
  match_distance_scale_hidden: [0.15, 1.0]  # ... and of a hidden one, from its imagined place: (x, y): x sure (constant speed), y not (unseen branches)
  match_carried_first: true      # a contested slot goes to a carried file before a birth
  imagination_keeps_appearance: true # an imagined file keeps its depth, scale and what
  imagination_velocity_std: [0.02, 0.15]  # ... and moves on at its smoothed velocity, std (x, y) per step (y: it may have taken a branch)
  velocity_smoothing: 0.8
  wrap_x: true                   # x on a circle, as the world
  reentry_velocity_std: 0.3      # a re-emerging file's velocity scored under std >= 0.3
  max_hidden_steps: 60           # bounded imagination for long episodes (docs/reliability.md)
  clamp_position: true
train:
  iterations: 5000
  space_iterations: 1500         # SPACE curriculum (the paper: 3000 on a GPU); at 600 the decoder drew every sprite grey (docs/experiments/appearance.md)
  space_background_iterations: 0 # of those, first the background alone against episode medians (background module only)
  space_kl_warmup_iterations: 0  # of the foreground curriculum steps, the first ramp the cells' KL weight 0 -> 1 (docs/experiments/pretraining_sprites.md)
  visibility_warmup_iterations: 0 # the first ELBO steps: a file is visible iff matched to a real slot (docs/experiments/pretraining_sprites.md)
  batch_size: 4
  seq_len: 30                    # >= a visible -> hidden (15-20 steps) -> visible cycle, to learn re-attachment
  space_batch: 16
  num_particles: 4
  lr: 0.0003
  space_lr: 0.001
  grad_clip: 10.0
  seed: 0
  log_every: 10
  checkpoint_every_s: 300
  max_minutes: 55                # wall-clock cap (checkpointed); null = none
refit:                           # after training: refit the prior head on visible transitions (torchrl_swb/refit.py)
  iterations: 2000               # Adam steps; 0 = off
  episodes: 300                  # training episodes filtered for the transitions
  num_particles: 4
  checkpoint: null               # a model file: refit that model alone (no training), write out/model.pt
clock:                           # after the refit: fit an appearance clock (a hidden file's `what` from a learned
                                 # recurrent predictor; torchrl_swb.refit.fit_appearance_clock; not in the paper)
  iterations: 0                  # Adam steps; 0 = off (no clock in the model)
  hidden_dim: 64                 # its state size (SWBConfig.appearance_clock_dim)
  episodes: 300                  # training episodes filtered (K = 1) for the `what` sequences
  window: 50                     # steps of each file's life from its birth
motion:                          # after the clock: fit a branch motion prior (a hidden file's position follows one of
                                 # B learned trajectories; torchrl_swb.refit.fit_branch_motion; not in the paper).
                                 # It switches the hand-set imagination (imagination_velocity_std, velocity_smoothing) off
  iterations: 0                  # Adam steps; 0 = off (no motion prior in the model)
  branches: 4                    # B (SWBConfig.branch_motion)
  hidden_dim: 64                 # each branch's state size (SWBConfig.branch_motion_dim)
  episodes: 1000                 # training episodes filtered (K = 1) for the positions
  window: 30                     # steps of each visible stretch
  bridge: 3                      # gaps of <= this many steps inside a stretch are interpolated
  outlier: 0.05                  # > 0: each fitted step scored under (1 - e) N + e / 4 (the filter's rare jumps)
  kind: phase                    # phase: one branch drawn per hidden phase (BranchMotion); step: a mixture of B moves at
                                 # every hidden step (StepMotion), for objects that choose again at every junction
  context: 0                     # step only: the side in pixels of the background crop around the file it reads (0: none)
  context_size: 0.5              # that crop's side as a fraction of the image
  what: false                    # step only: the motion also reads the file's what (objects that look different move differently)
probe:                           # model.kind=aesmc only: the supervised position read-out
  episodes: 200
  iterations: 2000
  lr: 0.001
  batch_size: 256
eval:
  episodes: 50                   # held-out tracking figures at the end (K = 10): the 50 episodes of benchmarks/tracking_quick.py
  steps: 50
  min_steps: null                # keep held-out episodes that end after >= this many steps (null: only full ones)
  every_minutes: 5               # ... and during training on progress_episodes (time-to-quality curve)
  progress_episodes: 10
  pictures: true                 # ... and the belief picture of held-out episode 0 to the logger (animation + strip)
out: outputs/pretrain
resume: false
logger: csv                      # csv | tensorboard | wandb (`pip install "torchrl_swb[tensorboard]"` or [wandb]) | none
progress: true
threads: 2                       # torch threads; use 1 when another job shares the 2 cores
device: cpu                      # where the model trains: cpu | cuda | cuda:1 (under torchrun, rank r uses cuda:LOCAL_RANK)

hydra:
  run:
    dir: outputs/hydra/pretrain/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
  help:                          # `swb-pretrain --help` and `python examples/pretrain.py --help`: plain text
    template: |-
      swb-pretrain: pretrain the SWB world model on a recorded dataset (recorded first if missing).

      A SPACE curriculum, then the AESMC ELBO; after training the inference switches (test_overrides)
      are set on the model and its prior head is refit on visible transitions. Every eval.every_minutes
      the quick tracking figures of held-out episodes go to the log and the logger, with the belief
      picture of held-out episode 0 (an animation and a strip). Writes OUT/model.pt, OUT/train_state.pt
      (resumable), OUT/history.json, OUT/eval.json and the logger's files under OUT/logs.
      Other configs: --config-name pretrain_maze | pretrain_foodchase.

      Options (KEY=VALUE, hydra overrides; the defaults are examples/pretrain.yaml's, [now] as set):
        model.preset=NAME         sprites | maze | foodchase | tiny [${model.preset}]
        model.kind=KIND           swb | aesmc (the unstructured baseline) [${model.kind}]
        model.init=FILE           start from a model file's weights [${model.init}]
        data.path=DIR             the dataset (recorded there if missing) [${data.path}]
        data.env_id=ID            the env it records [${data.env_id}]
        data.num_episodes=E       episodes to record [${data.num_episodes}]
        train.iterations=N        training steps [${train.iterations}]
        train.space_iterations=N  of those, SPACE curriculum steps [${train.space_iterations}]
        train.max_minutes=M       wall-clock cap (checkpointed) [${train.max_minutes}]
        refit.iterations=N        prior refit steps after training (0: off) [${refit.iterations}]
        clock.iterations=N        appearance-clock steps after the refit (0: off) [${clock.iterations}]
        motion.iterations=N       branch-motion steps after the clock (0: off) [${motion.iterations}]
        eval.every_minutes=M      held-out figures and belief picture every M min [${eval.every_minutes}]
        eval.pictures=BOOL        belief pictures to the logger [${eval.pictures}]
        logger=KIND               csv | tensorboard | wandb | none [${logger}]
        out=DIR                   where it writes [${out}]
        resume=BOOL               continue a killed run in OUT [${resume}]
        threads=N                 torch threads [${threads}]
        device=DEV                cpu | cuda | cuda:1 [${device}]

      Examples:
        swb-pretrain
        swb-pretrain resume=true
        swb-pretrain model.preset=tiny train.iterations=20 data.num_episodes=4 data.path=/tmp/d out=/tmp/p
        python examples/pretrain.py --config-name pretrain_maze          (the same job, from a checkout)

      swb-pretrain --cfg job prints the whole config; --hydra-help lists hydra's own flags.
