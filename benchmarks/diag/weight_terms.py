"""The log-weight terms of the first filter steps of a run's training state, summed per particle.

Two episodes of the dataset, K = 4, 8 steps (training mode): visible files, log-likelihood, the file
terms (obj, vis, match) and the background's log p - log q; at step 1 the file with the most
negative obj term. Found the background transition's -1.45e6 .. -7.5e10 nats on Food Chase.

    python benchmarks/diag/weight_terms.py outputs/fc_space data/foodchase_train
    python benchmarks/diag/weight_terms.py outputs/fc_space data/foodchase_train --set visibility_from_match=true
    python benchmarks/diag/weight_terms.py foodchase DATA --steps 4   # the shipped model, a smoke run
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
    p.add_argument("--steps", type=int, default=8, help="filter steps (default 8)")
    p.add_argument("--particles", type=int, default=4, help="K (default 4)")
    args = p.parse_args()
    torch.set_num_threads(1)
    m, _ = load_training_state(args.run)
    apply_filter_args(m, args)
    m.train()
    cfg = m.config
    ds = load_dataset(args.data)[-args.episodes:]
    E, T = ds.shape[0], args.steps
    px, prev = ds["pixels"][:, :T], previous_actions(ds, T)
    b = m.init_belief([E], args.particles); g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for t in range(T):
            b, o = m.filter_step(b, px[:, t], prev[:, t] if cfg.num_actions else None, generator=g)
            vis = b["files", "visible"]
            ro = o.log_ratio_obj
            print(t, f"vis {vis.float().sum(-1).mean():.2f} ll {o.log_likelihood.mean():.0f} obj {ro.sum(-1).mean():.0f} (min file {ro.min():.0f}) "
                  f"vis {o.log_ratio_vis.sum(-1).mean():.1f} match {o.log_ratio_match.sum(-1).mean():.1f} bg {o.log_ratio_background.mean():.1f}")
            if t == 1:
                i = ro.argmin()
                f = b["files"].reshape(-1)[i]
                print("   worst file:", {k2: v.float().numpy().round(3).tolist() for k2, v in f.items()
                                         if k2 in ("id", "visible", "position", "scale", "depth", "velocity")})


if __name__ == "__main__":
    main()
