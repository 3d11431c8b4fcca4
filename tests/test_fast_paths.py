"""The speed paths keep the maths: the likelihood without mean images, channels-last convolutions.

Each fast path is checked against the plain computation it replaces (values and gradients):
:func:`composite_log_likelihood` and :meth:`Renderer.score` against the Gaussian log-likelihood of
the composited image (the direct full-canvas formula of ``test_nn_renderer``), the filter step and
the ELBO with it against the same with the dense likelihood, and the channels-last glimpse
convolutions against their NCHW evaluation.
"""
from __future__ import annotations

import pytest
import torch

from torchrl_swb import keys
from torchrl_swb.config import SWBConfig
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.nn.glimpse import GlimpseEncoder
from torchrl_swb.nn.renderer import (GlimpseDecoder, Renderer, composite_glimpses, composite_log_likelihood,
                                     gaussian_log_likelihood)

from test_model import sprite_frames
from test_nn_renderer import _dense_reference

S = 32


def _files(gen, P=(3, 4), N=5, dtype=torch.float64):
    glimpses = torch.rand(*P, N, 4, 16, 16, generator=gen, dtype=dtype)
    where = torch.cat([torch.rand(*P, N, 2, generator=gen, dtype=dtype) * 2.4 - 1.2,  # some partly outside
                       torch.rand(*P, N, 2, generator=gen, dtype=dtype) * 0.5 + 0.1,
                       torch.randn(*P, N, 1, generator=gen, dtype=dtype)], -1)
    return glimpses, where


@pytest.mark.parametrize("background", [None, "env", "particle"])
@pytest.mark.parametrize("with_presence", [False, True])
def test_composite_log_likelihood_equals_the_dense_formula_values_and_gradients(background, with_presence):
    gen = torch.Generator().manual_seed(11)
    B, K, N = 3, 4, 5
    glimpses, where = _files(gen, (B, K), N)
    visible = torch.rand(B, K, N, generator=gen) < 0.8
    presence = torch.rand(B, K, N, generator=gen, dtype=torch.float64) if with_presence else None
    x = torch.rand(B, 1, 3, S, S, generator=gen, dtype=torch.float64)  # one frame per env, shared by K
    bg = {None: None, "env": torch.rand(B, 1, 3, S, S, generator=gen, dtype=torch.float64),
          "particle": torch.rand(B, K, 3, S, S, generator=gen, dtype=torch.float64)}[background]
    inputs = [t.requires_grad_(True) for t in (glimpses, where, x, bg, presence) if t is not None]
    # the overlap path is exercised: some pixels hold several files' windows
    placed = composite_glimpses(torch.ones_like(glimpses), where, S, visible=visible).detach()
    assert (placed.amax((-3, -2, -1)) > 0).all()
    pres = visible.to(torch.float64) if presence is None else presence * visible
    want = gaussian_log_likelihood(x, _dense_reference(glimpses, where, S, pres, 0.0 if bg is None else bg, 0.7), 0.05)
    got = composite_log_likelihood(x, glimpses, where, 0.05, visible=visible, presence=presence, background=bg,
                                   depth_temperature=0.7)
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-6)
    for g_got, g_want in zip(torch.autograd.grad(got.sum(), inputs), torch.autograd.grad(want.sum(), inputs)):
        torch.testing.assert_close(g_got, g_want, rtol=1e-7, atol=1e-6)


def test_composite_log_likelihood_equals_composite_then_score_in_float32():
    """float32, the filter's precision: the large sum of x^2 is kept in float64, so the particles'
    differences survive (the relative error is that of one float32 reduction)."""
    gen = torch.Generator().manual_seed(12)
    glimpses, where = _files(gen, (2, 6), 4, torch.float32)
    visible = torch.rand(2, 6, 4, generator=gen) < 0.7
    x = torch.rand(2, 1, 3, S, S, generator=gen)
    dense = gaussian_log_likelihood(x, composite_glimpses(glimpses, where, S, visible=visible), 0.05)
    fused = composite_log_likelihood(x, glimpses, where, 0.05, visible=visible)
    torch.testing.assert_close(fused, dense, rtol=2e-6, atol=0.0)
    # differences between particles of one env: what the weights read
    torch.testing.assert_close(fused - fused[:, :1], dense - dense[:, :1], rtol=1e-4, atol=0.5)


def test_composite_log_likelihood_refuses_a_mismatched_frame():
    glimpses, where = _files(torch.Generator().manual_seed(0), (2, 3), 4, torch.float32)
    with pytest.raises(ValueError, match=r"x must be broadcastable to \[\*P, C, H, W\] = \(2, 3, 3, 32, 32\)"):
        composite_log_likelihood(torch.rand(3, 1, 3, S, S), glimpses, where, 0.1)


def _renderer():
    torch.manual_seed(0)
    return Renderer(what_dim=6, image_size=S, sigma=0.1, decoder=GlimpseDecoder(what_dim=6, channels=(8, 8)))


