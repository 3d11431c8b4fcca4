"""The world model's quick tracking bar on held-out Branching Sprites No-Spawn-2 episodes.

    python benchmarks/tracking_quick.py                         # the shipped checkpoint
    python benchmarks/tracking_quick.py --checkpoint outputs/pretrain/model.pt
    python benchmarks/tracking_quick.py --quick                 # 4 short episodes (smoke run)
    python benchmarks/tracking_quick.py --world maze            # checkpoints/maze.pt on swb/Maze-v0
    python benchmarks/tracking_quick.py --world foodchase       # checkpoints/foodchase.pt on swb/FoodChase3D-v0

The same figures for the other worlds (``--world``) use their shipped checkpoint and env (random
actions, fed to the model's action input) and write ``tracking_quick_<world>.json``; the bars
were set for Branching Sprites and are printed beside them only as a reference.

50 episodes of 50 steps from seeds 10000-10049 (never used by recordings), K = 10 and K = 1,
N = 4, eval mode (plain resampling). Figures (torchrl_swb/tracking.py), each weighted by the
particle weights, with the bars of the world-model issue: visible position error < 0.08,
re-attachment >= 0.8, false files <= 0.1 per step, imagination >= 0.6 and higher at K = 10 than 1.
Writes benchmarks/results/tracking_quick.json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torchrl_swb.evaluate import HELDOUT_SEED, heldout_episodes, tracking_figures
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.tracking import QUALITY_BARS, meets_quality_bar

RESULTS = Path(__file__).resolve().parent / "results"
ENV = "swb/BranchingSprites-NoSpawn2-v0"
#: --world -> (env id, shipped checkpoint name, results file)
WORLDS = {"sprites": (ENV, "branching_sprites", "tracking_quick.json"),
          "maze": ("swb/Maze-v0", "maze", "tracking_quick_maze.json"),
          "foodchase": ("swb/FoodChase3D-v0", "foodchase", "tracking_quick_foodchase.json")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", choices=sorted(WORLDS), default="sprites")
    parser.add_argument("--checkpoint", default=None, help="a model file (default: the world's shipped checkpoint)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None, help="default: benchmarks/results/<the world's results file>")
    args = parser.parse_args()
    env_id, name, results_file = WORLDS[args.world]
    args.out = args.out or str(RESULTS / results_file)
    if args.quick:
        args.episodes, args.steps = 4, 12
    model = SWBWorldModel.load(args.checkpoint) if args.checkpoint else SWBWorldModel.from_pretrained(name)
    S = model.config.image_size
    episodes = heldout_episodes(env_id, num_episodes=args.episodes, steps=args.steps, image_size=S)
    results = {"env": env_id, "episodes": args.episodes, "steps": args.steps, "seeds": [HELDOUT_SEED, HELDOUT_SEED + args.episodes - 1],
               "checkpoint": args.checkpoint or name, "num_files": model.config.num_files,
               "bars": {k: list(v) for k, v in QUALITY_BARS.items()}, "by_K": {}}
    for K in (10, 1):
        t0 = time.time()
        fig = tracking_figures(model, episodes, num_particles=K)
        fig["seconds"] = round(time.time() - t0, 1)
        fig["meets_bar"] = meets_quality_bar(fig)
        results["by_K"][str(K)] = fig
        print(f"K={K:2d}: " + ", ".join(f"{k} {fig[k]:.3f}" for k in QUALITY_BARS) + f"  ({fig['seconds']} s)")
    k10, k1 = results["by_K"]["10"], results["by_K"]["1"]
    results["imagination_K10_gt_K1"] = bool(k10["imagination_hit_rate"] > k1["imagination_hit_rate"])
    print(f"imagination K=10 > K=1: {results['imagination_K10_gt_K1']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2, default=float))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    torch.set_num_threads(2)
    main()
