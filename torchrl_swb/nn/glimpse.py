"""Glimpses: the proposal box of a file, the spatial-transformer crop and place, the glimpse CNN.

Paper: Algorithm 1 step 4 and appendix "File-Slot Attachment and Glimpse Proposal"
(o = (u_m.position, u_m.scale), x_crop = crop(x, o), e = CNN(x_crop)).

Box convention (used by every ``nn`` part): a box is ``[..., 4] = (x, y, w, h)`` where ``(x, y)``
is the centre in normalised image coordinates in [-1, 1] (x along the width, y along the height,
(-1, -1) is the top-left corner of the top-left pixel) and ``(w, h)`` is the box size as a
fraction of the image width and height (1 = the whole image). ``grid_sample`` is always called
with ``align_corners=False``: a box ``(r0, c0, h_px, w_px)`` of pixels is
``x = 2 (c0 + w_px / 2) / W - 1``, ``y = 2 (r0 + h_px / 2) / H - 1``, ``w = w_px / W``, ``h = h_px / H``
(see :func:`pixel_box`). A file's ``where`` is this box followed by its depth, so ``where[..., :4]``
is a box.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_float, check_shape
from .matching import gather_slots

__all__ = ["pixel_box", "crop", "place", "place_window", "window_sizes", "GlimpseProposal", "GlimpseEncoder"]

_MIN_SCALE = 1e-3  # smallest box side (fraction of the image) used in divisions


def pixel_box(row: float, col: float, height: float, width: float, image_hw: tuple[int, int]) -> torch.Tensor:
    """The box ``(x, y, w, h)`` of the pixel block ``[row:row+height, col:col+width]``.

    Args:
        row, col: top-left pixel of the block.
        height, width: block size in pixels.
        image_hw: ``(H, W)`` of the image.

    Returns:
        a float tensor of shape ``[4]``.

    >>> pixel_box(0, 0, 64, 64, (64, 64)).tolist()
    [0.0, 0.0, 1.0, 1.0]
    """
    H, W = image_hw
    return torch.tensor([2 * (col + width / 2) / W - 1, 2 * (row + height / 2) / H - 1, width / W, height / H])


def _pixel_centres(h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    """Normalised coordinates of the pixel centres of an ``h x w`` grid, ``[h, w, 2]`` as (x, y)."""
    ys = (torch.arange(h, device=like.device, dtype=like.dtype) * 2 + 1) / h - 1
    xs = (torch.arange(w, device=like.device, dtype=like.dtype) * 2 + 1) / w - 1
    gx, gy = torch.meshgrid(xs, ys, indexing="xy")  # [h, w] each
    return torch.stack((gx, gy), dim=-1)


def _size2(size: int | tuple[int, int]) -> tuple[int, int]:
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


def crop(x: torch.Tensor, where: torch.Tensor, size: int | tuple[int, int] = 16) -> torch.Tensor:
    """Crop one glimpse per box with a spatial transformer (bilinear, zeros outside the image).

    The image is not copied per box: all boxes of an image share one ``grid_sample`` call over
    that image, with a grid of shape ``[B, P * h, w, 2]`` (P boxes per image).

    Args:
        x: images ``[*B, C, H, W]`` (float).
        where: boxes ``[*B, *S, >=4]`` (only ``[..., :4]`` is read, see the module docstring);
            ``*S`` are any box dims per image, e.g. ``K, N``.
        size: glimpse ``h`` (and ``w``), or ``(h, w)``.

    Returns:
        glimpses ``[*B, *S, C, h, w]``; differentiable w.r.t. ``x`` and ``where``.

    Raises:
        ValueError: if the shapes do not match (the leading dims of ``where`` must be those of ``x``).

    >>> x = torch.arange(16.).view(1, 4, 4)
    >>> crop(x, pixel_box(0, 2, 2, 2, (4, 4)), size=2)[0]
    tensor([[2., 3.],
            [6., 7.]])
    """
    check_float("x", x)
    batch = check_shape("x", x, (None, None, None), "[*B, C, H, W]")
    check_shape("where", where, (None,), "[*B, *S, >=4]", min_batch=len(batch))
    if tuple(where.shape[: len(batch)]) != batch or where.shape[-1] < 4:
        raise ValueError(
            f"where must have shape [*B, *S, >=4] with *B = {batch} (from x), got {tuple(where.shape)}"
        )
    h, w = _size2(size)
    C, H, W = x.shape[-3:]
    box_dims = tuple(where.shape[len(batch): -1])
    x_flat = x.reshape(-1, C, H, W)  # [B', C, H, W]
    boxes = where[..., :4].reshape(x_flat.shape[0], -1, 4)  # [B', P, 4]
    P = boxes.shape[1]
    base = _pixel_centres(h, w, boxes)  # [h, w, 2]
    grid = base * boxes[:, :, None, None, 2:4] + boxes[:, :, None, None, 0:2]  # [B', P, h, w, 2]
    out = F.grid_sample(x_flat, grid.reshape(-1, P * h, w, 2), align_corners=False)  # [B', C, P*h, w]
    out = out.view(-1, C, P, h, w).permute(0, 2, 1, 3, 4)  # [B', P, C, h, w]
    return out.reshape(*batch, *box_dims, C, h, w)


def place(glimpse: torch.Tensor, where: torch.Tensor, out_size: int | tuple[int, int]) -> torch.Tensor:
    """Put each glimpse on its own empty canvas inside its box (the inverse of :func:`crop`).

    Outside the box the canvas is 0 (so an alpha channel placed this way is 0 there).

    Args:
        glimpse: ``[*S, C, h, w]``.
        where: boxes ``[*S, >=4]`` (only ``[..., :4]`` is read); box sides are clamped to
            at least 1e-3.
        out_size: canvas ``H`` (and ``W``), or ``(H, W)``.

    Returns:
        canvases ``[*S, C, H, W]``; differentiable w.r.t. ``glimpse`` and ``where``.

    Raises:
        ValueError: if the shapes do not match.

    >>> g = torch.ones(1, 2, 2)
    >>> place(g, pixel_box(1, 1, 2, 2, (4, 4)), 4)[0]
    tensor([[0., 0., 0., 0.],
            [0., 1., 1., 0.],
            [0., 1., 1., 0.],
            [0., 0., 0., 0.]])
    """
    check_float("glimpse", glimpse)
    box_dims = check_shape("glimpse", glimpse, (None, None, None), "[*S, C, h, w]")
    check_shape("where", where, (None,), "[*S, >=4]")
    if tuple(where.shape[:-1]) != box_dims or where.shape[-1] < 4:
        raise ValueError(
            f"where must have shape [*S, >=4] with *S = {box_dims} (from glimpse), got {tuple(where.shape)}"
        )
    H, W = _size2(out_size)
    C, h, w = glimpse.shape[-3:]
    g_flat = glimpse.reshape(-1, C, h, w)  # [S', C, h, w]
    boxes = where[..., :4].reshape(-1, 4)  # [S', 4]
    base = _pixel_centres(H, W, boxes)  # [H, W, 2]
    grid = (base - boxes[:, None, None, 0:2]) / boxes[:, None, None, 2:4].clamp_min(_MIN_SCALE)  # [S', H, W, 2]
    out = F.grid_sample(g_flat, grid, align_corners=False)  # [S', C, H, W]
    return out.view(*box_dims, C, H, W)


def _window_bounds(centre: torch.Tensor, half: torch.Tensor, size: int, glimpse_side: int):
    """First and last pixel [S] (unclamped) that a placed glimpse can make nonzero along one axis.

    A placed glimpse is nonzero only within half a glimpse pixel past its box (bilinear with
    zero padding), i.e. for normalised coordinates in ``centre ± half (1 + 1 / glimpse_side)``;
    pixel i has its centre at ``(2 i + 1) / size - 1``.
    """
    reach = half * (1 + 1 / glimpse_side)
    lo = torch.floor((centre - reach + 1) * size / 2 - 0.5)
    hi = torch.ceil((centre + reach + 1) * size / 2 - 0.5)
    return lo, hi


def window_sizes(where: torch.Tensor, out_size: int | tuple[int, int], glimpse_hw: tuple[int, int]) -> torch.Tensor:
    """Rows and columns ``[S, 2]`` (long) of the smallest window that holds a placed glimpse.

    Args:
        where: boxes ``[S, >=4]``.
        out_size: canvas ``H`` (and ``W``), or ``(H, W)``.
        glimpse_hw: ``(h, w)`` of the glimpses.
    """
    H, W = _size2(out_size)
    with torch.no_grad():
        r_lo, r_hi = _window_bounds(where[:, 1], where[:, 3].clamp_min(_MIN_SCALE), H, glimpse_hw[0])
        c_lo, c_hi = _window_bounds(where[:, 0], where[:, 2].clamp_min(_MIN_SCALE), W, glimpse_hw[1])
        rows = (r_hi - r_lo + 1).clamp(1, H)
        cols = (c_hi - c_lo + 1).clamp(1, W)
    return torch.stack((rows, cols), dim=-1).long()


def _window(centre: torch.Tensor, half: torch.Tensor, size: int, glimpse_side: int) -> tuple[torch.Tensor, int]:
    """First pixel [S] and common length L of windows (inside the canvas) holding every glimpse."""
    lo, hi = _window_bounds(centre, half, size, glimpse_side)
    length = int(min(size, max(1, int((hi - lo).max().item()) + 1))) if lo.numel() else 1
    return lo.clamp(0, size - length).long(), length


def place_window(
    glimpse: torch.Tensor, where: torch.Tensor, out_size: int | tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`place` restricted to a window around each box: the same pixels, far less work.

    All glimpses share one window size ``(Lr, Lc)``, the smallest that holds the nonzero pixels
    of the largest box (at most the canvas); each window lies inside the canvas.

    Args:
        glimpse: ``[S, C, h, w]`` (one flat box dim).
        where: boxes ``[S, >=4]``.
        out_size: canvas ``H`` (and ``W``), or ``(H, W)``.

    Returns:
        ``(patch, top_left)``: ``patch [S, C, Lr, Lc]`` equals ``place(glimpse, where, out_size)``
        on the window rows ``top_left[:, 0] + [0, Lr)`` and columns ``top_left[:, 1] + [0, Lc)``
        and ``place`` is 0 outside it; ``top_left [S, 2]`` long (row, column). ``patch`` is
        differentiable w.r.t. ``glimpse`` and ``where``.

    Raises:
        ValueError: if the shapes do not match.

    >>> g = torch.rand(2, 3, 4, 4)
    >>> boxes = torch.tensor([[0.0, 0.0, 0.25, 0.25], [-0.5, 0.5, 0.125, 0.25]])
    >>> patch, tl = place_window(g, boxes, 32)
    >>> full = place(g, boxes, 32)
    >>> r, c = tl[1].tolist(); Lr, Lc = patch.shape[-2:]
    >>> bool(torch.allclose(full[1, :, r:r + Lr, c:c + Lc], patch[1])), float(full[1].sum() - patch[1].sum()) < 1e-4
    (True, True)
    """
    check_float("glimpse", glimpse)
    check_shape("glimpse", glimpse, (None, None, None, None), "[S, C, h, w]")
    if where.dim() != 2 or where.shape[0] != glimpse.shape[0] or where.shape[-1] < 4:
        raise ValueError(f"where must have shape [S, >=4] with S = {glimpse.shape[0]}, got {tuple(where.shape)}")
    H, W = _size2(out_size)
    C, h, w = glimpse.shape[-3:]
    x, y = where[:, 0], where[:, 1]
    sx, sy = where[:, 2].clamp_min(_MIN_SCALE), where[:, 3].clamp_min(_MIN_SCALE)
    with torch.no_grad():
        col0, Lc = _window(x, sx, W, w)
        row0, Lr = _window(y, sy, H, h)
    cols = (2 * (col0[:, None] + torch.arange(Lc, device=where.device)) + 1).to(where.dtype) / W - 1  # [S, Lc]
    rows = (2 * (row0[:, None] + torch.arange(Lr, device=where.device)) + 1).to(where.dtype) / H - 1  # [S, Lr]
    gx = ((cols - x[:, None]) / sx[:, None])[:, None, :].expand(-1, Lr, -1)  # [S, Lr, Lc]
    gy = ((rows - y[:, None]) / sy[:, None])[:, :, None].expand(-1, -1, Lc)  # [S, Lr, Lc]
    patch = F.grid_sample(glimpse, torch.stack((gx, gy), dim=-1), align_corners=False)  # [S, C, Lr, Lc]
    return patch, torch.stack((row0, col0), dim=-1)


