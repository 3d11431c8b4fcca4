"""Reward head: the env's reward predicted from a belief, the action and the imagined next belief.

The planners (:mod:`torchrl_swb.planner`) score imagined futures by predicted rewards; the world
model itself predicts no reward (it is trained on pixels alone, task-agnostic, as in the paper).
:class:`RewardHead` reads one particle at a time: the files of b_t, the action a_t and the files
of b_{t+1} = one prior step of b_t under a_t, and returns r̂_{t+1} for that particle; the
imagination env weighs the particles' predictions by the belief's weights.

Architecture (a relation network over object files): every file is encoded with its next state,
the action and the background context by a shared MLP φ; every ordered pair of active files by
a second MLP g (collisions and "reached" depend on pairs: agent-enemy, agent-food); the sums of
both over files and pairs, the context and the action go through a last MLP ρ to one number.
A world model without files (the unstructured AESMC baseline) is read as a single "file" holding
its latent and RNN state, so both world models get the same head and the same training budget.

Training data (:func:`reward_transitions`): recorded random-policy episodes filtered by the frozen
world model; at each step t the filtered b_t, the recorded a_t, one imagined step b'_{t+1} from b_t
under a_t (the same step the planner's first imagined step takes) and the recorded reward r_t of
that transition, for every particle. :func:`fit_reward_head` fits by mean squared error and reports
the held-out error beside a constant predictor's (the training mean). No gradient reaches the world
model (its features are computed under ``no_grad``).

Example:
    >>> import torch
    >>> from torchrl_swb import SWBConfig, SWBWorldModel
    >>> from torchrl_swb.reward import RewardHead, belief_features
    >>> model = SWBWorldModel(SWBConfig.tiny(num_actions=3))
    >>> head = RewardHead.for_model(model, num_actions=3)
    >>> b = model.init_belief((2,), 4)
    >>> nb, _ = model.generate(b, 1, torch.zeros(2, 1, dtype=torch.long), render=False)
    >>> head.predict(model, b, torch.tensor([0, 2]), nb[:, 0]).shape   # one reward per particle
    torch.Size([2, 4])
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import torch
from tensordict import TensorDict
from torch import nn

from . import keys

__all__ = ["FileSet", "belief_features", "feature_dims", "RewardHead", "reward_transitions", "fit_reward_head",
           "save_reward_head", "load_reward_head"]

_FORMAT = "torchrl_swb.RewardHead"  #: the ``format`` entry of a reward head file (as the world models' files)
_VERSION = 1


class FileSet(NamedTuple):
    """What the head reads of a belief ``[*B, K]``: ``x [*B, K, N, D]`` file vectors, ``mask [*B, K, N]``
    active files, ``context [*B, K, C]`` (the background state; C = 0 without one)."""

    x: torch.Tensor
    mask: torch.Tensor
    context: torch.Tensor


def _is_swb(model) -> bool:
    return hasattr(model, "file_vectors")


@torch.no_grad()
def belief_features(model, belief: TensorDict) -> FileSet:
    """The :class:`FileSet` of a belief of ``model`` (an SWB or an AESMC world model); no gradient."""
    if _is_swb(model):
        files = belief[keys.FILES]
        state, _ = model.file_vectors(files)
        mask = files[keys.ID] > 0
        ctx = belief.get(keys.BACKGROUND, None)
        if ctx is None:
            ctx = state.new_zeros(*state.shape[:-2], 0)
        return FileSet(state, mask, ctx.reshape(*state.shape[:-2], -1))
    from .baselines.aesmc import LATENT

    x = torch.cat((belief[LATENT], belief[keys.HIDDEN]), -1).unsqueeze(-2)  # one "file" per particle
    return FileSet(x, torch.ones(x.shape[:-1], dtype=torch.bool, device=x.device), x.new_zeros(*x.shape[:-2], 0))


def feature_dims(model) -> tuple[int, int]:
    """``(file_dim D, context_dim C)`` of :func:`belief_features` for ``model``."""
    b = model.init_belief((1,), 1)
    f = belief_features(model, b)
    return f.x.shape[-1], f.context.shape[-1]


def _mlp(i: int, w: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU(), nn.Linear(w, o))


class RewardHead(nn.Module):
    """r̂(b_t, a_t, b_{t+1}) per particle (module docstring).

    Args:
        file_dim: D of a file vector (:func:`feature_dims`).
        context_dim: C of the context (0 without a background).
        num_actions: A (the env's discrete actions).

    Keyword Args:
        width: hidden width of φ, g and ρ (default 128).
        context_width: the context's projection (default 64).
    """

    def __init__(self, file_dim: int, context_dim: int, num_actions: int, *, width: int = 128,
                 context_width: int = 64):
        super().__init__()
        for name, v, lo in (("file_dim", file_dim, 1), ("context_dim", context_dim, 0), ("num_actions", num_actions, 1),
                            ("width", width, 1), ("context_width", context_width, 1)):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
        self.hparams = dict(file_dim=file_dim, context_dim=context_dim, num_actions=num_actions, width=width,
                            context_width=context_width)
        self.num_actions = num_actions
        cw = context_width if context_dim > 0 else 0
        self.context = nn.Sequential(nn.LayerNorm(2 * context_dim), nn.Linear(2 * context_dim, cw), nn.ReLU()) \
            if context_dim > 0 else None
        self.phi = _mlp(2 * file_dim + num_actions + cw, width, width)
        self.pair = _mlp(2 * width, width, width)
        self.rho = _mlp(2 * width + cw + num_actions, width, 1)

    @classmethod
    def for_model(cls, model, num_actions: int, **kwargs) -> "RewardHead":
        """A head sized for ``model``'s beliefs."""
        d, c = feature_dims(model)
        return cls(d, c, num_actions, **kwargs)

    def forward(self, now: FileSet, action: torch.Tensor, nxt: FileSet) -> torch.Tensor:
        """Predicted reward ``[*B, K]`` from two :class:`FileSet` s and a one-hot action ``[*B, K, A]``."""
        x = torch.cat((now.x, nxt.x), -1)  # [*, N, 2D]
        N = x.shape[-2]
        mask = (now.mask | nxt.mask).to(x.dtype)  # [*, N]
        a = action.to(x.dtype)
        parts = [a]
        if self.context is not None:
            ctx = self.context(torch.cat((now.context, nxt.context), -1))
            parts.insert(0, ctx)
        per_file = torch.cat((*parts, ), -1).unsqueeze(-2).expand(*x.shape[:-1], -1)
        u = self.phi(torch.cat((x, per_file), -1)) * mask.unsqueeze(-1)  # [*, N, W]
        pairs = self.pair(torch.cat((u.unsqueeze(-2).expand(*u.shape[:-2], N, N, -1),
                                     u.unsqueeze(-3).expand(*u.shape[:-2], N, N, -1)), -1))  # [*, N, N, W]
        pm = mask.unsqueeze(-1) * mask.unsqueeze(-2) * (1 - torch.eye(N, dtype=x.dtype, device=x.device))
        pooled = torch.cat((u.sum(-2), (pairs * pm.unsqueeze(-1)).sum((-2, -3)) / max(N - 1, 1)), -1)
        return self.rho(torch.cat((pooled, *parts), -1)).squeeze(-1)

    def predict(self, model, belief: TensorDict, action, next_belief: TensorDict) -> torch.Tensor:
        """Predicted reward ``[*B, K]`` of every particle: ``belief [*B, K]`` under ``action`` (int ``[*B]``)
        to ``next_belief [*B, K]``."""
        now, nxt = belief_features(model, belief), belief_features(model, next_belief)
        a = _onehot(action, now.x.shape[:-3], self.num_actions, now.x)
        return self(now, a.unsqueeze(-2).expand(*now.x.shape[:-2], -1), nxt)


def _onehot(action, batch, A: int, like: torch.Tensor) -> torch.Tensor:
    from .model import SWBWorldModel

    return SWBWorldModel.onehot_action(action, tuple(batch), A, dtype=like.dtype, device=like.device)


@torch.no_grad()
def reward_transitions(model, pixels: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor,
                       valid: torch.Tensor | None = None, *, num_actions: int, num_particles: int = 4,
                       batch_episodes: int = 10, seed: int = 0, progress: bool = True) -> TensorDict:
    """The head's training transitions of recorded episodes (module docstring).

    Args:
        model: the frozen world model (SWB or AESMC; eval mode during the call).
        pixels: uint8 ``[E, T, H, W, 3]``; ``actions`` ``[E, T]`` (a_t, taken after x_t, as a dataset
            stores them); ``rewards`` ``[E, T]`` (r_t of that transition); ``valid`` bool ``[E, T]``
            (default all).

    Keyword Args:
        num_actions: A of the env. num_particles: K of the filtering. batch_episodes: episodes filtered
        together. seed: the filter's and the imagination's draws.

    Returns:
        TensorDict ``[P]`` (P = transitions x K): ``now`` / ``next`` (``x``, ``mask``, ``context``),
        ``action`` one-hot ``[P, A]``, ``reward`` ``[P]``, ``episode`` ``[P]``.
    """
    from tqdm.auto import tqdm

    E, T = pixels.shape[:2]
    for name, t in (("actions", actions), ("rewards", rewards)):
        if not isinstance(t, torch.Tensor) or tuple(t.shape[:2]) != (E, T):
            raise ValueError(f"{name} must be a tensor [E, T] = {(E, T)} like pixels, got {getattr(t, 'shape', t)!r}")
    if T < 2:
        raise ValueError(f"pixels must hold episodes of at least 2 steps, got T = {T}")
    valid = torch.ones(E, T, dtype=torch.bool) if valid is None else valid.bool()
    uses_actions = model.config.num_actions > 0
    g = torch.Generator().manual_seed(seed)
    was_training = model.training
    model.eval()
    rows = []
    try:
        for b0 in tqdm(range(0, E, batch_episodes), desc="reward head: filter", disable=not progress, unit="batch"):
            sl = slice(b0, min(E, b0 + batch_episodes))
            px, act, rew, ok = pixels[sl], actions[sl], rewards[sl], valid[sl]
            n = px.shape[0]
            belief = model.init_belief((n,), num_particles)
            prev = torch.zeros(n, dtype=torch.long)
            for t in range(T - 1):
                belief, _ = model.filter_step(belief, px[:, t], prev if uses_actions else None, generator=g)
                a = act[:, t].long()
                nb, _ = model.generate(belief, 1, a.unsqueeze(-1) if uses_actions else None, generator=g, render=False)
                now, nxt = belief_features(model, belief), belief_features(model, nb[:, 0])
                keep = ok[:, t]
                if keep.any():
                    K = num_particles
                    oh = _onehot(a, (n,), num_actions, now.x).unsqueeze(1).expand(n, K, num_actions)
                    td = TensorDict({
                        "now": {"x": now.x, "mask": now.mask, "context": now.context},
                        "next": {"x": nxt.x, "mask": nxt.mask, "context": nxt.context},
                        "action": oh, "reward": rew[:, t].float().unsqueeze(1).expand(n, K),
                        "episode": torch.arange(b0, b0 + n).unsqueeze(1).expand(n, K),
                    }, batch_size=[n, K])
                    rows.append(td[keep].reshape(-1).clone())
                prev = a
    finally:
        model.train(was_training)
    if not rows:
        raise ValueError("no valid transitions in the episodes")
    return torch.cat(rows)


def _sets(td: TensorDict, which: str) -> FileSet:
    return FileSet(td[which, "x"], td[which, "mask"], td[which, "context"])


def _predict(head: RewardHead, data: TensorDict, chunk: int = 4096) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([head(_sets(data[i:i + chunk], "now"), data[i:i + chunk]["action"],
                               _sets(data[i:i + chunk], "next")) for i in range(0, len(data), chunk)])


def _split(data: TensorDict, fraction: float) -> tuple[TensorDict, TensorDict]:
    """``(first, last)``: the last ``fraction`` of the episodes (at least one, at most all but one)."""
    episodes = data["episode"].unique()
    if len(episodes) < 2:
        raise ValueError(f"need transitions of at least 2 episodes to hold some out, got {len(episodes)}")
    n_first = max(1, min(len(episodes) - 1, int(round(len(episodes) * (1 - fraction)))))
    cut = episodes[n_first - 1]
    return data[data["episode"] <= cut], data[data["episode"] > cut]


def fit_reward_head(head: RewardHead, data: TensorDict, *, iterations: int = 3000, batch_size: int = 512,
                    lr: float = 1e-3, weight_decay: float = 1e-4, holdout: float = 0.2, validation: float = 0.1,
                    eval_every: int = 100, seed: int = 0, progress: bool = True) -> dict:
    """Fit ``head`` (in place) by mean squared error on :func:`reward_transitions` data.

    The last ``holdout`` of the episodes is the test set (whole episodes: no step of a test episode
    is seen); of the rest, the last ``validation`` share of the episodes picks the iterate: every
    ``eval_every`` steps the validation error is measured and the head keeps the weights of the
    best one (early stopping; AdamW with ``weight_decay``). Returns ``mse`` (test), ``constant_mse``
    (the training mean as the prediction, on the test set), ``r2`` = 1 − mse / test variance,
    ``best_iteration``, the sizes and the curve ``(iteration, train loss, validation mse)``.
    """
    import copy

    from tqdm.auto import tqdm

    if not 0 < holdout < 1 or not 0 < validation < 1:
        raise ValueError(f"holdout and validation must be in (0, 1), got {holdout!r} and {validation!r}")
    rest, test = _split(data, holdout)
    train, val = _split(rest, validation) if len(rest["episode"].unique()) > 1 else (rest, rest)
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    curve, best = [], (math.inf, 0, copy.deepcopy(head.state_dict()))
    for it in tqdm(range(iterations), desc="reward head: fit", disable=not progress):
        head.train()
        idx = torch.randint(len(train), (min(batch_size, len(train)),), generator=g)
        b = train[idx]
        loss = ((head(_sets(b, "now"), b["action"], _sets(b, "next")) - b["reward"]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (it + 1) % eval_every == 0 or it == iterations - 1:
            head.eval()
            v = float(((_predict(head, val) - val["reward"]) ** 2).mean())
            curve.append((it + 1, float(loss.detach()), v))
            if v < best[0]:
                best = (v, it + 1, copy.deepcopy(head.state_dict()))
    head.load_state_dict(best[2])
    head.eval()
    y = test["reward"]
    mse = float(((_predict(head, test) - y) ** 2).mean())
    const = float(((train["reward"].mean() - y) ** 2).mean())
    var = float(y.var(unbiased=False))
    return {"mse": mse, "constant_mse": const, "r2": 1 - mse / var if var > 0 else float("nan"),
            "best_iteration": best[1], "validation_mse": best[0], "train_transitions": len(train),
            "validation_transitions": len(val), "test_transitions": len(test), "curve": curve}


def save_reward_head(head: RewardHead, path, **meta) -> Path:
    """Write ``head`` (weights, sizes and ``meta``) to ``path``; read back with :func:`load_reward_head`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    torch.save({"format": _FORMAT, "version": _VERSION, "hparams": head.hparams, "meta": dict(meta),
                "state_dict": head.state_dict()}, tmp)
    tmp.replace(path)
    return path


def load_reward_head(path) -> tuple[RewardHead, dict]:
    """``(head, meta)`` of a file :func:`save_reward_head` wrote (``weights_only`` load)."""
    blob = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != _FORMAT or blob.get("version") != _VERSION:
        raise ValueError(f"{str(path)!r} is not a reward head file ({_FORMAT}, version {_VERSION}) of "
                         f"torchrl_swb.reward.save_reward_head")
    head = RewardHead(**blob["hparams"])
    head.load_state_dict(blob["state_dict"])
    head.eval()
    return head, blob["meta"]
