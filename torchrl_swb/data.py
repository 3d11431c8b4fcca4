"""Datasets of episodes recorded through TorchRL, stored as memory-mapped TensorDicts.

A dataset is a folder holding a memory-mapped TensorDict of batch ``[E, T]`` (E episodes of T
steps) and ``dataset.json``. Step t of an episode holds the observation ``pixels`` x_t (uint8
[H, W, 3]), its ground truth (``gt_*``), the ``action`` taken after seeing it, the ``reward``
and ``done`` / ``terminated`` / ``truncated`` flags of that transition, ``episode`` (the
episode's index) and ``valid`` (False on the padding after an episode that terminated early).
The frame after the last action is not stored.

Nothing half-written ever looks complete: a recording writes into a hidden ``.NAME.partial-PID``
folder beside the target, writes ``dataset.json`` with ``"complete": true`` last, and renames the
folder at the end; :func:`load_dataset` refuses a folder without a complete ``dataset.json``.
A recording removes the ``.NAME.partial-PID`` folders that killed recordings of the same NAME
left (:func:`remove_stale_temporaries`: only those of processes that no longer exist).

A dataset holds tensors only: :func:`load_dataset` refuses a folder with pickled entries
(tensordict's ``other.pickle``), whose loading could run code.

Example:
    >>> import tempfile, os
    >>> from torchrl_swb.data import record_dataset, load_dataset
    >>> root = tempfile.mkdtemp()
    >>> path = record_dataset("swb/BranchingSprites-NoSpawn2-v0", os.path.join(root, "ds"),
    ...                       num_episodes=2, max_steps=8, num_envs=1, progress=False)
    >>> td = load_dataset(path)
    >>> td.batch_size, td["pixels"].shape, td["gt_position"].shape
    (torch.Size([2, 8]), torch.Size([2, 8, 64, 64, 3]), torch.Size([2, 8, 2, 2]))
"""
from __future__ import annotations

import functools
import json
import os
import re
import shutil
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

DATASET_VERSION = 1
META_FILE = "dataset.json"  # tensordict keeps its own meta.json beside it
STEP_KEYS = ("pixels", "action")
NEXT_KEYS = ("reward", "done", "terminated", "truncated")


# ------------------------------------------------------------------------------ temporary files
#: the temporary names of this package's atomic writes: ``.NAME.tmp-PID`` (a file being written,
#: then renamed to NAME) and ``.NAME.partial-PID`` (a dataset folder being recorded)
_TEMPORARY = re.compile(r"\.(?P<name>.+)\.(?P<kind>tmp|partial)-(?P<pid>[0-9]+)")


def pid_alive(pid: int) -> bool:
    """Whether a process with id ``pid`` exists on this machine (``os.kill(pid, 0)``; one of
    another user counts as existing). Ids <= 0 name process groups, not a process: ``True``
    (never treated as dead)."""
    if pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: it exists, another user's; anything else: assume it exists
        return True
    return True


def remove_stale_temporaries(folder, names=None) -> list[Path]:
    """Remove the temporary files and folders (``.NAME.tmp-PID``, ``.NAME.partial-PID``) that
    processes which no longer exist left in ``folder`` (killed while writing NAME); returns them.

    Only NAMEs in ``names`` (``None``: any), and never one of a live process (a run still
    writing): a PID is checked with ``os.kill(pid, 0)``, so the folder must not be shared with
    processes of another machine or PID namespace (their PIDs mean nothing here).

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / f".model.pt.tmp-{os.getpid()}").write_bytes(b"")  # this process: alive, kept
        >>> remove_stale_temporaries(d), [p.name.startswith(".model.pt.tmp-") for p in d.iterdir()]
        ([], [True])
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    names = None if names is None else {str(n) for n in names}
    removed = []
    for entry in sorted(folder.iterdir()):
        m = _TEMPORARY.fullmatch(entry.name)
        if m is None or (names is not None and m["name"] not in names) or pid_alive(int(m["pid"])):
            continue
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except FileNotFoundError:  # another process removed it first
            continue
        removed.append(entry)
    return removed


def is_package_env(env_id) -> bool:
    """Whether ``env_id`` names one of the package's own envs (bare or ``"torchrl_swb.envs:"`` form)."""
    from .envs.registration import ENV_IDS

    return isinstance(env_id, str) and env_id.split(":", 1)[-1] in ENV_IDS


