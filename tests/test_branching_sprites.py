"""Behaviour of the Branching Sprites worlds (envs/branching_sprites.py)."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import torchrl_swb  # noqa: F401  (registers the ids)
from torchrl_swb.envs import branching_sprites as bs

IDS = {
    "nospawn2": "swb/BranchingSprites-NoSpawn2-v0",
    "spawn2": "swb/BranchingSprites-Spawn2-v0",
    "spawn4": "swb/BranchingSprites-Spawn4-v0",
    "game": "swb/BranchingSpritesGame-v0",
}


def run_episode(env, seed, policy=None):
    """Frames [T+1, S, S, 3], infos (dict of [T+1, ...]) and rewards [T] of one episode."""
    obs, info = env.reset(seed=seed)
    frames, infos, rewards = [obs], [info], []
    truncated = False
    while not truncated:
        action = 0 if policy is None else policy(infos[-1])
        obs, r, terminated, truncated, info = env.step(action)
        assert not terminated
        frames.append(obs), infos.append(info), rewards.append(r)
    stacked = {k: np.stack([i[k] for i in infos]) for k in infos[0]}
    return np.stack(frames), stacked, np.array(rewards)


def complete_runs(flags: np.ndarray):
    """Lengths of the True runs and of the False runs that start and end inside ``flags [T]``."""
    change = np.flatnonzero(np.diff(flags.astype(int)) != 0) + 1  # first index of each new run
    runs = {True: [], False: []}
    for a, b in zip(change[:-1], change[1:]):
        runs[bool(flags[a])].append(b - a)
    return runs


@pytest.mark.parametrize("env_id", list(IDS.values()))
def test_env_checker(env_id):
    check_env(gym.make(env_id).unwrapped)


def test_reset_example_shapes():
    env = gym.make(IDS["nospawn2"])
    obs, info = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert info["gt_position"].shape == (2, 2) and info["gt_position"].dtype == np.float32
    assert info["gt_visible"].dtype == bool and info["gt_id"].dtype == np.int64


@pytest.mark.parametrize("variant", list(IDS))
def test_deterministic_by_seed(variant):
    env = gym.make(IDS[variant], max_steps=40)
    f1, i1, r1 = run_episode(env, 7, policy=lambda i: 3 if variant == "game" else 0)
    f2, i2, r2 = run_episode(env, 7, policy=lambda i: 3 if variant == "game" else 0)
    f3, _, _ = run_episode(env, 8)
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_array_equal(r1, r2)
    for k in i1:
        np.testing.assert_array_equal(i1[k], i2[k])
    assert not np.array_equal(f1, f3)


@pytest.mark.parametrize(
    "variant, vis, invis", [("nospawn2", (15, 30), (15, 20)), ("game", (15, 30), (25, 40))]
)
def test_phase_durations_in_range(variant, vis, invis):
    env = gym.make(IDS[variant], max_steps=200)
    runs = {True: [], False: []}
    for seed in range(40):
        _, info, _ = run_episode(env, seed)
        for j in range(info["gt_visible"].shape[1]):
            for k, v in complete_runs(info["gt_visible"][:, j]).items():
                runs[k] += v
    visible, hidden = np.array(runs[True]), np.array(runs[False])
    assert len(visible) > 100 and len(hidden) > 100
    assert visible.min() >= vis[0] and visible.max() <= vis[1]
    assert hidden.min() >= invis[0] and hidden.max() <= invis[1]
    # Uniform{lo..hi}: every duration occurs and the mean is the midpoint (4 standard errors)
    for d, (lo, hi) in ((visible, vis), (hidden, invis)):
        assert set(np.unique(d)) == set(range(lo, hi + 1))
        sd = np.sqrt(((hi - lo + 1) ** 2 - 1) / 12 / len(d))
        assert abs(d.mean() - (lo + hi) / 2) < 4 * sd


def test_branches_taken_half_each_and_positions_bimodal():
    """After the first split (x >= -0.25) the lane is at y = +-0.5 +- ...: two modes, ~half each."""
    env = gym.make(IDS["nospawn2"], max_steps=200)
    ys = []
    signs = []
    for seed in range(30):
        env.reset(seed=seed)
        base = env.unwrapped
        for _ in range(200):
            before = base.x.copy()
            env.step(0)
            crossed = (before < 0.0) & (base.x >= 0.0)  # crossed the second split
            signs += list(base.signs[crossed, 1])
            at = (base.x > -0.2) & (base.x < -0.05)  # between the first and second split, after ramp
            ys += list(lane_y_of(base)[at])
    ys, signs = np.array(ys), np.array(signs)
    # bimodal: every y is within 0.01 of +-0.5, never near the trunk (0)
    assert np.all(np.abs(np.abs(ys) - 0.5) < 1e-6)
    n = len(signs)
    assert n > 100
    frac_up = np.mean(ys < 0)
    assert abs(frac_up - 0.5) < 4 * np.sqrt(0.25 / len(ys)) + 0.05  # positions are correlated in time
    assert abs(np.mean(signs > 0) - 0.5) < 4 * np.sqrt(0.25 / n)


def lane_y_of(base):
    return base.position[:, 1]


def test_lane_geometry_closed_form():
    x = np.array([-0.9, -0.4, -0.25, 0.3, 0.99])
    signs = np.array([[1, -1, 1]] * 5, dtype=float)
    y = bs.lane_y(x, signs)
    np.testing.assert_allclose(y, [0.0, 0.5 * 0.4, 0.5, 0.5 - 0.25, 0.5 - 0.25 + 0.125])
    edges = bs.leaf_edge(np.array([0.6, 0.2]), np.array([[1, -1, 1], [1, 1, 1]], dtype=float))
    np.testing.assert_array_equal(edges, [5, -1])  # 0b101; not on a leaf


def test_leaf_edges_numbered_top_to_bottom():
    signs = np.array([[s1, s2, s3] for s1 in (-1, 1) for s2 in (-1, 1) for s3 in (-1, 1)], dtype=float)
    x = np.full(8, 0.9)
    edge = bs.leaf_edge(x, signs)
    y = bs.lane_y(x, signs)
    np.testing.assert_array_equal(np.argsort(y), np.argsort(edge))
    assert sorted(edge) == list(range(8))


def test_colour_switches_every_5_steps_also_while_hidden():
    env = gym.make(IDS["nospawn2"], max_steps=100)
    for seed in range(10):
        _, info, _ = run_episode(env, seed)
        for j in range(2):
            c = info["gt_color"][:, j]
            change = np.flatnonzero(np.diff(c) != 0) + 1
            assert change[0] <= 5
            assert np.all(np.diff(change) == 5)
            # the two colours alternate and form one of the documented pairs
            assert sorted(set(c.tolist())) in [sorted(p) for p in bs.COLOR_PAIRS.tolist()]


@pytest.mark.parametrize("variant, J, initial", [("nospawn2", 2, 2), ("spawn2", 2, 1), ("spawn4", 4, 1), ("game", 3, 3)])
def test_spawn_counts(variant, J, initial):
    T = 100
    env = gym.make(IDS[variant], max_steps=T)
    counts = []
    for seed in range(20):
        _, info, _ = run_episode(env, seed)
        present = info["gt_present"]
        assert present.shape[1] == J
        count = present.sum(1)
        assert count[0] == initial
        assert np.all(np.diff(count) >= 0)  # sprites never leave
        assert count[int(0.6 * T)] == J  # every slot spawned by 0.6 T
        # an absent slot reports zeros, id 0 and colour -1
        assert np.all(info["gt_id"][~present] == 0) and np.all(info["gt_color"][~present] == -1)
        assert np.all(info["gt_visible"][~present] == False)  # noqa: E712
        if initial < J:  # a spawned sprite appears visible at the left border
            first = np.argmax(present, axis=0)
            for j in range(initial, J):
                assert info["gt_visible"][first[j], j]
                assert info["gt_position"][first[j], j, 0] == pytest.approx(-1.0)
        counts.append(count)
    if initial < J:  # spawn times vary between episodes
        assert len({tuple(c) for c in counts}) > 1


def test_ground_truth_keeps_moving_while_invisible():
    env = gym.make(IDS["nospawn2"], max_steps=100)
    moved_hidden = 0
    for seed in range(5):
        _, info, _ = run_episode(env, seed)
        pos, vis = info["gt_position"], info["gt_visible"]
        dx = np.diff(pos[:, :, 0], axis=0)
        dx = np.where(dx < -1.0, dx + 2.0, dx)  # the wrap from the right to the left border
        np.testing.assert_allclose(dx, bs.SPEED, atol=1e-5)
        hidden = ~vis[1:] & ~vis[:-1]
        moved_hidden += hidden.sum()
        # hidden sprites are not drawn: the frame is black around them unless another sprite is near
    assert moved_hidden > 50


def test_hidden_sprites_not_drawn_unless_observable():
    for observable in (False, True):
        env = gym.make(IDS["game"], max_steps=60, observable=observable)
        frames, info, _ = run_episode(env, 3)
        S = frames.shape[1]
        lit = []
        for t in range(len(frames)):
            for j in range(3):
                if info["gt_visible"][t, j]:
                    continue
                others = np.delete(info["gt_position"][t], j, 0)
                if np.min(np.abs(others - info["gt_position"][t, j]).max(-1)) < 0.4:
                    continue  # another sprite nearby could light these pixels
                c, r = ((info["gt_position"][t, j] + 1) / 2 * S - 0.5).round().astype(int)
                patch = frames[t, max(r - 4, 0) : r + 5, max(c - 4, 0) : c + 5]
                lit.append(patch.any())
        assert len(lit) > 10
        assert all(lit) if observable else not any(lit)


def test_game_rewards_follow_the_table():
    env = gym.make(IDS["game"], max_steps=100)
    base = env.unwrapped
    env.reset(seed=0)
    # scripted: sprite 0 hidden on leaf edge 5, green (+1); sprite 1 hidden on edge 5, red (-1);
    # sprite 2 visible on edge 5 (ignored)
    base.x[:] = 0.8
    base.signs[:] = np.array([1.0, -1.0, 1.0])
    base.timer.visible[:] = [False, False, True]
    base.timer.remaining[:] = 10
    base.pair[:] = 0  # (red, green)
    base.color_phase[:] = [1, 0, 1]
    assert base.color.tolist() == [1, 0, 1]
    assert bs.leaf_edge(base.x, base.signs).tolist() == [5, 5, 5]
    _, r, *_ = env.step(6)  # action a selects edge a - 1
    assert r == 0.0  # +1 - 1, the visible one does not count
    env.reset(seed=0)
    base.x[:] = 0.8
    base.signs[:] = np.array([1.0, -1.0, 1.0])
    base.timer.visible[:] = False
    base.timer.remaining[:] = 10
    base.pair[:] = [0, 1, 2]
    base.color_phase[:] = [1, 0, 1]  # green +1, blue +1, cyan +1
    assert env.step(6)[1] == 3.0
    env.reset(seed=0)
    base.x[:] = 0.8
    base.signs[:] = np.array([1.0, -1.0, 1.0])
    base.timer.visible[:] = False
    base.timer.remaining[:] = 10
    assert env.step(5)[1] == 0.0  # wrong edge
    assert env.step(0)[1] == 0.0  # no selection


def test_game_rewards_match_ground_truth_under_random_play():
    env = gym.make(IDS["game"], max_steps=100)
    rng = np.random.default_rng(0)
    total, nonzero = 0, 0
    for seed in range(10):
        obs, info = env.reset(seed=seed)
        for _ in range(100):
            a = int(rng.integers(0, 9))
            expected = 0.0
            if a > 0:
                hit = info["gt_present"] & ~info["gt_visible"] & (info["gt_edge"] == a - 1)
                expected = bs.REWARD_TABLE[info["gt_color"][hit]].sum()
            obs, r, _, _, info = env.step(a)
            assert r == pytest.approx(expected)
            total += 1
            nonzero += r != 0
    assert nonzero > 10  # rewards do happen


def test_tracking_variants_have_no_reward():
    env = gym.make(IDS["spawn4"], max_steps=50)
    assert env.action_space.n == 1
    _, _, rewards = run_episode(env, 0)
    assert np.all(rewards == 0)


def test_segments_are_each_sprite_alone():
    env = gym.make(IDS["nospawn2"], max_steps=30, segments=True)
    frames, info, _ = run_episode(env, 1)
    seg = info["gt_segments"]
    assert seg.shape == (31, 2, 64, 64, 3) and seg.dtype == np.uint8
    for t in range(31):
        vis = info["gt_visible"][t]
        assert all(seg[t, j].any() for j in range(2))  # drawn also while hidden
        composed = np.zeros_like(frames[t])
        for j in range(2):  # slot order: later covers earlier
            if vis[j]:
                m = seg[t, j].any(-1)
                composed[m] = seg[t, j][m]
        np.testing.assert_array_equal(composed, frames[t])


def test_image_size_and_episode_length():
    env = gym.make(IDS["spawn2"], image_size=32, max_steps=7)
    frames, info, _ = run_episode(env, 0)
    assert frames.shape == (8, 32, 32, 3)
    assert env.observation_space.shape == (32, 32, 3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"variant": "spawn3"}, "variant"),
        ({"image_size": 8}, "image_size"),
        ({"image_size": 64.0}, "image_size"),
        ({"max_steps": 0}, "max_steps"),
        ({"invisible_range": (5, 2)}, "invisible_range"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        bs.BranchingSpritesEnv(**kwargs)


def test_action_out_of_range_is_refused():
    env = gym.make(IDS["game"]).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(9)
    tracking = gym.make(IDS["nospawn2"]).unwrapped
    tracking.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        tracking.step(1)
