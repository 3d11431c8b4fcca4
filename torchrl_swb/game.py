"""RL on the Branching Sprites Game: its true state as features, the computed reference rows, and a
belief cache that makes training on the belief cheap.

The game (``swb/BranchingSpritesGame-v0``, :mod:`torchrl_swb.envs.branching_sprites`) pays, for the
leaf edge the agent selects, the colours of the *hidden* sprites on it. Its actions change nothing
in the world, and the sprites model reads no action, so an episode's frames and beliefs do not
depend on the policy; the reward of a step is a function of that step's state and action only (a
contextual bandit). Three things follow, all here:

- :class:`GameTruthTransform` writes, from the ground truth in the tensordict, the true state as a
  feature vector (``"oracle"``: what a perfect belief would hold) and the reward every action would
  get (``"action_rewards"``, by the game's own rule :func:`~torchrl_swb.envs.branching_sprites.reward_vector`).
- :class:`GreedyOraclePolicy` acts on ``"action_rewards"``: the ceiling of any policy; with
  :func:`play` it gives the computed rows (greedy ceiling, uniform random floor) of the RL table.
- :func:`record_belief_cache` filters a fixed set of episodes once through the same env and
  transforms an agent uses live, and stores what an agent reads (the belief's encoder fields, the
  oracle features, the per-action rewards, optionally the frames); :class:`CachedGameEnv` is a
  TorchRL env that replays them and pays each action by the stored reward vector. Training on the
  cache then costs the agent's networks only; evaluation still runs live.

Example:
    >>> import functools
    >>> from torchrl.envs import Compose, SerialEnv, TransformedEnv
    >>> from torchrl_swb.envs import make_torchrl_env
    >>> from torchrl_swb.game import GAME_ID, GameTruthTransform, GreedyOraclePolicy, play
    >>> factory = functools.partial(make_torchrl_env, GAME_ID, max_steps=40)
    >>> env = TransformedEnv(SerialEnv(2, factory), GameTruthTransform())
    >>> _ = env.set_seed(0)
    >>> greedy = play(GreedyOraclePolicy(), env, max_steps=40)
    >>> env.close()
    >>> len(greedy), all(r >= 0 for r in greedy)  # the greedy ceiling never loses reward
    (2, True)
"""
from __future__ import annotations

import functools
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, Transform
from torchrl.envs.utils import make_composite_from_td

from . import keys
from .data import folder_meta, load_tensor_folder, publish_folder, remove_stale_temporaries

GAME_ID = "swb/BranchingSpritesGame-v0"
NUM_ACTIONS = 9
ORACLE = "oracle"
ACTION_REWARDS = "action_rewards"
PIXELS = "pixels"
#: per sprite: x, y, visible, present, colour sign (+1 / -1, 0 while absent), leaf edge one-hot (8) and "off the leaves"
ORACLE_FEATURES_PER_SPRITE = 14
#: the ground truth the features and rewards are computed from
TRUTH_KEYS = ("gt_position", "gt_visible", "gt_present", "gt_color", "gt_edge")
#: the belief entries a :class:`~torchrl_swb.agent.BeliefEncoder` reads (under ``files``), plus the
#: hidden-step counter; a cache stores these (not the files' RNN state)
CACHED_FILE_FIELDS = (keys.POSITION, keys.SCALE, keys.DEPTH, keys.VELOCITY, keys.WHAT, keys.DYNAMICS,
                      keys.VISIBLE, keys.ID, keys.INVISIBLE_STEPS)
CACHE_VERSION = 1
CACHE_META = "cache.json"


