"""The branch motion prior: a hidden file's position from one of B learned trajectories (not in the paper)."""
import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from torchrl_swb import keys
from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.filter import hidden_files
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.nn.dynamics import BranchMotion, FileStats
from torchrl_swb.refit import fit_branch_motion, motion_nll, motion_windows, with_branch_motion

from test_model import sprite_frames

CFG = SWBConfig.tiny()


def manual_window_nll(motion: BranchMotion, y: torch.Tensor, a: int) -> torch.Tensor:
    """-log Σ_b π_b Π_{t > a} N(y_t; μ^b_t, σ^b_t) of one window ``y [L, 2]`` hidden from step a,
    rolled branch by branch with the module's layers and torch.distributions.Normal."""
    B, C = motion.branches, motion.hidden_dim
    zero_b = torch.zeros(B)
    h = torch.zeros(1, C)
    for t in range(a):
        h = motion.cell(torch.cat((y[t], torch.ones(1), zero_b)).unsqueeze(0), h)
    h = motion.cell(torch.cat((y[a], torch.zeros(1), zero_b)).unsqueeze(0), h)
    log_pi = motion.branch_head(h)[0].log_softmax(-1)
    terms = []
    for b in range(B):
        e = F.one_hot(torch.tensor(b), B).float()
        hb, mu, lp = h, y[a], torch.zeros(())
        for t in range(a + 1, len(y)):
            out = motion.step_head(torch.cat((hb[0], e))) + motion.branch_offset[b]
            mu = mu + out[:2]
            sigma = F.softplus(out[2:]) + motion.min_std
            lp = lp + torch.distributions.Normal(mu, sigma).log_prob(y[t]).sum()
            hb = motion.cell(torch.cat((mu, torch.zeros(1), e)).unsqueeze(0), hb)
        terms.append(log_pi[b] + lp)
    return -torch.logsumexp(torch.stack(terms), 0)


def test_motion_nll_is_the_exact_marginal_over_the_branches():
    """The fit's objective (the filter's own ``update`` run over a window) equals the closed-form
    mixture likelihood of the span, rolled here one branch at a time with Normal densities."""
    torch.manual_seed(0)
    motion = BranchMotion(3, hidden_dim=5, mlp_dim=7)
    W, L = 4, 8
    y = torch.randn(W, L, 2) * 0.3
    hide = torch.tensor([1, 2, 4, 6])
    alive = torch.ones(W, L, dtype=torch.bool)
    alive[3, 7:] = False  # the last window ends one step early
    with torch.no_grad():
        got = motion_nll(motion, y, alive, hide)
        want = sum(manual_window_nll(motion, y[w, : int(alive[w].sum())], int(hide[w])) for w in range(W))
        scored = sum(int(alive[w].sum()) - int(hide[w]) - 1 for w in range(W))
    torch.testing.assert_close(got, want / (2 * scored), rtol=1e-5, atol=1e-6)


def two_branch_motion(p_up: float, dy: float = 0.03, std: float = 0.01) -> BranchMotion:
    """A hand-set prior: branch 0 steps (0.04, -dy), branch 1 (0.04, +dy) whatever the state (the
    GRU's weights are 0, so its state stays 0), with std ``std`` per axis; π = (p_up, 1 - p_up)."""
    motion = BranchMotion(2, hidden_dim=4, mlp_dim=2, min_std=0.0)
    with torch.no_grad():
        for p in motion.parameters():
            p.zero_()
        first, last = motion.step_head[0], motion.step_head[2]
        first.weight[0, 4] = first.weight[1, 5] = 1.0  # unit b is on for branch b: CELU(1) = 1
        raw = math.log(math.expm1(std))
        last.weight[:, 0] = torch.tensor([0.04, -dy, 0.0, 0.0])
        last.weight[:, 1] = torch.tensor([0.04, dy, 0.0, 0.0])
        last.weight[:2] /= F.celu(torch.tensor(1.0))
        last.bias[2:] = raw
        motion.branch_head.bias.copy_(torch.tensor([math.log(p_up), math.log(1 - p_up)]))
    return motion


