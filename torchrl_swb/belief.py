"""Particle-weight numerics of the belief: normalise, ESS, resample, gather (paper §4.2.2).

Pure functions, no modules, no state. Every function works on log-weights of shape
``[*B, K]`` (``K`` particles last) and on TensorDicts whose batch starts with ``[*B, K]``
(the belief, with its nested ``files`` of batch ``[*B, K, N]``). Nothing loops over ``B`` or
``K``; randomness comes from an optional ``torch.Generator`` so that tests can fix it.

Gradients, in one place (each docstring repeats its own part):

* log-weights carry gradient through normalisation, ESS and the ELBO term;
* ancestor indices are integers drawn from the weights: no gradient flows through the choice
  (the sampler sees detached weights);
* :func:`gather_particles` is an index: gradient flows into the chosen particles' values;
* :func:`soft_resample` with ``alpha < 1`` returns new log-weights
  ``log w̄_pa − log(α w̄_pa + (1−α)/K) − log K`` that carry gradient through ``w̄_pa``; with
  ``alpha = 1`` (plain resampling) they are the constant ``−log K`` and the gradient of the
  previous weights stops there (the known AESMC bias the paper's soft resampling addresses).
"""
from __future__ import annotations

import math
from numbers import Real

import torch
from tensordict import TensorDictBase

from . import keys

__all__ = [
    "normalize_log_weights",
    "log_mean_exp",
    "elbo_term",
    "effective_sample_size",
    "multinomial_ancestors",
    "systematic_ancestors",
    "soft_resample",
    "gather_particles",
    "RESAMPLERS",
]


# ------------------------------------------------------------------------------ validation ---
def _describe_entries(mask: torch.Tensor, limit: int = 8) -> str:
    """Human-readable list of the batch entries where ``mask`` (shape ``[*B]``) is true."""
    if mask.dim() == 0:
        return "the (unbatched) particle set"
    idx = [tuple(i.tolist()) for i in torch.nonzero(mask)]
    shown = ", ".join(str(i[0]) if len(i) == 1 else str(i) for i in idx[:limit])
    more = f" and {len(idx) - limit} more" if len(idx) > limit else ""
    return f"batch entries [{shown}{more}] of {mask.numel()}"


def _check_log_weights(log_weights: torch.Tensor) -> None:
    """Refuse log-weights that no normalisation can rescue (NaN, +inf, every weight −inf)."""
    if not isinstance(log_weights, torch.Tensor) or not log_weights.is_floating_point():
        raise TypeError(
            f"log_weights must be a floating-point tensor of shape [*B, K], got "
            f"{type(log_weights).__name__}"
            + (f" of dtype {log_weights.dtype}" if isinstance(log_weights, torch.Tensor) else "")
        )
    if log_weights.dim() == 0 or log_weights.shape[-1] == 0:
        raise ValueError(
            f"log_weights must have shape [*B, K] with K >= 1, got {tuple(log_weights.shape)}"
        )
    lw = log_weights.detach()
    bad = torch.isnan(lw) | torch.isposinf(lw)
    if bad.any():
        raise ValueError(
            "log_weights contain NaN or +inf in "
            f"{_describe_entries(bad.any(-1))}; the model produced an invalid log-weight"
        )
    dead = torch.isneginf(lw).all(-1)
    if dead.any():
        raise ValueError(
            f"every particle weight is -inf (zero) in {_describe_entries(dead)}: the particle "
            "set has collapsed (no particle explains the observation); check the likelihood "
            "and proposal"
        )


def _check_alpha(alpha: float) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, Real) or not (0.0 < float(alpha) <= 1.0):
        raise ValueError(
            f"alpha must be a real number in (0, 1] (1 = plain resampling, the paper trains with "
            f"0.6), got alpha={alpha!r}"
        )
    return float(alpha)


