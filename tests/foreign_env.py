"""A tiny gymnasium env of "a user's own", for the foreign-env tests (nothing of the package in it).

Two squares (red and green, 6 x 6 pixels) bounce in a 48 x 40 frame; action 1 pushes the red one
right by a pixel. The observation is a dict: ``{"image": uint8 [48, 40, 3], "speed": float [2]}``
(``vector_only=True``: the speed vector alone, the frame only through ``render()``).
:class:`SquaresReader` is its ground-truth reader.
"""
import gymnasium as gym
import numpy as np

H, W, SIDE = 48, 40, 6


class MovingSquares(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, vector_only: bool = False, render_mode=None, episode_steps: int | None = None):
        self.vector_only, self.render_mode, self.episode_steps = vector_only, render_mode, episode_steps
        image = gym.spaces.Box(0, 255, (H, W, 3), np.uint8)
        speed = gym.spaces.Box(-5, 5, (2,), np.float32)
        self.observation_space = speed if vector_only else gym.spaces.Dict({"image": image, "speed": speed})
        self.action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform([0, 0], [W - SIDE, H - SIDE], size=(2, 2))  # (col, row) of top-left
        self.vel = self.np_random.choice([-2.0, 2.0], size=(2, 2))
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.pos[0, 0] += float(action)
        self.pos += self.vel
        for k, lim in ((0, W - SIDE), (1, H - SIDE)):
            low, high = self.pos[:, k] < 0, self.pos[:, k] > lim
            self.vel[low | high, k] *= -1
            self.pos[:, k] = np.clip(self.pos[:, k], 0, lim)
        self.t += 1
        terminated = self.episode_steps is not None and self.t >= self.episode_steps
        return self._obs(), 0.0, terminated, False, {}

    def render(self):
        frame = np.zeros((H, W, 3), np.uint8)
        for (c, r), colour in zip(self.pos.round().astype(int), ((255, 0, 0), (0, 255, 0))):
            frame[r:r + SIDE, c:c + SIDE] = colour
        return frame

    def _obs(self):
        speed = self.vel[0].astype(np.float32)
        return speed if self.vector_only else {"image": self.render(), "speed": speed}


class SquaresReader:
    """Ground truth of :class:`MovingSquares`: each square's centre in [-1, 1] of the full frame."""

    num_objects = 2

    def __call__(self, env):
        centre = env.pos + SIDE / 2  # (col, row)
        pos = np.stack([2 * centre[:, 0] / W - 1, 2 * centre[:, 1] / H - 1], -1)
        return {"gt_position": pos, "gt_visible": np.ones(2, bool), "gt_present": np.ones(2, bool)}


class BadReader(SquaresReader):
    """Returns a position of the wrong shape (for the refusal test)."""

    def __call__(self, env):
        out = super().__call__(env)
        return {**out, "gt_position": out["gt_position"][:1]}
