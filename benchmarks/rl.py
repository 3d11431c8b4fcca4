"""Average episode reward against frames on the Branching Sprites Game (the seed's Fig. 7, left).

    python benchmarks/rl.py                      # full grid (sizes below), resumable
    python benchmarks/rl.py --jobs 2             # two runs at a time (one thread each)
    python benchmarks/rl.py --quick              # tiny untrained models, a few hundred frames (smoke run)
    python benchmarks/rl.py --reverse            # a second process beside a first: from the grid's end
    python benchmarks/rl.py --gather             # run nothing: rl.json / rl.png from the kept runs so far

Rows: SWB K = 10, 3, 1 (``examples/a2c.py`` over the shipped world model, frozen) and DVRL
(``examples/dvrl.py``: AESMC trained with the A2C loss) when that script exists; each on the
partially observable game and the fully observable one (``env.observable=true``), ``--seeds``
seeds each. Every run writes its outputs under ``--runs`` (an ignored folder) and its
``summary.json`` is copied to ``--keep`` (``benchmarks/results/rl_runs/``, committed, a few KB a
run); a run whose kept summary exists is not run again, so the grid resumes after an
interruption, also on a fresh clone in a later session, and a run killed half-way goes on from
its last checkpoint (``resume=true``; written every 20k frames and every 10 minutes) when its
``--runs`` folder is still there. ``--ks`` (none: no SWB row), ``--no-dvrl`` and
``--observability`` run part of the grid (rl.json and rl.png then hold that part; a last call
with the defaults gathers every kept run). The curve of a
row is the greedy evaluation reward (``logger.num_test_episodes`` episodes per point) averaged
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
from _belief import RESULTS, ROOT, pyplot, save_figure, write  # noqa: E402

EXAMPLES = ROOT / "examples"


def grid(args) -> list[dict]:
    rows = [{"label": f"SWB K={k}", "script": "a2c.py", "overrides": [f"world_model.num_particles={k}"]}
            for k in args.ks]
    if (EXAMPLES / "dvrl.py").exists() and not args.no_dvrl:
        rows.append({"label": "DVRL", "script": "dvrl.py", "overrides": []})
    runs = []  # seed-major: every row and observability gets seed 0 before any gets seed 1
    kinds = {"both": (False, True), "partial": (False,), "full": (True,)}[args.observability]
    for seed in range(args.seeds):
        for observable in kinds:
            for row in rows:
                name = f"{row['label'].replace(' ', '_').replace('=', '')}/{'full' if observable else 'partial'}/seed{seed}"
                runs.append({**row, "observable": observable, "seed": seed, "name": name})
    return runs


def resumable(out: Path) -> bool:
    """Whether a killed run left a checkpoint it can continue from (one holding its curves)."""
    path = out / "checkpoint.pt"
    if not path.is_file():
        return False
    try:
        return "record" in torch.load(path, weights_only=True, map_location="cpu")
    except Exception:  # a torn or foreign file: run again from the start
        return False


def command(run: dict, args, *, resume: bool = False) -> list[str]:
    out = Path(args.runs) / run["name"]
    cmd = [sys.executable, str(EXAMPLES / run["script"]), *run["overrides"], f"env.observable={str(run['observable']).lower()}",
           f"env.seed={run['seed']}", f"collector.total_frames={args.frames}", f"logger.test_interval={args.test_interval}",
           f"logger.out={out}", "logger.progress=false", "logger.backend=csv", f"threads={args.threads}"]
    if resume:
        cmd.append("resume=true")
    if args.quick:
        cmd += ["world_model.random_init=true", "world_model.random_init_preset=tiny", "env.batched=serial",
                "env.num_envs=2", "env.max_steps=10", "collector.frames_per_batch=20", "logger.num_test_episodes=2"]
        if run["script"] == "dvrl.py":
            cmd = [c for c in cmd if not c.startswith("world_model.")] + ["model.preset=tiny"]
    return cmd


def kept(run: dict, args) -> Path:
    """Where the run's summary is kept across sessions."""
    return Path(args.keep) / f"{run['name'].replace('/', '__')}.json"


def _kept_frames(keep: Path) -> int | None:
    """The frame budget of a kept summary (``None``: none kept); one of another budget is run again."""
    if not keep.exists():
        return None
    return json.loads(keep.read_text()).get("frames")


