"""Supervised reasoning on the frozen belief (the paper's Table 2) on ``swb/MazeReasoning-v0``.

    python benchmarks/reasoning.py                      # SWB and AESMC (maze_reasoning, aesmc_maze_reasoning), K = 1 / 3 / 5 / 10, 3 seeds
    python benchmarks/reasoning.py --swb FILE --aesmc FILE   # world models trained on the reasoning variant
    python benchmarks/reasoning.py --quick              # tiny untrained models, a smoke run
    python benchmarks/reasoning.py --kinds swb --out A.json   # one model's rows (another process: --kinds aesmc)
    python benchmarks/reasoning.py --merge A.json B.json      # join them into benchmarks/results/reasoning.json

Every step of a reasoning episode is labelled with the total value of the objects on goal cells,
visible or hidden (13 classes). For each world model and K, the training episodes (reset seeds
40000+) and the test episodes (45000+) are filtered once by the frozen model
(:func:`~torchrl_swb.reasoning.belief_dataset`); a :class:`~torchrl_swb.reasoning.BeliefClassifier`
is trained on the training steps per seed and scored on every test step. Every SWB file carries the
model's rendered background under it and its glimpse colour (the label is whether an object stands
on a goal cell, which is background); the ``truth`` row (the ceiling) reads the true positions,
values and the true background through the same readout. Rows: ``swb_K*``, ``aesmc_K*``, ``truth``
and the majority class.
Accuracy mean ± std over seeds; also on the steps where some object is hidden.

The default world models, ``maze_reasoning`` and ``aesmc_maze_reasoning``, were trained on random
episodes of the reasoning variant itself (same data, same wall-clock budget).
Writes ``benchmarks/results/reasoning.json``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _belief import RESULTS, write  # noqa: E402

from torchrl_swb import SWBConfig, SWBWorldModel  # noqa: E402
from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel  # noqa: E402
from torchrl_swb.reasoning import (BeliefClassifier, belief_dataset, fit_classifier, reasoning_episodes,  # noqa: E402
                                   truth_features)

PAPER = {"swb": {1: 30.1, 3: 43.1, 5: 60.8, 10: 63.4}, "aesmc": {1: 29.3, 3: 37.6, 5: 47.2, 10: 54.2}}
NUM_CLASSES = 13


def load(args):
    if args.quick:
        torch.manual_seed(0)
        return {"swb": SWBWorldModel(SWBConfig.tiny()).eval(), "aesmc": AESMCWorldModel(AESMCConfig.tiny()).eval()}
    from torchrl_swb.pretrained import checkpoint_path

    return {"swb": SWBWorldModel.load(args.swb or checkpoint_path("maze_reasoning")).eval(),
            "aesmc": AESMCWorldModel.load(args.aesmc or checkpoint_path("aesmc_maze_reasoning")).eval()}


def score(train, test, eps_tr, eps_te, args, name: str) -> dict:
    accs, hid = [], []
    mask = eps_te["some_hidden"].reshape(-1)
    for s in range(args.seeds):
        torch.manual_seed(s)
        clf = BeliefClassifier.for_data(train, NUM_CLASSES)
        r = fit_classifier(clf, train, eps_tr["label"], test, eps_te["label"], iterations=args.iterations,
                           seed=s, progress=False)
        with torch.no_grad():
            te = test.reshape(-1)
            pred = torch.cat([clf(te[i:i + 2048]).argmax(-1) for i in range(0, len(te), 2048)])
        y = eps_te["label"].reshape(-1)
        accs.append(r["accuracy"])
        hid.append(float((pred[mask] == y[mask]).float().mean()) if mask.any() else float("nan"))
        print(f"{name} seed {s}: accuracy {r['accuracy']:.3f} (hidden steps {hid[-1]:.3f}; majority "
              f"{r['majority_accuracy']:.3f})", flush=True)
    return {"accuracy": float(np.mean(accs)), "std": float(np.std(accs)), "per_seed": accs,
            "hidden_accuracy": float(np.mean(hid)), "majority_accuracy": r["majority_accuracy"]}


SETTINGS = ("train_episodes", "test_episodes", "steps", "seeds", "iterations")


def merge(paths, out) -> dict:
    """Join the ``rows`` of several runs' result files into ``out``; refuses files whose settings
    (episodes, steps, seeds, classifier iterations) differ, naming the first that does."""
    import json

    runs = [json.loads(Path(p).read_text()) for p in paths]
    for p, r in zip(paths, runs):
        if any(r.get(k) != runs[0].get(k) for k in SETTINGS):
            raise ValueError(f"--merge: {p} was run with other settings than {paths[0]} "
                             f"({ {k: r.get(k) for k in SETTINGS} } vs { {k: runs[0].get(k) for k in SETTINGS} })")
    result = dict(runs[0])
    result["rows"] = {k: v for r in runs for k, v in r["rows"].items()}
    result["seconds"] = sum(r.get("seconds", 0.0) for r in runs)
    result["merged_from"] = [str(p) for p in paths]
    write(result, out)
    for name, r in result["rows"].items():
        print(f"{name:10s} {100 * r['accuracy']:5.1f} ± {100 * r['std']:.1f} %")
    return result


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--swb", default=None, help="SWB model file (default: the shipped maze_reasoning)")
    p.add_argument("--aesmc", default=None, help="AESMC model file (default: the shipped aesmc_maze_reasoning)")
    p.add_argument("--particles", type=int, nargs="+", default=[1, 3, 5, 10])
    p.add_argument("--train-episodes", type=int, default=200)
    p.add_argument("--test-episodes", type=int, default=50)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--iterations", type=int, default=2000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--kinds", nargs="+", choices=("swb", "aesmc"), default=["swb", "aesmc"],
                   help="the world models' rows to run (two processes can run one each; --merge joins them)")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="join the rows of earlier runs' files (same settings) into --out; runs nothing")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=str(RESULTS / "reasoning.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.merge:
        merge(args.merge, args.out)
        return
    if args.quick:
        import tempfile

        args.particles, args.train_episodes, args.test_episodes, args.steps = [1, 2], 4, 2, 6
        args.seeds, args.iterations = 1, 5
        if args.out == str(RESULTS / "reasoning.json"):
            args.out = str(Path(tempfile.mkdtemp(prefix="swb_reasoning_quick_")) / "reasoning.json")
    models = load(args)
    S = models["swb"].config.image_size
    t0 = time.time()
    eps_tr = reasoning_episodes(args.train_episodes, args.steps, seed=40000, image_size=S)
    eps_te = reasoning_episodes(args.test_episodes, args.steps, seed=45000, image_size=S)
    for eps in (eps_tr, eps_te):
        eps["some_hidden"] = ~eps["gt_visible"].all(-1)  # steps where some object is hidden
    result = {"train_episodes": args.train_episodes, "test_episodes": args.test_episodes, "steps": args.steps,
              "seeds": args.seeds, "iterations": args.iterations, "paper": PAPER, "rows": {},
              "hidden_step_share": float(eps_te["some_hidden"].float().mean())}
    result["rows"]["truth"] = score(truth_features(eps_tr), truth_features(eps_te), eps_tr, eps_te, args, "truth")
    for kind in args.kinds:
        for K in args.particles:
            t1 = time.time()
            tr = belief_dataset(models[kind], eps_tr["pixels"], num_particles=K, progress=not args.quick)
            te = belief_dataset(models[kind], eps_te["pixels"], num_particles=K, progress=not args.quick)
            row = score(tr, te, eps_tr, eps_te, args, f"{kind}_K{K}")
            row["seconds"] = time.time() - t1
            result["rows"][f"{kind}_K{K}"] = row
            write(result, args.out)
    result["seconds"] = time.time() - t0
    for name, r in result["rows"].items():
        print(f"{name:10s} {100 * r['accuracy']:5.1f} ± {100 * r['std']:.1f} % (hidden steps "
              f"{100 * r['hidden_accuracy']:.1f} %)")
    write(result, args.out)


if __name__ == "__main__":
    main()
