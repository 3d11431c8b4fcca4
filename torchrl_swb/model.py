"""The SWB world model: its modules, the filter step, generation, the AESMC ELBO, checkpoints.

Paper §4 and appendix "SPACE-based Implementation". :meth:`SWBWorldModel.filter_step` is the
chain of stages of :mod:`torchrl_swb.filter` (resample -> slots -> match -> glimpse -> background
-> dynamics -> sample -> render and weigh), batched over ``[*B, K, N]`` with no loop over K, N or
M, under a :class:`~torchrl_swb.config.FilterConfig` (the model's own, ``model.filter_config``,
unless one is passed). The model's :class:`~torchrl_swb.config.SWBConfig` (``model.config``) is
fixed when it is built: it is what the weights depend on.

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
from .config import FilterConfig, SWBConfig, migrate_v1_config
from .filter import (  # noqa: F401  (shape_match_logits, exclusive_matches, StepOutput: public here too)
    BeliefFilter,
    StepOutput,
    exclusive_matches,
    logit as _logit,
    logsumexp_without_each as _logsumexp_without_each,
    shape_match_logits,
)
from .nn.background import Background
from .nn.dynamics import (AppearanceClock, BranchMotion, StepMotion, FileInteraction, FileRNN, PosteriorHead, PriorHead, file_features,
                          file_state_dim)
from .nn.encoder import GridCells, GridEncoder, Slots, SpaceLoss
from .nn.glimpse import GlimpseEncoder, GlimpseProposal
from .nn.matching import FileSlotMatcher
from .nn.renderer import GlimpseDecoder, Renderer, gaussian_log_likelihood

#: 2: the config split into ``config`` (SWBConfig) and ``filter_config`` (FilterConfig); version-1
#: files (one config with every switch) are migrated on load (:func:`~torchrl_swb.config.migrate_v1_config`).
CHECKPOINT_VERSION = 2
NEXT_ID = keys.NEXT_ID
_FLOAT_FIELDS = {keys.POSITION: 2, keys.SCALE: 2, keys.DEPTH: 1, keys.VELOCITY: 2}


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
        self.out_channels = decoder.out_channels

    def forward(self, what: torch.Tensor) -> torch.Tensor:
        g = self.inner(what)  # [*S, C + 1, g, g] in (0, 1)
        if self.offset == 0.0:
            return g
        alpha = torch.sigmoid(_logit(g[..., -1:, :, :], 1e-6) + self.offset)
        return torch.cat((g[..., :-1, :, :], alpha), -3)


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


class SWBWorldModel(nn.Module):
    """Structured World Belief world model (paper §4).

    Args:
        config: an :class:`~torchrl_swb.config.SWBConfig`: the architecture (``model.config``, fixed).
        filter_config: the :class:`~torchrl_swb.config.FilterConfig` the filter uses unless a call
            passes another (``model.filter_config``; default the paper's, ``FilterConfig()``). A
            checkpoint stores it: a shipped model filters with the settings chosen for its world.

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

    def __init__(self, config: SWBConfig, filter_config: FilterConfig | None = None):
        super().__init__()
        if not isinstance(config, SWBConfig):
            raise TypeError(f"config must be an SWBConfig, got {type(config).__name__}")
        self._config = c = config
        self._filters: dict[FilterConfig, BeliefFilter] = {}
        # one glimpse decoder for the SPACE curriculum and the renderer, so the curriculum pretrains it
        self.decoder = _FaintAlpha(GlimpseDecoder(what_dim=c.what_dim, glimpse_size=c.glimpse_size), c.glimpse_alpha_init)
        self.encoder = GridEncoder(
            image_size=c.image_size, grid_size=c.grid_size, feature_dim=c.feature_dim, what_dim=c.what_dim,
            channels=tuple(c.encoder_channels), min_scale=c.min_scale, max_scale=c.max_scale,
            glimpse_size=c.glimpse_size, sigma=c.sigma, prior_pres_prob=c.space_prior_presence, decoder=self.decoder,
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
        self.prior = PriorHead(c.mlp_dim, what_dim=c.what_dim, dynamics_dim=c.dynamics_dim, hidden=c.mlp_dim,
                               velocity_components=c.prior_velocity_components)
        self.posterior = PosteriorHead(c.mlp_dim, obs_dim, what_dim=c.what_dim, dynamics_dim=c.dynamics_dim, hidden=c.mlp_dim)
        self.rnn = FileRNN(state_dim, hidden_dim=c.hidden_dim)
        prior_std = torch.full((self.prior.obj_dim,), c.prior_init_std)
        prior_std[3:5] = c.prior_velocity_init_std  # layout: depth 1, scale 2, velocity 2, what, dynamics
        _start_at_residual_zero(self.prior, prior_std)
        self.prior.start_mixture(0.5 * c.prior_velocity_init_std)  # M > 1 only: components half a std apart
        _start_at_residual_zero(self.posterior, torch.full((self.posterior.obj_dim,), c.posterior_init_std))
        self.renderer = Renderer(what_dim=c.what_dim, image_size=c.image_size, glimpse_size=c.glimpse_size,
                                 sigma=c.sigma, decoder=self.decoder)
        # built last, so a model without it draws the same initial weights as before it existed
        self.appearance_clock = AppearanceClock(c.what_dim, hidden_dim=c.appearance_clock_dim, mlp_dim=c.mlp_dim) \
            if c.appearance_clock_dim > 0 else None
        self.branch_motion = None
        if c.branch_motion > 0 and c.branch_motion_kind == "step":
            self.branch_motion = StepMotion(c.branch_motion, hidden_dim=c.branch_motion_dim, mlp_dim=c.mlp_dim,
                                            context=c.branch_motion_context, context_size=c.branch_motion_context_size,
                                            channels=3, what_dim=c.what_dim if c.branch_motion_what else 0)
        elif c.branch_motion > 0:
            self.branch_motion = BranchMotion(c.branch_motion, hidden_dim=c.branch_motion_dim, mlp_dim=c.mlp_dim)
        self.filter_config = FilterConfig() if filter_config is None else filter_config

    def __setattr__(self, name, value):
        if isinstance(value, nn.Module) and "_filters" in self.__dict__:
            self.__dict__["_filters"].clear()  # the filters hold the modules: rebuilt on next use
        super().__setattr__(name, value)

    def __getstate__(self):  # copies and pickles rebuild the filters (they hold the model's modules)
        state = dict(super().__getstate__())
        state["_filters"] = {}
        return state

    # ------------------------------------------------------------------------------- configs
    @property
    def config(self) -> SWBConfig:
        """The architecture (:class:`~torchrl_swb.config.SWBConfig`); fixed when the model is built."""
        return self._config

    @config.setter
    def config(self, value) -> None:
        raise AttributeError("SWBWorldModel.config is fixed when the model is built (the weights depend on it); "
                             "inference settings are a FilterConfig: set model.filter_config or pass filter_config=")

    @property
    def filter_config(self) -> FilterConfig:
        """The :class:`~torchrl_swb.config.FilterConfig` :meth:`filter_step` uses when none is passed."""
        return self._filter_config

    @filter_config.setter
    def filter_config(self, value: FilterConfig) -> None:
        self.belief_filter(value)  # checks it against the model (raises before anything changes)
        self._filter_config = value

    def belief_filter(self, filter_config: FilterConfig | None = None) -> BeliefFilter:
        """The :class:`~torchrl_swb.filter.BeliefFilter` of this model under ``filter_config``
        (default ``model.filter_config``), built once per setting."""
        fc = self.filter_config if filter_config is None else filter_config
        if not isinstance(fc, FilterConfig):
            raise TypeError(f"filter_config must be a FilterConfig, got {type(fc).__name__}")
        if fc not in self._filters:
            self._filters[fc] = BeliefFilter(self, fc)
        return self._filters[fc]

    # ------------------------------------------------------------------------------- belief
    def init_belief(self, batch_shape=(), num_particles: int | None = None, num_files: int | None = None, *,
                    filter_config: FilterConfig | None = None) -> TensorDict:
        """The belief at the start of an episode: every file inactive, uniform weights.

        K and N default to the config's; both may differ at test time (the paper runs K up to 30
        and N 4 -> 8 with a model trained at K = 10, N = 4). With ``velocity_smoothing`` in the
        filter config (default ``model.filter_config``) the files carry ``velocity_smooth`` too, and with
        ``appearance_clock_dim`` in the model's config ``appearance_clock`` (``branch_motion``: ``branch_motion``).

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
        if (self.filter_config if filter_config is None else filter_config).velocity_smoothing > 0:
            files[keys.VELOCITY_SMOOTH] = z(3)
        if c.appearance_clock_dim > 0:
            files[keys.APPEARANCE_CLOCK] = z(c.appearance_clock_dim)
        if c.branch_motion > 0:
            files[keys.BRANCH_MOTION] = z(*self.branch_motion.state_shape)
        belief = TensorDict(
            {keys.FILES: files, keys.LOG_WEIGHTS: torch.full(B + (K,), -math.log(K), device=dev),
             NEXT_ID: torch.ones(B + (K,), dtype=torch.long, device=dev)},
            batch_size=B + (K,),
        )
        if c.background:
            belief[keys.BACKGROUND] = torch.zeros(B + (K, c.background_dim), device=dev)
        return belief

    def _device(self) -> torch.device:
        """The device of the model's weights: inputs are moved there (pixels, actions)."""
        return next(self.parameters()).device

    def _check_belief(self, belief) -> tuple[tuple[int, ...], int]:
        """Batch dims and K of a belief. N may differ from ``config.num_files`` (test-time N)."""
        if not isinstance(belief, TensorDict) or keys.FILES not in belief.keys() or belief.batch_dims < 1:
            raise TypeError("belief must be a TensorDict [*B, K] from init_belief() or filter_step()")
        return tuple(belief.batch_size[:-1]), belief.batch_size[-1]

    # ----------------------------------------------------------------------------- pieces
    def file_vectors(self, files: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        """``(state [*B, K, N, Ds], matcher input [*B, K, N, Ds + 1 + Dh])`` of the files."""
        state = file_features(files[keys.POSITION], files[keys.SCALE], files[keys.DEPTH], files[keys.VELOCITY],
                              files[keys.WHAT], files[keys.DYNAMICS], files[keys.VISIBLE])  # [*B, K, N, Ds]
        active = (files[keys.ID] > 0).unsqueeze(-1).to(state.dtype)
        return state, torch.cat((state, active, files[keys.HIDDEN]), -1)  # [*B, K, N, Df]

    def _action(self, action, batch: tuple[int, ...]) -> torch.Tensor | None:
        """a_{t-1} as a one-hot ``[*B, 1, A]`` (broadcast over K) of the model's dtype, ``None`` when A = 0
        (the action is then ignored). Checked by :meth:`onehot_action` (a ValueError before anything is
        computed)."""
        A = self.config.num_actions
        if A == 0:
            return None
        p = next(self.parameters())
        return self.onehot_action(action, batch, A, dtype=p.dtype, device=p.device).unsqueeze(-2)

    @staticmethod
    def onehot_action(action, batch: tuple[int, ...], num_actions: int, *, dtype=torch.float32,
                      device=None) -> torch.Tensor:
        """The one-hot ``[*B, A]`` of an action, checked (shared by the world models and SWBTransform).

        Accepted: integer indices ``[*B]`` or ``[*B, 1]`` in [0, A) (any integer dtype), or one-hot
        ``[*B, A]`` of any integer, bool or float dtype whose rows are exactly one 1 and zeros
        (TorchRL's ``OneHot`` specs are int64). With A = 1 a ``[*B, 1]`` of 0 (index) or 1 (one-hot)
        both mean the one action.

        Raises:
            ValueError: anything else (None, another shape, a float or bool index, an index out of
                range, a one-hot row that is not one 1 and zeros, a complex dtype); the message names
                ``action``, says what was expected and what came (shape, dtype, the offending value).
        """
        A, batch = num_actions, tuple(batch)
        want = (f"an int index {batch} or {batch + (1,)} in [0, {A}), or a one-hot {batch + (A,)} "
                f"(int, bool or float) with exactly one 1 per row")
        if action is None:
            raise ValueError(f"action is required: the model conditions its dynamics on {A} actions ({want})")
        try:
            action = torch.as_tensor(action)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"action must be {want}, got {type(action).__name__} {action!r} ({err})") from None
        shape, dtype_in = tuple(action.shape), action.dtype
        got = f"got {dtype_in} {shape}"
        if action.is_complex():
            raise ValueError(f"action must be {want}, {got}")
        integer = not action.is_floating_point() and dtype_in != torch.bool
        index_shape, onehot_shape = shape in (batch, batch + (1,)), shape == batch + (A,)
        if index_shape and onehot_shape:  # A = 1: [*B, 1] is an index (0) or a one-hot (1) of the only action
            ok = (action == 0) | (action == 1)
            if not bool(ok.all()):
                where = tuple(int(i) for i in (~ok).nonzero()[0])
                raise ValueError(f"action must be {want}, {got} with {action[where].item()} at {where}")
            return torch.ones(batch + (1,), dtype=dtype, device=device)
        if index_shape:
            if not integer:
                raise ValueError(f"action must be {want}, {got}: a {dtype_in} index (use an integer dtype)")
            a = action.reshape(batch).long()
            bad = (a < 0) | (a >= A)
            if bool(bad.any()):
                where = tuple(int(i) for i in bad.nonzero()[0])
                raise ValueError(f"action must be in [0, {A}) ({want}), {got} with index {a[where].item()} "
                                 f"at batch index {where}")
            return F.one_hot(a, A).to(device=device, dtype=dtype)
        if onehot_shape:
            ones, zeros = action == 1, action == 0
            row_ok = (ones | zeros).all(-1) & (ones.sum(-1) == 1)  # NaN is neither 1 nor 0
            if not bool(row_ok.all()):
                where = tuple(int(i) for i in (~row_ok).nonzero()[0])
                raise ValueError(f"action must be {want}, {got} whose row at batch index {where} is "
                                 f"{action[where].tolist()}")
            return (action if action.is_floating_point() else ones).to(device=device, dtype=dtype)  # keeps a gradient
        raise ValueError(f"action must be {want}, {got}")

    # --------------------------------------------------------------------------- filtering
    def _encode(self, x: torch.Tensor) -> tuple[GridCells, Slots]:
        """The grid cells and the top-M slots of images ``x [*B, 3, S, S]`` (shared by the K particles)."""
        return self.belief_filter(FilterConfig()).slots.encode(x)

    def filter_step(self, belief: TensorDict, pixels, action=None, *, alpha: float | None = None,
                    generator: torch.Generator | None = None, filter_config: FilterConfig | None = None,
                    render: bool = False, _encoded: tuple[GridCells, Slots] | None = None
                    ) -> tuple[TensorDict, StepOutput]:
        """One belief update b_{t-1} -> b_t with the observation x_t (paper §4.2).

        Args:
            belief: TensorDict ``[*B, K]`` (from :meth:`init_belief` or a previous step).
            pixels: x_t, uint8 ``[*B, H, W, 3]`` or float ``[*B, 3, H, W]`` in [0, 1].
            action: a_{t-1} (int ``[*B]`` or one-hot ``[*B, A]``), required iff ``num_actions > 0``.

        Keyword Args:
            alpha: soft-resampling α; default ``config.alpha`` in training mode, 1 in eval mode.
            generator: random generator for every sample of the step (determinism by seed).
            filter_config: the :class:`~torchrl_swb.config.FilterConfig` of this step (default
                ``model.filter_config``).
            render: also draw each particle's mean image (``StepOutput.rendered``); by default
                the likelihood is computed without it (the same value, faster) and ``rendered``
                is ``None``.
            _encoded: ``self._encode(x_t)`` computed beforehand (:meth:`elbo` encodes a whole
                sequence in one batch); internal.

        Returns:
            ``(belief_t, StepOutput)``; the input belief is not modified.

        Raises:
            TypeError, ValueError: for bad pixels (shape, dtype, range, NaN) or a bad action;
                nothing is computed then.
        """
        c = self.config
        step = self.belief_filter(filter_config)
        x = as_image(pixels, c.image_size).to(self._device(), non_blocking=True)  # [*B, 3, S, S], on the model's device
        batch, K = self._check_belief(belief)
        if tuple(x.shape[:-3]) != batch:
            raise ValueError(f"pixels have batch {tuple(x.shape[:-3])} but the belief has batch {batch}")
        a = self._action(action, batch)
        alpha = (c.alpha if self.training else 1.0) if alpha is None else alpha
        return step.step(belief, x, a, alpha=alpha, generator=generator, encoded=_encoded, render=render)

    # -------------------------------------------------------------------------- generation
    @torch.no_grad()
    def generate(self, belief: TensorDict, steps: int, actions=None, *, generator: torch.Generator | None = None,
                 filter_config: FilterConfig | None = None, render: bool = True) -> tuple[TensorDict, torch.Tensor | None]:
        """Roll the belief forward with the prior (imagination of every file), no observation.

        Paper §6.1 "generation" and appendix "Generation": files interact, z^vis and z^obj are
        drawn from the prior, the RNN is updated, ids carried (a file the prior makes visible for
        the first time gets a new id); weights are unchanged (nothing is observed).

        Args:
            belief: TensorDict ``[*B, K]``.
            steps: number of future steps.
            actions: ``[*B, steps]`` ints (or ``[*B, steps, A]`` one-hot), iff ``num_actions > 0``.

        Keyword Args:
            generator: random generator (determinism by seed).
            filter_config: its imagination settings (default ``model.filter_config``).
            render: draw the frames; ``False`` returns ``None`` for them (the same beliefs, faster).

        Returns:
            ``(beliefs [*B, steps, K], frames [*B, steps, K, 3, H, W])``: the imagined beliefs and
            the rendered means. Runs under no_grad.
        """
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be a positive int, got {steps!r}")
        batch, K = self._check_belief(belief)
        step = self.belief_filter(filter_config)
        out_beliefs, frames = [], []
        for t in range(steps):  # a loop over time only
            a = None if actions is None else torch.as_tensor(actions).select(len(batch), t)
            belief, frame = step.prior_step(belief, self._action(a, batch), generator, render=render)
            out_beliefs.append(belief)
            frames.append(frame)
        d = len(batch)
        return torch.stack(out_beliefs, d), (torch.stack(frames, d) if render else None)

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
        x = x.to(self._device(), non_blocking=True)
        target = None if target is None else target.to(x.device, non_blocking=True)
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
             generator: torch.Generator | None = None, filter_config: FilterConfig | None = None) -> "ElboOutput":
        """AESMC ELBO (1/T) Σ_t log Σ_k w_t^k of sequences, with the REINFORCE surrogate (paper §4.3).

        Args:
            pixels: ``[*B, T, H, W, 3]`` uint8 or ``[*B, T, 3, H, W]`` float.
            actions: ``[*B, T]`` (a_{t-1} for frame t; the first is ignored by convention 0),
                iff ``num_actions > 0``.

        Keyword Args:
            num_particles: K (default ``config.num_particles``).
            alpha: soft-resampling α (default as :meth:`filter_step`).
            generator: random generator (determinism by seed).
            filter_config: the filter's settings (default ``model.filter_config``; the trainer
                passes the paper's, ``FilterConfig()``, and its warm-up's).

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
        belief = self.init_belief(batch, num_particles, filter_config=filter_config)
        # the encoder sees x_t alone: the whole sequence goes through it in one batch (forward and
        # backward), ~1.7x faster here than T batches of B images
        x = as_image(px, self.config.image_size).to(self._device(), non_blocking=True)  # [*B, T, 3, S, S]
        cells, slots = self._encode(x)
        at = lambda nt, t: type(nt)(*(f.select(time_dim, t) for f in nt))  # noqa: E731  frame t of a NamedTuple
        terms, surrogate = [], []
        for t in range(T):  # a loop over time only
            a = None if actions is None else torch.as_tensor(actions).select(time_dim, t)
            belief, out = self.filter_step(belief, x.select(time_dim, t), a, alpha=alpha, generator=generator,
                                           filter_config=filter_config, _encoded=(at(cells, t), at(slots, t)))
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

    # ------------------------------------------------------------------------- checkpoints
    def save(self, path) -> Path:
        """Write both configs and the weights to ``path`` atomically (a temporary file, then a rename;
        the temporary files that killed writers of ``path`` left are removed first)."""
        import os

        from .data import remove_stale_temporaries

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(path.parent, names=[path.name])
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        torch.save({"format": "torchrl_swb.SWBWorldModel", "version": CHECKPOINT_VERSION,
                    "config": self.config.to_dict(), "filter_config": self.filter_config.to_dict(),
                    "state_dict": self.state_dict()}, tmp)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path, *, config: SWBConfig | None = None, filter_config: FilterConfig | None = None,
             map_location="cpu") -> "SWBWorldModel":
        """Load a checkpoint written by :meth:`save` (weights only: no pickled code is run).

        A version-1 file (one config holding every switch) is migrated: its inference switches
        become the model's ``filter_config`` (:func:`~torchrl_swb.config.migrate_v1_config`).

        Keyword Args:
            config: the architecture the file must have (a check; ``None``: the file's).
            filter_config: replaces the file's filter settings (``None``: the file's).

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: a file of another format or version (one that needs pickled code
                included), without its config or weights, a config other than ``config``, weights
                with missing, unexpected or reshaped entries, or a non-finite weight; the message
                names the file and what is wrong.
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
        version = ckpt.get("version")
        if version == 1:
            if not isinstance(ckpt.get("config"), dict):
                raise ValueError(f"checkpoint {str(path)!r} lacks its 'config' entry")
            saved, saved_filter = migrate_v1_config(ckpt["config"])
        elif version == CHECKPOINT_VERSION:
            if not isinstance(ckpt.get("config"), dict) or not isinstance(ckpt.get("filter_config"), dict):
                raise ValueError(f"checkpoint {str(path)!r} lacks its 'config' or 'filter_config' entry")
            saved, saved_filter = SWBConfig.from_dict(ckpt["config"]), FilterConfig.from_dict(ckpt["filter_config"])
        else:
            raise ValueError(f"checkpoint {str(path)!r} has version {version}, this code reads 1 and {CHECKPOINT_VERSION}")
        if config is not None and config != saved:
            diff = {k: (v, getattr(config, k)) for k, v in saved.to_dict().items() if getattr(config, k) != v}
            raise ValueError(f"checkpoint {str(path)!r} has another config (saved, asked): {diff}")
        model = cls(saved, saved_filter if filter_config is None else filter_config)
        load_weights(model, ckpt.get("state_dict"), path)
        return model

    @classmethod
    def from_pretrained(cls, name: str, **kwargs) -> "SWBWorldModel":
        """A shipped checkpoint by name, e.g. ``"branching_sprites"`` (``checkpoints/NAME.pt``, installed as
        the package data of ``torchrl_swb.checkpoints``; the names: :func:`torchrl_swb.pretrained.list_pretrained`)."""
        from .pretrained import checkpoint_path, list_pretrained

        if name in list_pretrained():
            return cls.load(checkpoint_path(name), **kwargs)
        available = [n for n in list_pretrained() if _is_swb_checkpoint(n)]
        raise ValueError(f"no pretrained model named {name!r}; available: {available}")


#: Steps the SPACE curriculum's background takes on each frame (see SWBWorldModel.space_loss).
BACKGROUND_CURRICULUM_STEPS = 4


def _is_swb_checkpoint(name: str) -> bool:
    """Whether the shipped checkpoint ``name`` is in this installation and holds an SWBWorldModel
    (not a baseline's or a probe's)."""
    from .pretrained import checkpoint_path

    try:
        ckpt = torch.load(checkpoint_path(name), map_location="cpu", weights_only=True)
    except Exception:  # an unknown name, a missing file, not a torch file
        return False
    return isinstance(ckpt, dict) and ckpt.get("format") == "torchrl_swb.SWBWorldModel"


def load_weights(module: nn.Module, state_dict, path) -> None:
    """``module.load_state_dict(state_dict)`` for a file's weights, refusing with a ValueError that
    names ``path`` what the strict load would refuse with a RuntimeError (missing, unexpected or
    reshaped entries) and what it would take silently: a NaN or infinite entry (the first named)."""
    where = f"checkpoint {str(path)!r}"
    if not isinstance(state_dict, dict):
        raise ValueError(f"{where} lacks its weights (a state_dict entry)")
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    if missing or unexpected:
        raise ValueError(f"{where} does not fit this model: missing keys {missing}, unexpected keys {unexpected}")
    shape = lambda v: tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__  # noqa: E731
    reshaped = {k: (shape(state_dict[k]), shape(v)) for k, v in expected.items()
                if isinstance(v, torch.Tensor) and shape(state_dict[k]) != shape(v)}
    if reshaped:
        raise ValueError(f"{where} does not fit this model: entries of other shapes (saved, model) {reshaped}")
    for name, value in state_dict.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{where} holds non-finite weights: {name!r} has NaN or inf entries")
    module.load_state_dict(state_dict)


class ElboOutput(NamedTuple):
    """``loss`` (scalar to minimise), ``elbo`` ``[*B]`` (1/T Σ_t terms), ``terms`` ``[*B, T]``, final ``belief``."""

    loss: torch.Tensor
    elbo: torch.Tensor
    terms: torch.Tensor
    belief: TensorDict
