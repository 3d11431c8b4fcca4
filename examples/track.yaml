# examples/track.py: track fresh held-out episodes with a pretrained world model and draw the belief.
model:
  pretrained: branching_sprites  # a shipped checkpoint (checkpoints/NAME.pt) ...
  checkpoint: null               # ... or a model file written by examples/pretrain.py (wins when set)
env:
  id: swb/BranchingSprites-NoSpawn2-v0
  episodes: 10                   # held-out episodes (reset seeds 10000+, never used for training data)
  steps: 50
filter:
  num_particles: 10              # K at test (may differ from training)
  num_files: null                # N at test; null = the model's
  seed: 0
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
