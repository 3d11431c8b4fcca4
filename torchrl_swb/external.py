"""Your own env: the frames of any gymnasium or TorchRL env in the world model's format.

The world model reads uint8 ``[S, S, 3]`` frames (``S = config.image_size``) under the key
``"pixels"``, and the recording, pretraining and evaluation code reads the ground truth, when
there is one, from ``info["gt_*"]``. This module turns an env nobody here wrote into that:

- :func:`model_frames`: any frame (``[..., H, W, C]`` or ``[..., C, H, W]``, uint8 or float in
  [0, 1], C = 1, 3 or 4) cropped and resized to ``[..., S, S, 3]`` uint8. Resizing uses
  ``torch.nn.functional.interpolate(mode="area")``: when shrinking, every output pixel is the
  mean of the input pixels it covers (a box filter, exact for integer factors), so a small
  object is dimmed, never dropped; when growing, it repeats pixels. A non-square frame is
  stretched to a square (crop it first to keep the aspect).
- :class:`PixelObservation` (gymnasium wrapper): the observation becomes ``{"pixels": frame}``,
  the frame taken from the observation itself, a key of a dict observation, or ``env.render()``.
- :class:`Flicker` (gymnasium wrapper): DVRL's flickering protocol, each frame blanked (zeros)
  with probability ``p``, so what moves meanwhile must be imagined. ``info["flickered"]`` says
  which.
- :class:`GroundTruthInfo` (gymnasium wrapper) and the :class:`GroundTruthReader` protocol: a
  small callable that reads the objects' true positions from the unwrapped env, written into
  ``info`` as the package's envs do (a flickered frame shows nothing: every object is invisible
  in it). :class:`MiniGridObjects` and :class:`PongObjects` are the two worked readers.
- :func:`make_pixel_gym` / :func:`make_pixel_env`: a gymnasium id (``"module:id"`` imports
  ``module`` first, e.g. ``"minigrid:MiniGrid-Dynamic-Obstacles-8x8-v0"``) or a
  ``{"_target_": "pkg.module.factory", ...}`` spec, through the wrappers above, as a gymnasium
  env or a TorchRL ``GymWrapper`` (categorical actions, ground truth in the TensorDict).
- :class:`ModelFrames`: the same conversion as a TorchRL transform, for a TorchRL env of one's own.

Everything here is picklable through ``functools.partial`` (``ParallelEnv`` factories): wrappers
and readers are named by ``{"_target_": "module.attr", **kwargs}`` specs that each worker resolves
by import (never by evaluating a string).

Example (a tiny gymnasium env of one's own, 48 x 40 frames, to 32 x 32):
    >>> import gymnasium as gym, numpy as np
    >>> from torchrl_swb.external import make_pixel_env
    >>> class Dot(gym.Env):
    ...     observation_space = gym.spaces.Box(0, 255, (48, 40, 3), np.uint8)
    ...     action_space = gym.spaces.Discrete(2)
    ...     def reset(self, seed=None, options=None):
    ...         super().reset(seed=seed); return np.zeros((48, 40, 3), np.uint8), {}
    ...     def step(self, a):
    ...         return np.full((48, 40, 3), 255 * a, np.uint8), 0.0, False, False, {}
    >>> env = make_pixel_env({"_target_": Dot}, image_size=32, max_steps=5)
    >>> td = env.rollout(3)
    >>> td["pixels"].shape, td["pixels"].dtype
    (torch.Size([3, 32, 32, 3]), torch.uint8)
    >>> env.close()
"""
from __future__ import annotations

import importlib
import numbers
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Bounded
from torchrl.envs.transforms import Transform

LAYOUTS = ("hwc", "chw")
#: the ground-truth entries a reader returns: required, then optional
READER_KEYS = ("gt_position", "gt_visible", "gt_present")
OPTIONAL_READER_KEYS = ("gt_id", "gt_color")


