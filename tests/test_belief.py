"""Particle-weight numerics: closed forms, resampler histograms, soft-resampling unbiasedness.

Statistical checks draw many independent resamplings at once (a batch dim), with fixed seeds
and stated tolerances (chi-square p > 1e-3, or 4 standard errors).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import chisquare
from tensordict import TensorDict

from torchrl_swb import keys
from torchrl_swb.belief import (
    effective_sample_size,
    elbo_term,
    gather_particles,
    log_mean_exp,
    multinomial_ancestors,
    normalize_log_weights,
    soft_resample,
    systematic_ancestors,
)

WEIGHTS = torch.tensor([0.05, 0.0, 0.1, 0.2, 0.3, 0.35], dtype=torch.float64)  # one zero weight
K = WEIGHTS.numel()
RESAMPLERS = {"multinomial": multinomial_ancestors, "systematic": systematic_ancestors}


def counts_per_draw(ancestors, k):
    """[D, K] ancestor indices -> [D, k] offspring counts, no loop."""
    return torch.nn.functional.one_hot(ancestors, k).sum(-2)


# ----------------------------------------------------------------------------- closed forms ---
def test_normalize_closed_form_and_shift_invariance():
    lw = torch.log(torch.tensor([[1.0, 3.0], [2.0, 2.0]], dtype=torch.float64))
    expected = torch.tensor([[0.25, 0.75], [0.5, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(normalize_log_weights(lw).exp(), expected)
    torch.testing.assert_close(normalize_log_weights(lw + 1e4).exp(), expected)  # no overflow
    torch.testing.assert_close(normalize_log_weights(lw - 1e4).exp(), expected)  # no underflow
    zero = normalize_log_weights(torch.tensor([0.0, -float("inf")]))
    assert zero[1] == -float("inf") and zero[0] == 0.0


def test_log_mean_exp_and_elbo_term_closed_forms():
    x = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    expected = math.log((math.e + math.e**2 + math.e**3) / 3)
    assert log_mean_exp(x).item() == pytest.approx(expected, rel=1e-12)
    assert log_mean_exp(x + 800.0).item() == pytest.approx(expected + 800.0, rel=1e-12)
    two_d = torch.stack([x, x + 1.0])  # [2, 3]
    torch.testing.assert_close(log_mean_exp(two_d, dim=0), x + math.log((1 + math.e) / 2))
    # elbo term: log Σ_k w̄_k exp(Δ_k)
    w = torch.tensor([0.2, 0.8], dtype=torch.float64)
    inc = torch.tensor([math.log(3.0), math.log(0.5)], dtype=torch.float64)
    assert elbo_term(w.log(), inc).item() == pytest.approx(math.log(0.2 * 3 + 0.8 * 0.5))
    with pytest.raises(ValueError, match="same shape"):
        elbo_term(w.log(), inc[:1])


def test_ess_limits_and_closed_form():
    assert effective_sample_size(torch.zeros(7)).item() == pytest.approx(7.0)
    assert effective_sample_size(torch.full((7,), -123.4)).item() == pytest.approx(7.0)
    one_hot = torch.full((7,), -float("inf"))
    one_hot[3] = 5.0
    assert effective_sample_size(one_hot).item() == pytest.approx(1.0)
    w = torch.tensor([0.1, 0.2, 0.7], dtype=torch.float64)
    expected = 1.0 / (w**2).sum()
    assert effective_sample_size(w.log() + 50.0).item() == pytest.approx(expected.item())
    batched = effective_sample_size(torch.stack([torch.zeros(7), one_hot]))
    torch.testing.assert_close(batched, torch.tensor([7.0, 1.0]))


def test_every_weight_neg_inf_raises_naming_entries():
    lw = torch.zeros(4, 3)
    lw[1] = -float("inf")
    lw[3] = -float("inf")
    for fn in (normalize_log_weights, effective_sample_size, multinomial_ancestors, systematic_ancestors):
        with pytest.raises(ValueError, match=r"every particle weight is -inf.*\[1, 3\] of 4"):
            fn(lw)
    with pytest.raises(ValueError, match=r"-inf.*\[1, 3\] of 4"):
        soft_resample(lw, 0.6)
    grid = torch.zeros(2, 3, 5)
    grid[1, 2] = -float("inf")
    with pytest.raises(ValueError, match=r"\(1, 2\)"):
        normalize_log_weights(grid)
    with pytest.raises(ValueError, match="unbatched"):
        normalize_log_weights(torch.full((3,), -float("inf")))
    with pytest.raises(ValueError, match="NaN"):
        normalize_log_weights(torch.tensor([0.0, float("nan")]))


# ------------------------------------------------------------------------------ resamplers ---
@pytest.mark.parametrize("name", ["multinomial", "systematic"])
def test_resampler_histogram_matches_weights(name):
    draws = 20000
    gen = torch.Generator().manual_seed(0)
    lw = (WEIGHTS.log() + 2.0).expand(draws, K)  # unnormalised on purpose
    ancestors = RESAMPLERS[name](lw, gen)  # [D, K]
    assert ancestors.shape == (draws, K) and ancestors.dtype == torch.int64
    counts = counts_per_draw(ancestors, K).sum(0).numpy()  # [K]
    assert counts[1] == 0  # a zero weight is never chosen
    positive = WEIGHTS.numpy() > 0
    expected = draws * K * WEIGHTS.numpy()
    p_value = chisquare(counts[positive], expected[positive]).pvalue
    assert p_value > 1e-3, (counts, expected, p_value)


def test_systematic_counts_within_floor_and_ceil():
    gen = torch.Generator().manual_seed(1)
    w = torch.distributions.Dirichlet(torch.ones(9, dtype=torch.float64)).sample((500,))  # [D, 9]
    counts = counts_per_draw(systematic_ancestors(w.log(), gen), 9)
    kw = 9 * w
    assert torch.all(counts >= torch.floor(kw) - 1e-9) and torch.all(counts <= torch.ceil(kw) + 1e-9)
    assert torch.all(counts.sum(-1) == 9)


@pytest.mark.parametrize("name", ["multinomial", "systematic"])
def test_resamplers_use_the_generator(name):
    lw = torch.randn(10, 8, generator=torch.Generator().manual_seed(0))
    first = RESAMPLERS[name](lw, torch.Generator().manual_seed(5))
    again = RESAMPLERS[name](lw, torch.Generator().manual_seed(5))
    other = RESAMPLERS[name](lw, torch.Generator().manual_seed(6))
    assert torch.equal(first, again) and not torch.equal(first, other)


# ------------------------------------------------------------------------- soft resampling ---
@pytest.mark.parametrize("sampler", ["multinomial", "systematic"])
@pytest.mark.parametrize("alpha", [0.2, 0.6, 1.0])
def test_soft_resampling_keeps_weighted_mean_unbiased(alpha, sampler):
    # E[Σ_k w'_k f(s_pa(k))] = Σ_k w̄_k f(s_k) and E[Σ_k w'_k] = 1; 20000 draws, 4 standard errors.
    draws = 20000
    f = torch.tensor([3.0, -2.0, 1.5, 0.5, -1.0, 4.0], dtype=torch.float64)  # f(s_k)
    lw = WEIGHTS.log().expand(draws, K)
    ancestors, new_lw = soft_resample(lw, alpha, torch.Generator().manual_seed(2), sampler=sampler)
    new_w = new_lw.exp()  # [D, K]
    estimate = (new_w * f[ancestors]).sum(-1)  # [D]
    total = new_w.sum(-1)  # [D]
    exact = (WEIGHTS * f).sum().item()
    for values, target in ((estimate, exact), (total, 1.0)):
        mean, se = values.mean().item(), values.std().item() / math.sqrt(draws)
        assert abs(mean - target) < 4 * se + 1e-12, (alpha, sampler, mean, target, se)
    if alpha < 1.0:  # zero-weight particles can be drawn (q > 0) but carry weight 0
        assert torch.all(new_w[ancestors == 1] == 0)
    # ancestors follow q = α w̄ + (1 − α)/K
    q = alpha * WEIGHTS + (1 - alpha) / K
    counts = counts_per_draw(ancestors, K).sum(0).numpy()
    keep = q.numpy() > 0
    assert chisquare(counts[keep], (draws * K * q.numpy())[keep]).pvalue > 1e-3


def test_soft_resampling_alpha_one_gives_uniform_weights():
    lw = torch.randn(5, 8, dtype=torch.float64)
    ancestors, new_lw = soft_resample(lw, 1.0, torch.Generator().manual_seed(0))
    torch.testing.assert_close(new_lw, torch.full((5, 8), -math.log(8), dtype=torch.float64))
    assert ancestors.shape == (5, 8)


def test_soft_resampling_weight_formula():
    # w' = w̄_pa / (α w̄_pa + (1 − α)/K) / K for the drawn ancestors, exactly.
    lw = torch.randn(3, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    alpha = 0.6
    ancestors, new_lw = soft_resample(lw, alpha, torch.Generator().manual_seed(3))
    w_pa = torch.softmax(lw, -1).gather(-1, ancestors)
    torch.testing.assert_close(new_lw.exp(), w_pa / (alpha * w_pa + (1 - alpha) / 5) / 5)


@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, float("nan"), True, "0.6"])
def test_soft_resampling_rejects_bad_alpha(alpha):
    with pytest.raises(ValueError, match="alpha"):
        soft_resample(torch.zeros(4), alpha)


def test_soft_resampling_gradients():
    # α < 1: new log-weights depend on the old ones; α = 1: constant, the gradient stops there.
    lw = torch.tensor([0.1, -0.3, 0.7, 0.2], dtype=torch.float64, requires_grad=True)
    f = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    _, soft = soft_resample(lw, 0.6, torch.Generator().manual_seed(0))
    (grad,) = torch.autograd.grad((soft.exp() * f).sum(), lw)
    assert grad.abs().sum() > 0
    _, hard = soft_resample(lw, 1.0, torch.Generator().manual_seed(0))
    assert not hard.requires_grad


# ------------------------------------------------------------------------------------ gather ---
def make_belief(batch, k, n):
    """A belief whose entries encode (b, k) and (b, k, n), to check what travels together."""
    b = int(np.prod(batch)) if batch else 1
    kk = torch.arange(k).expand(*batch, k)
    file_code = 100 * torch.arange(b * k).reshape(*batch, k, 1) + torch.arange(n)  # [*B, K, N]
    files = TensorDict(
        {
            keys.ID: file_code,
            keys.POSITION: file_code.unsqueeze(-1).double().expand(*batch, k, n, 2).clone(),
            keys.VISIBLE: (file_code % 2 == 0),
        },
        [*batch, k, n],
    )
    return TensorDict(
        {
            keys.FILES: files,
            keys.LOG_WEIGHTS: kk.double(),
            keys.BACKGROUND: kk.unsqueeze(-1).double().expand(*batch, k, 3).clone(),
        },
        [*batch, k],
    )


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_gather_keeps_particle_and_file_pairs_together(batch):
    k, n = 5, 4
    belief = make_belief(batch, k, n)
    gen = torch.Generator().manual_seed(0)
    ancestors = torch.randint(0, k, (*batch, k), generator=gen)
    out = gather_particles(belief, ancestors)
    assert out.batch_size == torch.Size((*batch, k)) and out[keys.FILES].batch_size == (*batch, k, n)
    # reference by flattening the batch, one sample at a time (test only)
    flat_in = belief.reshape(-1, k)
    flat_anc = ancestors.reshape(-1, k)
    ref = torch.stack([flat_in[i][flat_anc[i]] for i in range(flat_anc.shape[0])]).reshape(*batch, k)
    assert (out == ref).all()
    torch.testing.assert_close(out[keys.LOG_WEIGHTS], ancestors.double())
    torch.testing.assert_close(out[keys.BACKGROUND][..., 0], ancestors.double())
    ids = out[keys.FILES, keys.ID]
    assert torch.equal(ids % 100, torch.arange(n).expand_as(ids))  # file n stays file n
    assert torch.equal(out[keys.FILES, keys.POSITION][..., 1], ids.double())
    assert torch.equal(out[keys.FILES, keys.VISIBLE], ids % 2 == 0)


def test_gather_tensor_and_gradient():
    x = torch.randn(2, 3, 4, requires_grad=True)  # [B, K, D]
    ancestors = torch.tensor([[2, 2, 0], [1, 1, 1]])
    out = gather_particles(x, ancestors)
    torch.testing.assert_close(out[0, 1], x[0, 2])
    (grad,) = torch.autograd.grad(out.sum(), x)
    # gradient lands on the chosen ancestors, counted by their number of offspring
    torch.testing.assert_close(grad[..., 0], torch.tensor([[1.0, 0.0, 2.0], [0.0, 3.0, 0.0]]))


def test_gather_rejects_bad_ancestors():
    belief = make_belief((3,), 5, 2)
    with pytest.raises(ValueError, match="do not fit"):
        gather_particles(belief, torch.zeros(4, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="int64"):
        gather_particles(belief, torch.zeros(3, 5))


def test_keep_hidden_lineage_keeps_a_files_own_state_only_where_it_is_hidden_in_both():
    """File n of particle k comes from its own particle exactly where it is hidden (active, not
    visible) there and in the ancestor with the same id; everywhere else from the ancestor."""
    from torchrl_swb.belief import gather_particles, keep_hidden_lineage

    g = torch.Generator().manual_seed(0)
    K, N = 4, 3
    own = TensorDict({keys.ID: torch.tensor([[1, 2, 0], [1, 2, 3], [1, 5, 0], [1, 2, 0]]),
                      keys.VISIBLE: torch.tensor([[True, False, False], [False, False, False],
                                                  [True, False, False], [True, True, False]]),
                      keys.POSITION: torch.randn(K, N, 2, generator=g),
                      keys.HIDDEN: torch.randn(K, N, 5, generator=g)}, [K, N])
    res = gather_particles(own, torch.tensor([0, 0, 0, 0]))  # every particle descends from particle 0
    out = keep_hidden_lineage(own, res)
    hidden = (own[keys.ID] > 0) & ~own[keys.VISIBLE]
    expect = hidden & hidden[0] & (own[keys.ID] == own[keys.ID][0])  # file 1 of particles 0, 1 only
    assert expect.tolist() == [[False, True, False], [False, True, False], [False, False, False], [False, False, False]]
    for key in (keys.POSITION, keys.HIDDEN):
        want = torch.where(expect.unsqueeze(-1), own[key], res[key])
        assert torch.equal(out[key], want)
    assert torch.equal(out[keys.ID], res[keys.ID]) and torch.equal(out[keys.VISIBLE], res[keys.VISIBLE])
    with pytest.raises(ValueError, match="K' = K"):
        keep_hidden_lineage(own, res[:2])
