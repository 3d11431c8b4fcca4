"""2D Billiards: API, determinism, elastic collisions, reflectors, flicker and rendering."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.stats import binomtest

import torchrl_swb  # noqa: F401  (registers the ids)
from torchrl_swb.envs import billiards as bl

ENV_ID = "swb/Billiards-v0"
R = bl.RADIUS


def _run(env, seed, steps):
    """Reset with ``seed``, step ``steps`` times; the list of infos (reset first) and frames."""
    obs, info = env.reset(seed=seed)
    infos, frames = [info], [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(0)
        assert reward == 0.0 and not terminated
        infos.append(info)
        frames.append(obs)
    return infos, np.stack(frames)


def _place(env, pos, vel):
    env.pos = np.array(pos, dtype=np.float64)
    env.vel = np.array(vel, dtype=np.float64)


def test_env_checker_is_clean():
    e = gym.make(ENV_ID, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(e.unwrapped)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"num_balls": 0}, "num_balls"),
        ({"num_balls": 4}, "num_balls"),
        ({"max_steps": 0}, "max_steps"),
        ({"image_size": 600}, "image_size"),
        ({"reflect_prob": 1.5}, "reflect_prob"),
        ({"flicker_prob": 1.0}, "flicker_prob"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, name):
    with pytest.raises((ValueError, TypeError), match=name):
        bl.BilliardsEnv(**kwargs)


def test_bad_action_is_refused():
    env = bl.BilliardsEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(1)


def test_same_seed_same_episode_other_seed_other_episode():
    a, b = bl.BilliardsEnv(segments=True), bl.BilliardsEnv(segments=True)
    ia, fa = _run(a, 3, 60)
    ib, fb = _run(b, 3, 60)
    ic, _ = _run(b, 4, 60)
    assert np.array_equal(fa, fb)
    for x, y in zip(ia, ib):
        assert all(np.array_equal(x[k], y[k]) for k in x)
    assert not np.array_equal(ia[0]["gt_position"], ic[0]["gt_position"])


def test_ground_truth_shapes_and_truncation():
    env = bl.BilliardsEnv(num_balls=2, max_steps=5)
    _, info = env.reset(seed=0)
    assert info["gt_position"].shape == (2, 2) and info["gt_position"].dtype == np.float32
    assert info["gt_id"].tolist() == [1, 2] and info["gt_color"].tolist() == [0, 1]
    assert info["gt_present"].all() and info["gt_visible"].all()  # all visible at reset
    truncated = [env.step(0)[3] for _ in range(5)]
    assert truncated == [False] * 4 + [True]


def test_energy_conserved_and_balls_collide_without_reflectors():
    env = bl.BilliardsEnv(num_balls=3, reflectors=False, max_steps=2000)
    infos, _ = _run(env, 1, 2000)
    vel = np.stack([i["gt_velocity"] for i in infos]).astype(np.float64)  # [T + 1, J, 2]
    energy = (vel**2).sum((1, 2))
    assert np.allclose(energy, energy[0], rtol=1e-5)  # float32 ground truth
    speeds = np.linalg.norm(vel, axis=-1)
    exchanges = (np.abs(np.diff(speeds, axis=0)) > 1e-4).any(-1).sum()  # only ball-ball changes speeds
    assert exchanges > 10


def test_head_on_collision_exchanges_velocities():
    env = bl.BilliardsEnv(num_balls=2, reflectors=False)
    env.reset(seed=0)
    _place(env, [[-0.3, 0.0], [0.3, 0.0]], [[0.1, 0.0], [-0.1, 0.0]])
    for _ in range(3):  # contact after (0.6 - 2R) / 0.2 = 1.8 steps
        env.step(0)
    assert np.allclose(env.vel, [[-0.1, 0.0], [0.1, 0.0]])
    # they met at x = -R, R at t = 1.8 and went back for 1.2 steps
    assert np.allclose(env.pos[:, 0], [-R - 0.12, R + 0.12])


def test_oblique_collision_conserves_momentum_and_energy():
    env = bl.BilliardsEnv(num_balls=2, reflectors=False)
    env.reset(seed=0)
    _place(env, [[-0.3, 0.05], [0.2, -0.05]], [[0.09, 0.0], [-0.04, 0.02]])
    collided = False
    for _ in range(6):
        p0, e0 = env.vel.sum(0), (env.vel**2).sum()
        before = env.vel.copy()
        env.step(0)
        assert np.allclose(env.vel.sum(0), p0, atol=1e-12)
        assert np.isclose((env.vel**2).sum(), e0, rtol=1e-12)
        collided |= not np.allclose(env.vel, before)
    assert collided
    gap = np.linalg.norm(env.pos[1] - env.pos[0])
    assert gap >= 2 * R - 1e-9


def test_wall_bounce_reflects_position_and_velocity():
    env = bl.BilliardsEnv(num_balls=1, reflectors=False)
    env.reset(seed=0)
    _place(env, [[0.8, 0.5]], [[0.1, -0.03]])
    env.step(0)
    bound = 1 - R  # 0.08 to the wall, then 0.02 back
    assert np.allclose(env.pos, [[bound - 0.02, 0.47]]) and np.allclose(env.vel, [[-0.1, -0.03]])


def test_balls_never_overlap_nor_leave_the_table():
    env = bl.BilliardsEnv(num_balls=3, max_steps=1500)
    for seed in range(2):
        infos, _ = _run(env, seed, 1500)
        pos = np.stack([i["gt_position"] for i in infos]).astype(np.float64)  # [T + 1, 3, 2]
        gaps = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)[:, [0, 0, 1], [1, 2, 2]]
        assert gaps.min() >= 2 * R - 1e-5
        assert np.abs(pos).max() <= 1 - R + 1e-6


def _reflector_events(infos):
    """Passes and reversals at the reflectors of a single ball, read from its trajectory."""
    pos = np.stack([i["gt_position"][0] for i in infos]).astype(np.float64)  # [T + 1, 2]
    vel = np.stack([i["gt_velocity"][0] for i in infos]).astype(np.float64)
    side = np.sign(pos[:, :1] - bl.REFLECTOR_X)  # [T + 1, 2] side of each reflector
    passes = int((side[1:] != side[:-1]).sum())
    flipped = np.sign(vel[1:, 0]) != np.sign(vel[:-1, 0])
    middle = np.abs(pos[1:, 0]) < 0.7  # walls are >= 0.5 away: a flip here is a reflector
    reversals = int((flipped & middle).sum())
    rev = flipped & middle
    assert np.allclose(np.abs(vel[1:][rev]), np.abs(vel[:-1][rev]))  # speeds kept (vy may meet a wall)
    return passes, reversals


def test_reflectors_reverse_about_half_the_crossings():
    env = bl.BilliardsEnv(num_balls=1, max_steps=3000)
    passes = reversals = 0
    for seed in range(4):
        infos, _ = _run(env, seed, 3000)
        p, r = _reflector_events(infos)
        assert (p + r, r) == (env.reflector_crossings, env.reflector_reversals)
        passes, reversals = passes + p, reversals + r
    n = passes + reversals
    assert n > 300
    # two-sided exact binomial test of p = 0.5 at level 1e-3 (seeded, so deterministic)
    assert binomtest(reversals, n, 0.5).pvalue > 1e-3
    assert abs(reversals / n - 0.5) < 0.1


@pytest.mark.parametrize("prob, expected", [(0.0, 0.0), (1.0, 1.0)])
def test_reflect_prob_extremes(prob, expected):
    env = bl.BilliardsEnv(num_balls=1, reflect_prob=prob, max_steps=1000)
    infos, _ = _run(env, 0, 1000)
    passes, reversals = _reflector_events(infos)
    assert passes + reversals > 5 and reversals / (passes + reversals) == expected


def test_flicker_visible_fraction_and_independence():
    env = bl.BilliardsEnv(num_balls=3, flicker_prob=0.2, max_steps=3000)
    infos, _ = _run(env, 0, 3000)
    vis = np.stack([i["gt_visible"] for i in infos[1:]])  # [T, J], the reset frame is all visible
    n = vis.size
    assert abs(vis.mean() - 0.8) < 5 * np.sqrt(0.16 / n)
    stay_hidden = (~vis[1:] & ~vis[:-1]).sum() / (~vis[:-1]).sum()  # P(hidden | hidden before)
    assert abs(stay_hidden - 0.2) < 0.05


def test_frame_shows_exactly_the_visible_balls():
    env = bl.BilliardsEnv(num_balls=3, segments=True, max_steps=200)
    infos, frames = _run(env, 5, 200)
    S = env.image_size
    for info, frame in zip(infos, frames):
        masks = info["gt_segments"].any(-1)  # [J, S, S]
        alone = masks & (masks.sum(0) == 1)  # pixels of one ball only
        for j in range(3):
            assert (info["gt_segments"][j][masks[j]] == bl.PALETTE[j]).all()
            colour = bl.PALETTE[j] if info["gt_visible"][j] else np.zeros(3, np.uint8)
            assert (frame[alone[j]] == colour).all()
            rows, cols = np.nonzero(masks[j])
            centre = (np.array([cols.mean(), rows.mean()]) + 0.5) / S * 2.0 - 1.0
            if np.abs(info["gt_position"][j]).max() < 1 - R - 0.02:  # disc wholly inside
                assert np.abs(centre - info["gt_position"][j]).max() < 1.5 / S * 2
        assert not frame[~masks.any(0)].any()  # black elsewhere


def test_torchrl_env_specs():
    from torchrl.envs.utils import check_env_specs

    from torchrl_swb.envs import make_torchrl_env

    env = make_torchrl_env(ENV_ID, num_balls=2, max_steps=8, segments=True)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "gt_position"].shape == (5, 2, 2)
    assert td["next", "gt_segments"].shape == (5, 2, 64, 64, 3)
