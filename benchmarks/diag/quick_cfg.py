"""Quick tracking figures (20 held-out No-Spawn-2 episodes, K = 10) of a checkpoint with SWBConfig
fields changed at test time only (the weights unchanged).

    python benchmarks/diag/quick_cfg.py checkpoints/branching_sprites.pt "prior_velocity_max=0.05"
    EPISODES=50 K=1 python benchmarks/diag/quick_cfg.py ...     # other sizes
    SEED=30000 EPISODES=100 python benchmarks/diag/quick_cfg.py ...   # validation episodes (not the held-out test seeds)
    ENV=swb/Maze-v0 python benchmarks/diag/quick_cfg.py checkpoints/maze.pt ...   # another world (random actions fed)
"""
import os, sys, torch
torch.set_num_threads(int(os.environ.get("THREADS", 1)))
from torchrl_swb import SWBWorldModel
from torchrl_swb.evaluate import heldout_episodes, tracking_figures
m = SWBWorldModel.load(sys.argv[1])
changes = eval("dict(" + (sys.argv[2] if len(sys.argv) > 2 else "") + ")")
if changes:
    m.config = m.config.replace(**changes)
n = int(os.environ.get("EPISODES", 20))
eps = heldout_episodes(os.environ.get("ENV", "swb/BranchingSprites-NoSpawn2-v0"), num_episodes=n, steps=int(os.environ.get("STEPS", 50)), image_size=m.config.image_size,
                       seed=int(os.environ.get("SEED", 10_000)))
f = tracking_figures(m, eps, num_particles=int(os.environ.get("K", 10)))
print(changes, {k: round(v, 3) for k, v in f.items() if k in ("visible_position_error","reattachment_rate","false_files_per_step","imagination_hit_rate","num_reattachment_events","elbo_per_step")})
