"""One SWB filter step as the paper's chain of stages (§4.2; appendix "SPACE-based Implementation").

:class:`BeliefFilter` runs, batched over ``[*B, K, N]`` with no loop over K, N or M:

1. :class:`Resample`: the particles by their weights (soft resampling with α, appendix
   "Soft-Resampling"; ``FilterConfig.hidden_lineage="own"`` keeps hidden files' own trajectories);
2. :class:`SlotStage`: encode x_t once per env: G x G cells, the top-M become slots, null slot row 0;
3. :class:`MatchStage`: every file to a slot (Algorithm 1): logits [*B, K, N, M+1], the
   proposal's optional terms, m ~ Categorical, log q(m), uniform prior log p(m) = -log(M+1);
4. :class:`GlimpseStage`: proposal box from (file, u_m), a spatial-transformer crop, its encoding;
5. :class:`BackgroundStage` (when on): z^bg, its image and a context crop per file;
6. :class:`DynamicsStage`: the file interaction (GNN), prior and posterior heads (as residuals,
   see :mod:`torchrl_swb.model`), the imagination settings;
7. :class:`SampleStage`: z^vis ~ posterior; z^obj ~ posterior where visible, prior where not
   (imagination); position = previous position + velocity; ids, permanence / deletion rules, RNN;
8. :class:`RenderWeighStage`: render every particle, log p(x_t | s_t) with the fixed σ, the
   log-weight increment log p(x|s) + Σ_n [w^file + w^match] (+ background), and with
   ``visibility_signal="flip"`` (training) each visibility's flip learning signal.

Every stage fixes its behaviour when it is built, from the model's :class:`~torchrl_swb.config.SWBConfig`
and a :class:`~torchrl_swb.config.FilterConfig`; it holds no weights of its own (it calls the
model's modules), so a model runs under several filter settings at once.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from . import keys
from .belief import gather_particles, keep_hidden_lineage, normalize_log_weights, soft_resample
from .config import FilterConfig
from .nn.dynamics import (
    FileStats,
    MixtureFileStats,
    assign_ids,
    capacity_full,
    delete_invisible,
    file_features,
    free_longest_invisible,
    sample_files,
    update_invisible_steps,
    velocity_mixture,
    with_mixture_moments,
    wrap_coordinate,
)
from .nn.encoder import GridCells, Slots, select_top_m
from .nn.matching import gather_slots

if TYPE_CHECKING:
    from .model import SWBWorldModel

NEXT_ID = keys.NEXT_ID

__all__ = ["BeliefFilter", "StepOutput", "Resample", "SlotStage", "MatchStage", "GlimpseStage", "BackgroundStage",
           "DynamicsStage", "SampleStage", "RenderWeighStage", "shape_match_logits", "exclusive_matches",
           "logsumexp_without_each", "logit"]


class StepOutput(NamedTuple):
    """What one filter step reports besides the new belief (all ``[*B, K]`` unless said).

    ``log_increment``: the log-weight increment; ``log_weights_prev``: the (soft-resampled)
    weights it was added to; ``elbo_term`` ``[*B]``: log Σ_k w_{t-1}^k exp(increment);
    ``log_q_discrete``: Σ_n log q(m) + log q(z^vis) (REINFORCE); ``ancestors``: resampling
    indices; ``log_likelihood``: log p(x_t | s_t); ``rendered``: ``[*B, K, 3, H, W]`` means
    (``filter_step(..., render=True)``; ``None`` otherwise);
    the named terms of the increment (§4.2.2): ``log_ratio_obj``, ``log_ratio_vis``,
    ``log_ratio_match`` ``[*B, K, N]`` (w^file = obj + vis, w^match) and ``log_ratio_background``.
    ``increment = log_likelihood + Σ_n (obj + vis + match) + background``;
    ``log_q_discrete_files`` ``[*B, K, N]``: log q(m) + log q(z^vis) of each file, also apart as
    ``log_q_match_files`` and ``log_q_vis_files``; ``vis_signal`` ``[*B, K, N]``: the flip learning
    signal of each visibility (``visibility_signal="flip"`` with gradients on), else ``None``.
    """

    log_increment: torch.Tensor
    log_weights_prev: torch.Tensor
    elbo_term: torch.Tensor
    log_q_discrete: torch.Tensor
    ancestors: torch.Tensor
    log_likelihood: torch.Tensor
    rendered: torch.Tensor | None
    log_ratio_obj: torch.Tensor
    log_ratio_vis: torch.Tensor
    log_ratio_match: torch.Tensor
    log_ratio_background: torch.Tensor
    log_q_discrete_files: torch.Tensor
    log_q_match_files: torch.Tensor | None = None
    log_q_vis_files: torch.Tensor | None = None
    vis_signal: torch.Tensor | None = None


# --------------------------------------------------------------------------------- small helpers
def logit(p: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """log(p / (1 − p)) with p clamped to [eps, 1 − eps]."""
    p = p.clamp(eps, 1 - eps)
    return p.log() - (-p).log1p()


def hidden_files(files: TensorDict) -> torch.Tensor:
    """Files that are active and not visible, ``[*B, K, N]`` bool."""
    return ~files[keys.VISIBLE] & (files[keys.ID] > 0)


def logsumexp_without_each(v: torch.Tensor) -> torch.Tensor:
    """``out[..., k] = log Σ_{j≠k} exp(v[..., j])`` exactly (-inf for K = 1), ``[*B, K]``.

    By masking the diagonal of a ``[*B, K, K]`` copy: log(e^{lse} − e^{v_k}) loses everything
    below ~16 nats when one particle holds nearly all the weight (the usual case with pixel
    likelihoods of thousands of nats) and would cap the dominant particle's signal there.

    Example:
        >>> v = torch.tensor([0.0, 0.0, 0.0])
        >>> torch.allclose(logsumexp_without_each(v), torch.full((3,), math.log(2)))
        True
    """
    K = v.shape[-1]
    eye = torch.eye(K, dtype=torch.bool, device=v.device)
    return torch.logsumexp(v.unsqueeze(-2).expand(*v.shape, K).masked_fill(eye, float("-inf")), -1)


def shape_match_logits(logits: torch.Tensor, term: torch.Tensor) -> torch.Tensor:
    """The match proposal with an additive term, as normalised log-probabilities ``[..., M + 1]``:
    log softmax(logits + term). Any proposal keeps the SMC exact, since the weight holds
    p(m) / q(m) of the q used here.

    Example:
        >>> logits, term = torch.zeros(3), torch.tensor([0.0, 0.0, -float("inf")])
        >>> shape_match_logits(logits, term).exp()
        tensor([0.5000, 0.5000, 0.0000])
    """
    return (logits + term).log_softmax(-1)


def exclusive_matches(m: torch.Tensor, logits: torch.Tensor, priority: torch.Tensor | None = None) -> torch.Tensor:
    """One file per slot: where several files drew the same non-null slot, the file whose logit
    for it is highest keeps it (ties: the lower index) and the others get the null slot 0.

    Not in the paper (``SWBConfig.match_exclusive``). It is a deterministic function g of the
    draw m ~ q, so the model's latent stays m: the weight keeps p(m) / q(m) of the draw and
    REINFORCE keeps ∇ log q(m), both still exact for E_q[f(g(m))]; the files are updated from
    g(m). Two files on one object (the same slot) then cannot both be visible when the null slot
    makes a file invisible (``null_slot_invisible``).

    Args:
        m: drawn slots ``[*B, N]`` (long, 0 = null).
        logits: the matcher's logits ``[*B, N, M + 1]``.
        priority: optional ``[*B, N]`` ints: a file of higher priority beats one of lower
            priority whatever their logits (``FilterConfig.match_carried_first``); ``None``: logits only.

    Example:
        >>> m = torch.tensor([2, 2, 0, 2, 1])
        >>> logits = torch.tensor([[0, 0, 1.0], [0, 0, 3.0], [0, 0, 9.0], [0, 0, 3.0], [0, 5.0, 0]])
        >>> exclusive_matches(m, logits).tolist()        # file 1 wins slot 2 (ties with file 3)
        [0, 2, 0, 0, 1]
    """
    score = logits.gather(-1, m.unsqueeze(-1)).squeeze(-1)  # [*B, N]: each file's logit for its slot
    if priority is not None:  # lexicographic (priority, logit): a priority step outweighs any logit gap
        finite = torch.where(torch.isfinite(score), score, torch.zeros_like(score))
        span = (finite.max() - finite.min()).abs() + 1.0
        score = score + priority.to(score.dtype) * span
    N = m.shape[-1]
    idx = torch.arange(N, device=m.device)
    same = (m.unsqueeze(-1) == m.unsqueeze(-2)) & (m > 0).unsqueeze(-1)  # [*B, N (n), N (j)]
    si, sj = score.unsqueeze(-1), score.unsqueeze(-2)
    beaten = same & ((sj > si) | ((sj == si) & (idx.view(1, N) < idx.view(N, 1))))
    return m.masked_fill(beaten.any(-1), 0)


def carried_velocity(files: TensorDict) -> torch.Tensor:
    """The velocity a file is predicted to move on at: its running mean over its last visible run
    when the belief keeps one (``FilterConfig.velocity_smoothing`` > 0) and it has one, else its
    last velocity. ``[*B, K, N, 2]``."""
    if keys.VELOCITY_SMOOTH not in files.keys():
        return files[keys.VELOCITY]
    m = files[keys.VELOCITY_SMOOTH]
    w = m[..., 2:]
    return torch.where(w > 0, m[..., :2] / w.clamp(min=1e-8), files[keys.VELOCITY])


def _per_axis(like: torch.Tensor, pair: tuple[float, float]) -> torch.Tensor:
    """An (x, y) pair as a tensor like ``like``."""
    return like.new_tensor(pair)


# ----------------------------------------------------------------------------------------- stages
class Resample:
    """Step 1: resample the particles by their weights; returns ``(ancestors, log_w, prev)``.

    With ``hidden_lineage="own"`` in eval mode, a file hidden in a particle and in its ancestor
    (same id) keeps its own particle's state: hidden objects keep K imagined trajectories.
    """

    def __init__(self, filter_config: FilterConfig):
        self.own_lineage = filter_config.hidden_lineage == "own"

    def __call__(self, belief: TensorDict, alpha: float, generator, training: bool):
        ancestors, log_w = soft_resample(belief[keys.LOG_WEIGHTS], alpha, generator)
        prev = gather_particles(belief.exclude(keys.LOG_WEIGHTS), ancestors)
        if self.own_lineage and not training:
            prev[keys.FILES] = keep_hidden_lineage(belief[keys.FILES], prev[keys.FILES])
        return ancestors, log_w, prev


class SlotStage:
    """Step 2: the grid cells and top-M slots of ``x [*B, 3, S, S]`` (shared by the K particles) and
    each slot's SPACE `what` ``[*B, M+1, Dw]`` (null row 0)."""

    def __init__(self, model: "SWBWorldModel"):
        self.encoder, c = model.encoder, model.config
        self.num_slots, self.nms_radius, self.what_dim = c.num_slots, c.slot_nms_radius, c.what_dim

    def encode(self, x: torch.Tensor) -> tuple[GridCells, Slots]:
        cells = self.encoder(x)
        return cells, select_top_m(cells, self.num_slots, self.nms_radius)

    def slot_what(self, cells: GridCells, slots: Slots) -> torch.Tensor:
        top = slots.cell_index[..., 1:, None].expand(*slots.cell_index.shape[:-1], self.num_slots, self.what_dim)
        return F.pad(cells.what_loc.gather(-2, top), (0, 0, 1, 0))


