"""Velocity error of files against the ground truth (held-out No-Spawn-2 episodes, K = 1): files visible at
t-1 and t (vv), hidden at t-1 and visible at t (iv), new (nv); 10/50/90th percentiles; visibility flips.

    python benchmarks/diag/velocity_error.py                          # checkpoints/branching_sprites.pt, 10 episodes
    python benchmarks/diag/velocity_error.py checkpoints/branching_sprites.pt --set velocity_smoothing=0.8
    python benchmarks/diag/velocity_error.py --episodes 2 --steps 10  # a smoke run
"""
import numpy as np
import torch

from common import add_episode_args, add_filter_args, add_model_arg, apply_filter_args, heldout, load_model, make_parser


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p)
    add_filter_args(p)
    add_episode_args(p, episodes=10)
    args = p.parse_args()
    torch.set_num_threads(1)
    m = load_model(args.model); m.eval(); c = m.config
    apply_filter_args(m, args)
    E = args.episodes
    eps = heldout(args)
    g = torch.Generator().manual_seed(0)
    b = m.init_belief([E], 1)
    a = {"vv": [], "iv": [], "nv": []}; flips = 0; vis_total = 0
    with torch.no_grad():
        for t in range(args.steps):
            pv = b["files"]["visible"].clone(); pid = b["files"]["id"].clone()
            b, _ = m.filter_step(b, eps["pixels"][:, t], generator=g)
            f = b["files"]; vis = f["visible"]
            if t == 0: continue
            gtp = eps["gt_position"][:, t]; gtv = eps["gt_visible"][:, t] & eps["gt_visible"][:, t-1]
            gvel = eps["gt_position"][:, t] - eps["gt_position"][:, t-1]
            d = (f["position"].unsqueeze(-2) - gtp[:, None, None]).norm(dim=-1)
            d = torch.where(gtv[:, None, None], d, torch.full_like(d, 9.))
            j = d.argmin(-1); ok = (d.min(-1).values < 0.1) & vis
            gv = gvel[:, None, None].expand(-1, 1, c.num_files, -1, -1).gather(-2, j[..., None, None].expand(-1, -1, -1, 1, 2)).squeeze(-2)
            err = (f["velocity"] - gv).norm(dim=-1)
            a["vv"] += err[ok & pv].tolist(); a["iv"] += err[ok & ~pv & (pid > 0)].tolist(); a["nv"] += err[ok & (pid == 0)].tolist()
            flips += int((vis != pv)[pid > 0].sum()); vis_total += int(vis.sum())
    for k, v in a.items(): print(k, len(v), np.round(np.percentile(v, [10, 50, 90]), 3).tolist() if v else None)
    print("visibility flips", flips, "visible file-steps", vis_total)


if __name__ == "__main__":
    main()