# ------------------------------------------------------------------------------------ true state
def oracle_features(gt_position, gt_visible, gt_present, gt_color, gt_edge) -> torch.Tensor:
    """The game's true state as ``[..., J * 14]`` floats (see :data:`ORACLE_FEATURES_PER_SPRITE`).

    Every sprite's position, visibility, presence, the sign of its current colour's reward and its
    leaf edge, hidden sprites included: enough to compute every action's reward (the reward is a
    sum over sprites of presence x invisibility x edge match x colour sign).
    """
    from .envs.branching_sprites import NUM_EDGES, REWARD_TABLE

    present = gt_present.float()
    sign = torch.as_tensor(REWARD_TABLE, dtype=torch.float32, device=gt_color.device)[gt_color.clamp_min(0)] * present
    edge = torch.nn.functional.one_hot(gt_edge.clamp_min(-1) + 1, NUM_EDGES + 1).float()  # [..., J, 9], 0 = off
    parts = [gt_position.float(), gt_visible.float().unsqueeze(-1), present.unsqueeze(-1), sign.unsqueeze(-1),
             edge[..., 1:], edge[..., :1]]
    return torch.cat(parts, -1).flatten(-2)


def action_rewards(gt_visible, gt_present, gt_edge, gt_color) -> torch.Tensor:
    """The reward of every action ``[..., 9]`` float32, by the game's rule
    (:func:`~torchrl_swb.envs.branching_sprites.reward_vector`, which the env's ``step`` uses)."""
    from .envs.branching_sprites import reward_vector

    r = reward_vector(*(t.detach().cpu().numpy() for t in (gt_visible, gt_present, gt_edge, gt_color)))
    return torch.as_tensor(r, dtype=torch.float32, device=gt_visible.device)


class GameTruthTransform(Transform):
    """Write ``"oracle"`` (:func:`oracle_features`) and ``"action_rewards"`` (:func:`action_rewards`)
    from the game's ground truth, at reset and at every step.

    The env must report the ground truth (``make_torchrl_env(GAME_ID, ground_truth=True)``, the
    default). Put it after an ``SWBTransform`` or alone: it reads only the ``gt_*`` entries.

    Raises:
        KeyError: at the first reset, when a ``gt_*`` entry is missing (an env made with
            ``ground_truth=False``, or not the game).
    """

    def __init__(self):
        super().__init__(in_keys=list(TRUTH_KEYS), out_keys=[ORACLE, ACTION_REWARDS])

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        missing = [k for k in TRUTH_KEYS if k not in td.keys()]
        if missing:
            raise KeyError(f"GameTruthTransform needs the game's ground truth {missing} in the tensordict: "
                           f"make the env with make_torchrl_env({GAME_ID!r}, ground_truth=True)")
        gt = {k: td.get(k) for k in TRUTH_KEYS}
        td.set(ORACLE, oracle_features(gt["gt_position"], gt["gt_visible"], gt["gt_present"], gt["gt_color"],
                                        gt["gt_edge"]))
        td.set(ACTION_REWARDS, action_rewards(gt["gt_visible"], gt["gt_present"], gt["gt_edge"], gt["gt_color"]))
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        J = observation_spec["gt_visible"].shape[-1]
        batch = observation_spec.shape
        observation_spec[ORACLE] = Unbounded(batch + (J * ORACLE_FEATURES_PER_SPRITE,), dtype=torch.float32,
                                             device=observation_spec.device)
        observation_spec[ACTION_REWARDS] = Bounded(-J, J, batch + (NUM_ACTIONS,), dtype=torch.float32,
                                                   device=observation_spec.device)
        return observation_spec


class GreedyOraclePolicy(TensorDictModuleBase):
    """The best action of every step, read from ``"action_rewards"`` (ties: the lowest action, so a
    step where nothing pays selects 0, nothing): the ceiling of any policy on the game."""

    def __init__(self, action_key: str = "action"):
        super().__init__()
        self.in_keys, self.out_keys = [ACTION_REWARDS], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], tensordict.get(ACTION_REWARDS).argmax(-1))
        return tensordict