class MatchStage:
    """Step 3: file-slot matching (Algorithm 1) with the proposal terms the filter config asks for.

    Returns ``(m, logits, log_q_m, log_p_m)``: ``m [*B, K, N]`` the slots the files are updated
    from (after the exclusive rule, when the model has it), log q and log p of the *draw*.
    """

    def __init__(self, model: "SWBWorldModel", fc: FilterConfig):
        c = model.config
        if fc.match_carried_first and not c.match_exclusive:
            raise ValueError("FilterConfig.match_carried_first needs a model trained with SWBConfig.match_exclusive")
        self.matcher = model.matcher
        self.tau, self.tau_hidden = fc.match_distance_scale, fc.match_distance_scale_hidden
        self.bonus, self.radius = fc.match_unclaimed_bonus, fc.match_unclaimed_radius
        self.wrap_x = fc.wrap_x
        self.exclusive, self.carried_first = c.match_exclusive, fc.match_carried_first
        self.terms = []  # the proposal's additive terms, each (files, slots) -> [*B, K, N, M+1]
        if self.tau > 0 or self.tau_hidden[0] > 0:
            self.terms.append(self._distance_from_slots)
        if self.bonus > 0:
            self.terms.append(self.unclaimed_term)

    def __call__(self, files: TensorDict, fvec: torch.Tensor, slots: Slots, generator):
        logits = self.matcher(fvec, slots.u)  # [*B, K, N, M+1]
        if self.terms:
            logits = shape_match_logits(logits, sum(term(files, slots) for term in self.terms))
        m = torch.multinomial(logits.detach().softmax(-1).reshape(-1, logits.shape[-1]), 1, generator=generator)
        m = m.view(logits.shape[:-1])  # [*B, K, N]
        log_q_m = logits.log_softmax(-1).gather(-1, m.unsqueeze(-1)).squeeze(-1)  # [*B, K, N]
        log_p_m = torch.full_like(log_q_m, -math.log(logits.shape[-1]))  # uniform prior (paper §4.2.2)
        if self.exclusive:  # a deterministic function of the draw: log q(m) and log p(m) stay those of the draw
            m = exclusive_matches(m, logits.detach(), priority=self.priority(files) if self.carried_first else None)
        return m, logits, log_q_m, log_p_m

    @staticmethod
    def priority(files: TensorDict) -> torch.Tensor:
        """2 for a file visible at t − 1, 1 for a hidden one, 0 for an inactive one ``[*B, K, N]``."""
        active = files[keys.ID] > 0
        return active.long() + (active & files[keys.VISIBLE]).long()

    def slot_offsets(self, files: TensorDict, slot_box: torch.Tensor) -> torch.Tensor:
        """Each real slot's centre minus each file's predicted position (position + carried velocity;
        the short way round with ``wrap_x``), detached: ``[*B, K, N, M, 2]``."""
        pred = (files[keys.POSITION] + carried_velocity(files)).detach()  # [*B, K, N, 2]
        d = slot_box[..., 1:, :2].detach()[..., None, None, :, :] - pred.unsqueeze(-2)
        if self.wrap_x:
            d = torch.cat((wrap_coordinate(d[..., :1]), d[..., 1:]), -1)
        return d

    def _distance_from_slots(self, files: TensorDict, slots: Slots) -> torch.Tensor:
        return self.distance_term(files, slots.box)

    def distance_term(self, files: TensorDict, slot_box: torch.Tensor) -> torch.Tensor:
        """−d² / (2τ²) per (particle, file, slot) ``[*B, K, N, M+1]``: d from a file to each real
        slot's centre, measured from where the file is predicted to be (position + velocity, the
        smoothed one with ``velocity_smoothing``, so a file that just re-emerged is not thrown off
        by its jump; the shortest way round with ``wrap_x``). τ = ``match_distance_scale`` for a
        file visible at t − 1; (τ_x, τ_y) = ``match_distance_scale_hidden`` for a hidden one,
        −dx²/(2τ_x²) − dy²/(2τ_y²) (0: no term); the null slot and inactive files get 0. No
        gradient: it shapes the proposal only, and the weight's p(m) / q(m) accounts for it.

        With a velocity mixture prior the prediction is still each particle's own file (its
        imagined position, which carries the branch that particle drew, plus its carried velocity),
        not the mixture's mean: particles that took different branches look for the object in
        different places, and none between the branches where no object is."""
        d = self.slot_offsets(files, slot_box)  # [*B, K, N, M, 2]
        active = files[keys.ID] > 0
        zero = d.new_zeros(d.shape[:-1])  # [*B, K, N, M]
        out = zero
        for tau, which in (((self.tau, self.tau), files[keys.VISIBLE]), (self.tau_hidden, ~files[keys.VISIBLE])):
            if tau[0] > 0:
                scaled = d / _per_axis(d, tau)
                out = out + torch.where((which & active).unsqueeze(-1), -0.5 * (scaled**2).sum(-1), zero)
        return F.pad(out, (1, 0))

    def unclaimed_term(self, files: TensorDict, slots: Slots) -> torch.Tensor:
        """+b·presence_m on the real slots no visible file claims, for the files not visible at t − 1
        ``[*B, K, N, M+1]`` (b = ``match_unclaimed_bonus``). A slot is claimed in a particle when a
        file visible at t − 1 is predicted (position + velocity) within ``match_unclaimed_radius``
        of its centre. Visible files and the null slot get 0. No gradient: it shapes the proposal only."""
        visible = files[keys.VISIBLE] & (files[keys.ID] > 0)  # [*B, K, N]
        d = self.slot_offsets(files, slots.box)  # [*B, K, N, M, 2]
        claimed = ((d.norm(dim=-1) < self.radius) & visible.unsqueeze(-1)).any(-2)  # [*B, K, M]
        bonus = self.bonus * slots.presence[..., 1:].detach().unsqueeze(-2) * ~claimed  # [*B, K, M]
        term = torch.where(visible.unsqueeze(-1), 0.0, bonus.unsqueeze(-2))  # [*B, K, N, M]
        return F.pad(term, (1, 0))


