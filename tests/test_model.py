"""Behaviour and maths of the SWB world model (torchrl_swb/model.py) on the tiny config."""
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import torchrl_swb  # noqa: F401
from torchrl_swb import keys
from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.belief import gather_particles
from torchrl_swb.filter import MatchStage, RenderWeighStage, carried_velocity
from torchrl_swb.model import NEXT_ID, SWBWorldModel, as_image, vimco_signal
from torchrl_swb.nn.dynamics import FileStats

CFG = SWBConfig.tiny()


def sprite_frames(T=6, seed=0, n=2):
    """uint8 [n, T, 32, 32, 3] Branching Sprites frames at the tiny config's size."""
    env = gym.make("swb/BranchingSprites-NoSpawn2-v0", image_size=32, max_steps=T + 1)
    eps = []
    for e in range(n):
        obs, _ = env.reset(seed=seed + e)
        frames = [obs]
        for _ in range(T - 1):
            frames.append(env.step(0)[0])
        eps.append(np.stack(frames))
    return torch.as_tensor(np.stack(eps))


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return SWBWorldModel(CFG)


def test_increment_is_the_sum_of_its_named_terms(model):
    px = sprite_frames(4)
    belief = model.init_belief([2], 3)
    for t in range(4):
        belief, out = model.filter_step(belief, px[:, t], generator=torch.Generator().manual_seed(t))
        total = out.log_likelihood + (out.log_ratio_obj + out.log_ratio_vis + out.log_ratio_match).sum(-1)
        torch.testing.assert_close(out.log_increment, total + out.log_ratio_background)
        # the object term is exactly zero for files the prior imagined (invisible)
        hidden = ~belief["files", keys.VISIBLE]
        assert torch.all(out.log_ratio_obj[hidden] == 0)
        # the match prior is uniform over the M + 1 slots
        M1 = CFG.num_slots + 1
        log_q = -(out.log_ratio_match - (-math.log(M1)))
        assert torch.all(log_q <= 1e-6)
        # the ELBO term is log sum_k w_{t-1} exp(increment)
        torch.testing.assert_close(out.elbo_term, torch.logsumexp(out.log_weights_prev + out.log_increment, -1))
        torch.testing.assert_close(belief[keys.LOG_WEIGHTS].logsumexp(-1), torch.zeros(2), atol=1e-4, rtol=0)


def test_ids_unique_and_new_only_on_first_visibility(model):
    px = sprite_frames(6)
    belief = model.init_belief([2], 4)
    seen_next = belief[NEXT_ID].clone()
    for t in range(6):
        prev_ids = belief["files", keys.ID].clone()
        belief, out = model.filter_step(belief, px[:, t], generator=torch.Generator().manual_seed(t))
        ids = belief["files", keys.ID]
        anc_ids = torch.gather(prev_ids, 1, out.ancestors.unsqueeze(-1).expand_as(prev_ids))
        active = ids > 0
        for b in range(2):
            for k in range(4):
                a = ids[b, k][active[b, k]].tolist()
                assert len(a) == len(set(a))  # unique within a particle
        changed = ids != anc_ids
        # an id only changes from 0 (new, and then the file is visible) or to 0 (freed)
        assert torch.all((anc_ids[changed] == 0) | (ids[changed] == 0))
        new = changed & (anc_ids == 0)
        assert torch.all(belief["files", keys.VISIBLE][new])
        assert torch.all(belief[NEXT_ID] >= torch.gather(seen_next, 1, out.ancestors))
        seen_next = belief[NEXT_ID].clone()


def _force_visibility(model, logit):
    with torch.no_grad():
        model.posterior.mlp[-1].bias[-1] = logit
        model.prior.mlp[-1].bias[-1] = logit


@pytest.mark.parametrize("permanence", [True, False])
def test_object_permanence_on_and_off(permanence):
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(object_permanence=permanence))
    px = sprite_frames(3)
    belief = m.init_belief([2], 3)
    _force_visibility(m, 30.0)
    belief, _ = m.filter_step(belief, px[:, 0])
    ids_before = belief["files", keys.ID].clone()
    assert torch.all(ids_before > 0)  # every file bound
    _force_visibility(m, -30.0)
    belief, out = m.filter_step(belief, px[:, 1], alpha=1.0)
    ids_after = belief["files", keys.ID]
    assert not belief["files", keys.VISIBLE].any()
    if permanence:  # hidden files keep their id and are imagined by the prior
        anc = torch.gather(ids_before, 1, out.ancestors.unsqueeze(-1).expand_as(ids_before))
        assert torch.equal(ids_after, anc)
        assert torch.all(out.log_ratio_obj == 0)
    else:  # GSWM-like: deleted
        assert torch.all(ids_after == 0)


def test_determinism_by_seed(model):
    px = sprite_frames(3)
    runs = []
    for _ in range(2):
        g = torch.Generator().manual_seed(123)
        belief = model.init_belief([2], 3)
        for t in range(3):
            belief, _ = model.filter_step(belief, px[:, t], generator=g)
        runs.append(belief)
    assert (runs[0] == runs[1]).all()
    belief = model.init_belief([2], 3)
    for t in range(3):
        belief, _ = model.filter_step(belief, px[:, t], generator=torch.Generator().manual_seed(7))
    assert not torch.equal(belief["files", keys.POSITION], runs[0]["files", keys.POSITION])


def _glimpse_rows(monkeypatch, skip: bool, counts: list) -> None:
    """Patch GlimpseEncoder.crop_and_encode to honour ``rows`` only if ``skip``; count the glimpses encoded."""
    from torchrl_swb.nn.glimpse import GlimpseEncoder

    original = GlimpseEncoder.__dict__["crop_and_encode"]

    def patched(self, x, where, rows=None):
        rows = rows if skip else None
        counts.append(math.prod(where.shape[:-1]) if rows is None else int(rows.sum()))
        return original(self, x, where, rows)

    monkeypatch.setattr(GlimpseEncoder, "crop_and_encode", patched)


