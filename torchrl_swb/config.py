"""The two configurations of the SWB world model: its architecture and how its filter runs.

:class:`SWBConfig` is what the weights depend on (the paper's sizes, appendix "Hyper-Parameters",
and the named departures the shipped models were trained with); :class:`FilterConfig` is how
:meth:`~torchrl_swb.model.SWBWorldModel.filter_step` uses a trained model (proposal shaping,
imagination, lineage, geometry). A checkpoint stores both, under their own names.

Example:
    >>> from torchrl_swb.config import FilterConfig, SWBConfig
    >>> cfg = SWBConfig.sprites()
    >>> (cfg.num_files, cfg.grid_size, cfg.sigma, cfg.background)
    (4, 8, 0.05, False)
    >>> SWBConfig.maze().replace(num_files=6).num_files
    6
    >>> FilterConfig(imagination_velocity_std=0.02).imagination_velocity_std   # a number: both axes
    (0.02, 0.02)
"""
from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass


#: SWBConfig fields that are not in the paper (each is measured in docs/experiments/; the shipped
#: models were trained with the values their checkpoint stores). Everything else is the paper's.
DEPARTURES = (
    "slot_nms_radius", "prior_velocity_max", "prior_velocity_max_std", "background_posterior_reads_state", "background_grid",
    "visibility_signal", "match_collision_penalty", "match_collision_radius", "new_id_log_prior",
    "match_exclusive", "null_slot_invisible", "prior_velocity_components", "appearance_clock_dim",
    "branch_motion",
)


