"""Re-attachment failures by kind (held-out No-Spawn-2 episodes, K = 10): each event's weighted
success, split by whether the sprite wrapped round the right border while hidden, whether the other
sprite was hidden when it came back, and whether it had a file when it vanished.

    python benchmarks/diag/reattach_kinds.py                                 # checkpoints/branching_sprites.pt, 50 episodes
    python benchmarks/diag/reattach_kinds.py --seed 30000 --episodes 100     # validation episodes
    python benchmarks/diag/reattach_kinds.py prev.pt --set match_distance_scale_hidden=[0.5,0.2]
    python benchmarks/diag/reattach_kinds.py --episodes 2 --steps 30 --particles 2   # a smoke run (events need a 10-step gap)
"""
import collections

import numpy as np
import torch

from torchrl_swb.evaluate import filter_episodes
from torchrl_swb.tracking import lineage, reattachment_events

from common import episodes, heldout, tracking_setup


def main() -> None:
    args, m = tracking_setup(__doc__, episodes=50)
    eps = heldout(args)
    tr = filter_episodes(m, eps["pixels"], num_particles=args.particles)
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
    if not tot:
        print("0 events (no object hidden for 10 steps and back for 3)")
        return
    print(f"{tot} events, re-attachment {sum(r[0] for r in rows) / tot:.3f}; failure weight {sum(1 - r[0] for r in rows):.1f}")
    for key, (s, n) in sorted(kinds.items()):
        print(f"  {key:35s} n={n:3d}  rate {s / n:.3f}  failure weight {n - s:5.1f}")
    a = np.array(rows)
    print(f"  of the failure weight: other id with the old one alive {a[:, 1].sum():.1f} (the other sprite's id before: "
          f"{a[:, 6].sum():.1f}), no file {a[:, 2].sum():.1f}")
    for name, sel in (("other hidden", a[:, 4] == 1), ("other visible", a[:, 4] == 0)):
        print(f"  {name}: exchange weight {a[sel, 6].sum():.1f}, other id {a[sel, 1].sum():.1f}, no file {a[sel, 2].sum():.1f}")


if __name__ == "__main__":
    main()
