"""Belief metrics of the paper: KDE log-likelihood of the true object states, MOT-A components
and the ID count error (appendix "Tracking and Generation Metrics"; figures of the MOT error
metrics and of the error in number of spawned IDs).

Pure numpy on one episode; :func:`aggregate` gives means and standard errors over episodes.
Evaluation only: nothing here carries gradient.

Shapes (T steps, K particles, N files, J ground-truth objects), as in :mod:`torchrl_swb.tracking`:
``belief`` maps ``log_weights`` [T, K] (normalised here), ``ids`` int [T, K, N] (0 = inactive,
unique among the active files of a particle), ``visible`` bool [T, K, N], ``position``
[T, K, N, 2] (image coordinates in [-1, 1]) and ``ancestors`` [T, K] (particle k at t descends
from ``ancestors[t, k]`` at t - 1); ``gt`` maps ``gt_position`` [T, J, 2], ``gt_visible`` and
``gt_present`` bool [T, J]. Objects that are not present are left out of every metric.

Choices the paper leaves open:

1. Matching (:func:`mot_match`), the CLEAR-MOT rule of py-motmetrics run in every particle:
   each present object keeps the file id it was last matched to in the particle's lineage when
   that file is still active and within ``max_distance`` (Euclidean, inclusive); the remaining
   objects and active files, visible or not, are paired by the Hungarian algorithm (most pairs,
   then least total distance, :func:`~torchrl_swb.tracking.match_files`).
2. KDE: ``log p(y_t) = log sum_k w_t^k prod_j kappa(y_tj | file n_j of particle k)`` over present
   objects, with Gaussian kernels of a fixed bandwidth (the same for every model). A missing
   file (object unmatched) gets a random position u ~ Uniform([-1, 1]^2): by default its kernel
   is the expectation over u, ``E_u N(y | u, h^2 I)`` in closed form (:func:`log_uniform_kernel`,
   about log 1/4 inside the image); ``missing="sample"`` draws u from a seeded generator instead.
   Its segment is a black (all-zero) image. Note that a matched file farther than about 3.3 h
   scores below a missing one: that is the paper's rule, kept as is.
3. MOT-A components (:func:`mot_components`): each particle at the last step is followed back
   through its ancestors, its trajectory scored by py-motmetrics with visible objects as ground
   truth and visible active files as hypotheses (id = file id), and the counts are averaged
   with the final weights ``w_{T-1}^k``: those weigh whole trajectories (the lineage of a final
   particle with its final weight is a draw of the smoothing distribution).
"""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import motmetrics as mm
import numpy as np
from scipy.special import log_ndtr, logsumexp

from .tracking import MAX_DISTANCE, _Episode, lineage, match_files, normalized_weights

__all__ = [
    "MAX_DISTANCE",
    "POSITION_BANDWIDTH",
    "SEGMENT_BANDWIDTH",
    "MOT_METRICS",
    "kde_log_likelihood",
    "log_uniform_kernel",
    "mot_match",
    "position_log_likelihood",
    "segment_log_likelihood",
    "mot_counts_per_particle",
    "mot_components",
    "id_count_error",
    "episode_metrics",
    "aggregate",
]

#: Kernel std of the position KDE (image units; the image spans 2, a 64-pixel image 1.6 pixels).
POSITION_BANDWIDTH = 0.05
#: Kernel std per pixel of the segment KDE (pixel values in [0, 1]).
SEGMENT_BANDWIDTH = 0.1
#: py-motmetrics figures computed per particle (counts summed over the episode).
MOT_METRICS = ("num_false_positives", "num_misses", "num_switches", "num_migrate", "num_ascend",
               "num_transfer", "num_objects", "mota")


# ------------------------------------------------------------------------ pure numerics ---
def _log_gaussian(sq_distance: np.ndarray, dim: int, bandwidth: float) -> np.ndarray:
    """``log N(y | x, h^2 I_dim)`` from ``||y - x||^2``."""
    return -0.5 * dim * np.log(2 * np.pi * bandwidth**2) - sq_distance / (2 * bandwidth**2)