@dataclass(frozen=True)
class SWBConfig:
    """The architecture of :class:`~torchrl_swb.model.SWBWorldModel`: what its weights depend on.

    The paper's sizes (appendix table; the presets) and the departures the shipped models were
    trained with (:data:`DEPARTURES`, each marked "not in the paper"). How the filter *uses* a
    trained model (proposal shaping, imagination, lineage, geometry) is a :class:`FilterConfig`.
    A model's config is fixed when it is built.
    """

    # --- image and encoder (appendix "Image Encoder") -------------------------------------------
    image_size: int = 64  #: side S of the square RGB input
    grid_size: int = 8  #: G: the encoder's G x G cells
    num_slots: int = 8  #: M: top-M cells by presence become slots (+ the null slot)
    feature_dim: int = 64  #: per-cell feature size of the encoder
    encoder_channels: tuple[int, ...] = (32, 64, 64)  #: CNN channels (one stride-2 conv each)
    min_scale: float = 0.05  #: smallest box side (fraction of the image) the encoder proposes
    max_scale: float = 0.25  #: largest box side (fraction of the image) the encoder proposes
    space_prior_presence: float = 0.1  #: SPACE curriculum: prior presence probability
    # --- object files (appendix table) ----------------------------------------------------------
    num_files: int = 4  #: N: object files per particle
    what_dim: int = 32  #: size of the `what` attribute
    dynamics_dim: int = 8  #: size of the `dynamics` attribute
    hidden_dim: int = 128  #: RNN hidden state size
    glimpse_size: int = 16  #: glimpse crop side in pixels
    glimpse_dim: int = 128  #: glimpse encoding size
    mlp_dim: int = 128  #: width of the prior / posterior / interaction MLPs
    match_dim: int = 64  #: width of the file-slot matching MLPs
    # --- background (appendix "Background") -----------------------------------------------------
    background: bool = False  #: the background module (off for sprites, on for maze and 3D)
    background_dim: int = 16  #: background state size
    background_context_dim: int = 32  #: per-file background context size
    # --- likelihood and SMC in training ---------------------------------------------------------
    sigma: float = 0.05  #: fixed std of the Gaussian pixel likelihood ("Reconstruction Sigma")
    num_particles: int = 10  #: K used in training
    alpha: float = 0.6  #: soft-resampling trade-off in training (1 = plain resampling)
    num_actions: int = 0  #: > 0: one-hot actions condition the dynamics (the agent's object)
    # --- switches of the baselines and ablations (paper §6) -------------------------------------
    object_permanence: bool = True  #: off: a file is deleted when its object turns invisible (GSWM-like)
    match_interaction: bool = True  #: off: matching without the interaction summary (No-Match-Interaction)
    use_glimpse: bool = True  #: off: files are updated from the matched slot directly (No-Glimpse)
    # --- initialisation (the paper leaves it open) ----------------------------------------------
    glimpse_alpha_init: float = -3.0  #: offset of the decoded alpha logit (glimpses start faint)
    prior_init_std: float = 1.0  #: std of the prior at initialisation (its means start at residual 0)
    prior_velocity_init_std: float = 0.1  #: ... except velocity: a broad one makes imagined files fly away
    posterior_init_std: float = 0.1  #: std of the posterior at initialisation (its means start at residual 0)
    # --- departures from the paper the shipped models are trained with (DEPARTURES; 0 / False = off)
    slot_nms_radius: float = 0.0  #: > 0: a cell within this of a stronger cell's centre is no slot
    prior_velocity_max: float = 0.0  #: > 0: the prior's velocity mean is squashed into (-c, c) per axis, c tanh(v / c)
    prior_velocity_max_std: float = 0.0  #: > 0: the prior's velocity std is softly capped here, s c / (s + c)
    background_posterior_reads_state: bool = True  #: False: q(z^bg_t | x_t) without z^bg_{t-1} (the prior keeps it)
    background_grid: int = 0  #: 0: z^bg a vector (paper); s > 0: a spatial [background_dim / s², s, s] map (the maze's random walls)
    visibility_signal: str = "vimco"  #: REINFORCE signal of z^vis: "vimco" (the paper's leave-one-out) or "flip" (re-render flipped)
    match_collision_penalty: float = 0.0  #: > 0: nats off log p(m) of a visible file per other visible file on its slot
    match_collision_radius: float = 0.0  #: > 0: visible files closer than this also collide (same object, other slot)
    new_id_log_prior: float = 0.0  #: <= 0: log p(i) of a file taking a new id (a birth), carried ids 0 (w^ID; the paper leaves p(i) open)
    match_exclusive: bool = False  #: a slot drawn by several files goes to the one of highest q; the others get the null slot
    null_slot_invisible: bool = False  #: a file matched to the null slot is invisible, q(z^vis=1 | m=0) = 0
    prior_velocity_components: int = 1  #: M: the prior's velocity is a mixture of M diagonal Gaussians, learned by the ELBO (1: the paper's single Gaussian); M > 1 lets K particles of a hidden file split at a branch
    appearance_clock_dim: int = 0  #: > 0: a hidden file's `what` follows a learned per-file recurrent predictor of this state size (:class:`~torchrl_swb.nn.dynamics.AppearanceClock`, fitted after pretraining by :func:`~torchrl_swb.refit.fit_appearance_clock`); 0: the paper's prior
    branch_motion: int = 0  #: B > 0: a hidden file's position follows one of B learned recurrent trajectories, its branch drawn once per hidden phase (:class:`~torchrl_swb.nn.dynamics.BranchMotion`, fitted after pretraining by :func:`~torchrl_swb.refit.fit_branch_motion`); 0: the file prior imagines the position (the paper)
    branch_motion_dim: int = 64  #: C: the state size of each branch of :class:`~torchrl_swb.nn.dynamics.BranchMotion` (used when ``branch_motion`` > 0)
    branch_motion_kind: str = "phase"  #: "phase": :class:`~torchrl_swb.nn.dynamics.BranchMotion` (B branches, one drawn per hidden phase); "step": :class:`~torchrl_swb.nn.dynamics.StepMotion` (a mixture of B components over every hidden step's move)
    branch_motion_context: int = 0  #: "step" only: g > 0 feeds the motion a g × g crop of the background image around the file (needs ``background``); 0: positions only
    branch_motion_context_size: float = 0.5  #: the side of that crop as a fraction of the image
    branch_motion_what: bool = False  #: "step" only: the motion also reads the file's `what` at every step (so objects that look different can move differently)

    def __post_init__(self) -> None:
        if not isinstance(self.background_grid, int) or self.background_grid < 0:
            raise ValueError(f"background_grid must be an int >= 0, got {self.background_grid!r}")
        if self.background_grid and self.background_dim % self.background_grid**2:
            raise ValueError(f"background_dim must be a multiple of background_grid**2 = {self.background_grid**2}, "
                             f"got {self.background_dim}")
        for name in ("image_size", "grid_size", "num_slots", "num_files", "what_dim", "dynamics_dim",
                     "hidden_dim", "glimpse_size", "glimpse_dim", "mlp_dim", "match_dim", "num_particles"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.num_slots > self.grid_size**2:
            raise ValueError(f"num_slots must be <= grid_size**2 = {self.grid_size**2}, got {self.num_slots}")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")
        for name in ("prior_velocity_max", "prior_velocity_max_std", "slot_nms_radius"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.visibility_signal not in ("vimco", "flip"):
            raise ValueError(f"visibility_signal must be 'vimco' or 'flip', got {self.visibility_signal!r}")
        if not self.new_id_log_prior <= 0:
            raise ValueError(f"new_id_log_prior must be <= 0 (a log prior), got {self.new_id_log_prior!r}")
        if not isinstance(self.num_actions, int) or isinstance(self.num_actions, bool) or self.num_actions < 0:
            raise ValueError(f"num_actions must be an int >= 0, got {self.num_actions!r}")
        M = self.prior_velocity_components
        if not isinstance(M, int) or isinstance(M, bool) or M < 1:
            raise ValueError(f"prior_velocity_components must be an int >= 1, got {M!r}")
        C = self.appearance_clock_dim
        if not isinstance(C, int) or isinstance(C, bool) or C < 0:
            raise ValueError(f"appearance_clock_dim must be an int >= 0, got {C!r}")
        for name, lo in (("branch_motion", 0), ("branch_motion_dim", 1), ("branch_motion_context", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
        if self.branch_motion_kind not in ("phase", "step"):
            raise ValueError(f"branch_motion_kind must be 'phase' or 'step', got {self.branch_motion_kind!r}")
        if self.branch_motion_what and self.branch_motion_kind != "step":
            raise ValueError("branch_motion_what needs branch_motion_kind='step' (BranchMotion reads positions only)")
        if self.branch_motion_context and self.branch_motion_kind != "step":
            raise ValueError("branch_motion_context > 0 needs branch_motion_kind='step' (BranchMotion reads no context)")
        if self.branch_motion_context and not self.background:
            raise ValueError("branch_motion_context > 0 needs background=True (the context is a crop of the background image)")
        if not 0 < self.branch_motion_context_size <= 2:
            raise ValueError(f"branch_motion_context_size must be in (0, 2], got {self.branch_motion_context_size!r}")

    def departures(self) -> dict:
        """The departures from the paper this config takes: ``{field: value}`` of the :data:`DEPARTURES`
        that are on (not at their default, which is the paper's behaviour).

        Example:
            >>> SWBConfig.sprites(match_exclusive=True, sigma=0.1).departures()
            {'match_exclusive': True}
        """
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        return {k: getattr(self, k) for k in DEPARTURES if getattr(self, k) != defaults[k]}

    def replace(self, **changes) -> "SWBConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SWBConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown SWBConfig fields {unknown}")
        d = dict(d)
        if "encoder_channels" in d:
            d["encoder_channels"] = tuple(d["encoder_channels"])
        return cls(**d)

    # --- presets (appendix table) -------------------------------------------------------------------
    @classmethod
    def sprites(cls, **changes) -> "SWBConfig":
        """2D Branching Sprites: N = 4, G = 8, background off, σ = 0.05."""
        return cls(**changes)

    @classmethod
    def maze(cls, **changes) -> "SWBConfig":
        """2D Maze: N = 8, G = 16, background on, σ = 0.075, the agent's 5 moves in the dynamics."""
        base = dict(num_files=8, grid_size=16, num_slots=12, background=True, sigma=0.075, num_actions=5,
                    encoder_channels=(32, 64))
        return cls(**{**base, **changes})

    @classmethod
    def foodchase(cls, **changes) -> "SWBConfig":
        """3D Food Chase: N = 8, G = 16, background on, σ = 0.1, the agent's 9 actions in the dynamics."""
        base = dict(num_files=8, grid_size=16, num_slots=12, background=True, sigma=0.1, num_actions=9,
                    encoder_channels=(32, 64))
        return cls(**{**base, **changes})

    @classmethod
    def tiny(cls, **changes) -> "SWBConfig":
        """Small sizes for tests: 32 x 32 images, N = 3, K = 4."""
        base = dict(image_size=32, grid_size=4, num_slots=4, feature_dim=16, encoder_channels=(8, 16, 16),
                    num_files=3, what_dim=8, dynamics_dim=4, hidden_dim=16, glimpse_size=8, glimpse_dim=16,
                    mlp_dim=32, match_dim=16, background_dim=4, background_context_dim=8, num_particles=4)
        return cls(**{**base, **changes})


def _pair(name: str, value) -> tuple[float, float]:
    """``value`` as an (x, y) pair of floats >= 0: a number means both axes; both 0 = off."""
    number = lambda v: isinstance(v, numbers.Real) and not isinstance(v, bool)  # noqa: E731
    if number(value):
        value = (value, value)
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2 \
            or not all(number(v) for v in value):
        raise ValueError(f"{name} must be a number or an (x, y) pair of numbers, got {value!r}")
    x, y = (float(v) for v in value)
    if not (x >= 0 and y >= 0) or ((x > 0) != (y > 0)):
        raise ValueError(f"{name} must be (0, 0) (off) or two numbers > 0, got {value!r}")
    return (x, y)


#: FilterConfig fields that are (x, y) pairs.
_PAIRS = ("match_distance_scale_hidden", "imagination_velocity_std", "reentry_velocity_std")


@dataclass(frozen=True)
class FilterConfig:
    """How :meth:`~torchrl_swb.model.SWBWorldModel.filter_step` uses a trained model (no weight
    depends on these). The defaults are the paper's filter; each other value is a departure (not in
    the paper) chosen on validation episodes per world and stored in the shipped checkpoint
    (``model.filter_config``). Proposal settings keep the SMC exact: the weight holds p / q of the
    proposal used. Pairs are (x, y); a number sets both axes.

    Example:
        >>> fc = FilterConfig(match_distance_scale=0.5, wrap_x=True)
        >>> fc.replace(hidden_lineage="own").hidden_lineage, fc.match_distance_scale_hidden
        ('own', (0.0, 0.0))
        >>> FilterConfig(reentry_velocity_std=(0.3, 0.0))
        Traceback (most recent call last):
        ...
        ValueError: reentry_velocity_std must be (0, 0) (off) or two numbers > 0, got (0.3, 0.0)
    """

    # --- resampling and the files' lineage ------------------------------------------------------
    hidden_lineage: str = "joint"  #: "joint" (paper): resampling copies whole particles; "own": in eval mode a file hidden in a particle and in its ancestor, with the same id, keeps its own particle's state, so hidden objects keep K imagined trajectories (``belief.keep_hidden_lineage``)
    invisibility_counter: bool = False  #: free the longest-invisible file when every file is taken
    max_hidden_steps: int = 0  #: H > 0: a file hidden (active, not visible) for more than H consecutive steps is retired, its id freed and its state reset as by the deletion rules (a returning object then takes a new id); bounds imagination over long episodes. 0: never (the paper: a file stays until its object returns)
    # --- the match proposal q(m) ----------------------------------------------------------------
    match_distance_scale: float = 0.0  #: τ > 0: q(m) of a file visible at t-1 gets −d² / (2τ²) on each real slot's logit, d from the file's predicted position (position + velocity) to the slot's centre
    match_distance_scale_hidden: tuple[float, float] = (0.0, 0.0)  #: (τ_x, τ_y) > 0: the same term for a file hidden at t-1, from its imagined position (wider: imagination drifts)
    match_unclaimed_bonus: float = 0.0  #: b > 0: q(m) of a file not visible at t-1 gets +b·presence on each real slot no file visible at t-1 in its particle explains (none predicted within match_unclaimed_radius)
    match_unclaimed_radius: float = 0.2  #: the radius of match_unclaimed_bonus: a slot within it of a visible file's predicted position is claimed
    match_carried_first: bool = False  #: with a model trained with match_exclusive: a contested slot goes first to a file visible at t-1, then to a hidden one, then to an inactive one (a carried id before a birth), ties by q
    # --- imagination of hidden files ------------------------------------------------------------
    imagination_velocity_std: tuple[float, float] = (0.0, 0.0)  #: (s_x, s_y) > 0: a file hidden at t-1 keeps its (smoothed) velocity plus N(0, s²) per step, not the learned prior's; (0, 0): the learned prior
    velocity_smoothing: float = 0.0  #: β in [0, 1): each file keeps a bias-corrected running mean of its velocity over consecutive visible steps (steps > 0.5 per axis skipped as jumps), what a hidden file moves on at with imagination_velocity_std and what the match distance predicts from
    imagination_keeps_appearance: bool = False  #: a file hidden at t-1 keeps its depth, scale and `what` (the prior mean without its residual, no noise); its re-emergence is still scored under the learned prior
    reentry_velocity_std: tuple[float, float] = (0.0, 0.0)  #: (c_x, c_y) > 0: a file hidden at t-1 and visible at t has velocity std max(s, c) in p(z | z^vis = 1): it may re-emerge away from its imagined place
    # --- geometry of the world ------------------------------------------------------------------
    wrap_x: bool = False  #: positions wrap in x (period 2, [-1, 1)): objects leave at the right border and re-enter at the left, as Branching Sprites
    clamp_position: bool = False  #: positions are clamped to [-1, 1] per axis after each step (y only with wrap_x): a world with walls
    # --- training ---------------------------------------------------------------------------------
    visibility_from_match: bool = False  #: a file is visible iff matched to a real slot, q(z^vis = 1 | m) = [m > 0] (the trainer's TrainConfig.visibility_warmup_iterations)

    def __post_init__(self) -> None:
        for name in _PAIRS:
            object.__setattr__(self, name, _pair(name, getattr(self, name)))
        if self.hidden_lineage not in ("joint", "own"):
            raise ValueError(f"hidden_lineage must be 'joint' or 'own', got {self.hidden_lineage!r}")
        if isinstance(self.velocity_smoothing, bool) or not isinstance(self.velocity_smoothing, numbers.Real) \
                or not 0.0 <= self.velocity_smoothing < 1.0:
            raise ValueError(f"velocity_smoothing must be in [0, 1), got {self.velocity_smoothing!r}")
        if isinstance(self.max_hidden_steps, bool) or not isinstance(self.max_hidden_steps, numbers.Integral) \
                or self.max_hidden_steps < 0:
            raise ValueError(f"max_hidden_steps must be an int >= 0 (0 = never retire), got {self.max_hidden_steps!r}")
        object.__setattr__(self, "max_hidden_steps", int(self.max_hidden_steps))
        for name in ("match_distance_scale", "match_unclaimed_bonus", "match_unclaimed_radius"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not value >= 0:
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        for f in dataclasses.fields(self):
            if f.type == "bool" and not isinstance(getattr(self, f.name), bool):
                raise ValueError(f"{f.name} must be True or False, got {getattr(self, f.name)!r}")

    def replace(self, **changes) -> "FilterConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {k: list(v) if k in _PAIRS else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "FilterConfig":
        """From :meth:`to_dict` (or a yaml block); an unknown name is refused, listing the known ones."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown FilterConfig fields {unknown}; known: {sorted(known)}")
        return cls(**d)


#: Version-1 checkpoints (one SWBConfig with every switch) -> today's two configs: the fields that
#: moved to FilterConfig, the three ``_y`` companions that became pairs, and the fields deleted
#: because no shipped model or result used them (their measurements are in docs/experiments/).
_V1_FILTER_FIELDS = ("hidden_lineage", "invisibility_counter", "match_distance_scale", "match_unclaimed_bonus",
                     "match_unclaimed_radius", "match_carried_first", "velocity_smoothing",
                     "imagination_keeps_appearance", "wrap_x", "clamp_position")
_V1_PAIRS = {"match_distance_scale_hidden": "match_distance_scale_hidden_y",
             "imagination_velocity_std": "imagination_velocity_std_y",
             "reentry_velocity_std": "reentry_velocity_std_y"}
_V1_DELETED = {"what_from_glimpse": False, "dynamics_sees_visibility": True, "compositing": "depth",
               "match_distance_mix": 0.0, "match_what_scale": 0.0, "matched_slot_visible": False}


def migrate_v1_config(d: dict) -> tuple[SWBConfig, FilterConfig]:
    """Split a version-1 checkpoint's config dict into ``(SWBConfig, FilterConfig)``.

    A ``_y`` companion of 0 meant "the x value on both axes". A deleted field at a value other than
    the one every shipped model used cannot be represented: refused with its name.

    Example:
        >>> arch, filt = migrate_v1_config({"num_files": 6, "wrap_x": True, "imagination_velocity_std": 0.02,
        ...                                 "imagination_velocity_std_y": 0.15, "reentry_velocity_std": 0.3})
        >>> arch.num_files, filt.wrap_x, filt.imagination_velocity_std, filt.reentry_velocity_std
        (6, True, (0.02, 0.15), (0.3, 0.3))
    """
    d = dict(d)
    filt = {k: d.pop(k) for k in _V1_FILTER_FIELDS if k in d}
    for name, companion in _V1_PAIRS.items():
        x, y = float(d.pop(name, 0.0)), float(d.pop(companion, 0.0))
        filt[name] = (x, y if y > 0 else x) if x > 0 else (0.0, 0.0)
    for name, used in _V1_DELETED.items():
        if name in d and d.pop(name) != used:
            raise ValueError(f"this checkpoint sets {name}, a switch that was removed (it helped no shipped "
                             f"model; see docs/experiments/); it cannot be loaded by this version")
    return SWBConfig.from_dict(d), FilterConfig.from_dict(filt)
