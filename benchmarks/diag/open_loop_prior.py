"""The prior rolled open-loop from visible files, as the filter imagines a hidden one (training
episodes, one particle): per step k since the file was last seen, the mixture's mean weights, the
components' mean velocities and median stds, and how far the velocity the target needs (its
filtered position minus the imagined one) is from the mixture's mean; before it, the filter's
velocities on visible runs (the targets) by quantile.

With ``--gradcheck`` also: the open-loop nll (``torchrl_swb.refit.open_loop_nll``, the same
noise each time) after a step of size eps against its gradient, next to the first-order prediction.

    python benchmarks/diag/open_loop_prior.py checkpoints/branching_sprites_colour.pt \\
        --set imagination_velocity_std=0 --set velocity_smoothing=0
    python benchmarks/diag/open_loop_prior.py MODEL --gradcheck --set ...
    python benchmarks/diag/open_loop_prior.py MODEL --episodes 4 --horizon 3     # a smoke run
"""
import torch

import torchrl_swb.refit as refit
from torchrl_swb.data import load_dataset

from common import add_filter_args, add_model_arg, apply_filter_args, load_model, make_parser


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p)
    add_filter_args(p)
    p.add_argument("--data", default="data/nospawn2_train", help="recorded training episodes")
    p.add_argument("--episodes", type=int, default=40, help="training episodes filtered (default 40)")
    p.add_argument("--horizon", type=int, default=12, help="steps rolled (default 12)")
    p.add_argument("--gradcheck", action="store_true", help="the open-loop nll along its gradient")
    args = p.parse_args()
    torch.set_num_threads(1)
    m = load_model(args.model); m.eval()
    apply_filter_args(m, args)
    d = load_dataset(args.data)
    runs = refit.collect_file_runs(m, torch.as_tensor(d["pixels"][:args.episodes]),
                                   generator=torch.Generator().manual_seed(0), progress=False)
    v, vis, ids = runs["velocity"], runs["visible"], runs["id"]
    cont = vis[:, 1:] & vis[:, :-1] & (ids[:, 1:] == ids[:, :-1]) & (ids[:, 1:] > 0)
    vv = v[:, 1:][cont]
    q = torch.tensor([0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95])
    print(f"filtered velocity on visible runs (n {len(vv)}), quantiles {q.tolist()}:")
    print("  x", vv[:, 0].quantile(q).numpy().round(3), " y", vv[:, 1].quantile(q).numpy().round(3))
    H, T = args.horizon, runs.batch_size[1]
    anchors = [a for a in refit.open_loop_anchors(runs).tolist()
               if a[1] + H < T and bool(vis[a[0], a[1]:a[1] + H + 1, a[2]].all())
               and bool((ids[a[0], a[1]:a[1] + H + 1, a[2]] == ids[a[0], a[1], a[2]]).all())]
    anc = torch.tensor(anchors)
    rec, lps = [], []
    comps, dens = refit._velocity_components, refit.mixture_log_prob
    refit._velocity_components = lambda s: rec.append([x.detach() for x in comps(s)]) or rec[-1]
    refit.mixture_log_prob = lambda need, *a: lps.append(need.detach()) or dens(need, *a)
    try:
        with torch.no_grad():
            nll = refit.open_loop_nll(m, runs, anc, H, samples=1, generator=torch.Generator().manual_seed(0))
    finally:
        refit._velocity_components, refit.mixture_log_prob = comps, dens
    print(f"{len(anc)} files visible for {H} steps after t0; open-loop nll (one rollout) {nll.item():.2f} nats / step")
    rows, n = torch.arange(len(anc)), anc[:, 2]
    for k, ((lg, loc, sc), need) in enumerate(zip(rec, lps), 1):
        lg, loc, sc = lg[rows, 0, n], loc[rows, 0, n], sc[rows, 0, n]
        pi = lg.softmax(-1)
        mean = (pi[..., None] * loc).sum(-2)
        print(f"k {k:2d}: weights {pi.mean(0).numpy().round(2)} | means x {loc[..., 0].mean(0).numpy().round(3)} "
              f"y {loc[..., 1].mean(0).numpy().round(3)} | stds x {sc[..., 0].median(0).values.numpy().round(3)} "
              f"y {sc[..., 1].median(0).values.numpy().round(3)} | |need - mean| median x "
              f"{(need - mean)[:, 0].abs().median():.3f} y {(need - mean)[:, 1].abs().median():.3f}")
    if args.gradcheck:
        params = list(m.prior.parameters())
        some = refit.open_loop_anchors(runs)[::7][:128]

        def loss():
            return refit.open_loop_nll(m, runs, some, min(H, 10), samples=8, generator=torch.Generator().manual_seed(5))
        l0 = loss()
        g = torch.autograd.grad(l0, params)
        norm = torch.sqrt(sum((x ** 2).sum() for x in g))
        for eps in (1e-4, 1e-3, 1e-2):
            with torch.no_grad():
                for q_, x in zip(params, g):
                    q_ -= eps * x / norm
                l1 = loss().item()
                for q_, x in zip(params, g):
                    q_ += eps * x / norm
            print(f"gradcheck eps {eps:g}: nll {l0.item():.3f} -> {l1:.3f} (first order {l0.item() - eps * norm.item():.3f})")


if __name__ == "__main__":
    main()
