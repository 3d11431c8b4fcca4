"""Sizes and switches of the SWB world model (seed appendix "Hyper-Parameters").

Example:
    >>> from torchrl_swb.config import SWBConfig
    >>> cfg = SWBConfig.sprites()
    >>> (cfg.num_files, cfg.grid_size, cfg.sigma, cfg.background)
    (4, 8, 0.05, False)
    >>> SWBConfig.maze().replace(num_files=6).num_files
    6
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class SWBConfig:
    """Every size and switch of :class:`~torchrl_swb.model.SWBWorldModel`.

    Paper values (appendix table) are the defaults of the presets; the ``tiny`` preset is for tests.
    """

    # --- image and encoder (appendix "Image Encoder") -------------------------------------------
    image_size: int = 64  #: side S of the square RGB input
    grid_size: int = 8  #: G: the encoder's G x G cells
    num_slots: int = 8  #: M: top-M cells by presence become slots (+ the null slot)
    slot_nms_radius: float = 0.0  #: > 0: a cell within this of a stronger cell's centre is no slot (not in the paper)
    feature_dim: int = 64  #: per-cell feature size of the encoder
    encoder_channels: tuple[int, ...] = (32, 64, 64)  #: CNN channels (one stride-2 conv each)
    min_scale: float = 0.05  #: smallest box side (fraction of the image) the encoder proposes
    max_scale: float = 0.25  #: largest box side (fraction of the image) the encoder proposes
    space_prior_presence: float = 0.1  #: SPACE curriculum: prior presence probability
    glimpse_alpha_init: float = -3.0  #: initial bias of the decoded alpha logit (glimpses start faint)
    what_from_glimpse: bool = False  #: True: each cell's z_what also reads a CNN encoding of the image crop at its box, as SPACE infers z_what (off: from the cell's features only; not in the paper)
    # --- object files (appendix table) ----------------------------------------------------------
    num_files: int = 4  #: N: object files per particle
    what_dim: int = 32  #: size of the `what` attribute
    dynamics_dim: int = 8  #: size of the `dynamics` attribute
    hidden_dim: int = 128  #: RNN hidden state size
    glimpse_size: int = 16  #: glimpse crop side in pixels
    glimpse_dim: int = 128  #: glimpse encoding size
    mlp_dim: int = 128  #: width of the prior / posterior / interaction MLPs
    match_dim: int = 64  #: width of the file-slot matching MLPs
    prior_init_std: float = 1.0  #: std of the prior at initialisation (its means start at residual 0)
    prior_velocity_init_std: float = 0.1  #: ... except velocity: a broad one makes imagined files fly away
    prior_velocity_max: float = 0.0  #: > 0: the prior's velocity mean is squashed into (-c, c) per axis, c tanh(v / c) (not in the paper)
    imagination_velocity_std: float = 0.0  #: > 0: a file hidden at t-1 keeps its velocity plus N(0, s^2) per step, not the learned prior's (not in the paper)
    imagination_velocity_std_y: float = 0.0  #: > 0: with imagination_velocity_std, the std along y (s then along x): a world whose hidden objects keep their x speed and branch in y; 0 = s on both axes (not in the paper)
    prior_velocity_max_std: float = 0.0  #: > 0: the prior's velocity std is softly capped here, s c / (s + c) (not in the paper)
    dynamics_sees_visibility: bool = True  #: False: the file interaction, prior / posterior heads and RNN get z^vis = 1 for every active file, so a hidden file is imagined by the dynamics learned on visible steps (matching still sees z^vis; not in the paper)
    clamp_position: bool = False  #: positions are clamped to [-1, 1] per axis after each step (y only with wrap_x): a world with walls, where an imagined file must not drift out of the frame (the maze's learned prior took hidden files to x, y ~ 25; not in the paper)
    wrap_x: bool = False  #: positions wrap in x (period 2, [-1, 1)): a world whose objects leave at the right border and re-enter at the left, as Branching Sprites (not in the paper)
    velocity_smoothing: float = 0.0  #: β in (0, 1): each file keeps a bias-corrected running mean of its velocity over consecutive visible steps (steps > 0.5 per axis skipped as jumps), and with imagination_velocity_std > 0 a hidden file moves on at that mean instead of its last velocity (not in the paper)
    reentry_velocity_std: float = 0.0  #: > 0: a file hidden at t-1 and visible at t has velocity std max(s, c) in p(z | z^vis = 1): it may re-emerge away from its imagined place (not in the paper)
    reentry_velocity_std_y: float = 0.0  #: > 0: c along y only (reentry_velocity_std then along x), for a world whose hidden objects drift in y more than in x; 0 = the same c on both axes (not in the paper)
    imagination_keeps_appearance: bool = False  #: True: a file hidden at t-1 and imagined at t keeps its depth, scale and `what` (the prior mean without its residual, no noise); its re-emergence is still scored under the learned prior (not in the paper)
    posterior_init_std: float = 0.1  #: std of the posterior at initialisation (its means start at residual 0)
    # --- background (appendix "Background") -----------------------------------------------------
    background: bool = False  #: the background module (off for sprites, on for maze and 3D)
    background_dim: int = 16  #: background state size
    background_posterior_reads_state: bool = True  #: False: q(z^bg_t | x_t) without z^bg_{t-1} (the prior keeps it): the inferred background cannot drift over an episode (not in the paper)
    background_grid: int = 0  #: 0: z^bg a vector (paper); s > 0: a spatial [background_dim / s², s, s] map with convolutional prior / posterior (not in the paper; the maze's random walls)
    background_context_dim: int = 32  #: per-file background context size
    # --- likelihood and SMC ---------------------------------------------------------------------
    compositing: str = "depth"  #: "depth" (paper: depth-weighted mix) or "sum" (duplicates add up; not the paper's)
    sigma: float = 0.05  #: fixed std of the Gaussian pixel likelihood ("Reconstruction Sigma")
    num_particles: int = 10  #: K used in training
    alpha: float = 0.6  #: soft-resampling trade-off in training (1 = plain resampling)
    hidden_lineage: str = "joint"  #: "joint" (paper): resampling copies whole particles; "own": in eval mode a file hidden in a particle and in its ancestor, with the same id, keeps its own particle's state, so hidden objects keep K imagined trajectories (``belief.keep_hidden_lineage``; not in the paper)
    # --- switches for baselines and ablations ---------------------------------------------------
    object_permanence: bool = True  #: off: a file is deleted when its object turns invisible
    match_interaction: bool = True  #: off: matching without the interaction summary
    use_glimpse: bool = True  #: off: files are updated from the matched slot directly
    invisibility_counter: bool = False  #: free the longest-invisible file when capacity is full
    num_actions: int = 0  #: > 0: one-hot actions condition the dynamics (the agent's object)
    visibility_signal: str = "vimco"  #: REINFORCE signal of z^vis: "vimco" (leave-one-out) or "flip" (re-render flipped)
    match_collision_penalty: float = 0.0  #: > 0: nats off log p(m) of a visible file per other visible file on its slot (not in the paper)
    match_collision_radius: float = 0.0  #: > 0: visible files closer than this also collide (same object, other slot)
    new_id_log_prior: float = 0.0  #: <= 0: log p(i) of a file taking a new id (a birth), carried ids 0 (w^ID; the paper leaves p(i) open)
    match_distance_scale: float = 0.0  #: τ > 0: the match proposal q(m) of a file visible at t-1 gets −d² / (2τ²) on each real slot's logit, d the distance from the file's predicted position (position + velocity) to the slot's centre; the weight keeps p(m) / q(m), so the SMC stays exact (not in the paper)
    match_distance_mix: float = 0.0  #: ε in [0, 1): with a distance term, q(m) = (1 − ε) q_distance(m) + ε q_learned(m), a defensive mixture that keeps proposing far slots (an object that jumps, e.g. wraps at a border; not in the paper)
    match_distance_scale_hidden: float = 0.0  #: τ_h > 0: the same term for a file hidden at t-1, from its imagined position (wider: imagination drifts; not in the paper)
    match_distance_scale_hidden_y: float = 0.0  #: > 0: τ_h along y only (τ_h then along x): an anisotropic term for a hidden file, whose imagined x is sure (constant speed) and y not (branches); 0 = τ_h on both axes (not in the paper)
    match_unclaimed_bonus: float = 0.0  #: b > 0: the match logits of a file not visible at t-1 (hidden or inactive) get +b·presence on each real slot that no file visible at t-1 in its particle explains (none predicted within match_unclaimed_radius): a proposal that looks for returning and new objects where the carried files are not; the weight keeps p(m) / q(m) (not in the paper)
    match_unclaimed_radius: float = 0.2  #: the radius of match_unclaimed_bonus: a slot within it of a visible file's predicted position is claimed
    match_what_scale: float = 0.0  #: σ_w > 0: the match logits of a file hidden at t-1 also get −mean_d (w_slot − w_file)² / (2σ_w²), its remembered `what` against each slot's (re-identification by appearance; not in the paper)
    match_exclusive: bool = False  #: a slot drawn by several files goes to the one of highest q; the others get the null slot (not in the paper)
    match_carried_first: bool = False  #: with match_exclusive: a slot drawn by several files goes first to a file visible at t-1, then to a hidden one, then to an inactive one (a carried id before a birth), ties by q (not in the paper)
    null_slot_invisible: bool = False  #: a file matched to the null slot is invisible, q(z^vis=1 | m=0) = 0 (not in the paper)
    matched_slot_visible: bool = False  #: a file matched to a real slot is visible, q(z^vis=1 | m>0) = 1 (not in the paper; on during TrainConfig.visibility_warmup_iterations)

    def __post_init__(self) -> None:
        if not 0.0 <= self.velocity_smoothing < 1.0:
            raise ValueError(f"velocity_smoothing must be in [0, 1), got {self.velocity_smoothing!r}")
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
        if not 0.0 <= self.match_distance_mix < 1.0:
            raise ValueError(f"match_distance_mix must be in [0, 1), got {self.match_distance_mix!r}")
        for name in ("match_what_scale", "match_distance_scale", "match_distance_scale_hidden", "match_distance_scale_hidden_y",
                     "imagination_velocity_std", "imagination_velocity_std_y",
                     "prior_velocity_max", "reentry_velocity_std", "reentry_velocity_std_y", "prior_velocity_max_std",
                     "slot_nms_radius"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.hidden_lineage not in ("joint", "own"):
            raise ValueError(f"hidden_lineage must be 'joint' or 'own', got {self.hidden_lineage!r}")
        if self.compositing not in ("depth", "sum"):
            raise ValueError(f"compositing must be 'depth' or 'sum', got {self.compositing!r}")
        if self.visibility_signal not in ("vimco", "flip"):
            raise ValueError(f"visibility_signal must be 'vimco' or 'flip', got {self.visibility_signal!r}")
        if not self.new_id_log_prior <= 0:
            raise ValueError(f"new_id_log_prior must be <= 0 (a log prior), got {self.new_id_log_prior!r}")
        if self.num_actions < 0:
            raise ValueError(f"num_actions must be >= 0, got {self.num_actions}")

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