class GlimpseStage:
    """Step 4: the proposal box of every file from (file, u_m) and the encoded glimpse at it (or,
    for the No-Glimpse ablation, the matched slot's features). Returns ``(box, obs)``."""

    def __init__(self, model: "SWBWorldModel", null_invisible: bool):
        self.proposal, self.glimpse_encoder = model.proposal, model.glimpse_encoder
        self.null_invisible = null_invisible

    def __call__(self, x: torch.Tensor, files: TensorDict, fvec: torch.Tensor, slots: Slots, m: torch.Tensor):
        prev_box = torch.cat((files[keys.POSITION], files[keys.SCALE]), -1)
        box = self.proposal(fvec, slots.box, m, file_box=prev_box)  # [*B, K, N, 4]
        if self.glimpse_encoder is None:
            return box, gather_slots(slots.u, m)  # [*B, K, N, Du]
        # with a null-matched file invisible, its posterior never enters the weight and its z^vis logit
        # is a constant, so neither gradient nor learning signal reaches it: its glimpse is not encoded
        rows = (m > 0) if self.null_invisible else None
        return box, self.glimpse_encoder.crop_and_encode(x, box, rows)  # [*B, K, N, Dg]


class BackgroundStage:
    """Step 5 (background module only): z^bg_t, its image and each file's context crop; ``None``
    without the module. ``x=None`` (generation) draws z^bg from the prior."""

    def __init__(self, model: "SWBWorldModel"):
        self.background = model.background

    def __call__(self, z_prev, files: TensorDict, x: torch.Tensor | None, generator):
        if self.background is None:
            return None
        enc = None if x is None else self.background.encode(x)
        return self.background(z_prev, files[keys.POSITION], files[keys.SCALE], enc, generator=generator)


