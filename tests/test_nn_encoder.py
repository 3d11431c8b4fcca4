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
