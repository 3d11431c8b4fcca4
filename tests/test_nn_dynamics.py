"""Behaviour and maths of the object-file dynamics (paper §4.2.1, §4.2.2, appendix SPACE-based)."""
import pytest
import torch

from torchrl_swb.nn.dynamics import (
    FileInteraction,
    FileRNN,
    FileStats,
    PosteriorHead,
    PriorHead,
    assign_ids,
    capacity_full,
    delete_invisible,
    file_features,
    file_state_dim,
    free_longest_invisible,
    reset_files,
    sample_files,
    update_invisible_steps,
)

B, K, N, DS, DH = 2, 3, 4, 7, 5
WHAT, DYN = 3, 2
DOBJ = 5 + WHAT + DYN


def _gnn(**kw):
    return FileInteraction(DS, hidden_dim=DH, node_dim=16, message_dim=16, out_dim=6, **kw)


def _inputs(n=N):
    return torch.randn(B, K, n, DS), torch.randn(B, K, n, DH)


# --- FileInteraction ------------------------------------------------------------------------


def test_inactive_files_send_nothing():
    gnn = _gnn()
    z, h = _inputs()
    active = torch.tensor([True, True, False, True]).expand(B, K, N)
    e = gnn(z, h, active)
    z2, h2 = z.clone(), h.clone()
    z2[..., 2, :] += 3.0
    h2[..., 2, :] -= 2.0
    e2 = gnn(z2, h2, active)
    idx = [0, 1, 3]
    assert torch.equal(e2[..., idx, :], e[..., idx, :])  # exactly: masked, not just small
    assert not torch.allclose(e2[..., 2, :], e[..., 2, :])  # the inactive file's own output moved


def test_active_other_file_changes_output():
    gnn = _gnn()
    z, h = _inputs()
    active = torch.ones(B, K, N, dtype=torch.bool)
    e = gnn(z, h, active)
    z2 = z.clone()
    z2[..., 1, :] += 1.0
    e2 = gnn(z2, h, active)
    for n in (0, 2, 3):
        assert (e2[..., n, :] - e[..., n, :]).abs().max() > 1e-4


def test_no_self_edge_single_active_file_equals_no_neighbour():
    gnn = _gnn()
    z, h = _inputs()
    active = torch.tensor([False, True, False, False]).expand(B, K, N)
    e = gnn(z, h, active)
    # the same file alone (N = 1): no neighbour at all
    alone = gnn(z[..., 1:2, :], h[..., 1:2, :], torch.ones(B, K, 1, dtype=torch.bool))
    torch.testing.assert_close(e[..., 1:2, :], alone, rtol=0, atol=1e-6)
    # and it equals the computation with every file inactive (nobody sends)
    none = gnn(z, h, torch.zeros(B, K, N, dtype=torch.bool))
    torch.testing.assert_close(e[..., 1, :], none[..., 1, :], rtol=0, atol=1e-6)


def test_permutation_equivariance():
    gnn = _gnn(bg_dim=3)
    z, h = _inputs()
    bg = torch.randn(B, K, N, 3)
    active = torch.rand(B, K, N) > 0.3
    perm = torch.tensor([2, 0, 3, 1])
    e = gnn(z, h, active, bg_context=bg)
    ep = gnn(z[..., perm, :], h[..., perm, :], active[..., perm], bg_context=bg[..., perm, :])
    torch.testing.assert_close(ep, e[..., perm, :], rtol=1e-5, atol=1e-6)


def test_particles_are_independent_and_leading_dims_free():
    gnn = _gnn()
    z, h = _inputs()
    active = torch.rand(B, K, N) > 0.3
    e = gnn(z, h, active)
    e_one = gnn(z[1, 2:3], h[1, 2:3], active[1, 2:3])  # one particle alone: [K=1, N, .]
    torch.testing.assert_close(e_one, e[1, 2:3], rtol=1e-5, atol=1e-6)
    e5 = gnn(z[None], h[None], active[None])  # an extra leading dim
    torch.testing.assert_close(e5[0], e, rtol=1e-5, atol=1e-6)


def test_gnn_gradients_are_correct():
    gnn = FileInteraction(3, hidden_dim=2, node_dim=4, message_dim=4, out_dim=3).double()
    z = torch.randn(1, 2, 3, 3, dtype=torch.float64, requires_grad=True)
    h = torch.randn(1, 2, 3, 2, dtype=torch.float64, requires_grad=True)
    active = torch.tensor([[True, False, True], [True, True, True]]).unsqueeze(0)
    assert torch.autograd.gradcheck(lambda z, h: gnn(z, h, active), (z, h))


