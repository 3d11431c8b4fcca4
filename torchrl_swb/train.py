"""Pretraining the world model on a recorded dataset: curriculum, AESMC ELBO, checkpoints, logs.

Paper §4.3 and appendix "Curriculum": for the first ``space_iterations`` the image encoder is
trained alone with the SPACE auto-encoding objective; then the whole model maximises the AESMC
ELBO (the encoder with it). Adam, gradient clipping by norm.

Distributed (``torchrun``; :func:`init_distributed`): with ``torch.distributed`` initialised,
every rank runs :func:`train` on the same dataset and the model is wrapped in
``DistributedDataParallel``, so gradients are averaged over the ranks before the clipping and the
Adam step (one optimiser step a batch, as with one process). ``batch_size`` and ``space_batch``
are per rank (PyTorch's convention): the sampler draws one global batch of ``world_size x
batch_size`` windows from a generator seeded alike on every rank, and rank r trains on its
r-th share, so P ranks see what one process with P times the batch would see. The model's noise
(particles, Gumbel matches) is torch's generator, seeded ``seed + rank`` (rank 0's is a
single-process run's). Rank 0 alone writes checkpoints, logs, the progress bar and calls
``on_log``; the stop at ``max_minutes`` is rank 0's decision, broadcast. A checkpoint holds the
shared sampler state and rank 0's torch RNG, so a run resumes on another number of ranks (its
global batch is then the new ``world_size x batch_size``).

Checkpoints (``save_training_state``) hold the model, the optimiser, the iteration, the sampler's
and torch's RNG states, the log so far and both configs; ``resume=True`` continues from one
exactly. They are written atomically (temporary file, then rename), so a killed run never leaves a
broken file; a run starting removes the temporary files that killed runs left
(:func:`~torchrl_swb.data.remove_stale_temporaries`). A checkpoint holds tensors and plain
containers only and is read back with ``torch.load(weights_only=True)``
(:func:`load_training_state`): a file that needs pickled code is refused, never run.

A resumed run must have the settings of the run it continues: the model config and every
:class:`TrainConfig` field but :data:`RESUMABLE_FIELDS` (how long it runs, how often it logs and
checkpoints); another value is refused naming each field (:func:`resume_changes`). It drops the
rows that the killed run logged after its last checkpoint, from the log and from a CSV logger's
files (:func:`truncate_csv_logs`), so that no step is logged twice.
"""
from __future__ import annotations

import numbers
import os
import time
import warnings
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import torch
import torch.distributed as dist
from tensordict import TensorDict

from .config import FilterConfig
from .data import remove_stale_temporaries
from .model import SWBWorldModel, load_weights


def world() -> tuple[int, int]:
    """``(rank, world_size)`` of the initialised ``torch.distributed`` process group, else ``(0, 1)``.

    >>> world()
    (0, 1)
    """
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(device: str | torch.device = "cpu", *, timeout_minutes: float = 120.0) -> tuple[int, int]:
    """Join the process group that ``torchrun`` describes (``WORLD_SIZE`` > 1 in the environment;
    ``RANK``, ``MASTER_ADDR``, ``MASTER_PORT`` set by it), with backend ``nccl`` when ``device``
    is CUDA and ``gloo`` otherwise; returns :func:`world`. Without ``torchrun`` (or with
    ``WORLD_SIZE=1``) nothing is initialised and it returns ``(0, 1)``.

    ``timeout_minutes`` bounds every collective's wait: the other ranks wait for rank 0 while it
    records a missing dataset or evaluates held-out episodes.
    """
    from datetime import timedelta

    if dist.is_initialized() or int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return world()
    backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, timeout=timedelta(minutes=timeout_minutes))
    return world()