def test_no_grad_filtering_skips_null_matched_glimpses_without_changing_the_belief(monkeypatch):
    """Under no_grad a null-matched file is invisible and its posterior unused, so its glimpse is not
    encoded; the belief equals the one with every glimpse encoded (same draws, to float tolerance)."""
    torch.manual_seed(0)
    model = SWBWorldModel(CFG.replace(null_slot_invisible=True)).eval()
    px = sprite_frames(4)
    beliefs, counts = [], {}
    for skip in (False, True):
        _glimpse_rows(monkeypatch, skip, counts.setdefault(skip, []))
        g = torch.Generator().manual_seed(5)
        belief = model.init_belief([2], 3)
        with torch.no_grad():
            for t in range(4):
                belief, _ = model.filter_step(belief, px[:, t], generator=g)
        beliefs.append(belief)
        monkeypatch.undo()
    full, part = beliefs
    assert sum(counts[True]) < sum(counts[False])  # some files were matched to the null slot and skipped
    torch.testing.assert_close(part["files", keys.POSITION], full["files", keys.POSITION], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(part[keys.LOG_WEIGHTS], full[keys.LOG_WEIGHTS], atol=1e-4, rtol=1e-4)
    assert torch.equal(part["files", keys.ID], full["files", keys.ID])
    assert torch.equal(part["files", keys.VISIBLE], full["files", keys.VISIBLE])


def test_skipping_null_matched_glimpses_leaves_the_elbo_gradient_unchanged(monkeypatch):
    """In training (flip signal, gradients on) the skipped glimpses change neither the ELBO nor
    any parameter's gradient: a null-matched file's posterior and z^vis logit reach nothing."""
    torch.manual_seed(0)
    model = SWBWorldModel(CFG.replace(null_slot_invisible=True, visibility_signal="flip")).train()
    px = sprite_frames(4)
    grads, counts = [], {}
    for skip in (False, True):
        _glimpse_rows(monkeypatch, skip, counts.setdefault(skip, []))
        model.zero_grad()
        out = model.elbo(px, num_particles=3, generator=torch.Generator().manual_seed(4))
        out.loss.backward()
        grads.append((out.loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
        monkeypatch.undo()
    assert sum(counts[True]) < sum(counts[False])  # glimpses were skipped
    torch.testing.assert_close(grads[1][0], grads[0][0])
    assert grads[0][1].keys() == grads[1][1].keys()
    for name, g in grads[0][1].items():
        torch.testing.assert_close(grads[1][1][name], g, atol=1e-5, rtol=1e-4, msg=name)


@pytest.mark.parametrize("batch", [(), (2,), (2, 1)])
def test_elbo_encoding_the_sequence_at_once_equals_frame_by_frame(monkeypatch, batch):
    """elbo() encodes all T frames in one batch; the ELBO, its terms and every parameter gradient
    equal those of encoding each frame inside its filter step (float tolerance), for any batch dims."""
    torch.manual_seed(0)
    model = SWBWorldModel(CFG.replace(visibility_signal="flip")).train()
    px = sprite_frames(4).reshape(*batch, 4, 32, 32, 3) if batch else sprite_frames(4, n=1)[0]
    original = SWBWorldModel.filter_step
    results, encoded_at_once = [], []
    for at_once in (True, False):
        if not at_once:  # the reference: drop the precomputed encoding, so each step encodes x_t itself
            monkeypatch.setattr(SWBWorldModel, "filter_step",
                                lambda self, *a, _encoded=None, **k: original(self, *a, **k))
        calls = []
        monkeypatch.setattr(model.encoder, "forward", lambda x, f=type(model.encoder).forward: calls.append(x.shape) or f(model.encoder, x))
        model.zero_grad()
        out = model.elbo(px, num_particles=3, generator=torch.Generator().manual_seed(4))
        out.loss.backward()
        results.append((out, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
        encoded_at_once.append(calls)
        monkeypatch.undo()
    assert [tuple(s) for s in encoded_at_once[0]] == [(*batch, 4, 3, 32, 32)]  # one call, the whole sequence
    # the reference encodes frame by frame (after elbo's own sequence encoding, which it ignores)
    assert [tuple(s) for s in encoded_at_once[1][1:]] == [(*batch, 3, 32, 32)] * 4
    (fast, g_fast), (ref, g_ref) = results
    torch.testing.assert_close(fast.terms, ref.terms, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(fast.loss, ref.loss, atol=1e-4, rtol=1e-5)
    assert g_fast.keys() == g_ref.keys()
    for name, g in g_ref.items():
        torch.testing.assert_close(g_fast[name], g, atol=1e-4, rtol=1e-3, msg=name)


def test_every_parameter_group_gets_gradient_from_the_elbo():
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(background=True))
    px = sprite_frames(4)
    out = m.elbo(px, num_particles=3)
    out.loss.backward()
    for name, module in m.named_children():
        grads = [p.grad for n, p in module.named_parameters() if not n.startswith("what_head")]
        total = sum(float(g.abs().sum()) for g in grads if g is not None)
        assert total > 0, f"no gradient reaches {name}"
    # the encoder's slot features reach the loss only through the REINFORCE score of the match
    # and through the glimpse proposal; check the score path alone
    m.zero_grad()
    m.glimpse_encoder.requires_grad_(False)
    m.elbo(px, num_particles=3).loss.backward()
    assert float(m.encoder.head.weight.grad.abs().sum()) > 0


def test_elbo_improves_on_a_fixed_batch():
    torch.manual_seed(0)
    m = SWBWorldModel(CFG)
    px = sprite_frames(4, n=2)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731  common random numbers
    with torch.no_grad():
        before = m.elbo(px, num_particles=3, generator=g()).elbo.mean().item()
    for _ in range(25):
        loss = m.elbo(px, num_particles=3, generator=g()).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = m.elbo(px, num_particles=3, generator=g()).elbo.mean().item()
    # common random numbers: before and after see the same noise, so the gain is the model's;
    # 25 steps gained 68 / 51 / 50 nats per frame for torch seeds 0 / 1 / 2; the bar is half of the least
    assert after > before + 25, (before, after)


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_arbitrary_batch_dims(model, batch):
    px = torch.randint(0, 256, (*batch, 32, 32, 3), dtype=torch.uint8)
    belief = model.init_belief(batch, 2)
    belief, out = model.filter_step(belief, px)
    assert belief.batch_size == (*batch, 2)
    assert out.elbo_term.shape == batch
    future, frames = model.generate(belief, 2)
    assert future.batch_size == (*batch, 2, 2) and frames.shape == (*batch, 2, 2, 3, 32, 32)


def test_test_time_k_and_n_differ_from_training(model):
    px = sprite_frames(2)
    belief = model.init_belief([2], num_particles=7, num_files=5)
    for t in range(2):
        belief, out = model.filter_step(belief, px[:, t])
    assert belief["files"].batch_size == (2, 7, 5)


@pytest.mark.parametrize(
    "pixels, match",
    [
        (torch.zeros(2, 32, 32, 4, dtype=torch.uint8), "shape"),
        (torch.zeros(2, 3, 32, 32, dtype=torch.int32), "dtype"),
        (torch.full((2, 3, 32, 32), float("nan")), "NaN"),
        (torch.full((2, 3, 32, 32), 2.0), r"\[0, 1\]"),
        (torch.zeros(3, 32, 32, 3, dtype=torch.uint8), "batch"),
    ],
)
def test_bad_pixels_are_refused_and_the_belief_is_untouched(model, pixels, match):
    belief = model.init_belief([2], 3)
    belief, _ = model.filter_step(belief, sprite_frames(1)[:, 0])
    before = belief.clone()
    with pytest.raises((ValueError, TypeError), match=match):
        model.filter_step(belief, pixels)
    assert (belief == before).all()


def test_uint8_and_float_pixels_agree():
    x = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    torch.testing.assert_close(as_image(x, 32), as_image(x.permute(0, 3, 1, 2).float() / 255, 32))


@pytest.mark.parametrize("f", [[1.0, -2.0, 0.5], [0.0, -500.0, -800.0]], ids=["close", "one-dominates"])
def test_vimco_signal_closed_form(f):
    """Leave-one-out closed form, also when pixel likelihoods differ by hundreds of nats."""
    lw = torch.log(torch.tensor([0.5, 0.25, 0.25])).double()
    f = torch.tensor(f).double()
    sig = vimco_signal(lw, f)
    full = torch.logsumexp(lw + f, -1)
    for k in range(3):
        g = f.clone()
        g[k] = (f.sum() - f[k]) / 2
        torch.testing.assert_close(sig[k], full - torch.logsumexp(lw + g, -1))
    if f[1] < -100:  # about 500 (particle 1 then dominates); the old log1p(-exp(.)) formula gave about 16
        assert sig[0] > 400


def test_save_load_round_trip_and_refusals(tmp_path, model):
    path = model.save(tmp_path / "m.pt")
    loaded = SWBWorldModel.load(path)
    assert loaded.config == model.config
    for (n, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), n
    with pytest.raises(ValueError, match="another config"):
        SWBWorldModel.load(path, config=CFG.replace(num_files=5))
    torch.save({"format": "torchrl_swb.SWBWorldModel", "version": 99, "config": {}, "state_dict": {}}, tmp_path / "v.pt")
    with pytest.raises(ValueError, match="version"):
        SWBWorldModel.load(tmp_path / "v.pt")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="not a torchrl_swb checkpoint"):
        SWBWorldModel.load(tmp_path / "junk.pt")
    with pytest.raises(ValueError, match="no pretrained model") as err:
        SWBWorldModel.from_pretrained("nope")
    listed = str(err.value).split("available: ")[1]
    assert "'branching_sprites'" in listed  # the shipped SWB model is offered ...
    assert "aesmc" not in listed  # ... a baseline's or a probe's file, which load() refuses, is not


def test_action_conditioning_is_required_when_configured():
    m = SWBWorldModel(CFG.replace(num_actions=5))
    belief = m.init_belief([2], 2)
    px = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    with pytest.raises(ValueError, match="action"):
        m.filter_step(belief, px)
    m.filter_step(belief, px, torch.tensor([1, 4]))


def test_match_collision_penalty_lowers_the_match_prior_of_shared_slots():
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(match_collision_penalty=4.0))
    with torch.no_grad():  # uniform matching over the M + 1 = 5 slots: collisions are frequent
        m.matcher.match_out.bias.zero_()
        m.matcher.match_out.weight.zero_()
    belief = m.init_belief([2], 3)
    px = sprite_frames(1)[:, 0]
    base = SWBWorldModel(CFG)
    base.load_state_dict(m.state_dict())
    new, out = m.filter_step(belief, px, generator=torch.Generator().manual_seed(0))
    _, ref = base.filter_step(belief, px, generator=torch.Generator().manual_seed(0))
    # same samples (same seed); the match term differs by 4 nats per other visible file on the same
    # non-null slot, for visible files only
    diff = ref.log_ratio_match - out.log_ratio_match  # [2, 3, N]
    assert torch.all(diff >= 0) and torch.all(torch.remainder(diff, 4.0).abs() < 1e-4)
    assert torch.all(diff <= 4.0 * (CFG.num_files - 1) + 1e-4) and bool((diff > 0).any())
    assert torch.all(diff[~new["files", "visible"]] == 0)


def _force_match(m, monkeypatch, slot: int, bonus: torch.Tensor | None = None) -> None:
    """Make ``m``'s matcher put (almost) all probability on ``slot`` for every file; ``bonus [N]``
    is added to the files' logits of that slot (the highest wins an exclusive match)."""
    real = m.matcher.forward

    def forced(fvec, u):
        logits = real(fvec, u)
        out = torch.full_like(logits, -1e3)
        out[..., slot] = 1e3 if bonus is None else 1e3 + bonus
        return out

    monkeypatch.setattr(m.matcher, "forward", forced)


@pytest.mark.parametrize("slot", [0, 1])
def test_null_slot_invisible_ties_visibility_to_a_real_match(slot, monkeypatch):
    """Matching forced to one slot: the null slot makes every file invisible with log q(z^vis) = 0."""
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(null_slot_invisible=True))
    _force_match(m, monkeypatch, slot)
    with torch.no_grad():
        m.posterior.mlp[-1].bias[-1] = 30.0  # the posterior wants every file visible
    px = sprite_frames(1)[:, 0]
    new, out = m.filter_step(m.init_belief([2], 3), px, generator=torch.Generator().manual_seed(0))
    vis = new["files", "visible"]
    if slot == 0:
        assert not vis.any() and torch.allclose(out.log_q_vis_files, torch.zeros_like(out.log_q_vis_files), atol=1e-6)
    else:
        assert vis.all()


@pytest.mark.parametrize("slot", [0, 1])
def test_visibility_from_match_makes_visibility_the_match(slot, monkeypatch):
    """Matching forced to one slot, the posterior wanting every file invisible: with
    FilterConfig.visibility_from_match a real slot makes every file visible anyway, with
    log q(z^vis) = 0, and the null slot keeps them invisible (q(z^vis=1|m) = [m > 0], on a model
    built without null_slot_invisible)."""
    torch.manual_seed(0)
    m = SWBWorldModel(CFG, FilterConfig(visibility_from_match=True))
    _force_match(m, monkeypatch, slot)
    with torch.no_grad():
        m.posterior.mlp[-1].bias[-1] = -30.0  # the posterior wants every file invisible
    px = sprite_frames(1)[:, 0]
    new, out = m.filter_step(m.init_belief([2], 3), px, generator=torch.Generator().manual_seed(0))
    vis = new["files", "visible"]
    assert bool(vis.all()) == (slot == 1) and bool(vis.any()) == (slot == 1)
    torch.testing.assert_close(out.log_q_vis_files, torch.zeros_like(out.log_q_vis_files), atol=1e-6, rtol=0)
    off = SWBWorldModel(CFG.replace(null_slot_invisible=True))  # without the switch the posterior decides
    off.load_state_dict(m.state_dict())
    _force_match(off, monkeypatch, slot)
    new, _ = off.filter_step(off.init_belief([2], 3), px, generator=torch.Generator().manual_seed(0))
    assert not new["files", "visible"].any()


def _capture_flip_inputs(monkeypatch, model):
    """Run one flip-signal step and keep the arguments the filter passed to ``weigh.flip_signal``."""
    seen = {}
    real = RenderWeighStage.flip_signal

    def spy(self, *args, **kwargs):
        seen["args"], seen["kwargs"] = args, kwargs
        seen["signal"] = real(self, *args, **kwargs)
        return seen["signal"]

    monkeypatch.setattr(RenderWeighStage, "flip_signal", spy)
    belief = model.init_belief([2], 3)
    belief, _ = model.filter_step(belief, sprite_frames(1)[:, 0], generator=torch.Generator().manual_seed(0))
    _, out = model.filter_step(belief, sprite_frames(2)[:, 1], generator=torch.Generator().manual_seed(1))
    return seen, out


@pytest.mark.parametrize("background, new_id_log_prior, reentry", [(False, 0.0, 0.0), (True, 0.0, 0.0), (False, -7.0, 0.0),
                                                                    (False, 0.0, 0.5)])
def test_flip_counterfactual_with_nothing_flipped_is_the_step_increment(monkeypatch, background, new_id_log_prior,
                                                                        reentry):
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(visibility_signal="flip", background=background, match_collision_penalty=3.0,
                                  null_slot_invisible=True, new_id_log_prior=new_id_log_prior),
                      FilterConfig(reentry_velocity_std=reentry))
    seen, out = _capture_flip_inputs(monkeypatch, m)
    x, prior, post, position_prev, eps, s, m_idx, log_ratio_match, log_ratio_bg, bg_image, log_w, increment = seen["args"]
    same = m.belief_filter().weigh.counterfactual_increments(x, prior, post, position_prev, eps, s.visible.unsqueeze(-2),
                                                             m_idx, log_ratio_match, log_ratio_bg, bg_image,
                                                             **seen["kwargs"])[..., 0]
    torch.testing.assert_close(same, out.log_increment.detach(), rtol=1e-5, atol=1e-2)


def test_flip_signal_is_half_the_elbo_term_difference_of_each_flip(monkeypatch):
    """vis_signal[k, n] = (f(z) - f(z with file n of particle k flipped)) / 2, f = log sum_k w_k e^inc_k."""
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(visibility_signal="flip", match_collision_penalty=3.0))
    seen, out = _capture_flip_inputs(monkeypatch, m)
    x, prior, post, position_prev, eps, s, m_idx, log_ratio_match, log_ratio_bg, bg_image, log_w, increment = seen["args"]
    B, K, N = s.visible.shape
    f = torch.logsumexp(log_w + increment, -1)  # [B]
    for n in range(N):
        flipped = s.visible.clone()
        flipped[..., n] = ~flipped[..., n]
        inc_n = m.belief_filter().weigh.counterfactual_increments(x, prior, post, position_prev, eps,
                                                                  flipped.unsqueeze(-2), m_idx, log_ratio_match,
                                                                  log_ratio_bg, bg_image)[..., 0]  # [B, K]
        for k in range(K):
            inc = increment.clone()
            inc[:, k] = inc_n[:, k]
            want = (f - torch.logsumexp(log_w + inc, -1)) / 2
            torch.testing.assert_close(out.vis_signal[:, k, n], want, rtol=1e-4, atol=1e-2)
    assert out.vis_signal is seen["signal"] and not out.vis_signal.requires_grad


