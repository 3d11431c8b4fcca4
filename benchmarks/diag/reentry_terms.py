"""Who takes a re-appearing sprite at its first visible step (20 held-out episodes, K = 10): a file
hidden at t-1, an inactive one (a birth) or a visible one, the learned match probabilities of the
sprite's slot, and the weight terms of each case (the object term by depth / scale / velocity / what /
dynamics, and the what prior's std).

    CKPT=checkpoints/branching_sprites.pt python benchmarks/diag/reentry_terms.py ["field=value,..."]
"""
import sys, torch, numpy as np, collections
import torchrl_swb.model as M
from torchrl_swb import SWBWorldModel, keys
from torchrl_swb.evaluate import heldout_episodes
torch.set_num_threads(1); torch.manual_seed(0)
import os; m = SWBWorldModel.load(os.environ.get("CKPT", "checkpoints/branching_sprites.pt")).eval()
if len(sys.argv) > 1: m.config = m.config.replace(**eval("dict(" + sys.argv[1] + ")"))
cap = {}
orig_sel = M.select_top_m
def sel(*a, **k):
    s = orig_sel(*a, **k); cap["box"] = s.box; return s
M.select_top_m = sel
osf = M.sample_files
def sf(prior, post, *a, **k):
    r = osf(prior, post, *a, **k)
    pv = k.get("prior_visible") or prior
    lp = lambda z, mu, sd: -0.5 * ((z - mu) / sd) ** 2 - sd.log()
    cap["dims"] = lp(r.z_obj, pv.loc, pv.scale) - lp(r.z_obj, post.loc, post.scale)
    W = slice(5, 37)
    cap["wstat"] = torch.stack((pv.scale[..., W].median(-1).values, post.scale[..., W].median(-1).values, ((r.z_obj - pv.loc) / pv.scale)[..., W].abs().median(-1).values), -1)
    return r
M.sample_files = sf
orig_dist = m._match_distance_term if hasattr(m, "_match_distance_term") else None
omf = m.matcher.forward
def mf(*a, **k):
    l = omf(*a, **k); cap["raw"] = l; return l
m.matcher.forward = mf
eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=20, steps=50, image_size=64)
E = 20; K = 10; px = eps["pixels"]; gp = eps["gt_position"]; gv = eps["gt_visible"]
belief = m.init_belief((E,), K); res = collections.Counter(); terms = collections.defaultdict(list); ph = []; pf = []
with torch.no_grad():
    for t in range(50):
        old = belief[keys.FILES]
        belief, out = m.filter_step(belief, px[:, t])
        if t < 10: continue
        o = old[torch.arange(E)[:, None], out.ancestors]; new = belief[keys.FILES]
        for e in range(E):
            for j in range(gv.shape[2]):
                if not (gv[e, t, j] and not gv[e, t - 1, j] and not gv[e, t - 10:t, j].any()): continue
                # slot nearest to the sprite
                box = cap["box"][e, 1:, :2]; sl = int((box - gp[e, t, j]).norm(dim=-1).argmin()) + 1
                if float((box[sl - 1] - gp[e, t, j]).norm()) > 0.15: res["no slot near"] += K; continue
                probs = cap["raw"][e].softmax(-1)  # raw learned logits [K, N, M+1]
                for k in range(K):
                    hid = (o[keys.ID][e, k] > 0) & ~o[keys.VISIBLE][e, k]; free = o[keys.ID][e, k] == 0
                    if hid.any(): ph.append(float(probs[k][hid, sl].max()))
                    if free.any(): pf.append(float(probs[k][free, sl].max()))
                    # who is visible at the sprite now
                    nv = new[keys.VISIBLE][e, k] & ((new[keys.POSITION][e, k] - gp[e, t, j]).norm(dim=-1) < 0.15)
                    if not nv.any(): res["nobody on it"] += 1; continue
                    n = int(nv.nonzero()[0]); 
                    kind = "hidden file took it" if hid[n] else "free file took it" if free[n] else "visible file took it"
                    res[kind] += 1
                    terms[kind].append([float(out.log_likelihood[e, k]), float(out.log_ratio_obj[e, k, n]), float(out.log_ratio_match[e, k].sum()), float(out.log_ratio_vis[e, k].sum()), float(out.log_increment[e, k]), float(belief[keys.LOG_WEIGHTS][e, k].exp())] + [float(g.sum()) for g in cap["dims"][e, k, n].split((1, 2, 2, 32, 8))] + cap["wstat"][e, k, n].tolist())
print(res)
print("raw learned q of the returning slot: hidden files median", np.median(ph), "p90", np.percentile(ph, 90), "| free files median", np.median(pf), "p90", np.percentile(pf, 90))
for kind, v in terms.items():
    v = np.array(v); print(kind, "median loglik %.0f obj(n) %.1f match %.1f vis %.1f inc %.0f; weight sum %.2f" % (*np.median(v[:, :5], 0), v[:, 5].sum()), "obj by depth/scale/vel/what/dyn", np.median(v[:, 6:11], 0).round(1), "what: prior std, post std, |z-mu|/sd", np.median(v[:, 11:], 0).round(3))
