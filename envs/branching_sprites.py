"""2D Branching Sprites and the Branching Sprites Game (seed appendix C, Fig. "2D Branching Sprites
Environment Scheme").

Sprites move along a path graph that splits recursively; at each split a sprite takes either branch
with probability 0.5, so the position of a sprite that is hidden for a while is multi-modal. Each
sprite has a pair of colours and switches between them every 5 steps, also while hidden. Sprites
disappear for long stretches and reappear where their path has taken them.

Every choice the paper leaves open, so that the world is reproduced exactly from a seed:

Geometry (image coordinates in [-1, 1], x right, y down)
    A binary tree lying on its side. The trunk starts at the left border at y = 0. Splits at
    x = -0.5, 0 and 0.5 (:data:`SPLIT_X`) displace the lane by +-0.5, +-0.25 and +-0.125
    (:data:`LANE_OFFSETS`, + means down), so after the third split there are 8 leaf lanes at
    y = +-0.125, +-0.375, +-0.625, +-0.875. After a split the lane moves diagonally to its new
    height over the next 0.25 of x (:data:`RAMP`), then runs horizontally to the next split.
    A sprite that reaches the right border (x >= 1) re-enters the trunk at the left border
    (x -= 2): the paths form a loop and the sprite takes fresh branches on its next pass.
Motion
    Constant horizontal speed 0.04 per step (:data:`SPEED`): one pass takes 50 steps, a split
    comes every 12.5 steps, so a sprite hidden for 15-40 steps takes 1-4 unseen branches.
    The branch at a split is drawn when the sprite crosses it.
Sprites
    Side ``round(7 * S / 64)`` pixels (7 px at 64x64). Shape uniform among square, circle,
    triangle, diamond; colour pair uniform among (red, green), (blue, yellow), (magenta, cyan)
    (:data:`PALETTE`, :data:`COLOR_PAIRS`). Shape and pair are drawn independently per sprite, so
    two sprites share an appearance with probability 1/12. The starting colour of the pair and
    the phase of the 5-step switch clock are uniform. Sprites are drawn in slot order (a later
    slot covers an earlier one); the background is black.
Visibility
    Each sprite starts visible, then alternates visible / invisible phases with durations drawn
    uniformly (both ends inclusive): visible Uniform{15..30}; invisible Uniform{15..20} for the
    tracking variants, Uniform{25..40} for the game.
Spawning (J = the variant's maximum number of objects)
    ``nospawn2``: J = 2, both present from t = 0 at uniform positions on the graph (uniform x,
    uniform branches already taken). ``spawn2`` / ``spawn4``: J = 2 / 4; sprite 0 is present from
    t = 0 like that, each other sprite spawns at a time Uniform{1..floor(0.6 T)} (T = max_steps)
    at the start of the trunk (left border). ``game``: J = 3, all present from t = 0.
Game (``variant="game"``, ``Discrete(9)``)
    Action 0 selects nothing; action a in 1..8 selects leaf edge a - 1 (the part of the 8 leaf
    lanes with x >= 0.5, numbered top to bottom). The reward of a step is the sum, over sprites
    that are present, **invisible** and on the selected edge in the state the agent acted in, of
    :data:`REWARD_TABLE` at the sprite's current colour: green, blue, cyan +1; red, yellow,
    magenta -1. Every colour pair holds one positive and one negative colour, so the agent needs
    the colour phase as well as the position of a hidden sprite. With ``observable=True`` hidden
    sprites are drawn hollow (outline in their current colour) instead of not at all: the same
    game, fully observable. The tracking variants take ``Discrete(1)`` (no-op) and give reward 0.
Episode
    ``max_steps`` steps (default 100), then ``truncated=True``; never ``terminated``.

Ground truth (``info``, fixed shapes, valid also while a sprite is invisible): ``gt_position``
float32 [J, 2], ``gt_visible`` bool [J], ``gt_present`` bool [J], ``gt_id`` int64 [J] (j + 1 for
sprite j, 0 while absent), ``gt_color`` int64 [J] (index into :data:`PALETTE`, -1 while absent);
``gt_segments`` uint8 [J, S, S, 3] (each sprite drawn alone and solid on black) when made with
``segments=True``. The game also reports ``gt_edge`` int64 [J] (leaf edge 0..7, -1 off the leaves).

Example:
    >>> import gymnasium as gym
    >>> import torchrl_swb
    >>> env = gym.make("swb/BranchingSprites-Spawn4-v0", max_steps=50)
    >>> obs, info = env.reset(seed=3)
    >>> obs.dtype, obs.shape, info["gt_present"].tolist()
    (dtype('uint8'), (64, 64, 3), [True, False, False, False])
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ._common import (
    RENDER_MODES,
    SHAPES,
    VisibilityTimer,
    check_choice,
    check_image_size,
    check_int,
    check_range,
    ground_truth,
    outline,
    paste,
    shape_mask,
)

SPLIT_X = np.array([-0.5, 0.0, 0.5])
LANE_OFFSETS = np.array([0.5, 0.25, 0.125])
RAMP = 0.25
SPEED = 0.04
COLOR_PERIOD = 5
SPAWN_FRACTION = 0.6
NUM_EDGES = 8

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
COLOR_NAMES = ("red", "green", "blue", "yellow", "magenta", "cyan")
COLOR_PAIRS = np.array([[0, 1], [2, 3], [4, 5]])
REWARD_TABLE = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])

#: variant -> (J, sprites present at t = 0, visible range, invisible range)
VARIANTS = {
    "nospawn2": (2, 2, (15, 30), (15, 20)),
    "spawn2": (2, 1, (15, 30), (15, 20)),
    "spawn4": (4, 1, (15, 30), (15, 20)),
    "game": (3, 3, (15, 30), (25, 40)),
}


def lane_y(x: np.ndarray, signs: np.ndarray) -> np.ndarray:
    """Height of the lane at ``x [J]`` given the branch signs ``[J, 3]`` (+1 down, -1 up).

    Signs of splits not yet crossed are ignored (their ramp is 0).
    """
    ramp = np.clip((x[:, None] - SPLIT_X[None, :]) / RAMP, 0.0, 1.0)  # [J, 3]
    return (signs * LANE_OFFSETS * ramp).sum(-1)


def leaf_edge(x: np.ndarray, signs: np.ndarray) -> np.ndarray:
    """Leaf edge 0..7 (top to bottom) of sprites at ``x [J]``, -1 where x < 0.5."""
    bits = (signs > 0).astype(np.int64)  # [J, 3]
    edge = bits[:, 0] * 4 + bits[:, 1] * 2 + bits[:, 2]
    return np.where(x >= SPLIT_X[-1], edge, -1)


def reward_vector(visible, present, edge, color) -> np.ndarray:
    """The game's reward of every action in one state: ``[..., 9]`` (index = action).

    The rule of :meth:`BranchingSpritesEnv.step` (the env computes its reward with it): action 0
    pays 0; action a in 1..8 pays the sum of :data:`REWARD_TABLE` at the current colour over the
    sprites that are present, invisible and on leaf edge a - 1. Arguments are the ground truth of
    the state the agent acts in, ``[..., J]`` each: ``gt_visible``, ``gt_present``, ``gt_edge``
    (-1 off the leaves) and ``gt_color`` (-1 while absent). Batched over leading dimensions.

    Example:
        >>> reward_vector([False, True], [True, True], [2, 2], [1, 0]).tolist()
        [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    """
    visible, present = np.asarray(visible, dtype=bool), np.asarray(present, dtype=bool)
    edge, color = np.asarray(edge, dtype=np.int64), np.asarray(color, dtype=np.int64)
    pays = present & ~visible & (edge >= 0)  # [..., J]
    value = np.where(pays, REWARD_TABLE[np.clip(color, 0, None)], 0.0)  # [..., J]
    onehot = edge[..., None] == np.arange(NUM_EDGES)  # [..., J, 8]
    per_edge = (value[..., None] * onehot).sum(-2)  # [..., 8]
    return np.concatenate([np.zeros(per_edge.shape[:-1] + (1,)), per_edge], -1)


class BranchingSpritesEnv(gym.Env):
    """2D Branching Sprites (tracking variants) and its game; see the module docstring.

    Args:
        variant: ``"nospawn2"``, ``"spawn2"``, ``"spawn4"`` or ``"game"``.

    Keyword Args:
        max_steps: episode length T (default 100).
        image_size: side S of the square RGB observation (default 64).
        segments: add ``gt_segments`` [J, S, S, 3] to ``info``.
        observable: draw hidden sprites hollow (the fully observable game).
        visible_range, invisible_range: override the variant's phase durations (inclusive).
        render_mode: ``None`` or ``"rgb_array"``.

    Raises:
        ValueError: for an unknown ``variant``, a bad ``max_steps`` / ``image_size`` / range, or
            an action outside the action space.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        variant: str = "nospawn2",
        *,
        max_steps: int = 100,
        image_size: int = 64,
        segments: bool = False,
        observable: bool = False,
        visible_range=None,
        invisible_range=None,
        render_mode: str | None = None,
    ):
        check_choice("variant", variant, VARIANTS)
        check_choice("render_mode", render_mode, RENDER_MODES)
        self.variant = variant
        self.max_steps = check_int("max_steps", max_steps, 1)
        self.image_size = S = check_image_size(image_size)
        self.segments = bool(segments)
        self.observable = bool(observable)
        self.render_mode = render_mode
        J, self.num_initial, vis, invis = VARIANTS[variant]
        self.num_objects = J
        self.visible_range = check_range("visible_range", vis if visible_range is None else visible_range)
        self.invisible_range = check_range(
            "invisible_range", invis if invisible_range is None else invisible_range
        )
        self.is_game = variant == "game"

        side = max(3, int(round(7 * S / 64)))
        self._masks = [shape_mask(s, side) for s in SHAPES]
        self._outlines = [outline(m) for m in self._masks]
        self.observation_space = spaces.Box(0, 255, (S, S, 3), dtype=np.uint8)
        self.action_space = spaces.Discrete(NUM_EDGES + 1 if self.is_game else 1)

    # ------------------------------------------------------------------ state
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng, J, T = self.np_random, self.num_objects, self.max_steps
        self.t = 0
        self.x = np.full(J, -1.0)
        self.signs = rng.choice([-1.0, 1.0], size=(J, len(SPLIT_X)))
        self.shape = rng.integers(0, len(SHAPES), size=J)
        self.pair = rng.integers(0, len(COLOR_PAIRS), size=J)
        self.color_phase = rng.integers(0, 2, size=J)
        self.color_age = rng.integers(0, COLOR_PERIOD, size=J)
        spawn = rng.integers(1, max(1, int(SPAWN_FRACTION * T)) + 1, size=J)
        spawn[: self.num_initial] = 0
        self.spawn_time = spawn
        self.present = np.zeros(J, dtype=bool)
        self.timer = VisibilityTimer(rng, J, self.visible_range, self.invisible_range)
        initial = np.arange(self.num_initial)
        self.x[initial] = rng.uniform(-1.0, 1.0, size=self.num_initial)
        self._spawn(initial)
        return self._observe(), self._info()

    def _spawn(self, index: np.ndarray) -> None:
        self.present[index] = True
        self.timer.start(index)

    @property
    def position(self) -> np.ndarray:
        """Current sprite centres [J, 2] (x, y)."""
        return np.stack([self.x, lane_y(self.x, self.signs)], axis=-1)

    @property
    def color(self) -> np.ndarray:
        """Current palette index of every sprite [J]."""
        return COLOR_PAIRS[self.pair, self.color_phase]

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {self.action_space.n - 1}], got {action!r}")
        reward = self._reward(int(action))
        rng, active = self.np_random, self.present.copy()  # sprites that existed before this step
        self.t += 1
        # move along the graph; draw a branch at each split crossed
        x_new = self.x + SPEED * active
        crossed = active[:, None] & (self.x[:, None] < SPLIT_X) & (x_new[:, None] >= SPLIT_X)
        if crossed.any():
            self.signs[crossed] = rng.choice([-1.0, 1.0], size=int(crossed.sum()))
        wrapped = x_new >= 1.0
        self.x = np.where(wrapped, x_new - 2.0, x_new)
        # colour clock
        self.color_age += active
        switch = self.color_age >= COLOR_PERIOD
        self.color_phase = np.where(switch, 1 - self.color_phase, self.color_phase)
        self.color_age = np.where(switch, 0, self.color_age)
        self.timer.tick(active)
        new = np.flatnonzero(~self.present & (self.spawn_time == self.t))
        if len(new):
            self.x[new] = -1.0
            self._spawn(new)
        truncated = self.t >= self.max_steps
        return self._observe(), reward, False, truncated, self._info()

    def _reward(self, action: int) -> float:
        if not self.is_game or action == 0:
            return 0.0
        edge = np.where(self.present, leaf_edge(self.x, self.signs), -1)
        return float(reward_vector(self.timer.visible, self.present, edge, self.color)[action])

    # -------------------------------------------------------------- rendering
    def _observe(self) -> np.ndarray:
        S, position, color = self.image_size, self.position, self.color
        canvas = np.zeros((S, S, 3), dtype=np.uint8)
        for j in np.flatnonzero(self.present):  # <= 4 sprites; pixels are numpy slices
            if self.timer.visible[j]:
                paste(canvas, self._masks[self.shape[j]], PALETTE[color[j]], position[j], S)
            elif self.observable:
                paste(canvas, self._outlines[self.shape[j]], PALETTE[color[j]], position[j], S)
        self._last_obs = canvas
        return canvas

    def _render_segments(self) -> np.ndarray:
        S, J, position, color = self.image_size, self.num_objects, self.position, self.color
        seg = np.zeros((J, S, S, 3), dtype=np.uint8)
        for j in np.flatnonzero(self.present):
            paste(seg[j], self._masks[self.shape[j]], PALETTE[color[j]], position[j], S)
        return seg

    def _info(self) -> dict:
        ids = np.arange(1, self.num_objects + 1)
        info = ground_truth(
            self.position,
            self.timer.visible,
            self.present,
            ids,
            self.color,
            self._render_segments() if self.segments else None,
        )
        if self.is_game:
            info["gt_edge"] = np.where(self.present, leaf_edge(self.x, self.signs), -1).astype(np.int64)
        return info

    def extra_info_spec(self) -> dict:
        """``info`` keys beyond the standard ``gt_*`` ones: name -> (shape, numpy dtype)."""
        return {"gt_edge": ((self.num_objects,), np.int64)} if self.is_game else {}

    def render(self):
        if self.render_mode == "rgb_array":
            return self._last_obs.copy()
        return None
