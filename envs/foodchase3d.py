"""3D Food Chase Game on MuJoCo (seed appendix C, Fig. "3D Food Chase Game Scheme").

A room seen from a fixed oblique overhead camera. The agent (a red cube) chases the food (a blue
cylinder) and avoids two enemies (a magenta pyramid and a yellow sphere). Food and enemies move
along vertical lanes and may switch to an adjacent lane at the horizontal crossings, so the
position of a hidden object is multi-modal. Every object, the agent included, turns invisible for
stretches of time.

Every choice the paper leaves open, so that the world is reproduced exactly from a seed:

World (metres, MuJoCo frame: x right on screen, y away from the camera, z up)
    Floor ``[-1, 1]^2`` (:data:`ROOM_HALF`) with low walls around it; the lanes are drawn on the
    floor as dark stripes. Objects are ``2 * OBJECT_HALF = 0.2`` wide and stand on the floor;
    the position of an object is its centre, ``OBJECT_HALF`` above the floor.
Lanes
    Food and enemies ("movers") live on a grid of integer units of :data:`UNIT` = 0.05 m: four
    vertical lanes at x = -0.6, -0.2, 0.2, 0.6 (:data:`LANE_UNITS`), horizontal crossings at
    y = -0.6, 0, 0.6 (:data:`CROSSING_UNITS`), lanes end at y = +-0.9 (:data:`END_UNITS`).
    A mover advances exactly one unit per step, so positions are exact and hit the crossings.
    On a lane it moves along y in its direction and reverses at a lane end. Arriving at a
    crossing it draws uniformly among going straight on and turning to each adjacent lane
    (1/3 each on the inner lanes, 1/2 each on the outer ones); a turning mover runs along the
    crossing (x changes, y stays at the crossing) to the adjacent lane, then continues along y
    in its former direction without drawing again. x changes only while y is at a crossing.
    Crossing to crossing takes 12 steps, one lane change 8 steps.
Agent (``Discrete(9)``)
    Action 0 applies no acceleration; action a in 1..8 accelerates by :data:`ACCEL` along
    :data:`DIRECTIONS` ``[a - 1]``: up, up-right, right, down-right, down, down-left, left,
    up-left on screen (diagonals unit length). Velocity update ``v <- DAMPING * v + accel``,
    speed clipped to :data:`MAX_SPEED`, then ``p <- p + v``; the position is clipped to the
    room (``|p| <= ROOM_HALF - OBJECT_HALF``) and a clipped velocity component is zeroed.
    Start: uniform in the room at rest, at least :data:`START_CLEARANCE` from every mover.
Kinematics, not physics
    All four bodies are mocap bodies: each step sets ``data.mocap_pos`` and calls
    ``mj_forward`` for rendering only. Collisions are decided by planar centre distance
    ``< CONTACT_RADIUS`` (0.2 m, objects touching) in numpy: deterministic, no contact solver.
Step order
    Agent moves, movers move, every visibility clock ticks, then rewards are computed from the
    new state (the one returned), so "invisible at that moment" means ``gt_visible`` of the
    returned ``info``.
Rewards
    -2 for every enemy in contact with the agent at the end of the step (a contact lasting n
    steps costs -2n; stateless, so the reward is a function of the state). Food in contact is
    eaten: +10 if agent and food are both visible, +20 if exactly one of them is invisible, +30
    if both are. Eaten food respawns at once at a uniform lane position (lane, unit y and
    direction uniform) at least :data:`START_CLEARANCE` from the agent; its visibility clock is
    not reset (visibility is independent of eating).
Visibility
    Each of the 4 objects starts visible and alternates visible / invisible phases with durations
    drawn uniformly, both ends inclusive: visible Uniform{20..30}, invisible Uniform{10..25}
    (appendix C). Invisible objects are hidden by switching off their geom group in the
    renderer's ``MjvOption`` (each object has its own group 1..4, the room group 0); the model
    is never edited.
Camera and image
    Fixed camera at (0, -1.75, 2.3) looking at (0, 0.08, 0), fovy 48; the whole floor is in
    view. No shadows, no multisampling (llvmpipe speed). ``gt_position`` is the pinhole
    projection of each object's centre in image coordinates [-1, 1] (x right, y down), valid
    also while it is invisible; ``gt_world_position`` float32 [J, 2] adds the floor (x, y).
Ground truth
    J = 4 objects in a fixed order: 0 agent, 1 food, 2 enemy pyramid, 3 enemy sphere; always
    present, ``gt_id`` = j + 1, ``gt_color`` an index into :data:`PALETTE` (0 red, 1 blue,
    2 magenta, 3 yellow). ``gt_segments`` (``segments=True``): one MuJoCo segmentation pass per
    object with only its group on, the mask filled with its palette colour on black: each object
    alone (unoccluded, also while invisible).
Episode
    ``max_steps`` steps (default 100), then ``truncated=True``; never ``terminated``.
Rendering backend
    Importing this module sets ``MUJOCO_GL=egl`` (and ``PYOPENGL_PLATFORM`` to match) unless
    already set: headless rendering through EGL (Mesa llvmpipe on a machine without a GPU).
    :class:`OffscreenRenderer` draws with MuJoCo's C API (``mjv_updateScene``, ``mjr_render``,
    ``mjr_readPixels``) in a GL context of the backend ``MUJOCO_GL`` names when the env first
    renders, not ``mujoco.Renderer``, whose backend is fixed when mujoco is first imported
    (TorchRL imports mujoco, so in a spawned worker that happens before this module runs).
    Each env owns its context and makes it current before drawing; ``close()`` frees it.

Example:
    >>> import gymnasium as gym
    >>> import torchrl_swb
    >>> env = gym.make("swb/FoodChase3D-v0", max_steps=20)
    >>> obs, info = env.reset(seed=0)
    >>> obs.dtype, obs.shape, info["gt_position"].shape, info["gt_color"].tolist()
    (dtype('uint8'), (64, 64, 3), (4, 2), [0, 1, 2, 3])
    >>> env.close()
"""
from __future__ import annotations

