"""Soak test of SWBTransform: long episodes and batched envs with partial resets stay bounded.

Two stages, both with the shipped branching_sprites model under its bounding filter settings
(:data:`BOUNDED`, passed as ``model.filter_config.replace(...)``) on swb/BranchingSprites-NoSpawn2-v0
(``--model`` / ``--env`` for another world):

1. one episode of ``--steps`` steps (default 10,000) through ``TransformedEnv(env, SWBTransform(...))``;
2. a ``ParallelEnv`` of ``--envs`` envs (default 8) for ``--env-steps`` steps (default 2,000), each
   env of its own length (``max_steps`` drawn per env from ``--lengths LO HI``), so the envs reset
   at different times (``step_and_maybe_reset``: partial resets).

Every step's belief is checked (:func:`check_belief`): no NaN / inf in any leaf, log-weights
normalised (|logsumexp| <= 1e-4), positions of active files within ``--position-bound`` and
``invisible_steps`` <= H. Recorded over time: ESS (percentiles and per tenth of the run), resident
memory of this process (VmRSS of /proc/self/status), step time (wall clock and this process's CPU
time: on a shared machine the wall time follows the load, so flatness is judged on CPU time and
the wall ratio is reported beside it; with a ParallelEnv the envs step in their workers, whose
time is in the wall figure only). Each bound of :data:`BOUNDS` is
passed or failed in the results file (default benchmarks/results/soak.json) together with the
settings and the figures; the exit status is 1 when a bound fails.

    python benchmarks/soak.py                      # the full soak (tens of minutes on 2 busy cores)
    python benchmarks/soak.py --quick              # 200 steps + 4 envs x 100 steps (smoke run)
    python benchmarks/soak.py --steps 3000 --env-steps 1000     # a smaller soak (say so when you report it)
    python benchmarks/soak.py --set max_hidden_steps=0 --set clamp_position=false   # the paper's filter: drifts
    python benchmarks/soak.py --model foodchase --env swb/FoodChase3D-v0 --steps 1000 --envs 0
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results"
ENV = "swb/BranchingSprites-NoSpawn2-v0"

#: the bounding filter settings recommended per shipped model (docs/reliability.md; chosen on the
#: validation seeds 30000-30099, benchmarks/diag/quick_cfg.py): ``model.filter_config.replace(**BOUNDED[name])``
BOUNDED = {
    "branching_sprites": {"max_hidden_steps": 60, "clamp_position": True},
    "maze": {"max_hidden_steps": 80, "clamp_position": True},
    "foodchase": {"max_hidden_steps": 50, "clamp_position": True},
}

#: the stated bounds (see the module docstring); tolerances are absolute unless said
BOUNDS = {
    "log_weight_lse_abs_max": 1e-4,  # |logsumexp_k log w_k| at every step
    "ess_range_tolerance": 1e-4,  # 1 - tol <= ESS <= K + tol
    "rss_growth_mib": 64.0,  # max - min of VmRSS after warm-up
    "step_time_ratio": 1.5,  # median CPU time per step of the last tenth / of the first tenth (after warm-up)
}


# ------------------------------------------------------------------------------ checks (shared with tests/test_soak.py)
def ess(log_weights: torch.Tensor) -> torch.Tensor:
    """ESS ``[*B]`` of log-weights ``[*B, K]``."""
    from torchrl_swb.belief import effective_sample_size

    return effective_sample_size(log_weights)


def check_belief(belief, *, max_hidden_steps: int = 0, position_bound: float | None = None,
                 lse_bound: float = BOUNDS["log_weight_lse_abs_max"]) -> dict:
    """Figures of a belief (any leading dims ``[..., K]``): finiteness of every floating leaf,
    ``max |logsumexp_k log w_k|``, the largest |position| of active and of hidden files, the largest
    |velocity| of hidden files and the largest ``invisible_steps``; with their pass flags
    (``max_hidden_steps`` 0 and ``position_bound`` None: not checked)."""
    from torchrl_swb import keys

    finite = all(bool(torch.isfinite(v).all()) for v in belief.values(include_nested=True, leaves_only=True)
                 if v.is_floating_point())
    lse = float(torch.logsumexp(belief[keys.LOG_WEIGHTS], -1).abs().max())
    f = belief[keys.FILES]
    active = f[keys.ID] > 0
    hidden = active & ~f[keys.VISIBLE]

    def amax(t, mask):
        v = t.abs().amax(-1)[mask]
        return float(v.max()) if v.numel() else 0.0

    out = {"finite": finite, "log_weight_lse_abs_max": lse if math.isfinite(lse) else float("nan"),
           "position_abs_max": amax(f[keys.POSITION], active), "hidden_position_abs_max": amax(f[keys.POSITION], hidden),
           "hidden_velocity_abs_max": amax(f[keys.VELOCITY], hidden),
           "invisible_steps_max": int(f[keys.INVISIBLE_STEPS].max()), "active_files": float(active.float().sum(-1).mean())}
    out["log_weights_normalised"] = bool(lse <= lse_bound)
    out["positions_bounded"] = position_bound is None or out["position_abs_max"] <= position_bound + 1e-6
    out["invisible_steps_bounded"] = max_hidden_steps <= 0 or out["invisible_steps_max"] <= max_hidden_steps
    return out


def rss_mib() -> float:
    """Resident memory of this process in MiB (VmRSS; psutil where /proc is missing, else nan)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    try:
        import psutil

        return psutil.Process().memory_info().rss / 2**20
    except ImportError:
        return float("nan")


