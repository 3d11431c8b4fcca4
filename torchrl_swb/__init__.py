"""torchrl_swb: Structured World Belief (Singh et al., ICML 2021) as a TorchRL plug-in.

``import torchrl_swb`` registers the package's gymnasium ids (``swb/...``) and nothing heavier;
the model classes are imported on first use (``torchrl_swb.SWBWorldModel``).
"""
from __future__ import annotations

from . import envs  # noqa: F401  (registers the gymnasium ids)

__version__ = "0.1.0"

_LAZY = {"SWBConfig": "config", "SWBWorldModel": "model"}
__all__ = ["SWBConfig", "SWBWorldModel", "envs", "__version__"]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
