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
6. a roofline table (:func:`roofline`) of the filter step and the prior-only imagination step
   (what planners call, ``BeliefFilter.prior_step`` without frames) at 8 and 32 envs, and of the
   training iteration: per op class, the profiled time, FLOPs, bytes moved, and the time that
   class would take at the machine's matmul peak or its copy bandwidth (whichever binds);
7. throughput (env-frames/s) of the filter step against the number of envs B and particles K,
   and the imagination step's throughput per particle against the filter step's.

Writes benchmarks/results/model_speed.json (``--out``).
"""
from __future__ import annotations

import argparse
import json
import math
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
                 train_repeats=3, train_warmup=1, burn_in=5, roofline_envs=(8, 32), sweep_envs=(1, 8, 16, 32, 64),
                 sweep_particles=(1, 3, 10, 30), sweep_repeats=5, bandwidth_mb=256),
    "quick": dict(matmul_n=2048, matmul_repeats=4, num_envs=2, repeats=3, warmup=1, train_batch=2, train_seq_len=3,
                  train_repeats=2, train_warmup=1, burn_in=3, roofline_envs=(2,), sweep_envs=(1, 2),
                  sweep_particles=(1, 10), sweep_repeats=2, bandwidth_mb=64),
    "smoke": dict(matmul_n=512, matmul_repeats=2, num_envs=1, repeats=1, warmup=1, train_batch=1, train_seq_len=2,
                  train_repeats=1, train_warmup=0, burn_in=1, roofline_envs=(1,), sweep_envs=(1,),
                  sweep_particles=(1,), sweep_repeats=1, bandwidth_mb=16),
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
@torch.no_grad()
def filtered_belief(model: SWBWorldModel, pixels: torch.Tensor, num_particles: int, burn_in: int):
    """The belief after filtering the first ``burn_in`` frames of ``pixels [B, T, ...]`` (seed 0)."""
    g = torch.Generator().manual_seed(0)
    belief = model.init_belief([pixels.shape[0]], num_particles)
    for t in range(burn_in):
        belief, _ = model.filter_step(belief, pixels[:, t], generator=g)
    return belief


def filter_workload(model: SWBWorldModel, pixels: torch.Tensor, num_particles: int, burn_in: int):
    """A closure running one no_grad filter step on frame ``burn_in`` from the belief after ``burn_in`` frames."""
    belief = filtered_belief(model, pixels, num_particles, burn_in)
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


def copy_bandwidth(megabytes: int, *, repeats: int = 7) -> dict:
    """Median GB/s of copying a ``megabytes`` fp32 buffer (read + write = 2 x its bytes moved)."""
    n = megabytes * 2**20 // 4
    src, dst = torch.rand(n), torch.empty(n)
    sec, times = median_seconds(lambda: dst.copy_(src), repeats=repeats, warmup=2)
    return {"megabytes": megabytes, "repeats": repeats, "median_s": sec, "gbps": 2 * 4 * n / sec / 1e9}


def exp_rate(megabytes: int, *, repeats: int = 7) -> dict:
    """Median elements/s of ``torch.exp`` into a preallocated buffer (``megabytes`` of fp32): the
    machine's rate for the transcendental elementwise ops (ELU / CELU, sigmoid, tanh, softplus,
    exp, log), which are bound by it rather than by FLOPs or bandwidth."""
    n = megabytes * 2**20 // 4
    src, dst = torch.randn(n), torch.empty(n)
    sec, _ = median_seconds(lambda: torch.exp(src, out=dst), repeats=repeats, warmup=2)
    return {"megabytes": megabytes, "repeats": repeats, "median_s": sec, "elements_per_s": n / sec}


def imagination_workload(model: SWBWorldModel, pixels: torch.Tensor, num_particles: int, burn_in: int):
    """A closure running one prior-only step (every particle, no frame drawn) from a filtered belief."""
    belief = filtered_belief(model, pixels, num_particles, burn_in)
    step = model.belief_filter()
    action = model._action(None, (pixels.shape[0],))

    @torch.no_grad()
    def imagine():
        return step.prior_step(belief, action, torch.Generator().manual_seed(1), render=False)

    return imagine


#: op classes of the roofline table, by the aten op names the profiler reports (first match wins)
OP_CLASSES = [
    ("convolution", ("conv", "mkldnn_convolution")),
    ("matmul (linear)", ("addmm", "mm", "bmm", "baddbmm", "linear", "matmul")),
    ("grid_sample", ("grid_sampler",)),
    ("scatter / gather / index", ("index", "scatter", "gather", "take", "put", "nonzero", "unique", "masked_select",
                                  "embedding")),
    ("transcendental elementwise", ("elu", "celu", "exp", "log", "sigmoid", "tanh", "softplus", "erf", "pow",
                                    "sqrt", "rsqrt", "lgamma")),
    ("reduction", ("sum", "mean", "norm", "amax", "amin", "max", "min", "logsumexp", "softmax", "cumsum", "argmax",
                   "any", "all", "prod", "var", "std")),
    ("copy / fill / layout", ("copy", "fill", "zero", "cat", "stack", "clone", "contiguous", "_to_copy", "pixel_shuffle",
                              "permute", "empty", "repeat", "expand", "where", "masked_fill")),
]
#: FlopCounterMode op packets -> class (it counts FLOPs of these only)
FLOP_CLASSES = {"convolution": "convolution", "convolution_backward": "convolution", "_convolution": "convolution",
                "mm": "matmul (linear)", "addmm": "matmul (linear)", "bmm": "matmul (linear)",
                "baddbmm": "matmul (linear)"}


def op_class(name: str) -> str:
    """The roofline class of an aten op (``aten::index_add_`` -> "scatter / gather / index")."""
    base = name.split("::")[-1].rstrip("_")
    for cls, keys in OP_CLASSES:
        for k in keys:
            if base == k or base.startswith(k + "_") or base.startswith("_" + k) or (len(k) > 3 and k in base):
                return cls
    return "other elementwise"


def _bytes_moved(event) -> int:
    """An estimate of an op's memory traffic: its tensor inputs (4 bytes an element; the profiler
    does not give dtypes) plus what it allocates. An in-place scatter is counted without its
    destination (it touches only the entries it writes, counted by its source)."""
    shapes = [sh for sh in (event.input_shapes or []) if sh]
    name = event.name.split("::")[-1]
    if name.endswith("_") and any(k in name for k in ("index", "scatter", "put")) and len(shapes) > 1:
        shapes = shapes[1:] + shapes[-1:]  # the source read and written once more
    elements = sum(math.prod(sh) for sh in shapes)
    return 4 * elements + max(int(event.self_cpu_memory_usage), 0)


def roofline(fn, *, peak_gflops: float, bandwidth_gbps: float, exp_per_s: float | None = None,
             repeats: int = 3) -> dict:
    """Where ``fn()``'s time goes, per op class, against what this machine could do for that class.

    One run under ``FlopCounterMode`` gives the FLOPs of each class (convolutions and matmuls
    only: elementwise ops, ``grid_sample`` and reductions count 0 FLOPs); ``repeats`` profiled
    runs (``record_shapes``, ``profile_memory``) give each top-level aten op's self time and an
    estimate of its bytes moved (:func:`_bytes_moved`). Per class: calls, profiled ms, GFLOP, GB,
    achieved GFLOP/s and GB/s, and ``bound_ms`` = max(FLOPs / matmul peak, bytes / copy
    bandwidth), the time that class's work would take at this machine's own limits (for the
    transcendental class also elements / ``exp_per_s``, one exp per element, elements estimated as
    bytes / 8: an input and an output of 4 bytes);
    ``fraction_of_bound`` = bound_ms / ms. ``floor_ms`` is the per-call floor (calls x one
    1-element op). The profiler inflates small ops, so the ms sum above the plain median.
    """
    from torch.profiler import ProfilerActivity, profile

    with FlopCounterMode(display=False) as counter:
        fn()
    flops_by_class: dict[str, float] = {}
    for packet, n in counter.get_flop_counts().get("Global", {}).items():
        cls = FLOP_CLASSES.get(str(packet).split(".")[-1], "matmul (linear)")
        flops_by_class[cls] = flops_by_class.get(cls, 0.0) + float(n)
    fn()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True, profile_memory=True) as prof:
        for _ in range(repeats):
            fn()
    events = [e for e in prof.events() if e.name.startswith("aten::")]
    top = [e for e in events if e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")]
    rows: dict[str, dict] = {}
    for e in events:  # self time of every aten op, in the class of its own name
        r = rows.setdefault(op_class(e.name), {"calls": 0, "ms": 0.0, "bytes": 0})
        r["ms"] += e.self_cpu_time_total / 1e3 / repeats
    for e in top:  # calls and bytes of the top-level ops (a composite op's children move the same data)
        r = rows.setdefault(op_class(e.name), {"calls": 0, "ms": 0.0, "bytes": 0})
        r["calls"] += 1 / repeats
        r["bytes"] += _bytes_moved(e) / repeats
    total_ms = sum(r["ms"] for r in rows.values())
    table = []
    for cls, r in sorted(rows.items(), key=lambda kv: -kv[1]["ms"]):
        flops = flops_by_class.get(cls, 0.0)
        bounds = [flops / (peak_gflops * 1e9), r["bytes"] / (bandwidth_gbps * 1e9)]
        if cls == "transcendental elementwise" and exp_per_s:
            bounds.append(r["bytes"] / 8 / exp_per_s)
        bound_ms = 1e3 * max(bounds)
        table.append({"class": cls, "calls": round(r["calls"], 1), "ms": r["ms"], "share": r["ms"] / total_ms,
                      "gflop": flops / 1e9, "gb": r["bytes"] / 1e9,
                      "gflops": flops / 1e9 / (r["ms"] / 1e3) if r["ms"] else 0.0,
                      "gbps": r["bytes"] / 1e9 / (r["ms"] / 1e3) if r["ms"] else 0.0,
                      "bound_ms": bound_ms, "fraction_of_bound": bound_ms / r["ms"] if r["ms"] else float("nan")})
    return {"profiled_repeats": repeats, "profiled_ms": total_ms, "top_level_ops": len(top) / repeats,
            "peak_gflops": peak_gflops, "bandwidth_gbps": bandwidth_gbps, "exp_per_s": exp_per_s, "classes": table,
            "bound_ms": sum(r["bound_ms"] for r in table)}


def roofline_lines(title: str, rf: dict) -> str:
    lines = [f"{title}: {rf['profiled_ms']:.1f} ms profiled, {rf['top_level_ops']:.0f} top-level ops; "
             f"the sum of the class bounds {rf['bound_ms']:.1f} ms",
             f"    {'class':28s} {'calls':>6s} {'ms':>7s} {'share':>6s} {'GFLOP':>7s} {'GB':>7s} {'GFLOP/s':>8s} "
             f"{'GB/s':>6s} {'bound ms':>8s} {'of bound':>8s}"]
    for r in rf["classes"]:
        lines.append(f"    {r['class']:28s} {r['calls']:6.0f} {r['ms']:7.2f} {100 * r['share']:5.1f}% {r['gflop']:7.3f} "
                     f"{r['gb']:7.3f} {r['gflops']:8.1f} {r['gbps']:6.1f} {r['bound_ms']:8.2f} "
                     f"{100 * r['fraction_of_bound']:7.1f}%")
    return "\n".join(lines)


#: tensor methods and functions that read a value back to the host (on CUDA each waits for the
#: device): a data-dependent size (nonzero, unique, masked indexing) or a Python number
SYNC_OPS = {"item", "tolist", "__bool__", "__int__", "__float__", "__index__", "nonzero", "unique",
            "_unique2", "unique_consecutive", "masked_select", "argwhere"}


def host_syncs(fn) -> dict:
    """Count the calls of :data:`SYNC_OPS` made while ``fn()`` runs, by name (a
    ``TorchFunctionMode``): the points where a CUDA step would wait for the device."""
    from torch.overrides import TorchFunctionMode

    class Counter(TorchFunctionMode):
        def __init__(self):
            super().__init__()
            self.counts: dict[str, int] = {}

        def __torch_function__(self, func, types, args=(), kwargs=None):
            name = getattr(func, "__name__", str(func))
            if name in SYNC_OPS:
                self.counts[name] = self.counts.get(name, 0) + 1
            return func(*args, **(kwargs or {}))

    with Counter() as c:
        fn()
    return {"total": sum(c.counts.values()), "by_op": dict(sorted(c.counts.items()))}


def throughput(fn, num_envs: int, *, repeats: int, warmup: int) -> dict:
    sec, times = median_seconds(fn, repeats=repeats, warmup=warmup)
    return {"num_envs": num_envs, "median_s": sec, "times_s": times, "env_frames_per_s": num_envs / sec}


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
    E = max(sz["num_envs"], sz["train_batch"], *sz["sweep_envs"], *sz["roofline_envs"])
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

    bw = copy_bandwidth(sz["bandwidth_mb"])
    print(f"copy bandwidth ({bw['megabytes']} MB fp32): {bw['gbps']:.1f} GB/s (median)")
    ex = exp_rate(sz["bandwidth_mb"] // 4)
    print(f"exp rate ({ex['megabytes']} MB fp32): {ex['elements_per_s'] / 1e9:.2f} G elements/s (median)")
    rkw = dict(peak_gflops=P, bandwidth_gbps=bw["gbps"], exp_per_s=ex["elements_per_s"])
    rooflines = {}
    for B in sz["roofline_envs"]:
        for name, make in (("filter_step", filter_workload), ("imagination_step", imagination_workload)):
            rf = roofline(make(model, pixels[:B], FILTER_K, sz["burn_in"]), **rkw)
            rooflines[f"{name}_B{B}_K{FILTER_K}"] = rf
            print(roofline_lines(f"roofline {name} B={B} K={FILTER_K}", rf))
    train_px = pixels[: sz["train_batch"], : sz["train_seq_len"]]
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)

    def train_iteration():
        opt.zero_grad(set_to_none=True)
        model.elbo(train_px, num_particles=TRAIN_K, generator=torch.Generator().manual_seed(2)).loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()

    rf = roofline(train_iteration, repeats=1, **rkw)
    model.eval()
    rooflines[f"train_iteration_B{sz['train_batch']}_T{sz['train_seq_len']}_K{TRAIN_K}"] = rf
    print(roofline_lines(f"roofline train iteration batch {sz['train_batch']} x {sz['train_seq_len']} K={TRAIN_K}", rf))

    rep = dict(repeats=sz["sweep_repeats"], warmup=1)
    sweep_b = [dict(throughput(filter_workload(model, pixels[:B], FILTER_K, sz["burn_in"]), B, **rep),
                    num_particles=FILTER_K) for B in sz["sweep_envs"]]
    imag_b = [dict(throughput(imagination_workload(model, pixels[:B], FILTER_K, sz["burn_in"]), B, **rep),
                   num_particles=FILTER_K) for B in sz["sweep_envs"]]
    kB = sz["roofline_envs"][0]
    sweep_k = [dict(throughput(filter_workload(model, pixels[:kB], K, sz["burn_in"]), kB, **rep), num_particles=K)
               for K in sz["sweep_particles"]]
    print(f"filter step, K={FILTER_K}, env-frames/s by envs: " +
          ", ".join(f"B={r['num_envs']}: {r['env_frames_per_s']:.0f}" for r in sweep_b))
    print(f"imagination step, K={FILTER_K}, env-frames/s by envs: " +
          ", ".join(f"B={r['num_envs']}: {r['env_frames_per_s']:.0f}" for r in imag_b))
    print(f"filter step, B={kB}, ms by particles: " +
          ", ".join(f"K={r['num_particles']}: {1e3 * r['median_s']:.1f}" for r in sweep_k))
    big = max(sz["sweep_envs"])
    at32 = next((r for r in sweep_b if r["num_envs"] == 32), sweep_b[-1])
    im32 = next(r for r in imag_b if r["num_envs"] == at32["num_envs"])
    f32 = rooflines.get(f"filter_step_B32_K{FILTER_K}")
    flops32 = count_flops(filter_workload(model, pixels[: at32["num_envs"]], FILTER_K, sz["burn_in"]))
    targets = {
        "filter_env_frames_per_s_B32_K10": at32["env_frames_per_s"], "filter_env_frames_per_s_target": 1000.0,
        "filter_fraction_of_peak_B32_K10": flops32 / at32["median_s"] / 1e9 / P, "filter_fraction_of_peak_target": 0.30,
        "imagination_over_filter_per_particle_B32_K10": im32["env_frames_per_s"] / at32["env_frames_per_s"],
        "imagination_over_filter_target": 10.0,
        "time_ratio_K30_over_K10": ratio, "time_ratio_target": 3.3,
        "envs_of_these_figures": at32["num_envs"], "largest_sweep_envs": big,
    }
    syncs = {"filter_step": host_syncs(filter_workload(model, pixels[:kB], FILTER_K, sz["burn_in"])),
             "imagination_step": host_syncs(imagination_workload(model, pixels[:kB], FILTER_K, sz["burn_in"]))}
    for name, sy in syncs.items():
        print(f"host reads in one {name.replace('_', ' ')} (where a CUDA step would wait): {sy['total']} {sy['by_op']}")
    print(f"targets: filter B={at32['num_envs']} K={FILTER_K} {at32['env_frames_per_s']:.0f} env-frames/s (target 1,000), "
          f"{100 * targets['filter_fraction_of_peak_B32_K10']:.1f} % of peak (30 %); imagination / filter per particle "
          f"{targets['imagination_over_filter_per_particle_B32_K10']:.1f} (10); K30/K10 {ratio:.2f} (<= 3.3)")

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
        "copy_bandwidth": bw, "exp_rate": ex, "roofline": rooflines, "throughput_by_envs": sweep_b,
        "imagination_throughput_by_envs": imag_b, "throughput_by_particles": sweep_k, "targets": targets,
        "host_syncs": syncs,
        "roofline_note": "per op class: profiled self ms, FLOPs (FlopCounterMode: convolutions and matmuls only), "
                         "bytes moved (an estimate: 4 bytes per input element + the op's allocations), and bound_ms = "
                         "max(FLOPs / matmul peak, bytes / copy bandwidth, and for the transcendental class elements / "
                         "exp rate): the class's work at this machine's limits",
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
