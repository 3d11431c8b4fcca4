"""The SPACE curriculum alone on a world's data, its terms and the cells' presence as it trains.

Trains ``SWBConfig.<PRESET>(**ARCH)`` with ``space_loss`` for ITERATIONS steps (the first
BACKGROUND_ITERATIONS the background alone against episode medians, as ``TrainConfig``), printing
every 50 steps the log-likelihood, the KL terms, the mean presence and the cells of presence > 0.5
per frame; then on frame 5 of the dataset's last 50 episodes what ``cells.py`` reports.

    python benchmarks/diag/space_terms.py foodchase data/foodchase_train --arch sigma=0.05
    python benchmarks/diag/space_terms.py ... --kl-ramp 200     # TrainConfig.space_kl_warmup_iterations = 200
    python benchmarks/diag/space_terms.py ... --permute 1       # every training frame's colour channels randomly permuted
    python benchmarks/diag/space_terms.py ... --permute 200     # ... only in the background steps and the first 200 foreground ones
    python benchmarks/diag/space_terms.py ... --all-on 100      # the first 100 foreground steps render every cell (presence 1)
    python benchmarks/diag/space_terms.py ... --what-det 300    # the first 300 foreground steps: z_what std x 0.01 (near its mean)
    python benchmarks/diag/space_terms.py ... --pres-bound 4    # presence logits bounded to (-4, 4) (4 tanh(l / 4))
    python benchmarks/diag/space_terms.py ... --channels 210    # the frames' colour channels permuted (RGB -> BGR)
    python benchmarks/diag/space_terms.py ... --colour-skip 0.5 # each cell's mean pixel colour also enters the encoder's head
    python benchmarks/diag/space_terms.py foodchase DATA --iterations 3 --background-iterations 1 --eval-episodes 1   # a smoke run
"""
import time

import torch

from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.train import SequenceSampler

from common import add_arch_args, arch_changes, make_parser

