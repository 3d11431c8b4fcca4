"""SPACE-like grid image encoder: per-cell presence, box and features; top-M slots; SPACE loss.

Paper: appendix "Image Encoder" (u^CNN_{1:GxG} = CNN(x_t), each cell = (pres, position, scale,
features); u_{1:M} = SelectTopM(u^CNN, key=pres, count=M); u_{0:M} = null slot ∪ u_{1:M}) and
appendix "Curriculum" (the SPACE auto-encoding objective trains the encoder for the first 3000
iterations).

Cells are numbered row-major (cell i * G + j is row i, column j). A cell's box follows SPACE:
its centre is the cell centre plus tanh(shift) half a cell, so it stays inside the cell; its
size is ``min_scale + (max_scale - min_scale) * sigmoid(scale_logit)`` (fraction of the image).
The box convention is that of :mod:`.glimpse` (centre in [-1, 1], size as a fraction).

A slot vector is ``u = (features, position, size, presence probability)``, of size
``slot_dim = feature_dim + 5``; the null slot is the zero vector at index 0.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_float, check_shape
from .renderer import GlimpseDecoder, composite_glimpses, gaussian_log_likelihood


__all__ = ["GridCells", "Slots", "SpaceLoss", "select_top_m", "suppress_overlapping_cells", "GridEncoder"]


class GridCells(NamedTuple):
    """Per-cell outputs of :class:`GridEncoder`, cells row-major, ``C = G * G``.

    ``pres_logits`` [*B, C]; ``position`` [*B, C, 2] and ``scale`` [*B, C, 2] (the box from the
    means); ``features`` [*B, C, F]; Gaussian parameters of SPACE's latents: ``where_loc`` /
    ``where_std`` [*B, C, 4] (shift logits x, y then scale logits x, y), ``depth_loc`` /
    ``depth_std`` [*B, C, 1], ``what_loc`` / ``what_std`` [*B, C, Dw].
    """

    pres_logits: torch.Tensor
    position: torch.Tensor
    scale: torch.Tensor
    features: torch.Tensor
    where_loc: torch.Tensor
    where_std: torch.Tensor
    depth_loc: torch.Tensor
    depth_std: torch.Tensor
    what_loc: torch.Tensor
    what_std: torch.Tensor


class Slots(NamedTuple):
    """Top-M slots plus the null slot at index 0.

    ``u`` [*B, M+1, F+5] (row 0 zero); ``box`` [*B, M+1, 4] (row 0 zero); ``presence``
    [*B, M+1] probabilities (row 0 zero); ``cell_index`` [*B, M+1] long (row 0 = -1).
    """

    u: torch.Tensor
    box: torch.Tensor
    presence: torch.Tensor
    cell_index: torch.Tensor


class SpaceLoss(NamedTuple):
    """SPACE objective: ``loss`` = -(log_likelihood - kl_pres - kl_where - kl_depth - kl_what).

    Every term is a scalar, summed over pixels / cells and averaged over the images;
    ``reconstruction`` is the rendered mean ``[*B, 3, H, W]``.
    """

    loss: torch.Tensor
    log_likelihood: torch.Tensor
    kl_pres: torch.Tensor
    kl_where: torch.Tensor
    kl_depth: torch.Tensor
    kl_what: torch.Tensor
    reconstruction: torch.Tensor


def suppress_overlapping_cells(cells: GridCells, radius: float) -> torch.Tensor:
    """Cells kept by one-pass non-maximum suppression of box centres: mask ``[*B, C]`` bool.

    A cell is suppressed when a cell of higher presence (ties: lower index) has its box centre
    closer than ``radius``. One pass over all pairs, so a cell suppressed only by a suppressed
    cell is suppressed too (greedy NMS would keep it); with sprites far apart relative to the
    radius the two agree. Not in the paper: SelectTopM takes the top-M cells as they are, and
    an object straddling a cell border then gives two slots on one object (measured: 1.9
    slots of presence > 0.5 per visible sprite), which the files follow as duplicates.

    Args:
        cells: the encoder's :class:`GridCells`.
        radius: in image coordinates ([-1, 1] across the image); ``<= 0`` keeps every cell.

    Example:
        >>> C = 3
        >>> cells = GridCells(torch.tensor([2.0, 1.0, 3.0]), torch.tensor([[0.0, 0.0], [0.05, 0.0], [0.5, 0.0]]),
        ...                   *([torch.zeros(C, 1)] * 8))
        >>> suppress_overlapping_cells(cells, 0.1).tolist()   # cell 1 is 0.05 from the stronger cell 0
        [True, False, True]
    """
    logits, pos = cells.pres_logits, cells.position
    if radius <= 0:
        return torch.ones_like(logits, dtype=torch.bool)
    C = logits.shape[-1]
    idx = torch.arange(C, device=logits.device)
    close = (pos.unsqueeze(-2) - pos.unsqueeze(-3)).norm(dim=-1) < radius  # [*B, C, C]: i, j
    li, lj = logits.unsqueeze(-1), logits.unsqueeze(-2)
    stronger = (lj > li) | ((lj == li) & (idx.view(1, C) < idx.view(C, 1)))  # j beats i
    return ~(close & stronger).any(-1)


def select_top_m(cells: GridCells, num_slots: int, nms_radius: float = 0.0) -> Slots:
    """SelectTopM: the ``num_slots`` cells of highest presence (descending), after a null slot.

    Args:
        cells: the encoder's :class:`GridCells`.
        num_slots: M (at most G * G).
        nms_radius: ``> 0``: cells suppressed by :func:`suppress_overlapping_cells` rank after
            every kept cell and, if picked to fill M, enter with presence 0 (not in the paper;
            see there). ``0`` is the paper's SelectTopM.

    Returns:
        :class:`Slots` with M + 1 rows. ``u`` and ``box`` are differentiable w.r.t. the encoder
        (the choice of cells is not).

    Raises:
        ValueError: if ``num_slots`` is not in ``[1, G * G]`` or ``nms_radius`` is negative.
    """
    n_cells = cells.pres_logits.shape[-1]
    if not 1 <= num_slots <= n_cells:
        raise ValueError(f"num_slots must be in [1, {n_cells}] (G * G cells), got {num_slots}")
    if not nms_radius >= 0:
        raise ValueError(f"nms_radius must be >= 0, got {nms_radius}")
    presence_all = torch.sigmoid(cells.pres_logits)  # [*B, C]
    key = cells.pres_logits.detach()
    if nms_radius > 0:
        kept = suppress_overlapping_cells(cells, nms_radius)  # [*B, C]
        presence_all = presence_all * kept
        key = torch.where(kept, key, key - 1e6)  # suppressed cells after every kept one, same order
    top = key.topk(num_slots, dim=-1, sorted=True).indices  # [*B, M]
    presence = presence_all.gather(-1, top)  # [*B, M]

    def pick(t: torch.Tensor) -> torch.Tensor:  # [*B, C, D] -> [*B, M, D]
        return t.gather(-2, top.unsqueeze(-1).expand(*top.shape, t.shape[-1]))

    box = torch.cat((pick(cells.position), pick(cells.scale)), dim=-1)  # [*B, M, 4]
    u = torch.cat((pick(cells.features), box, presence.unsqueeze(-1)), dim=-1)  # [*B, M, F+5]
    return Slots(
        u=F.pad(u, (0, 0, 1, 0)),  # [*B, M+1, F+5], null slot = zeros at row 0
        box=F.pad(box, (0, 0, 1, 0)),
        presence=F.pad(presence, (1, 0)),
        cell_index=F.pad(top, (1, 0), value=-1),
    )


def _kl_normal(loc: torch.Tensor, std: torch.Tensor, prior_loc: float = 0.0, prior_std: float = 1.0) -> torch.Tensor:
    """KL(N(loc, std^2) || N(prior_loc, prior_std^2)), elementwise."""
    var_ratio = (std / prior_std).square()
    return 0.5 * (var_ratio + ((loc - prior_loc) / prior_std).square() - 1 - var_ratio.log())


class GridEncoder(nn.Module):
    """SPACE-like CNN over the image to G x G cells; slots by top-M presence; the SPACE loss.

    Keyword Args:
        image_size: input side H = W (64); ``image_size / grid_size`` must be a power of 2.
        grid_size: G (8 sprites, 16 maze / 3D).
        feature_dim: F, per-cell feature size (slot size is F + 5).
        what_dim: z_what size of the SPACE objective (32, the file's ``what``).
        channels: widths of the stride-2 convolutions (the last one is repeated if more are needed).
        min_scale, max_scale: range of the box side (fraction of the image).
        glimpse_size: side of the glimpses decoded by the SPACE objective (16).
        sigma: fixed std of the SPACE likelihood (0.05 sprites, 0.075 maze, 0.1 3D).
        prior_pres_prob: Bernoulli prior of z_pres (SPACE anneals it; here a fixed value).
        pres_temperature: temperature of the relaxed Bernoulli z_pres sample; 0 uses the
            presence probability itself (no noise). SPACE anneals it from 2.5 to 0.5 (set the
            attribute to anneal). On 4 images of coloured squares, 30 Adam steps (lr 3e-3)
            learnt the squares from all 6 seeds tried at 2.0 (and 4 of 4 at 0), but collapsed
            to "nothing present" from 2 of 6 seeds at 1.0 and 5 of 6 at 0.5: hence 2.0.
        depth_temperature: temperature of the depth softmax when compositing cells.
        max_rendered_cells: render only this many cells of highest presence in the SPACE loss
            (``None`` = all G * G; the others are treated as absent for the reconstruction but
            keep their KL terms). Saves most of the decoder's cost at G = 16.
        decoder: a :class:`~torchrl_swb.nn.renderer.GlimpseDecoder` to use (e.g. the
            renderer's, so the curriculum pretrains it); ``None`` builds one.

    Gradients: every output is differentiable w.r.t. the parameters; the top-M choice and the
    SPACE samples' noise are not.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> enc = GridEncoder(image_size=32, grid_size=8, feature_dim=6, what_dim=4, channels=(8, 8),
        ...                   decoder=GlimpseDecoder(what_dim=4, channels=(8, 8)))
        >>> x = torch.rand(2, 3, 32, 32)                      # [B, 3, H, W] in [0, 1]
        >>> cells = enc(x)
        >>> cells.pres_logits.shape, cells.position.shape     # [B, G*G], [B, G*G, 2]
        (torch.Size([2, 64]), torch.Size([2, 64, 2]))
        >>> slots = select_top_m(cells, 5)
        >>> slots.u.shape, bool((slots.u[:, 0] == 0).all())   # [B, M+1, F+5], null slot zero
        (torch.Size([2, 6, 11]), True)
        >>> out = enc.space_loss(x, generator=torch.Generator().manual_seed(0))
        >>> out.loss.shape, out.reconstruction.shape
        (torch.Size([]), torch.Size([2, 3, 32, 32]))
    """

    def __init__(
        self,
        *,
        image_size: int = 64,
        grid_size: int = 8,
        feature_dim: int = 64,
        what_dim: int = 32,
        channels: tuple[int, ...] = (32, 64, 64),
        min_scale: float = 0.05,
        max_scale: float = 0.5,
        glimpse_size: int = 16,
        sigma: float = 0.05,
        prior_pres_prob: float = 0.1,
        pres_temperature: float = 2.0,
        depth_temperature: float = 1.0,
        max_rendered_cells: int | None = None,
        decoder: GlimpseDecoder | None = None,
    ) -> None:
        super().__init__()
        ratio = image_size // grid_size
        if image_size % grid_size or ratio & (ratio - 1) or ratio < 1:
            raise ValueError(f"image_size / grid_size must be a power of 2, got {image_size} / {grid_size}")
        self.image_size, self.grid_size = image_size, grid_size
        self.feature_dim, self.what_dim = feature_dim, what_dim
        self.slot_dim = feature_dim + 5
        self.min_scale, self.max_scale = min_scale, max_scale
        self.sigma, self.prior_pres_prob = sigma, prior_pres_prob
        self.pres_temperature, self.depth_temperature = pres_temperature, depth_temperature
        self.max_rendered_cells = max_rendered_cells
        layers: list[nn.Module] = []
        c_in = 3
        for i in range(int(math.log2(ratio))):
            c_out = channels[min(i, len(channels) - 1)]
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.CELU()]
            c_in = c_out
        layers += [nn.Conv2d(c_in, c_in, 3, padding=1), nn.CELU()]
        self.backbone = nn.Sequential(*layers)  # [., c, G, G]
        # heads: pres 1, where loc 4 + std 4, depth loc 1 + std 1, features F
        self.head = nn.Conv2d(c_in, 11 + feature_dim, 1)
        with torch.no_grad():  # start at the prior presence: a dark first reconstruction, less collapse
            self.head.bias[0] = math.log(prior_pres_prob) - math.log1p(-prior_pres_prob)
        self.what_head = nn.Linear(feature_dim, 2 * what_dim)
        self.decoder = decoder if decoder is not None else GlimpseDecoder(what_dim=what_dim, glimpse_size=glimpse_size)
        if self.decoder.what_dim != what_dim:
            raise ValueError(f"decoder.what_dim = {self.decoder.what_dim} but what_dim = {what_dim}")
        G = grid_size
        centre = (torch.arange(G, dtype=torch.float32) * 2 + 1) / G - 1
        cy, cx = torch.meshgrid(centre, centre, indexing="ij")  # [G, G], row i -> y
        self.register_buffer("cell_centre", torch.stack((cx, cy), -1).view(G * G, 2), persistent=False)

    def _check_image(self, x: torch.Tensor) -> tuple[int, ...]:
        check_float("x", x)
        S = self.image_size
        batch = check_shape("x", x, (3, S, S), f"[*B, 3, {S}, {S}]")
        if not bool(((x >= 0) & (x <= 1)).all()):
            raise ValueError("x must hold pixel values in [0, 1] (no NaN); convert uint8 with x.float() / 255")
        return batch

    def box(self, where: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Map where logits ``[*B, C, 4]`` to the cells' (position, size), each ``[*B, C, 2]``."""
        position = self.cell_centre + torch.tanh(where[..., :2]) / self.grid_size
        size = self.min_scale + (self.max_scale - self.min_scale) * torch.sigmoid(where[..., 2:])
        return position, size

    def forward(self, x: torch.Tensor) -> GridCells:
        """Encode images ``x [*B, 3, H, W]`` (float in [0, 1]) to :class:`GridCells` (C = G * G).

        Raises:
            TypeError: if ``x`` is not floating point.
            ValueError: if ``x`` is not ``[*B, 3, H, W]`` or holds values outside [0, 1] / NaN.
        """
        batch = self._check_image(x)
        S, C = self.image_size, self.grid_size**2
        # channels-last convolutions: 1.4x faster on CPU here (8x for the 3-channel first one),
        # the same maths (docs/experiments/speed.md)
        h = self.head(self.backbone(x.reshape(-1, 3, S, S).contiguous(memory_format=torch.channels_last)))
        h = h.flatten(2).transpose(1, 2).reshape(*batch, C, -1)  # [*B, C, 11 + F], row-major cells
        pres_logits, where_loc, where_std, depth_loc, depth_std, features = h.split(
            [1, 4, 4, 1, 1, self.feature_dim], dim=-1
        )
        position, scale = self.box(where_loc)
        what_loc, what_std = self.what_head(features).chunk(2, dim=-1)  # [*B, C, Dw] each
        return GridCells(
            pres_logits=pres_logits.squeeze(-1),
            position=position,
            scale=scale,
            features=features,
            where_loc=where_loc,
            where_std=F.softplus(where_std) + 1e-4,
            depth_loc=depth_loc,
            depth_std=F.softplus(depth_std) + 1e-4,
            what_loc=what_loc,
            what_std=F.softplus(what_std) + 1e-4,
        )

    def slots(self, x: torch.Tensor, num_slots: int) -> Slots:
        """``select_top_m(self(x), num_slots)``: slots ``[*B, M+1, F+5]`` of images ``[*B, 3, H, W]``."""
        return select_top_m(self(x), num_slots)

    def space_loss(
        self,
        x: torch.Tensor,
        *,
        background: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        kl_weight: float = 1.0,
    ) -> SpaceLoss:
        """SPACE auto-encoding objective (appendix "Curriculum"), a scalar to minimise.

        Samples per cell z_pres (relaxed Bernoulli), z_where, z_depth, z_what (reparameterised
        Gaussians), decodes every cell's glimpse, composites the cells weighted by z_pres over
        the background and scores x with a Gaussian of fixed ``sigma``. KL terms against SPACE's
        priors: Bernoulli(prior_pres_prob) for z_pres, N(0, 1) for the others, the latter
        weighted by z_pres.

        Args:
            x: images ``[*B, 3, H, W]`` in [0, 1].

        Keyword Args:
            background: broadcastable to ``[*B, 3, H, W]``; ``None`` = black.
            generator: random generator for the samples' noise.
            kl_weight: β in [0, 1] multiplying the where / depth / what KL terms in ``loss`` (the
                terms themselves are reported unweighted); ``TrainConfig.space_kl_warmup_iterations``
                ramps it from 0 to 1.

        Returns:
            :class:`SpaceLoss`; ``loss`` is differentiable w.r.t. the encoder and its decoder.
        """
        if not 0.0 <= kl_weight <= 1.0:
            raise ValueError(f"kl_weight must be in [0, 1], got {kl_weight!r}")
        cells = self(x)  # checks x
        noise = lambda t: torch.randn(t.shape, generator=generator, device=t.device, dtype=t.dtype)  # noqa: E731
        u = torch.rand(cells.pres_logits.shape, generator=generator, device=x.device, dtype=x.dtype)
        u = u.clamp(1e-6, 1 - 1e-6)
        if self.pres_temperature > 0:  # relaxed Bernoulli (Concrete) sample
            z_pres = torch.sigmoid((cells.pres_logits + u.log() - (-u).log1p()) / self.pres_temperature)  # [*B, C]
        else:  # the presence probability itself (mean-field relaxation, no noise)
            z_pres = torch.sigmoid(cells.pres_logits)
        z_where = cells.where_loc + cells.where_std * noise(cells.where_loc)  # [*B, C, 4]
        z_depth = cells.depth_loc + cells.depth_std * noise(cells.depth_loc)  # [*B, C, 1]
        z_what = cells.what_loc + cells.what_std * noise(cells.what_loc)  # [*B, C, Dw]
        position, size = self.box(z_where)
        where = torch.cat((position, size, z_depth), dim=-1)  # [*B, C, 5]
        what, pres = z_what, z_pres
        if self.max_rendered_cells is not None and self.max_rendered_cells < z_pres.shape[-1]:
            # decode and place only the R cells of highest presence; the rest render as absent
            top = cells.pres_logits.detach().topk(self.max_rendered_cells, dim=-1).indices  # [*B, R]
            pick = lambda t: t.gather(-2, top.unsqueeze(-1).expand(*top.shape, t.shape[-1]))  # noqa: E731
            what, where, pres = pick(z_what), pick(where), z_pres.gather(-1, top)  # [*B, R, .]
        glimpses = self.decoder(what)  # [*B, C or R, 4, g, g]
        recon = composite_glimpses(
            glimpses, where, self.image_size, presence=pres,
            background=background, depth_temperature=self.depth_temperature,
        )  # [*B, 3, H, W]
        log_lik = gaussian_log_likelihood(x, recon, self.sigma)  # [*B]
        q = torch.sigmoid(cells.pres_logits)
        p = self.prior_pres_prob
        kl_pres = (q * (F.logsigmoid(cells.pres_logits) - math.log(p))
                   + (1 - q) * (F.logsigmoid(-cells.pres_logits) - math.log1p(-p))).sum(-1)  # [*B]
        kl_where = (_kl_normal(cells.where_loc, cells.where_std).sum(-1) * z_pres).sum(-1)
        kl_depth = (_kl_normal(cells.depth_loc, cells.depth_std).sum(-1) * z_pres).sum(-1)
        kl_what = (_kl_normal(cells.what_loc, cells.what_std).sum(-1) * z_pres).sum(-1)
        terms = [t.mean() for t in (log_lik, kl_pres, kl_where, kl_depth, kl_what)]
        loss = -(terms[0] - terms[1] - kl_weight * (terms[2] + terms[3] + terms[4]))
        return SpaceLoss(loss, *terms, reconstruction=recon)
