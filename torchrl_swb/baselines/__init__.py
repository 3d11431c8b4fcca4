"""Baselines of the paper's experiments, behind the same API as :class:`~torchrl_swb.model.SWBWorldModel`.

* :mod:`~torchrl_swb.baselines.aesmc`: AESMC (Le et al. 2018), the unstructured-belief baseline
  (one latent vector per particle, no objects), with the supervised :class:`PositionProbe` the
  paper uses to read object positions out of a frozen AESMC belief.

Example:
    >>> from torchrl_swb.baselines import AESMCConfig, AESMCWorldModel
    >>> AESMCWorldModel(AESMCConfig.tiny()).config.image_size
    32
"""
from __future__ import annotations

from .aesmc import (
    AESMCConfig,
    AESMCStepOutput,
    AESMCWorldModel,
    PositionProbe,
    ProbeFit,
    ProbeLoss,
    ProbeOutput,
    fit_probe,
    parameter_count,
)

__all__ = [
    "AESMCConfig",
    "AESMCStepOutput",
    "AESMCWorldModel",
    "PositionProbe",
    "ProbeFit",
    "ProbeLoss",
    "ProbeOutput",
    "fit_probe",
    "parameter_count",
]
