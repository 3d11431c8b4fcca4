"""How much of the Branching Sprites Game does a belief hold? A supervised probe on the frozen belief.

    python benchmarks/rl_probe.py                         # SWB K = 10, 3, 1 of the shipped colour model, and the true state
    python benchmarks/rl_probe.py --quick                 # tiny untrained model, a few episodes (smoke run)

For each belief cache of ``benchmarks/rl.py`` (recorded if missing; ``outputs/rl_cache/``) an
encoder of the kind the agent uses (a :class:`~torchrl_swb.agent.BeliefEncoder` on the belief; an
MLP on the true-state features for the ``oracle`` row) and a linear head regress the game's
reward of every action (``"action_rewards"``, ``[9]``) from what the agent reads at that step,
trained on the first 80 % of the cache's episodes (Adam, MSE) and scored on the other 20 %:

- ``r2``: 1 - SSE / SST over the held-out steps and the 8 edge actions (``--target where``: of
  ``|reward|``, whether hidden sprites sit on the edge, which needs positions but no colour);
- ``argmax_reward``: the mean episode reward of acting on the probe's argmax (what a perfect
  policy on that input could reach at best, up to the probe's capacity), beside the greedy
  ceiling (the true argmax), the posterior ceiling (partially observable game: the argmax of
  :func:`~torchrl_swb.game.posterior_action_values`, every action's expected reward given the
  frames so far, the best any belief can do) and uniform random actions on the same episodes.

``--bandit-actions M``: the probe sees, per training step, only the rewards of M uniformly drawn edge
actions (the feedback an agent gets, M = 10 about the RL rows' 400k frames over the 40k cached
steps), a reward model learnt from experience rather than a read-out of the whole reward vector.

No RL here: the probe says whether the information is in the belief; the RL table says whether an
agent finds it. Writes benchmarks/results/rl_probe.json.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _belief import RESULTS, ROOT, load_named_swb, model_source, model_stem, write  # noqa: E402

from torchrl_swb import SWBConfig, SWBWorldModel, keys  # noqa: E402
from torchrl_swb.agent import BeliefEncoder  # noqa: E402
from torchrl_swb.game import (  # noqa: E402
    ACTION_REWARDS,
    ORACLE,
    cache_meta,
    greedy_posterior_rewards,
    load_belief_cache,
    record_belief_cache,
)


class Probe(nn.Module):
    def __init__(self, kind: str, config: SWBConfig | None, in_features: int, hidden: int = 128):
        super().__init__()
        self.kind = kind
        if kind == "belief":
            self.encoder = BeliefEncoder(config, out_features=hidden, hidden=hidden)
        else:
            self.encoder = nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.head = nn.Linear(hidden, 9)

    def forward(self, td) -> torch.Tensor:
        z = self.encoder.encode(td[keys.BELIEF]) if self.kind == "belief" else self.encoder(td[ORACLE])
        return self.head(torch.relu(z) if self.kind == "belief" else z)


def probe(data, kind: str, config, *, iterations: int, batch_size: int, lr: float, seed: int,
          target: str = "reward", observable: bool = False, bandit_actions: int = 0, keep: dict | None = None) -> dict:
    E, T1 = data.shape
    T = T1 - 1  # the last observation is never acted on
    split = int(0.8 * E)
    steps = data[:, :T]
    train, test = steps[:split].reshape(-1), steps[split:]
    torch.manual_seed(seed)
    in_features = data[ORACLE].shape[-1]
    model = Probe(kind, config, in_features)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    seen = None  # bandit feedback: the (step, edge action) pairs whose reward the learner observed
    if bandit_actions > 0:
        drawn = torch.randint(1, 9, (train.shape[0], bandit_actions), generator=torch.Generator().manual_seed(seed + 2))
        seen = torch.zeros(train.shape[0], 9).scatter_add_(1, drawn, torch.ones(drawn.shape))
    t0 = time.time()
    for it in range(iterations):
        idx = torch.randint(train.shape[0], (batch_size,), generator=g)
        batch = train[idx]
        y = batch[ACTION_REWARDS].abs() if target == "where" else batch[ACTION_REWARDS]
        if seen is None:
            loss = (model(batch) - y)[..., 1:].pow(2).mean()
        else:
            w = seen[idx]
            loss = ((model(batch) - y).pow(2) * w).sum() / w.sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    if keep is not None:
        keep["model"] = model.eval()
    with torch.no_grad():
        flat = test.reshape(-1)
        pred = torch.cat([model(flat[i:i + 4096]) for i in range(0, flat.shape[0], 4096)]).reshape(*test.shape, 9)
    truth = test[ACTION_REWARDS]
    target = truth.abs() if target == "where" else truth
    sse = (pred - target)[..., 1:].pow(2).sum()
    sst = (target[..., 1:] - target[..., 1:].mean()).pow(2).sum()
    collected = truth.gather(-1, pred.argmax(-1, keepdim=True)).squeeze(-1).sum(-1)  # [E_test]
    greedy = truth.max(-1).values.sum(-1)
    rng = torch.Generator().manual_seed(seed + 1)
    random = truth.gather(-1, torch.randint(9, target.shape[:-1] + (1,), generator=rng)).squeeze(-1).sum(-1)
    posterior = torch.as_tensor(greedy_posterior_rewards(test[ORACLE], truth)) if not observable else None
    se = lambda v: float(v.std() / np.sqrt(v.numel())) if v.numel() > 1 else float("nan")  # noqa: E731
    return {"r2": float(1 - sse / sst), "argmax_reward": float(collected.mean()), "argmax_reward_se": se(collected),
            "greedy_ceiling": float(greedy.mean()), "random": float(random.mean()), "test_episodes": int(E - split),
            "greedy_posterior": None if posterior is None else float(posterior.mean()),
            "greedy_posterior_se": None if posterior is None else se(posterior),
            "train_steps": int(train.shape[0]), "final_train_mse": float(loss.detach()), "seconds": round(time.time() - t0, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="branching_sprites_colour", help="a shipped name or a model file")
    parser.add_argument("--ks", type=int, nargs="*", default=[10, 3, 1])
    parser.add_argument("--observability", choices=("partial", "full", "both"), default="both")
    parser.add_argument("--cache-dir", default=str(ROOT / "outputs" / "rl_cache"))
    parser.add_argument("--cache-episodes", type=int, default=400, help="the first episodes of each cache (as rl.py)")
    parser.add_argument("--iterations", type=int, default=3000)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--target", choices=("reward", "where"), default="reward",
                        help="where: regress |reward| (is a hidden sprite on the edge: positions only, no colour)")
    parser.add_argument("--bandit-actions", type=int, default=0,
                        help="> 0: bandit feedback: the probe learns from this many random edge actions' rewards per "
                             "training step (what a random policy would observe), not all nine")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(RESULTS / "rl_probe.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    max_steps = 100
    if args.quick:
        args.ks, args.cache_episodes, args.iterations, max_steps = [2], 10, 20, 20
    kinds = {"both": (False, True), "partial": (False,), "full": (True,)}[args.observability]
    model = SWBWorldModel(SWBConfig.tiny()) if args.quick else load_named_swb(args.model)
    name = "tiny_random" if args.quick else model_stem(args.model)
    rows = {}
    for observable in kinds:
        obs = "full" if observable else "partial"
        for label, k in [("oracle", None)] + [(f"SWB K={k}", k) for k in args.ks]:
            path = Path(args.cache_dir) / (f"truth_{obs}" if k is None else f"{name}_K{k}_{obs}")
            if not (path / "cache.json").exists() or cache_meta(path)["num_episodes"] < args.cache_episodes:
                record_belief_cache(path, None if k is None else model, num_episodes=args.cache_episodes,
                                    num_particles=k or 1, observable=observable, seed=100, num_envs=8,
                                    max_steps=max_steps, pixels=k is None, overwrite=True, progress=not args.quick,
                                    model_name=None if k is None or args.quick else model_source(args.model))
            data = load_belief_cache(path)[: args.cache_episodes]
            if not args.quick:
                data = data.exclude("pixels").clone()  # in RAM: the probe samples steps at random
            row = probe(data, "oracle" if k is None else "belief", None if k is None else model.config,
                        iterations=args.iterations, batch_size=args.batch_size, lr=args.lr, seed=0,
                        target=args.target, observable=observable, bandit_actions=args.bandit_actions)
            key = f"{label} ({'fully' if observable else 'partially'} observable)"
            rows[key] = row
            print(f"{key:40s} R2 {row['r2']:.3f}; argmax reward {row['argmax_reward']:+.2f} +- {row['argmax_reward_se']:.2f} "
                  f"(greedy {row['greedy_ceiling']:+.2f}, "
                  + ("" if row["greedy_posterior"] is None else f"greedy-posterior {row['greedy_posterior']:+.2f}, ")
                  + f"random {row['random']:+.2f}; {row['test_episodes']} held-out "
                  f"episodes; {row['seconds']:.0f} s)", flush=True)
    write({"settings": vars(args) | {"model": name}, "rows": rows}, args.out)


if __name__ == "__main__":
    main()
