"""Shared by the diagnostics in ``benchmarks/diag/``: their command line, models and episodes.

- :func:`make_parser`: an ``argparse`` parser whose description is the script's docstring;
- :func:`add_filter_args` / :func:`apply_filter_args`: repeated ``--set KEY=VALUE`` options that
  change the model's :class:`~torchrl_swb.config.FilterConfig` (the filter's inference settings);
- :func:`add_arch_args` / :func:`arch_changes`: repeated ``--arch KEY=VALUE`` options, only in the
  scripts that build and train a model (an :class:`~torchrl_swb.config.SWBConfig` is fixed once
  the weights exist);
- :func:`add_episode_args` / :func:`heldout`: ``--episodes``, ``--steps``, ``--seed`` and fresh
  held-out episodes;
- :func:`add_model_arg` / :func:`load_model` (a model file or a shipped checkpoint's name),
  :func:`read_training_state` / :func:`load_training_state` (a run's ``train_state.pt``);
- :func:`episodes`: each filtered episode as the tracking metrics see it (:class:`TrackedEpisode`).

A value of ``KEY=VALUE`` is read as JSON, else kept as a string, never evaluated::

    --set wrap_x=true --set imagination_velocity_std=[0.02,0.15] --set hidden_lineage=own
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from torchrl_swb.config import FilterConfig, SWBConfig, migrate_v1_config
from torchrl_swb.evaluate import HELDOUT_SEED, heldout_episodes
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.pretrained import PRETRAINED, checkpoint_path
from torchrl_swb.tracking import match_files, normalized_weights

__all__ = ["make_parser", "parse_assignment", "add_filter_args", "filter_changes", "apply_filter_args",
           "add_arch_args", "arch_changes", "add_episode_args", "heldout", "add_model_arg", "load_model",
           "read_training_state", "load_training_state", "TrackedEpisode", "episodes", "previous_actions",
           "BELIEF_KEYS", "GT_KEYS"]

FILTER_FIELDS = tuple(f.name for f in dataclasses.fields(FilterConfig))
ARCH_FIELDS = tuple(f.name for f in dataclasses.fields(SWBConfig))


# ------------------------------------------------------------------------------ the command line
def make_parser(doc: str) -> argparse.ArgumentParser:
    """A parser described by a script's docstring: its first paragraph (what it measures) as the
    description, the rest (usage, notes) as the epilog, both printed as written."""
    head, _, rest = doc.strip().partition("\n\n")
    return argparse.ArgumentParser(description=head, epilog=rest or None,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)


def parse_assignment(text: str) -> tuple[str, object]:
    """``"KEY=VALUE"`` -> ``(KEY, VALUE)``: split at the first ``=``; the value is read as JSON
    (``true``, ``0.5``, ``[0.02, 0.15]``, ``"own"``) and otherwise kept as the plain string.

    Example:
        >>> parse_assignment("imagination_velocity_std=[0.02,0.15]"), parse_assignment("hidden_lineage=own")
        (('imagination_velocity_std', [0.02, 0.15]), ('hidden_lineage', 'own'))
    """
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _as_dict(pairs) -> dict:
    return dict(pairs or ())


def add_filter_args(parser: argparse.ArgumentParser) -> None:
    """``--set KEY=VALUE`` (repeated): a change of the model's FilterConfig."""
    parser.add_argument("--set", dest="filter_set", action="append", type=parse_assignment, default=[],
                        metavar="KEY=VALUE",
                        help="change a FilterConfig field for this run (repeatable; VALUE is JSON or a plain "
                             "string, e.g. --set wrap_x=true --set imagination_velocity_std=[0.02,0.15] "
                             f"--set hidden_lineage=own). Fields: {', '.join(FILTER_FIELDS)}")


def filter_changes(args: argparse.Namespace) -> dict:
    """The ``--set`` changes, checked: an architecture (SWBConfig) field is refused, as fixed at
    training time; an unknown name gets FilterConfig's own ValueError."""
    changes = _as_dict(getattr(args, "filter_set", None))
    fixed = sorted(k for k in changes if k in ARCH_FIELDS and k not in FILTER_FIELDS)
    if fixed:
        raise ValueError(f"{fixed}: SWBConfig (architecture) fields, fixed at training time (the weights depend on "
                         f"them); --set changes FilterConfig fields only: {list(FILTER_FIELDS)}")
    FilterConfig.from_dict(changes)  # unknown names and bad values: FilterConfig's own ValueError
    return changes


