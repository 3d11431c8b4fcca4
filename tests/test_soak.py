"""Long episodes stay bounded (docs/reliability.md): the ``max_hidden_steps`` retirement rule in
closed form (``SampleStage.commit``), a long forced-hidden episode with and without the bounding
settings, and a short soak of ``SWBTransform`` over batched envs with partial resets (the small
version of ``benchmarks/soak.py``, which checks the same properties on the shipped model)."""
import functools
import math
import sys
from pathlib import Path

import pytest
import torch
from torchrl.envs import SerialEnv, TransformedEnv

from torchrl_swb import keys
from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.envs import make_torchrl_env
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.nn.dynamics import FileSample
from torchrl_swb.transform import SWBTransform

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import soak  # noqa: E402  (benchmarks/soak.py: the checks the benchmark and this test share)

CFG = SWBConfig.tiny()
H = 4


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return SWBWorldModel(CFG).eval()


# ------------------------------------------------------------------------------ the rule in closed form
def _sample(visible: torch.Tensor) -> FileSample:
    """A FileSample of batch ``visible.shape`` ([B, K, N]) with the given visibility and fixed values."""
    dims = tuple(visible.shape)
    full = lambda d, v: torch.full((*dims, d), v)  # noqa: E731
    zero = torch.zeros(dims)
    z_obj = full(5 + CFG.what_dim + CFG.dynamics_dim, 0.1)
    return FileSample(visible, z_obj, full(1, 0.1), full(2, 0.1), full(2, 0.05), full(CFG.what_dim, 0.1),
                      full(CFG.dynamics_dim, 0.1), full(2, 0.3), zero, zero, zero)


def _commit_sequence(model, fc, visibility):
    """Commit ``visibility`` (a list of [N] bool lists, one per step) from a fresh belief (B = K = 1):
    the files after every step."""
    stage = model.belief_filter(fc).sample
    belief = model.init_belief([1], 1, filter_config=fc)
    files, next_id = belief[keys.FILES], belief[keys.NEXT_ID]
    out = []
    with torch.no_grad():
        for vis in visibility:
            files, next_id = stage.commit(files, _sample(torch.tensor(vis).view(1, 1, -1)), next_id)
            out.append((files.clone(), next_id.clone()))
    return out


def test_max_hidden_steps_is_validated():
    assert FilterConfig().max_hidden_steps == 0  # the paper: never retire
    assert FilterConfig(max_hidden_steps=60).replace(max_hidden_steps=0).max_hidden_steps == 0
    assert FilterConfig.from_dict(FilterConfig(max_hidden_steps=7).to_dict()).max_hidden_steps == 7
    for bad in (-1, 2.5, True, "10", None):
        with pytest.raises(ValueError, match="max_hidden_steps"):
            FilterConfig(max_hidden_steps=bad)


def test_a_file_hidden_h_plus_one_steps_is_retired_one_hidden_h_steps_is_not(model):
    """N = 3: file 0 always visible; file 1 hidden exactly H steps, then back; file 2 hidden from
    step 1 on, then its object returns. File 2 is retired on its (H + 1)-th hidden step (id 0, state
    and counter reset), takes a new id when seen again; file 1 keeps its id; file 0 is never touched."""
    m = model
    fc = FilterConfig(max_hidden_steps=H)
    T = H + 4
    vis = [[True, True, True]]
    for t in range(1, T):
        vis.append([True, not (1 <= t <= H), t == H + 2])  # file 2: hidden steps 1..H+1, seen at H+2
    steps = _commit_sequence(m, fc, vis)
    ids = [f[keys.ID][0, 0].tolist() for f, _ in steps]
    counters = [f[keys.INVISIBLE_STEPS][0, 0].tolist() for f, _ in steps]
    assert ids[0] == [1, 2, 3]
    for t in range(1, H + 1):  # hidden 1..H steps: kept, counting
        assert ids[t] == [1, 2, 3] and counters[t] == [0, t, t]
    retired = steps[H + 1][0]  # file 2's (H + 1)-th hidden step
    assert ids[H + 1] == [1, 2, 0] and counters[H + 1] == [0, 0, 0]  # file 1 back after H hidden steps: kept
    for key in (keys.POSITION, keys.VELOCITY, keys.WHAT, keys.HIDDEN, keys.SCALE):
        assert (retired[key][0, 0, 2] == 0).all(), key
    assert not retired[keys.VISIBLE][0, 0, 2]
    assert steps[H + 1][1].item() == 4  # next_id is not rewound: the retired id 3 is never handed out again
    assert ids[H + 2] == [1, 2, 4] and counters[H + 2] == [0, 0, 0]  # seen again: a new id
    assert ids[H + 3] == [1, 2, 4] and counters[H + 3] == [0, 0, 1]  # hidden again: counts from 0, kept


