"""Quick tracking metrics (torchrl_swb.tracking) against hand-built episodes with known answers,
brute force, py-motmetrics, and a plain-loop reference."""
import itertools

import motmetrics as mm
import numpy as np
import pytest

from torchrl_swb.tracking import (
    MAX_DISTANCE,
    RATIOS,
    aggregate,
    false_files_per_step,
    imagination_hit_rate,
    lineage,
    match_files,
    meets_quality_bar,
    normalized_weights,
    quick_tracking_metrics,
    reattachment_events,
    reattachment_rate,
    visible_position_error,
)

# ------------------------------------------------------------------ hand-built scenario ---
# Two objects for T = 40 steps. Object 0 (y = -0.5, moving right) is hidden at steps 10..24
# (15 steps) and seen again from 25: one re-attachment event, t1 = 9, t2 = 25 + 3 = 28.
# Object 1 (y = +0.5, moving left) is always visible. They stay 1.0 apart.
T, J = 40, 2
GAP = slice(10, 25)
NUM_VISIBLE = 25 + 40  # visible object-steps
NUM_HIDDEN = 15  # hidden object-steps (object 0 in the gap)


def scenario():
    t = np.arange(T, dtype=float)
    gt_position = np.stack(
        [np.stack([-0.6 + 0.02 * t, np.full(T, -0.5)], -1),
         np.stack([0.6 - 0.02 * t, np.full(T, 0.5)], -1)], axis=1
    )  # [T, J, 2]
    gt_visible = np.ones((T, J), dtype=bool)
    gt_visible[GAP, 0] = False
    return dict(gt_position=gt_position, gt_visible=gt_visible, gt_present=np.ones((T, J), bool))


def tracker(gt, offsets=((0.0, 0.0),), weights=None, extra_files=0):
    """K particles, one file per object with id j + 1 sitting on it (+ offset of its particle),
    visible when the object is; ``extra_files`` inactive files appended. No resampling."""
    K = len(offsets)
    N = J + extra_files
    ids = np.zeros((T, K, N), dtype=np.int64)
    ids[:, :, :J] = np.arange(1, J + 1)
    position = np.zeros((T, K, N, 2))
    position[:, :, :J] = gt["gt_position"][:, None] + np.asarray(offsets)[None, :, None]
    visible = np.zeros((T, K, N), dtype=bool)
    visible[:, :, :J] = gt["gt_visible"][:, None]
    w = np.full(K, 1.0 / K) if weights is None else np.asarray(weights, float)
    return dict(
        log_weights=np.tile(np.log(w) + 7.0, (T, 1)),  # unnormalised on purpose
        ids=ids, visible=visible, position=position,
        ancestors=np.tile(np.arange(K), (T, 1)),
    )


def figures(metrics):
    return [metrics[k] for k in ("visible_position_error", "reattachment_rate",
                                 "false_files_per_step", "imagination_hit_rate",
                                 "imagination_hit_rate_weighted")]


# ------------------------------------------------------------------------------ lineage ---
def test_lineage_hand_table():
    anc = np.array([[0, 1, 2], [2, 0, 1], [1, 1, 2], [0, 2, 1]])
    assert lineage(anc, 0, 3).tolist() == [0, 1, 0]
    assert lineage(anc, 1, 3).tolist() == [1, 2, 1]
    assert lineage(anc, 2, 3).tolist() == [0, 2, 1]
    assert lineage(anc, 0, 1).tolist() == [2, 0, 1]
    assert lineage(anc, 2, 2).tolist() == [0, 1, 2]
    with pytest.raises(ValueError):
        lineage(anc, 3, 1)
    with pytest.raises(ValueError):
        lineage(anc, 0, 4)


def test_lineage_matches_particle_by_particle_walk():
    rng = np.random.default_rng(0)
    anc = rng.integers(0, 5, size=(12, 5))
    for t_from, t_to in [(0, 11), (3, 7), (6, 6)]:
        expected = []
        for k in range(5):
            a = k
            for s in range(t_to, t_from, -1):
                a = anc[s, a]
            expected.append(a)
        assert lineage(anc, t_from, t_to).tolist() == expected
        mid = (t_from + t_to) // 2  # composition: to mid, then from mid
        np.testing.assert_array_equal(
            lineage(anc, t_from, t_to), lineage(anc, t_from, mid)[lineage(anc, mid, t_to)]
        )


