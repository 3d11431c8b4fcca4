"""Supervised reasoning on the frozen belief (paper §6.3, Table 2): what is on the goal cells, seen or not?

``swb/MazeReasoning-v0`` labels every step with the total value of the objects standing on goal
cells, visible or hidden (13 classes). :class:`BeliefClassifier` reads a world model's belief with
the paper's belief encoder (§5: a shared file MLP, mean over a particle's files, the particle's
weight appended, a particle MLP, mean over particles, an MLP), plus the background state of each
particle, and predicts the label. The label is a relation between each object and the episode's
goal cells, which are background; the encoder alone does not learn it from a few hundred episodes
(not even from the true positions with the six goal centres as the context), so every SWB file also
carries what the model's own decoders draw for it: the rendered background under its position
(:func:`background_under`) and its glimpse's colour. The world model is frozen: the classifier's
inputs are computed once under ``no_grad`` (:func:`belief_dataset`), so no gradient can reach it.

An unstructured AESMC belief is read by the same classifier as one "file" per particle (its latent
and RNN state), as the reward head does: it has no files to look under. The ceiling row reads the
true state through the same readout (:func:`truth_features`: each object's position, value, and the
true background under it).

Example:
    >>> import torch
    >>> from torchrl_swb import SWBConfig, SWBWorldModel
    >>> from torchrl_swb.reasoning import BeliefClassifier, belief_dataset
    >>> model = SWBWorldModel(SWBConfig.tiny())
    >>> pixels = torch.randint(0, 256, (2, 3, 32, 32, 3), dtype=torch.uint8)
    >>> data = belief_dataset(model, pixels, num_particles=4, progress=False)   # [E, T]
    >>> clf = BeliefClassifier.for_data(data, num_classes=13)
    >>> clf(data[:, 0]).shape
    torch.Size([2, 13])
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from . import keys
from .reward import belief_features

__all__ = ["reasoning_episodes", "belief_dataset", "background_under", "truth_features", "BeliefClassifier", "fit_classifier"]

ENV_ID = "swb/MazeReasoning-v0"


def reasoning_episodes(num_episodes: int, steps: int, *, seed: int, image_size: int = 64) -> TensorDict:
    """Episodes ``[E, T]`` of ``swb/MazeReasoning-v0`` (reset seeds ``seed + e``): ``pixels``, ``label``
    and the ground truth (``gt_position``, ``gt_color``, ``value``, ``on_goal``, ``gt_visible``, and
    ``background``: the episode's walls and goal cells without the objects, uint8 like ``pixels``)."""
    from .envs.maze import VALUES

    env = gym.make(ENV_ID, max_steps=steps + 1, image_size=image_size)
    rows, backgrounds = [], []
    try:
        for e in range(num_episodes):
            obs, info = env.reset(seed=seed + e)
            core = env.unwrapped
            frames, labels, pos, col, goal, vis = [], [], [], [], [], []
            backgrounds.append(core._background.copy())  # walls and goal cells, drawn without the objects
            for t in range(steps):
                if t:
                    obs, _, _, _, info = env.step(0)
                frames.append(obs)
                labels.append(info["label"])
                pos.append(info["gt_position"])
                col.append(info["gt_color"])
                goal.append(np.isin(core.cell, core.goals))
                vis.append(info["gt_visible"])
            rows.append((np.stack(frames), np.array(labels), np.stack(pos), np.stack(col), np.stack(goal), np.stack(vis)))
    finally:
        env.close()
    px, lab, pos, col, goal, vis = (torch.as_tensor(np.stack(x)) for x in zip(*rows))
    return TensorDict({"pixels": px, "label": lab.long(), "gt_position": pos, "gt_color": col.long(),
                       "value": torch.as_tensor(VALUES)[col.long()], "on_goal": goal, "gt_visible": vis,
                       "background": torch.as_tensor(np.stack(backgrounds))[:, None].expand(px.shape)},
                      batch_size=px.shape[:2])


@torch.no_grad()
def belief_dataset(model, pixels: torch.Tensor, *, num_particles: int, batch_episodes: int = 25, seed: int = 0,
                   read_renders: bool = True, progress: bool = True) -> TensorDict:
    """Filter ``pixels [E, T, H, W, 3]`` with the frozen ``model`` (no actions) and keep, per step, what
    the classifier reads: ``x [E, T, K, N, D]``, ``mask``, ``context`` and ``log_weights [E, T, K]``.

    With ``read_renders`` (an SWB model with a background module) every file vector also holds what
    the model's own decoders draw for it: :func:`background_under` of its particle's rendered
    background y^bg at the file's position (the goal cells are background: how a file knows what it
    stands on) and its glimpse's colour (:func:`~torchrl_swb.evaluate.file_colours`; an object's
    value is its colour). Both are functions of the belief; the classifier reads nothing else."""
    from tqdm.auto import tqdm

    from .evaluate import file_colours

    if not isinstance(pixels, torch.Tensor) or pixels.dim() != 5:
        raise ValueError(f"pixels must be a uint8 tensor [E, T, H, W, 3], got {getattr(pixels, 'shape', pixels)!r}")
    E, T = pixels.shape[:2]
    read = read_renders and getattr(model, "background", None) is not None  # SWB with a background module
    g = torch.Generator().manual_seed(seed)
    was = model.training
    model.eval()
    out = []
    try:
        for b0 in tqdm(range(0, E, batch_episodes), desc=f"filter K={num_particles}", disable=not progress):
            px = pixels[b0:b0 + batch_episodes]
            n = px.shape[0]
            belief = model.init_belief((n,), num_particles)
            steps = []
            none = None if model.config.num_actions == 0 else torch.zeros(n, dtype=torch.long)
            for t in range(T):
                belief, _ = model.filter_step(belief, px[:, t], none, generator=g)
                f = belief_features(model, belief)
                x = f.x
                if read:
                    image = model.background.render(belief[keys.BACKGROUND])  # [n, K, C, H, W]
                    files = belief[keys.FILES]
                    x = torch.cat((x, background_under(image, files[keys.POSITION]), file_colours(model, files)), -1)
                steps.append(TensorDict({"x": x.half(), "mask": f.mask, "context": f.context.half(),
                                         "log_weights": belief["log_weights"]}, batch_size=[n]))
            out.append(torch.stack(steps, 1))
    finally:
        model.train(was)
    return torch.cat(out)


def truth_features(episodes: TensorDict) -> TensorDict:
    """The ceiling's input: the true state as one particle of J "files", each its true position, its
    value (one-hot) and :func:`background_under` of the true background at that position — the read an
    SWB file gets from its rendered background, so the ceiling and the belief rows share the readout
    (the goal cells are found by looking under the object, not handed over as a flag)."""
    v = torch.nn.functional.one_hot(episodes["value"].clamp_min(0), 4).float()
    pos = episodes["gt_position"].float()
    image = episodes["background"].permute(0, 1, 4, 2, 3).float() / 255.0  # [E, T, 3, H, W]
    x = torch.cat((pos, v, background_under(image, pos)), -1)  # [E, T, J, 6 + 3 g g]
    E, T, J = x.shape[:3]
    return TensorDict({"x": x.unsqueeze(2), "mask": torch.ones(E, T, 1, J, dtype=torch.bool),
                       "context": torch.zeros(E, T, 1, 0), "log_weights": torch.zeros(E, T, 1)},
                      batch_size=[E, T])


#: side of the box read under a file, as a fraction of the image (a maze cell's interior: 8 of 64 pixels)
READ_SIZE = 0.125
#: the read is a READ_GRID x READ_GRID bilinear sample of the box (RGB each)
READ_GRID = 3


def background_under(image: torch.Tensor, position: torch.Tensor, *, size: float = READ_SIZE,
                     grid: int = READ_GRID) -> torch.Tensor:
    """What lies under each file: a ``grid x grid`` RGB sample of ``image`` in the square box of side
    ``size`` centred on the file's position, flattened: ``[*B, N, C grid grid]``.

    Args:
        image: ``[*B, C, H, W]`` float (a rendered background, or a true one for the ceiling row).
        position: file centres ``[*B, N, 2]`` in the [-1, 1] box convention of :mod:`torchrl_swb.nn.glimpse`.

    >>> img = torch.zeros(1, 3, 8, 8); img[0, 0, :4, :4] = 1.0     # red top-left quarter
    >>> background_under(img, torch.tensor([[[-0.5, -0.5], [0.5, 0.5]]]), size=0.25, grid=1)
    tensor([[[1., 0., 0.],
             [0., 0., 0.]]])
    """
    from .nn.glimpse import crop

    if position.shape[-1] != 2 or tuple(position.shape[:-2]) != tuple(image.shape[:-3]):
        raise ValueError(f"position must be [*B, N, 2] with *B = {tuple(image.shape[:-3])} (of image), "
                         f"got {tuple(position.shape)}")
    box = torch.cat((position, position.new_full(position.shape, size)), -1)
    return crop(image, box, grid).flatten(-3)


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o))