def apply_filter_args(model: SWBWorldModel, args: argparse.Namespace) -> dict:
    """Apply the ``--set`` changes as ``model.filter_config = model.filter_config.replace(**changes)``
    (validated); returns the changes."""
    changes = filter_changes(args)
    if changes:
        model.filter_config = model.filter_config.replace(**changes)
    return changes


def add_arch_args(parser: argparse.ArgumentParser) -> None:
    """``--arch KEY=VALUE`` (repeated): an SWBConfig change, for the scripts that build and train a model."""
    parser.add_argument("--arch", dest="arch_set", action="append", type=parse_assignment, default=[],
                        metavar="KEY=VALUE",
                        help="change an SWBConfig (architecture) field of the model this script builds and trains "
                             "(repeatable; VALUE is JSON or a plain string, e.g. --arch sigma=0.05)")


def arch_changes(args: argparse.Namespace) -> dict:
    """The ``--arch`` changes, checked: a FilterConfig field is sent to ``--set``; an unknown name
    gets SWBConfig's own ValueError (the values are validated when the config is built)."""
    changes = _as_dict(getattr(args, "arch_set", None))
    moved = sorted(k for k in changes if k in FILTER_FIELDS)
    if moved:
        raise ValueError(f"{moved}: FilterConfig fields (how the filter runs, not the architecture): use --set")
    unknown = {k: v for k, v in changes.items() if k not in ARCH_FIELDS}
    if unknown:
        SWBConfig.from_dict(unknown)  # raises SWBConfig's own ValueError (the values are checked on replace)
    if "encoder_channels" in changes:
        changes["encoder_channels"] = tuple(changes["encoder_channels"])
    return changes


def add_episode_args(parser: argparse.ArgumentParser, *, episodes: int, steps: int = 50,
                     seed: int = HELDOUT_SEED) -> None:
    """``--episodes``, ``--steps`` and ``--seed`` (the first episode's reset seed) of held-out episodes."""
    parser.add_argument("--episodes", type=int, default=episodes, help=f"held-out episodes (default {episodes})")
    parser.add_argument("--steps", type=int, default=steps, help=f"steps per episode (default {steps})")
    parser.add_argument("--seed", type=int, default=seed,
                        help=f"reset seed of the first episode (default {seed}, the held-out test seeds; "
                             "30000: validation episodes)")


def heldout(args: argparse.Namespace, env_id: str = "swb/BranchingSprites-NoSpawn2-v0", **env_kwargs):
    """Fresh held-out episodes of ``--episodes`` x ``--steps`` from ``--seed`` (64 x 64 unless said)."""
    env_kwargs.setdefault("image_size", 64)
    return heldout_episodes(env_id, num_episodes=args.episodes, steps=args.steps, seed=args.seed, **env_kwargs)


# ----------------------------------------------------------------------------------------- models
def load_model(path_or_name: str) -> SWBWorldModel:
    """A model file written by ``SWBWorldModel.save``, or a shipped checkpoint by name (``maze``)."""
    path = Path(path_or_name)
    if not path.is_file() and path_or_name in PRETRAINED:
        path = checkpoint_path(path_or_name)
    return SWBWorldModel.load(path)


def add_model_arg(parser: argparse.ArgumentParser, default: str = "branching_sprites") -> None:
    """An optional positional ``model``: a model file or a shipped checkpoint's name."""
    parser.add_argument("model", nargs="?", default=default,
                        help=f"a model file (SWBWorldModel.save) or a shipped checkpoint's name "
                             f"(default {default}: checkpoints/{default}.pt)")


def tracking_setup(doc: str, *, episodes: int, extra=None) -> tuple[argparse.Namespace, SWBWorldModel]:
    """The options every tracking diagnostic takes, parsed, and its model: ``model``, ``--set``,
    ``--episodes`` / ``--steps`` / ``--seed``, ``--particles`` (K, default 10) and whatever
    ``extra(parser)`` adds. Sets torch to ``--threads`` (1 unless ``extra`` adds it) and returns
    ``(args, model)`` with the filter changes applied (``args.filter_changes``)."""
    p = make_parser(doc)
    add_model_arg(p)
    add_filter_args(p)
    add_episode_args(p, episodes=episodes)
    p.add_argument("--particles", type=int, default=10, help="K (default 10)")
    if extra is not None:
        extra(p)
    args = p.parse_args()
    torch.set_num_threads(getattr(args, "threads", 1))
    model = load_model(args.model)
    args.filter_changes = apply_filter_args(model, args)
    return args, model


