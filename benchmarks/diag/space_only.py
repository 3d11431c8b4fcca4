"""The SPACE curriculum alone on the maze data: do the strongest cells land on objects?

    python benchmarks/diag/space_only.py GRID DIM ITERATIONS BACKGROUND_ITERATIONS
    python benchmarks/diag/space_only.py 8 256 500 250     # spatial background, warm-up on episode medians

Trains ``SWBConfig.maze(background_grid=GRID, background_dim=DIM)`` with ``space_loss`` for
ITERATIONS steps (the first BACKGROUND_ITERATIONS the background alone against episode medians),
then reports on held-out dataset frames what ``cells.py`` reports and writes frames /
reconstruction / background under outputs/mazebg/. The measurements in docs/ARCHITECTURE.md.
"""
import sys, time, torch, numpy as np, imageio
torch.set_num_threads(1)
from torchrl_swb.config import SWBConfig
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.data import load_dataset
from torchrl_swb.train import SequenceSampler
grid, dim, iters, bgit = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
torch.manual_seed(0)
cfg = SWBConfig.maze(background_grid=grid, background_dim=dim)
m = SWBWorldModel(cfg)
ds = load_dataset("data/maze_train")
print({k: tuple(v.shape) for k, v in ds.items() if not hasattr(v, "keys")})
gen = torch.Generator().manual_seed(0)
sampler = SequenceSampler(ds[:450], 10, 4, gen)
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
# held-out frames: episodes 450..499, frame 5
ev = ds[450:500]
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
    out = m.space_loss(x[:6])
    if m.background is not None:
        z0 = x.new_zeros(6, 1, cfg.background_dim); b = x.new_zeros(6, 1, 1, 2)
        bgimg = m.background(z0, b, b + .2, m.background.encode(x[:6]), eps=torch.zeros(6,1,cfg.background_dim)).image[:, 0]
    else:
        bgimg = torch.zeros_like(x[:6])
    rows = [torch.cat(list(t), -1) for t in (x[:6], out.reconstruction, bgimg)]
    img = (torch.cat(rows, -2).clamp(0, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    import os; os.makedirs("outputs/mazebg", exist_ok=True); imageio.imwrite(f"outputs/mazebg/space_g{grid}_d{dim}_b{bgit}_med.png", np.kron(img, np.ones((2, 2, 1), np.uint8)))
