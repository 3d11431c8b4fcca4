"""Where the particle weight of each re-attachment event goes (held-out No-Spawn-2 episodes, K = 10): the old
id back ("ok"), another id while the old file is alive, no file on the sprite; and how far the old
file was from the sprite just before it re-appeared.

    python benchmarks/diag/reattachK.py                               # checkpoints/branching_sprites.pt, 20 episodes
    python benchmarks/diag/reattachK.py checkpoints/branching_sprites.pt --set match_distance_scale_hidden=[0.5,0.2]
    python benchmarks/diag/reattachK.py --episodes 2 --steps 30 --particles 2   # a smoke run (events need a 10-step gap)
"""
import collections

import numpy as np
import torch

from torchrl_swb.evaluate import filter_episodes
from torchrl_swb.tracking import lineage, reattachment_events

from common import episodes, heldout, tracking_setup


def main() -> None:
    args, m = tracking_setup(__doc__, episodes=20)
    eps = heldout(args)
    tr = filter_episodes(m, eps["pixels"], num_particles=args.particles)
    out = collections.Counter(); dist_ok, dist_bad = [], []
    for e, belief, gt, ep in episodes(tr, eps):
        for j, t1, t2 in reattachment_events(ep.gt_visible):
            lin = lineage(ep.ancestors, t1, t2)
            before = ep.matched_id[t1, lin, j]; after = ep.matched_id[t2, :, j]; w = ep.weights[t2]
            back = t2 - 3
            lin_b = lineage(ep.ancestors, back - 1, t2)
            for k in range(args.particles):
                b, a = before[k], after[k]
                # where was the old file just before reappearance (in this particle's ancestor)?
                ids_prev = belief["ids"][back - 1, lin_b[k]]
                alive = b > 0 and (ids_prev == b).any()
                if alive:
                    n = int(np.where(ids_prev == b)[0][0])
                    d = float(np.linalg.norm(belief["position"][back - 1, lin_b[k], n] - gt["gt_position"][back, j]))
                cls = ("ok" if b > 0 and a == b else "no before" if b <= 0 else "none after" if a <= 0 else
                       ("other id, old alive" if alive else "other id, old gone"))
                out[cls] += w[k]
                if alive: (dist_ok if cls == "ok" else dist_bad).append(d)
    tot = sum(out.values())
    print({k: round(v / tot, 3) for k, v in out.items()} if tot else "no re-attachment events")
    for name, d in (("ok", dist_ok), ("failed", dist_bad)):
        print(name, "old file distance just before reappearance", np.round(np.percentile(d, [10, 50, 90]), 3) if d else None)


if __name__ == "__main__":
    main()
