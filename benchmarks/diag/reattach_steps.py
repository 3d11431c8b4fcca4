"""Re-attachment step by step (held-out No-Spawn-2 episodes, K = 10): the particle weight whose file on a
re-appearing sprite carries its old id, another id, or none, from the step before it re-appears to 3
after; then the heaviest particle of a few failed events.

    python benchmarks/diag/reattach_steps.py                          # checkpoints/branching_sprites.pt, 30 episodes
    python benchmarks/diag/reattach_steps.py prev.pt --set hidden_lineage=own
    python benchmarks/diag/reattach_steps.py --episodes 2 --steps 30 --particles 2   # a smoke run (events need a 10-step gap)
"""
import collections

import numpy as np
import torch

from torchrl_swb.evaluate import filter_episodes
from torchrl_swb.tracking import lineage, reattachment_events

from common import episodes, heldout, tracking_setup


def main() -> None:
    args, m = tracking_setup(__doc__, episodes=30)
    K = args.particles
    eps = heldout(args)
    tr = filter_episodes(m, eps["pixels"], num_particles=K)
    acc = collections.defaultdict(lambda: collections.Counter())
    for e, belief, gt, ep in episodes(tr, eps):
        for j, t1, t2 in reattachment_events(ep.gt_visible):
            tr_ = t2 - 3
            for dt in range(-1, 4):
                t = tr_ + dt
                if t >= ep.ids.shape[0]: continue
                lin = lineage(ep.ancestors, t1, t)
                before = ep.matched_id[t1, lin, j]; now = ep.matched_id[t, :, j]; w = ep.weights[t]
                for k in range(K):
                    b, a = before[k], now[k]
                    alive = b > 0 and (ep.ids[t, k] == b).any()
                    cls = "old id" if b > 0 and a == b else "no file" if a <= 0 else ("other id, old alive" if alive else "other id, old gone")
                    acc[dt][cls] += w[k]
    if not acc:
        print("no re-attachment events (no object hidden for 10 steps and back for 3)")
    for dt in sorted(acc):
        tot = sum(acc[dt].values()); print("t_r%+d" % dt, {k: round(v / tot, 3) for k, v in sorted(acc[dt].items())})
    np.set_printoptions(precision=2, suppress=True)
    shown = 0
    for e, belief, gt, ep in episodes(tr, eps):
        for j, t1, t2 in reattachment_events(ep.gt_visible):
            t = t2 - 3; lin = lineage(ep.ancestors, t1, t)
            k = int(np.argmax(ep.weights[t])); b = ep.matched_id[t1, lin, j][k]; a = ep.matched_id[t, k, j]
            if a == b or shown >= 6: continue
            shown += 1
            print(f"ep {e} obj {j} hidden {t1}->{t}: before id {b}, now id {a}; gt now {gt['gt_position'][t, j]}, "
                  f"other gt {gt['gt_position'][t, 1-j]} vis {gt['gt_visible'][t, 1-j]}")
            ka = lin[k]
            print("   at t1 ids", ep.ids[t1, ka], "vis", belief["visible"][t1, ka], "pos", belief["position"][t1, ka].reshape(-1))
            lin2 = lineage(ep.ancestors, t - 1, t)
            print("   at t-1 ids", ep.ids[t - 1, lin2[k]], "vis", belief["visible"][t - 1, lin2[k]],
                  "pos", belief["position"][t - 1, lin2[k]].reshape(-1))
            print("   at t   ids", ep.ids[t, k], "vis", belief["visible"][t, k], "pos", belief["position"][t, k].reshape(-1))


if __name__ == "__main__":
    main()
