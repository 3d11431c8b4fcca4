"""The prior's velocity as a mixture of M Gaussians (``SWBConfig.prior_velocity_components``; not in the paper).

M = 1 is the paper's single Gaussian, bit for bit (parameters and outputs of the code before the
mixture existed); M > 1: the density is log Σ_m π_m N(v; μ_m, σ_m), a prior draw picks its
component from Categorical(π) and reparameterises the velocity from it, and K particles of an
imagined file split between the modes in proportion to π.
"""
import hashlib
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_swb import keys
from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.nn.dynamics import (
    FileStats,
    MixtureFileStats,
    PriorHead,
    file_log_prob,
    mixture_log_prob,
    mixture_moments,
    sample_files,
    sample_mixture_velocity,
    velocity_mixture,
)
from torchrl_swb.refit import prior_nll, refit_prior

WHAT, DYN = 3, 2
DOBJ = 5 + WHAT + DYN


def _mixture_stats(shape, M, vis_logit=0.0, requires_grad=False, dtype=torch.float32):
    """Random MixtureFileStats of batch ``shape`` (loc/scale summary set to the moments)."""
    loc = torch.randn(shape + (DOBJ,), dtype=dtype)
    scale = 0.3 + torch.rand(shape + (DOBJ,), dtype=dtype)
    logits = torch.randn(shape + (M,), dtype=dtype)
    mloc = torch.randn(shape + (M, 2), dtype=dtype)
    mscale = 0.1 + torch.rand(shape + (M, 2), dtype=dtype)
    vis = torch.full(shape, float(vis_logit), dtype=dtype)
    if requires_grad:
        loc, scale, logits, mloc, mscale = (t.requires_grad_() for t in (loc, scale, logits, mloc, mscale))
    return MixtureFileStats(loc, scale, vis, logits, mloc, mscale)


def _torch_mixture(logits, loc, scale):
    D = torch.distributions
    return D.MixtureSameFamily(D.Categorical(logits=logits), D.Independent(D.Normal(loc, scale), 1))


# ============================================================================ M = 1 is today's model
# The prior head's parameters of SWBConfig.tiny() before the mixture existed (mlp_dim 32, Dobj 17).
TINY_PRIOR_SHAPES = {"prior.mlp.0.weight": (32, 32), "prior.mlp.0.bias": (32,),
                     "prior.mlp.2.weight": (35, 32), "prior.mlp.2.bias": (35,)}
#: sha256 of every (name, shape) of SWBConfig.tiny()'s state_dict before the mixture existed
TINY_STATE_DICT_SHAPES_SHA256 = "81e124588914c60b68c3ef78c61985094a707add1dffabbaa867d98a8829a3c3"


def _shapes_sha256(state_dict) -> str:
    return hashlib.sha256(repr([(k, tuple(v.shape)) for k, v in state_dict.items()]).encode()).hexdigest()




def test_m1_parameters_are_todays():
    torch.manual_seed(0)
    m = SWBWorldModel(SWBConfig.tiny())
    assert m.config.prior_velocity_components == 1 and m.prior.mixture is None
    state = m.state_dict()
    assert {k: tuple(v.shape) for k, v in state.items() if k.startswith("prior.")} == TINY_PRIOR_SHAPES
    assert _shapes_sha256(state) == TINY_STATE_DICT_SHAPES_SHA256
    assert type(m.prior(torch.randn(2, 3, m.prior.in_dim))) is FileStats  # the paper's three fields


def test_shipped_checkpoints_load_as_single_gaussian_priors():
    for name in ("branching_sprites", "maze", "foodchase"):
        m = SWBWorldModel.from_pretrained(name)  # a strict load: no missing, unexpected or reshaped entries
        assert m.config.prior_velocity_components == 1 and m.prior.mixture is None
        assert "prior_velocity_components" not in m.config.departures()


def test_config_field_is_validated_and_a_departure_only_above_one():
    assert SWBConfig.tiny().departures() == {}
    assert SWBConfig.tiny(prior_velocity_components=1).departures() == {}
    assert SWBConfig.tiny(prior_velocity_components=3).departures() == {"prior_velocity_components": 3}
    for bad in (0, -1, 2.0, True, "2"):
        with pytest.raises(ValueError, match="prior_velocity_components"):
            SWBConfig.tiny(prior_velocity_components=bad)
    with pytest.raises(ValueError, match="velocity_components"):
        PriorHead(4, velocity_components=0)
    c = SWBConfig.tiny(prior_velocity_components=3)
    assert SWBConfig.from_dict(c.to_dict()) == c