def test_flip_signal_only_with_gradients_and_elbo_trains_the_visibility_head():
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(visibility_signal="flip"))
    with torch.no_grad():  # filtering for evaluation does no extra rendering
        _, out = m.filter_step(m.init_belief([2], 3), sprite_frames(1)[:, 0])
    assert out.vis_signal is None
    m.elbo(sprite_frames(3), num_particles=3).loss.backward()
    vis_row = m.posterior.mlp[-1].weight.grad[-1]  # the posterior's visibility logit
    assert float(vis_row.abs().sum()) > 0
    with pytest.raises(ValueError, match="visibility_signal"):
        CFG.replace(visibility_signal="straight-through")


def test_collision_radius_penalises_visible_files_near_each_other():
    """-lambda per other visible file within the radius (any slot), nothing for invisible ones."""
    m = SWBWorldModel(CFG.replace(match_collision_penalty=5.0, match_collision_radius=0.1))
    match = torch.tensor([1, 2, 3, 0])  # four different slots (file 3 on the null slot)
    position = torch.tensor([[0.0, 0.0], [0.05, 0.0], [0.5, 0.5], [0.02, 0.02]])
    visible = torch.tensor([True, True, True, True])
    collision_term = m.belief_filter().weigh.collision_term
    assert collision_term(match, visible, position).tolist() == [-10.0, -10.0, 0.0, -10.0]
    visible = torch.tensor([True, False, True, True])
    assert collision_term(match, visible, position).tolist() == [-5.0, 0.0, 0.0, -5.0]
    same_slot = torch.tensor([1, 1, 1, 0])  # without the radius: only the shared non-null slot counts
    plain = SWBWorldModel(CFG.replace(match_collision_penalty=5.0))
    assert plain.belief_filter().weigh.collision_term(same_slot, visible, position).tolist() == [-5.0, 0.0, -5.0, 0.0]