def kde_log_likelihood(log_weights: np.ndarray, log_kernel: np.ndarray,
                       mask: np.ndarray) -> np.ndarray:
    """``log sum_k w_t^k prod_{j in mask_t} exp(log_kernel[t, k, j])`` per step.

    Args:
        log_weights: ``[T, K]`` particle log-weights, normalised here (logsumexp).
        log_kernel: ``[T, K, J]`` log kernel of object j under particle k.
        mask: ``[T, J]`` bool, the objects in the product.

    Returns:
        ``[T]``; NaN at steps with no object in ``mask``.

    >>> lk = np.log([[[0.2], [0.6]]])                      # T = 1, K = 2, J = 1
    >>> ll = kde_log_likelihood(np.log([[1.0, 3.0]]), lk, np.ones((1, 1), bool))
    >>> bool(np.isclose(ll[0], np.log(0.25 * 0.2 + 0.75 * 0.6)))
    True
    """
    with np.errstate(divide="ignore"):
        log_w = np.log(normalized_weights(log_weights))  # [T, K]
    mask = np.asarray(mask, bool)
    joint = np.where(mask[:, None, :], log_kernel, 0.0).sum(-1)  # [T, K]
    return np.where(mask.any(1), logsumexp(log_w + joint, axis=1), np.nan)


def log_uniform_kernel(y: np.ndarray, bandwidth: float) -> np.ndarray:
    """``log E_u N(y | u, h^2 I)``, u ~ Uniform([-1, 1]^2): the kernel of a missing file's position.

    Per axis ``(Phi((1 - y)/h) - Phi((-1 - y)/h)) / 2``, computed with ``log_ndtr`` on ``|y|``
    (the square is symmetric), so it stays finite far outside the image.

    Args:
        y: ``[..., 2]`` positions.
        bandwidth: kernel std h.

    Returns:
        ``[...]``.

    >>> bool(np.isclose(log_uniform_kernel(np.zeros(2), 0.05), np.log(0.25), rtol=1e-12, atol=0))  # centre: 1/4
    True
    >>> round(float(log_uniform_kernel(np.array([1.0, 0.0]), 0.05) - np.log(0.125)), 6)  # edge
    0.0
    """
    y = np.abs(np.asarray(y, dtype=np.float64))
    hi, lo = log_ndtr((1 - y) / bandwidth), log_ndtr((-1 - y) / bandwidth)
    return (hi + np.log1p(-np.exp(lo - hi)) - np.log(2.0)).sum(-1)


# ----------------------------------------------------------------------------- matching ---
def _check_unique_ids(ids: np.ndarray) -> None:
    s = np.sort(ids, axis=-1)
    dup = (s[..., 1:] == s[..., :-1]) & (s[..., 1:] > 0)
    if dup.any():
        t, k = np.argwhere(dup.any(-1))[0]
        raise ValueError(f"active file ids must be unique per particle; step {t}, particle {k}: "
                         f"{ids[t, k].tolist()}")


def _episode(belief: Mapping, gt: Mapping, max_distance: float) -> _Episode:
    ep = _Episode(belief, gt, max_distance)
    _check_unique_ids(ep.ids)
    return ep


def _mot_match(ep: _Episode) -> np.ndarray:
    T, K, N = ep.ids.shape
    J = ep.gt_present.shape[1]
    match = np.full((T, K, J), -1, dtype=np.int64)
    last = np.zeros((K, J), dtype=ep.ids.dtype)  # id last matched to j in the lineage, 0 none
    rows = np.arange(K)
    for t in range(T):
        if t > 0:
            last = last[ep.ancestors[t]]
        ids, active = ep.ids[t], ep.ids[t] > 0  # [K, N]
        # [1, J, 1, 2] - [K, 1, N, 2] -> [K, J, N]
        dist = np.linalg.norm(ep.gt_position[t][None, :, None] - ep.position[t][:, None], axis=-1)
        allowed = ep.gt_present[t][None, :, None] & active[:, None] & (dist <= ep.max_distance)
        claimed = np.zeros((K, N), dtype=bool)
        for j in range(J):  # 1. keep established pairs, objects in index order (as motmetrics)
            keep = allowed[:, j] & ~claimed & (ids == last[:, j, None]) & (last[:, j, None] > 0)
            has, n = keep.any(1), keep.argmax(1)
            match[t, has, j] = n[has]
            claimed[rows[has], n[has]] = True
        # 2. Hungarian on the rest, each particle as one "step" of match_files
        rest = ep.gt_present[t][None] & (match[t] < 0)  # [K, J]
        new, _ = match_files(np.broadcast_to(ep.gt_position[t], (K, J, 2)), rest,
                             ep.position[t][:, None], (active & ~claimed)[:, None],
                             ep.max_distance)  # [K, 1, J]
        match[t] = np.where(match[t] >= 0, match[t], new[:, 0])
        matched_id = np.take_along_axis(ids, np.maximum(match[t], 0), axis=1)  # [K, J]
        last = np.where(match[t] >= 0, matched_id, last)
    return match