def test_action_conditioning_broadcasts_over_particles():
    gnn = _gnn(action_dim=3)
    z, h = _inputs()
    active = torch.ones(B, K, N, dtype=torch.bool)
    a = torch.randn(B, 1, 3)
    e = gnn(z, h, active, action=a)
    torch.testing.assert_close(e, gnn(z, h, active, action=a.expand(B, K, 3)), rtol=1e-5, atol=1e-6)
    assert (gnn(z, h, active, action=a + 1.0) - e).abs().max() > 1e-4
    with pytest.raises(ValueError, match="action"):
        gnn(z, h, active)


def test_gnn_shape_errors_name_the_argument():
    gnn = _gnn()
    z, h = _inputs()
    active = torch.ones(B, K, N, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"hidden .*\(2, 3, 4, 9\)"):
        gnn(z, torch.randn(B, K, N, 9), active)
    with pytest.raises(ValueError, match="state"):
        gnn(torch.randn(B, K, N, DS + 1), h, active)
    with pytest.raises(ValueError, match="active"):
        gnn(z, h, torch.ones(B, K, N))
    with pytest.raises(ValueError, match="bg_context"):
        gnn(z, h, active, bg_context=torch.randn(B, K, N, 3))


# --- sampling ---------------------------------------------------------------------------------


def _stats(shape, vis_logit, loc=0.0, std=1.0, requires_grad=False):
    loc = torch.full(shape + (DOBJ,), float(loc)) + 0.1 * torch.randn(shape + (DOBJ,))
    scale = torch.full(shape + (DOBJ,), float(std)) * (1 + 0.5 * torch.rand(shape + (DOBJ,)))
    vis = torch.full(shape, float(vis_logit))
    if requires_grad:
        loc, scale, vis = (t.requires_grad_() for t in (loc, scale, vis))
    return FileStats(loc, scale, vis)


def test_imagined_files_have_zero_log_ratio_and_follow_the_prior():
    S = 20000
    prior = _stats((1, N), 0.0, loc=-1.0, std=0.5)
    post = _stats((1, N), -40.0, loc=2.0, std=0.1)  # sigmoid(-40) ~ 4e-18: never visible
    p = FileStats(*(t.expand(S, *t.shape[1:]) for t in prior))
    q = FileStats(*(t.expand(S, *t.shape[1:]) for t in post))
    u = torch.rand(S, N).clamp_min(1e-6)  # torch.rand can return exactly 0 (p = 2^-24)
    s = sample_files(p, q, torch.zeros(S, N, 2), what_dim=WHAT, scale_range=None, uniform=u)
    assert not s.visible.any()
    assert torch.equal(s.log_ratio_obj, torch.zeros(S, N))  # exactly 0
    # z ~ prior: mean within 5 standard errors, std within 3 %
    mean, std = s.z_obj.mean(0), s.z_obj.std(0)
    se = prior.scale[0] / S**0.5
    assert ((mean - prior.loc[0]).abs() < 5 * se).all()
    assert ((std / prior.scale[0] - 1).abs() < 0.03).all()


def test_visible_files_follow_the_posterior():
    S = 20000
    prior = _stats((1, N), 0.0, loc=-1.0, std=0.5)
    post = _stats((1, N), 40.0, loc=2.0, std=0.2)
    p = FileStats(*(t.expand(S, *t.shape[1:]) for t in prior))
    q = FileStats(*(t.expand(S, *t.shape[1:]) for t in post))
    s = sample_files(p, q, torch.zeros(S, N, 2), what_dim=WHAT, scale_range=None)
    assert s.visible.all()
    mean, std = s.z_obj.mean(0), s.z_obj.std(0)
    assert ((mean - post.loc[0]).abs() < 5 * post.scale[0] / S**0.5).all()
    assert ((std / post.scale[0] - 1).abs() < 0.03).all()
    # log p − log q by hand with torch.distributions
    lp = torch.distributions.Normal(p.loc, p.scale).log_prob(s.z_obj).sum(-1)
    lq = torch.distributions.Normal(q.loc, q.scale).log_prob(s.z_obj).sum(-1)
    torch.testing.assert_close(s.log_ratio_obj, lp - lq)


