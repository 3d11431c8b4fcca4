"""Planner policies on the belief: random shooting and MCTS-lite (paper §6.2.2).

Both are TensorDict modules (in: ``"belief"``, out: ``"action"``), so a stock TorchRL collector or
``env.rollout`` runs them over ``TransformedEnv(env, SWBTransform(model))`` like any policy. Both
simulate futures in a *simulator*:

- :class:`BeliefSimulator`: the learned world model through :class:`~torchrl_swb.imagination.ImaginationEnv`.
  A future starts from one particle drawn by the belief's weights (the root is a chance node over
  the particles), so a belief of K particles and one of a single particle get the same number of
  simulated futures: K changes where the futures start, not how many there are (the paper keeps
  "the number of simulated futures same for all K").
- :class:`TrueSimulator`: copies of the real env's current world (``env.simulation(seed)``,
  :class:`~torchrl_swb.envs._common.Simulation`), each drawing its own randomness: what a perfect
  world model would give at the same budget (the ceiling row). It reads the env it is given, so it
  runs only in the env's process.

:class:`RandomShootingPlanner` spreads ``num_futures`` futures evenly over the first actions; each
future takes that action and then uniform random actions to ``depth`` steps; it acts on the first
action with the highest mean discounted reward. :class:`MCTSPlanner` ("MCTS-lite") spends the same
``num_futures`` simulations on a UCT tree over the first ``tree_depth`` action levels (UCB1 on
returns normalised to [0, 1] among siblings, unvisited children first, simulations run in waves of
``wave`` futures with the wave's pending visits counted in the selection), random rollouts below
the tree to the same depth, and acts on the first action of the highest mean return (the "max
child"; the "robust child", most visits, needs more simulations than a planner gets here: on the
two-step trap world of the tests, 64 simulations visit both first actions about equally while their
means already differ by 1.1).

Example:
    >>> import torch
    >>> from torchrl_swb import SWBConfig, SWBWorldModel
    >>> from torchrl_swb.imagination import ImaginationEnv
    >>> from torchrl_swb.planner import BeliefSimulator, RandomShootingPlanner
    >>> from torchrl_swb.reward import RewardHead
    >>> model = SWBWorldModel(SWBConfig.tiny(num_actions=3))
    >>> imagine = ImaginationEnv(model, RewardHead.for_model(model, 3), num_actions=3, seed=0)
    >>> planner = RandomShootingPlanner(BeliefSimulator(imagine), num_actions=3, num_futures=12, depth=4, seed=0)
    >>> from tensordict import TensorDict
    >>> td = TensorDict({"belief": model.init_belief((2,), 5)}, batch_size=[2])
    >>> planner(td)["action"].shape
    torch.Size([2])
"""
from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from . import keys
from .imagination import ImaginationEnv

__all__ = ["BeliefSimulator", "TrueSimulator", "RandomShootingPlanner", "MCTSPlanner"]