# ============================================================================ the mixture's maths
@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_mixture_log_prob_equals_torch_mixture_same_family(dtype, tol):
    """Random inputs; tolerance |Δ| <= tol (1 + |log p|) (float64 1e-12, float32 1e-5)."""
    g = torch.Generator().manual_seed(0)
    for M in (1, 2, 5):
        logits = torch.randn(7, 3, M, generator=g, dtype=dtype) * 2
        loc = torch.randn(7, 3, M, 2, generator=g, dtype=dtype)
        scale = 0.05 + torch.rand(7, 3, M, 2, generator=g, dtype=dtype)
        v = torch.randn(7, 3, 2, generator=g, dtype=dtype) * 1.5
        want = _torch_mixture(logits, loc, scale).log_prob(v)
        got = mixture_log_prob(v, logits, loc, scale)
        assert ((got - want).abs() <= tol * (1 + want.abs())).all(), (got - want).abs().max()


def test_file_log_prob_is_normal_on_other_dims_and_the_mixture_on_the_velocity():
    s = _mixture_stats((4, 3), M=3, dtype=torch.float64)
    z = torch.randn(4, 3, DOBJ, dtype=torch.float64)
    normal = torch.distributions.Normal(s.loc, s.scale).log_prob(z)
    want = normal[..., :3].sum(-1) + normal[..., 5:].sum(-1) + _torch_mixture(*velocity_mixture(s)).log_prob(z[..., 3:5])
    torch.testing.assert_close(file_log_prob(z, s), want, rtol=0, atol=1e-12)
    plain = FileStats(s.loc, s.scale, s.vis_logits)
    assert torch.equal(file_log_prob(z, plain), torch.distributions.Normal(s.loc, s.scale).log_prob(z).sum(-1))


def test_mixture_moments_are_the_mean_and_std_of_the_mixture():
    s = _mixture_stats((5,), M=4, dtype=torch.float64)
    mean, std = mixture_moments(*velocity_mixture(s))
    d = _torch_mixture(*velocity_mixture(s))
    torch.testing.assert_close(mean, d.mean, rtol=0, atol=1e-12)
    torch.testing.assert_close(std, d.variance.sqrt(), rtol=0, atol=1e-12)


def test_component_frequencies_of_prior_draws_match_pi():
    """20 000 draws: each component's frequency within 4 standard errors of π_m, and the velocity
    within a component is N(μ_m, σ_m) (mean within 5 standard errors, std within 3 %)."""
    S, M = 20000, 4
    pi = torch.tensor([0.1, 0.2, 0.3, 0.4])
    loc = torch.tensor([[-1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, -1.0]])
    scale = torch.tensor([[0.1, 0.2], [0.3, 0.1], [0.2, 0.2], [0.1, 0.3]])
    g = torch.Generator().manual_seed(0)
    eps, u = torch.randn(S, 2, generator=g), torch.rand(S, generator=g)
    v, c = sample_mixture_velocity(pi.log().expand(S, M), loc.expand(S, M, 2), scale.expand(S, M, 2), eps, u)
    freq = torch.bincount(c, minlength=M).double() / S
    se = (pi * (1 - pi) / S).sqrt()
    assert ((freq - pi).abs() < 4 * se).all(), (freq, pi)
    for m in range(M):
        vm = v[c == m]
        assert ((vm.mean(0) - loc[m]).abs() < 5 * scale[m] / len(vm) ** 0.5).all()
        assert ((vm.std(0) / scale[m] - 1).abs() < 0.03).all()
    # the choice is the inverse CDF of the uniform: deterministic given it
    v2, c2 = sample_mixture_velocity(pi.log().expand(S, M), loc.expand(S, M, 2), scale.expand(S, M, 2), eps, u)
    assert torch.equal(c, c2) and torch.equal(v, v2)
    assert torch.equal(c, (u.unsqueeze(-1) >= pi.cumsum(0)[:-1]).sum(-1))


