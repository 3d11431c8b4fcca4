"""The SPACE curriculum alone on a world's data, its terms and the cells' presence as it trains.

    python benchmarks/diag/space_terms.py foodchase data/foodchase_train 600 250 "sigma=0.05"
    KL_RAMP=200 python benchmarks/diag/space_terms.py ...   # TrainConfig.space_kl_warmup_iterations = 200
    CHANNELS=210 python benchmarks/diag/space_terms.py ...  # the frames' colour channels permuted (RGB -> BGR)

Trains ``SWBConfig.<PRESET>(**CHANGES)`` with ``space_loss`` for ITERATIONS steps (the first
BACKGROUND_ITERATIONS the background alone against episode medians, as ``TrainConfig``), printing
every 50 steps the log-likelihood, the KL terms, the mean presence and the cells of presence > 0.5
per frame; then on frame 5 of the last 50 episodes what ``cells.py`` reports.
"""
import os, sys, time, torch
torch.set_num_threads(1)
from torchrl_swb.config import SWBConfig
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.data import load_dataset
from torchrl_swb.train import SequenceSampler
preset, data, iters, bgit = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
changes = eval("dict(" + (sys.argv[5] if len(sys.argv) > 5 else "") + ")")
torch.manual_seed(0)
cfg = getattr(SWBConfig, preset)(**changes)
m = SWBWorldModel(cfg)
ds = load_dataset(data)
if os.environ.get("CHANNELS"):  # a colour permutation of every frame, e.g. CHANNELS=210 (RGB -> BGR)
    ds = ds.clone()
    ds["pixels"] = ds["pixels"][..., [int(c) for c in os.environ["CHANNELS"]]]
gen = torch.Generator().manual_seed(0)
sampler = SequenceSampler(ds[:-50], 10, 4, gen)
opt = torch.optim.Adam(m.parameters(), lr=1e-3)
t0 = time.time()
for it in range(iters):
    if it < bgit and m.background is not None:
        x, tg = (f.movedim(-1, -3).float() / 255.0 for f in sampler.frames(16, with_median=True))
        out = m.space_loss(x, foreground=False, target=tg)
    else:
        x = sampler.frames(16).movedim(-1, -3).float() / 255.0
        ramp = float(os.environ.get("KL_RAMP", 0))  # the cells' KL weighted 0 -> 1 over RAMP foreground steps
        out = m.space_loss(x, kl_weight=min(1.0, (it - bgit + 1) / ramp) if ramp > 0 else 1.0)
    opt.zero_grad(); out.loss.backward(); torch.nn.utils.clip_grad_norm_(m.parameters(), 10.0); opt.step()
    if it % 50 == 0 or it == iters - 1:
        with torch.no_grad():
            p = torch.sigmoid(m.encoder(x).pres_logits)
        print(f"{it} ll {out.log_likelihood.item():.0f} kl pres {out.kl_pres.item():.1f} where {out.kl_where.item():.1f} "
              f"depth {out.kl_depth.item():.1f} what {out.kl_what.item():.1f} | presence mean {p.mean():.4f} "
              f"max {p.max():.3f} cells>.5 {(p > .5).sum(-1).float().mean():.1f} | {time.time() - t0:.0f}s", flush=True)
ev = ds[-50:]
x = ev["pixels"][:, 5].movedim(-1, -3).float() / 255.0
gt, vis = ev["gt_position"][:, 5], ev["gt_visible"][:, 5]
with torch.no_grad():
    cells = m.encoder(x)
    p = torch.sigmoid(cells.pres_logits)
    top = p.topk(6, -1).indices
    pos = cells.position.gather(1, top.unsqueeze(-1).expand(-1, -1, 2))
    d = (pos.unsqueeze(2) - gt.unsqueeze(1)).norm(dim=-1).masked_fill(~vis.unsqueeze(1), 9)
    near = ((cells.position.unsqueeze(2) - gt.unsqueeze(1)).norm(dim=-1) < .1) & (p.unsqueeze(-1) > .5)  # [B, C, J]
    per = [f"{(near.any(1)[:, j] & vis[:, j]).sum() / vis[:, j].sum().clamp_min(1):.2f}" for j in range(gt.shape[1])]
    print("per object index (gt order): share of visible frames with a present cell within .1:", per)
    print(f"held-out: visible objects with a top-6 cell within .15: {(d.min(1).values < .15)[vis].float().mean():.2f}; "
          f"top-6 cells on objects: {(d.min(2).values < .15).float().mean():.2f}; cells pres>.5: {(p > .5).sum(-1).float().mean():.1f}")
if len(sys.argv) > 6:
    m.save(sys.argv[6])
