"""The game's posterior ceiling, checked as an expectation, and a belief cache against it by hidden age.

    python benchmarks/diag/game_posterior.py --episodes 200
    python benchmarks/diag/game_posterior.py --episodes 0 --cache outputs/rl_cache/branching_sprites_clock_motion_K10_partial

1. On ``--episodes`` numpy episodes of the game (seeds ``--seed``+; action 0, which changes nothing):
   the greedy-posterior and greedy-oracle episode rewards, and the calibration of
   :func:`torchrl_swb.game.posterior_action_values`: per value bucket, the mean true reward.
2. With ``--cache`` (a belief cache of ``benchmarks/rl.py``): by steps since a sprite was hidden, the
   particle weight with a hidden file within 0.2 of it (x on the world's circle), beside the posterior's probability mass
   within 0.2 (the lanes its unseen branches allow, x exact), on the first ``--cache-episodes``.
"""
import argparse
import itertools

import numpy as np
import torch

from torchrl_swb.envs.branching_sprites import SPEED, lane_y
from torchrl_swb.game import (
    ORACLE,
    ORACLE_FEATURES_PER_SPRITE,
    load_belief_cache,
    posterior_action_values,
    read_branch_bits,
    truth_episodes,
)

AGES = ((1, 5), (6, 10), (11, 15), (16, 20), (21, 25), (26, 30), (31, 40))


def calibration(n: int, seed: int) -> None:
    g = truth_episodes(n, seed=seed)
    v = posterior_action_values(g["position"], g["visible"], g["present"], g["sign"])
    r = g["reward"]
    got = np.take_along_axis(r, v.argmax(-1)[..., None], -1)[..., 0].sum(-1)
    best = r.max(-1).sum(-1)
    se = lambda a: a.std(ddof=1) / np.sqrt(len(a))  # noqa: E731
    print(f"{n} episodes (seeds {seed}-{seed + n - 1}): greedy-posterior {got.mean():+.2f} +- {se(got):.2f}, "
          f"greedy-oracle {best.mean():+.2f} +- {se(best):.2f} (ratio {got.mean() / best.mean():.3f})")
    cells = v[..., 1:] != 0
    print(f"calibration: {int(cells.sum())} nonzero cells; per value with >= 100 cells, the mean true reward:")
    for value in np.unique(np.round(v[..., 1:][cells], 4)):
        m = np.isclose(v[..., 1:], value)
        if m.sum() >= 100:
            t = r[..., 1:][m]
            print(f"  value {value:+.3f}: {int(m.sum()):6d} cells, true {t.mean():+.4f} +- {t.std() / np.sqrt(t.size):.4f}")


def posterior_mass(pos: np.ndarray, vis: np.ndarray) -> dict:
    """Per hidden age: the posterior's mass within 0.2 of the true position. pos [E, T, J, 2], vis [E, T, J]."""
    combos = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
    E, T, J = vis.shape
    mass: dict = {}
    for e, j in itertools.product(range(E), range(J)):
        last = -1
        for t in range(T):
            if vis[e, t, j]:
                last, (x0, y0) = t, pos[e, t, j]
                bits = read_branch_bits(x0, y0)
                known = np.where(bits < 0, 0.0, 2.0 * bits - 1.0)  # +1 down, -1 up, 0 not shown
                continue
            if last < 0:
                continue
            x = x0 + SPEED * (t - last)
            wrapped = x >= 1.0
            x = x - 2.0 if wrapped else x
            kn = np.zeros(3) if wrapped else known
            lanes = combos[np.all((kn == 0) | (combos == kn), 1)]
            y = lane_y(np.full(len(lanes), x), lanes)
            mass.setdefault(t - last, []).append(np.mean(np.hypot(y - pos[e, t, j, 1], x - pos[e, t, j, 0]) < 0.2))
    return mass


def against_cache(path: str, n: int) -> None:
    d = load_belief_cache(path)[:n].clone()
    E, T1 = d.shape
    f = d[ORACLE].reshape(E, T1, -1, ORACLE_FEATURES_PER_SPRITE)
    pos, vis, pres = f[..., :2], f[..., 2] > 0, f[..., 3] > 0
    files = d["belief", "files"]
    w = d["belief", "log_weights"].softmax(-1).unsqueeze(-1)
    hidden_file = ((files["id"] > 0) & ~files["visible"]).unsqueeze(-1)
    delta = files["position"].unsqueeze(-2) - pos[:, :, None, None]  # [E, T, K, N, J, 2]
    delta[..., 0] = torch.remainder(delta[..., 0] + 1.0, 2.0) - 1.0  # x lies on a circle (the world wraps it)
    dist = delta.norm(dim=-1)  # [E, T, K, N, J]
    best = torch.where(hidden_file, dist, torch.full_like(dist, 9.0)).min(-2).values
    weight = ((best < 0.2).float() * w).sum(-2)  # [E, T, J]
    dy = (files["position"][..., 1].unsqueeze(-1) - pos[:, :, None, None, :, 1]).abs()  # [E, T, K, N, J]
    nearest = torch.where(hidden_file, dist, torch.full_like(dist, 9.0)).argmin(-2, keepdim=True)
    dy = dy.gather(-2, nearest).squeeze(-2)  # [E, T, K, J]: each particle's nearest hidden file
    age = torch.zeros(vis.shape, dtype=torch.long)
    for t in range(1, T1):
        age[:, t] = torch.where(~vis[:, t], age[:, t - 1] + 1, 0)
    post = posterior_mass(pos.double().numpy(), vis.numpy())
    print(f"{path}, {E} episodes: by steps hidden, weight with a hidden file within 0.2 | posterior mass within 0.2 "
          f"| median |dy| of each particle's nearest hidden file")
    for lo, hi in AGES:
        m = pres & ~vis & (age >= lo) & (age <= hi)
        p = sum((post.get(a, []) for a in range(lo, hi + 1)), [])
        mk = m.unsqueeze(2).expand_as(dy)
        print(f"  {lo:2d}-{hi:2d}: {int(m.sum()):5d} sprite-steps  belief {float(weight[m].mean()):.3f} | posterior "
              f"{np.mean(p):.3f} | {float(dy[mk].median()):.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--cache", default=None)
    p.add_argument("--cache-episodes", type=int, default=60)
    args = p.parse_args()
    if args.episodes > 0:
        calibration(args.episodes, args.seed)
    if args.cache:
        against_cache(args.cache, args.cache_episodes)


if __name__ == "__main__":
    main()
