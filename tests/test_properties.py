"""Property-based tests (hypothesis) of the particle numerics (torchrl_swb/belief.py) and the
encoder's invariances (torchrl_swb/nn/encoder.py), over shapes, batch dims, K and N.

Deterministic for CI: every test runs ``derandomize=True`` (hypothesis derives its examples from
the test itself, no database, no random seed) and draws its tensors from a ``torch.Generator``
seeded by a drawn integer. Examples per test are sized so the file runs in well under 30 s.

Tolerances (float32 throughout):

- exact where the operation is an index (ancestors, gather, slot selection);
- normalised log-weights: |logsumexp| <= 1e-5 whatever the magnitude of log w (the maximum is
  subtracted first, so only O(1) numbers are rounded; ~2e-7 is typical for K <= 16);
- shift invariance: 1e-5 + 3e-7 * (max|log w| + |c|);
- ESS: within 1e-4 * K of [1, K] and of K for uniform weights;
- soft resampling: the closed form within 1e-5 + 1e-6 * |value|; its expected weight sum 1 within 1e-5;
- encoder batch vs per image: 1e-5 (a convolution may sum in another order for a batch).
"""
import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_swb.belief import (
    effective_sample_size,
    gather_particles,
    multinomial_ancestors,
    normalize_log_weights,
    soft_resample,
    systematic_ancestors,
)
from torchrl_swb.nn.encoder import GridCells, GridEncoder, select_top_m
from torchrl_swb.nn.renderer import GlimpseDecoder

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])

batch_dims = st.lists(st.integers(1, 3), min_size=0, max_size=2).map(tuple)
particles = st.integers(1, 8)
seeds = st.integers(0, 2**31 - 1)


@st.composite
def log_weights(draw, scale=60.0, dead=True):
    """``[*B, K]`` float32 log-weights in [-scale, scale]; some entries -inf (never a whole row)."""
    B, K, seed = draw(batch_dims), draw(particles), draw(seeds)
    g = torch.Generator().manual_seed(seed)
    lw = (torch.rand(B + (K,), generator=g) * 2 - 1) * draw(st.floats(1e-3, scale))
    if dead and K > 1 and draw(st.booleans()):
        mask = torch.rand(B + (K,), generator=g) < draw(st.floats(0.1, 0.9))
        keep = torch.randint(K, B + (1,), generator=g)
        mask.scatter_(-1, keep, False)  # one live particle per row
        lw = lw.masked_fill(mask, -math.inf)
    return lw


def _finite_max(lw: torch.Tensor) -> float:
    f = lw[torch.isfinite(lw)]
    return float(f.abs().max()) if f.numel() else 0.0


# ------------------------------------------------------------------------------ normalisation and ESS
@SETTINGS
@given(log_weights(scale=3e4), st.floats(-1e3, 1e3))
def test_normalised_log_weights_sum_to_one_and_ignore_a_shift(lw, c):
    n = normalize_log_weights(lw)
    assert n.shape == lw.shape
    m = _finite_max(lw)
    lse = torch.logsumexp(n.double(), -1)
    assert lse.abs().max() <= 1e-5
    assert torch.equal(torch.isneginf(n), torch.isneginf(lw))  # zero weights stay zero
    shifted = normalize_log_weights(lw + c)
    live = torch.isfinite(lw)
    assert torch.equal(torch.isneginf(shifted), ~live)
    assert (shifted[live] - n[live]).abs().max() <= 1e-5 + 3e-7 * (m + abs(c))


@SETTINGS
@given(log_weights(scale=1e3))
def test_ess_lies_in_1_k(lw):
    K = lw.shape[-1]
    e = effective_sample_size(lw)
    assert e.shape == lw.shape[:-1]
    assert (e >= 1 - 1e-4 * K).all() and (e <= K + 1e-4 * K).all()


@SETTINGS
@given(batch_dims, particles, st.floats(-1e4, 1e4))
def test_ess_of_uniform_weights_is_k_and_of_one_live_particle_is_1(B, K, c):
    assert torch.allclose(effective_sample_size(torch.full(B + (K,), c)), torch.tensor(float(K)), atol=1e-4 * K)
    one = torch.full(B + (K,), -math.inf)
    one[..., K - 1] = c
    assert torch.allclose(effective_sample_size(one), torch.tensor(1.0), atol=1e-6)


# ------------------------------------------------------------------------------ resampling
@SETTINGS
@given(log_weights(), seeds)
def test_ancestors_are_in_range_and_never_a_zero_weight(lw, seed):
    K = lw.shape[-1]
    for sampler in (multinomial_ancestors, systematic_ancestors):
        a = sampler(lw, torch.Generator().manual_seed(seed))
        assert a.shape == lw.shape and a.dtype == torch.long
        assert ((a >= 0) & (a < K)).all()
        w = normalize_log_weights(lw).exp()
        assert (w.gather(-1, a) > 0).all(), sampler.__name__  # a particle of weight 0 gets no offspring