class DynamicsStage:
    """Step 6: the file interaction and the prior / posterior heads as residuals (see
    :mod:`torchrl_swb.model`), with the filter config's imagination of hidden files.

    :meth:`prior` gives p(z^obj_t, z^vis_t | s_{t-1}); :meth:`posterior` q(· | s_{t-1}, glimpse, box).
    With ``SWBConfig.prior_velocity_components`` M > 1 the prior is a
    :class:`~torchrl_swb.nn.dynamics.MixtureFileStats` whose every component gets the single
    Gaussian's velocity transforms (:meth:`mixture_residual`).
    """

    def __init__(self, model: "SWBWorldModel", fc: FilterConfig):
        c = model.config
        self.interaction, self.prior_head, self.posterior_head = model.interaction, model.prior, model.posterior
        self.what_dim, self.dynamics_dim = c.what_dim, c.dynamics_dim
        self.lo, self.hi = c.min_scale, c.max_scale
        self.velocity_max, self.velocity_max_std = c.prior_velocity_max, c.prior_velocity_max_std
        self.imagination_std = fc.imagination_velocity_std
        self.wrap_x = fc.wrap_x
        self.null_invisible = c.null_slot_invisible or fc.visibility_from_match
        self.matched_visible = fc.visibility_from_match

    def embed(self, state: torch.Tensor, files: TensorDict, bg, action) -> torch.Tensor:
        """The interaction's per-file embedding e ``[*B, K, N, D]`` the heads read."""
        return self.interaction(state, files[keys.HIDDEN], files[keys.ID] > 0,
                                bg_context=None if bg is None else bg.context, action=action)

    def prior(self, e: torch.Tensor, files: TensorDict) -> FileStats:
        return self.residual(self.prior_head(e), files, prior=True)

    def posterior(self, e: torch.Tensor, files: TensorDict, obs: torch.Tensor, box: torch.Tensor,
                  what: torch.Tensor, position_prev: torch.Tensor, m: torch.Tensor) -> FileStats:
        post = self.residual(self.posterior_head(e, torch.cat((obs, box), -1)), files, prior=False, box=box,
                             what=what, position_prev=position_prev)
        if self.null_invisible:  # a file matched to the null slot is not visible: q(z^vis = 1 | m = 0) = 0
            post = post._replace(vis_logits=post.vis_logits.masked_fill(m == 0, -1e4))
        if self.matched_visible:  # a file matched to a real slot is visible: q(z^vis = 1 | m > 0) = 1
            post = post._replace(vis_logits=post.vis_logits.masked_fill(m > 0, 1e4))
        return post

    def residual(self, stats: FileStats, files: TensorDict, *, prior: bool, box: torch.Tensor | None = None,
                 what: torch.Tensor | None = None, position_prev: torch.Tensor | None = None) -> FileStats:
        """Shift the heads' means to residuals. Layout: depth, scale, velocity, what, dynamics."""
        lo, hi = self.lo, self.hi
        parts = list(stats.loc.split((1, 2, 2, self.what_dim, self.dynamics_dim), -1))
        scale = stats.scale
        imagine = prior and self.imagination_std[0] > 0
        if prior and self.velocity_max_std > 0:  # soft cap s c / (s + c) < c on the velocity's std
            cap = self.velocity_max_std
            s_parts = list(scale.split((3, 2, scale.shape[-1] - 5), -1))
            s_parts[1] = s_parts[1] * cap / (s_parts[1] + cap)
            scale = torch.cat(s_parts, -1)
        if imagine:  # hidden at t-1: constant velocity, fixed std (below)
            hidden = hidden_files(files).unsqueeze(-1)  # [*B, K, N, 1]
            s_parts = list(scale.split((3, 2, scale.shape[-1] - 5), -1))
            fixed = _per_axis(s_parts[1], self.imagination_std)
            s_parts[1] = torch.where(hidden, fixed.expand_as(s_parts[1]), s_parts[1])
            scale = torch.cat(s_parts, -1)
        if prior:
            parts[0] = parts[0] + files[keys.DEPTH]
            parts[1] = parts[1] + logit((files[keys.SCALE] - lo) / (hi - lo))
            parts[2] = parts[2] + files[keys.VELOCITY]
            if self.velocity_max > 0:  # a bounded mean: imagined files cannot accelerate without end
                parts[2] = self.velocity_max * torch.tanh(parts[2] / self.velocity_max)
            if imagine:  # a file hidden at t-1 moves on at its (smoothed) velocity
                parts[2] = torch.where(hidden, carried_velocity(files), parts[2])
            parts[3] = parts[3] + files[keys.WHAT]
        else:
            parts[1] = parts[1] + logit((box[..., 2:] - lo) / (hi - lo))
            step = box[..., :2] - position_prev
            if self.wrap_x:  # the shortest way round: a sprite passing the border moves on, it does not jump back
                step = torch.cat((wrap_coordinate(step[..., :1]), step[..., 1:]), -1)
            parts[2] = parts[2] + step
            parts[3] = parts[3] + what
        out = FileStats(torch.cat(parts, -1), scale, stats.vis_logits)
        mix = velocity_mixture(stats) if prior else None
        if mix is None:
            return out
        return self.mixture_residual(out, mix, files)

    def mixture_residual(self, out: FileStats, mix, files: TensorDict) -> MixtureFileStats:
        """The prior's velocity mixture (``prior_velocity_components`` M > 1) with the transforms the
        single Gaussian gets above, per component: std soft cap, mean = previous velocity + residual
        then the tanh bound, and with ``imagination_velocity_std`` a file hidden at t-1 gets, in every
        component, its carried velocity and the fixed std (the mixture is then that one Gaussian).
        ``loc`` / ``scale`` dims 3:5 become the mixture's moments (a summary)."""
        logits, loc, scale = mix  # [*B, K, N, M], [*B, K, N, M, 2] x 2
        if self.velocity_max_std > 0:
            cap = self.velocity_max_std
            scale = scale * cap / (scale + cap)
        loc = loc + files[keys.VELOCITY].unsqueeze(-2)
        if self.velocity_max > 0:
            loc = self.velocity_max * torch.tanh(loc / self.velocity_max)
        if self.imagination_std[0] > 0:
            hidden = hidden_files(files)[..., None, None]  # [*B, K, N, 1, 1]
            fixed = _per_axis(scale, self.imagination_std)
            scale = torch.where(hidden, fixed.expand_as(scale), scale)
            loc = torch.where(hidden, carried_velocity(files).unsqueeze(-2).expand_as(loc), loc)
        return with_mixture_moments(MixtureFileStats(out.loc, out.scale, out.vis_logits, logits, loc, scale))


