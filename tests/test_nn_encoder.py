"""SPACE-like grid encoder, SelectTopM with the null slot, and the SPACE curriculum loss (appendix)."""
from __future__ import annotations

import pytest
import torch

from torchrl_swb.nn.encoder import GridCells, GridEncoder, select_top_m, suppress_overlapping_cells
from torchrl_swb.nn.renderer import GlimpseDecoder, gaussian_log_likelihood


def _random_cells(B=3, C=16, F=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=gen)  # noqa: E731
    return GridCells(r(B, C), r(B, C, 2), r(B, C, 2).sigmoid(), r(B, C, F), r(B, C, 4), r(B, C, 4).exp(),
                     r(B, C, 1), r(B, C, 1).exp(), r(B, C, 3), r(B, C, 3).exp())


def _small_encoder(**kw):
    torch.manual_seed(0)
    kw.setdefault("decoder", GlimpseDecoder(what_dim=8, channels=(8, 8)))
    return GridEncoder(feature_dim=8, what_dim=8, channels=(8, 16, 16), **kw)


def test_select_top_m_equals_brute_force_sort_with_null_slot_first():
    cells = _random_cells()
    M = 5
    slots = select_top_m(cells, M)
    assert slots.u.shape == (3, M + 1, 4 + 5) and slots.box.shape == (3, M + 1, 4)
    assert (slots.u[:, 0] == 0).all() and (slots.box[:, 0] == 0).all() and (slots.presence[:, 0] == 0).all()
    assert (slots.cell_index[:, 0] == -1).all()
    for b in range(3):
        order = sorted(range(16), key=lambda c: -cells.pres_logits[b, c].item())[:M]
        assert slots.cell_index[b, 1:].tolist() == order
        for j, c in enumerate(order, start=1):
            want = torch.cat([cells.features[b, c], cells.position[b, c], cells.scale[b, c],
                              cells.pres_logits[b, c].sigmoid()[None]])
            torch.testing.assert_close(slots.u[b, j], want)
    with pytest.raises(ValueError, match="num_slots"):
        select_top_m(cells, 17)


def _greedy_nms(logits, pos, radius):
    """Reference: visit cells by presence; keep one unless a stronger cell (kept or not) is closer than radius."""
    order = sorted(range(len(logits)), key=lambda c: (-logits[c], c))
    kept = []
    for rank, c in enumerate(order):
        if all((pos[c] - pos[o]).norm() >= radius for o in order[:rank]):
            kept.append(c)
    return kept


@pytest.mark.parametrize("radius", [0.0, 0.3, 0.8])
def test_slot_nms_matches_a_brute_force_reference_and_demotes_suppressed_cells(radius):
    cells = _random_cells(B=4, C=16, seed=3)
    M = 6
    slots = select_top_m(cells, M, nms_radius=radius)
    mask = suppress_overlapping_cells(cells, radius)
    for b in range(4):
        kept = _greedy_nms(cells.pres_logits[b].tolist(), cells.position[b], radius)
        assert sorted(kept) == torch.nonzero(mask[b]).flatten().tolist()
        rest = sorted(set(range(16)) - set(kept), key=lambda c: -cells.pres_logits[b, c].item())
        want = (kept + rest)[:M]  # kept cells first (by presence), then the suppressed ones
        assert slots.cell_index[b, 1:].tolist() == want
        for j, c in enumerate(want, start=1):
            p = cells.pres_logits[b, c].sigmoid() if c in kept else torch.tensor(0.0)
            torch.testing.assert_close(slots.presence[b, j], p)
            torch.testing.assert_close(slots.u[b, j, -1], p)
    if radius == 0.0:  # the paper's SelectTopM
        plain = select_top_m(cells, M)
        assert torch.equal(plain.cell_index, slots.cell_index) and torch.equal(plain.u, slots.u)
    else:
        assert not mask.all()
    with pytest.raises(ValueError, match="nms_radius"):
        select_top_m(cells, M, nms_radius=-0.1)


