"""Position and segment log-likelihood over time, tracking and generation (the seed's Fig. 3).

    python benchmarks/tracking.py                      # full: 50 held-out No-Spawn-2 episodes of 50 steps
    python benchmarks/tracking.py --quick              # 3 episodes of 12 steps (smoke run)
    python benchmarks/tracking.py --gswm checkpoints/gswm_like.pt --aesmc checkpoints/aesmc_sprites.pt

Rows: SWB with K = 10, 3, 1 (one checkpoint, K at test), the GSWM-like model (K = 1, files
deleted when invisible) and AESMC (K = 10, positions from its probe), each where a checkpoint is
found. Tracking filters every step; generation observes the first ``--condition`` steps (both
sprites of No-Spawn-2 are visible for the first 15 at least, as the seed requires for GSWM) and
rolls every particle forward once (K roll-outs per episode, so rows with the same K draw the
same number of samples for the KDE). Metrics: :func:`torchrl_swb.evaluate.belief_metrics` (KDE bandwidths
0.05 for positions and 0.1 per pixel for segments, the same for every model).

Writes benchmarks/results/tracking.json and tracking.png.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _belief import (  # noqa: E402
    episodes_for,
    evaluate_row,
    load_aesmc,
    load_swb,
    parser_with_models,
    pyplot,
    save_figure,
    settings,
    write,
)

ENV = "swb/BranchingSprites-NoSpawn2-v0"


def load_rows(args) -> list[tuple[str, object, int]]:
    rows = []
    swb = load_swb(args.swb)
    if swb is not None:
        rows += [(f"SWB K={k}", swb, k) for k in args.ks]
    gswm = load_swb(args.gswm, "gswm_like_sprites", image_size=None if swb is None else swb.config.image_size)
    if gswm is not None:
        if gswm.config.object_permanence:
            raise ValueError(f"--gswm must be a model with object_permanence=False, got {args.gswm}")
        rows.append(("GSWM-like", gswm, 1))
    aesmc = load_aesmc(args.aesmc, image_size=None if swb is None else swb.config.image_size)
    if aesmc is not None:
        rows.append(("AESMC K=10", aesmc, 10))
    if not rows:
        raise SystemExit("no model found: pass --swb PATH (or ship checkpoints/branching_sprites.pt)")
    return rows


def plot(result: dict, path: Path) -> None:
    plt = pyplot()

    metrics = [("position_log_lik", "position log-likelihood")]
    if any("segment_log_lik" in r["tracking"] for r in result["rows"].values()):
        metrics.append(("segment_log_lik", "segment log-likelihood"))
    fig, axes = plt.subplots(len(metrics), 2, figsize=(10, 3.4 * len(metrics)), squeeze=False)
    t0 = result["settings"]["condition_steps"]
    for i, (key, name) in enumerate(metrics):
        for j, mode in enumerate(("tracking", "generation")):
            ax = axes[i, j]
            for label, row in result["rows"].items():
                if key + "_per_step" not in row[mode]:
                    continue
                y = np.array(row[mode][key + "_per_step"], dtype=float)
                se = np.array(row[mode][key + "_per_step_se"], dtype=float)
                x = np.arange(len(y))
                ax.plot(x, y, label=label)
                ax.fill_between(x, y - se, y + se, alpha=0.2)
            if mode == "generation":
                ax.axvline(t0 - 0.5, color="k", lw=0.8, ls="--")
            ax.set_title(f"{mode}: {name}")
            ax.set_xlabel("step")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    save_figure(fig, path)


def main() -> None:
    parser = parser_with_models(__doc__, episodes=50, steps=50, out="tracking.json")
    parser.add_argument("--aesmc", default=None, help="AESMC checkpoint, its probe in NAME_probe.pt beside it "
                        "(default: checkpoints/aesmc_sprites.pt if present)")
    parser.add_argument("--ks", type=int, nargs="+", default=[10, 3, 1])
    parser.add_argument("--condition", type=int, default=10, help="observed steps before generation")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.steps, args.condition, args.ks = 3, 12, 4, [3, 1]
    rows = load_rows(args)
    S = rows[0][1].config.image_size
    episodes = episodes_for(ENV, args.episodes, args.steps, S)
    result = {"env": ENV, "settings": settings(args, condition_steps=args.condition), "rows": {}}
    for label, model, K in rows:
        row = {"K": K}
        for mode, gen in (("tracking", None), ("generation", args.condition)):
            row[mode] = evaluate_row(model, episodes, num_particles=K, generate_from=gen)
            r = row[mode]
            print(f"{label:12s} {mode:10s}: position LL {r['position_log_lik']:8.2f} "
                  f"(visible {r['position_log_lik_visible']:7.2f}, invisible {r['position_log_lik_invisible']:7.2f})"
                  + (f", segment LL {r['segment_log_lik']:9.1f}" if "segment_log_lik" in r else "")
                  + f"  [{r['seconds']} s]")
        result["rows"][label] = row
    out = write(result, args.out)
    plot(result, out.with_suffix(".png"))


if __name__ == "__main__":
    torch.set_num_threads(int(__import__("os").environ.get("SWB_THREADS", "2")))
    main()