def test_sample_files_draws_imagined_velocity_from_the_mixture_and_weighs_visible_files_by_it():
    B, K, N, M = 2, 3, 4, 3
    p = _mixture_stats((B, K, N), M)
    q = FileStats(torch.randn(B, K, N, DOBJ), 0.2 + torch.rand(B, K, N, DOBJ), torch.zeros(B, K, N))
    eps, u, mu = torch.randn(B, K, N, DOBJ), torch.rand(B, K, N), torch.rand(B, K, N)
    s = sample_files(p, q, torch.zeros(B, K, N, 2), what_dim=WHAT, scale_range=None, eps=eps, uniform=u, mix_uniform=mu)
    assert s.visible.any() and (~s.visible).any()
    v, _ = sample_mixture_velocity(p.mix_logits, p.mix_loc, p.mix_scale, eps[..., 3:5], mu)
    gauss = p.loc + p.scale * eps
    want = torch.cat((gauss[..., :3], v, gauss[..., 5:]), -1)
    assert torch.equal(s.z_obj[~s.visible], want[~s.visible])  # imagined: the mixture draw
    assert torch.equal(s.z_obj[s.visible], (q.loc + q.scale * eps)[s.visible])  # visible: the posterior's
    lp = file_log_prob(s.z_obj, p)
    lq = torch.distributions.Normal(q.loc, q.scale).log_prob(s.z_obj).sum(-1)
    torch.testing.assert_close(s.log_ratio_obj, torch.where(s.visible, lp - lq, torch.zeros_like(lp)))
    # generation (posterior None): everything from the prior, and a generator makes it reproducible
    gen = sample_files(p, None, torch.zeros(B, K, N, 2), what_dim=WHAT, eps=eps, uniform=u, mix_uniform=mu)
    assert torch.equal(gen.z_obj, want) and torch.equal(gen.log_ratio_obj, torch.zeros(B, K, N))
    a = sample_files(p, None, torch.zeros(B, K, N, 2), what_dim=WHAT, generator=torch.Generator().manual_seed(4))
    b = sample_files(p, None, torch.zeros(B, K, N, 2), what_dim=WHAT, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a.z_obj, b.z_obj)
    # the uniforms are drawn eps, uniform, then mix_uniform from the generator
    g = torch.Generator().manual_seed(4)
    e2, u2, m2 = torch.randn(B, K, N, DOBJ, generator=g), torch.rand(B, K, N, generator=g), torch.rand(B, K, N, generator=g)
    c = sample_files(p, None, torch.zeros(B, K, N, 2), what_dim=WHAT, eps=e2, uniform=u2, mix_uniform=m2)
    assert torch.equal(a.z_obj, c.z_obj)
    with pytest.raises(ValueError, match="mix_uniform"):
        sample_files(p, q, torch.zeros(B, K, N, 2), what_dim=WHAT, mix_uniform=torch.rand(B, K))
    with pytest.raises(ValueError, match="mix_loc"):
        sample_files(p._replace(mix_loc=p.mix_loc[..., :1]), q, torch.zeros(B, K, N, 2), what_dim=WHAT)
    with pytest.raises(ValueError, match="posterior must be a FileStats"):
        sample_files(p, p, torch.zeros(B, K, N, 2), what_dim=WHAT)


def test_prior_visible_mixture_is_the_density_of_visible_files_and_shares_the_component_draw():
    B, K, N, M = 2, 3, 4, 2
    p = _mixture_stats((B, K, N), M)
    pv = p._replace(mix_scale=p.mix_scale * 3.0)
    q = FileStats(torch.randn(B, K, N, DOBJ), 0.2 + torch.rand(B, K, N, DOBJ), torch.zeros(B, K, N))
    eps, u, mu = torch.randn(B, K, N, DOBJ), torch.rand(B, K, N), torch.rand(B, K, N)
    s = sample_files(p, q, torch.zeros(B, K, N, 2), what_dim=WHAT, eps=eps, uniform=u, prior_visible=pv, mix_uniform=mu)
    lp = file_log_prob(s.z_obj, pv)
    lq = torch.distributions.Normal(q.loc, q.scale).log_prob(s.z_obj).sum(-1)
    torch.testing.assert_close(s.log_ratio_obj, torch.where(s.visible, lp - lq, torch.zeros_like(lp)))
    g = sample_files(p, None, torch.zeros(B, K, N, 2), what_dim=WHAT, eps=eps, uniform=u, prior_visible=pv,
                     mix_uniform=mu)
    _, c_p = sample_mixture_velocity(*velocity_mixture(p), eps[..., 3:5], mu)
    v_pv, c_pv = sample_mixture_velocity(*velocity_mixture(pv), eps[..., 3:5], mu)
    assert torch.equal(c_p, c_pv)  # the same weights: the same component
    vis = u < torch.sigmoid(p.vis_logits)
    assert torch.equal(g.velocity[vis], v_pv[vis])


