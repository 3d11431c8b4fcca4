"""2D Maze Game and its reasoning variant (envs/maze.py): API, determinism, maze, rules, truth."""
from __future__ import annotations

import warnings
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import torchrl_swb  # noqa: F401  (registers the ids)
from torchrl_swb.envs.maze import PALETTE, WALL_COLOR, MazeEnv, maze_distances

GAME, REASONING = "swb/Maze-v0", "swb/MazeReasoning-v0"
MOVES = {1: (-1, 0), 2: (1, 0), 3: (0, -1), 4: (0, 1)}  # action -> (d_row, d_col)
VALUE_OF_COLOR = {1: 1, 3: 2, 5: 3}  # green 1, yellow 2, cyan 3 (module docstring)


def make(env_id=GAME, **kwargs) -> MazeEnv:
    return gym.make(env_id, **kwargs).unwrapped


def passage_open(tiles, a, b) -> bool:
    """Whether cells a, b = (row, col) are adjacent and joined by an open passage tile."""
    (r, c), (r2, c2) = a, b
    if abs(r - r2) + abs(c - c2) != 1:
        return False
    return bool(tiles[r + r2 + 1, c + c2 + 1])


def open_neighbours(tiles, cell):
    R = (tiles.shape[0] - 1) // 2
    r, c = cell
    out = []
    for dr, dc in MOVES.values():
        n = (r + dr, c + dc)
        if 0 <= n[0] < R and 0 <= n[1] < R and passage_open(tiles, cell, n):
            out.append(n)
    return out


def bfs_path(tiles, start, goal):
    """Actions of a shortest path from cell ``start`` to ``goal`` over the tile grid."""
    parent, queue = {start: None}, deque([start])
    while queue:
        cell = queue.popleft()
        for n in open_neighbours(tiles, cell):
            if n not in parent:
                parent[n] = cell
                queue.append(n)
    path, cell = [], goal
    while parent[cell] is not None:
        prev = parent[cell]
        path.append(next(a for a, d in MOVES.items() if (prev[0] + d[0], prev[1] + d[1]) == cell))
        cell = prev
    return path[::-1]


def park_enemies(env: MazeEnv) -> None:
    """Set the enemies' state directly: the cells farthest from the agent (>= 3 steps away)."""
    dist = maze_distances(env.moves, int(env.cell[0]))
    dist[env.goals] = -1
    far = np.argsort(-dist, kind="stable")[: len(env.walkers)]
    assert (dist[far] >= 3).all()
    env.cell[env.walkers] = far
    env.prev_cell[env.walkers] = -1


def rollout(env_id, seed, steps, **kwargs):
    env = make(env_id, **kwargs)
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frames, infos, rewards = [obs], [info], []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
        frames.append(obs), infos.append(info), rewards.append(reward)
        if terminated or truncated:
            break
    return env, frames, infos, rewards


# ---------------------------------------------------------------------------------- API
@pytest.mark.parametrize("env_id", [GAME, REASONING])
def test_env_checker_is_clean(env_id):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make(env_id).unwrapped)
        check_env(gym.make(env_id, render_mode="rgb_array", segments=True).unwrapped)
    assert [str(w.message) for w in caught] == []


def test_spaces_render_and_segments():
    env = make(GAME, render_mode="rgb_array", segments=True)
    obs, info = env.reset(seed=4)
    assert env.observation_space == gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    assert env.action_space == gym.spaces.Discrete(5)
    assert make(REASONING).action_space == gym.spaces.Discrete(1)
    assert np.array_equal(env.render(), obs)
    assert env.num_objects == 3 and env.image_size == 64 and env.segments
    expected = {"gt_position": (np.float32, (3, 2)), "gt_visible": (np.bool_, (3,)),
                "gt_present": (np.bool_, (3,)), "gt_id": (np.int64, (3,)),
                "gt_color": (np.int64, (3,)), "gt_segments": (np.uint8, (3, 64, 64, 3))}
    for key, (dtype, shape) in expected.items():
        assert info[key].dtype == dtype and info[key].shape == shape, key
    assert info["gt_id"].tolist() == [1, 2, 3] and info["gt_color"][0] == 2  # the agent is blue
    seg = info["gt_segments"]
    for j in range(3):  # each object alone on black, in its own colour, inside its cell
        lit = seg[j].any(-1)
        assert lit.sum() > 0 and (seg[j][lit] == PALETTE[info["gt_color"][j]]).all()
        rows, cols = np.nonzero(lit)
        r0, c0 = env._cell_corner[env.cell[j]]
        assert rows.min() >= r0 and rows.max() < r0 + env.cell_px
        assert cols.min() >= c0 and cols.max() < c0 + env.cell_px
        # gt_position is the sprite's centre: x = (column + 0.5) / S * 2 - 1 (square, diamond)
        centre = (np.array([cols.mean(), rows.mean()]) + 0.5) / 64 * 2 - 1
        assert np.allclose(centre, info["gt_position"][j], atol=1e-6)