# ----------------------------------------------------------------------------- matching ---
def _brute_force(distance, allowed):
    """(number of pairs, total distance) of the best partial assignment, by enumeration."""
    J, N = distance.shape
    best = (0, 0.0)
    for choice in itertools.product(range(-1, N), repeat=J):
        cols = [c for c in choice if c >= 0]
        forbidden = any(c >= 0 and not allowed[j, c] for j, c in enumerate(choice))
        if len(cols) != len(set(cols)) or forbidden:
            continue
        score = (len(cols), sum(distance[j, c] for j, c in enumerate(choice) if c >= 0))
        if score[0] > best[0] or (score[0] == best[0] and score[1] < best[1]):
            best = score
    return best


def _random_problems(seed, num=60):
    rng = np.random.default_rng(seed)
    for _ in range(num):
        J, N = rng.integers(1, 4), rng.integers(1, 5)
        gt = rng.uniform(-0.4, 0.4, size=(1, J, 2))
        pos = rng.uniform(-0.4, 0.4, size=(1, 1, N, 2))
        yield gt, rng.random((1, J)) < 0.8, pos, rng.random((1, 1, N)) < 0.8


def test_match_files_is_the_best_assignment_by_brute_force():
    for gt, gmask, pos, fmask in _random_problems(1):
        match, dist = match_files(gt, gmask, pos, fmask)
        d = np.linalg.norm(gt[0][:, None] - pos[0, 0][None], axis=-1)
        allowed = gmask[0][:, None] & fmask[0, 0][None] & (d <= MAX_DISTANCE)
        m = match[0, 0]
        assert len(set(m[m >= 0])) == (m >= 0).sum()  # one object per file
        assert all(allowed[j, c] for j, c in enumerate(m) if c >= 0)
        num, total = _brute_force(d, allowed)
        assert (m >= 0).sum() == num
        assert np.nansum(dist) == pytest.approx(total)


def test_match_files_agrees_with_motmetrics():
    for gt, gmask, pos, fmask in _random_problems(2):
        match, dist = match_files(gt, gmask, pos, fmask)
        objects, files = np.flatnonzero(gmask[0]), np.flatnonzero(fmask[0, 0])
        d = np.linalg.norm(gt[0][objects][:, None] - pos[0, 0][files][None], axis=-1)
        acc = mm.MOTAccumulator(auto_id=True)
        acc.update(objects.tolist(), files.tolist(), np.where(d <= MAX_DISTANCE, d, np.nan))
        events = acc.mot_events
        pairs = events[events.Type == "MATCH"]
        ours = {(j, int(c)) for j, c in enumerate(match[0, 0]) if c >= 0}
        assert len(pairs) == len(ours)
        assert (events.Type == "FP").sum() == fmask.sum() - len(ours)
        assert (events.Type == "MISS").sum() == gmask.sum() - len(ours)
        assert pairs.D.sum() == pytest.approx(np.nansum(dist))


def test_hungarian_beats_greedy_on_cross_case():
    # a = (0, 0), b = (0.3, 0); file x = (0.1, 0) is nearest to a, file y = (-0.15, 0) is
    # within reach of a only. Greedy takes a-x (0.1) and leaves b unmatched (y-b is 0.45).
    gt = dict(gt_position=np.array([[[0.0, 0.0], [0.3, 0.0]]]),
              gt_visible=np.ones((1, 2), bool), gt_present=np.ones((1, 2), bool))
    belief = dict(log_weights=np.zeros((1, 1)), ids=np.array([[[1, 2]]]),
                  visible=np.ones((1, 1, 2), bool), ancestors=np.zeros((1, 1), int),
                  position=np.array([[[[0.1, 0.0], [-0.15, 0.0]]]]))
    match, _ = match_files(gt["gt_position"], gt["gt_present"], belief["position"],
                           np.ones((1, 1, 2), bool))
    assert match[0, 0].tolist() == [1, 0]  # a-y, b-x
    # Hungarian: (0.15 + 0.2) / 2; greedy would give (0.1 + max_distance) / 2 = 0.2.
    assert visible_position_error(belief, gt)["visible_position_error"] == pytest.approx(0.175)
    assert false_files_per_step(belief, gt)["false_files_per_step"] == 0.0