class SampleStage:
    """Step 7: draw the files' new state and commit it (ids, deletion rules, RNN).

    :meth:`priors` turns the learned prior into ``(prior, prior_visible)`` for :func:`sample_files`
    (``imagination_keeps_appearance``, ``reentry_velocity_std``); :meth:`draw` samples;
    :meth:`commit` applies the id and deletion rules and the RNN update.
    """

    def __init__(self, model: "SWBWorldModel", fc: FilterConfig):
        c = model.config
        self.rnn, self.what_dim, self.lo, self.hi = model.rnn, c.what_dim, c.min_scale, c.max_scale
        self.keep_appearance, self.reentry_std = fc.imagination_keeps_appearance, fc.reentry_velocity_std
        self.wrap_x, self.clamp_position = fc.wrap_x, fc.clamp_position
        self.smoothing = fc.velocity_smoothing
        self.object_permanence, self.invisibility_counter = c.object_permanence, fc.invisibility_counter
        self.max_hidden_steps = fc.max_hidden_steps
        self.clock = model.appearance_clock
        self.motion = model.branch_motion

    def priors(self, prior: FileStats, files: TensorDict) -> tuple[FileStats, FileStats | None]:
        """``(prior, prior_visible)``: the prior imagined files are drawn from (the appearance held
        with ``imagination_keeps_appearance``; `what` from the appearance clock when the model has
        one) and the density of visible ones (the learned prior when either applies; with
        ``reentry_velocity_std`` its velocity std floored). A velocity mixture passes through both
        unchanged but for the floor, applied to every component's std."""
        prior_vis = self.prior_visible(prior, files)
        imagined = self.keep_appearance_prior(prior, files) if self.keep_appearance else prior
        if self.clock is not None:
            imagined = self.clock_prior(imagined, files)
        if self.motion is not None:
            imagined = self.motion_prior(imagined, files)
        if imagined is prior:
            return prior, prior_vis
        return imagined, prior if prior_vis is None else prior_vis

    def clock_prior(self, prior: FileStats, files: TensorDict) -> FileStats:
        """For a file hidden at t − 1: `what` at the appearance clock's prediction from its state and
        `what` of t − 1, std 1e-4; other dims and visible files unchanged."""
        hidden = hidden_files(files).unsqueeze(-1)  # [*B, K, N, 1]
        rest = prior.loc.shape[-1] - 5 - self.what_dim
        what = self.clock.predict(files[keys.APPEARANCE_CLOCK], files[keys.WHAT])
        loc = list(prior.loc.split((5, self.what_dim, rest), -1))
        std = list(prior.scale.split((5, self.what_dim, rest), -1))
        loc[1] = torch.where(hidden, what, loc[1])
        std[1] = torch.where(hidden, torch.full_like(std[1], 1e-4), std[1])
        return prior._replace(loc=torch.cat(loc, -1), scale=torch.cat(std, -1))

    def motion_prior(self, prior: FileStats, files: TensorDict) -> MixtureFileStats:
        """For a file hidden at t − 1: the velocity of the branch motion's mixture over the next
        position, v^b = μ^b_t − p_{t−1} (x the shortest way round with ``wrap_x``) and σ^b_t, weights
        the branches' posterior (:class:`~torchrl_swb.nn.dynamics.BranchMotion`); other dims and
        visible files unchanged. The result is a mixture of max(M, B) components for every file
        (M = 1 for a single-Gaussian prior): the smaller side is padded with copies of its first
        component at weight 0."""
        log_r, loc, scale = self.motion.next_position(files[keys.BRANCH_MOTION], position=files[keys.POSITION],
                                                      wrap_x=self.wrap_x)
        v = loc - files[keys.POSITION].unsqueeze(-2)  # [*B, K, N, Bm, 2]
        if self.wrap_x:
            v = torch.cat((wrap_coordinate(v[..., :1]), v[..., 1:]), -1)
        mix = velocity_mixture(prior)
        if mix is None:  # the single Gaussian as a one-component mixture
            mix = (torch.zeros_like(prior.vis_logits).unsqueeze(-1), prior.loc[..., None, 3:5], prior.scale[..., None, 3:5])
        size = max(mix[0].shape[-1], log_r.shape[-1])
        (p_logits, p_loc, p_scale), (m_logits, m_loc, m_scale) = (_pad_mixture(*mix, size),
                                                                  _pad_mixture(log_r, v, scale, size))
        hidden = hidden_files(files)[..., None]  # [*B, K, N, 1]
        if self.motion.predicts_first_hidden_step:  # every active file: the mixture draws a vanishing file too
            hidden = (files[keys.ID] > 0)[..., None]
        out = MixtureFileStats(prior.loc, prior.scale, prior.vis_logits, torch.where(hidden, m_logits, p_logits),
                               torch.where(hidden[..., None], m_loc, p_loc), torch.where(hidden[..., None], m_scale, p_scale))
        return with_mixture_moments(out)

    def keep_appearance_prior(self, prior: FileStats, files: TensorDict) -> FileStats:
        """For a file hidden at t − 1: depth, scale and `what` at their values of t − 1 with std
        1e-4, so the appearance does not random-walk while nobody sees it; other dims unchanged."""
        lo, hi = self.lo, self.hi
        hidden = hidden_files(files).unsqueeze(-1)  # [*B, K, N, 1]
        rest = prior.loc.shape[-1] - 5 - self.what_dim
        held = torch.cat((files[keys.DEPTH], logit((files[keys.SCALE] - lo) / (hi - lo))), -1)
        loc = list(prior.loc.split((3, 2, self.what_dim, rest), -1))
        std = list(prior.scale.split((3, 2, self.what_dim, rest), -1))
        for i, value in ((0, held), (2, files[keys.WHAT])):
            loc[i] = torch.where(hidden, value, loc[i])
            std[i] = torch.where(hidden, torch.full_like(std[i], 1e-4), std[i])
        return prior._replace(loc=torch.cat(loc, -1), scale=torch.cat(std, -1))

    def prior_visible(self, prior: FileStats, files: TensorDict) -> FileStats | None:
        """p(z^obj | z^vis = 1) with ``reentry_velocity_std`` (c_x, c_y): the prior with the velocity
        std of files hidden at t-1 raised to at least c per axis (``None``: the prior itself)."""
        if self.reentry_std[0] <= 0:
            return None
        hidden = hidden_files(files).unsqueeze(-1)  # [*B, K, N, 1]
        s_parts = list(prior.scale.split((3, 2, prior.scale.shape[-1] - 5), -1))
        floor = _per_axis(s_parts[1], self.reentry_std)
        s_parts[1] = torch.where(hidden, torch.maximum(s_parts[1], floor), s_parts[1])
        out = prior._replace(scale=torch.cat(s_parts, -1))
        if velocity_mixture(prior) is None:
            return out
        # a velocity mixture: every component's std floored (the weights and means unchanged)
        mix_scale = torch.where(hidden.unsqueeze(-1), torch.maximum(prior.mix_scale, floor), prior.mix_scale)
        return with_mixture_moments(out._replace(mix_scale=mix_scale))

    def draw(self, prior: FileStats, post: FileStats | None, position_prev: torch.Tensor, *, eps=None, uniform=None,
             generator=None, prior_visible: FileStats | None = None, mix_uniform=None):
        return sample_files(prior, post, position_prev, what_dim=self.what_dim, scale_range=(self.lo, self.hi),
                            eps=eps, uniform=uniform, generator=generator, prior_visible=prior_visible,
                            wrap_x=self.wrap_x, clamp_position=self.clamp_position, mix_uniform=mix_uniform)

    def commit(self, files: TensorDict, s, next_id: torch.Tensor, dynamics_state=None,
               background: torch.Tensor | None = None) -> tuple[TensorDict, torch.Tensor]:
        """Ids, the deletion rules and the RNN update after a sample. Inactive files (id 0 after the
        rules) are reset to the initial state. ``background`` ``[*B, K, C, H, W]``: the step's
        background image, which a motion prior with a context reads around each new position.

        ``max_hidden_steps`` H > 0 (not in the paper): a file invisible now whose counter of
        invisible steps before this step is >= H (so it would be hidden for H + 1 steps) is
        retired: id 0, state reset, counter 0; ``next_id`` is not rewound, so its id is never
        handed out again in the particle. A file hidden for H steps is kept; a visible one never
        retires."""
        ids, visible, counter = files[keys.ID], s.visible, files[keys.INVISIBLE_STEPS]
        new_ids, next_id = assign_ids(ids, visible, next_id)
        if not self.object_permanence:  # GSWM-like: a file is deleted when its object is invisible
            new_ids, _ = delete_invisible(new_ids, visible)
        elif self.invisibility_counter:  # keep one file free: release the longest-invisible one
            new_ids, _ = free_longest_invisible(new_ids, counter, capacity_full(new_ids))
        if self.max_hidden_steps > 0:  # retire a file that would be hidden for more than H steps
            new_ids = new_ids.masked_fill((new_ids > 0) & ~visible & (counter >= self.max_hidden_steps), 0)
        active = new_ids > 0
        visible = visible & active
        state = file_features(s.position, s.scale, s.depth, s.velocity, s.what, s.dynamics, visible)
        hidden = self.rnn(state, files[keys.HIDDEN], reset=ids == 0, active=active)  # [*B, K, N, Dh]
        keep = active.unsqueeze(-1).to(state.dtype)
        new = TensorDict(
            {keys.ID: new_ids, keys.VISIBLE: visible, keys.POSITION: s.position * keep, keys.SCALE: s.scale * keep,
             keys.DEPTH: s.depth * keep, keys.VELOCITY: s.velocity * keep, keys.WHAT: s.what * keep,
             keys.DYNAMICS: s.dynamics * keep, keys.HIDDEN: hidden,
             keys.INVISIBLE_STEPS: update_invisible_steps(counter, visible, active)},
            batch_size=files.batch_size,
        )
        if keys.VELOCITY_SMOOTH in files.keys():
            new[keys.VELOCITY_SMOOTH] = self.smoothed(files, s.velocity, visible, active)
        if self.clock is not None:
            new[keys.APPEARANCE_CLOCK] = self.clock.update(s.what, visible, files[keys.APPEARANCE_CLOCK],
                                                           reset=ids == 0, active=active)
        if self.motion is not None:
            was_visible = files[keys.VISIBLE] & (ids > 0)
            context = None
            if self.motion.reads_context:
                if self.motion.context and background is None:
                    raise ValueError("the motion prior reads the background image: commit(..., background=image)")
                context = self.motion.crop_context(background, s.position, what=s.what)
            new[keys.BRANCH_MOTION] = self.motion.update(
                s.position, visible, files[keys.BRANCH_MOTION], was_visible=was_visible,
                was_hidden=hidden_files(files), active=active, wrap_x=self.wrap_x, context=context)
        return new, next_id

    def smoothed(self, files: TensorDict, velocity: torch.Tensor, visible: torch.Tensor,
                 active: torch.Tensor) -> torch.Tensor:
        """Update of ``velocity_smooth`` after a step: a file visible at t - 1 and t adds its
        velocity (β-weighted, unless a step exceeds 0.5 on an axis: a wrap or a jump, not motion);
        a file new or back from hiding keeps its sum (a new file's first velocity measures nothing,
        a returning one's holds the imagination error); inactive files are reset."""
        beta = self.smoothing
        m = files[keys.VELOCITY_SMOOTH]
        step = (files[keys.VISIBLE] & visible & active & (files[keys.ID] > 0)).unsqueeze(-1)
        step = step & (velocity.abs() <= 0.5).all(-1, keepdim=True)
        added = torch.cat((beta * m[..., :2] + (1 - beta) * velocity, beta * m[..., 2:] + (1 - beta)), -1)
        return torch.where(step, added, m) * active.unsqueeze(-1).to(m.dtype)