# ----------------------------------------------------------------------------- log weights ---
def normalize_log_weights(log_weights: torch.Tensor) -> torch.Tensor:
    """Normalise log-weights over the particle dim: ``log w̄_k = log w_k − log Σ_j w_j``.

    The (detached) maximum is subtracted first, then ``logsumexp`` of the shifted values:
    the shifted weights are O(1) nats, so the result sums to one within float32 rounding of
    O(1) numbers even when the raw log-weights are ~1e4 nats (pixel likelihoods). Subtracting
    ``logsumexp`` of the raw values instead leaves an error of half an ulp at that magnitude
    (~1e-3). Never exponentiates unnormalised weights. Differentiable (the shift is constant
    per particle set, so the gradient is the same as without it).

    Args:
        log_weights: ``[*B, K]`` unnormalised log-weights; ``-inf`` marks a zero weight.

    Returns:
        ``[*B, K]`` log of weights that sum to one over ``K``.

    Raises:
        ValueError: if a weight is NaN or ``+inf``, or if every weight of a particle set is
            ``-inf`` (the message names the batch entries).

    >>> import math, torch
    >>> lw = normalize_log_weights(torch.tensor([math.log(1.0), math.log(3.0)]))
    >>> lw.exp()
    tensor([0.2500, 0.7500])
    >>> normalize_log_weights(torch.tensor([1000.0, 1000.0])).exp()  # no overflow
    tensor([0.5000, 0.5000])
    """
    _check_log_weights(log_weights)
    shifted = log_weights - log_weights.detach().amax(dim=-1, keepdim=True)
    return shifted - torch.logsumexp(shifted, dim=-1, keepdim=True)


def log_mean_exp(x: torch.Tensor, dim: int = -1, keepdim: bool = False) -> torch.Tensor:
    """``log((1/n) Σ_i exp(x_i))`` over ``dim``, stably (the AESMC / IWAE bound with uniform weights).

    Differentiable.

    Args:
        x: any tensor of log-values.
        dim: the dim to reduce.
        keepdim: keep the reduced dim as size one.

    Returns:
        ``x`` reduced over ``dim``.

    >>> import torch
    >>> log_mean_exp(torch.tensor([0.0, math.log(3.0)])).exp().round(decimals=4)  # float32 log/exp: ~1 ulp
    tensor(2.)
    """
    return torch.logsumexp(x, dim=dim, keepdim=keepdim) - math.log(x.shape[dim])


def elbo_term(log_weights: torch.Tensor, log_weight_increments: torch.Tensor) -> torch.Tensor:
    """One AESMC ELBO term ``log Σ_k w_{t−1}^k exp(Δ_t^k)`` (paper §4.3, appendix "Term I").

    ``log_weights`` are the weights carried into step ``t``: normalised, or the output of
    :func:`soft_resample` (which sum to one only in expectation; do not renormalise them, that
    would bias ``exp`` of the sum of terms). Differentiable in both arguments.

    Args:
        log_weights: ``[*B, K]`` log-weights before step ``t``.
        log_weight_increments: ``[*B, K]`` log-weight increments ``log p(x_t, s_t | s_{t−1}) −
            log q(s_t | s_{t−1}, x_t)`` of step ``t``.

    Returns:
        ``[*B]`` the term; its sum over ``t`` is ``log p̂(x_{1:T})``.

    >>> import torch
    >>> uniform = torch.full((4,), -math.log(4.0))
    >>> bool(elbo_term(uniform, torch.zeros(4)).abs() < 1e-6)  # weights unchanged: log 1 = 0 (to float32 ulps)
    True
    """
    if log_weights.shape != log_weight_increments.shape:
        raise ValueError(
            f"log_weights {tuple(log_weights.shape)} and log_weight_increments "
            f"{tuple(log_weight_increments.shape)} must have the same shape [*B, K]"
        )
    return torch.logsumexp(log_weights + log_weight_increments, dim=-1)