import os

_GL = os.environ.setdefault("MUJOCO_GL", "egl")
if _GL in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", _GL)

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from ._common import (  # noqa: E402
    RENDER_MODES,
    Simulation,
    VisibilityTimer,
    check_choice,
    check_image_size,
    check_int,
    check_range,
    ground_truth,
)

ROOM_HALF = 1.0
OBJECT_HALF = 0.1
UNIT = 0.05
LANE_UNITS = np.array([-12, -4, 4, 12])
CROSSING_UNITS = np.array([-12, 0, 12])
END_UNITS = 18
ACCEL = 0.02
DAMPING = 0.8
MAX_SPEED = 0.1
CONTACT_RADIUS = 0.2
START_CLEARANCE = 0.4
VISIBLE_RANGE = (20, 30)
INVISIBLE_RANGE = (10, 25)
ENEMY_REWARD = -2.0
FOOD_REWARDS = (10.0, 20.0, 30.0)  # by the number of invisible ones among agent and food

AGENT, FOOD = 0, 1
NUM_OBJECTS = 4
OBJECT_NAMES = ("agent", "food", "enemy_pyramid", "enemy_sphere")
PALETTE = np.array([[230, 30, 30], [40, 80, 240], [220, 50, 210], [240, 215, 30]], dtype=np.uint8)
COLOR_NAMES = ("red", "blue", "magenta", "yellow")
_diag = np.sqrt(0.5)
#: acceleration directions of actions 1..8 in the floor frame (y away from the camera = up on screen)
DIRECTIONS = np.array(
    [[0, 1], [_diag, _diag], [1, 0], [_diag, -_diag], [0, -1], [-_diag, -_diag], [-1, 0], [-_diag, _diag]]
)
CAMERA_POS = np.array([0.0, -1.75, 2.3])
CAMERA_TARGET = np.array([0.0, 0.08, 0.0])
CAMERA_FOVY = 48.0


