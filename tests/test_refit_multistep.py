"""The open-loop (multi-step) refit of the prior (torchrl_swb/refit.py: ``open_loop_nll``,
``refit_prior(horizon=H)``; not in the paper, docs/experiments/imagination.md).

A prior head is set by hand to a random walk of the velocity (std σ) or to a two-component
mixture with the components at ±c (relative to the previous velocity), equal weights and std σ;
the files' later states are those of an object that moves at constant velocity or takes the +
branch at every step. The open-loop nll (the k-step predictive density of the position, over S
rollouts that carry their own noise) then has a closed form.
"""
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_swb import keys
from torchrl_swb.config import FilterConfig, SWBConfig
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.refit import open_loop_anchors, open_loop_nll, refit_prior

from test_model import sprite_frames

C, SIGMA = 0.2, 0.01  # 2C <= 0.5: a larger step is dropped as a jump


def branching_model(M: int = 2) -> SWBWorldModel:
    """A tiny model whose prior's velocity is v_prev + (0, ±C) with weights 1/2 and std SIGMA
    (M = 2), or v_prev with std SIGMA (M = 1)."""
    torch.manual_seed(0)
    m = SWBWorldModel(SWBConfig.tiny(prior_velocity_components=M), FilterConfig())
    head = m.prior
    raw = math.log(math.expm1(SIGMA - head.min_std))  # softplus(raw) + min_std = SIGMA
    with torch.no_grad():
        last = head.mlp[-1]
        last.weight.zero_()
        last.bias.zero_()
        D = head.obj_dim
        last.bias[D:2 * D] = raw
        if M == 1:
            return m.eval()
        head.mixture.weight.zero_()
        head.mixture.bias.zero_()
        off = torch.tensor([[0.0, C], [0.0, -C]])  # component means (offsets) [M, 2]
        head.mixture.bias[M:3 * M] = off.reshape(-1)
    return m.eval()


def make_runs(m: SWBWorldModel, velocity: torch.Tensor, *, other_visible: bool = False) -> TensorDict:
    """Files ``[E, T, N]`` of one visible object (file 0, id 1) moving at ``velocity [E, T, 2]``;
    with ``other_visible`` file 1 (id 2) is a second visible object standing still at (0.5, 0.5)."""
    E, T = velocity.shape[:2]
    files = m.init_belief((E, T), 1)[keys.FILES][:, :, 0]  # [E, T, N]
    files[keys.ID][..., 0] = 1
    files[keys.VISIBLE][..., 0] = True
    files[keys.VELOCITY][..., 0, :] = velocity
    files[keys.POSITION][..., 0, :] = velocity.cumsum(1) - 0.5
    files[keys.SCALE][..., 0, :] = 0.1
    if other_visible:
        files[keys.ID][..., 1] = 2
        files[keys.VISIBLE][..., 1] = True
        files[keys.POSITION][..., 1, :] = 0.5
        files[keys.SCALE][..., 1, :] = 0.1
    return files


def plus_branch_runs(m, E: int, T: int, **kw) -> TensorDict:
    k = torch.arange(T, dtype=torch.float32)
    v = torch.stack((torch.zeros(T), k * C), -1).expand(E, T, 2).clone()  # v_t = (0, t C): + branch every step
    return make_runs(m, v, **kw)


def constant_model(M: int = 1) -> SWBWorldModel:
    """A tiny model whose prior's velocity is v_prev with std SIGMA (M = 1) or v_prev + (0, ±C), weights 1/2 (M = 2)."""
    return branching_model(M)


def first_step_anchors(E: int) -> torch.Tensor:
    zero = torch.zeros(E, dtype=torch.long)
    return torch.stack((torch.arange(E), zero, zero), -1)


