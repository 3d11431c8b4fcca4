"""A model's filter settings (model.filter_config, filter_config=) and the filter objects it caches
(torchrl_swb/filter.py): passing a FilterConfig equals setting it, copies run on their own weights."""
import copy
import io
import pickle

import pytest
import torch

from torchrl_swb import keys
from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.filter import carried_velocity
from torchrl_swb.model import SWBWorldModel

from test_model import _force_match, sprite_frames

CFG = SWBConfig.tiny()
N = CFG.num_files

#: settings that each change what the filter does (one per family: geometry, lineage and imagination,
#: proposal and smoothing, visibility, re-entry and appearance)
SETTINGS = [
    FilterConfig(wrap_x=True),
    FilterConfig(hidden_lineage="own", imagination_velocity_std=0.02, invisibility_counter=True),
    FilterConfig(match_distance_scale=0.1, match_distance_scale_hidden=(0.3, 0.6), match_unclaimed_bonus=3.0,
                 velocity_smoothing=0.8),
    FilterConfig(visibility_from_match=True),
    FilterConfig(reentry_velocity_std=(0.3, 0.6), imagination_keeps_appearance=True, clamp_position=True),
]
IDS = ["wrap", "lineage", "proposal", "visibility", "reentry"]


@pytest.fixture(scope="module")
def frames():
    return sprite_frames(3)


def _run(model, px, seed=3, **kw):
    """Filter ``px [B, T, ...]`` from a fresh belief under no_grad: (final belief, [T, B, K] increments)."""
    g = torch.Generator().manual_seed(seed)
    belief = model.init_belief([px.shape[0]], 3, **kw)
    incs = []
    with torch.no_grad():
        for t in range(px.shape[1]):
            belief, out = model.filter_step(belief, px[:, t], generator=g, **kw)
            incs.append(out.log_increment)
    return belief, torch.stack(incs)


# ------------------------------------------------------------------------------ the two configs on a model
def test_config_is_read_only_and_says_where_inference_settings_go():
    m = SWBWorldModel(CFG)
    original = m.config
    with pytest.raises(AttributeError, match="filter_config"):
        m.config = CFG.replace(num_files=5)
    with pytest.raises(AttributeError, match="filter_config"):
        m.config = original  # even the same one: the config is fixed when the model is built
    assert m.config is original
    with pytest.raises(TypeError, match="SWBConfig"):
        SWBWorldModel(CFG.to_dict())


def test_filter_config_defaults_to_the_papers_and_is_settable():
    m = SWBWorldModel(CFG)
    assert m.filter_config == FilterConfig()
    fc = FilterConfig(wrap_x=True)
    m.filter_config = fc
    assert m.filter_config is fc
    assert SWBWorldModel(CFG, fc).filter_config is fc


def test_a_filter_config_the_model_cannot_run_is_refused_and_the_old_one_kept(frames):
    m = SWBWorldModel(CFG)  # trained without match_exclusive
    old = FilterConfig(wrap_x=True)
    m.filter_config = old
    carried_first = FilterConfig(match_carried_first=True)
    with pytest.raises(ValueError, match="match_exclusive"):
        m.filter_config = carried_first
    assert m.filter_config is old
    with pytest.raises(TypeError, match="FilterConfig"):
        m.filter_config = {"wrap_x": True}
    assert m.filter_config is old
    with pytest.raises(ValueError, match="match_exclusive"):
        SWBWorldModel(CFG, carried_first)
    with pytest.raises(ValueError, match="match_exclusive"):
        m.filter_step(m.init_belief([2], 3), frames[:, 0], filter_config=carried_first)
    with pytest.raises(TypeError, match="FilterConfig"):
        m.filter_step(m.init_belief([2], 3), frames[:, 0], filter_config="own")
    assert m.filter_config is old
    exclusive = SWBWorldModel(CFG.replace(match_exclusive=True))
    exclusive.filter_config = carried_first  # a model trained with match_exclusive runs it
    assert exclusive.filter_config is carried_first