def test_retired_file_comes_back_with_a_new_id_and_counts_afresh(model):
    m = model
    fc = FilterConfig(max_hidden_steps=H)
    vis = [[True, False, False]] + [[True, False, False]] * (H + 1) + [[True, True, False]] + [[True, False, False]] * H
    steps = _commit_sequence(m, fc, vis)
    ids = [f[keys.ID][0, 0].tolist() for f, _ in steps]
    assert ids[0] == [1, 0, 0] and ids[H + 2] == [1, 2, 0]  # inactive files are never "hidden": nothing to retire
    vis = [[True, True, False]] + [[True, False, False]] * (H + 1) + [[True, True, False]] + [[True, False, False]] * (H + 1)
    steps = _commit_sequence(m, fc, vis)
    ids = [f[keys.ID][0, 0, 1].item() for f, _ in steps]
    counters = [f[keys.INVISIBLE_STEPS][0, 0, 1].item() for f, _ in steps]
    assert ids[:H + 1] == [2] * (H + 1) and ids[H + 1] == 0  # retired on its (H + 1)-th hidden step
    assert ids[H + 2] == 3 and counters[H + 2] == 0  # back: a new id (3), the counter from 0
    assert ids[H + 3:2 * H + 3] == [3] * H and counters[2 * H + 2] == H and ids[2 * H + 3] == 0
    assert all(i == 1 for i in (f[keys.ID][0, 0, 0].item() for f, _ in steps))  # the visible file: never


def test_visible_files_never_retire_and_zero_means_never(model):
    m = model
    steps = _commit_sequence(m, FilterConfig(max_hidden_steps=1), [[True, True, True]] * 20)
    assert all(f[keys.ID][0, 0].tolist() == [1, 2, 3] for f, _ in steps)
    never = _commit_sequence(m, FilterConfig(), [[True, True, True]] + [[False, False, True]] * 50)
    assert never[-1][0][keys.ID][0, 0].tolist() == [1, 2, 3]
    assert never[-1][0][keys.INVISIBLE_STEPS][0, 0].tolist() == [50, 50, 0]


def test_retirement_applies_per_particle_and_env(model):
    """B = 2, K = 2: only the files whose own counter is past H retire."""
    m = model
    fc = FilterConfig(max_hidden_steps=H)
    stage = m.belief_filter(fc).sample
    files = m.init_belief([2], 2, filter_config=fc)[keys.FILES].clone()
    files[keys.ID] = torch.tensor([1, 2, 3]).expand(2, 2, 3).clone()
    files[keys.INVISIBLE_STEPS] = torch.tensor([[[H, H - 1, 0], [0, H, H + 5]], [[H - 1, 0, H], [H, H, H]]])
    visible = torch.tensor([[[False, False, True], [False, False, True]], [[False, True, False], [True, False, False]]])
    new, _ = stage.commit(files, _sample(visible), torch.full((2, 2), 4))
    expect = [[[0, 2, 3], [1, 0, 3]], [[1, 2, 0], [1, 0, 0]]]
    assert new[keys.ID].tolist() == expect