def test_hidden_files_pick_a_branch_by_its_prior_and_stay_on_it():
    """Through the filter's sample stage (mixture of the branches' posterior given each file's own
    path), P paths of a hidden file take branch "up" with probability π_up (binomial, 5 standard
    errors) and never change branch; their x follows the branch mean (0.04 a step)."""
    torch.manual_seed(0)
    P, steps, p_up = 4000, 8, 0.3
    model = SWBWorldModel(CFG.replace(branch_motion=2, branch_motion_dim=4), FilterConfig())
    model.branch_motion = two_branch_motion(p_up)
    stage = model.belief_filter().sample
    motion = model.branch_motion
    files = model.init_belief((P,), 1)[keys.FILES]  # [P, 1, N]
    N = files.batch_size[-1]
    on = torch.zeros(P, 1, N, dtype=torch.bool)
    on[..., 0] = True
    start = torch.tensor([-0.5, 0.0]).expand(P, 1, N, 2).clone()
    state = motion.update(start, on, files[keys.BRANCH_MOTION], was_visible=~on, was_hidden=~on, active=on)
    state = motion.update(start, ~on & on, state, was_visible=on, was_hidden=~on, active=on)  # just hidden
    files[keys.ID] = on.long()
    files[keys.VISIBLE] = torch.zeros_like(on)
    files[keys.POSITION], files[keys.BRANCH_MOTION] = start, state
    Dobj = 5 + CFG.what_dim + CFG.dynamics_dim
    base = FileStats(torch.zeros(P, 1, N, Dobj), torch.ones(P, 1, N, Dobj), torch.full((P, 1, N), -20.0))
    g = torch.Generator().manual_seed(1)
    ys = []
    with torch.no_grad():
        for _ in range(steps):
            assert hidden_files(files)[..., 0].all()
            prior = stage.motion_prior(base, files)
            s = stage.draw(prior, None, files[keys.POSITION], generator=g)
            assert not s.visible[..., 0].any()
            new = motion.update(s.position, s.visible, files[keys.BRANCH_MOTION], was_visible=files[keys.VISIBLE] & on,
                                was_hidden=hidden_files(files), active=on)
            files[keys.POSITION], files[keys.BRANCH_MOTION] = s.position, new
            ys.append(s.position[:, 0, 0])
    path = torch.stack(ys, 1)  # [P, steps, 2]
    up = path[:, -1, 1] < 0
    share = up.float().mean().item()
    assert abs(share - p_up) < 5 * math.sqrt(p_up * (1 - p_up) / P), share
    k = torch.arange(1, steps + 1)
    branch_y = torch.where(up[:, None], -0.03 * k, 0.03 * k)  # the mean path of the branch it ends on
    assert (path[..., 1] - branch_y).abs().amax().item() < 0.05  # 5 σ: no path changes branch
    torch.testing.assert_close(path[:, -1, 0].mean(), torch.tensor(-0.5 + 0.04 * steps), atol=2e-3, rtol=0)


def split_runs(E: int, T: int, seed: int) -> TensorDict:
    """Runs [E, T, 1] as collect_file_runs writes them: a point moves right 0.04 a step from x in
    [-0.8, -0.6] at y = 0; when it passes x = -0.3 it ramps 0.04 a step up or down (probability 1/2
    each) for 5 steps, then runs on level. Always seen."""
    g = torch.Generator().manual_seed(seed)
    x = -0.8 + 0.2 * torch.rand(E, 1, generator=g) + 0.04 * torch.arange(T)
    sign = torch.where(torch.rand(E, 1, generator=g) < 0.5, -1.0, 1.0)
    ramp = ((x - -0.3) / 0.04).clamp(0, 5)
    y = sign * 0.04 * ramp
    pos = torch.stack((x, y), -1).unsqueeze(2)  # [E, T, 1, 2]
    ids = torch.ones(E, T, 1, dtype=torch.long)
    return TensorDict({keys.ID: ids, keys.VISIBLE: torch.ones(E, T, 1, dtype=torch.bool), keys.POSITION: pos},
                      batch_size=[E, T, 1])