class _Objective(torch.nn.Module):
    """The training objective as a module's ``forward`` (what ``DistributedDataParallel`` hooks):
    ``("space", x, kwargs)`` -> ``model.space_loss``, ``("elbo", pixels, actions, kwargs)`` ->
    ``model.elbo``; returns ``(loss, value)`` tensors (DDP finds the used parameters from them)."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, phase: str, *args, **kwargs):
        if phase == "space":
            out = self.model.space_loss(*args, **kwargs)
            return out.loss, -out.loss.detach()
        out = self.model.elbo(*args, **kwargs)
        return out.loss, out.elbo.detach().mean()


@dataclass
class TrainConfig:
    """Settings of :func:`train` (one line each; the defaults are sized for a 2-core CPU)."""

    iterations: int = 3000  #: total optimiser steps (curriculum included)
    space_iterations: int = 500  #: SPACE-only curriculum steps at the start (the paper: 3000)
    batch_size: int = 8  #: sequences per step (per rank under torchrun)
    seq_len: int = 10  #: steps per training sequence
    space_batch: int = 32  #: frames per SPACE step (per rank under torchrun)
    num_particles: int = 4  #: K in training (the paper: 10)
    lr: float = 3e-4  #: Adam learning rate of the ELBO phase (the paper: 1e-4, with far more steps)
    space_lr: float = 1e-3  #: Adam learning rate of the SPACE curriculum
    space_background_iterations: int = 0  #: with the background module: the first curriculum steps train the background alone, to reconstruct each frame's episode median (not in the paper, see SWBWorldModel.space_loss)
    space_kl_warmup_iterations: int = 0  #: the first foreground curriculum steps weight the cells' where / depth / what KL by a β rising linearly from 0 to 1, so cells on objects learn to draw them before the KL of every cell can switch all presences off (not in the paper; measured on Food Chase, docs/experiments/pretraining_foodchase.md)
    visibility_warmup_iterations: int = 0  #: the first ELBO steps tie visibility to the match (FilterConfig.visibility_from_match), so renderer and prior learn the objects before the visibility posterior may turn files off (not in the paper; measured on Food Chase, docs/experiments/pretraining_foodchase.md)
    grad_clip: float = 10.0  #: max gradient norm
    seed: int = 0  #: seeds the sampler and the model's noise
    log_every: int = 10  #: iterations between log lines
    checkpoint_every_s: float = 300.0  #: seconds between training-state checkpoints
    max_minutes: float | None = None  #: stop after this wall-clock time (checkpointing first)


def space_kl_weight(cfg: TrainConfig, it: int, model: SWBWorldModel) -> float:
    """β of curriculum step ``it`` (a foreground step): (j + 1) / W at its j-th foreground step while
    j < W = ``space_kl_warmup_iterations``, else 1.

    >>> cfg = TrainConfig(space_iterations=10, space_kl_warmup_iterations=4)
    >>> [space_kl_weight(cfg, it, None) for it in range(6)]
    [0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    """
    if cfg.space_kl_warmup_iterations <= 0:
        return 1.0
    has_background = getattr(model, "background", None) is not None
    first = cfg.space_background_iterations if has_background else 0  # the first foreground step
    return min(1.0, (it - first + 1) / cfg.space_kl_warmup_iterations)


#: The filter the ELBO phase trains with: the paper's (inference settings are chosen after training),
#: and during ``visibility_warmup_iterations`` a file is visible iff matched to a real slot.
TRAIN_FILTER = FilterConfig()
WARMUP_FILTER = FilterConfig(visibility_from_match=True)


class SequenceSampler:
    """Random windows ``[B, L]`` of a dataset ``[E, T]`` (only windows inside valid steps).

    A window holds ``pixels`` x_t and, when the dataset has actions, ``action`` a_{t-1} (the action
    that led to x_t; 0 at the first frame of an episode), the alignment of :meth:`SWBWorldModel.elbo`.

    Args:
        dataset: TensorDict ``[E, T]`` from :func:`torchrl_swb.data.load_dataset`.
        seq_len: L.
        batch_size: B.
        generator: a seeded ``torch.Generator``; its state is checkpointed.
    """

    def __init__(self, dataset: TensorDict, seq_len: int, batch_size: int, generator: torch.Generator):
        E, T = dataset.batch_size
        if not 1 <= seq_len <= T:
            raise ValueError(f"seq_len must be in [1, {T}] (the dataset's T), got {seq_len}")
        self.dataset, self.seq_len, self.batch_size, self.generator = dataset, seq_len, batch_size, generator
        self._medians: torch.Tensor | None = None  # episode medians, computed on first use
        valid = dataset["valid"].sum(-1) if "valid" in dataset.keys() else torch.full((E,), T)
        self.episodes = torch.nonzero(valid >= seq_len).squeeze(-1)
        self.num_starts = (valid[self.episodes] - seq_len + 1).long()
        if len(self.episodes) == 0:
            raise ValueError(f"no episode of the dataset has {seq_len} valid steps")

    def sample(self, part: slice | None = None) -> TensorDict:
        """A batch ``[B, L]``; with ``part``, only those rows of it are read (a rank's share of the
        global batch: the generator draws the whole batch either way, so every rank stays in step)."""
        g = self.generator
        pick = torch.randint(len(self.episodes), (self.batch_size,), generator=g)
        start = (torch.rand(self.batch_size, generator=g) * self.num_starts[pick]).long()
        if part is not None:
            pick, start = pick[part], start[part]
        idx_t = start[:, None] + torch.arange(self.seq_len)  # [B, L]
        ep = self.episodes[pick][:, None].expand_as(idx_t)
        batch = self.dataset.select("pixels")[ep, idx_t].to_tensordict()  # [B, L] in memory
        if "action" in self.dataset.keys():
            # the dataset stores at step t the action taken after x_t; the model reads a_{t-1} with
            # frame t (SWBWorldModel.elbo), and 0 at an episode's first frame
            prev = self.dataset["action"][ep, (idx_t - 1).clamp(min=0)]
            batch["action"] = torch.where(idx_t == 0, torch.zeros_like(prev), prev)
        return batch

    def frames(self, n: int, *, with_median: bool = False, part: slice | None = None):
        """``n`` random single frames uint8 ``[n, H, W, 3]`` (for the SPACE curriculum); with
        ``part``, only those of the ``n`` drawn (a rank's share).

        With ``with_median=True`` returns ``(frames, medians)``: each frame's episode's per-pixel
        temporal median over its valid steps, uint8 ``[n, H, W, 3]`` — what stays put in the
        episode (the background-first warm-up's target; computed once, then cached).
        """
        g = self.generator
        E, T = self.dataset.batch_size
        e = self.episodes[torch.randint(len(self.episodes), (n,), generator=g)]
        t = (torch.rand(n, generator=g) * self.num_starts[torch.searchsorted(self.episodes, e)]).long()
        if part is not None:
            e, t = e[part], t[part]
        frames = self.dataset["pixels"][e, t].clone()
        if not with_median:
            return frames
        return frames, self.episode_medians()[torch.searchsorted(self.episodes, e)]

    def episode_medians(self) -> torch.Tensor:
        """Per-pixel temporal median of every sampled episode's valid frames, ``[E', H, W, 3]`` uint8."""
        if self._medians is None:
            valid = self.dataset["valid"] if "valid" in self.dataset.keys() else None
            out = []
            for e in self.episodes.tolist():
                px = self.dataset["pixels"][e]  # [T, H, W, 3]
                if valid is not None:
                    px = px[valid[e].bool()]
                out.append(px.median(dim=0).values)
            self._medians = torch.stack(out)
        return self._medians


def set_aside_logs(log_dir, exp_name: str) -> Path | None:
    """Rename a previous run's logger folder ``log_dir/exp_name`` to ``exp_name.old<i>`` (the first
    free i) so that a new run does not append to its CSV files; returns the new path, or ``None``
    when there was nothing to set aside. Call it for a fresh run, not for a resumed one.

    >>> import tempfile
    >>> d = Path(tempfile.mkdtemp())
    >>> (d / "pretrain" / "scalars").mkdir(parents=True)
    >>> set_aside_logs(d, "pretrain").name, set_aside_logs(d, "pretrain")
    ('pretrain.old1', None)
    """
    folder = Path(log_dir) / exp_name
    if not folder.exists():
        return None
    i = 1
    while (target := folder.with_name(f"{exp_name}.old{i}")).exists():
        i += 1
    folder.rename(target)
    return target


def plain(value):
    """``value`` with numpy (and other number-like) scalars and arrays made Python numbers and lists,
    recursively through dicts, lists and tuples: what ``torch.load(weights_only=True)`` reads back.

    >>> import numpy as np
    >>> plain({"a": np.float64(0.5), "b": [np.int64(2), (np.bool_(True),)], "c": np.zeros(2)})
    {'a': 0.5, 'b': [2, (True,)], 'c': [0.0, 0.0]}
    """
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(plain(v) for v in value)
    if value is None or type(value) in (bool, int, float, str, bytes) or isinstance(value, torch.Tensor):
        return value
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return value.tolist()
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    return value


#: the entries of a training state (:func:`save_training_state`)
STATE_KEYS = ("model", "config", "optimizer", "iteration", "sampler_rng", "torch_rng", "history", "train_config")


def save_training_state(path, model, optimizer, iteration: int, sampler_gen, history: list, cfg: TrainConfig) -> None:
    """Atomically write everything :func:`train` needs to resume (tensors and plain containers
    only: :func:`load_training_state` reads it with ``weights_only=True``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(
        {"model": model.state_dict(), "config": plain(model.config.to_dict()), "optimizer": optimizer.state_dict(),
         "iteration": int(iteration), "sampler_rng": sampler_gen.get_state(), "torch_rng": torch.get_rng_state(),
         "history": plain(history), "train_config": plain(asdict(cfg))},
        tmp,
    )
    os.replace(tmp, path)


def load_training_state(path, *, map_location="cpu") -> dict:
    """The dict :func:`save_training_state` wrote to ``path``, read with ``weights_only=True``: no
    pickled code runs (the optimiser state and the RNG states are tensors and plain containers).

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: a file that needs pickled code (refused, not run), is not a torch file, or
            lacks an entry of a training state; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no training state at {str(path)!r}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # not a torch file, or one that needs pickled code (never run)
        raise ValueError(f"{str(path)!r} is not a training state this code reads (weights only, no pickled "
                         f"code): {err}") from None
    missing = [k for k in STATE_KEYS if k not in state] if isinstance(state, dict) else list(STATE_KEYS)
    if missing:
        raise ValueError(f"{str(path)!r} is not a training state written by save_training_state: it lacks {missing}")
    return state


#: TrainConfig fields a resumed run may change: how long it runs (``iterations``,
#: ``max_minutes``) and how often it checkpoints and logs (``checkpoint_every_s``, ``log_every``).
#: Every other field shapes the optimisation (the schedule, the batches, the seed of the sampler):
#: a resumed run with another value would not be the run it continues.
RESUMABLE_FIELDS = ("iterations", "max_minutes", "checkpoint_every_s", "log_every")


def _same(a, b) -> bool:
    norm = lambda v: [norm(x) for x in v] if isinstance(v, (list, tuple)) else v  # noqa: E731
    return norm(a) == norm(b)


def resume_changes(state: dict, cfg: TrainConfig, model) -> list[str]:
    """The settings in which a resumed run differs from the training state it continues, as
    ``"train.FIELD: OLD -> NEW"`` and ``"model.FIELD: OLD -> NEW"`` (the model config), except the
    :data:`RESUMABLE_FIELDS`; ``[]`` when it may continue.

    >>> from torchrl_swb.config import SWBConfig
    >>> m = SWBWorldModel(SWBConfig.tiny())
    >>> state = {"train_config": asdict(TrainConfig()), "config": m.config.to_dict()}
    >>> resume_changes(state, TrainConfig(iterations=10, lr=0.1, seed=7), m)
    ['train.lr: 0.0003 -> 0.1', 'train.seed: 0 -> 7']
    """
    missing = "<absent>"
    changes = []
    # a field the state lacks was added after it was written: that run had the field's default
    train_defaults = {f.name: f.default for f in fields(TrainConfig)}
    model_defaults = {f.name: f.default for f in fields(type(model.config))}
    for prefix, old, new, free, defaults in (
            ("train", state.get("train_config") or {}, asdict(cfg), RESUMABLE_FIELDS, train_defaults),
            ("model", state.get("config") or {}, model.config.to_dict(), (), model_defaults)):
        for k in [*new, *(k for k in old if k not in new)]:
            before = old.get(k, defaults.get(k, missing))
            if k not in free and not _same(before, new.get(k, missing)):
                changes.append(f"{prefix}.{k}: {before!r} -> {new.get(k, missing)!r}")
    return changes


def check_resume(state: dict, cfg: TrainConfig, model, path) -> None:
    """Refuse (ValueError) to resume the training state of ``path`` with other settings
    (:func:`resume_changes`), naming each changed field."""
    changes = resume_changes(state, cfg, model)
    if changes:
        raise ValueError(f"resume: the settings differ from those of the training state {str(path)!r}: "
                         + "; ".join(changes) + f" (only {list(RESUMABLE_FIELDS)} may change on resume; "
                         "start a fresh run, or another out folder, to change the others)")


def truncate_csv_logs(logger, step) -> list[Path]:
    """Drop the rows after ``step`` from the scalar files of a TorchRL ``CSVLogger`` (and from its
    in-memory copy): a run resumed at ``step`` logs them again. Other loggers are left alone
    (TensorBoard and W&B show the later values). Returns the files it shortened.

    The files are rewritten in place, so a file the logger holds open (appending) stays the file.
    """
    from torchrl.record.loggers.csv import CSVExperiment

    experiment = getattr(logger, "experiment", None)
    if not isinstance(experiment, CSVExperiment):
        return []
    for name, rows in experiment.scalars.items():
        experiment.scalars[name] = [r for r in rows if r[0] <= step]
    shortened = []
    for path in sorted((Path(experiment.log_dir) / "scalars").rglob("*.csv")):
        with open(path, "r+") as f:
            lines = f.read().splitlines(keepends=True)
            keep = [line for line in lines if not _csv_step_after(line, step)]
            if len(keep) == len(lines):
                continue
            f.seek(0)
            f.writelines(keep)
            f.truncate()
        shortened.append(path)
    return shortened


def _csv_step_after(line: str, step) -> bool:
    try:
        return float(line.split(",", 1)[0]) > step
    except ValueError:  # not a row of ours (a header): kept
        return False


def train(model: SWBWorldModel, dataset: TensorDict, cfg: TrainConfig, *, state_path=None, resume: bool = False,
          logger=None, progress: bool = True, on_log=None) -> list[dict]:
    """Pretrain ``model`` on ``dataset`` (``[E, T]``); returns the log (one dict per log line).

    Args:
        model: the world model (trained in place).
        dataset: TensorDict ``[E, T]`` with ``pixels`` (and ``action`` when the model uses it).
        cfg: :class:`TrainConfig`.

    Keyword Args:
        state_path: where training-state checkpoints go (every ``checkpoint_every_s`` and at
            the end); ``None`` = none.
        resume: continue from ``state_path`` (model, optimiser, iteration, RNG, log), with the
            same settings (:func:`check_resume`); the log rows and a CSV logger's rows after the
            state's iteration (a killed run logged them after its last checkpoint) are dropped.
        logger: a TorchRL logger (``log_scalar(name, value, step)``); ``None`` = none.
        progress: tqdm bar with the ELBO, it/s and ETA.
        on_log: called with each log dict (e.g. to evaluate on the side); torch's RNG is restored
            after it, so what it draws does not change the training run.

    Raises:
        FileNotFoundError: ``resume`` without a state at ``state_path``. ValueError: a state that
            cannot be read safely (:func:`load_training_state`), of other settings
            (:func:`check_resume`), or with weights that do not fit the model.
    """
    from tqdm.auto import tqdm

    rank, size = world()
    lead = rank == 0  # writes checkpoints and logs, shows the bar, calls on_log
    torch.manual_seed(cfg.seed + rank)  # the model's noise: per rank
    gen = torch.Generator().manual_seed(cfg.seed)  # the batches: the same global draws on every rank
    sampler = SequenceSampler(dataset, cfg.seq_len, cfg.batch_size * size, gen)
    share = slice(rank * cfg.batch_size, (rank + 1) * cfg.batch_size) if size > 1 else None
    space_share = slice(rank * cfg.space_batch, (rank + 1) * cfg.space_batch) if size > 1 else None
    objective = _Objective(model)
    if size > 1:
        from torch.nn.parallel import DistributedDataParallel

        # 1x1 convolutions' gradients come channels-last, unlike their bucket views: DDP copies them and
        # says so once per rank; a copy of 2.6 MB, measured harmless (docs/experiments/scaling.md)
        warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
        device = next(model.parameters()).device
        # the curriculum uses the encoder (and background) alone: not every parameter has a gradient every step
        objective = DistributedDataParallel(objective, device_ids=[device] if device.type == "cuda" else None,
                                            find_unused_parameters=True)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start, history = 0, []
    if state_path is not None and lead:  # what killed runs were writing when they died
        remove_stale_temporaries(Path(state_path).parent, names=[Path(state_path).name])
    if resume:
        if state_path is None or not Path(state_path).exists():
            raise FileNotFoundError(f"resume=True but there is no training state at {state_path!r}")
        st = load_training_state(state_path)
        check_resume(st, cfg, model, state_path)
        load_weights(model, st["model"], state_path)
        optimizer.load_state_dict(st["optimizer"])
        start = int(st["iteration"])
        history = [row for row in st["history"] if row["iteration"] <= start]
        gen.set_state(st["sampler_rng"])
        if lead:
            torch.set_rng_state(st["torch_rng"])
        else:  # the state holds rank 0's noise stream; the others start fresh ones, distinct per rank and resume
            torch.manual_seed(cfg.seed + rank + 1_000_003 * start)
        if logger is not None and lead:  # rows a killed run logged after its last checkpoint come again
            truncate_csv_logs(logger, start)
    use_actions = model.config.num_actions > 0
    is_swb = isinstance(model, SWBWorldModel)
    model.train()
    t_begin = last_ckpt = time.time()
    elapsed0 = history[-1]["wall_s"] if history else 0.0
    bar = tqdm(total=cfg.iterations, initial=start, desc="pretrain", disable=not (progress and lead), unit="it")
    if not lead:
        logger = on_log = None
    try:
        for it in range(start, cfg.iterations):
            t0 = time.time()
            for group in optimizer.param_groups:
                group["lr"] = cfg.space_lr if it < cfg.space_iterations else cfg.lr
            if it < cfg.space_iterations:  # curriculum: SPACE auto-encoding of single frames
                n = cfg.space_batch * size
                if it < cfg.space_background_iterations and getattr(model, "background", None) is not None:
                    x, target = (f.movedim(-1, -3).float() / 255.0
                                 for f in sampler.frames(n, with_median=True, part=space_share))
                    loss, value = objective("space", x, foreground=False, target=target)
                else:
                    x = sampler.frames(n, part=space_share).movedim(-1, -3).float() / 255.0
                    loss, value = objective("space", x, kl_weight=space_kl_weight(cfg, it, model))
                phase = "space"
            else:
                batch = sampler.sample(share)
                actions = batch["action"] if use_actions else None
                warmup = it < cfg.space_iterations + cfg.visibility_warmup_iterations
                kw = {"filter_config": WARMUP_FILTER if warmup else TRAIN_FILTER} if is_swb else {}
                loss, value = objective("elbo", batch["pixels"], actions, num_particles=cfg.num_particles, **kw)
                phase = "elbo"
            log_now = (it + 1) % cfg.log_every == 0 or it + 1 == cfg.iterations
            if size > 1 and log_now:  # the logged objective: the mean over the ranks (every rank logs at the same steps)
                dist.all_reduce(value, op=dist.ReduceOp.SUM)
                value = value / size
            value = value.item()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # under DDP: the gradients averaged over the ranks
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip).item()
            optimizer.step()
            bar.update(1)
            bar.set_postfix({phase: f"{value:.1f}"})
            wall = elapsed0 + time.time() - t_begin
            if log_now:
                row = {"iteration": it + 1, "phase": phase, "objective": value, "grad_norm": grad_norm,
                       "step_s": time.time() - t0, "wall_s": wall}
                history.append(row)
                if logger is not None:
                    for k in ("objective", "grad_norm", "step_s"):
                        logger.log_scalar(f"{phase}/{k}", row[k], step=it + 1)
                if on_log is not None:
                    with torch.random.fork_rng(devices=[]):  # its draws leave the training run alone
                        on_log(row)
            timeout = cfg.max_minutes is not None and wall > 60 * cfg.max_minutes
            if size > 1 and cfg.max_minutes is not None:  # rank 0's clock decides for all (no rank left waiting)
                flag = torch.tensor([float(timeout)], device=next(model.parameters()).device)
                dist.broadcast(flag, 0)
                timeout = bool(flag.item())
            if lead and state_path is not None and (time.time() - last_ckpt > cfg.checkpoint_every_s or timeout):
                save_training_state(state_path, model, optimizer, it + 1, gen, history, cfg)
                last_ckpt = time.time()
            if timeout:
                break
    finally:
        bar.close()
    if lead and state_path is not None:
        save_training_state(state_path, model, optimizer, it + 1 if cfg.iterations > start else start, gen, history, cfg)
    return history