def test_open_loop_nll_of_a_random_walk_prior_has_its_closed_form_drift():
    # v_t = v_{t-1} + σ ε: a rollout's position at t0 + k - 1 is off by σ Σ_i (k - i) ε_i and its mean
    # velocity by σ Σ_i ε_i, so the velocity that reaches p*_{t0+k} is off by σ Σ_{i<k} (k - i + 1) ε_i:
    # E[nll_k] = log(2π σ²) + Σ_{j=2..k} j² (two axes), with one rollout per anchor
    m = constant_model(1)
    E, H = 4000, 3
    v = torch.tensor([0.05, 0.0]).expand(E, H + 1, 2).clone()
    runs = make_runs(m, v)
    with torch.no_grad():
        nll = open_loop_nll(m, runs, first_step_anchors(E), H, samples=1,
                            generator=torch.Generator().manual_seed(0)).item()
    drift = [sum(j * j for j in range(2, k + 1)) for k in range(1, H + 1)]  # 0, 4, 13
    expected = math.log(2 * math.pi * SIGMA**2) + sum(drift) / H
    assert nll == pytest.approx(expected, abs=0.25)
    with torch.no_grad():  # H = 1: the one-step density, no drift
        one = open_loop_nll(m, runs, first_step_anchors(E), 1, samples=1).item()
    assert one == pytest.approx(math.log(2 * math.pi * SIGMA**2), abs=1e-3)


def test_open_loop_nll_is_the_predictive_density_of_a_two_branch_prior():
    # components v_prev + (0, ±C), weights 1/2; the object takes + at both steps. k = 1: log(1/2) N(0; 0, σ²)²;
    # k = 2: half the rollouts took + (the others add ~0) and are off by 2σε_1 against a std σ:
    # (1/2)(1/2) N(0; 0, 5σ²)² (two axes)
    m = constant_model(2)
    A, S = 4, 4000
    runs = plus_branch_runs(m, A, 3)
    with torch.no_grad():
        nll = open_loop_nll(m, runs, first_step_anchors(A), 2, samples=S,
                            generator=torch.Generator().manual_seed(0)).item()
    k1 = math.log(2) + math.log(2 * math.pi * SIGMA**2)
    k2 = math.log(4) + math.log(2 * math.pi * 5 * SIGMA**2)
    assert nll == pytest.approx((k1 + k2) / 2, abs=0.05)
    # a single rollout that happened to take + at step 1 would have scored k2 - log 2 at step 2;
    # the predictive density is lower by the branch it cannot rule out


def test_the_rolled_file_reads_hidden_inputs_from_the_second_step_and_the_others_are_teacher_forced():
    m = constant_model(1)
    E, H = 8, 4
    runs = make_runs(m, torch.tensor([0.05, 0.02]).expand(E, H + 1, 2).clone(), other_visible=True)
    seen = []
    hook = m.interaction.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].detach().clone()))
    anchors = torch.stack((torch.arange(E), torch.zeros(E, dtype=torch.long), torch.zeros(E, dtype=torch.long)), -1)
    try:
        with torch.no_grad():
            open_loop_nll(m, runs, anchors, H, samples=1, generator=torch.Generator().manual_seed(0))
    finally:
        hook.remove()
    assert len(seen) == H
    flags = torch.stack([s[:, 0, 0, -1] for s in seen], 1)  # [E, H]: file 0's visible input at k = 1..H
    assert flags[:, 0].eq(1).all() and flags[:, 1:].eq(0).all()
    other = torch.stack([s[:, 0, 1, -1] for s in seen], 1)
    assert other.eq(1).all()  # file 1 is the run's (visible) state at every step
    for k, s in enumerate(seen):  # the rolled file's position input: imagined, a random walk around the run's path
        err = s[:, 0, 0, :2] - runs[keys.POSITION][:, k, 0]
        assert (err.abs() < 8 * SIGMA * (k + 1) ** 1.5).all()
        assert (k == 0) == bool((err == 0).all())  # off the run from the first imagined step
        assert torch.equal(s[:, 0, 1, :2], runs[keys.POSITION][:, k, 1])


