"""Ablation table of file-slot matching and inference (the seed's appendix table A.1).

    python benchmarks/ablation.py            # full: 30 held-out No-Spawn-2 episodes of 50 steps
    python benchmarks/ablation.py --quick    # 2 episodes of 12 steps (smoke run)

Rows (all K = 10 at test): SWB, SWB No-Match-Interaction (``match_interaction=False``: matching
without the interaction summary) and SWB No-Glimpse (``use_glimpse=False``: files updated from
the matched slot), each trained by ``examples/pretrain.py`` with the same data, seed and
wall-clock budget (``+model.overrides.match_interaction=false`` / ``use_glimpse=false``).
Columns: tracking position / segment LL, MOT-A FP / Miss / Switch / Migrate / Ascend (per
episode), generation position / segment LL (observe ``--condition`` steps, roll out the rest).
The seed's values are written beside ours. Writes benchmarks/results/ablation.json.
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _belief import (  # noqa: E402
    episodes_for,
    evaluate_row,
    load_swb,
    parser_with_models,
    settings,
    write,
)

ENV = "swb/BranchingSprites-NoSpawn2-v0"
COLUMNS = {"tracking": ("position_log_lik", "segment_log_lik", "num_false_positives", "num_misses", "num_switches",
                        "num_migrate", "num_ascend"),
           "generation": ("position_log_lik", "segment_log_lik")}
#: the seed's appendix table (trained with K = 10 on its data; its image and episode sizes)
SEED_TABLE = {
    "SWB": [-53.28, 16553, 3.24, 0.27, 0.07, 0.00, 0.01, -184.1, 15797],
    "SWB No-Match-Interaction": [-83.92, 13481, 6.01, 17.3, 0.81, 0.78, 0.83, -194.0, 7662],
    "SWB No-Glimpse": [-54.26, 16416, 1.30, 1.06, 0.26, 0.20, 0.35, -192.3, 15716],
}


def main() -> None:
    parser = parser_with_models(__doc__, episodes=30, steps=50, out="ablation.json", gswm=False)
    parser.add_argument("--no-match-interaction", default=None, help="default: checkpoints/ablation_no_match_interaction.pt")
    parser.add_argument("--no-glimpse", default=None, help="default: checkpoints/ablation_no_glimpse.pt")
    parser.add_argument("--condition", type=int, default=10)
    args = parser.parse_args()
    K = 10
    if args.quick:
        args.episodes, args.steps, args.condition, K = 2, 12, 4, 3
    swb = load_swb(args.swb)
    size = None if swb is None else swb.config.image_size
    rows = [("SWB", swb),
            ("SWB No-Match-Interaction", load_swb(args.no_match_interaction, "ablation_no_match_interaction", image_size=size)),
            ("SWB No-Glimpse", load_swb(args.no_glimpse, "ablation_no_glimpse", image_size=size))]
    missing = [label for label, m in rows if m is None]
    rows = [(label, m) for label, m in rows if m is not None]
    if not rows or rows[0][0] != "SWB":
        raise SystemExit("no SWB model: pass --swb PATH")
    for label, m in rows[1:]:
        flag = "match_interaction" if "Match" in label else "use_glimpse"
        if getattr(m.config, flag):
            raise ValueError(f"the {label} checkpoint has {flag}=True")
    episodes = episodes_for(ENV, args.episodes, args.steps, rows[0][1].config.image_size)
    result = {"env": ENV, "settings": settings(args, K=K, condition_steps=args.condition), "missing_rows": missing,
              "columns": [f"{mode}/{c}" for mode, cols in COLUMNS.items() for c in cols], "rows": {}, "seed": SEED_TABLE}
    for label, model in rows:
        row = {}
        for mode, gen in (("tracking", None), ("generation", args.condition)):
            r = evaluate_row(model, episodes, num_particles=K, generate_from=gen)
            row.update({f"{mode}/{c}": r.get(c) for c in COLUMNS[mode]})
            row.update({f"{mode}/{c}_se": r.get(c + "_se") for c in COLUMNS[mode]})
        result["rows"][label] = row
        print(f"{label:26s}: " + ", ".join(f"{c.split('/')[-1]} {row[c]:.2f}" for c in result["columns"]))
    if missing:
        print(f"rows without a checkpoint (not run): {missing}")
    write(result, args.out)


if __name__ == "__main__":
    torch.set_num_threads(int(__import__("os").environ.get("SWB_THREADS", "2")))
    main()
