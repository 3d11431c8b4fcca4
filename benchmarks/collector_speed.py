"""Frames per second of a stock TorchRL ``Collector`` over 8 envs: SWB belief vs AESMC belief vs pixels.

    python benchmarks/collector_speed.py            # full: 8 envs, K = 10, 5 repeats of 512 frames
    python benchmarks/collector_speed.py --quick    # 2 envs, K = 3, tiny models (smoke run)

One run measures, in turn and repeated, the same collector settings (a ``SerialEnv`` of the
Branching Sprites Game, random policy, ``frames_per_batch`` = 8 x 16) with
``SWBTransform(SWB K=10)`` (one filter step per env, each with its own generator: the default
``isolated=True``), the same with ``isolated=False`` (one batched step for all the envs: "SWB
batched"), ``SWBTransform(AESMC K=10)`` (capacity matched) and no transform (raw pixels). Weights are those of the shipped checkpoint for SWB (random ones otherwise, the
cost does not depend on them) and of a fresh matched AESMC. Medians of the repeats, and the
ratios to raw pixels. Writes benchmarks/results/collector_speed.json.
"""
from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv, TransformedEnv

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _belief import RESULTS, load_swb, write  # noqa: E402

from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel  # noqa: E402
from torchrl_swb.config import SWBConfig  # noqa: E402
from torchrl_swb.envs import make_torchrl_env  # noqa: E402
from torchrl_swb.model import SWBWorldModel  # noqa: E402
from torchrl_swb.transform import SWBTransform  # noqa: E402

GAME = "swb/BranchingSpritesGame-v0"


def make_env(num_envs: int, image_size: int, model=None, num_particles: int = 10, isolated: bool = True):
    base = SerialEnv(num_envs, functools.partial(make_torchrl_env, GAME, ground_truth=False,
                                                 image_size=image_size, max_steps=100))
    env = base if model is None else TransformedEnv(base, SWBTransform(model, num_particles=num_particles, seed=0,
                                                                       isolated=isolated))
    env.set_seed(0)
    return env


def frames_per_s(batches, frames: int) -> float:
    """Frames/s of pulling at least ``frames`` frames from a collector's iterator."""
    t0, n = time.perf_counter(), 0
    while n < frames:
        n += next(batches).numel()
    return n / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--particles", type=int, default=10)
    parser.add_argument("--frames", type=int, default=512, help="frames per repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(RESULTS / "collector_speed.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]  # the machine is shared: say how busy it was
    if args.quick:
        args.envs, args.particles, args.frames, args.repeats = 2, 3, 16, 2
        swb = SWBWorldModel(SWBConfig.tiny())
    else:
        swb = load_swb(None) or SWBWorldModel(SWBConfig.sprites())
    aesmc = AESMCWorldModel(AESMCConfig.matched_to(swb.config))
    S = swb.config.image_size
    per_batch = args.envs * (4 if args.quick else 16)
    rows = {"pixels": None, "SWB": swb, "SWB batched": swb, "AESMC": aesmc}
    speeds = {name: [] for name in rows}
    # "SWB batched": isolated=False, one filter step for all the envs with one generator (the
    # default, isolated=True, runs one step per env with its own generator: bit-for-bit isolation)
    collectors = {name: Collector(make_env(args.envs, S, model, args.particles, isolated=name != "SWB batched"),
                                  None, frames_per_batch=per_batch, total_frames=-1)  # random policy
                  for name, model in rows.items()}
    batches = {name: iter(c) for name, c in collectors.items()}
    for it in batches.values():
        next(it)  # warm-up batch (first resets, allocations)
    for _ in range(args.repeats):  # interleaved, so drifts of the shared machine hit every row alike
        for name, it in batches.items():
            speeds[name].append(frames_per_s(it, args.frames))
    for c in collectors.values():
        c.shutdown()
    med = {name: statistics.median(v) for name, v in speeds.items()}
    result = {
        "settings": {"quick": args.quick, "envs": args.envs, "particles": args.particles, "frames": args.frames,
                     "repeats": args.repeats, "frames_per_batch": per_batch, "threads": args.threads,
                     "image_size": S, "batched": "SerialEnv", "policy": "random"},
        "load_average": {"before": load_before, "after": os.getloadavg()[0], "cpu_count": os.cpu_count()},
        "frames_per_s": {name: {"median": med[name], "runs": v} for name, v in speeds.items()},
        "ratio_to_pixels": {name: med[name] / med["pixels"] for name in rows},
    }
    for name in rows:
        print(f"{name:11s}: {med[name]:8.1f} frames/s (median of {args.repeats}), {result['ratio_to_pixels'][name]:.3f} x pixels")
    print(f"load average {load_before:.1f} -> {result['load_average']['after']:.1f} on {os.cpu_count()} cores")
    write(result, args.out)


if __name__ == "__main__":
    main()