def test_gradient_reaches_logits_and_components_through_visible_weights_not_through_the_choice():
    B, K, N, M = 2, 3, 4, 3
    p = _mixture_stats((B, K, N), M, requires_grad=True)
    q = FileStats(torch.randn(B, K, N, DOBJ), 0.2 + torch.rand(B, K, N, DOBJ), torch.zeros(B, K, N))
    visible_u, hidden_u = torch.zeros(B, K, N), torch.ones(B, K, N)  # 0 < sigmoid(0): visible; 1: never
    s = sample_files(p, q, torch.zeros(B, K, N, 2), what_dim=WHAT, uniform=visible_u)
    assert s.visible.all()
    s.log_ratio_obj.sum().backward()
    for t in (p.mix_logits, p.mix_loc, p.mix_scale):  # every logit and every component's μ, σ learn
        assert t.grad is not None and (t.grad.abs().flatten(0, 2).sum(0) > 0).all()
    assert (p.mix_logits.grad.abs().sum(-1) > 0).all()  # every file's weights
    for t in (p.loc, p.scale):  # the summary of the velocity is not a density: no gradient there
        assert (t.grad[..., 3:5] == 0).all() and (t.grad[..., :3] != 0).all()
    # an imagined file: z reaches the chosen component's μ, σ only, the logits get nothing
    for t in (p.mix_logits, p.mix_loc, p.mix_scale):
        t.grad = None
    mu = torch.rand(B, K, N)
    s = sample_files(p, q, torch.zeros(B, K, N, 2), what_dim=WHAT, uniform=hidden_u, mix_uniform=mu)
    assert not s.visible.any()
    s.velocity.sum().backward()
    assert p.mix_logits.grad is None or (p.mix_logits.grad == 0).all()
    _, c = sample_mixture_velocity(*velocity_mixture(p), torch.zeros(B, K, N, 2), mu)
    chosen = torch.nn.functional.one_hot(c, M).bool()  # [B, K, N, M]
    assert (p.mix_loc.grad[chosen] == 1).all() and (p.mix_loc.grad[~chosen] == 0).all()
    assert (p.mix_scale.grad[~chosen] == 0).all()


# ============================================================================ the head and the filter stages
def test_prior_head_starts_as_nearly_the_single_gaussian():
    torch.manual_seed(0)
    m = SWBWorldModel(SWBConfig.tiny(prior_velocity_components=3))
    head = m.prior
    e = torch.randn(2, 3, 3, head.in_dim)
    s = head(e)
    assert isinstance(s, MixtureFileStats) and s.mix_loc.shape == (2, 3, 3, 3, 2)
    torch.testing.assert_close(s.mix_logits, torch.zeros_like(s.mix_logits))  # π uniform
    std = m.config.prior_velocity_init_std
    torch.testing.assert_close(s.mix_scale, torch.full_like(s.mix_scale, std))
    radius = s.mix_loc.norm(dim=-1)  # the base residual is 0: the components sit on the ring
    torch.testing.assert_close(radius, torch.full_like(radius, 0.5 * std))
    torch.testing.assert_close(s.loc[..., 3:5], torch.zeros_like(s.loc[..., 3:5]), rtol=0, atol=1e-7)
    # the other dims are exactly the single-Gaussian head's with the same MLP weights
    one = PriorHead(head.in_dim, what_dim=m.config.what_dim, dynamics_dim=m.config.dynamics_dim, hidden=m.config.mlp_dim)
    one.load_state_dict({k: v for k, v in head.state_dict().items() if not k.startswith("mixture.")})
    base = one(e)
    for a, b in ((s.loc, base.loc), (s.scale, base.scale)):
        assert torch.equal(a[..., :3], b[..., :3]) and torch.equal(a[..., 5:], b[..., 5:])
    assert torch.equal(s.vis_logits, base.vis_logits)


