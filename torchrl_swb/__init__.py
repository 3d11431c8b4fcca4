"""torchrl_swb: Structured World Belief (Singh et al., ICML 2021) as a TorchRL plug-in.

``import torchrl_swb`` registers the package's gymnasium ids (``swb/...``) and nothing heavier;
the rest is imported on first use.
"""
from __future__ import annotations

from . import envs  # noqa: F401  (registers the gymnasium ids)

__version__ = "0.1.0"
