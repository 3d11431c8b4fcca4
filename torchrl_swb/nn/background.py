"""GSWM-like background: state z^bg, its prior and posterior, renderer, per-file context.

Paper: appendix "SPACE-based Implementation", "Background Generation" and "Background
Inference". The background is a special always-visible file with state z^bg (size ``bg_dim``):

    prior       μ, σ = MLP_θ^bg(z^bg_{t-1})
    posterior   μ, σ = MLP_φ^bg(z^bg_{t-1}, e^bg_t),   e^bg_t = CNN_φ^EncodeBG(x_t)
    render      y^bg_t = CNN_θ^RenderBG(z^bg_t)             (deconvolutions, sigmoid)
    context     e^bg_{t,n} = CNN_θ^EncodeBGProposal(crop(y^bg_t, scale_n + Δ, position_n))

with Δ_bg,proposal = 0.25 and (position, scale) the file's previous box. The image encoding
e^bg_t depends on x_t only, so :meth:`Background.encode` runs once per env and the result is
shared by the K particles: the posterior's first layer is split (W_z z + W_e e, with W_e e
computed once per env and broadcast lazily over K). Boxes follow :mod:`.glimpse` (centre in
[-1, 1], size as a fraction of the image); the crop reads zeros outside the image.

Shapes: x ``[*B, C, H, W]``; z^bg ``[*B, K, Dbg]``; y^bg ``[*B, K, C, H, W]``; context
``[*B, K, N, Dc]``.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_float, check_shape, normal_log_prob
from .glimpse import crop

__all__ = ["BackgroundStats", "BackgroundStep", "Background"]


class BackgroundStats(NamedTuple):
    """Normal parameters of z^bg: ``loc``, ``scale`` ``[*B, K, Dbg]`` (appendix "Background Generation").

    >>> BackgroundStats(torch.zeros(2, 3, 4), torch.ones(2, 3, 4)).scale.shape
    torch.Size([2, 3, 4])
    """

    loc: torch.Tensor
    scale: torch.Tensor


class BackgroundStep(NamedTuple):
    """One background update (appendix "Background Inference").

    ``z [*B, K, Dbg]``, ``image [*B, K, C, H, W]``, ``context [*B, K, N, Dc]``, ``log_ratio
    [*B, K]`` (log p − log q of z), ``prior``, ``posterior`` (:class:`BackgroundStats`;
    ``posterior`` is ``None`` in generation).

    >>> BackgroundStep._fields
    ('z', 'image', 'context', 'log_ratio', 'prior', 'posterior')
    """

    z: torch.Tensor
    image: torch.Tensor
    context: torch.Tensor
    log_ratio: torch.Tensor
    prior: BackgroundStats
    posterior: BackgroundStats | None


def _conv_stack(c_in: int, widths: tuple[int, ...]) -> list[nn.Module]:
    layers: list[nn.Module] = []
    for c in widths:
        layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.CELU()]  # halves H and W
        c_in = c
    return layers


class Background(nn.Module):
    """The background module of SWB (appendix "Background Generation / Inference").

    Keyword Args:
        bg_dim: size Dbg of z^bg (16).
        image_size: image side H = W (divisible by 16).
        in_channels: image channels C (3).
        enc_dim: size of the image encoding e^bg_t.
        hidden_dim: width of the prior / posterior MLPs.
        context_dim: size Dc of the per-file context e^bg_n.
        crop_size: side of the context crop (divisible by 4).
        delta: Δ_bg,proposal added to the file scale for the crop (0.25).
        channels: width of the image encoder CNN (4 stride-2 convolutions).
        context_channels: widths of the context encoder's 2 stride-2 convolutions.
        render_channels: widths of the renderer's feature maps at H/16, H/8, H/4, H/2 (tapered
            by default: the last, full-resolution layers dominate the cost, see the notes).
        min_std: floor added to softplus for σ.
        grid: 0 (the paper's vector z^bg) or the side s of a *spatial* z^bg: ``bg_dim = c s²``
            read as a ``[c, s, s]`` map (channel-major), the encoder stops at ``[channels, s, s]``
            (``enc_dim`` is then ``channels s²``), prior and posterior are 3x3 convolutions over
            the map and the renderer starts at s x s. Not in the paper: a random maze per episode
            has far more layout than 16 numbers hold, and the walls a background cannot draw are
            left to the foreground cells (measured on the maze, see docs/ARCHITECTURE.md).
        posterior_reads_state: ``False``: q(z^bg_t | x_t) reads the image only, not z^bg_{t-1}
            (the prior still does), so the inferred background cannot drift away over an
            episode; not in the paper (measured on Food Chase, see docs/ARCHITECTURE.md).

    Gradients: the posterior sample is reparameterised, so the rendered image, the contexts and
    ``log_ratio`` carry gradients to the posterior MLP and the image encoder (through e^bg_t),
    to the prior MLP (through ``log_ratio``, or the sample in generation), to the renderer and the
    context encoder; the context also to the file boxes (the crop is differentiable).

    Example:
        >>> _ = torch.manual_seed(0)
        >>> bg = Background(bg_dim=4, image_size=16, enc_dim=8, hidden_dim=8, context_dim=5, crop_size=8,
        ...                 channels=4, render_channels=(4, 4, 4, 4), context_channels=(4, 4))
        >>> x = torch.rand(2, 3, 16, 16)                              # [B, C, H, W]
        >>> enc = bg.encode(x)                                        # once per env: [B, E]
        >>> z_prev = torch.zeros(2, 3, 4)                             # [B, K, Dbg]
        >>> pos, scale = torch.zeros(2, 3, 5, 2), torch.full((2, 3, 5, 2), 0.2)   # [B, K, N, 2]
        >>> out = bg(z_prev, pos, scale, enc)
        >>> out.image.shape, out.context.shape, out.log_ratio.shape
        (torch.Size([2, 3, 3, 16, 16]), torch.Size([2, 3, 5, 5]), torch.Size([2, 3]))
        >>> bool(((out.image >= 0) & (out.image <= 1)).all())
        True
    """

    def __init__(
        self,
        *,
        bg_dim: int = 16,
        image_size: int = 64,
        in_channels: int = 3,
        enc_dim: int = 128,
        hidden_dim: int = 128,
        context_dim: int = 32,
        crop_size: int = 16,
        delta: float = 0.25,
        channels: int = 32,
        render_channels: tuple[int, int, int, int] = (32, 32, 16, 8),
        context_channels: tuple[int, int] = (16, 32),
        min_std: float = 1e-3,
        grid: int = 0,
        posterior_reads_state: bool = True,
    ) -> None:
        super().__init__()
        if image_size % 16:
            raise ValueError(f"image_size must be divisible by 16, got {image_size}")
        self.grid, self.posterior_reads_state = grid, posterior_reads_state
        if grid:
            ups = (image_size // grid).bit_length() - 1
            if grid < 1 or image_size % grid or image_size != grid * 2**ups or not 1 <= ups <= 4:
                raise ValueError(f"grid must be image_size / 2**j for j in 1..4 (image_size {image_size}), got {grid}")
            if bg_dim % (grid * grid):
                raise ValueError(f"bg_dim must be a multiple of grid**2 = {grid * grid} with a spatial grid, got {bg_dim}")
            enc_dim = channels * grid * grid
        if crop_size % 4:
            raise ValueError(f"crop_size must be divisible by 4, got {crop_size}")
        self.bg_dim, self.image_size, self.in_channels = bg_dim, image_size, in_channels
        self.enc_dim, self.context_dim, self.crop_size = enc_dim, context_dim, crop_size
        self.delta, self.min_std = delta, min_std
        self.render_channels = tuple(render_channels)
        if len(self.render_channels) != 4:
            raise ValueError(f"render_channels must have 4 widths, got {render_channels}")
        side = image_size // 16
        c = channels
        self.enc_dim = enc_dim
        if grid:
            self._build_spatial(channels, hidden_dim, ups)
        else:
            self._build_vector(channels, hidden_dim, side)
        # CNN_θ^EncodeBGProposal: crop -> e^bg_n
        self.context_encoder = nn.Sequential(
            *_conv_stack(in_channels, tuple(context_channels)), nn.Flatten(),
            nn.Linear(context_channels[-1] * (crop_size // 4) ** 2, context_dim),
        )

    def _build_spatial(self, c: int, hidden: int, ups: int) -> None:
        self._cz = cz = self.bg_dim // self.grid**2  # channels of the z^bg map
        conv = lambda i, o, **kw: nn.Conv2d(i, o, 3, padding=1, **kw)  # noqa: E731
        self.image_encoder = nn.Sequential(*_conv_stack(self.in_channels, (c,) * ups), nn.Flatten())  # [*, c s s]
        self.prior_mlp = nn.Sequential(conv(cz, hidden), nn.CELU(), conv(hidden, 2 * cz))
        self.post_z = conv(cz, hidden)
        self.post_e = conv(c, hidden, bias=False)
        self.post_out = conv(hidden, 2 * cz)
        widths = self.render_channels[-ups:] + (self.in_channels,)
        self.render_in = nn.Conv2d(cz, widths[0], 1)
        layers: list[nn.Module] = []
        for i in range(ups):
            layers += [nn.CELU(), nn.ConvTranspose2d(widths[i], widths[i + 1], 4, stride=2, padding=1)]
        self.render_net = nn.Sequential(*layers)

    def _map(self, t: torch.Tensor, channels: int) -> torch.Tensor:
        """``[*P, channels s s]`` -> ``[prod P, channels, s, s]``."""
        return t.reshape(-1, channels, self.grid, self.grid)

    def _build_vector(self, c: int, hidden_dim: int, side: int) -> None:
        bg_dim, in_channels, enc_dim = self.bg_dim, self.in_channels, self.enc_dim
        # CNN_φ^EncodeBG: x -> e^bg_t (4 stride-2 convolutions)
        self.image_encoder = nn.Sequential(
            *_conv_stack(in_channels, (c, c, c, c)), nn.Flatten(), nn.Linear(c * side * side, enc_dim)
        )
        # MLP_θ^bg and MLP_φ^bg (posterior first layer split: z part and image part)
        self.prior_mlp = nn.Sequential(nn.Linear(bg_dim, hidden_dim), nn.CELU(), nn.Linear(hidden_dim, 2 * bg_dim))
        self.post_z = nn.Linear(bg_dim, hidden_dim)
        self.post_e = nn.Linear(enc_dim, hidden_dim, bias=False)
        self.post_out = nn.Linear(hidden_dim, 2 * bg_dim)
        # CNN_θ^RenderBG: z -> [C, H, W] (4 stride-2 transposed convolutions, sigmoid)
        widths = self.render_channels + (in_channels,)
        self.render_in = nn.Linear(bg_dim, widths[0] * side * side)
        ups: list[nn.Module] = []
        for i in range(4):
            ups += [nn.CELU(), nn.ConvTranspose2d(widths[i], widths[i + 1], 4, stride=2, padding=1)]  # doubles H, W
        self.render_net = nn.Sequential(*ups)

    # --- pieces ---------------------------------------------------------------------------

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Image encoding e^bg_t = CNN_φ^EncodeBG(x_t): ``[*B, C, H, W]`` -> ``[*B, enc_dim]``; once per env."""
        check_float("x", x)
        C, S = self.in_channels, self.image_size
        dims = check_shape("x", x, (C, S, S), f"[*B, {C}, {S}, {S}]")
        return self.image_encoder(x.reshape(-1, C, S, S)).view(*dims, self.enc_dim)  # [*B, E]

    def _stats(self, out: torch.Tensor) -> BackgroundStats:
        loc, raw = out.chunk(2, dim=-1)  # [*B, K, Dbg] each
        return BackgroundStats(loc, F.softplus(raw) + self.min_std)

    def _check_z(self, z_prev: torch.Tensor) -> tuple[int, ...]:
        check_float("z_prev", z_prev)
        return check_shape("z_prev", z_prev, (self.bg_dim,), "[*B, K, Dbg]", min_batch=1)

    def prior(self, z_prev: torch.Tensor) -> BackgroundStats:
        """p_θ(z^bg_t | z^bg_{t-1}): ``z_prev [*B, K, Dbg]`` -> :class:`BackgroundStats`."""
        dims = self._check_z(z_prev)
        if self.grid:
            return self._stats(self.prior_mlp(self._map(z_prev, self._cz)).view(*dims, 2, -1).flatten(-2))
        return self._stats(self.prior_mlp(z_prev))

    def posterior(self, z_prev: torch.Tensor, enc: torch.Tensor) -> BackgroundStats:
        """q_φ(z^bg_t | z^bg_{t-1}, x_t): ``z_prev [*B, K, Dbg]``, ``enc [*B, E]`` (shared over K).

        Raises:
            ValueError: if ``enc`` is not ``[*B, enc_dim]`` with the ``*B`` of ``z_prev``.
        """
        dims = self._check_z(z_prev)
        check_float("enc", enc)
        if check_shape("enc", enc, (self.enc_dim,), "[*B, E]") != dims[:-1]:
            raise ValueError(
                f"enc must have shape [*B, E] = {dims[:-1] + (self.enc_dim,)} (*B of z_prev), got {tuple(enc.shape)}"
            )
        if self.grid:
            he = self.post_e(self._map(enc, self.enc_dim // self.grid**2)).unsqueeze(1)  # [prod B, 1, H, s, s], once per env
            if self.posterior_reads_state:
                hz = self.post_z(self._map(z_prev, self._cz))  # [prod B * K, H, s, s]
                h = hz.view(-1, dims[-1], *hz.shape[1:]) + he  # broadcast over K
            else:  # the state's layer contributes its bias only
                h = (he + self.post_z.bias.view(1, 1, -1, 1, 1)).expand(-1, dims[-1], -1, -1, -1)
            out = self.post_out(F.celu(h.flatten(0, 1)))  # [prod B * K, 2 cz, s, s]
            return self._stats(out.view(*dims, 2, -1).flatten(-2))
        hz = self.post_z(z_prev) if self.posterior_reads_state else self.post_z.bias.expand(*z_prev.shape[:-1], -1)
        h = F.celu(hz + self.post_e(enc).unsqueeze(-2))  # [*B, K, H] (enc part broadcast over K)
        return self._stats(self.post_out(h))

    def render(self, z: torch.Tensor) -> torch.Tensor:
        """y^bg = CNN_θ^RenderBG(z): ``[*B, K, Dbg]`` -> ``[*B, K, C, H, W]`` in [0, 1]."""
        dims = self._check_z(z)
        if self.grid:
            h = self.render_in(self._map(z, self._cz))  # [B*K, c0, s, s]
        else:
            side = self.image_size // 16
            h = self.render_in(z.reshape(-1, self.bg_dim))  # [B*K, c0 * side * side]
            h = h.view(-1, self.render_channels[0], side, side)  # [B*K, c0, H/16, W/16]
        y = torch.sigmoid(self.render_net(h))  # [B*K, C, H, W]
        return y.view(*dims, self.in_channels, self.image_size, self.image_size)

    def crop_context(self, image: torch.Tensor, position: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """Crop y^bg around each file: box (position, scale + Δ) -> ``[*B, K, N, C, g, g]``.

        Args:
            image: ``[*B, K, C, H, W]``; position, scale: the files' previous box ``[*B, K, N, 2]``.

        Raises:
            ValueError: on shapes that do not match.
        """
        check_float("image", image)
        idims = check_shape("image", image, (self.in_channels, None, None), "[*B, K, C, H, W]", min_batch=1)
        pdims = check_shape("position", position, (2,), "[*B, K, N, 2]", min_batch=2)
        if pdims[:-1] != idims:
            raise ValueError(
                f"position must have shape [*B, K, N, 2] with [*B, K] = {idims} (of image), "
                f"got {tuple(position.shape)}"
            )
        if tuple(scale.shape) != tuple(position.shape):
            raise ValueError(
                f"scale must have shape [*B, K, N, 2] = {tuple(position.shape)}, got {tuple(scale.shape)}"
            )
        box = torch.cat((position, scale + self.delta), dim=-1)  # [*B, K, N, 4]
        return crop(image, box, self.crop_size)  # [*B, K, N, C, g, g]

    def context(self, image: torch.Tensor, position: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """Per-file context e^bg_n = CNN_θ^EncodeBGProposal(crop): ``[*B, K, N, context_dim]``."""
        g, C = self.crop_size, self.in_channels
        crops = self.crop_context(image, position, scale)  # [*B, K, N, C, g, g]
        dims = crops.shape[:-3]
        return self.context_encoder(crops.reshape(-1, C, g, g)).view(*dims, self.context_dim)

    @staticmethod
    def log_ratio(z: torch.Tensor, prior: BackgroundStats, posterior: BackgroundStats) -> torch.Tensor:
        """log p(z) − log q(z), summed over Dbg: ``[*B, K]``."""
        lp = normal_log_prob(z, prior.loc, prior.scale).sum(-1)
        lq = normal_log_prob(z, posterior.loc, posterior.scale).sum(-1)
        return lp - lq

    # --- one step -------------------------------------------------------------------------

    def forward(
        self,
        z_prev: torch.Tensor,
        position: torch.Tensor,
        scale: torch.Tensor,
        enc: torch.Tensor | None = None,
        *,
        eps: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> BackgroundStep:
        """Sample z^bg_t (posterior if ``enc`` is given, else prior), render it, crop the file contexts.

        Args:
            z_prev: z^bg_{t-1} ``[*B, K, Dbg]`` (zeros at the start of an episode).
            position, scale: the files' previous box ``[*B, K, N, 2]``.
            enc: :meth:`encode` of x_t, ``[*B, E]``, computed once per env; ``None`` = generation.

        Keyword Args:
            eps: standard normal noise ``[*B, K, Dbg]``; drawn if ``None``.
            generator: for the drawn noise.

        Returns:
            :class:`BackgroundStep`; ``log_ratio`` is exactly 0 in generation.

        Raises:
            ValueError: on shapes that do not match.
        """
        dims = self._check_z(z_prev)
        prior = self.prior(z_prev)
        posterior = None if enc is None else self.posterior(z_prev, enc)
        if eps is None:
            eps = torch.randn(z_prev.shape, generator=generator, dtype=z_prev.dtype, device=z_prev.device)
        elif tuple(eps.shape) != tuple(z_prev.shape):
            raise ValueError(f"eps must have shape {tuple(z_prev.shape)} ([*B, K, Dbg]), got {tuple(eps.shape)}")
        src = prior if posterior is None else posterior
        z = src.loc + src.scale * eps  # [*B, K, Dbg], reparameterised
        if posterior is None:
            log_ratio = torch.zeros(dims, dtype=z.dtype, device=z.device)
        else:
            log_ratio = self.log_ratio(z, prior, posterior)
        image = self.render(z)  # [*B, K, C, H, W]
        return BackgroundStep(z, image, self.context(image, position, scale), log_ratio, prior, posterior)