def test_prior_velocity_std_cap_is_a_soft_bound_and_nms_reaches_the_model():
    """s c / (s + c): below c always, close to s when s << c; other stds untouched; bad values refused."""
    torch.manual_seed(0)
    base = SWBWorldModel(CFG)
    capped = SWBWorldModel(CFG.replace(prior_velocity_max_std=0.05, slot_nms_radius=0.3))
    capped.load_state_dict(base.state_dict())
    stats = base.prior(torch.randn(2, 3, CFG.num_files, base.prior.in_dim))
    stats = stats._replace(scale=stats.scale * torch.logspace(-3, 2, stats.scale.shape[-1]))
    files = base.init_belief([2], 3)["files"]
    a = base.belief_filter().dynamics.residual(stats, files, prior=True, box=None)
    b = capped.belief_filter().dynamics.residual(stats, files, prior=True, box=None)
    s, v = a.scale[..., 3:5], b.scale[..., 3:5]
    assert (v < 0.05).all()
    torch.testing.assert_close(v, s * 0.05 / (s + 0.05))
    torch.testing.assert_close(b.scale[..., :3], a.scale[..., :3])
    torch.testing.assert_close(b.scale[..., 5:], a.scale[..., 5:])
    torch.testing.assert_close(a.loc, b.loc)
    # the bounded mean: c tanh(v / c) on the velocity only, close to v for |v| << c
    bounded = SWBWorldModel(CFG.replace(prior_velocity_max=0.2))
    bounded.load_state_dict(base.state_dict())
    stats = stats._replace(loc=torch.randn(stats.loc.shape, generator=torch.Generator().manual_seed(0)))
    a = base.belief_filter().dynamics.residual(stats, files, prior=True, box=None)
    b = bounded.belief_filter().dynamics.residual(stats, files, prior=True, box=None)
    torch.testing.assert_close(b.loc[..., 3:5], 0.2 * torch.tanh(a.loc[..., 3:5] / 0.2))
    assert b.loc[..., 3:5].abs().max() <= 0.2 < a.loc[..., 3:5].abs().max()
    torch.testing.assert_close(b.loc[..., :3], a.loc[..., :3])
    torch.testing.assert_close(b.loc[..., 5:], a.loc[..., 5:])
    with pytest.raises(ValueError, match="prior_velocity_max"):
        CFG.replace(prior_velocity_max=-1.0)
    with pytest.raises(ValueError, match="prior_velocity_max_std"):
        CFG.replace(prior_velocity_max_std=-1.0)
    with pytest.raises(ValueError, match="slot_nms_radius"):
        CFG.replace(slot_nms_radius=-1.0)
    # NMS reaches filtering: with a radius spanning the image only one slot has presence > 0
    # (the config is fixed when a model is built: a model with the wide radius and the same weights)
    wide = SWBWorldModel(capped.config.replace(slot_nms_radius=3.0))
    wide.load_state_dict(capped.state_dict())
    seen = {}
    real = wide.matcher.forward

    def spy(fvec, u):
        seen["presence"] = u[..., -1].clone()
        return real(fvec, u)

    wide.matcher.forward = spy
    with torch.no_grad():
        wide.filter_step(wide.init_belief([2], 3), sprite_frames(1)[:, 0], generator=torch.Generator().manual_seed(0))
    assert ((seen["presence"][..., 1:] > 0).sum(-1) == 1).all()