def _positive_int(name: str, v, lo: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
    return int(v)


class BeliefSimulator:
    """Futures in the learned world model (module docstring). ``env``: an :class:`ImaginationEnv`."""

    def __init__(self, env: ImaginationEnv):
        if not isinstance(env, ImaginationEnv):
            raise TypeError(f"env must be an ImaginationEnv, got {type(env).__name__}")
        self.env = env
        self.num_actions = int(env.action_spec.space.n)

    def start(self, belief: TensorDict, num: int, generator: torch.Generator) -> TensorDict:
        """``num`` futures of one belief ``[K]``: particles drawn by weight, each a belief ``[num, 1]``."""
        if belief.batch_dims != 1:
            raise ValueError(f"belief must be one env's belief [K], got batch {tuple(belief.batch_size)}")
        w = torch.softmax(belief[keys.LOG_WEIGHTS].float(), -1)
        # the search runs on the host (its generator is a CPU one); the draw's indices go back to the belief
        idx = torch.multinomial(w.cpu(), num, replacement=True, generator=generator).to(w.device)
        state = belief[idx].unsqueeze(-1).clone()  # [num, 1]
        state[keys.LOG_WEIGHTS] = torch.zeros_like(state[keys.LOG_WEIGHTS])
        return self.env.reset(TensorDict({keys.BELIEF: state}, batch_size=[num]))

    def step(self, state: TensorDict, actions: torch.Tensor):
        """``(state', reward [num], done [num])`` after ``actions [num]``."""
        state = state.clone(False)
        state["action"] = actions
        out = self.env.step(state)["next"]
        # the search runs on the host: its rewards and flags come back there (one copy per step)
        return out, out["reward"].squeeze(-1).cpu(), out["done"].squeeze(-1).cpu()


class TrueSimulator:
    """Futures in copies of the real env (module docstring). ``env``: the gymnasium env the agent
    acts in (its ``unwrapped.simulation(seed)`` makes a copy of its current world)."""

    def __init__(self, env):
        core = getattr(env, "unwrapped", env)
        if not hasattr(core, "simulation"):
            raise TypeError(f"env must provide simulation(seed) (the Maze and Food Chase envs do), got {type(core).__name__}")
        self.core = core
        self.num_actions = int(core.action_space.n)

    def start(self, belief, num: int, generator: torch.Generator):
        seeds = torch.randint(2**31 - 1, (num,), generator=generator).tolist()
        return [self.core.simulation(seed=s) for s in seeds]

    def step(self, state, actions: torch.Tensor):
        out = [sim.step(int(a)) for sim, a in zip(state, actions.tolist())]
        reward = torch.tensor([o[0] for o in out], dtype=torch.float32)
        done = torch.tensor([o[1] for o in out], dtype=torch.bool)
        return state, reward, done


class _Planner(TensorDictModuleBase):
    def __init__(self, simulator, *, num_actions: int, num_futures: int, depth: int, gamma: float, seed: int | None):
        super().__init__()
        if not isinstance(simulator, (BeliefSimulator, TrueSimulator)):
            raise TypeError(f"simulator must be a BeliefSimulator or a TrueSimulator, got {type(simulator).__name__}")
        self.simulator = simulator
        self.num_actions = _positive_int("num_actions", num_actions)
        if simulator.num_actions != self.num_actions:
            raise ValueError(f"the simulator has {simulator.num_actions} actions but num_actions is {num_actions}")
        self.num_futures = _positive_int("num_futures", num_futures)
        self.depth = _positive_int("depth", depth)
        if not 0 <= float(gamma) <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        self.gamma = float(gamma)
        self.generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        self.in_keys, self.out_keys = [keys.BELIEF], ["action"]
        self.last_scores = None  # per first action, of the last decision (for pictures and tests)
        #: with ``record = True`` (a BeliefSimulator only), the last decision's imagined futures:
        #: ``(first actions [F], file positions [F, depth, N, 2], active [F, depth, N])``
        self.record, self.last_futures = False, None

    def _record(self, first: torch.Tensor, states: list) -> None:
        if self.record and isinstance(self.simulator, BeliefSimulator):
            files = [st[keys.BELIEF, keys.FILES] for st in states]  # each [F, 1, N]
            self.last_futures = (first.clone(), torch.stack([f[keys.POSITION][:, 0] for f in files], 1),
                                 torch.stack([f[keys.ID][:, 0] > 0 for f in files], 1))

    def _rollout(self, belief, first: torch.Tensor) -> torch.Tensor:
        """Discounted returns ``[F]`` of futures taking ``first [F]``, then uniform random actions to ``depth``."""
        F = first.shape[0]
        sim = self.simulator
        state = sim.start(belief, F, self.generator)
        ret = torch.zeros(F)
        alive = torch.ones(F, dtype=torch.bool)
        a = first
        states = []
        for d in range(self.depth):
            state, r, done = sim.step(state, a)
            states.append(state)
            ret += alive.float() * (self.gamma ** d) * r
            alive &= ~done
            a = torch.randint(self.num_actions, (F,), generator=self.generator)
        self._record(first, states)
        return ret

    def plan(self, belief: TensorDict) -> int:
        raise NotImplementedError

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        belief = tensordict.get(keys.BELIEF, None)
        if belief is None:
            if isinstance(self.simulator, TrueSimulator):
                batch = tuple(tensordict.batch_size)
                acts = [self.plan(None) for _ in range(int(np.prod(batch)) if batch else 1)]
                tensordict.set("action", torch.tensor(acts, dtype=torch.long).reshape(batch))
                return tensordict
            raise KeyError(f"the planner reads {keys.BELIEF!r} (SWBTransform writes it); the tensordict has "
                           f"{sorted(map(str, tensordict.keys()))}")
        batch = tuple(belief.batch_size[:-1])
        flat = belief.reshape(-1, belief.batch_size[-1])
        acts = torch.tensor([self.plan(flat[i]) for i in range(flat.shape[0])], dtype=torch.long)
        tensordict.set("action", acts.reshape(batch))
        return tensordict


class RandomShootingPlanner(_Planner):
    """Random shooting over the first action (module docstring; the paper's planner).

    Args:
        simulator: a :class:`BeliefSimulator` or a :class:`TrueSimulator`.

    Keyword Args:
        num_actions: A.
        num_futures: simulated futures per decision, spread evenly over the A first actions
            (``num_futures // A`` each; must be >= A). Held equal across K.
        depth: steps per future (the first action included).
        gamma: discount of the predicted rewards.
        seed: the planner's draws (particles, random actions).
    """

    def __init__(self, simulator, *, num_actions: int, num_futures: int = 100, depth: int = 10, gamma: float = 0.95,
                 seed: int | None = 0):
        super().__init__(simulator, num_actions=num_actions, num_futures=num_futures, depth=depth, gamma=gamma,
                         seed=seed)
        if self.num_futures < self.num_actions:
            raise ValueError(f"num_futures must be >= num_actions = {self.num_actions}, got {num_futures}")

    def plan(self, belief) -> int:
        A, per = self.num_actions, self.num_futures // self.num_actions
        first = torch.arange(A).repeat_interleave(per)
        ret = self._rollout(belief, first).view(A, per)
        self.last_scores = ret.mean(-1)
        best = self.last_scores.max()
        ties = torch.nonzero(self.last_scores >= best - 1e-6).flatten()
        return int(ties[torch.randint(len(ties), (1,), generator=self.generator)])


class MCTSPlanner(_Planner):
    """MCTS-lite: UCT over the first ``tree_depth`` action levels (module docstring).

    Args:
        simulator: a :class:`BeliefSimulator` or a :class:`TrueSimulator`.

    Keyword Args:
        num_actions: A.
        num_futures: simulations per decision (the same budget as random shooting's futures).
        depth: steps per simulation (tree levels + random rollout).
        gamma: discount.
        tree_depth: action levels in the tree (default 2; <= depth).
        exploration: the UCB1 constant c on returns normalised among siblings (default 1.0).
        wave: simulations run together (default 16); a larger wave is faster and less adaptive.
        seed: the planner's draws.
    """

    def __init__(self, simulator, *, num_actions: int, num_futures: int = 100, depth: int = 10, gamma: float = 0.95,
                 tree_depth: int = 2, exploration: float = 1.0, wave: int = 16, seed: int | None = 0):
        super().__init__(simulator, num_actions=num_actions, num_futures=num_futures, depth=depth, gamma=gamma,
                         seed=seed)
        self.tree_depth = _positive_int("tree_depth", tree_depth)
        if self.tree_depth > self.depth:
            raise ValueError(f"tree_depth must be <= depth = {self.depth}, got {tree_depth}")
        if not float(exploration) >= 0:
            raise ValueError(f"exploration must be >= 0, got {exploration!r}")
        self.exploration = float(exploration)
        self.wave = _positive_int("wave", wave)

    def _select(self, stats: dict, pending: dict) -> tuple[int, ...]:
        path: tuple[int, ...] = ()
        for _ in range(self.tree_depth):
            n = np.array([stats.get(path + (a,), (0, 0.0))[0] + pending.get(path + (a,), 0) for a in range(self.num_actions)])
            unvisited = np.flatnonzero(n == 0)
            if len(unvisited):
                a = int(unvisited[int(torch.randint(len(unvisited), (1,), generator=self.generator))])
            else:
                q = np.array([stats[path + (b,)][1] / stats[path + (b,)][0] if path + (b,) in stats else 0.0
                              for b in range(self.num_actions)])
                lo, hi = q.min(), q.max()
                qn = (q - lo) / (hi - lo) if hi > lo else np.full_like(q, 0.5)
                ucb = qn + self.exploration * np.sqrt(math.log(n.sum()) / n)
                best = np.flatnonzero(ucb >= ucb.max() - 1e-12)
                a = int(best[int(torch.randint(len(best), (1,), generator=self.generator))])
            path = path + (a,)
            pending[path] = pending.get(path, 0) + 1
        return path

    def plan(self, belief) -> int:
        stats: dict[tuple[int, ...], tuple[int, float]] = {}  # path -> (visits, sum of returns from that node)
        done = 0
        while done < self.num_futures:
            W = min(self.wave, self.num_futures - done)
            pending: dict = {}
            paths = [self._select(stats, pending) for _ in range(W)]
            acts = torch.tensor(paths, dtype=torch.long)  # [W, L]
            rewards = self._rollout_rewards(belief, acts)  # [W, depth]
            disc = self.gamma ** torch.arange(self.depth, dtype=torch.float32)
            for i, path in enumerate(paths):
                for level in range(1, len(path) + 1):
                    # return from the node reached after `level` actions' parent: rewards from step level-1 on
                    g = float((rewards[i, level - 1:] * disc[: self.depth - level + 1]).sum())
                    n, s = stats.get(path[:level], (0, 0.0))
                    stats[path[:level]] = (n + 1, s + g)
            done += W
        visits = torch.tensor([stats.get((a,), (0, 0.0))[0] for a in range(self.num_actions)], dtype=torch.float32)
        q = torch.tensor([stats[(a,)][1] / stats[(a,)][0] if (a,) in stats else -math.inf
                          for a in range(self.num_actions)])
        self.last_scores = q
        self.last_visits = visits
        best = torch.nonzero(q >= q.max() - 1e-6).flatten()  # the highest mean return; ties: the most visited
        return int(best[visits[best].argmax()])

    def _rollout_rewards(self, belief, tree: torch.Tensor) -> torch.Tensor:
        """Per-step rewards ``[W, depth]`` (0 after a termination) of futures following ``tree [W, L]``."""
        W = tree.shape[0]
        sim = self.simulator
        state = sim.start(belief, W, self.generator)
        out = torch.zeros(W, self.depth)
        alive = torch.ones(W, dtype=torch.bool)
        states = []
        for d in range(self.depth):
            a = tree[:, d] if d < tree.shape[1] else torch.randint(self.num_actions, (W,), generator=self.generator)
            state, r, dn = sim.step(state, a)
            states.append(state)
            out[:, d] = alive.float() * r
            alive &= ~dn
        self._record(tree[:, 0], states)  # the last wave's futures
        return out