class BeliefClassifier(nn.Module):
    """The paper's belief encoder (§5) with the particle's context, and a linear classifier.

    Args:
        file_dim: D of a file vector; context_dim: C of a particle's context (0: none).
        num_classes: the label's classes.

    Keyword Args:
        hidden: width of the MLPs (default 128); context_width: the context's projection (64).
    """

    def __init__(self, file_dim: int, context_dim: int, num_classes: int, *, hidden: int = 128,
                 context_width: int = 64):
        super().__init__()
        for name, v, lo in (("file_dim", file_dim, 1), ("context_dim", context_dim, 0), ("num_classes", num_classes, 2)):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
        cw = context_width if context_dim else 0
        self.context = nn.Sequential(nn.Linear(context_dim, cw), nn.ReLU()) if context_dim else None
        self.file_mlp = _mlp(file_dim, hidden, hidden)
        self.particle_mlp = _mlp(hidden + cw + 1, hidden, hidden)
        self.out = _mlp(hidden, hidden, num_classes)

    @classmethod
    def for_data(cls, data: TensorDict, num_classes: int, **kwargs) -> "BeliefClassifier":
        return cls(data["x"].shape[-1], data["context"].shape[-1], num_classes, **kwargs)

    def forward(self, td: TensorDict) -> torch.Tensor:
        """Logits ``[*B, num_classes]`` of a batch of :func:`belief_dataset` steps."""
        x, m = td["x"].float(), td["mask"].unsqueeze(-1).float()  # [*B, K, N, D], [*B, K, N, 1]
        h = (self.file_mlp(x) * m).sum(-2) / m.sum(-2).clamp_min(1.0)  # [*B, K, H]
        parts = [h, td["log_weights"].softmax(-1).unsqueeze(-1)]
        if self.context is not None:
            parts.insert(1, self.context(td["context"].float()))
        return self.out(self.particle_mlp(torch.cat(parts, -1)).mean(-2))


