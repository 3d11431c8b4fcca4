"""The object term log p - log q of visible files split by z^obj part (depth, scale, velocity, what, dynamics).

Two episodes of the dataset, K = 4, 4 steps (training mode), summed over the visible files. Found the
velocity part's ~1e5 nats on Food Chase with the velocity prior's init std 0.01.

    python benchmarks/diag/obj_terms.py outputs/fc_space data/foodchase_train
    python benchmarks/diag/obj_terms.py foodchase data/foodchase_train --steps 2   # the shipped model
"""
import torch

from torchrl_swb.data import load_dataset

from common import add_filter_args, apply_filter_args, load_training_state, make_parser, previous_actions


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("run", help="a run folder (RUN/train_state.pt), a train_state.pt, a model file or a shipped name")
    p.add_argument("data", nargs="?", default="data/foodchase_train", help="a recorded dataset (default data/foodchase_train)")
    add_filter_args(p)
    p.add_argument("--episodes", type=int, default=2, help="the dataset's last episodes (default 2)")
    p.add_argument("--steps", type=int, default=4, help="filter steps (default 4)")
    p.add_argument("--particles", type=int, default=4, help="K (default 4)")
    args = p.parse_args()
    torch.set_num_threads(1)
    m, _ = load_training_state(args.run)
    apply_filter_args(m, args)
    m.train()
    cfg = m.config
    # capture the prior, the posterior and the sample of each step's file draw (the filter's sample stage)
    cap = {}
    sample = m.belief_filter().sample
    draw = sample.draw

    def captured(prior, posterior, *a, **k):
        out = draw(prior, posterior, *a, **k); cap["p"], cap["q"], cap["s"] = prior, posterior, out
        return out

    sample.draw = captured
    ds = load_dataset(args.data)[-args.episodes:]
    E, T = ds.shape[0], args.steps
    px, prev = ds["pixels"][:, :T], previous_actions(ds, T)
    b = m.init_belief([E], args.particles); g = torch.Generator().manual_seed(0)
    names = ["depth"] + ["scale"] * 2 + ["velocity"] * 2 + ["what"] * cfg.what_dim + ["dyn"] * cfg.dynamics_dim
    W = slice(5, 5 + cfg.what_dim)
    with torch.no_grad():
        for t in range(T):
            b, o = m.filter_step(b, px[:, t], prev[:, t] if cfg.num_actions else None, generator=g)
            p, q, s = cap["p"], cap["q"], cap["s"]
            z = s.z_obj
            lp = torch.distributions.Normal(p.loc, p.scale).log_prob(z)
            lq = torch.distributions.Normal(q.loc, q.scale).log_prob(z)
            vis = s.visible.unsqueeze(-1).float()
            d = ((lp - lq) * vis).sum((0, 1, 2))  # per dim, over visible files
            groups = {}
            for n, v in zip(names, d.tolist()): groups[n] = groups.get(n, 0) + v
            print(t, {k: round(v) for k, v in groups.items()}, "prior what std med", p.scale[..., W].median().item(),
                  "|q what loc| med", q.loc[..., W].abs().median().item(), "|p what loc - q| max",
                  (p.loc - q.loc)[..., W].abs().max().item())


if __name__ == "__main__":
    main()
