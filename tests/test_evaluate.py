"""Held-out evaluation runs: filtering then generation, file segments, the belief metrics."""
import numpy as np
import pytest
import torch

from torchrl_swb import keys
from torchrl_swb.config import SWBConfig
from torchrl_swb.evaluate import belief_metrics, filter_episodes, heldout_episodes, render_file_segments
from torchrl_swb.metrics import episode_metrics
from torchrl_swb.model import SWBWorldModel


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return SWBWorldModel(SWBConfig.tiny())


@pytest.fixture(scope="module")
def episodes():
    return heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=3, steps=6, image_size=32, segments=True)


def test_heldout_episodes_carry_the_segments_of_the_sprites(episodes):
    seg, px = episodes["gt_segments"], episodes["pixels"]
    assert seg.shape == (3, 6, 2, 32, 32, 3) and seg.dtype == torch.uint8
    # with depth-free sprites on black, every lit pixel of a frame is lit in some segment of a visible sprite
    vis = episodes["gt_visible"][..., None, None, None]
    lit = (seg * vis).amax(2).amax(-1) > 0
    assert torch.equal(lit, px.amax(-1) > 0)


def test_generation_observes_t0_steps_then_rolls_the_prior(model, episodes):
    t0, T, K = 3, 6, 4
    plain = filter_episodes(model, episodes["pixels"], num_particles=K, seed=5)
    gen = filter_episodes(model, episodes["pixels"], num_particles=K, seed=5, generate_from=t0)
    for k in ("log_weights", "ids", "visible", "position", "ancestors"):  # same draws up to t0
        assert torch.equal(plain[k][:, :t0], gen[k][:, :t0]), k
    # afterwards: weights frozen, no resampling, no observation term, positions move by the prior only
    assert torch.equal(gen["log_weights"][:, t0:], gen["log_weights"][:, t0 - 1:t0].expand(-1, T - t0, -1))
    assert torch.equal(gen["ancestors"][:, t0:], torch.arange(K).expand(3, T - t0, K))
    assert (gen["elbo_terms"][:, t0:] == 0).all()
    assert not torch.equal(plain["position"][:, t0:], gen["position"][:, t0:])
    with pytest.raises(ValueError, match="generate_from"):
        filter_episodes(model, episodes["pixels"], num_particles=K, generate_from=0)


def test_file_segments_are_each_file_alone(model):
    belief = model.init_belief([2], 3)
    px = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=2, steps=1, image_size=32)["pixels"][:, 0]
    with torch.no_grad():
        for _ in range(2):
            belief, _ = model.filter_step(belief, px, generator=torch.Generator().manual_seed(0))
    files = belief[keys.FILES]
    with torch.no_grad():
        files[keys.ID] = torch.tensor([1, 0, 2]).expand(2, 3, 3).clone()  # file 1 inactive
        files[keys.VISIBLE] = torch.tensor([True, True, False]).expand(2, 3, 3).clone()
        seg = render_file_segments(model, files)  # [2, 3, N, 3, S, S]
        where = torch.cat((files[keys.POSITION], files[keys.SCALE], files[keys.DEPTH]), -1)
        for n in (0, 2):  # a hidden file (2) is rendered at its believed place too
            only = torch.zeros(2, 3, 3, dtype=torch.bool)
            only[..., n] = True
            torch.testing.assert_close(seg[:, :, n], model.renderer(files[keys.WHAT], where, only).clamp(0, 1))
    assert (seg[:, :, 1] == 0).all()


def test_belief_metrics_equal_the_per_episode_metrics_averaged(model, episodes):
    out = belief_metrics(model, episodes, num_particles=3, chunk=2, generate_from=4)
    per = []
    for start in (0, 2):  # the same chunks and seeds as belief_metrics
        part = episodes[start:start + 2]
        traj = filter_episodes(model, part["pixels"], part["action"], num_particles=3, seed=start,
                               generate_from=4, segments=True)
        for e in range(part.shape[0]):
            b = {k: traj[k][e].numpy() for k in ("log_weights", "ids", "visible", "position", "ancestors")}
            gt = {k: part[k][e].numpy() for k in ("gt_position", "gt_visible", "gt_present")}
            per.append(episode_metrics(b, gt, file_segments=traj["file_segments"][e].float() / 255,
                                       gt_segments=part["gt_segments"][e].float() / 255))
    for key in ("position_log_lik", "segment_log_lik", "num_misses", "mota"):
        vals = np.array([p[key] for p in per], dtype=float)
        np.testing.assert_allclose(out[key], np.nanmean(vals), rtol=1e-6, err_msg=key)
    assert out["num_episodes"] == 3 and out["position_log_lik_per_step"].shape == (6,)
