"""Pieces every environment of the package shares: argument checks, sprite rasterisation,
the ground-truth dictionary and visibility timers.

Coordinates: image coordinates in [-1, 1], x to the right, y down; pixel column
``c = (x + 1) / 2 * S - 0.5`` for an image of side S.
"""
from __future__ import annotations

import numpy as np

SHAPES = ("square", "circle", "triangle", "diamond")


def check_int(name: str, value, low: int, high: int | None = None) -> int:
    """Return ``value`` as an int, or raise ``ValueError`` naming ``name`` and the expected range."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    value = int(value)
    if value < low or (high is not None and value > high):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be {rng}, got {value}")
    return value


def check_choice(name: str, value, choices) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        shown = sorted(choices) if all(isinstance(c, str) for c in choices) else list(choices)
        raise ValueError(f"{name} must be one of {shown}, got {value!r}")


RENDER_MODES = (None, "rgb_array")


def check_image_size(image_size) -> int:
    """Image side S: an int in [16, 512]."""
    return check_int("image_size", image_size, 16, 512)


def check_range(name: str, bounds) -> tuple[int, int]:
    """A duration range ``(low, high)`` of positive ints with low <= high (both inclusive)."""
    try:
        low, high = (int(b) for b in bounds)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high) of ints, got {bounds!r}") from None
    if not 1 <= low <= high:
        raise ValueError(f"{name} must satisfy 1 <= low <= high, got {bounds!r}")
    return low, high


def shape_mask(shape: str, side: int) -> np.ndarray:
    """Boolean mask ``[side, side]`` of a sprite shape (one of :data:`SHAPES`)."""
    c = (np.arange(side) + 0.5) / side * 2.0 - 1.0  # cell centres in [-1, 1]
    x, y = np.meshgrid(c, c)  # [side, side] each, x along columns, y along rows (down)
    if shape == "square":
        return np.ones((side, side), dtype=bool)
    if shape == "circle":
        return x**2 + y**2 <= 1.0
    if shape == "triangle":  # apex up, base at the bottom
        return (y >= -1.0) & (np.abs(x) <= (y + 1.0) / 2.0)
    if shape == "diamond":
        return np.abs(x) + np.abs(y) <= 1.0
    raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")


def outline(mask: np.ndarray, width: int = 1) -> np.ndarray:
    """Border pixels of ``mask`` (mask minus its erosion by ``width``): a hollow sprite."""
    inner = mask.copy()
    for _ in range(width):
        padded = np.pad(inner, 1, constant_values=False)
        inner = (
            padded[1:-1, 1:-1] & padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
        )
    return mask & ~inner


def to_pixel(position: np.ndarray, size: int) -> np.ndarray:
    """Continuous pixel coordinates (column, row) of positions ``[..., 2]`` in [-1, 1]."""
    return (np.asarray(position, dtype=np.float64) + 1.0) / 2.0 * size - 0.5


def paste(canvas: np.ndarray, mask: np.ndarray, color, position, size: int) -> None:
    """Draw ``mask`` in ``color`` on ``canvas [S, S, 3]`` centred at ``position`` (x, y in [-1, 1]).

    The sprite is placed on the integer pixel grid and clipped at the borders, in place.
    """
    side = mask.shape[0]
    col, row = to_pixel(position, size)
    c0 = int(np.floor(col - (side - 1) / 2.0 + 0.5))  # top-left pixel, rounded
    r0 = int(np.floor(row - (side - 1) / 2.0 + 0.5))
    rs, cs = max(r0, 0), max(c0, 0)
    re, ce = min(r0 + side, size), min(c0 + side, size)
    if rs >= re or cs >= ce:
        return
    sub = mask[rs - r0 : re - r0, cs - c0 : ce - c0]
    canvas[rs:re, cs:ce][sub] = color


class VisibilityTimer:
    """Alternating visible / invisible phases per object, durations drawn uniformly (inclusive).

    Args:
        rng: the env's generator.
        num_objects: J.
        visible_range: (low, high) of a visible phase, in steps.
        invisible_range: (low, high) of an invisible phase, in steps.

    ``visible`` is the phase at the current step; :meth:`start` begins an object visible with a
    full visible phase, :meth:`tick` advances one step (present objects only).
    """

    def __init__(self, rng: np.random.Generator, num_objects: int, visible_range, invisible_range):
        self.rng = rng
        self.visible_range = visible_range
        self.invisible_range = invisible_range
        self.visible = np.zeros(num_objects, dtype=bool)
        self.remaining = np.zeros(num_objects, dtype=np.int64)

    def _draw(self, visible: np.ndarray) -> np.ndarray:
        lo = np.where(visible, self.visible_range[0], self.invisible_range[0])
        hi = np.where(visible, self.visible_range[1], self.invisible_range[1])
        return self.rng.integers(lo, hi + 1)

    def start(self, index: np.ndarray) -> None:
        self.visible[index] = True
        self.remaining[index] = self._draw(np.ones(len(index), dtype=bool))

    def tick(self, active: np.ndarray) -> None:
        self.remaining[active] -= 1
        flip = active & (self.remaining <= 0)
        if flip.any():
            self.visible[flip] = ~self.visible[flip]
            self.remaining[flip] = self._draw(self.visible[flip])


def ground_truth(
    position: np.ndarray,
    visible: np.ndarray,
    present: np.ndarray,
    ids: np.ndarray,
    color: np.ndarray,
    segments: np.ndarray | None = None,
) -> dict:
    """The ``info`` ground truth with fixed shapes and dtypes for J objects.

    ``gt_position`` float32 [J, 2] (x, y in [-1, 1]), ``gt_visible`` bool [J], ``gt_present``
    bool [J], ``gt_id`` int64 [J] (0 for an absent object), ``gt_color`` int64 [J] (palette index,
    -1 for an absent object) and, when given, ``gt_segments`` uint8 [J, S, S, 3].
    """
    present = np.asarray(present, dtype=bool)
    info = {
        "gt_position": np.where(present[:, None], position, 0.0).astype(np.float32),
        "gt_visible": np.asarray(visible, dtype=bool) & present,
        "gt_present": present.copy(),
        "gt_id": np.where(present, ids, 0).astype(np.int64),
        "gt_color": np.where(present, color, -1).astype(np.int64),
    }
    if segments is not None:
        info["gt_segments"] = segments
    return info


class Simulation:
    """A copy of an env's world state that steps without drawing: the true simulator of a planner.

    Made by an env's ``simulation(seed)``; :meth:`step` advances the copy by one action with the
    env's own rule and returns ``(reward, terminated, truncated)``. The copy draws its randomness
    from its own generator (seeded by ``seed``), so a future simulated in it is a sample of what may
    happen, not a look at what the real env will draw. Nothing of the env is changed; no frame is
    rendered (the planner needs only the rewards).
    """

    def __init__(self, env, shared: tuple[str, ...], seed: int | None):
        import copy

        core = env.unwrapped
        world = object.__new__(type(core))
        state = {}
        for key, value in core.__dict__.items():
            if key in shared or key == "_np_random":
                state[key] = value  # read-only during a simulation (geometry, the renderer, the MuJoCo model)
            else:
                state[key] = copy.deepcopy(value)
        world.__dict__.update(state)
        world._np_random = np.random.default_rng(seed)
        if getattr(world, "timer", None) is not None:
            world.timer.rng = world._np_random
        self._world = world
        self.num_actions = int(core.action_space.n)

    def step(self, action: int) -> tuple[float, bool, bool]:
        """Advance the copy by ``action``: ``(reward, terminated, truncated)``."""
        if isinstance(action, bool) or not 0 <= int(action) < self.num_actions:
            raise ValueError(f"action must be an int in [0, {self.num_actions - 1}], got {action!r}")
        return self._world._advance(int(action))
