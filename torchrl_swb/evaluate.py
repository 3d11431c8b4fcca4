"""Run the filter over held-out episodes and score the belief against the ground truth.

Used by ``benchmarks/tracking_quick.py``, the pretraining example and the demo. Episodes are
generated fresh from ``reset(seed=s)`` with seeds that recordings never use (recorded datasets
seed their envs once with ``record.seed`` and then reset unseeded).

Example:
    >>> import torch
    >>> from torchrl_swb import SWBConfig, SWBWorldModel
    >>> from torchrl_swb.evaluate import heldout_episodes, filter_episodes
    >>> eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=2, steps=4, image_size=32)
    >>> eps["pixels"].shape, eps["gt_position"].shape
    (torch.Size([2, 4, 32, 32, 3]), torch.Size([2, 4, 2, 2]))
    >>> traj = filter_episodes(SWBWorldModel(SWBConfig.tiny()), eps["pixels"], num_particles=3)
    >>> traj["position"].shape                                # [E, T, K, N, 2]
    torch.Size([2, 4, 3, 3, 2])
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from . import keys
from .tracking import aggregate, quick_tracking_metrics

HELDOUT_SEED = 10_000  #: first seed of held-out episodes (training data never resets with these)


def heldout_episodes(env_id: str, *, num_episodes: int, steps: int, seed: int = HELDOUT_SEED, **env_kwargs) -> TensorDict:
    """Fresh episodes ``[E, T]`` (random actions) with pixels and ground truth, seeds ``seed + e``."""
    env = gym.make(env_id, max_steps=steps + 1, **env_kwargs)
    rng = np.random.default_rng(seed)
    rows = []
    for e in range(num_episodes):
        obs, info = env.reset(seed=seed + e)
        frames, infos, actions = [obs], [info], []
        for _ in range(steps - 1):
            a = int(rng.integers(env.action_space.n))
            obs, _, term, trunc, info = env.step(a)
            frames.append(obs), infos.append(info), actions.append(a)
            if term:
                break
        if len(frames) < steps:
            continue  # an episode that ended early is skipped (none does in Branching Sprites)
        rows.append({"pixels": np.stack(frames), "action": np.array([0] + actions),
                     **{k: np.stack([i[k] for i in infos]) for k in ("gt_position", "gt_visible", "gt_present")}})
    data = {k: torch.as_tensor(np.stack([r[k] for r in rows])) for k in rows[0]}
    return TensorDict(data, batch_size=data["pixels"].shape[:2])


@torch.no_grad()
def filter_episodes(model, pixels, actions=None, *, num_particles: int = 10, num_files: int | None = None,
                    seed: int = 0) -> dict:
    """Filter ``pixels [E, T, ...]`` with K particles (eval mode, plain resampling).

    Returns numpy-able tensors: ``log_weights [E, T, K]``, ``ids``/``visible [E, T, K, N]``,
    ``position [E, T, K, N, 2]``, ``ancestors [E, T, K]``, ``elbo_terms [E, T]``.
    """
    was_training = model.training
    model.eval()
    g = torch.Generator().manual_seed(seed)
    E, T = pixels.shape[:2]
    belief = model.init_belief([E], num_particles, num_files)
    out = {k: [] for k in ("log_weights", "ids", "visible", "position", "ancestors", "elbo_terms")}
    for t in range(T):
        a = None if actions is None or model.config.num_actions == 0 else actions[:, t]
        belief, step = model.filter_step(belief, pixels[:, t], a, generator=g)
        out["log_weights"].append(belief[keys.LOG_WEIGHTS])
        out["ids"].append(belief[keys.FILES, keys.ID])
        out["visible"].append(belief[keys.FILES, keys.VISIBLE])
        out["position"].append(belief[keys.FILES, keys.POSITION])
        out["ancestors"].append(step.ancestors if t else torch.arange(num_particles).expand(E, num_particles))
        out["elbo_terms"].append(step.elbo_term)
    model.train(was_training)
    return {k: torch.stack(v, 1) for k, v in out.items()}


def tracking_figures(model, episodes: TensorDict, *, num_particles: int = 10, num_files: int | None = None,
                     seed: int = 0) -> dict:
    """The quick tracking figures (:mod:`torchrl_swb.tracking`) pooled over ``episodes``."""
    traj = filter_episodes(model, episodes["pixels"], episodes.get("action", None), num_particles=num_particles,
                           num_files=num_files, seed=seed)
    per_episode = []
    for e in range(episodes.shape[0]):
        belief = {k: traj[k][e].numpy() for k in ("log_weights", "ids", "visible", "position", "ancestors")}
        gt = {k: episodes[k][e].numpy() for k in ("gt_position", "gt_visible", "gt_present")}
        per_episode.append(quick_tracking_metrics(belief, gt))
    figures = aggregate(per_episode)
    figures["elbo_per_step"] = float(traj["elbo_terms"].mean())
    return figures
