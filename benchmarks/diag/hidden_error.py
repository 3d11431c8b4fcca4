"""Imagined files of hidden sprites by time since they vanished (20 held-out episodes, K = 10): the
closest particle's distance, the spread across particles, x / |y| offsets and the hit rate within 0.15.

    CKPT=checkpoints/branching_sprites.pt python benchmarks/diag/hidden_error.py ["field=value,..."]
"""
import sys, torch, numpy as np, collections
from torchrl_swb import SWBWorldModel
from torchrl_swb.evaluate import heldout_episodes, filter_episodes
from torchrl_swb.tracking import _Episode
torch.set_num_threads(1)
import os; m = SWBWorldModel.load(os.environ.get("CKPT", "checkpoints/branching_sprites.pt"))
if len(sys.argv) > 1: m.config = m.config.replace(**eval("dict(" + sys.argv[1] + ")"))
eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=20, steps=50, image_size=64)
tr = filter_episodes(m, eps["pixels"], num_particles=10)
stats = collections.defaultdict(list)
for e in range(20):
    belief = {k: tr[k][e].numpy() for k in ("log_weights", "ids", "visible", "position", "ancestors")}
    gt = {k: eps[k][e].numpy() for k in ("gt_position", "gt_visible", "gt_present")}
    ep = _Episode(belief, gt, 0.3)
    T, K, N = ep.ids.shape; J = gt["gt_present"].shape[1]
    rem = np.zeros((K, J), dtype=ep.matched_id.dtype); since = np.zeros(J, int)
    for t in range(T):
        if t > 0: rem = rem[ep.ancestors[t]]
        shown = ep.gt_visible[t]; rem[:, shown] = ep.matched_id[t][:, shown]
        since = np.where(shown, 0, since + 1)
        for j in range(J):
            if shown[j] or not gt["gt_present"][t, j] or since[j] > t: continue
            pts = []
            for k in range(K):
                n = np.where((ep.ids[t, k] == rem[k, j]) & (rem[k, j] > 0))[0]
                if len(n): pts.append(belief["position"][t, k, n[0]])
            if not pts: stats[(since[j] - 1) // 5, "nofile"].append(1); continue
            pts = np.array(pts); d = np.linalg.norm(pts - gt["gt_position"][t, j], axis=-1)
            b = (since[j] - 1) // 5
            stats[b, "min"].append(d.min()); stats[b, "spread"].append(pts.std(0).mean()); stats[b, "n"].append(len(pts))
            stats[b, "dx"].append(np.median(pts[:, 0] - gt["gt_position"][t, j, 0])); stats[b, "dy"].append(np.median(np.abs(pts[:, 1] - gt["gt_position"][t, j, 1])))
for b in range(4):
    print(f"hidden steps {5*b+1}-{5*b+5}:", {k: round(float(np.median(stats[b, k])), 3) for k in ("min", "spread", "n", "dx", "dy") if stats[b, k]}, "hit", round(float(np.mean(np.array(stats[b, 'min']) <= 0.15)), 3) if stats[b,'min'] else None, "nofile", len(stats[b, "nofile"]))