def _camera_axes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right, up and backward unit vectors of the camera (it looks along -z, no roll)."""
    back = CAMERA_POS - CAMERA_TARGET
    z = back / np.linalg.norm(back)
    x = np.array([1.0, 0.0, 0.0])
    return x, np.cross(z, x), z


_CAM_X, _CAM_Y, _CAM_Z = _camera_axes()
_FOCAL = 1.0 / np.tan(np.deg2rad(CAMERA_FOVY) / 2.0)  # image half-height 1 at unit depth


def _rgba(index: int) -> str:
    return " ".join(f"{c / 255:.3f}" for c in PALETTE[index]) + " 1"


def build_mjcf(image_size: int) -> str:
    """The MJCF of the room and the four mocap bodies, offscreen buffer ``image_size`` square."""
    h, R = OBJECT_HALF, ROOM_HALF
    xyaxes = " ".join(f"{v:.6f}" for v in (*_CAM_X, *_CAM_Y))
    lanes = "\n".join(
        f'<geom type="box" size="0.012 {END_UNITS * UNIT} 0.001" pos="{u * UNIT} 0 0.001" '
        f'rgba="0.33 0.33 0.36 1" group="0" contype="0" conaffinity="0"/>'
        for u in LANE_UNITS
    )
    half_span = (LANE_UNITS[-1] - LANE_UNITS[0]) * UNIT / 2
    crossings = "\n".join(
        f'<geom type="box" size="{half_span} 0.012 0.001" pos="0 {u * UNIT} 0.0015" '
        f'rgba="0.33 0.33 0.36 1" group="0" contype="0" conaffinity="0"/>'
        for u in CROSSING_UNITS
    )
    wall = 'rgba="0.72 0.66 0.55 1" group="0" contype="0" conaffinity="0"'
    return f"""
<mujoco model="foodchase3d">
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  </visual>
  <asset>
    <mesh name="pyramid" vertex="-{h} -{h} -{h}  {h} -{h} -{h}  {h} {h} -{h}  -{h} {h} -{h}  0 0 {1.5 * h}"/>
  </asset>
  <worldbody>
    <light directional="true" dir="0.3 0.5 -1" diffuse="0.35 0.35 0.35" specular="0 0 0" castshadow="false"/>
    <camera name="overhead" pos="{' '.join(map(str, CAMERA_POS))}" xyaxes="{xyaxes}" fovy="{CAMERA_FOVY}"/>
    <geom name="floor" type="plane" size="{R} {R} 0.05" rgba="0.52 0.52 0.55 1" group="0" contype="0" conaffinity="0"/>
    {lanes}
    {crossings}
    <geom type="box" size="{R + 0.05} 0.05 0.08" pos="0 {R + 0.05} 0.08" {wall}/>
    <geom type="box" size="{R + 0.05} 0.05 0.08" pos="0 {-R - 0.05} 0.08" {wall}/>
    <geom type="box" size="0.05 {R} 0.08" pos="{R + 0.05} 0 0.08" {wall}/>
    <geom type="box" size="0.05 {R} 0.08" pos="{-R - 0.05} 0 0.08" {wall}/>
    <body name="agent" mocap="true" pos="0 0 {h}">
      <geom type="box" size="{h} {h} {h}" rgba="{_rgba(0)}" group="1" contype="0" conaffinity="0"/>
    </body>
    <body name="food" mocap="true" pos="0 0 {h}">
      <geom type="cylinder" size="{h} {h}" rgba="{_rgba(1)}" group="2" contype="0" conaffinity="0"/>
    </body>
    <body name="enemy_pyramid" mocap="true" pos="0 0 {h}">
      <geom type="mesh" mesh="pyramid" rgba="{_rgba(2)}" group="3" contype="0" conaffinity="0"/>
    </body>
    <body name="enemy_sphere" mocap="true" pos="0 0 {h}">
      <geom type="sphere" size="{h}" rgba="{_rgba(3)}" group="4" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""