def _files(model, B=2, K=3, hidden=(True, False, False), fc=None):
    files = model.init_belief([B], K, filter_config=fc)[keys.FILES].clone()
    N = files.batch_size[-1]
    g = torch.Generator().manual_seed(0)
    files[keys.ID] = torch.arange(1, N + 1).expand(B, K, N).clone()
    files[keys.VISIBLE] = ~torch.tensor(hidden).expand(B, K, N).clone()
    files[keys.VELOCITY] = 0.1 * torch.randn(B, K, N, 2, generator=g)
    files[keys.SCALE] = 0.1 + 0.05 * torch.rand(B, K, N, 2, generator=g)
    files[keys.WHAT] = torch.randn(B, K, N, model.config.what_dim, generator=g)
    files[keys.DEPTH] = torch.randn(B, K, N, 1, generator=g)
    if keys.VELOCITY_SMOOTH in files.keys():
        files[keys.VELOCITY_SMOOTH] = torch.cat((0.05 * torch.randn(B, K, N, 2, generator=g), torch.ones(B, K, N, 1)), -1)
    return files


@pytest.mark.parametrize("cfg, fc", [
    (dict(), FilterConfig()),
    (dict(prior_velocity_max=0.15, prior_velocity_max_std=0.05), FilterConfig()),
    (dict(prior_velocity_max=0.15), FilterConfig(imagination_velocity_std=(0.02, 0.1), velocity_smoothing=0.5)),
])
def test_each_component_gets_the_transforms_of_the_single_gaussian(cfg, fc):
    """The mixture's component m after the prior's residual / bound / cap / imagination equals the
    single Gaussian's velocity after them, when the head's velocity output is that component's."""
    torch.manual_seed(0)
    mix_model = SWBWorldModel(SWBConfig.tiny(prior_velocity_components=3, **cfg), fc)
    one_model = SWBWorldModel(SWBConfig.tiny(**cfg), fc)
    files = _files(mix_model, fc=fc)
    g = torch.Generator().manual_seed(1)
    raw = _mixture_stats((2, 3, 3), 3)._replace(loc=torch.randn(2, 3, 3, 17, generator=g),
                                               scale=0.1 + torch.rand(2, 3, 3, 17, generator=g))
    raw = raw._replace(mix_loc=0.3 * raw.mix_loc)
    out = mix_model.belief_filter().dynamics.residual(raw, files, prior=True)
    for m in range(3):
        loc = torch.cat((raw.loc[..., :3], raw.mix_loc[..., m, :], raw.loc[..., 5:]), -1)
        scale = torch.cat((raw.scale[..., :3], raw.mix_scale[..., m, :], raw.scale[..., 5:]), -1)
        single = one_model.belief_filter().dynamics.residual(FileStats(loc, scale, raw.vis_logits), files, prior=True)
        torch.testing.assert_close(out.mix_loc[..., m, :], single.loc[..., 3:5], rtol=0, atol=0)
        torch.testing.assert_close(out.mix_scale[..., m, :], single.scale[..., 3:5], rtol=0, atol=0)
        for a, b in ((out.loc, single.loc), (out.scale, single.scale)):  # the other dims are untouched
            assert torch.equal(a[..., :3], b[..., :3]) and torch.equal(a[..., 5:], b[..., 5:])
    mean, std = mixture_moments(out.mix_logits, out.mix_loc, out.mix_scale)
    assert torch.equal(out.loc[..., 3:5], mean) and torch.equal(out.scale[..., 3:5], std)
    if fc.imagination_velocity_std[0] > 0:  # hidden file 0: every component is the fixed random walk
        assert torch.equal(out.mix_scale[..., 0, :, :], torch.tensor([0.02, 0.1]).expand(2, 3, 3, 2))


