"""Monte Carlo planning on the belief (the paper's Table 1): random shooting and MCTS-lite.

    python benchmarks/planning.py --world maze                       # every row, 50 episodes each (resumable)
    python benchmarks/planning.py --world maze --rows random swb_K10_rs --episodes 10
    python benchmarks/planning.py --world all --gather                # the table, json and figure from what ran
    python benchmarks/planning.py --quick                             # tiny untrained models, a smoke run

Rows (``--rows``; ``ROWS``): ``random`` (uniform actions); ``true_rs`` / ``true_mcts`` (the planners
over copies of the real env's world, ``env.simulation``: what a perfect world model gives at the
same budget); ``swb_K{1,10,30}_{rs,mcts}`` (the shipped SWB model of the world, its belief of K
particles from :class:`~torchrl_swb.transform.SWBTransform`, futures imagined by
:class:`~torchrl_swb.imagination.ImaginationEnv`); ``aesmc_K{10,30}_{rs,mcts}`` (the shipped AESMC
baseline, same data and budget). Every planner row gets the same simulation budget per decision
(``--futures`` futures of ``--depth`` steps, discount ``--gamma``), whatever K: futures start from
particles drawn by weight.

Reward heads: each world model's :class:`~torchrl_swb.reward.RewardHead` is fitted once on the
world's recorded random-policy training episodes (``--head-episodes`` of the pretraining dataset,
recorded if missing), the model frozen, and stored in ``OUT/heads/`` (the shipped ones in
``checkpoints/`` are used when present); its held-out squared error beside a constant predictor's
goes into the json.

Episodes: reset seeds ``--seed`` + i (20000+ by default, seeds no pretraining or tuning used; 25000+
for choosing settings), ``--max-steps`` steps or until the env ends the episode. Each episode is
one line of ``OUT/WORLD/ROW.jsonl`` (return, steps, seconds per decision); the rows take turns
episode by episode, and a rerun skips the seeds already there, so a killed run resumes. ``--gather`` writes ``benchmarks/results/planning.json`` and
``planning.png`` (mean ± standard error per row).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _belief import RESULTS, ROOT, write  # noqa: E402

from torchrl_swb import SWBConfig, SWBWorldModel  # noqa: E402
from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel  # noqa: E402
from torchrl_swb.imagination import ImaginationEnv  # noqa: E402
from torchrl_swb.planner import BeliefSimulator, MCTSPlanner, RandomShootingPlanner, TrueSimulator  # noqa: E402
from torchrl_swb.reward import (RewardHead, fit_reward_head, load_reward_head, reward_transitions,  # noqa: E402
                                save_reward_head)

#: world -> (env id, SWB checkpoint, AESMC checkpoint, training dataset, its pretraining config)
WORLDS = {
    "maze": ("swb/Maze-v0", "maze", "aesmc_maze", "data/maze_train", "pretrain_maze"),
    "foodchase": ("swb/FoodChase3D-v0", "foodchase", "aesmc_foodchase", "data/foodchase_train", "pretrain_foodchase"),
}
ROWS = (["random", "true_rs", "true_mcts"] + [f"swb_K{k}_{p}" for p in ("rs", "mcts") for k in (1, 10, 30)]
        + [f"aesmc_K{k}_{p}" for p in ("rs", "mcts") for k in (10, 30)])
#: the paper's Table 1 (average total reward), for the README beside ours
PAPER = {"maze": {"random": -5.69, "aesmc_K10": -3.62, "aesmc_K30": -3.24, "swb_K1": -3.38, "swb_K10": -2.41,
                  "swb_K30": -1.32},
         "foodchase": {"random": -3.39, "aesmc_K10": 6.27, "aesmc_K30": 7.54, "swb_K1": 7.15, "swb_K10": 10.42,
                       "swb_K30": 12.13}}


def parse_row(row: str) -> tuple[str, int | None, str | None]:
    """``(kind, K, planner)`` of a row name: kind random | true | swb | aesmc, planner rs | mcts."""
    if row == "random":
        return "random", None, None
    parts = row.split("_")
    if parts[0] == "true" and len(parts) == 2:
        return "true", None, parts[1]
    if len(parts) == 3 and parts[0] in ("swb", "aesmc") and parts[1].startswith("K") and parts[2] in ("rs", "mcts"):
        return parts[0], int(parts[1][1:]), parts[2]
    raise ValueError(f"row must be one of {ROWS} (or kind_K<k>_rs|mcts), got {row!r}")


class Timed(TensorDictModuleBase):
    """A policy that records how long each of its decisions took."""

    def __init__(self, policy):
        super().__init__()
        self.policy, self.in_keys, self.out_keys = policy, policy.in_keys, policy.out_keys
        self.seconds: list[float] = []

    def forward(self, td):
        t0 = time.perf_counter()
        out = self.policy(td)
        self.seconds.append(time.perf_counter() - t0)
        return out


def head_name(world: str, which: str, swb: str | None = None) -> str:
    """The reward head's file stem: ``<world>_<which>_reward``, or ``<swb>_reward`` for ``--swb``."""
    return f"{swb}_reward" if which == "swb" and swb else f"{world}_{which}_reward"