def test_exclusive_matching_gives_a_shared_slot_to_one_file_only(monkeypatch):
    """Every file draws slot 1: with match_exclusive only the file of highest logit keeps it, the
    others get the null slot (so, with null_slot_invisible, they are invisible); log q(m) is the draw's."""
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(match_exclusive=True, null_slot_invisible=True))
    _force_match(m, monkeypatch, 1, bonus=torch.tensor([0.0, 2.0, 1.0]))  # file 1 likes slot 1 most
    with torch.no_grad():
        m.posterior.mlp[-1].bias[-1] = 30.0  # the posterior wants every file visible
    new, out = m.filter_step(m.init_belief([2], 3), sprite_frames(1)[:, 0], generator=torch.Generator().manual_seed(0))
    assert new["files", "visible"].tolist() == [[[False, True, False]] * 3] * 2
    # the three draws of slot 1 are all scored by q (the draw), none as the null slot
    assert torch.allclose(out.log_q_match_files, torch.zeros_like(out.log_q_match_files), atol=1e-4)
    from torchrl_swb.model import exclusive_matches
    ms = torch.tensor([[1, 1, 1], [0, 0, 0], [1, 2, 1]])
    lg = torch.zeros(3, 3, CFG.num_slots + 1)
    assert exclusive_matches(ms, lg).tolist() == [[1, 0, 0], [0, 0, 0], [1, 2, 0]]


def test_imagination_velocity_keeps_a_hidden_files_velocity_with_a_fixed_std():
    torch.manual_seed(0)
    base = SWBWorldModel(CFG)
    imag = SWBWorldModel(CFG.replace(prior_velocity_max=0.2), FilterConfig(imagination_velocity_std=0.02))
    imag.load_state_dict(base.state_dict())
    files = base.init_belief([2], 3)["files"].clone()
    g = torch.Generator().manual_seed(1)
    files["id"] = torch.tensor([1, 2, 0]).expand(2, 3, 3).clone()              # file 2 inactive
    files["visible"] = torch.tensor([True, False, False]).expand(2, 3, 3).clone()  # file 1 hidden at t-1
    files["velocity"] = torch.randn(2, 3, 3, 2, generator=g) * 0.5
    stats = base.prior(torch.randn(2, 3, 3, base.prior.in_dim, generator=g))
    stats = stats._replace(loc=torch.randn(stats.loc.shape, generator=g))
    a = base.belief_filter().dynamics.residual(stats, files, prior=True, box=None)
    b = imag.belief_filter().dynamics.residual(stats, files, prior=True, box=None)
    torch.testing.assert_close(b.loc[:, :, 1, 3:5], files["velocity"][:, :, 1])      # hidden: v_{t-1} exactly
    assert (b.scale[:, :, 1, 3:5] == 0.02).all()
    for n in (0, 2):                                                                   # visible / inactive: the learned prior
        torch.testing.assert_close(b.loc[:, :, n, 3:5], 0.2 * torch.tanh(a.loc[:, :, n, 3:5] / 0.2))
        torch.testing.assert_close(b.scale[:, :, n], a.scale[:, :, n])
    torch.testing.assert_close(b.loc[..., 5:], a.loc[..., 5:])
    with pytest.raises(ValueError, match="imagination_velocity_std"):
        FilterConfig(imagination_velocity_std=-0.1)
    # per axis: (s_x, s_y) are the x and y stds of a hidden file; the rest unchanged
    imag.filter_config = imag.filter_config.replace(imagination_velocity_std=(0.02, 0.1))
    c = imag.belief_filter().dynamics.residual(stats, files, prior=True, box=None)
    assert (c.scale[:, :, 1, 3] == 0.02).all() and (c.scale[:, :, 1, 4] == 0.1).all()
    torch.testing.assert_close(c.loc, b.loc)
    torch.testing.assert_close(c.scale[:, :, [0, 2]], b.scale[:, :, [0, 2]])
    with pytest.raises(ValueError, match="imagination_velocity_std"):
        FilterConfig(imagination_velocity_std=(0.02, -0.1))


def test_velocity_smoothing_is_the_bias_corrected_running_mean_of_visible_steps():
    """velocity_smooth after a run of visible steps equals Σ_j β^(n-j) v_j / Σ_j β^(n-j) over the n
    steps j a file was visible at t-1 and t (closed form); the first step of a new file, a step back from
    hiding and a jump > 0.5 add nothing; an inactive file is reset; a hidden file's prior mean is
    the smoothed velocity, with the fixed imagination std."""
    beta = 0.7
    m = SWBWorldModel(CFG, FilterConfig(velocity_smoothing=beta, imagination_velocity_std=0.02))
    files = m.init_belief([1], 1, 4)["files"][0, 0].clone()  # [N = 4]
    assert files["velocity_smooth"].shape == (4, 3) and "velocity_smooth" not in SWBWorldModel(CFG).init_belief([1], 1)["files"].keys()
    g = torch.Generator().manual_seed(0)
    vs = torch.randn(6, 4, 2, generator=g) * 0.1
    vs[3, 2] = torch.tensor([-1.9, 0.0])  # file 2 wraps round at step 3 (a jump)
    #          file 0 always visible; 1 new at step 0; 2 visible but jumps at step 3; 3 hidden at steps 2-3
    vis = torch.tensor([[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 1, 1], [1, 1, 1, 1]]).bool()
    files["id"] = torch.tensor([1, 0, 3, 4])
    files["visible"] = torch.tensor([True, False, True, True])
    for t in range(6):
        active = torch.ones(4, dtype=torch.bool)
        files["velocity_smooth"] = m.belief_filter().sample.smoothed(files, vs[t], vis[t], active)
        files["visible"], files["id"] = vis[t], torch.tensor([1, 2, 3, 4])

    def closed(n, steps):  # a skipped step neither adds nor decays: weights β^(later added steps)
        w = torch.tensor([beta ** (len(steps) - 1 - j) for j in range(len(steps))])
        return (w[:, None] * vs[steps, n]).sum(0) / w.sum()

    carried = carried_velocity(files)
    torch.testing.assert_close(carried[0], closed(0, [0, 1, 2, 3, 4, 5]))
    torch.testing.assert_close(carried[1], closed(1, [1, 2, 3, 4, 5]))  # its first step measured nothing
    torch.testing.assert_close(carried[2], closed(2, [0, 1, 2, 4, 5]))  # the wrap is skipped
    torch.testing.assert_close(carried[3], closed(3, [0, 1, 5]))  # back from hiding at step 4: skipped
    # an inactive file is reset
    assert (m.belief_filter().sample.smoothed(files, vs[0], vis[0], torch.tensor([True, False, True, True]))[1] == 0).all()
    # the prior of a file hidden at t-1 moves it on at the smoothed velocity
    files["visible"] = torch.tensor([False, True, True, True])
    b = files.expand(1, 1, 4)
    stats = m.prior(torch.randn(1, 1, 4, m.prior.in_dim, generator=g))
    r = m.belief_filter().dynamics.residual(stats, b, prior=True, box=None)
    torch.testing.assert_close(r.loc[0, 0, 0, 3:5], carried[0])
    assert (r.scale[0, 0, 0, 3:5] == 0.02).all()
    with pytest.raises(ValueError, match="velocity_smoothing"):
        FilterConfig(velocity_smoothing=1.0)


