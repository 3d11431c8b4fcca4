"""Give a model a branch motion prior and fit it (torchrl_swb.refit.fit_branch_motion), then save.

    python benchmarks/diag/fit_motion.py branching_sprites_clock --out outputs/motion/b4.pt
    python benchmarks/diag/fit_motion.py branching_sprites_clock --out /tmp/m.pt --episodes 4 --iterations 5   # a smoke run
    python benchmarks/diag/fit_motion.py maze --data data/maze_train --kind step --branches 5 --context 16 \
        --context-size 0.35 --what --bridge 0 --window 40 --iterations 6000 \
        --runs outputs/motion/maze_runs_what035.pt --out outputs/motion/maze_step.pt

The model's other weights are kept; its filter settings too, but for the hand-set imagination
switches (``imagination_velocity_std``, ``velocity_smoothing``), which are switched off: the prior
imagines hidden files. ``--runs FILE`` keeps the one-particle filter runs the fit reads (written
if missing), so several fits share them. Prints the fit's report.
"""
import dataclasses
import json
from pathlib import Path

import torch
from tensordict import TensorDict

from common import add_model_arg, load_model, make_parser
from torchrl_swb import keys
from torchrl_swb.data import load_dataset, previous_actions
from torchrl_swb.refit import MOTION_CONTEXT, collect_file_runs, fit_branch_motion, with_branch_motion

FIELDS = (keys.ID, keys.VISIBLE, keys.POSITION)


def smooth_runs(runs: TensorDict, half: int) -> TensorDict:
    """Centred moving average of each file's visible positions over +- ``half`` steps of its own
    visible stretch (the one-particle filter's positions are sampled: their step noise would become
    the prior's), x differences taken on the circle [-1, 1)."""
    pos, vis, ids = runs[keys.POSITION], runs[keys.VISIBLE], runs[keys.ID]  # [E, T, N, 2], [E, T, N]
    T = pos.shape[1]
    total, count = torch.zeros_like(pos), torch.zeros(pos.shape[:-1], dtype=pos.dtype)
    for o in range(-half, half + 1):
        lo, hi = max(0, -o), min(T, T - o)  # t in [lo, hi): t + o in range
        same = vis[:, lo + o:hi + o] & vis[:, lo:hi] & (ids[:, lo + o:hi + o] == ids[:, lo:hi]) & (ids[:, lo:hi] > 0)
        d = pos[:, lo + o:hi + o] - pos[:, lo:hi]
        d[..., 0] = torch.remainder(d[..., 0] + 1.0, 2.0) - 1.0
        total[:, lo:hi] += d * same.unsqueeze(-1)
        count[:, lo:hi] += same
    smoothed = pos + total / count.clamp_min(1).unsqueeze(-1)
    smoothed[..., 0] = torch.remainder(smoothed[..., 0] + 1.0, 2.0) - 1.0
    out = runs.clone()
    out[keys.POSITION] = torch.where((count > 0).unsqueeze(-1), smoothed, pos)
    return out


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p, default="branching_sprites_clock")
    p.add_argument("--out", required=True, help="where the model with its motion prior is written")
    p.add_argument("--data", default="data/nospawn2_train", help="recorded training episodes")
    p.add_argument("--runs", default=None, help="cache of the one-particle filter runs (read if present, else written)")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--branches", type=int, default=4)
    p.add_argument("--hidden-dim", type=int, default=64)
    p.add_argument("--window", type=int, default=30)
    p.add_argument("--bridge", type=int, default=3)
    p.add_argument("--outlier", type=float, default=0.05)
    p.add_argument("--kind", choices=("phase", "step"), default="phase",
                   help="phase: one branch per hidden phase (BranchMotion); step: a mixture at every step (StepMotion)")
    p.add_argument("--context", type=int, default=0, help="step only: the background crop's side in pixels (0: none)")
    p.add_argument("--context-size", type=float, default=0.5, help="the crop's side as a fraction of the image")
    p.add_argument("--what", action="store_true", help="step only: the motion also reads the file's what")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--smooth", type=int, default=0,
                   help="> 0: each visible position of the runs replaced by the mean over +- this many steps of the "
                        "same file's visible stretch (x on the world's circle), before the fit")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    base = load_model(args.model)
    fc = dataclasses.replace(base.filter_config, imagination_velocity_std=(0.0, 0.0), velocity_smoothing=0.0)
    model = with_branch_motion(base, args.branches, args.hidden_dim, kind=args.kind, context=args.context,
                               context_size=args.context_size, what=args.what)
    model.filter_config = fc
    cache = None if args.runs is None else Path(args.runs)
    if cache is not None and cache.is_file():
        d = torch.load(cache, weights_only=True)
        runs = TensorDict(d, batch_size=d[keys.ID].shape)[: args.episodes]
    else:
        data = load_dataset(args.data)
        px = torch.as_tensor(data["pixels"][: args.episodes])
        actions = None
        if base.config.num_actions > 0:  # the filter reads a_{t-1} with x_t
            actions = previous_actions(torch.as_tensor(data["action"][: args.episodes]))
        # the model as it was filters; a context prior's runs keep its crops
        runs = collect_file_runs(base, px, actions, generator=torch.Generator().manual_seed(0),
                                 motion=model.branch_motion)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            torch.save({k: runs[k] for k in FIELDS + ((MOTION_CONTEXT,) if model.branch_motion.reads_context else ())}, cache)
    if args.smooth > 0:
        runs = smooth_runs(runs, args.smooth)
    report = fit_branch_motion(model, None, runs=runs, iterations=args.iterations, window=args.window,
                               bridge=args.bridge, outlier=args.outlier)
    print(json.dumps(report))
    print("wrote", model.save(Path(args.out)))


if __name__ == "__main__":
    main()