def mot_match(belief: Mapping, gt: Mapping, *, max_distance: float = MAX_DISTANCE) -> np.ndarray:
    """CLEAR-MOT matching of present objects to active files, per step and particle.

    An object keeps the file id it was last matched to in the particle's lineage (followed
    through ``ancestors``) while that file is active and within ``max_distance``; the others
    are paired by the Hungarian algorithm (:func:`~torchrl_swb.tracking.match_files`).

    Args:
        belief: mapping with ``log_weights``, ``ids``, ``visible``, ``position``, ``ancestors``.
        gt: mapping with ``gt_position``, ``gt_visible``, ``gt_present``.
        max_distance: largest distance of a matched pair (inclusive).

    Returns:
        ``[T, K, J]`` int: the file index matched to object j in particle k at step t, or -1.

    Raises:
        ValueError: on wrong shapes or an id used twice in a particle.

    Two files near one object: the Hungarian pick (file 1, nearer) is kept at t = 1 although
    file 0 is nearer then.

    >>> pos = np.array([[[[0.10, 0.0], [0.05, 0.0]]], [[[0.0, 0.0], [0.05, 0.0]]]])  # [2, 1, 2, 2]
    >>> belief = dict(log_weights=np.zeros((2, 1)), ids=np.array([[[1, 2]], [[1, 2]]]),
    ...               visible=np.ones((2, 1, 2), bool), position=pos,
    ...               ancestors=np.zeros((2, 1), int))
    >>> gt = dict(gt_position=np.zeros((2, 1, 2)), gt_visible=np.ones((2, 1), bool),
    ...           gt_present=np.ones((2, 1), bool))
    >>> mot_match(belief, gt)[:, 0, 0].tolist()
    [1, 1]
    """
    return _mot_match(_episode(belief, gt, max_distance))


# ------------------------------------------------------------------------------ the KDEs ---
def _split(name: str, ep: _Episode, log_kernel: np.ndarray) -> dict:
    """Per-step KDE over all present, visible and invisible objects, with their step means."""
    out = {}
    masks = {"": ep.gt_present, "_visible": ep.gt_visible,
             "_invisible": ep.gt_present & ~ep.gt_visible}
    for suffix, mask in masks.items():
        per_step = kde_log_likelihood(ep.log_weights, log_kernel, mask)
        out[f"{name}{suffix}_per_step"] = per_step
        out[f"{name}{suffix}"] = float(np.nanmean(per_step)) if mask.any() else float("nan")
    return out


def _matches(ep: _Episode, match: np.ndarray | None) -> np.ndarray:
    if match is None:
        return _mot_match(ep)
    match = np.asarray(match)
    expected = ep.ids.shape[:2] + (ep.gt_present.shape[1],)
    if match.shape != expected:
        raise ValueError(f"match must have shape [T, K, J] = {expected}, got {match.shape}")
    return match


