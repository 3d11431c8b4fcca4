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

``refit_prior(..., horizon=H)`` (H > 0; default 0, off) adds an open-loop term
(:func:`open_loop_nll`): the prior rolled H steps from visible files exactly as the filter imagines
a hidden one, scored against the filter's later visible states. It was built to learn the
imagination of hidden files and has not met its bar yet (docs/experiments/imagination.md).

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
from .nn._checks import normal_log_prob
from .nn.dynamics import mixture_log_prob, velocity_mixture, wrap_coordinate

#: the runs' field of a context-reading motion prior's background crops (:func:`collect_file_runs`)
MOTION_CONTEXT = "motion_context"

__all__ = ["collect_visible_transitions", "prior_nll", "refit_prior", "collect_file_runs", "open_loop_anchors",
           "open_loop_nll", "with_appearance_clock", "clock_nll", "fit_appearance_clock"]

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
                progress: bool = True, horizon: int = 0, horizon_weight: float = 1.0,
                horizon_batch: int = 64, horizon_samples: int = 8, horizon_score: str = "step",
                horizon_outlier: float = 0.0, horizon_through_rollout: bool = True,
                horizon_rollout_noise: float = 1.0, horizon_branch: str = "prior",
                horizon_kernel: float = 0.1) -> dict:
    """Fit ``model.prior`` (in place) to the visible transitions of ``pixels [E, T, ...]``.

    Keyword Args:
        iterations: Adam steps on minibatches of ``batch_size`` transitions.
        lr: Adam learning rate.
        num_particles: K of the filtering that produces the transitions.
        holdout: fraction of transitions kept out of the fit, on which ``before`` / ``after`` are measured.
        seed: seeds the filtering, the split and the minibatches.
        horizon: H > 0 (not in the paper; default 0, off): also fit the prior rolled open-loop for
            up to H steps from visible files, as the filter imagines a hidden one
            (:func:`open_loop_nll`, on one-particle runs of the same episodes,
            :func:`collect_file_runs`); the loss is the one-step nll + ``horizon_weight`` x the
            open-loop nll of ``horizon_batch`` anchors per step, ``horizon_samples`` rollouts each,
            scored per step or per run (``horizon_score``, :func:`open_loop_nll`'s ``score``), with
            an outlier floor ``horizon_outlier`` (its ``outlier``), gradients through the
            rollout or not (``horizon_through_rollout``, its ``through_rollout``), the rollout's
            noise scale and branch choice (``horizon_rollout_noise``, ``horizon_branch``) and the
            kernel width of ``horizon_score="kernel"`` (``horizon_kernel``).

    Returns:
        ``{"transitions": P, "iterations": n, "before": nll, "after": nll}`` (held-out nats per
        transition, :func:`prior_nll`); with ``horizon`` > 0 also ``"anchors"``,
        ``"open_loop_before"`` and ``"open_loop_after"`` (held-out anchors, nats per scored step).

    Raises:
        ValueError: for ``iterations`` < 0, ``batch_size`` < 1, ``holdout`` outside [0, 1) or
            ``horizon`` < 0.
    """
    from tqdm.auto import tqdm

    if not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be an int >= 0, got {iterations!r}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if not 0 <= holdout < 1:
        raise ValueError(f"holdout must be in [0, 1), got {holdout!r}")
    if not isinstance(horizon, int) or horizon < 0:
        raise ValueError(f"horizon must be an int >= 0, got {horizon!r}")
    g = torch.Generator().manual_seed(seed)
    data = collect_visible_transitions(model, pixels, actions, num_particles=num_particles, generator=g,
                                       progress=progress)
    P = data.batch_size[0]
    perm = torch.randperm(P, generator=g)
    n_val = int(holdout * P)
    val, fit = data[perm[:n_val]], data[perm[n_val:]]
    check = val if n_val > 0 else fit
    report = {"transitions": P, "iterations": iterations}
    ol = None
    if horizon > 0:
        if model.background is not None:
            raise NotImplementedError("the open-loop refit does not roll a background state (a model with background=True)")
        runs = collect_file_runs(model, pixels, actions, generator=g, progress=progress)
        anchors = open_loop_anchors(runs)
        if len(anchors) == 0:
            raise ValueError("no anchors for the open-loop refit: no file is visible on two steps running")
        order = torch.randperm(len(anchors), generator=g)
        n_ol = int(holdout * len(anchors))
        ol_val, ol_fit = anchors[order[:n_ol]], anchors[order[n_ol:]]
        ol_check = (ol_val if n_ol > 0 else ol_fit)[:4 * horizon_batch]
        ol = (runs, ol_fit, ol_check)
        report["anchors"] = len(anchors)

    def open_loop(batch, gen):
        model.eval()  # the filter's inference path (eval-mode stages), with gradients
        return open_loop_nll(model, ol[0], batch, horizon, samples=horizon_samples, actions=actions,
                             generator=gen, score=horizon_score, outlier=horizon_outlier,
                             through_rollout=horizon_through_rollout, rollout_noise=horizon_rollout_noise,
                             branch=horizon_branch, kernel=horizon_kernel)

    with torch.no_grad():
        report["before"] = prior_nll(model, check).item()
        if ol is not None:
            report["open_loop_before"] = open_loop(ol[2], torch.Generator().manual_seed(seed)).item()
    optimizer = torch.optim.Adam(model.prior.parameters(), lr=lr)
    was_training = model.training
    model.train()
    try:
        for _ in tqdm(range(iterations), desc="refit: prior", disable=not progress, unit="it"):
            idx = torch.randint(fit.batch_size[0], (min(batch_size, fit.batch_size[0]),), generator=g)
            loss = prior_nll(model, fit[idx])
            if ol is not None:
                pick = torch.randint(len(ol[1]), (min(horizon_batch, len(ol[1])),), generator=g)
                loss = loss + horizon_weight * open_loop(ol[1][pick], g)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    finally:
        model.train(was_training)
    with torch.no_grad():
        report["after"] = prior_nll(model, check).item()
        if ol is not None:
            report["open_loop_after"] = open_loop(ol[2], torch.Generator().manual_seed(seed)).item()
            model.train(was_training)
    return report