def test_renderer_score_equals_the_likelihood_of_its_mean_and_refuses_bad_frames():
    r = _renderer()
    gen = torch.Generator().manual_seed(1)
    what = torch.randn(2, 3, 4, 6, generator=gen, requires_grad=True)
    where = torch.cat([torch.rand(2, 3, 4, 2, generator=gen) - 0.5, torch.rand(2, 3, 4, 2, generator=gen) * 0.4 + 0.2,
                       torch.randn(2, 3, 4, 1, generator=gen)], -1).requires_grad_(True)
    visible = torch.rand(2, 3, 4, generator=gen) < 0.6
    bg = torch.rand(2, 1, 3, S, S, generator=gen, requires_grad=True)
    x = torch.rand(2, 3, S, S, generator=gen)
    dense = r.log_likelihood(x, r(what, where, visible, bg))
    fused = r.score(x.unsqueeze(-4), what, where, visible, bg)
    torch.testing.assert_close(fused, dense, rtol=2e-6, atol=0.0)
    params = [what, where, bg, *r.parameters()]
    for a, b in zip(torch.autograd.grad(fused.sum(), params), torch.autograd.grad(dense.sum(), params)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="x must be broadcastable"):
        r.score(torch.rand(2, 1, 3, 16, 16), what, where, visible)
    with pytest.raises(ValueError, match="visible must be a bool tensor"):
        r.score(x.unsqueeze(-4), what, where, visible.float())


def _dense_score(self, x, what, where, visible=None, background=None):
    """The likelihood the fast path replaces: composite the mean images, then score x."""
    return gaussian_log_likelihood(x, self(what, where, visible, background), self.sigma)


def test_filter_step_without_rendering_equals_the_rendering_step():
    model = SWBWorldModel(SWBConfig.tiny()).eval()
    px = sprite_frames(2)  # [B, T, S, S, 3]
    beliefs, outs = {}, {}
    for render in (False, True):
        belief = model.init_belief([px.shape[0]])
        g = torch.Generator().manual_seed(3)
        for t in range(px.shape[1]):
            belief, out = model.filter_step(belief, px[:, t], generator=g, render=render)
        beliefs[render], outs[render] = belief, out
    assert outs[False].rendered is None and outs[True].rendered.shape == (px.shape[0], model.config.num_particles, 3,
                                                                          *px.shape[2:4])
    torch.testing.assert_close(outs[False].log_likelihood, outs[True].log_likelihood, rtol=1e-5, atol=0.05)
    torch.testing.assert_close(beliefs[False][keys.LOG_WEIGHTS], beliefs[True][keys.LOG_WEIGHTS], rtol=1e-4, atol=1e-3)
    files = beliefs[False][keys.FILES]
    assert (files[keys.ID] == beliefs[True][keys.FILES][keys.ID]).all()
    torch.testing.assert_close(files[keys.POSITION], beliefs[True][keys.FILES][keys.POSITION], rtol=0, atol=1e-5)


@pytest.mark.parametrize("signal", ["vimco", "flip"])
def test_elbo_and_every_gradient_equal_those_of_the_dense_likelihood(monkeypatch, signal):
    """The ELBO (with the flip signal's counterfactual renders too) and every parameter gradient."""
    px = sprite_frames(2)[:, :4]
    model = SWBWorldModel(SWBConfig.tiny(visibility_signal=signal)).train()
    results = []
    for dense in (False, True):
        if dense:
            monkeypatch.setattr(Renderer, "score", _dense_score)
        model.zero_grad(set_to_none=True)
        out = model.elbo(px, num_particles=3, generator=torch.Generator().manual_seed(4))
        out.loss.backward()
        results.append((out.loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
    (loss_fast, grad_fast), (loss_dense, grad_dense) = results
    torch.testing.assert_close(loss_fast, loss_dense, rtol=1e-5, atol=1e-3)
    assert grad_fast.keys() == grad_dense.keys() and len(grad_fast) > 10
    # float32 sums in another order: within 1e-3 relative, or 1e-5 of the largest gradient (a
    # parameter such as a softmax-invariant bias has an analytic gradient of 0: only rounding)
    scale = max(g.abs().max() for g in grad_dense.values())
    for name in grad_fast:
        torch.testing.assert_close(grad_fast[name], grad_dense[name], rtol=1e-3, atol=1e-5 * scale, msg=name)


def test_channels_last_glimpse_networks_equal_their_nchw_evaluation():
    torch.manual_seed(0)
    dec, enc = GlimpseDecoder(what_dim=8, channels=(8, 8)), GlimpseEncoder(out_dim=16, channels=(8, 16))
    what, glimpse = torch.randn(5, 8), torch.rand(5, 3, 16, 16)
    with torch.no_grad():
        want_dec = torch.sigmoid(dec.net(dec.fc(what)).contiguous())  # the layers on NCHW tensors
        want_enc = enc.net(glimpse.contiguous())
        got_dec, got_enc = dec(what), enc(glimpse)
    assert got_dec.is_contiguous(memory_format=torch.channels_last)  # the fast layout is in use
    torch.testing.assert_close(got_dec, want_dec, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_enc, want_enc, rtol=1e-5, atol=1e-5)
