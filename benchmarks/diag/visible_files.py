"""Visible files per particle along held-out episodes, and each step's weight terms.

    python benchmarks/diag/visible_files.py outputs/fc7/train_state.pt data/foodchase_train ["field=value,..."]

Loads a training state (or a ``model.pt``), applies SWBConfig changes (e.g.
``matched_slot_visible=True`` to see the visibility warm-up's view), filters the dataset's last 4
episodes for 30 steps with K = 4 in eval mode and prints every 5 steps the visible files per
particle beside the ground truth's visible objects, then every 3 steps the likelihood, background,
object, visibility and match terms. Found on Food Chase: the background posterior that reads its
previous state drifted (likelihood +15.9k nats at step 3, -306k by step 27).
"""
import sys, torch
torch.set_num_threads(1)
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.config import SWBConfig
from torchrl_swb.data import load_dataset
state = torch.load(sys.argv[1], weights_only=False)
cfg = SWBConfig.from_dict(state["config"])
cfg = cfg.replace(**eval("dict(" + (sys.argv[3] if len(sys.argv) > 3 else "") + ")"))
m = SWBWorldModel(cfg); m.load_state_dict(state["model"]); m.eval()
print("iteration", state.get("iteration"))
ds = load_dataset(sys.argv[2])[-4:]
px = ds["pixels"][:, :30]
prev = None
if cfg.num_actions:
    act = ds["action"][:, :30]
    prev = torch.cat([torch.zeros_like(act[:, :1]), act[:, :-1]], 1)
for report in ("files", "terms"):
    b = m.init_belief([4], 4); g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for t in range(30):
            b, o = m.filter_step(b, px[:, t], None if prev is None else prev[:, t], generator=g)
            if report == "files" and t % 5 == 4:
                print(f"t={t} visible files/particle {b['files', 'visible'].float().sum(-1).mean():.2f}  "
                      f"gt visible {ds['gt_visible'][:, t].float().sum(-1).mean():.2f}  elbo_term {o.elbo_term.mean():.0f}")
            if report == "terms" and t % 3 == 0:
                print(t, "ll %.0f bg %.0f obj %.0f vis %.0f match %.0f" % (
                    o.log_likelihood.mean(), o.log_ratio_background.mean(), o.log_ratio_obj.sum(-1).mean(),
                    o.log_ratio_vis.sum(-1).mean(), o.log_ratio_match.sum(-1).mean()))