class UniformRandomPolicy(TensorDictModuleBase):
    """A uniform action in 0..8 every step, from its own generator (the floor of the RL table)."""

    def __init__(self, seed: int = 0, action_key: str = "action"):
        super().__init__()
        self.in_keys, self.out_keys = [ACTION_REWARDS], [action_key]
        self.generator = torch.Generator().manual_seed(int(seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.get(ACTION_REWARDS).shape[:-1]
        tensordict.set(self.out_keys[0], torch.randint(NUM_ACTIONS, shape, generator=self.generator))
        return tensordict


# ------------------------------------------------------------------- the posterior of the frames
def read_branch_bits(x, y) -> np.ndarray:
    """The branch signs a sprite's position shows: ``[..., 3]`` int, 1 down, 0 up, -1 not shown (a split
    not crossed yet on this pass, or crossed too recently for its height offset to exceed 1e-3).
    ``x``, ``y`` ``[...]``: positions on the game's lanes. Each split's offset is larger than the sum
    of the later ones', so the signs are read in order from the height.

    Example:
        >>> from torchrl_swb.envs.branching_sprites import lane_y
        >>> x = np.array([-0.8, 0.1, 0.9])
        >>> read_branch_bits(x, lane_y(x, np.tile([1.0, -1.0, 1.0], (3, 1)))).tolist()
        [[-1, -1, -1], [1, 0, -1], [1, 0, 1]]
    """
    from .envs.branching_sprites import LANE_OFFSETS, RAMP, SPLIT_X

    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    ramp = np.clip((x[..., None] - SPLIT_X) / RAMP, 0.0, 1.0)  # [..., 3]
    bits, residual = np.full(x.shape + (3,), -1), y.copy()
    for i in range(3):
        part = LANE_OFFSETS[i] * ramp[..., i]
        shown = part > 1e-3
        b = np.where(residual > 0, 1, 0)
        bits[..., i] = np.where(shown, b, -1)
        residual = residual - np.where(shown, np.where(b == 1, part, -part), 0.0)
    return bits


def posterior_action_values(position, visible, present, sign) -> np.ndarray:
    """Every action's expected reward given the frames seen so far, under the game's own rules: the
    ceiling of any belief of the partially observable game (a perfect tracker that knows the world).

    Arguments are whole episodes of the game's ground truth, time on axis ``-3`` / ``-2``: ``position``
    ``[..., T, J, 2]``, ``visible``, ``present`` ``[..., T, J]`` and ``sign`` ``[..., T, J]``, the sign
    of each sprite's current colour's reward (+1 / -1; :data:`ORACLE` holds it). Only what the frames
    show is read: a sprite's position and colour at the steps it is visible. Returns ``[..., T, 9]``:
    entry ``t`` uses steps ``0..t`` only. For a hidden sprite:

    - *where*: x moves on at the constant speed from where it was last seen (wrapping at the right
      border); the branch signs of the splits crossed before that sighting, on the current pass,
      are read from its height; every later split's sign is +1 or -1 with probability 1/2;
    - *colour*: the start sign s0 and the phase of the 5-step switch clock are uniform a priori
      (10 hypotheses); those consistent with every sign seen so far are equally likely.

    Its contribution to action ``1 + e`` is P(on leaf edge e) x E[sign]. Exact for the game
    (``swb/BranchingSpritesGame-v0``: every sprite present from step 0), an upper bound on what a
    belief read from pixels can know (a split crossed a moment before a sighting is read from a
    height offset a pixel observer may not resolve).

    Raises:
        ValueError: mismatched shapes, or a sprite absent at some step (not the game).

    Example:
        >>> import numpy as np
        >>> T = 12  # one sprite, seen at x = 0.52 on edge 5 (signs +, -, +) for 6 steps, then hidden
        >>> x = 0.52 + 0.04 * np.arange(T)
        >>> from torchrl_swb.envs.branching_sprites import lane_y
        >>> y = lane_y(x, np.tile([1.0, -1.0, 1.0], (T, 1)))
        >>> position = np.stack([x, y], -1)[:, None]
        >>> visible = (np.arange(T) < 6)[:, None]
        >>> sign = np.where((np.arange(T) + 2) // 5 % 2 == 0, 1.0, -1.0)[:, None]  # clock phase 2
        >>> v = posterior_action_values(position, visible, np.ones_like(visible), sign)
        >>> v[8].round(2).tolist() == [0, 0, 0, 0, 0, 0, 1.0, 0, 0]  # step 8: sign +1, edge 5 (action 6)
        True
    """
    from .envs.branching_sprites import NUM_EDGES, SPEED, SPLIT_X

    position = np.asarray(position, dtype=np.float64)
    visible, present = np.asarray(visible, dtype=bool), np.asarray(present, dtype=bool)
    sign = np.asarray(sign, dtype=np.float64)
    if position.ndim < 3 or position.shape[-1] != 2:
        raise ValueError(f"position must be [..., T, J, 2], got shape {position.shape}")
    for name, value in (("visible", visible), ("present", present), ("sign", sign)):
        if value.shape != position.shape[:-1]:
            raise ValueError(f"{name} must have shape {position.shape[:-1]} (position's without the last axis), "
                             f"got {value.shape}")
    if not present.all():
        raise ValueError("posterior_action_values is exact for the game, where every sprite is present from "
                         "step 0; present is False somewhere")
    lead, (T, J) = position.shape[:-3], position.shape[-3:-1]
    pos, vis, sgn = position.reshape(-1, T, J, 2), visible.reshape(-1, T, J), sign.reshape(-1, T, J)
    B = pos.shape[0]
    # colour: hypotheses (phase, s0); the sign at t is s0 (-1)^floor((phase + t) / 5)
    phase = np.arange(5)[:, None]
    s0 = np.array([1.0, -1.0])[None, :]
    t_axis = np.arange(T)
    flips = ((phase[..., None] + t_axis) // 5) % 2  # [5, 1, T]
    hyp = s0[..., None] * np.where(flips == 0, 1.0, -1.0)  # [5, 2, T]
    consistent = np.ones((B, J, 5, 2), dtype=bool)
    # where: the last sighting's x and the branch bits known then (-1 unknown, 0 up, 1 down)
    last_x = np.full((B, J), np.nan)
    last_t = np.full((B, J), -1)
    bits = np.full((B, J, 3), -1)
    edges = np.arange(NUM_EDGES)
    edge_bits = np.stack([(edges >> 2) & 1, (edges >> 1) & 1, edges & 1], -1)  # [8, 3]
    out = np.zeros((B, T, 1 + NUM_EDGES))
    for t in range(T):
        seen = vis[:, t]  # [B, J]
        if seen.any():
            match = hyp[None, None, :, :, t] == np.sign(sgn[:, t])[..., None, None]  # [B, J, 5, 2]
            consistent = np.where(seen[..., None, None], consistent & match, consistent)
            x = pos[:, t, :, 0]
            bits = np.where(seen[..., None], read_branch_bits(x, pos[:, t, :, 1]), bits)
            last_x = np.where(seen, x, last_x)
            last_t = np.where(seen, t, last_t)
        hidden = ~vis[:, t] & (last_t >= 0)
        if not hidden.any():
            continue
        steps = t - last_t  # >= 1 where hidden
        x_now = last_x + SPEED * steps
        wrapped = x_now >= 1.0
        x_now = np.where(wrapped, x_now - 2.0 * np.floor((x_now + 1.0) / 2.0), x_now)
        crossed_since = (last_x[..., None] < SPLIT_X) | wrapped[..., None]  # [B, J, 3]: drawn after the sighting
        b_now = np.where(crossed_since, -1, bits)
        p_bit = np.where(b_now[..., None, :] < 0, 0.5, (b_now[..., None, :] == edge_bits).astype(float))  # [B, J, 8, 3]
        p_edge = p_bit.prod(-1) * (hidden & (x_now >= SPLIT_X[-1]))[..., None]  # [B, J, 8]
        n = consistent.sum((-1, -2))  # [B, J]
        mean_sign = (consistent * hyp[None, None, :, :, t]).sum((-1, -2)) / np.maximum(n, 1)
        out[:, t, 1:] = (p_edge * mean_sign[..., None]).sum(1)
    return out.reshape(lead + (T, 1 + NUM_EDGES))


def truth_episodes(num_episodes: int, *, seed: int, max_steps: int = 100) -> dict:
    """Whole episodes of the game's ground truth, in numpy (the env itself, no TorchRL; action 0 every
    step, which changes nothing in the world): ``position [E, T, J, 2]``, ``visible``, ``present``,
    ``sign [E, T, J]`` (the inputs of :func:`posterior_action_values`) and ``reward [E, T, 9]``, every
    action's reward by the game's rule. Episode e is reset with seed ``seed + e``."""
    from .envs.branching_sprites import REWARD_TABLE, BranchingSpritesEnv, reward_vector

    names = ("position", "visible", "present", "sign", "reward")
    out = {k: [] for k in names}
    for e in range(num_episodes):
        env = BranchingSpritesEnv("game", max_steps=max_steps)
        _, info = env.reset(seed=seed + e)
        ep = {k: [] for k in names}
        for _ in range(max_steps):
            ep["position"].append(info["gt_position"])
            ep["visible"].append(info["gt_visible"])
            ep["present"].append(info["gt_present"])
            ep["sign"].append(REWARD_TABLE[info["gt_color"]])
            ep["reward"].append(reward_vector(info["gt_visible"], info["gt_present"], info["gt_edge"], info["gt_color"]))
            _, _, _, _, info = env.step(0)
        env.close()
        for k in names:
            out[k].append(np.array(ep[k]))
    return {k: np.array(v) for k, v in out.items()}


def oracle_pieces(oracle: torch.Tensor) -> tuple[np.ndarray, ...]:
    """``(position, visible, present, sign)`` of :data:`ORACLE` features ``[..., J * 14]`` (the
    inputs of :func:`posterior_action_values`)."""
    o = np.asarray(oracle.detach().cpu().numpy() if torch.is_tensor(oracle) else oracle, dtype=np.float64)
    o = o.reshape(o.shape[:-1] + (-1, ORACLE_FEATURES_PER_SPRITE))
    return o[..., 0:2], o[..., 2] > 0.5, o[..., 3] > 0.5, o[..., 4]


def greedy_posterior_rewards(oracle, action_rewards_) -> np.ndarray:
    """Episode rewards ``[E]`` of acting each step on the argmax of :func:`posterior_action_values`
    (ties: the lowest action, so 0 when nothing is expected to pay), from whole episodes'
    :data:`ORACLE` features ``[E, T, J * 14]`` and :data:`ACTION_REWARDS` ``[E, T, 9]``. The game's
    actions change nothing in the world, so this equals playing that policy live."""
    values = posterior_action_values(*oracle_pieces(oracle))
    truth = np.asarray(action_rewards_.detach().cpu().numpy() if torch.is_tensor(action_rewards_) else action_rewards_)
    action = values.argmax(-1)
    return np.take_along_axis(truth, action[..., None], -1)[..., 0].sum(-1)


@torch.no_grad()
def play(policy, env: EnvBase, *, max_steps: int) -> list[float]:
    """One episode per env of ``env`` (a batched env of the game, ``max_steps`` its episode length)
    with ``policy``; returns each episode's total reward."""
    td = env.rollout(max_steps, policy, auto_reset=True, break_when_any_done=False)
    return [float(r) for r in td["next", "reward"].reshape(td.shape[0], -1).sum(-1)]


# ----------------------------------------------------------------------------------- belief cache
def _cached_belief(belief: TensorDictBase) -> TensorDict:
    files = belief.get(keys.FILES)
    return TensorDict({keys.FILES: TensorDict({k: files.get(k) for k in CACHED_FILE_FIELDS},
                                              batch_size=files.batch_size),
                       keys.LOG_WEIGHTS: belief.get(keys.LOG_WEIGHTS)}, batch_size=belief.batch_size)


def _episode_steps(rollout: TensorDictBase, *, belief: bool, pixels: bool) -> TensorDict:
    """A rollout ``[B, T]`` -> what the cache stores ``[B, T + 1]`` (the T + 1 observations)."""
    def both(key, fn=lambda v: v):
        return torch.cat((fn(rollout.get(key)), fn(rollout.get(("next", key)))[:, -1:]), 1)

    out = {ORACLE: both(ORACLE), ACTION_REWARDS: both(ACTION_REWARDS)}
    if belief:
        out[keys.BELIEF] = torch.cat((_cached_belief(rollout.get(keys.BELIEF)),
                                      _cached_belief(rollout.get(("next", keys.BELIEF)))[:, -1:]), 1)
    if pixels:
        out[PIXELS] = both(PIXELS)
    return TensorDict(out, batch_size=rollout.shape[:1] + (rollout.shape[1] + 1,))


def make_game_env(model=None, *, num_envs: int = 4, num_particles: int = 10, seed: int = 0, max_steps: int = 100,
                  observable: bool = False, batched: str = "serial", filter_config=None):
    """The live game as an agent sees it, with the true state beside: ``TransformedEnv(batched env of
    the game with ground truth, Compose([SWBTransform(model, ...)], GameTruthTransform()))``; no
    ``SWBTransform`` when ``model`` is None. Seeded with ``seed`` (the envs and the transform). The
    caller closes it."""
    from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv

    from .envs import make_torchrl_env
    from .transform import SWBTransform

    if batched not in ("serial", "parallel"):
        raise ValueError(f"batched must be 'serial' or 'parallel', got {batched!r}")
    for name, value in (("num_envs", num_envs), ("num_particles", num_particles), ("max_steps", max_steps)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    image_size = 64 if model is None else model.config.image_size
    factory = functools.partial(make_torchrl_env, GAME_ID, ground_truth=True, image_size=image_size,
                                max_steps=max_steps, observable=observable)
    transforms = [] if model is None else [SWBTransform(model, num_particles=num_particles, seed=seed,
                                                         filter_config=filter_config)]
    env = TransformedEnv((SerialEnv if batched == "serial" else ParallelEnv)(num_envs, factory),
                         Compose(*transforms, GameTruthTransform()))
    try:
        env.set_seed(seed)
    except BaseException:
        env.close()
        raise
    return env


def record_belief_cache(path, model=None, *, num_episodes: int, num_particles: int = 10, observable: bool = False,
                        seed: int = 0, num_envs: int = 8, max_steps: int = 100, pixels: bool = False,
                        model_name: str | None = None, overwrite: bool = False, progress: bool = True) -> Path:
    """Filter ``num_episodes`` game episodes once and store what an agent reads, for :class:`CachedGameEnv`.

    The episodes come from :func:`make_game_env` (``num_envs`` envs, seeded with ``seed``; the
    constant action 0 is played, which changes nothing in the world), so the cache holds exactly
    what that live env shows for any actions: per episode ``[E, T + 1]`` the belief's encoder
    fields (:data:`CACHED_FILE_FIELDS` and ``log_weights``; absent when ``model`` is None),
    ``"oracle"``, ``"action_rewards"`` and, with ``pixels=True``, the frames.

    Written like a dataset (:mod:`torchrl_swb.data`): into a hidden ``.NAME.partial-PID`` folder,
    ``cache.json`` last, renamed at the end; nothing half-written looks complete.

    Args:
        path: target folder; must not exist unless ``overwrite=True``.
        model: the frozen world model (``SWBWorldModel``; a model reading actions is refused, its
            belief would depend on the policy), or None for a cache of the true state only.

    Keyword Args:
        num_episodes: E (rounded up to a multiple of ``num_envs`` while filtering, E stored).
        num_particles: K of the belief. observable: the fully observable game (hidden sprites hollow).
        model_name: written into ``cache.json`` (which model the belief comes from).

    Raises:
        ValueError: for a bad count, an existing ``path`` without ``overwrite``, or a model that
            reads actions.
    """
    from tqdm.auto import tqdm

    for name, value in (("num_episodes", num_episodes), ("num_envs", num_envs)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if model is not None and getattr(model.config, "num_actions", 0):
        raise ValueError(f"model reads actions (num_actions={model.config.num_actions}): its belief depends on "
                         "the policy, so it cannot be cached")
    path = Path(path)
    if path.exists() and not overwrite:
        raise ValueError(f"path {str(path)!r} exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, names=[path.name])
    partial = path.parent / f".{path.name}.partial-{os.getpid()}"
    if partial.exists():
        shutil.rmtree(partial)
    env = make_game_env(model, num_envs=num_envs, num_particles=num_particles, seed=seed, max_steps=max_steps,
                        observable=observable)
    storage, done = None, 0
    bar = tqdm(total=num_episodes, desc="belief cache", unit="episode", disable=not progress)
    policy = _ConstantAction(num_envs)
    try:
        with torch.no_grad():
            for _ in range(math.ceil(num_episodes / num_envs)):
                rollout = env.rollout(max_steps, policy, auto_reset=True, break_when_any_done=False)
                steps = _episode_steps(rollout, belief=model is not None, pixels=pixels)
                if storage is None:
                    storage = steps[0].expand(num_episodes, *steps.shape[1:]).memmap_like(prefix=partial)
                n = min(num_envs, num_episodes - done)
                storage[done:done + n] = steps[:n]
                done += n
                bar.update(n)
    finally:
        bar.close()
        env.close()
    meta = {"version": CACHE_VERSION, "complete": True, "env_id": GAME_ID, "num_episodes": num_episodes,
            "max_steps": max_steps, "num_envs": num_envs, "seed": seed, "observable": bool(observable),
            "num_particles": num_particles if model is not None else None, "belief": model is not None,
            "pixels": bool(pixels), "model": model_name}
    (partial / CACHE_META).write_text(json.dumps(meta, indent=2))
    return publish_folder(partial, path)


class _ConstantAction(TensorDictModuleBase):
    def __init__(self, num_envs: int):
        super().__init__()
        self.in_keys, self.out_keys, self.num_envs = [], ["action"], num_envs

    def forward(self, tensordict):
        tensordict.set("action", torch.zeros(tensordict.batch_size, dtype=torch.int64))
        return tensordict


def cache_meta(path) -> dict:
    """The ``cache.json`` of a complete cache folder.

    Raises:
        FileNotFoundError: no cache at ``path``. ValueError: incomplete or of another version.
    """
    return folder_meta(path, meta_file=CACHE_META, version=CACHE_VERSION, what="belief cache")


def load_belief_cache(path, *, in_memory: bool = False) -> TensorDict:
    """A cache as a TensorDict ``[E, T + 1]`` (memory-mapped; ``in_memory=True`` reads it into RAM).
    Never unpickles: a folder with pickled entries is refused."""
    meta = cache_meta(path)
    td = load_tensor_folder(path, (meta["num_episodes"], meta["max_steps"] + 1), what="belief cache")
    return td.clone() if in_memory else td


class CachedGameEnv(EnvBase):
    """The Branching Sprites Game replayed from a belief cache (:func:`record_belief_cache`).

    Each env of the batch plays one cached episode at a time: its observations are the cached ones
    (``"belief"``, ``"oracle"``, ``"action_rewards"``, ``"pixels"``, whichever the cache holds) and
    the reward of action a at step t is ``action_rewards[t, a]``, the game's own rule on the state
    the agent acted in. Episodes are truncated after the cache's ``max_steps`` steps, like the game.
    With the same seeds and actions, the first ``num_envs`` episodes of ``order="sequential"``
    equal those of the live env the cache was recorded from, bit for bit (tests/test_game.py).

    Args:
        cache: a cache folder or a loaded cache TensorDict ``[E, T + 1]``.

    Keyword Args:
        num_envs: B, episodes played side by side.
        order: ``"random"`` (each reset draws the next episode of a seeded permutation, renewed when
            used up) or ``"sequential"`` (env b starts with episode b, then b + B, ...).
        seed: seeds the episode order (also ``set_seed``).
        num_episodes: play only the cache's first ``num_episodes`` episodes (default all), so rows
            whose caches hold different counts train on the same episodes.
        in_memory: read a folder's cache into RAM.

    Raises:
        ValueError: a bad ``num_envs`` / ``order`` / ``num_episodes``, or more envs than episodes.
    """

    def __init__(self, cache, *, num_envs: int = 4, order: str = "random", seed: int = 0,
                 num_episodes: int | None = None, in_memory: bool = False):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if order not in ("random", "sequential"):
            raise ValueError(f"order must be 'random' or 'sequential', got {order!r}")
        data = cache if isinstance(cache, TensorDictBase) else load_belief_cache(cache, in_memory=in_memory)
        if data.batch_dims != 2 or data.shape[1] < 2:
            raise ValueError(f"cache must be a TensorDict [E, T + 1] with T >= 1, got batch {tuple(data.shape)}")
        if num_episodes is not None:
            if isinstance(num_episodes, bool) or not isinstance(num_episodes, int) or not 1 <= num_episodes <= data.shape[0]:
                raise ValueError(f"num_episodes must be an int in [1, {data.shape[0]}] (the cache's episodes), "
                                 f"got {num_episodes!r}")
            data = data[:num_episodes]
        E = data.shape[0]
        if num_envs > E:
            raise ValueError(f"num_envs={num_envs} is more than the cache's {E} episodes")
        super().__init__(batch_size=torch.Size([num_envs]))
        self.data, self.order, self.max_steps = data, order, data.shape[1] - 1
        self.num_episodes = E
        step = data[0, 0]
        obs = make_composite_from_td(step.expand(num_envs).clone(), unsqueeze_null_shapes=False)
        self.observation_spec = obs
        self.action_spec = Categorical(NUM_ACTIONS, shape=(num_envs,), dtype=torch.int64)
        self.reward_spec = Unbounded((num_envs, 1), dtype=torch.float32)
        self.done_spec = Composite({k: Categorical(2, shape=(num_envs, 1), dtype=torch.bool)
                                    for k in ("done", "terminated", "truncated")}, shape=(num_envs,))
        self.episode = torch.zeros(num_envs, dtype=torch.int64)
        self.t = torch.zeros(num_envs, dtype=torch.int64)
        self._set_seed(seed)

    def _set_seed(self, seed):
        self.generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        self._queue, self._next_sequential = [], torch.arange(self.batch_size[0])
        return seed

    def _draw(self, b: int) -> int:
        if self.order == "sequential":
            e = int(self._next_sequential[b]) % self.num_episodes
            self._next_sequential[b] += self.batch_size[0]
            return e
        if not self._queue:
            self._queue = torch.randperm(self.num_episodes, generator=self.generator).tolist()
        return self._queue.pop()

    def _observe(self) -> TensorDict:
        return self.data[self.episode, self.t].clone()

    def _reset(self, tensordict=None, **kwargs):
        B = self.batch_size[0]
        mask = torch.ones(B, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(B)
        for b in torch.nonzero(mask).flatten().tolist():
            self.episode[b], self.t[b] = self._draw(b), 0
        out = self._observe()
        zeros = torch.zeros(B, 1, dtype=torch.bool)
        out.update({"done": zeros, "terminated": zeros.clone(), "truncated": zeros.clone()})
        return out

    def _step(self, tensordict):
        action = tensordict.get("action").reshape(-1).long()
        if bool(((action < 0) | (action >= NUM_ACTIONS)).any()):
            raise ValueError(f"action must be ints in [0, {NUM_ACTIONS - 1}], got {action.tolist()}")
        rewards = self.data.get(ACTION_REWARDS)[self.episode, self.t]  # [B, 9]
        reward = rewards.gather(-1, action.unsqueeze(-1))
        self.t = self.t + 1
        out = self._observe()
        truncated = (self.t >= self.max_steps).unsqueeze(-1)
        out.update({"reward": reward, "done": truncated, "terminated": torch.zeros_like(truncated),
                    "truncated": truncated.clone()})
        return out
