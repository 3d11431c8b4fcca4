# examples/track.py: track fresh held-out episodes with a pretrained world model and draw the belief.
model:
  pretrained: branching_sprites  # a shipped checkpoint (checkpoints/NAME.pt) ...
  checkpoint: null               # ... or a model file written by examples/pretrain.py (wins when set)
env:
  id: swb/BranchingSprites-NoSpawn2-v0
  episodes: 10                   # held-out episodes (reset seeds 10000+, never used for training data)
  steps: 50
  min_steps: null                # keep episodes that end after >= this many steps (null: only full ones)
  action_probs: null             # the random actions' probabilities (null: uniform)
  external: null                 # an env that is not the package's: its options (README "Your own env")
filter:
  num_particles: 10              # K at test (may differ from training)
  num_files: null                # N at test; null = the model's
  seed: 0
figures:
  min_gap: 10                    # hidden steps that make a re-attachment event
viz:
  episodes: 2                    # belief pictures (PNG + GIF) of the first episodes
  segments: true                 # a row per step: each file of the heaviest particle rendered alone
out: outputs/track
threads: 2

hydra:
  run:
    dir: outputs/hydra/track/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
  help:                          # `swb-track --help` and `python examples/track.py --help`: plain text
    template: |-
      swb-track: track fresh held-out episodes with a pretrained SWB world model and draw its belief.

      Episodes come from reset(seed=10000 + e), seeds no recording uses. For each of the first
      viz.episodes episodes it writes OUT/episodeE.png (observations above the belief trails of every
      particle, coloured by id: filled = visible, hollow = hidden; ground truth as crosses) and
      OUT/episodeE.gif; over all episodes the quick tracking figures go to OUT/metrics.json, beside
      the quality bars.

      Options (KEY=VALUE, hydra overrides; the defaults are examples/track.yaml's, [now] as set):
        model.pretrained=NAME   a shipped model [${model.pretrained}]
        model.checkpoint=FILE   a model.pt of swb-pretrain (wins when set) [${model.checkpoint}]
        env.id=ID               the env [${env.id}]
        env.episodes=E          held-out episodes [${env.episodes}]
        env.steps=T             steps per episode [${env.steps}]
        filter.num_particles=K  particles at test [${filter.num_particles}]
        filter.num_files=N      object files at test (null: the model's) [${filter.num_files}]
        viz.episodes=N          belief pictures of the first N episodes [${viz.episodes}]
        viz.segments=BOOL       a row per step: each file rendered alone [${viz.segments}]
        out=DIR                 where it writes [${out}]
        threads=N               torch threads [${threads}]

      Examples:
        swb-track
        swb-track model.checkpoint=outputs/pretrain/model.pt filter.num_particles=30 out=outputs/track30
        python examples/track.py env.episodes=2 viz.episodes=1          (the same job, from a checkout)

      swb-track --cfg job prints the whole config; --hydra-help lists hydra's own flags.