PERMS = torch.tensor([[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]])


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("preset", nargs="?", default="foodchase", choices=("sprites", "maze", "foodchase", "tiny"),
                   help="the SWBConfig preset (default foodchase)")
    p.add_argument("data", nargs="?", default="data/foodchase_train", help="a recorded dataset (default data/foodchase_train)")
    add_arch_args(p)
    p.add_argument("--iterations", type=int, default=600, help="curriculum steps (default 600)")
    p.add_argument("--background-iterations", type=int, default=250,
                   help="first steps that train the background alone against episode medians (default 250)")
    p.add_argument("--eval-episodes", type=int, default=50, help="the dataset's last episodes scored, not trained on (default 50)")
    p.add_argument("--kl-ramp", type=float, default=0, help="the cells' KL weighted 0 -> 1 over this many foreground steps")
    p.add_argument("--permute", type=int, default=0,
                   help="1: every training frame's colour channels randomly permuted; L > 1: only before foreground step L")
    p.add_argument("--all-on", type=int, default=0, help="the first foreground steps with every cell's presence logit at +12")
    p.add_argument("--what-det", type=int, default=0, help="the first foreground steps with z_what std x 0.01")
    p.add_argument("--pres-bound", type=float, default=None, help="presence logits bounded: L tanh(raw / L)")
    p.add_argument("--channels", default=None, help="a colour permutation of every frame, e.g. 210 (RGB -> BGR)")
    p.add_argument("--colour-skip", type=float, default=0.0,
                   help="probe: the cell's mean pixel colour (x pooled to the grid) also enters the encoder's head, "
                        "its weights drawn with this std (0 = off)")
    p.add_argument("--save", default=None, help="write the trained model here")
    args = p.parse_args()
    torch.set_num_threads(1)
    iters, bgit = args.iterations, args.background_iterations
    changes = arch_changes(args)
    torch.manual_seed(0)
    cfg = getattr(SWBConfig, args.preset)(**changes)
    m = SWBWorldModel(cfg)
    step = {"it": 0}
    if args.colour_skip:  # the head reads [backbone features, x average-pooled to the G x G cells]; --save's file cannot be loaded then
        old = m.encoder.head
        head = torch.nn.Conv2d(old.in_channels + 3, old.out_channels, 1)
        with torch.no_grad():
            head.weight.normal_(0, args.colour_skip)
            head.weight[:, :old.in_channels] = old.weight
            head.bias.copy_(old.bias)
        m.encoder.head = head
        ratio = cfg.image_size // cfg.grid_size
        m.encoder.backbone.register_forward_hook(
            lambda mod, inp, out: torch.cat((out, torch.nn.functional.avg_pool2d(inp[0], ratio)), 1))
    # the encoder's output reshaped by forward hooks, applied in this order
    if args.all_on:  # presence logits pinned at +12 (every cell drawn, its glimpse alpha decides) for the first foreground steps
        m.encoder.register_forward_hook(lambda mod, inp, c: c._replace(pres_logits=c.pres_logits.detach() * 0 + 12.0)
                                        if bgit <= step["it"] < bgit + args.all_on else c)
    if args.what_det:  # z_what nearly deterministic for the first foreground steps, so the glimpse decoder must read it
        m.encoder.register_forward_hook(lambda mod, inp, c: c._replace(what_std=c.what_std * 0.01)
                                        if bgit <= step["it"] < bgit + args.what_det else c)
    if args.pres_bound:  # presence logits bounded: L tanh(raw / L), so no cell saturates past +-L
        bound = args.pres_bound
        m.encoder.register_forward_hook(lambda mod, inp, c: c._replace(pres_logits=bound * torch.tanh(c.pres_logits / bound)))
    ds = load_dataset(args.data)
    if args.channels:  # a colour permutation of every frame, e.g. 210 (RGB -> BGR)
        ds = ds.clone()
        ds["pixels"] = ds["pixels"][..., [int(c) for c in args.channels]]
    gen = torch.Generator().manual_seed(0)
    sampler = SequenceSampler(ds[:-args.eval_episodes], 10, 4, gen)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    ev = ds[-args.eval_episodes:]
    x_ev = ev["pixels"][:, 5].movedim(-1, -3).float() / 255.0
    gt, vis = ev["gt_position"][:, 5], ev["gt_visible"][:, 5]

    def coverage(p, position):
        """Per object (gt order): share of its visible held-out frames with a cell of presence > .5 within .1."""
        near = ((position.unsqueeze(2) - gt.unsqueeze(1)).norm(dim=-1) < .1) & (p.unsqueeze(-1) > .5)  # [B, C, J]
        return [f"{(near.any(1)[:, j] & vis[:, j]).sum() / vis[:, j].sum().clamp_min(1):.2f}" for j in range(gt.shape[1])]

    def permute(*frames):
        """The same random colour-channel permutation per frame on every tensor [n, 3, H, W] (--permute)."""
        limit = args.permute
        if not limit or (limit > 1 and step["it"] >= bgit + limit):
            return frames
        idx = PERMS[torch.randint(len(PERMS), (frames[0].shape[0],), generator=gen)]  # [n, 3]
        return tuple(f.gather(1, idx[:, :, None, None].expand_as(f)) for f in frames)

    t0 = time.time()
    for it in range(iters):
        step["it"] = it
        if it < bgit and m.background is not None:
            x, tg = permute(*(f.movedim(-1, -3).float() / 255.0 for f in sampler.frames(16, with_median=True)))
            out = m.space_loss(x, foreground=False, target=tg)
        else:
            (x,) = permute(sampler.frames(16).movedim(-1, -3).float() / 255.0)
            ramp = args.kl_ramp  # the cells' KL weighted 0 -> 1 over RAMP foreground steps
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
    if args.save:
        m.save(args.save)


if __name__ == "__main__":
    main()