def test_slot_nms_keeps_one_slot_per_sprite_that_straddles_cells():
    """Two strong cells 0.05 apart (one object across a border) and one far away: two slots survive."""
    C = 16
    logits = torch.full((C,), -5.0)
    logits[[5, 6, 12]] = torch.tensor([4.0, 3.5, 2.0])
    pos = torch.zeros(C, 2) + torch.linspace(-0.9, 0.9, C).unsqueeze(-1)
    pos[5], pos[6], pos[12] = torch.tensor([0.1, 0.1]), torch.tensor([0.15, 0.1]), torch.tensor([-0.6, 0.4])
    z = torch.zeros(C, 1)
    cells = GridCells(logits, pos, z.expand(C, 2), z, z.expand(C, 4), z.expand(C, 4), z, z, z, z)
    slots = select_top_m(cells, 3, nms_radius=0.25)
    assert slots.cell_index[1:3].tolist() == [5, 12] and 6 not in slots.cell_index.tolist()
    assert slots.presence[1] > 0.9 and slots.presence[2] > 0.8 and slots.presence[3] < 0.01
    assert select_top_m(cells, 3).cell_index[1:].tolist() == [5, 6, 12]  # without NMS: two slots on one object


def test_cell_boxes_stay_in_their_cells_and_scale_range():
    enc = _small_encoder(grid_size=8, min_scale=0.1, max_scale=0.4)
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        enc.head.bias[1:3] += 5.0  # push the shift towards the tanh bound
        cells = enc(x)
    G = 8
    row, col = torch.arange(G * G) // G, torch.arange(G * G) % G
    centre = torch.stack([(2 * col + 1) / G - 1, (2 * row + 1) / G - 1], -1)  # (x, y), row-major
    offset = (cells.position - centre).abs()
    assert (offset <= 1 / G + 1e-6).all() and offset.max() > 0.5 / G
    assert ((cells.scale >= 0.1) & (cells.scale <= 0.4)).all()
    assert cells.features.shape == (2, 64, 8) and cells.what_loc.shape == (2, 64, 8)
    assert (cells.where_std > 0).all() and (cells.what_std > 0).all()


def test_grid_16_and_leading_batch_dims():
    enc = _small_encoder(grid_size=16)
    x = torch.rand(2, 3, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    cells = enc(x)
    assert cells.pres_logits.shape == (2, 3, 256)
    flat = enc(x.view(6, 3, 64, 64))
    torch.testing.assert_close(cells.features.reshape(6, 256, 8), flat.features, atol=1e-5, rtol=1e-5)
    slots = enc.slots(x, 8)
    assert slots.u.shape == (2, 3, 9, 13) and (slots.u[..., 0, :] == 0).all()


def test_slot_gradients_reach_the_encoder():
    enc = _small_encoder()
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    slots = enc.slots(x, 4)
    (slots.u.square().sum() + slots.box.sum()).backward()
    assert enc.backbone[0].weight.grad.abs().sum() > 0 and enc.head.weight.grad.abs().sum() > 0


def _squares(n=4, size=64, gen=None):
    """n images of two coloured 12 x 12 squares on black."""
    x = torch.zeros(n, 3, size, size)
    colours = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 0]])
    for i in range(n):
        for j in range(2):
            r, c = torch.randint(0, size - 12, (2,), generator=gen).tolist()
            x[i, :, r:r + 12, c:c + 12] = colours[(i + j) % 4, :, None, None]
    return x


def _eval_loss(enc, x):
    with torch.no_grad():
        outs = [enc.space_loss(x, generator=torch.Generator().manual_seed(s)) for s in range(2)]
    return sum(o.loss for o in outs) / 2, sum(o.log_likelihood for o in outs) / 2


