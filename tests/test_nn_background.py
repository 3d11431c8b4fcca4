"""Behaviour and maths of the background module (paper appendix "Background Generation / Inference")."""
import pytest
import torch

from torchrl_swb.config import SWBConfig
from torchrl_swb.nn.background import Background

B, K, N, DBG, S = 2, 3, 4, 6, 32


def _bg(**kw):
    args = dict(bg_dim=DBG, image_size=S, enc_dim=16, hidden_dim=16, context_dim=8, crop_size=8, channels=8,
                render_channels=(8, 8, 8, 8), context_channels=(8, 8))
    args.update(kw)
    return Background(**args)


def _boxes():
    position = (torch.rand(B, K, N, 2) - 0.5) * 0.6  # centres well inside the image
    scale = torch.full((B, K, N, 2), 0.2) + 0.1 * torch.rand(B, K, N, 2)  # + Δ 0.25: box inside
    return position, scale


def test_rendered_image_in_unit_range_and_shapes():
    bg = _bg()
    x = torch.rand(B, 3, S, S)
    pos, scale = _boxes()
    out = bg(torch.randn(B, K, DBG) * 3, pos, scale, bg.encode(x))
    assert out.image.shape == (B, K, 3, S, S)
    assert ((out.image >= 0) & (out.image <= 1)).all()
    assert out.context.shape == (B, K, N, 8) and out.log_ratio.shape == (B, K)


def test_crop_of_constant_background_is_that_colour():
    bg = _bg()
    colour = torch.tensor([0.2, 0.5, 0.9])
    image = colour.view(3, 1, 1).expand(B, K, 3, S, S)
    pos, scale = _boxes()
    crops = bg.crop_context(image, pos, scale)
    assert crops.shape == (B, K, N, 3, 8, 8)
    torch.testing.assert_close(crops, colour.view(3, 1, 1).expand_as(crops), rtol=0, atol=1e-6)
    # the context of a constant background is the context encoder of a constant patch, for every file
    ctx = bg.context(image, pos, scale)
    ref = bg.context_encoder(colour.view(1, 3, 1, 1).expand(1, 3, 8, 8))[0]
    torch.testing.assert_close(ctx, ref.expand_as(ctx), rtol=1e-5, atol=1e-5)


def test_crop_box_is_previous_box_grown_by_delta():
    bg = _bg(delta=0.25)
    # a horizontal ramp image: the mean of a crop is the value at its centre, its span its width
    ramp = torch.linspace(-1 + 1 / S, 1 - 1 / S, S).view(1, 1, 1, 1, S).expand(1, 1, 3, S, S)
    pos = torch.tensor([[[[0.1, 0.0]]]])
    scale = torch.tensor([[[[0.3, 0.3]]]])
    crops = bg.crop_context(ramp, pos, scale)[0, 0, 0, 0]  # [g, g]
    torch.testing.assert_close(crops.mean(), torch.tensor(0.1), rtol=0, atol=1e-5)
    g = crops.shape[-1]
    # the box side is (scale + Δ) as a fraction of the image, i.e. 2 (scale + Δ) in [-1, 1] units;
    # its g pixel centres span 2 (scale + Δ)(1 - 1/g) of the ramp
    span = torch.tensor(2 * (0.3 + 0.25) * (1 - 1 / g))
    torch.testing.assert_close(crops[0, -1] - crops[0, 0], span, rtol=0, atol=1e-5)


