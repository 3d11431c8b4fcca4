"""MOT-A error components against K at test and the GSWM-like model (the seed's Fig. 5).

    python benchmarks/mot.py              # full: 30 held-out No-Spawn-2 episodes of 100 steps
    python benchmarks/mot.py --quick      # 2 episodes of 12 steps (smoke run)

Counts per episode (py-motmetrics per particle lineage, averaged with the final particle
weights: :func:`torchrl_swb.metrics.mot_components`), summed over the episode's steps, then
averaged over episodes, and normalised by SWB K_test = 1 as in the seed's figure (a ratio is
NaN where K = 1 counts 0). Writes benchmarks/results/mot.json and mot.png.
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

ENV = "swb/BranchingSprites-NoSpawn2-v0"
COMPONENTS = {"num_false_positives": "FP", "num_misses": "Miss", "num_switches": "Switch",
              "num_migrate": "Migrate", "num_ascend": "Ascend"}


def plot(result: dict, path: Path) -> None:
    plt = pyplot()

    labels = list(result["rows"])
    fig, ax = plt.subplots(figsize=(9, 3.6))
    width = 0.8 / len(labels)
    for i, label in enumerate(labels):
        ratios = [result["rows"][label]["normalised"].get(c) for c in COMPONENTS]
        ratios = [np.nan if r is None else r for r in ratios]
        x = np.arange(len(COMPONENTS)) + i * width
        ax.bar(x, ratios, width, label=label)
        if label.endswith("K=1"):
            for xi, c in zip(x, COMPONENTS):
                ax.text(xi, 1.02, f"{result['rows'][label]['counts'][c]:.1f}", ha="center", fontsize=7)
    ax.set_xticks(np.arange(len(COMPONENTS)) + 0.4 - width / 2, list(COMPONENTS.values()))
    ax.set_ylabel("count / count of SWB K=1")
    ax.set_title(f"MOT-A errors, {result['settings']['episodes']} episodes of {result['settings']['steps']} steps")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    save_figure(fig, path)


def main() -> None:
    parser = parser_with_models(__doc__, episodes=30, steps=100, out="mot.json")
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 3, 10])
    parser.add_argument("--invisibility-counter", action="store_true",
                        help="test time: free the longest-hidden file when every file is taken (FilterConfig.invisibility_counter)")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.steps, args.ks = 2, 12, [1, 3]
    if 1 not in args.ks:
        raise SystemExit("--ks must include 1 (the normalisation)")
    swb = load_swb(args.swb)
    if swb is None:
        raise SystemExit("no SWB model: pass --swb PATH")
    if args.invisibility_counter:
        swb.filter_config = swb.filter_config.replace(invisibility_counter=True)
    rows = [(f"SWB K={k}", swb, k) for k in sorted(args.ks)]
    gswm = load_swb(args.gswm, "gswm_like_sprites", image_size=None if swb is None else swb.config.image_size)
    if gswm is not None:
        rows.append(("GSWM-like", gswm, 1))
    episodes = episodes_for(ENV, args.episodes, args.steps, swb.config.image_size, segments=False)
    result = {"env": ENV, "settings": settings(args, invisibility_counter=args.invisibility_counter), "rows": {}}
    for label, model, K in rows:
        r = evaluate_row(model, episodes, num_particles=K)
        counts = {c: r[c] for c in COMPONENTS} | {"mota": r["mota"], "num_objects": r["num_objects"]}
        result["rows"][label] = {"K": K, "counts": counts, "se": {c: r[c + "_se"] for c in COMPONENTS},
                                 "seconds": r["seconds"]}
        print(f"{label:12s}: " + ", ".join(f"{n} {counts[c]:.2f}" for c, n in COMPONENTS.items())
              + f", MOTA {counts['mota']:.3f}  [{r['seconds']} s]")
    base = result["rows"]["SWB K=1"]["counts"]
    for row in result["rows"].values():
        row["normalised"] = {c: (row["counts"][c] / base[c] if base[c] > 0 else None) for c in COMPONENTS}
    out = write(result, args.out)
    plot(result, out.with_suffix(".png"))


if __name__ == "__main__":
    torch.set_num_threads(int(__import__("os").environ.get("SWB_THREADS", "2")))
    main()
