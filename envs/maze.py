"""2D Maze Game and its supervised-reasoning variant (seed appendix C "2D Maze Game", §6.3).

A new random maze every episode; objects walk its corridors one cell per step and enemies
disappear for long stretches. In the game (``variant="game"``) a blue square agent must reach a red
goal region and avoid two enemies. In the reasoning variant (``variant="reasoning"``) there is no
agent: four objects carry a value given by their colour, several cells are goals, and the label of
a step is the total value of the objects standing on goal cells, visible or not (§6.3).

Every choice the paper leaves open, so that the world is reproduced exactly from a seed:

Maze
    ``maze_size`` x ``maze_size`` cells (default 6; :data:`MAZE_SIZE`), a perfect maze (a spanning
    tree: exactly one path between two cells) carved by the randomised depth-first search
    (recursive backtracker) of :func:`generate_maze`, which starts at a uniform cell and picks a
    uniform unvisited neighbour at each step. It is stored as an open-tile grid ``tiles`` bool
    [2R+1, 2R+1] (R = maze_size): cell (r, c) is tile (2r+1, 2c+1); the tile between two adjacent
    cells is open when a passage joins them; tiles with two even indices are always wall.
Pixels (image side S)
    Walls ``w = max(1, S // (5R + 2))`` px thick, corridors (cells) ``c = (S - (R+1) w) // R`` px
    wide: at S = 64, R = 6 walls of 2 px and cells of 8 px, a maze of 62 px centred in the image
    (top-left margin ``(S - span) // 2``), the margin (1 px at 64) drawn as wall (:func:`geometry`).
    Floor black, walls grey :data:`WALL_COLOR`. The image side must leave cells of at least 4 px
    (S >= 31 for R = 6). Walls and goal regions are the static
    background of an episode (drawn once at reset, copied each step); only objects move.
Objects
    Sprites of side ``c - 2 max(1, c // 8)`` (6 px at 64) centred in their cell, drawn in slot
    order (a later slot covers an earlier one). Colours index :data:`PALETTE` (the order of the
    Branching Sprites palette). Game: slot 0 is the agent, a blue square, always visible; slots 1
    and 2 are enemies, diamonds, each of a colour uniform among green, yellow, magenta, cyan
    (:data:`ENEMY_COLORS`). Reasoning: four objects, shape uniform among circle, triangle, diamond,
    colour uniform among green, yellow, cyan of value 1, 2, 3 (:data:`VALUES`).
Goal and spawn positions
    Game: the agent starts in a uniform cell; the goal (one cell filled red, :data:`GOAL_COLOR`) is
    uniform among cells at maze distance >= R from the agent; the enemies start in distinct cells
    other than the goal, uniform among those at maze distance >= 4 from the agent (in a maze too
    small for that, the largest threshold that leaves enough cells). Reasoning: 6 distinct goal
    cells (:data:`VARIANTS`) and the objects' distinct start cells, both uniform over all cells.
Motion
    Actions ``Discrete(5)``: 0 none, 1 up, 2 down, 3 left, 4 right (:data:`MOVES`); a move into a
    wall leaves the agent where it is. Every enemy / reasoning object moves every step, also while
    invisible, to a uniform open neighbour cell other than the one it came from (it turns back only
    in a dead end; at t = 0 any neighbour): a non-backtracking random walk through the corridors,
    multi-modal at every junction. The reasoning variant takes ``Discrete(1)`` (no-op).
Visibility
    Enemies and reasoning objects start visible, then alternate visible / invisible phases drawn
    uniformly (both ends inclusive): visible Uniform{15..30}, invisible Uniform{25..40} (the
    paper's "disappear for 25 to 40 time-steps"). The agent is always visible.
Step order and rewards (game)
    The agent moves, then the enemies move (slot order), then the visibility clocks tick. The agent
    hits an enemy when it shares a cell with it before or after the enemies' move (walking into an
    enemy, swapping places and being walked into all count; visible and invisible enemies hit
    alike). Reward: -1 on a hit; else +1 when the agent stands on the goal; else +0.025 when the
    agent moved (a blocked move or action 0 gives 0). ``terminated`` when the goal is reached (also
    on a hit into the goal) or, with ``hit_terminates=True``, on a hit; by default
    (``hit_terminates=False``) a hit only costs -1, so that episodes outlast hidden phases.
Label (reasoning)
    ``info["label"]`` int64: sum of :data:`VALUES` of the objects whose cell is a goal cell, a class
    index in ``[0, num_classes)`` with ``num_classes = 4 * 3 + 1 = 13``; reward 0, never terminated.
Episode
    ``max_steps`` steps (default 100), then ``truncated=True``.

Ground truth (``info``, fixed shapes, valid also while an object is invisible), J = 3 (agent +
2 enemies; the goal is background, not an object) or 4 (reasoning): ``gt_position`` float32 [J, 2]
(cell centre, x right, y down in [-1, 1]), ``gt_visible`` bool [J], ``gt_present`` bool [J] (all
True), ``gt_id`` int64 [J] (j + 1), ``gt_color`` int64 [J] (index into :data:`PALETTE`);
``gt_segments`` uint8 [J, S, S, 3] (each object alone on black) with ``segments=True``; also
``gt_cell`` int64 [J, 2] (row, column) and ``goal_cells`` int64 [G, 2].

Example:
    >>> import gymnasium as gym
    >>> import torchrl_swb
    >>> env = gym.make("swb/Maze-v0", max_steps=20)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["gt_position"].shape, int(env.action_space.n)
    ((64, 64, 3), (3, 2), 5)
    >>> env.step(0)[1]  # action 0 (none): no move, no reward
    0.0
    >>> env = gym.make("swb/MazeReasoning-v0")
    >>> obs, info = env.reset(seed=0)
    >>> 0 <= int(info["label"]) < env.unwrapped.num_classes == 13
    True
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ._common import (
    RENDER_MODES,
    Simulation,
    VisibilityTimer,
    check_choice,
    check_image_size,
    check_int,
    check_range,
    ground_truth,
    paste,
    shape_mask,
)

MAZE_SIZE = 6
MIN_CELL_PX = 4
ENEMY_MIN_DISTANCE = 4
PALETTE = np.array(
    [
        [230, 40, 40],  # 0 red
        [40, 200, 60],  # 1 green
        [50, 90, 240],  # 2 blue
        [240, 220, 40],  # 3 yellow
        [220, 50, 220],  # 4 magenta
        [40, 220, 220],  # 5 cyan
    ],
    dtype=np.uint8,
)
WALL_COLOR = np.array([128, 128, 128], dtype=np.uint8)
GOAL_COLOR = PALETTE[0]
AGENT_COLOR = 2
ENEMY_COLORS = np.array([1, 3, 4, 5])
#: reasoning: palette index -> value (0 for colours no object takes)
VALUES = np.array([0, 1, 0, 2, 0, 3])
VALUE_COLORS = np.flatnonzero(VALUES)
OBJECT_SHAPES = ("circle", "triangle", "diamond")
#: action -> (d_row, d_col): none, up, down, left, right
MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])
#: variant -> (J, agent in slot 0, number of goal cells, visible range, invisible range)
VARIANTS = {
    "game": (3, True, 1, (15, 30), (25, 40)),
    "reasoning": (4, False, 6, (15, 30), (25, 40)),
}
REWARD_GOAL, REWARD_HIT, REWARD_MOVE = 1.0, -1.0, 0.025


def geometry(image_size: int, maze_size: int) -> tuple[int, int]:
    """Wall thickness and cell width in pixels, ``(w, c)``, of a maze of R cells in S pixels."""
    S, R = image_size, maze_size
    w = max(1, S // (5 * R + 2))  # walls about a quarter of a cell
    return w, (S - (R + 1) * w) // R


def generate_maze(rng: np.random.Generator, size: int) -> np.ndarray:
    """A perfect maze of ``size x size`` cells by randomised depth-first search (backtracker).

    Returns the open-tile grid bool [2 size + 1, 2 size + 1]; cell (r, c) is tile (2r+1, 2c+1).
    """
    tiles = np.zeros((2 * size + 1, 2 * size + 1), dtype=bool)
    visited = np.zeros((size, size), dtype=bool)
    start = divmod(int(rng.integers(size * size)), size)
    stack = [start]
    visited[start] = True
    tiles[2 * start[0] + 1, 2 * start[1] + 1] = True
    while stack:
        r, c = stack[-1]
        free = [
            (dr, dc)
            for dr, dc in MOVES[1:]
            if 0 <= r + dr < size and 0 <= c + dc < size and not visited[r + dr, c + dc]
        ]
        if not free:
            stack.pop()
            continue
        dr, dc = free[int(rng.integers(len(free)))]
        nr, nc = int(r + dr), int(c + dc)
        tiles[2 * r + 1 + dr, 2 * c + 1 + dc] = True  # the passage
        tiles[2 * nr + 1, 2 * nc + 1] = True
        visited[nr, nc] = True
        stack.append((nr, nc))
    return tiles


def move_table(tiles: np.ndarray) -> np.ndarray:
    """Destination cell [R R, 5] of each action (:data:`MOVES`) from each flat cell r R + c.

    A move through a wall or out of the maze stays in place.
    """
    R = (tiles.shape[0] - 1) // 2
    r, c = np.divmod(np.arange(R * R), R)
    table = np.empty((R * R, len(MOVES)), dtype=np.int64)
    for a, (dr, dc) in enumerate(MOVES):
        open_ = tiles[2 * r + 1 + dr, 2 * c + 1 + dc]  # the passage (the cell itself for a = 0)
        table[:, a] = np.where(open_, (r + dr) * R + (c + dc), r * R + c)
    return table


def maze_distances(table: np.ndarray, source: int) -> np.ndarray:
    """Maze (BFS) distance [R R] from flat cell ``source`` to every cell, given :func:`move_table`."""
    dist = np.full(len(table), -1, dtype=np.int64)
    dist[source], frontier = 0, [source]
    while frontier:
        nxt = []
        for k in frontier:
            for n in table[k, 1:]:
                if dist[n] < 0:
                    dist[n] = dist[k] + 1
                    nxt.append(int(n))
        frontier = nxt
    return dist


class MazeEnv(gym.Env):
    """2D Maze Game and its reasoning variant; see the module docstring (seed appendix C, §6.3).

    Args:
        variant: ``"game"`` or ``"reasoning"``.

    Keyword Args:
        max_steps: episode length T (default 100).
        image_size: side S of the square RGB observation (default 64; cells of >= 4 px).
        maze_size: cells per side R of the maze (default 6, in [3, 16]).
        segments: add ``gt_segments`` [J, S, S, 3] to ``info``.
        hit_terminates: game only: end the episode when the agent hits an enemy.
        visible_range, invisible_range: override the phase durations (inclusive, in steps).
        render_mode: ``None`` or ``"rgb_array"``.

    Raises:
        ValueError: for an unknown ``variant`` or ``render_mode``, a bad ``max_steps`` /
            ``maze_size`` / range, an ``image_size`` too small for the maze, or an action outside
            the action space. ``TypeError`` for a non-int size.

    Attributes (state of the current episode, settable in tests):
        num_objects: J (3 game, 4 reasoning). num_classes: label classes (13; ``None`` in the game).
        tiles: open-tile grid bool [2R+1, 2R+1]. moves: :func:`move_table` of the maze.
        cell: flat cell ``r R + c`` of each object, int64 [J]; prev_cell: the cell it came from.
        goals: flat goal cells int64 [G]. cell_position: centre (x, y) of every cell [R R, 2].
        timer: the :class:`VisibilityTimer` of the objects (the agent's slot stays visible).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        variant: str = "game",
        *,
        max_steps: int = 100,
        image_size: int = 64,
        maze_size: int = MAZE_SIZE,
        segments: bool = False,
        hit_terminates: bool = False,
        visible_range=None,
        invisible_range=None,
        render_mode: str | None = None,
    ):
        check_choice("variant", variant, VARIANTS)
        check_choice("render_mode", render_mode, RENDER_MODES)
        self.variant = variant
        self.max_steps = check_int("max_steps", max_steps, 1)
        self.image_size = S = check_image_size(image_size)
        self.maze_size = R = check_int("maze_size", maze_size, 3, 16)
        self.segments = bool(segments)
        self.hit_terminates = bool(hit_terminates)
        self.render_mode = render_mode
        self.num_objects, self.has_agent, self.num_goals, vis, invis = VARIANTS[variant]
        self.visible_range = check_range("visible_range", vis if visible_range is None else visible_range)
        self.invisible_range = check_range(
            "invisible_range", invis if invisible_range is None else invisible_range
        )
        self.num_classes = self.num_objects * int(VALUES.max()) + 1 if variant == "reasoning" else None
        self._init_geometry(S, R)
        self.observation_space = spaces.Box(0, 255, (S, S, 3), dtype=np.uint8)
        self.action_space = spaces.Discrete(len(MOVES) if self.has_agent else 1)

    def _init_geometry(self, S: int, R: int) -> None:
        w, cell = geometry(S, R)
        if cell < MIN_CELL_PX:
            least = min(s for s in range(16, 513) if geometry(s, R)[1] >= MIN_CELL_PX)
            raise ValueError(
                f"image_size must be >= {least} for maze_size={R} (cells of >= {MIN_CELL_PX} px), got {S}"
            )
        self.wall_px, self.cell_px = w, cell
        span = R * cell + (R + 1) * w
        self._offset = (S - span) // 2
        self._tile_px = np.where(np.arange(2 * R + 1) % 2 == 1, cell, w)  # pixels of each tile row
        corner = self._offset + w + np.arange(R) * (cell + w)  # first pixel of each cell row / column
        self._cell_corner = np.stack(np.meshgrid(corner, corner, indexing="ij"), -1).reshape(R * R, 2)
        centre_px = corner + (cell - 1) / 2.0
        centre = (centre_px + 0.5) / S * 2.0 - 1.0
        cy, cx = np.meshgrid(centre, centre, indexing="ij")
        self.cell_position = np.stack([cx, cy], -1).reshape(R * R, 2)  # [R R, 2] (x, y)
        side = cell - 2 * max(1, cell // 8)
        self._masks = {s: shape_mask(s, side) for s in ("square",) + OBJECT_SHAPES}

    # ------------------------------------------------------------------ state
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng, J, R = self.np_random, self.num_objects, self.maze_size
        self.t = 0
        self.tiles = generate_maze(rng, R)
        self.moves = move_table(self.tiles)
        self._neighbors = [np.unique(row[1:][row[1:] != k]) for k, row in enumerate(self.moves)]
        self.cell = np.zeros(J, dtype=np.int64)  # flat cell r R + c of each object
        if self.has_agent:
            self._place_game(rng)
            self.shape = np.array(["square"] + ["diamond"] * (J - 1))
            self.color = np.concatenate([[AGENT_COLOR], rng.choice(ENEMY_COLORS, size=J - 1)])
        else:
            self.goals = np.sort(rng.choice(R * R, size=self.num_goals, replace=False))
            self.cell[:] = rng.choice(R * R, size=J, replace=False)
            self.shape = np.array(OBJECT_SHAPES)[rng.integers(0, len(OBJECT_SHAPES), size=J)]
            self.color = rng.choice(VALUE_COLORS, size=J)
        self.prev_cell = np.full(J, -1, dtype=np.int64)
        self.walkers = np.arange(1 if self.has_agent else 0, J)  # the randomly moving objects
        self._walker_mask = np.arange(J) >= (1 if self.has_agent else 0)
        self.timer = VisibilityTimer(rng, J, self.visible_range, self.invisible_range)
        self.timer.visible[:] = True  # the agent: always; the walkers: restarted below
        self.timer.start(self.walkers)
        self._background = self._draw_background()
        return self._observe(), self._info()

    def _place_game(self, rng: np.random.Generator) -> None:
        R, n_enemies = self.maze_size, self.num_objects - 1
        agent = int(rng.integers(R * R))
        dist = maze_distances(self.moves, agent)
        goal = rng.choice(np.flatnonzero(dist >= min(R, dist.max())))
        self.goals = np.array([goal])
        candidates = np.flatnonzero((dist > 0) & (np.arange(R * R) != goal))
        threshold = min(ENEMY_MIN_DISTANCE, np.sort(dist[candidates])[::-1][n_enemies - 1])
        eligible = candidates[dist[candidates] >= threshold]
        self.cell[0] = agent
        self.cell[1:] = rng.choice(eligible, size=n_enemies, replace=False)

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {self.action_space.n - 1}], got {action!r}")
        reward, terminated, truncated = self._advance(int(action))
        return self._observe(), reward, terminated, truncated, self._info()

    def simulation(self, seed: int | None = None) -> Simulation:
        """A copy of the current world that steps without drawing (:class:`~torchrl_swb.envs._common.Simulation`):
        a planner's true simulator. Its enemies and visibility clocks draw from ``seed``."""
        return Simulation(self, ("tiles", "moves", "_neighbors", "goals", "cell_position", "_masks", "_background",
                                 "_cell_corner", "_tile_px", "walkers", "_walker_mask", "color", "shape"), seed)

    def _advance(self, action: int) -> tuple[float, bool, bool]:
        """The world's step (module docstring, "Step order and rewards"), without the observation."""
        rng = self.np_random
        self.t += 1
        moved = hit = False
        if self.has_agent:
            before = self.cell[0]
            self.cell[0] = self.moves[before, int(action)]
            moved = bool(self.cell[0] != before)
            hit = bool((self.cell[self.walkers] == self.cell[0]).any())  # walked into / swapped
        for j in self.walkers:
            choices = self._neighbors[self.cell[j]]
            if len(choices) > 1:
                choices = choices[choices != self.prev_cell[j]]
            self.prev_cell[j] = self.cell[j]
            self.cell[j] = choices[rng.integers(len(choices))]
        self.timer.tick(self._walker_mask)
        reward, terminated = 0.0, False
        if self.has_agent:
            hit = hit or bool((self.cell[self.walkers] == self.cell[0]).any())  # walked onto
            goal = bool(self.cell[0] in self.goals)
            reward = REWARD_HIT if hit else REWARD_GOAL if goal else REWARD_MOVE if moved else 0.0
            terminated = goal or (hit and self.hit_terminates)
        truncated = self.t >= self.max_steps
        return reward, terminated, truncated

    def label(self) -> int:
        """Reasoning label: total :data:`VALUES` of the objects on goal cells (§6.3)."""
        on_goal = np.isin(self.cell, self.goals)
        return int(VALUES[self.color[on_goal]].sum())

    # -------------------------------------------------------------- rendering
    def _draw_background(self) -> np.ndarray:
        S, o, cell = self.image_size, self._offset, self.cell_px
        open_px = np.repeat(np.repeat(self.tiles, self._tile_px, 0), self._tile_px, 1)  # [span, span]
        span = open_px.shape[0]
        bg = np.empty((S, S, 3), dtype=np.uint8)
        bg[:] = WALL_COLOR
        bg[o : o + span, o : o + span][open_px] = 0
        for r0, c0 in self._cell_corner[self.goals]:
            bg[r0 : r0 + cell, c0 : c0 + cell] = GOAL_COLOR
        return bg

    def _paste(self, canvas: np.ndarray, j: int) -> None:
        mask = self._masks[self.shape[j]]
        paste(canvas, mask, PALETTE[self.color[j]], self.cell_position[self.cell[j]], self.image_size)

    def _observe(self) -> np.ndarray:
        canvas = self._background.copy()
        for j in np.flatnonzero(self.timer.visible):
            self._paste(canvas, j)
        self._last_obs = canvas
        return canvas

    def _render_segments(self) -> np.ndarray:
        S, J = self.image_size, self.num_objects
        seg = np.zeros((J, S, S, 3), dtype=np.uint8)
        for j in range(J):
            self._paste(seg[j], j)
        return seg

    def _info(self) -> dict:
        J, R = self.num_objects, self.maze_size
        info = ground_truth(
            self.cell_position[self.cell],
            self.timer.visible,
            np.ones(J, dtype=bool),
            np.arange(1, J + 1),
            self.color,
            self._render_segments() if self.segments else None,
        )
        info["gt_cell"] = np.stack(np.divmod(self.cell, R), -1).astype(np.int64)
        info["goal_cells"] = np.stack(np.divmod(self.goals, R), -1).astype(np.int64)
        if not self.has_agent:
            info["label"] = np.int64(self.label())
        return info

    def extra_info_spec(self) -> dict:
        """``info`` keys beyond the standard ``gt_*`` ones: name -> (shape, numpy dtype)."""
        spec = {"gt_cell": ((self.num_objects, 2), np.int64), "goal_cells": ((self.num_goals, 2), np.int64)}
        if not self.has_agent:
            spec["label"] = ((), np.int64)
        return spec

    def render(self):
        if self.render_mode == "rgb_array":
            return self._last_obs.copy()
        return None
