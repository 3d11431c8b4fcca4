"""The SWB world model: one SMC filter step over object files, generation, the AESMC ELBO.

Paper §4 and appendix "SPACE-based Implementation". One :meth:`SWBWorldModel.filter_step`
(DESIGN.md "One filter step"), batched over ``[*B, K, N]`` with no loop over K, N or M:

1. resample the particles by their weights (soft resampling with α, appendix "Soft-Resampling");
2. encode x_t once per env: G x G cells, the top-M become slots, the null slot is row 0;
3. match every file to a slot (Algorithm 1): logits [*B, K, N, M+1], m ~ Categorical, log q(m),
   uniform prior log p(m) = -log(M+1);
4. glimpse: proposal box from (file, u_m), a 16 x 16 spatial-transformer crop, its encoding;
5. background (when on): z^bg, its image and a context crop per file;
6. file interaction (GNN) -> prior and posterior heads; z^vis ~ posterior; z^obj ~ posterior where
   visible, prior where not (imagination); position = previous position + velocity;
7. ids (a new id at first visibility), permanence / deletion rules, RNN update;
8. render every particle, log p(x_t | s_t) with the fixed σ;
9. log-weight increment = log p(x|s) + Σ_n [w^file + w^match] (+ background); w^ID = 1 since the id is
   a deterministic function of (z^vis, i_{t-1}).

Parametrisation (written down because the paper leaves it open): the heads predict *residuals*:
the prior's velocity, scale, depth and what are offsets from the file's previous values (so an
untrained prior keeps a file moving at constant velocity with a constant appearance), and the
posterior's velocity and scale are offsets from the proposal box (its centre minus the previous
position — for a file bound at this step the proposal centre is its previous position — its size)
and its what an offset from the matched slot's SPACE ``what`` (the code the curriculum taught the
shared glimpse decoder; the file's own ``what`` for the null slot). The distributions are the
paper's Normals; only their means are shifted.

Gradients: continuous latents are reparameterised; the match index and the visibility are
discrete: their log q is returned per file (``log_q_discrete_files``) for the REINFORCE surrogate
of :meth:`SWBWorldModel.elbo`; ancestor indices carry none (soft-resampled weights do).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from . import keys
from .belief import gather_particles, keep_hidden_lineage, normalize_log_weights, soft_resample
from .config import SWBConfig
from .nn.background import Background
from .nn.dynamics import (
    FileInteraction,
    FileRNN,
    FileStats,
    PosteriorHead,
    PriorHead,
    assign_ids,
    capacity_full,
    delete_invisible,
    file_features,
    file_state_dim,
    free_longest_invisible,
    sample_files,
    wrap_coordinate,
    update_invisible_steps,
)
from .nn.encoder import GridCells, GridEncoder, Slots, SpaceLoss, select_top_m
from .nn.glimpse import GlimpseEncoder, GlimpseProposal
from .nn.matching import FileSlotMatcher, gather_slots
from .nn.renderer import GlimpseDecoder, Renderer, gaussian_log_likelihood

CHECKPOINT_VERSION = 1
NEXT_ID = keys.NEXT_ID
_FLOAT_FIELDS = {keys.POSITION: 2, keys.SCALE: 2, keys.DEPTH: 1, keys.VELOCITY: 2}


class StepOutput(NamedTuple):
    """What one filter step reports besides the new belief (all ``[*B, K]`` unless said).

    ``log_increment``: the log-weight increment; ``log_weights_prev``: the (soft-resampled)
    weights it was added to; ``elbo_term`` ``[*B]``: log Σ_k w_{t-1}^k exp(increment);
    ``log_q_discrete``: Σ_n log q(m) + log q(z^vis) (REINFORCE); ``ancestors``: resampling
    indices; ``log_likelihood``: log p(x_t | s_t); ``rendered``: ``[*B, K, 3, H, W]`` means;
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
    rendered: torch.Tensor
    log_ratio_obj: torch.Tensor
    log_ratio_vis: torch.Tensor
    log_ratio_match: torch.Tensor
    log_ratio_background: torch.Tensor
    log_q_discrete_files: torch.Tensor
    log_q_match_files: torch.Tensor | None = None
    log_q_vis_files: torch.Tensor | None = None
    vis_signal: torch.Tensor | None = None


def as_image(pixels, image_size: int) -> torch.Tensor:
    """Pixels as float ``[*B, 3, S, S]`` in [0, 1]: uint8 ``[*B, S, S, 3]`` or float ``[*B, 3, S, S]``.

    Raises:
        TypeError: for another dtype. ValueError: for another shape, values outside [0, 1] or NaN.
    """
    if not isinstance(pixels, torch.Tensor):
        pixels = torch.as_tensor(pixels)
    S = image_size
    if pixels.dtype == torch.uint8:
        if pixels.dim() < 3 or tuple(pixels.shape[-3:]) != (S, S, 3):
            raise ValueError(f"uint8 pixels must be [*B, {S}, {S}, 3], got shape {tuple(pixels.shape)}")
        # contiguous [*B, 3, S, S]: the channels-last view would make every later image op copy
        return pixels.movedim(-1, -3).to(torch.float32, memory_format=torch.contiguous_format).div_(255.0)
    if pixels.is_floating_point():
        if pixels.dim() < 3 or tuple(pixels.shape[-3:]) != (3, S, S):
            raise ValueError(f"float pixels must be [*B, 3, {S}, {S}] in [0, 1], got shape {tuple(pixels.shape)}")
        if torch.isnan(pixels).any():
            raise ValueError("pixels contain NaN")
        if pixels.min() < 0 or pixels.max() > 1:
            raise ValueError(
                f"float pixels must lie in [0, 1], got [{pixels.min().item():.3g}, {pixels.max().item():.3g}]"
            )
        return pixels.float().contiguous()
    raise TypeError(f"pixels must be uint8 [*B, H, W, 3] or float [*B, 3, H, W], got dtype {pixels.dtype}")


def _start_at_residual_zero(head, std: torch.Tensor) -> None:
    """Start a prior / posterior head at residual 0 with a small std (weights still learn).

    With the residual parametrisation an untrained posterior then puts a file exactly on its
    proposal box and an untrained prior keeps it moving at constant velocity; a default-initialised
    head instead drew positions with std ~0.7 of the image, and 60 ELBO iterations had not
    brought the files back near their objects (measured on Branching Sprites). The prior starts
    broad (std 1, as SPACE's N(0, 1) what prior): with std 0.1 discovering an object cost
    ~9,000 nats of log p(z) - log q(z) against ~1,000 of likelihood, and training switched every
    file off (measured) — except its velocity (``prior_velocity_init_std``, 0.1): with std 1 the
    imagined velocity random-walked and hidden files reached |position| > 100 within 20 steps.
    """
    last = head.mlp[-1]  # Linear(hidden, 2 Dobj + 1): loc, raw std, visibility logit
    D = head.obj_dim
    with torch.no_grad():
        last.weight[: 2 * D].zero_()
        last.bias[:D].zero_()
        last.bias[D : 2 * D] = torch.expm1((std - head.min_std).clamp_min(1e-4)).log()  # softplus^-1


class _FaintAlpha(nn.Module):
    """A glimpse decoder whose alpha logit is offset by a constant (``glimpse_alpha_init``).

    The family of glimpses is unchanged (a learned bias absorbs any offset); only the start is:
    glimpses begin nearly transparent. Without it the SPACE curriculum on sprites switched every
    cell's presence off within 20 iterations (faint glimpses on empty cells cost little, so the
    gradient on sprite cells wins).
    """

    def __init__(self, decoder: GlimpseDecoder, offset: float):
        super().__init__()
        self.inner, self.offset, self.what_dim = decoder, float(offset), decoder.what_dim

    def forward(self, what: torch.Tensor) -> torch.Tensor:
        g = self.inner(what)  # [*S, C + 1, g, g] in (0, 1)
        if self.offset == 0.0:
            return g
        alpha = torch.sigmoid(_logit(g[..., -1:, :, :], 1e-6) + self.offset)
        return torch.cat((g[..., :-1, :, :], alpha), -3)


