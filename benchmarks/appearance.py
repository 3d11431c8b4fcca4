"""Does the world model's belief know what colour each object is, visible and hidden?

    python benchmarks/appearance.py                              # every world, its shipped checkpoint
    python benchmarks/appearance.py --world maze                 # one world
    python benchmarks/appearance.py --world sprites --checkpoint outputs/pretrain/model.pt
    python benchmarks/appearance.py --quick --world sprites      # 2 episodes of 10 steps (smoke run)

For each world (``--world``: sprites = Branching Sprites No-Spawn-2, maze = Maze, foodchase = 3D
Food Chase; env ids and shipped checkpoints as ``benchmarks/tracking_quick.py``), held-out
episodes (seeds ``--seed`` .. ``--seed + episodes - 1``, never used by recordings; random actions,
fed to the model only when it has an action input) are filtered with K particles (eval mode).
Every file's colour is the alpha-weighted mean RGB of its decoded glimpse, snapped to the env's
``PALETTE`` by chromaticity (:mod:`torchrl_swb.appearance`). Figures, weighted by the particle
weights, with the same file <-> object matching as the tracking figures:

* visible colour match: visible objects whose matched file has their colour (bar >= 0.9);
* hidden colour match: hidden objects whose remembered file (the id last matched to them,
  followed through resampling) exists and has their *current* colour (bar >= 0.7);
* chance: the share of the most common colour among those object-steps (the best constant
  guess); last-seen: how often a hidden object still has the colour it had when last seen;
* frame oracle: the snapped mean colour of each visible object's own frame pixels (its
  ``gt_segments`` mask, overlaps left out) against ``gt_color`` — checks the snapping rule;
  ``frame_oracle_by_rule`` / ``by_rule`` score the other rules of ``snap_to_palette`` too.

Writes benchmarks/results/appearance.json (``--quick``: appearance_quick.json); a run of some
worlds keeps the other worlds' entries of the file.
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tracking_quick import WORLDS  # noqa: E402  world -> (env id, shipped checkpoint, tracking results file)

from torchrl_swb.appearance import BARS, RULES, colour_figures, meets_bar  # noqa: E402
from torchrl_swb.evaluate import HELDOUT_SEED, heldout_episodes  # noqa: E402
from torchrl_swb.model import SWBWorldModel  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
#: world -> the env module holding its PALETTE
PALETTE_MODULES = {"sprites": "torchrl_swb.envs.branching_sprites", "maze": "torchrl_swb.envs.maze",
                   "foodchase": "torchrl_swb.envs.foodchase3d"}
RULE = "chromaticity"
KEEP = ("visible_colour_match", "visible_colour_hits", "num_visible_object_steps", "visible_chance",
        "visible_colour_counts", "hidden_colour_match", "hidden_colour_hits", "num_hidden_object_steps",
        "hidden_chance", "hidden_colour_counts", "hidden_file_found", "hidden_colour_match_when_found",
        "hidden_last_seen_rate", "frame_colour_match", "num_frame_object_steps", "num_frame_skipped")


def run_world(world: str, args) -> dict:
    env_id, name, _ = WORLDS[world]
    t0 = time.time()
    model = SWBWorldModel.load(args.checkpoint) if args.checkpoint else SWBWorldModel.from_pretrained(name)
    palette = importlib.import_module(PALETTE_MODULES[world]).PALETTE
    episodes = heldout_episodes(env_id, num_episodes=args.episodes, steps=args.steps, seed=args.seed,
                                image_size=model.config.image_size, segments=True)  # closes its env
    fig = colour_figures(model, episodes, palette, num_particles=args.K, seed=0, rule=RULE,
                         other_rules=[r for r in RULES if r != RULE], progress=True, desc=world)
    by_rule = fig.pop("by_rule")
    return {"env": env_id, "checkpoint": args.checkpoint or name, "K": args.K, "num_files": model.config.num_files,
            "episodes": int(episodes.shape[0]), "steps": args.steps,
            "seeds": [args.seed, args.seed + args.episodes - 1], "rule": RULE,
            **{k: fig[k] for k in KEEP},
            "uniform_chance": 1.0 / len(palette),
            "frame_oracle_by_rule": {r: f["frame_colour_match"] for r, f in by_rule.items()},
            "by_rule": by_rule, "meets_bar": meets_bar(fig),
            "filter_seconds": fig["seconds"], "seconds": round(time.time() - t0, 1)}


def fmt(x: float) -> str:
    return "  nan" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def print_table(results: dict) -> None:
    bars = "  ".join(f"{k.split('_')[0]} {op} {v}" for k, (op, v) in BARS.items())
    print(f"\ncolour match (bars: {bars}); chance = most common colour's share")
    head = (f"{'world':10s} {'visible':>7s} {'n':>6s} {'chance':>6s}   {'hidden':>6s} {'n':>6s} {'chance':>6s} "
            f"{'found':>6s} {'last-seen':>9s}   {'oracle':>6s} {'n':>6s} {'sec':>6s}")
    print(head + "\n" + "-" * len(head))
    for world, r in results.items():
        ok = r["meets_bar"]
        print(f"{world:10s} {fmt(r['visible_colour_match']):>7s}{'*' if ok['visible_colour_match'] else ' '}"
              f"{r['num_visible_object_steps']:>5d} {fmt(r['visible_chance']):>6s}   "
              f"{fmt(r['hidden_colour_match']):>6s}{'*' if ok['hidden_colour_match'] else ' '}"
              f"{r['num_hidden_object_steps']:>5d} {fmt(r['hidden_chance']):>6s} {fmt(r['hidden_file_found']):>6s} "
              f"{fmt(r['hidden_last_seen_rate']):>9s}   {fmt(r['frame_colour_match']):>6s} "
              f"{r['num_frame_object_steps']:>6d} {r['seconds']:>6.1f}")
    print("(* meets the bar)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", choices=[*WORLDS, "all"], default="all")
    parser.add_argument("--checkpoint", default=None, help="a model file (default: each world's shipped checkpoint)")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--seed", type=int, default=HELDOUT_SEED, help="first held-out seed (never a training seed)")
    parser.add_argument("--K", type=int, default=10, help="particles")
    parser.add_argument("--quick", action="store_true", help="2 episodes of 10 steps (smoke run)")
    parser.add_argument("--out", default=None, help="default: benchmarks/results/appearance.json "
                                                    "(appearance_quick.json with --quick)")
    args = parser.parse_args()
    worlds = list(WORLDS) if args.world == "all" else [args.world]
    if args.checkpoint and len(worlds) > 1:
        parser.error("--checkpoint needs one --world (the checkpoint's)")
    if args.seed < HELDOUT_SEED:
        parser.error(f"--seed must be >= {HELDOUT_SEED}: lower seeds may be training seeds")
    if args.quick:
        args.episodes, args.steps = 2, 10
    out = Path(args.out or RESULTS / ("appearance_quick.json" if args.quick else "appearance.json"))
    results = {}
    for world in tqdm(worlds, desc="worlds", unit="world"):
        results[world] = run_world(world, args)
    print_table(results)
    saved = json.loads(out.read_text()) if out.exists() else {}
    saved.update(results)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(saved, indent=2, default=float))
    print(f"wrote {out}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
