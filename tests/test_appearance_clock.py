"""The appearance clock: a hidden file's `what` from a learned recurrent predictor (not in the paper)."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_swb import keys
from torchrl_swb.belief import gather_particles
from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.nn.dynamics import AppearanceClock
from torchrl_swb.refit import _clock_windows, clock_nll, fit_appearance_clock, with_appearance_clock

from test_model import sprite_frames

CFG = SWBConfig.tiny()


def alternating_runs(E: int, T: int, *, period: int, what_dim: int, seed: int) -> tuple[TensorDict, torch.Tensor]:
    """Runs [E, T, 2] as collect_file_runs writes them: file n of episode e is born at t = 0 and
    alternates between the two `what` vectors of its pair every ``period`` steps (random pair of
    three, random phase and age); visible for its first 8-13 steps, hidden after (the filter then
    holds the last `what` seen). Also the true `what` schedule [E, T, 2, D]."""
    g = torch.Generator().manual_seed(seed)
    pairs = torch.randn(3, 2, what_dim, generator=torch.Generator().manual_seed(99))
    pair = torch.randint(3, (E, 2), generator=g)
    age0 = torch.randint(2 * period, (E, 2), generator=g)
    t = torch.arange(T).view(1, T, 1)
    phase = ((t + age0[:, None]) // period) % 2  # [E, T, 2]
    truth = pairs[pair[:, None].expand(E, T, 2), phase]  # [E, T, 2, D]
    seen_for = torch.randint(8, 14, (E, 2), generator=g)
    visible = t < seen_for[:, None]
    last = (seen_for - 1).clamp_max(T - 1)
    held = truth.gather(1, last[:, None, :, None].expand(E, 1, 2, what_dim)).expand_as(truth)
    what = torch.where(visible.unsqueeze(-1), truth, held)
    ids = torch.tensor([1, 2]).expand(E, T, 2).clone()
    runs = TensorDict({keys.ID: ids, keys.VISIBLE: visible, keys.WHAT: what}, batch_size=[E, T, 2])
    return runs, truth


def open_loop_accuracy(clock, runs, truth, pairs_of) -> float:
    """Share of hidden steps at which the clock's imagined `what` is nearer the true vector than its partner."""
    what, vis = runs[keys.WHAT], runs[keys.VISIBLE]
    E, T, N, D = what.shape
    state, prev = what.new_zeros(E, N, clock.hidden_dim), what[:, 0]
    hits, total = 0, 0
    with torch.no_grad():
        for t in range(T - 1):
            x = torch.where(vis[:, t, :, None], what[:, t], prev)
            state = clock.update(x, vis[:, t], state)
            prev = clock.predict(state, x)
            hid = ~vis[:, t + 1]
            right, wrong = truth[:, t + 1], pairs_of(truth[:, t + 1])
            ok = (prev - right).norm(dim=-1) < (prev - wrong).norm(dim=-1)
            hits, total = hits + int(ok[hid].sum()), total + int(hid.sum())
    return hits / total


def test_the_clock_learns_an_alternation_and_imagines_it_open_loop():
    """Trained on runs whose `what` alternates every 3 steps (targets only where visible), the clock
    keeps the alternation going through the hidden steps: its imagined `what` is the current vector
    of the pair on >= 90 % of 12-17 hidden steps of held-out runs, where holding the last `what` seen
    (the filter without the clock) is right on about half."""
    torch.manual_seed(0)
    D, P = 4, 3
    model = with_appearance_clock(SWBWorldModel(CFG.replace(what_dim=D)), 16)
    runs, _ = alternating_runs(200, 25, period=P, what_dim=D, seed=0)
    report = fit_appearance_clock(model, None, runs=runs, iterations=300, window=25, batch_size=64, lr=3e-3,
                                  progress=False)
    assert report["after"] < report["before"] - 1.0, report
    test, truth = alternating_runs(100, 25, period=P, what_dim=D, seed=1)
    pairs = torch.randn(3, 2, D, generator=torch.Generator().manual_seed(99))

    def partner(v):  # the other vector of v's pair
        d = (v[..., None, None, :] - pairs).norm(dim=-1)  # [..., 3, 2]
        idx = d.flatten(-2).argmin(-1)
        return pairs.flatten(0, 1)[idx ^ 1]

    acc = open_loop_accuracy(model.appearance_clock, test, truth, partner)
    held = test[keys.WHAT][~test[keys.VISIBLE]]
    held_acc = float(((held - truth[~test[keys.VISIBLE]]).norm(dim=-1) < 1e-6).float().mean())
    assert 0.3 < held_acc < 0.7, held_acc
    assert acc >= 0.9, (acc, report)


