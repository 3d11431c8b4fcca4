"""Belief metrics (torchrl_swb.metrics) against closed forms, scipy's weighted gaussian_kde,
numerical integration, py-motmetrics run by hand, and hand-built MOT / spawn episodes."""
import motmetrics as mm
import numpy as np
import pytest
import torch
from scipy import integrate, stats
from scipy.special import logsumexp

from torchrl_swb.metrics import (
    MAX_DISTANCE,
    aggregate,
    episode_metrics,
    id_count_error,
    kde_log_likelihood,
    log_uniform_kernel,
    mot_components,
    mot_counts_per_particle,
    mot_match,
    position_log_likelihood,
    segment_log_likelihood,
)
from torchrl_swb.tracking import lineage

H = 0.05  # position bandwidth of most tests


def episode(position, ids, log_weights=None, visible=None, ancestors=None):
    """A belief mapping from ``position [T, K, N, 2]`` and ``ids [T, K, N]``."""
    position, ids = np.asarray(position, float), np.asarray(ids, np.int64)
    T, K, N = ids.shape
    return dict(
        log_weights=np.zeros((T, K)) if log_weights is None else np.asarray(log_weights, float),
        ids=ids,
        visible=(ids > 0) if visible is None else np.asarray(visible, bool),
        position=position,
        ancestors=np.tile(np.arange(K), (T, 1)) if ancestors is None else np.asarray(ancestors),
    )


def truth(gt_position, gt_visible=None, gt_present=None):
    gt_position = np.asarray(gt_position, float)
    shape = gt_position.shape[:2]
    return dict(
        gt_position=gt_position,
        gt_visible=np.ones(shape, bool) if gt_visible is None else np.asarray(gt_visible, bool),
        gt_present=np.ones(shape, bool) if gt_present is None else np.asarray(gt_present, bool),
    )


def log_normal(y, x, h):
    y, x = np.asarray(y, float), np.asarray(x, float)
    return stats.multivariate_normal(mean=x.ravel(), cov=h**2).logpdf(y.ravel())


# ------------------------------------------------------------------------ position KDE ---
def test_one_particle_one_object_is_the_gaussian_log_density():
    y, x = np.array([0.2, -0.3]), np.array([0.23, -0.26])
    belief = episode(x.reshape(1, 1, 1, 2), [[[4]]])
    out = position_log_likelihood(belief, truth(y.reshape(1, 1, 2)), bandwidth=H)
    assert out["position_log_lik"] == pytest.approx(log_normal(y, x, H), rel=1e-12)
    assert out["position_log_lik_visible"] == pytest.approx(log_normal(y, x, H), rel=1e-12)
    assert np.isnan(out["position_log_lik_invisible"])  # no invisible object
    assert np.isnan(out["position_log_lik_invisible_per_step"]).all()


def test_weighted_mixture_of_products_over_objects_by_direct_computation():
    rng = np.random.default_rng(0)
    T, K, J = 3, 4, 2
    gt = rng.uniform(-0.1, 0.1, size=(T, J, 2)) + np.array([[-0.5, 0.0], [0.5, 0.0]])
    x = gt[:, None] + rng.normal(0, 0.04, size=(T, K, J, 2))  # file j on object j
    w = rng.dirichlet(np.ones(K), size=T)
    belief = episode(x[:, :, ::-1], np.tile([2, 1], (T, K, 1)), log_weights=np.log(w) + 3.0)
    out = position_log_likelihood(belief, truth(gt), bandwidth=H)
    expected = [
        logsumexp([np.log(w[t, k]) + sum(log_normal(gt[t, j], x[t, k, j], H) for j in range(J))
                   for k in range(K)]) for t in range(T)
    ]
    np.testing.assert_allclose(out["position_log_lik_per_step"], expected, rtol=1e-12)
    assert out["position_log_lik"] == pytest.approx(np.mean(expected))


