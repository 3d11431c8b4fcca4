"""The SMC core against the exact Kalman filter on a 1-D linear-Gaussian state-space model.

Model (bootstrap proposal, so the increment is the observation log-density)::

    x_0 ~ N(0, p0),   x_t = a x_{t-1} + N(0, q),   y_t = c x_t + N(0, r),   t = 1..T

Every statistical check uses fixed seeds, batches its independent runs as a batch dim, and
states its tolerance (standard errors of the run-to-run spread).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal, norm
from tensordict import TensorDict

from torchrl_swb.smc import SMCModel, smc_filter, smc_step

A, Q, C, R, P0 = 0.9, 0.5, 1.0, 0.4, 1.0
DTYPE = torch.float64


class LinearGaussian:
    """Bootstrap particle model of the 1-D LG-SSM; state is a tensor ``[*B, K]``.

    ``a`` and ``log_r`` may be tensors requiring grad: the proposal is reparameterised
    (``x_t = a x_{t-1} + sqrt(q) ε``) so the ELBO is differentiable in both.
    """

    def __init__(self, a=A, q=Q, c=C, log_r=math.log(R), p0=P0, generator=None, as_tensordict=False):
        self.a, self.q, self.c, self.log_r, self.p0 = a, q, c, log_r, p0
        self.generator = generator
        self.as_tensordict = as_tensordict

    def _noise(self, shape):
        return torch.randn(shape, generator=self.generator, dtype=DTYPE)

    def init(self, batch_shape, num_particles):
        x = math.sqrt(self.p0) * self._noise((*batch_shape, num_particles))
        if self.as_tensordict:
            return TensorDict({"x": x}, [*batch_shape, num_particles])
        return x

    def propose(self, state, y, t):
        x = state["x"] if self.as_tensordict else state
        x_new = self.a * x + math.sqrt(self.q) * self._noise(x.shape)  # [*B, K]
        y = y["y"] if self.as_tensordict else y  # [*B]
        log_r = torch.as_tensor(self.log_r, dtype=DTYPE)
        inc = -0.5 * (y.unsqueeze(-1) - self.c * x_new) ** 2 / log_r.exp() - 0.5 * (
            math.log(2 * math.pi) + log_r
        )
        if self.as_tensordict:
            return TensorDict({"x": x_new}, x_new.shape), inc
        return x_new, inc


def kalman(y, a=A, q=Q, c=C, r=R, p0=P0):
    """Exact log p(y_1:T) and filtering means / variances of the LG-SSM."""
    m, p, log_lik, means, variances = 0.0, p0, 0.0, [], []
    for y_t in y:
        m_pred, p_pred = a * m, a * a * p + q
        s = c * c * p_pred + r
        log_lik += norm.logpdf(y_t, c * m_pred, math.sqrt(s))
        gain = p_pred * c / s
        m, p = m_pred + gain * (y_t - c * m_pred), (1 - gain * c) * p_pred
        means.append(m)
        variances.append(p)
    return log_lik, np.array(means), np.array(variances)


def simulate(num_steps, seed):
    rng = np.random.default_rng(seed)
    x, ys = rng.normal() * math.sqrt(P0), []
    for _ in range(num_steps):
        x = A * x + math.sqrt(Q) * rng.normal()
        ys.append(C * x + math.sqrt(R) * rng.normal())
    return np.array(ys)


def run(y, num_runs, num_particles, seed=0, **kwargs):
    """``num_runs`` independent filters on the same sequence, as one batch."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.tensor(y, dtype=DTYPE).expand(num_runs, -1)  # [R, T]
    return smc_filter(
        LinearGaussian(generator=gen), obs, num_particles, batch_shape=[num_runs], generator=gen, **kwargs
    )


def test_kalman_matches_direct_multivariate_normal():
    # y = C x + v with x_{1:T} = L z, z = (x_0, w_1..w_T): a single Gaussian over the sequence.
    T = 6
    y = simulate(T, seed=3)
    L = np.zeros((T, T + 1))
    for t in range(T):
        L[t, 0] = A ** (t + 1)
        for s in range(1, t + 2):
            L[t, s] = A ** (t + 1 - s)
    cov_x = L @ np.diag([P0] + [Q] * T) @ L.T
    exact = multivariate_normal(mean=np.zeros(T), cov=C * C * cov_x + R * np.eye(T)).logpdf(y)
    assert kalman(y)[0] == pytest.approx(exact, abs=1e-10)


def test_model_satisfies_protocol():
    assert isinstance(LinearGaussian(), SMCModel)