def test_unmatched_beyond_max_distance():
    gt = dict(gt_position=np.zeros((1, 1, 2)), gt_visible=np.ones((1, 1), bool),
              gt_present=np.ones((1, 1), bool))

    def belief(x):
        return dict(log_weights=np.zeros((1, 1)), ids=np.ones((1, 1, 1), int),
                    visible=np.ones((1, 1, 1), bool), ancestors=np.zeros((1, 1), int),
                    position=np.array([[[[x, 0.0]]]]))

    far, near = belief(0.31), belief(0.29)
    assert visible_position_error(far, gt)["visible_position_error"] == pytest.approx(0.3)
    assert false_files_per_step(far, gt)["false_files_per_step"] == 1.0
    assert visible_position_error(near, gt)["visible_position_error"] == pytest.approx(0.29)
    assert false_files_per_step(near, gt)["false_files_per_step"] == 0.0
    wide = visible_position_error(far, gt, max_distance=0.5)
    assert wide["visible_position_error"] == pytest.approx(0.31)


# ---------------------------------------------------------------------- known answers ---
def test_perfect_tracker():
    gt = scenario()
    m = quick_tracking_metrics(tracker(gt), gt)
    assert figures(m) == [0.0, 1.0, 0.0, 1.0, 1.0]
    assert m["num_visible_object_steps"] == NUM_VISIBLE
    assert m["num_reattachment_events"] == 1
    assert m["num_invisible_object_steps"] == NUM_HIDDEN
    assert m["num_steps"] == T
    assert meets_quality_bar(m) == dict.fromkeys(meets_quality_bar(m), True)


def test_id_changes_after_gap():
    gt = scenario()
    belief = tracker(gt)
    belief["ids"][25:, 0, 0] = 7  # object 0 comes back in a new file
    m = quick_tracking_metrics(belief, gt)
    assert figures(m) == [0.0, 0.0, 0.0, 1.0, 1.0]  # the memory was right while hidden


def test_id_changes_during_gap():
    gt = scenario()
    belief = tracker(gt)
    belief["ids"][20:, 0, 0] = 7  # steps 10..19 remember id 1, 20..24 lost it
    m = quick_tracking_metrics(belief, gt)
    assert m["reattachment_rate"] == 0.0
    assert m["imagination_hit_rate"] == pytest.approx(10 / 15)


def test_weighted_particles():
    gt = scenario()
    # particle 0 perfect (w = 0.75); particle 1's files all 0.5 to the right (w = 0.25)
    m = quick_tracking_metrics(tracker(gt, offsets=[(0, 0), (0.5, 0)], weights=[3, 1]), gt)
    assert m["visible_position_error"] == pytest.approx(0.25 * MAX_DISTANCE)
    assert m["visible_position_error_sum"] == pytest.approx(0.25 * MAX_DISTANCE * NUM_VISIBLE)
    assert m["reattachment_rate"] == pytest.approx(0.75)
    # particle 1 shows one false file per visible object: 65 over 40 steps
    assert m["false_files_per_step"] == pytest.approx(0.25 * NUM_VISIBLE / T)
    assert m["imagination_hit_rate"] == 1.0  # some particle hits
    assert m["imagination_hit_rate_weighted"] == pytest.approx(0.75)


def _permute_particles(belief, rng):
    """The same belief with the particle order shuffled at every step; ancestors follow."""
    T_, K = belief["log_weights"].shape
    perm = np.stack([rng.permutation(K) for _ in range(T_)])  # new k at t = old perm[t, k]
    inverse = np.argsort(perm, axis=1)
    out = {k: np.stack([belief[k][t][perm[t]] for t in range(T_)])
           for k in ("log_weights", "ids", "visible", "position")}
    anc = belief["ancestors"]
    out["ancestors"] = np.stack(
        [np.arange(K)] + [inverse[t - 1][anc[t][perm[t]]] for t in range(1, T_)]
    )
    return out


