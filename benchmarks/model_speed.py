"""Speed of the SWB world model on this CPU, as a fraction of the machine's own matmul peak.

    python benchmarks/model_speed.py                      # untrained weights, the full sizes
    python benchmarks/model_speed.py --checkpoint outputs/pretrain/model.pt
    python benchmarks/model_speed.py --quick              # fewer repeats, smaller sizes (< 60 s)
    python benchmarks/model_speed.py --profile            # + top-15 ops of one filter step

One run measures, with the same threads:

1. the fp32 matmul peak: median GFLOP/s of a 2048 x 2048 @ 2048 x 2048 matmul;
2. one filter step (8 envs, K = 10, N = 4, 64 x 64, ``SWBConfig.sprites()``) under no_grad:
   its FLOPs (``torch.utils.flop_counter.FlopCounterMode``), its median time after warm-up and
   the fraction of peak = FLOPs / time / peak;
3. one training iteration at the default training batch (examples/pretrain.yaml: batch 4,
   seq_len 30, K = 4): ``elbo(...).loss.backward()``, gradient clipping and an Adam step; its
   forward + backward FLOPs, median time and fraction of peak;
4. time(K = 30) / time(K = 10) of the filter step;
5. where the filter step's and the training iteration's time goes (:func:`op_accounting`): the
   number of top-level ops, the share of profiled time in matmul-class ops, and the fraction of
   peak each would reach if all other ops were free (``ceiling_matmul_only``) or cost only their
   call (``ceiling_with_op_floor``, one 1-element op each): the bound any fusion of the
   elementwise work could reach without faster convolutions.

Inputs are real held-out Branching Sprites frames (``evaluate.heldout_episodes``); the timed
filter step starts from the belief after ``burn_in`` filtered frames and reuses one seed, so
every repeat does the same work. With untrained weights the visibility head is random, so the
number of visible files (hence the rendering work) is not that of a trained model: the JSON says
which weights were used and how many files were visible in the timed step.

FlopCounterMode counts matmul-class ops (mm, addmm, bmm, convolution, ...) only: elementwise ops,
``grid_sample`` and reductions are not FLOPs here, so the fractions are of counted FLOPs. The
figures are wall-clock on a shared machine: the JSON records the load average before and after.
On a busy machine use ``--threads 1``: with every thread asked for while another process holds a
core, the OpenMP threads of the many small ops wait for each other (here a filter step took 60 x
longer at 2 threads than at 1, and the matmul peak halved).
Writes benchmarks/results/model_speed.json (``--out``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from torchrl_swb.config import SWBConfig
from torchrl_swb.evaluate import HELDOUT_SEED, heldout_episodes
from torchrl_swb.model import SWBWorldModel

RESULTS = Path(__file__).resolve().parent / "results"
ENV = "swb/BranchingSprites-NoSpawn2-v0"

#: (full, quick, smoke) sizes and repeat counts
SIZES = {
    "full": dict(matmul_n=2048, matmul_repeats=10, num_envs=8, repeats=7, warmup=2, train_batch=4, train_seq_len=30,
                 train_repeats=3, train_warmup=1, burn_in=5),
    "quick": dict(matmul_n=2048, matmul_repeats=4, num_envs=2, repeats=3, warmup=1, train_batch=2, train_seq_len=3,
                  train_repeats=2, train_warmup=1, burn_in=3),
    "smoke": dict(matmul_n=512, matmul_repeats=2, num_envs=1, repeats=1, warmup=1, train_batch=1, train_seq_len=2,
                  train_repeats=1, train_warmup=0, burn_in=1),
}
FILTER_K, TRAIN_K, LARGE_K = 10, 4, 30


# ---------------------------------------------------------------------------------- measuring
def median_seconds(fn, *, repeats: int, warmup: int) -> tuple[float, list[float]]:
    """Median wall time of ``fn()`` over ``repeats`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def count_flops(fn) -> int:
    """FLOPs of ``fn()`` as FlopCounterMode counts them (matmul-class ops only)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def matmul_peak(n: int, *, repeats: int) -> dict:
    """Median fp32 GFLOP/s of an ``n x n @ n x n`` matmul (2 n^3 FLOPs) with all threads."""
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    out = torch.empty(n, n)
    sec, times = median_seconds(lambda: torch.mm(a, b, out=out), repeats=repeats, warmup=2)
    return {"n": n, "repeats": repeats, "warmup": 2, "median_s": sec, "gflops": 2 * n**3 / sec / 1e9,
            "best_gflops": 2 * n**3 / min(times) / 1e9}


# ---------------------------------------------------------------------------------- workloads
def filter_workload(model: SWBWorldModel, pixels: torch.Tensor, num_particles: int, burn_in: int):
    """A closure running one no_grad filter step on frame ``burn_in`` from the belief after ``burn_in`` frames."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        belief = model.init_belief([pixels.shape[0]], num_particles)
        for t in range(burn_in):
            belief, _ = model.filter_step(belief, pixels[:, t], generator=g)
    frame = pixels[:, burn_in]  # [B, H, W, 3]

    @torch.no_grad()
    def step():
        return model.filter_step(belief, frame, generator=torch.Generator().manual_seed(1))

    return step


def filter_figures(model, pixels, *, num_particles: int, burn_in: int, repeats: int, warmup: int, peak: float,
                   tiny_op_s: float) -> dict:
    step = filter_workload(model, pixels, num_particles, burn_in)
    flops = count_flops(step)
    new_belief, _ = step()
    sec, times = median_seconds(step, repeats=repeats, warmup=warmup)
    B = pixels.shape[0]
    files = new_belief["files"]
    ops = op_accounting(step, flops=flops, peak=peak, tiny_op_s=tiny_op_s)
    return {"num_envs": B, "num_particles": num_particles, "num_files": files.batch_size[-1], "burn_in": burn_in,
            "repeats": repeats, "warmup": warmup, "median_s": sec, "times_s": times, "ms_per_env": 1e3 * sec / B,
            "gflop": flops / 1e9, "gflop_per_env": flops / B / 1e9, "gflops_achieved": flops / sec / 1e9,
            "fraction_of_peak": flops / sec / 1e9 / peak,
            "active_files": int((files["id"] > 0).sum()), "visible_files": int(files["visible"].sum()),
            "file_slots": int(files["id"].numel()), "ops": ops}


def train_figures(model, pixels, *, num_particles: int, repeats: int, warmup: int, peak: float, tiny_op_s: float,
                  lr: float = 3e-4, grad_clip: float = 10.0) -> dict:
    """One training iteration as ``torchrl_swb.train`` runs it: ELBO, backward, clip, Adam."""
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)

    def forward_backward():
        out = model.elbo(pixels, num_particles=num_particles, generator=torch.Generator().manual_seed(2))
        out.loss.backward()
        return out

    def iteration():
        opt.zero_grad(set_to_none=True)
        forward_backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        opt.step()

    flops = count_flops(forward_backward)
    opt.zero_grad(set_to_none=True)
    sec, times = median_seconds(iteration, repeats=repeats, warmup=warmup)
    ops = op_accounting(iteration, flops=flops, peak=peak, tiny_op_s=tiny_op_s, repeats=1)
    model.eval()
    B, T = pixels.shape[:2]
    return {"batch_size": B, "seq_len": T, "num_particles": num_particles, "repeats": repeats, "warmup": warmup,
            "median_s": sec, "times_s": times, "ms_per_env_step": 1e3 * sec / (B * T), "gflop": flops / 1e9,
            "gflops_achieved": flops / sec / 1e9, "fraction_of_peak": flops / sec / 1e9 / peak,
            "lr": lr, "grad_clip": grad_clip, "ops": ops}


#: the ops FlopCounterMode counts FLOPs for, as the profiler names them (wrappers and the kernels
#: they call: their self times partition the time spent in matmul-class work)
MATMUL_CLASS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::matmul", "aten::linear",
                "aten::conv2d", "aten::convolution", "aten::_convolution", "aten::mkldnn_convolution",
                "aten::convolution_backward", "aten::mkldnn_convolution_backward"}


def tiny_op_seconds(repeats: int = 2000) -> float:
    """Median wall time of one eager op on 1-element tensors: the per-op floor of dispatch and Python."""
    a, b = torch.ones(1), torch.ones(1)
    return median_seconds(lambda: torch.add(a, b), repeats=repeats, warmup=100)[0]


def op_accounting(step, *, flops: int, peak: float, tiny_op_s: float, repeats: int = 3) -> dict:
    """Where a step's time goes: matmul-class ops against everything else, and the ceiling that implies.

    Profiles ``repeats`` warm calls of ``step()`` and reports per call: the number of top-level
    aten ops (each pays the dispatcher and Python), the profiled self time of the matmul-class
    ops (:data:`MATMUL_CLASS`, the only ops whose FLOPs are counted) and of all ops. From these:

    * ``ceiling_matmul_only``: FLOPs / matmul-class time / peak, the fraction of peak if every
      other op took no time at all;
    * ``ceiling_with_op_floor``: the same with each of the other top-level ops costing one
      1-element op (``tiny_op_s``), the fraction if all their work were free but not their calls.

    The profiler adds its own overhead per op, so the absolute times run high; the ceilings
    depend on the matmul-class time, which is long per op and little inflated.
    """
    from torch.profiler import ProfilerActivity, profile

    step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            step()
    events = [e for e in prof.events() if e.name.startswith("aten::")]
    top = [e for e in events if e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")]
    self_total = sum(e.self_cpu_time_total for e in events) / repeats / 1e6
    self_mm = sum(e.self_cpu_time_total for e in events if e.name in MATMUL_CLASS) / repeats / 1e6
    top_mm = sum(1 for e in top if e.name in MATMUL_CLASS) / repeats
    n_top = len(top) / repeats
    floor = self_mm + (n_top - top_mm) * tiny_op_s
    return {"profiled_repeats": repeats, "top_level_ops": n_top, "matmul_class_top_level_ops": top_mm,
            "profiled_self_s": self_total, "profiled_matmul_class_s": self_mm,
            "matmul_class_share": self_mm / self_total if self_total else float("nan"),
            "tiny_op_s": tiny_op_s, "ceiling_matmul_only": flops / self_mm / 1e9 / peak if self_mm else float("nan"),
            "ceiling_with_op_floor": flops / floor / 1e9 / peak if floor else float("nan")}


def profile_filter_step(model, pixels, *, num_particles: int, burn_in: int, row_limit: int = 15) -> list[dict]:
    """Print and return the top ops by self CPU time of one (warm) filter step."""
    from torch.profiler import ProfilerActivity, profile

    step = filter_workload(model, pixels, num_particles, burn_in)
    step()  # warm-up
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    averages = prof.key_averages()
    print(averages.table(sort_by="self_cpu_time_total", row_limit=row_limit))
    rows = sorted(averages, key=lambda e: e.self_cpu_time_total, reverse=True)[:row_limit]
    return [{"op": e.key, "self_cpu_ms": e.self_cpu_time_total / 1e3, "cpu_total_ms": e.cpu_time_total / 1e3,
             "calls": e.count} for e in rows]


def ops_line(ops: dict) -> str:
    return (f"             {ops['top_level_ops']:.0f} top-level ops, {100 * ops['matmul_class_share']:.0f} % of profiled "
            f"time in the {ops['matmul_class_top_level_ops']:.0f} matmul-class ones; ceiling if the rest were free "
            f"{100 * ops['ceiling_matmul_only']:.0f} % of peak, if only their calls cost "
            f"{100 * ops['ceiling_with_op_floor']:.0f} %")


# ---------------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="a model file (default: untrained SWBConfig.sprites())")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="fewer repeats, smaller batches (< 60 s)")
    mode.add_argument("--smoke", action="store_true", help="tiny sizes, one repeat (for the test suite)")
    parser.add_argument("--profile", action="store_true", help="print the top-15 ops of one filter step")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--out", default=str(RESULTS / "model_speed.json"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    mode = "smoke" if args.smoke else "quick" if args.quick else "full"
    sz = SIZES[mode]
    t_start, load_before = time.time(), os.getloadavg()

    torch.manual_seed(0)
    model = SWBWorldModel.load(args.checkpoint) if args.checkpoint else SWBWorldModel(SWBConfig.sprites())
    model.eval()
    S = model.config.image_size
    E = max(sz["num_envs"], sz["train_batch"])
    T = max(sz["burn_in"] + 1, sz["train_seq_len"])
    episodes = heldout_episodes(ENV, num_episodes=E, steps=T, image_size=S)
    pixels = episodes["pixels"]  # [E, T, S, S, 3] uint8

    peak = matmul_peak(sz["matmul_n"], repeats=sz["matmul_repeats"])
    print(f"matmul {peak['n']}^2 fp32, {torch.get_num_threads()} threads: {peak['gflops']:.1f} GFLOP/s (median)")
    P = peak["gflops"]
    tiny = tiny_op_seconds()
    print(f"one eager op on 1-element tensors: {1e6 * tiny:.1f} us")
    fpix = pixels[: sz["num_envs"]]
    kw = dict(burn_in=sz["burn_in"], repeats=sz["repeats"], warmup=sz["warmup"], peak=P, tiny_op_s=tiny)
    f10 = filter_figures(model, fpix, num_particles=FILTER_K, **kw)
    print(f"filter step  {f10['num_envs']} envs K={FILTER_K}: {1e3 * f10['median_s']:.1f} ms "
          f"({f10['ms_per_env']:.1f} ms/env), {f10['gflop']:.3f} GFLOP, {f10['gflops_achieved']:.1f} GFLOP/s "
          f"= {100 * f10['fraction_of_peak']:.1f} % of peak; visible files {f10['visible_files']}/{f10['file_slots']}")
    print(ops_line(f10["ops"]))
    f30 = filter_figures(model, fpix, num_particles=LARGE_K, **kw)
    ratio = f30["median_s"] / f10["median_s"]
    print(f"filter step  {f30['num_envs']} envs K={LARGE_K}: {1e3 * f30['median_s']:.1f} ms; "
          f"time(K={LARGE_K}) / time(K={FILTER_K}) = {ratio:.2f} (FLOP ratio {f30['gflop'] / f10['gflop']:.2f})")
    tr = train_figures(model, pixels[: sz["train_batch"], : sz["train_seq_len"]], num_particles=TRAIN_K,
                       repeats=sz["train_repeats"], warmup=sz["train_warmup"], peak=P, tiny_op_s=tiny)
    print(f"train iter   batch {tr['batch_size']} x seq {tr['seq_len']} K={TRAIN_K}: {tr['median_s']:.2f} s "
          f"({tr['ms_per_env_step']:.1f} ms/env-step), {tr['gflop']:.2f} GFLOP fwd+bwd, "
          f"{tr['gflops_achieved']:.1f} GFLOP/s = {100 * tr['fraction_of_peak']:.1f} % of peak")
    print(ops_line(tr["ops"]))

    results = {
        "mode": mode, "weights": args.checkpoint or "untrained weights (torch.manual_seed(0), SWBConfig.sprites()): "
        "a random model makes random files visible, so the rendering work differs from a trained model's",
        "checkpoint": args.checkpoint, "config": model.config.to_dict(), "env": ENV,
        "episodes": {"num": E, "steps": T, "seeds": [HELDOUT_SEED, HELDOUT_SEED + E - 1], "image_size": S},
        "torch_version": torch.__version__, "num_threads": torch.get_num_threads(), "python": platform.python_version(),
        "machine": platform.machine(), "cpu_count": os.cpu_count(),
        "flop_counter": "torch.utils.flop_counter.FlopCounterMode: matmul-class ops only (no elementwise, grid_sample)",
        "matmul_peak": peak, "tiny_op_s": tiny, "filter_step": f10, f"filter_step_K{LARGE_K}": f30,
        f"time_ratio_K{LARGE_K}_over_K{FILTER_K}": ratio, "train_iteration": tr,
    }
    if args.profile:
        results["profile_filter_step"] = profile_filter_step(model, fpix, num_particles=FILTER_K, burn_in=sz["burn_in"])
    results["loadavg_before"], results["loadavg_after"] = list(load_before), list(os.getloadavg())
    busy = max(load_before[0], os.getloadavg()[0]) + torch.get_num_threads() > (os.cpu_count() or 1) + 0.5
    if busy and torch.get_num_threads() > 1:
        results["warning"] = (f"busy machine (load average {load_before[0]:.1f} on {os.cpu_count()} CPUs) with "
                              f"{torch.get_num_threads()} threads: OpenMP threads that wait for each other make small "
                              "ops far slower than alone (60x seen here); compare with --threads 1")
        print("WARNING:", results["warning"])
    results["wall_s"] = time.time() - t_start
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2, default=float))
    print(f"wrote {args.out} ({results['wall_s']:.0f} s; load average {load_before[0]:.1f} -> {os.getloadavg()[0]:.1f})")
    return results


if __name__ == "__main__":
    main()
