"""A reward model on the frozen belief, learnt from bandit feedback, played live: does the belief win the game?

    python benchmarks/diag/reward_model_agent.py --model branching_sprites_clock_motion --k 10 --episodes 20
    for k in 10 3 1; do for s in 0 1 2 3 4; do python benchmarks/diag/reward_model_agent.py --k $k --num-envs 20 \
        --seed $s --out outputs/rma/k${k}_seed$s.json; done; done       # the RL rows' protocol: 5 seeds x 20 episodes
    python benchmarks/diag/reward_model_agent.py --gather outputs/rma/*.json --out benchmarks/results/rl_reward_model.json

Fits ``benchmarks/rl_probe.py``'s probe (a BeliefEncoder and a linear head) on the model's belief
cache (``outputs/rl_cache/<model>_K<k>_partial``, the first 320 of its 400 episodes) from
``--bandit-actions`` random edge actions' rewards per step (what a random policy observes), then acts
greedily on it (action 0, which pays 0, when no edge is predicted to pay) in ``--episodes`` fresh
live episodes of the evaluation seeds (1000 + ``--seed``, as the RL rows' evaluation) through ``SWBTransform``. Prints the mean episode
reward beside the computed greedy-posterior / greedy-oracle rows of the same episodes.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _belief import load_named_swb, model_stem  # noqa: E402
from rl_probe import probe  # noqa: E402

from torchrl_swb import keys  # noqa: E402
from torchrl_swb.game import ACTION_REWARDS, ORACLE, greedy_posterior_rewards, load_belief_cache, make_game_env  # noqa: E402


class Greedy(TensorDictModuleBase):
    def __init__(self, probe_model):
        super().__init__()
        self.probe, self.in_keys, self.out_keys = probe_model, [keys.BELIEF], ["action"]

    @torch.no_grad()
    def forward(self, td):
        value = self.probe(td).clone()
        value[..., 0] = 0.0  # action 0 pays nothing; the head never saw it under bandit feedback
        td.set("action", value.argmax(-1))
        return td


def gather(paths, out) -> None:
    runs = [json.loads(Path(f).read_text()) for f in paths]
    table = {}
    for k in sorted({r["k"] for r in runs}, reverse=True):
        rows = sorted((r for r in runs if r["k"] == k), key=lambda r: r["seed"])
        m = np.array([r["mean"] for r in rows])
        table[f"K={k}"] = {"seeds": [r["seed"] for r in rows], "episodes_per_seed": rows[0]["episodes"],
                           "per_seed": m.tolist(), "mean": float(m.mean()),
                           "se": float(m.std(ddof=1) / np.sqrt(len(m))) if len(m) > 1 else None,
                           "greedy_posterior": float(np.mean([r["greedy_posterior"] for r in rows])),
                           "greedy_oracle": float(np.mean([r["greedy_oracle"] for r in rows])),
                           "probe_argmax": float(np.mean([r["probe"]["argmax_reward"] for r in rows]))}
        t = table[f"K={k}"]
        print(f"K = {k:2d}: {len(m)} seeds x {t['episodes_per_seed']} live episodes: {t['mean']:+.2f} +- {t['se']:.2f} "
              f"(greedy-posterior {t['greedy_posterior']:+.2f}, greedy-oracle {t['greedy_oracle']:+.2f})")
    if out:
        Path(out).write_text(json.dumps({"model": runs[0]["model"], "rows": table}, indent=1))
        print("wrote", out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="branching_sprites_clock_motion", help="a shipped name or a model file")
    p.add_argument("--k", type=int, default=10)
    p.add_argument("--bandit-actions", type=int, default=10)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--num-envs", type=int, default=10)
    p.add_argument("--cache-dir", default=str(ROOT / "outputs" / "rl_cache"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0,
                   help="the probe's seed; the live episodes are those of the RL rows' seed (env seed 1000 + seed)")
    p.add_argument("--out", default=None, help="also write the figures here (json)")
    p.add_argument("--gather", nargs="*", default=None, metavar="JSON",
                   help="run nothing: per K, the mean +- standard error over the seeds of these --out files")
    args = p.parse_args()
    if args.gather is not None:
        return gather(args.gather, args.out)
    torch.set_num_threads(args.threads)
    model, name = load_named_swb(args.model), model_stem(args.model)
    data = load_belief_cache(Path(args.cache_dir) / f"{name}_K{args.k}_partial")[:400].exclude("pixels").clone()
    keep = {}
    row = probe(data, "belief", model.config, iterations=3000, batch_size=256, lr=1e-3, seed=args.seed,
                bandit_actions=args.bandit_actions, keep=keep)
    print(f"probe on the cache (80 held-out episodes): R2 {row['r2']:.3f}, argmax reward {row['argmax_reward']:+.2f} "
          f"+- {row['argmax_reward_se']:.2f}", flush=True)
    policy = Greedy(keep["model"])
    rewards, posterior, oracle = [], [], []
    env = make_game_env(model, num_envs=args.num_envs, num_particles=args.k, seed=1000 + args.seed, max_steps=100)
    try:
        while len(rewards) < args.episodes:
            td = env.rollout(100, policy, auto_reset=True, break_when_any_done=False)
            rewards += td["next", "reward"].reshape(td.shape[0], -1).sum(-1).tolist()
            posterior += greedy_posterior_rewards(td[ORACLE], td[ACTION_REWARDS]).tolist()
            oracle += td[ACTION_REWARDS].max(-1).values.sum(-1).tolist()
            print(f"{len(rewards)} live episodes: mean {np.mean(rewards):+.2f}", flush=True)
    finally:
        env.close()
    r = np.array(rewards[: args.episodes])
    se = r.std(ddof=1) / np.sqrt(len(r))
    print(f"live, {len(r)} episodes (seeds 1000+), {name} K = {args.k}: greedy on the reward model {r.mean():+.2f} +- "
          f"{se:.2f}; greedy-posterior {np.mean(posterior[:len(r)]):+.2f}; greedy-oracle {np.mean(oracle[:len(r)]):+.2f}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"model": name, "k": args.k, "seed": args.seed, "episodes": len(r),
                                              "mean": float(r.mean()), "se": float(se), "probe": row,
                                              "greedy_posterior": float(np.mean(posterior[:len(r)])),
                                              "greedy_oracle": float(np.mean(oracle[:len(r)]))}, indent=1))


if __name__ == "__main__":
    main()
