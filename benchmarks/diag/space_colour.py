"""The SPACE curriculum alone on Branching Sprites: does the glimpse decoder draw the sprites' colours?

Builds ``SWBConfig.sprites`` with ``examples/pretrain.yaml``'s overrides (plus ``--arch`` changes),
trains it with ``train()`` for ITERATIONS curriculum steps only (``space_iterations = iterations``;
``--kl-ramp`` = ``TrainConfig.space_kl_warmup_iterations``), then on every third frame of 10
held-out episodes (reset seeds 30000+, 30 steps) decodes every cell of presence > 0.5 from its
``what`` mean and reports the share whose glimpse colour (alpha-weighted mean RGB, snapped to the
palette by chromaticity, :func:`torchrl_swb.appearance.snap_to_palette`) is the colour of the
frame's pixels around the cell's centre, the median of the glimpses' largest alpha and the
reconstruction's mean squared error. The measurements are in docs/experiments/appearance.md.

    python benchmarks/diag/space_colour.py --iterations 600                  # the old default curriculum
    python benchmarks/diag/space_colour.py --iterations 1500                 # examples/pretrain.yaml's now
    python benchmarks/diag/space_colour.py --iterations 600 --kl-ramp 500
    python benchmarks/diag/space_colour.py --iterations 600 --arch glimpse_alpha_init=0
    python benchmarks/diag/space_colour.py --iterations 2 --episodes 2       # a smoke run
"""
import json
import time

import numpy as np
import torch
from omegaconf import OmegaConf

from torchrl_swb.appearance import snap_to_palette
from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset
from torchrl_swb.envs.branching_sprites import PALETTE
from torchrl_swb.evaluate import heldout_episodes
from torchrl_swb.examples import __file__ as examples_init
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.train import TrainConfig, train

from common import add_arch_args, arch_changes, make_parser


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("data", nargs="?", default="data/nospawn2_train", help="a recorded No-Spawn-2 dataset")
    add_arch_args(p)
    p.add_argument("--iterations", type=int, default=600, help="curriculum steps (default 600)")
    p.add_argument("--kl-ramp", type=int, default=0, help="space_kl_warmup_iterations (default 0)")
    p.add_argument("--episodes", type=int, default=10, help="held-out episodes scored (default 10)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also save the trained model here")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    yaml = OmegaConf.load(str(__import__("pathlib").Path(examples_init).parent / "pretrain.yaml"))
    overrides = {**OmegaConf.to_container(yaml.model.overrides), **arch_changes(args)}
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.sprites(**overrides))
    t = yaml.train
    cfg = TrainConfig(iterations=args.iterations, space_iterations=args.iterations, space_batch=t.space_batch,
                      space_lr=t.space_lr, grad_clip=t.grad_clip, seed=t.seed, log_every=50,
                      space_kl_warmup_iterations=args.kl_ramp)
    start = time.time()
    train(model, load_dataset(args.data), cfg, progress=False)
    seconds = time.time() - start
    if args.out:
        model.save(args.out)
    ep = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=args.episodes, steps=30, seed=30000)
    frames = ep["pixels"].float().div(255).permute(0, 1, 4, 2, 3)[:, ::3].reshape(-1, 3, 64, 64)
    model.eval()
    palette = np.asarray(PALETTE)
    hits, alpha_max, n = 0, [], 0
    with torch.no_grad():
        cells = model.encoder(frames)
        present = torch.sigmoid(cells.pres_logits) > 0.5
        glimpses = model.decoder(cells.what_loc)  # [F, C, 4, g, g]
        for i, c in present.nonzero().tolist():
            x, y = cells.position[i, c].tolist()
            col, row = int((x + 1) / 2 * 63), int((y + 1) / 2 * 63)
            patch = frames[i, :, max(row - 2, 0):row + 3, max(col - 2, 0):col + 3].reshape(3, -1)
            lit = patch.sum(0) > 0.3  # sprite pixels, not the black background
            if not lit.any():
                continue
            a = glimpses[i, c, 3].flatten()
            drawn = (glimpses[i, c, :3].reshape(3, -1) * a).sum(1) / a.sum()
            both = torch.stack((drawn, patch[:, lit].mean(1))).numpy()
            snapped = snap_to_palette(both, palette)
            hits, n = hits + int(snapped[0] == snapped[1]), n + 1
            alpha_max.append(float(a.max()))
        mse = float((model.space_loss(frames).reconstruction - frames).pow(2).mean())
    print(json.dumps({"iterations": args.iterations, "kl_ramp": args.kl_ramp, "arch": arch_changes(args),
                      "seconds": round(seconds), "colour_match": round(hits / max(n, 1), 3), "cells": n,
                      "alpha_max_median": round(float(np.median(alpha_max)), 3) if alpha_max else None,
                      "reconstruction_mse": round(mse, 5)}))


if __name__ == "__main__":
    main()