def env_factory(env_id, env_kwargs: dict):
    """A picklable factory of the TorchRL env of ``env_id``: a package id through
    :func:`~torchrl_swb.envs.make_torchrl_env`, anything else (a gymnasium id, ``"module:id"``, a
    ``{"_target_": ...}`` spec) through :func:`torchrl_swb.external.make_pixel_env`."""
    if is_package_env(env_id):
        from .envs import make_torchrl_env

        return functools.partial(make_torchrl_env, env_id, **env_kwargs)
    from .external import make_pixel_env

    return functools.partial(make_pixel_env, env_id, **env_kwargs)


def _make_env(env_id, num_envs: int, seed: int, env_kwargs: dict):
    from torchrl.envs import ParallelEnv

    factory = env_factory(env_id, env_kwargs)
    env = factory() if num_envs == 1 else ParallelEnv(num_envs, factory)
    env.set_seed(seed)
    return env


class CategoricalPolicy(torch.nn.Module):
    """A random policy with fixed action probabilities (a recording policy): writes ``action``
    (int64 indices) drawn from ``probs`` with its own generator."""

    def __init__(self, probs, batch_size, seed: int = 0):
        super().__init__()
        self.probs = torch.as_tensor(probs, dtype=torch.float64)
        self.batch_size = tuple(batch_size)
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = max(1, int(torch.Size(self.batch_size).numel()))
        a = torch.multinomial(self.probs.expand(n, -1), 1, generator=self.generator).reshape(self.batch_size)
        tensordict.set("action", a.to(torch.int64))
        return tensordict


def check_action_probs(action_probs, n: int | None):
    """``action_probs`` as a list of n non-negative floats summing to 1 (within 1e-6), or ``None``."""
    if action_probs is None:
        return None
    try:
        probs = [float(p) for p in action_probs]
    except (TypeError, ValueError):
        raise ValueError(f"action_probs must be a list of probabilities, got {action_probs!r}") from None
    if n is not None and len(probs) != n:
        raise ValueError(f"action_probs has {len(probs)} entries but the env has {n} actions")
    if min(probs) < 0 or abs(sum(probs) - 1) > 1e-6:
        raise ValueError(f"action_probs must be non-negative and sum to 1, got {probs}")
    return probs


def _episode_template(step: TensorDictBase, T: int) -> TensorDict:
    """An all-zero episode ``[T]`` with the layout of one collected step."""
    fields = {k: step.get(k) for k in step.keys() if k in STEP_KEYS or k.startswith("gt_")}
    fields.update({k: step.get(("next", k)) for k in NEXT_KEYS})
    fields["reward"] = fields["reward"].reshape(())
    for k in ("done", "terminated", "truncated"):
        fields[k] = fields[k].reshape(())
    fields["episode"] = torch.zeros((), dtype=torch.int64)
    fields["valid"] = torch.zeros((), dtype=torch.bool)
    one = TensorDict(fields, batch_size=[])
    return one.expand(T).clone().zero_()


def _fill_episode(template: TensorDict, steps: TensorDictBase, index: int) -> TensorDict:
    """Copy collected steps ``[L]`` (L <= T) of one trajectory into a fresh episode ``[T]``."""
    episode = template.clone()
    L = steps.shape[0]
    for key in episode.keys():
        if key in ("episode", "valid"):
            continue
        src = steps.get(("next", key)) if key in NEXT_KEYS else steps.get(key)
        episode.get(key)[:L] = src.reshape(episode.get(key)[:L].shape)
    episode["episode"].fill_(index)
    episode["valid"][:L] = True
    return episode