def project(points: np.ndarray) -> np.ndarray:
    """Image coordinates ``[..., 2]`` in [-1, 1] (x right, y down) of world points ``[..., 3]``."""
    rel = np.asarray(points, dtype=np.float64) - CAMERA_POS
    depth = -(rel @ _CAM_Z)  # > 0 in front of the camera
    return np.stack([_FOCAL * (rel @ _CAM_X) / depth, -_FOCAL * (rel @ _CAM_Y) / depth], axis=-1)


def _gl_context_class():
    """The GL context class of the backend ``MUJOCO_GL`` names now (default EGL).

    Chosen here rather than by ``mujoco.Renderer``, which fixes its backend when mujoco is first
    imported: TorchRL imports mujoco before this module can set ``MUJOCO_GL``.
    """
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        from mujoco.glfw import GLContext
    return GLContext


class OffscreenRenderer:
    """Offscreen RGB and segmentation rendering of the fixed camera with MuJoCo's C API.

    Args:
        model: the compiled MJCF of :func:`build_mjcf`.
        size: side S of the square image (at most the model's offscreen buffer).

    :meth:`render` returns uint8 [S, S, 3]; :meth:`geom_mask` bool [S, S] from a segmentation
    pass (``mjRND_SEGMENT`` + ``mjRND_IDCOLOR``). Both draw only the geom groups given.
    """

    def __init__(self, model: mujoco.MjModel, size: int):
        self.model, self.size = model, size
        try:
            self._gl = _gl_context_class()(size, size)
            self._gl.make_current()
        except Exception as err:  # missing system libraries surface here, in many types
            backend = os.environ.get("MUJOCO_GL", "egl")
            raise RuntimeError(
                f"FoodChase3D could not create a MUJOCO_GL={backend!r} OpenGL context ({err!r}). "
                "Headless rendering needs EGL and Mesa: on Debian / Ubuntu "
                "`apt-get install libegl1 libopengl0 libgl1-mesa-dri`."
            ) from err
        self.scene = mujoco.MjvScene(model, maxgeom=64)
        self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.context)
        self.rect = mujoco.MjrRect(0, 0, size, size)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = model.camera("overhead").id
        self.option = mujoco.MjvOption()
        self._pixels = np.empty((size, size, 3), dtype=np.uint8)

    def _draw(self, data: mujoco.MjData, groups, segmentation: bool) -> np.ndarray:
        self._gl.make_current()  # several envs may share the thread
        self.option.geomgroup[:] = 0
        self.option.geomgroup[list(groups)] = 1
        mujoco.mjv_updateScene(
            self.model, data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL.value, self.scene
        )
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        self.scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        mujoco.mjr_render(self.rect, self.scene, self.context)
        mujoco.mjr_readPixels(self._pixels, None, self.rect, self.context)
        return self._pixels[::-1]  # OpenGL rows run bottom-up

    def render(self, data: mujoco.MjData, groups) -> np.ndarray:
        """RGB image uint8 [S, S, 3] of the geom groups ``groups``."""
        return self._draw(data, groups, segmentation=False).copy()

    def geom_mask(self, data: mujoco.MjData, groups, geom_id: int) -> np.ndarray:
        """Pixels bool [S, S] where geom ``geom_id`` is the nearest surface (groups ``groups`` drawn)."""
        ids = self._draw(data, groups, segmentation=True).astype(np.int64)
        code = ids[..., 0] + ids[..., 1] * 256 + ids[..., 2] * 65536  # segid + 1, 0 = background
        geom = int(mujoco.mjtObj.mjOBJ_GEOM)
        geoms = self.scene.geoms[: self.scene.ngeom]
        wanted = [g.segid + 1 for g in geoms if g.objtype == geom and g.objid == geom_id]
        return np.isin(code, wanted)

    def close(self) -> None:
        if self._gl is not None:
            self._gl.make_current()
            self.context.free()
            self._gl.free()
            self._gl = None