def fitted(branches: int, runs: TensorDict) -> tuple[SWBWorldModel, dict]:
    torch.manual_seed(0)
    model = with_branch_motion(SWBWorldModel(CFG), branches, 16)
    report = fit_branch_motion(model, None, runs=runs, iterations=250, window=20, batch_size=64, lr=3e-3,
                               outlier=0.0, progress=False)  # the synthetic runs hold no jumps
    return model, report


def test_the_fitted_prior_imagines_both_sides_of_a_split():
    """Fitted on the filter-like runs of a world that splits, B = 3 branches explain held-out spans
    better than one (held-out nll lower by > 0.5 nats per coordinate), and from a point hidden
    before the split its branches end on both lanes: each lane (y = ±0.2 within 0.06) carries
    >= 0.25 of the prior's weight after 17 steps."""
    runs = split_runs(400, 20, seed=0)
    one, r1 = fitted(1, runs)
    three, r3 = fitted(3, runs)
    assert r3["after"] < r3["before"] - 1.0, r3
    assert r3["after"] < r1["after"] - 0.5, (r1, r3)
    motion = three.branch_motion
    test = split_runs(50, 20, seed=1)[keys.POSITION][:, :, 0]  # [E, T, 2]
    with torch.no_grad():
        state = torch.zeros(50, 3, motion.state_dim)
        on = torch.ones(50, dtype=torch.bool)
        for t in range(3):  # seen at 0, 1; hidden from 2 (x <= -0.52: before the split)
            vis = torch.full((50,), t < 2)
            state = motion.update(test[:, t], vis, state, was_visible=torch.full((50,), 0 < t <= 2),
                                  was_hidden=torch.zeros(50, dtype=torch.bool), active=on)
        log_pi = state[..., -1].clone()
        for _ in range(17):  # open loop to t = 19 (x >= -0.04: past the split and its ramp)
            state = motion.update(test[:, 0], ~on, state, was_visible=~on, was_hidden=on, active=on)
        pi, y = log_pi.softmax(-1), state[..., motion.hidden_dim + 1]
    for lane in (-0.2, 0.2):
        weight = (pi * ((y - lane).abs() < 0.06)).sum(-1)  # [E]
        assert weight.mean() >= 0.25, (lane, weight.mean(), y[:3], pi[:3])


def test_motion_windows_bridge_short_gaps_and_cut_at_long_ones():
    """One slot: seen 0-2, a 2-step gap (bridged, interpolated), seen 5-6, a 4-step gap (cut),
    seen 11-13; and a one-id change at 13 (a new stretch)."""
    T = 15
    vis = torch.zeros(1, T, 1, dtype=torch.bool)
    for t in (0, 1, 2, 5, 6, 11, 12, 13, 14):
        vis[0, t, 0] = True
    ids = torch.ones(1, T, 1, dtype=torch.long)
    ids[0, 14, 0] = 2
    pos = torch.stack((torch.arange(T) * 0.1, torch.zeros(T)), -1).view(1, T, 1, 2)
    pos[0, 3:5] = 9.0  # what the filter imagined in the gap: replaced by the interpolation
    runs = TensorDict({keys.ID: ids, keys.VISIBLE: vis, keys.POSITION: pos}, batch_size=[1, T, 1])
    p, alive = motion_windows(runs, 10, bridge=2)
    assert alive.sum(1).tolist() == [7, 3]
    torch.testing.assert_close(p[0, :7, 0], torch.arange(7) * 0.1)
    torch.testing.assert_close(p[1, :3, 0], torch.tensor([1.1, 1.2, 1.3]))
    p, alive = motion_windows(runs, 10, bridge=1)
    assert alive.sum(1).tolist() == [3, 3]  # the 2-step gap now cuts, and 5-6 is too short