def _hidden(files: TensorDict) -> torch.Tensor:
    """Files that are active and not visible, ``[*B, K, N]`` bool."""
    return ~files[keys.VISIBLE] & (files[keys.ID] > 0)


def _per_axis(like: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """``[x, y]`` as a tensor like ``like`` (for an (x, y) last dim); ``y <= 0`` means y = x."""
    return like.new_tensor([x, y if y > 0 else x])


def _logit(p: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    p = p.clamp(eps, 1 - eps)
    return p.log() - (-p).log1p()


def vimco_signal(log_weights: torch.Tensor, increment: torch.Tensor) -> torch.Tensor:
    """Per-particle learning signal of one ELBO term for REINFORCE (VIMCO, Mnih & Rezende 2016).

    L = log Σ_k w_k e^{f_k}; the signal of particle k is L − L_{−k}, where L_{−k} replaces f_k by
    the mean of the other particles' f (leave-one-out baseline). Detached. ``[*B, K]`` each.
    With K = 1 the baseline is L itself minus a running mean kept by the trainer; here 0.
    """
    with torch.no_grad():
        K = increment.shape[-1]
        if K == 1:
            return torch.zeros_like(increment)
        f = increment
        full = torch.logsumexp(log_weights + f, -1, keepdim=True)  # [*B, 1]
        mean_others = (f.sum(-1, keepdim=True) - f) / (K - 1)  # [*B, K]
        # replace f_k by mean_others_k in the sum, for every k at once
        without_k = _logsumexp_without_each(log_weights + f)  # [*B, K]
        replaced = torch.logaddexp(without_k, log_weights + mean_others)
        return full - replaced


def _logsumexp_without_each(v: torch.Tensor) -> torch.Tensor:
    """``out[..., k] = log Σ_{j≠k} exp(v[..., j])`` exactly (-inf for K = 1), ``[*B, K]``.

    By masking the diagonal of a ``[*B, K, K]`` copy: log(e^{lse} − e^{v_k}) loses everything
    below ~16 nats when one particle holds nearly all the weight (the usual case with pixel
    likelihoods of thousands of nats) and would cap the dominant particle's signal there.
    """
    K = v.shape[-1]
    eye = torch.eye(K, dtype=torch.bool, device=v.device)
    return torch.logsumexp(v.unsqueeze(-2).expand(*v.shape, K).masked_fill(eye, float("-inf")), -1)


def shape_match_logits(logits: torch.Tensor, term: torch.Tensor, mix: float = 0.0) -> torch.Tensor:
    """The match proposal with an additive term (``SWBConfig.match_distance_scale``), as normalised
    log-probabilities ``[..., M + 1]``: log softmax(logits + term), or with ``mix`` ε > 0 the
    defensive mixture log((1 − ε) softmax(logits + term) + ε softmax(logits)). Not in the paper:
    any proposal keeps the SMC exact, since the weight holds p(m) / q(m) of the q used here.

    Example:
        >>> logits, term = torch.zeros(3), torch.tensor([0.0, 0.0, -float("inf")])
        >>> shape_match_logits(logits, term).exp()
        tensor([0.5000, 0.5000, 0.0000])
        >>> shape_match_logits(logits, term, mix=0.3).exp()   # 0.7 (1/2, 1/2, 0) + 0.3 (1/3, 1/3, 1/3)
        tensor([0.4500, 0.4500, 0.1000])
    """
    shaped = (logits + term).log_softmax(-1)
    if mix > 0:
        shaped = torch.logaddexp(shaped + math.log(1 - mix), logits.log_softmax(-1) + math.log(mix))
    return shaped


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
            priority whatever their logits (``SWBConfig.match_carried_first``); ``None``: logits only.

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


class SWBWorldModel(nn.Module):
    """Structured World Belief world model (paper §4).

    Args:
        config: an :class:`~torchrl_swb.config.SWBConfig` (kept as ``model.config``).

    Example:
        >>> import torch
        >>> from torchrl_swb import SWBConfig, SWBWorldModel
        >>> _ = torch.manual_seed(0)
        >>> model = SWBWorldModel(SWBConfig.tiny())
        >>> belief = model.init_belief([2], num_particles=3)        # 2 envs, K = 3
        >>> pixels = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
        >>> belief, out = model.filter_step(belief, pixels)
        >>> belief["files"].batch_size, out.elbo_term.shape        # [B, K, N], [B]
        (torch.Size([2, 3, 3]), torch.Size([2]))
    """

    def __init__(self, config: SWBConfig):
        super().__init__()
        if not isinstance(config, SWBConfig):
            raise TypeError(f"config must be an SWBConfig, got {type(config).__name__}")
        self.config = c = config
        # one glimpse decoder for the SPACE curriculum and the renderer, so the curriculum pretrains it
        self.decoder = _FaintAlpha(GlimpseDecoder(what_dim=c.what_dim, glimpse_size=c.glimpse_size), c.glimpse_alpha_init)
        self.encoder = GridEncoder(
            image_size=c.image_size, grid_size=c.grid_size, feature_dim=c.feature_dim, what_dim=c.what_dim,
            channels=tuple(c.encoder_channels), min_scale=c.min_scale, max_scale=c.max_scale,
            glimpse_size=c.glimpse_size, sigma=c.sigma, prior_pres_prob=c.space_prior_presence, decoder=self.decoder,
            what_from_glimpse=c.what_from_glimpse,
        )
        state_dim = file_state_dim(c.what_dim, c.dynamics_dim)  # Ds
        self.file_dim = state_dim + 1 + c.hidden_dim  # matcher / proposal input: z, active, h
        self.matcher = FileSlotMatcher(
            self.file_dim, self.encoder.slot_dim, hidden_dim=c.match_dim, interaction_dim=c.match_dim,
            interaction=c.match_interaction,
        )
        self.proposal = GlimpseProposal(self.file_dim, hidden_dim=c.match_dim, min_scale=c.min_scale, max_scale=c.max_scale)
        self.glimpse_encoder = GlimpseEncoder(glimpse_size=c.glimpse_size, out_dim=c.glimpse_dim) if c.use_glimpse else None
        obs_dim = (c.glimpse_dim if c.use_glimpse else self.encoder.slot_dim) + 4  # + proposal box
        self.background = (
            Background(bg_dim=c.background_dim, image_size=c.image_size, context_dim=c.background_context_dim,
                       crop_size=c.glimpse_size, grid=c.background_grid,
                       posterior_reads_state=c.background_posterior_reads_state)
            if c.background else None
        )
        self.interaction = FileInteraction(
            state_dim, hidden_dim=c.hidden_dim, bg_dim=c.background_context_dim if c.background else 0,
            action_dim=c.num_actions, node_dim=c.mlp_dim, message_dim=c.mlp_dim, out_dim=c.mlp_dim,
        )
        self.prior = PriorHead(c.mlp_dim, what_dim=c.what_dim, dynamics_dim=c.dynamics_dim, hidden=c.mlp_dim)
        self.posterior = PosteriorHead(c.mlp_dim, obs_dim, what_dim=c.what_dim, dynamics_dim=c.dynamics_dim, hidden=c.mlp_dim)
        self.rnn = FileRNN(state_dim, hidden_dim=c.hidden_dim)
        prior_std = torch.full((self.prior.obj_dim,), c.prior_init_std)
        prior_std[3:5] = c.prior_velocity_init_std  # layout: depth 1, scale 2, velocity 2, what, dynamics
        _start_at_residual_zero(self.prior, prior_std)
        _start_at_residual_zero(self.posterior, torch.full((self.posterior.obj_dim,), c.posterior_init_std))
        self.renderer = Renderer(what_dim=c.what_dim, image_size=c.image_size, glimpse_size=c.glimpse_size,
                                 sigma=c.sigma, compositing=c.compositing,
                                 decoder=self.decoder)

    # ------------------------------------------------------------------------------- belief
    def init_belief(self, batch_shape=(), num_particles: int | None = None, num_files: int | None = None) -> TensorDict:
        """The belief at the start of an episode: every file inactive, uniform weights.

        K and N default to the config's; both may differ at test time (the paper runs K up to 30
        and N 4 -> 8 with a model trained at K = 10, N = 4).

        Returns a TensorDict of batch ``[*batch_shape, K]`` (see :mod:`torchrl_swb.keys`).
        """
        c = self.config
        K = c.num_particles if num_particles is None else int(num_particles)
        N = c.num_files if num_files is None else int(num_files)
        if K < 1 or N < 1:
            raise ValueError(f"num_particles and num_files must be >= 1, got {num_particles}, {num_files}")
        B = tuple(batch_shape)
        dims = B + (K, N)
        dev = next(self.parameters()).device
        z = lambda *d: torch.zeros(*dims, *d, device=dev)  # noqa: E731
        files = TensorDict(
            {keys.ID: torch.zeros(dims, dtype=torch.long, device=dev), keys.VISIBLE: torch.zeros(dims, dtype=torch.bool, device=dev),
             keys.POSITION: z(2), keys.SCALE: z(2), keys.DEPTH: z(1), keys.VELOCITY: z(2), keys.WHAT: z(c.what_dim),
             keys.DYNAMICS: z(c.dynamics_dim), keys.HIDDEN: z(c.hidden_dim),
             keys.INVISIBLE_STEPS: torch.zeros(dims, dtype=torch.long, device=dev)},
            batch_size=dims,
        )
        if c.velocity_smoothing > 0:
            files[keys.VELOCITY_SMOOTH] = z(3)
        belief = TensorDict(
            {keys.FILES: files, keys.LOG_WEIGHTS: torch.full(B + (K,), -math.log(K), device=dev),
             NEXT_ID: torch.ones(B + (K,), dtype=torch.long, device=dev)},
            batch_size=B + (K,),
        )
        if c.background:
            belief[keys.BACKGROUND] = torch.zeros(B + (K, c.background_dim), device=dev)
        return belief

    def _check_belief(self, belief) -> tuple[tuple[int, ...], int]:
        """Batch dims and K of a belief. N may differ from ``config.num_files`` (test-time N)."""
        if not isinstance(belief, TensorDict) or keys.FILES not in belief.keys() or belief.batch_dims < 1:
            raise TypeError("belief must be a TensorDict [*B, K] from init_belief() or filter_step()")
        return tuple(belief.batch_size[:-1]), belief.batch_size[-1]

    # ----------------------------------------------------------------------------- pieces
    def _file_vectors(self, files: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        state = file_features(files[keys.POSITION], files[keys.SCALE], files[keys.DEPTH], files[keys.VELOCITY],
                              files[keys.WHAT], files[keys.DYNAMICS], files[keys.VISIBLE])  # [*B, K, N, Ds]
        active = (files[keys.ID] > 0).unsqueeze(-1).to(state.dtype)
        return state, torch.cat((state, active, files[keys.HIDDEN]), -1)  # [*B, K, N, Df]

    def _dynamics_state(self, state: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """The file state the dynamics read: ``state`` itself, or with ``dynamics_sees_visibility=False``
        its z^vis feature (the last) replaced by 1 for active files (0 for inactive ones)."""
        if self.config.dynamics_sees_visibility:
            return state
        return torch.cat((state[..., :-1], active.unsqueeze(-1).to(state.dtype)), -1)

    def _action(self, action, batch: tuple[int, ...]) -> torch.Tensor | None:
        A = self.config.num_actions
        if A == 0:
            return None
        if action is None:
            raise ValueError(f"action is required: the model conditions its dynamics on {A} actions")
        action = torch.as_tensor(action)
        if action.is_floating_point() and tuple(action.shape) == batch + (A,):
            onehot = action
        elif not action.is_floating_point() and tuple(action.shape) in (batch, batch + (1,)):
            onehot = F.one_hot(action.reshape(batch).long(), A).float()
        else:
            raise ValueError(f"action must be int {batch} or one-hot {batch + (A,)}, got {action.dtype} {tuple(action.shape)}")
        return onehot.unsqueeze(-2)  # [*B, 1, A], broadcast over K

    def _residual(self, stats: FileStats, files: TensorDict, *, prior: bool, box: torch.Tensor | None,
                  what: torch.Tensor | None = None, position_prev: torch.Tensor | None = None) -> FileStats:
        """Shift the heads' means to residuals (see the module docstring). Layout: depth, scale, velocity, what, dyn."""
        c = self.config
        lo, hi = c.min_scale, c.max_scale
        parts = list(stats.loc.split((1, 2, 2, c.what_dim, c.dynamics_dim), -1))
        scale = stats.scale
        if prior and c.prior_velocity_max_std > 0:  # soft cap s c / (s + c) < c on the velocity's std
            cap = c.prior_velocity_max_std
            s_parts = list(scale.split((3, 2, scale.shape[-1] - 5), -1))
            s_parts[1] = s_parts[1] * cap / (s_parts[1] + cap)
            scale = torch.cat(s_parts, -1)
        if prior and c.imagination_velocity_std > 0:  # hidden at t-1: constant velocity, fixed std (below)
            hidden = _hidden(files).unsqueeze(-1)  # [*B, K, N, 1]
            s_parts = list(scale.split((3, 2, scale.shape[-1] - 5), -1))
            fixed = _per_axis(s_parts[1], c.imagination_velocity_std, c.imagination_velocity_std_y)
            s_parts[1] = torch.where(hidden, fixed.expand_as(s_parts[1]), s_parts[1])
            scale = torch.cat(s_parts, -1)
        if prior:
            parts[0] = parts[0] + files[keys.DEPTH]
            parts[1] = parts[1] + _logit((files[keys.SCALE] - lo) / (hi - lo))
            parts[2] = parts[2] + files[keys.VELOCITY]
            if c.prior_velocity_max > 0:  # a bounded mean: imagined files cannot accelerate without end
                parts[2] = c.prior_velocity_max * torch.tanh(parts[2] / c.prior_velocity_max)
            if c.imagination_velocity_std > 0:  # a file hidden at t-1 moves on at its (smoothed) velocity
                parts[2] = torch.where(hidden, self._carried_velocity(files), parts[2])
            parts[3] = parts[3] + files[keys.WHAT]
        else:
            parts[1] = parts[1] + _logit((box[..., 2:] - lo) / (hi - lo))
            step = box[..., :2] - position_prev
            if c.wrap_x:  # the shortest way round: a sprite passing the border moves on, it does not jump back
                step = torch.cat((wrap_coordinate(step[..., :1]), step[..., 1:]), -1)
            parts[2] = parts[2] + step
            parts[3] = parts[3] + what
        return FileStats(torch.cat(parts, -1), scale, stats.vis_logits)

    def _carried_velocity(self, files: TensorDict) -> torch.Tensor:
        """The velocity a hidden file moves on at: its running mean over its last visible run when
        ``velocity_smoothing`` > 0 and it has one, else its last velocity. ``[*B, K, N, 2]``."""
        if self.config.velocity_smoothing <= 0 or keys.VELOCITY_SMOOTH not in files.keys():
            return files[keys.VELOCITY]
        m = files[keys.VELOCITY_SMOOTH]
        w = m[..., 2:]
        return torch.where(w > 0, m[..., :2] / w.clamp(min=1e-8), files[keys.VELOCITY])

    def _smoothed(self, files: TensorDict, velocity: torch.Tensor, visible: torch.Tensor,
                  active: torch.Tensor) -> torch.Tensor:
        """Update of ``velocity_smooth`` after a step: a file visible at t - 1 and t adds its
        velocity (β-weighted, unless a step exceeds 0.5 on an axis: a wrap or a jump, not motion);
        a file new or back from hiding keeps its sum (a new file's first velocity measures nothing,
        a returning one's holds the imagination error); inactive files are reset."""
        beta = self.config.velocity_smoothing
        m = files[keys.VELOCITY_SMOOTH]
        step = (files[keys.VISIBLE] & visible & active & (files[keys.ID] > 0)).unsqueeze(-1)
        step = step & (velocity.abs() <= 0.5).all(-1, keepdim=True)
        added = torch.cat((beta * m[..., :2] + (1 - beta) * velocity, beta * m[..., 2:] + (1 - beta)), -1)
        return torch.where(step, added, m) * active.unsqueeze(-1).to(m.dtype)

    def _sampling_priors(self, prior: FileStats, files: TensorDict) -> tuple[FileStats, FileStats | None]:
        """``(prior, prior_visible)`` for :func:`sample_files`: the prior imagined files are drawn
        from (:meth:`_keep_appearance` with ``imagination_keeps_appearance``) and the density of
        visible ones (:meth:`_prior_visible`; the learned prior when appearance is kept)."""
        prior_vis = self._prior_visible(prior, files)
        if not self.config.imagination_keeps_appearance:
            return prior, prior_vis
        return self._keep_appearance(prior, files), prior if prior_vis is None else prior_vis

    def _keep_appearance(self, prior: FileStats, files: TensorDict) -> FileStats:
        """The prior a hidden file is imagined from (``imagination_keeps_appearance``): for a file
        hidden at t − 1, depth, scale and `what` at their values of t − 1 with std 1e-4, so the
        appearance does not random-walk while nobody sees it; other dims and files unchanged."""
        c = self.config
        lo, hi = c.min_scale, c.max_scale
        hidden = _hidden(files).unsqueeze(-1)  # [*B, K, N, 1]
        rest = prior.loc.shape[-1] - 5 - c.what_dim
        held = torch.cat((files[keys.DEPTH], _logit((files[keys.SCALE] - lo) / (hi - lo))), -1)
        loc = list(prior.loc.split((3, 2, c.what_dim, rest), -1))
        std = list(prior.scale.split((3, 2, c.what_dim, rest), -1))
        for i, value in ((0, held), (2, files[keys.WHAT])):
            loc[i] = torch.where(hidden, value, loc[i])
            std[i] = torch.where(hidden, torch.full_like(std[i], 1e-4), std[i])
        return prior._replace(loc=torch.cat(loc, -1), scale=torch.cat(std, -1))

    def _prior_visible(self, prior: FileStats, files: TensorDict) -> FileStats | None:
        """p(z^obj | z^vis = 1) when ``reentry_velocity_std`` > 0: the prior with the velocity std of
        files hidden at t-1 raised to at least that value (per axis: ``reentry_velocity_std_y`` > 0
        is the y-axis floor; ``None``: the prior itself)."""
        c = self.config
        if c.reentry_velocity_std <= 0:
            return None
        hidden = _hidden(files).unsqueeze(-1)  # [*B, K, N, 1]
        s_parts = list(prior.scale.split((3, 2, prior.scale.shape[-1] - 5), -1))
        floor = _per_axis(s_parts[1], c.reentry_velocity_std, c.reentry_velocity_std_y)
        s_parts[1] = torch.where(hidden, torch.maximum(s_parts[1], floor), s_parts[1])
        return prior._replace(scale=torch.cat(s_parts, -1))

    # --------------------------------------------------------------------------- filtering
    def _encode(self, x: torch.Tensor) -> tuple[GridCells, Slots]:
        """The grid cells and the top-M slots of images ``x [*B, 3, S, S]`` (shared by the K particles)."""
        cells = self.encoder(x)
        return cells, select_top_m(cells, self.config.num_slots, self.config.slot_nms_radius)

    def filter_step(self, belief: TensorDict, pixels, action=None, *, alpha: float | None = None,
                    generator: torch.Generator | None = None,
                    _encoded: tuple[GridCells, Slots] | None = None) -> tuple[TensorDict, StepOutput]:
        """One belief update b_{t-1} -> b_t with the observation x_t (paper §4.2).

        Args:
            belief: TensorDict ``[*B, K]`` (from :meth:`init_belief` or a previous step).
            pixels: x_t, uint8 ``[*B, H, W, 3]`` or float ``[*B, 3, H, W]`` in [0, 1].
            action: a_{t-1} (int ``[*B]`` or one-hot ``[*B, A]``), required iff ``num_actions > 0``.

        Keyword Args:
            alpha: soft-resampling α; default ``config.alpha`` in training mode, 1 in eval mode.
            generator: random generator for every sample of the step (determinism by seed).
            _encoded: ``self._encode(x_t)`` computed beforehand (:meth:`elbo` encodes a whole
                sequence in one batch); internal.

        Returns:
            ``(belief_t, StepOutput)``; the input belief is not modified.

        Raises:
            TypeError, ValueError: for bad pixels (shape, dtype, range, NaN) or a bad action;
                nothing is computed then.
        """
        c = self.config
        x = as_image(pixels, c.image_size)  # [*B, 3, S, S]
        batch, K = self._check_belief(belief)
        if tuple(x.shape[:-3]) != batch:
            raise ValueError(f"pixels have batch {tuple(x.shape[:-3])} but the belief has batch {batch}")
        a = self._action(action, batch)
        alpha = (c.alpha if self.training else 1.0) if alpha is None else alpha
        # 1. resample (the weights carried into step t)
        ancestors, log_w = soft_resample(belief[keys.LOG_WEIGHTS], alpha, generator)
        prev = gather_particles(belief.exclude(keys.LOG_WEIGHTS), ancestors)
        if c.hidden_lineage == "own" and not self.training:  # hidden files keep K imagined trajectories
            prev[keys.FILES] = keep_hidden_lineage(belief[keys.FILES], prev[keys.FILES])
        files = prev[keys.FILES]
        ids, active = files[keys.ID], files[keys.ID] > 0
        # 2. slots, shared by the K particles of an env
        cells, slots = self._encode(x) if _encoded is None else _encoded  # slots: u [*B, M+1, Du], box [*B, M+1, 4]
        top = slots.cell_index[..., 1:, None].expand(*slots.cell_index.shape[:-1], c.num_slots, c.what_dim)
        slot_what = F.pad(cells.what_loc.gather(-2, top), (0, 0, 1, 0))  # [*B, M+1, Dw], null row 0
        # 3. match
        state, fvec = self._file_vectors(files)
        logits = self.matcher(fvec, slots.u)  # [*B, K, N, M+1]
        if c.match_distance_scale > 0 or c.match_distance_scale_hidden > 0 or c.match_what_scale > 0 \
                or c.match_unclaimed_bonus > 0:
            term = self._match_distance_term(files, slots.box)
            if c.match_what_scale > 0:
                term = term + self._match_what_term(files, slot_what)
            if c.match_unclaimed_bonus > 0:
                term = term + self._match_unclaimed_term(files, slots)
            logits = shape_match_logits(logits, term, c.match_distance_mix)
        m = torch.multinomial(logits.detach().softmax(-1).reshape(-1, logits.shape[-1]), 1, generator=generator)
        m = m.view(logits.shape[:-1])  # [*B, K, N]
        log_q_m = logits.log_softmax(-1).gather(-1, m.unsqueeze(-1)).squeeze(-1)  # [*B, K, N]
        log_p_m = torch.full_like(log_q_m, -math.log(logits.shape[-1]))  # uniform prior (paper §4.2.2)
        if c.match_exclusive:  # a deterministic function of the draw: log q(m) and log p(m) stay those of the draw
            m = exclusive_matches(m, logits.detach(), priority=self._match_priority(files) if c.match_carried_first else None)
        # 4. glimpse
        prev_box = torch.cat((files[keys.POSITION], files[keys.SCALE]), -1)
        box = self.proposal(fvec, slots.box, m, file_box=prev_box)  # [*B, K, N, 4]
        if self.glimpse_encoder is not None:
            # with null_slot_invisible a null-matched file is invisible: its posterior never enters the
            # weight, and its z^vis logit is a constant, so neither gradient nor learning signal
            # reaches it (its flip counterfactual is multiplied by a zero gradient). Its glimpse is
            # not encoded.
            rows = (m > 0) if c.null_slot_invisible else None
            obs = self.glimpse_encoder.crop_and_encode(x, box, rows)  # [*B, K, N, Dg]
        else:
            obs = gather_slots(slots.u, m)  # [*B, K, N, Du]
        # 5. background
        bg = None
        if self.background is not None:
            bg = self.background(prev[keys.BACKGROUND], files[keys.POSITION], files[keys.SCALE],
                                 self.background.encode(x), generator=generator)
        # 6. dynamics, imagination
        e = self.interaction(self._dynamics_state(state, active), files[keys.HIDDEN], active,
                             bg_context=None if bg is None else bg.context, action=a)
        prior = self._residual(self.prior(e), files, prior=True, box=None)
        what_base = torch.where((m == 0).unsqueeze(-1), files[keys.WHAT], gather_slots(slot_what, m))  # [*B, K, N, Dw]
        # a file bound at this step has no previous position: its proposal centre stands in for it,
        # so discovery does not show up as a jump of the velocity (which the prior would then learn)
        position_prev = torch.where(active.unsqueeze(-1), files[keys.POSITION], box[..., :2])  # [*B, K, N, 2]
        post = self._residual(self.posterior(e, torch.cat((obs, box), -1)), files, prior=False, box=box,
                              what=what_base, position_prev=position_prev)
        if c.null_slot_invisible:  # a file matched to the null slot is not visible: q(z^vis = 1 | m = 0) = 0
            post = post._replace(vis_logits=post.vis_logits.masked_fill(m == 0, -1e4))
        if c.matched_slot_visible:  # a file matched to a real slot is visible: q(z^vis = 1 | m > 0) = 1
            post = post._replace(vis_logits=post.vis_logits.masked_fill(m > 0, 1e4))
        flip = c.visibility_signal == "flip" and torch.is_grad_enabled()
        eps = uniform = None
        if flip:  # the same draws, in the same order, as sample_files makes itself
            eps = torch.randn(prior.loc.shape, generator=generator, dtype=prior.loc.dtype, device=prior.loc.device)
            uniform = torch.rand(prior.vis_logits.shape, generator=generator, dtype=prior.loc.dtype,
                                 device=prior.loc.device)
        prior, prior_vis = self._sampling_priors(prior, files)
        s = sample_files(prior, post, position_prev, what_dim=c.what_dim, scale_range=(c.min_scale, c.max_scale),
                         eps=eps, uniform=uniform, generator=generator, prior_visible=prior_vis, wrap_x=c.wrap_x,
                         clamp_position=c.clamp_position)
        new_files, next_id = self._commit(files, s, prev[NEXT_ID])
        # 8. render and weigh
        where = torch.cat((new_files[keys.POSITION], new_files[keys.SCALE], new_files[keys.DEPTH]), -1)
        rendered = self.renderer(new_files[keys.WHAT], where, new_files[keys.VISIBLE],
                                 background=None if bg is None else bg.image)  # [*B, K, 3, H, W]
        log_lik = self.renderer.log_likelihood(x, rendered)  # [*B, K]
        base_ratio_match = log_p_m - log_q_m  # [*B, K, N]
        log_ratio_match = base_ratio_match + self._collision_term(m, s.visible, s.position, active_prev=active)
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
            vis_signal = self._flip_signal(x, prior, post, position_prev, eps, s, m, base_ratio_match, log_ratio_bg,
                                           None if bg is None else bg.image, log_w, increment, active_prev=active,
                                           prior_visible=prior_vis)
        return out, StepOutput(increment, log_w, elbo_term, log_q_files.sum(-1), ancestors, log_lik, rendered,
                               s.log_ratio_obj, s.log_ratio_vis, log_ratio_match, log_ratio_bg, log_q_files,
                               log_q_m, s.log_q_vis, vis_signal)

    @staticmethod
    def _match_priority(files: TensorDict) -> torch.Tensor:
        """2 for a file visible at t − 1, 1 for a hidden one, 0 for an inactive one ``[*B, K, N]``."""
        active = files[keys.ID] > 0
        return active.long() + (active & files[keys.VISIBLE]).long()

    def _slot_offsets(self, files: TensorDict, slot_box: torch.Tensor) -> torch.Tensor:
        """Each real slot's centre minus each file's predicted position (position + carried velocity;
        the short way round with ``wrap_x``), detached: ``[*B, K, N, M, 2]``."""
        pred = (files[keys.POSITION] + self._carried_velocity(files)).detach()  # [*B, K, N, 2]
        d = slot_box[..., 1:, :2].detach()[..., None, None, :, :] - pred.unsqueeze(-2)
        if self.config.wrap_x:
            d = torch.cat((wrap_coordinate(d[..., :1]), d[..., 1:]), -1)
        return d

    def _match_distance_term(self, files: TensorDict, slot_box: torch.Tensor) -> torch.Tensor:
        """−d² / (2τ²) per (particle, file, slot) ``[*B, K, N, M+1]``: d from a file to each real
        slot's centre, measured from where the file is predicted to be (position + velocity, the
        smoothed one with ``velocity_smoothing``, so a file that just re-emerged is not thrown off
        by its jump; the shortest way round with ``wrap_x``). τ = ``match_distance_scale`` for a
        file visible at t − 1, ``match_distance_scale_hidden`` for a hidden one (0: no term), with
        ``match_distance_scale_hidden_y`` > 0 its y-axis τ instead (−dx²/(2τ_h²) − dy²/(2τ_y²)); the
        null slot and inactive files get 0. No gradient: it shapes the proposal only, and the
        weight's p(m) / q(m) accounts for it."""
        c = self.config
        d = self._slot_offsets(files, slot_box)  # [*B, K, N, M, 2]
        active = files[keys.ID] > 0
        zero = d.new_zeros(d.shape[:-1])  # [*B, K, N, M]
        out = zero
        for tau, tau_y, which in ((c.match_distance_scale, 0.0, files[keys.VISIBLE]),
                                  (c.match_distance_scale_hidden, c.match_distance_scale_hidden_y, ~files[keys.VISIBLE])):
            if tau > 0:
                scaled = d / _per_axis(d, tau, tau_y)
                out = out + torch.where((which & active).unsqueeze(-1), -0.5 * (scaled**2).sum(-1), zero)
        return F.pad(out, (1, 0))

    def _match_unclaimed_term(self, files: TensorDict, slots: Slots) -> torch.Tensor:
        """+b·presence_m on the real slots no visible file claims, for the files not visible at t − 1
        ``[*B, K, N, M+1]`` (b = ``match_unclaimed_bonus``). A slot is claimed in a particle when a
        file visible at t − 1 is predicted (position + velocity) within ``match_unclaimed_radius``
        of its centre. Visible files and the null slot get 0. No gradient: it shapes the proposal only."""
        c = self.config
        visible = files[keys.VISIBLE] & (files[keys.ID] > 0)  # [*B, K, N]
        d = self._slot_offsets(files, slots.box)  # [*B, K, N, M, 2]
        claimed = ((d.norm(dim=-1) < c.match_unclaimed_radius) & visible.unsqueeze(-1)).any(-2)  # [*B, K, M]
        bonus = c.match_unclaimed_bonus * slots.presence[..., 1:].detach().unsqueeze(-2) * ~claimed  # [*B, K, M]
        term = torch.where(visible.unsqueeze(-1), 0.0, bonus.unsqueeze(-2))  # [*B, K, N, M]
        return F.pad(term, (1, 0))

    def _match_what_term(self, files: TensorDict, slot_what: torch.Tensor) -> torch.Tensor:
        """−mean_d (w_m − w_n)² / (2σ_w²) per (particle, file, slot) ``[*B, K, N, M+1]``
        (``match_what_scale`` σ_w): a file hidden at t − 1 against each real slot's `what`
        (``slot_what`` ``[*B, M+1, Dw]``, row 0 the null slot); 0 for the null slot and for
        visible or inactive files. No gradient: it shapes the proposal only."""
        w_file = files[keys.WHAT].detach()  # [*B, K, N, Dw]
        w_slot = slot_what[..., 1:, :].detach()  # [*B, M, Dw]
        d2 = (w_slot[..., None, None, :, :] - w_file.unsqueeze(-2)).pow(2).mean(-1)  # [*B, K, N, M]
        scaled = -d2 / (2 * self.config.match_what_scale**2)
        term = torch.where(_hidden(files).unsqueeze(-1), scaled, torch.zeros_like(d2))
        return F.pad(term, (1, 0))

    def _collision_term(self, m: torch.Tensor, visible: torch.Tensor, position: torch.Tensor, *,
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
        c = self.config
        lam = c.match_collision_penalty
        m = m.expand_as(visible)
        birth = torch.zeros(visible.shape, dtype=torch.get_default_dtype(), device=visible.device)
        if active_prev is not None and c.new_id_log_prior < 0:
            birth = c.new_id_log_prior * (visible & ~active_prev.expand_as(visible)).to(birth.dtype)
        if lam <= 0:
            return birth
        on = visible & (m > 0)  # [.., N]
        same = (m.unsqueeze(-1) == m.unsqueeze(-2)) & on.unsqueeze(-1) & on.unsqueeze(-2)  # [.., N, N]
        if c.match_collision_radius > 0:
            p = position.detach()
            near = (p.unsqueeze(-2) - p.unsqueeze(-3)).norm(dim=-1) < c.match_collision_radius
            same = same | (near & visible.unsqueeze(-1) & visible.unsqueeze(-2))
        N = visible.shape[-1]
        others = same.masked_fill(torch.eye(N, dtype=torch.bool, device=same.device), False).sum(-1)
        return birth - lam * others.to(torch.get_default_dtype())

    @torch.no_grad()
    def _flip_signal(self, x, prior, post, position_prev, eps, s, m, log_ratio_match, log_ratio_bg, bg_image,
                     log_w, increment, active_prev=None, prior_visible=None) -> torch.Tensor:
        """Learning signal of each file's visibility by flipping it (``visibility_signal="flip"``).

        For a Bernoulli z with the other latents held fixed, E_q[f] has the exact gradient
        q(1 - q)(f(1) - f(0)) ∇ρ, and (f(z) − f(1 − z)) / 2 · ∇ log q(z) is an unbiased estimate of
        it with no variance from z itself (a local expectation gradient, Titsias & Lázaro-Gredilla
        2015). f is this step's ELBO term log Σ_k w_k e^{inc_k}; the flipped increment re-renders
        particle k with file n's visibility flipped (the same noise: the other distribution's
        z^obj for that file) — N extra renders per particle, under no_grad. Other files' noise no
        longer drowns a file's own effect: a duplicate or an empty visible file sees exactly what
        it adds to the likelihood against what it costs. Returns ``[*B, K, N]``.
        """
        N = s.visible.shape[-1]
        eye = torch.eye(N, dtype=torch.bool, device=s.visible.device)
        flipped = torch.where(eye, ~s.visible.unsqueeze(-2), s.visible.unsqueeze(-2))  # [*B, K, N(flip), N]
        inc_cf = self._counterfactual_increments(x, prior, post, position_prev, eps, flipped, m, log_ratio_match,
                                                 log_ratio_bg, bg_image, active_prev=active_prev,
                                                 prior_visible=prior_visible)  # [*B, K, N]
        # f with particle k's increment replaced by its flipped one, for every (k, n)
        lw_inc = log_w + increment  # [*B, K]
        full = torch.logsumexp(lw_inc, -1, keepdim=True)  # [*B, 1]
        K = lw_inc.shape[-1]
        if K > 1:
            without_k = _logsumexp_without_each(lw_inc)  # [*B, K]
            replaced = torch.logaddexp(without_k.unsqueeze(-1), log_w.unsqueeze(-1) + inc_cf)  # [*B, K, N]
        else:
            replaced = log_w.unsqueeze(-1) + inc_cf
        return (full.unsqueeze(-1) - replaced) / 2

    def _commit(self, files: TensorDict, s, next_id: torch.Tensor) -> tuple[TensorDict, torch.Tensor]:
        """Ids, the deletion rules and the RNN update after a sample (step 7 of the module docstring).

        Inactive files (id 0 after the rules) are reset to the initial state.
        """
        c = self.config
        ids, visible, counter = files[keys.ID], s.visible, files[keys.INVISIBLE_STEPS]
        new_ids, next_id = assign_ids(ids, visible, next_id)
        if not c.object_permanence:  # GSWM-like: a file is deleted when its object is invisible
            new_ids, _ = delete_invisible(new_ids, visible)
        elif c.invisibility_counter:  # keep one file free: release the longest-invisible one
            new_ids, _ = free_longest_invisible(new_ids, counter, capacity_full(new_ids))
        active = new_ids > 0
        visible = visible & active
        state = file_features(s.position, s.scale, s.depth, s.velocity, s.what, s.dynamics, visible)
        hidden = self.rnn(self._dynamics_state(state, active), files[keys.HIDDEN], reset=ids == 0,
                          active=active)  # [*B, K, N, Dh]
        keep = active.unsqueeze(-1).to(state.dtype)
        new = TensorDict(
            {keys.ID: new_ids, keys.VISIBLE: visible, keys.POSITION: s.position * keep, keys.SCALE: s.scale * keep,
             keys.DEPTH: s.depth * keep, keys.VELOCITY: s.velocity * keep, keys.WHAT: s.what * keep,
             keys.DYNAMICS: s.dynamics * keep, keys.HIDDEN: hidden,
             keys.INVISIBLE_STEPS: update_invisible_steps(counter, visible, active)},
            batch_size=files.batch_size,
        )
        if keys.VELOCITY_SMOOTH in files.keys():
            new[keys.VELOCITY_SMOOTH] = self._smoothed(files, s.velocity, visible, active)
        return new, next_id

    # -------------------------------------------------------------------------- generation
    @torch.no_grad()
    def generate(self, belief: TensorDict, steps: int, actions=None, *,
                 generator: torch.Generator | None = None) -> tuple[TensorDict, torch.Tensor]:
        """Roll the belief forward with the prior (imagination of every file), no observation.

        Paper §6.1 "generation" and appendix "Generation": files interact, z^vis and z^obj are
        drawn from the prior, the RNN is updated, ids carried (a file the prior makes visible for
        the first time gets a new id); weights are unchanged (nothing is observed).

        Args:
            belief: TensorDict ``[*B, K]``.
            steps: number of future steps.
            actions: ``[*B, steps]`` ints (or ``[*B, steps, A]`` one-hot), iff ``num_actions > 0``.

        Returns:
            ``(beliefs [*B, steps, K], frames [*B, steps, K, 3, H, W])``: the imagined beliefs and
            the rendered means. Runs under no_grad.
        """
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be a positive int, got {steps!r}")
        batch, K = self._check_belief(belief)
        out_beliefs, frames = [], []
        for t in range(steps):  # a loop over time only
            a = None if actions is None else torch.as_tensor(actions).select(len(batch), t)
            belief, frame = self._prior_step(belief, self._action(a, batch), generator)
            out_beliefs.append(belief)
            frames.append(frame)
        d = len(batch)
        return torch.stack(out_beliefs, d), torch.stack(frames, d)

    def _prior_step(self, belief: TensorDict, a, generator) -> tuple[TensorDict, torch.Tensor]:
        c = self.config
        files = belief[keys.FILES]
        state, _ = self._file_vectors(files)
        bg = None
        if self.background is not None:
            bg = self.background(belief[keys.BACKGROUND], files[keys.POSITION], files[keys.SCALE], None, generator=generator)
        e = self.interaction(self._dynamics_state(state, files[keys.ID] > 0), files[keys.HIDDEN], files[keys.ID] > 0,
                             bg_context=None if bg is None else bg.context, action=a)
        prior = self._residual(self.prior(e), files, prior=True, box=None)
        prior, prior_vis = self._sampling_priors(prior, files)
        s = sample_files(prior, None, files[keys.POSITION], what_dim=c.what_dim,
                         scale_range=(c.min_scale, c.max_scale), generator=generator,
                         prior_visible=prior_vis, wrap_x=c.wrap_x, clamp_position=c.clamp_position)
        new_files, next_id = self._commit(files, s, belief[NEXT_ID])
        where = torch.cat((new_files[keys.POSITION], new_files[keys.SCALE], new_files[keys.DEPTH]), -1)
        frame = self.renderer(new_files[keys.WHAT], where, new_files[keys.VISIBLE],
                              background=None if bg is None else bg.image)
        out = belief.clone(False)
        out[keys.FILES], out[NEXT_ID] = new_files, next_id
        if bg is not None:
            out[keys.BACKGROUND] = bg.z
        return out, frame

    # ------------------------------------------------------------------------------- SPACE curriculum
    def space_loss(self, x: torch.Tensor, *, foreground: bool = True, target: torch.Tensor | None = None,
                   generator: torch.Generator | None = None, kl_weight: float = 1.0):
        """The SPACE curriculum objective of single frames ``x [n, 3, H, W]`` (appendix "Curriculum").

        Without the background module this is ``encoder.space_loss(x)`` (cells over black). With
        it, the cells are composited over the background's posterior image after
        ``BACKGROUND_CURRICULUM_STEPS`` (4) steps on the same frame (z^bg_0 from z^bg_{-1} = 0, as
        at an episode's first frame, then z^bg_1 from z^bg_0, ...) and the loss adds every step's
        KL estimate −(log p − log q) of z^bg, so background
        (its prior transition included) and encoder learn together and walls or a room are left to the
        background instead of being drawn by foreground cells (measured on the maze: without it,
        none of the strongest cells of held-out frames lay on an object).

        Keyword Args:
            foreground: ``False`` scores the background image alone (no cells; the KL terms of
                the cells are 0): the background-first warm-up of ``TrainConfig.space_background_iterations``.
            target: with ``foreground=False``, the image the background is scored against
                (default ``x``); the warm-up passes each frame's episode median, so the background
                learns to draw what stays put and to leave the movers out (measured on the maze:
                scored against ``x`` itself it drew the sprites too and no cell was left present).
            generator: for the samples' noise.
            kl_weight: β of the cells' where / depth / what KL (``Encoder.space_loss``); the
                background's KL is not weighted.

        Returns:
            :class:`~torchrl_swb.nn.encoder.SpaceLoss` (``reconstruction`` includes the background).

        Example:
            >>> m = SWBWorldModel(SWBConfig.tiny(background=True, image_size=32))
            >>> out = m.space_loss(torch.rand(2, 3, 32, 32))
            >>> out.loss.shape, out.reconstruction.shape
            (torch.Size([]), torch.Size([2, 3, 32, 32]))
        """
        if self.background is None:
            return self.encoder.space_loss(x, generator=generator, kl_weight=kl_weight)
        n = x.shape[0]
        z0 = x.new_zeros(n, 1, self.config.background_dim)  # [n, K=1, Dbg]
        box = x.new_zeros(n, 1, 1, 2)  # one dummy file box (the context is not used here)
        enc = self.background.encode(x)
        noise = lambda: torch.randn(z0.shape, generator=generator, dtype=x.dtype, device=x.device)  # noqa: E731
        # BACKGROUND_CURRICULUM_STEPS steps on the same frame (the background of consecutive frames
        # is the same), so prior and posterior are trained on the states z^bg_{t-1} they will meet,
        # not only on z^bg_{-1} = 0 (measured on Food Chase: with one step, log p - log q of the
        # background was -1.45e6 nats at the second frame of an episode and grew to -7.5e10 by the
        # sixth; the ELBO phase then collapsed, every file turned off within 15 iterations)
        bg, kl = None, x.new_zeros(())
        for _ in range(BACKGROUND_CURRICULUM_STEPS):
            bg = self.background(z0 if bg is None else bg.z, box, box + 0.2, enc, eps=noise())
            kl = kl - bg.log_ratio.mean()
        if not foreground:
            recon = bg.image[:, 0]
            log_lik = gaussian_log_likelihood(x if target is None else target, recon, self.config.sigma).mean()
            zero = log_lik.new_zeros(())
            return SpaceLoss(kl - log_lik, log_lik, zero, zero, zero, zero, recon)
        out = self.encoder.space_loss(x, background=bg.image[:, 0], generator=generator, kl_weight=kl_weight)
        return out._replace(loss=out.loss + kl)

    # ------------------------------------------------------------------------------- ELBO
    def elbo(self, pixels, actions=None, *, num_particles: int | None = None, alpha: float | None = None,
             generator: torch.Generator | None = None) -> "ElboOutput":
        """AESMC ELBO (1/T) Σ_t log Σ_k w_t^k of sequences, with the REINFORCE surrogate (paper §4.3).

        Args:
            pixels: ``[*B, T, H, W, 3]`` uint8 or ``[*B, T, 3, H, W]`` float.
            actions: ``[*B, T]`` (a_{t-1} for frame t; the first is ignored by convention 0),
                iff ``num_actions > 0``.

        Keyword Args:
            num_particles: K (default ``config.num_particles``).
            alpha: soft-resampling α (default as :meth:`filter_step`).
            generator: random generator (determinism by seed).

        Returns:
            :class:`ElboOutput`; minimise ``loss``. Its gradient is the reparameterised ELBO
            gradient plus, for the match index and the visibility, the score-function term with
            a per-step leave-one-out (VIMCO) learning signal; the surrogate's value is 0.
        """
        px = torch.as_tensor(pixels)
        time_dim = px.dim() - 4
        if time_dim < 0:
            raise ValueError(f"pixels must be [*B, T, H, W, 3] or [*B, T, 3, H, W], got shape {tuple(px.shape)}")
        batch, T = tuple(px.shape[:time_dim]), px.shape[time_dim]
        belief = self.init_belief(batch, num_particles)
        # the encoder sees x_t alone: the whole sequence goes through it in one batch (forward and
        # backward), ~1.7x faster here than T batches of B images
        x = as_image(px, self.config.image_size)  # [*B, T, 3, S, S]
        cells, slots = self._encode(x)
        at = lambda nt, t: type(nt)(*(f.select(time_dim, t) for f in nt))  # noqa: E731  frame t of a NamedTuple
        terms, surrogate = [], []
        for t in range(T):  # a loop over time only
            a = None if actions is None else torch.as_tensor(actions).select(time_dim, t)
            belief, out = self.filter_step(belief, x.select(time_dim, t), a, alpha=alpha, generator=generator,
                                           _encoded=(at(cells, t), at(slots, t)))
            terms.append(out.elbo_term)
            signal = self._learning_signal(out)  # [*B, K, N]
            if out.vis_signal is None:
                score = (signal * out.log_q_discrete_files).sum((-1, -2))  # [*B]
            else:  # the match index keeps the VIMCO signal, the visibility gets its flip signal
                score = (signal * out.log_q_match_files + out.vis_signal * out.log_q_vis_files).sum((-1, -2))
            surrogate.append(score - score.detach())
        terms = torch.stack(terms, -1)  # [*B, T]
        surrogate = torch.stack(surrogate, -1).mean(-1)  # [*B], value 0
        elbo = terms.mean(-1)
        return ElboOutput(loss=-(elbo + surrogate).mean(), elbo=elbo, terms=terms, belief=belief)

    @staticmethod
    def _learning_signal(out: StepOutput) -> torch.Tensor:
        """REINFORCE learning signal of each file's discrete choices ``[*B, K, N]`` (detached).

        File n's choices (m, z^vis) are scored with a VIMCO signal over the particles computed on
        the part of the increment that can depend on them: the particle's likelihood and
        background term plus file n's own terms (w^file, w^match). The other files' own terms are
        drawn independently of file n's choices given the past, so dropping them removes noise
        without changing the expected gradient of the linear part (Rao-Blackwellisation); through
        the log-sum-exp over particles it is the same approximation VIMCO makes. With K = 1 the
        other sequences of the batch give the baseline.
        """
        with torch.no_grad():
            own = out.log_ratio_obj + out.log_ratio_vis + out.log_ratio_match  # [*B, K, N]
            inc = (out.log_likelihood + out.log_ratio_background).unsqueeze(-1) + own  # [*B, K, N]
            K = inc.shape[-2]
            if K > 1:
                lw = out.log_weights_prev.unsqueeze(-2)  # [*B, 1, K]
                return vimco_signal(lw.expand(*inc.shape[:-2], inc.shape[-1], K), inc.transpose(-1, -2)).transpose(-1, -2)
            flat = inc.reshape(-1, inc.shape[-1])
            return inc - flat.mean(0) if flat.shape[0] > 1 else torch.zeros_like(inc)

    @torch.no_grad()
    def _counterfactual_increments(self, x, prior, post, position_prev, eps, visible_sets, m, log_ratio_match,
                                   log_ratio_bg, bg_image, active_prev=None, prior_visible=None) -> torch.Tensor:
        """The log-weight increment of each particle under R other visibility sets ``[*B, K, R, N]``
        with the step's noise ``eps`` (visible files from the posterior, others from the prior) and
        matches ``m``: ``[*B, K, R]``. ``log_ratio_match`` is log p(m) − log q(m) without the
        collision term (recomputed per set). With the sampled visibilities it is the step's increment."""
        c = self.config
        R = visible_sets.shape[-2]
        uniform = torch.where(visible_sets, 0.0, 1.0).to(eps.dtype)  # 0 < sigmoid: visible; 1 < sigmoid: never
        grow = lambda t: t.unsqueeze(-3).expand(*t.shape[:-2], R, *t.shape[-2:])  # noqa: E731  [.., N, X] -> [.., R, N, X]
        grow_stats = lambda f: FileStats(grow(f.loc), grow(f.scale), grow(f.vis_logits.unsqueeze(-1)).squeeze(-1))  # noqa: E731
        cf = sample_files(grow_stats(prior), grow_stats(post), grow(position_prev), what_dim=c.what_dim,
                          scale_range=(c.min_scale, c.max_scale), eps=grow(eps), uniform=uniform,
                          prior_visible=None if prior_visible is None else grow_stats(prior_visible), wrap_x=c.wrap_x,
                          clamp_position=c.clamp_position)
        where = torch.cat((cf.position, cf.scale, cf.depth), -1)  # [*B, K, R, N, 5]
        rendered = self.renderer(cf.what, where, cf.visible,
                                 background=None if bg_image is None else bg_image.unsqueeze(-4))
        log_lik = gaussian_log_likelihood(x[..., None, None, :, :, :], rendered, c.sigma)  # [*B, K, R]
        match = log_ratio_match.unsqueeze(-2) + self._collision_term(
            m.unsqueeze(-2), cf.visible, cf.position, active_prev=None if active_prev is None else active_prev.unsqueeze(-2))
        own = cf.log_ratio_obj + cf.log_ratio_vis + match  # [*B, K, R, N]
        return log_lik + own.sum(-1) + log_ratio_bg.unsqueeze(-1)

    # ------------------------------------------------------------------------- checkpoints
    def save(self, path) -> Path:
        """Write config and weights to ``path`` atomically (a temporary file, then a rename)."""
        import os

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        torch.save({"format": "torchrl_swb.SWBWorldModel", "version": CHECKPOINT_VERSION,
                    "config": self.config.to_dict(), "state_dict": self.state_dict()}, tmp)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path, *, config: SWBConfig | None = None, map_location="cpu") -> "SWBWorldModel":
        """Load a checkpoint written by :meth:`save` (weights only: no pickled code is run).

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: a file of another format or version, or a config other than ``config``.
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no checkpoint at {str(path)!r}")
        try:
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as err:  # not a torch file, or one that needs pickled code
            raise ValueError(f"{str(path)!r} is not a torchrl_swb checkpoint: {err}") from None
        if not isinstance(ckpt, dict) or ckpt.get("format") != "torchrl_swb.SWBWorldModel":
            raise ValueError(f"{str(path)!r} is not a torchrl_swb SWBWorldModel checkpoint")
        if ckpt.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"checkpoint {str(path)!r} has version {ckpt.get('version')}, this code reads {CHECKPOINT_VERSION}")
        saved = SWBConfig.from_dict(ckpt["config"])
        if config is not None and config != saved:
            diff = {k: (v, getattr(config, k)) for k, v in saved.to_dict().items() if getattr(config, k) != v}
            raise ValueError(f"checkpoint {str(path)!r} has another config (saved, asked): {diff}")
        model = cls(saved)
        model.load_state_dict(ckpt["state_dict"])
        return model

    @classmethod
    def from_pretrained(cls, name: str, **kwargs) -> "SWBWorldModel":
        """A shipped checkpoint by name, e.g. ``"branching_sprites"`` (``checkpoints/NAME.pt``)."""
        folders = [Path(__file__).resolve().parent / "checkpoints", Path(__file__).resolve().parents[1] / "checkpoints"]
        for folder in folders:
            if (folder / f"{name}.pt").exists():
                return cls.load(folder / f"{name}.pt", **kwargs)
        available = sorted({p.stem for f in folders if f.is_dir() for p in f.glob("*.pt") if _is_swb_checkpoint(p)})
        raise ValueError(f"no pretrained model named {name!r}; available: {available}")


#: Steps the SPACE curriculum's background takes on each frame (see SWBWorldModel.space_loss).
BACKGROUND_CURRICULUM_STEPS = 4


def _is_swb_checkpoint(path: Path) -> bool:
    """Whether ``path`` holds an SWBWorldModel checkpoint (not a baseline's or a probe's)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        return False
    return isinstance(ckpt, dict) and ckpt.get("format") == "torchrl_swb.SWBWorldModel"


class ElboOutput(NamedTuple):
    """``loss`` (scalar to minimise), ``elbo`` ``[*B]`` (1/T Σ_t terms), ``terms`` ``[*B, T]``, final ``belief``."""

    loss: torch.Tensor
    elbo: torch.Tensor
    terms: torch.Tensor
    belief: TensorDict