def test_velocity_smoothing_rides_through_filtering_and_generation():
    px = sprite_frames(4)
    torch.manual_seed(0)
    m = SWBWorldModel(CFG, FilterConfig(velocity_smoothing=0.8, imagination_velocity_std=0.02)).eval()
    b = m.init_belief([2], 3)
    with torch.no_grad():
        for t in range(4):
            b, _ = m.filter_step(b, px[:, t], generator=torch.Generator().manual_seed(t))
    vsm = b["files", "velocity_smooth"]
    assert (vsm[..., 2] > 0).any()  # some file was visible on consecutive steps
    assert (vsm[b["files", "id"] == 0] == 0).all()
    future, _ = m.generate(b, 3, generator=torch.Generator().manual_seed(9))
    assert "velocity_smooth" in future["files"].keys()


def test_new_id_log_prior_charges_each_birth_once():
    """Same draws with and without the id prior: the match term differs by log p(new id) exactly
    for the files that take a new id (inactive before, visible now), and nowhere else."""
    px = sprite_frames(2)
    torch.manual_seed(0)
    plain = SWBWorldModel(CFG)
    birth = SWBWorldModel(CFG.replace(new_id_log_prior=-7.0))
    birth.load_state_dict(plain.state_dict())
    b0 = plain.init_belief([2], 3)
    with torch.no_grad():
        b0, _ = plain.filter_step(b0, px[:, 0], generator=torch.Generator().manual_seed(0))
        active = b0["files", "id"] > 0
        _, a = plain.filter_step(b0, px[:, 1], generator=torch.Generator().manual_seed(1))
        nb, b = birth.filter_step(b0, px[:, 1], generator=torch.Generator().manual_seed(1))
    active = active.gather(1, b.ancestors.unsqueeze(-1).expand_as(active))  # the resampled parents
    born = nb["files", "visible"] & ~active
    assert born.any() and (~born).any()
    torch.testing.assert_close(b.log_ratio_match - a.log_ratio_match, -7.0 * born.float())
    torch.testing.assert_close(b.log_increment - a.log_increment, -7.0 * born.sum(-1).float())
    with pytest.raises(ValueError, match="new_id_log_prior"):
        CFG.replace(new_id_log_prior=1.0)


def test_reentry_velocity_std_changes_only_files_that_re_emerge():
    """Same draws with and without ``reentry_velocity_std``: the object term differs exactly for the
    files hidden at t-1 and visible at t, by the velocity part of log N(v; mu, max(s, c)) - log N(v; mu, s)
    (so it is 0 where s >= c already), and nowhere else; the sampled belief is the same."""
    px = sprite_frames(2)
    torch.manual_seed(0)
    plain = SWBWorldModel(CFG.replace(null_slot_invisible=False))
    wide = SWBWorldModel(CFG.replace(null_slot_invisible=False), FilterConfig(reentry_velocity_std=5.0))
    wide.load_state_dict(plain.state_dict())
    b0 = plain.init_belief([2], 3)
    with torch.no_grad():
        b0, _ = plain.filter_step(b0, px[:, 0], generator=torch.Generator().manual_seed(0))
        b0["files", "id"] = torch.arange(1, CFG.num_files + 1).expand_as(b0["files", "id"]).clone()  # all active
        b0["files", "visible"] = torch.rand(b0["files", "visible"].shape, generator=torch.Generator().manual_seed(2)) < 0.5
        na, a = plain.filter_step(b0, px[:, 1], generator=torch.Generator().manual_seed(1))
        nb, b = wide.filter_step(b0, px[:, 1], generator=torch.Generator().manual_seed(1))
    assert torch.equal(na["files", "position"], nb["files", "position"])
    hidden_prev = ~b0["files", "visible"].gather(1, a.ancestors.unsqueeze(-1).expand_as(b0["files", "visible"]))
    reemerge = hidden_prev & na["files", "visible"]
    assert reemerge.any() and (~reemerge & na["files", "visible"]).any()
    diff = b.log_ratio_obj - a.log_ratio_obj
    assert torch.all(diff[~reemerge] == 0)
    assert torch.all(diff[reemerge] != 0)
    with pytest.raises(ValueError, match="reentry_velocity_std"):
        FilterConfig(reentry_velocity_std=-1.0)


def test_reentry_velocity_floor_per_axis_closed_form():
    """sample.prior_visible raises the velocity std of files hidden at t-1 to max(s, c) per axis, c =
    reentry_velocity_std = (c_x, c_y) (a number: both axes); every other std and file unchanged."""
    m = SWBWorldModel(CFG, FilterConfig(reentry_velocity_std=(0.3, 0.6)))
    files = m.init_belief([1], 1)["files"].clone()  # N = 3
    files["id"] = torch.tensor([1, 2, 0]).view(1, 1, 3)
    files["visible"] = torch.tensor([True, False, False]).view(1, 1, 3)
    D = 5 + CFG.what_dim + CFG.dynamics_dim
    scale = torch.full((1, 1, 3, D), 0.2)
    scale[..., 3] = 0.5  # velocity x std above the x floor 0.3
    prior = FileStats(torch.zeros(1, 1, 3, D), scale, torch.zeros(1, 1, 3))
    out = m.belief_filter().sample.prior_visible(prior, files).scale[0, 0]
    torch.testing.assert_close(out[1, 3:5], torch.tensor([0.5, 0.6]))  # hidden file: max(s, c) per axis
    torch.testing.assert_close(out[[0, 2]], scale[0, 0, [0, 2]])  # visible and inactive: unchanged
    torch.testing.assert_close(out[1, :3], scale[0, 0, 1, :3])
    torch.testing.assert_close(out[1, 5:], scale[0, 0, 1, 5:])
    m.filter_config = m.filter_config.replace(reentry_velocity_std=0.3)  # a number: the same floor on both axes
    torch.testing.assert_close(m.belief_filter().sample.prior_visible(prior, files).scale[0, 0, 1, 3:5],
                               torch.tensor([0.5, 0.3]))
    with pytest.raises(ValueError, match="reentry_velocity_std"):
        FilterConfig(reentry_velocity_std=(0.3, -1.0))


