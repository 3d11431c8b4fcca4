"""Shape and dtype checks shared by the ``nn`` parts (private).

Every public module asserts its inputs at the boundary with :func:`check_shape`, so that a wrong
tensor is refused with a message naming the argument, the expected layout and the shape received.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["check_shape", "check_float"]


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
