"""Average episode reward against frames on the Branching Sprites Game (the seed's Fig. 7, left),
calibrated between a floor and a ceiling.

    python benchmarks/rl.py                      # full grid (sizes below), resumable
    python benchmarks/rl.py --jobs 2             # two runs at a time (one thread each)
    python benchmarks/rl.py --quick              # tiny untrained models, a few hundred frames (smoke run)
    python benchmarks/rl.py --reverse            # a second process beside a first: from the grid's end
    python benchmarks/rl.py --gather             # run nothing: rl.json / rl.png from the kept runs so far
    python benchmarks/rl.py --tune               # choose the A2C settings on the oracle row (validation seeds)
    python benchmarks/rl.py --algo ppo           # the second table: PPO (examples/ppo.py), oracle and SWB rows

Rows, every one trained by ``examples/a2c.py`` with the same A2C settings (:data:`TUNED`, chosen by
``--tune`` on the ``oracle`` row only, on validation seeds) and frame budget, on the partially
observable game and the fully observable one (``env.observable=true``), ``--seeds`` seeds each:

- ``oracle``: the game's true state (``agent.input=oracle``, :mod:`torchrl_swb.game`): the ceiling
  a perfect belief gives at this budget;
- ``lstm``: the frames through a CNN -> LSTM (``agent.input=lstm``,
  :mod:`torchrl_swb.baselines.pixel_lstm`): what a TorchRL user would pick for a POMDP without this plug-in;
- ``SWB K = 10, 3, 1``: the belief of the shipped world model (``--model``, frozen);
- ``DVRL`` (``examples/dvrl.py``: AESMC trained with the A2C loss) live, at ``--dvrl-frames``.

Computed, not trained, and printed with every table: ``greedy-oracle`` (each step the best action
of the true state), ``greedy-posterior`` (each step the best action in expectation given the frames
seen so far, :func:`torchrl_swb.game.posterior_action_values`: the ceiling of any belief of the
partially observable game) and ``random`` (uniform actions), on the evaluation seeds.

The game's actions change nothing in the world, so every row but DVRL trains on a **belief cache**
(``outputs/rl_cache/``, recorded once per (what the agent reads, K, observability) by
:func:`torchrl_swb.game.record_belief_cache`; every row trains on the same ``--cache-episodes``
episodes, those of seeds 100+) and
evaluates live (``logger.num_test_episodes`` fresh episodes per point, seeds 1000+). Every run
writes its outputs under ``--runs`` (an ignored folder) and its ``summary.json`` is copied to
``--keep`` (``benchmarks/results/rl_runs/``, committed, a few KB a run); a run whose kept summary
of the same budget exists is not run again, so the grid resumes after an interruption, also on a
fresh clone in a later session, and a run killed half-way goes on from its last checkpoint
(``resume=true``) when its ``--runs`` folder is still there. ``--rows``, ``--ks`` and
``--observability`` run part of the grid (rl.json and rl.png then hold that part; a last call with
the defaults gathers every kept run). The curve of a row is the greedy evaluation reward averaged
over seeds, shaded by the standard error. Writes benchmarks/results/rl.json and rl.png with the
frame budget and every setting used.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _belief import (  # noqa: E402
    RESULTS,
    ROOT,
    is_model_file,
    load_named_swb,
    model_source,
    model_stem,
    pyplot,
    save_figure,
    write,
)

EXAMPLES = ROOT / "examples"


#: A2C settings of every row, chosen on the oracle row by --tune (benchmarks/results/rl_tuning.json;
#: docs/experiments/rl.md): the game is a contextual bandit (a step's reward depends on that step's
#: state and action only, and actions change nothing), so the discount and GAE's lambda are 0
TUNED = {"loss.gamma": 0.0, "loss.gae_lambda": 0.0, "optim.lr": 1e-3, "loss.entropy_coeff": 0.01,
         "env.num_envs": 8, "collector.frames_per_batch": 160}
#: ``--algo ppo`` (the second table): A2C's tuned settings carried over, with PPO's own (examples/ppo.yaml:
#: 4 epochs a batch, clipping 0.2, advantages normalised per minibatch) and minibatches of 40 frames
PPO_TUNED = {**TUNED, "loss.mini_batch_size": 40}
#: the frame budget of every cached row: twice the frames the tuned oracle row took to reach 80 % of the
#: greedy ceiling on the validation seeds (rl_tuning.json: 5 validation seeds per tied candidate)
BUDGET = 400_000
#: the candidates --tune tries (each a change to TUNE_BASE), on validation seeds
TUNE_BASE = {"loss.gamma": 0.0, "loss.gae_lambda": 0.0, "optim.lr": 1e-3, "loss.entropy_coeff": 0.01,
             "env.num_envs": 32, "collector.frames_per_batch": 640}
TUNE_FRAMES, TUNE_INTERVAL, TUNE_CACHE_EPISODES = 500_000, 50_000, 1000
TUNE_GRID = [
    {},
    {"optim.lr": 3e-3},
    {"optim.lr": 3e-4},
    {"loss.entropy_coeff": 0.001},
    {"env.num_envs": 8, "collector.frames_per_batch": 160},  # 4x the updates per frame
    {"loss.gamma": 0.99, "loss.gae_lambda": 0.95, "optim.lr": 3e-4},  # examples/a2c.yaml's own
]
ROWS = ("oracle", "lstm", "swb", "dvrl")
DEFAULT_MODEL = "branching_sprites_colour"


def grid(args) -> list[dict]:
    rows = []
    if "oracle" in args.rows:
        rows.append({"label": "oracle", "script": f"{args.algo}.py", "overrides": ["agent.input=oracle"], "cache": "truth"})
    if "lstm" in args.rows and args.algo == "a2c":  # the pixel LSTM recipe is A2C's (examples/ppo.py has none)
        rows.append({"label": "lstm", "script": "a2c.py", "overrides": ["agent.input=lstm"], "cache": "truth"})
    if "swb" in args.rows:
        source = (f"world_model.checkpoint={Path(args.model).resolve()}" if is_model_file(args.model)
                  else f"world_model.pretrained={args.model}")
        rows += [{"label": f"SWB K={k}", "script": f"{args.algo}.py", "cache": ("swb", k),
                  "overrides": [source, f"world_model.num_particles={k}"]}
                 for k in args.ks]
    if "dvrl" in args.rows and (EXAMPLES / "dvrl.py").exists() and not args.no_dvrl:
        rows.append({"label": "DVRL", "script": "dvrl.py", "overrides": [], "cache": None})
    runs = []  # seed-major: every row and observability gets seed 0 before any gets seed 1
    kinds = {"both": (False, True), "partial": (False,), "full": (True,)}[args.observability]
    for seed in range(args.seeds):
        for observable in kinds:
            for row in rows:
                name = f"{row['label'].replace(' ', '_').replace('=', '')}/{'full' if observable else 'partial'}/seed{seed}"
                runs.append({**row, "observable": observable, "seed": seed, "name": name})
    return runs


def cache_path(run: dict, args) -> Path | None:
    """The belief cache a run trains on (None: it trains live)."""
    obs = "full" if run["observable"] else "partial"
    if run["cache"] is None:
        return None
    if run["cache"] == "truth":
        return Path(args.cache_dir) / f"truth_{obs}"
    _, k = run["cache"]
    return Path(args.cache_dir) / f"{model_name(args)}_K{k}_{obs}"


def model_name(args) -> str:
    """The SWB rows' model in cache names: a shipped name, or a model file's stem."""
    return "tiny_random" if args.quick else model_stem(args.model)


def ensure_caches(runs: list[dict], args) -> None:
    """Record every cache the runs need that is not there yet (its cache.json is written last)."""
    from torchrl_swb.game import cache_meta, record_belief_cache

    todo = {}
    for run in runs:
        path = cache_path(run, args)
        if path is not None:
            todo[path] = run
    for path, run in todo.items():
        try:
            meta = cache_meta(path)
            if meta["num_episodes"] >= args.cache_episodes and meta["max_steps"] == args.max_steps:
                continue  # a larger cache of the same seeds holds these episodes first
        except (FileNotFoundError, ValueError):
            pass
        model, k = None, None
        if run["cache"] != "truth":
            from torchrl_swb import SWBConfig, SWBWorldModel

            k = run["cache"][1]
            model = SWBWorldModel(SWBConfig.tiny()) if args.quick else load_named_swb(args.model)
        t0 = time.time()
        torch.set_num_threads(args.threads)
        record_belief_cache(path, model, num_episodes=args.cache_episodes, num_particles=k or 1,
                            observable=run["observable"], seed=100, num_envs=8, max_steps=args.max_steps,
                            pixels=run["cache"] == "truth", overwrite=True, progress=not args.quick,
                            model_name=None if model is None or args.quick else model_source(args.model))
        print(f"cache {path}: {args.cache_episodes} episodes in {time.time() - t0:.0f} s", flush=True)


def resumable(out: Path) -> bool:
    """Whether a killed run left a checkpoint it can continue from (one holding its curves)."""
    path = out / "checkpoint.pt"
    if not path.is_file():
        return False
    try:
        return "record" in torch.load(path, weights_only=True, map_location="cpu")
    except Exception:  # a torn or foreign file: run again from the start
        return False


def settings(args) -> dict:
    """The settings of every row: TUNED (``--algo ppo``: PPO_TUNED), with --set's changes."""
    base = PPO_TUNED if getattr(args, "algo", "a2c") == "ppo" else TUNED
    return {**base, **dict(kv.split("=", 1) for kv in args.set)}