class FoodChase3DEnv(gym.Env):
    """3D Food Chase Game rendered with MuJoCo; see the module docstring.

    Keyword Args:
        max_steps: episode length T (default 100).
        image_size: side S of the square RGB observation (default 64).
        segments: add ``gt_segments`` [4, S, S, 3] to ``info`` (4 more render passes a step).
        visible_range, invisible_range: override the phase durations (inclusive), default
            (20, 30) and (10, 25).
        render_mode: ``None`` or ``"rgb_array"``.

    Raises:
        ValueError: for a bad ``max_steps`` / ``image_size`` / range / ``render_mode``, or an
            action outside the action space.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        max_steps: int = 100,
        image_size: int = 64,
        segments: bool = False,
        visible_range=VISIBLE_RANGE,
        invisible_range=INVISIBLE_RANGE,
        render_mode: str | None = None,
    ):
        check_choice("render_mode", render_mode, RENDER_MODES)
        self.max_steps = check_int("max_steps", max_steps, 1)
        self.image_size = S = check_image_size(image_size)
        self.segments = bool(segments)
        self.render_mode = render_mode
        self.visible_range = check_range("visible_range", visible_range)
        self.invisible_range = check_range("invisible_range", invisible_range)
        self.num_objects = NUM_OBJECTS
        self.observation_space = spaces.Box(0, 255, (S, S, 3), dtype=np.uint8)
        self.action_space = spaces.Discrete(1 + len(DIRECTIONS))

        self.model = mujoco.MjModel.from_xml_string(build_mjcf(S))
        self.data = mujoco.MjData(self.model)
        self._geom_ids = np.array([self.model.body(name).geomadr[0] for name in OBJECT_NAMES])
        self._renderer = None  # GL context, made on first render
        self._last_obs = np.zeros((S, S, 3), dtype=np.uint8)

    # ------------------------------------------------------------------ state
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        self.t = 0
        movers = NUM_OBJECTS - 1
        self.lane = rng.integers(0, len(LANE_UNITS), size=movers)  # lane the mover is on / heading to
        self.mx = LANE_UNITS[self.lane].copy()  # mover x, integer units
        self.my = rng.integers(-END_UNITS, END_UNITS + 1, size=movers)  # mover y, integer units
        self.mdir = rng.choice([-1, 1], size=movers)  # direction along y
        limit = ROOM_HALF - OBJECT_HALF
        for _ in range(100):  # rejection sampling, bounded
            self.agent_pos = rng.uniform(-limit, limit, size=2)
            if self._distances().min() >= START_CLEARANCE:
                break
        self.agent_vel = np.zeros(2)
        self.timer = VisibilityTimer(rng, NUM_OBJECTS, self.visible_range, self.invisible_range)
        self.timer.start(np.arange(NUM_OBJECTS))
        return self._observe(), self._info()

    @property
    def world_position(self) -> np.ndarray:
        """Floor positions [J, 2] (x, y) of agent, food and enemies, in metres."""
        movers = np.stack([self.mx, self.my], axis=-1) * UNIT
        return np.concatenate([self.agent_pos[None], movers], axis=0)

    @property
    def position(self) -> np.ndarray:
        """Projected image positions [J, 2] of the object centres (x right, y down, [-1, 1])."""
        p = self.world_position
        return project(np.concatenate([p, np.full((len(p), 1), OBJECT_HALF)], axis=-1))

    def _distances(self) -> np.ndarray:
        """Planar distances [J - 1] from the agent to food and enemies."""
        return np.linalg.norm(self.world_position[1:] - self.agent_pos, axis=-1)

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {self.action_space.n - 1}], got {action!r}")
        reward, terminated, truncated = self._advance(int(action))
        return self._observe(), reward, terminated, truncated, self._info()

    def simulation(self, seed: int | None = None) -> Simulation:
        """A copy of the current world that steps without drawing (:class:`~torchrl_swb.envs._common.Simulation`):
        a planner's true simulator. Its movers, food respawns and visibility clocks draw from ``seed``."""
        return Simulation(self, ("model", "data", "_renderer", "_last_obs", "_geom_ids"), seed)

    def _advance(self, action: int) -> tuple[float, bool, bool]:
        """The world's step (module docstring, "Step order", "Rewards"), without the observation."""
        self._move_agent(action)
        for m in range(NUM_OBJECTS - 1):
            self._move_mover(m)
        self.timer.tick(np.ones(NUM_OBJECTS, dtype=bool))
        self.t += 1
        reward = self._reward()
        truncated = self.t >= self.max_steps
        return reward, False, truncated

    def _move_agent(self, action: int) -> None:
        accel = ACCEL * DIRECTIONS[action - 1] if action > 0 else np.zeros(2)
        v = DAMPING * self.agent_vel + accel
        speed = np.linalg.norm(v)
        if speed > MAX_SPEED:
            v *= MAX_SPEED / speed
        limit = ROOM_HALF - OBJECT_HALF
        p = self.agent_pos + v
        clipped = np.abs(p) > limit
        self.agent_pos = np.clip(p, -limit, limit)
        self.agent_vel = np.where(clipped, 0.0, v)

    def _move_mover(self, m: int) -> None:
        target = LANE_UNITS[self.lane[m]]
        if self.mx[m] != target:  # on a crossing, changing lane
            self.mx[m] += np.sign(target - self.mx[m])
            return
        if abs(self.my[m] + self.mdir[m]) > END_UNITS:  # lane end: reverse
            self.mdir[m] = -self.mdir[m]
        self.my[m] += self.mdir[m]
        if self.my[m] in CROSSING_UNITS:
            lane = self.lane[m]
            options = [lane] + [k for k in (lane - 1, lane + 1) if 0 <= k < len(LANE_UNITS)]  # straight first
            self.lane[m] = options[int(self.np_random.integers(len(options)))]

    def _reward(self) -> float:
        contact = self._distances() < CONTACT_RADIUS  # [food, enemy, enemy]
        reward = ENEMY_REWARD * float(contact[1:].sum())
        if contact[0]:
            hidden = int(not self.timer.visible[AGENT]) + int(not self.timer.visible[FOOD])
            reward += FOOD_REWARDS[hidden]
            self._respawn_food()
        return reward

    def _respawn_food(self) -> None:
        rng, m = self.np_random, FOOD - 1
        for _ in range(100):  # rejection sampling, bounded
            self.lane[m] = rng.integers(0, len(LANE_UNITS))
            self.mx[m] = LANE_UNITS[self.lane[m]]
            self.my[m] = rng.integers(-END_UNITS, END_UNITS + 1)
            if self._distances()[0] >= START_CLEARANCE:
                break
        self.mdir[m] = rng.choice([-1, 1])

    # -------------------------------------------------------------- rendering
    def _observe(self) -> np.ndarray:
        self.data.mocap_pos[:, :2] = self.world_position
        self.data.mocap_pos[:, 2] = OBJECT_HALF
        mujoco.mj_forward(self.model, self.data)
        if self._renderer is None:
            self._renderer = OffscreenRenderer(self.model, self.image_size)
        groups = [0] + [j + 1 for j in range(NUM_OBJECTS) if self.timer.visible[j]]
        self._last_obs = self._renderer.render(self.data, groups)
        return self._last_obs

    def _render_segments(self) -> np.ndarray:
        S = self.image_size
        seg = np.zeros((NUM_OBJECTS, S, S, 3), dtype=np.uint8)
        for j in range(NUM_OBJECTS):  # 4 passes, each object alone
            seg[j][self._renderer.geom_mask(self.data, [j + 1], self._geom_ids[j])] = PALETTE[j]
        return seg

    def _info(self) -> dict:
        ids = np.arange(1, NUM_OBJECTS + 1)
        info = ground_truth(
            self.position,
            self.timer.visible,
            np.ones(NUM_OBJECTS, dtype=bool),
            ids,
            np.arange(NUM_OBJECTS),
            self._render_segments() if self.segments else None,
        )
        info["gt_world_position"] = self.world_position.astype(np.float32)
        return info

    def extra_info_spec(self) -> dict:
        """``info`` keys beyond the standard ``gt_*`` ones: name -> (shape, numpy dtype)."""
        return {"gt_world_position": ((self.num_objects, 2), np.float32)}

    def render(self):
        if self.render_mode == "rgb_array":
            return self._last_obs.copy()
        return None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()
