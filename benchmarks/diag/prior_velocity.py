"""The prior's velocity (mean and std per axis) for files visible vs hidden at t-1, next to the
ground-truth sprite speed (+0.04 in x), on 20 held-out episodes with K = 1 (eval mode).

    python benchmarks/diag/prior_velocity.py checkpoints/branching_sprites.pt ["field=value,..."]
"""
import sys

import numpy as np
import torch

from torchrl_swb import SWBWorldModel, keys
from torchrl_swb.evaluate import heldout_episodes

torch.set_num_threads(1)
m = SWBWorldModel.load(sys.argv[1]); m.eval()
if len(sys.argv) > 2:
    m.config = m.config.replace(**eval("dict(" + sys.argv[2] + ")"))
eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=20, steps=50, image_size=64)
rows = {"visible": [], "hidden": []}
orig = m._residual


def capture(stats, files, *, prior, **kw):
    out = orig(stats, files, prior=prior, **kw)
    if prior:
        active = files[keys.ID] > 0
        for name, mask in (("visible", active & files[keys.VISIBLE]), ("hidden", active & ~files[keys.VISIBLE])):
            rows[name].append(torch.cat((out.loc[..., 3:5][mask], out.scale[..., 3:5][mask]), -1))
    return out


m._residual = capture
g = torch.Generator().manual_seed(0)
b = m.init_belief([20], 1)
with torch.no_grad():
    for t in range(50):
        b, _ = m.filter_step(b, eps["pixels"][:, t], generator=g)
for name, r in rows.items():
    r = torch.cat(r).numpy()
    print(f"{name:7s} files (n {len(r):4d}): mean vx median {np.median(r[:, 0]):+.3f}, |vy| median {np.median(np.abs(r[:, 1])):.3f}, "
          f"std x median {np.median(r[:, 2]):.3f}, std y median {np.median(r[:, 3]):.3f}")
