"""Run the filter over held-out episodes and score the belief against the ground truth.

Used by ``benchmarks/tracking_quick.py``, ``benchmarks/appearance.py``, the pretraining example
and the demo. Episodes are generated fresh from ``reset(seed=s)`` with seeds that recordings never
use (recorded datasets seed their envs once with ``record.seed`` and then reset unseeded).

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
    >>> eps["gt_color"].shape, eps["gt_color"].dtype          # palette indices [E, T, J]
    (torch.Size([2, 4, 2]), torch.int64)
    >>> traj = filter_episodes(SWBWorldModel(SWBConfig.tiny()), eps["pixels"], num_particles=3, colours=True)
    >>> traj["colour"].shape                                  # [E, T, K, N, 3]: each file's glimpse colour
    torch.Size([2, 4, 3, 3, 3])
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from . import keys
from .tracking import aggregate, quick_tracking_metrics

HELDOUT_SEED = 10_000  #: first seed of held-out episodes (training data never resets with these)


def heldout_episodes(env_id, *, num_episodes: int, steps: int, seed: int = HELDOUT_SEED,
                     min_steps: int | None = None, action_probs=None, **env_kwargs) -> TensorDict:
    """Fresh episodes ``[E, T]`` (random actions) with pixels and ground truth, seeds ``seed + e``.

    Entries: ``pixels`` uint8 ``[E, T, S, S, 3]``, ``action`` ``[E, T]`` (a_{t-1}; 0 at t = 0),
    ``gt_position`` ``[E, T, J, 2]``, ``gt_visible`` / ``gt_present`` ``[E, T, J]``, ``gt_color``
    int64 ``[E, T, J]`` (an index into the env module's ``PALETTE``, -1 while absent; when the
    env's ``info`` has it, as every env of the package does) and, with the env kwarg
    ``segments=True``, ``gt_segments`` uint8 ``[E, T, J, S, S, 3]``; ``valid`` bool ``[E, T]``.

    Args:
        env_id: a package id (``gym.make(env_id, **env_kwargs)``), or any other env, made by
            :func:`torchrl_swb.external.make_pixel_gym` with ``env_kwargs`` (its ``pixels`` are the
            frames; ground truth only when it has a reader: else the episodes hold ``pixels``,
            ``action`` and ``valid`` alone).

    Keyword Args:
        min_steps: keep episodes that ended (terminated) after at least this many frames, padded
            to T by repeating their last frame and ground truth, with ``valid`` False on the
            padding. Default ``steps``: only episodes that lasted T frames.
        action_probs: the random actions' probabilities (default uniform).
    """
    from .data import check_action_probs, is_package_env

    min_steps = steps if min_steps is None else int(min_steps)
    if not 1 <= min_steps <= steps:
        raise ValueError(f"min_steps must be in [1, steps = {steps}], got {min_steps}")
    package = is_package_env(env_id)
    if package:
        env = gym.make(env_id, max_steps=steps + 1, **env_kwargs)
    else:
        from .external import make_pixel_gym

        env = make_pixel_gym(env_id, max_steps=steps + 1, **env_kwargs)
    try:  # the env holds a renderer (MuJoCo for Food Chase): closed whatever happens
        n = env.action_space.n
        probs = check_action_probs(action_probs, n)
        rng = np.random.default_rng(seed)
        rows = []
        for e in range(num_episodes):
            obs, info = env.reset(seed=seed + e)
            frames, infos, actions = [obs], [info], []
            for _ in range(steps - 1):
                a = int(rng.choice(n, p=probs)) if probs is not None else int(rng.integers(n))
                obs, _, term, trunc, info = env.step(a)
                frames.append(obs), infos.append(info), actions.append(a)
                if term:
                    break
            L = len(frames)
            if L < min_steps:
                continue  # an episode that ended early is skipped (none does in Branching Sprites)
            if not package:
                frames = [f["pixels"] for f in frames]
            pad = steps - L
            frames, infos, actions = frames + [frames[-1]] * pad, infos + [infos[-1]] * pad, actions + [0] * pad
            gt_keys = tuple(k for k in ("gt_position", "gt_visible", "gt_present", "gt_color", "gt_segments")
                            if k in info)
            rows.append({"pixels": np.stack(frames), "action": np.array([0] + actions[:steps - 1]),
                         "valid": np.arange(steps) < L, **{k: np.stack([i[k] for i in infos]) for k in gt_keys}})
    finally:
        env.close()
    if not rows:
        raise ValueError(f"no episode of {env_id!r} lasted {min_steps} steps")
    data = {k: torch.as_tensor(np.stack([r[k] for r in rows])) for k in rows[0]}
    return TensorDict(data, batch_size=data["pixels"].shape[:2])


def render_file_segments(model, files: TensorDict) -> torch.Tensor:
    """Each active file rendered alone on black: ``[*B, N, 3, S, S]`` floats in [0, 1].

    Hidden files are rendered too (their imagined appearance at their believed position), as
    the segment metric of the appendix asks; an inactive file's segment is black.

    Args:
        model: an :class:`~torchrl_swb.model.SWBWorldModel`.
        files: the belief's ``files`` TensorDict, batch ``[*B, N]`` (e.g. ``[E, K, N]``).
    """
    N = files.batch_size[-1]
    where = torch.cat((files[keys.POSITION], files[keys.SCALE], files[keys.DEPTH]), -1)  # [*B, N, 5]
    alone = torch.eye(N, dtype=torch.bool, device=where.device) & (files[keys.ID] > 0).unsqueeze(-2)  # [*B, N, N]
    expand = lambda t: t.unsqueeze(-3).expand(*t.shape[:-2], N, *t.shape[-2:])  # noqa: E731  [*B, N(img), N, D]
    with torch.no_grad():
        return model.renderer(expand(files[keys.WHAT]), expand(where), alone).clamp(0, 1)


def file_colours(model, files: TensorDict) -> torch.Tensor:
    """The alpha-weighted mean RGB of each file's decoded glimpse: ``[*B, N, 3]`` in (0, 1).

    ``model.decoder(what)`` gives ``[*B, N, 4, g, g]`` (RGB then alpha, each in (0, 1)); the colour
    is ``Σ_pixels α·rgb / Σ_pixels α``, the colour the file paints where it is opaque. Computed for
    every file, visible or not (a hidden file's believed appearance); an inactive file (id 0)
    gets the colour of whatever ``what`` it holds, meaningless.

    Args:
        model: an :class:`~torchrl_swb.model.SWBWorldModel` (anything with ``decoder``).
        files: the belief's ``files`` TensorDict, batch ``[*B, N]``.

    Example:
        >>> from torchrl_swb import SWBConfig, SWBWorldModel
        >>> model = SWBWorldModel(SWBConfig.tiny())
        >>> files = model.init_belief([2], 3)[keys.FILES]          # batch [2, K=3, N]
        >>> c = file_colours(model, files)
        >>> c.shape[-1], bool(((c > 0) & (c < 1)).all())
        (3, True)
    """
    with torch.no_grad():
        glimpse = model.decoder(files[keys.WHAT])  # [*B, N, 4, g, g]
    rgb, alpha = glimpse[..., :3, :, :], glimpse[..., 3:, :, :]
    return (rgb * alpha).sum((-1, -2)) / alpha.sum((-1, -2)).clamp_min(1e-12)  # [*B, N, 3]


@torch.no_grad()
def filter_episodes(model, pixels, actions=None, *, num_particles: int = 10, num_files: int | None = None,
                    seed: int = 0, generate_from: int | None = None, segments: bool = False,
                    files_of=None, colours: bool = False, reconstruction: bool = False) -> dict:
    """Filter ``pixels [E, T, ...]`` with K particles (eval mode, plain resampling).

    ``model`` is any world model with SWB's ``init_belief`` / ``filter_step`` / ``generate``
    (also :class:`~torchrl_swb.baselines.aesmc.AESMCWorldModel`).

    Keyword Args:
        generate_from: ``t0``: observe only x_{0:t0-1}, then roll the belief forward with
            :meth:`~torchrl_swb.model.SWBWorldModel.generate` for the remaining ``T - t0``
            steps (the paper's generation setting: every particle draws one roll-out, weights
            and particles are then fixed). ``None`` filters every step.
        segments: also return ``file_segments`` uint8 ``[E, T, K, N, S, S, 3]``
            (:func:`render_file_segments`); memory grows as E T K N S^2.
        files_of: maps a belief to its object files ``[E, K, N]`` (``id``, ``visible``,
            ``position``); default ``belief["files"]``. An unstructured belief passes its
            read-out, e.g. AESMC's ``PositionProbe.as_files``.
        colours: also return ``colour`` float ``[E, T, K, N, 3]``: every file's alpha-weighted
            mean glimpse RGB (:func:`file_colours`), hidden files included.
        reconstruction: also return ``reconstruction_error [E, T]``: the mean squared error per
            pixel value (in [0, 1]) between x_t and the weight-averaged rendered mean of the
            particles just filtered with it (filtered steps only).

    Returns:
        numpy-able tensors: ``log_weights [E, T, K]``, ``ids``/``visible [E, T, K, N]``,
        ``position [E, T, K, N, 2]``, ``ancestors [E, T, K]``, ``elbo_terms [E, T]`` (0 on
        generated steps); ``file_segments`` and ``colour`` when asked for.

    Raises:
        ValueError: if ``generate_from`` is not in ``[1, T]``.
    """
    E, T = pixels.shape[:2]
    if segments and files_of is not None:
        raise ValueError("segments need SWB files (render_file_segments); files_of gives positions only")
    if colours and files_of is not None:
        raise ValueError("colours need SWB files (file_colours); files_of gives positions only")
    files_of = files_of or (lambda b: b[keys.FILES])
    if generate_from is not None and not 1 <= generate_from <= T:
        raise ValueError(f"generate_from must be in [1, T = {T}] (steps observed first), got {generate_from!r}")
    t_obs = T if generate_from is None else generate_from
    was_training = model.training
    model.eval()
    g = torch.Generator().manual_seed(seed)
    belief = model.init_belief([E], num_particles, num_files)
    out = {k: [] for k in ("log_weights", "ids", "visible", "position", "ancestors", "elbo_terms")}
    if segments:
        out["file_segments"] = []
    if colours:
        out["colour"] = []
    if reconstruction:
        out["reconstruction_error"] = []
    identity = torch.arange(num_particles).expand(E, num_particles)

    def record(b, ancestors, elbo_term):
        files = files_of(b)
        out["log_weights"].append(b[keys.LOG_WEIGHTS])
        out["ids"].append(files[keys.ID])
        out["visible"].append(files[keys.VISIBLE])
        out["position"].append(files[keys.POSITION])
        out["ancestors"].append(ancestors)
        out["elbo_terms"].append(elbo_term)
        if segments:
            seg = render_file_segments(model, files)  # [E, K, N, 3, S, S]
            out["file_segments"].append((seg * 255).round().to(torch.uint8).permute(0, 1, 2, 4, 5, 3))
        if colours:
            out["colour"].append(file_colours(model, files))  # [E, K, N, 3]

    for t in range(t_obs):
        a = None if actions is None or model.config.num_actions == 0 else actions[:, t]
        belief, step = model.filter_step(belief, pixels[:, t], a, generator=g, render=reconstruction)
        record(belief, step.ancestors if t else identity, step.elbo_term)
        if reconstruction:
            w = belief[keys.LOG_WEIGHTS].exp()[..., None, None, None]  # [E, K, 1, 1, 1]
            mean = (w * step.rendered).sum(-4).clamp(0, 1)  # [E, 3, S, S]
            from .model import as_image

            x = as_image(torch.as_tensor(pixels[:, t]), model.config.image_size)
            out["reconstruction_error"].append((mean - x).pow(2).mean((-1, -2, -3)))
    if t_obs < T:
        future = None if actions is None or model.config.num_actions == 0 else actions[:, t_obs:]
        rolled, _ = model.generate(belief, T - t_obs, future, generator=g)  # [E, T - t0, K]
        for t in range(T - t_obs):
            b = rolled[:, t]
            record(b, identity, torch.zeros(E))
    model.train(was_training)
    return {k: torch.stack(v, 1) for k, v in out.items() if v}


def belief_metrics(model, episodes: TensorDict, *, num_particles: int = 10, num_files: int | None = None,
                   seed: int = 0, generate_from: int | None = None, segments: bool | None = None,
                   chunk: int = 10, files_of=None, **metric_kwargs) -> dict:
    """The paper's belief metrics (:func:`torchrl_swb.metrics.episode_metrics`) over ``episodes``.

    Filters (or filters then generates, see :func:`filter_episodes`) ``chunk`` episodes at a
    time and aggregates per-episode figures with :func:`torchrl_swb.metrics.aggregate`
    (means, standard errors, per-step curves).

    Args:
        model: the world model.
        episodes: from :func:`heldout_episodes`.

    Keyword Args:
        num_particles, num_files, seed, generate_from: as :func:`filter_episodes`.
        segments: score segments too; default: when ``episodes`` hold ``gt_segments`` and the
            model has files of its own (``files_of`` is None).
        files_of: as :func:`filter_episodes` (the read-out of an unstructured belief).
        chunk: episodes filtered together (bounds the memory of the segments).
        **metric_kwargs: passed to :func:`~torchrl_swb.metrics.episode_metrics` (bandwidths, ...).

    Example:
        >>> from torchrl_swb import SWBConfig, SWBWorldModel
        >>> eps = heldout_episodes("swb/BranchingSprites-NoSpawn2-v0", num_episodes=2, steps=5,
        ...                        image_size=32, segments=True)
        >>> m = belief_metrics(SWBWorldModel(SWBConfig.tiny()), eps, num_particles=2, generate_from=3)
        >>> m["position_log_lik_per_step"].shape, "segment_log_lik" in m, m["num_episodes"]
        ((5,), True, 2)
    """
    from .metrics import aggregate as aggregate_metrics
    from .metrics import episode_metrics

    if segments is None:
        segments = "gt_segments" in episodes.keys() and files_of is None
    per_episode = []
    E = episodes.shape[0]
    for start in range(0, E, chunk):
        part = episodes[start:start + chunk]
        traj = filter_episodes(model, part["pixels"], part.get("action", None), num_particles=num_particles,
                               num_files=num_files, seed=seed + start, generate_from=generate_from,
                               segments=segments, files_of=files_of)
        for e in range(part.shape[0]):
            belief = {k: traj[k][e].numpy() for k in ("log_weights", "ids", "visible", "position", "ancestors")}
            gt = {k: part[k][e].numpy() for k in ("gt_position", "gt_visible", "gt_present")}
            seg = {}
            if segments:
                seg = dict(file_segments=traj["file_segments"][e].float().div(255),
                           gt_segments=part["gt_segments"][e].float().div(255))
            per_episode.append(episode_metrics(belief, gt, **seg, **metric_kwargs))
    return aggregate_metrics(per_episode)


def tracking_figures(model, episodes: TensorDict, *, num_particles: int = 10, num_files: int | None = None,
                     seed: int = 0, **metric_kwargs) -> dict:
    """The quick tracking figures (:mod:`torchrl_swb.tracking`) pooled over ``episodes``;
    ``metric_kwargs`` go to :func:`~torchrl_swb.tracking.quick_tracking_metrics` (e.g. ``min_gap``,
    the hidden steps that make a re-attachment event: 10 by default, fewer for a flickering env)."""
    traj = filter_episodes(model, episodes["pixels"], episodes.get("action", None), num_particles=num_particles,
                           num_files=num_files, seed=seed)
    per_episode = []
    if "gt_position" not in episodes.keys():
        raise ValueError("tracking_figures needs ground truth (gt_position, gt_visible, gt_present) in the "
                         "episodes; without it use fit_figures")
    valid = episodes.get("valid", None)
    for e in range(episodes.shape[0]):
        L = int(valid[e].sum()) if valid is not None else episodes.shape[1]  # padding after an early end: cut
        belief = {k: traj[k][e][:L].numpy() for k in ("log_weights", "ids", "visible", "position", "ancestors")}
        gt = {k: episodes[k][e][:L].numpy() for k in ("gt_position", "gt_visible", "gt_present")}
        per_episode.append(quick_tracking_metrics(belief, gt, **metric_kwargs))
    figures = aggregate(per_episode)
    mask = valid.bool() if valid is not None else torch.ones(episodes.shape, dtype=torch.bool)
    figures["elbo_per_step"] = float(traj["elbo_terms"][mask].mean())
    return figures


def fit_figures(model, episodes: TensorDict, *, num_particles: int = 10, seed: int = 0) -> dict:
    """How well the model explains held-out frames, for an env without ground truth.

    Returns ``elbo_per_frame`` (the filter's ELBO term log (1/K) Σ_k w_t^k per frame, nats,
    higher is better), ``reconstruction_mse`` (mean squared error per pixel value in [0, 1] of
    the weight-averaged rendered particles against the frame) and ``num_frames``, over the
    ``valid`` steps of ``episodes`` (all when absent).
    """
    with torch.no_grad():
        traj = filter_episodes(model, episodes["pixels"], episodes.get("action", None), num_particles=num_particles,
                               seed=seed, reconstruction=True)
    valid = episodes.get("valid", None)
    mask = valid.bool() if valid is not None else torch.ones(episodes.shape, dtype=torch.bool)
    return {"elbo_per_frame": float(traj["elbo_terms"][mask].mean()),
            "reconstruction_mse": float(traj["reconstruction_error"][mask].mean()),
            "num_frames": int(mask.sum())}
