"""Where the particle weight of each re-attachment event goes (20 held-out episodes, K = 10): the old
id back ("ok"), another id while the old file is alive, no file on the sprite; and how far the old
file was from the sprite just before it re-appeared.

    python benchmarks/diag/reattachK.py checkpoints/branching_sprites.pt ["field=value,..."]
"""
import sys, torch, numpy as np, collections
from torchrl_swb import SWBWorldModel
from torchrl_swb.evaluate import heldout_episodes, filter_episodes
from torchrl_swb.tracking import reattachment_events, lineage, _Episode
torch.set_num_threads(1)
m = SWBWorldModel.load(sys.argv[1])
if len(sys.argv) > 2: m.config = m.config.replace(**eval("dict(" + sys.argv[2] + ")"))
eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=20, steps=50, image_size=64)
tr = filter_episodes(m, eps["pixels"], num_particles=10)
out = collections.Counter(); dist_ok, dist_bad = [], []
for e in range(20):
    belief = {k: tr[k][e].numpy() for k in ("log_weights", "ids", "visible", "position", "ancestors")}
    gt = {k: eps[k][e].numpy() for k in ("gt_position", "gt_visible", "gt_present")}
    ep = _Episode(belief, gt, 0.3)
    for j, t1, t2 in reattachment_events(ep.gt_visible):
        lin = lineage(ep.ancestors, t1, t2)
        before = ep.matched_id[t1, lin, j]; after = ep.matched_id[t2, :, j]; w = ep.weights[t2]
        back = t2 - 3
        lin_b = lineage(ep.ancestors, back - 1, t2)
        for k in range(10):
            b, a = before[k], after[k]
            # where was the old file just before reappearance (in this particle's ancestor)?
            ids_prev = belief["ids"][back - 1, lin_b[k]]
            alive = b > 0 and (ids_prev == b).any()
            if alive:
                n = int(np.where(ids_prev == b)[0][0]); d = float(np.linalg.norm(belief["position"][back - 1, lin_b[k], n] - gt["gt_position"][back, j]))
            cls = ("ok" if b > 0 and a == b else "no before" if b <= 0 else "none after" if a <= 0 else
                   ("other id, old alive" if alive else "other id, old gone"))
            out[cls] += w[k]
            if alive: (dist_ok if cls == "ok" else dist_bad).append(d)
tot = sum(out.values()); print({k: round(v / tot, 3) for k, v in out.items()})
for name, d in (("ok", dist_ok), ("failed", dist_bad)):
    print(name, "old file distance just before reappearance", np.round(np.percentile(d, [10, 50, 90]), 3) if d else None)
