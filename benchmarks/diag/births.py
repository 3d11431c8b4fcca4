"""Births in the heaviest particle (held-out No-Spawn-2 episodes, K = 10): how many ids it ends with for
the 2 sprites, and on what each new id was born; then a few births on a sprite that was already visible.

    python benchmarks/diag/births.py                                   # checkpoints/branching_sprites.pt, 30 episodes
    python benchmarks/diag/births.py prev.pt --set imagination_velocity_std=0.05
    python benchmarks/diag/births.py --episodes 2 --steps 10 --particles 2   # a smoke run
"""
import collections

import numpy as np
import torch

from torchrl_swb.evaluate import filter_episodes

from common import heldout, tracking_setup


def main() -> None:
    args, m = tracking_setup(__doc__, episodes=30)
    E, T = args.episodes, args.steps
    eps = heldout(args)
    tr = filter_episodes(m, eps["pixels"], num_particles=args.particles)
    ids = tr["ids"].numpy(); lw = tr["log_weights"].numpy(); gv = eps["gt_visible"].numpy(); gp = eps["gt_position"].numpy()
    pos = tr["position"].numpy(); vis = tr["visible"].numpy()
    c = collections.Counter()
    for e in range(E):
        k = lw[e, -1].argmax()
        c[len(set(ids[e, -1, k][ids[e, -1, k] > 0].tolist()))] += 1
    print(f"distinct ids in the heaviest particle at t={T - 1}:", dict(c))
    # births in the heaviest particle at each t: ids new relative to the max id of its ancestor
    anc = tr["ancestors"].numpy(); bc = collections.Counter()
    for e in range(E):
        for t in range(1, T):
            k = lw[e, t].argmax(); a = anc[e, t, k]
            prev_max = ids[e, t - 1, a].max()
            new = ids[e, t, k] > prev_max
            for n in np.where(new)[0]:
                d = np.linalg.norm(gp[e, t] - pos[e, t, k, n], axis=-1); j = d.argmin()
                hid_ex = ((ids[e, t - 1, a] > 0) & ~vis[e, t - 1, a]).any()
                kind = (("t<3 " if t < 3 else "") + ("reappear" if gv[e, t, j] and not gv[e, t - 1, j] else
                        "visible sprite (already seen)" if gv[e, t, j] else "on hidden sprite?")
                        + (", hidden file existed" if hid_ex else ""))
                bc[kind] += 1
    print("births in the heaviest particle:", dict(bc))
    np.set_printoptions(precision=2, suppress=True)
    shown = 0
    for e in range(E):
        for t in range(3, T):
            k = lw[e, t].argmax(); a = anc[e, t, k]
            new = ids[e, t, k] > ids[e, t - 1, a].max()
            for n in np.where(new)[0]:
                d = np.linalg.norm(gp[e, t] - pos[e, t, k, n], axis=-1); j = d.argmin()
                if not (gv[e, t, j] and gv[e, t - 1, j]) or shown > 8:
                    continue
                shown += 1
                print(f"ep {e} t {t} sprite {j} at {gp[e, t, j]} (t-1 {gp[e, t-1, j]}), other {gp[e, t, 1-j]} vis {gv[e, t, 1-j]}")
                print("   t-1 ids", ids[e, t-1, a], "vis", vis[e, t-1, a], "pos", pos[e, t-1, a].reshape(-1))
                print("   t   ids", ids[e, t, k], "vis", vis[e, t, k], "pos", pos[e, t, k].reshape(-1))


if __name__ == "__main__":
    main()
