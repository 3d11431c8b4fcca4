"""Give a model a branch motion prior and fit it (torchrl_swb.refit.fit_branch_motion), then save.

    python benchmarks/diag/fit_motion.py branching_sprites_clock --out outputs/motion/b4.pt
    python benchmarks/diag/fit_motion.py branching_sprites_clock --out /tmp/m.pt --episodes 4 --iterations 5   # a smoke run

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
from torchrl_swb.data import load_dataset
from torchrl_swb.refit import collect_file_runs, fit_branch_motion, with_branch_motion

FIELDS = (keys.ID, keys.VISIBLE, keys.POSITION)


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
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    base = load_model(args.model)
    fc = dataclasses.replace(base.filter_config, imagination_velocity_std=(0.0, 0.0), velocity_smoothing=0.0)
    model = with_branch_motion(base, args.branches, args.hidden_dim)
    model.filter_config = fc
    cache = None if args.runs is None else Path(args.runs)
    if cache is not None and cache.is_file():
        d = torch.load(cache, weights_only=True)
        runs = TensorDict(d, batch_size=d[keys.ID].shape)[: args.episodes]
    else:
        px = torch.as_tensor(load_dataset(args.data)["pixels"][: args.episodes])
        runs = collect_file_runs(base, px, generator=torch.Generator().manual_seed(0))
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            torch.save({k: runs[k] for k in FIELDS}, cache)
    report = fit_branch_motion(model, None, runs=runs, iterations=args.iterations, window=args.window,
                               bridge=args.bridge, outlier=args.outlier)
    print(json.dumps(report))
    print("wrote", model.save(Path(args.out)))


if __name__ == "__main__":
    main()
