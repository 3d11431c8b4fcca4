"""The first ELBO iterations from a run's training state: do the files stay visible?

    python benchmarks/diag/elbo_watch.py outputs/fc_space data/foodchase_train ["field=value,..."] [iterations]

Loads RUN/train_state.pt (e.g. a SPACE-only run, ``train.iterations=850``), applies SWBConfig
changes (``prior_velocity_init_std`` re-initialises the untrained prior heads), trains with Adam
(lr 3e-4, batches of 4 x 30 steps, K = 4) and prints every 5 iterations the ELBO and the visible /
active files per particle at the batch's last step. Measured on Food Chase: every file off within
15-30 iterations (README "Pretraining").
"""
import sys, time, torch
torch.set_num_threads(1)
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset
from torchrl_swb.train import SequenceSampler
state = torch.load(sys.argv[1] + "/train_state.pt", weights_only=False)
cfg = SWBConfig.from_dict(state["config"])
changes = eval("dict(" + (sys.argv[3] if len(sys.argv) > 3 else "") + ")")
cfg = cfg.replace(**changes)
m = SWBWorldModel(cfg)
fresh = {k: v.clone() for k, v in m.state_dict().items()}
m.load_state_dict(state["model"])
if "prior_velocity_init_std" in changes:  # the prior heads are untrained after SPACE: re-initialise them
    m.load_state_dict({**m.state_dict(), **{k: v for k, v in fresh.items() if k.startswith("prior.")}})
m.train()
opt = torch.optim.Adam(m.parameters(), lr=3e-4)
ds = load_dataset(sys.argv[2])
s = SequenceSampler(ds, 30, 4, torch.Generator().manual_seed(0))
t0 = time.time()
for it in range(int(sys.argv[4]) if len(sys.argv) > 4 else 60):
    b = s.sample()
    out = m.elbo(b["pixels"], b["action"] if cfg.num_actions else None, num_particles=4)
    opt.zero_grad(); out.loss.backward(); torch.nn.utils.clip_grad_norm_(m.parameters(), 10.0); opt.step()
    if it % 5 == 0:
        f = out.belief["files"]
        print(it, f"elbo {out.elbo.mean().item():.0f} visible/particle {f['visible'].float().sum(-1).mean().item():.2f} "
              f"active {(f['id'] > 0).float().sum(-1).mean().item():.2f} {time.time() - t0:.0f}s", flush=True)
