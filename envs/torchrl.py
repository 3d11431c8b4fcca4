"""The package's gymnasium envs as TorchRL envs, with the ground truth read from ``info``."""
from __future__ import annotations

import numpy as np
import torch

#: ground-truth keys every env of the package reports, with their dtypes
GT_KEYS = {
    "gt_position": torch.float32,
    "gt_visible": torch.bool,
    "gt_present": torch.bool,
    "gt_id": torch.int64,
    "gt_color": torch.int64,
}
SEGMENTS_KEY = "gt_segments"
_TORCH_DTYPES = {"int64": torch.int64, "float32": torch.float32, "bool": torch.bool, "uint8": torch.uint8}


def ground_truth_spec(num_objects: int, image_size: int, segments: bool = False, extra: dict | None = None):
    """The TorchRL spec of the ground truth of one env with J = ``num_objects``.

    ``extra`` maps further ``info`` keys to ``(shape, numpy dtype)`` (an env's ``extra_info_spec()``).
    """
    from torchrl.data import Bounded, Composite, Unbounded

    J, S = num_objects, image_size
    spec = Composite(
        gt_position=Unbounded((J, 2), dtype=torch.float32),
        gt_visible=Unbounded((J,), dtype=torch.bool),
        gt_present=Unbounded((J,), dtype=torch.bool),
        gt_id=Unbounded((J,), dtype=torch.int64),
        gt_color=Unbounded((J,), dtype=torch.int64),
    )
    if segments:
        spec[SEGMENTS_KEY] = Bounded(0, 255, (J, S, S, 3), dtype=torch.uint8)
    for key, (shape, np_dtype) in (extra or {}).items():
        spec[key] = Unbounded(tuple(shape), dtype=_TORCH_DTYPES[np.dtype(np_dtype).name])
    return spec


def make_torchrl_env(env_id: str, *, ground_truth: bool = True, device=None, **env_kwargs):
    """A TorchRL ``GymEnv`` of a package id, actions as int64 indices, ground truth in the td.

    Picklable through ``functools.partial``, so it serves as a ``ParallelEnv`` factory. The id may
    be given bare (``"swb/BranchingSprites-NoSpawn2-v0"``): the ``"torchrl_swb.envs:"`` module
    prefix that spawned workers need is added here.

    Args:
        env_id: a registered id of the package.

    Keyword Args:
        ground_truth: read ``gt_*`` from ``info`` (and ``gt_segments`` when ``segments=True``), plus
            the keys the env declares in its ``extra_info_spec()`` (e.g. the reasoning ``label``).
        device: TorchRL device of the env.
        **env_kwargs: passed to the gymnasium env (``max_steps``, ``image_size``, ...).

    Example:
        >>> from torchrl_swb.envs import make_torchrl_env
        >>> env = make_torchrl_env("swb/BranchingSprites-NoSpawn2-v0", max_steps=10)
        >>> td = env.rollout(3)
        >>> td["pixels"].shape, td["next", "gt_position"].shape
        (torch.Size([3, 64, 64, 3]), torch.Size([3, 2, 2]))
    """
    from torchrl.envs import GymEnv, default_info_dict_reader

    from .registration import ENV_IDS

    bare = env_id.split(":", 1)[-1]
    if bare not in ENV_IDS:
        raise ValueError(f"env_id must be one of {sorted(ENV_IDS)}, got {env_id!r}")
    env = GymEnv(
        f"torchrl_swb.envs:{bare}",
        categorical_action_encoding=True,
        device=device,
        **env_kwargs,
    )
    if ground_truth:
        base = env._env.unwrapped
        segments = bool(getattr(base, "segments", False))
        extra = base.extra_info_spec() if hasattr(base, "extra_info_spec") else {}
        spec = ground_truth_spec(base.num_objects, base.image_size, segments, extra)
        keys = list(GT_KEYS) + ([SEGMENTS_KEY] if segments else []) + list(extra)
        env.set_info_dict_reader(default_info_dict_reader(keys, spec=spec))
    return env