def position_log_likelihood(
    belief: Mapping, gt: Mapping, *, bandwidth: float = POSITION_BANDWIDTH,
    max_distance: float = MAX_DISTANCE, missing: str = "expected",
    rng: np.random.Generator | int | None = None, match: np.ndarray | None = None,
) -> dict:
    """Position log-likelihood ``log sum_k w_t^k prod_j N(y_j | x^k_{n_j}, h^2 I)``.

    Args:
        belief: mapping with ``log_weights``, ``ids``, ``visible``, ``position``, ``ancestors``.
        gt: mapping with ``gt_position``, ``gt_visible``, ``gt_present``.
        bandwidth: kernel std h (image units).
        max_distance: matching gate.
        missing: kernel of an unmatched object: ``"expected"``, :func:`log_uniform_kernel`;
            ``"sample"``, ``N(y | u, h^2 I)`` with u ~ Uniform([-1, 1]^2) drawn from ``rng``
            as one ``[T, K, J, 2]`` array (so the draws do not depend on which are missing).
        rng: generator or seed for ``missing="sample"`` (default seed 0).
        match: ``[T, K, J]`` from :func:`mot_match`, to match once for several metrics.

    Returns:
        ``position_log_lik{,_visible,_invisible}_per_step`` ``[T]`` (over present, visible,
        invisible objects; NaN at steps without such objects) and their means over steps.

    >>> one = np.ones((1, 1, 1), dtype=bool)                       # T = K = N = J = 1
    >>> belief = dict(log_weights=np.zeros((1, 1)), ids=one.astype(int), visible=one,
    ...               position=np.array([[[[0.1, 0.0]]]]), ancestors=np.zeros((1, 1), int))
    >>> gt = dict(gt_position=np.zeros((1, 1, 2)), gt_visible=one[0], gt_present=one[0])
    >>> h = 0.05
    >>> ll = position_log_likelihood(belief, gt, bandwidth=h)["position_log_lik"]
    >>> bool(np.isclose(ll, -np.log(2 * np.pi * h**2) - 0.1**2 / (2 * h**2)))
    True
    >>> belief["ids"][:] = 0                                       # file deleted: uniform
    >>> bool(np.isclose(position_log_likelihood(belief, gt)["position_log_lik"], np.log(0.25)))
    True
    """
    if not bandwidth > 0:
        raise ValueError(f"bandwidth must be > 0, got {bandwidth}")
    ep = _episode(belief, gt, max_distance)
    match = _matches(ep, match)
    y = ep.gt_position[:, None]  # [T, 1, J, 2]
    x = np.take_along_axis(ep.position, np.maximum(match, 0)[..., None], axis=2)  # [T, K, J, 2]
    log_kernel = _log_gaussian(((y - x) ** 2).sum(-1), 2, bandwidth)  # [T, K, J]
    if missing == "expected":
        log_missing = log_uniform_kernel(y, bandwidth)  # [T, 1, J]
    elif missing == "sample":
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng or 0)
        u = gen.uniform(-1.0, 1.0, size=x.shape)  # [T, K, J, 2]
        log_missing = _log_gaussian(((y - u) ** 2).sum(-1), 2, bandwidth)
    else:
        raise ValueError(f"missing must be 'expected' or 'sample', got {missing!r}")
    return _split("position_log_lik", ep, np.where(match >= 0, log_kernel, log_missing))


def segment_log_likelihood(
    belief: Mapping, gt: Mapping, file_segments, gt_segments, *,
    bandwidth: float = SEGMENT_BANDWIDTH, max_distance: float = MAX_DISTANCE,
    match: np.ndarray | None = None,
) -> dict:
    """Segment log-likelihood ``log sum_k w_t^k prod_j N(y_j | seg^k_{n_j}, sigma^2 I_D)``.

    Objects are matched to files on positions (:func:`mot_match`); a missing file's segment is
    a black image. Works one step at a time and gathers only the matched files, so
    ``file_segments`` may be a memory map (or a CPU tensor) and is never copied whole.

    Args:
        belief: mapping with ``log_weights``, ``ids``, ``visible``, ``position``, ``ancestors``.
        gt: mapping with ``gt_position``, ``gt_visible``, ``gt_present``.
        file_segments: ``[T, K, N, C, H, W]`` each file rendered alone on black.
        gt_segments: ``[T, J, C, H, W]`` each object rendered alone on black (any image layout
            works if both use it; same value scale, e.g. floats in [0, 1]).
        bandwidth: kernel std sigma per pixel.
        max_distance: matching gate.
        match: ``[T, K, J]`` from :func:`mot_match`, to match once for several metrics.

    Returns:
        ``segment_log_lik{,_visible,_invisible}_per_step`` ``[T]`` and their means over steps.

    >>> one = np.ones((1, 1, 1), dtype=bool)                       # T = K = N = J = 1
    >>> belief = dict(log_weights=np.zeros((1, 1)), ids=one.astype(int), visible=one,
    ...               position=np.zeros((1, 1, 1, 2)), ancestors=np.zeros((1, 1), int))
    >>> gt = dict(gt_position=np.zeros((1, 1, 2)), gt_visible=one[0], gt_present=one[0])
    >>> seg = np.full((1, 1, 3, 2, 2), 0.5)                        # [T, J, C, H, W], D = 12
    >>> out = segment_log_likelihood(belief, gt, seg[:, :, None], seg, bandwidth=0.1)
    >>> bool(np.isclose(out["segment_log_lik"], -6 * np.log(2 * np.pi * 0.01)))  # exact match
    True
    """
    if not bandwidth > 0:
        raise ValueError(f"bandwidth must be > 0, got {bandwidth}")
    ep = _episode(belief, gt, max_distance)
    match = _matches(ep, match)
    T, K, N = ep.ids.shape
    J = ep.gt_present.shape[1]
    image = tuple(gt_segments.shape[2:])
    if tuple(gt_segments.shape[:2]) != (T, J) or tuple(file_segments.shape) != (T, K, N) + image:
        raise ValueError(f"need file_segments [T, K, N, *image] = {(T, K, N) + image} and "
                         f"gt_segments [T, J, *image]; got {tuple(file_segments.shape)} and "
                         f"{tuple(gt_segments.shape)}")
    D = int(np.prod(image))
    log_kernel = np.empty((T, K, J))
    rows = np.arange(K)[:, None]
    for t in range(T):
        y = np.asarray(gt_segments[t], dtype=np.float64).reshape(J, D)
        index = np.maximum(match[t], 0)  # [K, J]
        x = np.asarray(file_segments[t][rows, index], dtype=np.float64).reshape(K, J, D)
        sq = np.where(match[t] >= 0, ((y - x) ** 2).sum(-1), (y**2).sum(-1))  # [K, J]
        log_kernel[t] = _log_gaussian(sq, D, bandwidth)
    return _split("segment_log_lik", ep, log_kernel)