@pytest.mark.parametrize("resample", ["multinomial", "systematic"])
def test_log_marginal_converges_to_kalman(resample):
    # 200 runs per K; the error should shrink like 1/sqrt(K) (x4 particles -> about /2).
    y = simulate(20, seed=0)
    exact = kalman(y)[0]
    mae = {}
    for k in (4, 16, 64, 256, 1024):
        err = run(y, 200, k, seed=k, resample=resample).log_marginal_likelihood - exact
        mae[k] = err.abs().mean().item()
    values = list(mae.values())
    assert all(b < a for a, b in zip(values, values[1:])), mae
    assert mae[1024] < 0.15, mae  # measured ~0.09-0.10
    assert 0.15 < mae[1024] / mae[64] < 0.45, mae  # 1/sqrt(16) = 0.25


@pytest.mark.parametrize(
    "resample, alpha, ess_threshold",
    [
        ("multinomial", 1.0, None),
        ("systematic", 1.0, None),
        ("multinomial", 0.6, None),
        ("systematic", 0.6, None),
        ("multinomial", 0.6, 0.5),
    ],
)
def test_likelihood_estimate_is_unbiased(resample, alpha, ess_threshold):
    # E[p̂ / p] = 1 for any proper resampling, soft ones included; 20000 runs, 4 standard errors.
    y = simulate(10, seed=1)
    exact = kalman(y)[0]
    num_runs = 20000
    out = run(y, num_runs, 32, seed=11, resample=resample, alpha=alpha, ess_threshold=ess_threshold)
    ratio = (out.log_marginal_likelihood - exact).exp()
    mean, se = ratio.mean().item(), ratio.std().item() / math.sqrt(num_runs)
    assert se < 0.03, se  # the test has power (measured ~0.012-0.014)
    assert abs(mean - 1.0) < 4 * se, (mean, se)
    # ... while log p̂ is biased low (Jensen): the ELBO is a lower bound.
    assert out.log_marginal_likelihood.mean().item() < exact


@pytest.mark.parametrize("alpha", [1.0, 0.6])
def test_filtering_means_match_kalman(alpha):
    # Weighted particle mean / variance at every step vs Kalman, 64 runs, 4 standard errors.
    y = simulate(20, seed=2)
    _, k_mean, k_var = kalman(y)
    num_runs = 64
    out = run(y, num_runs, 512, seed=5, alpha=alpha, return_history=True)
    w = out.log_weights_history.exp()  # [R, T, K]
    x = out.state_history  # [R, T, K]
    mean = (w * x).sum(-1)  # [R, T]
    var = (w * (x - mean.unsqueeze(-1)) ** 2).sum(-1)  # [R, T]
    for est, exact in ((mean, k_mean), (var, k_var)):
        avg = est.mean(0).numpy()
        se = est.std(0).numpy() / math.sqrt(num_runs)
        assert np.all(np.abs(avg - exact) < 4 * se + 1e-12), np.abs(avg - exact) / se
    # and each single run is close: the run-to-run spread of the mean is a small fraction of the
    # posterior standard deviation (measured: 0.04 typical, 0.17 at the least expected y_t).
    assert np.all(mean.std(0).numpy() < 0.25 * np.sqrt(k_var))


