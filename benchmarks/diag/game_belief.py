"""Does a game belief cache hold where the sprites are? Particle weight with a file on each sprite.

    python benchmarks/diag/game_belief.py outputs/rl_cache/branching_sprites_colour_K10_partial --episodes 40

For every present sprite and step of the first ``--episodes`` cached episodes: the total weight of the
particles that have a *hidden* file within 0.2 of a hidden sprite (a visible file within 0.1 of a
visible one). The positions come from the cache's true-state features (``"oracle"``).
"""
import argparse

import torch

from torchrl_swb.game import ORACLE, ORACLE_FEATURES_PER_SPRITE, load_belief_cache


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cache")
    parser.add_argument("--episodes", type=int, default=40)
    args = parser.parse_args()
    d = load_belief_cache(args.cache)[: args.episodes].clone()
    E, T1 = d.shape
    f = d[ORACLE].reshape(E, T1, -1, ORACLE_FEATURES_PER_SPRITE)
    pos, vis, pres = f[..., :2], f[..., 2] > 0, f[..., 3] > 0
    files = d["belief", "files"]
    w = d["belief", "log_weights"].softmax(-1).unsqueeze(-1)  # [E, T, K, 1]
    active = files["id"] > 0
    dist = (files["position"].unsqueeze(-2) - pos[:, :, None, None]).norm(dim=-1)  # [E, T, K, N, J]
    for name, want_visible, radius, mask in (("hidden", False, 0.2, pres & ~vis), ("visible", True, 0.1, pres & vis)):
        ok = (active & (files["visible"] == want_visible)).unsqueeze(-1)
        best = torch.where(ok, dist, torch.full_like(dist, 9.0)).min(-2).values  # [E, T, K, J]
        weight = ((best < radius).float() * w).sum(-2)  # [E, T, J]
        print(f"{name} sprite steps {int(mask.sum())}: particle weight with a {name} file within {radius}: "
              f"{float(weight[mask].mean()):.3f}")


if __name__ == "__main__":
    main()
