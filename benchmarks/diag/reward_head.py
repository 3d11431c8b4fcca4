"""Reward-head settings on one world: the held-out error of a few head sizes and regularisations.

Filters the first ``--episodes`` training episodes once (the transitions are kept in ``--cache``),
then fits one head per setting; the choice is made on the validation error (episodes inside the
training split), the test error printed beside it.

    python benchmarks/diag/reward_head.py maze --episodes 300
"""
import argparse
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from planning import ROOT, WORLDS, load_models  # noqa: E402

from torchrl_swb.data import load_dataset  # noqa: E402
from torchrl_swb.reward import RewardHead, fit_reward_head, reward_transitions  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("world", choices=list(WORLDS))
    p.add_argument("--model", choices=["swb", "aesmc"], default="swb")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--particles", type=int, default=2)
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--cache", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    cache = Path(args.cache or ROOT / "outputs" / "planning" / f"transitions_{args.world}_{args.model}_{args.episodes}")
    A = 5 if args.world == "maze" else 9
    if (cache / "meta.json").exists():
        data = TensorDict.load_memmap(cache)
    else:
        model = load_models(args.world, False)[0 if args.model == "swb" else 1]
        d = load_dataset(ROOT / WORLDS[args.world][3])[: args.episodes]
        t0 = time.time()
        data = reward_transitions(model, d["pixels"], d["action"], d["reward"], d["valid"], num_actions=A,
                                  num_particles=args.particles)
        print(f"{len(data)} transitions in {time.time() - t0:.0f} s")
        data.memmap(cache)
    r = data["reward"]
    print("rewards:", {float(v): int((r == v).sum()) for v in r.unique()})
    for width, wd in ((128, 1e-4), (64, 1e-4), (64, 1e-2), (32, 1e-2)):
        torch.manual_seed(0)
        head = RewardHead(data["now", "x"].shape[-1], data["now", "context"].shape[-1], A, width=width)
        t0 = time.time()
        rep = fit_reward_head(head, data, iterations=args.iterations, weight_decay=wd, progress=False)
        print(f"width {width} weight decay {wd}: validation {rep['validation_mse']:.4f} at {rep['best_iteration']}, "
              f"test {rep['mse']:.4f} (constant {rep['constant_mse']:.4f}, R2 {rep['r2']:.3f}); {time.time() - t0:.0f} s",
              flush=True)


if __name__ == "__main__":
    main()