def test_position_kde_is_scipys_weighted_gaussian_kde_after_whitening():
    """scipy's KDE has kernel covariance ``factor^2 * weighted data covariance`` = L L^T.
    In coordinates z = L^-1 v it is an isotropic unit kernel: log kde(y) = ours(h=1) - log|L|.
    The J = 2 objects make the joint vector 4-D; the match is given (identity)."""
    rng = np.random.default_rng(1)
    K, J = 12, 2
    data = rng.normal(size=(4, K))  # particle k's joint state (x_{k,1}, x_{k,2})
    w = rng.dirichlet(np.ones(K))
    kde = stats.gaussian_kde(data, bw_method=0.4, weights=w)
    L = np.linalg.cholesky(kde.covariance)
    z = np.linalg.solve(L, data).T.reshape(1, K, J, 2)  # [T=1, K, N=J, 2]
    for y in rng.normal(size=(3, 4)):
        zy = np.linalg.solve(L, y).reshape(1, J, 2)
        belief = episode(z, np.tile([1, 2], (1, K, 1)), log_weights=np.log(w)[None])
        ours = position_log_likelihood(belief, truth(zy), bandwidth=1.0,
                                       match=np.tile(np.arange(J), (1, K, 1)))
        got = ours["position_log_lik"] - np.log(np.diag(L)).sum()
        assert got == pytest.approx(kde.logpdf(y)[0], rel=1e-10)


def test_visible_and_invisible_split_by_direct_computation():
    T, K = 4, 2
    gt = np.tile([[-0.5, 0.0], [0.5, 0.0]], (T, 1, 1))  # [T, J=2, 2]
    vis = np.array([[1, 1], [1, 0], [0, 0], [0, 1]], bool)
    off = np.array([0.02, -0.03])[None, :, None, None]  # particle offsets
    x = gt[:, None] + off  # [T, K, J, 2]
    w = np.array([0.3, 0.7])
    belief = episode(x, np.tile([1, 2], (T, K, 1)), log_weights=np.log(np.tile(w, (T, 1))))
    out = position_log_likelihood(belief, truth(gt, gt_visible=vis), bandwidth=H)
    ln = np.array([[[log_normal(gt[t, j], x[t, k, j], H) for j in range(2)]
                    for k in range(K)] for t in range(T)])  # [T, K, J]

    def kde(mask):
        return [logsumexp(np.log(w) + ln[t][:, mask[t]].sum(-1)) if mask[t].any() else np.nan
                for t in range(T)]

    np.testing.assert_allclose(out["position_log_lik_visible_per_step"], kde(vis))
    np.testing.assert_allclose(out["position_log_lik_invisible_per_step"], kde(~vis))
    np.testing.assert_allclose(out["position_log_lik_per_step"], kde(np.ones_like(vis)))
    assert out["position_log_lik_visible"] == pytest.approx(np.nanmean(kde(vis)))


def test_absent_objects_are_left_out_and_no_object_gives_nan():
    gt = np.array([[[0.0, 0.0], [0.9, 0.9]]] * 2)
    present = np.array([[True, False], [False, False]])
    belief = episode(np.zeros((2, 1, 1, 2)), np.ones((2, 1, 1)))
    out = position_log_likelihood(belief, truth(gt, present, present), bandwidth=H)
    assert out["position_log_lik_per_step"][0] == pytest.approx(log_normal([0, 0], [0, 0], H))
    assert np.isnan(out["position_log_lik_per_step"][1])


def test_kde_log_likelihood_normalises_weights_and_rejects_dead_sets():
    lk = np.log(np.array([[[0.2, 0.5], [0.6, 0.1]]]))  # [T=1, K=2, J=2]
    got = kde_log_likelihood(np.log([[2.0, 6.0]]), lk, np.array([[True, True]]))
    assert got[0] == pytest.approx(np.log(0.25 * 0.1 + 0.75 * 0.06))
    with pytest.raises(ValueError, match="-inf"):
        kde_log_likelihood(np.full((1, 2), -np.inf), lk, np.ones((1, 2), bool))