def command(run: dict, args, *, resume: bool = False) -> list[str]:
    out = Path(args.runs) / run["name"]
    frames = args.dvrl_frames if run["script"] == "dvrl.py" else args.frames
    cmd = [sys.executable, str(EXAMPLES / run["script"]), *run["overrides"], f"env.observable={str(run['observable']).lower()}",
           f"env.seed={run['seed'] + args.seed_offset}", f"collector.total_frames={frames}",
           f"logger.test_interval={args.test_interval}", f"logger.num_test_episodes={args.test_episodes}",
           f"logger.out={out}", "logger.progress=false", "logger.backend=csv", f"threads={args.threads}",
           f"env.max_steps={args.max_steps}"]
    if run["script"] in ("a2c.py", "ppo.py"):
        cmd += [f"{k}={v}" for k, v in settings(args).items()]
        path = cache_path(run, args)
        if path is not None:
            cmd += [f"env.cache={path}", f"env.cache_episodes={args.cache_episodes}"]
    if resume:
        cmd.append("resume=true")
    if args.quick:
        cmd += ["env.batched=serial", "env.num_envs=2", "collector.frames_per_batch=20"]
        if run["script"] == "ppo.py":
            cmd += ["loss.mini_batch_size=10"]
        if run["label"].startswith("SWB"):
            cmd += ["world_model.random_init=true", "world_model.random_init_preset=tiny"]
        if run["script"] == "dvrl.py":
            cmd += ["model.preset=tiny"]
    return cmd


