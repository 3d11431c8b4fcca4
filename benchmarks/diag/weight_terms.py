"""The log-weight terms of the first filter steps of a run's training state, summed per particle.

    python benchmarks/diag/weight_terms.py outputs/fc_space data/foodchase_train ["field=value,..."]

Two episodes of the dataset, K = 4, 8 steps: visible files, log-likelihood, the file terms
(obj, vis, match) and the background's log p - log q; at step 1 the file with the most negative
obj term. Found the background transition's -1.45e6 .. -7.5e10 nats on Food Chase.
"""
import torch, sys
torch.set_num_threads(1)
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset
state = torch.load(sys.argv[1] + "/train_state.pt", weights_only=False)
cfg = SWBConfig.from_dict(state["config"]).replace(**eval("dict(" + (sys.argv[3] if len(sys.argv) > 3 else "") + ")"))
m = SWBWorldModel(cfg); m.load_state_dict(state["model"]); m.train()
ds = load_dataset(sys.argv[2])[-2:]
px, act = ds["pixels"][:, :8], ds["action"][:, :8]
prev = torch.cat([torch.zeros_like(act[:, :1]), act[:, :-1]], 1)
b = m.init_belief([2], 4); g = torch.Generator().manual_seed(0)
with torch.no_grad():
    for t in range(8):
        b, o = m.filter_step(b, px[:, t], prev[:, t] if cfg.num_actions else None, generator=g)
        vis = b["files", "visible"]
        ro = o.log_ratio_obj
        print(t, f"vis {vis.float().sum(-1).mean():.2f} ll {o.log_likelihood.mean():.0f} obj {ro.sum(-1).mean():.0f} (min file {ro.min():.0f}) "
              f"vis {o.log_ratio_vis.sum(-1).mean():.1f} match {o.log_ratio_match.sum(-1).mean():.1f} bg {o.log_ratio_background.mean():.1f}")
        if t == 1:
            i = ro.argmin(); k = i // ro.shape[-1]
            f = b["files"].reshape(-1)[i]
            print("   worst file:", {k2: v.float().numpy().round(3).tolist() for k2, v in f.items() if k2 in ("id", "visible", "position", "scale", "depth", "velocity")})