# ------------------------------------------------------------------------ missing files ---
@pytest.mark.parametrize("y", [(0.0, 0.0), (0.3, -0.7), (0.95, 0.1), (1.0, -1.0), (1.2, 0.4)])
def test_missing_file_kernel_is_the_uniform_expectation_by_integration(y):
    h = 0.2  # broad enough for dblquad to be accurate
    def density(v, u):  # of y under a kernel at u uniform on the image (density 1/4)
        return stats.multivariate_normal(mean=[u, v], cov=h**2).pdf(y) / 4.0

    expected, _ = integrate.dblquad(density, -1, 1, -1, 1, epsabs=1e-12, epsrel=1e-10)
    assert log_uniform_kernel(np.array(y), h) == pytest.approx(np.log(expected), rel=1e-7)


def test_missing_file_kernel_is_finite_far_outside_and_quarter_inside():
    assert log_uniform_kernel(np.array([0.3, -0.2]), H) == pytest.approx(np.log(0.25), abs=1e-12)
    far = log_uniform_kernel(np.array([[3.0, 0.0], [-3.0, 0.0]]), H)
    assert np.isfinite(far).all() and far[0] == far[1] < -700
    # y_x = 3: log[(sf(40) - sf(80)) / 2] ~ logsf(40) - log 2; y_y = 0: log[(1 - 2 sf(20)) / 2]
    assert far[0] == pytest.approx(stats.norm.logsf(40.0) - 2 * np.log(2.0), rel=1e-9)


def test_deleted_or_gated_file_counts_the_uniform_kernel():
    y = np.array([[[0.1, 0.2]]])
    x = np.array([[[[0.12, 0.2]], [[0.12, 0.2]], [[0.8, -0.6]]]])  # [T=1, K=3, N=1, 2]
    ids = np.array([[[1], [0], [1]]])  # particle 1: deleted; particle 2: beyond the gate
    w = np.array([0.5, 0.2, 0.3])
    out = position_log_likelihood(episode(x, ids, log_weights=np.log(w)[None]), truth(y),
                                  bandwidth=H)
    u = np.log(0.25)  # the image centre region: the expected kernel is 1/4
    expected = logsumexp(np.log(w) + [log_normal(y[0, 0], x[0, 0, 0], H), u, u])
    assert out["position_log_lik"] == pytest.approx(expected, rel=1e-10)


def test_sampled_missing_positions_use_the_seeded_draw_and_average_to_the_expectation():
    y = np.array([[[0.1, 0.2]]])
    K = 4000
    belief = episode(np.zeros((1, K, 1, 2)), np.zeros((1, K, 1)))  # every file missing
    got = position_log_likelihood(belief, truth(y), bandwidth=0.2, missing="sample", rng=7)
    u = np.random.default_rng(7).uniform(-1, 1, size=(1, K, 1, 2))
    direct = logsumexp([log_normal(y[0, 0], u[0, k, 0], 0.2) for k in range(K)]) - np.log(K)
    assert got["position_log_lik"] == pytest.approx(direct, rel=1e-10)
    # Monte Carlo over particles: relative s.e. of the mean kernel ~ sqrt(1 / (pi h^2 K)) = 0.045
    assert got["position_log_lik"] == pytest.approx(log_uniform_kernel(y[0, 0], 0.2), abs=0.15)
    again = position_log_likelihood(belief, truth(y), bandwidth=0.2, missing="sample",
                                    rng=np.random.default_rng(7))
    assert again["position_log_lik"] == got["position_log_lik"]


# ------------------------------------------------------------------------- segment KDE ---
def segments(rng, *shape):
    return rng.uniform(0, 1, size=shape + (3, 4, 5))  # [..., C, H, W], D = 60


