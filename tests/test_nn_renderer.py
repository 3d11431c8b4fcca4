"""Rendering: placement, depth compositing, visibility, Gaussian log-likelihood (appendix Rendering)."""
from __future__ import annotations

import pytest
import torch

from torchrl_swb.nn.glimpse import pixel_box, place, place_window
from torchrl_swb.nn.renderer import GlimpseDecoder, Renderer, composite_glimpses, gaussian_log_likelihood

S = 32  # image side in these tests


def _where(row, col, size, depth):
    return torch.cat([pixel_box(row, col, size, size, (S, S)), torch.tensor([float(depth)])])


def _opaque(colour, g=8):
    """An RGB + alpha glimpse of one colour with alpha = 1: [4, g, g]."""
    return torch.cat([torch.tensor(colour).view(3, 1, 1).expand(3, g, g), torch.ones(1, g, g)])


def test_one_opaque_glimpse_shows_its_rgb_in_box_and_background_elsewhere():
    gen = torch.Generator().manual_seed(0)
    rgba = torch.rand(4, 8, 8, generator=gen)
    rgba[3] = 1.0
    bg = torch.rand(3, S, S, generator=gen)
    img = composite_glimpses(rgba[None, None], _where(4, 10, 8, 0.3)[None, None], S, background=bg)[0]
    torch.testing.assert_close(img[:, 4:12, 10:18], rgba[:3], atol=1e-5, rtol=0)
    mask = torch.ones(S, S, dtype=torch.bool)
    mask[4:12, 10:18] = False
    torch.testing.assert_close(img[:, mask], bg[:, mask], atol=1e-6, rtol=0)


