"""Does a visible file's state know its sprite's colour clock? A linear probe of the colour's age.

Validation No-Spawn-2 episodes (seeds 30000+), K = 1. Each visible file within 0.1 of a sprite whose
colour has switched at least once is a sample; the label is the steps since the last switch
(0-4: each sprite alternates its colour every 5 steps). A softmax regression (L-BFGS, L2 1e-3) on
the standardised file RNN state h, on `what`, on `dynamics` and, for a model with an appearance
clock, on its state; the first 70 % of the episodes train it, the rest score it (chance ~0.2).

    python benchmarks/diag/clock_probe.py branching_sprites_colour --episodes 40
    python benchmarks/diag/clock_probe.py branching_sprites_clock --episodes 40
"""
import numpy as np
import torch

from common import add_episode_args, add_model_arg, heldout, load_model, make_parser
from torchrl_swb import keys


def fit_predict(x, y, xt, l2=1e-3, classes=5):
    x, xt = torch.tensor(x, dtype=torch.float32), torch.tensor(xt, dtype=torch.float32)
    W = torch.zeros(x.shape[1], classes, requires_grad=True)
    b = torch.zeros(classes, requires_grad=True)
    opt = torch.optim.LBFGS([W, b], max_iter=500)
    target = torch.as_tensor(y)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(x @ W + b, target) + l2 * (W ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return (xt @ W + b).argmax(-1).numpy()


def main() -> None:
    p = make_parser(__doc__)
    add_model_arg(p, default="branching_sprites_colour")
    add_episode_args(p, episodes=40, seed=30000)
    args = p.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.model).eval()
    eps = heldout(args)
    E, T = eps["pixels"].shape[:2]
    fields = ["hidden", keys.WHAT, keys.DYNAMICS] + ([keys.APPEARANCE_CLOCK] if model.appearance_clock is not None else [])
    g = torch.Generator().manual_seed(0)
    col = eps["gt_color"].numpy()
    age = np.full(col.shape, -1)
    for e in range(E):
        for j in range(col.shape[2]):
            last = None
            for t in range(1, T):
                if col[e, t, j] >= 0 and col[e, t - 1, j] >= 0 and col[e, t, j] != col[e, t - 1, j]:
                    last = t
                if last is not None:
                    age[e, t, j] = (t - last) % 5
    X, y, ep = {f: [] for f in fields}, [], []
    with torch.no_grad():
        b = model.init_belief((E,), 1)
        for t in range(T):
            b, _ = model.filter_step(b, eps["pixels"][:, t], None, generator=g)
            files = b[keys.FILES][:, 0]
            pos, vis = files[keys.POSITION], files[keys.VISIBLE]
            for e in range(E):
                for j in range(eps["gt_position"].shape[2]):
                    if not eps["gt_visible"][e, t, j] or age[e, t, j] < 0:
                        continue
                    d = (pos[e] - eps["gt_position"][e, t, j]).norm(dim=-1).masked_fill(~vis[e], 9.0)
                    n = int(d.argmin())
                    if d[n] > 0.1:
                        continue
                    for f in fields:
                        X[f].append(files[f][e, n].numpy().copy())
                    y.append(age[e, t, j])
                    ep.append(e)
    y, ep = np.array(y), np.array(ep)
    train, test = ep < int(E * 0.7), ep >= int(E * 0.7)
    print(f"{len(y)} samples ({int(test.sum())} scored); class shares {np.round(np.bincount(y, minlength=5) / len(y), 3)}")
    for f in fields:
        x = np.stack(X[f])
        x = (x - x[train].mean(0)) / (x[train].std(0) + 1e-6)
        pred = fit_predict(x[train], y[train], x[test])
        print(f"{f:18s} age accuracy {np.mean(pred == y[test]):.3f}")


if __name__ == "__main__":
    main()