@pytest.mark.parametrize("wrap", [False, True])
def test_wrap_x_posterior_velocity_takes_the_short_way_round(wrap):
    """A file at x = 0.98 whose glimpse box is at x = -0.98: with wrap_x its posterior velocity
    mean is +0.04 (it moved on past the border), without it -1.96 (a jump back)."""
    m = SWBWorldModel(CFG, FilterConfig(wrap_x=wrap))
    files = m.init_belief([1], 1)["files"]
    files["position"] = torch.tensor([0.98, 0.1]).expand_as(files["position"]).clone()
    D = 5 + CFG.what_dim + CFG.dynamics_dim
    stats = FileStats(torch.zeros(1, 1, CFG.num_files, D), torch.ones(1, 1, CFG.num_files, D),
                      torch.zeros(1, 1, CFG.num_files))
    box = torch.tensor([-0.98, 0.1, 0.1, 0.1]).expand(1, 1, CFG.num_files, 4)
    post = m.belief_filter().dynamics.residual(stats, files, prior=False, box=box,
                                               what=torch.zeros(1, 1, CFG.num_files, CFG.what_dim),
                                               position_prev=files["position"])
    expected = torch.tensor([0.04 if wrap else -1.96, 0.0]).expand(1, 1, CFG.num_files, 2)
    torch.testing.assert_close(post.loc[..., 3:5], expected)


def _all_null(m, monkeypatch):
    """Force every file's match to the null slot (with null_slot_invisible: every file invisible)."""
    _force_match(m, monkeypatch, 0)


@pytest.mark.parametrize("lineage", ["joint", "own"])
def test_hidden_lineage_own_keeps_k_imagined_trajectories_through_a_degenerate_resample(lineage, monkeypatch):
    """All weight on particle 0, file 0 hidden in every particle (same id) at K different places:
    plain resampling copies particle 0's file to all K (one trajectory left); with hidden_lineage
    'own' each particle keeps its own imagined file, in eval mode only."""
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(null_slot_invisible=True),
                      FilterConfig(hidden_lineage=lineage, imagination_velocity_std=1e-6))
    _all_null(m, monkeypatch)
    K = 3
    b = m.init_belief([2], K)
    b["files", "id"][..., 0] = 1
    b["next_id"][:] = 2
    start = torch.tensor([[-0.5, 0.0], [0.0, 0.3], [0.5, -0.3]])  # [K, 2]
    b["files", "position"][..., 0, :] = start
    b["log_weights"] = torch.tensor([0.0, -1e9, -1e9]).log_softmax(-1).expand(2, K).clone()
    px = sprite_frames(1)[:, 0]
    for mode in ("eval", "train"):
        getattr(m, mode)()
        with torch.no_grad():
            new, out = m.filter_step(b, px, alpha=1.0, generator=torch.Generator().manual_seed(0))
        assert (out.ancestors == 0).all() and not new["files", "visible"].any()
        pos = new["files", "position"][..., 0, :]  # [2, K, 2]
        want = start if (lineage == "own" and mode == "eval") else start[0].expand(K, 2)
        torch.testing.assert_close(pos, want.expand(2, K, 2), atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="hidden_lineage"):
        FilterConfig(hidden_lineage="mine")


def test_match_unclaimed_term_closed_form():
    """+b·presence on each real slot no visible file is predicted within the radius of, for the
    hidden and inactive files; 0 for visible files and the null slot. filter_step adds it to q(m)."""
    from torchrl_swb.nn.encoder import Slots

    b, r = 5.0, 0.2
    m = SWBWorldModel(CFG, FilterConfig(match_unclaimed_bonus=b, match_unclaimed_radius=r))
    files = m.init_belief([1], 2)["files"].clone()  # K = 2, N = 3
    files["id"] = torch.tensor([[1, 2, 0], [1, 0, 0]]).view(1, 2, 3)
    files["visible"] = torch.tensor([[True, False, False], [False, False, False]]).view(1, 2, 3)
    files["position"] = torch.tensor([[0.0, 0.0], [0.5, 0.5], [0.0, 0.0]]).repeat(2, 1, 1).view(1, 2, 3, 2)
    files["velocity"] = torch.tensor([[0.1, 0.0], [0.0, 0.0], [0.0, 0.0]]).repeat(2, 1, 1).view(1, 2, 3, 2)
    M = CFG.num_slots
    box = torch.zeros(1, M + 1, 4)
    box[0, 1:4, :2] = torch.tensor([[0.15, 0.05], [0.5, 0.5], [-0.8, 0.0]])  # slot 1 near file 0's prediction (0.1, 0)
    box[0, 4:, :2] = 0.9
    presence = torch.zeros(1, M + 1)
    presence[0, 1:4] = torch.tensor([1.0, 0.5, 0.8])
    slots = Slots(u=torch.zeros(1, M + 1, 1), box=box, presence=presence, cell_index=torch.zeros(1, M + 1, dtype=torch.long))
    term = m.belief_filter().match.unclaimed_term(files, slots)[0]  # [K, N, M+1]
    want_k0 = torch.zeros(M + 1)
    want_k0[2], want_k0[3] = b * 0.5, b * 0.8  # slot 1 is claimed by the visible file 0 in particle 0
    want_k1 = torch.zeros(M + 1)
    want_k1[1:4] = b * torch.tensor([1.0, 0.5, 0.8])  # particle 1 has no visible file: nothing is claimed
    torch.testing.assert_close(term[0, 0], torch.zeros(M + 1))  # a visible file gets nothing
    torch.testing.assert_close(term[0, 1], want_k0)
    torch.testing.assert_close(term[0, 2], want_k0)
    torch.testing.assert_close(term[1, 0], want_k1)  # file 0 of particle 1 is hidden there
    assert (term[..., 0] == 0).all()