def test_visibility_log_probs_equal_bernoulli():
    p = _stats((B, K, N), 0.0)
    q = _stats((B, K, N), 0.0)
    p = p._replace(vis_logits=torch.randn(B, K, N) * 3)
    q = q._replace(vis_logits=torch.randn(B, K, N) * 3)
    s = sample_files(p, q, torch.zeros(B, K, N, 2), what_dim=WHAT)
    v = s.visible.float()
    lq = torch.distributions.Bernoulli(logits=q.vis_logits).log_prob(v)
    lp = torch.distributions.Bernoulli(logits=p.vis_logits).log_prob(v)
    torch.testing.assert_close(s.log_q_vis, lq, rtol=0, atol=1e-6)
    torch.testing.assert_close(s.log_ratio_vis, lp - lq, rtol=0, atol=1e-6)


def test_visibility_frequency_matches_sigmoid():
    S = 20000
    logits = torch.tensor([-1.0, 0.0, 0.5, 2.0])
    p = FileStats(torch.zeros(S, N, DOBJ), torch.ones(S, N, DOBJ), torch.zeros(S, N))
    q = FileStats(torch.zeros(S, N, DOBJ), torch.ones(S, N, DOBJ), logits.expand(S, N))
    freq = sample_files(p, q, torch.zeros(S, N, 2), what_dim=WHAT).visible.float().mean(0)
    prob = torch.sigmoid(logits)
    assert ((freq - prob).abs() < 5 * (prob * (1 - prob) / S).sqrt()).all()


def test_injected_noise_is_used_and_position_is_previous_plus_velocity():
    p, q = _stats((B, K, N), 0.0), _stats((B, K, N), 0.0)
    eps, u = torch.randn(B, K, N, DOBJ), torch.rand(B, K, N)
    prev = torch.randn(B, K, N, 2)
    s1 = sample_files(p, q, prev, what_dim=WHAT, eps=eps, uniform=u)
    s2 = sample_files(p, q, prev, what_dim=WHAT, eps=eps, uniform=u)
    assert torch.equal(s1.z_obj, s2.z_obj) and torch.equal(s1.visible, s2.visible)
    assert torch.equal(s1.visible, u < torch.sigmoid(q.vis_logits))
    assert torch.equal(s1.position, prev + s1.velocity)
    assert torch.equal(s1.velocity, s1.z_obj[..., 3:5])
    assert torch.equal(s1.what, s1.z_obj[..., 5 : 5 + WHAT]) and s1.dynamics.shape[-1] == DYN
    assert ((s1.scale > 0.02) & (s1.scale < 1.0)).all()
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a = sample_files(p, q, prev, what_dim=WHAT, generator=g1)
    b = sample_files(p, q, prev, what_dim=WHAT, generator=g2)
    assert torch.equal(a.z_obj, b.z_obj)


def test_generation_mode_samples_the_prior():
    p = _stats((B, K, N), 0.3)
    eps, u = torch.randn(B, K, N, DOBJ), torch.rand(B, K, N)
    s = sample_files(p, None, torch.zeros(B, K, N, 2), what_dim=WHAT, eps=eps, uniform=u)
    assert torch.equal(s.z_obj, p.loc + p.scale * eps)
    assert torch.equal(s.visible, u < torch.sigmoid(p.vis_logits))
    assert torch.equal(s.log_ratio_obj, torch.zeros(B, K, N)) and torch.equal(s.log_ratio_vis, torch.zeros(B, K, N))