# ------------------------------------------------------------------------------ a long hidden episode
def _forced_hidden_episode(model, fc, monkeypatch, steps, seen=5):
    """Files matched to a real slot (visible, visibility_from_match) for ``seen`` steps, then to the
    null slot (hidden) for the rest: (max |position| of active files, max invisible_steps) per step."""
    state = {"slot": 1}
    real = model.matcher.forward

    def forced(fvec, u):
        out = torch.full_like(real(fvec, u), -1e3)
        out[..., state["slot"]] = 1e3
        return out

    monkeypatch.setattr(model.matcher, "forward", forced)
    fc = fc.replace(visibility_from_match=True)
    px = torch.randint(0, 256, (1, 32, 32, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(0)
    belief = model.init_belief([1], 2, filter_config=fc)
    pos, inv = [], []
    with torch.no_grad():
        for t in range(steps):
            state["slot"] = 1 if t < seen else 0
            belief, _ = model.filter_step(belief, px, generator=g, filter_config=fc)
            f = belief[keys.FILES]
            active = (f[keys.ID] > 0).unsqueeze(-1)
            pos.append(float((f[keys.POSITION].abs() * active).max()))
            inv.append(int(f[keys.INVISIBLE_STEPS].max()))
    return pos, inv


def test_long_episode_is_bounded_with_the_settings_and_grows_without(model, monkeypatch):
    T = 120
    pos, inv = _forced_hidden_episode(model, FilterConfig(), monkeypatch, T)
    assert inv[-1] == T - 5  # the paper's filter: nothing retires the hidden files
    assert pos[-1] > 2.0 and max(pos[-40:]) > max(pos[:40])  # imagination leaves the world and keeps going
    for fc in (FilterConfig(max_hidden_steps=20), FilterConfig(max_hidden_steps=20, clamp_position=True)):
        pos, inv = _forced_hidden_episode(model, fc, monkeypatch, T)
        assert max(inv) <= 20
        assert max(pos[30:]) == 0.0  # every hidden file retired: nothing left to drift
        if fc.clamp_position:
            assert max(pos) <= 1.0


def test_clamp_alone_bounds_positions_not_the_counter(model, monkeypatch):
    pos, inv = _forced_hidden_episode(model, FilterConfig(clamp_position=True), monkeypatch, 60)
    assert max(pos) <= 1.0 and inv[-1] == 55


# ------------------------------------------------------------------------------ short soak
def test_short_soak_of_the_transform_over_batched_envs_with_partial_resets(model):
    """SWBTransform (tiny model, bounding settings) over a SerialEnv of 3 envs of lengths 7, 11 and
    40 (resets at different times): every step finite, log-weights normalised, ESS in [1, K],
    positions in the world, counters at most H (soak.check_belief on every step's belief); the env
    that does not reset carries its belief from step to step."""
    fc = FilterConfig(max_hidden_steps=H, clamp_position=True)
    K = 3
    factories = [functools.partial(make_torchrl_env, "swb/BranchingSprites-NoSpawn2-v0", image_size=32, max_steps=n)
                 for n in (7, 11, 40)]
    env = TransformedEnv(SerialEnv(3, factories), SWBTransform(model, num_particles=K, seed=0, filter_config=fc))
    try:
        env.set_seed(0)
        td = env.rollout(30, break_when_any_done=False)
    finally:
        env.close()
    belief = td["next", "belief"]
    # |logsumexp| <= 1e-3, not the soak's 1e-4: belief.normalize_log_weights rounds at half an ulp of
    # the unnormalised log-weights (~1e4 nats here), see the xfail test in tests/test_properties.py
    report = soak.check_belief(belief, max_hidden_steps=H, position_bound=1.0, lse_bound=1e-3)
    assert report["finite"] and report["log_weights_normalised"], report
    assert report["invisible_steps_max"] <= H and report["position_abs_max"] <= 1.0
    ess = soak.ess(belief[keys.LOG_WEIGHTS])
    assert ((ess >= 1 - 1e-4) & (ess <= K + 1e-4)).all()
    done = td["next", "done"].squeeze(-1)
    assert done[0].sum() >= 3 and done[1].sum() >= 2 and not done[2].any()  # resets at different times
    assert not math.isnan(report["log_weight_lse_abs_max"])
    for t in range(29):  # env 2 never resets: step t's new belief is the one step t + 1 starts from
        assert (td["next", "belief"][2, t] == td["belief"][2, t + 1]).all()