def load_models(world: str, quick: bool, swb_name: str | None = None):
    if quick:
        torch.manual_seed(0)
        A = 5 if world == "maze" else 9
        return (SWBWorldModel(SWBConfig.tiny(num_actions=A)).eval(),
                AESMCWorldModel(AESMCConfig.tiny(num_actions=A)).eval())
    _, swb, aesmc, _, _ = WORLDS[world]
    swb = swb_name or swb
    from torchrl_swb.pretrained import checkpoint_path

    return SWBWorldModel.from_pretrained(swb).eval(), AESMCWorldModel.load(checkpoint_path(aesmc)).eval()


def training_episodes(world: str, args):
    """The head's training data: the world's pretraining dataset (recorded if missing), or fresh episodes."""
    env_id, _, _, path, _ = WORLDS[world]
    if args.quick:
        from torchrl_swb.evaluate import heldout_episodes

        eps = heldout_episodes(env_id, num_episodes=3, steps=8, image_size=32, seed=90000)
        act = torch.cat((eps["action"][:, 1:], torch.zeros_like(eps["action"][:, :1])), 1)  # a_t from a_{t-1}
        return eps["pixels"], act, torch.zeros(act.shape), None
    from torchrl_swb.data import load_dataset, record_dataset

    if not (ROOT / path).exists():
        record_dataset(env_id, ROOT / path, num_episodes=500, max_steps=100, num_envs=2, seed=1000,
                       env_kwargs={"image_size": 64})
    d = load_dataset(ROOT / path)[: args.head_episodes]
    return d["pixels"], d["action"], d["reward"], d["valid"]


def reward_head(world: str, which: str, model, args, out: Path):
    """The world model's reward head: shipped, or fitted here once (cached in OUT/heads)."""
    name = head_name(world, which, args.swb)
    shipped = ROOT / "checkpoints" / f"{name}.pt"
    cached = out / "heads" / f"{name}.pt"
    for path in ([] if args.quick else [shipped]) + [cached]:
        if path.exists():
            head, meta = load_reward_head(path)
            return head, meta
    A = 5 if world == "maze" else 9
    t0 = time.time()
    transitions = out / f"transitions_{name.removesuffix('_reward')}_{args.head_episodes}"  # what benchmarks/diag/reward_head.py keeps
    if not args.quick and (transitions / "meta.json").exists():
        from tensordict import TensorDict

        data = TensorDict.load_memmap(transitions).clone()
    else:
        px, act, rew, valid = training_episodes(world, args)
        data = reward_transitions(model, px, act, rew, valid, num_actions=A, num_particles=args.head_particles,
                                  seed=0, progress=not args.quick)
        if not args.quick:
            data.memmap(transitions)
    torch.manual_seed(0)
    head = RewardHead.for_model(model, A, width=args.head_width)
    report = fit_reward_head(head, data, iterations=20 if args.quick else args.head_iterations,
                             weight_decay=args.head_weight_decay, eval_every=5 if args.quick else 100,
                             progress=not args.quick)
    report["seconds"] = time.time() - t0
    report["episodes"] = int(data["episode"].unique().numel())
    report.pop("curve")
    print(f"{name}: held-out mse {report['mse']:.4f} (constant {report['constant_mse']:.4f}, R2 {report['r2']:.3f}) "
          f"on {report['test_transitions']} transitions; {report['seconds']:.0f} s")
    save_reward_head(head, cached, world=world, model=which, report=report)
    return head, {"world": world, "model": which, "report": report}


