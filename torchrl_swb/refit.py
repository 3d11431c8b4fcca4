"""Refit the dynamics prior on the transitions of visible files (a stage after pretraining).

In AESMC training the prior p_θ(z_t | h_{t-1}) of a file is fitted to the posterior's samples
at visible steps, but also to the step where a hidden file re-emerges: there its imagined state
jumps to the observed one, a jump of order 1, and the prior's velocity grows broad (at the cap of
``SWBConfig.prior_velocity_max_std``) to make those rare jumps cheap. The visible steps, which
see the true motion, are many times more numerous but their gradients are small.

:func:`refit_prior` filters training episodes with the trained model (eval mode, no gradient),
keeps every (particle, file, t) whose file is visible at t − 1 and at t with the same id, and
fits only the prior head's parameters by maximum likelihood of the posterior's sample z_t (all
z^obj dimensions; jumps of more than 0.5 per velocity axis are dropped) and of z^vis_t for files
visible at t − 1. The encoder, matcher, posterior, interaction and RNN are frozen, so the
posterior's samples stay what they were; the prior becomes the visible dynamics the data show.
This is the M-step of the ELBO for the prior on those steps; it is not in the paper (see docs/experiments/pretraining_sprites.md
for what it changes). A prior with a velocity mixture (``SWBConfig.prior_velocity_components`` M > 1)
is fitted the same way, by maximum likelihood of the mixture density of the velocity (weights,
means and stds of every component; the other dims keep their Normal).

Example:
    >>> import torch
    >>> from torchrl_swb import FilterConfig, SWBConfig, SWBWorldModel
    >>> from torchrl_swb.refit import refit_prior
    >>> _ = torch.manual_seed(0)
    >>> model = SWBWorldModel(SWBConfig.tiny(), FilterConfig(visibility_from_match=True))  # files visible untrained
    >>> pixels = torch.randint(0, 256, (4, 6, 32, 32, 3), dtype=torch.uint8)
    >>> report = refit_prior(model, pixels, iterations=5, progress=False)
    >>> sorted(report)
    ['after', 'before', 'iterations', 'transitions']
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from . import keys
from .belief import gather_particles
from .filter import logit as _logit
from .model import SWBWorldModel
from .nn.dynamics import mixture_log_prob, velocity_mixture

__all__ = ["collect_visible_transitions", "prior_nll", "refit_prior"]

#: a velocity step larger than this on an axis is a wrap or a re-binding, not motion
MAX_STEP = 0.5


@torch.no_grad()
def collect_visible_transitions(model: SWBWorldModel, pixels, actions=None, *, num_particles: int = 4,
                                batch_episodes: int = 20, generator: torch.Generator | None = None,
                                progress: bool = True) -> TensorDict:
    """Filter ``pixels [E, T, ...]`` (eval mode) and gather the visible-to-visible file steps.

    Returns a TensorDict of batch ``[P]``: ``e`` (the prior head's input), ``files`` (the file
    at t − 1 after resampling, what the prior's residuals need), ``z`` (the sampled
    z^obj_t in the prior's layout) and ``action`` when the model takes actions. Files visible at
    t − 1 but hidden at t are kept too, with ``visible_next`` False (for the z^vis term only).
    """
    from tqdm.auto import tqdm

    if not isinstance(pixels, torch.Tensor) or pixels.dim() < 5:
        raise ValueError(f"pixels must be a tensor [E, T, ...] of episodes, got {getattr(pixels, 'shape', pixels)!r}")
    c = model.config
    lo, hi = c.min_scale, c.max_scale
    captured = {}
    hook = model.prior.register_forward_hook(lambda mod, inp, out: captured.__setitem__("e", inp[0]))
    was_training = model.training
    model.eval()
    rows = []
    E, T = pixels.shape[:2]
    try:
        for b0 in tqdm(range(0, E, batch_episodes), desc="refit: filter", disable=not progress, unit="batch"):
            px = pixels[b0:b0 + batch_episodes]
            belief = model.init_belief((px.shape[0],), num_particles)
            for t in range(T):
                a = None if actions is None else actions[b0:b0 + batch_episodes, t]
                new_belief, out = model.filter_step(belief, px[:, t], a, generator=generator)
                if t > 0:
                    prev = gather_particles(belief[keys.FILES], out.ancestors)
                    new = new_belief[keys.FILES]
                    seen = prev[keys.VISIBLE] & (prev[keys.ID] > 0)
                    same = new[keys.ID] == prev[keys.ID]
                    sc = ((new[keys.SCALE] - lo) / (hi - lo))
                    z = torch.cat((new[keys.DEPTH], _logit(sc), new[keys.VELOCITY], new[keys.WHAT],
                                   new[keys.DYNAMICS]), -1)
                    still = new[keys.VISIBLE] & same & (new[keys.VELOCITY].abs() <= MAX_STEP).all(-1)
                    keep = seen & (still | ~new[keys.VISIBLE])
                    row = TensorDict({"e": captured["e"][keep], "files": prev[keep], "z": z[keep],
                                      "visible_next": new[keys.VISIBLE][keep]}, batch_size=[int(keep.sum())])
                    rows.append(row)
                belief = new_belief
    finally:
        hook.remove()
        model.train(was_training)
    if not rows:
        raise ValueError("no transitions: pixels need at least 2 steps")
    return torch.cat(rows)


def prior_nll(model: SWBWorldModel, data: TensorDict) -> torch.Tensor:
    """Mean negative log-likelihood (nats per transition) of ``data`` under the prior head:
    z^obj of the visible-to-visible steps plus z^vis of every step of a file visible at t − 1.
    With a velocity mixture the velocity's term is the mixture's log Σ_m π_m N(v; μ_m, σ_m)."""
    stats = model.belief_filter().dynamics.prior(data["e"], data["files"])
    z, vis = data["z"], data["visible_next"]
    lp = -0.5 * ((z - stats.loc) / stats.scale) ** 2 - stats.scale.log() - 0.5 * math.log(2 * math.pi)
    mix = velocity_mixture(stats)
    if mix is None:
        lp_obj = lp.sum(-1)
    else:  # the velocity (dims 3:5) under the mixture, the other dims Normal
        lp_obj = lp[..., :3].sum(-1) + lp[..., 5:].sum(-1) + mixture_log_prob(z[..., 3:5], *mix)
    obj = torch.where(vis, lp_obj, torch.zeros_like(lp[..., 0]))
    bern = -torch.nn.functional.binary_cross_entropy_with_logits(stats.vis_logits, vis.to(lp.dtype), reduction="none")
    return -(obj + bern).mean()


def refit_prior(model: SWBWorldModel, pixels, actions=None, *, iterations: int = 2000, batch_size: int = 2048,
                lr: float = 1e-3, num_particles: int = 4, holdout: float = 0.1, seed: int = 0,
                progress: bool = True) -> dict:
    """Fit ``model.prior`` (in place) to the visible transitions of ``pixels [E, T, ...]``.

    Keyword Args:
        iterations: Adam steps on minibatches of ``batch_size`` transitions.
        lr: Adam learning rate.
        num_particles: K of the filtering that produces the transitions.
        holdout: fraction of transitions kept out of the fit, on which ``before`` / ``after`` are measured.
        seed: seeds the filtering, the split and the minibatches.

    Returns:
        ``{"transitions": P, "iterations": n, "before": nll, "after": nll}`` (held-out nats per
        transition, :func:`prior_nll`).

    Raises:
        ValueError: for ``iterations`` < 0, ``batch_size`` < 1 or ``holdout`` outside [0, 1).
    """
    from tqdm.auto import tqdm

    if not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be an int >= 0, got {iterations!r}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if not 0 <= holdout < 1:
        raise ValueError(f"holdout must be in [0, 1), got {holdout!r}")
    g = torch.Generator().manual_seed(seed)
    data = collect_visible_transitions(model, pixels, actions, num_particles=num_particles, generator=g,
                                       progress=progress)
    P = data.batch_size[0]
    perm = torch.randperm(P, generator=g)
    n_val = int(holdout * P)
    val, fit = data[perm[:n_val]], data[perm[n_val:]]
    check = val if n_val > 0 else fit
    with torch.no_grad():
        before = prior_nll(model, check).item()
    optimizer = torch.optim.Adam(model.prior.parameters(), lr=lr)
    was_training = model.training
    model.train()
    try:
        for _ in tqdm(range(iterations), desc="refit: prior", disable=not progress, unit="it"):
            idx = torch.randint(fit.batch_size[0], (min(batch_size, fit.batch_size[0]),), generator=g)
            loss = prior_nll(model, fit[idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    finally:
        model.train(was_training)
    with torch.no_grad():
        after = prior_nll(model, check).item()
    return {"transitions": P, "iterations": iterations, "before": before, "after": after}