# ---------------------------------------------------------------------------------- MOT ---
def _accumulators(ep: _Episode) -> list[mm.MOTAccumulator]:
    T, K, _ = ep.ids.shape
    path = np.stack([lineage(ep.ancestors, s, T - 1) for s in range(T)])  # [T, K]
    shown = ep.visible & (ep.ids > 0)
    accs = [mm.MOTAccumulator(auto_id=True) for _ in range(K)]
    for t in range(T):
        oids = np.flatnonzero(ep.gt_visible[t])
        for k, acc in enumerate(accs):
            a = path[t, k]
            files = np.flatnonzero(shown[t, a])
            # [J', 1, 2] - [1, N', 2] -> [J', N']
            d = np.linalg.norm(ep.gt_position[t, oids][:, None] - ep.position[t, a, files][None],
                               axis=-1)
            acc.update(oids, ep.ids[t, a, files], np.where(d <= ep.max_distance, d, np.nan))
    return accs


def mot_counts_per_particle(
    belief: Mapping, gt: Mapping, *, max_distance: float = MAX_DISTANCE,
    metrics: Sequence[str] = MOT_METRICS,
) -> dict:
    """py-motmetrics figures of each final particle's lineage trajectory.

    Particle k at step T - 1 is followed back through ``ancestors``; at every step its visible
    active files are hypotheses (id = file id), the visible objects ground truth (id = j), and
    pairs farther than ``max_distance`` (Euclidean) may not match.

    Args:
        belief: mapping with ``log_weights``, ``ids``, ``visible``, ``position``, ``ancestors``.
        gt: mapping with ``gt_position``, ``gt_visible``, ``gt_present``.
        max_distance: matching gate.
        metrics: names known to ``motmetrics.metrics.create()``.

    Returns:
        metric -> ``[K]`` float, one value per final particle.

    One file whose id changes while it tracks one object: one switch, an ascend (a new id).

    >>> T = 3
    >>> belief = dict(log_weights=np.zeros((T, 1)), ids=np.array([1, 1, 2]).reshape(T, 1, 1),
    ...               visible=np.ones((T, 1, 1), bool), position=np.zeros((T, 1, 1, 2)),
    ...               ancestors=np.zeros((T, 1), int))
    >>> gt = dict(gt_position=np.zeros((T, 1, 2)), gt_visible=np.ones((T, 1), bool),
    ...           gt_present=np.ones((T, 1), bool))
    >>> c = mot_counts_per_particle(belief, gt)
    >>> c["num_switches"].tolist(), c["num_ascend"].tolist(), c["num_misses"].tolist()
    ([1.0], [1.0], [0.0])
    """
    ep = _episode(belief, gt, max_distance)
    accs = _accumulators(ep)
    previous = logging.root.manager.disable
    logging.disable(max(previous, logging.INFO))  # py-motmetrics logs timings on the root logger at INFO
    try:
        summary = mm.metrics.create().compute_many(accs, metrics=list(metrics),
                                                   names=[str(k) for k in range(len(accs))])
    finally:
        logging.disable(previous)
    return {name: summary[name].to_numpy(dtype=np.float64) for name in metrics}


