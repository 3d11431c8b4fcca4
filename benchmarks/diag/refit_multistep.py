"""Refit a checkpoint's prior head with the open-loop (multi-step) term of
:func:`torchrl_swb.refit.refit_prior` (``horizon`` > 0) on training episodes of a recorded dataset,
and save the model under a new name (the checkpoint itself is not touched).

The ``--set`` changes are made to the model's FilterConfig first: the refit rolls the prior
under that filter (e.g. the hand-set imagination off), and the saved model keeps them.

    python benchmarks/diag/refit_multistep.py checkpoints/branching_sprites_colour.pt --out outputs/imag/h15.pt \\
        --set imagination_velocity_std=0 --set velocity_smoothing=0 --horizon 15
    python benchmarks/diag/refit_multistep.py checkpoints/branching_sprites_colour.pt --out /tmp/x.pt \\
        --episodes 4 --iterations 3 --horizon 3      # a smoke run
"""
import json
import time
from pathlib import Path

import torch

from torchrl_swb.data import load_dataset
from torchrl_swb.refit import refit_prior

from common import add_filter_args, add_model_arg, apply_filter_args, load_model, make_parser


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p)
    add_filter_args(p)
    p.add_argument("--out", required=True, help="where the refit model is written (a new file)")
    p.add_argument("--data", default="data/nospawn2_train", help="recorded training episodes (default No-Spawn-2's)")
    p.add_argument("--episodes", type=int, default=300, help="training episodes used (default 300, the yaml's)")
    p.add_argument("--iterations", type=int, default=500, help="Adam steps (default 500)")
    p.add_argument("--horizon", type=int, default=15, help="open-loop steps H (0: the one-step refit alone)")
    p.add_argument("--weight", type=float, default=1.0, help="weight of the open-loop term (default 1)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    p.add_argument("--anchors", type=int, default=64, help="open-loop anchors per step (default 64)")
    p.add_argument("--samples", type=int, default=8, help="open-loop rollouts per anchor (default 8)")
    p.add_argument("--score", default="step", choices=("step", "path", "kernel"), help="open-loop score (default step)")
    p.add_argument("--outlier", type=float, default=0.0, help="open-loop outlier floor eps (default 0)")
    p.add_argument("--detach", action="store_true", help="no gradient through the rollout (a per-step fit at imagined states)")
    p.add_argument("--noise", type=float, default=1.0, help="rollout noise scale (default 1: the filter's draws)")
    p.add_argument("--branch", default="prior", choices=("prior", "target"), help="rollout component choice")
    p.add_argument("--kernel", type=float, default=0.1, help="kernel width tau of --score kernel (default 0.1)")
    p.add_argument("--seed", type=int, default=0, help="refit seed (default 0)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    if out.exists():
        raise SystemExit(f"{out} exists: choose a new file")
    m = load_model(args.model)
    changes = apply_filter_args(m, args)
    data = load_dataset(args.data)
    E = min(args.episodes, data.batch_size[0])
    if m.config.num_actions > 0:
        raise SystemExit("a model with actions: use examples/pretrain.py's refit (it feeds a_{t-1})")
    t0 = time.time()
    report = refit_prior(m, torch.as_tensor(data["pixels"][:E]), iterations=args.iterations, lr=args.lr,
                         seed=args.seed, horizon=args.horizon, horizon_weight=args.weight,
                         horizon_batch=args.anchors, horizon_samples=args.samples,
                         horizon_score=args.score, horizon_outlier=args.outlier,
                         horizon_through_rollout=not args.detach,
                         horizon_rollout_noise=args.noise, horizon_branch=args.branch,
                         horizon_kernel=args.kernel, progress=False)
    report.update(seconds=round(time.time() - t0, 1), changes=changes, args=vars(args))
    out.parent.mkdir(parents=True, exist_ok=True)
    m.save(out)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2, default=str))
    print(json.dumps({k: v for k, v in report.items() if k != "args"}, default=str))


if __name__ == "__main__":
    main()
