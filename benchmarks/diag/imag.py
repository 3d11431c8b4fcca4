"""What the file of a hidden sprite does while it is hidden (20 held-out episodes, K = 1): per step
since the sprite vanished, the distance of its file to the sprite, the hit rate within 0.15, the
file's velocity and whether the sprite wrapped around the right border.

    python benchmarks/diag/imag.py checkpoints/branching_sprites.pt ["field=value,..."]
"""
import sys, torch, numpy as np
from torchrl_swb import SWBWorldModel
from torchrl_swb.evaluate import heldout_episodes
torch.set_num_threads(1)
m = SWBWorldModel.load(sys.argv[1]); m.eval()
if len(sys.argv) > 2: m.config = m.config.replace(**eval("dict(" + sys.argv[2] + ")"))
E = 20
eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=E, steps=50, image_size=64)
g = torch.Generator().manual_seed(0)
b = m.init_belief([E], 1)
P, I, V, Vel = [], [], [], []
with torch.no_grad():
    for t in range(50):
        b, _ = m.filter_step(b, eps["pixels"][:, t], generator=g)
        f = b["files"]
        P.append(f["position"][:, 0].clone()); I.append(f["id"][:, 0].clone()); V.append(f["visible"][:, 0].clone()); Vel.append(f["velocity"][:, 0].clone())
P, I, V, Vel = (torch.stack(x, 1).numpy() for x in (P, I, V, Vel))  # [E, T, N, ...]
gp, gv = eps["gt_position"].numpy(), eps["gt_visible"].numpy()
rows = {}  # steps since hidden -> list of (dist, vx, vy, gt dx wrapped?)
wrapped_d, nowrap_d = [], []
for e in range(E):
    for j in range(gp.shape[2]):
        t = 1
        while t < 50:
            if gv[e, t - 1, j] and not gv[e, t, j]:
                t0 = t
                # id of the file on the sprite at t0-1
                d = np.linalg.norm(P[e, t0 - 1] - gp[e, t0 - 1, j], axis=-1); d[I[e, t0 - 1] <= 0] = 9
                n = int(d.argmin()); fid = I[e, t0 - 1, n]
                if d[n] > 0.15: t += 1; continue
                while t < 50 and not gv[e, t, j]:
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
          f"hit {np.nanmean(r[:,0] < 0.15):.2f} vx med {np.nanmedian(r[:,1]):+.3f} |vy| med {np.nanmedian(np.abs(r[:,2])):.3f} wrapped {r[:,3].mean():.2f} visflag {np.nanmean(r[:,4]):.2f}")
print("dist wrapped", np.median(wrapped_d) if wrapped_d else None, len(wrapped_d), "not wrapped", np.median(nowrap_d), len(nowrap_d))
