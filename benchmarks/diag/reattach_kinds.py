"""Re-attachment failures by kind (held-out No-Spawn-2 episodes, K = 10): each event's weighted
success, split by whether the sprite wrapped round the right border while hidden, whether the other
sprite was hidden when it came back, and whether it had a file when it vanished.

    SEED=30000 EPISODES=100 python benchmarks/diag/reattach_kinds.py checkpoints/branching_sprites.pt ["field=value,..."]
"""
import collections
import os
import sys

import numpy as np
import torch

from torchrl_swb import SWBWorldModel
from torchrl_swb.evaluate import filter_episodes, heldout_episodes
from torchrl_swb.tracking import lineage, reattachment_events

from _episodes import episodes

torch.set_num_threads(1)
m = SWBWorldModel.load(sys.argv[1])
if len(sys.argv) > 2:
    m.config = m.config.replace(**eval("dict(" + sys.argv[2] + ")"))
E, K = int(os.environ.get("EPISODES", 50)), int(os.environ.get("K", 10))
eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=E, steps=50, image_size=64,
                       seed=int(os.environ.get("SEED", 10_000)))
tr = filter_episodes(m, eps["pixels"], num_particles=K)
kinds = collections.defaultdict(lambda: [0.0, 0])
rows = []
for _, _, _, ep in episodes(tr, eps):
    for j, t1, t2 in reattachment_events(ep.gt_visible):
        back = t2 - 3
        before = ep.matched_id[t1, lineage(ep.ancestors, t1, t2), j]
        after = ep.matched_id[t2, :, j]
        w = ep.weights[t2]
        s = float(w @ ((before > 0) & (before == after)))
        wrapped = ep.gt_position[t2, j, 0] < ep.gt_position[t1, j, 0]
        other = 1 - j
        both = not bool(ep.gt_visible[back - 1, other])  # the other sprite hidden when this one comes back
        had = float(ep.weights[t1] @ (ep.matched_id[t1, :, j] > 0)) > 0.5
        # how it fails: the old id elsewhere (on the other sprite), or the sprite on a new / no file
        alive = np.array([(b > 0) and (ep.ids[t2, k] == b).any() for k, b in enumerate(before)])
        swap = float(w @ ((before != after) & alive & (after > 0)))
        nofile = float(w @ (after <= 0))
        other_before = ep.matched_id[t1, lineage(ep.ancestors, t1, t2), other]
        exchange = float(w @ ((after > 0) & (after == other_before) & (before != after)))
        key = ("wrap" if wrapped else "no wrap") + (", other hidden" if both else ", other visible") + ("" if had else ", no file at t1")
        kinds[key][0] += s
        kinds[key][1] += 1
        rows.append((s, swap, nofile, wrapped, both, had, exchange))
tot = len(rows)
print(f"{tot} events, re-attachment {sum(r[0] for r in rows) / tot:.3f}; failure weight {sum(1 - r[0] for r in rows):.1f}")
for key, (s, n) in sorted(kinds.items()):
    print(f"  {key:35s} n={n:3d}  rate {s / n:.3f}  failure weight {n - s:5.1f}")
a = np.array(rows)
print(f"  of the failure weight: other id with the old one alive {a[:, 1].sum():.1f} (the other sprite's id before: "
      f"{a[:, 6].sum():.1f}), no file {a[:, 2].sum():.1f}")
for name, sel in (("other hidden", a[:, 4] == 1), ("other visible", a[:, 4] == 0)):
    print(f"  {name}: exchange weight {a[sel, 6].sum():.1f}, other id {a[sel, 1].sum():.1f}, no file {a[sel, 2].sum():.1f}")