@pytest.mark.parametrize("image_size, maze_size", [(32, 6), (128, 6), (64, 3), (96, 10)])
def test_other_sizes(image_size, maze_size):
    env, frames, infos, _ = rollout(GAME, 0, 20, image_size=image_size, maze_size=maze_size)
    assert frames[-1].shape == (image_size, image_size, 3)
    assert (np.abs(infos[-1]["gt_position"]) < 1).all()
    assert env.tiles.shape == (2 * maze_size + 1,) * 2


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"variant": "maze"}, "variant"),
        ({"image_size": 24}, "image_size must be >= 31 for maze_size=6"),
        ({"image_size": 8}, "image_size"),
        ({"image_size": 64.0}, "image_size"),
        ({"maze_size": 2}, "maze_size"),
        ({"max_steps": 0}, "max_steps"),
        ({"visible_range": (5, 2)}, "visible_range"),
        ({"invisible_range": (0, 3)}, "invisible_range"),
        ({"invisible_range": 7}, "invisible_range"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_arguments_are_refused(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        MazeEnv(**kwargs)


@pytest.mark.parametrize("env_id, action", [(GAME, 5), (GAME, -1), (GAME, 1.0), (REASONING, 1)])
def test_bad_action_is_refused(env_id, action):
    env = make(env_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be an int in \[0, "):
        env.step(action)


# -------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("env_id", [GAME, REASONING])
def test_same_seed_same_episode(env_id):
    _, frames_a, infos_a, rewards_a = rollout(env_id, 7, 60, segments=True)
    _, frames_b, infos_b, rewards_b = rollout(env_id, 7, 60, segments=True)
    assert rewards_a == rewards_b and len(frames_a) == len(frames_b)
    for fa, fb, ia, ib in zip(frames_a, frames_b, infos_a, infos_b):
        assert np.array_equal(fa, fb)
        assert ia.keys() == ib.keys() and all(np.array_equal(ia[k], ib[k]) for k in ia)


def test_different_seeds_different_mazes():
    env = make(GAME)
    mazes = []
    for seed in range(8):
        env.reset(seed=seed)
        mazes.append(env.tiles.tobytes())
    assert len(set(mazes)) == 8
    env.reset(seed=0)
    first = env.tiles.copy()
    env.reset()  # a new maze every episode, also unseeded
    assert not np.array_equal(first, env.tiles)


# --------------------------------------------------------------------------------- maze
@pytest.mark.parametrize("env_id, maze_size", [(GAME, 6), (REASONING, 6), (GAME, 9)])
def test_maze_is_a_connected_perfect_maze_and_is_drawn(env_id, maze_size):
    env = make(env_id, maze_size=maze_size)
    R = maze_size
    for seed in range(10):
        obs, info = env.reset(seed=seed)
        tiles = env.tiles
        start = tuple(2 * info["gt_cell"][0] + 1)
        seen, queue = {start}, deque([start])
        while queue:  # BFS over open tiles
            r, c = queue.popleft()
            for dr, dc in MOVES.values():
                n = (r + dr, c + dc)
                if tiles[n] and n not in seen:
                    seen.add(n)
                    queue.append(n)
        assert len(seen) == tiles.sum()  # every open tile is reachable
        assert tiles[1::2, 1::2].all()  # every cell is open
        assert not tiles[::2, ::2].any()  # corners are wall
        assert tiles.sum() - R * R == R * R - 1  # passages: a spanning tree
        # pixels: every non-cell tile is drawn grey (wall) or black (passage); cells are never grey
        bounds = np.concatenate([[0], np.cumsum(env._tile_px)]) + env._offset
        for i in range(2 * R + 1):
            for k in range(2 * R + 1):
                block = obs[bounds[i] : bounds[i + 1], bounds[k] : bounds[k + 1]]
                if i % 2 and k % 2:
                    assert not (block == WALL_COLOR).all(-1).any()
                else:
                    assert (block == (0 if tiles[i, k] else WALL_COLOR)).all()


def test_game_placement():
    env = make(GAME)
    for seed in range(40):
        _, info = env.reset(seed=seed)
        agent = int(env.cell[0])
        dist = maze_distances(env.moves, agent)
        assert info["goal_cells"].shape == (1, 2)
        assert dist[env.goals[0]] >= env.maze_size
        enemies = env.cell[1:]
        assert len(set(enemies.tolist())) == 2 and env.goals[0] not in enemies
        assert (dist[enemies] >= 4).all()


# -------------------------------------------------------------------------------- rules
def test_walk_bfs_path_into_goal():
    env = make(GAME)
    for seed in range(5):
        _, info = env.reset(seed=seed)
        path = bfs_path(env.tiles, tuple(info["gt_cell"][0]), tuple(info["goal_cells"][0]))
        assert len(path) >= env.maze_size
        for i, action in enumerate(path):
            park_enemies(env)
            _, reward, terminated, truncated, info = env.step(action)
            if i < len(path) - 1:
                assert (reward, terminated) == (0.025, False)
        assert (reward, terminated) == (1.0, True)
        assert info["gt_cell"][0].tolist() == info["goal_cells"][0].tolist()


@pytest.mark.parametrize("hit_terminates", [False, True])
@pytest.mark.parametrize("visible", [True, False])
def test_walking_into_an_enemy(hit_terminates, visible):
    env = make(GAME, hit_terminates=hit_terminates)
    for seed in range(5):
        env.reset(seed=seed)
        park_enemies(env)
        agent = divmod(int(env.cell[0]), env.maze_size)
        target = next(n for n in open_neighbours(env.tiles, agent)
                      if n[0] * env.maze_size + n[1] != env.goals[0])
        env.cell[1] = target[0] * env.maze_size + target[1]  # enemy next to the agent
        env.timer.visible[1], env.timer.remaining[1] = visible, 30
        action = next(a for a, d in MOVES.items() if (agent[0] + d[0], agent[1] + d[1]) == target)
        obs, reward, terminated, _, info = env.step(action)
        assert reward == -1.0 and terminated == hit_terminates
        assert info["gt_cell"][0].tolist() == list(target)  # the agent did move
        assert info["gt_visible"][1] == visible  # visible and invisible enemies hit alike


def test_wall_none_and_free_moves():
    env = make(GAME)
    checked = 0
    for seed in range(5):
        env.reset(seed=seed)
        R = env.maze_size
        agent = divmod(int(env.cell[0]), R)
        for action, (dr, dc) in MOVES.items():
            park_enemies(env)
            before = env.cell[0]
            blocked = not env.tiles[2 * agent[0] + 1 + dr, 2 * agent[1] + 1 + dc]
            dest = (agent[0] + dr) * R + agent[1] + dc
            if not blocked and dest == env.goals[0]:
                continue
            _, reward, terminated, _, info = env.step(action)
            assert not terminated
            if blocked:  # into a wall: nothing, and the agent stays
                assert reward == 0.0 and env.cell[0] == before
            else:  # a free move, then back
                assert reward == 0.025 and env.cell[0] == dest
                park_enemies(env)
                back = {1: 2, 2: 1, 3: 4, 4: 3}[action]
                assert env.step(back)[1] == 0.025 and env.cell[0] == before
            checked += 1
        park_enemies(env)
        assert env.step(0)[1] == 0.0 and env.cell[0] == before  # action 0: none
    assert checked >= 15


def test_rewards_follow_the_rules_in_random_play():
    """Every reward of random play equals the rule applied to the ground truth."""
    counts = {-1.0: 0, 0.0: 0, 0.025: 0, 1.0: 0}
    for seed in range(30):
        env, _, infos, rewards = rollout(GAME, seed, 100, maze_size=4)
        for prev, info, reward in zip(infos[:-1], infos[1:], rewards):
            agent = info["gt_cell"][0]
            # a hit: the agent shares a cell with an enemy before or after the enemies' move
            hit = any((i["gt_cell"][1:] == agent).all(-1).any() for i in (prev, info))
            goal = (info["goal_cells"] == agent).all(-1).any()
            moved = (agent != prev["gt_cell"][0]).any()
            assert reward == (-1.0 if hit else 1.0 if goal else 0.025 if moved else 0.0)
            counts[reward] += 1
    assert min(counts.values()) > 0, counts


# ------------------------------------------------------------------ motion, visibility
@pytest.mark.parametrize("env_id", [GAME, REASONING])
def test_walkers_follow_the_corridors(env_id):
    for seed in range(4):
        env, _, infos, _ = rollout(env_id, seed, 150, max_steps=150)
        R = env.maze_size
        cells = np.stack([i["gt_cell"] for i in infos])  # [T, J, 2]
        assert ((cells >= 0) & (cells < R)).all()
        for j in env.walkers:
            track = [tuple(c) for c in cells[:, j]]
            for t in range(1, len(track)):
                assert passage_open(env.tiles, track[t - 1], track[t])  # an adjacent open cell
                if t >= 2 and track[t] == track[t - 2]:  # turned back: only out of a dead end
                    assert len(open_neighbours(env.tiles, track[t - 1])) == 1
        positions = np.stack([i["gt_position"] for i in infos])
        assert np.allclose(positions, env.cell_position[cells[..., 0] * R + cells[..., 1]])


def test_visibility_durations_in_range():
    phases = {True: [], False: []}
    for seed in range(12):
        _, _, infos, _ = rollout(REASONING, seed, 400, max_steps=400)
        visible = np.stack([i["gt_visible"] for i in infos])  # [T, J]
        for j in range(visible.shape[1]):
            flips = np.flatnonzero(np.diff(visible[:, j].astype(int))) + 1
            for a, b in zip(flips[:-1], flips[1:]):  # complete phases only
                phases[bool(visible[a, j])].append(b - a)
    vis, invis = np.array(phases[True]), np.array(phases[False])
    assert len(vis) > 100 and len(invis) > 100
    assert vis.min() >= 15 and vis.max() <= 30 and invis.min() >= 25 and invis.max() <= 40
    assert vis.min() <= 16 and vis.max() >= 29 and invis.min() <= 26 and invis.max() >= 39
    # the agent never disappears; its enemies do
    _, _, infos, _ = rollout(GAME, 0, 100)
    visible = np.stack([i["gt_visible"] for i in infos])
    assert visible[:, 0].all() and not visible[:, 1:].all()


def test_ground_truth_moves_while_invisible_and_is_not_drawn():
    env, frames, infos, _ = rollout(REASONING, 3, 200, max_steps=200)
    hidden_moves = 0
    for t in range(1, len(infos)):
        for j in np.flatnonzero(~infos[t]["gt_visible"]):
            hidden_moves += not np.array_equal(infos[t]["gt_cell"][j], infos[t - 1]["gt_cell"][j])
            r0, c0 = env._cell_corner[np.dot(infos[t]["gt_cell"][j], [env.maze_size, 1])]
            block = frames[t][r0 : r0 + env.cell_px, c0 : c0 + env.cell_px]
            others = [k for k in np.flatnonzero(infos[t]["gt_visible"])
                      if np.array_equal(infos[t]["gt_cell"][k], infos[t]["gt_cell"][j])]
            if not others:  # only background (floor or goal) where a hidden object stands
                colours = {tuple(p) for p in block.reshape(-1, 3)}
                assert colours <= {(0, 0, 0), tuple(PALETTE[0])}
    assert hidden_moves > 50


# ---------------------------------------------------------------------------- reasoning
def test_reasoning_label_is_the_value_on_goal_cells():
    labels = []
    for seed in range(6):
        env, _, infos, _ = rollout(REASONING, seed, 100)
        assert env.num_classes == 13 and env.num_objects == 4
        for info in infos:
            goals = {tuple(g) for g in info["goal_cells"]}
            assert len(goals) == 6
            # the cell of each object from its position alone (nearest cell centre)
            d = np.linalg.norm(info["gt_position"][:, None] - env.cell_position[None], axis=-1)
            cells = [divmod(int(k), env.maze_size) for k in d.argmin(1)]
            on_goal = [c for cell, c in zip(cells, info["gt_color"]) if cell in goals]
            expected = sum(VALUE_OF_COLOR[int(c)] for c in on_goal)
            assert info["label"].dtype == np.int64 and info["label"] == expected
            labels.append(expected)
    labels = np.array(labels)
    assert labels.max() < 13 and (labels > 0).mean() > 0.2 and len(np.unique(labels)) >= 5


# ------------------------------------------------------------------------------ torchrl
def test_torchrl_env_specs():
    from torchrl.envs.utils import check_env_specs

    from torchrl_swb.envs import make_torchrl_env

    env = make_torchrl_env(GAME, max_steps=20)
    check_env_specs(env, seed=0)
    td = env.rollout(5)
    assert td["next", "gt_position"].shape == (5, 3, 2)
    assert td["pixels"].shape == (5, 64, 64, 3)
    check_env_specs(make_torchrl_env(REASONING, max_steps=10, segments=True), seed=1)