def test_a_hidden_file_imagines_the_clocks_appearance_and_its_clock_keeps_running():
    """A file hidden at t-1 and imagined at t takes the clock's prediction from its state and `what`
    of t-1 as its `what` (depth and scale held as without a clock); every active file's clock state
    is then updated with its new `what` and visibility; a model without a clock has no such entry."""
    px = sprite_frames(2)
    torch.manual_seed(0)
    model = SWBWorldModel(CFG.replace(null_slot_invisible=False, appearance_clock_dim=6),
                          FilterConfig(imagination_keeps_appearance=True))
    for w in model.appearance_clock.parameters():
        w.data.normal_(0.0, 0.3)
    b0 = model.init_belief([2], 3)
    assert keys.APPEARANCE_CLOCK not in SWBWorldModel(CFG).init_belief([2], 3)[keys.FILES].keys()
    with torch.no_grad():
        b0, _ = model.filter_step(b0, px[:, 0], generator=torch.Generator().manual_seed(0))
        b0["files", "id"] = torch.arange(1, CFG.num_files + 1).expand_as(b0["files", "id"]).clone()
        b0["files", "visible"] = torch.rand(b0["files", "visible"].shape, generator=torch.Generator().manual_seed(2)) < 0.5
        b0["files", "scale"] = b0["files", "scale"].clamp(min=0.1)
        b0["files", keys.APPEARANCE_CLOCK] = torch.randn(b0["files", keys.APPEARANCE_CLOCK].shape)
        nb, out = model.filter_step(b0, px[:, 1], generator=torch.Generator().manual_seed(1))
        prev = gather_particles(b0["files"], out.ancestors)
        clock = model.appearance_clock
        imagined = ~prev["visible"] & ~nb["files", "visible"] & (nb["files", "id"] > 0)
        assert imagined.any()
        want = clock.predict(prev[keys.APPEARANCE_CLOCK], prev["what"])
        torch.testing.assert_close(nb["files", "what"][imagined], want[imagined], atol=1e-3, rtol=0)
        assert not torch.allclose(prev["what"][imagined], want[imagined], atol=1e-2)  # it did change the look
        for key in ("depth", "scale"):
            torch.testing.assert_close(nb["files", key][imagined], prev[key][imagined], atol=1e-3, rtol=0)
        active = nb["files", "id"] > 0
        state = clock.update(nb["files", "what"], nb["files", "visible"], prev[keys.APPEARANCE_CLOCK],
                             reset=prev["id"] == 0, active=active)
        torch.testing.assert_close(nb["files", keys.APPEARANCE_CLOCK], state)


def test_clock_update_resets_new_files_and_zeroes_inactive_ones():
    torch.manual_seed(0)
    clock = AppearanceClock(3, hidden_dim=4)
    what, state = torch.randn(2, 3, 3), torch.randn(2, 3, 4)
    vis = torch.tensor([[True, False, True], [False, True, True]])
    reset = torch.tensor([[True, False, False], [False, False, True]])
    active = torch.tensor([[True, True, False], [True, True, True]])
    out = clock.update(what, vis, state, reset=reset, active=active)
    fresh = clock.update(what, vis, torch.zeros_like(state))
    kept = clock.update(what, vis, state)
    torch.testing.assert_close(out[reset & active], fresh[reset & active])
    torch.testing.assert_close(out[~reset & active], kept[~reset & active])
    assert (out[~active] == 0).all()
    with pytest.raises(ValueError, match="state"):
        clock.update(what, vis, torch.zeros(2, 3, 5))
    with pytest.raises(ValueError, match="visible"):
        clock.update(what, vis.float(), state)


def test_clock_windows_follow_each_life_from_its_birth():
    """Two lives in one slot (ids 1 then 2) and a one-step life (dropped): rows from each birth."""
    ids = torch.tensor([[1, 1, 1, 2, 2, 0, 3]]).unsqueeze(-1)  # [E=1, T=7, N=1]
    vis = torch.tensor([[1, 0, 1, 1, 1, 0, 1]], dtype=torch.bool).unsqueeze(-1)
    what = torch.arange(7.0).view(1, 7, 1, 1)
    runs = TensorDict({keys.ID: ids, keys.VISIBLE: vis, keys.WHAT: what}, batch_size=[1, 7, 1])
    w, v, alive = _clock_windows(runs, 4)
    assert w[..., 0].tolist() == [[0, 1, 2, 3], [3, 4, 5, 6]]
    assert alive.tolist() == [[True, True, True, False], [True, True, False, False]]
    assert v.tolist() == [[True, False, True, False], [True, True, False, False]]


def test_with_appearance_clock_keeps_the_weights_saves_and_refuses_bad_input(tmp_path):
    torch.manual_seed(0)
    base = SWBWorldModel(CFG)
    model = with_appearance_clock(base, 5)
    assert model.config.appearance_clock_dim == 5 and base.appearance_clock is None
    for k, v in base.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k
    path = model.save(tmp_path / "m.pt")
    back = SWBWorldModel.load(path)
    assert back.config.appearance_clock_dim == 5
    for k, v in model.appearance_clock.state_dict().items():
        assert torch.equal(back.appearance_clock.state_dict()[k], v)
    assert "appearance_clock_dim" in model.config.departures()
    with pytest.raises(ValueError, match="appearance clock"):
        fit_appearance_clock(base, None, runs=alternating_runs(4, 6, period=2, what_dim=CFG.what_dim, seed=0)[0])
    with pytest.raises(ValueError, match="window"):
        fit_appearance_clock(model, None, runs=alternating_runs(4, 6, period=2, what_dim=CFG.what_dim, seed=0)[0],
                             window=1)
    with pytest.raises(ValueError, match="appearance_clock_dim"):
        SWBConfig.tiny(appearance_clock_dim=-1)
    with pytest.raises(ValueError, match="hidden_dim"):
        with_appearance_clock(base, 0)


def test_clock_nll_is_the_gaussian_density_of_the_teacher_forced_prediction():
    """With no hidden step and no span the nll is the mean Gaussian nll of each next `what` under
    the prediction from the true history (closed form, via torch.distributions.Normal)."""
    torch.manual_seed(0)
    clock = AppearanceClock(2, hidden_dim=3)
    what = torch.randn(4, 5, 2)
    vis = torch.ones(4, 5, dtype=torch.bool)
    with torch.no_grad():
        got = clock_nll(clock, what, vis, vis, torch.full((4,), 5), torch.full((4,), 5))
        state, total = torch.zeros(4, 3), 0.0
        for t in range(4):
            state = clock.update(what[:, t], vis[:, t], state)
            loc, scale = clock.stats(state, what[:, t])
            total += -torch.distributions.Normal(loc, scale).log_prob(what[:, t + 1]).sum()
    torch.testing.assert_close(got, total / (4 * 4 * 2), rtol=1e-5, atol=1e-6)