def test_the_filter_runs_the_branch_motion_and_keeps_its_state():
    """In filter steps, every file hidden at t - 1 and hidden at t sits at a draw from its branch
    mixture: within 6 σ of one branch mean; the state entry follows ``BranchMotion.update``; a model
    without it has no entry."""
    px = sprite_frames(2)
    torch.manual_seed(0)
    model = SWBWorldModel(CFG.replace(null_slot_invisible=False, branch_motion=3, branch_motion_dim=6))
    for w in model.branch_motion.parameters():
        w.data.normal_(0.0, 0.3)
    assert keys.BRANCH_MOTION not in SWBWorldModel(CFG).init_belief([2], 3)[keys.FILES].keys()
    b0 = model.init_belief([2], 3)
    with torch.no_grad():
        b0, _ = model.filter_step(b0, px[:, 0], generator=torch.Generator().manual_seed(0))
        b0["files", "id"] = torch.arange(1, CFG.num_files + 1).expand_as(b0["files", "id"]).clone()
        b0["files", "visible"] = torch.rand(b0["files", "visible"].shape, generator=torch.Generator().manual_seed(2)) < 0.5
        b0["files", keys.BRANCH_MOTION] = torch.randn(b0["files", keys.BRANCH_MOTION].shape) * 0.3
        nb, out = model.filter_step(b0, px[:, 1], generator=torch.Generator().manual_seed(1))
        from torchrl_swb.belief import gather_particles
        prev = gather_particles(b0["files"], out.ancestors)
        motion = model.branch_motion
        imagined = ~prev["visible"] & ~nb["files", "visible"] & (nb["files", "id"] > 0)
        assert imagined.any()
        _, loc, scale = motion.next_position(prev[keys.BRANCH_MOTION])
        z = ((nb["files", "position"].unsqueeze(-2) - loc) / scale).abs().amax(-1).amin(-1)  # nearest branch
        assert (z[imagined] < 6).all(), z[imagined]
        was_visible = prev["visible"] & (prev["id"] > 0)
        state = motion.update(nb["files", "position"], nb["files", "visible"], prev[keys.BRANCH_MOTION],
                              was_visible=was_visible, was_hidden=hidden_files(prev), active=nb["files", "id"] > 0)
        torch.testing.assert_close(nb["files", keys.BRANCH_MOTION], state)


def test_with_branch_motion_keeps_the_weights_saves_and_refuses_bad_input(tmp_path):
    torch.manual_seed(0)
    base = SWBWorldModel(CFG)
    model = with_branch_motion(base, 3, 5)
    assert (model.config.branch_motion, model.config.branch_motion_dim) == (3, 5) and base.branch_motion is None
    for k, v in base.state_dict().items():
        assert torch.equal(model.state_dict()[k], v), k
    back = SWBWorldModel.load(model.save(tmp_path / "m.pt"))
    for k, v in model.branch_motion.state_dict().items():
        assert torch.equal(back.branch_motion.state_dict()[k], v)
    assert "branch_motion" in model.config.departures()
    runs = split_runs(4, 6, seed=0)
    with pytest.raises(ValueError, match="branch motion"):
        fit_branch_motion(base, None, runs=runs)
    with pytest.raises(ValueError, match="window"):
        fit_branch_motion(model, None, runs=runs, window=2)
    with pytest.raises(ValueError, match="branch_motion"):
        SWBConfig.tiny(branch_motion=-1)
    with pytest.raises(ValueError, match="branches"):
        with_branch_motion(base, 0)
    with pytest.raises(ValueError, match="state"):
        model.branch_motion.update(torch.zeros(2, 2), torch.ones(2, dtype=torch.bool), torch.zeros(2, 3, 4),
                                   was_visible=torch.ones(2, dtype=torch.bool), was_hidden=torch.zeros(2, dtype=torch.bool),
                                   active=torch.ones(2, dtype=torch.bool))
