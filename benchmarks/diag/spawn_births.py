"""Where do the surplus ids of the Spawn-4 over-count come from? (issue 4, ordering 5)

    python benchmarks/diag/spawn_births.py [MODEL] [--episodes 15] [--ks 10 30] [--num-files 8] [--set KEY=VALUE ...]
    python benchmarks/diag/spawn_births.py --episodes 2 --steps 10 --ks 2      # a smoke run

Filters held-out Spawn-4 episodes with the shipped model at N files (8) and each K, and classifies every
id birth (an id in particle k at step t that its parent particle did not hold at t − 1), weighted
by the final particle weights, by what the new file sits on at t (within 0.15 of a ground-truth
object's centre):
  duplicate - a visible object another visible file of the particle already sits on
  spawn     - otherwise, an object first visible in the episode within the last 5 steps (a birth)
  reappear  - otherwise, an object seen before that was hidden within the last 5 steps
  wrapped   - otherwise, an object that left at the right border and re-entered at the left within the last 5 steps
  untracked - otherwise, an object visible for the last 6 steps, seen long before, without a file
  nothing   - no visible object (a spurious file)
Prints births per episode by class for each K; writes nothing.
"""
from __future__ import annotations

import numpy as np
import torch

from torchrl_swb.evaluate import filter_episodes, heldout_episodes

from common import add_episode_args, add_filter_args, add_model_arg, apply_filter_args, load_model, make_parser


T_BIG = 10**6
UNTRACKED_X: list = []  # (object x, particle weight) of each untracked birth


def births(traj, ep, e: int) -> dict:
    ids, vis, pos, anc = (traj[k][e].numpy() for k in ("ids", "visible", "position", "ancestors"))
    w = np.exp(traj["log_weights"][e, -1].numpy())
    w = w / w.sum()
    gpos, gvis = ep["gt_position"][e].numpy(), ep["gt_visible"][e].numpy()  # [T, J, 2], [T, J]
    seen_at = np.where(gvis.any(0), gvis.argmax(0), T_BIG)  # first visible step of each object
    counts = dict(spawn=0.0, reappear=0.0, duplicate=0.0, wrapped=0.0, untracked=0.0, nothing=0.0)
    T, K, N = ids.shape
    for t in range(T):
        for k in range(K):
            parent = set(ids[t - 1, anc[t, k]].tolist()) if t else set()
            for n in range(N):
                i = ids[t, k, n]
                if i <= 0 or i in parent:
                    continue
                d = np.linalg.norm(gpos[t] - pos[t, k, n], axis=-1)
                near = gvis[t] & (d < 0.15)
                if not near.any():
                    c = "nothing"
                else:
                    j = int(np.argmin(np.where(near, d, np.inf)))
                    others = (ids[t, k] > 0) & vis[t, k] & (np.arange(N) != n)
                    dup = others & (np.linalg.norm(pos[t, k] - gpos[t, j], axis=-1) < 0.15)
                    if dup.any():
                        c = "duplicate"
                    elif (np.diff(gpos[max(0, t - 5):t + 1, j, 0]) < -1.0).any():
                        c = "wrapped"  # the object left at the right border and re-entered at the left in the last 5 steps
                    elif gvis[max(0, t - 5):t + 1, j].sum() == t + 1 - max(0, t - 5) and seen_at[j] < t - 5:
                        c = "untracked"  # visible for the last 6 steps and seen long before, no file on it
                    elif seen_at[j] >= t - 5:
                        c = "spawn"  # first seen within the last 5 steps
                    else:
                        c = "reappear"  # hidden within the last 5 steps
                counts[c] += w[k]  # each particle's births weighted by its final weight
                if c == "untracked":
                    UNTRACKED_X.append((float(gpos[t, j, 0]), float(w[k])))
    return counts


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p)
    add_filter_args(p)
    add_episode_args(p, episodes=15)
    p.add_argument("--ks", type=int, nargs="+", default=[10, 30], help="the K filtered with (default 10 30)")
    p.add_argument("--num-files", type=int, default=8, help="N at test time (default 8)")
    args = p.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.model)
    apply_filter_args(model, args)
    ep = heldout_episodes("swb/BranchingSprites-Spawn4-v0", num_episodes=args.episodes, steps=args.steps, seed=args.seed)
    true_objects = ep["gt_present"].any(1).sum(-1).float().mean().item()
    print(f"{args.episodes} episodes x {args.steps} steps, N = {args.num_files}; true objects per episode {true_objects:.2f}")
    for K in args.ks:
        traj = filter_episodes(model, ep["pixels"], ep.get("action", None), num_particles=K, num_files=args.num_files, seed=0)
        rows = [births(traj, ep, e) for e in range(args.episodes)]
        mean = {c: np.mean([r[c] for r in rows]) for c in rows[0]}
        print(f"K = {K:2d}: id births per episode " + ", ".join(f"{c} {v:.2f}" for c, v in mean.items())
              + f"; total {sum(mean.values()):.2f}")
        xs = np.array(UNTRACKED_X).reshape(-1, 2)
        hist = np.histogram(xs[:, 0], bins=4, range=(-1, 1), weights=xs[:, 1])[0]
        print(f"         untracked births by object x in [-1, -.5, 0, .5, 1]: {np.round(hist / hist.sum(), 2).tolist()}")
        UNTRACKED_X.clear()


if __name__ == "__main__":
    main()
