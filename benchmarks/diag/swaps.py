"""How often a visible file jumps to the other sprite between two steps (the first 20 training episodes of
data/nospawn2_train, K = 1 and K = 10): the share of visible-to-visible file steps whose nearest
ground-truth object changes, among the proposals and weighted by the particle weights.

    python benchmarks/diag/swaps.py                                   # checkpoints/branching_sprites.pt
    python benchmarks/diag/swaps.py prev.pt --set match_distance_scale=0.1
    python benchmarks/diag/swaps.py --data DATA --episodes 2 --steps 10 --ks 1 2   # a smoke run
"""
import torch

from torchrl_swb import keys
from torchrl_swb.data import load_dataset

from common import add_filter_args, add_model_arg, apply_filter_args, load_model, make_parser


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p)
    add_filter_args(p)
    p.add_argument("--data", default="data/nospawn2_train", help="a recorded No-Spawn-2 dataset (default data/nospawn2_train)")
    p.add_argument("--episodes", type=int, default=20, help="the dataset's first episodes (default 20)")
    p.add_argument("--steps", type=int, default=50, help="steps per episode (default 50)")
    p.add_argument("--ks", type=int, nargs="+", default=[1, 10], help="the K filtered with (default 1 10)")
    args = p.parse_args()
    torch.set_num_threads(1); torch.manual_seed(0)
    m = load_model(args.model).eval()
    apply_filter_args(m, args)
    td = load_dataset(args.data)
    E = args.episodes; px = td["pixels"][:E]; gp = td["gt_position"][:E]
    E = px.shape[0]
    for K in args.ks:
        belief = m.init_belief((E,), K); sw = tot = 0.0; swq = totq = 0
        with torch.no_grad():
            for t in range(args.steps):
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
        print(f"K={K}: swaps among visible->visible file steps: weighted {sw / tot:.3f}, unweighted (proposals) {swq / totq:.3f}"
              if totq else f"K={K}: no visible->visible file steps")


if __name__ == "__main__":
    main()