def test_belief_filter_is_built_once_per_setting():
    m = SWBWorldModel(CFG)
    fc = FilterConfig(imagination_velocity_std=0.02)
    f = m.belief_filter(fc)
    assert f.filter_config == fc
    assert m.belief_filter(FilterConfig(imagination_velocity_std=(0.02, 0.02))) is f  # an equal config: the same
    assert m.belief_filter(FilterConfig(imagination_velocity_std=0.03)) is not f
    assert m.belief_filter() is m.belief_filter(FilterConfig())
    m.filter_config = fc
    assert m.belief_filter() is f


# ------------------------------------------------------------------------------ passed == set
@pytest.mark.parametrize("fc", SETTINGS, ids=IDS)
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_passing_filter_config_to_filter_step_equals_setting_it(fc, mode, frames):
    torch.manual_seed(0)
    m = getattr(SWBWorldModel(CFG), mode)()
    passed, passed_inc = _run(m, frames, filter_config=fc)
    assert m.filter_config == FilterConfig()  # passing one leaves the model's own alone
    default, default_inc = _run(m, frames)
    m.filter_config = fc
    own, own_inc = _run(m, frames)
    assert set(passed.keys(True)) == set(own.keys(True)) and (passed == own).all()
    assert torch.equal(passed_inc, own_inc)
    assert not torch.equal(passed_inc, default_inc)  # and the setting matters on these frames


def test_wrap_x_passed_to_filter_step_wraps_a_file_past_the_right_border(monkeypatch):
    """Every file at x = 0.9 moving at +0.5, matched to the null slot (so hidden, imagined by the
    untrained prior: velocity ~ N(0.5, 0.1)): with wrap_x passed the same draws land 2 to the left,
    in [-1, 0); by default (and with the model's own setting) past the border, x > 1."""
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(null_slot_invisible=True)).eval()
    _force_match(m, monkeypatch, 0)
    b = m.init_belief([2], 3)
    b["files", keys.ID] = torch.arange(1, N + 1).expand(2, 3, N).clone()
    b[keys.NEXT_ID][:] = N + 1
    b["files", keys.VISIBLE][:] = True
    b["files", keys.POSITION][:] = torch.tensor([0.9, 0.0])
    b["files", keys.VELOCITY][:] = torch.tensor([0.5, 0.0])
    px = sprite_frames(1)[:, 0]
    step = lambda **kw: m.filter_step(b, px, generator=torch.Generator().manual_seed(0), **kw)[0]  # noqa: E731
    with torch.no_grad():
        plain, wrapped = step(), step(filter_config=FilterConfig(wrap_x=True))
    assert not wrapped["files", keys.VISIBLE].any() and (wrapped["files", keys.ID] > 0).all()
    x_plain, x_wrap = plain["files", keys.POSITION][..., 0], wrapped["files", keys.POSITION][..., 0]
    assert (x_plain > 1).all()
    assert ((x_wrap >= -1) & (x_wrap < 0)).all()
    torch.testing.assert_close(x_wrap, x_plain - 2.0)
    torch.testing.assert_close(wrapped["files", keys.POSITION][..., 1], plain["files", keys.POSITION][..., 1])
    m.filter_config = FilterConfig(wrap_x=True)
    with torch.no_grad():
        assert (step() == wrapped).all()


def test_passing_filter_config_to_elbo_equals_setting_it(frames):
    """The trainer passes its filter to elbo(): the ELBO, its terms and every gradient equal those
    of the model with that filter_config set (same seed); the paper's filter gives another ELBO."""
    torch.manual_seed(0)
    m = SWBWorldModel(CFG.replace(visibility_signal="flip")).train()
    fc = FilterConfig(visibility_from_match=True)

    def run(**kw):
        m.zero_grad()
        out = m.elbo(frames, num_particles=3, generator=torch.Generator().manual_seed(4), **kw)
        out.loss.backward()
        return out, {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}

    (passed, g_passed), (default, _) = run(filter_config=fc), run()
    m.filter_config = fc
    own, g_own = run()
    assert torch.equal(passed.terms, own.terms) and torch.equal(passed.loss, own.loss)
    assert g_passed.keys() == g_own.keys() and all(torch.equal(g_passed[k], g_own[k]) for k in g_own)
    assert not torch.equal(passed.terms, default.terms)