def test_resampling_permutation_gives_same_figures():
    gt = scenario()
    belief = tracker(gt, offsets=[(0, 0), (0.5, 0), (0, 0), (0, 0.04)], weights=[4, 1, 2, 3])
    belief["ids"][25:, 2, 0] = 7  # particle 2 re-attaches under a new id
    belief["ids"][15:, 3, 0] = 8  # particle 3 forgets during the gap
    expected = quick_tracking_metrics(belief, gt)
    for seed in range(3):
        permuted = _permute_particles(belief, np.random.default_rng(seed))
        assert not np.array_equal(permuted["ancestors"], belief["ancestors"])
        got = quick_tracking_metrics(permuted, gt)
        assert got.keys() == expected.keys()
        for key in expected:
            assert got[key] == pytest.approx(expected[key]), key


def test_resampling_lineage_known_answer():
    # Three particles, each with its own ids for the two objects. At step 15 (in the gap)
    # resampling rotates them: particle k descends from particle (k + 1) % 3 and carries its files.
    gt = scenario()
    belief = tracker(gt, offsets=[(0, 0)] * 3)
    own = np.array([[1, 2], [5, 6], [3, 4]])  # [K, J]
    belief["ids"][:15] = own
    belief["ids"][15:] = own[[1, 2, 0]]
    belief["ancestors"][15] = [1, 2, 0]
    m = quick_tracking_metrics(belief, gt)
    assert figures(m)[1:] == pytest.approx([1.0, 0.0, 1.0, 1.0])
    # Control: the same files read without the resampling lose every id after step 15.
    belief["ancestors"][15] = [0, 1, 2]
    m = quick_tracking_metrics(belief, gt)
    assert m["reattachment_rate"] == 0.0
    assert m["imagination_hit_rate"] == pytest.approx(5 / 15)


def test_false_visible_file_far_from_everything():
    gt = scenario()
    belief = tracker(gt, offsets=[(0, 0), (0, 0)], weights=[3, 1], extra_files=1)
    belief["ids"][:, 1, J] = 9
    belief["position"][:, 1, J] = (0.9, -0.9)
    belief["visible"][:, 1, J] = True
    m = quick_tracking_metrics(belief, gt)
    assert m["false_files_per_step"] == pytest.approx(0.25)  # 1 per step in particle 1
    assert figures(m)[:2] == pytest.approx([0.0, 1.0])
    belief["log_weights"][:] = [-np.inf, 0.0]  # particle 1 only: 1 per step
    assert false_files_per_step(belief, gt)["false_files_per_step"] == pytest.approx(1.0)
    belief["visible"][:, 1, J] = False  # an invisible far file is no false file
    assert false_files_per_step(belief, gt)["false_files_per_step"] == 0.0


def test_visible_file_on_hidden_object_is_false():
    gt = scenario()
    belief = tracker(gt)
    belief["visible"][GAP, 0, 0] = True  # the belief shows object 0 while it is hidden
    m = quick_tracking_metrics(belief, gt)
    assert m["false_files_per_step"] == pytest.approx(15 / T)
    assert m["imagination_hit_rate"] == 1.0


def test_imagination_within_and_outside_radius():
    gt = scenario()
    belief = tracker(gt)
    belief["position"][10:18, 0, 0, 1] += 0.1  # within radius 0.15: 8 hits
    belief["position"][18:25, 0, 0, 1] += 0.2  # outside (still matchable): 7 misses
    assert imagination_hit_rate(belief, gt)["imagination_hit_rate"] == pytest.approx(8 / 15)
    assert imagination_hit_rate(belief, gt, radius=0.25)["imagination_hit_rate"] == 1.0
    assert visible_position_error(belief, gt)["visible_position_error"] == 0.0  # hidden steps


