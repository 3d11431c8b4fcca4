"""What the file of a hidden sprite does while it is hidden (held-out No-Spawn-2 episodes, K = 1): per step
since the sprite vanished, the distance of its file to the sprite, the hit rate within 0.15, the
file's velocity and whether the sprite wrapped around the right border.

    python benchmarks/diag/imag.py                                    # checkpoints/branching_sprites.pt, 20 episodes
    python benchmarks/diag/imag.py checkpoints/branching_sprites.pt --set imagination_velocity_std=0
    python benchmarks/diag/imag.py --episodes 2 --steps 10            # a smoke run
"""
import numpy as np
import torch

from common import add_episode_args, add_filter_args, add_model_arg, apply_filter_args, heldout, load_model, make_parser


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p)
    add_filter_args(p)
    add_episode_args(p, episodes=20)
    args = p.parse_args()
    torch.set_num_threads(1)
    m = load_model(args.model); m.eval()
    apply_filter_args(m, args)
    E, T = args.episodes, args.steps
    eps = heldout(args)
    g = torch.Generator().manual_seed(0)
    b = m.init_belief([E], 1)
    P, I, V, Vel = [], [], [], []
    with torch.no_grad():
        for t in range(T):
            b, _ = m.filter_step(b, eps["pixels"][:, t], generator=g)
            f = b["files"]
            P.append(f["position"][:, 0].clone()); I.append(f["id"][:, 0].clone()); V.append(f["visible"][:, 0].clone())
            Vel.append(f["velocity"][:, 0].clone())
    P, I, V, Vel = (torch.stack(x, 1).numpy() for x in (P, I, V, Vel))  # [E, T, N, ...]
    gp, gv = eps["gt_position"].numpy(), eps["gt_visible"].numpy()
    rows = {}  # steps since hidden -> list of (dist, vx, vy, gt dx wrapped?)
    wrapped_d, nowrap_d = [], []
    for e in range(E):
        for j in range(gp.shape[2]):
            t = 1
            while t < T:
                if gv[e, t - 1, j] and not gv[e, t, j]:
                    t0 = t
                    # id of the file on the sprite at t0-1
                    d = np.linalg.norm(P[e, t0 - 1] - gp[e, t0 - 1, j], axis=-1); d[I[e, t0 - 1] <= 0] = 9
                    n = int(d.argmin()); fid = I[e, t0 - 1, n]
                    if d[n] > 0.15: t += 1; continue
                    while t < T and not gv[e, t, j]:
                        has = np.where(I[e, t] == fid)[0]
                        wrapped = gp[e, t, j, 0] < gp[e, t0 - 1, j, 0]
                        if len(has):
                            k = has[0]; dist = float(np.linalg.norm(P[e, t, k] - gp[e, t, j]))
                            rows.setdefault(t - t0, []).append((dist, Vel[e, t, k, 0], Vel[e, t, k, 1], wrapped, V[e, t, k]))
                            (wrapped_d if wrapped else nowrap_d).append(dist)
                        else:
                            rows.setdefault(t - t0, []).append((np.nan, np.nan, np.nan, wrapped, False))
                        t += 1
                t += 1
    for s in sorted(rows)[:22]:
        r = np.array(rows[s], float)
        print(f"hidden {s:2d}: n {len(r):3d} alive {np.mean(~np.isnan(r[:,0])):.2f} dist med {np.nanmedian(r[:,0]):.2f} "
              f"hit {np.nanmean(r[:,0] < 0.15):.2f} vx med {np.nanmedian(r[:,1]):+.3f} |vy| med {np.nanmedian(np.abs(r[:,2])):.3f} "
              f"wrapped {r[:,3].mean():.2f} visflag {np.nanmean(r[:,4]):.2f}")
    print("dist wrapped", np.median(wrapped_d) if wrapped_d else None, len(wrapped_d),
          "not wrapped", np.median(nowrap_d) if nowrap_d else None, len(nowrap_d))


if __name__ == "__main__":
    main()