def test_passing_filter_config_to_generate_and_init_belief_equals_setting_it(frames):
    torch.manual_seed(0)
    m = SWBWorldModel(CFG).eval()
    fc = FilterConfig(velocity_smoothing=0.8, imagination_velocity_std=0.02, wrap_x=True, clamp_position=True)
    assert keys.VELOCITY_SMOOTH in m.init_belief([2], 3, filter_config=fc)["files"].keys()
    assert keys.VELOCITY_SMOOTH not in m.init_belief([2], 3)["files"].keys()
    belief, _ = _run(m, frames, filter_config=fc)
    gen = lambda **kw: m.generate(belief, 3, generator=torch.Generator().manual_seed(9), **kw)  # noqa: E731
    (passed, frames_passed), (default, _) = gen(filter_config=fc), gen()
    m.filter_config = fc
    own, frames_own = gen()
    assert (passed == own).all() and torch.equal(frames_passed, frames_own)
    assert not torch.equal(passed["files", keys.POSITION], default["files", keys.POSITION])
    assert keys.VELOCITY_SMOOTH in m.init_belief([2], 3)["files"].keys()


# ------------------------------------------------------------------------------ pieces
def test_carried_velocity_is_the_smoothed_mean_iff_the_files_carry_one():
    files = SWBWorldModel(CFG).init_belief([1], 1)["files"].clone()  # no velocity_smooth
    files[keys.VELOCITY] = torch.tensor([[0.1, 0.2], [0.3, -0.4], [-0.5, 0.6]]).view(1, 1, N, 2)
    assert torch.equal(carried_velocity(files), files[keys.VELOCITY])
    # a running sum (x, y, weight): the mean is the sum over the weight; weight 0 (no run yet): the last velocity
    files[keys.VELOCITY_SMOOTH] = torch.tensor([[0.2, -0.4, 0.5], [0.0, 0.0, 0.0], [0.1, 0.1, 1.0]]).view(1, 1, N, 3)
    want = torch.tensor([[0.4, -0.8], [0.3, -0.4], [0.1, 0.1]]).view(1, 1, N, 2)
    torch.testing.assert_close(carried_velocity(files), want)


def test_step_helpers_are_the_same_objects_in_model_and_filter():
    import torchrl_swb.filter as f
    import torchrl_swb.model as m

    for name in ("StepOutput", "exclusive_matches", "shape_match_logits"):
        assert getattr(m, name) is getattr(f, name)
    logits, term = torch.tensor([0.5, -1.0, 2.0]), torch.tensor([0.0, -3.0, 1.0])
    torch.testing.assert_close(f.shape_match_logits(logits, term), (logits + term) - (logits + term).logsumexp(-1))
    with pytest.raises(TypeError):  # no defensive mixture any more
        f.shape_match_logits(logits, term, 0.2)


# ------------------------------------------------------------------------------ copies
def _perturbed_outputs_change(copy_model, original, px, ref):
    """Perturb each child module of ``copy_model`` in turn: its filter's output changes, the
    original's stays ``ref``; the copy is restored after each."""
    saved = {k: v.clone() for k, v in copy_model.state_dict().items()}
    checked = []
    for name, module in copy_model.named_children():
        params = list(module.parameters())
        if not params:
            continue
        with torch.no_grad():
            for p in params:
                p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(1)) * 0.3)
        _, inc = _run(copy_model, px)
        assert not torch.equal(inc, ref), f"changing the copy's {name} changed nothing: its filter uses other weights"
        copy_model.load_state_dict(saved)
        checked.append(name)
    _, inc = _run(original, px)
    assert torch.equal(inc, ref)
    _, inc = _run(copy_model, px)  # restored
    assert torch.equal(inc, ref)
    return checked


