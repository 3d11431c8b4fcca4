"""The prior refit on visible transitions (torchrl_swb/refit.py)."""
import pytest
import torch

from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.refit import collect_visible_transitions, refit_prior

from test_model import sprite_frames

CFG = SWBConfig.tiny(null_slot_invisible=True)
FILTER = FilterConfig(visibility_from_match=True)  # an untrained model's files are visible where matched


@pytest.fixture(scope="module")
def frames():
    return sprite_frames(T=8, n=6)


def test_transitions_are_visible_at_t_minus_1_and_their_z_is_the_files_state(frames):
    torch.manual_seed(0)
    m = SWBWorldModel(CFG, FILTER)
    data = collect_visible_transitions(m, frames, num_particles=2, progress=False)
    assert data.batch_size[0] > 0
    files, z = data["files"], data["z"]
    assert files["visible"].all() and (files["id"] > 0).all()
    moved = data["visible_next"]
    assert moved.any()
    # z's velocity is a step of at most 0.5 per axis, the scale part inverts the squashing into (min, max)
    assert (z[moved][:, 3:5].abs() <= 0.5).all()
    lo, hi = CFG.min_scale, CFG.max_scale
    assert ((lo + (hi - lo) * torch.sigmoid(z[:, 1:3])) <= hi).all()


def test_refit_lowers_the_held_out_nll_and_changes_only_the_prior(frames):
    torch.manual_seed(0)
    m = SWBWorldModel(CFG, FILTER)
    others = {k: v.clone() for k, v in m.state_dict().items() if not k.startswith("prior.")}
    prior0 = {k: v.clone() for k, v in m.state_dict().items() if k.startswith("prior.")}
    report = refit_prior(m, frames, iterations=150, batch_size=256, lr=3e-3, progress=False)
    assert report["after"] < report["before"] - 1.0, report
    state = m.state_dict()
    assert all(torch.equal(state[k], v) for k, v in others.items())
    assert any(not torch.equal(state[k], v) for k, v in prior0.items())
    assert m.training  # the model's mode is restored (it was built in training mode)


@pytest.mark.parametrize("bad, match", [(dict(iterations=-1), "iterations"), (dict(batch_size=0), "batch_size"),
                                        (dict(holdout=1.0), "holdout")])
def test_bad_arguments_are_refused(frames, bad, match):
    m = SWBWorldModel(CFG, FILTER)
    with pytest.raises(ValueError, match=match):
        refit_prior(m, frames, progress=False, **bad)
    with pytest.raises(ValueError, match="pixels"):
        collect_visible_transitions(m, frames[0], progress=False)