def test_imagination_more_particles_cover_more_branches():
    gt = scenario()
    branch = np.zeros((T, 2))
    branch[GAP, 1] = 0.4  # belief guesses the wrong branch while object 0 is hidden
    one = tracker(gt)
    one["position"][:, 0, 0] += branch
    two = tracker(gt, offsets=[(0, 0), (0, 0)])
    two["position"][:, 1, 0] += branch
    assert imagination_hit_rate(one, gt)["imagination_hit_rate"] == 0.0
    m = imagination_hit_rate(two, gt)
    assert m["imagination_hit_rate"] == 1.0
    assert m["imagination_hit_rate_weighted"] == pytest.approx(0.5)


def test_reattachment_events_rules():
    vis = np.ones((40, 3), dtype=bool)
    vis[5:15, 0] = False  # gap 10: event, t2 = 15 + 3
    vis[5:14, 1] = False  # gap 9 < min_gap: none
    vis[20:36, 2] = False  # gap 16, but t2 = 39 -> hidden again at 39: skipped
    vis[39, 2] = False
    assert reattachment_events(vis) == [(0, 4, 18)]
    assert reattachment_events(vis, min_gap=9, delay=0) == [(0, 4, 15), (1, 4, 14), (2, 19, 36)]
    assert reattachment_events(vis, min_gap=9, delay=4) == [(0, 4, 19), (1, 4, 18)]  # 40 >= T
    gt = scenario()
    assert reattachment_rate(tracker(gt), gt, delay=20)["num_reattachment_events"] == 0
    assert np.isnan(reattachment_rate(tracker(gt), gt, delay=20)["reattachment_rate"])


# ------------------------------------------------------------- reference: plain loops ---
def _random_episode(seed, T_=25, K=3, N=4, J_=3):
    rng = np.random.default_rng(seed)
    start = rng.uniform(-0.6, 0.6, (1, J_, 2))
    gt_position = start + np.cumsum(rng.normal(0, 0.05, (T_, J_, 2)), 0)  # random walks
    gt_visible = rng.random((T_, J_)) < 0.6
    gt_present = gt_visible | (rng.random((T_, J_)) < 0.8)
    source = rng.integers(0, J_, (T_, K, N))
    noise = rng.normal(0, 0.08, (T_, K, N, 2))
    position = gt_position[np.arange(T_)[:, None, None], source] + noise  # [T, K, N, 2]
    belief = dict(
        log_weights=rng.normal(0, 1, (T_, K)), ids=rng.integers(0, 4, (T_, K, N)),
        visible=rng.random((T_, K, N)) < 0.7, position=position,
        ancestors=rng.integers(0, K, (T_, K)),
    )
    return belief, dict(gt_position=gt_position, gt_visible=gt_visible, gt_present=gt_present)


def _reference(belief, gt, min_gap, delay, radius):
    """Every figure by loops over t, k, j, n (matching from match_files)."""
    w = normalized_weights(belief["log_weights"])
    ids, pos = belief["ids"], belief["position"]
    T_, K, N = ids.shape
    vis_gt = gt["gt_visible"] & gt["gt_present"]
    match, dist = match_files(gt["gt_position"], gt["gt_present"], pos, ids > 0)

    def mid(t, k, j):
        return ids[t, k, match[t, k, j]] if match[t, k, j] >= 0 else 0

    err = [sum(w[t, k] * (dist[t, k, j] if match[t, k, j] >= 0 else MAX_DISTANCE) for k in range(K))
           for t in range(T_) for j in range(vis_gt.shape[1]) if vis_gt[t, j]]
    succ = []
    for j, t1, t2 in reattachment_events(vis_gt, min_gap, delay):
        anc = lineage(belief["ancestors"], t1, t2)
        succ.append(sum(w[t2, k] for k in range(K)
                        if mid(t1, anc[k], j) > 0 and mid(t1, anc[k], j) == mid(t2, k, j)))
    shown = belief["visible"] & (ids > 0)
    vmatch, _ = match_files(gt["gt_position"], vis_gt, pos, shown)
    false = sum(w[t, k] * (shown[t, k].sum() - (vmatch[t, k] >= 0).sum())
                for t in range(T_) for k in range(K))
    hits, hits_w = [], []
    for t in range(T_):
        for j in range(vis_gt.shape[1]):
            before = np.flatnonzero(vis_gt[:t, j])
            if not gt["gt_present"][t, j] or vis_gt[t, j] or before.size == 0:
                continue
            anc = lineage(belief["ancestors"], before[-1], t)
            hit = [any(mid(before[-1], anc[k], j) > 0 and ids[t, k, n] == mid(before[-1], anc[k], j)
                       and np.linalg.norm(pos[t, k, n] - gt["gt_position"][t, j]) <= radius
                       for n in range(N)) for k in range(K)]
            hits.append(any(hit))
            hits_w.append(sum(w[t, k] for k in range(K) if hit[k]))
    return dict(visible_position_error=np.mean(err), reattachment_rate=np.mean(succ),
                num_reattachment_events=len(succ), false_files_per_step=false / T_,
                imagination_hit_rate=np.mean(hits), imagination_hit_rate_weighted=np.mean(hits_w),
                num_invisible_object_steps=len(hits))