class RenderWeighStage:
    """Step 8: render every particle and weigh it: log p(x_t | s_t), the match term (with the
    model's collision and id priors), the increment, and the flip signal of each visibility."""

    def __init__(self, model: "SWBWorldModel", sample: SampleStage):
        c = model.config
        self.renderer, self.sigma, self.sample = model.renderer, c.sigma, sample
        self.collision_penalty, self.collision_radius = c.match_collision_penalty, c.match_collision_radius
        self.new_id_log_prior = c.new_id_log_prior

    def render(self, files: TensorDict, bg_image) -> torch.Tensor:
        where = torch.cat((files[keys.POSITION], files[keys.SCALE], files[keys.DEPTH]), -1)
        return self.renderer(files[keys.WHAT], where, files[keys.VISIBLE], background=bg_image)  # [*B, K, 3, H, W]

    def log_likelihood(self, x: torch.Tensor, files: TensorDict, bg_image) -> torch.Tensor:
        """log p(x_t | s_t) ``[*B, K]`` without drawing the means (``Renderer.score``)."""
        where = torch.cat((files[keys.POSITION], files[keys.SCALE], files[keys.DEPTH]), -1)
        return self.renderer.score(x.unsqueeze(-4), files[keys.WHAT], where, files[keys.VISIBLE], background=bg_image)

    def collision_term(self, m: torch.Tensor, visible: torch.Tensor, position: torch.Tensor, *,
                       active_prev: torch.Tensor | None = None) -> torch.Tensor:
        """The optional prior terms of a file's discrete choices ``[.., N]`` (not in the paper):

        - collision (``match_collision_penalty`` λ): −λ per other *visible* file of the particle
          that collides with visible file n — matched to the same non-null slot, or
          (``match_collision_radius`` > 0) closer than that radius — and 0 for invisible files. A
          hard indicator: no gradient through positions;
        - the id prior w^ID (``new_id_log_prior``, given ``active_prev`` [.., N], the files active
          at t − 1): log p(i) of a file that takes a new id (inactive before, visible now), 0 for
          a carried id.

        Broadcasts over leading dims of ``visible``."""
        lam = self.collision_penalty
        m = m.expand_as(visible)
        birth = torch.zeros(visible.shape, dtype=torch.get_default_dtype(), device=visible.device)
        if active_prev is not None and self.new_id_log_prior < 0:
            birth = self.new_id_log_prior * (visible & ~active_prev.expand_as(visible)).to(birth.dtype)
        if lam <= 0:
            return birth
        on = visible & (m > 0)  # [.., N]
        same = (m.unsqueeze(-1) == m.unsqueeze(-2)) & on.unsqueeze(-1) & on.unsqueeze(-2)  # [.., N, N]
        if self.collision_radius > 0:
            p = position.detach()
            near = (p.unsqueeze(-2) - p.unsqueeze(-3)).norm(dim=-1) < self.collision_radius
            same = same | (near & visible.unsqueeze(-1) & visible.unsqueeze(-2))
        N = visible.shape[-1]
        others = same.masked_fill(torch.eye(N, dtype=torch.bool, device=same.device), False).sum(-1)
        return birth - lam * others.to(torch.get_default_dtype())

    @torch.no_grad()
    def flip_signal(self, x, prior, post, position_prev, eps, s, m, log_ratio_match, log_ratio_bg, bg_image,
                    log_w, increment, active_prev=None, prior_visible=None, mix_uniform=None) -> torch.Tensor:
        """Learning signal of each file's visibility by flipping it (``visibility_signal="flip"``).

        For a Bernoulli z with the other latents held fixed, E_q[f] has the exact gradient
        q(1 - q)(f(1) - f(0)) ∇ρ, and (f(z) − f(1 − z)) / 2 · ∇ log q(z) is an unbiased estimate of
        it with no variance from z itself (a local expectation gradient, Titsias & Lázaro-Gredilla
        2015). f is this step's ELBO term log Σ_k w_k e^{inc_k}; the flipped increment re-renders
        particle k with file n's visibility flipped (the same noise: the other distribution's
        z^obj for that file) — N extra renders per particle, under no_grad. Other files' noise no
        longer drowns a file's own effect: a duplicate or an empty visible file sees exactly what
        it adds to the likelihood against what it costs. With a velocity mixture prior the flipped
        file's imagined velocity keeps the step's component draw (``mix_uniform``). Returns ``[*B, K, N]``.
        """
        N = s.visible.shape[-1]
        eye = torch.eye(N, dtype=torch.bool, device=s.visible.device)
        flipped = torch.where(eye, ~s.visible.unsqueeze(-2), s.visible.unsqueeze(-2))  # [*B, K, N(flip), N]
        inc_cf = self.counterfactual_increments(x, prior, post, position_prev, eps, flipped, m, log_ratio_match,
                                                log_ratio_bg, bg_image, active_prev=active_prev,
                                                prior_visible=prior_visible, mix_uniform=mix_uniform)  # [*B, K, N]
        # f with particle k's increment replaced by its flipped one, for every (k, n)
        lw_inc = log_w + increment  # [*B, K]
        full = torch.logsumexp(lw_inc, -1, keepdim=True)  # [*B, 1]
        K = lw_inc.shape[-1]
        if K > 1:
            without_k = logsumexp_without_each(lw_inc)  # [*B, K]
            replaced = torch.logaddexp(without_k.unsqueeze(-1), log_w.unsqueeze(-1) + inc_cf)  # [*B, K, N]
        else:
            replaced = log_w.unsqueeze(-1) + inc_cf
        return (full.unsqueeze(-1) - replaced) / 2

    @torch.no_grad()
    def counterfactual_increments(self, x, prior, post, position_prev, eps, visible_sets, m, log_ratio_match,
                                  log_ratio_bg, bg_image, active_prev=None, prior_visible=None,
                                  mix_uniform=None) -> torch.Tensor:
        """The log-weight increment of each particle under R other visibility sets ``[*B, K, R, N]``
        with the step's noise ``eps`` (visible files from the posterior, others from the prior) and
        matches ``m``: ``[*B, K, R]``. ``log_ratio_match`` is log p(m) − log q(m) without the
        collision term (recomputed per set). With the sampled visibilities it is the step's increment."""
        R = visible_sets.shape[-2]
        uniform = torch.where(visible_sets, 0.0, 1.0).to(eps.dtype)  # 0 < sigmoid: visible; 1 < sigmoid: never
        grow = lambda t: t.unsqueeze(-3).expand(*t.shape[:-2], R, *t.shape[-2:])  # noqa: E731  [.., N, X] -> [.., R, N, X]
        grow_stats = lambda f: _grow_stats(f, R)  # noqa: E731
        mix_u = None if mix_uniform is None else grow(mix_uniform.unsqueeze(-1)).squeeze(-1)
        cf = self.sample.draw(grow_stats(prior), grow_stats(post), grow(position_prev), eps=grow(eps), uniform=uniform,
                              prior_visible=None if prior_visible is None else grow_stats(prior_visible),
                              mix_uniform=mix_u)
        where = torch.cat((cf.position, cf.scale, cf.depth), -1)  # [*B, K, R, N, 5]
        log_lik = self.renderer.score(x[..., None, None, :, :, :], cf.what, where, cf.visible,
                                      background=None if bg_image is None else bg_image.unsqueeze(-4))  # [*B, K, R]
        match = log_ratio_match.unsqueeze(-2) + self.collision_term(
            m.unsqueeze(-2), cf.visible, cf.position, active_prev=None if active_prev is None else active_prev.unsqueeze(-2))
        own = cf.log_ratio_obj + cf.log_ratio_vis + match  # [*B, K, R, N]
        return log_lik + own.sum(-1) + log_ratio_bg.unsqueeze(-1)


