"""Particle diversity under resampling (20 held-out episodes, K = 10): how many distinct ancestors
the K particles of a step have 1-15 steps back, and the ESS of the weights.

    CKPT=checkpoints/branching_sprites.pt python benchmarks/diag/lineage_diversity.py ["field=value,..."]
"""
import sys, torch, numpy as np
from torchrl_swb import SWBWorldModel
from torchrl_swb.evaluate import heldout_episodes, filter_episodes
torch.set_num_threads(1)
import os; m = SWBWorldModel.load(os.environ.get("CKPT", "checkpoints/branching_sprites.pt"))
if len(sys.argv) > 1: m.config = m.config.replace(**eval("dict(" + sys.argv[1] + ")"))
eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=20, steps=50, image_size=64)
tr = filter_episodes(m, eps["pixels"], num_particles=10)
anc = tr["ancestors"].numpy(); lw = tr["log_weights"].numpy()
# distinct lineages over the last h steps
E, T, K = anc.shape
for h in (1, 3, 5, 10, 15):
    d = []
    for e in range(E):
        for t in range(h, T):
            idx = np.arange(K)
            for s in range(t, t - h, -1):
                idx = anc[e, s][idx]
            d.append(len(set(idx.tolist())))
    print("distinct ancestors", h, "steps back: median", np.median(d), "mean", np.mean(d))
w = np.exp(lw); ess = 1 / (w ** 2).sum(-1)
print("ESS median", np.median(ess), "p10/p90", np.percentile(ess, [10, 90]))