def effective_sample_size(log_weights: torch.Tensor) -> torch.Tensor:
    """Effective sample size ``(Σ w)² / Σ w²`` from log-weights (normalised or not).

    ``exp(2 logsumexp(d) − logsumexp(2 d))`` with ``d = log w − max log w`` (shifted first, so
    that large offsets cost no precision): never exponentiates unnormalised weights.
    Ranges from 1 (one particle holds all weight) to ``K`` (uniform). Differentiable, though
    it is usually a diagnostic or a resampling trigger (then used without gradient).

    Args:
        log_weights: ``[*B, K]``.

    Returns:
        ``[*B]`` ESS in ``[1, K]``.

    Raises:
        ValueError: as :func:`normalize_log_weights`.

    >>> import torch
    >>> effective_sample_size(torch.zeros(5)).round(decimals=4)  # float32 log/exp: ~1 ulp
    tensor(5.)
    >>> effective_sample_size(torch.tensor([0.0, -float("inf"), -float("inf")]))
    tensor(1.)
    """
    _check_log_weights(log_weights)
    d = log_weights - log_weights.detach().amax(dim=-1, keepdim=True)  # [*B, K], max 0
    return torch.exp(2.0 * torch.logsumexp(d, dim=-1) - torch.logsumexp(2.0 * d, dim=-1))