def test_log_ratio_matches_torch_distributions():
    bg = _bg()
    x = torch.rand(B, 3, S, S)
    pos, scale = _boxes()
    z_prev = torch.randn(B, K, DBG)
    eps = torch.randn(B, K, DBG)
    out = bg(z_prev, pos, scale, bg.encode(x), eps=eps)
    torch.testing.assert_close(out.z, out.posterior.loc + out.posterior.scale * eps)
    p = torch.distributions.Normal(out.prior.loc, out.prior.scale)
    q = torch.distributions.Normal(out.posterior.loc, out.posterior.scale)
    by_hand = (p.log_prob(out.z) - q.log_prob(out.z)).sum(-1)
    torch.testing.assert_close(out.log_ratio, by_hand)
    # and by the closed form of the Gaussian density
    def log_normal(z, m, s):
        return (-0.5 * ((z - m) / s) ** 2 - s.log() - 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(-1)

    closed = log_normal(out.z, *out.prior) - log_normal(out.z, *out.posterior)
    torch.testing.assert_close(out.log_ratio, closed, rtol=1e-5, atol=1e-5)


def test_generation_samples_prior_with_zero_log_ratio():
    bg = _bg()
    pos, scale = _boxes()
    z_prev = torch.randn(B, K, DBG)
    eps = torch.randn(B, K, DBG)
    out = bg(z_prev, pos, scale, None, eps=eps)
    assert out.posterior is None
    assert torch.equal(out.log_ratio, torch.zeros(B, K))
    torch.testing.assert_close(out.z, out.prior.loc + out.prior.scale * eps)


def test_image_encoding_is_shared_by_particles():
    bg = _bg()
    x = torch.rand(B, 3, S, S)
    enc = bg.encode(x)  # [B, E], once per env
    z_prev = torch.randn(B, K, DBG)
    q = bg.posterior(z_prev, enc)
    for k in range(K):  # reference: one particle at a time, encoding given per particle
        qk = bg.posterior(z_prev[:, k : k + 1], enc)
        torch.testing.assert_close(q.loc[:, k : k + 1], qk.loc)
    # the same as concatenating [z_prev, enc] per particle through one Linear
    w = torch.cat((bg.post_z.weight, bg.post_e.weight), dim=1)
    h = torch.nn.functional.celu(torch.cat((z_prev, enc[:, None].expand(B, K, -1)), -1) @ w.T + bg.post_z.bias)
    loc_ref = bg.post_out(h).chunk(2, -1)[0]
    torch.testing.assert_close(q.loc, loc_ref, rtol=1e-5, atol=1e-6)
    # particles of an env differ in z_prev only; different images give different posteriors
    x2 = x.clone()
    x2[1] = 1 - x2[1]
    q2 = bg.posterior(z_prev, bg.encode(x2))
    assert torch.equal(q2.loc[0], q.loc[0]) and (q2.loc[1] - q.loc[1]).abs().max() > 1e-6


def test_gradients_reach_the_encoder_and_all_parts():
    bg = _bg()
    x = torch.rand(B, 3, S, S)
    pos, scale = _boxes()
    pos.requires_grad_()
    out = bg(torch.randn(B, K, DBG), pos, scale, bg.encode(x))
    (out.image.mean() + out.context.pow(2).mean() + out.log_ratio.mean()).backward()
    for name, part in (("encoder", bg.image_encoder), ("posterior", bg.post_e), ("prior", bg.prior_mlp),
                       ("renderer", bg.render_net), ("context", bg.context_encoder)):
        grads = [p.grad for p in part.parameters()]
        assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0, name
    assert pos.grad is not None and pos.grad.abs().sum() > 0
    # the image alone (no log-ratio) also reaches the encoder, through the reparameterised z
    bg.zero_grad()
    bg(torch.randn(B, K, DBG), pos.detach(), scale, bg.encode(x)).image.mean().backward()
    assert sum(p.grad.abs().sum() for p in bg.image_encoder.parameters()) > 0


def test_shape_errors_name_the_argument():
    bg = _bg()
    pos, scale = _boxes()
    enc = bg.encode(torch.rand(B, 3, S, S))
    with pytest.raises(ValueError, match="x must"):
        bg.encode(torch.rand(B, 3, S, S + 1))
    with pytest.raises(ValueError, match="enc must"):
        bg(torch.randn(B, K, DBG), pos, scale, enc[:1])
    with pytest.raises(ValueError, match="z_prev"):
        bg(torch.randn(B, K, DBG + 1), pos, scale, enc)
    with pytest.raises(ValueError, match="position"):
        bg(torch.randn(B, K, DBG), pos[:1], scale[:1], enc)
    with pytest.raises(ValueError, match="scale"):
        bg(torch.randn(B, K, DBG), pos, scale[..., :1], enc)
    with pytest.raises(ValueError, match="image_size"):
        Background(image_size=30)


# --- spatial z^bg (background_grid > 0; not in the paper) ---------------------------------------

def _spatial(**kw):
    base = dict(bg_dim=2 * 8 * 8, image_size=32, grid=8, enc_dim=8, hidden_dim=8, context_dim=5, crop_size=8,
                channels=4, render_channels=(4, 4, 4, 4), context_channels=(4, 4))
    return Background(**{**base, **kw})


def test_spatial_posterior_and_render_are_local():
    """A spatial z^bg is a map: a change in one image corner moves only nearby latent cells, and a
    change of one latent cell redraws only its neighbourhood of the image."""
    torch.manual_seed(0)
    bg = _spatial()
    x = torch.rand(1, 3, 32, 32)
    x2 = x.clone()
    x2[..., :4, :4] = 1 - x2[..., :4, :4]  # top-left 4 x 4 pixels (latent cell (0, 0))
    z = torch.zeros(1, 1, bg.bg_dim)
    loc = lambda img: bg.posterior(z, bg.encode(img)).loc.view(2, 8, 8)  # noqa: E731  [c, s, s]
    moved = (loc(x2) - loc(x)).abs().amax(0) > 1e-6  # [8, 8]
    assert moved[0, 0] and not moved[4:, :].any() and not moved[:, 4:].any()
    # render: one latent cell at (7, 7) changed -> pixels far from the bottom-right corner unchanged
    z1 = torch.randn(1, 1, bg.bg_dim)
    z2 = z1.view(2, 8, 8).clone()
    z2[:, 7, 7] += 3.0
    diff = (bg.render(z2.view(1, 1, -1)) - bg.render(z1)).abs().amax(2)[0, 0]  # [H, W]
    assert diff[28:, 28:].max() > 1e-4 and diff[:20, :].max() == 0 and diff[:, :20].max() == 0


def test_spatial_background_learns_layouts_a_vector_cannot():
    """Random per-image block layouts (16 independent bits, like a new maze per episode): the
    spatial background reconstructs them far better than a 16-number vector state in the same
    number of steps (150 Adam steps; measured: 0.07 % vs 30 % of pixels off by > 0.3)."""
    gen = torch.Generator().manual_seed(0)
    bits = torch.rand(256, 1, 4, 4, generator=gen) > 0.5
    data = bits.float().repeat_interleave(8, -1).repeat_interleave(8, -2).expand(-1, 3, -1, -1) * 0.6  # [256, 3, 32, 32]

    def fit(bg):
        opt = torch.optim.Adam(bg.parameters(), lr=3e-3)
        z0 = torch.zeros(32, 1, bg.bg_dim)
        box = torch.zeros(32, 1, 1, 2)
        for step in range(150):
            x = data[torch.randint(256, (32,), generator=gen)]
            out = bg(z0, box, box + 0.2, bg.encode(x))
            loss = -(torch.distributions.Normal(out.image[:, 0], 0.1).log_prob(x).sum((1, 2, 3)) + out.log_ratio[:, 0]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            x = data[:64]
            out = bg(torch.zeros(64, 1, bg.bg_dim), torch.zeros(64, 1, 1, 2), torch.full((64, 1, 1, 2), 0.2), bg.encode(x),
                     eps=torch.zeros(64, 1, bg.bg_dim))
            return (out.image[:, 0] - x).abs().gt(0.3).float().mean().item()  # fraction of wrong pixels

    torch.manual_seed(0)
    wrong_spatial = fit(_spatial(channels=8, hidden_dim=16))
    torch.manual_seed(0)
    wrong_vector = fit(Background(bg_dim=16, image_size=32, enc_dim=32, hidden_dim=32, context_dim=5, crop_size=8,
                                  channels=8, render_channels=(8, 8, 8, 8), context_channels=(4, 4)))
    assert wrong_spatial < 0.02 and wrong_vector > 3 * wrong_spatial, (wrong_spatial, wrong_vector)


def test_spatial_grid_arguments_are_checked():
    with pytest.raises(ValueError, match="grid must be"):
        _spatial(grid=6)
    with pytest.raises(ValueError, match="bg_dim must be a multiple of grid"):
        _spatial(bg_dim=100)
    with pytest.raises(ValueError, match="background_dim must be a multiple of background_grid"):
        SWBConfig.tiny(background=True, background_grid=4, background_dim=20)


@pytest.mark.parametrize("grid", [0, 8])
def test_posterior_without_state_reads_the_image_only(grid):
    """posterior_reads_state=False: q(z^bg_t | x_t) is the same whatever z^bg_{t-1} (the prior
    still reads it), so the inferred background cannot drift over an episode."""
    torch.manual_seed(0)
    bg = _spatial(posterior_reads_state=False, grid=grid) if grid else Background(
        bg_dim=4, image_size=16, enc_dim=8, hidden_dim=8, context_dim=5, crop_size=8, channels=4,
        render_channels=(4, 4, 4, 4), context_channels=(4, 4), posterior_reads_state=False)
    S = bg.image_size
    enc = bg.encode(torch.rand(2, 3, S, S))
    z1, z2 = torch.randn(2, 3, bg.bg_dim), 5 * torch.randn(2, 3, bg.bg_dim)
    a, b = bg.posterior(z1, enc), bg.posterior(z2, enc)
    torch.testing.assert_close(a.loc, b.loc)
    torch.testing.assert_close(a.scale, b.scale)
    assert not torch.allclose(bg.prior(z1).loc, bg.prior(z2).loc)