def test_space_loss_learns_coloured_squares():
    x = _squares(gen=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    enc = GridEncoder(image_size=64, grid_size=8)  # default sizes, sigma 0.05
    black = gaussian_log_likelihood(x, torch.zeros_like(x), enc.sigma).mean()
    before, _ = _eval_loss(enc, x)
    opt = torch.optim.Adam(enc.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(30):
        out = enc.space_loss(x, generator=gen)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    after, log_lik = _eval_loss(enc, x)
    assert torch.isfinite(after)
    assert after < 0.5 * before, (before, after)
    # not the trivial "nothing present" optimum (an all-black image): at least 40 % of the
    # squares' squared error is explained (0.71-0.78 over torch seeds 0-5, loss ratio 0.20-0.27)
    assert log_lik > black + 0.4 * black.abs(), (log_lik, black)


def test_space_loss_parts_and_gradients():
    enc = _small_encoder(max_rendered_cells=10)
    x = _squares(2, gen=torch.Generator().manual_seed(3))
    out = enc.space_loss(x, generator=torch.Generator().manual_seed(0))
    parts = out.log_likelihood - out.kl_pres - out.kl_where - out.kl_depth - out.kl_what
    torch.testing.assert_close(out.loss, -parts)
    assert out.kl_pres > 0 and out.kl_where >= 0 and out.kl_what >= 0 and out.kl_depth >= 0
    assert out.reconstruction.shape == x.shape
    torch.testing.assert_close(out.log_likelihood, gaussian_log_likelihood(x, out.reconstruction, enc.sigma).mean())
    out.loss.backward()
    for module in (enc.backbone, enc.head, enc.what_head, enc.decoder):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    # the same noise gives the same loss
    again = enc.space_loss(x, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again.loss, out.loss)


@pytest.mark.parametrize("beta", [0.0, 0.3])
def test_space_loss_kl_weight_scales_the_cells_kl_only(beta):
    """kl_weight β: loss = -(ll - KL_pres - β (KL_where + KL_depth + KL_what)) with the same draws;
    the reported terms are unweighted, and with β = 0 the what posterior gets no KL gradient."""
    enc = _small_encoder(max_rendered_cells=10)
    x = _squares(2, gen=torch.Generator().manual_seed(3))
    full = enc.space_loss(x, generator=torch.Generator().manual_seed(0))
    out = enc.space_loss(x, generator=torch.Generator().manual_seed(0), kl_weight=beta)
    for name in ("log_likelihood", "kl_pres", "kl_where", "kl_depth", "kl_what"):
        torch.testing.assert_close(getattr(out, name), getattr(full, name))
    expected = -(out.log_likelihood - out.kl_pres - beta * (out.kl_where + out.kl_depth + out.kl_what))
    torch.testing.assert_close(out.loss, expected)
    assert out.loss < full.loss  # the KL terms are positive here, so down-weighting them lowers the loss
    with pytest.raises(ValueError, match=r"kl_weight must be in \[0, 1\], got 1.5"):
        enc.space_loss(x, kl_weight=1.5)


class _ConstantGlimpse(torch.nn.Module):
    """A decoder stub: every glimpse is one colour at one alpha, ``[*S, 4, g, g]``."""

    def __init__(self, rgb, alpha, g=8):
        super().__init__()
        self.what_dim, self.g = 8, g
        self.value = torch.nn.Parameter(torch.tensor([*rgb, alpha]))

    def forward(self, what):
        return self.value.view(4, 1, 1).expand(*what.shape[:-1], 4, self.g, self.g)


def test_own_window_term_is_each_cell_drawn_alone_over_the_background_in_its_box():
    """Closed form: a cell whose box is exactly a g x g pixel block scores
    −Σ (α c + (1 − α) bg − x)² / (2σ²) over that block (scale box pixels / g² = 1); a box of
    twice the side crops the block's 2x2 average and weighs 4x."""
    enc = _small_encoder(image_size=16, grid_size=4, decoder=_ConstantGlimpse((0.2, 0.4, 0.9), 0.7))
    gen = torch.Generator().manual_seed(0)
    x, bg = torch.rand(1, 3, 16, 16, generator=gen), torch.rand(1, 3, 16, 16, generator=gen)
    c, a = torch.tensor([0.2, 0.4, 0.9]).view(3, 1, 1), 0.7
    what = torch.zeros(1, 2, 8)
    position = torch.tensor([[[-0.5, -0.5], [0.5, 0.5]]])  # blocks [0:8, 0:8] and [8:16, 8:16]
    size = torch.full((1, 2, 2), 0.5)
    got = enc._own_window_log_likelihood(x, what, position, size, bg)
    drawn = a * c + (1 - a) * bg
    want = -((drawn - x)[..., :8, :8].square().sum() + (drawn - x)[..., 8:, 8:].square().sum()) / (2 * enc.sigma**2)
    torch.testing.assert_close(got, want.view(1))
    # one box over the whole image: the 8 x 8 crop averages 2 x 2 pixel blocks, 256 pixels / 64
    pooled = lambda t: torch.nn.functional.avg_pool2d(t, 2)  # noqa: E731
    whole = enc._own_window_log_likelihood(x, what[:, :1], torch.zeros(1, 1, 2), torch.ones(1, 1, 2), bg)
    want = -4 * (a * c + (1 - a) * pooled(bg) - pooled(x)).square().sum() / (2 * enc.sigma**2)
    torch.testing.assert_close(whole, want.view(1))
    # no background: the glimpse over black
    black = enc._own_window_log_likelihood(x, what[:, :1], torch.zeros(1, 1, 2), torch.ones(1, 1, 2), None)
    torch.testing.assert_close(black, (-4 * (a * c - pooled(x)).square().sum() / (2 * enc.sigma**2)).view(1))


def test_own_window_term_teaches_colour_not_alpha_and_its_cell_sample_is_unbiased():
    """The glimpse's alpha gets no gradient from the term (only its colour does); the estimate
    from ``cells`` random cells per image, averaged over 400 draws, is the sum over all 16 cells
    within 3 standard errors of that average."""
    enc = _small_encoder(image_size=16, grid_size=4, decoder=_ConstantGlimpse((0.2, 0.4, 0.9), 0.7))
    gen = torch.Generator().manual_seed(1)
    x, bg = torch.rand(2, 3, 16, 16, generator=gen), torch.rand(2, 3, 16, 16, generator=gen)
    what = torch.zeros(2, 16, 8)
    position = torch.rand(2, 16, 2, generator=gen) * 1.6 - 0.8
    size = torch.rand(2, 16, 2, generator=gen) * 0.4 + 0.1
    full = enc._own_window_log_likelihood(x, what, position, size, bg, cells=None)
    full.sum().backward()
    grad = enc.decoder.value.grad
    assert grad[:3].abs().min() > 0 and grad[3] == 0, grad
    with torch.no_grad():
        draws = torch.stack([enc._own_window_log_likelihood(x, what, position, size, bg, gen, cells=4)
                             for _ in range(400)])  # [400, 2]
    se = draws.std(0) / 400**0.5
    assert ((draws.mean(0) - full.detach()).abs() < 3 * se).all(), (draws.mean(0), full, se)
    assert (draws.std(0) > 0).all()  # the draws do differ


def test_glimpse_weight_teaches_the_decoder_where_no_cell_is_present():
    """Every presence pinned off (logit −40): the SPACE loss gives the decoder no gradient; with
    glimpse_weight λ it does, and loss(λ) − loss(0) = −λ × the own-window term of the same draws."""
    enc = _small_encoder()
    enc.register_forward_hook(lambda mod, inp, cells: cells._replace(pres_logits=cells.pres_logits * 0 - 40.0))
    x = _squares(2, gen=torch.Generator().manual_seed(3))
    grads = []
    for lam in (0.0, 0.5):
        enc.zero_grad()
        out = enc.space_loss(x, generator=torch.Generator().manual_seed(0), glimpse_weight=lam)
        out.loss.backward()
        grads.append(sum(p.grad.abs().sum() for p in enc.decoder.parameters()))
        if lam == 0.0:
            base = out
        else:
            torch.testing.assert_close(out.log_likelihood, base.log_likelihood)
            extra = out.loss - base.loss
    assert grads[0] < 1e-6 * grads[1], grads
    gen = torch.Generator().manual_seed(0)  # the same draws as space_loss: u, then where, depth, what noise
    cells = enc(x)
    torch.rand(cells.pres_logits.shape, generator=gen)
    where = cells.where_loc + cells.where_std * torch.randn(cells.where_loc.shape, generator=gen)
    torch.randn(cells.depth_loc.shape, generator=gen)
    what = cells.what_loc + cells.what_std * torch.randn(cells.what_loc.shape, generator=gen)
    own = enc._own_window_log_likelihood(x, what, *enc.box(where), None, gen).mean()
    torch.testing.assert_close(extra, -0.5 * own, rtol=1e-4, atol=1e-2)
    with pytest.raises(ValueError, match="glimpse_weight must be >= 0, got -1"):
        enc.space_loss(x, glimpse_weight=-1.0)


def test_bad_images_are_refused():
    enc = _small_encoder()
    with pytest.raises(TypeError, match="x must be a floating-point"):
        enc(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"x must have shape \[\*B, 3, 64, 64\].*\(1, 64, 64, 3\)"):
        enc(torch.zeros(1, 64, 64, 3))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        enc(torch.full((1, 3, 64, 64), 2.0))
    nan = torch.zeros(1, 3, 64, 64)
    nan[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        enc(nan)
    with pytest.raises(ValueError, match="power of 2"):
        GridEncoder(image_size=64, grid_size=12)


def test_what_reads_the_cells_features_only():
    """With the backbone silenced (every cell's features equal on any image), z_what is the same
    whatever the pixels: it comes from the cell's features alone (the paper's encoder)."""
    enc = _small_encoder(image_size=32, grid_size=4, max_scale=0.2)
    with torch.no_grad():
        for p in enc.backbone.parameters():
            p.zero_()
    x = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    other = 1.0 - x
    torch.testing.assert_close(enc(other).what_loc, enc(x).what_loc)
