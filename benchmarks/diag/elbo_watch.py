"""The first ELBO iterations from a run's training state: do the files stay visible?

Loads RUN/train_state.pt (e.g. a SPACE-only run, ``train.iterations=850``), applies the SWBConfig
changes of ``--arch`` (``prior_velocity_init_std`` re-initialises the untrained prior heads) and the
FilterConfig changes of ``--set``, trains with Adam (lr 3e-4, batches of 4 x 30 steps, K = 4) and
prints every 5 iterations the ELBO and the visible / active files per particle at the batch's last
step. Measured on Food Chase: every file off within 15-30 iterations (docs/experiments/pretraining_foodchase.md).

    python benchmarks/diag/elbo_watch.py outputs/fc_space data/foodchase_train --arch prior_velocity_init_std=0.5
    python benchmarks/diag/elbo_watch.py outputs/fc_space data/foodchase_train --iterations 100 --set visibility_from_match=true
    python benchmarks/diag/elbo_watch.py RUN DATA --iterations 2 --batch 2 --seq-len 10   # a smoke run
"""
import time

import torch

from torchrl_swb.data import load_dataset
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.train import SequenceSampler

from common import add_arch_args, add_filter_args, apply_filter_args, arch_changes, make_parser, read_training_state


def main() -> None:
    p = make_parser(__doc__)
    p.add_argument("run", help="a run folder (RUN/train_state.pt), a train_state.pt or a model file")
    p.add_argument("data", nargs="?", default="data/foodchase_train", help="a recorded dataset (default data/foodchase_train)")
    add_arch_args(p)
    add_filter_args(p)
    p.add_argument("--iterations", type=int, default=60, help="ELBO iterations (default 60)")
    p.add_argument("--batch", type=int, default=4, help="sequences per batch (default 4)")
    p.add_argument("--seq-len", type=int, default=30, help="steps per sequence (default 30)")
    p.add_argument("--particles", type=int, default=4, help="K (default 4)")
    args = p.parse_args()
    torch.set_num_threads(1)
    changes = arch_changes(args)
    cfg, fc, weights, _ = read_training_state(args.run)
    cfg = cfg.replace(**changes)
    m = SWBWorldModel(cfg, fc)
    fresh = {k: v.clone() for k, v in m.state_dict().items()}
    m.load_state_dict(weights)
    if "prior_velocity_init_std" in changes:  # the prior heads are untrained after SPACE: re-initialise them
        m.load_state_dict({**m.state_dict(), **{k: v for k, v in fresh.items() if k.startswith("prior.")}})
    apply_filter_args(m, args)
    m.train()
    opt = torch.optim.Adam(m.parameters(), lr=3e-4)
    ds = load_dataset(args.data)
    s = SequenceSampler(ds, args.seq_len, args.batch, torch.Generator().manual_seed(0))
    t0 = time.time()
    for it in range(args.iterations):
        b = s.sample()
        out = m.elbo(b["pixels"], b["action"] if cfg.num_actions else None, num_particles=args.particles)
        opt.zero_grad(); out.loss.backward(); torch.nn.utils.clip_grad_norm_(m.parameters(), 10.0); opt.step()
        if it % 5 == 0:
            f = out.belief["files"]
            print(it, f"elbo {out.elbo.mean().item():.0f} visible/particle {f['visible'].float().sum(-1).mean().item():.2f} "
                  f"active {(f['id'] > 0).float().sum(-1).mean().item():.2f} {time.time() - t0:.0f}s", flush=True)


if __name__ == "__main__":
    main()
