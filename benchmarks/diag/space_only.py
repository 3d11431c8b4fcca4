"""The SPACE curriculum alone on the maze data: do the strongest cells land on objects?

Trains ``SWBConfig.maze(background_grid=GRID, background_dim=DIM)`` with ``space_loss`` for
ITERATIONS steps (the first BACKGROUND_ITERATIONS the background alone against episode medians) on
the dataset's first 450 episodes, then reports on frame 5 of episodes 450-499 what ``cells.py``
reports and writes frames / reconstruction / background under outputs/mazebg/. The measurements
are in docs/ARCHITECTURE.md.

    python benchmarks/diag/space_only.py                     # spatial background 8 x 8 x 4, 500 steps, warm-up 250
    python benchmarks/diag/space_only.py --grid 0 --dim 16   # the paper's vector background
    python benchmarks/diag/space_only.py DATA --iterations 2 --background-iterations 1 --train-episodes 2 --eval-episodes 1
"""
import os
import time

import imageio
import numpy as np
import torch

from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.train import SequenceSampler

from common import make_parser


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("data", nargs="?", default="data/maze_train", help="a recorded maze dataset (default data/maze_train)")
    p.add_argument("--grid", type=int, default=8, help="SWBConfig.background_grid (default 8; 0: a vector)")
    p.add_argument("--dim", type=int, default=256, help="SWBConfig.background_dim (default 256)")
    p.add_argument("--iterations", type=int, default=500, help="curriculum steps (default 500)")
    p.add_argument("--background-iterations", type=int, default=250,
                   help="first steps that train the background alone against episode medians (default 250)")
    p.add_argument("--train-episodes", type=int, default=450, help="the dataset's first episodes trained on (default 450)")
    p.add_argument("--eval-episodes", type=int, default=50, help="the episodes after them scored (default 50)")
    p.add_argument("--out-dir", default="outputs/mazebg", help="where the PNG goes (default outputs/mazebg)")
    args = p.parse_args()
    torch.set_num_threads(1)
    grid, dim, iters, bgit = args.grid, args.dim, args.iterations, args.background_iterations
    torch.manual_seed(0)
    cfg = SWBConfig.maze(background_grid=grid, background_dim=dim)
    m = SWBWorldModel(cfg)
    ds = load_dataset(args.data)
    print({k: tuple(v.shape) for k, v in ds.items() if not hasattr(v, "keys")})
    gen = torch.Generator().manual_seed(0)
    sampler = SequenceSampler(ds[:args.train_episodes], 10, 4, gen)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    t0 = time.time()
    for it in range(iters):
        if it < bgit:
            x, tg = (f.movedim(-1, -3).float() / 255.0 for f in sampler.frames(16, with_median=True))
            out = m.space_loss(x, foreground=False, target=tg)
        else:
            x = sampler.frames(16).movedim(-1, -3).float() / 255.0
            out = m.space_loss(x)
        opt.zero_grad(); out.loss.backward(); torch.nn.utils.clip_grad_norm_(m.parameters(), 10.0); opt.step()
        if it % 50 == 0:
            print(it, round(out.loss.item(), 1), "ll", round(out.log_likelihood.item(), 1), f"{time.time()-t0:.0f}s", flush=True)
    # held-out frames: the episodes after the training ones, frame 5
    ev = ds[args.train_episodes:args.train_episodes + args.eval_episodes]
    x = ev["pixels"][:, 5].movedim(-1, -3).float() / 255.0
    gt = ev["gt_position"][:, 5] if "gt_position" in ev.keys() else None
    vis = ev["gt_visible"][:, 5]
    with torch.no_grad():
        cells = m.encoder(x)
        p = torch.sigmoid(cells.pres_logits)  # [B, C]
        top = p.topk(6, -1).indices
        pos = cells.position.gather(1, top.unsqueeze(-1).expand(-1, -1, 2))  # [B, 6, 2]
        d = (pos.unsqueeze(2) - gt.unsqueeze(1)).norm(dim=-1)  # [B, 6, J]
        d = d.masked_fill(~vis.unsqueeze(1), 9)
        hit_obj = (d.min(1).values < 0.15)[vis].float().mean()  # visible objects with a top cell near
        n_pres = (p > 0.5).sum(-1).float().mean()
        near_any = (d.min(2).values < 0.15).float().mean()
        print(f"visible objects with a top-6 cell within .15: {hit_obj:.2f}; top-6 cells on objects: {near_any:.2f}; cells pres>.5: {n_pres:.1f}")
        n = min(6, x.shape[0])  # the first 6 frames are drawn
        out = m.space_loss(x[:n])
        if m.background is not None:
            z0 = x.new_zeros(n, 1, cfg.background_dim); b = x.new_zeros(n, 1, 1, 2)
            bgimg = m.background(z0, b, b + .2, m.background.encode(x[:n]), eps=torch.zeros(n, 1, cfg.background_dim)).image[:, 0]
        else:
            bgimg = torch.zeros_like(x[:n])
        rows = [torch.cat(list(t), -1) for t in (x[:n], out.reconstruction, bgimg)]
        img = (torch.cat(rows, -2).clamp(0, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        os.makedirs(args.out_dir, exist_ok=True)
        path = os.path.join(args.out_dir, f"space_g{grid}_d{dim}_b{bgit}_med.png")
        imageio.imwrite(path, np.kron(img, np.ones((2, 2, 1), np.uint8)))
        print("wrote", path)


if __name__ == "__main__":
    main()