def read_training_state(path: str) -> tuple[SWBConfig, FilterConfig, dict, dict]:
    """``(config, filter_config, weights, state)`` of a run's training state: ``RUN`` (its
    ``RUN/train_state.pt``), a ``train_state.pt``, or a model file or shipped checkpoint's name
    (``state`` is then the file's dict).

    A state written before the config split (one config with every switch) is migrated: its
    inference switches become the filter config; a newer one has the paper's, ``FilterConfig()``
    (what training runs with).
    """
    p = Path(path)
    if p.is_dir():
        p = p / "train_state.pt"
    elif not p.exists() and path in PRETRAINED:
        p = checkpoint_path(path)
    try:  # weights only: a file that needs pickled code is refused, never run
        state = torch.load(p, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:  # not a torch file, or one that needs pickled code
        raise ValueError(f"{str(p)!r} is not a training state or model file this code reads (weights only, "
                         f"no pickled code): {err}") from None
    if isinstance(state, dict) and state.get("format") == "torchrl_swb.SWBWorldModel":  # a model file
        model = SWBWorldModel.load(p)
        return model.config, model.filter_config, model.state_dict(), state
    if not isinstance(state, dict) or not {"config", "model"} <= set(state):
        raise ValueError(f"{str(p)!r} is neither a training state (torchrl_swb.train.save_training_state) "
                         "nor a model file")
    d = state["config"]
    if set(d) - set(ARCH_FIELDS):  # a version-1 config: the filter's switches were in it
        cfg, fc = migrate_v1_config(d)
    else:
        cfg, fc = SWBConfig.from_dict(d), FilterConfig()
    return cfg, fc, state["model"], state


def load_training_state(path: str) -> tuple[SWBWorldModel, dict]:
    """The model of :func:`read_training_state` with its weights loaded: ``(model, state)``
    (``state.get("iteration")``: the iteration it was written at, where the file has one)."""
    cfg, fc, weights, state = read_training_state(path)
    model = SWBWorldModel(cfg, fc)
    model.load_state_dict(weights)
    return model, state


# --------------------------------------------------------------------------------------- episodes
BELIEF_KEYS = ("log_weights", "ids", "visible", "position", "ancestors")
GT_KEYS = ("gt_position", "gt_visible", "gt_present")


class TrackedEpisode:
    """One filtered episode as :mod:`torchrl_swb.tracking` scores it: the arrays (``ids``, ``visible``,
    ``position``, ``ancestors``, ``gt_position``, ``gt_present``, ``gt_visible`` = visible and
    present), the particle ``weights`` [T, K] and ``matched_id`` [T, K, J]: per step and particle,
    the id of the active file the Hungarian matching pairs with object j (within ``max_distance``),
    0 where none."""

    def __init__(self, belief: dict, gt: dict, max_distance: float = 0.3):
        self.log_weights = np.asarray(belief["log_weights"], dtype=np.float64)
        self.ids = np.asarray(belief["ids"])
        self.visible = np.asarray(belief["visible"], dtype=bool)
        self.position = np.asarray(belief["position"], dtype=np.float64)
        self.ancestors = np.asarray(belief["ancestors"])
        self.gt_position = np.asarray(gt["gt_position"], dtype=np.float64)
        self.gt_present = np.asarray(gt["gt_present"], dtype=bool)
        self.gt_visible = np.asarray(gt["gt_visible"], dtype=bool) & self.gt_present
        self.weights = normalized_weights(self.log_weights)
        match, _ = match_files(self.gt_position, self.gt_present, self.position, self.ids > 0, max_distance)
        ids = np.take_along_axis(self.ids, np.maximum(match, 0), axis=-1)
        self.matched_id = np.where(match >= 0, ids, 0)


def episodes(tr: dict, eps, max_distance: float = 0.3):
    """Yield ``(e, belief, gt, TrackedEpisode)`` per episode of ``filter_episodes`` output ``tr``
    (numpy dicts of the belief's and the ground truth's keys)."""
    for e in range(eps["pixels"].shape[0]):
        belief = {k: tr[k][e].numpy() for k in BELIEF_KEYS}
        gt = {k: eps[k][e].numpy() for k in GT_KEYS}
        yield e, belief, gt, TrackedEpisode(belief, gt, max_distance)


def previous_actions(ds, steps: int):
    """a_{t-1} of a dataset's episodes (``action`` holds the action taken *after* x_t): 0 at t = 0."""
    act = ds["action"][:, :steps]
    return torch.cat([torch.zeros_like(act[:, :1]), act[:, :-1]], 1)
