"""Visible files per particle along a dataset's last episodes, and each step's weight terms.

Loads a training state (or a model file), applies the FilterConfig changes of ``--set`` (e.g.
``--set visibility_from_match=true`` to see the visibility warm-up's view), filters the dataset's
last 4 episodes for 30 steps with K = 4 in eval mode and prints every 5 steps the visible files per
particle beside the ground truth's visible objects, then every 3 steps the likelihood, background,
object, visibility and match terms. Found on Food Chase: the background posterior that reads its
previous state drifted (likelihood +15.9k nats at step 3, -306k by step 27).

    python benchmarks/diag/visible_files.py outputs/fc7/train_state.pt data/foodchase_train
    python benchmarks/diag/visible_files.py outputs/fc7 data/foodchase_train --set visibility_from_match=true
    python benchmarks/diag/visible_files.py foodchase DATA --episodes 2 --steps 10   # the shipped model, a smoke run
"""
import torch

from torchrl_swb.data import load_dataset

from common import add_filter_args, apply_filter_args, load_training_state, make_parser, previous_actions


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("run", help="a run folder (RUN/train_state.pt), a train_state.pt, a model file or a shipped name")
    p.add_argument("data", nargs="?", default="data/foodchase_train", help="a recorded dataset (default data/foodchase_train)")
    add_filter_args(p)
    p.add_argument("--episodes", type=int, default=4, help="the dataset's last episodes (default 4)")
    p.add_argument("--steps", type=int, default=30, help="filter steps (default 30)")
    p.add_argument("--particles", type=int, default=4, help="K (default 4)")
    args = p.parse_args()
    torch.set_num_threads(1)
    m, state = load_training_state(args.run)
    apply_filter_args(m, args)
    m.eval()
    cfg = m.config
    print("iteration", state.get("iteration"))
    ds = load_dataset(args.data)[-args.episodes:]
    E, T, K = ds.shape[0], args.steps, args.particles
    px = ds["pixels"][:, :T]
    prev = previous_actions(ds, T) if cfg.num_actions else None
    for report in ("files", "terms"):
        b = m.init_belief([E], K); g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for t in range(T):
                b, o = m.filter_step(b, px[:, t], None if prev is None else prev[:, t], generator=g)
                if report == "files" and t % 5 == 4:
                    print(f"t={t} visible files/particle {b['files', 'visible'].float().sum(-1).mean():.2f}  "
                          f"gt visible {ds['gt_visible'][:, t].float().sum(-1).mean():.2f}  elbo_term {o.elbo_term.mean():.0f}")
                if report == "terms" and t % 3 == 0:
                    print(t, "ll %.0f bg %.0f obj %.0f vis %.0f match %.0f" % (
                        o.log_likelihood.mean(), o.log_ratio_background.mean(), o.log_ratio_obj.sum(-1).mean(),
                        o.log_ratio_vis.sum(-1).mean(), o.log_ratio_match.sum(-1).mean()))


if __name__ == "__main__":
    main()
