"""The learning curve of a pretraining run: ELBO and held-out tracking figures against wall clock.

    python benchmarks/pretrain_curve.py outputs/pretrain                  # -> results/pretrain_branching_sprites.{json,png}
    python benchmarks/pretrain_curve.py outputs/run16 --out benchmarks/results/other.json

Reads ``RUN/history.json`` (or ``RUN/train_state.pt`` of a run still going), whose rows carry the
held-out figures that ``examples/pretrain.py`` measures every ``eval.every_minutes``, and writes
the curve (JSON) and a plot (PNG) with the quality bars of the world-model issue; it also prints
the first wall-clock time at which bars 1-3 (visible error, re-attachment, false files) and all
four held at once.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from torchrl_swb.tracking import QUALITY_BARS, meets_quality_bar

RESULTS = Path(__file__).resolve().parent / "results"
FIRST_THREE = ("visible_position_error", "reattachment_rate", "false_files_per_step")


def load_history(run: Path) -> tuple[list[dict], dict]:
    """Rows of the run's log and its training config (from the resumable state, read with
    ``weights_only=True``: a state that needs pickled code is refused with a ValueError, never run)."""
    from torchrl_swb.train import load_training_state

    state = load_training_state(run / "train_state.pt") if (run / "train_state.pt").exists() else {}
    if (run / "history.json").exists():
        history = json.loads((run / "history.json").read_text())
    elif state:
        history = state["history"]
    else:
        raise FileNotFoundError(f"{run} holds neither history.json nor train_state.pt")
    return history, {"train": state.get("train_config"), "model": state.get("config")}


def time_to_quality(history: list[dict], names) -> float | None:
    """Wall-clock minutes of the first held-out evaluation meeting every bar in ``names``."""
    for row in history:
        if "heldout" in row and all(meets_quality_bar({k: row["heldout"][k]})[k] for k in names):
            return row["wall_s"] / 60
    return None


def plot(history: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    elbo = [(r["wall_s"] / 60, r["objective"]) for r in history if r["phase"] == "elbo"]
    held = [r for r in history if "heldout" in r]
    fig, axes = plt.subplots(1, 5, figsize=(20, 3.4))
    if elbo:
        axes[0].plot(*zip(*elbo), lw=0.8)
    axes[0].set(title="ELBO per step (training batches)", xlabel="minutes")
    for ax, name in zip(axes[1:], QUALITY_BARS):
        op, bar = QUALITY_BARS[name]
        ax.plot([r["wall_s"] / 60 for r in held], [r["heldout"][name] for r in held], "o-", ms=3)
        ax.axhline(bar, color="tab:red", ls="--", lw=1, label=f"bar {op} {bar}")
        ax.set(title=name.replace("_", " "), xlabel="minutes")
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the run's output folder (examples/pretrain.py out=...)")
    parser.add_argument("--out", type=Path, default=RESULTS / "pretrain_branching_sprites.json")
    parser.add_argument("--command", default=None, help="the command that produced the run (recorded)")
    args = parser.parse_args()
    history, cfg = load_history(args.run)
    held = [r for r in history if "heldout" in r]
    summary = {
        "run": str(args.run), "command": args.command, **cfg,
        "iterations": history[-1]["iteration"] if history else 0,
        "wall_minutes": history[-1]["wall_s"] / 60 if history else 0.0,
        "bars": {k: list(v) for k, v in QUALITY_BARS.items()},
        "minutes_to_bars_1_3": time_to_quality(history, FIRST_THREE),
        "minutes_to_all_bars": time_to_quality(history, tuple(QUALITY_BARS)),
        "heldout": [{"iteration": r["iteration"], "minutes": r["wall_s"] / 60, **r["heldout"]} for r in held],
        "elbo": [{"iteration": r["iteration"], "minutes": r["wall_s"] / 60, "objective": r["objective"]}
                 for r in history if r["phase"] == "elbo"],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=1, default=float))
    png = args.out.with_suffix(".png")
    plot(history, png, f"{args.run}: {summary['iterations']} iterations, {summary['wall_minutes']:.0f} min")
    for r in held:
        print(f"{r['wall_s'] / 60:6.1f} min  it {r['iteration']:5d}  " + ", ".join(f"{k} {r['heldout'][k]:.3f}" for k in QUALITY_BARS))
    print(f"bars 1-3 first met at {summary['minutes_to_bars_1_3']} min; all four at {summary['minutes_to_all_bars']} min")
    print(f"wrote {args.out} and {png}")


if __name__ == "__main__":
    main()
