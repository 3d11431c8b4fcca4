"""Supervised reasoning on the frozen belief: labels, the ceiling classifier, no gradient into the world model."""
import numpy as np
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