def test_refit_with_a_horizon_lowers_the_held_out_open_loop_nll_and_changes_only_the_prior():
    torch.manual_seed(0)
    m = SWBWorldModel(SWBConfig.tiny(null_slot_invisible=True, prior_velocity_components=2),
                      FilterConfig(visibility_from_match=True))
    frames = sprite_frames(T=8, n=6)
    others = {k: v.clone() for k, v in m.state_dict().items() if not k.startswith("prior.")}
    report = refit_prior(m, frames, iterations=40, batch_size=256, lr=3e-3, progress=False, horizon=3,
                         horizon_batch=16, horizon_samples=4)
    assert report["anchors"] > 0
    assert report["open_loop_after"] < report["open_loop_before"]
    assert all(torch.equal(v, m.state_dict()[k]) for k, v in others.items())
    assert sorted(refit_prior(m, frames, iterations=0, progress=False)) == ["after", "before", "iterations",
                                                                             "transitions"]


def test_anchors_are_files_visible_on_two_steps_running_with_one_id():
    m = branching_model()
    v = torch.zeros(1, 5, 2)
    runs = make_runs(m, v)
    runs[keys.VISIBLE][0, 2, 0] = False  # hidden at t = 2: no anchor at t0 = 1 or 2
    runs[keys.ID][0, 4, 0] = 7  # another id at t = 4: none at t0 = 3
    assert open_loop_anchors(runs).tolist() == [[0, 0, 0]]
    with pytest.raises(ValueError, match="horizon"):
        open_loop_nll(m, runs, open_loop_anchors(runs), 0)
    with pytest.raises(ValueError, match="horizon"):
        refit_prior(m, sprite_frames(T=3, n=2), iterations=0, progress=False, horizon=-1)


def test_the_kernel_score_of_a_random_walk_prior_has_its_closed_form():
    # the imagined position after step k is off by σ Σ_{i<=k} (k - i + 1) ε_i per axis: against a kernel
    # of width τ, E[nll_k] = log(2π τ²) + (σ / τ)² Σ_{j=1..k} j² (two axes), with one rollout per anchor
    m = constant_model(1)
    E, H, tau = 4000, 3, 0.1
    runs = make_runs(m, torch.tensor([0.05, 0.0]).expand(E, H + 1, 2).clone())
    with torch.no_grad():
        nll = open_loop_nll(m, runs, first_step_anchors(E), H, samples=1, score="kernel", kernel=tau,
                            generator=torch.Generator().manual_seed(0)).item()
    drift = [sum(j * j for j in range(1, k + 1)) for k in range(1, H + 1)]  # 1, 5, 14
    expected = math.log(2 * math.pi * tau**2) + (SIGMA / tau) ** 2 * sum(drift) / H
    assert nll == pytest.approx(expected, abs=0.01)


def test_one_rollout_scores_a_run_the_same_per_step_or_per_path_and_a_far_target_scores_the_outlier_floor():
    m = constant_model(2)
    runs = plus_branch_runs(m, 50, 4)
    args = dict(samples=1)
    with torch.no_grad():
        step = open_loop_nll(m, runs, first_step_anchors(50), 3, generator=torch.Generator().manual_seed(3), **args)
        path = open_loop_nll(m, runs, first_step_anchors(50), 3, generator=torch.Generator().manual_seed(3),
                             score="path", **args)
    assert torch.allclose(step, path)
    # an object that moves straight on is 0.2 = 20 σ off both branches (v_prev + (0, ±C)) in y: its density
    # is ~0 and the floor ε u = ε (u = 1) scores it
    far = make_runs(m, torch.tensor([0.4, 0.0]).expand(4, 2, 2).clone())
    with torch.no_grad():
        nll = open_loop_nll(m, far, first_step_anchors(4), 1, samples=1, outlier=0.05).item()
    assert nll == pytest.approx(-math.log(0.05), abs=1e-4)


@pytest.mark.parametrize("kw", [dict(score="mean"), dict(branch="best"), dict(outlier=1.0), dict(samples=0),
                                dict(score="kernel", kernel=0.0)])
def test_open_loop_nll_refuses_bad_options(kw):
    m = constant_model(1)
    runs = make_runs(m, torch.zeros(1, 3, 2))
    with pytest.raises(ValueError):
        open_loop_nll(m, runs, first_step_anchors(1), 2, **kw)
