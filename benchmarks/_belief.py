"""Shared by the belief benchmarks (tracking, mot, spawn, ablation): models, episodes, rows, plots.

A *row* is one model evaluated one way: a label, the world model, K (and N) at test. SWB-family
checkpoints (SWB, GSWM-like, ablations) are :class:`~torchrl_swb.model.SWBWorldModel` files; an
AESMC row needs :mod:`torchrl_swb.baselines.aesmc` and its position probe.
"""
from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_swb.evaluate import HELDOUT_SEED, belief_metrics, heldout_episodes
from torchrl_swb.model import SWBWorldModel

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CHECKPOINTS = ROOT / "checkpoints"


def _same_size(model, name: str, image_size: int | None):
    """The shipped ``model`` itself, or None (with a note) when its image size is not ``image_size``."""
    if image_size is not None and model.config.image_size != image_size:
        print(f"skipping the shipped {name}: its image size {model.config.image_size} is not the "
              f"{image_size} of the SWB model under test")
        return None
    return model


def load_swb(path: str | None, name: str = "branching_sprites", *, image_size: int | None = None) -> SWBWorldModel | None:
    """A checkpoint file, or the shipped ``name`` when ``path`` is None; None if neither exists,
    or if the shipped one's image size differs from ``image_size`` (the row is then skipped)."""
    if path:
        return SWBWorldModel.load(path)
    if (CHECKPOINTS / f"{name}.pt").exists():
        return _same_size(SWBWorldModel.from_pretrained(name), name, image_size)
    return None


def is_model_file(name_or_path: str) -> bool:
    """Whether a ``--model`` argument names a model file (else a shipped checkpoint's name)."""
    return Path(name_or_path).is_file()


def model_stem(name_or_path: str) -> str:
    """A ``--model`` argument as it appears in cache and result names: a file's stem, or the name."""
    return Path(name_or_path).stem if is_model_file(name_or_path) else name_or_path


def load_named_swb(name_or_path: str) -> SWBWorldModel:
    """A ``--model`` argument's world model: a model file (``SWBWorldModel.save``) or a shipped name."""
    return SWBWorldModel.load(name_or_path) if is_model_file(name_or_path) else SWBWorldModel.from_pretrained(name_or_path)


def model_source(name_or_path: str) -> str:
    """What a belief cache records as its model: the file, or ``pretrained:NAME``."""
    return str(name_or_path) if is_model_file(name_or_path) else f"pretrained:{name_or_path}"


class AESMCRow:
    """An AESMC model with its position probe, evaluated through the probe's read-out."""

    def __init__(self, path: str | Path):
        from torchrl_swb.baselines.aesmc import AESMCWorldModel, load_probe

        self.model = AESMCWorldModel.load(path)
        self.probe = load_probe(probe_path(path))
        self.config = self.model.config


def probe_path(path: str | Path) -> Path:
    """Where the probe of an AESMC checkpoint lives: ``NAME_probe.pt`` beside ``NAME.pt``."""
    path = Path(path)
    return path.with_name(path.stem + "_probe.pt")


def load_aesmc(path: str | None, name: str = "aesmc_sprites", *, image_size: int | None = None) -> AESMCRow | None:
    """An AESMC checkpoint and its probe, or the shipped ``name``; None if absent (or, shipped, of
    another image size than ``image_size``)."""
    if path:
        return AESMCRow(path)
    path = CHECKPOINTS / f"{name}.pt"
    return _same_size(AESMCRow(path), name, image_size) if path.exists() else None


def episodes_for(env_id: str, num_episodes: int, steps: int, image_size: int, segments: bool = True):
    return heldout_episodes(env_id, num_episodes=num_episodes, steps=steps, image_size=image_size,
                            segments=segments)


def evaluate_row(model, episodes, *, num_particles: int, num_files: int | None = None,
                 generate_from: int | None = None, seed: int = 0) -> dict:
    """Belief metrics of one row; adds the wall time it took."""
    t0 = time.time()
    if isinstance(model, AESMCRow):
        out = belief_metrics(model.model, episodes, num_particles=num_particles, generate_from=generate_from,
                             seed=seed, files_of=model.probe.as_files)
    else:
        out = belief_metrics(model, episodes, num_particles=num_particles, num_files=num_files,
                             generate_from=generate_from, seed=seed)
    out["seconds"] = round(time.time() - t0, 1)
    return out


def settings(args, **extra) -> dict:
    return {"quick": bool(args.quick), "episodes": args.episodes, "steps": args.steps,
            "heldout_seeds": [HELDOUT_SEED, HELDOUT_SEED + args.episodes - 1],
            "torch_threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
            **extra}


def to_json(obj):
    if isinstance(obj, np.ndarray):
        return [None if np.isnan(v) else float(v) for v in obj.ravel()] if obj.ndim == 1 else obj.tolist()
    if isinstance(obj, (np.floating, float)):
        return None if np.isnan(obj) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    raise TypeError(type(obj))


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path) -> None:
    """Lay out, write (110 dpi) and close a figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def parser_with_models(doc: str, *, episodes: int, steps: int, out: str, gswm: bool = True):
    """The arguments every belief benchmark shares: --swb (and --gswm), --episodes, --steps, --quick, --out."""
    import argparse

    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--swb", default=None, help="SWB checkpoint (default: the shipped branching_sprites)")
    if gswm:
        parser.add_argument("--gswm", default=None,
                            help="GSWM-like checkpoint (default: checkpoints/gswm_like_sprites.pt if present)")
    parser.add_argument("--episodes", type=int, default=episodes)
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(RESULTS / out))
    return parser


def write(result: dict, out: str | Path) -> Path:
    """Write the json atomically (a temporary file renamed over the target)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(json.dumps(result, indent=2, default=to_json))
    tmp.replace(out)
    print(f"wrote {out}")
    return out
