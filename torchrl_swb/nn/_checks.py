"""Shape and dtype checks shared by the ``nn`` parts (private).

Every public module asserts its inputs at the boundary with :func:`check_shape`, so that a wrong
tensor is refused with a message naming the argument, the expected layout and the shape received.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = ["check_shape", "check_float", "normal_log_prob"]

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def normal_log_prob(z: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Elementwise log N(z; loc, scale^2): ``torch.distributions.Normal(loc, scale).log_prob(z)``'s
    formula without building the distribution. Its argument validation reads every parameter back
    to the host (a wait per call on CUDA) and costs a pass over the tensors on the CPU; the scales
    here come from softplus + a floor, so they need no check.

    >>> z, loc, scale = torch.randn(4), torch.randn(4), torch.rand(4) + 0.1
    >>> bool(torch.allclose(normal_log_prob(z, loc, scale), torch.distributions.Normal(loc, scale).log_prob(z)))
    True
    """
    return -((z - loc) ** 2) / (2 * scale**2) - scale.log() - _HALF_LOG_2PI


def check_shape(
    name: str,
    tensor: torch.Tensor,
    tail: Sequence[int | None],
    layout: str,
    *,
    min_batch: int = 0,
) -> tuple[int, ...]:
    """Check that ``tensor`` ends with ``tail`` (``None`` = any size) and return its batch dims.

    Args:
        name: the argument's name, used in the message.
        tensor: the tensor to check.
        tail: the sizes of the trailing dims; ``None`` accepts any size.
        layout: the documented layout, e.g. ``"[*B, K, N, Df]"``, used in the message.

    Keyword Args:
        min_batch: the least number of leading (batch) dims before ``tail``.

    Returns:
        the leading dims ``tensor.shape[:-len(tail)]``.

    Raises:
        TypeError: if ``tensor`` is not a tensor.
        ValueError: if the number of dims or a trailing size does not match.
    """
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {layout}, got {type(tensor).__name__}")
    n = len(tail)
    if tensor.dim() < n + min_batch:
        raise ValueError(
            f"{name} must have shape {layout} (at least {n + min_batch} dims), "
            f"got shape {tuple(tensor.shape)}"
        )
    got = tensor.shape[tensor.dim() - n:]
    for want, have in zip(tail, got):
        if want is not None and want != have:
            raise ValueError(f"{name} must have shape {layout}, got shape {tuple(tensor.shape)}")
    return tuple(tensor.shape[: tensor.dim() - n])


def check_float(name: str, tensor: torch.Tensor) -> None:
    """Raise ``TypeError`` unless ``tensor`` has a floating dtype (names ``name`` and the dtype)."""
    if not tensor.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {tensor.dtype}")