def _pad_mixture(logits: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, size: int):
    """A mixture ``(logits [.., M], loc, scale [.., M, 2])`` as ``size`` >= M components: the extra
    ones are copies of component 0 with logit −inf (weight 0; an inverse-CDF draw never picks them
    but at a rounding edge, and then it draws component 0's Gaussian)."""
    extra = size - logits.shape[-1]
    if extra == 0:
        return logits, loc, scale
    pad = lambda t: t[..., :1, :].expand(*t.shape[:-2], extra, t.shape[-1])  # noqa: E731
    return (torch.cat((logits, logits.new_full((*logits.shape[:-1], extra), float("-inf"))), -1),
            torch.cat((loc, pad(loc)), -2), torch.cat((scale, pad(scale)), -2))


def _grow_stats(f, R: int):
    """File stats ``[*B, K, N, ...]`` repeated over R sets: ``[*B, K, R, N, ...]`` (a velocity mixture too)."""
    def grow(t: torch.Tensor, trailing: int) -> torch.Tensor:  # [*B, K, N, *X] -> [*B, K, R, N, *X]
        at = t.dim() - trailing - 1
        return t.unsqueeze(at).expand(*t.shape[:at], R, *t.shape[at:])

    out = FileStats(grow(f.loc, 1), grow(f.scale, 1), grow(f.vis_logits, 0))
    if velocity_mixture(f) is None:
        return out
    return MixtureFileStats(*out, grow(f.mix_logits, 1), grow(f.mix_loc, 2), grow(f.mix_scale, 2))


