"""The paper's environments as gymnasium environments with ground truth.

This folder installs as ``torchrl_swb.envs``. Importing it (``import torchrl_swb`` does) registers
the ids below with gymnasium. Entry points are strings, so registering imports no environment code:

>>> import gymnasium as gym
>>> import torchrl_swb
>>> env = gym.make("swb/BranchingSprites-NoSpawn2-v0")
>>> obs, info = env.reset(seed=0)
>>> obs.shape, info["gt_position"].shape
((64, 64, 3), (2, 2))

Inside spawned TorchRL ``ParallelEnv`` workers use the ``"module:id"`` form, which makes gymnasium
import this module first: ``GymEnv("torchrl_swb.envs:swb/BranchingSprites-NoSpawn2-v0")``.
"""
from __future__ import annotations

from .registration import ENV_IDS, register_envs

register_envs()

__all__ = ["ENV_IDS", "GT_KEYS", "ground_truth_spec", "make_torchrl_env", "register_envs"]
_TORCH_NAMES = ("GT_KEYS", "ground_truth_spec", "make_torchrl_env")


def __getattr__(name):  # the TorchRL side imports torch: only on first use
    if name in _TORCH_NAMES:
        from . import torchrl as _torchrl

        return getattr(_torchrl, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