class GlimpseProposal(nn.Module):
    """Proposal box of each file from its matched slot, optionally refined by an MLP of the file.

    Paper: Algorithm 1 step 4, o = f_proposal(s_{t-1,n}, u_{m_n}); the SPACE-based implementation
    takes o = (u_m.position, u_m.scale). With ``refine=True`` an MLP of (file, slot box) adds an
    offset to the position and to the log-size; its last layer starts at zero, so an untrained
    proposal is exactly the paper's slot box. The null slot (m = 0) has no box: a file matched to
    it proposes ``file_box`` (e.g. its previous position and size) if given, else the whole image.

    Args:
        file_dim: size Df of a file feature vector.

    Keyword Args:
        refine: add the MLP refinement (default True).
        hidden_dim: width of the refinement MLP.
        min_scale, max_scale: the proposed box sides are clamped to this range.

    Gradients: flow to ``files``, ``slot_box`` and ``file_box`` (and the MLP), not through the
    discrete ``match`` index.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> prop = GlimpseProposal(file_dim=6)
        >>> files = torch.randn(2, 3, 4, 6)                    # [B, K, N, Df]
        >>> slot_box = torch.rand(2, 5, 4)                     # [B, M+1, 4]
        >>> match = torch.randint(1, 5, (2, 3, 4))             # [B, K, N]
        >>> box = prop(files, slot_box, match)
        >>> box.shape
        torch.Size([2, 3, 4, 4])
        >>> torch.allclose(box[0, 0, 0], slot_box[0, match[0, 0, 0]].clamp(0.02, 1.0))  # untrained: slot box
        True
    """

    def __init__(
        self,
        file_dim: int,
        *,
        refine: bool = True,
        hidden_dim: int = 64,
        min_scale: float = 0.02,
        max_scale: float = 1.0,
    ) -> None:
        super().__init__()
        self.file_dim = file_dim
        self.refine = refine
        self.min_scale, self.max_scale = min_scale, max_scale
        if refine:
            self.mlp = nn.Sequential(nn.Linear(file_dim + 4, hidden_dim), nn.CELU(), nn.Linear(hidden_dim, 4))
            nn.init.zeros_(self.mlp[-1].weight)
            nn.init.zeros_(self.mlp[-1].bias)

    def forward(
        self,
        files: torch.Tensor,
        slot_box: torch.Tensor,
        match: torch.Tensor,
        file_box: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Propose one box per file.

        Args:
            files: file features ``[*B, K, N, Df]``.
            slot_box: slot boxes ``[*B, M+1, 4]`` (position, size; row 0 = null slot, ignored).
            match: matched slot index ``[*B, K, N]`` (long, in ``[0, M]``).
            file_box: fallback box for files matched to the null slot ``[*B, K, N, 4]``;
                ``None`` = the whole image.

        Returns:
            boxes ``[*B, K, N, 4]``.

        Raises:
            ValueError: if the shapes do not match.
        """
        bdims = check_shape("files", files, (None, None, self.file_dim), "[*B, K, N, Df]")
        fdims = tuple(files.shape[:-1])  # (*B, K, N)
        if check_shape("slot_box", slot_box, (None, 4), "[*B, M+1, 4]") != bdims or tuple(match.shape) != fdims:
            raise ValueError(
                f"files [*B, K, N, Df], slot_box [*B, M+1, 4] and match [*B, K, N] disagree: got "
                f"{tuple(files.shape)}, {tuple(slot_box.shape)}, {tuple(match.shape)}"
            )
        box = gather_slots(slot_box, match)  # [*B, K, N, 4]
        if file_box is None:
            null = box.new_tensor([0.0, 0.0, 1.0, 1.0])
        else:
            check_shape("file_box", file_box, (4,), "[*B, K, N, 4]")
            if tuple(file_box.shape[:-1]) != fdims:
                raise ValueError(f"file_box must have shape [*B, K, N, 4] = {fdims + (4,)}, got {tuple(file_box.shape)}")
            null = file_box
        box = torch.where((match == 0).unsqueeze(-1), null, box)
        position, size = box[..., :2], box[..., 2:].clamp(self.min_scale, self.max_scale)
        if self.refine:
            delta = self.mlp(torch.cat((files, position, size), dim=-1))  # [*B, K, N, 4]
            position = position + delta[..., :2]
            size = (size * delta[..., 2:].exp()).clamp(self.min_scale, self.max_scale)
        return torch.cat((position, size), dim=-1)


class GlimpseEncoder(nn.Module):
    """Glimpse CNN: a ``C x 16 x 16`` crop to an encoding e (paper: e_glimpse = CNN(x_crop), size 128).

    Keyword Args:
        in_channels: image channels C (3).
        glimpse_size: glimpse side (16; must be divisible by 4).
        out_dim: encoding size (128 in the paper's table).
        channels: widths of the two stride-2 convolutions.

    Gradients: flow to the parameters and to the glimpses (so to the image and the boxes
    through :meth:`crop_and_encode`).

    Example:
        >>> _ = torch.manual_seed(0)
        >>> enc = GlimpseEncoder(out_dim=8, channels=(4, 8))
        >>> x = torch.rand(2, 3, 32, 32)                                   # [B, 3, H, W]
        >>> box = torch.tensor([0.0, 0.0, 0.5, 0.5]).expand(2, 3, 4, 4)    # [B, K, N, 4]
        >>> enc.crop_and_encode(x, box).shape                              # [B, K, N, 8]
        torch.Size([2, 3, 4, 8])
    """

    def __init__(
        self,
        *,
        in_channels: int = 3,
        glimpse_size: int = 16,
        out_dim: int = 128,
        channels: tuple[int, int] = (32, 64),
    ) -> None:
        super().__init__()
        if glimpse_size % 4:
            raise ValueError(f"glimpse_size must be divisible by 4, got {glimpse_size}")
        self.in_channels, self.glimpse_size, self.out_dim = in_channels, glimpse_size, out_dim
        c1, c2 = channels
        side = glimpse_size // 4
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, c1, 3, stride=2, padding=1), nn.CELU(),  # [., c1, g/2, g/2]
            nn.Conv2d(c1, c2, 3, stride=2, padding=1), nn.CELU(),  # [., c2, g/4, g/4]
            nn.Flatten(), nn.Linear(c2 * side * side, out_dim),
        )

    def forward(self, glimpse: torch.Tensor) -> torch.Tensor:
        """Encode glimpses ``[*S, C, g, g]`` to ``[*S, out_dim]``.

        Raises:
            ValueError: if ``glimpse`` is not ``[*S, C, g, g]``.
        """
        g, C = self.glimpse_size, self.in_channels
        dims = check_shape("glimpse", glimpse, (C, g, g), f"[*S, {C}, {g}, {g}]")
        flat = glimpse.reshape(-1, C, g, g).contiguous(memory_format=torch.channels_last)  # faster convolutions
        return self.net(flat).view(*dims, self.out_dim)

    def crop_and_encode(self, x: torch.Tensor, where: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Crop ``x [*B, C, H, W]`` at ``where [*B, *S, >=4]`` and encode: ``[*B, *S, out_dim]``.

        ``rows`` (bool ``[*B, *S]``, optional) encodes only the glimpses where it is true; the
        others come back as zeros (their encoder work is skipped, not masked afterwards).
        """
        glimpses = crop(x, where, self.glimpse_size)  # [*B, *S, C, g, g]
        if rows is None:
            return self(glimpses)
        dims = tuple(where.shape[:-1])
        if rows.dtype != torch.bool or tuple(rows.shape) != dims:
            raise ValueError(f"rows must be a bool tensor of shape [*B, *S] = {dims}, got {rows.dtype} {tuple(rows.shape)}")
        idx = rows.reshape(-1).nonzero().squeeze(-1)  # [R]
        encoded = self(glimpses.reshape(-1, *glimpses.shape[-3:])[idx])  # [R, out_dim]
        return encoded.new_zeros(math.prod(dims), self.out_dim).index_copy_(0, idx, encoded).view(
            *dims, self.out_dim)
