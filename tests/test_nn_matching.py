"""File-slot matching (paper Algorithm 1, uniform match prior of the weight update)."""
from __future__ import annotations

import math

import pytest
import torch

from torchrl_swb.nn.matching import FileSlotMatcher, gather_slots, match_log_prob, sample_match

B, K, N, M, DF, DU = 2, 3, 4, 5, 7, 6


def _inputs(seed=0):
    gen = torch.Generator().manual_seed(seed)
    files = torch.randn(B, K, N, DF, generator=gen)
    slots = torch.randn(B, M + 1, DU, generator=gen)
    slots[:, 0] = 0  # null slot
    return files, slots


@pytest.fixture(params=[True, False], ids=["interaction", "no-interaction"])
def matcher(request):
    torch.manual_seed(0)
    return FileSlotMatcher(DF, DU, hidden_dim=16, interaction_dim=8, interaction=request.param)


def test_log_q_is_normalised_and_prior_uniform(matcher):
    files, slots = _inputs()
    logits = matcher(files, slots)
    assert logits.shape == (B, K, N, M + 1)
    log_q_all = torch.log_softmax(logits, -1)
    torch.testing.assert_close(log_q_all.logsumexp(-1), torch.zeros(B, K, N), atol=1e-6, rtol=0)
    s = matcher.sample(logits, generator=torch.Generator().manual_seed(0))
    assert s.index.dtype == torch.long and s.index.shape == (B, K, N)
    assert ((s.index >= 0) & (s.index <= M)).all()
    torch.testing.assert_close(s.log_q, log_q_all.gather(-1, s.index[..., None]).squeeze(-1))
    torch.testing.assert_close(s.log_p, torch.full((B, K, N), -math.log(M + 1)))


def test_sampling_frequencies_follow_softmax():
    logits = torch.tensor([2.0, 0.0, -1.0, 1.0]).expand(20000, 4)
    s = sample_match(logits, torch.Generator().manual_seed(0))
    freq = torch.bincount(s.index, minlength=4).float() / 20000
    probs = torch.softmax(logits[0], -1)
    # 4 sigma of a binomial proportion with n = 20000
    assert (freq - probs).abs().max() < 4 * math.sqrt(0.25 / 20000)


def test_slot_mask_removes_slots_and_renormalises_prior(matcher):
    files, slots = _inputs()
    mask = torch.ones(B, M + 1, dtype=torch.bool)
    mask[0, 3:] = False  # image 0 has only 2 real slots (padding)
    logits = matcher(files, slots, slot_mask=mask)
    s = sample_match(logits, torch.Generator().manual_seed(1))
    assert (s.index[0] < 3).all()
    torch.testing.assert_close(s.log_p[0], torch.full((K, N), -math.log(3)))
    torch.testing.assert_close(s.log_p[1], torch.full((K, N), -math.log(M + 1)))
    torch.testing.assert_close(torch.log_softmax(logits, -1).logsumexp(-1), torch.zeros(B, K, N), atol=1e-6, rtol=0)
    mask[1, 0] = False
    with pytest.raises(ValueError, match="null slot"):
        matcher(files, slots, slot_mask=mask)


def test_interaction_switch_controls_dependence_on_other_files():
    files, slots = _inputs()
    perturbed = files.clone()
    perturbed[:, :, 2] += 3.0  # change file n' = 2 only
    for interaction in (False, True):
        torch.manual_seed(0)
        matcher = FileSlotMatcher(DF, DU, hidden_dim=16, interaction_dim=8, interaction=interaction)
        a, b = matcher(files, slots), matcher(perturbed, slots)
        others = [0, 1, 3]
        diff = (a[:, :, others] - b[:, :, others]).abs().max()
        if interaction:
            assert diff > 1e-3
        else:
            assert diff == 0
        assert (a[:, :, 2] - b[:, :, 2]).abs().max() > 1e-3


def test_particles_do_not_interact(matcher):
    files, slots = _inputs()
    perturbed = files.clone()
    perturbed[:, 1] += 3.0  # change particle k = 1 only
    a, b = matcher(files, slots), matcher(perturbed, slots)
    assert (a[:, [0, 2]] - b[:, [0, 2]]).abs().max() == 0


def test_permutation_equivariance_over_files_and_slots(matcher):
    files, slots = _inputs()
    logits = matcher(files, slots)
    pf = torch.randperm(N, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(matcher(files[:, :, pf], slots), logits[:, :, pf], atol=1e-5, rtol=1e-5)
    ps = torch.randperm(M + 1, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(matcher(files, slots[:, ps]), logits[..., ps], atol=1e-5, rtol=1e-5)


def test_summary_equals_explicit_sum_over_files():
    files, slots = _inputs()
    torch.manual_seed(0)
    m = FileSlotMatcher(DF, DU, hidden_dim=16, interaction_dim=8)
    e = m.summary(files, slots)  # [B, K, M+1, E]
    f_interact = lambda s, u: m.interact_out(m.act(m.interact_file(s) + m.interact_slot(u)))  # noqa: E731
    for b in range(B):
        for k in range(K):
            for j in range(M + 1):
                want = sum(f_interact(files[b, k, n], slots[b, j]) for n in range(N))
                torch.testing.assert_close(e[b, k, j], want, atol=1e-5, rtol=1e-5)


def test_batched_over_extra_leading_dims(matcher):
    files, slots = _inputs()
    big_f = torch.stack([files, files + 1])  # [2, B, K, N, Df]
    big_s = torch.stack([slots, slots - 1])
    out = matcher(big_f, big_s)
    torch.testing.assert_close(out[1], matcher(files + 1, slots - 1), atol=1e-6, rtol=1e-6)


def test_gradients_reach_files_slots_and_parameters(matcher):
    files, slots = _inputs()
    files.requires_grad_(True)
    slots.requires_grad_(True)
    logits = matcher(files, slots)
    s = matcher.sample(logits, generator=torch.Generator().manual_seed(0))
    (s.log_q.sum() + logits.square().mean()).backward()
    assert files.grad.abs().sum() > 0 and slots.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in matcher.parameters())
    assert not s.index.requires_grad


def test_gather_slots_matches_loop_and_log_prob():
    gen = torch.Generator().manual_seed(0)
    values = torch.randn(B, M + 1, 3, generator=gen)
    index = torch.randint(0, M + 1, (B, K, N), generator=gen)
    out = gather_slots(values, index)
    for b in range(B):
        for k in range(K):
            for n in range(N):
                torch.testing.assert_close(out[b, k, n], values[b, index[b, k, n]])
    logits = torch.randn(B, K, N, M + 1, generator=gen)
    lp = match_log_prob(logits, index)
    torch.testing.assert_close(lp.exp(), torch.softmax(logits, -1).gather(-1, index[..., None]).squeeze(-1))


def test_bad_shapes_are_refused_with_names(matcher):
    files, slots = _inputs()
    with pytest.raises(ValueError, match=r"files .*\(2, 3, 4, 5\)"):
        matcher(files[..., :5], slots)
    with pytest.raises(ValueError, match="share"):
        matcher(files, slots[:1])
    with pytest.raises(ValueError, match="slot_mask"):
        matcher(files, slots, slot_mask=torch.ones(B, M, dtype=torch.bool))
    with pytest.raises(ValueError, match="index"):
        gather_slots(slots, torch.zeros(B + 1, K, N, dtype=torch.long))
