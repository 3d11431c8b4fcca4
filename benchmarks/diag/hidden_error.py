"""Imagined files of hidden sprites by time since they vanished (held-out No-Spawn-2 episodes, K = 10):
the closest particle's distance, the spread across particles, x / |y| offsets and the hit rate within 0.15.

    python benchmarks/diag/hidden_error.py                          # checkpoints/branching_sprites.pt, 20 episodes
    python benchmarks/diag/hidden_error.py --set imagination_velocity_std=[0.02,0.15]
    python benchmarks/diag/hidden_error.py --episodes 2 --steps 10 --particles 2   # a smoke run
    python benchmarks/diag/hidden_error.py maze --env swb/Maze-v0 --steps 100 --seed 30000 --buckets 8   # another world
"""
import collections

import numpy as np
import torch

from torchrl_swb.evaluate import filter_episodes

from common import episodes, heldout, tracking_setup


def main() -> None:
    def extra(p):
        p.add_argument("--env", default="swb/BranchingSprites-NoSpawn2-v0", help="the world (its random actions are fed)")
        p.add_argument("--buckets", type=int, default=4, help="rows of 5 hidden steps (default 4)")

    args, m = tracking_setup(__doc__, episodes=20, extra=extra)
    eps = heldout(args, args.env)
    tr = filter_episodes(m, eps["pixels"], eps.get("action", None), num_particles=args.particles)
    stats = collections.defaultdict(list)
    for e, belief, gt, ep in episodes(tr, eps):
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
                stats[b, "dx"].append(np.median(pts[:, 0] - gt["gt_position"][t, j, 0]))
                stats[b, "dy"].append(np.median(np.abs(pts[:, 1] - gt["gt_position"][t, j, 1])))
    for b in range(args.buckets):
        print(f"hidden steps {5*b+1}-{5*b+5}:",
              {k: round(float(np.median(stats[b, k])), 3) for k in ("min", "spread", "n", "dx", "dy") if stats[b, k]},
              "hit", round(float(np.mean(np.array(stats[b, 'min']) <= 0.15)), 3) if stats[b, 'min'] else None,
              "nofile", len(stats[b, "nofile"]))


if __name__ == "__main__":
    main()