# ------------------------------------------------------------------------------ the two stages
#: per-step figures a Recorder keeps (booleans as 0 / 1)
FIELDS = ("finite", "log_weights_normalised", "positions_bounded", "invisible_steps_bounded",
          "log_weight_lse_abs_max", "position_abs_max", "hidden_position_abs_max", "hidden_velocity_abs_max",
          "invisible_steps_max", "active_files", "seconds", "cpu_seconds", "rss_mib", "ess_min", "ess_max")


class Recorder:
    """Per-step figures of one stage and their summary against :data:`BOUNDS`.

    The figures go into arrays allocated (and written, so resident) when the recorder is built:
    recording adds nothing to the resident memory the soak measures (a list of per-step dicts grows
    by ~1 KiB a step, which is what a leak of the filter would look like)."""

    def __init__(self, K: int, max_hidden_steps: int, position_bound: float | None, steps: int, width: int):
        self.K, self.H, self.bound = K, max_hidden_steps, position_bound
        self.data = np.full((steps, len(FIELDS)), np.nan)
        self.ess = np.full((steps, width), np.nan)  # ESS of every env at every step
        self.n, self.first_failure = 0, None
        self.col = {name: i for i, name in enumerate(FIELDS)}

    def add(self, t: int, belief, seconds: float, cpu_seconds: float) -> dict:
        row = check_belief(belief, max_hidden_steps=self.H, position_bound=self.bound)
        row.update(seconds=seconds, cpu_seconds=cpu_seconds, rss_mib=rss_mib())
        e = ess(belief["log_weights"]).reshape(-1)
        row["ess_min"], row["ess_max"] = float(e.min()), float(e.max())
        self.ess[self.n] = e.numpy()
        self.data[self.n] = [float(row[name]) for name in FIELDS]
        self.n += 1
        ok = row["finite"] and row["log_weights_normalised"] and row["positions_bounded"] and row["invisible_steps_bounded"]
        if not ok and self.first_failure is None:
            self.first_failure = dict(row, t=t)
        return row

    def summary(self, warmup: int) -> dict:
        T = self.n
        d = {name: self.data[:T, i] for name, i in self.col.items()}
        w = min(warmup, max(T - 2, 0))
        tenth = max(1, (T - w) // 10)
        times, cpu, rss = d["seconds"][w:], d["cpu_seconds"][w:], d["rss_mib"][w:]
        first, last = float(np.median(times[:tenth])), float(np.median(times[-tenth:]))
        cpu_first, cpu_last = float(np.median(cpu[:tenth])), float(np.median(cpu[-tenth:]))
        ess_all = self.ess[:T]
        tenths = [v.reshape(-1) for v in np.array_split(ess_all, 10) if v.size]
        tol = BOUNDS["ess_range_tolerance"]
        fig = {
            "steps": T, "warmup_steps": w,
            "finite_every_step": bool(d["finite"].all()),
            "log_weight_lse_abs_max": float(d["log_weight_lse_abs_max"].max()),
            "ess_percentiles": {p: float(np.percentile(ess_all, p)) for p in (0, 5, 25, 50, 75, 95, 100)},
            "ess_by_tenth": {"mean": [float(v.mean()) for v in tenths],
                             "p50": [float(np.percentile(v, 50)) for v in tenths],
                             "p95": [float(np.percentile(v, 95)) for v in tenths]},
            "rss_mib_after_warmup": {"min": float(rss.min()), "max": float(rss.max()), "first": float(rss[0]),
                                     "last": float(rss[-1])},
            "rss_growth_mib": float(rss.max() - rss.min()),
            "rss_mib_by_tenth": [float(v[-1]) for v in np.array_split(rss, 10) if v.size],  # at the end of each tenth
            "step_ms_median_first_tenth": 1e3 * first, "step_ms_median_last_tenth": 1e3 * last,
            "step_time_ratio_wall": last / first if first > 0 else float("nan"),
            "step_cpu_ms_median_first_tenth": 1e3 * cpu_first, "step_cpu_ms_median_last_tenth": 1e3 * cpu_last,
            "step_time_ratio": cpu_last / cpu_first if cpu_first > 0 else float("nan"),
            "position_abs_max": float(d["position_abs_max"].max()),
            "hidden_position_abs_max": float(d["hidden_position_abs_max"].max()),
            "hidden_velocity_abs_max": float(d["hidden_velocity_abs_max"].max()),
            "invisible_steps_max": int(d["invisible_steps_max"].max()),
            "active_files_mean": float(d["active_files"].mean()),
            "seconds": float(d["seconds"].sum()),
            "cpu_seconds": float(d["cpu_seconds"].sum()),
        }
        fig["pass"] = {
            "finite": fig["finite_every_step"],
            "log_weights_normalised": fig["log_weight_lse_abs_max"] <= BOUNDS["log_weight_lse_abs_max"],
            "ess_in_1_K": bool(ess_all.min() >= 1 - tol and ess_all.max() <= self.K + tol),
            "rss_growth": fig["rss_growth_mib"] <= BOUNDS["rss_growth_mib"],
            "step_time_flat": fig["step_time_ratio"] <= BOUNDS["step_time_ratio"],
            "positions_bounded": bool(d["positions_bounded"].all()),
            "invisible_steps_bounded": bool(d["invisible_steps_bounded"].all()),
        }
        fig["first_failure"] = self.first_failure
        return fig


def single_episode(model, fc, *, steps: int, K: int, seed: int, rec: Recorder, progress, env_id: str = ENV) -> dict:
    from torchrl.envs import TransformedEnv

    from torchrl_swb.envs import make_torchrl_env
    from torchrl_swb.transform import SWBTransform

    env = TransformedEnv(make_torchrl_env(env_id, ground_truth=False, max_steps=steps + 1),
                         SWBTransform(model, num_particles=K, seed=seed, filter_config=fc))
    try:
        env.set_seed(seed)
        td = env.reset()
        resets = 0
        for t in range(steps):
            t0, c0 = time.perf_counter(), time.process_time()
            env.rand_action(td)
            out, td = env.step_and_maybe_reset(td)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            resets += int(out["next", "done"].sum())
            row = rec.add(t, out["next", "belief"], dt, dc)
            progress.update(1)
            if t % 50 == 0:
                progress.set_postfix(ess=f"{row['ess_min']:.2f}", pos=f"{row['position_abs_max']:.2f}",
                                     inv=row["invisible_steps_max"], rss=f"{row['rss_mib']:.0f}M")
    finally:
        env.close()
    return {"resets": resets}


def parallel_envs(model, fc, *, num_envs: int, steps: int, K: int, seed: int, lengths: list[int], rec: Recorder,
                  progress, env_id: str = ENV) -> dict:
    from torchrl.envs import ParallelEnv, TransformedEnv

    from torchrl_swb.envs import make_torchrl_env
    from torchrl_swb.transform import SWBTransform

    factories = [functools.partial(make_torchrl_env, env_id, ground_truth=False, max_steps=n) for n in lengths]
    base = ParallelEnv(num_envs, factories)
    env = None
    resets = np.zeros(num_envs, dtype=int)
    try:
        env = TransformedEnv(base, SWBTransform(model, num_particles=K, seed=seed, filter_config=fc))
        env.set_seed(seed)
        td = env.reset()
        for t in range(steps):
            t0, c0 = time.perf_counter(), time.process_time()
            env.rand_action(td)
            out, td = env.step_and_maybe_reset(td)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            resets += out["next", "done"].reshape(num_envs, -1).any(-1).numpy()
            row = rec.add(t, out["next", "belief"], dt, dc)
            progress.update(1)
            if t % 50 == 0:
                progress.set_postfix(ess=f"{row['ess_min']:.2f}", pos=f"{row['position_abs_max']:.2f}",
                                     inv=row["invisible_steps_max"], resets=int(resets.sum()))
    finally:
        (env if env is not None else base).close()
    return {"resets_per_env": resets.tolist()}


# ------------------------------------------------------------------------------ main
def _parse_set(text: str):
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="\n".join(__doc__.splitlines()[2:]),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="branching_sprites", help="a shipped model's name or a model file")
    p.add_argument("--env", default=ENV, help=f"the env (default {ENV}; e.g. swb/FoodChase3D-v0 with --model foodchase)")
    p.add_argument("--steps", type=int, default=10_000, help="steps of the single episode (default 10,000; 0 skips it)")
    p.add_argument("--envs", type=int, default=8, help="envs of the ParallelEnv stage (default 8; 0 skips it)")
    p.add_argument("--env-steps", type=int, default=2_000, help="steps of the ParallelEnv stage (default 2,000)")
    p.add_argument("--lengths", type=int, nargs=2, default=(50, 500), metavar=("LO", "HI"),
                   help="each env's max_steps is drawn uniformly from LO..HI (default 50 500)")
    p.add_argument("--particles", type=int, default=4, help="K (default 4)")
    p.add_argument("--set", dest="changes", action="append", type=_parse_set, default=[], metavar="KEY=VALUE",
                   help="a FilterConfig field on top of the bounding settings (repeatable; JSON value)")
    p.add_argument("--position-bound", type=float, default=1.0,
                   help="|position| of every active file must stay <= this (default 1: the world; "
                        "a negative value: no bound)")
    p.add_argument("--warmup", type=float, default=0.1, help="fraction of each stage before memory and time are "
                                                               "compared (default 0.1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--quick", action="store_true", help="200 steps and 4 envs x 100 steps (lengths 20..60)")
    p.add_argument("--out", default=str(RESULTS / "soak.json"))
    args = p.parse_args(argv)
    if args.quick:
        args.steps, args.envs, args.env_steps, args.lengths = 200, 4, 100, (20, 60)
    torch.set_num_threads(args.threads)

    from tqdm import tqdm

    from torchrl_swb.model import SWBWorldModel

    model = (SWBWorldModel.from_pretrained(args.model) if not args.model.endswith(".pt")
             else SWBWorldModel.load(args.model))
    name = Path(args.model).stem
    changes = {**BOUNDED.get(name, {}), **dict(args.changes)}
    fc = model.filter_config.replace(**changes)
    bound = args.position_bound if args.position_bound >= 0 else None
    rng = np.random.default_rng(args.seed)
    lengths = [int(n) for n in rng.integers(args.lengths[0], args.lengths[1] + 1, size=args.envs)]
    results = {
        "settings": {"model": args.model, "env": args.env, "filter_changes": changes, "filter_config": fc.to_dict(),
                     "num_particles": args.particles, "steps": args.steps, "envs": args.envs,
                     "env_steps": args.env_steps, "env_lengths": lengths, "seed": args.seed, "threads": args.threads,
                     "warmup_fraction": args.warmup, "position_bound": bound, "quick": args.quick,
                     "torch": torch.__version__, "python": platform.python_version()},
        "bounds": dict(BOUNDS, position_abs_max=bound, invisible_steps_max=fc.max_hidden_steps or None),
        "stages": {},
    }
    t_start = time.time()
    if args.steps > 0:
        rec = Recorder(args.particles, fc.max_hidden_steps, bound, args.steps, 1)
        with tqdm(total=args.steps, desc=f"single episode ({args.steps} steps)", mininterval=5) as bar:
            extra = single_episode(model, fc, steps=args.steps, K=args.particles, seed=args.seed, rec=rec, progress=bar,
                                   env_id=args.env)
        results["stages"]["single_episode"] = {**rec.summary(int(args.warmup * args.steps)), **extra}
    if args.envs > 0 and args.env_steps > 0:
        rec = Recorder(args.particles, fc.max_hidden_steps, bound, args.env_steps, args.envs)
        with tqdm(total=args.env_steps, desc=f"ParallelEnv {args.envs} x {args.env_steps}", mininterval=5) as bar:
            extra = parallel_envs(model, fc, num_envs=args.envs, steps=args.env_steps, K=args.particles,
                                  seed=args.seed + 1, lengths=lengths, rec=rec, progress=bar, env_id=args.env)
        results["stages"]["parallel_envs"] = {**rec.summary(int(args.warmup * args.env_steps)), **extra}
    results["seconds"] = round(time.time() - t_start, 1)
    results["pass"] = all(all(s["pass"].values()) for s in results["stages"].values())
    for stage, s in results["stages"].items():
        print(f"{stage}: {s['steps']} steps, ESS p5/p50/p95 {s['ess_percentiles'][5]:.2f}/"
              f"{s['ess_percentiles'][50]:.2f}/{s['ess_percentiles'][95]:.2f}, |lse| max {s['log_weight_lse_abs_max']:.1e}, "
              f"|position| max {s['position_abs_max']:.3f}, invisible_steps max {s['invisible_steps_max']}, "
              f"RSS growth {s['rss_growth_mib']:.1f} MiB, CPU time per step last/first {s['step_time_ratio']:.2f} "
              f"({s['step_cpu_ms_median_first_tenth']:.0f} -> {s['step_cpu_ms_median_last_tenth']:.0f} ms; wall "
              f"{s['step_ms_median_first_tenth']:.0f} -> {s['step_ms_median_last_tenth']:.0f} ms)")
        print("  " + ", ".join(f"{k} {'ok' if v else 'FAIL'}" for k, v in s["pass"].items()))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2, default=float))
    print(f"{'PASS' if results['pass'] else 'FAIL'} in {results['seconds']} s; wrote {args.out}")
    return 0 if results["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
