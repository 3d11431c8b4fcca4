"""How often a visible file jumps to the other sprite between two steps (20 training episodes of
data/nospawn2_train, K = 1 and K = 10): the share of visible-to-visible file steps whose nearest
ground-truth object changes, among the proposals and weighted by the particle weights.

    python benchmarks/diag/swaps.py checkpoints/branching_sprites.pt ["field=value,..."]
"""
import sys, torch, numpy as np
from torchrl_swb import SWBWorldModel, keys
from torchrl_swb.data import load_dataset
torch.set_num_threads(1); torch.manual_seed(0)
path = sys.argv[1] if len(sys.argv) > 1 else "checkpoints/branching_sprites.pt"
m = SWBWorldModel.load(path).eval()
if len(sys.argv) > 2: m.config = m.config.replace(**eval("dict(" + sys.argv[2] + ")"))
td = load_dataset("data/nospawn2_train")
E = 20; px = td["pixels"][:E]; gp = td["gt_position"][:E]
for K in (1, 10):
    belief = m.init_belief((E,), K); sw = tot = 0.0; swq = totq = 0
    with torch.no_grad():
        for t in range(50):
            old = belief[keys.FILES]
            belief, out = m.filter_step(belief, px[:, t])
            if not t: continue
            anc = out.ancestors  # [E, K]
            o = old[torch.arange(E)[:, None], anc]
            new = belief[keys.FILES]; w = belief[keys.LOG_WEIGHTS].exp()
            keep = o[keys.VISIBLE] & new[keys.VISIBLE] & (o[keys.ID] == new[keys.ID])  # [E, K, N]
            jo = (o[keys.POSITION][..., None, :] - gp[:, t - 1][:, None, None]).norm(dim=-1).argmin(-1)
            jn = (new[keys.POSITION][..., None, :] - gp[:, t][:, None, None]).norm(dim=-1).argmin(-1)
            s = (keep & (jo != jn)).float(); k_ = keep.float()
            sw += float((s.sum(-1) * w).sum()); tot += float((k_.sum(-1) * w).sum())
            swq += int(s.sum()); totq += int(k_.sum())
    print(f"K={K}: swaps among visible->visible file steps: weighted {sw / tot:.3f}, unweighted (proposals) {swq / totq:.3f}")