# ------------------------------------------------------------------------------ frames
def _check_crop(crop, H: int, W: int):
    if crop is None:
        return None
    if (not isinstance(crop, Sequence) or len(crop) != 4
            or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in crop)):
        raise ValueError(f"crop must be (top, left, height, width) ints or None, got {crop!r}")
    top, left, h, w = (int(v) for v in crop)
    if top < 0 or left < 0 or h < 1 or w < 1 or top + h > H or left + w > W:
        raise ValueError(f"crop {tuple(crop)} (top, left, height, width) does not fit a {H} x {W} frame")
    return top, left, h, w


def model_frames(frames, image_size: int, *, layout: str = "hwc", crop=None) -> torch.Tensor:
    """Frames of any size and layout as the world model's uint8 ``[..., S, S, 3]`` (S = ``image_size``).

    Args:
        frames: ``[..., H, W, C]`` (``layout="hwc"``) or ``[..., C, H, W]`` (``"chw"``), a tensor
            or an array; uint8 (0-255) or float (0-1); C = 3 (RGB), 1 (grey: repeated) or 4
            (RGBA: alpha dropped).
        image_size: S.

    Keyword Args:
        layout: ``"hwc"`` or ``"chw"``.
        crop: ``(top, left, height, width)`` in input pixels, taken before resizing, or ``None``.

    Returns:
        uint8 ``[..., S, S, 3]``: area-resized (each output pixel the mean of the input pixels it
        covers when shrinking), rounded to the nearest integer.

    Raises:
        ValueError: a bad ``layout``, ``image_size`` or ``crop``, too few dimensions, a channel
            count other than 1 / 3 / 4, or a dtype that is neither uint8 nor floating.

    Shrinking by 2 averages each 2 x 2 block:

    >>> x = torch.tensor([[0, 2, 10, 10], [4, 6, 10, 10], [0, 0, 1, 1], [0, 0, 1, 2]], dtype=torch.uint8)
    >>> model_frames(x[..., None].expand(4, 4, 3), 2)[..., 0]
    tensor([[ 3, 10],
            [ 0,  1]], dtype=torch.uint8)
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if isinstance(image_size, bool) or not isinstance(image_size, numbers.Integral) or image_size < 1:
        raise ValueError(f"image_size must be a positive int, got {image_size!r}")
    x = frames if isinstance(frames, torch.Tensor) else torch.as_tensor(np.ascontiguousarray(frames))
    if x.dim() < 3:
        raise ValueError(f"frames must have at least 3 dimensions ({'[..., H, W, C]' if layout == 'hwc' else '[..., C, H, W]'}), "
                         f"got shape {tuple(x.shape)}")
    if layout == "hwc":
        x = x.movedim(-1, -3)
    C, H, W = x.shape[-3:]
    if C not in (1, 3, 4):
        raise ValueError(f"frames must have 1, 3 or 4 channels (layout {layout!r}), got shape "
                         f"{tuple(frames.shape)} with {C}")
    if x.dtype == torch.uint8:
        xf = x.float()
    elif x.is_floating_point():
        xf = x.float() * 255.0
    else:
        raise ValueError(f"frames must be uint8 (0-255) or floating (0-1), got {x.dtype}")
    c = _check_crop(crop, H, W)
    if c is not None:
        top, left, h, w = c
        xf = xf[..., top:top + h, left:left + w]
    if C == 1:
        xf = xf.expand(*xf.shape[:-3], 3, *xf.shape[-2:])
    elif C == 4:
        xf = xf[..., :3, :, :]
    batch, (h, w) = xf.shape[:-3], xf.shape[-2:]
    S = int(image_size)
    if (h, w) != (S, S):
        flat = xf.reshape(-1, 3, h, w)
        if flat.shape[0] == 0:
            flat = flat.new_zeros(0, 3, S, S)
        else:
            flat = torch.nn.functional.interpolate(flat, size=(S, S), mode="area")
        xf = flat.reshape(*batch, 3, S, S)
    return xf.round().clamp(0, 255).to(torch.uint8).movedim(-3, -1).contiguous()


# ------------------------------------------------------------------------------ specs by name
def resolve(target):
    """The object a ``_target_`` names: ``"package.module.attr"`` or ``"package.module:attr"`` is
    imported (never evaluated); a callable is returned as it is."""
    if callable(target):
        return target
    if not isinstance(target, str) or not target:
        raise ValueError(f"_target_ must name an importable object ('package.module.attr'), got {target!r}")
    module, sep, attr = target.partition(":")
    if not sep:
        module, _, attr = target.rpartition(".")
    if not module or not attr:
        raise ValueError(f"_target_ must name an importable object ('package.module.attr'), got {target!r}")
    try:
        obj = importlib.import_module(module)
    except ImportError as err:
        raise ValueError(f"_target_ {target!r}: cannot import {module!r} ({err})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"_target_ {target!r}: {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def build(spec, *args, what: str = "spec"):
    """Call the ``_target_`` of ``spec`` (a mapping ``{"_target_": NAME, **kwargs}``) with ``*args``
    and its kwargs; an object that is not a mapping is returned unchanged."""
    if not isinstance(spec, Mapping):
        return spec
    if "_target_" not in spec:
        raise ValueError(f"{what} must have a '_target_' (the importable name of what to build), got {dict(spec)!r}")
    kwargs = {k: v for k, v in spec.items() if k != "_target_"}
    return resolve(spec["_target_"])(*args, **kwargs)


# ------------------------------------------------------------------------------ gymnasium wrappers
def _is_image_space(space) -> bool:
    return (isinstance(space, gym.spaces.Box) and len(space.shape) == 3
            and (space.shape[-1] in (1, 3, 4) or space.shape[0] in (1, 3, 4)))


class PixelObservation(gym.Wrapper):
    """The observation becomes ``{"pixels": uint8 [S, S, 3]}`` (:func:`model_frames`).

    Args:
        env: a gymnasium env.
        image_size: S.

    Keyword Args:
        source: where the frame comes from: ``"auto"`` (the observation when it is an image, else
            the first image entry of a dict observation among ``pixels``, ``image``, ``rgb``,
            ``observation``, else ``env.render()``), a key of a dict observation, ``"observation"``
            (the observation itself), or ``"render"`` (``env.render()``: make the env with
            ``render_mode="rgb_array"``).
        layout, crop: as :func:`model_frames`.

    The rest of the observation is dropped: the world model reads pixels only.
    """

    AUTO_KEYS = ("pixels", "image", "rgb", "observation")

    def __init__(self, env: gym.Env, image_size: int = 64, *, source: str = "auto", layout: str = "hwc", crop=None):
        super().__init__(env)
        space = env.observation_space
        if source == "auto":
            if _is_image_space(space):
                source = "observation"
            elif isinstance(space, gym.spaces.Dict):
                source = next((k for k in self.AUTO_KEYS if k in space.spaces and _is_image_space(space[k])), "render")
            else:
                source = "render"
        if source == "observation" and not _is_image_space(space):
            raise ValueError(f"pixels='observation' but the observation space {space} is not an image "
                             "(a Box [H, W, C] / [C, H, W] with 1, 3 or 4 channels); use pixels='render' or a key")
        if source not in ("observation", "render"):
            if not isinstance(space, gym.spaces.Dict) or source not in space.spaces:
                keys = list(space.spaces) if isinstance(space, gym.spaces.Dict) else "(not a dict observation)"
                raise ValueError(f"pixels={source!r} is not a key of the observation (keys: {keys}); "
                                 "use 'auto', 'observation', 'render' or one of the keys")
            if not _is_image_space(space[source]):
                raise ValueError(f"pixels={source!r}: {space[source]} is not an image")
        if source == "render" and getattr(env, "render_mode", None) != "rgb_array":
            raise ValueError(f"the env has no image observation and render_mode={getattr(env, 'render_mode', None)!r}; "
                             "make it with render_mode='rgb_array' (make_kwargs) to read frames from render()")
        model_frames(np.zeros((4, 4, 3), np.uint8), image_size, layout="hwc")  # checks image_size now
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.source, self.image_size, self.layout, self.crop = source, int(image_size), layout, crop
        S = self.image_size
        self.observation_space = gym.spaces.Dict({"pixels": gym.spaces.Box(0, 255, (S, S, 3), np.uint8)})

    def _frame(self, obs) -> np.ndarray:
        if self.source == "render":
            frame = self.env.render()
        elif self.source == "observation":
            frame = obs
        else:
            frame = obs[self.source]
        if frame is None:
            raise ValueError(f"the env gave no frame (pixels={self.source!r})")
        frame = np.asarray(frame)
        layout = self.layout
        if frame.ndim == 3 and layout == "hwc" and frame.shape[-1] not in (1, 3, 4) and frame.shape[0] in (1, 3, 4):
            layout = "chw"  # a [C, H, W] observation space
        return model_frames(frame, self.image_size, layout=layout, crop=self.crop).numpy()

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return {"pixels": self._frame(obs)}, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return {"pixels": self._frame(obs)}, reward, terminated, truncated, info


class Flicker(gym.Wrapper):
    """DVRL's flickering protocol: each frame is blanked (all zeros) with probability ``p``.

    Args:
        env: a gymnasium env whose observation is ``{key: frame}`` (after :class:`PixelObservation`)
            or a frame.
        p: the probability that a frame is blanked, in [0, 1].

    Keyword Args:
        key: the frame's key in a dict observation.

    The draws come from the wrapper's own generator, seeded by ``reset(seed=s)`` (a reset without
    a seed goes on with the same generator), so a seeded episode flickers the same way every time.
    ``info["flickered"]`` is True on the steps whose frame was blanked (the reset's included).

    >>> import torchrl_swb  # registers the package's envs
    >>> env = Flicker(PixelObservation(gym.make("swb/BranchingSprites-NoSpawn2-v0"), 16), 0.5)
    >>> _, info = env.reset(seed=3)
    >>> flags = [info["flickered"]] + [env.step(0)[4]["flickered"] for _ in range(7)]
    >>> _, info = env.reset(seed=3)
    >>> flags == [info["flickered"]] + [env.step(0)[4]["flickered"] for _ in range(7)]
    True
    >>> env.close()
    """

    def __init__(self, env: gym.Env, p: float = 0.5, *, key: str = "pixels"):
        super().__init__(env)
        if isinstance(p, bool) or not isinstance(p, numbers.Real) or not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"p (the flicker probability) must be a number in [0, 1], got {p!r}")
        self.p, self.key = float(p), key
        self._rng = np.random.default_rng(0)

    def _blank(self, obs, info):
        flickered = bool(self._rng.random() < self.p)
        if flickered:
            if isinstance(obs, Mapping):
                obs = {**obs, self.key: np.zeros_like(obs[self.key])}
            else:
                obs = np.zeros_like(obs)
        return obs, {**info, "flickered": flickered}

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x51C4]))
        obs, info = self.env.reset(seed=seed, options=options)
        return self._blank(obs, info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        obs, info = self._blank(obs, info)
        return obs, reward, terminated, truncated, info


@runtime_checkable
class GroundTruthReader(Protocol):
    """Reads the true state of an env's objects (for the tracking figures; optional).

    A reader has ``num_objects`` (J, fixed) and is called with the *unwrapped* gymnasium env after
    every reset and step. It returns a mapping with

    - ``gt_position``: float ``[J, 2]``, (x, y) in the frame as the model sees it (after the
      crop), both in [-1, 1]: x = -1 the left edge, +1 the right; y = -1 the top, +1 the bottom;
    - ``gt_visible``: bool ``[J]``, whether the object can be seen in the frame;
    - ``gt_present``: bool ``[J]``, whether it exists (an absent object's position is ignored);
    - optionally ``gt_id`` int ``[J]`` (a stable id > 0) and ``gt_color`` int ``[J]``.

    :class:`GroundTruthInfo` checks the shapes, writes these into ``info`` and marks every object
    invisible on a frame that :class:`Flicker` blanked.
    """

    num_objects: int

    def __call__(self, env: gym.Env) -> Mapping[str, Any]:
        ...


class GroundTruthInfo(gym.Wrapper):
    """Write a :class:`GroundTruthReader`'s ground truth into ``info`` (``gt_position``,
    ``gt_visible``, ``gt_present``, ``gt_id``, ``gt_color``) after every reset and step.

    ``reader`` may be a reader or a ``{"_target_": ..., **kwargs}`` spec of one. Objects are
    invisible on a frame whose ``info["flickered"]`` is True.
    """

    def __init__(self, env: gym.Env, reader):
        super().__init__(env)
        reader = build(reader, what="ground_truth")
        J = getattr(reader, "num_objects", None)
        if not callable(reader) or isinstance(J, bool) or not isinstance(J, numbers.Integral) or J < 1:
            raise ValueError(f"ground_truth must be a reader: a callable with num_objects >= 1 "
                             f"(torchrl_swb.external.GroundTruthReader), got {reader!r}")
        self.reader, self.num_objects = reader, int(J)

    def _read(self, info):
        raw = self.reader(self.env.unwrapped)
        J = self.num_objects
        missing = [k for k in READER_KEYS if k not in raw]
        if missing:
            raise ValueError(f"the ground-truth reader {type(self.reader).__name__} returned no {missing}")
        shapes = {"gt_position": (J, 2), "gt_visible": (J,), "gt_present": (J,), "gt_id": (J,), "gt_color": (J,)}
        dtypes = {"gt_position": np.float32, "gt_visible": bool, "gt_present": bool, "gt_id": np.int64,
                  "gt_color": np.int64}
        gt = {}
        for k in READER_KEYS + OPTIONAL_READER_KEYS:
            if k not in raw and k == "gt_id":
                gt[k] = np.arange(1, J + 1, dtype=np.int64)
                continue
            if k not in raw:
                gt[k] = np.full(J, -1, np.int64)
                continue
            v = np.asarray(raw[k], dtype=dtypes[k])
            if v.shape != shapes[k]:
                raise ValueError(f"the ground-truth reader {type(self.reader).__name__} returned {k} of shape "
                                 f"{v.shape}; expected {shapes[k]} (num_objects = {J})")
            gt[k] = v
        gt["gt_present"] = gt["gt_present"].copy()
        gt["gt_visible"] = gt["gt_visible"] & gt["gt_present"] & (not info.get("flickered", False))
        gt["gt_position"] = np.where(gt["gt_present"][:, None], gt["gt_position"], 0.0).astype(np.float32)
        return {**info, **gt}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._read(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._read(info)


# ------------------------------------------------------------------------------ worked readers
class MiniGridObjects:
    """Ground truth of MiniGrid's Dynamic Obstacles: the agent, the goal, then the obstacles.

    Reads ``env.agent_pos``, the goal's cell and ``env.obstacles[i].cur_pos`` (grid cells) and
    maps a cell's centre to [-1, 1] over the full grid (``RGBImgObsWrapper`` draws the whole grid,
    ``tile_size`` pixels a cell). Ids: agent 1, goal 2, obstacles 3, 4, ...

    Args:
        num_obstacles: how many obstacles the env places (4 in ``MiniGrid-Dynamic-Obstacles-8x8-v0``).
    """

    def __init__(self, num_obstacles: int = 4):
        if isinstance(num_obstacles, bool) or not isinstance(num_obstacles, numbers.Integral) or num_obstacles < 0:
            raise ValueError(f"num_obstacles must be an int >= 0, got {num_obstacles!r}")
        self.num_obstacles = int(num_obstacles)
        self.num_objects = 2 + self.num_obstacles

    def __call__(self, env) -> dict:
        W, H = env.width, env.height
        cells = [tuple(env.agent_pos)]
        goal = next(((i, j) for i in range(W) for j in range(H)
                     if (c := env.grid.get(i, j)) is not None and c.type == "goal"), None)
        cells.append(goal)
        obstacles = list(getattr(env, "obstacles", []))
        cells += [tuple(o.cur_pos) if o.cur_pos is not None else None for o in obstacles[:self.num_obstacles]]
        cells += [None] * (self.num_objects - len(cells))
        present = np.array([c is not None for c in cells])
        pos = np.array([[2 * (c[0] + 0.5) / W - 1, 2 * (c[1] + 0.5) / H - 1] if c is not None else [0.0, 0.0]
                        for c in cells], np.float32)
        return {"gt_position": pos, "gt_visible": present, "gt_present": present}


class PongObjects:
    """Ground truth of Atari Pong (ale-py) from the RAM: the ball, the agent's paddle, the opponent's.

    RAM bytes (the usual Pong map): 49 ball x, 54 ball y, 51 player paddle y, 50 opponent paddle y.
    A byte is mapped to a pixel of the 210 x 160 screen by the affine calibration below (fitted
    on frames by the paddle's and ball's drawn pixels; `benchmarks/diag/pong_calibration.py`
    measures its error), then to [-1, 1] inside ``crop`` (the crop the frames get; default the
    160 x 160 playfield below the score, rows 34-193). The ball is absent while its y byte is 0
    (between points).

    Args:
        crop: ``(top, left, height, width)`` of the screen the model sees.
    """

    num_objects = 3
    #: (scale, offset) mapping a RAM byte to a screen pixel: x = a * byte + b
    BALL_X = (1.0, -48.5)
    BALL_Y = (1.0, -12.5)
    PLAYER_Y = (0.978, -3.17)
    OPPONENT_Y = (0.990, -6.22)
    PLAYER_X, OPPONENT_X = 141.5, 17.5  # paddle centres' columns (fixed)

    def __init__(self, crop=(34, 0, 160, 160)):
        self.crop = _check_crop(crop, 210, 160)

    def _norm(self, col, row):
        top, left, h, w = self.crop
        return [2 * (col - left) / w - 1, 2 * (row - top) / h - 1]

    def __call__(self, env) -> dict:
        ram = env.ale.getRAM()
        bx = self.BALL_X[0] * float(ram[49]) + self.BALL_X[1]
        by = self.BALL_Y[0] * float(ram[54]) + self.BALL_Y[1]
        py = self.PLAYER_Y[0] * float(ram[51]) + self.PLAYER_Y[1]
        oy = self.OPPONENT_Y[0] * float(ram[50]) + self.OPPONENT_Y[1]
        pos = np.array([self._norm(bx, by), self._norm(self.PLAYER_X, py), self._norm(self.OPPONENT_X, oy)],
                       np.float32)
        present = np.array([ram[54] != 0, True, True])
        inside = (np.abs(pos) <= 1).all(-1)
        return {"gt_position": pos, "gt_visible": present & inside, "gt_present": present}


# ------------------------------------------------------------------------------ worked examples
#: the env options of the two worked examples (README "Your own env"), as ``examples/pretrain_minigrid.yaml``
#: and ``pretrain_pong.yaml`` give them to :func:`make_pixel_env`: ``make_pixel_env(**EXAMPLE_ENVS[name])``
EXAMPLE_ENVS = {
    "minigrid_dynamic_obstacles": {
        "env": "minigrid:MiniGrid-Dynamic-Obstacles-8x8-v0",
        "wrappers": [{"_target_": "minigrid.wrappers.RGBImgObsWrapper", "tile_size": 8}],
        "make_kwargs": {"highlight": False},
        "flicker": 0.5,
        "ground_truth": {"_target_": "torchrl_swb.external.MiniGridObjects", "num_obstacles": 4},
    },
    "pong_flicker": {
        "env": "ale_py:ALE/Pong-v5",
        "crop": [34, 0, 160, 160],
        "flicker": 0.5,
        "ground_truth": {"_target_": "torchrl_swb.external.PongObjects", "crop": [34, 0, 160, 160]},
    },
}


def example_env(name: str, *, ground_truth: bool = True, **changes):
    """The TorchRL env of a worked example (:data:`EXAMPLE_ENVS`), e.g. the env of the shipped
    ``minigrid_dynamic_obstacles`` model; ``ground_truth=False`` drops the reader (what an agent
    reads), ``changes`` override options (``max_steps=``, ``flicker=``, ...)."""
    if name not in EXAMPLE_ENVS:
        raise ValueError(f"name must be one of {sorted(EXAMPLE_ENVS)}, got {name!r}")
    kwargs = {**EXAMPLE_ENVS[name], **changes}
    if not ground_truth:
        kwargs.pop("ground_truth", None)
    return make_pixel_env(**kwargs)


# ------------------------------------------------------------------------------ env factories
def _base_env(env, make_kwargs: dict, render: bool) -> gym.Env:
    kwargs = dict(make_kwargs)
    if render:
        kwargs.setdefault("render_mode", "rgb_array")
    if isinstance(env, str):
        try:
            return gym.make(env, **kwargs)
        except gym.error.Error as err:
            raise ValueError(f"env {env!r} is not a registered gymnasium id ({err}); give 'module:id' to import "
                             "the package that registers it, or a {'_target_': ...} spec") from None
    if isinstance(env, Mapping):
        built = build({**env, **kwargs}, what="env")
        if not isinstance(built, gym.Env):
            raise ValueError(f"env {env!r} built a {type(built).__name__}, not a gymnasium.Env "
                             "(a TorchRL env goes through torchrl_swb.external.ModelFrames instead)")
        return built
    raise ValueError(f"env must be a gymnasium id or a {{'_target_': ...}} spec, got {env!r}")


def make_pixel_gym(env, *, image_size: int = 64, max_steps: int | None = None, pixels: str = "auto",
                   layout: str = "hwc", crop=None, flicker: float = 0.0, wrappers: Sequence = (),
                   ground_truth=None, make_kwargs: Mapping | None = None) -> gym.Env:
    """A gymnasium env whose observation is ``{"pixels": uint8 [S, S, 3]}``, with ground truth in ``info``.

    Args:
        env: a gymnasium id (``"module:id"`` imports ``module`` first) or a ``{"_target_": factory,
            **kwargs}`` spec of a function or class that returns a gymnasium env.

    Keyword Args:
        image_size: S, the model's frame size.
        max_steps: a ``TimeLimit`` (truncation) on top of the env's own, or ``None``.
        pixels: :class:`PixelObservation`'s ``source`` (``"render"`` makes the env with
            ``render_mode="rgb_array"``).
        layout, crop: as :func:`model_frames`.
        flicker: :class:`Flicker`'s ``p`` (0: no flicker).
        wrappers: gymnasium wrappers applied to the env before its frames are read, each a
            ``{"_target_": "package.module.Wrapper", **kwargs}`` spec, e.g.
            ``{"_target_": "minigrid.wrappers.RGBImgObsWrapper", "tile_size": 8}``.
        ground_truth: a :class:`GroundTruthReader` or its spec, or ``None`` (no ground truth).
        make_kwargs: keyword arguments of ``gym.make`` / the factory.
    """
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, numbers.Integral)
                                  or max_steps < 1):
        raise ValueError(f"max_steps must be a positive int or None, got {max_steps!r}")
    if isinstance(wrappers, (str, Mapping)) or not isinstance(wrappers, Sequence):
        raise ValueError(f"wrappers must be a list of {{'_target_': ...}} specs, got {wrappers!r}")
    e = _base_env(env, dict(make_kwargs or {}), render=pixels == "render")
    try:
        for spec in wrappers:
            if not isinstance(spec, Mapping):
                raise ValueError(f"each of wrappers must be a {{'_target_': ...}} spec, got {spec!r}")
            e = build(spec, e, what="wrappers entry")
        e = PixelObservation(e, image_size, source=pixels, layout=layout, crop=crop)
        if flicker:
            e = Flicker(e, flicker)
        if ground_truth is not None:
            e = GroundTruthInfo(e, ground_truth)
        if max_steps is not None:
            e = gym.wrappers.TimeLimit(e, int(max_steps))
    except BaseException:
        e.close()
        raise
    return e


def ground_truth_of(env: gym.Env) -> int | None:
    """J, the number of objects a :class:`GroundTruthInfo` in ``env``'s wrappers reads; ``None`` without one."""
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, GroundTruthInfo):
            return e.num_objects
        e = e.env
    return None


