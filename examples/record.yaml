# examples/record.py: record random-policy episodes of a package env, then draw one.
env:
  id: swb/BranchingSprites-NoSpawn2-v0
  max_steps: 50          # T, steps per episode
  image_size: 64
  segments: false        # also store gt_segments [J, S, S, 3] (large)
  num_envs: 2            # ParallelEnv workers
  external: null         # an env that is not the package's (env.id a gymnasium id / module:id / {_target_: ...}):
                         # {pixels, crop, flicker, wrappers, ground_truth, make_kwargs} (torchrl_swb.external.make_pixel_gym)
record:
  num_episodes: 8
  out: outputs/demo/dataset
  seed: 0
  action_probs: null     # the random policy's action probabilities (null: uniform)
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
  help:                          # `swb-record --help` and `python examples/record.py --help`: plain text
    template: |-
      swb-record: record a dataset of random-policy episodes through TorchRL, then draw one episode.

      The dataset is a memory-mapped TensorDict [episodes, T] (torchrl_swb.data) with pixels, actions,
      rewards and the ground truth of every object; a killed recording leaves only a hidden partial
      folder. With viz.enabled it writes VIZ_OUT.png (a strip of frames) and VIZ_OUT.gif of one episode.

      Options (KEY=VALUE, hydra overrides; the defaults are examples/record.yaml's, [now] as set):
        env.id=ID              the env [${env.id}]
        env.max_steps=T        steps per episode [${env.max_steps}]
        env.image_size=S       frame size [${env.image_size}]
        env.num_envs=N         ParallelEnv workers [${env.num_envs}]
        env.external.KEY=V     options of an env that is not the package's (README "Your own env")
        record.num_episodes=E  episodes [${record.num_episodes}]
        record.out=DIR         the dataset folder [${record.out}]
        record.seed=S          seed of the envs [${record.seed}]
        viz.enabled=BOOL       draw one episode [${viz.enabled}]
        viz.out=PREFIX         the picture's path, without extension [${viz.out}]

      Examples:
        swb-record
        swb-record env.id=swb/BranchingSprites-Spawn4-v0 record.num_episodes=1000 env.max_steps=100 \
            record.out=data/spawn4
        python examples/record.py record.num_episodes=2 env.max_steps=6      (the same job, from a checkout)

      swb-record --cfg job prints the whole config; --hydra-help lists hydra's own flags.