@pytest.mark.parametrize("resample", ["multinomial", "systematic"])
@pytest.mark.parametrize("alpha", [1.0, 0.6])
def test_elbo_gradient_matches_finite_difference(resample, alpha):
    # Common random numbers: same seeds for the proposal noise and the resampler on both sides.
    y = torch.tensor(simulate(6, seed=4), dtype=DTYPE).expand(4, -1)

    def elbo(a, log_r):
        gen = torch.Generator().manual_seed(123)
        model = LinearGaussian(a=a, log_r=log_r, generator=gen)
        out = smc_filter(model, y, 8, batch_shape=[4], alpha=alpha, resample=resample, generator=gen)
        return out.elbo.sum()

    a = torch.tensor(A, dtype=DTYPE, requires_grad=True)
    log_r = torch.tensor(math.log(R), dtype=DTYPE, requires_grad=True)
    grad_a, grad_r = torch.autograd.grad(elbo(a, log_r), (a, log_r))
    h = 1e-6
    with torch.no_grad():
        fd_a = (elbo(a + h, log_r) - elbo(a - h, log_r)) / (2 * h)
        fd_r = (elbo(a, log_r + h) - elbo(a, log_r - h)) / (2 * h)
    assert grad_a.abs() > 1e-3 and grad_r.abs() > 1e-3  # a real signal, not 0 == 0
    torch.testing.assert_close(grad_a, fd_a, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(grad_r, fd_r, rtol=1e-5, atol=1e-7)


def test_tensordict_state_and_observations_give_the_same_filter():
    # The same seeds through a TensorDict state / TensorDict observations [B, T]: identical numbers.
    y = torch.tensor(simulate(8, seed=6), dtype=DTYPE).expand(3, -1)
    outs = []
    for as_td in (False, True):
        gen = torch.Generator().manual_seed(7)
        obs = TensorDict({"y": y}, [3, 8]) if as_td else y
        model = LinearGaussian(generator=gen, as_tensordict=as_td)
        outs.append(
            smc_filter(model, obs, 16, batch_shape=None if as_td else [3], alpha=0.6, generator=gen)
        )
    plain, nested = outs
    torch.testing.assert_close(plain.elbo_terms, nested.elbo_terms, rtol=0, atol=0)
    torch.testing.assert_close(plain.state, nested.state["x"], rtol=0, atol=0)
    assert plain.elbo_terms.shape == (3, 8) and plain.ess.shape == (3, 8)
    torch.testing.assert_close(plain.elbo, plain.elbo_terms.mean(-1))
    torch.testing.assert_close(plain.log_marginal_likelihood, plain.elbo_terms.sum(-1))


def test_ess_threshold_resamples_only_low_ess_entries():
    y = simulate(15, seed=8)
    out = run(y, 50, 16, seed=9, ess_threshold=0.5)
    assert not out.resampled[:, 0].any()
    expected = out.ess[:, :-1] < 0.5 * 16  # decided on the ESS left by the previous step
    assert torch.equal(out.resampled[:, 1:], expected)
    assert expected.any() and (~expected).any()  # both cases occur
    every = run(y, 50, 16, seed=9)
    assert every.resampled[:, 1:].all()


def test_no_resampling_is_importance_sampling():
    # resample=None: log p̂ = log mean_k Π_t p(y_t | x_t^k) over independent trajectories.
    y = simulate(5, seed=10)
    gen = torch.Generator().manual_seed(0)
    model = LinearGaussian(generator=gen)
    obs = torch.tensor(y, dtype=DTYPE).expand(2, -1)
    out = smc_filter(model, obs, 6, batch_shape=[2], resample=None, return_history=True)
    x = out.state_history  # [2, T, K]
    log_lik = (-0.5 * (obs.unsqueeze(-1) - C * x) ** 2 / R - 0.5 * math.log(2 * math.pi * R)).sum(1)
    expected = torch.logsumexp(log_lik, -1) - math.log(6)
    torch.testing.assert_close(out.log_marginal_likelihood, expected)


def test_collapsed_particle_set_names_step_and_entry():
    class Dies:
        def init(self, batch_shape, k):
            return torch.zeros(*batch_shape, k)

        def propose(self, s, x, t):
            inc = torch.zeros_like(s)
            if t == 2:
                inc[1] = -float("inf")
            return s, inc

    with pytest.raises(ValueError, match=r"t=2.*-inf.*batch entries \[1\]"):
        smc_filter(Dies(), torch.zeros(3, 4), 5, batch_shape=[3])


def test_bad_arguments_are_refused():
    model = LinearGaussian()
    y = torch.zeros(2, 3, dtype=DTYPE)
    with pytest.raises(ValueError, match="batch_shape is required"):
        smc_filter(model, y, 4)
    with pytest.raises(ValueError, match="alpha"):
        smc_filter(model, y, 4, batch_shape=[2], alpha=0.0)
    with pytest.raises(ValueError, match="num_particles"):
        smc_filter(model, y, 0, batch_shape=[2])
    with pytest.raises(ValueError, match="unknown resampler"):
        smc_filter(model, y, 4, batch_shape=[2], resample="stratified-ish")
    with pytest.raises(ValueError, match="leading dims"):
        smc_filter(model, y, 4, batch_shape=[5])
    with pytest.raises(ValueError, match="ess_threshold"):
        smc_step(model, torch.zeros(2, 4), torch.zeros(2, 4), y[:, 0], 1, ess_threshold=2.0)
    with pytest.raises(TypeError, match="init"):
        smc_filter(object(), y, 4, batch_shape=[2])

    class WrongShape(LinearGaussian):
        def propose(self, state, y, t):
            x, inc = super().propose(state, y, t)
            return x, inc.sum(-1)

    with pytest.raises(ValueError, match="increments of shape"):
        smc_filter(WrongShape(), y, 4, batch_shape=[2])


def test_aux_outputs_are_handed_back_per_step():
    class WithAux(LinearGaussian):
        def propose(self, state, y, t):
            x, inc = super().propose(state, y, t)
            return x, inc, {"t": t, "mean_x": x.mean(-1)}

    y = torch.tensor(simulate(4, seed=12), dtype=DTYPE).expand(2, -1)
    out = smc_filter(WithAux(generator=torch.Generator().manual_seed(0)), y, 8, batch_shape=[2])
    assert [a["t"] for a in out.aux] == [0, 1, 2, 3]
    assert out.aux[0]["mean_x"].shape == (2,)
    plain = smc_filter(LinearGaussian(), y, 8, batch_shape=[2])
    assert plain.aux is None
