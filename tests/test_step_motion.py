"""The step motion prior: a mixture over a hidden file's every next step, reading the background
around it (``SWBConfig.branch_motion_kind = "step"``; not in the paper)."""
import math

import pytest
import torch
import torch.distributions as D
import torch.nn.functional as F
from tensordict import TensorDict

from torchrl_swb import keys
from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.nn.dynamics import StepMotion
from torchrl_swb.refit import MOTION_CONTEXT, fit_branch_motion, motion_nll, motion_windows, with_branch_motion

from test_model import sprite_frames

CFG = SWBConfig.tiny(background=True)


def manual_nll(motion: StepMotion, y: torch.Tensor, ctx: torch.Tensor, a: int) -> torch.Tensor:
    """-Σ_{t >= a} log Σ_j π_j N(y_t; y_{t-1} + Δ_j, σ_j) of one window ``y [L, 2]`` hidden from
    step a (the vanishing step is the mixture's too), the state rolled on y itself (teacher-forced)
    with the module's layers, the density from torch.distributions' MixtureSameFamily."""
    h = torch.zeros(1, motion.hidden_dim)
    total = torch.zeros(())
    for t in range(len(y)):
        if t >= a:
            out = motion.step_head(h[0]).view(motion.components, 5) + motion.component_offset
            mix = D.MixtureSameFamily(D.Categorical(logits=out[:, 0]),
                                      D.Independent(D.Normal(y[t - 1] + out[:, 1:3], F.softplus(out[:, 3:]) + motion.min_std), 1))
            total = total + mix.log_prob(y[t])
        flag = torch.ones(1) if t < a else torch.zeros(1)
        crop_part, what = ctx[t][: ctx.shape[-1] - motion.what_dim], ctx[t][ctx.shape[-1] - motion.what_dim:]
        x = torch.cat((y[t], flag, motion.context_encoder(crop_part), what)).unsqueeze(0)
        h = motion.cell(x, h)
    return -total


@pytest.mark.parametrize("what_dim", [0, 3])
def test_step_motion_nll_is_the_teacher_forced_mixture_likelihood(what_dim):
    """The fit's objective (the filter's own ``update`` over a window) equals the closed-form
    per-step mixture likelihood of the hidden span, computed here with MixtureSameFamily (the
    state reading the crop, and the file's `what` with ``what_dim`` > 0)."""
    torch.manual_seed(0)
    motion = StepMotion(3, hidden_dim=5, mlp_dim=7, context=2, what_dim=what_dim)
    assert motion.context_features == 3 * 2 * 2 + what_dim
    W, L = 4, 8
    y = torch.randn(W, L, 2) * 0.3
    ctx = torch.rand(W, L, motion.context_features)
    hide = torch.tensor([1, 2, 4, 6])
    alive = torch.ones(W, L, dtype=torch.bool)
    alive[3, 7:] = False
    with torch.no_grad():
        got = motion_nll(motion, y, alive, hide, context=ctx)
        want = sum(manual_nll(motion, y[w, : int(alive[w].sum())], ctx[w], int(hide[w])) for w in range(W))
        scored = sum(int(alive[w].sum()) - int(hide[w]) for w in range(W))
    torch.testing.assert_close(got, want / (2 * scored), rtol=1e-5, atol=1e-6)


BANDS = 8


def band_runs(E: int, seed: int, motion: StepMotion, T: int = 18) -> TensorDict:
    """Runs [E, T, 1] of a world whose walls decide every step: the background is 8 horizontal
    bands, each red or green at random per episode; a point falls 0.1 a step from y = -0.9 and
    steps 0.1 right in a red band, 0.1 left in a green one. Its past says nothing of its next x
    step (the bands are independent); the background around it says everything."""
    g = torch.Generator().manual_seed(seed)
    red = torch.rand(E, BANDS, generator=g) < 0.5
    S = 32
    band_of_row = torch.arange(S) * BANDS // S  # [S]
    r = red[:, band_of_row].float()  # [E, S]
    image = torch.stack((r, 1 - r, torch.zeros_like(r)), 1)[..., None].expand(E, 3, S, S).contiguous()
    y = -0.9 + 0.1 * torch.arange(T, dtype=torch.float32)  # band of y: floor((y + 1) / 2 * BANDS)
    band = ((y + 1) / 2 * BANDS).long().clamp(0, BANDS - 1)  # [T]
    step = torch.where(red[:, band], 0.1, -0.1)  # [E, T]: the x step from t to t + 1
    x0 = torch.rand(E, 1, generator=g) - 0.5
    x = torch.cat((x0, x0 + step[:, :-1].cumsum(1)), 1)
    pos = torch.stack((x, y.expand(E, T)), -1).unsqueeze(2)  # [E, T, 1, 2]
    ctx = motion.crop_context(image, pos).half()  # [E, T, 1, F]
    return TensorDict({keys.ID: torch.ones(E, T, 1, dtype=torch.long), keys.VISIBLE: torch.ones(E, T, 1, dtype=torch.bool),
                       keys.POSITION: pos, MOTION_CONTEXT: ctx}, batch_size=[E, T, 1])


