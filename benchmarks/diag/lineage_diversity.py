"""Particle diversity under resampling (held-out No-Spawn-2 episodes, K = 10): how many distinct ancestors
the K particles of a step have 1-15 steps back, and the ESS of the weights.

    python benchmarks/diag/lineage_diversity.py                      # checkpoints/branching_sprites.pt, 20 episodes
    python benchmarks/diag/lineage_diversity.py --set hidden_lineage=own
    python benchmarks/diag/lineage_diversity.py --episodes 2 --steps 10 --particles 2   # a smoke run
"""
import numpy as np
import torch

from torchrl_swb.evaluate import filter_episodes

from common import heldout, tracking_setup


def main() -> None:
    args, m = tracking_setup(__doc__, episodes=20)
    eps = heldout(args)
    tr = filter_episodes(m, eps["pixels"], num_particles=args.particles)
    anc = tr["ancestors"].numpy(); lw = tr["log_weights"].numpy()
    # distinct lineages over the last h steps
    E, T, K = anc.shape
    for h in (1, 3, 5, 10, 15):
        d = []
        for e in range(E):
            for t in range(h, T):
                idx = np.arange(K)
                for s in range(t, t - h, -1):
                    idx = anc[e, s][idx]
                d.append(len(set(idx.tolist())))
        if d:
            print("distinct ancestors", h, "steps back: median", np.median(d), "mean", np.mean(d))
        else:
            print("distinct ancestors", h, "steps back: none (episodes too short)")
    w = np.exp(lw); ess = 1 / (w ** 2).sum(-1)
    print("ESS median", np.median(ess), "p10/p90", np.percentile(ess, [10, 90]))


if __name__ == "__main__":
    main()
