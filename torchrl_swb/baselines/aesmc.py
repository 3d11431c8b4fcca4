"""AESMC, the unstructured-belief baseline (Le et al. 2018; paper §6, "Model and Baselines").

A particle filter whose particles each hold **one** latent vector for the whole scene (no object
files). Per particle k, with h_{t-1} the GRU state (``hidden``), z_t the latent (``latent``),
a_{t-1} the optional one-hot action (``num_actions > 0``) and e_t = CNN(x_t) the image encoding
(computed once per env, shared by the K particles)::

    prior        p(z_t | h_{t-1}, a_{t-1})       = N(MLP_θ([h_{t-1}, a_{t-1}]))
    proposal     q(z_t | h_{t-1}, a_{t-1}, x_t)  = N(MLP_φ([h_{t-1}, a_{t-1}, e_t]))
    likelihood   p(x_t | z_t, h_{t-1})          = N(x_t | DeconvCNN([z_t, h_{t-1}]), σ² I)
    RNN          h_t = GRUCell([z_t, a_{t-1}], h_{t-1})
    increment    Δ_t = log p(x_t | z_t, h_{t-1}) + log p(z_t | h_{t-1}) − log q(z_t | h_{t-1}, x_t)

σ is fixed (0.05 on sprites, as :class:`~torchrl_swb.config.SWBConfig`), the likelihood is
:func:`~torchrl_swb.nn.renderer.gaussian_log_likelihood`. One :meth:`AESMCWorldModel.filter_step`
soft-resamples first (:func:`~torchrl_swb.belief.soft_resample` with α = ``config.alpha`` in
training, 1 in eval mode, exactly as :meth:`~torchrl_swb.model.SWBWorldModel.filter_step`), then
proposes, weighs and normalises; :meth:`AESMCWorldModel.elbo` is the same
``(1/T) Σ_t log Σ_k w_{t-1}^k exp(Δ_t^k)`` as SWB's and returns the same
:class:`~torchrl_swb.model.ElboOutput`, so :func:`torchrl_swb.train.train` trains either model
(with ``TrainConfig(space_iterations=0)``: AESMC has no SPACE curriculum).

Choices the paper leaves open (written down here):

* The GRU reads ``[z_t, a_{t-1}]`` and **not** the image encoding e_t (DVRL feeds it e_t as well):
  then h_t is a deterministic function of the sampled latents and actions only, the same
  transition serves filtering and :meth:`AESMCWorldModel.generate` (prior roll-outs, where there
  is no image), and everything the belief knows about x_t passes through z_t.
* Every latent is continuous and reparameterised: the ELBO needs no REINFORCE term. Ancestor
  indices carry no gradient (the usual AESMC bias; soft-resampled weights do with α < 1).
* The belief is a TensorDict of batch ``[*B, K]``: ``log_weights [*B, K]``, ``latent
  [*B, K, Dz]`` (z_t) and ``hidden [*B, K, Dh]`` (h_t, after the update with z_t); both start at 0.

The paper reads object positions out of AESMC with "a supervised position estimator" trained on
the frozen belief: :class:`PositionProbe` and :func:`fit_probe` (no gradient reaches the model).

Example:
    >>> import torch
    >>> from torchrl_swb.baselines import AESMCConfig, AESMCWorldModel
    >>> _ = torch.manual_seed(0)
    >>> model = AESMCWorldModel(AESMCConfig.tiny())
    >>> belief = model.init_belief([2], num_particles=3)          # 2 envs, K = 3
    >>> pixels = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    >>> belief, out = model.filter_step(belief, pixels)
    >>> belief["latent"].shape, out.elbo_term.shape
    (torch.Size([2, 3, 8]), torch.Size([2]))
    >>> torch.allclose(out.log_increment, out.log_likelihood + out.log_prior - out.log_proposal)
    True
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from .. import keys
from ..belief import gather_particles, normalize_log_weights, soft_resample
from ..config import SWBConfig
from ..model import ElboOutput, as_image, load_weights
from ..nn.renderer import gaussian_log_likelihood

__all__ = [
    "LATENT",
    "AESMCConfig",
    "AESMCStepOutput",
    "AESMCWorldModel",
    "PositionProbe",
    "save_probe",
    "load_probe",
    "ProbeOutput",
    "ProbeLoss",
    "ProbeFit",
    "fit_probe",
    "parameter_count",
]

CHECKPOINT_VERSION = 1
CHECKPOINT_FORMAT = "torchrl_swb.AESMCWorldModel"
#: The belief entry of the latent z_t, ``[*B, K, latent_dim]``.
LATENT = "latent"
HIDDEN = keys.HIDDEN  #: the belief entry of the GRU state h_t, ``[*B, K, hidden_dim]``
LOG_WEIGHTS = keys.LOG_WEIGHTS
_LOG_2PI = math.log(2 * math.pi)


def parameter_count(module: nn.Module) -> int:
    """``sum(p.numel() for p in module.parameters())`` (shared parameters counted once).

    >>> parameter_count(torch.nn.Linear(3, 2))
    8
    """
    return sum(p.numel() for p in module.parameters())


def _down_layers(image_size: int) -> int:
    """How many stride-2 layers take ``image_size`` down to a map of side >= 4 (at least 1)."""
    n = 1
    while image_size % 2 ** (n + 1) == 0 and image_size // 2 ** (n + 1) >= 4:
        n += 1
    return n


# ---------------------------------------------------------------------------------- config ---
@dataclass(frozen=True)
class AESMCConfig:
    """Every size and switch of :class:`AESMCWorldModel`.

    The defaults are the sprites preset, the configuration :meth:`matched_to` picks for
    ``SWBConfig.sprites()``: 643,855 parameters against SWB's 642,966 (+0.1 %, both measured with
    ``sum(p.numel() for p in model.parameters())``). :meth:`tiny` is for tests (26,771).

    Example:
        >>> cfg = AESMCConfig.tiny()
        >>> (cfg.image_size, cfg.encoder_channels, cfg.sigma)
        (32, (8, 16, 16), 0.05)
        >>> AESMCConfig.from_dict(cfg.to_dict()) == cfg
        True
        >>> cfg.replace(num_actions=5).num_actions
        5
    """

    image_size: int = 64  #: side S of the square RGB input
    latent_dim: int = 192  #: Dz: the scene latent z_t (matched: N files x their state size, 4 x 48)
    hidden_dim: int = 128  #: Dh: the GRU state h_t (as SWB's per-file RNN)
    embed_dim: int = 128  #: De: size of the image encoding e_t (as SWB's glimpse encoding)
    mlp_dim: int = 128  #: width of the prior and proposal MLPs (two hidden layers each)
    encoder_channels: tuple[int, ...] = (17, 34, 34, 34)  #: encoder CNN widths, one stride-2 conv each
    decoder_channels: tuple[int, ...] = (34, 34, 34, 17)  #: decoder widths, one stride-2 deconv each, then RGB
    min_std: float = 1e-3  #: floor added to softplus for the prior's and the proposal's std
    sigma: float = 0.05  #: fixed std of the Gaussian pixel likelihood (as SWBConfig.sigma)
    num_particles: int = 10  #: K used in training
    alpha: float = 0.6  #: soft-resampling trade-off in training (1 = plain resampling)
    num_actions: int = 0  #: > 0: the one-hot action a_{t-1} enters the prior, the proposal and the GRU

    def __post_init__(self) -> None:
        for name in ("image_size", "latent_dim", "hidden_dim", "embed_dim", "mlp_dim", "num_particles"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        for name in ("encoder_channels", "decoder_channels"):
            value = getattr(self, name)
            if (not isinstance(value, tuple) or not value
                    or any(not isinstance(c, int) or isinstance(c, bool) or c < 1 for c in value)):
                raise ValueError(f"{name} must be a non-empty tuple of positive ints, got {value!r}")
            if self.image_size % 2 ** len(value):
                raise ValueError(f"image_size {self.image_size} must be divisible by 2**len({name}) = "
                                 f"{2 ** len(value)} (one stride-2 layer per width), got {name}={value}")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")
        if not self.min_std > 0:
            raise ValueError(f"min_std must be > 0, got {self.min_std}")
        if not isinstance(self.num_actions, int) or isinstance(self.num_actions, bool) or self.num_actions < 0:
            raise ValueError(f"num_actions must be an int >= 0, got {self.num_actions!r}")

    def replace(self, **changes) -> "AESMCConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "AESMCConfig":
        """Inverse of :meth:`to_dict` (lists become tuples); unknown fields are refused."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown AESMCConfig fields {unknown}")
        d = dict(d)
        for name in ("encoder_channels", "decoder_channels"):
            if name in d:
                d[name] = tuple(d[name])
        return cls(**d)

    # --- presets ------------------------------------------------------------------------------
    @classmethod
    def sprites(cls, **changes) -> "AESMCConfig":
        """2D Branching Sprites: 64 x 64, σ = 0.05, K = 10, sizes matched to ``SWBConfig.sprites()``."""
        return cls(**changes)

    @classmethod
    def tiny(cls, **changes) -> "AESMCConfig":
        """Small sizes for tests: 32 x 32 images, K = 4 (26,771 parameters)."""
        base = dict(image_size=32, latent_dim=8, hidden_dim=16, embed_dim=16, mlp_dim=16,
                    encoder_channels=(8, 16, 16), decoder_channels=(16, 16, 8), num_particles=4)
        return cls(**{**base, **changes})

    @classmethod
    def matched_to(cls, swb_config: SWBConfig) -> "AESMCConfig":
        """An AESMC config with about the parameter count of ``SWBWorldModel(swb_config)``.

        Copied from ``swb_config``: image size, σ, K, α, the actions, ``hidden_dim``,
        ``mlp_dim`` and ``embed_dim = glimpse_dim``. The latent holds as many numbers as a SWB
        particle's N object-file states together (``num_files x file_state_dim``, 4 x 48 = 192 on
        sprites). The CNN widths are then ``(w, 2w, 2w, ...)`` for the encoder (one stride-2 conv
        per halving down to a 4 x 4 map) and the reverse for the decoder, with the integer ``w``
        whose count is closest to SWB's (the paper: "the capacity of the image encoder and
        decoder in SWB and AESMC was matched"). Counts are ``sum(p.numel())`` of models built on
        the meta device (nothing is allocated). Measured:

        ==========================  ==========  ==========================  ====================
        SWB config                  SWB params  AESMC widths                AESMC params
        ==========================  ==========  ==========================  ====================
        ``SWBConfig.sprites()``     642,966     (17, 34, 34, 34), Dz 192    643,855 (+0.1 %)
        ``SWBConfig.maze()``        791,345     (13, 26, 26, 26), Dz 384    803,423 (+1.5 %)
        ``SWBConfig.foodchase()``   791,857     (13, 26, 26, 26), Dz 384    805,983 (+1.8 %)
        ``SWBConfig.tiny()``        91,606      (13, 26, 26), Dz 60         87,883 (−4.1 %)
        ==========================  ==========  ==========================  ====================

        Example:
            >>> cfg = AESMCConfig.matched_to(SWBConfig.sprites())
            >>> cfg == AESMCConfig.sprites(), cfg.encoder_channels, cfg.latent_dim
            (True, (17, 34, 34, 34), 192)

        Raises:
            TypeError: if ``swb_config`` is not an SWBConfig.
            ValueError: if no width comes within ±25 % of SWB's count (the message gives both).
        """
        from ..model import SWBWorldModel
        from ..nn.dynamics import file_state_dim

        if not isinstance(swb_config, SWBConfig):
            raise TypeError(f"swb_config must be an SWBConfig, got {type(swb_config).__name__}")
        c = swb_config
        with torch.device("meta"):
            target = parameter_count(SWBWorldModel(c))
        layers = _down_layers(c.image_size)
        base = dict(image_size=c.image_size, latent_dim=c.num_files * file_state_dim(c.what_dim, c.dynamics_dim),
                    hidden_dim=c.hidden_dim, embed_dim=c.glimpse_dim, mlp_dim=c.mlp_dim, sigma=c.sigma,
                    num_particles=c.num_particles, alpha=c.alpha, num_actions=c.num_actions)

        def make(w: int) -> "AESMCConfig":
            enc = (w,) + (2 * w,) * (layers - 1)
            return cls(**base, encoder_channels=enc, decoder_channels=enc[::-1])

        def count(w: int) -> int:
            with torch.device("meta"):
                return parameter_count(AESMCWorldModel(make(w)))

        lo, hi = 1, 1024  # the count grows with w: bisect for the first w at or above the target
        if count(lo) >= target:
            best = lo
        else:
            while hi - lo > 1:
                mid = (lo + hi) // 2
                lo, hi = (mid, hi) if count(mid) < target else (lo, mid)
            best = min((lo, hi), key=lambda w: abs(count(w) - target))
        got = count(best)
        if abs(got - target) > 0.25 * target:
            raise ValueError(f"no AESMC width comes within ±25 % of SWBWorldModel's {target} parameters "
                             f"(closest: w = {best}, {got} parameters)")
        return make(best)


