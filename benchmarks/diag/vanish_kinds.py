"""Where the file of an object that just vanished goes (validation episodes, K = 10): at each of the
first three hidden steps, every particle's file of the object (the file matched to it at its last
visible step, following the lineage) counted by kind: visible or hidden; within 0.1 of another
visible object ("on_other"); within 0.15 of the object ("hit"), of the object's previous position
("prevcell") or neither ("miss"); "unmatched" (no file had it) and "gone" (its id retired).

    python benchmarks/diag/vanish_kinds.py maze --env swb/Maze-v0 --seed 30000 --episodes 10 --steps 60
    python benchmarks/diag/vanish_kinds.py --episodes 2 --steps 20 --particles 2      # a smoke run
"""
import collections

import numpy as np

from torchrl_swb.evaluate import filter_episodes

from common import episodes, heldout, tracking_setup


def main() -> None:
    def extra(p):
        p.add_argument("--env", default="swb/BranchingSprites-NoSpawn2-v0", help="the world (its random actions are fed)")

    args, m = tracking_setup(__doc__, episodes=10, extra=extra)
    m.eval()
    eps = heldout(args, args.env)
    tr = filter_episodes(m, eps["pixels"], eps.get("action", None), num_particles=args.particles)
    count = collections.Counter()
    for _, belief, gt, ep in episodes(tr, eps):
        T, K, _ = ep.ids.shape
        J = gt["gt_present"].shape[1]
        rem = np.zeros((K, J), dtype=ep.matched_id.dtype)
        since = np.zeros(J, int)
        for t in range(T):
            if t > 0:
                rem = rem[ep.ancestors[t]]
            shown = ep.gt_visible[t]
            rem[:, shown] = ep.matched_id[t][:, shown]
            since = np.where(shown, 0, since + 1)
            for j in range(J):
                if not (1 <= since[j] <= 3 and since[j] <= t and gt["gt_present"][t, j]):
                    continue
                for k in range(K):
                    if rem[k, j] == 0:
                        count[since[j], "unmatched"] += 1
                        continue
                    n = np.where(ep.ids[t, k] == rem[k, j])[0]
                    if not len(n):
                        count[since[j], "gone"] += 1
                        continue
                    p = belief["position"][t, k, n[0]]
                    others = [np.linalg.norm(p - gt["gt_position"][t, i]) for i in range(J)
                              if i != j and gt["gt_visible"][t, i]]
                    kind = "vis" if belief["visible"][t, k, n[0]] else "hid"
                    if others and min(others) < 0.1:
                        kind += "_on_other"
                    if np.linalg.norm(p - gt["gt_position"][t, j]) <= 0.15:
                        kind += "_hit"
                    elif np.linalg.norm(p - gt["gt_position"][t - 1, j]) <= 0.15:
                        kind += "_prevcell"
                    else:
                        kind += "_miss"
                    count[since[j], kind] += 1
    for step in (1, 2, 3):
        row = {k: v for (s, k), v in sorted(count.items()) if s == step}
        print(f"hidden step {step}: {sum(row.values())} particle-steps", row)


if __name__ == "__main__":
    main()