def make_policy(kind, K, planner, model, head, base_env, args, A: int, seed: int):
    if kind == "random":
        return None
    if kind == "true":
        sim = TrueSimulator(base_env._env)
    else:
        sim = BeliefSimulator(ImaginationEnv(model, head, num_actions=A, num_particles=K, seed=seed))
    cls = RandomShootingPlanner if planner == "rs" else MCTSPlanner
    kw = {} if planner == "rs" else {"tree_depth": args.tree_depth, "wave": args.wave}
    return cls(sim, num_actions=A, num_futures=args.futures, depth=args.depth, gamma=args.gamma, seed=seed, **kw)


def run_episode(world: str, row: str, seed: int, models, heads, args) -> dict:
    from torchrl.envs import TransformedEnv

    from torchrl_swb.envs import make_torchrl_env
    from torchrl_swb.transform import SWBTransform

    env_id = WORLDS[world][0]
    kind, K, planner = parse_row(row)
    A = 5 if world == "maze" else 9
    kwargs = {"max_steps": args.max_steps}
    if args.quick:
        kwargs["image_size"] = 32
    base = make_torchrl_env(env_id, ground_truth=False, **kwargs)
    model = head = None
    if kind in ("swb", "aesmc"):
        model, head = models[kind], heads[kind]
        env = TransformedEnv(base, SWBTransform(model, num_particles=K, seed=seed))
    else:
        env = base
    try:
        env.set_seed(seed)
        torch.manual_seed(seed)
        policy = make_policy(kind, K, planner, model, head, base, args, A, seed)
        timed = Timed(policy) if policy is not None else None
        t0 = time.time()
        td = env.rollout(args.max_steps, timed, break_when_any_done=True)
        wall = time.time() - t0
        rewards = td["next", "reward"].flatten()
        return {"seed": seed, "return": float(rewards.sum()), "steps": int(rewards.numel()), "wall_s": wall,
                "decision_s": float(np.median(timed.seconds)) if timed is not None and timed.seconds else 0.0}
    finally:
        env.close()


def run(args) -> None:
    out = Path(args.out_dir)
    worlds = list(WORLDS) if args.world == "all" else [args.world]
    rows = args.rows or ROWS
    for r in rows:
        parse_row(r)
    for world in worlds:
        need = {parse_row(r)[0] for r in rows}
        swb, aesmc = load_models(world, args.quick, args.swb)
        models = {"swb": swb, "aesmc": aesmc}
        heads = {k: reward_head(world, k, models[k], args, out)[0] for k in ("swb", "aesmc") if k in need}
        (out / world).mkdir(parents=True, exist_ok=True)
        done = {}
        for row in rows:
            path = out / world / f"{row}.jsonl"
            done[row] = {json.loads(line)["seed"] for line in path.read_text().splitlines()} if path.exists() else set()
        for i in range(args.episodes):  # round robin over the rows: a run stopped early has every row's first episodes
            seed = args.seed + i
            for row in rows:
                if seed in done[row]:
                    continue
                rec = run_episode(world, row, seed, models, heads, args)
                rec.update(futures=args.futures, depth=args.depth, gamma=args.gamma, max_steps=args.max_steps)
                with (out / world / f"{row}.jsonl").open("a") as f:
                    f.write(json.dumps(rec) + "\n")
                print(f"{world} {row} seed {seed}: return {rec['return']:+.3f} in {rec['steps']} steps, "
                      f"{rec['decision_s']:.3f} s a decision (episode {i + 1}/{args.episodes})", flush=True)