# ------------------------------------------------------------------ the open-loop (multi-step) refit
@torch.no_grad()
def collect_file_runs(model: SWBWorldModel, pixels, actions=None, *, batch_episodes: int = 20,
                      generator: torch.Generator | None = None, progress: bool = True, motion=None) -> TensorDict:
    """Filter ``pixels [E, T, ...]`` with one particle (eval mode) and keep every step's files:
    a TensorDict ``[E, T, N]`` (the files after step t). One particle has no resampling, so each
    episode's files form one chain: a file's later states are its own (the open-loop refit's
    targets). ``actions [E, T]`` (a_{t-1} with x_t, as the filter reads them) are not stored.
    When ``motion`` (default: the model's motion prior) reads a context
    (:class:`~torchrl_swb.nn.dynamics.StepMotion` with ``context`` or ``what_dim`` > 0), the runs
    also hold ``MOTION_CONTEXT`` ``[E, T, N, F]`` (float16): its ``crop_context`` of the step (the
    rendered background around each file's position, the file's `what`), so that a model without
    the prior can filter the runs a new prior is fitted on."""
    from tqdm.auto import tqdm

    if not isinstance(pixels, torch.Tensor) or pixels.dim() < 5:
        raise ValueError(f"pixels must be a tensor [E, T, ...] of episodes, got {getattr(pixels, 'shape', pixels)!r}")
    motion = model.branch_motion if motion is None else motion
    with_context = motion is not None and motion.reads_context
    if with_context and motion.context and model.background is None:
        raise ValueError("a context-reading motion prior needs a model with the background module (background=True)")
    was_training = model.training
    model.eval()
    out = []
    E, T = pixels.shape[:2]
    try:
        for b0 in tqdm(range(0, E, batch_episodes), desc="refit: filter (K = 1)", disable=not progress, unit="batch"):
            px = pixels[b0:b0 + batch_episodes]
            belief = model.init_belief((px.shape[0],), 1)
            steps = []
            for t in range(T):
                a = None if actions is None else actions[b0:b0 + batch_episodes, t]
                belief, _ = model.filter_step(belief, px[:, t], a, generator=generator)
                files = belief[keys.FILES][:, 0]  # [E_b, N]
                if with_context:
                    image = model.background.render(belief[keys.BACKGROUND]) if motion.context else None  # [E_b, 1, C, H, W]
                    files = files.clone(False)
                    files[MOTION_CONTEXT] = motion.crop_context(image, belief[keys.FILES, keys.POSITION],
                                                                what=belief[keys.FILES, keys.WHAT])[:, 0].half()
                steps.append(files)
            out.append(torch.stack(steps, 1))  # [E_b, T, N]
    finally:
        model.train(was_training)
    return torch.cat(out)


def open_loop_anchors(runs: TensorDict) -> torch.Tensor:
    """``[A, 3]`` long rows (episode, t0, file) of :func:`collect_file_runs`' ``runs [E, T, N]``
    where the file is visible at t0 and at t0 + 1 with the same id (a run it can be rolled on from)."""
    vis, ids = runs[keys.VISIBLE], runs[keys.ID]
    ok = vis[:, :-1] & vis[:, 1:] & (ids[:, :-1] > 0) & (ids[:, 1:] == ids[:, :-1])  # [E, T-1, N]
    return ok.nonzero()


def _velocity_components(stats) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The prior's velocity as a mixture ``(logits [.., M], loc [.., M, 2], scale [.., M, 2])`` (M = 1 for a FileStats)."""
    mix = velocity_mixture(stats)
    if mix is not None:
        return mix
    loc, scale = stats.loc[..., 3:5].unsqueeze(-2), stats.scale[..., 3:5].unsqueeze(-2)
    return torch.zeros_like(loc[..., 0]), loc, scale