def test_prior_visible_is_the_density_of_visible_files_and_what_generation_draws_them_from():
    """p(z | z^vis = 1) = prior_visible, p(z | z^vis = 0) = prior: visible files are weighed under
    prior_visible (torch.distributions oracle), imagined ones keep ratio 0 and the prior's draw."""
    p = _stats((B, K, N), 0.0, loc=-1.0, std=0.5)
    pv = p._replace(scale=p.scale * 3.0)
    q = _stats((B, K, N), 0.0, loc=0.5, std=0.2)
    eps, u = torch.randn(B, K, N, DOBJ), torch.rand(B, K, N)
    s = sample_files(p, q, torch.zeros(B, K, N, 2), what_dim=WHAT, eps=eps, uniform=u, prior_visible=pv)
    assert s.visible.any() and (~s.visible).any()
    lp = torch.distributions.Normal(pv.loc, pv.scale).log_prob(s.z_obj).sum(-1)
    lq = torch.distributions.Normal(q.loc, q.scale).log_prob(s.z_obj).sum(-1)
    torch.testing.assert_close(s.log_ratio_obj, torch.where(s.visible, lp - lq, torch.zeros_like(lp)))
    assert torch.equal(s.z_obj[~s.visible], (p.loc + p.scale * eps)[~s.visible])
    g = sample_files(p, None, torch.zeros(B, K, N, 2), what_dim=WHAT, eps=eps, uniform=u, prior_visible=pv)
    vis = (u < torch.sigmoid(p.vis_logits)).unsqueeze(-1)
    assert torch.equal(g.z_obj, torch.where(vis, pv.loc + pv.scale * eps, p.loc + p.scale * eps))
    with pytest.raises(ValueError, match="prior_visible"):
        sample_files(p, q, torch.zeros(B, K, N, 2), what_dim=WHAT,
                     prior_visible=FileStats(pv.loc[..., :3], pv.scale[..., :3], pv.vis_logits))


def test_wrap_x_puts_positions_on_a_circle_in_x_only():
    p, q = _stats((B, K, N), 0.0), _stats((B, K, N), 0.0)
    eps, u = torch.randn(B, K, N, DOBJ), torch.rand(B, K, N)
    prev = torch.randn(B, K, N, 2) * 2
    plain = sample_files(p, q, prev, what_dim=WHAT, eps=eps, uniform=u)
    wrapped = sample_files(p, q, prev, what_dim=WHAT, eps=eps, uniform=u, wrap_x=True)
    x, y = wrapped.position[..., 0], wrapped.position[..., 1]
    assert ((x >= -1) & (x < 1)).all() and torch.equal(y, plain.position[..., 1])
    k = torch.round((plain.position[..., 0] - x) / 2)  # whole turns only
    torch.testing.assert_close(plain.position[..., 0] - x, 2 * k)
    assert torch.equal(wrapped.velocity, plain.velocity)


def test_clamp_position_keeps_positions_in_the_frame_and_leaves_the_rest():
    """clamp_position: position = clamp(prev + velocity, -1, 1) per axis (y only with wrap_x);
    velocity and every density term are those of the unclamped draw."""
    p, q = _stats((B, K, N), 0.0), _stats((B, K, N), 0.0)
    eps, u = torch.randn(B, K, N, DOBJ), torch.rand(B, K, N)
    prev = torch.randn(B, K, N, 2) * 2
    plain = sample_files(p, q, prev, what_dim=WHAT, eps=eps, uniform=u)
    held = sample_files(p, q, prev, what_dim=WHAT, eps=eps, uniform=u, clamp_position=True)
    torch.testing.assert_close(held.position, (prev + plain.velocity).clamp(-1, 1))
    assert (plain.position.abs() > 1).any()  # the case is exercised
    for name in ("velocity", "log_ratio_obj", "log_ratio_vis", "log_q_vis"):
        assert torch.equal(getattr(held, name), getattr(plain, name)), name
    both = sample_files(p, q, prev, what_dim=WHAT, eps=eps, uniform=u, clamp_position=True, wrap_x=True)
    wrapped = sample_files(p, q, prev, what_dim=WHAT, eps=eps, uniform=u, wrap_x=True)
    assert torch.equal(both.position[..., 0], wrapped.position[..., 0])  # x wraps, not clamped
    torch.testing.assert_close(both.position[..., 1], plain.position[..., 1].clamp(-1, 1))