def kept(run: dict, args) -> Path:
    """Where the run's summary is kept across sessions."""
    return Path(args.keep) / f"{run['name'].replace('/', '__')}.json"


def is_done(run: dict, args, keep: Path | None = None) -> bool:
    """Whether the run's kept summary holds its budget: the collector ends at the first whole batch
    at or past the budget, so the summary's frames lie in [budget, budget + one batch)."""
    frames = _kept_frames(kept(run, args) if keep is None else keep)
    if frames is None:
        return False
    if run["script"] in ("a2c.py", "ppo.py"):
        batch = int(dict(settings(args)).get("collector.frames_per_batch", 1))
        if args.quick:
            batch = 20
    else:
        batch = 1
    return budget(run, args) <= frames < budget(run, args) + batch


def _kept_frames(keep: Path) -> int | None:
    """The frame budget of a kept summary (``None``: none kept); one of another budget is run again."""
    if not keep.exists():
        return None
    return json.loads(keep.read_text()).get("frames")


def budget(run: dict, args) -> int:
    return args.dvrl_frames if run["script"] == "dvrl.py" else args.frames


def run_one(run: dict, args) -> dict:
    out = Path(args.runs) / run["name"]
    summary, keep = out / "summary.json", kept(run, args)
    if is_done(run, args, keep):
        return {"name": run["name"], "status": "done before"}
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    resume = resumable(out)  # a run killed with the session goes on from its last checkpoint
    with open(out / "stdout.log", "a" if resume else "w") as log:
        rc = subprocess.run(command(run, args, resume=resume), stdout=log, stderr=subprocess.STDOUT, cwd=ROOT).returncode
    status = "ran" if rc == 0 and summary.exists() else f"failed (rc {rc}, see {out / 'stdout.log'})"
    if status == "ran":
        keep.parent.mkdir(parents=True, exist_ok=True)
        tmp = keep.with_name(f".{keep.name}.tmp")
        tmp.write_text(summary.read_text())
        tmp.replace(keep)  # atomic: a kept summary is always whole
    print(f"{run['name']}: {status} in {time.time() - t0:.0f} s", flush=True)
    return {"name": run["name"], "status": status, "seconds": round(time.time() - t0, 1)}


