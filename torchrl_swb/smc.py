"""Model-agnostic sequential Monte Carlo filter and the AESMC ELBO (Le et al. 2018).

Paper §4.3 and appendix "Derivation of the ELBO".

A model is anything with ``init`` and ``propose`` (:class:`SMCModel`); the filter knows nothing
of objects. One step, for every batch entry at once (``[*B, K]``, no loop over particles)::

    resample (soft, α)  →  propose s_t ~ q(·|s_{t−1}, x_t), Δ_t = log p(x_t, s_t|s_{t−1}) − log q
        →  ELBO term  log Σ_k w_{t−1}^k exp(Δ_t^k)  →  w̄_t ∝ w_{t−1} exp(Δ_t)

``exp(Σ_t term_t)`` is an unbiased estimate p̂(x_{1:T}) of p(x_{1:T}) (also with soft
resampling, because the resampled weights are not renormalised, see
:func:`~torchrl_swb.belief.soft_resample`), so ``Σ_t term_t`` is a lower bound in expectation (Jensen). The paper trains on the mean
``(1/T) Σ_t term_t``.

Gradients: the terms are differentiable w.r.t. everything the model's increments and
(reparameterised) states depend on. Ancestor indices carry no gradient; with ``alpha < 1``
gradient flows through the resampled weights ``w̄_pa``, with ``alpha = 1`` the weights before a
resampling get none (only the resampled states do). Discrete latents inside the model need
their own REINFORCE surrogate; this module adds none.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, Sequence, Union, runtime_checkable

import torch
from tensordict import TensorDictBase

from .belief import (
    _check_alpha,
    _get_resampler,
    effective_sample_size,
    gather_particles,
    normalize_log_weights,
    soft_resample,
)

__all__ = ["SMCModel", "SMCStep", "SMCOutput", "smc_step", "smc_filter"]

#: A particle state: a tensor ``[*B, K, ...]`` or a TensorDict whose batch starts with ``[*B, K]``.
State = Union[torch.Tensor, TensorDictBase]


@runtime_checkable
class SMCModel(Protocol):
    """What :func:`smc_filter` needs from a state-space model.

    The model owns its randomness (a generator it holds, or torch's global one); the filter's
    ``generator`` drives only the resampler.
    """

    def init(self, batch_shape: torch.Size, num_particles: int) -> State:
        """Initial particles ``s_0``: batch ``[*batch_shape, num_particles]``, equally weighted."""

    def propose(self, state: State, observation: Any, t: int) -> tuple[State, torch.Tensor]:
        """Sample ``s_t ~ q(·|s_{t−1}, x_t)`` for every particle; return it with ``Δ_t``.

        ``observation`` is ``x_t`` with batch ``[*B]`` (shared by the ``K`` particles; a
        TensorDict observation can carry the action too). ``Δ_t`` is ``log p(x_t|s_t) +
        log p(s_t|s_{t−1}) − log q(s_t|s_{t−1}, x_t)``, shape ``[*B, K]``. A model may return
        a third item, ``aux`` (anything: e.g. REINFORCE log-q terms, reconstructions), which the
        filter hands back untouched per step.
        """


class SMCStep(NamedTuple):
    """Result of :func:`smc_step`."""

    state: State  #: particles s_t, batch ``[*B, K]`` (not resampled after the reweighting)
    log_weights: torch.Tensor  #: ``[*B, K]`` normalised log w̄_t
    elbo_term: torch.Tensor  #: ``[*B]`` log Σ_k w_{t−1}^k exp(Δ_t^k)
    ess: torch.Tensor  #: ``[*B]`` effective sample size of w̄_t
    resampled: torch.Tensor  #: ``[*B]`` bool, whether s_{t−1} was resampled before proposing
    aux: Any = None  #: the optional third item ``model.propose`` returned


@dataclass
class SMCOutput:
    """Result of :func:`smc_filter` over ``T`` steps."""

    elbo_terms: torch.Tensor  #: ``[*B, T]`` log Σ_k w_{t−1}^k exp(Δ_t^k)
    elbo: torch.Tensor  #: ``[*B]`` (1/T) Σ_t elbo_terms, the paper's training objective
    log_marginal_likelihood: torch.Tensor  #: ``[*B]`` Σ_t elbo_terms = log p̂(x_{1:T})
    log_weights: torch.Tensor  #: ``[*B, K]`` final normalised log-weights
    state: State  #: final particles, batch ``[*B, K]``
    ess: torch.Tensor  #: ``[*B, T]`` ESS after each reweighting
    resampled: torch.Tensor  #: ``[*B, T]`` bool, resampling before step t
    state_history: State | None = None  #: ``[*B, T, K, ...]`` if ``return_history``
    log_weights_history: torch.Tensor | None = None  #: ``[*B, T, K]`` if ``return_history``
    aux: list | None = None  #: per-step ``aux`` of ``model.propose`` (length T), if it returns one


def _lead_shape(state: State) -> torch.Size:
    return state.batch_size if isinstance(state, TensorDictBase) else state.shape


def _check_particles(state: State, shape: torch.Size, where: str) -> None:
    lead = _lead_shape(state)
    if tuple(lead[: len(shape)]) != tuple(shape):
        raise ValueError(
            f"{where}: particle state has leading dims {tuple(lead)}, expected [*B, K] = "
            f"{tuple(shape)}"
        )


def _resample(state, log_weights, alpha, resample, ess_threshold, generator):
    """Soft-resample every batch entry (or only those with ESS < threshold · K)."""
    ancestors, new_log_weights = soft_resample(
        log_weights, alpha, generator, sampler=_get_resampler(resample)
    )  # [*B, K], [*B, K]
    k = log_weights.shape[-1]
    if ess_threshold is None:
        resampled = torch.ones(log_weights.shape[:-1], dtype=torch.bool, device=ancestors.device)
    else:
        resampled = effective_sample_size(log_weights.detach()) < ess_threshold * k  # [*B]
        identity = torch.arange(k, device=ancestors.device).expand_as(ancestors)
        ancestors = torch.where(resampled.unsqueeze(-1), ancestors, identity)
        new_log_weights = torch.where(resampled.unsqueeze(-1), new_log_weights, log_weights)
    return gather_particles(state, ancestors), new_log_weights, resampled


def smc_step(
    model: SMCModel,
    state: State,
    log_weights: torch.Tensor | None,
    observation: Any,
    t: int,
    *,
    alpha: float = 1.0,
    resample: str | None = "multinomial",
    ess_threshold: float | None = None,
    generator: torch.Generator | None = None,
) -> SMCStep:
    """One SMC step: (soft) resample → propose → reweight → ELBO term (AESMC; paper §4.2.2).

    Args:
        model: an :class:`SMCModel`.
        state: particles ``s_{t−1}``, batch ``[*B, K]``.
        log_weights: ``[*B, K]`` normalised ``log w̄_{t−1}`` as returned by the previous step, or
            ``None`` at the first step (uniform, nothing is resampled).
        observation: ``x_t``, batch ``[*B]``; passed to ``model.propose`` untouched.
        t: time index, passed to ``model.propose``.

    Keyword Args:
        alpha: soft-resampling trade-off in ``(0, 1]`` (1 = plain resampling; paper: 0.6).
        resample: ``"multinomial"``, ``"systematic"``, a callable ``(log_q, generator) ->
            ancestors``, or ``None`` (never resample: sequential importance sampling).
        ess_threshold: resample only the batch entries whose ESS is below
            ``ess_threshold * K``; ``None`` resamples every step.
        generator: ``torch.Generator`` for the resampler.

    Returns:
        :class:`SMCStep`. Gradients: see the module docstring.

    Raises:
        ValueError: bad ``alpha`` / ``ess_threshold`` / resampler, increments of the wrong
            shape, or every weight of a particle set ``-inf`` (naming the step and entries).

    >>> import torch
    >>> class Walk:  # s_t = s_{t-1} + 1, increment -s_t
    ...     def init(self, batch_shape, k): return torch.zeros(*batch_shape, k)
    ...     def propose(self, s, x, t): return s + 1, -(s + 1)
    >>> out = smc_step(Walk(), torch.zeros(2, 3), None, None, 0)
    >>> out.elbo_term.round(decimals=4), out.ess.round(decimals=4)  # float32 log/exp: ~1 ulp
    (tensor([-1., -1.]), tensor([3., 3.]))
    """
    _check_alpha(alpha)
    if ess_threshold is not None and not (0.0 < float(ess_threshold) <= 1.0):
        raise ValueError(f"ess_threshold must be in (0, 1] (a fraction of K), got {ess_threshold!r}")
    resampled = None
    if log_weights is not None:
        _check_particles(state, log_weights.shape, f"step t={t}")
        if resample is not None:
            state, log_weights, resampled = _resample(
                state, log_weights, alpha, resample, ess_threshold, generator
            )

    proposed = model.propose(state, observation, t)
    if not isinstance(proposed, tuple) or len(proposed) not in (2, 3):
        raise ValueError(f"step t={t}: model.propose must return (state, increments[, aux])")
    state, increments, aux = proposed if len(proposed) == 3 else (*proposed, None)
    if not isinstance(increments, torch.Tensor):
        raise ValueError(f"step t={t}: model.propose must return (state, increments tensor)")
    if log_weights is None:
        log_weights = torch.full_like(increments, -math.log(increments.shape[-1]))
    if increments.shape != log_weights.shape:
        raise ValueError(
            f"step t={t}: model.propose returned log-weight increments of shape "
            f"{tuple(increments.shape)}, expected [*B, K] = {tuple(log_weights.shape)}"
        )
    _check_particles(state, increments.shape, f"step t={t}: model.propose")
    if resampled is None:
        resampled = torch.zeros(increments.shape[:-1], dtype=torch.bool, device=increments.device)

    unnormalised = log_weights + increments  # [*B, K]
    try:
        new_log_weights = normalize_log_weights(unnormalised)
    except ValueError as err:
        raise ValueError(f"SMC step t={t}: {err}") from err
    term = torch.logsumexp(unnormalised, dim=-1)  # [*B]
    ess = effective_sample_size(new_log_weights)
    return SMCStep(state, new_log_weights, term, ess, resampled, aux)


def _time_slice(observations: Any, n_batch: int, t: int) -> Any:
    return observations[(slice(None),) * n_batch + (t,)]


def smc_filter(
    model: SMCModel,
    observations: torch.Tensor | TensorDictBase,
    num_particles: int,
    *,
    batch_shape: Sequence[int] | None = None,
    alpha: float = 1.0,
    resample: str | None = "multinomial",
    ess_threshold: float | None = None,
    generator: torch.Generator | None = None,
    return_history: bool = False,
) -> SMCOutput:
    """Run an SMC filter over a sequence and return the AESMC ELBO and the final belief.

    Time order: ``observations`` is ``[*B, T, ...]`` (TorchRL's batch-then-time order); a step
    sees ``observations[..., t, ...]`` with batch ``[*B]``. The first step proposes from
    ``model.init`` with uniform weights; every later step resamples first (soft, with ``alpha``;
    with ``ess_threshold``, only where the ESS is low). Loops over ``T`` only.

    Args:
        model: an :class:`SMCModel`.
        observations: a tensor ``[*B, T, ...]`` (then ``batch_shape`` is required) or a
            TensorDict of batch ``[*B, T]``.
        num_particles: ``K``.

    Keyword Args:
        batch_shape: ``[*B]``; defaults to ``observations.batch_size[:-1]`` for a TensorDict.
        alpha, resample, ess_threshold, generator: as :func:`smc_step`.
        return_history: also return the weighted particles after every step (for filtering
            means and pictures), stacked at the time dim.

    Returns:
        :class:`SMCOutput`; ``elbo`` is the paper's ``(1/T) Σ_t log Σ_k w_t^k`` and
        ``log_marginal_likelihood`` its sum ``log p̂(x_{1:T})``, both differentiable (module
        docstring).

    Raises:
        ValueError: bad arguments, shapes that do not match ``batch_shape``, or a collapsed
            particle set (as :func:`smc_step`).

    >>> import torch
    >>> class Walk:  # s_t = s_{t-1} + 1, increment -s_t: log p̂ = -(1 + 2 + 3)
    ...     def init(self, batch_shape, k): return torch.zeros(*batch_shape, k)
    ...     def propose(self, s, x, t): return s + 1, -(s + 1)
    >>> out = smc_filter(Walk(), torch.zeros(2, 3), num_particles=4, batch_shape=[2])
    >>> out.log_marginal_likelihood.round(decimals=4), out.elbo.round(decimals=4), out.elbo_terms.shape
    (tensor([-6., -6.]), tensor([-2., -2.]), torch.Size([2, 3]))
    """
    if not isinstance(model, SMCModel):
        raise TypeError(
            "model must have init(batch_shape, K) and propose(state, x_t, t); got "
            f"{type(model).__name__}"
        )
    if isinstance(num_particles, bool) or not isinstance(num_particles, int) or num_particles < 1:
        raise ValueError(f"num_particles must be a positive int, got {num_particles!r}")
    _check_alpha(alpha)
    if resample is not None:
        _get_resampler(resample)  # fail early on an unknown name
    if batch_shape is None:
        if not isinstance(observations, TensorDictBase):
            raise ValueError(
                "batch_shape is required when observations is a tensor [*B, T, ...] (it tells "
                "the batch dims from the time dim); pass batch_shape=() for one sequence [T, ...]"
            )
        batch_shape = observations.batch_size[:-1]
    batch_shape = torch.Size(batch_shape)
    n_batch = len(batch_shape)
    lead = observations.batch_size if isinstance(observations, TensorDictBase) else observations.shape
    if len(lead) <= n_batch or tuple(lead[:n_batch]) != tuple(batch_shape):
        raise ValueError(
            f"observations have leading dims {tuple(lead)}, expected [*B, T, ...] with "
            f"B = {tuple(batch_shape)}"
        )
    num_steps = lead[n_batch]  # T
    if num_steps < 1:
        raise ValueError("observations hold no time step (T = 0)")

    particle_shape = torch.Size((*batch_shape, num_particles))  # [*B, K]
    state = model.init(batch_shape, num_particles)
    _check_particles(state, particle_shape, "model.init")
    log_weights = None
    terms, ess, resampled, states, weights, aux = [], [], [], [], [], []
    for t in range(num_steps):
        step = smc_step(
            model,
            state,
            log_weights,
            _time_slice(observations, n_batch, t),
            t,
            alpha=alpha,
            resample=resample,
            ess_threshold=ess_threshold,
            generator=generator,
        )
        if step.log_weights.shape != particle_shape:  # only reachable at t = 0
            raise ValueError(
                f"step t={t}: model.propose returned log-weight increments of shape "
                f"{tuple(step.log_weights.shape)}, expected [*B, K] = {tuple(particle_shape)}"
            )
        state, log_weights = step.state, step.log_weights
        terms.append(step.elbo_term)
        ess.append(step.ess)
        resampled.append(step.resampled)
        aux.append(step.aux)
        if return_history:
            states.append(state)
            weights.append(log_weights)

    elbo_terms = torch.stack(terms, dim=-1)  # [*B, T]
    return SMCOutput(
        elbo_terms=elbo_terms,
        elbo=elbo_terms.mean(-1),
        log_marginal_likelihood=elbo_terms.sum(-1),
        log_weights=log_weights,
        state=state,
        ess=torch.stack(ess, dim=-1),
        resampled=torch.stack(resampled, dim=-1),
        state_history=torch.stack(states, dim=n_batch) if return_history else None,
        log_weights_history=torch.stack(weights, dim=n_batch) if return_history else None,
        aux=None if all(a is None for a in aux) else aux,
    )