def test_half_alpha_blends_with_background():
    rgba = _opaque([1.0, 0.0, 0.0])
    rgba[3] = 0.5
    bg = torch.full((3, S, S), 0.2)
    img = composite_glimpses(rgba[None, None], _where(0, 0, 8, 0.0)[None, None], S, background=bg)[0]
    torch.testing.assert_close(img[:, 2, 2], torch.tensor([0.6, 0.1, 0.1]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("red_depth, green_depth", [(0.0, 1.0), (1.0, 0.0)])
def test_nearer_opaque_square_is_on_top(red_depth, green_depth):
    red, green = _opaque([1.0, 0.0, 0.0]), _opaque([0.0, 1.0, 0.0])
    glimpses = torch.stack([red, green])[None]  # [P=1, N=2, 4, 8, 8]
    # red at rows/cols 4:12, green at 8:16: they overlap on 8:12 x 8:12
    where = torch.stack([_where(4, 4, 8, red_depth), _where(8, 8, 8, green_depth)])[None]
    img = composite_glimpses(glimpses, where, S, depth_temperature=0.05)[0]
    top = torch.tensor([1.0, 0.0, 0.0]) if red_depth < green_depth else torch.tensor([0.0, 1.0, 0.0])
    torch.testing.assert_close(img[:, 8:12, 8:12], top.view(3, 1, 1).expand(3, 4, 4), atol=1e-4, rtol=0)
    torch.testing.assert_close(img[:, 4:8, 4:8], torch.tensor([1.0, 0, 0]).view(3, 1, 1).expand(3, 4, 4), atol=1e-5, rtol=0)
    torch.testing.assert_close(img[:, 12:16, 12:16], torch.tensor([0, 1.0, 0]).view(3, 1, 1).expand(3, 4, 4), atol=1e-5, rtol=0)
    # equal depths mix half and half
    where[..., 4] = 0.0
    mixed = composite_glimpses(glimpses, where, S)[0]
    torch.testing.assert_close(mixed[:, 10, 10], torch.tensor([0.5, 0.5, 0.0]), atol=1e-5, rtol=0)


def _renderer():
    torch.manual_seed(0)
    return Renderer(what_dim=8, image_size=S, glimpse_size=16, decoder=GlimpseDecoder(what_dim=8, channels=(8, 8)))


def _files(B=2, K=3, N=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    what = torch.randn(B, K, N, 8, generator=gen)
    where = torch.cat(
        [torch.rand(B, K, N, 2, generator=gen) * 1.4 - 0.7, torch.rand(B, K, N, 2, generator=gen) * 0.3 + 0.2,
         torch.randn(B, K, N, 1, generator=gen)], -1)
    return what, where


def test_invisible_file_changes_nothing_and_gets_no_gradient():
    r = _renderer()
    what, where = _files()
    visible = torch.ones(2, 3, 4, dtype=torch.bool)
    visible[0, 1, 2] = False
    bg = torch.rand(2, 1, 3, S, S)  # one background per env, broadcast over K
    img = r(what, where, visible, bg)
    # the same as the particle rendered without that file at all
    alone = r(what[0, 1, [0, 1, 3]][None], where[0, 1, [0, 1, 3]][None], None, bg[0])[0]
    torch.testing.assert_close(img[0, 1], alone, atol=1e-6, rtol=0)
    # changing the invisible file's state changes nothing
    what2, where2 = what.clone(), where.clone()
    what2[0, 1, 2] += 5.0
    where2[0, 1, 2] = torch.tensor([0.0, 0.0, 0.9, 0.9, -3.0])
    torch.testing.assert_close(r(what2, where2, visible, bg), img, atol=0, rtol=0)
    what.requires_grad_(True)
    r(what, where, visible, bg).sum().backward()
    assert what.grad[0, 1, 2].abs().max() == 0 and what.grad[0, 1, 1].abs().max() > 0
    # nothing visible: the background
    torch.testing.assert_close(r(what, where, torch.zeros_like(visible), bg), bg.expand(2, 3, 3, S, S))


def test_sparse_visible_path_equals_dense_presence_path():
    r = _renderer()
    what, where = _files(seed=1)
    visible = torch.rand(2, 3, 4, generator=torch.Generator().manual_seed(2)) < 0.5
    sparse = r(what, where, visible)
    dense = composite_glimpses(r.decoder(what), where, S, presence=visible.float())
    torch.testing.assert_close(sparse, dense, atol=1e-5, rtol=0)


def test_gaussian_log_likelihood_equals_torch_normal():
    r = _renderer()
    what, where = _files()
    mean = r(what, where)  # [B, K, 3, S, S]
    x = torch.rand(2, 3, S, S)
    want = torch.distributions.Normal(mean, r.sigma).log_prob(x.unsqueeze(1)).sum((-3, -2, -1))
    torch.testing.assert_close(r.log_likelihood(x, mean), want, atol=1e-2, rtol=1e-5)
    torch.testing.assert_close(gaussian_log_likelihood(x.unsqueeze(1), mean, 0.1),
                               torch.distributions.Normal(mean, 0.1).log_prob(x.unsqueeze(1)).sum((-3, -2, -1)),
                               atol=1e-2, rtol=1e-5)
    with pytest.raises(ValueError, match=r"x must have shape"):
        r.log_likelihood(torch.rand(3, 3, S, S), mean)


def test_gradients_reach_decoder_what_where_and_background():
    r = _renderer()
    what, where = _files()
    what.requires_grad_(True)
    where.requires_grad_(True)
    bg = torch.rand(2, 1, 3, S, S, requires_grad=True)
    x = torch.rand(2, 3, S, S)
    r.log_likelihood(x, r(what, where, None, bg)).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in r.decoder.parameters())
    assert what.grad.abs().sum() > 0 and bg.grad.abs().sum() > 0
    assert where.grad[..., :4].abs().sum() > 0 and where.grad[..., 4].abs().sum() > 0


def test_bad_shapes_are_refused_with_names():
    r = _renderer()
    what, where = _files()
    with pytest.raises(ValueError, match=r"where must have shape .*\(2, 3, 4, 4\)"):
        r(what, where[..., :4])
    with pytest.raises(ValueError, match="visible"):
        r(what, where, torch.ones(2, 3, 4))
    with pytest.raises(ValueError, match=r"what .*\(2, 3, 4, 7\)"):
        r(what[..., :7], where)
    with pytest.raises(ValueError, match=r"background .*\(2, 3, 32, 32\)"):
        r(what, where, None, torch.rand(2, 3, S, S))  # one per env must be [B, 1, 3, H, W]


def _dense_reference(glimpses, where, size, presence, background, T):
    """The compositing formula on full canvases, written directly (no windows, no rescaling)."""
    layers = place(glimpses, where[..., :4], size)  # [*P, N, 4, H, W]
    rgb, alpha = layers[..., :3, :, :], layers[..., 3:, :, :] * presence[..., None, None, None]
    imp = alpha * torch.exp(-where[..., 4] / T)[..., None, None, None]
    w = imp / imp.sum(-4, keepdim=True).clamp_min(1e-30)
    fg, fg_alpha = (w * alpha * rgb).sum(-4), (w * alpha).sum(-4)
    return fg + (1 - fg_alpha) * background


def test_windowed_compositing_equals_dense_formula():
    gen = torch.Generator().manual_seed(5)
    P, N = 6, 4
    glimpses = torch.rand(P, N, 4, 16, 16, generator=gen)
    where = torch.cat([torch.rand(P, N, 2, generator=gen) * 2.4 - 1.2,  # some boxes partly outside
                       torch.rand(P, N, 2, generator=gen) * 0.6 + 0.05, torch.randn(P, N, 1, generator=gen)], -1)
    where[0, 0, 2:4] = 1.0  # one box as large as the image
    presence = torch.rand(P, N, generator=gen)
    bg = torch.rand(P, 3, S, S, generator=gen)
    got = composite_glimpses(glimpses, where, S, presence=presence, background=bg, depth_temperature=0.7)
    want = _dense_reference(glimpses, where, S, presence, bg, 0.7)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_place_window_holds_every_pixel_of_place():
    gen = torch.Generator().manual_seed(6)
    g = torch.rand(20, 4, 16, 16, generator=gen)
    boxes = torch.cat([torch.rand(20, 2, generator=gen) * 2.4 - 1.2, torch.rand(20, 2, generator=gen) * 0.5 + 0.02], -1)
    patch, top_left = place_window(g, boxes, (S, 48))
    full = place(g, boxes, (S, 48))
    Lr, Lc = patch.shape[-2:]
    assert Lr < S and Lc < 48  # the windows are smaller than the canvas
    for i in range(20):
        r, c = top_left[i].tolist()
        assert 0 <= r <= S - Lr and 0 <= c <= 48 - Lc
        torch.testing.assert_close(full[i, :, r:r + Lr, c:c + Lc], patch[i], atol=1e-6, rtol=0)
        rest = full[i].clone()
        rest[:, r:r + Lr, c:c + Lc] = 0
        assert rest.abs().max() == 0


def test_compositing_gradients_pass_gradcheck():
    gen = torch.Generator().manual_seed(7)
    glimpses = torch.rand(2, 3, 4, 4, 4, generator=gen, dtype=torch.float64).requires_grad_(True)
    where = torch.cat([torch.rand(2, 3, 2, generator=gen, dtype=torch.float64) - 0.5,
                       torch.rand(2, 3, 2, generator=gen, dtype=torch.float64) * 0.3 + 0.3,
                       torch.randn(2, 3, 1, generator=gen, dtype=torch.float64)], -1).requires_grad_(True)
    presence = torch.rand(2, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    bg = torch.rand(2, 3, 8, 8, generator=gen, dtype=torch.float64).requires_grad_(True)
    visible = torch.tensor([[True, False, True], [True, True, True]])
    f = lambda g, w, p, b: composite_glimpses(g, w, 8, visible=visible, presence=p, background=b)  # noqa: E731
    assert torch.autograd.gradcheck(f, (glimpses, where, presence, bg), eps=1e-6, atol=1e-5)


def test_depth_compositing_is_idempotent_a_duplicate_costs_the_likelihood_nothing():
    """Two opaque copies of one glimpse at one place render exactly like one copy."""
    rgba = _opaque([0.4, 0.2, 0.1])
    g = torch.stack([rgba, rgba])[None]  # [1, 2, 4, 8, 8]
    w = torch.stack([_where(4, 4, 8, 0.0), _where(4, 4, 8, 0.0)])[None]
    depth = composite_glimpses(g, w, S)[0]
    torch.testing.assert_close(depth[:, 4:12, 4:12], rgba[:3], atol=1e-5, rtol=0)
    x = composite_glimpses(g[:, :1], w[:, :1], S)[0]
    one = gaussian_log_likelihood(x, x, 0.05)
    assert torch.isclose(gaussian_log_likelihood(x, depth, 0.05), one, atol=1e-2)