def test_reentry_floor_and_kept_appearance_with_a_mixture():
    torch.manual_seed(0)
    fc = FilterConfig(reentry_velocity_std=(0.3, 0.5), imagination_keeps_appearance=True)
    m = SWBWorldModel(SWBConfig.tiny(prior_velocity_components=2), fc)
    files = _files(m, fc=fc)
    stage = m.belief_filter().sample
    p = m.belief_filter().dynamics.residual(_mixture_stats((2, 3, 3), 2)._replace(
        loc=torch.randn(2, 3, 3, 17), scale=0.05 + 0.1 * torch.rand(2, 3, 3, 17)), files, prior=True)
    prior, prior_vis = stage.priors(p, files)
    floor = torch.tensor([0.3, 0.5])
    hidden = torch.tensor([True, False, False])
    assert torch.equal(prior_vis.mix_scale[:, :, hidden], torch.maximum(p.mix_scale[:, :, hidden], floor))
    assert torch.equal(prior_vis.mix_scale[:, :, ~hidden], p.mix_scale[:, :, ~hidden])
    assert torch.equal(prior_vis.mix_loc, p.mix_loc) and torch.equal(prior_vis.mix_logits, p.mix_logits)
    assert torch.equal(prior_vis.scale[..., 3:5], mixture_moments(*velocity_mixture(prior_vis))[1])
    # kept appearance: the imagined prior holds depth, scale, what of hidden files; the velocity mixture stays
    assert isinstance(prior, MixtureFileStats)
    for name in ("mix_logits", "mix_loc", "mix_scale"):
        assert torch.equal(getattr(prior, name), getattr(p, name))
    assert torch.equal(prior.loc[:, :, 0, 5:5 + m.config.what_dim], files[keys.WHAT][:, :, 0])
    assert (prior.scale[:, :, 0, :3] == 1e-4).all()


