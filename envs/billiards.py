"""2D Billiards with flicker and random reflectors (seed appendix "Additional Results on the
Analysis of AESMC", 2D Billiards Dataset).

Balls bounce elastically off each other and off the walls. For partial observability balls
flicker; for multi-modality two invisible vertical reflectors at 0.33 and 0.66 of the width either
let a crossing ball pass or reverse its horizontal velocity, at random. There is no agent.

Every choice the paper leaves open, so that the world is reproduced exactly from a seed:

Geometry (image coordinates in [-1, 1], x right, y down)
    The walls are the image borders; balls have radius :data:`RADIUS` = 0.12 (a disc of
    ``round(0.12 * S)`` pixels across: 8 px at 64x64), so a centre stays in
    ``[-(1 - RADIUS), 1 - RADIUS]``. Reflectors are the vertical lines at x = -0.34 and 0.32
    (fractions 0.33 and 0.66 of the width from the left border, :data:`REFLECTOR_FRACTIONS`).
Balls (``num_balls`` J in 1..3, default 3)
    Ball j has colour :data:`PALETTE` ``[j]`` (red, green, blue), so colour tells balls apart.
    Start: centres uniform, pairwise at least ``2 * RADIUS + 0.02`` apart (rejection sampling);
    velocity of uniform direction and speed Uniform[0.05, 0.1] per step (:data:`SPEED_RANGE`).
    All masses equal.
Dynamics (event-driven, exact)
    Within a step the balls move in straight lines; the earliest event (wall contact, ball-ball
    contact at distance ``2 * RADIUS``, a centre reaching a reflector line) is found in closed
    form, the balls advance to it, it is resolved, and the search repeats for the rest of the
    step. Wall: the normal velocity component flips. Ball-ball: the velocity components along
    the line of centres are exchanged (elastic, equal masses: momentum and energy conserved
    exactly, tangential components unchanged). Balls never overlap. Reflector: the ball's
    centre on the line draws Uniform[0, 1) < ``reflect_prob`` (default 0.5): reverse ``vx``
    (sent back to the side it came from), otherwise pass; reflectors never touch ``vy`` nor
    other balls, and conserve energy. ``reflectors=False`` removes them (deterministic
    billiards). At most :data:`MAX_EVENTS` events a step (a safeguard never reached in use).
Flicker
    At reset every ball is visible. After each step each ball is invisible, independently and
    independently of the past, with probability ``flicker_prob`` (default 0.2): visible with
    probability 0.8, invisible runs geometric with mean ``1 / (1 - flicker_prob)`` steps.
Rendering
    Black background; visible balls drawn as solid discs in slot order (a later ball covers an
    earlier one where discs meet at the border pixels). ``action_space`` is ``Discrete(1)``;
    the reward is always 0.
Episode
    ``max_steps`` steps (default 100), then ``truncated=True``; never ``terminated``.

Ground truth (``info``, fixed shapes, valid also while a ball is invisible): ``gt_position``
float32 [J, 2], ``gt_visible`` bool [J], ``gt_present`` bool [J] (all True), ``gt_id`` int64 [J]
(j + 1), ``gt_color`` int64 [J] (= j), ``gt_velocity`` float32 [J, 2] (per step);
``gt_segments`` uint8 [J, S, S, 3] (each ball alone and solid on black) with ``segments=True``.
The attributes ``reflector_crossings`` and ``reflector_reversals`` count reflector events since
the reset.

Example:
    >>> import gymnasium as gym
    >>> import torchrl_swb
    >>> env = gym.make("swb/Billiards-v0", num_balls=2, max_steps=20)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["gt_position"].shape, info["gt_visible"].tolist()
    ((64, 64, 3), (2, 2), [True, True])
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ._common import RENDER_MODES, check_choice, check_image_size, check_int, ground_truth, paste, shape_mask

RADIUS = 0.12
SPEED_RANGE = (0.05, 0.1)
MIN_GAP = 0.02
REFLECTOR_FRACTIONS = (0.33, 0.66)
REFLECTOR_X = np.array([-1.0 + 2.0 * f for f in REFLECTOR_FRACTIONS])
MAX_EVENTS = 64
MAX_BALLS = 3
PALETTE = np.array([[230, 40, 40], [40, 200, 60], [50, 90, 240]], dtype=np.uint8)
COLOR_NAMES = ("red", "green", "blue")


def _check_probability(name: str, value, high_open: bool = False) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a float, got {type(value).__name__} {value!r}") from None
    if not (0.0 <= value < 1.0 if high_open else 0.0 <= value <= 1.0):
        raise ValueError(f"{name} must be in [0, {'1)' if high_open else '1]'}, got {value}")
    return value


class BilliardsEnv(gym.Env):
    """2D Billiards with flicker and random reflectors; see the module docstring.

    Keyword Args:
        num_balls: J, 1 to 3 (default 3).
        max_steps: episode length T (default 100).
        image_size: side S of the square RGB observation (default 64).
        segments: add ``gt_segments`` [J, S, S, 3] to ``info``.
        reflectors: use the two random reflectors (default True).
        reflect_prob: probability that a reflector reverses a crossing ball (default 0.5).
        flicker_prob: probability that a ball is invisible at a step (default 0.2), in [0, 1).
        render_mode: ``None`` or ``"rgb_array"``.

    Raises:
        ValueError: for a bad ``num_balls`` / ``max_steps`` / ``image_size`` / probability /
            ``render_mode``, or an action outside the action space.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        num_balls: int = 3,
        max_steps: int = 100,
        image_size: int = 64,
        segments: bool = False,
        reflectors: bool = True,
        reflect_prob: float = 0.5,
        flicker_prob: float = 0.2,
        render_mode: str | None = None,
    ):
        check_choice("render_mode", render_mode, RENDER_MODES)
        self.num_objects = J = check_int("num_balls", num_balls, 1, MAX_BALLS)
        self.max_steps = check_int("max_steps", max_steps, 1)
        self.image_size = S = check_image_size(image_size)
        self.segments = bool(segments)
        self.reflectors = bool(reflectors)
        self.reflect_prob = _check_probability("reflect_prob", reflect_prob)
        self.flicker_prob = _check_probability("flicker_prob", flicker_prob, high_open=True)
        self.render_mode = render_mode
        self._mask = shape_mask("circle", max(3, int(round(RADIUS * S))))
        self._pairs = np.triu_indices(J, k=1)  # ([P], [P]) ball index pairs i < j
        self.observation_space = spaces.Box(0, 255, (S, S, 3), dtype=np.uint8)
        self.action_space = spaces.Discrete(1)

    # ------------------------------------------------------------------ state
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng, J, bound = self.np_random, self.num_objects, 1.0 - RADIUS
        self.t = 0
        pos = rng.uniform(-bound, bound, size=(J, 2))
        for _ in range(1000):  # rejection sampling, bounded
            gaps = np.linalg.norm(pos[:, None] - pos[None], axis=-1)[self._pairs]
            if (gaps >= 2 * RADIUS + MIN_GAP).all():
                break
            pos = rng.uniform(-bound, bound, size=(J, 2))
        angle = rng.uniform(0.0, 2.0 * np.pi, size=J)
        speed = rng.uniform(*SPEED_RANGE, size=J)
        self.pos = pos
        self.vel = speed[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        self.visible = np.ones(J, dtype=bool)
        self.reflector_crossings = 0
        self.reflector_reversals = 0
        return self._observe(), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 (the only action), got {action!r}")
        self._advance(1.0)
        self.visible = self.np_random.random(self.num_objects) >= self.flicker_prob
        self.t += 1
        truncated = self.t >= self.max_steps
        return self._observe(), 0.0, False, truncated, self._info()

    # --------------------------------------------------------------- dynamics
    def _event_times(self):
        """Times to the next wall [J, 2], ball-ball [P] and reflector [J, R] events (inf if none)."""
        p, v, bound = self.pos, self.vel, 1.0 - RADIUS
        with np.errstate(divide="ignore", invalid="ignore"):
            wall = np.where(v > 0, (bound - p) / v, np.where(v < 0, (-bound - p) / v, np.inf))
            wall = np.maximum(wall, 0.0)
            i, j = self._pairs
            dp, dv = p[j] - p[i], v[j] - v[i]  # [P, 2]
            b = (dp * dv).sum(-1)
            a = (dv * dv).sum(-1)
            c = (dp * dp).sum(-1) - (2 * RADIUS) ** 2
            disc = b * b - a * c
            hit = (b < 0) & (disc >= 0)
            ball = np.where(hit, np.maximum((-b - np.sqrt(np.where(hit, disc, 0.0))) / a, 0.0), np.inf)
            if self.reflectors:
                d = REFLECTOR_X[None, :] - p[:, :1]  # [J, R]
                ahead = d * v[:, :1] > 0
                refl = np.where(ahead, d / v[:, :1], np.inf)
            else:
                refl = np.full((len(p), len(REFLECTOR_X)), np.inf)
        return wall, ball, refl

    def _advance(self, dt: float) -> None:
        """Move the balls ``dt`` steps forward, resolving every event in time order."""
        remaining = dt
        for _ in range(MAX_EVENTS):
            wall, ball, refl = self._event_times()
            times = (wall.min(initial=np.inf), ball.min(initial=np.inf), refl.min(initial=np.inf))
            kind = int(np.argmin(times))
            t_event = times[kind]
            if t_event >= remaining:
                break
            self.pos = self.pos + self.vel * t_event
            remaining -= t_event
            if kind == 0:
                self._bounce_wall(*np.unravel_index(np.argmin(wall), wall.shape))
            elif kind == 1:
                k = int(np.argmin(ball))
                self._collide(self._pairs[0][k], self._pairs[1][k])
            else:
                self._reflect(*np.unravel_index(np.argmin(refl), refl.shape))
        self.pos = self.pos + self.vel * remaining
        bound = 1.0 - RADIUS
        self.pos = np.clip(self.pos, -bound, bound)  # only float round-off is clipped

    def _bounce_wall(self, j: int, axis: int) -> None:
        bound = 1.0 - RADIUS
        self.pos[j, axis] = np.sign(self.vel[j, axis]) * bound
        self.vel[j, axis] = -self.vel[j, axis]

    def _collide(self, i: int, j: int) -> None:
        n = self.pos[j] - self.pos[i]
        n = n / np.linalg.norm(n)
        exchange = ((self.vel[j] - self.vel[i]) @ n) * n  # normal components swap
        self.vel[i] = self.vel[i] + exchange
        self.vel[j] = self.vel[j] - exchange

    def _reflect(self, j: int, r: int) -> None:
        self.pos[j, 0] = REFLECTOR_X[r]
        self.reflector_crossings += 1
        if self.np_random.random() < self.reflect_prob:
            self.vel[j, 0] = -self.vel[j, 0]
            self.reflector_reversals += 1

    # -------------------------------------------------------------- rendering
    def _observe(self) -> np.ndarray:
        S = self.image_size
        canvas = np.zeros((S, S, 3), dtype=np.uint8)
        for j in np.flatnonzero(self.visible):  # <= 3 balls
            paste(canvas, self._mask, PALETTE[j], self.pos[j], S)
        self._last_obs = canvas
        return canvas

    def _render_segments(self) -> np.ndarray:
        S, J = self.image_size, self.num_objects
        seg = np.zeros((J, S, S, 3), dtype=np.uint8)
        for j in range(J):
            paste(seg[j], self._mask, PALETTE[j], self.pos[j], S)
        return seg

    def _info(self) -> dict:
        J = self.num_objects
        info = ground_truth(
            self.pos,
            self.visible,
            np.ones(J, dtype=bool),
            np.arange(1, J + 1),
            np.arange(J),
            self._render_segments() if self.segments else None,
        )
        info["gt_velocity"] = self.vel.astype(np.float32)
        return info

    def extra_info_spec(self) -> dict:
        """``info`` keys beyond the standard ``gt_*`` ones: name -> (shape, numpy dtype)."""
        return {"gt_velocity": ((self.num_objects, 2), np.float32)}

    def render(self):
        if self.render_mode == "rgb_array":
            return self._last_obs.copy()
        return None