# ------------------------------------------------------------------------------ networks ---
class _ConvEncoder(nn.Module):
    """e_t = Linear(flatten(CNN(x_t))): ``[*B, 3, S, S]`` -> ``[*B, De]`` (stride-2 4x4 convs, CELU)."""

    def __init__(self, image_size: int, channels: tuple[int, ...], embed_dim: int):
        super().__init__()
        layers, c_in = [], 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.CELU()]
            c_in = c
        side = image_size // 2 ** len(channels)
        self.net = nn.Sequential(*layers, nn.Flatten(), nn.Linear(c_in * side * side, embed_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-3]
        return self.net(x.reshape(-1, *x.shape[-3:])).reshape(*lead, -1)


class _DeconvDecoder(nn.Module):
    """Image means ``[*P, 3, S, S]`` in (0, 1) from ``[*P, D]``: Linear, stride-2 4x4 deconvs, sigmoid."""

    def __init__(self, in_dim: int, image_size: int, channels: tuple[int, ...]):
        super().__init__()
        self.side = image_size // 2 ** len(channels)
        self.channels = channels
        self.fc = nn.Linear(in_dim, channels[0] * self.side * self.side)
        layers = []
        for c_in, c_out in zip(channels, channels[1:] + (3,)):
            layers += [nn.CELU(), nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1)]
        self.net = nn.Sequential(*layers)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        lead = v.shape[:-1]
        h = self.fc(v.reshape(-1, v.shape[-1])).view(-1, self.channels[0], self.side, self.side)
        out = torch.sigmoid(self.net(h))
        return out.reshape(*lead, *out.shape[-3:])