def test_segment_kde_exact_match_mismatch_and_black_image():
    rng = np.random.default_rng(2)
    sigma = 0.3
    y = segments(rng, 1, 1)  # [T=1, J=1, C, H, W]
    files = segments(rng, 1, 3, 1)  # [T, K=3, N=1, ...]
    ids = np.array([[[1], [1], [0]]])  # particle 2's file is deleted: black image
    w = np.array([0.2, 0.5, 0.3])
    belief = episode(np.zeros((1, 3, 1, 2)), ids, log_weights=np.log(w)[None])
    out = segment_log_likelihood(belief, truth(np.zeros((1, 1, 2))), files, y, bandwidth=sigma)
    terms = [log_normal(y[0, 0], files[0, 0, 0], sigma), log_normal(y[0, 0], files[0, 1, 0], sigma),
             log_normal(y[0, 0], np.zeros_like(y[0, 0]), sigma)]
    assert out["segment_log_lik"] == pytest.approx(logsumexp(np.log(w) + terms), rel=1e-10)
    one = segment_log_likelihood(episode(np.zeros((1, 1, 1, 2)), [[[1]]]),
                                 truth(np.zeros((1, 1, 2))), files[:, :1], y, bandwidth=sigma)
    assert one["segment_log_lik"] == pytest.approx(terms[0], rel=1e-12)


def test_segments_follow_the_position_matching_and_accept_tensors():
    """File 0 sits on object 1 and file 1 on object 0: each object is scored against the
    segment of the file on it, over two steps and a resampling."""
    rng = np.random.default_rng(3)
    T, K, N, J, sigma = 2, 2, 2, 2, 0.25
    gt = np.tile([[-0.5, 0.0], [0.5, 0.0]], (T, 1, 1))
    pos = np.tile(gt[:, None, ::-1], (1, K, 1, 1)) + 0.01  # [T, K, N, 2]
    ys, files = segments(rng, T, J), segments(rng, T, K, N)
    belief = episode(pos, np.tile([1, 2], (T, K, 1)), log_weights=np.log([[0.4, 0.6]] * T),
                     ancestors=[[0, 1], [1, 1]])
    out = segment_log_likelihood(belief, truth(gt), files, ys, bandwidth=sigma)
    expected = [logsumexp(np.log([0.4, 0.6]) + [
        log_normal(ys[t, 0], files[t, k, 1], sigma) + log_normal(ys[t, 1], files[t, k, 0], sigma)
        for k in range(K)]) for t in range(T)]
    np.testing.assert_allclose(out["segment_log_lik_per_step"], expected, rtol=1e-10)
    as_tensors = segment_log_likelihood(belief, truth(gt), torch.as_tensor(files),
                                        torch.as_tensor(ys), bandwidth=sigma)
    np.testing.assert_allclose(as_tensors["segment_log_lik_per_step"], expected, rtol=1e-10)
    with pytest.raises(ValueError, match="file_segments"):
        segment_log_likelihood(belief, truth(gt), files[:, :, :1], ys)


# ---------------------------------------------------------------- matching vs motmetrics ---
def random_episode(seed, T=8, K=3, N=4, J=3):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(-0.5, 0.5, size=(T, J, 2))
    near = rng.integers(0, J, size=(T, K, N))
    pos = np.take_along_axis(gt[:, None], near[..., None], axis=2)  # [T, K, N, 2]
    pos = pos + rng.normal(0, 0.15, size=pos.shape)
    ids = np.stack([[rng.permutation(6)[:N] + 1 for _ in range(K)] for _ in range(T)])
    ids = np.where(rng.random((T, K, N)) < 0.8, ids, 0)
    present = rng.random((T, J)) < 0.85
    ancestors = rng.integers(0, K, size=(T, K))
    belief = episode(pos, ids, log_weights=rng.normal(size=(T, K)), ancestors=ancestors)
    return belief, truth(gt, present & (rng.random((T, J)) < 0.7), present)


def motmetrics_last_frame_matches(belief, gt, t, k):
    """(object, file id) pairs motmetrics makes at step t, run on the lineage of (t, k) with
    present objects and active files (the sets mot_match uses)."""
    acc = mm.MOTAccumulator(auto_id=True)
    for s in range(t + 1):
        a = lineage(belief["ancestors"], s, t)[k]
        oids = np.flatnonzero(gt["gt_present"][s])
        files = np.flatnonzero(belief["ids"][s, a] > 0)
        d = np.linalg.norm(gt["gt_position"][s, oids][:, None]
                           - belief["position"][s, a, files][None], axis=-1)
        acc.update(oids, belief["ids"][s, a, files], np.where(d <= MAX_DISTANCE, d, np.nan))
    ev = acc.mot_events.loc[t]
    ev = ev[ev.Type.isin(["MATCH", "SWITCH"])]
    return sorted((int(o), int(h)) for o, h in zip(ev.OId, ev.HId))