def right_way_weight(context: int) -> float:
    """Fit on 300 episodes; on 60 held-out ones hidden from t = 2, the prior's weight on the
    component whose mean lies within 0.03 of the true next position, over the hidden steps."""
    torch.manual_seed(0)
    model = with_branch_motion(SWBWorldModel(CFG), 2, 16, kind="step", context=context, context_size=0.05)
    motion = model.branch_motion
    crops = motion if context else StepMotion(2, context=4, context_size=0.05)
    fit_branch_motion(model, None, runs=band_runs(300, 0, crops), iterations=300, window=18, batch_size=64,
                      lr=3e-3, outlier=0.0, progress=False)
    test = band_runs(60, 1, crops)
    pos, ctx = test[keys.POSITION][:, :, 0], test[MOTION_CONTEXT][:, :, 0].float()
    on = torch.ones(60, dtype=torch.bool)
    state = torch.zeros(60, *motion.state_shape)
    shares = []
    with torch.no_grad():
        for t in range(pos.shape[1]):
            if t >= 2:
                log_pi, loc, _ = motion.next_position(state)
                right = ((loc - pos[:, t, None]).norm(dim=-1) < 0.03).float()
                shares.append((log_pi.exp() * right).sum(-1))
            state = motion.update(pos[:, t], torch.full((60,), t < 2), state, was_visible=torch.full((60,), 0 < t <= 2),
                                  was_hidden=torch.full((60,), t > 2), active=on,
                                  context=ctx[:, t] if context else None)
    return torch.stack(shares).mean().item()


def test_the_fitted_step_motion_follows_the_walls_it_reads():
    """With the background crop, the fitted prior puts >= 0.85 of its weight on the way the point
    goes at every hidden step; without it, the same fit cannot tell (0.5 expected; <= 0.7)."""
    with_context, blind = right_way_weight(4), right_way_weight(0)
    assert with_context >= 0.85, (with_context, blind)
    assert blind <= 0.7, (with_context, blind)


def test_motion_windows_carry_the_context_of_each_step():
    """A bridged gap takes the context of the seen step before it; the rest is the step's own."""
    T = 8
    vis = torch.ones(1, T, 1, dtype=torch.bool)
    vis[0, 3, 0] = False
    ctx = torch.arange(T, dtype=torch.float16).view(1, T, 1, 1).expand(1, T, 1, 3).clone()
    pos = torch.stack((torch.arange(T) * 0.1, torch.zeros(T)), -1).view(1, T, 1, 2)
    runs = TensorDict({keys.ID: torch.ones(1, T, 1, dtype=torch.long), keys.VISIBLE: vis, keys.POSITION: pos,
                       MOTION_CONTEXT: ctx}, batch_size=[1, T, 1])
    p, alive, c = motion_windows(runs, 10, bridge=1)
    assert alive.sum().item() == T
    assert c[0, :T, 0].tolist() == [0, 1, 2, 2, 4, 5, 6, 7]