class _GaussianHead(nn.Module):
    """(loc, std) of a diagonal Normal ``[*P, Dout]`` from ``[*P, Din]``: MLP, std = softplus + min_std."""

    def __init__(self, in_dim: int, out_dim: int, width: int, min_std: float):
        super().__init__()
        self.min_std = min_std
        self.mlp = nn.Sequential(nn.Linear(in_dim, width), nn.CELU(), nn.Linear(width, width), nn.CELU(),
                                 nn.Linear(width, 2 * out_dim))

    def forward(self, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, raw = self.mlp(v).chunk(2, -1)
        return loc, F.softplus(raw) + self.min_std


def _normal_log_prob(z: torch.Tensor, loc: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log N(z | loc, diag(std²)) summed over the last dim."""
    return (-0.5 * ((z - loc) / std).square() - std.log() - 0.5 * _LOG_2PI).sum(-1)


class AESMCStepOutput(NamedTuple):
    """What one AESMC filter step reports besides the new belief (``[*B, K]`` unless said).

    ``log_increment`` Δ_t = ``log_likelihood + log_prior − log_proposal``; ``log_weights_prev``:
    the (soft-resampled) weights it was added to; ``elbo_term`` ``[*B]``: the log
    marginal-likelihood increment log p̂(x_t | x_{<t}) = log Σ_k w_{t-1}^k exp(Δ_t^k);
    ``ancestors``: resampling indices; ``log_likelihood`` log p(x_t | z_t, h_{t-1});
    ``log_prior`` log p(z_t | h_{t-1}); ``log_proposal`` log q(z_t | h_{t-1}, x_t);
    ``rendered`` ``[*B, K, 3, H, W]``: the decoded means.
    """

    log_increment: torch.Tensor
    log_weights_prev: torch.Tensor
    elbo_term: torch.Tensor
    ancestors: torch.Tensor
    log_likelihood: torch.Tensor
    log_prior: torch.Tensor
    log_proposal: torch.Tensor
    rendered: torch.Tensor


# --------------------------------------------------------------------------------- model ---
class AESMCWorldModel(nn.Module):
    """AESMC world model with an unstructured belief (see the module docstring for the maths).

    Same public API as :class:`~torchrl_swb.model.SWBWorldModel`: ``config``, ``init_belief``,
    ``filter_step``, ``elbo``, ``generate``, ``save`` / ``load``. Submodules: ``encoder`` (CNN),
    ``prior``, ``proposal`` (MLPs), ``decoder`` (deconvolution CNN), ``rnn`` (GRUCell).

    Args:
        config: an :class:`AESMCConfig` (kept as ``model.config``).

    Example:
        >>> _ = torch.manual_seed(0)
        >>> model = AESMCWorldModel(AESMCConfig.tiny())
        >>> pixels = torch.randint(0, 256, (2, 5, 32, 32, 3), dtype=torch.uint8)   # [B, T, H, W, 3]
        >>> out = model.elbo(pixels, num_particles=3)
        >>> out.elbo.shape, out.terms.shape, out.belief.batch_size
        (torch.Size([2]), torch.Size([2, 5]), torch.Size([2, 3]))
        >>> future, frames = model.generate(out.belief, 4)
        >>> frames.shape                                              # [B, steps, K, 3, H, W]
        torch.Size([2, 4, 3, 3, 32, 32])
    """

    def __init__(self, config: AESMCConfig):
        super().__init__()
        if not isinstance(config, AESMCConfig):
            raise TypeError(f"config must be an AESMCConfig, got {type(config).__name__}")
        self.config = c = config
        A = c.num_actions
        self.encoder = _ConvEncoder(c.image_size, c.encoder_channels, c.embed_dim)
        self.prior = _GaussianHead(c.hidden_dim + A, c.latent_dim, c.mlp_dim, c.min_std)
        self.proposal = _GaussianHead(c.hidden_dim + A + c.embed_dim, c.latent_dim, c.mlp_dim, c.min_std)
        self.decoder = _DeconvDecoder(c.latent_dim + c.hidden_dim, c.image_size, c.decoder_channels)
        self.rnn = nn.GRUCell(c.latent_dim + A, c.hidden_dim)

    def space_loss(self, x, **kwargs):  # what torchrl_swb.train.train calls in its SPACE curriculum
        raise RuntimeError("AESMCWorldModel has no SPACE curriculum: train it with TrainConfig(space_iterations=0)")

    # ------------------------------------------------------------------------------- belief
    def init_belief(self, batch_shape=(), num_particles: int | None = None, num_files: int | None = None) -> TensorDict:
        """The belief before the first frame: z_0 = 0, h_0 = 0, uniform weights.

        Args:
            batch_shape: ``[*B]`` (any number of dims, ``()`` for one env).
            num_particles: K (default ``config.num_particles``).
            num_files: accepted for the signature of :meth:`SWBWorldModel.init_belief
                <torchrl_swb.model.SWBWorldModel.init_belief>` only; must be ``None`` (AESMC has no
                object files).

        Returns:
            TensorDict of batch ``[*B, K]``: ``log_weights [*B, K]``, ``latent [*B, K, Dz]``,
            ``hidden [*B, K, Dh]``.
        """
        c = self.config
        if num_files is not None:
            raise ValueError(f"num_files must be None: AESMC has no object files, got {num_files!r}")
        K = c.num_particles if num_particles is None else num_particles
        if isinstance(K, bool) or not isinstance(K, int) or K < 1:
            raise ValueError(f"num_particles must be a positive int, got {num_particles!r}")
        B = tuple(int(b) for b in batch_shape)
        dev = next(self.parameters()).device
        return TensorDict(
            {LOG_WEIGHTS: torch.full(B + (K,), -math.log(K), device=dev),
             LATENT: torch.zeros(B + (K, c.latent_dim), device=dev),
             HIDDEN: torch.zeros(B + (K, c.hidden_dim), device=dev)},
            batch_size=B + (K,),
        )

    def _check_belief(self, belief) -> tuple[tuple[int, ...], int]:
        """Batch dims and K of a belief (refused unless it has this model's layout)."""
        c = self.config
        if (not isinstance(belief, TensorDict) or belief.batch_dims < 1
                or not {LOG_WEIGHTS, LATENT, HIDDEN} <= set(belief.keys())):
            raise TypeError("belief must be a TensorDict [*B, K] with log_weights, latent and hidden, from "
                            "AESMCWorldModel.init_belief() or filter_step()")
        for key, size in ((LATENT, c.latent_dim), (HIDDEN, c.hidden_dim)):
            shape = tuple(belief[key].shape)
            if shape != tuple(belief.batch_size) + (size,):
                raise ValueError(f"belief[{key!r}] must be [*B, K, {size}], got {shape}")
        return tuple(belief.batch_size[:-1]), belief.batch_size[-1]

    def _action(self, action, batch: tuple[int, ...]) -> torch.Tensor | None:
        """One-hot ``[*B, A]`` of an int ``[*B]`` / one-hot ``[*B, A]`` action, ``None`` when A = 0
        (checked as SWB's: :meth:`~torchrl_swb.model.SWBWorldModel.onehot_action`)."""
        from ..model import SWBWorldModel

        A = self.config.num_actions
        if A == 0:
            return None
        p = next(self.parameters())
        return SWBWorldModel.onehot_action(action, batch, A, dtype=p.dtype, device=p.device)

    @staticmethod
    def _with_action(v: torch.Tensor, a: torch.Tensor | None) -> torch.Tensor:
        """``[*B, K, D]`` with the one-hot ``[*B, A]`` appended to every particle (unchanged if None)."""
        if a is None:
            return v
        return torch.cat((v, a.unsqueeze(-2).expand(*v.shape[:-1], a.shape[-1])), -1)

    def _transition(self, z: torch.Tensor, a: torch.Tensor | None, h: torch.Tensor) -> torch.Tensor:
        """h_t = GRUCell([z_t, a_{t-1}], h_{t-1}), batched over ``[*B, K]``."""
        inp = self._with_action(z, a)
        return self.rnn(inp.reshape(-1, inp.shape[-1]), h.reshape(-1, h.shape[-1])).view(h.shape)

    # --------------------------------------------------------------------------- filtering
    def filter_step(self, belief: TensorDict, pixels, action=None, *, alpha: float | None = None,
                    generator: torch.Generator | None = None, render: bool = True) -> tuple[TensorDict, AESMCStepOutput]:
        """One belief update b_{t-1} -> b_t with the observation x_t (module docstring).

        Args:
            belief: TensorDict ``[*B, K]`` (from :meth:`init_belief` or a previous step).
            pixels: x_t, uint8 ``[*B, H, W, 3]`` or float ``[*B, 3, H, W]`` in [0, 1].
            action: a_{t-1} (int ``[*B]`` or one-hot ``[*B, A]``), required iff ``num_actions > 0``.

        Keyword Args:
            alpha: soft-resampling α; default ``config.alpha`` in training mode, 1 in eval mode.
            generator: random generator of the resampling and the latent draw (determinism by seed);
                the resampling draws first.
            render: accepted for the interface of ``SWBWorldModel.filter_step``; AESMC scores x_t
                under its decoded means, so ``rendered`` is always returned.

        Returns:
            ``(belief_t, AESMCStepOutput)``; the input belief is not modified.

        Raises:
            TypeError, ValueError: for bad pixels (shape, dtype, range, NaN), pixels whose batch is
                not the belief's, a bad action or belief; nothing is computed then.
        """
        c = self.config
        x = as_image(pixels, c.image_size).to(next(self.parameters()).device)  # [*B, 3, S, S]
        batch, K = self._check_belief(belief)
        if tuple(x.shape[:-3]) != batch:
            raise ValueError(f"pixels have batch {tuple(x.shape[:-3])} but the belief has batch {batch}")
        a = self._action(action, batch)  # [*B, A] or None
        alpha = (c.alpha if self.training else 1.0) if alpha is None else alpha
        ancestors, log_w = soft_resample(belief[LOG_WEIGHTS], alpha, generator)  # [*B, K] each
        h = gather_particles(belief[HIDDEN], ancestors)  # [*B, K, Dh]
        ctx = self._with_action(h, a)  # [*B, K, Dh + A]
        e = self.encoder(x)  # [*B, De], once per env
        prior_loc, prior_std = self.prior(ctx)
        q_loc, q_std = self.proposal(torch.cat((ctx, e.unsqueeze(-2).expand(*batch, K, e.shape[-1])), -1))
        eps = torch.randn(q_loc.shape, generator=generator, dtype=q_loc.dtype, device=q_loc.device)
        z = q_loc + q_std * eps  # reparameterised [*B, K, Dz]
        log_q = _normal_log_prob(z, q_loc, q_std)
        log_p = _normal_log_prob(z, prior_loc, prior_std)
        rendered = self.decoder(torch.cat((z, h), -1))  # [*B, K, 3, S, S]
        log_lik = gaussian_log_likelihood(x.unsqueeze(-4), rendered, c.sigma)  # [*B, K]
        increment = log_lik + log_p - log_q
        elbo_term = torch.logsumexp(log_w + increment, -1)  # [*B]
        new = TensorDict(
            {LOG_WEIGHTS: normalize_log_weights(log_w + increment), LATENT: z, HIDDEN: self._transition(z, a, h)},
            batch_size=belief.batch_size,
        )
        return new, AESMCStepOutput(increment, log_w, elbo_term, ancestors, log_lik, log_p, log_q, rendered)

    # ------------------------------------------------------------------------------- ELBO
    def elbo(self, pixels, actions=None, *, num_particles: int | None = None, alpha: float | None = None,
             generator: torch.Generator | None = None) -> ElboOutput:
        """AESMC ELBO (1/T) Σ_t log Σ_k w_{t-1}^k exp(Δ_t^k) of sequences (as SWBWorldModel.elbo).

        Args:
            pixels: ``[*B, T, H, W, 3]`` uint8 or ``[*B, T, 3, H, W]`` float.
            actions: ``[*B, T]`` (a_{t-1} for frame t), iff ``num_actions > 0``.

        Keyword Args:
            num_particles: K (default ``config.num_particles``).
            alpha: soft-resampling α (default as :meth:`filter_step`).
            generator: random generator (determinism by seed).

        Returns:
            :class:`~torchrl_swb.model.ElboOutput`: ``loss = -elbo.mean()`` (every latent is
            reparameterised, so there is no surrogate), ``elbo [*B]``, ``terms [*B, T]``, the final
            ``belief``.
        """
        px = torch.as_tensor(pixels)
        time_dim = px.dim() - 4
        if time_dim < 0 or px.shape[time_dim] == 0:
            raise ValueError(f"pixels must be [*B, T, H, W, 3] or [*B, T, 3, H, W] with T >= 1, got shape {tuple(px.shape)}")
        batch, T = tuple(px.shape[:time_dim]), px.shape[time_dim]
        if actions is not None:
            actions = torch.as_tensor(actions)
            if tuple(actions.shape[: time_dim + 1]) != batch + (T,):
                raise ValueError(f"actions must be [*B, T] = {batch + (T,)} (or one-hot [*B, T, A]), "
                                 f"got shape {tuple(actions.shape)}")
            for t in range(T):  # every step's action is checked before the first step is computed
                self._action(actions.select(time_dim, t), batch)
        belief = self.init_belief(batch, num_particles)
        terms = []
        for t in range(T):  # a loop over time only
            a = None if actions is None else actions.select(time_dim, t)
            belief, out = self.filter_step(belief, px.select(time_dim, t), a, alpha=alpha, generator=generator)
            terms.append(out.elbo_term)
        terms = torch.stack(terms, -1)  # [*B, T]
        elbo = terms.mean(-1)
        return ElboOutput(loss=-elbo.mean(), elbo=elbo, terms=terms, belief=belief)

    # -------------------------------------------------------------------------- generation
    @torch.no_grad()
    def generate(self, belief: TensorDict, steps: int, actions=None, *,
                 generator: torch.Generator | None = None, render: bool = True) -> tuple[TensorDict, torch.Tensor | None]:
        """Roll every particle forward with the prior, no observation (paper §6.1 "generation").

        Per step: z_t ~ p(z_t | h_{t-1}, a_{t-1}), frame = decoder(z_t, h_{t-1}), h_t = GRU(...);
        the weights are unchanged (nothing is observed).

        Args:
            belief: TensorDict ``[*B, K]``.
            steps: number of future steps.
            actions: ``[*B, steps]`` ints (or ``[*B, steps, A]`` one-hot), iff ``num_actions > 0``.
            render: decode the frames; ``False`` returns ``None`` for them (the same beliefs, faster).

        Returns:
            ``(beliefs [*B, steps, K], frames [*B, steps, K, 3, H, W])``: the imagined beliefs and
            the decoded means. Runs under no_grad.
        """
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be a positive int, got {steps!r}")
        batch, K = self._check_belief(belief)
        if actions is not None and self.config.num_actions > 0:  # a model without actions ignores them
            actions = torch.as_tensor(actions)
            if actions.dim() <= len(batch) or tuple(actions.shape[: len(batch) + 1]) != batch + (steps,):
                raise ValueError(f"actions must be [*B, steps] = {batch + (steps,)} (or one-hot [*B, steps, A]), "
                                 f"got shape {tuple(actions.shape)}")
        # every step's action is checked before the first step is computed
        uses = actions is not None and self.config.num_actions > 0
        onehots = [self._action(actions.select(len(batch), t) if uses else None, batch) for t in range(steps)]
        h = belief[HIDDEN]
        out_beliefs, frames = [], []
        for t in range(steps):  # a loop over time only
            a = onehots[t]
            loc, std = self.prior(self._with_action(h, a))
            z = loc + std * torch.randn(loc.shape, generator=generator, dtype=loc.dtype, device=loc.device)
            if render:
                frames.append(self.decoder(torch.cat((z, h), -1)))
            h = self._transition(z, a, h)
            step = belief.clone(False)
            step[LATENT], step[HIDDEN] = z, h
            out_beliefs.append(step)
        d = len(batch)
        return torch.stack(out_beliefs, d), (torch.stack(frames, d) if render else None)

    # ------------------------------------------------------------------------- checkpoints
    def save(self, path) -> Path:
        """Write config and weights to ``path`` atomically (a temporary file, then a rename; the
        temporary files that killed writers of ``path`` left are removed first)."""
        from ..data import remove_stale_temporaries

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(path.parent, names=[path.name])
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": self.config.to_dict(),
                    "state_dict": self.state_dict()}, tmp)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path, *, config: AESMCConfig | None = None, map_location="cpu") -> "AESMCWorldModel":
        """Load a checkpoint written by :meth:`save` (weights only: no pickled code is run).

        Raises:
            FileNotFoundError: no file at ``path``.
            ValueError: a file that is not an AESMC checkpoint (an SWB one included, or one that
                needs pickled code), another version, one without its config or weights, a
                config other than ``config``, weights with missing, unexpected or reshaped
                entries, or a non-finite weight; the message names the file and what is wrong.
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no checkpoint at {str(path)!r}")
        try:
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as err:  # not a torch file, or one that needs pickled code
            raise ValueError(f"{str(path)!r} is not a torchrl_swb checkpoint: {err}") from None
        kind = ckpt.get("format") if isinstance(ckpt, dict) else None
        if kind == "torchrl_swb.SWBWorldModel":
            raise ValueError(f"{str(path)!r} is an SWBWorldModel checkpoint, not an AESMCWorldModel one; "
                             "load it with torchrl_swb.SWBWorldModel.load")
        if kind != CHECKPOINT_FORMAT:
            raise ValueError(f"{str(path)!r} is not a torchrl_swb AESMCWorldModel checkpoint (format {kind!r})")
        if ckpt.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"checkpoint {str(path)!r} has version {ckpt.get('version')}, this code reads {CHECKPOINT_VERSION}")
        if not isinstance(ckpt.get("config"), dict):
            raise ValueError(f"checkpoint {str(path)!r} lacks its 'config' entry")
        saved = AESMCConfig.from_dict(ckpt["config"])
        if config is not None and config != saved:
            diff = {k: (v, getattr(config, k)) for k, v in saved.to_dict().items() if getattr(config, k) != v}
            raise ValueError(f"checkpoint {str(path)!r} has another config (saved, asked): {diff}")
        model = cls(saved)
        load_weights(model, ckpt.get("state_dict"), path)
        return model


# --------------------------------------------------------------------------------- probe ---
class ProbeOutput(NamedTuple):
    """Per-particle read-out: ``position [*B, K, J, 2]`` and ``visible_logit [*B, K, J]``."""

    position: torch.Tensor
    visible_logit: torch.Tensor


class ProbeLoss(NamedTuple):
    """``loss = position + visibility`` (scalars): weighted MSE and BCE, see :meth:`PositionProbe.loss`."""

    loss: torch.Tensor
    position: torch.Tensor
    visibility: torch.Tensor


class PositionProbe(nn.Module):
    """Supervised read-out of J object positions (and visibilities) from a frozen AESMC belief.

    The paper: "Because AESMC does not provide object-wise positions or segments, we train a
    supervised position estimator to extract position from the AESMC belief representation. [...]
    the supervised learning signal is only used to train this estimator and is not propagated to
    AESMC." Each particle's ``[latent, hidden]`` is **detached**, standardised with statistics
    fixed by :func:`fit_probe` (buffers ``feature_mean`` / ``feature_std``, 0 / 1 until then) and
    mapped by an MLP to J positions and J visibility logits, so a belief of K weighted particles
    gives K weighted position hypotheses (the input of the paper's KDE metrics). Object j is the
    j-th ground-truth object of the env, in the env's fixed order.

    Args:
        latent_dim, hidden_dim: the model's ``Dz`` and ``Dh``.
        num_objects: J.

    Keyword Args:
        width: MLP width (two hidden layers).

    Example:
        >>> _ = torch.manual_seed(0)
        >>> model = AESMCWorldModel(AESMCConfig.tiny())
        >>> probe = PositionProbe.for_model(model, num_objects=2)
        >>> belief = model.init_belief([5], num_particles=3)
        >>> probe.particle_positions(belief).shape                     # [*B, K, J, 2]
        torch.Size([5, 3, 2, 2])
    """

    def __init__(self, latent_dim: int, hidden_dim: int, num_objects: int, *, width: int = 128):
        super().__init__()
        for name, v in (("latent_dim", latent_dim), ("hidden_dim", hidden_dim), ("num_objects", num_objects),
                        ("width", width)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        self.latent_dim, self.hidden_dim, self.num_objects = latent_dim, hidden_dim, num_objects
        d = latent_dim + hidden_dim
        self.register_buffer("feature_mean", torch.zeros(d))
        self.register_buffer("feature_std", torch.ones(d))
        self.mlp = nn.Sequential(nn.Linear(d, width), nn.CELU(), nn.Linear(width, width), nn.CELU(),
                                 nn.Linear(width, 3 * num_objects))

    @classmethod
    def for_model(cls, model: AESMCWorldModel, num_objects: int, **kwargs) -> "PositionProbe":
        """A probe sized for ``model``'s belief."""
        if not isinstance(model, AESMCWorldModel):
            raise TypeError(f"model must be an AESMCWorldModel, got {type(model).__name__}")
        return cls(model.config.latent_dim, model.config.hidden_dim, num_objects, **kwargs)

    def features(self, belief: TensorDict) -> torch.Tensor:
        """``[latent, hidden]`` per particle, detached: ``[*B, K, Dz + Dh]``."""
        if not isinstance(belief, TensorDict) or not {LATENT, HIDDEN} <= set(belief.keys()):
            raise TypeError("belief must be an AESMC belief TensorDict [*B, K] with latent and hidden")
        z, h = belief[LATENT], belief[HIDDEN]
        if z.shape[-1] != self.latent_dim or h.shape[-1] != self.hidden_dim:
            raise ValueError(f"belief latent / hidden sizes {z.shape[-1]} / {h.shape[-1]} do not match the probe's "
                             f"{self.latent_dim} / {self.hidden_dim}")
        return torch.cat((z, h), -1).detach()

    def _head(self, f: torch.Tensor) -> ProbeOutput:
        out = self.mlp((f - self.feature_mean) / self.feature_std)
        J = self.num_objects
        return ProbeOutput(out[..., : 2 * J].unflatten(-1, (J, 2)), out[..., 2 * J:])

    def forward(self, belief: TensorDict) -> ProbeOutput:
        """Positions ``[*B, K, J, 2]`` and visibility logits ``[*B, K, J]`` of every particle."""
        return self._head(self.features(belief))

    def particle_positions(self, belief: TensorDict) -> torch.Tensor:
        """Position hypotheses ``[*B, K, J, 2]`` (one per particle; weigh with ``belief["log_weights"]``)."""
        return self(belief).position

    def as_files(self, belief: TensorDict) -> TensorDict:
        """The read-out in the layout of SWB's ``files`` (``[*B, K, J]``) for the metrics of
        :mod:`torchrl_swb.metrics`: ``id`` j + 1 for object j (the probe's own identities),
        ``visible`` = logit > 0, ``position``. Under no_grad."""
        with torch.no_grad():
            out = self(belief)
        ids = torch.arange(1, self.num_objects + 1, device=out.position.device).expand(out.visible_logit.shape)
        return TensorDict({keys.ID: ids, keys.VISIBLE: out.visible_logit > 0, keys.POSITION: out.position},
                          batch_size=out.visible_logit.shape)

    def _loss(self, out: ProbeOutput, log_weights, gt_position, gt_visible, gt_present, position_on) -> ProbeLoss:
        w = log_weights.detach().softmax(-1)  # [*B, K]: particles weighed by the belief
        present = gt_present.unsqueeze(-2).to(w.dtype)  # [*B, 1, J]
        target = (gt_visible & gt_present) if position_on == "visible" else gt_present
        on = target.unsqueeze(-2).to(w.dtype)  # [*B, 1, J]
        sq = (out.position - gt_position.unsqueeze(-3)).square().sum(-1)  # [*B, K, J]
        per_pair_w = w.unsqueeze(-1) * on  # [*B, K, J]
        pos = (sq * per_pair_w).sum() / per_pair_w.sum().clamp_min(1e-12)
        bce = F.binary_cross_entropy_with_logits(
            out.visible_logit, gt_visible.unsqueeze(-2).expand_as(out.visible_logit).to(w.dtype), reduction="none")
        vis_w = w.unsqueeze(-1) * present
        vis = (bce * vis_w).sum() / vis_w.sum().clamp_min(1e-12)
        return ProbeLoss(pos + vis, pos, vis)

    def loss(self, belief: TensorDict, gt_position: torch.Tensor, gt_visible: torch.Tensor,
             gt_present: torch.Tensor | None = None, *, position_on: str = "present") -> ProbeLoss:
        """Weighted MSE of the positions plus weighted BCE of the visibilities.

        Every particle k is scored against the ground truth with its normalised weight w^k (the
        belief's own probabilities; the weights are detached). Positions: squared error summed
        over x, y, averaged over the (particle, object) pairs of ``position_on``:
        ``"present"`` (default: every object present in the scene, invisible ones too: the
        paper's metrics score hidden objects, so the probe must say where the belief imagines
        them) or ``"visible"``. Visibility: BCE over present objects.

        Args:
            belief: ``[*B, K]``; gt_position ``[*B, J, 2]``; gt_visible, gt_present bool ``[*B, J]``
            (``gt_present`` default: all present).
        """
        if position_on not in ("present", "visible"):
            raise ValueError(f"position_on must be 'present' or 'visible', got {position_on!r}")
        batch = tuple(belief.batch_size[:-1])
        J = self.num_objects
        gt_visible, gt_present = _check_ground_truth(gt_position, gt_visible, gt_present, batch + (J,))
        return self._loss(self(belief), belief[LOG_WEIGHTS], gt_position, gt_visible, gt_present, position_on)


def _check_ground_truth(gt_position, gt_visible, gt_present, shape: tuple[int, ...]):
    """Check ``gt_position [*S, 2]``, ``gt_visible`` / ``gt_present [*S]`` (bool); returns the two masks."""
    if not isinstance(gt_position, torch.Tensor) or not gt_position.is_floating_point() \
            or tuple(gt_position.shape) != shape + (2,):
        raise ValueError(f"gt_position must be a float tensor of shape {shape + (2,)} ([..., J, 2]), got "
                         f"{getattr(gt_position, 'dtype', type(gt_position).__name__)} "
                         f"{tuple(getattr(gt_position, 'shape', ()))}")
    if gt_present is None:
        gt_present = torch.ones(shape, dtype=torch.bool, device=gt_position.device)
    for name, m in (("gt_visible", gt_visible), ("gt_present", gt_present)):
        if not isinstance(m, torch.Tensor) or m.dtype != torch.bool or tuple(m.shape) != shape:
            raise ValueError(f"{name} must be a bool tensor of shape {shape} ([..., J]), got "
                             f"{getattr(m, 'dtype', type(m).__name__)} {tuple(getattr(m, 'shape', ()))}")
    return gt_visible, gt_present


class ProbeFit(NamedTuple):
    """Result of :func:`fit_probe`: the trained ``probe`` and its losses per iteration (``[iterations]``)."""

    probe: PositionProbe
    loss: torch.Tensor
    position_loss: torch.Tensor
    visibility_loss: torch.Tensor


def fit_probe(model: AESMCWorldModel, pixels, gt_position: torch.Tensor, gt_visible: torch.Tensor, *,
              iterations: int = 500, lr: float = 1e-3, generator: torch.Generator | None = None,
              gt_present: torch.Tensor | None = None, actions=None, num_particles: int | None = None,
              batch_size: int | None = None, position_on: str = "present", probe: PositionProbe | None = None,
              width: int = 128) -> ProbeFit:
    """Filter episodes with the frozen ``model``, then train a :class:`PositionProbe` on the beliefs.

    The model runs in eval mode (plain resampling, α = 1) under ``torch.no_grad`` and its mode is
    restored afterwards; it gets no gradient and is not changed. The beliefs after every step
    (``[E, T, K]``) become the probe's data set; the probe's input statistics are set from it,
    then Adam minimises :meth:`PositionProbe.loss` (MSE on positions over ``position_on`` objects,
    BCE on visibility, particles weighed by their weights) on minibatches of ``batch_size``
    (episode, step) pairs drawn with ``generator`` (default: every pair each iteration).

    Args:
        model: a (pretrained) :class:`AESMCWorldModel`.
        pixels: ``[E, T, H, W, 3]`` uint8 (or ``[E, T, 3, H, W]`` float).
        gt_position: ``[E, T, J, 2]``; gt_visible: bool ``[E, T, J]``.

    Keyword Args:
        iterations, lr: Adam steps and learning rate.
        generator: seeds the filter's draws and the minibatches.
        gt_present: bool ``[E, T, J]`` (default all present); absent objects are left out.
        actions: ``[E, T]`` (a_{t-1}) iff the model uses actions.
        num_particles: K of the filter (default ``model.config.num_particles``).
        probe: continue training this probe (default: a new one, ``width`` wide).

    Returns:
        :class:`ProbeFit`.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> model = AESMCWorldModel(AESMCConfig.tiny())
        >>> px = torch.randint(0, 256, (2, 3, 32, 32, 3), dtype=torch.uint8)
        >>> pos, vis = torch.rand(2, 3, 1, 2) * 2 - 1, torch.ones(2, 3, 1, dtype=torch.bool)
        >>> fit = fit_probe(model, px, pos, vis, iterations=20, lr=1e-2, generator=torch.Generator().manual_seed(0))
        >>> fit.loss.shape, bool(fit.loss[-1] < fit.loss[0])
        (torch.Size([20]), True)
    """
    if not isinstance(model, AESMCWorldModel):
        raise TypeError(f"model must be an AESMCWorldModel, got {type(model).__name__}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations must be a positive int, got {iterations!r}")
    if position_on not in ("present", "visible"):
        raise ValueError(f"position_on must be 'present' or 'visible', got {position_on!r}")
    px = torch.as_tensor(pixels)
    if px.dim() != 5:
        raise ValueError(f"pixels must be [E, T, H, W, 3] uint8 or [E, T, 3, H, W] float, got shape {tuple(px.shape)}")
    E, T = px.shape[:2]
    if not isinstance(gt_position, torch.Tensor) or gt_position.dim() != 4:
        raise ValueError(f"gt_position must be [E, T, J, 2], got {tuple(getattr(gt_position, 'shape', ()))}")
    J = gt_position.shape[2]
    gt_visible, gt_present = _check_ground_truth(gt_position, gt_visible, gt_present, (E, T, J))
    if probe is None:
        probe = PositionProbe.for_model(model, J, width=width)
    elif probe.num_objects != J:
        raise ValueError(f"probe reads {probe.num_objects} objects but gt_position has J = {J}")
    device = next(model.parameters()).device
    # 1. filter with the frozen model
    was_training = model.training
    model.eval()
    beliefs = []
    try:
        with torch.no_grad():
            belief = model.init_belief([E], num_particles)
            acts = None if actions is None or model.config.num_actions == 0 else torch.as_tensor(actions)
            for t in range(T):  # a loop over time only
                belief, _ = model.filter_step(belief, px[:, t], None if acts is None else acts[:, t],
                                              generator=generator)
                beliefs.append(belief)
    finally:
        model.train(was_training)
    data = torch.stack(beliefs, 1).reshape(E * T, -1)  # [E*T, K]
    probe = probe.to(device)
    f = probe.features(data)  # [E*T, K, D], detached
    with torch.no_grad():
        flat = f.reshape(-1, f.shape[-1])
        probe.feature_mean.copy_(flat.mean(0))
        probe.feature_std.copy_(flat.std(0, unbiased=False).clamp_min(1e-4) if flat.shape[0] > 1
                                else torch.ones_like(flat[0]))
    lw = data[LOG_WEIGHTS]
    y, vis, pres = (v.reshape(E * T, *v.shape[2:]).to(device) for v in (gt_position, gt_visible, gt_present))
    # 2. train the probe only
    opt = torch.optim.Adam(probe.parameters(), lr=lr)
    n = E * T
    bs = n if batch_size is None else min(int(batch_size), n)
    history = torch.zeros(iterations, 3)
    for it in range(iterations):
        idx = slice(None) if bs == n else torch.randperm(n, generator=generator)[:bs].to(device)
        out = probe._head(f[idx])
        terms = probe._loss(out, lw[idx], y[idx], vis[idx], pres[idx], position_on)
        opt.zero_grad(set_to_none=True)
        terms.loss.backward()
        opt.step()
        history[it] = torch.stack([v.detach() for v in terms]).cpu()
    return ProbeFit(probe, history[:, 0], history[:, 1], history[:, 2])


PROBE_FORMAT = "torchrl_swb.PositionProbe"


def save_probe(probe: PositionProbe, path) -> Path:
    """Write a fitted :class:`PositionProbe` (sizes, input statistics, weights) atomically.

    Example:
        >>> import tempfile
        >>> probe = PositionProbe(4, 3, 2, width=8)
        >>> path = save_probe(probe, Path(tempfile.mkdtemp()) / "probe.pt")
        >>> again = load_probe(path)
        >>> all(torch.equal(a, b) for a, b in zip(probe.state_dict().values(), again.state_dict().values()))
        True
    """
    from ..data import remove_stale_temporaries

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, names=[path.name])
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    sizes = {"latent_dim": probe.latent_dim, "hidden_dim": probe.hidden_dim, "num_objects": probe.num_objects,
             "width": probe.mlp[0].out_features}
    torch.save({"format": PROBE_FORMAT, "sizes": sizes, "state_dict": probe.state_dict()}, tmp)
    os.replace(tmp, path)
    return path


def load_probe(path, *, map_location="cpu") -> PositionProbe:
    """Load a probe written by :func:`save_probe` (weights only).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the file is not a probe written by :func:`save_probe` (one that needs
            pickled code included), or its weights do not fit its sizes or are not finite.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no probe at {path} (fit one with fit_probe and save_probe)")
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # not a torch file, or one that needs pickled code
        raise ValueError(f"{str(path)!r} is not a PositionProbe file written by save_probe: {err}") from None
    if not isinstance(blob, dict) or blob.get("format") != PROBE_FORMAT:
        raise ValueError(f"{path} is not a PositionProbe file written by save_probe")
    sizes = dict(blob["sizes"]) if isinstance(blob.get("sizes"), dict) else {}
    if set(sizes) != {"latent_dim", "hidden_dim", "num_objects", "width"}:
        raise ValueError(f"probe file {str(path)!r} lacks its sizes (latent_dim, hidden_dim, num_objects, width)")
    width = sizes.pop("width")
    probe = PositionProbe(sizes["latent_dim"], sizes["hidden_dim"], sizes["num_objects"], width=width)
    load_weights(probe, blob.get("state_dict"), path)
    return probe