@pytest.mark.parametrize("seed", range(4))
def test_mot_match_is_motmetrics_clear_mot_along_every_lineage(seed):
    belief, gt = random_episode(seed)
    match = mot_match(belief, gt)
    T, K, _ = match.shape
    kept = 0
    for t in range(T):
        for k in range(K):
            ours = sorted((j, int(belief["ids"][t, k, n])) for j, n in enumerate(match[t, k])
                          if n >= 0)
            assert ours == motmetrics_last_frame_matches(belief, gt, t, k), (t, k)
            kept += len(ours)
    assert kept > 0


def test_mot_match_keeps_the_established_file_through_resampling():
    """At t = 1 both particles descend from particle 1, which had matched id 2 (the farther
    file at t = 0 in particle 0 is id 1): the continuation keeps id 2 although id 1 is nearer."""
    pos = np.array([[[[0.05, 0], [0.2, 0]], [[0.2, 0], [0.05, 0]]],
                    [[[0.01, 0], [0.1, 0]], [[0.01, 0], [0.1, 0]]]])  # [T=2, K=2, N=2, 2]
    ids = np.array([[[1, 2], [1, 2]], [[1, 2], [1, 2]]])
    gt = truth(np.zeros((2, 1, 2)))
    no_resampling = mot_match(episode(pos, ids), gt)
    resampled = mot_match(episode(pos, ids, ancestors=[[0, 1], [1, 1]]), gt)
    assert no_resampling[:, :, 0].tolist() == [[0, 1], [0, 1]]  # ids 1 / 2 continue
    assert resampled[:, :, 0].tolist() == [[0, 1], [1, 1]]  # both keep their ancestor's id 2


def test_duplicate_ids_in_a_particle_are_rejected():
    belief = episode(np.zeros((1, 1, 2, 2)), [[[3, 3]]])
    with pytest.raises(ValueError, match="unique"):
        mot_match(belief, truth(np.zeros((1, 1, 2))))


# ----------------------------------------------------------------- MOT hand-built events ---
A, B, C = (-0.5, 0.0), (0.5, 0.0), (0.0, 0.5)
FAR = (5.0, 5.0)


def one_particle(file_pos, file_ids, file_vis, obj_pos, obj_vis):
    """K = 1 episode from per-step lists of files (N) and objects (J)."""
    belief = episode(np.array(file_pos)[:, None], np.array(file_ids)[:, None],
                     visible=np.array(file_vis, bool)[:, None])
    return belief, truth(np.array(obj_pos, float), np.array(obj_vis, bool))


def counts(belief, gt):
    out = mot_counts_per_particle(belief, gt)
    return {k: int(v[0]) for k, v in out.items() if k not in ("mota",)}


def events(**nonzero):
    base = dict(num_false_positives=0, num_misses=0, num_switches=0, num_migrate=0,
                num_ascend=0, num_transfer=0)
    return {**base, **nonzero}


def test_mot_perfect_tracking_and_hidden_pairs_are_not_counted():
    # object hidden at t = 1 with its file hidden too: neither a miss nor a false positive
    belief, gt = one_particle([[A]] * 3, [[1]] * 3, [[1], [0], [1]], [[A]] * 3, [[1], [0], [1]])
    c = counts(belief, gt)
    assert c == {**events(), "num_objects": 2}
    assert mot_counts_per_particle(belief, gt)["mota"][0] == 1.0


def test_mot_one_false_positive_and_one_miss():
    # t = 1: the file is visible but far from the visible object -> 1 FP and 1 miss
    belief, gt = one_particle([[A], [FAR], [A]], [[1]] * 3, [[1]] * 3, [[A]] * 3, [[1]] * 3)
    assert counts(belief, gt) == {**events(num_false_positives=1, num_misses=1), "num_objects": 3}
    # a visible file with no visible object: FP only; a visible object with no visible file: miss
    belief, gt = one_particle([[B]], [[1]], [[1]], [[A]], [[0]])
    assert counts(belief, gt) == {**events(num_false_positives=1), "num_objects": 0}
    belief, gt = one_particle([[A]], [[1]], [[0]], [[A]], [[1]])
    assert counts(belief, gt) == {**events(num_misses=1), "num_objects": 1}


