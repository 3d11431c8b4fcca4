"""The object term log p - log q of visible files split by z^obj part (depth, scale, velocity, what, dynamics).

    python benchmarks/diag/obj_terms.py outputs/fc_space data/foodchase_train

Two episodes, K = 4, 4 steps, summed over the visible files. Found the velocity part's ~1e5 nats
on Food Chase with the velocity prior's init std 0.01.
"""
import torch, sys
torch.set_num_threads(1)
import torchrl_swb.model as M
from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset
cap = {}
orig = M.sample_files
def wrapped(prior, posterior, *a, **k):
    out = orig(prior, posterior, *a, **k); cap["p"], cap["q"], cap["s"] = prior, posterior, out; return out
M.sample_files = wrapped
state = torch.load(sys.argv[1] + "/train_state.pt", weights_only=False)
cfg = SWBConfig.from_dict(state["config"])
m = M.SWBWorldModel(cfg); m.load_state_dict(state["model"]); m.train()
ds = load_dataset(sys.argv[2])[-2:]
px, act = ds["pixels"][:, :4], ds["action"][:, :4]
prev = torch.cat([torch.zeros_like(act[:, :1]), act[:, :-1]], 1)
b = m.init_belief([2], 4); g = torch.Generator().manual_seed(0)
names = ["depth"] + ["scale"] * 2 + ["velocity"] * 2 + ["what"] * cfg.what_dim + ["dyn"] * cfg.dynamics_dim
with torch.no_grad():
    for t in range(4):
        b, o = m.filter_step(b, px[:, t], prev[:, t] if cfg.num_actions else None, generator=g)
        p, q, s = cap["p"], cap["q"], cap["s"]
        z = s.z_obj
        lp = torch.distributions.Normal(p.loc, p.scale).log_prob(z)
        lq = torch.distributions.Normal(q.loc, q.scale).log_prob(z)
        vis = s.visible.unsqueeze(-1).float()
        d = ((lp - lq) * vis).sum((0, 1, 2))  # per dim, over visible files
        groups = {}
        for n, v in zip(names, d.tolist()): groups[n] = groups.get(n, 0) + v
        print(t, {k: round(v) for k, v in groups.items()}, "prior what std med", p.scale[..., 5:5 + cfg.what_dim].median().item(),
              "|q what loc| med", q.loc[..., 5:5 + cfg.what_dim].abs().median().item(), "|p what loc - q| max", (p.loc - q.loc)[..., 5:5+cfg.what_dim].abs().max().item())
