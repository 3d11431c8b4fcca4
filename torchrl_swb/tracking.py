"""Quick tracking metrics of a belief trajectory against ground truth (paper appendix
"Tracking and Generation Metrics").

The paper matches ground-truth objects to object files per particle, MOT style, and reports
each count as a weighted average over particles with the weights ``w_t^k``. This module does
the same for four figures of the world model's quick tracking quality bar (:data:`QUALITY_BARS`):

1. :func:`visible_position_error` — distance from a visible object to its file;
2. :func:`reattachment_rate` — after a long invisible stretch, does the object get its old id?
3. :func:`false_files_per_step` — visible files that explain no visible object;
4. :func:`imagination_hit_rate` — while invisible, is the remembered file near the object?

Pure numpy, evaluation only: nothing here carries gradient. One episode at a time; pool
episodes with :func:`aggregate`, which sums numerators and denominators.

Shapes (T steps, K particles, N files, J ground-truth objects). ``belief`` is a mapping with

* ``log_weights`` float [T, K] — normalised or not (normalised here with logsumexp);
* ``ids`` int [T, K, N] — 0 = inactive file; constant along a lineage while active;
* ``visible`` bool [T, K, N]; ``position`` float [T, K, N, 2] (image coords in [-1, 1]);
* ``ancestors`` int [T, K] — particle k at step t descends from particle ``ancestors[t, k]``
  at step t−1 (resampling happens at the start of a step; ``ancestors[0]`` is not read);

``gt`` is a mapping with ``gt_position`` float [T, J, 2], ``gt_visible`` and ``gt_present``
bool [T, J] (an object counts as visible only where it is also present).

Matching (:func:`match_files`): per step and particle, the Hungarian algorithm on Euclidean
distance, pairs farther than ``max_distance`` forbidden. As in py-motmetrics, the assignment
first maximises the number of allowed pairs, then minimises their total distance.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import cached_property

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.special import logsumexp

__all__ = [
    "MAX_DISTANCE",
    "MIN_GAP",
    "DELAY",
    "RADIUS",
    "QUALITY_BARS",
    "RATIOS",
    "normalized_weights",
    "lineage",
    "match_files",
    "reattachment_events",
    "visible_position_error",
    "reattachment_rate",
    "false_files_per_step",
    "imagination_hit_rate",
    "quick_tracking_metrics",
    "aggregate",
    "meets_quality_bar",
]

# Input keys (the names of the brief; ``gt_*`` as the envs write them).
LOG_WEIGHTS, IDS, VISIBLE, POSITION = "log_weights", "ids", "visible", "position"
ANCESTORS = "ancestors"
GT_POSITION, GT_VISIBLE, GT_PRESENT = "gt_position", "gt_visible", "gt_present"

#: Pairs farther than this (image units; the image spans 2) are never matched.
MAX_DISTANCE = 0.3
#: Shortest invisible stretch (steps) that makes a re-attachment event.
MIN_GAP = 10
#: Steps after re-appearance at which re-attachment is judged.
DELAY = 3
#: A remembered file within this distance of the hidden object is an imagination hit.
RADIUS = 0.15

#: figure -> (comparison, threshold). Also wanted, across runs: imagination higher at K=10 than K=1.
QUALITY_BARS = {
    "visible_position_error": ("<", 0.08),
    "reattachment_rate": (">=", 0.8),
    "false_files_per_step": ("<=", 0.1),
    "imagination_hit_rate": (">=", 0.6),
}
#: ratio key -> (numerator key, denominator key) of every figure; what :func:`aggregate` pools.
RATIOS = {
    "visible_position_error": ("visible_position_error_sum", "num_visible_object_steps"),
    "reattachment_rate": ("reattachment_successes", "num_reattachment_events"),
    "false_files_per_step": ("false_files_sum", "num_steps"),
    "imagination_hit_rate": ("imagination_hits", "num_invisible_object_steps"),
    "imagination_hit_rate_weighted": ("imagination_hits_weighted", "num_invisible_object_steps"),
}


def _ratio(numerator: float, denominator: float) -> float:
    return float(numerator) / float(denominator) if denominator > 0 else float("nan")


# ------------------------------------------------------------------------ pure helpers ---
def normalized_weights(log_weights: np.ndarray) -> np.ndarray:
    """Particle weights ``w_t^k = softmax_k(log_weights[t])``, computed with logsumexp.

    Args:
        log_weights: ``[T, K]`` log-weights, normalised or not; ``-inf`` is a zero weight.

    Returns:
        ``[T, K]`` weights summing to one over ``K``.

    Raises:
        ValueError: on NaN or ``+inf``, or when every weight of a step is ``-inf``.

    >>> normalized_weights(np.log([[1.0, 3.0]]) + 50.0)
    array([[0.25, 0.75]])
    """
    lw = np.asarray(log_weights, dtype=np.float64)
    if lw.ndim != 2 or lw.shape[1] == 0:
        raise ValueError(f"log_weights must have shape [T, K] with K >= 1, got {lw.shape}")
    bad = np.isnan(lw) | np.isposinf(lw)
    if bad.any():
        steps = np.flatnonzero(bad.any(1)).tolist()
        raise ValueError(f"log_weights contain NaN or +inf at steps {steps}")
    dead = np.isneginf(lw).all(1)
    if dead.any():
        raise ValueError(f"every particle weight is -inf at steps {np.flatnonzero(dead).tolist()}")
    return np.exp(lw - logsumexp(lw, axis=1, keepdims=True))


def lineage(ancestors: np.ndarray, t_from: int, t_to: int) -> np.ndarray:
    """Index at step ``t_from`` of the ancestor of each particle at step ``t_to``.

    Follows ``k <- ancestors[s, k]`` for ``s = t_to, ..., t_from + 1``.

    Args:
        ancestors: ``[T, K]`` int, ``ancestors[t, k]`` = parent at ``t − 1`` of particle k at t.
        t_from: the earlier step.
        t_to: the later step, ``t_from <= t_to < T``.

    Returns:
        ``[K]`` int; ``arange(K)`` when ``t_from == t_to``.

    >>> anc = np.array([[0, 1, 2], [2, 0, 1], [1, 1, 2]])
    >>> lineage(anc, 0, 2)   # particle 0 at t=2 <- 1 at t=1 <- 0 at t=0
    array([0, 0, 1])
    """
    anc = np.asarray(ancestors)
    if anc.ndim != 2:
        raise ValueError(f"ancestors must have shape [T, K], got {anc.shape}")
    if not 0 <= t_from <= t_to < anc.shape[0]:
        raise ValueError(f"need 0 <= t_from <= t_to < T={anc.shape[0]}, got {t_from}, {t_to}")
    index = np.arange(anc.shape[1])
    for s in range(t_to, t_from, -1):
        index = anc[s, index]
    return index


def _assign(distance: np.ndarray, allowed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Most allowed pairs, then least total distance, of one ``[J', N']`` problem."""
    forbidden_cost = distance[allowed].sum() + 1.0  # > any sum of allowed costs
    rows, cols = linear_sum_assignment(np.where(allowed, distance, forbidden_cost))
    keep = allowed[rows, cols]
    return rows[keep], cols[keep]


