"""Before / after: the world model's step times on an older commit against this checkout.

    python benchmarks/speed_ab.py --base 0f9e85a                 # 3 alternating pairs of processes
    python benchmarks/speed_ab.py --base 0f9e85a --pairs 5 --threads 2

The older commit is checked out into a temporary ``git worktree`` (removed afterwards). Each pair
runs one fresh process on the old code and one on this checkout's, in alternating order, so a
drift of the shared machine hits both alike; every process times the same workloads (the shipped
Branching Sprites model, held-out frames): the filter step at 8 and 32 envs (K = 10, no_grad), the
prior-only imagination step at 32 envs (K = 10) and a training iteration (batch 4 x 30 steps,
K = 4: ELBO, backward, clip, Adam). Reported: each side's median over its processes of their
per-process medians, and old / new. Writes benchmarks/results/speed_ab.json (``--out``).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CHECKPOINT = ROOT / "checkpoints" / "branching_sprites.pt"
WORKLOADS = ("filter_B8_K10", "filter_B32_K10", "imagination_B32_K10", "train_B4_T30_K4")


def worker(repo: str, threads: int, repeats: int) -> dict:
    """Time the workloads with the code of ``repo`` (run in a fresh process): median seconds each."""
    sys.path[:0] = [repo, str(Path(repo) / "benchmarks")]
    import torch

    torch.set_num_threads(threads)
    from torchrl_swb.evaluate import heldout_episodes
    from torchrl_swb.model import SWBWorldModel
    import torchrl_swb

    if not Path(torchrl_swb.__file__).resolve().is_relative_to(Path(repo).resolve()):
        raise RuntimeError(f"imported torchrl_swb from {torchrl_swb.__file__}, not from {repo}")

    model = SWBWorldModel.load(str(CHECKPOINT)).eval()
    px = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=32, steps=30, image_size=64)["pixels"]

    def filtered(B, K, burn_in=5):
        g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            belief = model.init_belief([B], K)
            for t in range(burn_in):
                belief, _ = model.filter_step(belief, px[:B, t], generator=g)
        return belief

    def filter_fn(B, K):
        belief, frame = filtered(B, K), px[:B, 5]
        return lambda: model.filter_step(belief, frame, generator=torch.Generator().manual_seed(1))

    def imagine_fn(B, K):
        belief, step = filtered(B, K), model.belief_filter()
        return lambda: step.prior_step(belief, None, torch.Generator().manual_seed(1), render=False)

    opt = torch.optim.Adam(model.parameters(), lr=3e-4)

    def train_iteration():
        model.train()
        opt.zero_grad(set_to_none=True)
        model.elbo(px[:4, :30], num_particles=4, generator=torch.Generator().manual_seed(2)).loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        model.eval()

    fns = {"filter_B8_K10": filter_fn(8, 10), "filter_B32_K10": filter_fn(32, 10),
           "imagination_B32_K10": imagine_fn(32, 10), "train_B4_T30_K4": train_iteration}
    out = {}
    for name, fn in fns.items():
        n = max(2, repeats // 3) if name.startswith("train") else repeats
        with torch.no_grad() if not name.startswith("train") else torch.enable_grad():
            fn()
            times = []
            for _ in range(n):
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
        out[name] = statistics.median(times)
    return out


def run_side(repo: str, threads: int, repeats: int) -> dict:
    res = subprocess.run([sys.executable, __file__, "--worker", repo, "--threads", str(threads),
                          "--repeats", str(repeats)], capture_output=True, text=True, timeout=1800)
    if res.returncode != 0:
        raise RuntimeError(f"the timing process on {repo} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", help="the older commit (any git revision)")
    parser.add_argument("--pairs", type=int, default=3, help="alternating pairs of processes")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per workload and process")
    parser.add_argument("--out", default=str(RESULTS / "speed_ab.json"))
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.threads, args.repeats)))
        return {}
    if not args.base:
        parser.error("--base is required (the commit to compare against)")
    if args.pairs < 1:
        parser.error(f"--pairs must be >= 1, got {args.pairs}")
    base = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", args.base + "^{commit}"],
                          capture_output=True, text=True)
    if base.returncode != 0:
        parser.error(f"--base {args.base!r} is not a commit of this repository")
    base_sha = base.stdout.strip()
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True).stdout.strip())
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        tree = str(Path(tmp) / "base")
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", tree, base_sha],
                       check=True, capture_output=True)
        try:
            runs = {"old": [], "new": []}
            for i in range(args.pairs):
                order = (("old", tree), ("new", str(ROOT))) if i % 2 == 0 else (("new", str(ROOT)), ("old", tree))
                for side, repo in order:
                    runs[side].append(run_side(repo, args.threads, args.repeats))
                    print(f"pair {i + 1}/{args.pairs} {side}: " +
                          ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in runs[side][-1].items()), flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", tree], capture_output=True)
    med = {side: {k: statistics.median(r[k] for r in rs) for k in WORKLOADS} for side, rs in runs.items()}
    speedup = {k: med["old"][k] / med["new"][k] for k in WORKLOADS}
    for k in WORKLOADS:
        print(f"{k:22s} old {1e3 * med['old'][k]:8.1f} ms   new {1e3 * med['new'][k]:8.1f} ms   old/new {speedup[k]:.2f}")
    result = {"base": base_sha, "head": head, "head_has_uncommitted_changes": dirty, "pairs": args.pairs,
              "threads": args.threads, "repeats": args.repeats, "checkpoint": str(CHECKPOINT.relative_to(ROOT)),
              "workloads": list(WORKLOADS), "median_s": med, "old_over_new": speedup, "runs": runs,
              "load_average": {"before": load_before, "after": os.getloadavg()[0], "cpu_count": os.cpu_count()}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    tmp_out = Path(args.out).with_suffix(".json.tmp")
    tmp_out.write_text(json.dumps(result, indent=2))
    tmp_out.replace(args.out)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
