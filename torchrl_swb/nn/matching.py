"""File-slot matching: which encoder slot each object file attends to (paper §4.2.1, Algorithm 1).

1. interaction summary per slot over all files of a particle, e_m^k = sum_n f_interact(s_n^k, u_m);
2. match logits q_{n,m}^k = f_match(s_n^k, u_m, e_m^k), a categorical over the M + 1 slots
   (slot 0 is the null slot);
3. m_n^k ~ Categorical(q_{n,0:M}^k), with log q(m) and the uniform prior log p(m) = -log(M + 1)
   (appendix "Derivation", w_match = p(m) / q(m)).

The pairwise hidden tensor ``[*B, K, N, M+1, H]`` is the big one: both MLPs start with a
broadcasted linear split f(s, u) = W_s s + W_u u + b, so no expanded copy of files or slots is
made before the first nonlinearity, and the sum over files of the interaction MLP is taken
before its (linear) output layer.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from ._checks import check_float, check_shape

__all__ = ["gather_slots", "MatchSample", "sample_match", "match_log_prob", "FileSlotMatcher"]


def gather_slots(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Pick, for every index, the row of its image's slot table (no per-particle copy of the table).

    Args:
        values: per-slot values ``[*B, M+1, D]`` (shared by every particle of an env).
        index: slot indices ``[*B, *S]`` (long), e.g. ``[*B, K, N]`` match indices.

    Returns:
        ``[*B, *S, D]``; differentiable w.r.t. ``values`` (not the index).

    Raises:
        ValueError: if the leading dims of ``index`` are not those of ``values``.

    >>> v = torch.tensor([[[0.], [10.], [20.]]])           # [B=1, M+1=3, D=1]
    >>> gather_slots(v, torch.tensor([[[2, 0], [1, 1]]]))   # [B=1, K=2, N=2]
    tensor([[[[20.],
              [ 0.]],
    <BLANKLINE>
             [[10.],
              [10.]]]])
    """
    batch = check_shape("values", values, (None, None), "[*B, M+1, D]")
    if tuple(index.shape[: len(batch)]) != batch or index.dtype != torch.long:
        raise ValueError(
            f"index must be a long tensor of shape [*B, *S] with *B = {batch}, "
            f"got {index.dtype} of shape {tuple(index.shape)}"
        )
    slots, D = values.shape[-2:]
    flat = values.reshape(-1, slots, D)  # [B', M+1, D]
    idx = index.reshape(flat.shape[0], -1)  # [B', P]
    rows = torch.arange(flat.shape[0], device=index.device).unsqueeze(-1)  # [B', 1]
    return flat[rows, idx].view(*index.shape, D)  # [*B, *S, D]


class MatchSample(NamedTuple):
    """A sampled match: ``index`` [*B, K, N] long, ``log_q`` and ``log_p`` [*B, K, N] float."""

    index: torch.Tensor
    log_q: torch.Tensor
    log_p: torch.Tensor