def mot_components(belief: Mapping, gt: Mapping, *, max_distance: float = MAX_DISTANCE,
                   metrics: Sequence[str] = MOT_METRICS) -> dict:
    """MOT-A components averaged over particles with the final weights ``w_{T-1}^k``.

    Args:
        belief, gt, max_distance, metrics: as in :func:`mot_counts_per_particle`.

    Returns:
        metric -> float, ``sum_k w_{T-1}^k value_k`` (for ``mota`` this is
        ``1 - weighted errors / num_objects``, since ``num_objects`` is the same in every particle).

    >>> T = 2                                    # particle 1 (weight 3/4) shows a spurious file
    >>> belief = dict(log_weights=np.log([[1.0, 3.0]] * T), ids=np.ones((T, 2, 1), int),
    ...               visible=np.array([[[False], [True]]] * T), position=np.zeros((T, 2, 1, 2)),
    ...               ancestors=np.tile(np.arange(2), (T, 1)))
    >>> gt = dict(gt_position=np.zeros((T, 1, 2)), gt_visible=np.zeros((T, 1), bool),
    ...           gt_present=np.ones((T, 1), bool))
    >>> round(mot_components(belief, gt)["num_false_positives"], 9)   # 0.25 * 0 + 0.75 * 2
    1.5
    """
    ep = _episode(belief, gt, max_distance)
    counts = mot_counts_per_particle(belief, gt, max_distance=max_distance, metrics=metrics)
    out = {name: float(ep.weights[-1] @ value) for name, value in counts.items()}
    if "num_objects" in out:  # the visible object-steps: the same in every particle, kept exact
        out["num_objects"] = float(counts["num_objects"][0])
    return out


# ------------------------------------------------------------------------- ID count error ---
def id_count_error(belief: Mapping, gt: Mapping) -> dict:
    """Weighted number of distinct ids a particle has handed out minus the true object count.

    ``num_ids[t] = sum_k w_t^k |{ids > 0 in the lineage of particle k up to t}|`` and
    ``num_appeared[t]`` = objects present at some step <= t; negative = under-counting.

    Args:
        belief: mapping with ``log_weights``, ``ids``, ``visible``, ``position``, ``ancestors``.
        gt: mapping with ``gt_position``, ``gt_visible``, ``gt_present``.

    Returns:
        ``id_count_error_per_step``, ``num_ids_per_step``, ``num_appeared_per_step`` ``[T]``;
        ``id_count_error`` (mean over steps) and ``id_count_error_final`` (at T - 1).

    >>> ids = np.array([[1, 0], [1, 0], [1, 2]])[:, None]         # [T=3, K=1, N=2]
    >>> belief = dict(log_weights=np.zeros((3, 1)), ids=ids, visible=ids > 0,
    ...               position=np.zeros((3, 1, 2, 2)), ancestors=np.zeros((3, 1), int))
    >>> present = np.array([[1, 0, 0], [1, 1, 0], [1, 1, 1]], bool)   # [T, J=3]
    >>> gt = dict(gt_position=np.zeros((3, 3, 2)), gt_visible=present, gt_present=present)
    >>> id_count_error(belief, gt)["id_count_error_per_step"].tolist()
    [0.0, -1.0, -1.0]
    """
    ep = _episode(belief, gt, MAX_DISTANCE)
    T, K, _ = ep.ids.shape
    unique = np.unique(ep.ids[ep.ids > 0])
    code = np.searchsorted(unique, ep.ids)  # [T, K, N], valid where ids > 0
    seen = np.zeros((K, unique.size), dtype=bool)
    num_ids = np.empty((T, K))
    for t in range(T):
        if t > 0:
            seen = seen[ep.ancestors[t]]
        k, n = np.nonzero(ep.ids[t] > 0)
        seen[k, code[t, k, n]] = True
        num_ids[t] = seen.sum(1)
    weighted = (ep.weights * num_ids).sum(1)  # [T]
    appeared = np.logical_or.accumulate(ep.gt_present, axis=0).sum(1).astype(np.float64)
    error = weighted - appeared
    return {"id_count_error_per_step": error, "num_ids_per_step": weighted,
            "num_appeared_per_step": appeared, "id_count_error": float(error.mean()),
            "id_count_error_final": float(error[-1])}


