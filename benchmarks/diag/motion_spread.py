"""How wide is a branch motion prior, and how near do its branch means come, k steps after hiding?

    python benchmarks/diag/motion_spread.py branching_sprites_motion --runs outputs/motion/runs1000_grey.pt

Reads one-particle filter runs (``benchmarks/diag/fit_motion.py --runs`` writes them), takes the
last ``--holdout`` episodes (the fit's held-out share), keeps the visible stretches of >= 20
steps, hides each after 3 seen steps and rolls the prior open-loop. Prints per k the median σ
(x, y) and how far the nearest branch mean lies from the filter's position.
"""
import torch
from tensordict import TensorDict

from common import add_model_arg, load_model, make_parser
from torchrl_swb import keys
from torchrl_swb.refit import motion_windows


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p, default="branching_sprites_motion")
    p.add_argument("--runs", required=True)
    p.add_argument("--holdout", type=int, default=100)
    args = p.parse_args()
    model = load_model(args.model)
    motion, wrap = model.branch_motion, model.filter_config.wrap_x
    if motion is None:
        raise SystemExit(f"{args.model} has no branch motion prior")
    d = torch.load(args.runs, weights_only=True)
    runs = TensorDict(d, batch_size=d[keys.ID].shape)[-args.holdout:]
    pos, alive = motion_windows(runs, 30, bridge=3, wrap_x=wrap)
    pos = pos[alive.sum(1) >= 20]
    W, B = len(pos), motion.branches
    on, off = torch.ones(W, dtype=torch.bool), torch.zeros(W, dtype=torch.bool)
    with torch.no_grad():
        state = torch.zeros(W, B, motion.state_dim)
        for t in range(4):  # seen at 0-2, hidden from 3
            state = motion.update(pos[:, t], torch.full((W,), t < 3), state, was_visible=torch.full((W,), t > 0),
                                  was_hidden=off, active=on, wrap_x=wrap)
        print(f"{W} windows; mean branch prior", [round(x, 3) for x in state[..., -1].softmax(-1).mean(0).tolist()])
        for k in range(1, 17):
            _, loc, scale = motion.next_position(state, wrap_x=wrap)
            if k in (1, 4, 8, 12, 16):
                err = loc - pos[:, 3 + k, None]
                if wrap:
                    err[..., 0] = torch.remainder(err[..., 0] + 1, 2) - 1
                best = err.norm(dim=-1).min(-1).values
                print(f"k {k:2d}: median sigma x {scale[..., 0].median():.3f} y {scale[..., 1].median():.3f}; nearest branch "
                      f"mean: median error {best.median():.3f}, within 0.15 on {(best < 0.15).float().mean():.2f}")
            state = motion.update(pos[:, 3 + k], ~on, state, was_visible=off, was_hidden=on, active=on, wrap_x=wrap)


if __name__ == "__main__":
    main()