@pytest.mark.parametrize("what", [False, True])
def test_the_filter_and_the_imagination_run_the_step_motion_on_the_background(what):
    """In a filter step and a prior (imagination) step, a file hidden at t (active at t - 1, seen
    then or not) sits within 6 σ of one of its components' means; its state is ``update`` with the
    crop of that step's rendered background (and the file's new `what` with
    ``branch_motion_what``), recomputed here."""
    px = sprite_frames(2)
    torch.manual_seed(0)
    model = SWBWorldModel(CFG.replace(null_slot_invisible=False, branch_motion=3, branch_motion_dim=6,
                                      branch_motion_kind="step", branch_motion_context=4, branch_motion_what=what))
    assert model.branch_motion.what_dim == (CFG.what_dim if what else 0)
    for w in model.branch_motion.parameters():
        w.data.normal_(0.0, 0.3)
    motion = model.branch_motion
    b0 = model.init_belief([2], 3)
    assert b0[keys.FILES, keys.BRANCH_MOTION].shape == (2, 3, CFG.num_files, 1, 6 + 3)
    with torch.no_grad():
        b0, _ = model.filter_step(b0, px[:, 0], generator=torch.Generator().manual_seed(0))
        b0["files", "id"] = torch.arange(1, CFG.num_files + 1).expand_as(b0["files", "id"]).clone()
        b0["files", "visible"] = torch.rand(b0["files", "visible"].shape, generator=torch.Generator().manual_seed(2)) < 0.5
        for step in ("filter", "prior"):
            if step == "filter":
                nb, out = model.filter_step(b0, px[:, 1], generator=torch.Generator().manual_seed(1))
                from torchrl_swb.belief import gather_particles
                prev = gather_particles(b0["files"], out.ancestors)
            else:
                nb, _ = model.belief_filter().prior_step(b0, None, torch.Generator().manual_seed(1), render=False)
                prev = b0["files"]
            imagined = (prev["id"] > 0) & ~nb["files", "visible"] & (nb["files", "id"] > 0)
            assert (imagined & prev["visible"]).any() and (imagined & ~prev["visible"]).any()
            _, loc, scale = motion.next_position(prev[keys.BRANCH_MOTION], position=prev["position"])
            z = ((nb["files", "position"].unsqueeze(-2) - loc) / scale).abs().amax(-1).amin(-1)
            assert (z[imagined] < 6).all(), (step, z[imagined])
            image = model.background.render(nb[keys.BACKGROUND])
            ctx = motion.crop_context(image, nb["files", "position"], what=nb["files", "what"])
            active = nb["files", "id"] > 0
            want = motion.update(nb["files", "position"], nb["files", "visible"], prev[keys.BRANCH_MOTION],
                                 was_visible=prev["visible"] & (prev["id"] > 0),
                                 was_hidden=~prev["visible"] & (prev["id"] > 0), active=active, context=ctx)
            torch.testing.assert_close(nb["files", keys.BRANCH_MOTION][active], want[active], rtol=1e-4, atol=1e-5)


def test_step_motion_settings_are_checked():
    """A context needs the step kind and the background; the module names a bad argument; a
    context prior refuses an update without its crop."""
    with pytest.raises(ValueError, match="branch_motion_context > 0 needs background"):
        SWBConfig.tiny(branch_motion=2, branch_motion_kind="step", branch_motion_context=4)
    with pytest.raises(ValueError, match="needs branch_motion_kind='step'"):
        SWBConfig.tiny(background=True, branch_motion=2, branch_motion_context=4)
    with pytest.raises(ValueError, match="branch_motion_what needs branch_motion_kind='step'"):
        SWBConfig.tiny(branch_motion=2, branch_motion_what=True)
    with pytest.raises(ValueError, match="reads the file's what"):
        StepMotion(2, what_dim=3).crop_context(None, torch.zeros(4, 2))
    with pytest.raises(ValueError, match="reads no context"):
        StepMotion(2).crop_context(None, torch.zeros(4, 2))
    with pytest.raises(ValueError, match="branch_motion_kind must be"):
        SWBConfig.tiny(branch_motion=2, branch_motion_kind="tree")
    with pytest.raises(ValueError, match="components must be an int >= 1"):
        StepMotion(0)
    with pytest.raises(ValueError, match="context_size must be in"):
        StepMotion(2, context=4, context_size=0.0)
    motion = StepMotion(2, hidden_dim=4, context=2)
    on = torch.ones(3, dtype=torch.bool)
    with pytest.raises(ValueError, match="reads a background context"):
        motion.update(torch.zeros(3, 2), on, torch.zeros(3, 1, 7), was_visible=on, was_hidden=~on, active=on)
    with pytest.raises(ValueError, match="context"):
        motion.update(torch.zeros(3, 2), on, torch.zeros(3, 1, 7), was_visible=on, was_hidden=~on, active=on,
                      context=torch.zeros(3, 5))


def test_with_branch_motion_builds_a_step_prior_that_saves(tmp_path):
    """with_branch_motion(kind="step") keeps every other weight; the saved file loads back with
    the prior and the same filter output."""
    torch.manual_seed(0)
    base = SWBWorldModel(CFG)
    model = with_branch_motion(base, 3, 8, kind="step", context=4, context_size=0.25)
    assert isinstance(model.branch_motion, StepMotion) and model.branch_motion.context == 4
    for k, v in base.state_dict().items():
        torch.testing.assert_close(model.state_dict()[k], v)
    path = model.save(tmp_path / "m.pt")
    back = SWBWorldModel.load(path)
    assert back.config.branch_motion_kind == "step" and back.config.branch_motion_context_size == 0.25
    px = sprite_frames(2)
    with torch.no_grad():
        a, _ = model.filter_step(model.init_belief([2], 2), px[:, 0], generator=torch.Generator().manual_seed(0))
        b, _ = back.filter_step(back.init_belief([2], 2), px[:, 0], generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a[keys.FILES, keys.BRANCH_MOTION], b[keys.FILES, keys.BRANCH_MOTION])