# ------------------------------------------------------------------------------ resamplers ---
def multinomial_ancestors(
    log_weights: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Draw ``K`` ancestor indices i.i.d. from ``Categorical(w̄)`` for every batch entry.

    Each particle's number of offspring has mean ``K w̄_k``. Not differentiable: the weights
    are detached and the indices are integers.

    Args:
        log_weights: ``[*B, K]`` log-weights (normalised or not).
        generator: optional ``torch.Generator`` on the weights' device.

    Returns:
        ``[*B, K]`` long ancestor indices in ``[0, K)``.

    Raises:
        ValueError: as :func:`normalize_log_weights`.

    >>> import torch
    >>> lw = torch.log(torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
    >>> multinomial_ancestors(lw)
    tensor([[1, 1, 1],
            [0, 0, 0]])
    """
    probs = normalize_log_weights(log_weights.detach()).exp()
    *batch, k = probs.shape
    flat = probs.reshape(-1, k)  # [prod(B), K]
    ancestors = torch.multinomial(flat, k, replacement=True, generator=generator)
    return ancestors.reshape(*batch, k)


def systematic_ancestors(
    log_weights: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Systematic resampling: one uniform ``u`` per batch entry, points ``(u + k)/K``, inverse CDF.

    Unbiased (offspring counts have mean ``K w̄_k``) and of lower variance than multinomial:
    particle ``k`` gets ``floor(K w̄_k)`` or ``ceil(K w̄_k)`` offspring; zero-weight particles
    never get any. Returned indices are sorted. Not differentiable (detached weights, integer
    indices).

    Args:
        log_weights: ``[*B, K]`` log-weights (normalised or not).
        generator: optional ``torch.Generator`` on the weights' device.

    Returns:
        ``[*B, K]`` long ancestor indices in ``[0, K)``.

    Raises:
        ValueError: as :func:`normalize_log_weights`.

    >>> import torch
    >>> systematic_ancestors(torch.zeros(4))  # uniform weights: every particle once
    tensor([0, 1, 2, 3])
    >>> systematic_ancestors(torch.log(torch.tensor([0.5, 0.0, 0.5, 0.0])))
    tensor([0, 0, 2, 2])
    """
    probs = normalize_log_weights(log_weights.detach()).exp()
    *batch, k = probs.shape
    cdf = probs.cumsum(-1)
    cdf = cdf / cdf[..., -1:]  # exactly 1 at the last positive weight: no rounding overshoot
    u = torch.rand(
        (*batch, 1), generator=generator, device=probs.device, dtype=probs.dtype
    )  # [*B, 1]
    points = (u + torch.arange(k, device=probs.device, dtype=probs.dtype)) / k  # [*B, K]
    ancestors = torch.searchsorted(cdf.contiguous(), points.contiguous(), right=True)
    return ancestors.clamp_(max=k - 1)


#: Resamplers by name, each ``f(log_weights, generator) -> ancestors``.
RESAMPLERS = {"multinomial": multinomial_ancestors, "systematic": systematic_ancestors}


def _get_resampler(sampler):
    if callable(sampler):
        return sampler
    try:
        return RESAMPLERS[sampler]
    except KeyError:
        raise ValueError(
            f"unknown resampler {sampler!r}; expected one of {sorted(RESAMPLERS)} or a callable "
            "(log_weights, generator) -> ancestors"
        ) from None


def soft_resample(
    log_weights: torch.Tensor,
    alpha: float,
    generator: torch.Generator | None = None,
    *,
    sampler="multinomial",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Soft resampling (appendix "Soft-Resampling", Karkus et al. 2018).

    With normalised weights ``w̄``::

        q(k)      = α w̄_k + (1 − α) / K
        pa(k)     ~ q                       for every k
        w'_k      = w̄_pa(k) / (α w̄_pa(k) + (1 − α)/K) / K

    computed in log space. The paper's corrected weight is ``K w'_k``; the extra ``1/K`` makes
    ``Σ_k w'_k = 1`` in expectation, so that ``E[Σ_k w'_k f(s_pa(k))] = Σ_k w̄_k f(s_k)`` and the
    SMC estimate ``exp(Σ_t elbo_term)`` stays unbiased. The ``w'`` are **not** renormalised
    (doing so would bias that estimate for ``α < 1``). ``α = 1`` is plain resampling:
    ``w'_k = 1/K``. Any sampler whose offspring counts have mean ``K q(k)`` keeps this
    unbiased (both of :data:`RESAMPLERS` do).

    Gradients: ancestors are drawn from detached ``q`` and carry none; for ``α < 1`` the new
    log-weights carry gradient through ``w̄_pa`` (numerator and denominator), for ``α = 1``
    they are constant.

    Args:
        log_weights: ``[*B, K]`` log-weights (normalised or not).
        alpha: trade-off in ``(0, 1]``; the paper trains with 0.6.
        generator: optional ``torch.Generator`` for the ancestor draw.

    Keyword Args:
        sampler: ``"multinomial"`` (i.i.d. ``pa(k) ~ q`` as in the paper), ``"systematic"``
            (lower variance) or a callable ``(log_q, generator) -> ancestors``.

    Returns:
        ``(ancestors, new_log_weights)``: ``[*B, K]`` long and ``[*B, K]`` float.

    Raises:
        ValueError: if ``alpha`` is not in ``(0, 1]``, or as :func:`normalize_log_weights`.

    >>> import torch
    >>> lw = torch.log(torch.tensor([0.0, 1.0, 0.0]))
    >>> ancestors, new_lw = soft_resample(lw, alpha=1.0)
    >>> ancestors, new_lw.exp()
    (tensor([1, 1, 1]), tensor([0.3333, 0.3333, 0.3333]))
    >>> _, new_lw = soft_resample(torch.zeros(4), alpha=0.6)  # uniform stays uniform
    >>> new_lw.exp()
    tensor([0.2500, 0.2500, 0.2500, 0.2500])
    """
    alpha = _check_alpha(alpha)
    resampler = _get_resampler(sampler)
    log_w = normalize_log_weights(log_weights)  # [*B, K]
    k = log_w.shape[-1]
    if alpha == 1.0:
        ancestors = resampler(log_w.detach(), generator)
        return ancestors, torch.full_like(log_w, -math.log(k))
    # log q = log(α w̄ + (1−α)/K); finite even where w̄ = 0.
    log_q = torch.logaddexp(log_w + math.log(alpha), torch.full_like(log_w, math.log((1.0 - alpha) / k)))
    ancestors = resampler(log_q.detach(), generator)  # [*B, K]
    new_log_weights = (log_w - log_q).gather(-1, ancestors) - math.log(k)
    return ancestors, new_log_weights


# ---------------------------------------------------------------------------------- gather ---
def gather_particles(particles, ancestors: torch.Tensor):
    """Select particles ``pa(k)`` along the particle dim of a whole (nested) TensorDict or tensor.

    One advanced index ``particles[b_1, ..., b_n, ancestors]`` over the leading ``[*B, K]``
    dims, applied to every leaf: nested entries of batch ``[*B, K, N]`` (object files) keep
    every pair ``(particle, file n)`` together, trailing feature dims are untouched.
    Differentiable w.r.t. the particle values (gradient flows into the chosen ancestors);
    the indices carry none.

    Args:
        particles: a ``TensorDictBase`` whose batch size starts with ``[*B, K]``, or a tensor of
            shape ``[*B, K, ...]``.
        ancestors: ``[*B, K']`` long indices in ``[0, K)`` (usually ``K' = K``).

    Returns:
        the same type, with leading dims ``[*B, K']``.

    Raises:
        ValueError: if ``ancestors`` is not an integer tensor or its batch dims do not match.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> files = TensorDict({"id": torch.tensor([[1, 2], [3, 4], [5, 6]])}, [3, 2])
    >>> belief = TensorDict({"files": files, "x": torch.tensor([10., 20., 30.])}, [3])
    >>> out = gather_particles(belief, torch.tensor([2, 2, 0]))
    >>> out["x"], out["files", "id"]
    (tensor([30., 30., 10.]), tensor([[5, 6],
            [5, 6],
            [1, 2]]))
    """
    if not isinstance(ancestors, torch.Tensor) or ancestors.dtype not in (
        torch.int64,
        torch.int32,
    ):
        raise ValueError("ancestors must be an int64 (or int32) tensor of shape [*B, K]")
    if ancestors.dim() == 0:
        raise ValueError("ancestors must have shape [*B, K], got a scalar")
    lead = particles.batch_size if isinstance(particles, TensorDictBase) else particles.shape
    n_batch = ancestors.dim() - 1
    if len(lead) <= n_batch or tuple(lead[:n_batch]) != tuple(ancestors.shape[:-1]):
        raise ValueError(
            f"ancestors of shape {tuple(ancestors.shape)} ([*B, K]) do not fit particles with "
            f"leading dims {tuple(lead)} ([*B, K, ...])"
        )
    index = tuple(
        torch.arange(size, device=ancestors.device).view(
            *([1] * i), size, *([1] * (n_batch - i))
        )  # broadcastable to [*B, K]
        for i, size in enumerate(ancestors.shape[:-1])
    ) + (ancestors.long(),)
    return particles[index]


def keep_hidden_lineage(own, resampled):
    """Object files after resampling, where a hidden file keeps its own particle's state.

    ``own`` are particle k's files before resampling, ``resampled`` those of its ancestor
    ``pa(k)`` (:func:`gather_particles`), both of batch ``[*B, K, N]``. File n of particle k is
    taken from ``own`` where it is hidden (active, not visible) in both with the same id, else
    from ``resampled``. Ids are unchanged, so they stay unique within every particle.

    Why: a hidden file adds nothing to the weight, yet joint resampling hands it the ancestor's
    copy, so when the weights are degenerate (the visible objects' pixel likelihood decides
    them) all K copies of a hidden object descend from one particle of the step before and the
    K imagined trajectories collapse into one. Keeping its lineage treats a hidden file as its
    own partition, resampled with uniform weights while it stays hidden (the independent
    partition idea of Orton & Fitzgerald 2002 for multi-target particle filters). It is an
    approximation: the files of a particle no longer share one history, so it is not the
    paper's joint SMC (see ``SWBConfig.hidden_lineage``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> own = TensorDict({"id": torch.tensor([[1, 2], [1, 2]]), "visible": torch.tensor([[True, False], [True, False]]),
        ...                   "position": torch.tensor([[[0.0], [0.5]], [[0.1], [0.9]]])}, [2, 2])
        >>> res = gather_particles(own, torch.tensor([0, 0]))      # both particles descend from 0
        >>> keep_hidden_lineage(own, res)["position"].squeeze(-1)  # the hidden file 2 keeps 0.9 in particle 1
        tensor([[0.0000, 0.5000],
                [0.0000, 0.9000]])
    """
    if tuple(own.batch_size) != tuple(resampled.batch_size):
        raise ValueError(f"own files have batch {tuple(own.batch_size)} but the resampled ones "
                         f"{tuple(resampled.batch_size)} (keep_hidden_lineage needs K' = K)")
    hidden = lambda f: (f[keys.ID] > 0) & ~f[keys.VISIBLE]  # noqa: E731
    keep = hidden(own) & hidden(resampled) & (own[keys.ID] == resampled[keys.ID])  # [*B, K, N]
    out = resampled.clone(recurse=False)
    for key, value in resampled.items():
        mask = keep.view(*keep.shape, *([1] * (value.dim() - keep.dim())))
        out.set(key, torch.where(mask, own.get(key), value))
    return out