def gather(args) -> dict:
    out = Path(args.out_dir)
    result = {"futures": args.futures, "depth": args.depth, "gamma": args.gamma, "max_steps": args.max_steps,
              "seed": args.seed, "paper": PAPER, "worlds": {}}
    for world in WORLDS:
        rows = {}
        for row in ROWS:
            path = out / world / f"{row}.jsonl"
            if not path.exists():
                continue
            recs = [json.loads(line) for line in path.read_text().splitlines()]
            recs = [r for r in recs if r["seed"] >= args.seed]
            if not recs:
                continue
            ret = np.array([r["return"] for r in recs])
            rows[row] = {"episodes": len(recs), "mean": float(ret.mean()), "std": float(ret.std()),
                         "sem": float(ret.std(ddof=1) / np.sqrt(len(ret))) if len(ret) > 1 else float("nan"),
                         "decision_s": float(np.median([r["decision_s"] for r in recs])),
                         "steps": float(np.mean([r["steps"] for r in recs]))}
        heads = {}
        for which in ("swb", "aesmc"):
            name = head_name(world, which, args.swb)
            for p in (ROOT / "checkpoints" / f"{name}.pt", out / "heads" / f"{name}.pt"):
                if p.exists():
                    heads[which] = load_reward_head(p)[1].get("report")
                    break
        if rows:
            result["worlds"][world] = {"rows": rows, "reward_heads": heads}
    return result


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    worlds = list(result["worlds"])
    if not worlds:
        return
    fig, axes = plt.subplots(1, len(worlds), figsize=(6 * len(worlds), 4), squeeze=False)
    for ax, world in zip(axes[0], worlds):
        rows = result["worlds"][world]["rows"]
        names = [r for r in ROWS if r in rows]
        ax.bar(range(len(names)), [rows[n]["mean"] for n in names], yerr=[rows[n]["sem"] for n in names],
               color=["grey" if n == "random" else "tab:green" if n.startswith("true") else
                      "tab:blue" if n.startswith("swb") else "tab:orange" for n in names])
        ax.set_xticks(range(len(names)), names, rotation=60, ha="right")
        ax.set_title(f"{world}: return per episode (mean ± s.e.)")
        ax.axhline(0, color="k", lw=0.5)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", choices=[*WORLDS, "all"], default="maze")
    p.add_argument("--rows", nargs="+", default=None, help=f"default: all of {ROWS}")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--futures", type=int, default=40, help="simulated futures per decision, every K (default 40)")
    p.add_argument("--depth", type=int, default=6, help="steps per future (default 6)")
    p.add_argument("--gamma", type=float, default=0.9)
    p.add_argument("--tree-depth", type=int, default=2, help="MCTS-lite: action levels in the tree")
    p.add_argument("--wave", type=int, default=10, help="MCTS-lite: simulations run together")
    p.add_argument("--seed", type=int, default=20000, help="first reset seed (20000: the table; 25000: validation)")
    p.add_argument("--head-episodes", type=int, default=300, help="training episodes of the reward heads")
    p.add_argument("--head-particles", type=int, default=2)
    p.add_argument("--head-iterations", type=int, default=1500)
    p.add_argument("--head-width", type=int, default=128)
    p.add_argument("--head-weight-decay", type=float, default=1e-4)
    p.add_argument("--swb", default=None,
                   help="a pretrained SWB model to plan with instead of the world's (e.g. maze_motion); "
                        "its reward head is <name>_reward (fitted once if not shipped); use its own --out-dir")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out-dir", default=str(ROOT / "outputs" / "planning"))
    p.add_argument("--gather", action="store_true", help="write the table from the runs there are")
    p.add_argument("--quick", action="store_true", help="tiny untrained models, 2 episodes of 6 steps (a smoke run)")
    p.add_argument("--out", default=None,
                   help="the table's json (and png beside it); default benchmarks/results/planning.json for the "
                        "default --out-dir, else OUT_DIR/planning.json (a side run never overwrites the table)")
    args = p.parse_args(argv)
    if args.swb is not None:
        from torchrl_swb.pretrained import list_pretrained

        if args.swb not in list_pretrained():
            p.error(f"--swb must be one of {list_pretrained()}, got {args.swb!r}")
        if args.world == "all":
            p.error("--swb needs one --world (the model is one world's)")
    torch.set_num_threads(args.threads)
    if args.quick:
        import tempfile

        args.episodes, args.max_steps, args.futures, args.depth = 2, 6, 10, 2
        if args.out_dir == str(ROOT / "outputs" / "planning"):
            args.out_dir = tempfile.mkdtemp(prefix="swb_planning_quick_")
    if args.out is None:
        default_dir = args.out_dir == str(ROOT / "outputs" / "planning")
        args.out = str(RESULTS / "planning.json") if default_dir else str(Path(args.out_dir) / "planning.json")
    if not args.gather:
        run(args)
    result = gather(args)
    if not result["worlds"]:  # e.g. --episodes 0 (the reward heads alone): nothing to tabulate, the table is kept
        print(f"no episodes under {args.out_dir}: {args.out} is not written")
        return
    for world, w in result["worlds"].items():
        for row, r in w["rows"].items():
            print(f"{world:10s} {row:16s} {r['mean']:+8.3f} ± {r['sem']:.3f} ({r['episodes']} episodes, "
                  f"{r['decision_s']:.3f} s a decision)")
    write(result, args.out)
    plot(result, Path(args.out).with_suffix(".png"))


if __name__ == "__main__":
    main()