def test_match_distance_term_closed_form_and_the_proposal_it_shapes(monkeypatch):
    """-|c_m - (p + v)|^2 / (2 tau^2) per real slot for a file visible at t-1 (tau_h for a hidden
    one, the short way round with wrap_x), 0 for the null slot and inactive files; filter_step's
    log q(m) is that of shape_match_logits(learned logits, term)."""
    from torchrl_swb.filter import shape_match_logits

    tau, tau_h = 0.1, 0.5
    m = SWBWorldModel(CFG, FilterConfig(match_distance_scale=tau, match_distance_scale_hidden=tau_h, wrap_x=True))
    files = m.init_belief([1], 1)["files"].clone()  # N = 3
    files["id"] = torch.tensor([1, 2, 0]).view(1, 1, 3)
    files["visible"] = torch.tensor([True, False, False]).view(1, 1, 3)
    files["position"] = torch.tensor([[0.95, 0.0], [0.0, 0.5], [0.3, 0.3]]).view(1, 1, 3, 2)
    files["velocity"] = torch.tensor([[0.04, 0.0], [0.0, -0.1], [0.0, 0.0]]).view(1, 1, 3, 2)
    box = torch.zeros(1, CFG.num_slots + 1, 4)
    box[0, 1:, :2] = torch.tensor([[-0.99, 0.0], [0.0, 0.4], [0.5, 0.5], [0.2, -0.2]])
    term = m.belief_filter().match.distance_term(files, box)[0, 0]  # [N, M+1]
    assert (term[:, 0] == 0).all() and (term[2] == 0).all()
    # file 0 is predicted at (0.99, 0): (-0.99, 0) is 0.02 away round the border
    d0 = torch.tensor([0.02**2, 0.99**2 + 0.4**2, 0.49**2 + 0.5**2, 0.79**2 + 0.2**2])
    d1 = torch.tensor([0.99**2 + 0.4**2, 0.0, 0.5**2 + 0.1**2, 0.2**2 + 0.6**2])  # file 1 (hidden) at (0, 0.4)
    torch.testing.assert_close(term[0, 1:], -d0 / (2 * tau**2))
    torch.testing.assert_close(term[1, 1:], -d1 / (2 * tau_h**2))
    # anisotropic for a hidden file: tau_h along x, tau_y along y; the visible file's term unchanged
    tau_y = 1.0
    m.filter_config = m.filter_config.replace(match_distance_scale_hidden=(tau_h, tau_y))
    aniso = m.belief_filter().match.distance_term(files, box)[0, 0]
    dx2 = torch.tensor([0.99**2, 0.0, 0.5**2, 0.2**2])
    dy2 = torch.tensor([0.4**2, 0.0, 0.1**2, 0.6**2])
    torch.testing.assert_close(aniso[1, 1:], -dx2 / (2 * tau_h**2) - dy2 / (2 * tau_y**2))
    torch.testing.assert_close(aniso[0], term[0])
    # the proposal filter_step samples from
    m = SWBWorldModel(CFG, FilterConfig(match_distance_scale=tau))
    fixed = torch.randn(CFG.num_slots + 1, generator=torch.Generator().manual_seed(3))
    monkeypatch.setattr(m.matcher, "forward", lambda fvec, u: fixed.expand(*fvec.shape[:-1], -1).clone())
    import torchrl_swb.filter as filter_module
    real_select, seen = filter_module.select_top_m, {}

    def select(*a, **k):
        seen["slots"] = real_select(*a, **k)
        return seen["slots"]

    monkeypatch.setattr(filter_module, "select_top_m", select)
    b = m.init_belief([2], 3)
    b["files", "id"][..., 0] = 1
    b["files", "visible"][..., 0] = True
    b["files", "position"][..., 0, :] = torch.tensor([0.2, -0.1])
    with torch.no_grad():
        _, out = m.filter_step(b, sprite_frames(1)[:, 0], generator=torch.Generator().manual_seed(0))
    term = m.belief_filter().match.distance_term(gather_particles(b["files"], out.ancestors), seen["slots"].box)
    q = shape_match_logits(fixed.expand_as(term), term)
    assert not torch.allclose(q[..., 0, :], fixed.log_softmax(-1).expand_as(q[..., 0, :]))  # file 0 is shaped
    torch.testing.assert_close(q[..., 1:, :], fixed.log_softmax(-1).expand_as(q[..., 1:, :]))  # inactive: not
    # without match_exclusive the draw is kept: log q(m) is the shaped proposal's at the draw
    assert torch.isfinite(out.log_q_match_files).all()
    gap = (out.log_q_match_files.unsqueeze(-1) - q).abs().min(-1).values  # log q(m) is one of q's entries
    assert (gap < 1e-4).all()
    for bad in (dict(match_distance_scale=-1.0), dict(match_distance_scale_hidden=-0.1),
                dict(match_distance_scale_hidden=(0.5, -0.5))):
        with pytest.raises(ValueError, match=next(iter(bad))):
            FilterConfig(**bad)


def test_match_carried_first_gives_a_contested_slot_to_the_carried_file():
    """exclusive_matches with priority: visible-at-t-1 (2) beats hidden (1) beats inactive (0)
    whatever the logits; equal priorities fall back to the logits."""
    from torchrl_swb.model import exclusive_matches

    m = torch.tensor([[1, 1, 1], [2, 2, 0]])
    logits = torch.zeros(2, 3, 4)
    logits[..., 1] = torch.tensor([9.0, 5.0, 1.0])  # file 0 likes slot 1 most
    logits[..., 2] = torch.tensor([1.0, 3.0, 0.0])
    assert exclusive_matches(m, logits).tolist() == [[1, 0, 0], [0, 2, 0]]
    prio = torch.tensor([[0, 1, 2], [1, 1, 0]])
    assert exclusive_matches(m, logits, priority=prio).tolist() == [[0, 0, 1], [0, 2, 0]]
    files = SWBWorldModel(CFG).init_belief([1], 1)["files"].clone()
    files["id"] = torch.tensor([1, 2, 0]).view(1, 1, 3)
    files["visible"] = torch.tensor([False, True, False]).view(1, 1, 3)
    assert MatchStage.priority(files).tolist() == [[[1, 2, 0]]]


def test_imagination_keeps_appearance_holds_a_hidden_files_look_and_scores_reentry_as_before(monkeypatch):
    """A file hidden at t-1 and imagined at t keeps depth, scale and what (to float precision);
    with the switch off they move. The density of a file that re-emerges is the learned prior's
    either way: same draws, same object term for files that were visible or re-emerge."""
    px = sprite_frames(2)
    torch.manual_seed(0)
    base = SWBWorldModel(CFG.replace(null_slot_invisible=False))
    keep = SWBWorldModel(CFG.replace(null_slot_invisible=False), FilterConfig(imagination_keeps_appearance=True))
    keep.load_state_dict(base.state_dict())
    for w in base.prior.parameters():  # the prior's residuals must not be 0 for "moves" to show
        w.data.normal_(0.0, 0.3)
    keep.load_state_dict(base.state_dict())
    b0 = base.init_belief([2], 3)
    with torch.no_grad():
        b0, _ = base.filter_step(b0, px[:, 0], generator=torch.Generator().manual_seed(0))
        b0["files", "id"] = torch.arange(1, CFG.num_files + 1).expand_as(b0["files", "id"]).clone()
        b0["files", "visible"] = torch.rand(b0["files", "visible"].shape, generator=torch.Generator().manual_seed(2)) < 0.5
        b0["files", "scale"] = b0["files", "scale"].clamp(min=0.1)  # inside (min_scale, max_scale) for every file
        na, a = base.filter_step(b0, px[:, 1], generator=torch.Generator().manual_seed(1))
        nb, b = keep.filter_step(b0, px[:, 1], generator=torch.Generator().manual_seed(1))
    prev = gather_particles(b0["files"], a.ancestors)
    imagined = ~prev["visible"] & ~nb["files", "visible"]
    assert imagined.any()
    for key in ("what", "depth", "scale"):
        torch.testing.assert_close(nb["files", key][imagined], prev[key][imagined], atol=1e-3, rtol=0)
        assert not torch.allclose(na["files", key][imagined], prev[key][imagined], atol=1e-3)
    assert torch.equal(na["files", "visible"], nb["files", "visible"])
    torch.testing.assert_close(a.log_ratio_obj, b.log_ratio_obj)