def record_dataset(
    env_id: str,
    path: str | os.PathLike,
    *,
    num_episodes: int,
    max_steps: int = 100,
    num_envs: int = 2,
    seed: int = 0,
    env_kwargs: dict | None = None,
    overwrite: bool = False,
    progress: bool = True,
    action_probs=None,
    _on_episode=None,
) -> Path:
    """Record ``num_episodes`` random-policy episodes of an env into a dataset folder.

    Runs a stock TorchRL :class:`~torchrl.collectors.Collector` (random policy from the action
    spec) over a :class:`~torchrl.envs.ParallelEnv` of ``num_envs`` workers (one plain env when
    ``num_envs == 1``). Deterministic given ``seed``.

    Args:
        env_id: a package id, e.g. ``"swb/BranchingSprites-NoSpawn2-v0"``; or any other env
            (a gymnasium id, ``"module:id"``, a ``{"_target_": ...}`` spec), which goes through
            :func:`torchrl_swb.external.make_pixel_env` with ``env_kwargs`` (``image_size``,
            ``pixels``, ``crop``, ``flicker``, ``wrappers``, ``ground_truth``, ``make_kwargs``).
            Its ground truth is stored when a reader gives one; without, only pixels, actions,
            rewards and flags.
        path: target folder; must not exist unless ``overwrite=True``.

    Keyword Args:
        num_episodes: E, episodes to store.
        max_steps: T, steps per episode (the env's ``max_steps``).
        num_envs: parallel workers.
        seed: seeds the envs and the random policy.
        env_kwargs: extra keyword arguments of the gymnasium env (``image_size``, ...).
        overwrite: replace an existing dataset, only once the new one is complete.
        progress: show a tqdm bar.
        action_probs: the random policy's probabilities of the env's discrete actions (``None``:
            uniform over the action spec). E.g. an env that ends an episode on a bad move
            records longer episodes when that move is rarer.

    Returns:
        the dataset folder.

    Raises:
        ValueError: for a bad count or an existing ``path`` without ``overwrite``.
    """
    from torchrl.collectors import Collector
    from tqdm.auto import tqdm

    for name, value in (("num_episodes", num_episodes), ("max_steps", max_steps), ("num_envs", num_envs)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    path = Path(path)
    if path.exists() and not overwrite:
        raise ValueError(f"path {str(path)!r} exists; pass overwrite=True to replace it")
    env_kwargs = dict(env_kwargs or {})
    T = max_steps
    partial_dir = path.parent / f".{path.name}.partial-{os.getpid()}"
    remove_stale_temporaries(path.parent, names=[path.name])  # killed recordings of this dataset
    if partial_dir.exists():
        shutil.rmtree(partial_dir)
    partial_dir.parent.mkdir(parents=True, exist_ok=True)

    if not isinstance(env_id, (str, Mapping)):
        raise ValueError(f"env_id must be an env id (str) or a {{'_target_': ...}} spec, got {env_id!r}")
    check_action_probs(action_probs, None)  # refused now, before any env starts
    torch.manual_seed(seed)
    env = _make_env(env_id, num_envs, seed, {"max_steps": T, **env_kwargs})
    try:
        policy = None
        if action_probs is not None:
            spec = env.full_action_spec["action"]
            n = getattr(getattr(spec, "space", None), "n", None)
            if n is None:
                raise ValueError(f"action_probs needs a discrete action space, the env's is {type(spec).__name__}")
            policy = CategoricalPolicy(check_action_probs(action_probs, n), env.batch_size, seed)
        collector = Collector(
            env,
            policy=policy,
            frames_per_batch=num_envs * T,
            total_frames=-1,
            auto_register_policy_transforms=False,
        )
    except BaseException:  # the collector never took the env: close it here, or its workers outlive us
        env.close()
        raise
    storage = None
    open_trajs: dict[int, list] = {}
    done_count = 0
    bar = tqdm(total=num_episodes, desc=f"recording {env_id}", unit="episode", disable=not progress)
    try:
        for batch in collector:
            batch = batch.reshape(-1, batch.shape[-1]) if batch.ndim > 1 else batch.unsqueeze(0)
            for row in batch.unbind(0):  # one env's [frames] slice; loops are over envs, not K/N
                traj = row.get(("collector", "traj_ids"))
                for tid in traj.unique(sorted=True).tolist():
                    steps = row[traj == tid]
                    open_trajs.setdefault(tid, []).append(steps)
                    if not bool(steps[-1].get(("next", "done")).any()):
                        continue
                    steps = torch.cat(open_trajs.pop(tid), 0)[:T]
                    if storage is None:
                        template = _episode_template(steps[0], T)
                        storage = template.expand(num_episodes, T).memmap_like(prefix=partial_dir)
                    if done_count < num_episodes:
                        storage[done_count] = _fill_episode(template, steps, done_count)
                        done_count += 1
                        bar.update(1)
                        if _on_episode is not None:
                            _on_episode(done_count)
            if done_count >= num_episodes:
                break
    finally:
        bar.close()
        collector.shutdown()
    meta = {
        "version": DATASET_VERSION,
        "complete": True,
        "env_id": env_id,
        "env_kwargs": env_kwargs,
        "num_episodes": num_episodes,
        "max_steps": T,
        "num_envs": num_envs,
        "seed": seed,
        "policy": "random",
        "action_probs": None if action_probs is None else [float(p) for p in action_probs],
    }
    (partial_dir / META_FILE).write_text(json.dumps(meta, indent=2, default=repr))  # a callable _target_: its repr
    return publish_folder(partial_dir, path)


def publish_folder(partial, path) -> Path:
    """Rename a complete folder written at ``partial`` to ``path``; an existing ``path`` is moved
    aside only now (``.NAME.old-PID``) and removed after, so a reader never sees a half-written one."""
    partial, path = Path(partial), Path(path)
    if path.exists():
        old = path.parent / f".{path.name}.old-{os.getpid()}"
        os.replace(path, old)
        os.replace(partial, path)
        shutil.rmtree(old)
    else:
        os.replace(partial, path)
    return path


def folder_meta(path, *, meta_file: str, version: int, what: str) -> dict:
    """The json ``meta_file`` of a complete folder written by this package (a dataset, a belief cache).

    Raises:
        FileNotFoundError: when ``path`` holds no such folder.
        ValueError: when it is incomplete (an interrupted recording) or of another version.
    """
    path = Path(path)
    if not (path / meta_file).is_file():
        hint = " (an interrupted recording?)" if path.exists() else ""
        raise FileNotFoundError(f"path {str(path)!r} holds no complete {what}: no {meta_file}{hint}")
    meta = json.loads((path / meta_file).read_text())
    if not meta.get("complete"):
        raise ValueError(f"{what} {str(path)!r} is incomplete")
    if meta.get("version") != version:
        raise ValueError(f"{what} {str(path)!r} has version {meta.get('version')}, expected {version}")
    return meta


def load_tensor_folder(path, expected_batch, *, what: str) -> TensorDict:
    """A memory-mapped TensorDict folder, refusing any pickled entry (never unpickled: code could run)
    and a batch other than ``expected_batch``."""
    pickled = sorted(Path(path).rglob("other.pickle"))
    if pickled:  # tensordict would unpickle it: a folder of this package holds tensors only
        raise ValueError(f"{what} {str(path)!r} holds pickled entries ({str(pickled[0])!r}), which this code "
                         "does not load (it holds tensors only)")
    try:
        td = TensorDict.load_memmap(path, allow_pickle=False)
    except RuntimeError as err:  # a pickled entry under another name
        raise ValueError(f"{what} {str(path)!r} cannot be loaded without unpickling: {err}") from None
    if td.batch_size != torch.Size(expected_batch):
        raise ValueError(f"{what} {str(path)!r} has batch {tuple(td.batch_size)}, its meta says {tuple(expected_batch)}")
    return td


def dataset_meta(path: str | os.PathLike) -> dict:
    """The ``dataset.json`` of a complete dataset folder.

    Raises:
        FileNotFoundError: when ``path`` holds no dataset.
        ValueError: when the dataset is incomplete (an interrupted recording) or of another version.
    """
    return folder_meta(path, meta_file=META_FILE, version=DATASET_VERSION, what="dataset")


def load_dataset(path: str | os.PathLike) -> TensorDict:
    """Load a dataset as a memory-mapped TensorDict ``[E, T]`` (read lazily from disk).

    Raises:
        FileNotFoundError, ValueError: as :func:`dataset_meta`. ValueError: a folder holding
            pickled entries (refused, never unpickled), or a batch other than ``dataset.json``'s.
    """
    meta = dataset_meta(path)
    return load_tensor_folder(path, (meta["num_episodes"], meta["max_steps"]), what="dataset")


def previous_actions(actions: torch.Tensor) -> torch.Tensor:
    """The model's action input a_{t-1} ``[E, T]`` from a dataset's ``action [E, T]`` (a_t, taken after x_t).

    A dataset stores at step t the action taken after seeing x_t; :meth:`filter_step
    <torchrl_swb.model.SWBWorldModel.filter_step>` reads with x_t the action that led to it. The
    first step gets action 0 (nothing led to the first frame).

    >>> previous_actions(torch.tensor([[3, 1, 2]]))
    tensor([[0, 3, 1]])
    """
    if not isinstance(actions, torch.Tensor) or actions.dim() < 2:
        raise ValueError(f"actions must be a tensor [E, T, ...], got {getattr(actions, 'shape', actions)!r}")
    return torch.cat((torch.zeros_like(actions[:, :1]), actions[:, :-1]), 1)
