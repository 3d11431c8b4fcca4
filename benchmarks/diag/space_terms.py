"""The SPACE curriculum alone on a world's data, its terms and the cells' presence as it trains.

    python benchmarks/diag/space_terms.py foodchase data/foodchase_train 600 250 "sigma=0.05"
    KL_RAMP=200 python benchmarks/diag/space_terms.py ...   # TrainConfig.space_kl_warmup_iterations = 200
    PERMUTE=1 python benchmarks/diag/space_terms.py ...     # every training frame's colour channels randomly permuted
    PERMUTE=200 python benchmarks/diag/space_terms.py ...   # ... only in the background steps and the first 200 foreground ones
    ALL_ON=100 python benchmarks/diag/space_terms.py ...    # the first 100 foreground steps render every cell (presence 1)
    WHAT_DET=300 python benchmarks/diag/space_terms.py ...  # the first 300 foreground steps: z_what std x 0.01 (near its mean)
    PRES_BOUND=4 python benchmarks/diag/space_terms.py ...  # presence logits bounded to (-4, 4) (4 tanh(l / 4))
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
all_on = int(os.environ.get("ALL_ON", 0))
if all_on:  # presence logits pinned at +12 (every cell drawn, its glimpse alpha decides) for the first foreground steps
    on_forward, step = m.encoder.forward, {"it": 0}
    m.encoder.forward = lambda x: (lambda c: c._replace(pres_logits=c.pres_logits.detach() * 0 + 12.0)
                                   if bgit <= step["it"] < bgit + all_on else c)(on_forward(x))
what_det = int(os.environ.get("WHAT_DET", 0))
if what_det:  # z_what nearly deterministic for the first foreground steps, so the glimpse decoder must read it
    det_forward, det_step = m.encoder.forward, {"it": 0}
    m.encoder.forward = lambda x: (lambda c: c._replace(what_std=c.what_std * 0.01)
                                   if bgit <= det_step["it"] < bgit + what_det else c)(det_forward(x))
if os.environ.get("PRES_BOUND"):  # presence logits bounded: L tanh(raw / L), so no cell saturates past +-L
    bound, raw_forward = float(os.environ["PRES_BOUND"]), m.encoder.forward
    m.encoder.forward = lambda x: (lambda c: c._replace(pres_logits=bound * torch.tanh(c.pres_logits / bound)))(raw_forward(x))
ds = load_dataset(data)
if os.environ.get("CHANNELS"):  # a colour permutation of every frame, e.g. CHANNELS=210 (RGB -> BGR)
    ds = ds.clone()
    ds["pixels"] = ds["pixels"][..., [int(c) for c in os.environ["CHANNELS"]]]
gen = torch.Generator().manual_seed(0)
sampler = SequenceSampler(ds[:-50], 10, 4, gen)
opt = torch.optim.Adam(m.parameters(), lr=1e-3)
ev = ds[-50:]
x_ev = ev["pixels"][:, 5].movedim(-1, -3).float() / 255.0
gt, vis = ev["gt_position"][:, 5], ev["gt_visible"][:, 5]


def coverage(p, position):
    """Per object (gt order): share of its visible held-out frames with a cell of presence > .5 within .1."""
    near = ((position.unsqueeze(2) - gt.unsqueeze(1)).norm(dim=-1) < .1) & (p.unsqueeze(-1) > .5)  # [B, C, J]
    return [f"{(near.any(1)[:, j] & vis[:, j]).sum() / vis[:, j].sum().clamp_min(1):.2f}" for j in range(gt.shape[1])]


PERMS = torch.tensor([[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]])


def permute(*frames):
    """The same random colour-channel permutation per frame on every tensor [n, 3, H, W] (PERMUTE=1)."""
    limit = int(os.environ.get("PERMUTE", 0))
    if not limit or (limit > 1 and permute.it >= bgit + limit):
        return frames
    idx = PERMS[torch.randint(len(PERMS), (frames[0].shape[0],), generator=gen)]  # [n, 3]
    return tuple(f.gather(1, idx[:, :, None, None].expand_as(f)) for f in frames)


permute.it = 0
t0 = time.time()
for it in range(iters):
    permute.it = it
    if all_on:
        step["it"] = it
    if what_det:
        det_step["it"] = it
    if it < bgit and m.background is not None:
        x, tg = permute(*(f.movedim(-1, -3).float() / 255.0 for f in sampler.frames(16, with_median=True)))
        out = m.space_loss(x, foreground=False, target=tg)
    else:
        (x,) = permute(sampler.frames(16).movedim(-1, -3).float() / 255.0)
        ramp = float(os.environ.get("KL_RAMP", 0))  # the cells' KL weighted 0 -> 1 over RAMP foreground steps
        out = m.space_loss(x, kl_weight=min(1.0, (it - bgit + 1) / ramp) if ramp > 0 else 1.0)
    opt.zero_grad(); out.loss.backward(); torch.nn.utils.clip_grad_norm_(m.parameters(), 10.0); opt.step()
    if it % 50 == 0 or it == iters - 1:
        with torch.no_grad():
            p = torch.sigmoid(m.encoder(x).pres_logits)
            c_ev = m.encoder(x_ev)
            per_object = coverage(torch.sigmoid(c_ev.pres_logits), c_ev.position)
        print(f"{it} ll {out.log_likelihood.item():.0f} kl pres {out.kl_pres.item():.1f} where {out.kl_where.item():.1f} "
              f"depth {out.kl_depth.item():.1f} what {out.kl_what.item():.1f} | presence mean {p.mean():.4f} "
              f"max {p.max():.3f} cells>.5 {(p > .5).sum(-1).float().mean():.1f} | held-out per object {per_object} "
              f"| {time.time() - t0:.0f}s", flush=True)
x = x_ev
with torch.no_grad():
    cells = m.encoder(x)
    p = torch.sigmoid(cells.pres_logits)
    top = p.topk(6, -1).indices
    pos = cells.position.gather(1, top.unsqueeze(-1).expand(-1, -1, 2))
    d = (pos.unsqueeze(2) - gt.unsqueeze(1)).norm(dim=-1).masked_fill(~vis.unsqueeze(1), 9)
    per = coverage(p, cells.position)
    print("per object index (gt order): share of visible frames with a present cell within .1:", per)
    print(f"held-out: visible objects with a top-6 cell within .15: {(d.min(1).values < .15)[vis].float().mean():.2f}; "
          f"top-6 cells on objects: {(d.min(2).values < .15).float().mean():.2f}; cells pres>.5: {(p > .5).sum(-1).float().mean():.1f}")
if len(sys.argv) > 6:
    m.save(sys.argv[6])
