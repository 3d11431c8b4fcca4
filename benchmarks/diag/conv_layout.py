"""NCHW against channels-last for the convolutions of one filter step (B = 32, K = 10 shapes).

    python benchmarks/diag/conv_layout.py --threads 1

The shapes are those of the shipped sprites model's filter step at 32 envs and 10 particles (its
profile: the grid encoder on 32 frames, the glimpse encoder on ~595 glimpses, the decoder on ~572
visible files). Random inputs and weights; median ms of 20 calls after 3 warm-up calls.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from model_speed import median_seconds  # noqa: E402

#: (name, batch, in channels, side, out channels, stride)
LAYERS = [("grid encoder 1", 32, 3, 64, 32, 2), ("grid encoder 2", 32, 32, 32, 64, 2),
          ("grid encoder 3", 32, 64, 16, 64, 2), ("grid encoder 4", 32, 64, 8, 64, 1),
          ("glimpse encoder 1", 595, 3, 16, 32, 2), ("glimpse encoder 2", 595, 32, 8, 64, 2),
          ("decoder 1", 572, 32, 4, 128, 1), ("decoder 2", 572, 32, 8, 16, 1)]


def median_ms(fn, n=20):
    return 1e3 * median_seconds(fn, repeats=n, warmup=3)[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    totals = [0.0, 0.0]
    with torch.no_grad():
        for name, n, c_in, side, c_out, stride in LAYERS:
            x, w, b = torch.randn(n, c_in, side, side), torch.randn(c_out, c_in, 3, 3), torch.randn(c_out)
            xc = x.contiguous(memory_format=torch.channels_last)
            nchw = median_ms(lambda: F.conv2d(x, w, b, padding=1, stride=stride))
            nhwc = median_ms(lambda: F.conv2d(xc, w, b, padding=1, stride=stride))
            diff = (F.conv2d(x, w, b, padding=1, stride=stride) - F.conv2d(xc, w, b, padding=1, stride=stride)).abs().max()
            totals[0] += nchw
            totals[1] += nhwc
            print(f"{name:18s} [{n}, {c_in}, {side}, {side}] -> {c_out}: NCHW {nchw:6.2f} ms, channels-last "
                  f"{nhwc:6.2f} ms (max difference {diff:.1e})")
    print(f"sum: NCHW {totals[0]:.1f} ms, channels-last {totals[1]:.1f} ms ({args.threads} threads)")


if __name__ == "__main__":
    main()
