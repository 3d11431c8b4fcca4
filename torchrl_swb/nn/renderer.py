"""Rendering a particle: glimpse decoder, placement by ``where``, depth compositing, log p(x | s).

Paper: appendix "Rendering" (mu = render(z_bg, z_1:N), sigma a hyper-parameter: 0.05 sprites,
0.075 maze, 0.1 3D), rendered like SPACE / GSWM: every visible file decodes its ``what`` to an
RGB + alpha glimpse, the glimpse is placed in its box, and the files are mixed per pixel with
weights softmax(-depth / temperature) restricted to where they are opaque:

    imp_n = alpha_n * exp(-depth_n / T),   w_n = imp_n / sum_n' imp_n'
    mu    = sum_n w_n alpha_n rgb_n + (1 - sum_n w_n alpha_n) * background

so smaller depth is nearer, one file with alpha = 1 shows its RGB, and where no file is opaque
the background shows. This mix is idempotent: two opaque copies of one object at one place render
exactly like one, so a duplicate file costs the likelihood nothing (a non-idempotent "sum" mix was
built and measured, and helped no shipped model: docs/experiments/pretraining_sprites.md).
Invisible files are dropped before decoding and placing (no compute, no effect). ``where = [..., 5] = (x, y, w, h, depth)``, the box convention of :mod:`.glimpse`.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from ._checks import check_float, check_shape
from .glimpse import place_window, window_sizes

__all__ = ["GlimpseDecoder", "composite_glimpses", "composite_log_likelihood", "gaussian_log_likelihood", "Renderer"]

_TINY = 1e-30  # alpha floor inside the log of the depth weights


class GlimpseDecoder(nn.Module):
    """Decode ``what [*S, Dw]`` to an RGB + alpha glimpse ``[*S, C + 1, g, g]`` in (0, 1) (sigmoid).

    Keyword Args:
        what_dim: size Dw of ``what`` (32 in the paper's table).
        glimpse_size: glimpse side g (16; divisible by 4).
        out_channels: colour channels C (3); the last output channel is alpha.
        channels: widths ``(c0, c1)`` of the ``g/4`` and ``g/2`` feature maps (two x2
            upsamplings by sub-pixel convolution, the last one straight to C + 1 channels).

    Gradients: flow to the parameters and ``what``.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> dec = GlimpseDecoder(what_dim=4, channels=(8, 8))
        >>> g = dec(torch.randn(2, 3, 4))               # [*S, Dw] -> [*S, 4, 16, 16]
        >>> g.shape, bool(((g > 0) & (g < 1)).all())
        (torch.Size([2, 3, 4, 16, 16]), True)
    """

    def __init__(
        self,
        *,
        what_dim: int = 32,
        glimpse_size: int = 16,
        out_channels: int = 3,
        channels: tuple[int, int] = (32, 32),
    ) -> None:
        super().__init__()
        if glimpse_size % 4:
            raise ValueError(f"glimpse_size must be divisible by 4, got {glimpse_size}")
        self.what_dim, self.glimpse_size, self.out_channels = what_dim, glimpse_size, out_channels
        c0, c1 = channels
        side = glimpse_size // 4
        self.fc = nn.Linear(what_dim, c0 * side * side)
        # sub-pixel convolutions (3x3 conv to 4x the channels, then PixelShuffle(2)): the same
        # upsampling as a stride-2 transposed convolution, about 1.5x faster on CPU here
        self.net = nn.Sequential(
            nn.CELU(), nn.Unflatten(1, (c0, side, side)),  # [., c0, g/4, g/4]
            nn.Conv2d(c0, 4 * c1, 3, padding=1), nn.PixelShuffle(2), nn.CELU(),  # [., c1, g/2, g/2]
            nn.Conv2d(c1, 4 * (out_channels + 1), 3, padding=1), nn.PixelShuffle(2),  # [., C + 1, g, g]
        )

    def forward(self, what: torch.Tensor) -> torch.Tensor:
        """``what [*S, Dw]`` -> glimpses ``[*S, C + 1, g, g]`` (RGB then alpha)."""
        dims = check_shape("what", what, (self.what_dim,), "[*S, Dw]")
        g = self.glimpse_size
        h = self.net[:2](self.fc(what.reshape(-1, self.what_dim)))  # [S', c0, g/4, g/4]
        out = self.net[2:](h.contiguous(memory_format=torch.channels_last))  # [S', C + 1, g, g], channels-last (faster convolutions)
        return torch.sigmoid(out).view(*dims, self.out_channels + 1, g, g)


def _place_in_windows(
    glimpses: torch.Tensor, where: torch.Tensor, owner: torch.Tensor, out_size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Place ``glimpses [V, C1, g, g]`` by ``where [V, >=4]`` on windows, as flat pixel entries.

    Files are grouped by window size class (at most 8, 16, 32, ... pixels, the class of the
    larger side), so one large box does not enlarge every window; this is a loop over at most
    log2(H) size classes, never over files.

    Returns:
        ``pixel [E]`` (index into ``[P'·H·W]`` via ``owner``), ``layers [C1, E]`` (the placed
        values, channels first) and ``entry [E]`` (which of the V files each entry belongs to).
    """
    H, W = out_size
    C1, gh, gw = glimpses.shape[-3:]
    side = window_sizes(where, out_size, (gh, gw)).amax(-1)  # [V]
    size_class = torch.ceil(torch.log2(side.clamp_min(8).float())).long()  # [V]
    pixels, layers, entries = [], [], []
    for c in size_class.unique().tolist():
        sel = (size_class == c).nonzero().squeeze(-1)  # [Vc]
        patch, top_left = place_window(glimpses[sel], where[sel], out_size)  # [Vc, C1, Lr, Lc]
        Lr, Lc = patch.shape[-2:]
        rows = top_left[:, 0, None, None] + torch.arange(Lr, device=sel.device)[:, None]  # [Vc, Lr, 1]
        cols = top_left[:, 1, None, None] + torch.arange(Lc, device=sel.device)  # [Vc, 1, Lc]
        pixels.append(((owner[sel, None, None] * H + rows) * W + cols).reshape(-1))  # [Vc·Lr·Lc]
        layers.append(patch.transpose(0, 1).reshape(C1, -1))  # [C1, Vc·Lr·Lc]
        entries.append(sel.repeat_interleave(Lr * Lc))
    if not pixels:
        empty = owner.new_zeros(0)
        return empty, glimpses.new_zeros(C1, 0), empty
    return torch.cat(pixels), torch.cat(layers, dim=1), torch.cat(entries)


class _Entries(NamedTuple):
    """The placed pixel entries of the visible files of ``n_img`` images (:func:`_composite_entries`)."""

    pixel: torch.Tensor  # [E] flat index into [n_img·H·W]
    image: torch.Tensor  # [E] the image (in [0, n_img)) of each entry
    rgb: torch.Tensor  # [C, E] the placed colour
    share: torch.Tensor  # [E] imp_n alpha_n / max(1, sum_n' imp_n') of the entry's file at its pixel
    n_img: int
    size: tuple[int, int]
    shared: torch.Tensor  # [E'] the entries on pixels that several entries cover
    shared_pixel: torch.Tensor  # [E'] their pixel, as an index into the n_shared such pixels
    n_shared: int


def _check_composite_inputs(glimpses, where, out_size, visible, presence, background):
    check_float("glimpses", glimpses)
    file_dims = check_shape("glimpses", glimpses, (None, None, None), "[*P, N, C + 1, g, g]", min_batch=1)
    wdims = check_shape("where", where, (5,), "[*P, N, 5]", min_batch=1)
    if wdims != file_dims:
        raise ValueError(
            f"glimpses [*P, N, C + 1, g, g] and where [*P, N, 5] disagree: got "
            f"{tuple(glimpses.shape)} and {tuple(where.shape)}"
        )
    for name, t in (("visible", visible), ("presence", presence)):
        if t is not None and tuple(t.shape) != file_dims:
            raise ValueError(f"{name} must have shape [*P, N] = {file_dims}, got {tuple(t.shape)}")
    if visible is not None and visible.dtype != torch.bool:
        raise ValueError(f"visible must be a bool tensor, got {visible.dtype}")
    H, W = (out_size, out_size) if isinstance(out_size, int) else tuple(out_size)
    P = file_dims[:-1]
    if background is not None:
        _check_broadcast("background", background, (*P, glimpses.shape[-3] - 1, H, W))
    return file_dims, (H, W)


def _check_broadcast(name: str, t: torch.Tensor, want: tuple[int, ...]) -> None:
    """Refuse ``t`` unless it broadcasts to ``want = (*P, C, H, W)``, naming it."""
    try:
        ok = torch.broadcast_shapes(t.shape, want) == torch.Size(want)
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(f"{name} must be broadcastable to [*P, C, H, W] = {want}, got {tuple(t.shape)}")


def _visible_index(where: torch.Tensor, visible: torch.Tensor | None) -> torch.Tensor:
    """``[V]``: the flat indices (in ``[P'·N]``) of the visible files (every file when ``visible`` is None)."""
    if visible is None:
        return torch.arange(where[..., 0].numel(), device=where.device)
    return visible.reshape(-1).nonzero().squeeze(-1)


def _composite_entries(glimpses, where, size, visible, presence, depth_temperature) -> _Entries:
    """Place the visible files' glimpses on windows and weigh each entry by the depth mix."""
    idx = _visible_index(where, visible)
    flat_g = glimpses.reshape(-1, *glimpses.shape[-3:])  # [P'·N, C + 1, g, g]
    pres = None if presence is None else presence.reshape(-1)[idx]
    return _entries(flat_g[idx], where.reshape(-1, 5)[idx], idx, glimpses.shape[:-3], size, pres, depth_temperature)


def _entries(glimpses, where, idx, file_dims, size, presence, depth_temperature) -> _Entries:
    """:func:`_composite_entries` from the visible rows: ``glimpses [V, C + 1, g, g]``, ``where
    [V, 5]``, ``idx [V]`` their flat index in ``file_dims = (*P, N)``, ``presence [V]`` or None."""
    *P, N = file_dims
    H, W = size
    n_img = math.prod(P)
    owner = torch.div(idx, N, rounding_mode="floor")  # [V] image of each visible file
    pixel, layers, entry = _place_in_windows(glimpses, where, owner, (H, W))
    # pixel [E] flat index into [P'·H·W], layers [C + 1, E], entry [E] its visible file in [0, V)
    rgb, alpha = layers[:-1], layers[-1]
    if presence is not None:
        alpha = alpha * presence[entry]
    depth = where[:, 4][entry]  # [E]
    # imp_n = alpha_n exp(-depth_n / T), scaled per pixel by the largest one (w is invariant to
    # this): every scaled imp is in [0, 1], the top file's is 1, so nothing overflows or vanishes.
    # Each entry's share of its pixel is imp_n alpha_n / max(1, sum imp). A pixel that one entry
    # alone covers (most of them) has imp = 1, sum 1, share = alpha (the same value and gradient);
    # the depth mix is computed only for the entries of pixels that several files cover, on a
    # compact index of those pixels, so no per-pixel buffer of every image is needed but a count
    small = torch.uint8 if N < 256 else torch.int32  # a pixel holds at most N entries (one per file of its image)
    count = torch.zeros(n_img * H * W, dtype=small, device=pixel.device)  # uint8: 4x less memory to clear
    count.index_add_(0, pixel, torch.ones_like(pixel, dtype=small))
    shared = (count[pixel] > 1).nonzero().squeeze(-1)  # [E'] entries on pixels covered more than once
    share, where_at, n_shared = alpha, shared, 0
    if shared.numel():
        _, where_at = torch.unique(pixel[shared], return_inverse=True)  # [E'] compact pixel index
        n_shared = int(where_at.max()) + 1
        log_imp = alpha[shared].clamp_min(_TINY).log() - depth[shared] / depth_temperature  # [E']
        top = log_imp.new_full((n_shared,), float("-inf")).scatter_reduce_(0, where_at, log_imp.detach(), "amax")
        imp = torch.exp(log_imp - top[where_at])  # [E']
        den = imp.new_zeros(n_shared).index_add_(0, where_at, imp)  # sum_n imp_n per shared pixel
        share = alpha.index_copy(0, shared, imp * alpha[shared] / den[where_at].clamp_min(1.0))
    return _Entries(pixel, owner[entry], rgb, share, n_img, (H, W), shared, where_at, n_shared)


def composite_glimpses(
    glimpses: torch.Tensor,
    where: torch.Tensor,
    out_size: int | tuple[int, int],
    *,
    visible: torch.Tensor | None = None,
    presence: torch.Tensor | None = None,
    background: torch.Tensor | None = None,
    depth_temperature: float = 1.0,
) -> torch.Tensor:
    """Place the glimpses of N files per image by ``where`` and composite them by depth.

    Only the visible files are placed (a gather of the visible rows), each only on a window
    around its box (:func:`~torchrl_swb.nn.glimpse.place_window`), and summed into the images
    with one ``index_add``; an invisible file costs nothing and changes nothing.

    Args:
        glimpses: RGB + alpha glimpses ``[*P, N, C + 1, g, g]`` (alpha last, in [0, 1]).
        where: ``[*P, N, 5]`` = box (x, y, w, h) and depth (smaller = nearer).
        out_size: image ``H`` (and ``W``) or ``(H, W)``.

    Keyword Args:
        visible: ``[*P, N]`` bool; ``None`` = every file is visible.
        presence: ``[*P, N]`` float in [0, 1] multiplying each file's alpha (SPACE's z_pres).
        background: broadcastable to ``[*P, C, H, W]``; ``None`` = black.
        depth_temperature: T in softmax(-depth / T); small T gives a hard z-buffer.

    Returns:
        the mean image ``[*P, C, H, W]``; differentiable w.r.t. glimpses, where, presence and
        background (not ``visible``).

    Raises:
        ValueError: if the shapes do not match.

    >>> g = torch.ones(1, 1, 4, 2, 2)                        # one white opaque 2x2 glimpse
    >>> where = torch.tensor([[[0.5, 0.5, 0.5, 0.5, 0.0]]])  # bottom-right quarter of a 4x4 image
    >>> composite_glimpses(g, where, 4)[0, 0].round(decimals=4)
    tensor([[0., 0., 0., 0.],
            [0., 0., 0., 0.],
            [0., 0., 1., 1.],
            [0., 0., 1., 1.]])
    """
    file_dims, (H, W) = _check_composite_inputs(glimpses, where, out_size, visible, presence, background)
    P = file_dims[:-1]
    ent = _composite_entries(glimpses, where, (H, W), visible, presence, depth_temperature)
    return _image_from_entries(ent, P, background)


def _image_from_entries(ent: _Entries, P, background) -> torch.Tensor:
    """The mean images ``[*P, C, H, W]`` of placed entries: sum_n share_n rgb_n + (1 - cover) bg."""
    (H, W), C = ent.size, ent.rgb.shape[0]
    HW = H * W
    at = (ent.image * (C * HW) + (ent.pixel - ent.image * HW))[None] + torch.arange(C, device=ent.pixel.device)[:, None] * HW
    fg = ent.share.new_zeros(ent.n_img * C * HW).index_add_(0, at.reshape(-1), (ent.share * ent.rgb).reshape(-1))
    fg = fg.view(*P, C, H, W)  # sum_n share_n rgb_n, contiguous
    if background is None:
        return fg
    cover = ent.share.new_zeros(ent.n_img * HW).index_add_(0, ent.pixel, ent.share).view(*P, 1, H, W)  # fg alpha / den
    return torch.addcmul(fg, 1.0 - cover, background)


def composite_log_likelihood(
    x: torch.Tensor,
    glimpses: torch.Tensor,
    where: torch.Tensor,
    sigma: float,
    *,
    visible: torch.Tensor | None = None,
    presence: torch.Tensor | None = None,
    background: torch.Tensor | None = None,
    depth_temperature: float = 1.0,
) -> torch.Tensor:
    """``gaussian_log_likelihood(x, composite_glimpses(...), sigma)`` without the mean images.

    The mean is mu = fg + (1 - cover) bg, so with y = x - bg and d = mu - bg (zero where no
    file is placed) the squared error is sum_p y_p^2 - 2 sum_p y_p d_p + sum_p d_p^2. The
    first term needs no file; d is a sum over the placed entries e of b_e = share_e (rgb_e -
    bg_e), so sum_p y_p d_p = sum_e b_e y_p(e) and sum_p d_p^2 = sum_e b_e d_p(e): only the
    covered pixels are touched: no full image is composited, subtracted or reduced. Most
    pixels hold one entry, whose d is its own b; the sums run over the entries of pixels that
    several files cover, on a compact index of those pixels. The two per-image sums are accumulated in float64, so
    the large sum_p y_p^2 does not swallow the particles' differences.

    Args:
        x: the observation, broadcastable to ``[*P, C, H, W]`` (e.g. ``[*B, 1, C, H, W]``).
        glimpses, where: as :func:`composite_glimpses`.
        sigma: the likelihood std.

    Keyword Args:
        visible, presence, background, depth_temperature: as :func:`composite_glimpses`.

    Returns:
        ``[*P]``, equal to the dense form within float32 rounding; differentiable like it
        (w.r.t. glimpses, where, presence, background and ``x``).

    Raises:
        ValueError: if the shapes do not match.

    >>> g = torch.rand(2, 3, 4, 8, 8); where = torch.rand(2, 3, 5) - 0.5; x = torch.rand(2, 3, 16, 16)
    >>> dense = gaussian_log_likelihood(x, composite_glimpses(g, where, 16), 0.1)
    >>> bool(torch.allclose(composite_log_likelihood(x, g, where, 0.1), dense, rtol=1e-5, atol=1e-3))
    True
    """
    file_dims, (H, W) = _check_composite_inputs(glimpses, where, x.shape[-2:] if x.dim() >= 3 else (0, 0),
                                                visible, presence, background)
    P = file_dims[:-1]
    C = glimpses.shape[-3] - 1
    check_float("x", x)
    _check_broadcast("x", x, (*P, C, H, W))
    ent = _composite_entries(glimpses, where, (H, W), visible, presence, depth_temperature)
    return _log_likelihood_from_entries(x, ent, P, sigma, background)


def _log_likelihood_from_entries(x, ent: _Entries, P, sigma: float, background) -> torch.Tensor:
    """The squared-error decomposition of :func:`composite_log_likelihood` on placed entries."""
    C = ent.rgb.shape[0]
    H, W = ent.size
    HW = H * W
    y = x if background is None else x - background
    # sum_p y_p^2 per image, at y's own (broadcast) size; float64
    yy = y.double().square().sum((-3, -2, -1)).expand(P).reshape(-1)  # [P']
    full, local = (*P, C, H, W), ent.pixel - ent.image * HW
    y_at = _gather_pixels(y, full, ent.image, local)  # [C, E]
    b = ent.share * ent.rgb  # [C, E]
    if background is not None:
        b = b - ent.share * _gather_pixels(background, full, ent.image, local)
    # d at each entry's pixel: b itself where one entry covers the pixel, else the sum over the
    # pixel's entries (on the compact index of the shared pixels)
    d_at = b
    if ent.n_shared:
        d_shared = b.new_zeros(ent.n_shared, C).index_add_(0, ent.shared_pixel, b[:, ent.shared].t())
        d_at = b.index_copy(1, ent.shared, d_shared[ent.shared_pixel].t())  # [C, E]
    per_entry = (b * (d_at - 2.0 * y_at)).sum(0)  # [E]
    sq = yy.index_add(0, ent.image, per_entry.double()).to(x.dtype)  # [P']
    n = C * HW
    return (sq * (-0.5 / sigma**2) - n * (math.log(sigma) + 0.5 * math.log(2 * math.pi))).view(P)


def _gather_pixels(images: torch.Tensor, full: tuple[int, ...], image: torch.Tensor, pixel: torch.Tensor) -> torch.Tensor:
    """``images`` broadcast to ``full = (*P, C, H, W)``, at flat image ``image [E]`` (in [0, P'))
    and pixel ``pixel [E]`` (row-major in H·W): ``[C, E]``, read from ``images`` at its own size
    (a broadcast dim has stride 0), so no broadcast image is materialised; differentiable."""
    images = images.contiguous()
    *P, C, H, W = full
    stride = images.expand(full).stride()
    offset = torch.zeros_like(image)
    rest = image
    for dim in range(len(P) - 1, -1, -1):  # unravel the flat image index over the P dims
        if stride[dim]:
            offset = offset + (rest % P[dim]) * stride[dim]
        rest = torch.div(rest, P[dim], rounding_mode="floor")
    row = torch.div(pixel, W, rounding_mode="floor")
    offset = offset + row * stride[-2] + (pixel - row * W) * stride[-1]  # [E]
    at = offset[None] + torch.arange(C, device=image.device)[:, None] * stride[-3]  # [C, E]
    return images.reshape(-1)[at]


def gaussian_log_likelihood(x: torch.Tensor, mean: torch.Tensor, sigma: float) -> torch.Tensor:
    """log N(x | mean, sigma^2 I) summed over the last three (C, H, W) dims.

    Args:
        x: observation, broadcastable to ``mean`` (e.g. ``x.unsqueeze(-4)`` against particles).
        mean: rendered means ``[*P, C, H, W]``.
        sigma: the fixed standard deviation.

    Returns:
        ``[*P]``; differentiable w.r.t. ``mean`` (and ``x``).

    >>> gaussian_log_likelihood(torch.zeros(1, 1, 1), torch.zeros(1, 1, 1), 1.0)
    tensor(-0.9189)
    """
    n = math.prod(mean.shape[-3:])
    # the norm reduces mean - x in one pass, whatever its strides (no squared copy: 4x faster here
    # than square().sum())
    sq = torch.linalg.vector_norm(mean - x, dim=(-3, -2, -1)).square()
    return sq * (-0.5 / sigma**2) - n * (math.log(sigma) + 0.5 * math.log(2 * math.pi))


class Renderer(nn.Module):
    """Render the mean image of every particle from its files and score x under it (appendix Rendering).

    Keyword Args:
        what_dim: size of ``what`` (32).
        image_size: output side (64) or ``(H, W)``.
        glimpse_size: decoded glimpse side (16).
        sigma: fixed likelihood std (0.05 sprites, 0.075 maze, 0.1 3D).
        depth_temperature: T of the depth softmax (1.0).
        decoder: a :class:`GlimpseDecoder` to use (e.g. shared with the encoder's SPACE
            objective); ``None`` builds one.

    Gradients: the mean and log-likelihood are differentiable w.r.t. ``what``, ``where``, the
    background and the decoder's parameters; not w.r.t. the ``visible`` mask.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> r = Renderer(what_dim=4, image_size=32, decoder=GlimpseDecoder(what_dim=4, channels=(8, 8)))
        >>> what = torch.randn(2, 3, 4, 4)                          # [B, K, N, Dw]
        >>> where = torch.tensor([0.0, 0.0, 0.3, 0.3, 0.0]).expand(2, 3, 4, 5)
        >>> visible = torch.rand(2, 3, 4) < 0.5                     # [B, K, N]
        >>> mean = r(what, where, visible)                          # [B, K, 3, H, W]
        >>> mean.shape, r.log_likelihood(torch.rand(2, 3, 32, 32), mean).shape
        (torch.Size([2, 3, 3, 32, 32]), torch.Size([2, 3]))
    """

    def __init__(
        self,
        *,
        what_dim: int = 32,
        image_size: int | tuple[int, int] = 64,
        glimpse_size: int = 16,
        sigma: float = 0.05,
        depth_temperature: float = 1.0,
        decoder: GlimpseDecoder | None = None,
    ) -> None:
        super().__init__()
        self.decoder = decoder if decoder is not None else GlimpseDecoder(what_dim=what_dim, glimpse_size=glimpse_size)
        if self.decoder.what_dim != what_dim:
            raise ValueError(f"decoder.what_dim = {self.decoder.what_dim} but what_dim = {what_dim}")
        self.what_dim = what_dim
        self.image_size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        self.sigma, self.depth_temperature = sigma, depth_temperature

    def forward(
        self,
        what: torch.Tensor,
        where: torch.Tensor,
        visible: torch.Tensor | None = None,
        background: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Mean image of each particle.

        Args:
            what: ``[*P, N, Dw]`` (e.g. ``*P = *B, K``).
            where: ``[*P, N, 5]`` (box, depth).
            visible: ``[*P, N]`` bool, ``None`` = all visible; invisible files are not decoded.
            background: broadcastable to ``[*P, 3, H, W]`` (e.g. ``[*B, 1, 3, H, W]`` for one
                background per env); ``None`` = black.

        Returns:
            ``[*P, 3, H, W]``.

        Raises:
            ValueError: if the shapes do not match.
        """
        dims = self._check_files(what, where, visible)
        if background is not None:
            _check_broadcast("background", background, (*dims[:-1], self.decoder.out_channels, *self.image_size))
        return _image_from_entries(self._visible_entries(what, where, visible), dims[:-1], background)

    def _visible_entries(self, what, where, visible) -> _Entries:
        """Decode only the visible files and place them (an invisible file costs nothing)."""
        idx = _visible_index(where, visible)  # [V]
        decoded = self.decoder(what.reshape(-1, self.what_dim)[idx])  # [V, C + 1, g, g]
        return _entries(decoded, where.reshape(-1, 5)[idx], idx, tuple(what.shape[:-1]), self.image_size, None,
                        self.depth_temperature)

    def _check_files(self, what, where, visible) -> tuple[int, ...]:
        """Check what / where / visible and return their dims ``(*P, N)``."""
        check_shape("what", what, (None, self.what_dim), "[*P, N, Dw]")
        dims = tuple(what.shape[:-1])  # (*P, N)
        if tuple(where.shape) != dims + (5,):
            raise ValueError(f"where must have shape [*P, N, 5] = {dims + (5,)}, got {tuple(where.shape)}")
        if visible is not None and (tuple(visible.shape) != dims or visible.dtype != torch.bool):
            raise ValueError(
                f"visible must be a bool tensor of shape [*P, N] = {dims}, got {visible.dtype} {tuple(visible.shape)}"
            )
        return dims

    def score(
        self,
        x: torch.Tensor,
        what: torch.Tensor,
        where: torch.Tensor,
        visible: torch.Tensor | None = None,
        background: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """log p(x | s) of each particle without drawing its mean image: equal (within float32
        rounding, gradients too) to ``self.log_likelihood(x, self(what, where, visible, background))``
        and faster (:func:`composite_log_likelihood`: only the pixels the files cover are touched;
        the decoded glimpses are placed straight from the visible rows).

        Args:
            x: the observation, broadcastable to ``[*P, 3, H, W]`` (e.g. ``[*B, 1, 3, H, W]``
                against ``*P = *B, K``).
            what, where, visible, background: as :meth:`forward`.

        Returns:
            ``[*P]``.

        Raises:
            ValueError: if the shapes do not match.

        Example:
            >>> _ = torch.manual_seed(0)
            >>> r = Renderer(what_dim=4, image_size=32, decoder=GlimpseDecoder(what_dim=4, channels=(8, 8)))
            >>> what, where = torch.randn(2, 3, 4, 4), torch.rand(2, 3, 4, 5) - 0.5
            >>> visible, x = torch.rand(2, 3, 4) < 0.5, torch.rand(2, 1, 3, 32, 32)
            >>> dense = r.log_likelihood(x[:, 0], r(what, where, visible))
            >>> bool(torch.allclose(r.score(x, what, where, visible), dense, rtol=1e-5, atol=1e-2))
            True
        """
        P = self._check_files(what, where, visible)[:-1]
        check_float("x", x)
        full = (*P, self.decoder.out_channels, *self.image_size)
        _check_broadcast("x", x, full)
        if background is not None:
            _check_broadcast("background", background, full)
        return _log_likelihood_from_entries(x, self._visible_entries(what, where, visible), P, self.sigma, background)

    def log_likelihood(self, x: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """log p(x | s) per particle with the fixed sigma, summed over pixels.

        Args:
            x: the observation ``[*B, 3, H, W]`` (one per env, shared by the particles) or
                ``[*B, K, 3, H, W]``.
            mean: rendered means ``[*B, K, 3, H, W]``.

        Returns:
            ``[*B, K]``.

        Raises:
            ValueError: if ``x`` is neither ``mean``'s shape nor that without the K dim.
        """
        check_float("x", x)
        if x.dim() == mean.dim() - 1 and x.shape == mean.shape[:-4] + mean.shape[-3:]:
            x = x.unsqueeze(-4)  # [*B, 1, 3, H, W], broadcast lazily over K
        elif x.shape != mean.shape:
            raise ValueError(
                f"x must have shape [*B, 3, H, W] or [*B, K, 3, H, W] matching mean {tuple(mean.shape)}, "
                f"got {tuple(x.shape)}"
            )
        return gaussian_log_likelihood(x, mean, self.sigma)