# ============================================================================ the whole model with M = 3
def test_tiny_model_with_three_components_runs_end_to_end_and_round_trips(tmp_path):
    torch.manual_seed(0)
    cfg = SWBConfig.tiny(prior_velocity_components=3, visibility_signal="flip")
    fc = FilterConfig(visibility_from_match=True)
    m = SWBWorldModel(cfg, fc)
    assert m.prior.mixture.weight.shape == (15, cfg.mlp_dim)
    px = torch.randint(0, 256, (2, 4, 32, 32, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    # filter_step
    belief = m.init_belief([2], 3)
    for t in range(3):
        belief, out = m.filter_step(belief, px[:, t], generator=torch.Generator().manual_seed(t))
        assert torch.isfinite(out.log_increment).all() and torch.isfinite(out.log_ratio_obj).all()
    # generation (prior_step)
    beliefs, frames = m.generate(belief, 3, generator=torch.Generator().manual_seed(7))
    assert torch.isfinite(frames).all() and torch.isfinite(beliefs["files", "velocity"]).all()
    # ELBO and its gradient: the flip signal's counterfactuals and the mixture's parameters
    e = m.elbo(px, num_particles=3, generator=torch.Generator().manual_seed(1))
    assert torch.isfinite(e.loss)
    e.loss.backward()
    grad = m.prior.mixture.weight.grad
    assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert m.prior.mixture.bias.grad[:3].abs().sum() > 0  # the logits learn (visible files' weights)
    # refit
    report = refit_prior(m, px, iterations=5, batch_size=64, progress=False)
    assert math.isfinite(report["before"]) and math.isfinite(report["after"])
    # save / load: the same config and weights, the same outputs
    path = m.save(tmp_path / "m3.pt")
    loaded = SWBWorldModel.load(path)
    assert loaded.config == cfg and loaded.filter_config == fc
    a_state, b_state = m.state_dict(), loaded.state_dict()
    assert a_state.keys() == b_state.keys() and all(torch.equal(a_state[k], b_state[k]) for k in a_state)
    for model in (m, loaded):
        model.eval()
    outs = []
    for model in (m, loaded):
        b0 = model.init_belief([2], 3)
        with torch.no_grad():
            b1, o = model.filter_step(b0, px[:, 0], generator=torch.Generator().manual_seed(5))
            _, fr = model.generate(b1, 2, generator=torch.Generator().manual_seed(6))
        outs.append((o, b1, fr))
    (o1, b1, f1), (o2, b2, f2) = outs
    assert all(torch.equal(x, y) for x, y in zip(o1, o2) if x is not None)
    assert (b1 == b2).all() and torch.equal(f1, f2)
    # a single-Gaussian model refuses the file (a mixture layer it has no place for)
    with pytest.raises(ValueError, match="another config"):
        SWBWorldModel.load(path, config=cfg.replace(prior_velocity_components=1))


def test_flip_counterfactual_with_a_mixture_keeps_the_steps_component_draws(monkeypatch):
    """With nothing flipped the counterfactual increment is the step's (the imagined velocity comes
    from the same component draw)."""
    from torchrl_swb.filter import RenderWeighStage

    torch.manual_seed(0)
    m = SWBWorldModel(SWBConfig.tiny(prior_velocity_components=3, visibility_signal="flip", null_slot_invisible=True),
                      FilterConfig(reentry_velocity_std=0.5))
    seen = {}
    real = RenderWeighStage.flip_signal

    def spy(self, *args, **kwargs):
        seen["args"], seen["kwargs"] = args, kwargs
        return real(self, *args, **kwargs)

    monkeypatch.setattr(RenderWeighStage, "flip_signal", spy)
    px = torch.randint(0, 256, (2, 2, 32, 32, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    belief, _ = m.filter_step(m.init_belief([2], 3), px[:, 0], generator=torch.Generator().manual_seed(0))
    _, out = m.filter_step(belief, px[:, 1], generator=torch.Generator().manual_seed(1))
    x, prior, post, position_prev, eps, s, m_idx, log_ratio_match, log_ratio_bg, bg_image, log_w, increment = seen["args"]
    assert isinstance(prior, MixtureFileStats) and seen["kwargs"]["mix_uniform"] is not None
    same = m.belief_filter().weigh.counterfactual_increments(x, prior, post, position_prev, eps, s.visible.unsqueeze(-2),
                                                             m_idx, log_ratio_match, log_ratio_bg, bg_image,
                                                             **seen["kwargs"])[..., 0]
    torch.testing.assert_close(same, out.log_increment.detach(), rtol=1e-5, atol=1e-2)


# ============================================================================ K particles split at a branch
def _bimodal_model(pi_up: float, speed: float = 0.2, std: float = 0.01, K: int = 4000):
    """A tiny M = 2 model whose prior, whatever its input, moves a file by +speed (π = pi_up) or
    −speed in y, with std ``std``; the prior and the posterior make every file invisible."""
    torch.manual_seed(0)
    m = SWBWorldModel(SWBConfig.tiny(prior_velocity_components=2))
    D = m.prior.obj_dim
    with torch.no_grad():
        last = m.prior.mlp[-1]
        last.weight[-1].zero_()
        last.bias[-1] = -30.0  # ρ^vis,prior: invisible
        base_raw = last.bias[D + 3:D + 5].clone()
        mix = m.prior.mixture
        mix.weight.zero_()
        mix.bias[:2] = torch.tensor([pi_up, 1 - pi_up]).log()
        mix.bias[2:6] = torch.tensor([0.0, speed, 0.0, -speed])
        target = torch.tensor(std - m.prior.min_std).expm1().log()  # softplus^-1
        mix.bias[6:10] = (target - base_raw).repeat(2)
        post = m.posterior.mlp[-1]
        post.weight[-1].zero_()
        post.bias[-1] = -30.0  # ρ^vis,post: invisible
    m.eval()
    belief = m.init_belief([1], K)
    files = belief[keys.FILES]
    files[keys.ID][..., 0] = 1  # file 0 is active and hidden at t - 1, at rest in the centre
    files[keys.SCALE][..., 0, :] = 0.15
    belief[keys.NEXT_ID][:] = 2
    return m, belief


@pytest.mark.parametrize("pi_up", [0.3, 0.5])
def test_particles_of_an_imagined_file_split_between_the_modes_in_proportion_to_pi(pi_up):
    """K = 4000 particles of a hidden file (filtered on a blank frame, and generated): the fraction
    going up is π_up within 4 standard errors and every particle is on one of the two modes."""
    m, belief = _bimodal_model(pi_up)
    K = belief.batch_size[-1]
    se = (pi_up * (1 - pi_up) / K) ** 0.5
    blank = torch.zeros(1, 32, 32, 3, dtype=torch.uint8)
    with torch.no_grad():
        filtered, _ = m.filter_step(belief, blank, generator=torch.Generator().manual_seed(0))
        generated, _ = m.generate(belief, 1, generator=torch.Generator().manual_seed(1))
    for files in (filtered[keys.FILES], generated[:, 0][keys.FILES]):
        assert not files[keys.VISIBLE].any() and (files[keys.ID][..., 0] == 1).all()
        vy = files[keys.VELOCITY][0, :, 0, 1]  # [K]
        assert ((vy.abs() - 0.2).abs() < 0.06).all()  # on a mode (std 0.01), none in between
        up = (vy > 0).double().mean().item()
        assert abs(up - pi_up) < 4 * se, (up, pi_up)


# ============================================================================ refit: maximum likelihood of the mixture
def _velocity_data(model, P=600, pi_up=0.25, speed=0.3, std=0.03, seed=0):
    """Transitions whose velocity is +speed (π = pi_up) or −speed in y, whatever the input."""
    g = torch.Generator().manual_seed(seed)
    files = model.init_belief([P], 1)[keys.FILES][:, 0, 0].clone()
    files[keys.ID] = torch.ones(P, dtype=torch.long)
    files[keys.VISIBLE] = torch.ones(P, dtype=torch.bool)
    files[keys.SCALE] = torch.full((P, 2), 0.15)
    up = torch.rand(P, generator=g) < pi_up
    v = torch.stack((std * torch.randn(P, generator=g), torch.where(up, speed, -speed) + std * torch.randn(P, generator=g)), -1)
    c = model.config
    z = torch.zeros(P, model.prior.obj_dim)
    z[:, 1:3] = torch.logit(torch.tensor((0.15 - c.min_scale) / (c.max_scale - c.min_scale)))
    z[:, 3:5] = v
    z[:, :3] += 0.1 * torch.randn(P, 3, generator=g)  # the other dims: some noise (a finite likelihood)
    z[:, 5:] += 0.1 * torch.randn(P, z.shape[1] - 5, generator=g)
    return TensorDict({"e": torch.zeros(P, model.prior.in_dim), "files": files, "z": z,
                       "visible_next": torch.ones(P, dtype=torch.bool)}, batch_size=[P]), up.double().mean().item()


def _fit(model, data, steps=500, lr=5e-3):
    opt = torch.optim.Adam(model.prior.parameters(), lr=lr)
    for _ in range(steps):
        loss = prior_nll(model, data)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return prior_nll(model, data).item()


def test_prior_nll_of_a_mixture_is_its_density():
    torch.manual_seed(0)
    m = SWBWorldModel(SWBConfig.tiny(prior_velocity_components=3))
    data, _ = _velocity_data(m, P=50)
    stats = m.belief_filter().dynamics.prior(data["e"], data["files"])
    want = -(file_log_prob(data["z"], stats)
             - torch.nn.functional.binary_cross_entropy_with_logits(stats.vis_logits, torch.ones(50), reduction="none"))
    torch.testing.assert_close(prior_nll(m, data), want.mean(), rtol=1e-6, atol=1e-5)


def test_refit_fits_a_bimodal_velocity_by_maximum_likelihood():
    """On velocities ±0.3 (π_up = 0.25, std 0.03) the 2-component prior fitted by Adam on
    :func:`prior_nll` has π within 0.05 of the data's, modes within 0.03 of ±0.3 and an NLL lower
    than the fitted single Gaussian's by more than 1 nat (≈ log(0.26 / 0.03) = 2.2 on the y axis,
    less what the other dims' fits differ by)."""
    torch.manual_seed(0)
    two = SWBWorldModel(SWBConfig.tiny(prior_velocity_components=2))
    data, frac_up = _velocity_data(two)
    nll_two = _fit(two, data)
    torch.manual_seed(0)
    one = SWBWorldModel(SWBConfig.tiny())
    nll_one = _fit(one, data)
    assert nll_two < nll_one - 1.0, (nll_two, nll_one)
    with torch.no_grad():
        s = two.belief_filter().dynamics.prior(data["e"][:1], data["files"][:1])
    pi = s.mix_logits.softmax(-1)[0]
    my = s.mix_loc[0, :, 1]
    up = int(my.argmax())
    assert abs(pi[up].item() - frac_up) < 0.05, (pi, frac_up)
    assert (my.sort().values - torch.tensor([-0.3, 0.3])).abs().max() < 0.03, my