def test_gradients_reparameterised_z_but_not_through_visibility_sample():
    torch.manual_seed(1)
    prior_head = PriorHead(6, what_dim=WHAT, dynamics_dim=DYN, hidden=8)
    post_head = PosteriorHead(6, 4, what_dim=WHAT, dynamics_dim=DYN, hidden=8)
    e, g = torch.randn(B, K, N, 6), torch.randn(B, K, N, 4)
    p, q = prior_head(e), post_head(e, g)
    p.vis_logits.retain_grad()
    q.vis_logits.retain_grad()
    u = torch.tensor([0.01, 0.99]).repeat(B, K, N // 2)  # mixes visible and imagined files
    s = sample_files(p, q, torch.zeros(B, K, N, 2), what_dim=WHAT, uniform=u)
    assert s.visible.any() and (~s.visible).any()
    assert not s.visible.requires_grad
    s.z_obj.pow(2).sum().backward(retain_graph=True)
    # z reaches both heads (posterior for visible files, prior for imagined ones) ...
    assert post_head.mlp[0].weight.grad.abs().sum() > 0
    assert prior_head.mlp[0].weight.grad.abs().sum() > 0
    # ... but nothing flows through the Bernoulli sample into the visibility logits
    for t in (p.vis_logits, q.vis_logits):
        assert t.grad is None or torch.equal(t.grad, torch.zeros_like(t.grad))
    # per file: an imagined file's z only depends on the prior, a visible one's only on the posterior
    loc_p = p.loc.detach().requires_grad_()
    loc_q = q.loc.detach().requires_grad_()
    s2 = sample_files(p._replace(loc=loc_p), q._replace(loc=loc_q), torch.zeros(B, K, N, 2), what_dim=WHAT, uniform=u)
    s2.z_obj.sum().backward()
    assert torch.equal(loc_q.grad[..., 0], s2.visible.float())
    assert torch.equal(loc_p.grad[..., 0], (~s2.visible).float())
    # the REINFORCE score log q(vis) carries the gradient to ρ^post
    post_head.zero_grad()
    q2 = post_head(e, g)
    sample_files(p, q2, torch.zeros(B, K, N, 2), what_dim=WHAT, uniform=u).log_q_vis.sum().backward()
    assert post_head.mlp[-1].weight.grad.abs().sum() > 0


def test_sample_shape_errors():
    p = _stats((B, K, N), 0.0)
    with pytest.raises(ValueError, match="position_prev"):
        sample_files(p, p, torch.zeros(B, K, N, 3), what_dim=WHAT)
    with pytest.raises(ValueError, match="eps"):
        sample_files(p, p, torch.zeros(B, K, N, 2), what_dim=WHAT, eps=torch.zeros(B, K, N, 2))
    with pytest.raises(ValueError, match="posterior"):
        sample_files(p, _stats((B, K, N + 1), 0.0), torch.zeros(B, K, N, 2), what_dim=WHAT)


# --- RNN ----------------------------------------------------------------------------------


def test_rnn_equals_gru_cell_per_file_and_reset_active_masks():
    rnn = FileRNN(file_state_dim(WHAT, DYN), hidden_dim=DH)
    z = file_features(
        torch.randn(B, K, N, 2), torch.rand(B, K, N, 2), torch.randn(B, K, N, 1), torch.randn(B, K, N, 2),
        torch.randn(B, K, N, WHAT), torch.randn(B, K, N, DYN), torch.rand(B, K, N) > 0.5,
    )
    h = torch.randn(B, K, N, DH)
    reset = torch.rand(B, K, N) > 0.6
    active = torch.rand(B, K, N) > 0.3
    out = rnn(z, h, reset=reset, active=active)
    for b in range(B):  # loop reference (test only)
        for k in range(K):
            for n in range(N):
                h0 = torch.zeros(DH) if reset[b, k, n] else h[b, k, n]
                ref = rnn.cell(z[b, k, n][None], h0[None])[0] if active[b, k, n] else torch.zeros(DH)
                torch.testing.assert_close(out[b, k, n], ref, rtol=1e-5, atol=1e-6)


# --- IDs -------------------------------------------------------------------------------------


def _assign_reference(ids, visible, next_id):
    ids, next_id = ids.clone(), next_id.clone()
    flat_ids, flat_vis, flat_next = ids.view(-1, ids.shape[-1]), visible.view(-1, ids.shape[-1]), next_id.view(-1)
    for p in range(flat_ids.shape[0]):
        for n in range(flat_ids.shape[1]):
            if flat_ids[p, n] == 0 and flat_vis[p, n]:
                flat_ids[p, n] = flat_next[p]
                flat_next[p] += 1
    return ids, next_id


def test_assign_ids_matches_brute_force_and_never_reuses():
    g = torch.Generator().manual_seed(5)
    N8 = 8
    ids = torch.zeros(3, 4, N8, dtype=torch.long)
    next_id = torch.ones(3, 4, dtype=torch.long)
    ever = [[set() for _ in range(4)] for _ in range(3)]
    for _ in range(30):
        visible = torch.rand(3, 4, N8, generator=g) < 0.4
        new, nxt = assign_ids(ids, visible, next_id)
        ref_ids, ref_next = _assign_reference(ids, visible, next_id)
        assert torch.equal(new, ref_ids) and torch.equal(nxt, ref_next)
        fresh = (ids == 0) & visible
        for b in range(3):
            for k in range(4):
                got = new[b, k][fresh[b, k]].tolist()
                assert got == list(range(int(next_id[b, k]), int(next_id[b, k]) + len(got)))  # consecutive
                assert not (set(got) & ever[b][k])  # never reused
                ever[b][k] |= set(got)
                act = new[b, k][new[b, k] > 0].tolist()
                assert len(act) == len(set(act))  # unique within the particle
        assert torch.equal(new[~fresh], ids[~fresh])  # the others carry their id
        # random deletions, as the GSWM rule or the capacity rule would do
        ids, _ = delete_invisible(new, visible | (torch.rand(3, 4, N8, generator=g) < 0.7))
        next_id = nxt


def test_invisible_counter_and_free_longest_invisible():
    ids = torch.tensor([[[1, 2, 3], [4, 5, 6]], [[1, 0, 2], [7, 8, 9]]])
    counter = torch.tensor([[[0, 5, 2], [3, 3, 1]], [[9, 0, 1], [0, 0, 0]]])
    full = capacity_full(ids)
    assert full.tolist() == [[True, True], [False, True]]
    need = torch.tensor([[True, False], [True, True]])
    new, freed = free_longest_invisible(ids, counter, full & need)
    # only (0,0): full and needs; (0,1) full but needs none; (1,0) not full; (1,1) nobody invisible
    assert freed.tolist() == [[[False, True, False], [False] * 3], [[False] * 3, [False] * 3]]
    assert new.tolist() == [[[1, 0, 3], [4, 5, 6]], [[1, 0, 2], [7, 8, 9]]]
    # random check: exactly the argmax of the counter where the mask is set
    g = torch.Generator().manual_seed(2)
    ids = torch.randint(1, 50, (5, 6, 4), generator=g)
    counter = torch.randint(1, 10, (5, 6, 4), generator=g)
    mask = torch.rand(5, 6, generator=g) > 0.5
    new, freed = free_longest_invisible(ids, counter, mask)
    assert torch.equal(freed.sum(-1), mask.long())
    assert torch.equal(freed.float().argmax(-1)[mask], counter.argmax(-1)[mask])
    assert torch.equal(new[~freed], ids[~freed]) and (new[freed] == 0).all()
    vis = torch.tensor([False, True, False, False])
    act = torch.tensor([True, True, False, True])
    c = update_invisible_steps(torch.tensor([4, 4, 4, 0]), vis, act)
    assert c.tolist() == [5, 0, 0, 1]


def test_delete_invisible_and_reset_files():
    ids = torch.tensor([[3, 0, 5, 7]])
    vis = torch.tensor([[True, False, False, True]])
    new, deleted = delete_invisible(ids, vis)
    assert new.tolist() == [[3, 0, 0, 7]] and deleted.tolist() == [[False, False, True, False]]
    files = {"id": new, "what": torch.ones(1, 4, 3), "visible": vis.clone()}
    out = reset_files(files, deleted)
    assert (out["what"][0, 2] == 0).all() and (out["what"][0, [0, 1, 3]] == 1).all()
    from tensordict import TensorDict

    td = TensorDict({"what": torch.ones(1, 4, 3), "sub": {"h": torch.ones(1, 4, 2)}}, batch_size=[1, 4])
    out_td = reset_files(td, deleted)
    assert (out_td["sub", "h"][0, 2] == 0).all() and (out_td["sub", "h"][0, 3] == 1).all()


def test_id_functions_refuse_bad_inputs():
    ids, vis = torch.zeros(2, 3, dtype=torch.long), torch.zeros(2, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="ids must be a torch.int64"):
        assign_ids(ids.float(), vis, torch.ones(2, dtype=torch.long))
    with pytest.raises(ValueError, match=r"next_id .*\(3,\)"):
        assign_ids(ids, vis, torch.ones(3, dtype=torch.long))
    with pytest.raises(ValueError, match="visible"):
        assign_ids(ids, vis.long(), torch.ones(2, dtype=torch.long))
    with pytest.raises(ValueError, match="capacity_full_mask"):
        free_longest_invisible(ids, ids, torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="counter"):
        free_longest_invisible(ids, ids[:1], torch.ones(2, dtype=torch.bool))
