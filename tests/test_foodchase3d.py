"""3D Food Chase Game: API, determinism, rewards, visibility, lanes, rendering and segments."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import torchrl_swb  # noqa: F401  (registers the ids)
from torchrl_swb.envs import foodchase3d as fc

ENV_ID = "swb/FoodChase3D-v0"
AGENT, FOOD, PYRAMID, SPHERE = range(4)


@pytest.fixture
def env():
    e = fc.FoodChase3DEnv(max_steps=200)
    yield e
    e.close()


def _rollout(env, seed, steps, actions=None):
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    frames, infos, rewards = [obs], [info], []
    for t in range(steps):
        a = int(rng.integers(9)) if actions is None else actions
        obs, r, terminated, truncated, info = env.step(a)
        frames.append(obs)
        infos.append(info)
        rewards.append(r)
        if terminated or truncated:
            break
    return np.stack(frames), infos, np.array(rewards)


def _set_mover(env, m, lane, y_units, direction):
    """Put mover m (0 food, 1 pyramid, 2 sphere) on lane ``lane`` at ``y_units``, going ``direction``."""
    env.lane[m] = lane
    env.mx[m] = fc.LANE_UNITS[lane]
    env.my[m] = y_units
    env.mdir[m] = direction


def _scripted(env, agent_visible=True, food_visible=True):
    """Agent at rest on the food (lane 3, y = 0.25); enemies far away on lane 0; no phase flips."""
    env.reset(seed=0)
    _set_mover(env, FOOD - 1, 3, 5, 1)  # moves to y = 6 units (0.3), no crossing
    _set_mover(env, PYRAMID - 1, 0, -15, 1)
    _set_mover(env, SPHERE - 1, 0, 15, -1)
    env.agent_pos = np.array([0.6, 0.25])
    env.agent_vel = np.zeros(2)
    env.timer.visible[:] = [agent_visible, food_visible, True, True]
    env.timer.remaining[:] = 100


def test_env_checker_is_clean():
    e = gym.make(ENV_ID, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(e.unwrapped)
    e.close()
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"max_steps": 0}, "max_steps"),
        ({"image_size": 8}, "image_size"),
        ({"render_mode": "human"}, "render_mode"),
        ({"invisible_range": (25, 10)}, "invisible_range"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, name):
    with pytest.raises((ValueError, TypeError), match=name):
        fc.FoodChase3DEnv(**kwargs)


def test_bad_action_is_refused(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(9)


def test_same_seed_same_episode_other_seed_other_episode():
    a, b = fc.FoodChase3DEnv(max_steps=30), fc.FoodChase3DEnv(max_steps=30)
    fa, ia, ra = _rollout(a, 5, 30)
    fb, ib, rb = _rollout(b, 5, 30)
    fc_, ic, _ = _rollout(b, 6, 30)
    assert np.array_equal(fa, fb) and np.array_equal(ra, rb)
    for x, y in zip(ia, ib):
        assert all(np.array_equal(x[k], y[k]) for k in x)
    assert not np.array_equal(ia[0]["gt_world_position"], ic[0]["gt_world_position"])
    # two envs stepped in turn in one thread (two GL contexts) render as when alone
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=6)
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(6)  # the actions of _rollout
    for t in range(10):
        assert np.array_equal(oa, fa[t]) and np.array_equal(ob, fc_[t])
        oa = a.step(int(rng_a.integers(9)))[0]
        ob = b.step(int(rng_b.integers(9)))[0]
    a.close(), b.close()


def test_truncates_at_max_steps():
    e = fc.FoodChase3DEnv(max_steps=7)
    _, infos, rewards = _rollout(e, 0, 20)
    e.close()
    assert len(rewards) == 7


def test_ground_truth_shapes_and_dtypes(env):
    _, info = env.reset(seed=1)
    assert info["gt_position"].dtype == np.float32 and info["gt_position"].shape == (4, 2)
    assert info["gt_visible"].dtype == bool and info["gt_present"].all()
    assert info["gt_id"].tolist() == [1, 2, 3, 4] and info["gt_id"].dtype == np.int64
    assert info["gt_color"].tolist() == [0, 1, 2, 3] and info["gt_color"].dtype == np.int64


@pytest.mark.parametrize(
    "agent_visible, food_visible, expected", [(1, 1, 10.0), (1, 0, 20.0), (0, 1, 20.0), (0, 0, 30.0)]
)
def test_eating_food_rewards_by_visibility(env, agent_visible, food_visible, expected):
    _scripted(env, bool(agent_visible), bool(food_visible))
    _, reward, _, _, info = env.step(0)
    assert reward == expected
    assert info["gt_visible"][:2].tolist() == [bool(agent_visible), bool(food_visible)]


def test_eaten_food_respawns_on_a_lane_away_from_the_agent(env):
    _scripted(env)
    _, reward, _, _, info = env.step(0)
    assert reward == 10.0
    x, y = info["gt_world_position"][FOOD]
    assert np.isclose(x, fc.LANE_UNITS * fc.UNIT, atol=1e-6).any()
    assert abs(y) <= fc.END_UNITS * fc.UNIT + 1e-6
    assert np.hypot(x - 0.6, y - 0.25) >= fc.START_CLEARANCE
    _, reward, _, _, _ = env.step(0)  # the food is gone from under the agent
    assert reward == 0.0


def test_no_contact_no_reward(env):
    _scripted(env)
    env.agent_pos = np.array([-0.2, 0.0])  # lane 1: nobody there
    _, reward, _, _, _ = env.step(0)
    assert reward == 0.0


@pytest.mark.parametrize("enemies, expected", [((PYRAMID,), -2.0), ((PYRAMID, SPHERE), -4.0)])
def test_hitting_enemies_costs_two_each(env, enemies, expected):
    _scripted(env)
    _set_mover(env, FOOD - 1, 0, -15, 1)  # food away
    for k, j in enumerate(enemies):
        _set_mover(env, j - 1, 3, 5 - k, 1)  # both within contact of the agent after their step
    _, reward, _, _, _ = env.step(0)
    assert reward == expected


def test_agent_accelerates_with_damping_and_stays_in_the_room(env):
    env.reset(seed=0)
    env.agent_pos, env.agent_vel = np.zeros(2), np.zeros(2)
    env.step(3)  # action 3: right
    assert np.allclose(env.agent_vel, [fc.ACCEL, 0.0]) and np.allclose(env.agent_pos, [fc.ACCEL, 0.0])
    env.step(0)
    assert np.allclose(env.agent_vel, [fc.DAMPING * fc.ACCEL, 0.0])
    for _ in range(60):
        env.step(1)  # up (away from the camera): hits the far wall
        assert np.linalg.norm(env.agent_vel) <= fc.MAX_SPEED + 1e-12
    limit = fc.ROOM_HALF - fc.OBJECT_HALF
    assert np.isclose(env.agent_pos[1], limit) and env.agent_vel[1] == 0.0


def test_invisibility_and_visibility_durations_in_range():
    e = fc.FoodChase3DEnv(max_steps=300)
    runs = {True: [], False: []}
    for seed in range(6):
        _, infos, _ = _rollout(e, seed, 300)
        vis = np.stack([i["gt_visible"] for i in infos])  # [T + 1, J]
        for j in range(vis.shape[1]):
            change = np.flatnonzero(np.diff(vis[:, j].astype(int))) + 1
            bounds = np.concatenate([[0], change])  # the last run is cut by the episode end
            for start, stop in zip(bounds[:-1], bounds[1:]):
                runs[bool(vis[start, j])].append(stop - start)
    e.close()
    visible, invisible = np.array(runs[True]), np.array(runs[False])
    assert len(invisible) > 100 and len(visible) > 100
    assert invisible.min() == 10 and invisible.max() == 25
    assert visible.min() == 20 and visible.max() == 30


def test_movers_change_lane_only_at_crossings():
    e = fc.FoodChase3DEnv(max_steps=300)
    crossings_y = fc.CROSSING_UNITS * fc.UNIT
    lanes_x = fc.LANE_UNITS * fc.UNIT
    turns = straight = 0
    for seed in range(4):
        _, infos, rewards = _rollout(e, seed, 300, actions=0)
        world = np.stack([i["gt_world_position"] for i in infos]).astype(np.float64)  # [T + 1, J, 2]
        eaten = rewards >= 8  # food respawned at that step: a jump, not a move
        for j in (FOOD, PYRAMID, SPHERE):
            step = np.diff(world[:, j], axis=0)  # [T, 2]
            keep = ~eaten if j == FOOD else np.ones(len(step), dtype=bool)
            moved_x = np.abs(step[:, 0]) > 1e-6
            assert np.allclose(np.abs(step[keep]).sum(-1), fc.UNIT, atol=1e-6)  # one unit a step
            y_before = world[:-1, j, 1]
            at_crossing = np.isclose(y_before[:, None], crossings_y, atol=1e-6).any(-1)
            assert (at_crossing[keep & moved_x]).all()  # x changes only on a crossing ...
            assert np.allclose(step[keep & moved_x, 1], 0.0, atol=1e-6)  # ... and y stays there
            off_lane = ~np.isclose(world[:, j, 0][:, None], lanes_x, atol=1e-6).any(-1)
            on_crossing = np.isclose(world[:, j, 1][:, None], crossings_y, atol=1e-6).any(-1)
            assert (on_crossing[off_lane]).all()  # between lanes only on a crossing
            # the choice at a crossing: arrivals from a lane that go straight vs turn
            arrive = keep[:-1] & keep[1:] & ~moved_x[:-1] & on_crossing[1:-1]
            turns += int((arrive & moved_x[1:]).sum())
            straight += int((arrive & ~moved_x[1:]).sum())
    e.close()
    assert turns > 10 and straight > 10  # both choices happen


def _red_mask(frame):
    f = frame.astype(int)
    return (f[..., 0] > 130) & (f[..., 1] < 70) & (f[..., 2] < 70)


def test_headless_rendering_shows_the_red_cube_at_its_projection(env):
    S = env.image_size
    checked = 0
    for seed in range(3):
        frames, infos, _ = _rollout(env, seed, 40)
        assert frames.std() > 10 and len(np.unique(frames.reshape(-1, 3), axis=0)) > 20
        for frame, info in zip(frames[::5], infos[::5]):
            red = _red_mask(frame)
            if not info["gt_visible"][AGENT]:
                assert not red.any()
                continue
            rows, cols = np.nonzero(red)
            assert len(rows) >= 6
            centre = (np.array([cols.mean(), rows.mean()]) + 0.5) / S * 2.0 - 1.0
            assert np.abs(centre - info["gt_position"][AGENT]).max() < 0.12  # ~4 px at 64
            checked += 1
    assert checked >= 5


def test_projection_maps_floor_corners_into_view():
    corners = np.array([[x, y, 0.0] for x in (-1, 1) for y in (-1, 1)])
    uv = fc.project(corners)
    assert (np.abs(uv) <= 1.0).all()
    assert uv[0, 1] > uv[1, 1]  # the near edge (y = -1) lies lower on screen


def test_segments_are_each_object_alone_and_cover_the_objects():
    e = fc.FoodChase3DEnv(segments=True, max_steps=50)
    e.reset(seed=2)
    e.timer.visible[:] = True
    e.timer.remaining[:] = 100
    background = None
    for _ in range(5):
        frame, _, _, _, info = e.step(0)
        seg = info["gt_segments"]  # [J, S, S, 3]
        assert seg.shape == (4, 64, 64, 3) and seg.dtype == np.uint8
        if background is None:
            background = e._renderer.render(e.data, [0])  # the empty room
        masks = seg.any(-1)  # [J, S, S]
        for j in range(4):
            assert masks[j].sum() >= 6
            assert (seg[j][masks[j]] == fc.PALETTE[j]).all()
        objects = (np.abs(frame.astype(int) - background.astype(int)) > 25).any(-1)
        union = masks.any(0)
        iou = (objects & union).sum() / (objects | union).sum()
        assert iou > 0.7
    # hidden objects keep their segment
    e.timer.visible[:] = False
    _, _, _, _, info = e.step(0)
    assert info["gt_segments"].any(-1).sum((1, 2)).min() >= 6
    e.close()


def test_torchrl_env_specs():
    from torchrl.envs.utils import check_env_specs

    from torchrl_swb.envs import make_torchrl_env

    env = make_torchrl_env(ENV_ID, max_steps=8, segments=True)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "gt_segments"].shape == (5, 4, 64, 64, 3)
    env.close()
