"""The prior's velocity (mean and std per axis) for files visible vs hidden at t-1, next to the
ground-truth sprite speed (+0.04 in x), on held-out No-Spawn-2 episodes with K = 1 (eval mode).

    python benchmarks/diag/prior_velocity.py                         # checkpoints/branching_sprites.pt, 20 episodes
    python benchmarks/diag/prior_velocity.py checkpoints/branching_sprites.pt --set imagination_velocity_std=0
    python benchmarks/diag/prior_velocity.py --episodes 2 --steps 10  # a smoke run
"""
import numpy as np
import torch

from torchrl_swb import keys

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
    eps = heldout(args)
    rows = {"visible": [], "hidden": []}
    dynamics = m.belief_filter().dynamics  # the filter's dynamics stage: wrap its residual to see the prior's stats
    residual = dynamics.residual

    def capture(stats, files, *, prior, **kw):
        out = residual(stats, files, prior=prior, **kw)
        if prior:
            active = files[keys.ID] > 0
            for name, mask in (("visible", active & files[keys.VISIBLE]), ("hidden", active & ~files[keys.VISIBLE])):
                rows[name].append(torch.cat((out.loc[..., 3:5][mask], out.scale[..., 3:5][mask]), -1))
        return out

    dynamics.residual = capture
    g = torch.Generator().manual_seed(0)
    b = m.init_belief([args.episodes], 1)
    with torch.no_grad():
        for t in range(args.steps):
            b, _ = m.filter_step(b, eps["pixels"][:, t], generator=g)
    for name, r in rows.items():
        r = torch.cat(r).numpy()
        if not len(r):
            print(f"{name:7s} files (n    0)")
            continue
        print(f"{name:7s} files (n {len(r):4d}): mean vx median {np.median(r[:, 0]):+.3f}, |vy| median {np.median(np.abs(r[:, 1])):.3f}, "
              f"std x median {np.median(r[:, 2]):.3f}, std y median {np.median(r[:, 3]):.3f}")


if __name__ == "__main__":
    main()