@SETTINGS
@given(log_weights(), seeds)
def test_systematic_counts_are_within_1_of_k_w(lw, seed):
    K = lw.shape[-1]
    a = systematic_ancestors(lw, torch.Generator().manual_seed(seed))
    counts = torch.nn.functional.one_hot(a, K).sum(-2).double()  # [*B, K]
    expected = K * normalize_log_weights(lw.double()).exp()
    assert ((counts - expected).abs() <= 1 + 1e-4).all()
    assert (counts.sum(-1) == K).all()
    assert (a.diff(dim=-1) >= 0).all() if K > 1 else True  # sorted


def _closed_form(lw: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    """float64 (q, log w'_j) for every candidate ancestor j: w'_j = w̄_j / (α w̄_j + (1 − α)/K) / K."""
    K = lw.shape[-1]
    w = normalize_log_weights(lw.double()).exp()
    q = alpha * w + (1 - alpha) / K
    return q, (w / q / K).log()


@SETTINGS
@given(log_weights(), st.floats(0.05, 1.0), seeds)
def test_soft_resample_weights_are_the_closed_form_and_normalised_in_expectation(lw, alpha, seed):
    K = lw.shape[-1]
    q, closed = _closed_form(lw, alpha)
    # every ancestor once (a sampler that returns 0..K-1): the new weight of each candidate
    identity = lambda log_q, g: torch.arange(K).expand(log_q.shape).clone()  # noqa: E731
    anc, new = soft_resample(lw, alpha, sampler=identity)
    assert torch.equal(anc, torch.arange(K).expand(lw.shape))
    live = torch.isfinite(closed)
    assert torch.equal(torch.isfinite(new), live)
    assert ((new.double() - closed)[live].abs() <= 1e-5 + 1e-6 * closed[live].abs()).all()
    # E_q[sum_k w'_k] = K sum_j q_j w'_j = 1 (unbiased, not renormalised)
    expected_sum = K * (q * new.double().exp()).sum(-1)
    assert ((expected_sum - 1).abs() <= 1e-5).all()
    # with the real samplers: ancestors in range, weights the closed form at the ancestors,
    # equal to it up to normalisation, and -log K exactly for alpha = 1
    for sampler in ("multinomial", "systematic"):
        anc, new = soft_resample(lw, alpha, torch.Generator().manual_seed(seed), sampler=sampler)
        assert ((anc >= 0) & (anc < K)).all()
        at = closed.gather(-1, anc)
        live = torch.isfinite(at)  # with alpha < 1 a particle of weight 0 may be drawn: its new weight is 0
        assert torch.equal(torch.isfinite(new), live)
        assert ((new.double() - at)[live].abs() <= 1e-5 + 1e-6 * at[live].abs()).all()
        rows = live.any(-1)
        if rows.any():
            torch.testing.assert_close(normalize_log_weights(new[rows].double()), normalize_log_weights(at[rows]),
                                       atol=2e-5, rtol=0)
    _, plain = soft_resample(lw, 1.0, torch.Generator().manual_seed(seed))
    assert torch.equal(plain, torch.full_like(lw, -math.log(K)))


# ------------------------------------------------------------------------------ gather
@SETTINGS
@given(batch_dims, particles, st.integers(1, 8), st.integers(1, 4), seeds)
def test_gather_particles_indexes_every_leaf_of_a_nested_belief(B, K, K_out, N, seed):
    g = torch.Generator().manual_seed(seed)
    files = TensorDict({"id": torch.randint(0, 9, B + (K, N), generator=g),
                        "visible": torch.rand(B + (K, N), generator=g) < 0.5,
                        "position": torch.randn(B + (K, N, 2), generator=g)}, batch_size=B + (K, N))
    belief = TensorDict({"files": files, "log_weights": torch.randn(B + (K,), generator=g),
                         "next_id": torch.randint(1, 9, B + (K,), generator=g),
                         "background": torch.randn(B + (K, 3), generator=g)}, batch_size=B + (K,))
    anc = torch.randint(K, B + (K_out,), generator=g)
    out = gather_particles(belief, anc)
    assert tuple(out.batch_size) == B + (K_out,) and tuple(out["files"].batch_size) == B + (K_out, N)
    flat_anc = anc.reshape(-1, K_out)
    for key in belief.keys(include_nested=True, leaves_only=True):
        leaf, got = belief[key], out[key]
        src = leaf.reshape(-1, K, *leaf.shape[len(B) + 1:])
        want = torch.stack([src[b].index_select(0, flat_anc[b]) for b in range(src.shape[0])])
        assert torch.equal(got.reshape(want.shape), want), key
        assert got.dtype == leaf.dtype
    assert torch.equal(gather_particles(belief["background"], anc), out["background"])  # a plain tensor too


# ------------------------------------------------------------------------------ the encoder
ENC_S = 16
torch.manual_seed(0)
ENCODER = GridEncoder(image_size=ENC_S, grid_size=4, feature_dim=6, what_dim=4, channels=(4, 4),
                      decoder=GlimpseDecoder(what_dim=4, channels=(4, 4))).eval()


@settings(max_examples=15, deadline=None, derandomize=True, database=None)
@given(batch_dims, seeds)
def test_grid_encoder_on_a_batch_equals_it_per_image(B, seed):
    x = torch.rand(B + (3, ENC_S, ENC_S), generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        cells = ENCODER(x)
        flat = x.reshape(-1, 3, ENC_S, ENC_S)
        for b in range(flat.shape[0]):
            one = ENCODER(flat[b])  # an unbatched image [3, S, S]
            for name, got, want in zip(GridCells._fields, cells, one):
                got = got.reshape(-1, *got.shape[len(B):])[b]
                torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5, msg=name)


@st.composite
def grid_cells(draw):
    B, G, seed = draw(batch_dims), draw(st.integers(2, 4)), draw(seeds)
    C, g = G * G, torch.Generator().manual_seed(seed)
    keys = torch.stack([torch.randperm(C, generator=g) for _ in range(max(1, math.prod(B)))]).reshape(B + (C,))
    pres = keys.float() * 0.5 + torch.rand(B + (C,), generator=g) * 0.1  # distinct presences: no ties
    rnd = lambda d: torch.randn(B + (C, d), generator=g)  # noqa: E731
    cells = GridCells(pres, rnd(2).tanh(), rnd(2).sigmoid(), rnd(5), rnd(4), rnd(4).exp(), rnd(1), rnd(1).exp(),
                      rnd(3), rnd(3).exp())
    return cells, B, C, draw(st.integers(1, C)), draw(st.sampled_from([0.0, 0.3])), seed


def _permute(cells: GridCells, perm: torch.Tensor) -> GridCells:
    """Cells reordered: new cell i is old cell perm[i] (the same permutation for every batch entry)."""
    return GridCells(*(t.index_select(-1 if t.dim() == len(cells.pres_logits.shape) else -2, perm) for t in cells))


@SETTINGS
@given(grid_cells())
def test_slot_selection_is_permutation_consistent_sorted_and_batch_consistent(drawn):
    cells, B, C, M, radius, seed = drawn
    slots = select_top_m(cells, M, nms_radius=radius)
    assert slots.u.shape[-2] == M + 1 and (slots.u[..., 0, :] == 0).all() and (slots.cell_index[..., 0] == -1).all()
    perm = torch.randperm(C, generator=torch.Generator().manual_seed(seed + 1))
    moved = select_top_m(_permute(cells, perm), M, nms_radius=radius)
    for name in ("u", "box", "presence"):  # the same slots, in the same order
        assert torch.equal(getattr(moved, name), getattr(slots, name)), name
    assert torch.equal(perm[moved.cell_index[..., 1:]], slots.cell_index[..., 1:])  # the same cells
    if radius == 0:  # the paper's SelectTopM: the M highest presences, in descending order
        p = slots.presence[..., 1:]
        assert (p.diff(dim=-1) <= 0).all() if M > 1 else True
        chosen = torch.zeros(B + (C,), dtype=torch.bool).scatter(-1, slots.cell_index[..., 1:], True)
        rest = cells.pres_logits.masked_fill(chosen, -math.inf).amax(-1)
        assert (rest <= cells.pres_logits.gather(-1, slots.cell_index[..., 1:]).amin(-1)).all()
    flat = GridCells(*(t.reshape(-1, *t.shape[len(B):]) for t in cells))
    for b in range(flat.pres_logits.shape[0]):  # a batch entry's slots are its own
        one = select_top_m(GridCells(*(t[b] for t in flat)), M, nms_radius=radius)
        assert torch.equal(one.u, slots.u.reshape(-1, *slots.u.shape[len(B):])[b])


# ------------------------------------------------------------------------------ pixel-likelihood scale
def test_normalised_log_weights_within_1e_6_at_pixel_likelihood_scale():
    """The shipped models' log-weights before normalisation are ~2e4 nats (64 x 64 x 3 pixels at
    sigma 0.05); after normalisation |logsumexp| must stay far inside benchmarks/soak.py's 1e-4
    bound. Subtracting logsumexp of the raw values (no max shift) leaves ~1e-3 here."""
    g = torch.Generator().manual_seed(0)
    lw = 22000 + 30 * torch.randn(10000, 4, generator=g)
    assert torch.logsumexp(normalize_log_weights(lw).double(), -1).abs().max() <= 1e-6
    naive = lw - torch.logsumexp(lw, -1, keepdim=True)  # the old formula, to show the test can fail
    assert torch.logsumexp(naive.double(), -1).abs().max() > 1e-4


def test_normalisation_gradient_is_softmax_jacobian():
    """d/dlw_j sum_k c_k * (lw_k - logsumexp(lw)) = c_j - w_j * sum_k c_k (closed form)."""
    lw = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    c = torch.randn(3, 5, dtype=torch.float64)
    (normalize_log_weights(lw) * c).sum().backward()
    w = torch.softmax(lw.detach(), -1)
    assert torch.allclose(lw.grad, c - w * c.sum(-1, keepdim=True), atol=1e-12)