def test_mot_one_switch_to_a_file_that_tracked_another_object():
    # id 1 on A, id 2 on B; at t = 2 B hides and id 2 moves onto A while id 1 hides
    belief, gt = one_particle(
        [[A, B], [A, B], [A, A]], [[1, 2]] * 3, [[1, 1], [1, 1], [0, 1]],
        [[A, B]] * 3, [[1, 1], [1, 1], [1, 0]])
    assert counts(belief, gt) == {**events(num_switches=1, num_transfer=1), "num_objects": 5}


def test_mot_ascend_when_a_new_file_takes_a_tracked_object():
    # GSWM-like: id 1 tracks A, is deleted while A hides, A comes back with a new id 2
    belief, gt = one_particle([[A]] * 4, [[1], [0], [0], [2]], [[1], [0], [0], [1]],
                              [[A]] * 4, [[1], [0], [0], [1]])
    assert counts(belief, gt) == {**events(num_switches=1, num_ascend=1), "num_objects": 2}


def test_mot_migrate_when_a_tracked_file_takes_a_new_object():
    # id 1 tracks A; A hides and a never-seen object C appears where id 1 now is
    belief, gt = one_particle([[A], [A], [C]], [[1]] * 3, [[1]] * 3,
                              [[A, C]] * 3, [[1, 0], [1, 0], [0, 1]])
    assert counts(belief, gt) == {**events(num_migrate=1, num_transfer=1), "num_objects": 3}


def test_mot_counts_are_weighted_with_the_final_weights():
    # particle 0: perfect; particle 1: a spurious visible file (FP) at every step of T = 4
    T = 4
    pos = np.tile(np.array([A, FAR])[None, None], (T, 2, 1, 1))  # [T, K=2, N=2, 2]
    ids = np.tile([[1, 0], [1, 2]], (T, 1, 1))
    lw = np.log(np.tile([0.9, 0.1], (T, 1)))
    lw[-1] = np.log([0.25, 0.75]) - 4.0  # only the last weights count
    gt = truth(np.tile(np.array([A]), (T, 1, 1)))
    out = mot_components(episode(pos, ids, log_weights=lw), gt)
    assert out["num_false_positives"] == pytest.approx(0.75 * 4)
    assert out["num_misses"] == 0.0 and out["num_objects"] == T
    assert out["mota"] == pytest.approx(0.25 * 1.0 + 0.75 * (1 - 4 / 4))


def test_mot_follows_each_final_particle_back_through_its_ancestors():
    # particle 0 shows a spurious file at t = 0, 1; at t = 2 both particles descend from 1
    T = 3
    pos = np.tile(np.array([A, FAR])[None, None], (T, 2, 1, 1))
    ids = np.array([[[1, 2], [1, 0]], [[1, 2], [1, 0]], [[1, 0], [1, 0]]])
    gt = truth(np.tile(np.array([A]), (T, 1, 1)))
    per = mot_counts_per_particle(episode(pos, ids, ancestors=[[0, 1], [0, 1], [1, 1]]), gt)
    assert per["num_false_positives"].tolist() == [0.0, 0.0]
    per = mot_counts_per_particle(episode(pos, ids, ancestors=[[0, 1], [0, 1], [0, 0]]), gt)
    assert per["num_false_positives"].tolist() == [2.0, 2.0]


