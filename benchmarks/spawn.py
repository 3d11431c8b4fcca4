"""Spawned-id count error on Spawn-4 for a model trained on two sprites, and generalisation to
more files and particles (the seed's Fig. 6 and its generalisation table).

    python benchmarks/spawn.py            # full: 30 held-out Spawn-4 episodes of 50 steps
    python benchmarks/spawn.py --quick    # 2 episodes of 12 steps (smoke run)

Rows: SWB K=10 N=4 (the training sizes), K=10 N=8, K=20 N=8, K=30 N=8 (N and K changed at
test only: the same weights), and GSWM-like (K=1, N=8) when its checkpoint exists. Figures:
the id count error per step (ids a particle's lineage has handed out, weighted by the
particle weights, minus the sprites that have appeared; :func:`torchrl_swb.metrics.id_count_error`),
and the position / segment log-likelihood of the table. Writes benchmarks/results/spawn.json
and spawn.png.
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
    load_swb,
    parser_with_models,
    pyplot,
    save_figure,
    settings,
    write,
)

ENV = "swb/BranchingSprites-Spawn4-v0"


def plot(result: dict, path: Path) -> None:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for label, row in result["rows"].items():
        y = np.array(row["id_count_error_per_step"], dtype=float)
        se = np.array(row["id_count_error_per_step_se"], dtype=float)
        x = np.arange(len(y))
        ax.plot(x, y, label=label)
        ax.fill_between(x, y - se, y + se, alpha=0.2)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("step")
    ax.set_ylabel("spawned ids - true objects")
    ax.set_title("Spawn-4, model trained on two sprites")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def main() -> None:
    parser = parser_with_models(__doc__, episodes=30, steps=50, out="spawn.json")
    args = parser.parse_args()
    settings_rows = [(10, 4), (10, 8), (20, 8), (30, 8)]
    if args.quick:
        args.episodes, args.steps, settings_rows = 2, 12, [(3, 4), (3, 8)]
    swb = load_swb(args.swb)
    if swb is None:
        raise SystemExit("no SWB model: pass --swb PATH")
    rows = [(f"SWB K={k} N={n}", swb, k, n) for k, n in settings_rows]
    gswm = load_swb(args.gswm, "gswm_like_sprites", image_size=None if swb is None else swb.config.image_size)
    if gswm is not None:
        rows.append(("GSWM-like N=8", gswm, 1, 8))
    episodes = episodes_for(ENV, args.episodes, args.steps, swb.config.image_size)
    result = {"env": ENV, "settings": settings(args, trained_num_files=swb.config.num_files), "rows": {}}
    for label, model, K, N in rows:
        r = evaluate_row(model, episodes, num_particles=K, num_files=N)
        keep = ("id_count_error_per_step", "id_count_error_per_step_se", "id_count_error", "id_count_error_se",
                "id_count_error_final", "position_log_lik", "position_log_lik_se", "segment_log_lik",
                "segment_log_lik_se", "seconds")
        result["rows"][label] = {"K": K, "N": N} | {k: r[k] for k in keep if k in r}
        print(f"{label:16s}: id count error mean {r['id_count_error']:+.2f}, final {r['id_count_error_final']:+.2f}; "
              f"position LL {r['position_log_lik']:.2f}, segment LL {r.get('segment_log_lik', float('nan')):.1f}  [{r['seconds']} s]")
    out = write(result, args.out)
    plot(result, out.with_suffix(".png"))


if __name__ == "__main__":
    torch.set_num_threads(int(__import__("os").environ.get("SWB_THREADS", "2")))
    main()