def open_loop_nll(model: SWBWorldModel, runs: TensorDict, anchors: torch.Tensor, horizon: int, *,
                  samples: int = 8, actions: torch.Tensor | None = None, generator: torch.Generator | None = None,
                  filter_config=None, score: str = "step", outlier: float = 0.0,
                  through_rollout: bool = True, rollout_noise: float = 1.0, branch: str = "prior",
                  kernel: float = 0.1) -> torch.Tensor:
    """Mean negative log predictive density (nats per scored step) of a file's later positions
    under the prior rolled open-loop from ``anchors`` (:func:`open_loop_anchors`) as the filter
    imagines a hidden file.

    From the file n visible at t0 (its state in ``runs``), ``samples`` S rollouts: for k = 1..
    ``horizon`` each computes the prior p(z_{t0+k} | s_{t0+k-1}) from its *imagined* state (the
    filter's own stages under ``filter_config``: the interaction, the prior head with its residuals
    and transforms, ``imagination_keeps_appearance``), draws z from it (the mixture component
    from π, as the filter does) with z^vis = 0, and moves on (position = previous + velocity,
    wrapped / clamped as the filter does; an RNN state fed the imagined inputs). So from k = 2 on
    the prior reads what a hidden file's prior reads: visible = 0, no glimpse. The other files of
    the particle are teacher-forced to their filtered states of t0 + k.

    Step k's position p*_{t0+k} (the file still visible in ``runs`` with the same id, its own step
    at most 0.5 per axis; the run ends at the first other step) is scored by the k-step predictive
    density, the mean over the S rollouts of the density the rollout's prior gives it:
    log (1/S) Σ_s p_s(v = p*_{t0+k} − p^s_{t0+k-1}) (the velocity that reaches it from the
    imagined position; the x difference the short way round with ``wrap_x``), the mixture's
    log Σ_m π_m N(v; μ_m, σ_m). A rollout that drifted pays for it at every later step; one on
    the wrong branch adds ~0 to the mean, so at a split the prior is asked to put weight on every
    branch the objects take. Gradients pass through the reparameterised draws, back through the
    rollout (the component choice passes none). At k = 1 this is the one-step density of the
    velocity.

    ``score="path"`` scores each anchor's whole run instead: log (1/S) Σ_s Π_k p_s(·) (an
    importance-weighted bound on the run's likelihood with the prior as proposal, divided by the
    number of scored steps), so a rollout that drifted or took the wrong branch at any step gets
    ~0 weight and its gradients with it (a per-step score lets the far rollouts ask for a broad
    prior).

    ``outlier`` ε in [0, 1): each target is scored by (1 − ε) p + ε u, u = 1 the uniform density on
    [-0.5, 0.5]² (the velocities a step may take): the filter's visible states hold a few per cent
    of jumps (a box on another object, a re-binding), which the prior should not have to cover
    with a broad component that a hidden file then samples.

    ``through_rollout=False`` detaches each imagined state: the rollout only generates the
    inputs a hidden file's prior meets, and each step's density is fitted at them (a
    "data as demonstrator"-style fit, Venkatraman et al. 2015, with the targets taken from the
    filter's visible states). With the per-step score the rollouts nearest a target carry its
    gradient (their share of the mean density), so the prior learns to predict the next position
    from imagined states that are still on the object's path.

    ``rollout_noise`` scales the draws' standard-normal noise (1: the filter's draws; 0: each
    rollout moves at its component's mean). ``branch="target"`` picks each draw's component by
    its responsibility for the step's target, r_m ∝ π_m N(need; μ_m, σ_m) (detached, an E-step),
    instead of from π ("prior", as the filter does).

    ``score="kernel"``: step k's target is scored by a kernel density of the rollouts' imagined
    positions instead of the prior's own density, log (1/S) Σ_s N(p*_{t0+k}; p^s_{t0+k}, τ² I)
    with τ = ``kernel`` (the soft form of the imagination hit rate: is some rollout near the
    object?). The prior's spread then earns nothing by itself: it pays where it scatters the
    rollouts off the object and gains where it covers branches the objects take. Its gradients
    reach the components' means and stds through the rollout (the weights get none: the
    component choice is discrete). Not in the paper (a multi-step, overshooting-style fit of the prior at hidden steps;
    docs/experiments/imagination.md).
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
    if not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples must be an int >= 1, got {samples!r}")
    if not 0.0 <= outlier < 1.0:
        raise ValueError(f"outlier must be in [0, 1), got {outlier!r}")
    robust = (lambda lp: torch.logaddexp(lp + math.log1p(-outlier), torch.full_like(lp, math.log(outlier)))) \
        if outlier > 0 else (lambda lp: lp)  # noqa: E731
    if branch not in ("prior", "target"):
        raise ValueError(f"branch must be 'prior' or 'target', got {branch!r}")
    if score not in ("step", "path", "kernel"):
        raise ValueError(f"score must be 'step', 'path' or 'kernel', got {score!r}")
    if score == "kernel" and not kernel > 0:
        raise ValueError(f"kernel must be > 0, got {kernel!r}")
    bf = model.belief_filter(filter_config)
    dyn, smp = bf.dynamics, bf.sample
    wrap = bf.filter_config.wrap_x
    S = samples
    A = anchors.shape[0]
    e_idx, t_idx, n_idx = anchors.repeat_interleave(S, 0).unbind(-1)  # [B = A S]
    T = runs.batch_size[1]
    files = runs[e_idx, t_idx].unsqueeze(1)  # [B, 1, N]
    B, _, N = files.batch_size
    me = torch.nn.functional.one_hot(n_idx, N).bool().unsqueeze(1)  # [B, 1, N]
    rows = torch.arange(B)
    id0 = runs[keys.ID][e_idx, t_idx, n_idx]
    next_id = files[keys.ID].amax(-1) + 1  # [B, 1]; no file is born here (z^vis = 0 or teacher-forced)
    valid = torch.ones(B, dtype=torch.bool)
    total = files[keys.POSITION].new_zeros(())
    path = files[keys.POSITION].new_zeros(B)  # score="path": each rollout's log-likelihood of its run
    count = 0
    for k in range(1, horizon + 1):
        t = t_idx + k
        tc = t.clamp(max=T - 1)
        target = runs[e_idx, tc]  # [B, N]
        valid = valid & (t <= T - 1) & target[keys.VISIBLE][rows, n_idx] & (target[keys.ID][rows, n_idx] == id0) \
            & (target[keys.VELOCITY][rows, n_idx].abs() <= MAX_STEP).all(-1)
        if not valid.any():
            break
        state, _ = model.file_vectors(files)
        a = None if actions is None else model._action(actions[e_idx, tc], (B,))
        prior = dyn.prior(dyn.embed(state, files, None, a), files)
        prior, _ = smp.priors(prior, files)
        logits, loc, scale = _velocity_components(prior)  # [B, 1, N, M], [B, 1, N, M, 2]
        need = target[keys.POSITION][rows, n_idx] - files[keys.POSITION][rows, 0, n_idx]  # [B, 2]
        if wrap:
            need = torch.cat((wrap_coordinate(need[..., :1]), need[..., 1:]), -1)
        lp = mixture_log_prob(need, logits[rows, 0, n_idx], loc[rows, 0, n_idx], scale[rows, 0, n_idx])  # [B]
        ok = valid.view(A, S)[:, 0]
        count += int(ok.sum())
        if score == "path":
            path = path + torch.where(valid, robust(lp), torch.zeros_like(lp))
        elif score == "kernel":
            pass  # scored after the draw, below
        else:
            lp = robust(torch.logsumexp(lp.view(A, S), -1) - math.log(S))  # [A]: the mean density over the rollouts
            total = total + torch.where(ok, lp, torch.zeros_like(lp)).sum()
        uniform = torch.ones(B, 1, N, dtype=need.dtype)  # z^vis = 0 for every drawn file
        eps = rollout_noise * torch.randn(prior.loc.shape, generator=generator, dtype=need.dtype)
        mix_u = None
        if velocity_mixture(prior) is not None:
            mix_u = torch.rand(B, 1, N, generator=generator, dtype=need.dtype)
            if branch == "target":  # the component's responsibility for the target (from π where none)
                with torch.no_grad():
                    lg, mu, sd = logits[rows, 0, n_idx], loc[rows, 0, n_idx], scale[rows, 0, n_idx]
                    comp = lg.log_softmax(-1) + torch.distributions.Normal(mu, sd).log_prob(need.unsqueeze(-2)).sum(-1)
                    comp = torch.where(valid.unsqueeze(-1), comp, lg.log_softmax(-1))
                    c = torch.multinomial(comp.softmax(-1), 1, generator=generator).squeeze(-1)  # [B]
                    cdf = lg.softmax(-1).cumsum(-1)
                    hi = cdf.gather(-1, c.unsqueeze(-1)).squeeze(-1)
                    lo_ = torch.where(c > 0, cdf.gather(-1, (c - 1).clamp(min=0).unsqueeze(-1)).squeeze(-1),
                                      torch.zeros_like(hi))
                    mix_u = torch.where(me, ((lo_ + hi) / 2)[:, None, None], mix_u)
        s = smp.draw(prior, None, files[keys.POSITION], eps=eps, uniform=uniform, mix_uniform=mix_u)
        new, next_id = smp.commit(files, s, next_id)
        if score == "kernel":  # the target against the rollouts' imagined positions
            off = target[keys.POSITION][rows, n_idx] - new[keys.POSITION][rows, 0, n_idx]  # [B, 2]
            if wrap:
                off = torch.cat((wrap_coordinate(off[..., :1]), off[..., 1:]), -1)
            lk = -0.5 * (off / kernel).pow(2).sum(-1) - math.log(2 * math.pi * kernel**2)
            lk = robust(torch.logsumexp(lk.view(A, S), -1) - math.log(S))
            total = total + torch.where(ok, lk, torch.zeros_like(lk)).sum()
        forced = target.unsqueeze(1)  # [B, 1, N]
        files = TensorDict({key: torch.where(me.reshape(me.shape + (1,) * (new[key].dim() - 3)), new[key], forced[key])
                            for key in new.keys()}, batch_size=new.batch_size)
        if not through_rollout:
            files = files.detach()
    if score == "path":
        total = (torch.logsumexp(path.view(A, S), -1) - math.log(S)).sum()
    if count == 0:
        return total
    return -total / count


# --------------------------------------------------------------------------------------------
# the appearance clock (SWBConfig.appearance_clock_dim > 0; not in the paper)
# --------------------------------------------------------------------------------------------
def _fit_submodule(model, module, batch_loss, val_loss, *, iterations: int, lr: float, desc: str,
                   progress: bool) -> dict:
    """Adam on ``batch_loss()`` for ``module``'s parameters alone (the rest of ``model`` frozen, its
    flags restored after), a cosine decay of ``lr``, gradients clipped at 5; ``{"before",
    "after"}``: ``val_loss()`` around the fit."""
    from tqdm.auto import tqdm

    was = [p.requires_grad for p in model.parameters()]
    for p in model.parameters():
        p.requires_grad_(False)
    for p in module.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(module.parameters(), lr=lr)
    out = {}
    try:
        with torch.no_grad():
            out["before"] = val_loss().item()
        for it in tqdm(range(iterations), desc=desc, disable=not progress):
            for group in opt.param_groups:
                group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * it / max(iterations, 1)))
            loss = batch_loss()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(module.parameters(), 5.0)
            opt.step()
        with torch.no_grad():
            out["after"] = val_loss().item()
    finally:
        for p, r in zip(model.parameters(), was):
            p.requires_grad_(r)
    return out


def _check_fit_sizes(iterations, window, min_window: int, batch_size, holdout) -> None:
    """The argument checks the clock's and the motion prior's fits share."""
    for name, v, lo in (("iterations", iterations, 0), ("window", window, min_window), ("batch_size", batch_size, 1)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
    if not 0 <= holdout < 1:
        raise ValueError(f"holdout must be in [0, 1), got {holdout!r}")


def _fit_runs(model, pixels, actions, runs, holdout: float, g: torch.Generator, progress: bool):
    """``(runs, E, n_val)``: the given runs, or the one-particle runs of ``pixels``, with the size of
    the held-out tail (the last ``holdout`` share of the episodes)."""
    if runs is None:
        runs = collect_file_runs(model, pixels, actions, generator=g, progress=progress)
    E = runs.batch_size[0]
    return runs, E, int(holdout * E)


def with_appearance_clock(model: SWBWorldModel, hidden_dim: int = 64) -> SWBWorldModel:
    """A copy of ``model`` with an (untrained) appearance clock of state size ``hidden_dim``: the
    config's ``appearance_clock_dim`` set, every other weight and the filter config copied. A model
    that already has a clock of that size is returned as a copy with its clock."""
    if not isinstance(hidden_dim, int) or isinstance(hidden_dim, bool) or hidden_dim < 1:
        raise ValueError(f"hidden_dim must be a positive int, got {hidden_dim!r}")
    new = SWBWorldModel(model.config.replace(appearance_clock_dim=hidden_dim), model.filter_config)
    weights = {k: v for k, v in model.state_dict().items()
               if not k.startswith("appearance_clock.") or model.config.appearance_clock_dim == hidden_dim}
    missing, unexpected = new.load_state_dict(weights, strict=False)
    if unexpected or any(not k.startswith("appearance_clock.") for k in missing):
        raise RuntimeError(f"with_appearance_clock: weights do not fit ({missing}, {unexpected})")
    return new.to(model._device())


def _clock_windows(runs: TensorDict, length: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """From :func:`collect_file_runs`' ``runs [E, T, N]``: every file's life from its birth, cut at
    ``length`` steps: ``what [W, L, Dw]``, ``visible [W, L]`` and ``alive [W, L]`` (the same id as
    at the birth; False after the life ends), one row per birth whose life lasts >= 2 steps."""
    ids, vis, what = runs[keys.ID], runs[keys.VISIBLE], runs[keys.WHAT]
    E, T, N = ids.shape
    born = (ids > 0) & torch.cat((torch.ones_like(ids[:, :1], dtype=torch.bool), ids[:, 1:] != ids[:, :-1]), 1)
    e, t, n = born.nonzero().unbind(-1)
    L = min(length, T)
    steps = t[:, None] + torch.arange(L)  # [W, L]
    inside = steps < T
    s = steps.clamp_max(T - 1)
    alive = inside & (ids[e[:, None], s, n[:, None]] == ids[e, t, n][:, None])
    alive = alive & alive.long().cumprod(1).bool()  # the first life only
    keep = alive.sum(1) >= 2
    return (what[e[:, None], s, n[:, None]][keep], vis[e[:, None], s, n[:, None]][keep] & alive[keep], alive[keep])


def clock_nll(clock, what: torch.Tensor, visible: torch.Tensor, alive: torch.Tensor, hide_from: torch.Tensor,
              hide_to: torch.Tensor) -> torch.Tensor:
    """Mean nll (nats per `what` value) of an appearance clock on windows ``what [W, L, Dw]`` as the
    filter runs it: the input at step t is the filter's `what` where the file is visible and
    t is outside the span ``[hide_from, hide_to)`` (``[W]`` steps), else the clock's own prediction
    with visible 0 (a hidden file). Scored: the prediction of every step t + 1 at which the file is
    visible and alive (inside the span too: the filter saw it there, the clock did not)."""
    W, L, D = what.shape
    t_idx = torch.arange(L, device=what.device)
    masked = (t_idx >= hide_from[:, None]) & (t_idx < hide_to[:, None])  # [W, L]
    seen = visible & ~masked
    state = what.new_zeros(W, clock.hidden_dim)
    prev = what[:, 0]
    total, count = what.new_zeros(()), what.new_zeros(())
    for t in range(L - 1):
        x = torch.where(seen[:, t, None], what[:, t], prev)
        state = clock.update(x, seen[:, t], state)
        loc, scale = clock.stats(state, x)
        m = (visible[:, t + 1] & alive[:, t + 1]).to(x.dtype)
        nll = -normal_log_prob(what[:, t + 1], loc, scale).sum(-1)
        total, count = total + (nll * m).sum(), count + m.sum()
        prev = loc
    return total / count.clamp_min(1.0) / D


def fit_appearance_clock(model: SWBWorldModel, pixels, actions=None, *, iterations: int = 4000, window: int = 50,
                         batch_size: int = 128, lr: float = 1e-3, holdout: float = 0.1, seed: int = 0,
                         runs: TensorDict | None = None, progress: bool = True) -> dict:
    """Fit ``model.appearance_clock`` (in place; everything else frozen) to the filter's `what` sequences.

    The training episodes ``pixels [E, T, ...]`` are filtered with one particle
    (:func:`collect_file_runs`; or pass ``runs``), each file's life from its birth is a window of up
    to ``window`` steps, and the clock is run over it exactly as the filter runs it
    (:func:`clock_nll`): teacher-forced on visible steps, open-loop over the steps the file is
    hidden and over one random span ``[a, b)`` per window (a in [1, L − 1), b in (a, L]) that
    plays a hidden phase while the targets are still seen. Adam with a cosine decay of ``lr``; the
    last ``holdout`` share of the windows (whole episodes) measures ``before`` / ``after``.

    Returns:
        ``{"windows", "iterations", "before", "after", "seconds"}`` (held-out nats per `what` value).

    Raises:
        ValueError: without a clock (:func:`with_appearance_clock`), for ``iterations`` < 0,
            ``window`` < 2, ``batch_size`` < 1 or ``holdout`` outside [0, 1).
    """
    import time

    clock = model.appearance_clock
    if clock is None:
        raise ValueError("model has no appearance clock (SWBConfig.appearance_clock_dim = 0): "
                         "make one with with_appearance_clock(model)")
    _check_fit_sizes(iterations, window, 2, batch_size, holdout)
    t0 = time.time()
    g = torch.Generator().manual_seed(seed)
    runs, E, n_val = _fit_runs(model, pixels, actions, runs, holdout, g, progress)
    fit_w = _clock_windows(runs[: E - n_val], window)
    val_w = _clock_windows(runs[E - n_val:], window) if n_val else fit_w
    if len(fit_w[0]) == 0:
        raise ValueError("no file lives two steps in the episodes: nothing to fit the clock on")
    dev = model._device()
    fit_w, val_w = tuple(x.to(dev) for x in fit_w), tuple(x.to(dev) for x in val_w)
    L = fit_w[0].shape[1]

    def spans(n, gen):
        a = 1 + (torch.rand(n, generator=gen) * (L - 2)).long()
        b = a + 1 + (torch.rand(n, generator=gen) * (L - a).to(torch.float32)).long()
        return a.to(dev), b.to(dev)

    gv = torch.Generator().manual_seed(seed + 1)
    val_spans = spans(len(val_w[0]), gv)

    def batch_loss():
        i = torch.randint(len(fit_w[0]), (batch_size,), generator=g).to(dev)
        return clock_nll(clock, *(x[i] for x in fit_w), *spans(batch_size, g))

    report = {"windows": len(fit_w[0]), "iterations": iterations}
    report.update(_fit_submodule(model, clock, batch_loss, lambda: clock_nll(clock, *val_w, *val_spans),
                                 iterations=iterations, lr=lr, desc="appearance clock", progress=progress))
    report["seconds"] = round(time.time() - t0, 1)
    return report


# ------------------------------------------------------------------ the branch motion prior
def with_branch_motion(model: SWBWorldModel, branches: int = 4, hidden_dim: int = 64, *, kind: str = "phase",
                       context: int = 0, context_size: float = 0.5, what: bool = False) -> SWBWorldModel:
    """A copy of ``model`` with an (untrained) motion prior of ``branches`` B and state size
    ``hidden_dim``: the config's ``branch_motion`` / ``branch_motion_dim`` / ``branch_motion_kind``
    / ``branch_motion_context`` / ``branch_motion_context_size`` set (``kind="step"``:
    :class:`~torchrl_swb.nn.dynamics.StepMotion`, B mixture components, reading a ``context`` ×
    ``context`` crop of the background, and with ``what`` the file's `what`:
    ``branch_motion_what``), every other weight and the filter config copied. A model with a prior
    of those settings keeps its weights."""
    for name, v in (("branches", branches), ("hidden_dim", hidden_dim)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    c = model.config
    settings = dict(branch_motion=branches, branch_motion_dim=hidden_dim, branch_motion_kind=kind,
                    branch_motion_context=context, branch_motion_context_size=float(context_size),
                    branch_motion_what=bool(what))
    same = all(getattr(c, k) == v for k, v in settings.items())
    new = SWBWorldModel(c.replace(**settings), model.filter_config)
    weights = {k: v for k, v in model.state_dict().items() if not k.startswith("branch_motion.") or same}
    missing, unexpected = new.load_state_dict(weights, strict=False)
    if unexpected or any(not k.startswith("branch_motion.") for k in missing):
        raise RuntimeError(f"with_branch_motion: weights do not fit ({missing}, {unexpected})")
    return new.to(model._device())


def motion_windows(runs: TensorDict, length: int, *, bridge: int = 3, wrap_x: bool = False) -> tuple[torch.Tensor, ...]:
    """From :func:`collect_file_runs`' ``runs [E, T, N]``: every stretch over which a file is seen
    with one id, cut at ``length`` steps: ``position [W, L, 2]`` and ``alive [W, L]`` (contiguous
    from the start), one row per stretch of >= 3 steps. Gaps of at most ``bridge`` steps inside a
    stretch (the one-particle filter often loses a visible sprite for a step or two) are filled by
    linear interpolation between the positions around them (x the shortest way with ``wrap_x``)
    and count as seen; a longer gap ends the stretch. Runs with ``MOTION_CONTEXT`` also give the
    context of every window step ``[W, L, F]`` (float32; a filled gap takes the step before it)."""
    ids, vis, pos = runs[keys.ID].cpu(), runs[keys.VISIBLE].cpu(), runs[keys.POSITION].cpu()
    ctx = runs[MOTION_CONTEXT].cpu() if MOTION_CONTEXT in runs.keys() else None
    E, T, N = ids.shape
    L = min(length, T)
    out_p, out_a, out_c = [], [], ([] if ctx is not None else None)
    seen = (vis & (ids > 0)).tolist()
    idl = ids.tolist()
    for e in range(E):
        for n in range(N):
            stretch: list[int] = []
            for t in range(T):
                if not seen[e][t][n]:
                    continue
                if stretch and idl[e][t][n] == idl[e][stretch[-1]][n] and t - stretch[-1] - 1 <= bridge:
                    stretch.append(t)
                    continue
                if stretch:
                    _add_stretch(pos[e, :, n], stretch, L, wrap_x, out_p, out_a,
                                 None if ctx is None else ctx[e, :, n], out_c)
                stretch = [t]
            if stretch:
                _add_stretch(pos[e, :, n], stretch, L, wrap_x, out_p, out_a, None if ctx is None else ctx[e, :, n], out_c)
    if not out_p:
        empty = (pos.new_zeros(0, L, 2), torch.zeros(0, L, dtype=torch.bool))
        return empty if ctx is None else empty + (pos.new_zeros(0, L, ctx.shape[-1]),)
    out = (torch.stack(out_p), torch.stack(out_a))
    return out if ctx is None else out + (torch.stack(out_c),)


def _add_stretch(track: torch.Tensor, stretch: list, L: int, wrap_x: bool, out_p: list, out_a: list,
                 context: torch.Tensor | None = None, out_c: list | None = None) -> None:
    """One window from the seen steps ``stretch`` of ``track [T, 2]``: gaps interpolated, cut at L
    (``context [T, F]``: a gap step takes the seen step's before it)."""
    t0 = stretch[0]
    steps = [t for t in stretch if t - t0 < L]
    n = steps[-1] - t0 + 1
    if n < 3:
        return
    if context is not None:
        c = context.new_zeros(L, context.shape[-1], dtype=torch.float32)
        for a, b in zip(steps, steps[1:] + [steps[-1] + 1]):
            c[a - t0: b - t0] = context[a].float()
        out_c.append(c)
    p = track.new_zeros(L, 2)
    for a, b in zip(steps, steps[1:] + [None]):
        p[a - t0] = track[a]
        if b is not None and b > a + 1:
            d = track[b] - track[a]
            if wrap_x:
                d = torch.cat((wrap_coordinate(d[:1]), d[1:]))
            for k in range(1, b - a):
                q = track[a] + d * (k / (b - a))
                p[a - t0 + k] = torch.cat((wrap_coordinate(q[:1]), q[1:])) if wrap_x else q
    alive = torch.zeros(L, dtype=torch.bool)
    alive[:n] = True
    out_p.append(p)
    out_a.append(alive)


def motion_nll(motion, position: torch.Tensor, alive: torch.Tensor, hide_at: torch.Tensor, *,
               wrap_x: bool = False, outlier: float = 0.0, context: torch.Tensor | None = None) -> torch.Tensor:
    """Mean nll (nats per scored coordinate) of a branch motion prior on windows ``position
    [W, L, 2]`` / ``alive [W, L]`` played as the filter runs it: the file is seen up to step
    ``hide_at [W]`` (exclusive), hidden from it on (its position there is the target, as the
    file prior's draw stands near it), and every later alive step is a target the prior does
    not see. The states are updated by ``motion.update`` itself, whose log weights after the span
    are log π_b + Σ_k log N(y_k; μ^b_k, σ^b_k); the window's likelihood is their logsumexp over
    the branches (exact, no sampling). A :class:`~torchrl_swb.nn.dynamics.StepMotion` is scored
    the same way, teacher-forced (its state reads the window's positions and ``context [W, L, F]``),
    its first hidden step scored too (it draws that step)."""
    W, L, _ = position.shape
    state = position.new_zeros(W, *motion.state_shape)
    first = getattr(motion, "predicts_first_hidden_step", False)  # the vanishing step is the prior's too
    was_vis = torch.zeros(W, dtype=torch.bool, device=position.device)
    was_hid = torch.zeros_like(was_vis)
    on = torch.ones_like(was_vis)
    scored = position.new_zeros(())
    for t in range(L):
        live = alive[:, t]
        vis = hide_at > t
        new = motion.update(position[:, t], vis, state, was_visible=was_vis, was_hidden=was_hid, active=on,
                            wrap_x=wrap_x, outlier=outlier, context=None if context is None else context[:, t])
        state = torch.where(live[:, None, None], new, state)
        scored = scored + (live & ((hide_at <= t) if first else (hide_at < t))).sum()
        was_vis, was_hid = torch.where(live, vis, was_vis), torch.where(live, ~vis, was_hid)
    return -torch.logsumexp(state[..., -1], -1).sum() / (2 * scored.clamp_min(1))


def fit_branch_motion(model: SWBWorldModel, pixels, actions=None, *, iterations: int = 3000, window: int = 30,
                      bridge: int = 3, outlier: float = 0.05, batch_size: int = 128, lr: float = 1e-3, holdout: float = 0.1, seed: int = 0,
                      runs: TensorDict | None = None, progress: bool = True) -> dict:
    """Fit ``model.branch_motion`` (in place; everything else frozen) to the filter's positions.

    The training episodes ``pixels [E, T, ...]`` are filtered with one particle
    (:func:`collect_file_runs`; or pass ``runs``); every visible run of a file is a window of up
    to ``window`` steps (:func:`motion_windows`, gaps of <= ``bridge`` steps filled), and each window plays a hidden phase from a
    random step ``a`` in [1, len − 2] to its end while the targets are still seen
    (:func:`motion_nll`; the filter's exact use, the branches summed out; ``outlier`` ε > 0 scores
    each step under (1 − ε) N + ε / 4, so that the filter's rare jumps do not widen σ). Adam with a cosine decay
    of ``lr``; the last ``holdout`` share of the episodes measures ``before`` / ``after`` (nats per
    coordinate, fixed spans).

    Returns:
        ``{"windows", "iterations", "before", "after", "seconds"}``.

    Raises:
        ValueError: without a branch motion prior (:func:`with_branch_motion`), for ``iterations``
            < 0, ``window`` < 3, ``batch_size`` < 1 or ``holdout`` outside [0, 1).
    """
    import time

    motion = model.branch_motion
    if motion is None:
        raise ValueError("model has no branch motion prior (SWBConfig.branch_motion = 0): "
                         "make one with with_branch_motion(model)")
    _check_fit_sizes(iterations, window, 3, batch_size, holdout)
    t0 = time.time()
    g = torch.Generator().manual_seed(seed)
    runs, E, n_val = _fit_runs(model, pixels, actions, runs, holdout, g, progress)
    wrap = model.filter_config.wrap_x
    fit_w = motion_windows(runs[: E - n_val], window, bridge=bridge, wrap_x=wrap)
    val_w = motion_windows(runs[E - n_val:], window, bridge=bridge, wrap_x=wrap) if n_val else fit_w
    if len(fit_w[0]) == 0:
        raise ValueError("no file is seen for three steps in a row in the episodes: nothing to fit the motion on")
    dev = model._device()
    fit_w, val_w = tuple(x.to(dev) for x in fit_w), tuple(x.to(dev) for x in val_w)

    def spans(alive, gen):  # a in [1, len - 2]
        length = alive.sum(1).cpu()
        return (1 + (torch.rand(len(length), generator=gen) * (length - 2).to(torch.float32)).long()).to(dev)

    def nll(w, hide_at):
        return motion_nll(motion, w[0], w[1], hide_at, wrap_x=wrap, outlier=outlier,
                          context=w[2] if len(w) > 2 else None)

    val_spans = spans(val_w[1], torch.Generator().manual_seed(seed + 1))

    def batch_loss():
        i = torch.randint(len(fit_w[0]), (batch_size,), generator=g).to(dev)
        batch = tuple(x[i] for x in fit_w)
        return nll(batch, spans(batch[1], g))

    report = {"windows": len(fit_w[0]), "iterations": iterations}
    report.update(_fit_submodule(model, motion, batch_loss, lambda: nll(val_w, val_spans),
                                 iterations=iterations, lr=lr, desc="branch motion", progress=progress))
    report["seconds"] = round(time.time() - t0, 1)
    return report