def fit_classifier(clf: BeliefClassifier, train: TensorDict, labels: torch.Tensor, test: TensorDict,
                   test_labels: torch.Tensor, *, iterations: int = 2000, batch_size: int = 256, lr: float = 1e-3,
                   weight_decay: float = 1e-4, validation: float = 0.1, eval_every: int = 100, seed: int = 0,
                   progress: bool = True) -> dict:
    """AdamW on cross-entropy over the steps of ``train [E, T]``; accuracy on every step of ``test``.

    The last ``validation`` share of the training episodes (whole episodes) picks the iterate: every
    ``eval_every`` steps the validation accuracy is measured and the classifier keeps the weights of
    the best one (early stopping). Returns ``accuracy`` (test), ``majority_accuracy`` (the training
    labels' commonest class on the test steps), ``best_iteration``, ``validation_accuracy``, sizes.
    """
    import copy

    from tqdm.auto import tqdm

    if train.batch_dims != 2 or tuple(labels.shape) != tuple(train.batch_size):
        raise ValueError(f"train must be [E, T] with labels of the same shape, got {tuple(train.batch_size)} and "
                         f"{tuple(labels.shape)}")
    E = train.batch_size[0]
    n_val = max(1, int(round(E * validation))) if E > 1 else 0
    fit, y = train[: E - n_val].reshape(-1), labels[: E - n_val].reshape(-1)
    val, yv = (train[E - n_val:].reshape(-1), labels[E - n_val:].reshape(-1)) if n_val else (fit, y)
    te, yt = test.reshape(-1), test_labels.reshape(-1)
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(clf.parameters(), lr=lr, weight_decay=weight_decay)

    def accuracy(data, target) -> float:
        clf.eval()
        with torch.no_grad():
            pred = torch.cat([clf(data[i:i + 2048]).argmax(-1) for i in range(0, len(data), 2048)])
        return float((pred == target).float().mean())

    best = (-1.0, 0, copy.deepcopy(clf.state_dict()))
    for it in tqdm(range(iterations), desc="classifier", disable=not progress):
        clf.train()
        i = torch.randint(len(fit), (min(batch_size, len(fit)),), generator=g)
        loss = nn.functional.cross_entropy(clf(fit[i]), y[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (it + 1) % eval_every == 0 or it == iterations - 1:
            a = accuracy(val, yv)
            if a > best[0]:
                best = (a, it + 1, copy.deepcopy(clf.state_dict()))
    clf.load_state_dict(best[2])
    majority = torch.bincount(y, minlength=int(max(y.max(), yt.max())) + 1).argmax()
    return {"accuracy": accuracy(te, yt), "majority_accuracy": float((yt == majority).float().mean()),
            "best_iteration": best[1], "validation_accuracy": best[0], "train_steps": len(fit),
            "validation_steps": len(val), "test_steps": len(te)}