def match_files(
    gt_position: np.ndarray,
    gt_mask: np.ndarray,
    position: np.ndarray,
    file_mask: np.ndarray,
    max_distance: float = MAX_DISTANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian matching of ground-truth objects to files, per step and particle.

    Only objects with ``gt_mask`` and files with ``file_mask`` take part; pairs farther than
    ``max_distance`` are forbidden. Maximises the number of pairs, then minimises their total
    Euclidean distance (the py-motmetrics convention, paper appendix "Tracking and Generation
    Metrics").

    Args:
        gt_position: ``[T, J, 2]`` object positions.
        gt_mask: ``[T, J]`` bool, objects to match.
        position: ``[T, K, N, 2]`` file positions.
        file_mask: ``[T, K, N]`` bool, files that may be matched.
        max_distance: largest distance of a matched pair (inclusive).

    Returns:
        ``(match, distance)``: ``match`` ``[T, K, J]`` int, the file matched to object j in
        particle k at step t or −1; ``distance`` ``[T, K, J]`` float, its distance or NaN.

    >>> m, d = match_files(np.array([[[0.0, 0.0]]]), np.array([[True]]),
    ...                    np.array([[[[0.9, 0.9], [0.1, 0.0]]]]), np.array([[[True, True]]]))
    >>> m.tolist(), d.round(3).tolist()
    ([[[1]]], [[[0.1]]])
    """
    gt_position, position = np.asarray(gt_position, float), np.asarray(position, float)
    gt_mask, file_mask = np.asarray(gt_mask, bool), np.asarray(file_mask, bool)
    T, K, N = file_mask.shape
    J = gt_mask.shape[1]
    if gt_position.shape != (T, J, 2) or position.shape != (T, K, N, 2):
        raise ValueError(
            f"shapes do not fit: gt_position {gt_position.shape}, gt_mask {gt_mask.shape}, "
            f"position {position.shape}, file_mask {file_mask.shape}"
        )
    # [T, 1, J, 1, 2] - [T, K, 1, N, 2] -> distance [T, K, J, N]
    distance = np.linalg.norm(gt_position[:, None, :, None] - position[:, :, None], axis=-1)
    allowed = gt_mask[:, None, :, None] & file_mask[:, :, None, :] & (distance <= max_distance)
    match = np.full((T, K, J), -1, dtype=np.int64)
    for t in range(T):
        for k in range(K):
            ok = allowed[t, k]
            rows, cols = np.flatnonzero(ok.any(1)), np.flatnonzero(ok.any(0))
            if rows.size:
                grid = np.ix_(rows, cols)
                r, c = _assign(distance[t, k][grid], ok[grid])
                match[t, k, rows[r]] = cols[c]
    matched = np.take_along_axis(distance, np.maximum(match, 0)[..., None], -1)[..., 0]
    return match, np.where(match >= 0, matched, np.nan)


def reattachment_events(
    gt_visible: np.ndarray, min_gap: int = MIN_GAP, delay: int = DELAY
) -> list[tuple[int, int, int]]:
    """Re-attachment events ``(j, t1, t2)`` of one episode.

    An event is an invisible stretch of at least ``min_gap`` steps of object j between two
    visible steps: ``t1`` is the last visible step before it, ``t2`` the first visible step
    after it plus ``delay``; skipped when ``t2 >= T`` or j is not visible at ``t2``.

    Args:
        gt_visible: ``[T, J]`` bool.
        min_gap: shortest invisible stretch.
        delay: steps after re-appearance.

    Returns:
        Events sorted by object, then time.

    >>> vis = np.array([1, 0, 0, 1, 1, 1], dtype=bool)[:, None]
    >>> reattachment_events(vis, min_gap=2, delay=1)
    [(0, 0, 4)]
    """
    gt_visible = np.asarray(gt_visible, dtype=bool)
    T, J = gt_visible.shape
    events = []
    for j in range(J):
        seen = np.flatnonzero(gt_visible[:, j])
        for t1, back in zip(seen[:-1], seen[1:]):
            t2 = back + delay
            if back - t1 - 1 >= min_gap and t2 < T and gt_visible[t2, j]:
                events.append((j, int(t1), int(t2)))
    return events


# --------------------------------------------------------------------------- the episode ---
class _Episode:
    """Validated arrays of one episode, with the matchings computed once."""

    def __init__(self, belief: Mapping, gt: Mapping, max_distance: float):
        self.log_weights = np.asarray(belief[LOG_WEIGHTS], dtype=np.float64)
        self.ids = np.asarray(belief[IDS])
        self.visible = np.asarray(belief[VISIBLE], dtype=bool)
        self.position = np.asarray(belief[POSITION], dtype=np.float64)
        self.ancestors = np.asarray(belief[ANCESTORS])
        self.gt_position = np.asarray(gt[GT_POSITION], dtype=np.float64)
        self.gt_present = np.asarray(gt[GT_PRESENT], dtype=bool)
        self.gt_visible = np.asarray(gt[GT_VISIBLE], dtype=bool) & self.gt_present
        self.max_distance = float(max_distance)
        self._check()

    def _check(self) -> None:
        if self.ids.ndim != 3:
            raise ValueError(f"{IDS} must have shape [T, K, N], got {self.ids.shape}")
        T, K, N = self.ids.shape
        J = self.gt_present.shape[-1] if self.gt_present.ndim == 2 else -1
        expected = {
            LOG_WEIGHTS: (self.log_weights, (T, K)),
            VISIBLE: (self.visible, (T, K, N)),
            POSITION: (self.position, (T, K, N, 2)),
            ANCESTORS: (self.ancestors, (T, K)),
            GT_POSITION: (self.gt_position, (T, J, 2)),
            GT_VISIBLE: (self.gt_visible, (T, J)),
            GT_PRESENT: (self.gt_present, (T, J)),
        }
        for key, (array, shape) in expected.items():
            if array.shape != shape:
                raise ValueError(
                    f"{key} must have shape {shape}, got {array.shape} "
                    f"(T={T}, K={K}, N={N} from {IDS}, J={J} from {GT_PRESENT})"
                )
        for key, array in ((IDS, self.ids), (ANCESTORS, self.ancestors)):
            if not np.issubdtype(array.dtype, np.integer):
                raise ValueError(f"{key} must be integer, got {array.dtype}")
        if ((self.ancestors < 0) | (self.ancestors >= K)).any():
            raise ValueError(f"{ANCESTORS} must lie in [0, K={K})")
        if not self.max_distance > 0:
            raise ValueError(f"max_distance must be > 0, got {self.max_distance}")

    @cached_property
    def weights(self) -> np.ndarray:  # [T, K]
        return normalized_weights(self.log_weights)

    @cached_property
    def matching(self) -> tuple[np.ndarray, np.ndarray]:  # present objects <-> active files
        return match_files(
            self.gt_position, self.gt_present, self.position, self.ids > 0, self.max_distance
        )

    @cached_property
    def matched_id(self) -> np.ndarray:  # [T, K, J], 0 where unmatched
        match = self.matching[0]
        ids = np.take_along_axis(self.ids, np.maximum(match, 0), axis=-1)
        return np.where(match >= 0, ids, 0)


# ------------------------------------------------------------------------------ figures ---
def _visible_position_error(ep: _Episode) -> dict:
    match, distance = ep.matching
    error = np.where(match >= 0, distance, ep.max_distance)  # [T, K, J]
    per_object = np.einsum("tk,tkj->tj", ep.weights, error)  # [T, J]
    total, count = per_object[ep.gt_visible].sum(), int(ep.gt_visible.sum())
    return {
        "visible_position_error": _ratio(total, count),
        "visible_position_error_sum": float(total),
        "num_visible_object_steps": count,
    }


def _reattachment_rate(ep: _Episode, min_gap: int, delay: int) -> dict:
    successes, events = 0.0, reattachment_events(ep.gt_visible, min_gap, delay)
    for j, t1, t2 in events:
        before = ep.matched_id[t1, lineage(ep.ancestors, t1, t2), j]  # [K], in the ancestor
        after = ep.matched_id[t2, :, j]  # [K]
        successes += ep.weights[t2] @ ((before > 0) & (before == after))
    return {
        "reattachment_rate": _ratio(successes, len(events)),
        "reattachment_successes": float(successes),
        "num_reattachment_events": len(events),
    }


def _false_files_per_step(ep: _Episode) -> dict:
    shown = ep.visible & (ep.ids > 0)  # [T, K, N]
    match, _ = match_files(ep.gt_position, ep.gt_visible, ep.position, shown, ep.max_distance)
    false = shown.sum(-1) - (match >= 0).sum(-1)  # [T, K]
    total = float((ep.weights * false).sum())
    return {
        "false_files_per_step": _ratio(total, false.shape[0]),
        "false_files_sum": total,
        "num_steps": int(false.shape[0]),
    }


def remembered_ids(ep: _Episode):
    """``(t, remembered [K, J], query [J])`` for every step with hidden, seen-before objects.

    ``remembered[k, j]``: the id of the file matched to object j at its last visible step in
    particle k's ancestor (0 where it was unmatched); the memories follow the lineage at each
    resampling. The bookkeeping of the imagination figure, shared with :mod:`torchrl_swb.appearance`.
    """
    T, K, _ = ep.ids.shape
    remembered = np.zeros((K, ep.gt_present.shape[1]), dtype=ep.matched_id.dtype)  # [K, J]
    seen = np.zeros(ep.gt_present.shape[1], dtype=bool)
    for t in range(T):
        if t > 0:  # resampling at the start of step t: memories follow the lineage
            remembered = remembered[ep.ancestors[t]]
        shown = ep.gt_visible[t]
        remembered[:, shown] = ep.matched_id[t][:, shown]
        seen |= shown
        query = ep.gt_present[t] & ~shown & seen  # [J]
        if query.any():
            yield t, remembered, query


def _imagination_hit_rate(ep: _Episode, radius: float) -> dict:
    hits, hits_weighted, count = 0, 0.0, 0
    for t, remembered, query in remembered_ids(ep):
        # [K, 1, N, 2] - [1, J, 1, 2] -> [K, J, N]
        offset = ep.position[t][:, None] - ep.gt_position[t][None, :, None]
        near = np.linalg.norm(offset, axis=-1) <= radius
        same = (ep.ids[t][:, None, :] == remembered[:, :, None]) & (remembered[:, :, None] > 0)
        hit = (near & same).any(-1)[:, query]  # [K, Jq]
        hits += int(hit.any(0).sum())
        hits_weighted += float((ep.weights[t] @ hit).sum())
        count += int(query.sum())
    return {
        "imagination_hit_rate": _ratio(hits, count),
        "imagination_hits": hits,
        "imagination_hit_rate_weighted": _ratio(hits_weighted, count),
        "imagination_hits_weighted": hits_weighted,
        "num_invisible_object_steps": count,
    }


def visible_position_error(
    belief: Mapping, gt: Mapping, *, max_distance: float = MAX_DISTANCE
) -> dict:
    """Weighted distance from each visible object to its matched file (bar: < 0.08).

    Per visible (t, j): ``Σ_k w_t^k d_k``, ``d_k`` the distance to the file matched to j in
    particle k (any active file, visible or not), or ``max_distance`` if j is unmatched there;
    averaged over visible (t, j).

    Args:
        belief: mapping with ``log_weights`` [T, K], ``ids`` / ``visible`` [T, K, N],
            ``position`` [T, K, N, 2], ``ancestors`` [T, K] (see the module docstring).
        gt: mapping with ``gt_position`` [T, J, 2], ``gt_visible`` / ``gt_present`` [T, J].
        max_distance: pairs farther than this are not matched.

    Returns:
        ``visible_position_error`` (NaN without visible objects), ``visible_position_error_sum``,
        ``num_visible_object_steps``.

    >>> one = np.ones((1, 1, 1), dtype=bool)   # T = K = N = J = 1
    >>> belief = dict(log_weights=np.zeros((1, 1)), ids=one.astype(int), visible=one,
    ...               position=np.array([[[[0.1, 0.0]]]]), ancestors=np.zeros((1, 1), dtype=int))
    >>> gt = dict(gt_position=np.zeros((1, 1, 2)), gt_visible=one[0], gt_present=one[0])
    >>> visible_position_error(belief, gt)["visible_position_error"]
    0.1
    >>> belief["position"] += 0.5   # now too far: unmatched, counts max_distance
    >>> visible_position_error(belief, gt)["visible_position_error"]
    0.3
    """
    return _visible_position_error(_Episode(belief, gt, max_distance))


def reattachment_rate(
    belief: Mapping, gt: Mapping, *, max_distance: float = MAX_DISTANCE,
    min_gap: int = MIN_GAP, delay: int = DELAY,
) -> dict:
    """Weighted fraction of re-appearances where the object gets its old id back (bar: ≥ 0.8).

    For each event of :func:`reattachment_events`, particle k at ``t2`` succeeds when the id
    of its file matched to j equals the id of the file matched to j at ``t1`` in its ancestor
    (:func:`lineage`), both existing; the event scores ``Σ_k w_{t2}^k 1[success_k]``.

    Args:
        belief: mapping with ``log_weights`` [T, K], ``ids`` / ``visible`` [T, K, N],
            ``position`` [T, K, N, 2], ``ancestors`` [T, K] (see the module docstring).
        gt: mapping with ``gt_position`` [T, J, 2], ``gt_visible`` / ``gt_present`` [T, J].
        max_distance: pairs farther than this are not matched.
        min_gap: shortest invisible stretch that makes an event.
        delay: steps after re-appearance at which the match is judged.

    Returns:
        ``reattachment_rate`` (NaN without events), ``reattachment_successes``,
        ``num_reattachment_events``.

    >>> vis = np.array([[True], [False], [True]])   # [T=3, J=1]: hidden at t = 1
    >>> belief = dict(log_weights=np.zeros((3, 1)), ids=np.array([1, 1, 2]).reshape(3, 1, 1),
    ...               visible=vis[:, :, None], position=np.zeros((3, 1, 1, 2)),
    ...               ancestors=np.zeros((3, 1), dtype=int))
    >>> gt = dict(gt_position=np.zeros((3, 1, 2)), gt_visible=vis, gt_present=np.ones_like(vis))
    >>> reattachment_rate(belief, gt, min_gap=1, delay=0)["reattachment_rate"]   # 1 came back as 2
    0.0
    """
    return _reattachment_rate(_Episode(belief, gt, max_distance), min_gap, delay)


def false_files_per_step(
    belief: Mapping, gt: Mapping, *, max_distance: float = MAX_DISTANCE
) -> dict:
    """Weighted count of visible active files matching no visible object, per step (bar: ≤ 0.1).

    Visible files (``visible & id > 0``) are matched to visible objects by :func:`match_files`;
    the unmatched ones of particle k count, weighted by ``w_t^k``, averaged over all T steps.

    Args:
        belief: mapping with ``log_weights`` [T, K], ``ids`` / ``visible`` [T, K, N],
            ``position`` [T, K, N, 2], ``ancestors`` [T, K] (see the module docstring).
        gt: mapping with ``gt_position`` [T, J, 2], ``gt_visible`` / ``gt_present`` [T, J].
        max_distance: pairs farther than this are not matched.

    Returns:
        ``false_files_per_step``, ``false_files_sum``, ``num_steps``.

    >>> one = np.ones((1, 1, 1), dtype=bool)   # T = K = N = J = 1
    >>> belief = dict(log_weights=np.zeros((1, 1)), ids=one.astype(int), visible=one,
    ...               position=np.full((1, 1, 1, 2), 0.5), ancestors=np.zeros((1, 1), dtype=int))
    >>> gt = dict(gt_position=np.zeros((1, 1, 2)), gt_visible=one[0], gt_present=one[0])
    >>> false_files_per_step(belief, gt)["false_files_per_step"]   # the file explains nothing
    1.0
    """
    return _false_files_per_step(_Episode(belief, gt, max_distance))


def imagination_hit_rate(
    belief: Mapping, gt: Mapping, *, max_distance: float = MAX_DISTANCE, radius: float = RADIUS,
) -> dict:
    """Fraction of hidden object-steps where a remembered file is near the object (bar: ≥ 0.6).

    Over (t, j) with j present, invisible, and visible before: ``t1`` is its last visible step;
    particle k hits when it has an active file, visible or not, within ``radius`` (inclusive) of
    the true position whose id is that of the file matched to j at ``t1`` in k's ancestor.
    The step is a hit when some particle hits; the weighted version scores ``Σ_k w_t^k 1[hit_k]``.

    Args:
        belief: mapping with ``log_weights`` [T, K], ``ids`` / ``visible`` [T, K, N],
            ``position`` [T, K, N, 2], ``ancestors`` [T, K] (see the module docstring).
        gt: mapping with ``gt_position`` [T, J, 2], ``gt_visible`` / ``gt_present`` [T, J].
        max_distance: pairs farther than this are not matched.
        radius: largest distance of a hit.

    Returns:
        ``imagination_hit_rate``, ``imagination_hits``, ``imagination_hit_rate_weighted``,
        ``imagination_hits_weighted``, ``num_invisible_object_steps`` (rates NaN when 0).

    >>> vis = np.array([[True], [False], [True]])   # [T=3, J=1]: hidden at t = 1
    >>> belief = dict(log_weights=np.zeros((3, 1)), ids=np.array([1, 1, 2]).reshape(3, 1, 1),
    ...               visible=vis[:, :, None], position=np.zeros((3, 1, 1, 2)),
    ...               ancestors=np.zeros((3, 1), dtype=int))
    >>> gt = dict(gt_position=np.zeros((3, 1, 2)), gt_visible=vis, gt_present=np.ones_like(vis))
    >>> imagination_hit_rate(belief, gt)["imagination_hit_rate"]   # at t = 1, id 1 is on it
    1.0
    """
    return _imagination_hit_rate(_Episode(belief, gt, max_distance), radius)


def quick_tracking_metrics(
    belief: Mapping, gt: Mapping, *, max_distance: float = MAX_DISTANCE, min_gap: int = MIN_GAP,
    delay: int = DELAY, radius: float = RADIUS,
) -> dict:
    """Every figure of the quick tracking bar for one episode, matching once.

    Args:
        belief, gt, max_distance, min_gap, delay, radius: as in the figure functions.

    Returns:
        The union of the dicts of :func:`visible_position_error`, :func:`reattachment_rate`,
        :func:`false_files_per_step` and :func:`imagination_hit_rate`.

    A perfect tracker (one particle, one file on one object, hidden for 10 steps):

    >>> T = 20
    >>> vis = np.ones((T, 1), dtype=bool); vis[5:15] = False
    >>> pos = np.zeros((T, 1, 2))
    >>> belief = dict(log_weights=np.zeros((T, 1)), ids=np.ones((T, 1, 1), dtype=int),
    ...               visible=vis[:, :, None], position=pos[:, :, None],
    ...               ancestors=np.zeros((T, 1), dtype=int))
    >>> gt = dict(gt_position=pos, gt_visible=vis, gt_present=np.ones((T, 1), dtype=bool))
    >>> m = quick_tracking_metrics(belief, gt)
    >>> [m[k] for k in QUALITY_BARS], m["num_reattachment_events"], m["num_invisible_object_steps"]
    ([0.0, 1.0, 0.0, 1.0], 1, 10)
    """
    ep = _Episode(belief, gt, max_distance)
    return {
        **_visible_position_error(ep),
        **_reattachment_rate(ep, min_gap, delay),
        **_false_files_per_step(ep),
        **_imagination_hit_rate(ep, radius),
    }


def aggregate(episodes: Sequence[Mapping]) -> dict:
    """Pool episodes: sum the numerators and denominators of :data:`RATIOS`, then divide.

    A figure is pooled when its numerator and denominator are in the first episode; every
    other episode must have them too.

    Args:
        episodes: dicts returned by :func:`quick_tracking_metrics` or the figure functions.

    Returns:
        The pooled ratios (NaN for a zero denominator) with the summed numerators and counts.

    Raises:
        ValueError: for no episodes, or an episode that lacks a pooled key.

    >>> a = dict(reattachment_successes=1.0, num_reattachment_events=1)
    >>> b = dict(reattachment_successes=0.0, num_reattachment_events=3)
    >>> aggregate([a, b])["reattachment_rate"]   # 1/4, not the mean of 1 and 0
    0.25
    """
    if not episodes:
        raise ValueError("aggregate needs at least one episode")
    pooled = {}
    for name, (num, den) in RATIOS.items():
        if num not in episodes[0] or den not in episodes[0]:
            continue
        missing = [i for i, e in enumerate(episodes) if num not in e or den not in e]
        if missing:
            raise ValueError(f"episodes {missing} lack {num!r} or {den!r} for {name!r}")
        pooled[num] = sum(e[num] for e in episodes)
        pooled[den] = sum(e[den] for e in episodes)
        pooled[name] = _ratio(pooled[num], pooled[den])
    return pooled


def meets_quality_bar(metrics: Mapping) -> dict:
    """Which figures of :data:`QUALITY_BARS` ``metrics`` meets (a NaN figure does not).

    Args:
        metrics: one episode's or :func:`aggregate`'s dict.

    Returns:
        figure -> bool, for the figures present in ``metrics``.

    >>> meets_quality_bar({"visible_position_error": 0.05, "reattachment_rate": 0.5})
    {'visible_position_error': True, 'reattachment_rate': False}
    """
    compare = {"<": np.less, "<=": np.less_equal, ">=": np.greater_equal}
    return {
        name: bool(compare[op](metrics[name], bar))
        for name, (op, bar) in QUALITY_BARS.items()
        if name in metrics
    }