def make_pixel_env(env, *, device=None, **kwargs):
    """:func:`make_pixel_gym` as a TorchRL ``GymWrapper``: ``pixels`` uint8 ``[S, S, 3]``, discrete
    actions as int64 indices (``categorical_action_encoding``), and with a ground-truth reader the
    ``gt_*`` entries in the TensorDict as :func:`torchrl_swb.envs.make_torchrl_env` gives them.

    Picklable through ``functools.partial`` (a ``ParallelEnv`` factory) when ``env`` and the specs
    name their targets by string. Keyword arguments: as :func:`make_pixel_gym`; ``device``: TorchRL's.
    """
    from torchrl.envs import GymWrapper, default_info_dict_reader

    from .envs.torchrl import GT_KEYS, ground_truth_spec

    genv = make_pixel_gym(env, **kwargs)
    try:
        tenv = GymWrapper(genv, categorical_action_encoding=True, device=device)
        J = ground_truth_of(genv)
        if J is not None:
            S = genv.observation_space["pixels"].shape[0]
            tenv.set_info_dict_reader(default_info_dict_reader(list(GT_KEYS), spec=ground_truth_spec(J, S)))
    except BaseException:
        genv.close()
        raise
    return tenv


# ------------------------------------------------------------------------------ TorchRL transform
class ModelFrames(Transform):
    """A TorchRL transform: ``in_key`` frames of any size / layout -> ``out_key`` uint8 ``[S, S, 3]``.

    Args:
        image_size: S.

    Keyword Args:
        in_key: the env's frame key (default ``"pixels"``). out_key: where the model's frames
            go (default ``"pixels"``: in place).
        layout, crop: as :func:`model_frames`.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = TransformedEnv(make_pixel_env("swb/BranchingSprites-NoSpawn2-v0", image_size=48),
        ...                      ModelFrames(32))
        >>> check_env_specs(env)
        >>> env.rollout(2)["pixels"].shape
        torch.Size([2, 32, 32, 3])
        >>> env.close()
    """

    def __init__(self, image_size: int, *, in_key="pixels", out_key="pixels", layout: str = "hwc", crop=None):
        model_frames(np.zeros((4, 4, 3), np.uint8), image_size)  # checks image_size now
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.image_size, self.layout, self.crop = int(image_size), layout, crop

    def _apply_transform(self, frames: torch.Tensor) -> torch.Tensor:
        return model_frames(frames, self.image_size, layout=self.layout, crop=self.crop)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        (in_key,), (out_key,) = self.in_keys, self.out_keys
        if in_key not in observation_spec.keys(True):
            raise ValueError(f"ModelFrames: the env has no frame key {in_key!r} (observation keys: "
                             f"{list(observation_spec.keys(True, True))})")
        S = self.image_size
        batch = tuple(observation_spec.shape)
        observation_spec[out_key] = Bounded(0, 255, (*batch, S, S, 3), dtype=torch.uint8,
                                            device=observation_spec.device)
        return observation_spec