def _model_with_cached_filters():
    torch.manual_seed(0)
    m = SWBWorldModel(CFG, FilterConfig(velocity_smoothing=0.5, imagination_velocity_std=0.02)).eval()
    m.belief_filter(FilterConfig(hidden_lineage="own"))  # a second cached filter
    return m


def test_deepcopy_runs_the_same_filter_on_its_own_weights(frames):
    m = _model_with_cached_filters()
    ref_belief, ref = _run(m, frames)  # m's filter is built and cached
    original_filter = m.belief_filter()
    c = copy.deepcopy(m)
    assert m.belief_filter() is original_filter  # the original's cache is untouched
    assert c.config == m.config and c.filter_config == m.filter_config
    for fc in (None, FilterConfig(hidden_lineage="own")):
        assert c.belief_filter(fc).model is c and c.belief_filter(fc).match.matcher is c.matcher
    belief, inc = _run(c, frames)
    assert (belief == ref_belief).all() and torch.equal(inc, ref)
    checked = _perturbed_outputs_change(c, m, frames, ref)
    assert {"encoder", "matcher", "proposal", "glimpse_encoder", "interaction", "prior", "posterior", "rnn",
            "decoder"} <= set(checked)


def test_a_shallow_copy_builds_its_own_filters(frames):
    """copy.copy shares the modules but not the filter cache: the copy's filter reads the copy's
    mode (eval here, while the original trains), so it filters as an eval-mode model does."""
    torch.manual_seed(0)
    m = SWBWorldModel(CFG).train()
    m.belief_filter()
    c = copy.copy(m).eval()
    assert m.training and not c.training
    assert c.belief_filter().model is c and m.belief_filter().model is m
    _, inc = _run(c, frames)
    m.eval()
    _, want = _run(m, frames)  # the same weights in eval mode
    assert torch.equal(inc, want)


def test_a_pickled_model_runs_the_same_filter_on_its_own_weights(frames):
    m = _model_with_cached_filters()
    _, ref = _run(m, frames)
    buf = io.BytesIO()
    torch.save(m, buf)
    buf.seek(0)
    for c in (torch.load(buf, weights_only=False), pickle.loads(pickle.dumps(m))):
        assert c.filter_config == m.filter_config and c.belief_filter().model is c
        _, inc = _run(c, frames)
        assert torch.equal(inc, ref)
        with torch.no_grad():
            c.posterior.mlp[-1].bias.add_(0.5)
        assert not torch.equal(_run(c, frames)[1], ref)
        assert torch.equal(_run(m, frames)[1], ref)


def test_a_state_dict_through_torch_save_into_a_fresh_model_runs_the_same_filter(frames):
    m = _model_with_cached_filters()
    _, ref = _run(m, frames)
    buf = io.BytesIO()
    torch.save(m.state_dict(), buf)
    buf.seek(0)
    torch.manual_seed(1)  # other initial weights
    fresh = SWBWorldModel(m.config, m.filter_config).eval()  # its filter is built (and cached) before the load
    assert not torch.equal(_run(fresh, frames)[1], ref)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    _, inc = _run(fresh, frames)
    assert torch.equal(inc, ref)
    checked = _perturbed_outputs_change(fresh, m, frames, ref)
    assert "matcher" in checked and "prior" in checked


def test_a_replaced_submodule_is_the_one_the_filter_uses(frames):
    m = _model_with_cached_filters()
    _, ref = _run(m, frames)
    head = copy.deepcopy(m.posterior)
    with torch.no_grad():
        head.mlp[-1].bias.add_(0.5)
    m.posterior = head  # e.g. a fine-tuned or refitted head swapped in
    assert not torch.equal(_run(m, frames)[1], ref)