# ----------------------------------------------------------------------- ID count error ---
def test_id_count_error_on_a_spawn_sequence_with_resampling():
    """Objects spawn at t = 0, 2, 4 (J = 3). Particle 0 hands out ids 1 then 2 at t = 2 (on
    time, then misses object 3); particle 1 over-counts: ids 1, 5 at t = 1, 6 at t = 2. At
    t = 3 both descend from particle 1, at t = 4 particle 0 gives a new id 7 for object 3."""
    ids = np.array([
        [[1, 0, 0], [1, 0, 0]],
        [[1, 0, 0], [1, 5, 0]],
        [[1, 2, 0], [1, 5, 6]],
        [[1, 5, 6], [1, 5, 6]],  # ancestors [1, 1]: both inherit {1, 5, 6}
        [[1, 5, 7], [1, 5, 6]],  # particle 0: 6 dropped, 7 new
    ])
    T = ids.shape[0]
    ancestors = [[0, 1], [0, 1], [0, 1], [1, 1], [0, 1]]
    lw = np.log(np.tile([0.25, 0.75], (T, 1)))
    present = np.array([[1, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 0], [1, 1, 1]], bool)
    gt = truth(np.zeros((T, 3, 2)), present, present)
    out = id_count_error(episode(np.zeros((T, 2, 3, 2)), ids, log_weights=lw,
                                 ancestors=ancestors), gt)
    per_particle = np.array([[1, 1], [1, 2], [2, 3], [3, 3], [4, 3]])  # distinct ids in lineage
    num_ids = per_particle @ np.array([0.25, 0.75])
    np.testing.assert_allclose(out["num_ids_per_step"], num_ids)
    np.testing.assert_allclose(out["num_appeared_per_step"], [1, 1, 2, 2, 3])
    np.testing.assert_allclose(out["id_count_error_per_step"], num_ids - [1, 1, 2, 2, 3])
    assert out["id_count_error_final"] == pytest.approx(0.25 * 4 + 0.75 * 3 - 3)
    assert out["id_count_error"] == pytest.approx(np.mean(num_ids - [1, 1, 2, 2, 3]))


# ------------------------------------------------------------------ episode / aggregate ---
def test_episode_metrics_is_the_union_of_the_metrics():
    belief, gt = random_episode(5)
    rng = np.random.default_rng(5)
    files, ys = segments(rng, 8, 3, 4), segments(rng, 8, 3)
    got = episode_metrics(belief, gt, file_segments=files, gt_segments=ys)
    parts = {**position_log_likelihood(belief, gt), **segment_log_likelihood(belief, gt, files, ys),
             **mot_components(belief, gt), **id_count_error(belief, gt)}
    assert got.keys() == parts.keys()
    for key, value in parts.items():
        np.testing.assert_array_equal(got[key], value, err_msg=key)
    with pytest.raises(ValueError, match="both"):
        episode_metrics(belief, gt, file_segments=files)


def test_aggregate_means_and_standard_errors_against_scipy():
    rng = np.random.default_rng(6)
    scalars = rng.normal(size=5)
    curves = rng.normal(size=(5, 7))
    curves[1, 2] = np.nan  # an episode without visible objects at step 2
    eps = [{"mota": scalars[e], "ll_per_step": curves[e], "name": "x"} for e in range(5)]
    out = aggregate(eps)
    assert out["num_episodes"] == 5 and "name" not in out
    assert out["mota"] == pytest.approx(scalars.mean())
    assert out["mota_se"] == pytest.approx(stats.sem(scalars))
    np.testing.assert_allclose(out["ll_per_step"], np.nanmean(curves, 0))
    np.testing.assert_allclose(out["ll_per_step_se"], stats.sem(curves, axis=0, nan_policy="omit"))
    single = aggregate(eps[:1])
    assert single["mota"] == scalars[0] and np.isnan(single["mota_se"])
    with pytest.raises(ValueError):
        aggregate([{"mota": 1.0}, {}])
    with pytest.raises(ValueError):
        aggregate([])


def test_bad_arguments_are_rejected():
    belief, gt = random_episode(0)
    with pytest.raises(ValueError, match="bandwidth"):
        position_log_likelihood(belief, gt, bandwidth=0.0)
    with pytest.raises(ValueError, match="missing"):
        position_log_likelihood(belief, gt, missing="zero")
    with pytest.raises(ValueError, match="match"):
        position_log_likelihood(belief, gt, match=np.zeros((1, 1, 1), int))
