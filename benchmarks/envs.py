"""Environment speed and the statistics of the worlds' randomness.

    python benchmarks/envs.py            # full: writes benchmarks/results/envs.json
    python benchmarks/envs.py --quick    # a few seconds (smoke run in the test suite)

Figures: steps/s of one gymnasium env on one core (random actions, resets included; median of
several repeats), of one TorchRL GymEnv with the ground truth read from info, and frames/s of a
TorchRL ParallelEnv of 2 workers; then, measured on the same envs, the visible / invisible phase
durations and the fraction of splits where a sprite takes the lower branch.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import torchrl_swb
from torchrl_swb.envs import ENV_IDS, make_torchrl_env

RESULTS = Path(__file__).resolve().parent / "results"


def gym_steps_per_s(env_id: str, steps: int, repeats: int) -> list[float]:
    env = gym.make(env_id)
    rng = np.random.default_rng(0)
    out = []
    env.reset(seed=0)
    for _ in range(repeats):
        actions = rng.integers(0, env.action_space.n, steps)
        t0 = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(int(a))
            if term or trunc:
                env.reset()
        out.append(steps / (time.perf_counter() - t0))
    env.close()
    return out


def torchrl_steps_per_s(env, steps: int, repeats: int) -> list[float]:
    env.rollout(5, break_when_any_done=False)  # warm-up
    frames = steps * env.batch_size.numel() if env.batch_size else steps
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        env.rollout(steps, break_when_any_done=False)
        out.append(frames / (time.perf_counter() - t0))
    return out


def world_statistics(env_id: str, episodes: int) -> dict:
    """Phase durations (complete phases only) and branch choices, from the ground truth."""
    env = gym.make(env_id, max_steps=200)
    runs = {True: [], False: []}
    lower, splits = 0, 0
    for seed in range(episodes):
        _, info = env.reset(seed=seed)
        base = env.unwrapped
        vis = [info["gt_visible"]]
        for _ in range(200):
            x_before = base.x.copy()
            _, _, _, trunc, info = env.step(0)
            crossed = base.present[:, None] & (x_before[:, None] < [-0.5, 0.0, 0.5]) & (
                base.x[:, None] >= [-0.5, 0.0, 0.5]
            )
            lower += int((base.signs[crossed] > 0).sum())
            splits += int(crossed.sum())
            vis.append(info["gt_visible"])
        vis = np.stack(vis)
        for j in range(vis.shape[1]):
            change = np.flatnonzero(np.diff(vis[:, j].astype(int)) != 0) + 1
            for a, b in zip(change[:-1], change[1:]):
                runs[bool(vis[a, j])].append(int(b - a))

    def summary(d):
        d = np.array(d)
        return {"n": len(d), "min": int(d.min()), "max": int(d.max()), "mean": round(float(d.mean()), 2)}

    return {
        "episodes": episodes,
        "episode_steps": 200,
        "visible_phase": summary(runs[True]),
        "invisible_phase": summary(runs[False]),
        "splits": splits,
        "lower_branch_fraction": round(lower / max(splits, 1), 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(RESULTS / "envs.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    steps, repeats, episodes = (300, 2, 5) if args.quick else (5000, 5, 100)
    results = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
                    "numpy": np.__version__, "torchrl_swb": torchrl_swb.__version__},
        "settings": {"steps": steps, "repeats": repeats, "quick": args.quick},
        "gym_steps_per_s": {},
    }
    for env_id in ENV_IDS:
        runs = gym_steps_per_s(env_id, steps, repeats)
        results["gym_steps_per_s"][env_id] = {"median": round(statistics.median(runs), 1), "runs": [round(r, 1) for r in runs]}
        print(f"{env_id:40s} gymnasium, 1 env   {statistics.median(runs):9.0f} steps/s")
    sprites = "swb/BranchingSprites-NoSpawn2-v0"
    single = make_torchrl_env(sprites)
    runs = torchrl_steps_per_s(single, steps // 5, repeats)
    results["torchrl_gymenv_steps_per_s"] = {sprites: round(statistics.median(runs), 1)}
    print(f"{sprites:40s} TorchRL GymEnv     {statistics.median(runs):9.0f} steps/s")
    from torchrl.envs import ParallelEnv

    penv = ParallelEnv(2, functools.partial(make_torchrl_env, sprites))
    try:
        runs = torchrl_steps_per_s(penv, steps // 5, repeats)
    finally:
        penv.close()
    results["torchrl_parallel2_frames_per_s"] = {sprites: round(statistics.median(runs), 1)}
    print(f"{sprites:40s} ParallelEnv(2)     {statistics.median(runs):9.0f} frames/s")
    results["statistics"] = {}
    for env_id in (sprites, "swb/BranchingSpritesGame-v0"):
        st = world_statistics(env_id, episodes)
        results["statistics"][env_id] = st
        print(f"{env_id:40s} visible {st['visible_phase']}, invisible {st['invisible_phase']}, "
              f"lower branch {st['lower_branch_fraction']} of {st['splits']} splits")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