# ------------------------------------------------------------------- episode / aggregate ---
def episode_metrics(
    belief: Mapping, gt: Mapping, *, file_segments=None, gt_segments=None,
    position_bandwidth: float = POSITION_BANDWIDTH, segment_bandwidth: float = SEGMENT_BANDWIDTH,
    max_distance: float = MAX_DISTANCE, missing: str = "expected", rng=None,
) -> dict:
    """Every metric of this module for one episode, matching once.

    Args:
        belief, gt: as in :func:`mot_match`.
        file_segments, gt_segments: as in :func:`segment_log_likelihood`; both or neither.
        position_bandwidth, segment_bandwidth, max_distance, missing, rng: as in the metrics.

    Returns:
        The union of :func:`position_log_likelihood`, :func:`segment_log_likelihood` (when
        segments are given), :func:`mot_components` and :func:`id_count_error`.

    >>> T = 4                                      # a perfect tracker of one visible object
    >>> belief = dict(log_weights=np.zeros((T, 1)), ids=np.ones((T, 1, 1), int),
    ...               visible=np.ones((T, 1, 1), bool), position=np.zeros((T, 1, 1, 2)),
    ...               ancestors=np.zeros((T, 1), int))
    >>> gt = dict(gt_position=np.zeros((T, 1, 2)), gt_visible=np.ones((T, 1), bool),
    ...           gt_present=np.ones((T, 1), bool))
    >>> m = episode_metrics(belief, gt)
    >>> m["mota"], m["num_switches"], m["id_count_error_final"]
    (1.0, 0.0, 0.0)
    """
    if (file_segments is None) != (gt_segments is None):
        raise ValueError("pass both file_segments and gt_segments, or neither")
    match = mot_match(belief, gt, max_distance=max_distance)
    out = position_log_likelihood(belief, gt, bandwidth=position_bandwidth,
                                  max_distance=max_distance, missing=missing, rng=rng, match=match)
    if file_segments is not None:
        out.update(segment_log_likelihood(belief, gt, file_segments, gt_segments,
                                          bandwidth=segment_bandwidth, max_distance=max_distance,
                                          match=match))
    out.update(mot_components(belief, gt, max_distance=max_distance))
    out.update(id_count_error(belief, gt))
    return out


def aggregate(episodes: Sequence[Mapping]) -> dict:
    """Mean and standard error over episodes of every numeric entry, NaN ignored.

    Scalars and per-step arrays alike (element-wise; arrays of one key must share a shape).
    The standard error is ``std(ddof=1) / sqrt(n)`` over the n non-NaN episodes (NaN if n < 2).

    Args:
        episodes: dicts returned by :func:`episode_metrics` or the metric functions.

    Returns:
        ``key`` -> mean, ``key + "_se"`` -> standard error, and ``num_episodes``.

    Raises:
        ValueError: for no episodes, a key missing from some, or unequal array shapes.

    >>> out = aggregate([{"num_switches": 1.0}, {"num_switches": 3.0}, {"num_switches": np.nan}])
    >>> out["num_switches"], out["num_switches_se"], out["num_episodes"]
    (2.0, 1.0, 3)
    """
    if not episodes:
        raise ValueError("aggregate needs at least one episode")
    out: dict = {"num_episodes": len(episodes)}
    for key, first in episodes[0].items():
        if not np.issubdtype(np.asarray(first).dtype, np.number):
            continue
        missing = [i for i, e in enumerate(episodes) if key not in e]
        shapes = {np.shape(e[key]) for e in episodes if key in e}
        if missing or len(shapes) > 1:
            raise ValueError(f"{key!r}: missing from episodes {missing} or shapes differ {shapes}")
        values = np.stack([np.asarray(e[key], dtype=np.float64) for e in episodes])  # [E, ...]
        valid = ~np.isnan(values)
        n = valid.sum(0)
        filled = np.where(valid, values, 0.0)
        mean = np.divide(filled.sum(0), n, out=np.full(n.shape, np.nan), where=n > 0)
        sq = np.where(valid, (values - mean) ** 2, 0.0).sum(0)
        var = np.divide(sq, n - 1, out=np.full(n.shape, np.nan), where=n > 1)
        se = np.sqrt(var / np.maximum(n, 1))
        out[key] = float(mean) if mean.ndim == 0 else mean
        out[f"{key}_se"] = float(se) if se.ndim == 0 else se
    return out
