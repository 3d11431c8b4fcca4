"""Scale-out on this machine: pretraining samples/s on 1 and 2 ranks (torchrun, DDP over gloo), RL
collection frames/s with 1 and 2 collector workers, and a projection for P GPUs.

    python benchmarks/scaling.py                 # full: the sprites model, batch 4 x 30 steps per rank
    python benchmarks/scaling.py --quick         # the tiny model, a few iterations (a smoke run, < 2 min)
    python benchmarks/scaling.py --skip-collector

Pretraining: ``torchrun --standalone --nproc_per_node=P`` runs this file's ``--worker`` mode, which
trains ``SWBWorldModel(SWBConfig.sprites())`` with :func:`torchrl_swb.train.train` (the loop of
examples/pretrain.py; ELBO phase, K = 4) on a small recorded Branching Sprites dataset. Per-rank
batch as in pretrain.yaml (4 sequences of 30 steps); one thread per rank, so 2 ranks use this
machine's 2 cores. The rows: 1 rank x 1 thread, 1 rank x 2 threads (what one process gets from
both cores), 2 ranks x 1 thread. A row's step time is the median over its timed iterations (after
warm-up) of rank 0's iteration wall time (forward, backward with the gradient all-reduce, clip,
Adam); launches alternate between the rows, ``--repeats`` of each, and the median of the launches
is quoted. samples/s = ranks x batch / step time (sequences; x 30 for frames). The worker also
times a lone all-reduce of a tensor of the model's parameter bytes (gloo, localhost): the
communication a DDP step adds.

Collection: examples/rl_common.collector_throughput (a stock TorchRL Collector, and with 2
workers TorchRL's MultiSyncCollector, over the Branching Sprites Game with SWBTransform, random
actions).

Projection for P GPUs (``projection`` in the JSON), stated as a model, not a measurement (no GPU
was measured here): step time t(P) = t1 + 2 (P - 1) / P x bytes / bandwidth (a ring all-reduce
of the parameter gradients, no overlap with the backward pass: pessimistic, DDP overlaps its
buckets), speedup(P) = P t1 / t(P), for t1 = the CPU step measured here and two faster per-GPU
step times, at two assumed all-reduce bus bandwidths. Writes benchmarks/results/scaling.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DATA_ENV = "swb/BranchingSprites-NoSpawn2-v0"

#: (full, quick) settings
SIZES = {
    "full": dict(preset="sprites", image_size=64, batch_size=4, seq_len=30, num_particles=4, warmup=2, iterations=8,
                 episodes=8, steps=40, repeats=2, frames=1024, collector_repeats=3),
    "quick": dict(preset="tiny", image_size=32, batch_size=2, seq_len=5, num_particles=2, warmup=1, iterations=3,
                  episodes=3, steps=8, repeats=1, frames=80, collector_repeats=1),
}
#: assumed all-reduce bus bandwidths (bytes/s) of the projection: a PCIe 4.0 x16 link (~25 GB/s
#: nominal per direction) and an NVLink-class fabric (an order of magnitude above)
ASSUMED_BANDWIDTHS = {"pcie4_x16_25GBps": 25e9, "nvlink_class_250GBps": 250e9}


def worker(args) -> None:
    """One rank (under torchrun): train, time the iterations and a lone all-reduce; rank 0 writes."""
    import torch.distributed as dist

    from torchrl_swb.config import SWBConfig
    from torchrl_swb.data import load_dataset
    from torchrl_swb.model import SWBWorldModel
    from torchrl_swb.train import TrainConfig, init_distributed, train

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    rank, size = init_distributed()
    try:
        torch.manual_seed(0)
        config = getattr(SWBConfig, args.preset)()
        model = SWBWorldModel(config)
        cfg = TrainConfig(iterations=args.warmup + args.iterations, space_iterations=0, batch_size=args.batch_size,
                          seq_len=args.seq_len, num_particles=args.num_particles, log_every=1,
                          checkpoint_every_s=1e9)
        history = train(model, load_dataset(args.data), cfg, progress=False)
        steps = [row["step_s"] for row in history[args.warmup:]]
        param_bytes = sum(p.numel() * p.element_size() for p in model.parameters())
        allreduce = None
        if size > 1:
            flat = torch.zeros(param_bytes // 4)
            times = []
            for _ in range(11):
                dist.barrier()
                t0 = time.perf_counter()
                dist.all_reduce(flat)
                times.append(time.perf_counter() - t0)
            allreduce = statistics.median(times[1:])
        if rank == 0:
            Path(args.worker_out).write_text(json.dumps({
                "ranks": size, "threads_per_rank": args.threads, "step_s": statistics.median(steps),
                "step_times_s": steps, "param_bytes": param_bytes, "allreduce_s": allreduce}))
    finally:
        if size > 1:
            dist.destroy_process_group()


def launch(ranks: int, threads: int, data: Path, s: dict, out: Path) -> dict:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}",
           str(Path(__file__).resolve()), "--worker", "--worker-out", str(out), "--data", str(data),
           "--threads", str(threads), "--preset", s["preset"], "--batch-size", str(s["batch_size"]),
           "--seq-len", str(s["seq_len"]), "--num-particles", str(s["num_particles"]),
           "--warmup", str(s["warmup"]), "--iterations", str(s["iterations"])]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    if res.returncode != 0:
        raise RuntimeError(f"torchrun with {ranks} ranks failed:\n{res.stderr[-3000:]}")
    return json.loads(out.read_text())


def pretraining_rows(s: dict, repeats: int) -> dict:
    from torchrl_swb.data import record_dataset

    rows = {(1, 1): [], (1, 2): [], (2, 1): []}  # (ranks, threads per rank)
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "ds"
        record_dataset(DATA_ENV, data, num_episodes=s["episodes"], max_steps=s["steps"], num_envs=1,
                       env_kwargs={"image_size": s["image_size"]}, progress=False)
        for r in range(repeats):  # alternate the rows, so a load change hits all of them
            for (ranks, threads) in rows:
                got = launch(ranks, threads, data, s, Path(tmp) / "w.json")
                rows[(ranks, threads)].append(got)
                print(f"  repeat {r}: {ranks} rank(s) x {threads} thread(s): {got['step_s']:.3f} s / iteration", flush=True)
    table = {}
    for (ranks, threads), runs in rows.items():
        step = statistics.median(run["step_s"] for run in runs)
        table[f"{ranks}x{threads}"] = {
            "ranks": ranks, "threads_per_rank": threads, "step_s": step, "launch_step_s": [run["step_s"] for run in runs],
            "sequences_per_s": ranks * s["batch_size"] / step, "frames_per_s": ranks * s["batch_size"] * s["seq_len"] / step,
            "allreduce_s": statistics.median(run["allreduce_s"] for run in runs) if ranks > 1 else None,
            "param_bytes": runs[0]["param_bytes"]}
    base = table["1x1"]["sequences_per_s"]
    for row in table.values():
        row["speedup_over_1x1"] = row["sequences_per_s"] / base
    return table


def projection(t1_cpu: float, param_bytes: int, gpus=(1, 2, 4, 8)) -> dict:
    """speedup(P) = P t1 / (t1 + 2 (P - 1) / P x bytes / bandwidth) for a few t1 and bandwidths."""
    out = {}
    for label, t1 in (("t1_cpu_measured", t1_cpu), ("t1_0.1s", 0.1), ("t1_0.02s", 0.02)):
        for bw_label, bw in ASSUMED_BANDWIDTHS.items():
            comm = {P: 2 * (P - 1) / P * param_bytes / bw for P in gpus}
            out[f"{label}/{bw_label}"] = {
                "t1_s": t1, "bandwidth_Bps": bw,
                "allreduce_s": {str(P): comm[P] for P in gpus},
                "speedup": {str(P): P * t1 / (t1 + comm[P]) for P in gpus}}
    return out


#: the collection rows' settings: the a2c example's game, 4 envs in all (a SerialEnv per worker), one
#: thread in this process and in each worker; full: the shipped world model, K = 10; quick: an untrained tiny one
COLLECTOR_OVERRIDES = {
    "full": ["env.batched=serial", "env.num_envs=4", "collector.frames_per_batch=80", "logger.num_test_episodes=1",
             "threads=1"],
    "quick": ["world_model.random_init=true", "world_model.random_init_preset=tiny", "env.batched=serial",
              "env.num_envs=2", "env.max_steps=10", "collector.frames_per_batch=20", "logger.num_test_episodes=1",
              "threads=1"],
}


def collector_rows(mode: str, s: dict) -> dict:
    sys.path.insert(0, str(ROOT / "examples"))
    from rl_common import collector_throughput

    rows = {"1": [], "2": []}
    for _ in range(s["collector_repeats"]):  # alternate the rows
        for workers in rows:
            got = collector_throughput(int(workers), frames=s["frames"], overrides=COLLECTOR_OVERRIDES[mode])
            rows[workers].append(got)
            print(f"  {workers} worker(s): {got['fps']:.1f} frames/s (start {got['startup_s']:.1f} s)", flush=True)
    out = {w: {"workers": int(w), "frames_per_s": statistics.median(r["fps"] for r in runs),
               "frames_per_s_after_first": statistics.median(r["fps_after_first"] for r in runs),
               "startup_s": statistics.median(r["startup_s"] for r in runs), "runs": runs} for w, runs in rows.items()}
    out["ratio_2_over_1"] = out["2"]["frames_per_s"] / out["1"]["frames_per_s"]
    out["overrides"] = COLLECTOR_OVERRIDES[mode]
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="the tiny model, few iterations (a smoke run)")
    p.add_argument("--repeats", type=int, default=None, help="torchrun launches per row (default: the mode's)")
    p.add_argument("--skip-collector", action="store_true")
    p.add_argument("--out", default=str(RESULTS / "scaling.json"))
    # the worker mode (what torchrun runs)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--worker-out", help=argparse.SUPPRESS)
    p.add_argument("--data", help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    for name in ("--batch-size", "--seq-len", "--num-particles", "--warmup", "--iterations"):
        p.add_argument(name, type=int, help=argparse.SUPPRESS)
    p.add_argument("--preset", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker(args)
    mode = "quick" if args.quick else "full"
    s = SIZES[mode]
    t0 = time.time()
    load_before = os.getloadavg()
    print(f"pretraining ({mode}: {s['preset']} model, batch {s['batch_size']} x {s['seq_len']} steps per rank, K = "
          f"{s['num_particles']})", flush=True)
    table = pretraining_rows(s, args.repeats or s["repeats"])
    for name, row in table.items():
        print(f"  {name}: {row['step_s']:.3f} s / iteration, {row['sequences_per_s']:.2f} sequences/s "
              f"(x{row['speedup_over_1x1']:.2f} of 1x1)" + (f"; lone all-reduce of {row['param_bytes'] / 1e6:.1f} MB "
                                                           f"{1e3 * row['allreduce_s']:.1f} ms" if row["allreduce_s"] else ""))
    collection = None if args.skip_collector else collector_rows(mode, s)
    if collection is not None:
        print(f"collection: 1 worker {collection['1']['frames_per_s']:.1f} frames/s, 2 workers "
              f"{collection['2']['frames_per_s']:.1f} (x{collection['ratio_2_over_1']:.2f})")
    result = {
        "mode": mode, "settings": s, "pretraining": table, "collection": collection,
        "projection": projection(table["1x1"]["step_s"], table["1x1"]["param_bytes"]),
        "projection_model": "t(P) = t1 + 2 (P-1)/P * param_bytes / bandwidth; speedup = P t1 / t(P) (no overlap)",
        "torch_version": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
        "cpu_count": os.cpu_count(), "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
        "wall_s": time.time() - t0}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(args.out).with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