def run_one(run: dict, args) -> dict:
    out = Path(args.runs) / run["name"]
    summary, keep = out / "summary.json", kept(run, args)
    if _kept_frames(keep) == args.frames:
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
        if _kept_frames(summary) != args.frames:
            continue
        evals = json.loads(summary.read_text())["eval_rewards"]
        key = f"{run['label']} ({'fully' if run['observable'] else 'partially'} observable)"
        rows.setdefault(key, []).append({e["frames"]: e["mean"] for e in evals})
    out = {}
    for key, seeds in rows.items():
        frames = sorted(set.intersection(*(set(s) for s in seeds)))
        values = np.array([[s[f] for f in frames] for s in seeds])  # [seeds, points]
        se = values.std(0, ddof=1) / np.sqrt(len(seeds)) if len(seeds) > 1 else np.full(len(frames), np.nan)
        out[key] = {"frames": frames, "mean": values.mean(0), "se": se, "seeds": len(seeds),
                    "final_mean": float(values[:, -1].mean()), **_late(frames, values, args.frames)}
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
        if _kept_frames(summary) != args.frames:
            continue
        points = json.loads(summary.read_text()).get("train_reward_curve", [])
        bins: dict = {}
        for p in points:
            end = min(args.frames, -(-int(p["frames"]) // args.test_interval) * args.test_interval)  # bin's right edge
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
                    "first_mean": float(values[:, 0].mean()), **_late(frames, values, args.frames)}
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
            ax.set_title(f"{kind} observable: {label}", fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        axes[row][0].set_ylabel("average episode reward")
    for ax in axes[1]:
        ax.set_xlabel("frames")
    fig.suptitle("Branching Sprites Game (shaded: standard error over seeds)")
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=int, nargs="*", default=[10, 3, 1], help="SWB rows' K (none: no SWB row)")
    parser.add_argument("--observability", choices=("both", "partial", "full"), default="both")
    parser.add_argument("--seeds", type=int, default=3)
    # 24 runs (4 rows x 2 observabilities x 3 seeds); measured ~125 frames/s a run at one thread beside
    # another job (30k frames in 190-245 s), so 100k frames take ~14 min a run: ~6 h at one job, ~3 h at two.
    # At 30k frames no row had learned (greedy evaluation rewards within +-1.75 of 0 at every point).
    # DVRL (examples/dvrl.py, which flushes denormal floats; before the flush ~8 frames/s): a whole 100k run
    # with its evaluations took 1,948-3,255 s at one thread beside another RL job, so the 6 take ~3.5-5.5 h at one job.
    parser.add_argument("--frames", type=int, default=100_000, help="frames per run")
    parser.add_argument("--test-interval", type=int, default=10_000)
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--no-dvrl", action="store_true")
    parser.add_argument("--runs", default=str(ROOT / "outputs" / "rl_benchmark"), help="folder of the runs (resumable)")
    parser.add_argument("--keep", default=str(RESULTS / "rl_runs"), help="folder of the kept summaries (committed)")
    parser.add_argument("--reverse", action="store_true",
                        help="run the grid from its last run backwards (a second process beside a first one)")
    parser.add_argument("--gather", action="store_true",
                        help="run nothing: write rl.json / rl.png from the kept runs (the others listed as missing)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(RESULTS / "rl.json"))
    args = parser.parse_args()
    if args.quick:
        args.ks, args.seeds, args.frames, args.test_interval = [3], 2, 40, 20
    runs = grid(args)
    order = runs[::-1] if args.reverse else runs
    if args.gather:
        done = {r["name"]: {"name": r["name"], "status": "kept" if _kept_frames(kept(r, args)) == args.frames
                            else "missing"} for r in runs}
    else:
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            done = {s["name"]: s for s in pool.map(lambda r: run_one(r, args), order)}
    statuses = [done[r["name"]] for r in runs]
    result = {"settings": {"quick": args.quick, "ks": args.ks, "seeds": args.seeds, "frames_per_run": args.frames,
                           "test_interval": args.test_interval, "jobs": args.jobs, "threads": args.threads,
                           "env": "swb/BranchingSpritesGame-v0", "commands": {r["name"]: command(r, args) for r in runs}},
              "runs": statuses, "curves": curves(runs, args), "train_curves": train_curves(runs, args)}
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