def match_log_prob(logits: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """log q(m) of ``index [*B, K, N]`` under ``logits [*B, K, N, M+1]`` (differentiable in logits)."""
    return torch.log_softmax(logits, dim=-1).gather(-1, index.unsqueeze(-1)).squeeze(-1)


def sample_match(logits: torch.Tensor, generator: torch.Generator | None = None) -> MatchSample:
    """Sample m ~ Categorical(softmax(logits)) by Gumbel-max, with log q(m) and the uniform log p(m).

    Slots whose logit is ``-inf`` (masked) are never drawn, and the prior is uniform over the
    available ones: log p(m) = -log(number of finite logits), i.e. -log(M + 1) without a mask.

    Args:
        logits: match logits ``[*B, K, N, M+1]``.
        generator: random generator for the Gumbel noise (``None`` = torch's default).

    Returns:
        :class:`MatchSample` ``(index, log_q, log_p)``, each ``[*B, K, N]``. ``index`` carries no
        gradient; ``log_q`` is differentiable w.r.t. ``logits`` (the REINFORCE score); ``log_p``
        is a constant.

    >>> s = sample_match(torch.zeros(2, 3, 5), torch.Generator().manual_seed(0))
    >>> torch.allclose(s.log_q, torch.tensor(-math.log(5))), torch.allclose(s.log_p, s.log_q)
    (True, True)
    """
    check_float("logits", logits)
    check_shape("logits", logits, (None,), "[*B, K, N, M+1]")
    u = torch.rand(logits.shape, generator=generator, device=logits.device, dtype=logits.dtype)
    tiny = torch.finfo(logits.dtype).tiny
    gumbel = -torch.log(-torch.log(u.clamp(tiny, 1.0 - 1e-7)))
    index = (logits.detach() + gumbel).argmax(dim=-1)  # [*B, K, N]
    log_q = match_log_prob(logits, index)
    available = torch.isfinite(logits).sum(dim=-1)  # [*B, K, N]
    log_p = -available.to(logits.dtype).log()
    return MatchSample(index, log_q, log_p)


class FileSlotMatcher(nn.Module):
    """Match logits between the files of every particle and the slots of its env (Algorithm 1).

    f_interact and f_match are two-layer MLPs whose first layer is split per input
    (W_s s + W_u u [+ W_e e] + b, then CELU), so it broadcasts over the pairs lazily.

    Args:
        file_dim: size Df of a file feature vector s_n.
        slot_dim: size Du of a slot vector u_m.

    Keyword Args:
        hidden_dim: width H of both MLPs (the pairwise tensor is ``[*B, K, N, M+1, H]``).
        interaction_dim: size E of the interaction summary e_m.
        interaction: compute the interaction summary (default True). ``False`` is the paper's
            "No-Match-Interaction" ablation: the logits of file n then depend only on s_n and u_m.

    Gradients: the logits are differentiable w.r.t. the files, the slots and the parameters; a
    sampled index is not (train through log q with REINFORCE).

    Example:
        >>> _ = torch.manual_seed(0)
        >>> matcher = FileSlotMatcher(file_dim=6, slot_dim=5, hidden_dim=8, interaction_dim=4)
        >>> files = torch.randn(2, 3, 4, 6)                 # [B, K, N, Df]
        >>> slots = torch.randn(2, 7, 5)                    # [B, M+1, Du], M = 6
        >>> logits = matcher(files, slots)                  # [B, K, N, M+1]
        >>> logits.shape
        torch.Size([2, 3, 4, 7])
        >>> m = matcher.sample(logits, generator=torch.Generator().manual_seed(0))
        >>> m.index.shape, torch.allclose(m.log_p, torch.tensor(-math.log(7)), rtol=0, atol=1e-6)
        (torch.Size([2, 3, 4]), True)
    """

    def __init__(
        self,
        file_dim: int,
        slot_dim: int,
        *,
        hidden_dim: int = 64,
        interaction_dim: int = 64,
        interaction: bool = True,
    ) -> None:
        super().__init__()
        self.file_dim, self.slot_dim, self.interaction = file_dim, slot_dim, interaction
        self.act = nn.CELU()
        if interaction:
            self.interact_file = nn.Linear(file_dim, hidden_dim)
            self.interact_slot = nn.Linear(slot_dim, hidden_dim, bias=False)
            self.interact_out = nn.Linear(hidden_dim, interaction_dim)
            self.match_summary = nn.Linear(interaction_dim, hidden_dim, bias=False)
        self.match_file = nn.Linear(file_dim, hidden_dim)
        self.match_slot = nn.Linear(slot_dim, hidden_dim, bias=False)
        self.match_out = nn.Linear(hidden_dim, 1)

    def summary(self, files: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """Interaction summary e_m^k = sum_n f_interact(s_n^k, u_m): ``[*B, K, M+1, E]``.

        Args:
            files: ``[*B, K, N, Df]``.
            slots: ``[*B, M+1, Du]``.

        Raises:
            RuntimeError: if the matcher was built with ``interaction=False``.
        """
        if not self.interaction:
            raise RuntimeError("this FileSlotMatcher was built with interaction=False: it has no summary")
        a = self.interact_file(files).unsqueeze(-2)  # [*B, K, N, 1, H]
        b = self.interact_slot(slots)[..., None, None, :, :]  # [*B, 1, 1, M+1, H]
        h = self.act(a + b).sum(dim=-3)  # [*B, K, M+1, H]; the sum commutes with the linear out
        n_files = files.shape[-2]
        return nn.functional.linear(h, self.interact_out.weight) + n_files * self.interact_out.bias

    def forward(
        self,
        files: torch.Tensor,
        slots: torch.Tensor,
        slot_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Match logits of every (particle, file, slot).

        Args:
            files: file features ``[*B, K, N, Df]``.
            slots: slots ``[*B, M+1, Du]`` (row 0 is the null slot), shared by the K particles.
            slot_mask: ``[*B, M+1]`` bool, True where a slot may be matched (e.g. False for
                padding); the null slot must stay available. ``None`` = all available.

        Returns:
            logits ``[*B, K, N, M+1]``; ``-inf`` where ``slot_mask`` is False.

        Raises:
            ValueError: on mismatched shapes, or a mask that hides the null slot.
        """
        check_float("files", files)
        check_float("slots", slots)
        fdims = check_shape("files", files, (None, None, self.file_dim), "[*B, K, N, Df]", min_batch=0)
        sdims = check_shape("slots", slots, (None, self.slot_dim), "[*B, M+1, Du]")
        if fdims != sdims:
            raise ValueError(
                f"files [*B, K, N, Df] and slots [*B, M+1, Du] must share *B: got "
                f"{tuple(files.shape)} and {tuple(slots.shape)}"
            )
        a = self.match_file(files).unsqueeze(-2)  # [*B, K, N, 1, H]
        b = self.match_slot(slots)[..., None, None, :, :]  # [*B, 1, 1, M+1, H]
        pre = a + b  # [*B, K, N, M+1, H]
        if self.interaction:
            e = self.summary(files, slots)  # [*B, K, M+1, E]
            pre = pre + self.match_summary(e).unsqueeze(-3)  # + [*B, K, 1, M+1, H]
        logits = self.match_out(self.act(pre)).squeeze(-1)  # [*B, K, N, M+1]
        if slot_mask is not None:
            if tuple(slot_mask.shape) != tuple(slots.shape[:-1]) or slot_mask.dtype != torch.bool:
                raise ValueError(
                    f"slot_mask must be a bool tensor of shape [*B, M+1] = {tuple(slots.shape[:-1])}, "
                    f"got {slot_mask.dtype} of shape {tuple(slot_mask.shape)}"
                )
            if not bool(slot_mask[..., 0].all()):
                raise ValueError("slot_mask must keep the null slot (index 0) available")
            logits = logits.masked_fill(~slot_mask[..., None, None, :], float("-inf"))
        return logits

    @staticmethod
    def sample(logits: torch.Tensor, generator: torch.Generator | None = None) -> MatchSample:
        """Sample the match index; see :func:`sample_match`."""
        return sample_match(logits, generator)

    @staticmethod
    def log_prob(logits: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """log q(m); see :func:`match_log_prob`."""
        return match_log_prob(logits, index)
