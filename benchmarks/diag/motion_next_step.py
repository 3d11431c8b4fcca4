"""How much weight a fitted motion prior puts on the true next position, teacher-forced on the held-out
windows of its fit (the last tenth of the runs), per hidden step: all steps, steps where the object
moves (> 0.05) and where it stands still. The runs are fit_motion.py's --runs cache.

    python benchmarks/diag/motion_next_step.py outputs/motion/maze_step5w035.pt outputs/motion/maze_runs_what035.pt
    python benchmarks/diag/motion_next_step.py FILE RUNS --hide 3 --min-length 10 --radius 0.05
"""
import argparse

import torch
from tensordict import TensorDict

from torchrl_swb import SWBWorldModel, keys
from torchrl_swb.refit import motion_windows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="a model file with a motion prior")
    p.add_argument("runs", help="the runs cache it was fitted on (benchmarks/diag/fit_motion.py --runs)")
    p.add_argument("--hide", type=int, default=5, help="seen steps before the hidden span (default 5)")
    p.add_argument("--min-length", type=int, default=12, help="windows of at least this many steps (default 12)")
    p.add_argument("--window", type=int, default=40)
    p.add_argument("--radius", type=float, default=0.1, help="'on the true next position' within this (default 0.1)")
    args = p.parse_args()
    torch.set_num_threads(1)
    motion = SWBWorldModel.load(args.model).branch_motion
    if motion is None:
        raise SystemExit(f"{args.model} has no motion prior")
    d = torch.load(args.runs, weights_only=True)
    runs = TensorDict(d, batch_size=d[keys.ID].shape)
    E = runs.batch_size[0]
    w = motion_windows(runs[E - E // 10:], args.window, bridge=0)
    keep = w[1].sum(1) >= args.min_length
    pos, ctx = w[0][keep], (w[2][keep] if len(w) > 2 else None)
    W = pos.shape[0]
    print(f"{W} windows of >= {args.min_length} steps, hidden after {args.hide}")
    state = torch.zeros(W, *motion.state_shape)
    on = torch.ones(W, dtype=torch.bool)
    with torch.no_grad():
        for t in range(args.min_length):
            if t >= args.hide:
                log_pi, loc, _ = motion.next_position(state, position=pos[:, t - 1])
                right = ((loc - pos[:, t, None]).norm(dim=-1) < args.radius).float()
                moved = (pos[:, t] - pos[:, t - 1]).norm(dim=-1) > 0.05
                weight = (log_pi.exp() * right).sum(-1)
                print(f"hidden step {t - args.hide + 1}: weight on the true next position {weight.mean():.3f}; "
                      f"moving {weight[moved].mean():.3f} ({int(moved.sum())}), still {weight[~moved].mean():.3f}")
            state = motion.update(pos[:, t], torch.full((W,), t < args.hide), state,
                                  was_visible=torch.full((W,), 0 < t <= args.hide), was_hidden=torch.full((W,), t > args.hide),
                                  active=on, context=None if ctx is None else ctx[:, t])


if __name__ == "__main__":
    main()