def curves(runs: list[dict], args) -> dict:
    rows: dict = {}
    for run in runs:
        summary = kept(run, args)
        if not is_done(run, args, summary):
            continue
        evals = json.loads(summary.read_text())["eval_rewards"]
        key = f"{run['label']} ({'fully' if run['observable'] else 'partially'} observable)"
        rows.setdefault(key, []).append({e["frames"]: e["mean"] for e in evals})
    out = {}
    for key, seeds in rows.items():
        frames = sorted(set.intersection(*(set(s) for s in seeds)))
        values = np.array([[s[f] for f in frames] for s in seeds])  # [seeds, points]
        se = values.std(0, ddof=1) / np.sqrt(len(seeds)) if len(seeds) > 1 else np.full(len(frames), np.nan)
        final_se = float(values[:, -1].std(ddof=1) / np.sqrt(len(seeds))) if len(seeds) > 1 else float("nan")
        out[key] = {"frames": frames, "mean": values.mean(0), "se": se, "seeds": len(seeds),
                    "final_mean": float(values[:, -1].mean()), "final_se": final_se,
                    **_late(frames, values, frames[-1])}
    return out


def _late(frames: list, values: np.ndarray, budget: int) -> dict:
    """The last fifth of the budget (points at frames >= 0.8 budget): each seed's mean over them,
    then the mean and standard error over seeds (``late_mean``, ``late_se``)."""
    late = np.array(frames) >= 0.8 * budget
    per_seed = values[:, late].mean(1)
    se = float(per_seed.std(ddof=1) / np.sqrt(len(per_seed))) if len(per_seed) > 1 else float("nan")
    return {"late_mean": float(per_seed.mean()), "late_se": se, "late_from_frames": int(np.array(frames)[late][0])}


