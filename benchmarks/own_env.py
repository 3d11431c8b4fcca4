"""Tracking figures of a world model pretrained on an env nobody here wrote (README "Your own env").

    python benchmarks/own_env.py --world minigrid                      # the shipped minigrid_dynamic_obstacles
    python benchmarks/own_env.py --world pong --checkpoint outputs/pretrain_pong/model.pt
    python benchmarks/own_env.py --world minigrid --seed 30000 --out /tmp/val.json   # validation seeds

Held-out episodes (reset seeds 10000+ by default; the recordings never reset with them) of the
worked example's env (``torchrl_swb.external.EXAMPLE_ENVS``, flicker included) with the random
policy its pretraining config recorded with; the tracking figures (torchrl_swb/tracking.py) at
K = 10, 3 and 1 and, per object, on how many of its visible steps a visible file lies within 0.1
of it (agent / goal / obstacles; ball / paddles). ``--min-gap`` is the blank run that makes a
re-attachment event (flicker hides an object 1-3 steps at a time). Writes
benchmarks/results/own_env_WORLD.json and the belief picture of episode 0 (K = 10) beside it.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from torchrl_swb.evaluate import HELDOUT_SEED, filter_episodes, heldout_episodes, tracking_figures
from torchrl_swb.external import EXAMPLE_ENVS
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.viz import belief_figure_from_model

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
#: --world -> (EXAMPLE_ENVS name, pretraining config, object names)
WORLDS = {"minigrid": ("minigrid_dynamic_obstacles", "pretrain_minigrid",
                       ["agent", "goal", "obstacle 1", "obstacle 2", "obstacle 3", "obstacle 4"]),
          "pong": ("pong_flicker", "pretrain_pong", ["ball", "right paddle", "left paddle"])}


def coverage(traj, episodes, radius: float = 0.1) -> np.ndarray:
    """Per object: the particle-weighted share of its visible steps with a visible file within ``radius``."""
    w = traj["log_weights"].exp()  # [E, T, K]
    pos, vis = traj["position"], traj["visible"].bool()  # [E, T, K, N, 2], [E, T, K, N]
    gt, gvis = episodes["gt_position"], episodes["gt_visible"].bool()  # [E, T, J, 2], [E, T, J]
    valid = episodes["valid"].bool() if "valid" in episodes.keys() else torch.ones(gvis.shape[:2], dtype=torch.bool)
    d = (pos[:, :, :, :, None] - gt[:, :, None, None]).norm(dim=-1)  # [E, T, K, N, J]
    near = ((d <= radius) & vis[..., None]).any(3)  # [E, T, K, J]
    hit = (w[..., None] * near).sum(2)  # [E, T, J]
    mask = gvis & valid[..., None]
    return (hit * mask).sum((0, 1)).numpy() / np.maximum(mask.sum((0, 1)).numpy(), 1), mask.sum((0, 1)).numpy()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", choices=sorted(WORLDS), default="minigrid")
    p.add_argument("--checkpoint", default=None, help="a model file (default: the shipped model of the world)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--steps", type=int, default=None, help="default: the pretraining config's eval.steps")
    p.add_argument("--seed", type=int, default=HELDOUT_SEED)
    p.add_argument("--ks", type=int, nargs="*", default=[10, 3, 1])
    p.add_argument("--min-gap", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    name, config, objects = WORLDS[args.world]
    cfg = OmegaConf.load(ROOT / "examples" / f"{config}.yaml")
    steps = args.steps or int(cfg.eval.steps)
    model = SWBWorldModel.load(args.checkpoint) if args.checkpoint else SWBWorldModel.from_pretrained(name)
    model.eval()
    recipe = {k: v for k, v in EXAMPLE_ENVS[name].items() if k != "env"}
    probs = cfg.data.get("action_probs")
    t0 = time.time()
    episodes = heldout_episodes(EXAMPLE_ENVS[name]["env"], num_episodes=args.episodes, steps=steps, seed=args.seed,
                                min_steps=cfg.eval.get("min_steps"), image_size=model.config.image_size,
                                action_probs=None if probs is None else list(probs), **recipe)
    valid = episodes["valid"]
    out = {"world": args.world, "env": EXAMPLE_ENVS[name]["env"], "checkpoint": args.checkpoint or name,
           "episodes": int(episodes.shape[0]), "steps": steps, "frames": int(valid.sum()), "seed": args.seed,
           "min_gap": args.min_gap, "blank_frames": int(((episodes["pixels"] == 0).flatten(2).all(-1) & valid).sum()),
           "by_K": {}}
    print(f"{out['episodes']} held-out episodes, {out['frames']} frames ({out['blank_frames']} blank), "
          f"{time.time() - t0:.0f} s")
    for K in args.ks:
        t1 = time.time()
        with torch.no_grad():
            figures = tracking_figures(model, episodes, num_particles=K, min_gap=args.min_gap)
            traj = filter_episodes(model, episodes["pixels"], episodes["action"], num_particles=K)
        cov, n = coverage(traj, episodes)
        figures["coverage"] = {o: float(c) for o, c in zip(objects, cov)}
        figures["coverage_steps"] = {o: int(c) for o, c in zip(objects, n)}
        figures["seconds"] = time.time() - t1
        out["by_K"][str(K)] = figures
        print(f"K = {K}: visible error {figures['visible_position_error']:.3f}, re-attachment "
              f"{figures['reattachment_rate']:.3f} ({figures['num_reattachment_events']} events), false files "
              f"{figures['false_files_per_step']:.3f}, imagination {figures['imagination_hit_rate']:.3f} "
              f"({figures['num_invisible_object_steps']} hidden object-steps), ELBO/step {figures['elbo_per_step']:.0f}; "
              "coverage " + ", ".join(f"{o} {c:.2f}" for o, c in zip(objects, cov)))
    path = Path(args.out or RESULTS / f"own_env_{args.world}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2, default=float))
    png, gif = belief_figure_from_model(model, episodes[0], num_particles=10, path=path.with_suffix(""),
                                        seed=0, segments=True)
    print(f"wrote {path}, {png}, {gif}")


if __name__ == "__main__":
    main()