@pytest.mark.parametrize("seed", range(4))
def test_vectorised_equals_loop_reference(seed):
    belief, gt = _random_episode(seed)
    got = quick_tracking_metrics(belief, gt, min_gap=2, delay=1, radius=0.15)
    expected = _reference(belief, gt, min_gap=2, delay=1, radius=0.15)
    assert expected["num_reattachment_events"] > 0 and expected["num_invisible_object_steps"] > 0
    for key, value in expected.items():
        assert got[key] == pytest.approx(value), key


# ------------------------------------------------------------------ aggregate, errors ---
def test_aggregate_pools_numerators_and_denominators():
    gt = scenario()
    short = {k: v[:27] for k, v in gt.items()}  # t2 = 28 is past the end: no event
    changed = tracker(gt)
    changed["ids"][20:, 0, 0] = 7
    a = quick_tracking_metrics(tracker(gt, offsets=[(0, 0), (0.5, 0)], weights=[3, 1]), gt)
    b = quick_tracking_metrics({k: v[:27] for k, v in changed.items()}, short)
    pooled = aggregate([a, b])
    for name, (num, den) in RATIOS.items():
        assert pooled[den] == a[den] + b[den]
        assert pooled[name] == pytest.approx((a[num] + b[num]) / (a[den] + b[den]))
    # imagination: a has 15 of 15, b has 10 of 15 -> 25 / 30; reattachment: only a's event
    assert pooled["imagination_hit_rate"] == pytest.approx(25 / 30)
    assert pooled["reattachment_rate"] == pytest.approx(0.75)
    assert np.isnan(b["reattachment_rate"])
    assert pooled["visible_position_error"] != pytest.approx(
        (a["visible_position_error"] + b["visible_position_error"]) / 2
    )


def test_aggregate_refuses_empty_and_partial():
    with pytest.raises(ValueError):
        aggregate([])
    with pytest.raises(ValueError, match="lack"):
        aggregate([dict(imagination_hits=1, num_invisible_object_steps=2),
                   dict(imagination_hits=1)])


def test_bad_weights_and_shapes_are_refused():
    gt = scenario()
    belief = tracker(gt, offsets=[(0, 0), (0, 0)])
    belief["log_weights"][5] = -np.inf
    with pytest.raises(ValueError, match=r"-inf at steps \[5\]"):
        quick_tracking_metrics(belief, gt)
    belief["log_weights"][5] = [0.0, np.nan]
    with pytest.raises(ValueError, match="NaN"):
        visible_position_error(belief, gt)
    belief = tracker(gt)
    belief["position"] = belief["position"][:, :, :1]
    with pytest.raises(ValueError, match="position"):
        quick_tracking_metrics(belief, gt)
    belief = tracker(gt)
    belief["ancestors"][3] = 1  # K = 1: out of range
    with pytest.raises(ValueError, match="ancestors"):
        quick_tracking_metrics(belief, gt)
