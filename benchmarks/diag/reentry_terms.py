"""Who takes a re-appearing sprite at its first visible step (held-out No-Spawn-2 episodes, K = 10): a file
hidden at t-1, an inactive one (a birth) or a visible one, the learned match probabilities of the
sprite's slot, and the weight terms of each case (the object term by depth / scale / velocity / what /
dynamics, and the what prior's std).

Counts sprites back after at least 10 hidden steps (first visible step >= 10).

    python benchmarks/diag/reentry_terms.py                           # checkpoints/branching_sprites.pt, 20 episodes
    python benchmarks/diag/reentry_terms.py prev.pt --set match_distance_scale=0.1 --set hidden_lineage=own \\
        --set imagination_velocity_std=0.05 --set velocity_smoothing=0.8 --set wrap_x=true --set match_carried_first=true
    python benchmarks/diag/reentry_terms.py --episodes 2 --steps 30 --particles 2   # a smoke run
"""
import collections

import numpy as np
import torch

from torchrl_swb import keys

from common import heldout, tracking_setup


def main() -> None:
    args, m = tracking_setup(__doc__, episodes=20)
    torch.manual_seed(0)
    m.eval()
    cfg = m.config
    # capture, at each step, the slots' boxes, the file draw's terms and the matcher's raw logits
    cap = {}
    bf = m.belief_filter()
    encode, draw = bf.slots.encode, bf.sample.draw

    def captured_encode(x):
        cells, slots = encode(x); cap["box"] = slots.box
        return cells, slots

    def captured_draw(prior, post, *a, **k):
        r = draw(prior, post, *a, **k)
        pv = k.get("prior_visible") or prior
        lp = lambda z, mu, sd: -0.5 * ((z - mu) / sd) ** 2 - sd.log()  # noqa: E731
        cap["dims"] = lp(r.z_obj, pv.loc, pv.scale) - lp(r.z_obj, post.loc, post.scale)
        W = slice(5, 5 + cfg.what_dim)
        cap["wstat"] = torch.stack((pv.scale[..., W].median(-1).values, post.scale[..., W].median(-1).values,
                                    ((r.z_obj - pv.loc) / pv.scale)[..., W].abs().median(-1).values), -1)
        return r

    bf.slots.encode, bf.sample.draw = captured_encode, captured_draw
    m.matcher.register_forward_hook(lambda module, inputs, logits: cap.__setitem__("raw", logits))
    eps = heldout(args)
    E, T, K = args.episodes, args.steps, args.particles
    px = eps["pixels"]; gp = eps["gt_position"]; gv = eps["gt_visible"]
    belief = m.init_belief((E,), K); res = collections.Counter(); terms = collections.defaultdict(list); ph = []; pf = []
    with torch.no_grad():
        for t in range(T):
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
                        n = int(nv.nonzero()[0])
                        kind = "hidden file took it" if hid[n] else "free file took it" if free[n] else "visible file took it"
                        res[kind] += 1
                        terms[kind].append([float(out.log_likelihood[e, k]), float(out.log_ratio_obj[e, k, n]),
                                            float(out.log_ratio_match[e, k].sum()), float(out.log_ratio_vis[e, k].sum()),
                                            float(out.log_increment[e, k]), float(belief[keys.LOG_WEIGHTS][e, k].exp())]
                                           + [float(g.sum()) for g in cap["dims"][e, k, n].split((1, 2, 2, cfg.what_dim, cfg.dynamics_dim))]
                                           + cap["wstat"][e, k, n].tolist())
    print(res)
    if not (ph or pf):
        print("no sprite came back after 10 hidden steps")
        return
    q = lambda v: (np.median(v), np.percentile(v, 90)) if v else (None, None)  # noqa: E731
    print("raw learned q of the returning slot: hidden files median", q(ph)[0], "p90", q(ph)[1],
          "| free files median", q(pf)[0], "p90", q(pf)[1])
    for kind, v in terms.items():
        v = np.array(v)
        print(kind, "median loglik %.0f obj(n) %.1f match %.1f vis %.1f inc %.0f; weight sum %.2f" % (*np.median(v[:, :5], 0), v[:, 5].sum()),
              "obj by depth/scale/vel/what/dyn", np.median(v[:, 6:11], 0).round(1),
              "what: prior std, post std, |z-mu|/sd", np.median(v[:, 11:], 0).round(3))


if __name__ == "__main__":
    main()