class BeliefFilter:
    """The filter step of one model under one :class:`~torchrl_swb.config.FilterConfig`: the chain
    of stages of the module docstring. Built by :meth:`SWBWorldModel.belief_filter` (cached per
    filter config); :meth:`SWBWorldModel.filter_step` checks its inputs and calls :meth:`step`.
    """

    def __init__(self, model: "SWBWorldModel", filter_config: FilterConfig):
        if not isinstance(filter_config, FilterConfig):
            raise TypeError(f"filter_config must be a FilterConfig, got {type(filter_config).__name__}")
        c = model.config
        self.model, self.filter_config = model, filter_config
        self.flip = c.visibility_signal == "flip"
        self.resample = Resample(filter_config)
        self.slots = SlotStage(model)
        self.match = MatchStage(model, filter_config)
        self.dynamics = DynamicsStage(model, filter_config)
        self.glimpse = GlimpseStage(model, self.dynamics.null_invisible)
        self.background = BackgroundStage(model)
        self.sample = SampleStage(model, filter_config)
        self.weigh = RenderWeighStage(model, self.sample)

    def step(self, belief: TensorDict, x: torch.Tensor, action, *, alpha: float, generator,
             encoded: tuple[GridCells, Slots] | None = None, render: bool = False) -> tuple[TensorDict, StepOutput]:
        """b_{t-1} -> b_t with the checked image ``x [*B, 3, S, S]`` and one-hot action ``[*B, 1, A]``;
        ``render``: also draw the particles' means (``StepOutput.rendered``, else ``None``)."""
        model = self.model
        # 1. resample (the weights carried into step t)
        ancestors, log_w, prev = self.resample(belief, alpha, generator, model.training)
        files = prev[keys.FILES]
        active = files[keys.ID] > 0
        # 2. slots, shared by the K particles of an env
        cells, slots = self.slots.encode(x) if encoded is None else encoded  # u [*B, M+1, Du], box [*B, M+1, 4]
        slot_what = self.slots.slot_what(cells, slots)  # [*B, M+1, Dw]
        # 3. match
        state, fvec = model.file_vectors(files)
        m, logits, log_q_m, log_p_m = self.match(files, fvec, slots, generator)
        # 4. glimpse
        box, obs = self.glimpse(x, files, fvec, slots, m)
        # 5. background
        bg = self.background(prev.get(keys.BACKGROUND, None), files, x, generator)
        # 6. dynamics: prior (imagination) and posterior
        e = self.dynamics.embed(state, files, bg, action)
        prior = self.dynamics.prior(e, files)
        what_base = torch.where((m == 0).unsqueeze(-1), files[keys.WHAT], gather_slots(slot_what, m))  # [*B, K, N, Dw]
        # a file bound at this step has no previous position: its proposal centre stands in for it,
        # so discovery does not show up as a jump of the velocity (which the prior would then learn)
        position_prev = torch.where(active.unsqueeze(-1), files[keys.POSITION], box[..., :2])  # [*B, K, N, 2]
        post = self.dynamics.posterior(e, files, obs, box, what_base, position_prev, m)
        # 7. sample and commit
        flip = self.flip and torch.is_grad_enabled()
        eps = uniform = mix_uniform = None
        if flip:  # the same draws, in the same order, as sample_files makes itself
            eps = torch.randn(prior.loc.shape, generator=generator, dtype=prior.loc.dtype, device=prior.loc.device)
            uniform = torch.rand(prior.vis_logits.shape, generator=generator, dtype=prior.loc.dtype,
                                 device=prior.loc.device)
            if velocity_mixture(prior) is not None or self.sample.motion is not None:
                mix_uniform = torch.rand(prior.vis_logits.shape, generator=generator, dtype=prior.loc.dtype,
                                         device=prior.loc.device)
        prior, prior_vis = self.sample.priors(prior, files)
        s = self.sample.draw(prior, post, position_prev, eps=eps, uniform=uniform, generator=generator,
                             prior_visible=prior_vis, mix_uniform=mix_uniform)
        new_files, next_id = self.sample.commit(files, s, prev[NEXT_ID], background=None if bg is None else bg.image)
        # 8. render and weigh
        bg_image = None if bg is None else bg.image
        if render:
            rendered = self.weigh.render(new_files, bg_image)  # [*B, K, 3, H, W]
            log_lik = model.renderer.log_likelihood(x, rendered)  # [*B, K]
        else:  # the same log-likelihood without drawing the means (faster)
            rendered, log_lik = None, self.weigh.log_likelihood(x, new_files, bg_image)
        base_ratio_match = log_p_m - log_q_m  # [*B, K, N]
        log_ratio_match = base_ratio_match + self.weigh.collision_term(m, s.visible, s.position, active_prev=active)
        log_ratio_bg = torch.zeros_like(log_lik) if bg is None else bg.log_ratio
        increment = log_lik + (s.log_ratio_obj + s.log_ratio_vis + log_ratio_match).sum(-1) + log_ratio_bg
        elbo_term = torch.logsumexp(log_w + increment, -1)  # [*B]
        out = TensorDict(
            {keys.FILES: new_files, keys.LOG_WEIGHTS: normalize_log_weights(log_w + increment), NEXT_ID: next_id},
            batch_size=belief.batch_size,
        )
        if bg is not None:
            out[keys.BACKGROUND] = bg.z
        log_q_files = log_q_m + s.log_q_vis  # [*B, K, N]
        vis_signal = None
        if flip:
            vis_signal = self.weigh.flip_signal(x, prior, post, position_prev, eps, s, m, base_ratio_match,
                                                log_ratio_bg, bg_image, log_w, increment, active_prev=active,
                                                prior_visible=prior_vis, mix_uniform=mix_uniform)
        return out, StepOutput(increment, log_w, elbo_term, log_q_files.sum(-1), ancestors, log_lik, rendered,
                               s.log_ratio_obj, s.log_ratio_vis, log_ratio_match, log_ratio_bg, log_q_files,
                               log_q_m, s.log_q_vis, vis_signal)

    def prior_step(self, belief: TensorDict, action, generator, render: bool = True) -> tuple[TensorDict, torch.Tensor | None]:
        """One step of imagination for every file (no observation): ``(belief_t, rendered means)``
        (the frame ``None`` with ``render=False``: a planner needs the files, not the pixels)."""
        files = belief[keys.FILES]
        state, _ = self.model.file_vectors(files)
        bg = self.background(belief.get(keys.BACKGROUND, None), files, None, generator)
        e = self.dynamics.embed(state, files, bg, action)
        prior, prior_vis = self.sample.priors(self.dynamics.prior(e, files), files)
        s = self.sample.draw(prior, None, files[keys.POSITION], generator=generator, prior_visible=prior_vis)
        new_files, next_id = self.sample.commit(files, s, belief[NEXT_ID], background=None if bg is None else bg.image)
        frame = self.weigh.render(new_files, None if bg is None else bg.image) if render else None
        out = belief.clone(False)
        out[keys.FILES], out[NEXT_ID] = new_files, next_id
        if bg is not None:
            out[keys.BACKGROUND] = bg.z
        return out, frame
