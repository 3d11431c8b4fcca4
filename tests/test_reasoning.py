"""Supervised reasoning on the frozen belief: labels, the ceiling classifier, no gradient into the world model."""
import numpy as np
import pytest
import torch

from torchrl_swb import SWBConfig, SWBWorldModel
from torchrl_swb.envs.maze import VALUES
from torchrl_swb.reasoning import BeliefClassifier, belief_dataset, fit_classifier, reasoning_episodes, truth_features


def test_episode_labels_are_the_values_on_goal_cells():
    eps = reasoning_episodes(4, 12, seed=123, image_size=32)
    expected = (torch.as_tensor(VALUES)[eps["gt_color"]] * eps["on_goal"]).sum(-1)
    assert torch.equal(eps["label"], expected)
    assert eps["pixels"].shape == (4, 12, 32, 32, 3) and eps["label"].max() < 13


def test_classifier_on_the_true_state_learns_the_label():
    """The ceiling's features hold the answer (value x on-goal per object, summed): a few hundred steps of
    Adam must reach near-perfect held-out accuracy, far above the majority class."""
    torch.manual_seed(0)
    tr, te = reasoning_episodes(40, 20, seed=1000, image_size=32), reasoning_episodes(10, 20, seed=2000, image_size=32)
    clf = BeliefClassifier.for_data(truth_features(tr), 13, hidden=64)
    r = fit_classifier(clf, truth_features(tr), tr["label"], truth_features(te), te["label"], iterations=600,
                       progress=False)
    assert r["accuracy"] > 0.9 and r["accuracy"] > r["majority_accuracy"] + 0.3, r


def test_no_gradient_of_the_classifier_reaches_the_world_model():
    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny())
    model.train()  # even in training mode: belief_dataset filters under no_grad, in eval mode
    px = torch.randint(0, 256, (2, 4, 32, 32, 3), dtype=torch.uint8)
    data = belief_dataset(model, px, num_particles=3, progress=False)
    assert model.training  # its mode is restored
    assert not data["x"].requires_grad and not data["context"].requires_grad
    clf = BeliefClassifier.for_data(data, 13)
    loss = torch.nn.functional.cross_entropy(clf(data.reshape(-1)), torch.zeros(8, dtype=torch.long))
    loss.backward()
    assert all(p.grad is None for p in model.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in clf.parameters())
    assert np.isfinite(float(loss.detach()))


def test_the_read_under_an_object_finds_the_goal_cells():
    """The true background read at each object's true position is the goal colour exactly when the env says
    the object stands on a goal cell (64 px, the benchmark's size): the ceiling's readout holds the relation."""
    from torchrl_swb.envs.maze import GOAL_COLOR
    from torchrl_swb.reasoning import READ_GRID

    eps = reasoning_episodes(6, 40, seed=321)
    x = truth_features(eps)["x"][:, :, 0]  # [E, T, J, 6 + 3 g g]
    rgb = x[..., 6:].unflatten(-1, (3, READ_GRID * READ_GRID)).mean(-1)  # mean colour under the object
    dist = (rgb - torch.as_tensor(GOAL_COLOR, dtype=torch.float32) / 255.0).norm(dim=-1)
    on = eps["on_goal"]
    assert on.any() and (~on).any()
    assert float(dist[on].max()) < 0.05 and float(dist[~on].min()) > 0.3


def test_background_under_refuses_mismatched_positions():
    from torchrl_swb.reasoning import background_under

    with pytest.raises(ValueError, match="position must be"):
        background_under(torch.zeros(2, 3, 8, 8), torch.zeros(3, 4, 2))


def test_belief_dataset_files_carry_the_models_own_renders():
    """Each SWB file's extra entries are the rendered background under its position and its glimpse colour,
    recomputed here from the same draws (one process, same kernels: within 1e-3 of the half-precision store)."""
    from torchrl_swb import keys
    from torchrl_swb.evaluate import file_colours
    from torchrl_swb.reasoning import background_under
    from torchrl_swb.reward import belief_features

    assert belief_dataset(SWBWorldModel(SWBConfig.tiny()), torch.zeros(1, 1, 32, 32, 3, dtype=torch.uint8),
                          num_particles=2, progress=False)["x"].shape[-1] == belief_features(
        SWBWorldModel(SWBConfig.tiny()), SWBWorldModel(SWBConfig.tiny()).init_belief((1,), 2)).x.shape[-1]  # no background: nothing added

    torch.manual_seed(0)
    model = SWBWorldModel(SWBConfig.tiny(background=True)).eval()
    px = torch.randint(0, 256, (2, 3, 32, 32, 3), dtype=torch.uint8)
    data = belief_dataset(model, px, num_particles=3, seed=7, progress=False)
    plain = belief_dataset(model, px, num_particles=3, seed=7, read_renders=False, progress=False)
    g = torch.Generator().manual_seed(7)
    belief = model.init_belief((2,), 3)
    none = None if model.config.num_actions == 0 else torch.zeros(2, dtype=torch.long)
    with torch.no_grad():
        for t in range(3):
            belief, _ = model.filter_step(belief, px[:, t], none, generator=g)
        files = belief[keys.FILES]
        want = torch.cat((belief_features(model, belief).x,
                          background_under(model.background.render(belief[keys.BACKGROUND]), files[keys.POSITION]),
                          file_colours(model, files)), -1)
    got = data["x"][:, 2].float()
    assert got.shape == want.shape and data["x"].shape[-1] == plain["x"].shape[-1] + 3 * 9 + 3
    torch.testing.assert_close(got, want, atol=2e-3, rtol=2e-3)
    torch.testing.assert_close(data["x"][..., : plain["x"].shape[-1]], plain["x"])
