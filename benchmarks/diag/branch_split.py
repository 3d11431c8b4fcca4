"""Picture: where the K particles imagine a hidden sprite, over a hidden phase that crosses a split.

    python benchmarks/diag/branch_split.py outputs/motion/b4.pt --seed 30000 --out outputs/motion/split.png
    python benchmarks/diag/branch_split.py branching_sprites_motion --out benchmarks/results/branch_split.png

Filters validation-style No-Spawn-2 episodes (``--seed``, never the test seeds unless you pass
them) at K = ``--particles`` and at K = 1, takes the first re-attachment event whose sprite
crosses a split (x = -0.5, 0 or 0.5) at least ``--min-steps`` steps after it vanished, and draws on
the last frame before it vanished: the sprite's true hidden path (white), and at every hidden step
the position of each particle's file that held the sprite when it vanished (one dot per particle,
coloured by the step, size by the particle's weight). One panel per K.
"""
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchrl_swb.evaluate import filter_episodes, heldout_episodes  # noqa: E402
from torchrl_swb.tracking import lineage, reattachment_events  # noqa: E402

from common import add_model_arg, load_model, make_parser  # noqa: E402

SPLITS = (-0.5, 0.0, 0.5)


def find_event(gt_pos, gt_vis, min_steps: int):
    """The first (j, t1, t2) whose hidden path crosses a split >= min_steps after t1, or None."""
    for j, t1, t2 in reattachment_events(gt_vis):
        x = gt_pos[t1:t2, j, 0]
        for k in range(min_steps, len(x) - 1):
            if any(x[k] < s <= x[k + 1] for s in SPLITS):
                return j, t1, t2
    return None


def imagined_tracks(tr, e: int, j: int, t1: int, t2: int, gt_pos):
    """Per hidden step t in (t1, t2): ``[K, 2]`` positions of each particle's file carrying the id
    that its ancestor at t1 gave sprite j (NaN where it has none) and ``[K]`` weights."""
    ids, pos, lw, anc = (np.asarray(tr[k][e]) for k in ("ids", "position", "log_weights", "ancestors"))
    K = ids.shape[1]
    d = np.linalg.norm(pos[t1] - gt_pos[t1, j], axis=-1)  # [K, N]
    held = np.where(d.min(-1) < 0.15, ids[t1, np.arange(K), d.argmin(-1)], 0)  # id per particle at t1
    out, weights = [], []
    for t in range(t1 + 1, t2):
        root = lineage(anc, t1, t)
        want = held[root]  # [K]
        p = np.full((K, 2), np.nan)
        for k in range(K):
            hit = np.flatnonzero((ids[t, k] == want[k]) & (want[k] > 0))
            if hit.size:
                p[k] = pos[t, k, hit[0]]
        w = np.exp(lw[t] - lw[t].max())
        out.append(p)
        weights.append(w / w.sum())
    return np.stack(out), np.stack(weights)


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p, default="branching_sprites_motion")
    p.add_argument("--seed", type=int, default=30000)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--particles", type=int, default=10)
    p.add_argument("--min-steps", type=int, default=3, help="the split comes at least this many steps after t1")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.model)
    eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=args.episodes, steps=50,
                           image_size=model.config.image_size, seed=args.seed)
    gt_pos, gt_vis = np.asarray(eps["gt_position"]), np.asarray(eps["gt_visible"])
    found = next(((e, ev) for e in range(len(gt_pos)) if (ev := find_event(gt_pos[e], gt_vis[e], args.min_steps))), None)
    if found is None:
        raise SystemExit(f"no event crosses a split in {args.episodes} episodes: pass more --episodes")
    e, (j, t1, t2) = found
    frame = np.asarray(eps["pixels"][e, t1])
    S = frame.shape[0]
    to_px = lambda q: (np.asarray(q) + 1) / 2 * S - 0.5  # noqa: E731
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.8))
    for ax, K in zip(axes, (args.particles, 1)):
        tr = filter_episodes(model, eps["pixels"][e:e + 1], num_particles=K, seed=0)
        tracks, w = imagined_tracks({k: v for k, v in tr.items()}, 0, j, t1, t2, gt_pos[e])
        ax.imshow(frame)
        path = gt_pos[e, t1:t2, j]
        ax.plot(to_px(path[:, 0]), to_px(path[:, 1]), "w-", lw=1.5, label="true hidden path")
        steps = np.arange(1, len(tracks) + 1)
        for k in range(K):
            ax.scatter(to_px(tracks[:, k, 0]), to_px(tracks[:, k, 1]), c=steps, cmap="viridis", vmin=1,
                       vmax=len(tracks), s=8 + 60 * w[:, k], edgecolors="none")
        for s in SPLITS:
            ax.axvline(to_px(s), color="grey", lw=0.5, ls=":")
        ax.set_title(f"K = {K}: hidden steps {t1 + 1}-{t2 - 1} of episode {args.seed + e}")
        ax.set_xticks([]), ax.set_yticks([])
    axes[0].legend(loc="lower left", fontsize=7)
    fig.suptitle("each particle's file of the hidden sprite (colour: steps since it vanished; size: weight)", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print("wrote", args.out, {"episode": args.seed + e, "sprite": int(j), "t1": int(t1), "t2": int(t2)})


if __name__ == "__main__":
    main()