def train_curves(runs: list[dict], args) -> dict:
    """The training episodes' reward (the stochastic policy, every finished episode), averaged per
    bin of ``--test-interval`` frames and then over seeds: a denser view than the greedy evaluations."""
    rows: dict = {}
    for run in runs:
        summary = kept(run, args)
        if not is_done(run, args, summary):
            continue
        points = json.loads(summary.read_text()).get("train_reward_curve", [])
        bins: dict = {}
        for p in points:
            end = min(budget(run, args), -(-int(p["frames"]) // args.test_interval) * args.test_interval)  # bin's right edge
            bins.setdefault(end, []).append(p["mean"])
        key = f"{run['label']} ({'fully' if run['observable'] else 'partially'} observable)"
        rows.setdefault(key, []).append({f: float(np.mean(v)) for f, v in bins.items()})
    out = {}
    for key, seeds in rows.items():
        frames = sorted(set.intersection(*(set(s) for s in seeds)))
        if not frames:
            continue
        values = np.array([[s[f] for f in frames] for s in seeds])
        se = values.std(0, ddof=1) / np.sqrt(len(seeds)) if len(seeds) > 1 else np.full(len(frames), np.nan)
        out[key] = {"frames": frames, "mean": values.mean(0), "se": se, "seeds": len(seeds),
                    "first_mean": float(values[:, 0].mean()), **_late(frames, values, frames[-1])}
    return out


def plot(result: dict, path: Path) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for row, (name, label) in enumerate((("curves", "greedy evaluation"), ("train_curves", "training episodes"))):
        for ax, kind in zip(axes[row], ("partially", "fully")):
            for key, c in result.get(name, {}).items():
                if f"({kind} observable)" not in key:
                    continue
                x, y, se = np.array(c["frames"]), np.array(c["mean"], float), np.array(c["se"], float)
                ax.plot(x, y, label=f"{key.split(' (')[0]} ({c['seeds']} seeds)")
                ax.fill_between(x, y - se, y + se, alpha=0.2)
            for (cname, c), style in zip(result.get("computed", {}).items(), ("--", ":")):
                ax.axhline(c["mean"], color="k", ls=style, lw=1, label=f"{cname} (computed)")
            ax.set_title(f"{kind} observable: {label}", fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        axes[row][0].set_ylabel("average episode reward")
    for ax in axes[1]:
        ax.set_xlabel("frames")
    fig.suptitle("Branching Sprites Game (shaded: standard error over seeds)")
    save_figure(fig, path)


def computed_rows(args) -> dict:
    """greedy-oracle, greedy-posterior and random on ``--computed-episodes`` live episodes of the
    evaluation seeds (1000+). greedy-oracle and random do not depend on the observability;
    greedy-posterior is the partially observable game's (the fully observable one's is greedy-oracle)."""
    from torchrl_swb.game import (
        ACTION_REWARDS,
        ORACLE,
        GreedyOraclePolicy,
        UniformRandomPolicy,
        greedy_posterior_rewards,
        make_game_env,
        play,
    )

    out = {}
    E = args.computed_episodes
    batch = min(E, 20)
    env = make_game_env(None, num_envs=batch, seed=1000, max_steps=args.max_steps)
    try:
        for label, policy in (("greedy-oracle", GreedyOraclePolicy()), ("random", UniformRandomPolicy(seed=0))):
            env.set_seed(1000)
            rewards = []
            while len(rewards) < E:
                rewards += play(policy, env, max_steps=args.max_steps)
            r = np.array(rewards[:E])
            out[label] = {"mean": float(r.mean()), "std": float(r.std(ddof=1)), "se": float(r.std(ddof=1) / np.sqrt(E)),
                          "episodes": E}
        # the posterior ceiling: each step the best action in expectation given the frames so far (actions
        # change nothing in the game, so acting on the rolled-out episodes equals playing it live)
        env.set_seed(1000)
        rewards = []
        while len(rewards) < E:
            td = env.rollout(args.max_steps, GreedyOraclePolicy(), auto_reset=True, break_when_any_done=False)
            rewards += greedy_posterior_rewards(td[ORACLE], td[ACTION_REWARDS]).tolist()
        r = np.array(rewards[:E])
        out["greedy-posterior"] = {"mean": float(r.mean()), "std": float(r.std(ddof=1)),
                                   "se": float(r.std(ddof=1) / np.sqrt(E)), "episodes": E,
                                   "observability": "partial (the fully observable game's is greedy-oracle)"}
    finally:
        env.close()
    return out


def table(result: dict) -> list[str]:
    """The RL table: reward at the budget (final greedy evaluation, mean +- se over seeds), the
    fraction of the way from random to the oracle row, frames and wall time."""
    computed = result["computed"]
    lines = [f"{'row':44s} {'reward':>16s} {'of oracle':>9s} {'frames':>9s} {'wall s':>8s}"]
    for name, c in computed.items():
        lines.append(f"{name + ' (computed)':44s} {c['mean']:+7.2f} +- {c['se']:5.2f} {'':>9s} {'-':>9s} {'-':>8s}")
    for kind in ("partially", "fully"):
        oracle = result["curves"].get(f"oracle ({kind} observable)")
        for key, c in result["curves"].items():
            if f"({kind} observable)" not in key:
                continue
            frac = ""
            if oracle is not None and oracle["final_mean"] != computed["random"]["mean"]:
                frac = f"{(c['final_mean'] - computed['random']['mean']) / (oracle['final_mean'] - computed['random']['mean']):9.2f}"
            wall = result.get("wall_s", {}).get(key)
            lines.append(f"{key:44s} {c['final_mean']:+7.2f} +- {c['final_se']:5.2f} {frac:>9s} {c['frames'][-1]:9d} "
                         f"{'' if wall is None else f'{wall:8.0f}'}")
    return lines


def wall_times(runs: list[dict], args) -> dict:
    """Median wall time of a row's kept runs (their summary's ``wall_s``)."""
    rows: dict = {}
    for run in runs:
        path = kept(run, args)
        if not is_done(run, args, path):
            continue
        w = json.loads(path.read_text()).get("wall_s")
        if w is not None:
            key = f"{run['label']} ({'fully' if run['observable'] else 'partially'} observable)"
            rows.setdefault(key, []).append(float(w))
    return {k: float(np.median(v)) for k, v in rows.items()}


def tune(args) -> None:
    """The TUNE_GRID candidates (``--candidates``, default all) on the oracle row, ``--tune-seeds``
    validation seeds each (training cache seeds 100+, evaluation seeds 1200+: none of the table's),
    partially observable game; then rl_tuning.json from every candidate run kept so far (so two
    processes may each take some candidates)."""
    keep = Path(args.keep).parent / "rl_tuning_runs"
    if not args.quick:  # the tuning's own budget: long enough to see every candidate's plateau
        args.frames, args.test_interval, args.cache_episodes = TUNE_FRAMES, TUNE_INTERVAL, TUNE_CACHE_EPISODES

    def runs_of(i):
        return [{"label": "oracle", "script": "a2c.py", "overrides": ["agent.input=oracle"], "cache": "truth",
                 "observable": False, "seed": seed, "name": f"tune/cand{i}/seed{seed}"} for seed in range(args.tune_seeds)]

    def sub(i):
        return argparse.Namespace(**{**vars(args), "set": [f"{k}={v}" for k, v in {**TUNE_BASE, **TUNE_GRID[i]}.items()],
                                     "seed_offset": 200, "keep": str(keep)})

    for i in args.candidates if args.candidates is not None else range(len(TUNE_GRID)):
        for run in runs_of(i):
            ensure_caches([run], sub(i))
            run_one(run, sub(i))
    computed = computed_rows(args)
    ceiling = computed["greedy-oracle"]["mean"]
    results, summary = [], []
    for i, change in enumerate(TUNE_GRID):
        finals = []
        for run in runs_of(i):
            path = kept(run, sub(i))
            if not is_done(run, sub(i), path):
                continue
            evals = json.loads(path.read_text())["eval_rewards"]
            finals.append(evals[-1]["mean"])
            results.append({"candidate": i, "seed": run["seed"], "curve": [(e["frames"], e["mean"]) for e in evals]})
        curves_i = [r["curve"] for r in results if r["candidate"] == i]
        late = [np.mean([v for f, v in c if f >= 0.8 * args.frames]) for c in curves_i]
        summary.append({"candidate": i, "change": change, "settings": {**TUNE_BASE, **change}, "seeds": len(finals),
                        "mean_final": float(np.mean(finals)) if finals else None,
                        "late_mean": float(np.mean(late)) if late else None,
                        "frames_to_80pc": _frames_to(curves_i, 0.8 * ceiling) if curves_i else None})
    done = [c for c in summary if c["late_mean"] is not None]
    # the rule: the highest late mean (points >= 80 % of the budget), candidates within one standard error of a
    # 20-episode point (~1.5) of it tied, the tie broken by the fewest frames from which the mean over seeds
    # stays >= 80 % of the greedy ceiling
    top = max((c["late_mean"] for c in done), default=None)
    tied = [c for c in done if c["late_mean"] >= top - 1.5] if done else []
    best = min(tied, key=lambda c: c["frames_to_80pc"] if c["frames_to_80pc"] is not None else float("inf")) if tied else None
    write({"frames_per_run": args.frames, "test_episodes": args.test_episodes, "computed": computed,
           "runs": results, "candidates": summary, "best": best}, Path(args.out).with_name("rl_tuning.json"))
    for c in summary:
        print(f"candidate {c['candidate']} {c['change'] or '(base)'}: {c['seeds']} seeds, final greedy eval "
              f"{'-' if c['mean_final'] is None else format(c['mean_final'], '+.2f')}, last fifth "
              f"{'-' if c['late_mean'] is None else format(c['late_mean'], '+.2f')}, frames to 80 % of the greedy "
              f"ceiling ({0.8 * ceiling:.2f}): {c['frames_to_80pc']}")
    if best is not None:
        print(f"chosen: candidate {best['candidate']} (last fifth {best['late_mean']:+.2f}, 80 % at "
              f"{best['frames_to_80pc']} frames): {best['settings']}")


def _frames_to(curves: list, level: float) -> int | None:
    """The first evaluation frames from which the mean over seeds stays >= level (None: never)."""
    frames = sorted(set.intersection(*({f for f, _ in c} for c in curves)))
    mean = {f: np.mean([dict(c)[f] for c in curves]) for f in frames}
    for f in frames:
        if all(mean[g] >= level for g in frames if g >= f):
            return int(f)
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", nargs="*", choices=ROWS, default=list(ROWS), help="which trained rows")
    parser.add_argument("--ks", type=int, nargs="*", default=[10, 3, 1], help="SWB rows' K (none: no SWB row)")
    parser.add_argument("--model", default=DEFAULT_MODEL, help="the SWB rows' world model: a shipped name or a model file")
    parser.add_argument("--observability", choices=("both", "partial", "full"), default="both")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--frames", type=int, default=BUDGET, help="frames per cached run (oracle, lstm, SWB)")
    parser.add_argument("--dvrl-frames", type=int, default=100_000, help="frames per DVRL run (live: ~10-30 frames/s)")
    parser.add_argument("--test-interval", type=int, default=20_000)
    parser.add_argument("--test-episodes", type=int, default=20, help="fresh live episodes per evaluation point")
    parser.add_argument("--computed-episodes", type=int, default=200, help="episodes of the greedy-oracle / random rows")
    parser.add_argument("--cache-episodes", type=int, default=400,
                        help="episodes every trained row trains on (the first of each cache: the same for every row)")
    parser.add_argument("--cache-dir", default=str(ROOT / "outputs" / "rl_cache"))
    parser.add_argument("--max-steps", type=int, default=100)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="change a TUNED setting")
    parser.add_argument("--seed-offset", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--no-dvrl", action="store_true")
    parser.add_argument("--runs", default=str(ROOT / "outputs" / "rl_benchmark"), help="folder of the runs (resumable)")
    parser.add_argument("--keep", default=str(RESULTS / "rl_runs"), help="folder of the kept summaries (committed)")
    parser.add_argument("--reverse", action="store_true",
                        help="run the grid from its last run backwards (a second process beside a first one)")
    parser.add_argument("--gather", action="store_true",
                        help="run nothing: write rl.json / rl.png from the kept runs (the others listed as missing)")
    parser.add_argument("--tune", action="store_true", help="choose the A2C settings on the oracle row")
    parser.add_argument("--candidates", type=int, nargs="*", default=None, help="--tune: which TUNE_GRID entries")
    parser.add_argument("--tune-seeds", type=int, default=1, help="--tune: validation seeds per candidate")
    parser.add_argument("--algo", choices=("a2c", "ppo"), default="a2c",
                        help="the trained rows' algorithm (ppo: no lstm row; default --runs, --keep, --out get _ppo)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(RESULTS / "rl.json"))
    args = parser.parse_args()
    if args.algo == "ppo":
        if args.tune:
            parser.error("--tune chooses the A2C settings; --algo ppo uses them (PPO_TUNED)")
        for name, suffix in (("runs", ""), ("keep", ""), ("out", ".json")):
            if getattr(args, name) == parser.get_default(name):
                path = Path(getattr(args, name))
                stem = path.name[: -len(suffix)] if suffix else path.name
                setattr(args, name, str(path.with_name(f"{stem}_ppo{suffix}")))
    for kv in args.set:
        if "=" not in kv:
            parser.error(f"--set takes KEY=VALUE, got {kv!r}")
    if args.quick:
        args.ks, args.seeds, args.frames, args.dvrl_frames, args.test_interval = [3], 2, 40, 40, 20
        args.test_episodes, args.computed_episodes, args.cache_episodes, args.max_steps = 2, 4, 4, 10
        if args.cache_dir == parser.get_default("cache_dir"):
            args.cache_dir = str(Path(args.runs) / "cache")
    if args.tune:
        return tune(args)
    runs = grid(args)
    order = runs[::-1] if args.reverse else runs
    if args.gather:
        done = {r["name"]: {"name": r["name"], "status": "kept" if is_done(r, args)
                            else "missing"} for r in runs}
    else:
        ensure_caches([r for r in runs if not is_done(r, args)], args)
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            done = {s["name"]: s for s in pool.map(lambda r: run_one(r, args), order)}
    statuses = [done[r["name"]] for r in runs]
    result = {"settings": {"quick": args.quick, "rows": args.rows, "ks": args.ks, "model": args.model, "seeds": args.seeds,
                           "frames_per_run": args.frames, "dvrl_frames_per_run": args.dvrl_frames,
                           "test_interval": args.test_interval, "test_episodes": args.test_episodes,
                           "cache_episodes": args.cache_episodes, "algo": args.algo, args.algo: settings(args),
                           "jobs": args.jobs,
                           "threads": args.threads, "env": "swb/BranchingSpritesGame-v0",
                           "commands": {r["name"]: command(r, args) for r in runs}},
              "runs": statuses, "computed": computed_rows(args), "curves": curves(runs, args),
              "train_curves": train_curves(runs, args), "wall_s": wall_times(runs, args)}
    print("\n".join(table(result)))
    for key, c in result["curves"].items():
        t = result["train_curves"].get(key)
        print(f"{key:40s}: {c['seeds']} seeds; greedy eval reward final {c['final_mean']:+.2f}, from "
              f"{c['late_from_frames']} frames {c['late_mean']:+.2f} +- {c['late_se']:.2f}"
              + (f"; training episodes first bin {t['first_mean']:+.2f}, last fifth {t['late_mean']:+.2f} +- "
                 f"{t['late_se']:.2f}" if t else ""))
    missing = [s["name"] for s in statuses if s["status"] == "missing"]
    if missing:
        print(f"{len(missing)} of {len(statuses)} runs not kept yet: {missing}")
    out = write(result, args.out)
    plot(result, out.with_suffix(".png"))
    failed = [s for s in statuses if s["status"].startswith("failed")]
    if failed:
        raise SystemExit(f"{len(failed)} runs failed: {[s['name'] for s in failed]}")


if __name__ == "__main__":
    main()
