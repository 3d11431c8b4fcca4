"""Imagination env: a TorchRL env whose state is a belief and whose step is the learned prior.

``ImaginationEnv`` is a :class:`~torchrl.envs.ModelBasedEnvBase` (not batch-locked): it resets from
the ``"belief"`` entry that :class:`~torchrl_swb.transform.SWBTransform` writes (or from an empty
belief), and a step moves every particle one prior step under the action
(:meth:`SWBWorldModel.generate <torchrl_swb.model.SWBWorldModel.generate>` without drawing frames)
and pays the reward head's prediction, weighed by the particles' weights (paper §6.2.2: planning
by imagined futures). Any leading batch works: a planner steps ``[candidates, futures]`` beliefs at
once. The world model and the head are frozen (``no_grad``).

Example:
    >>> import torch
    >>> from torchrl.envs import check_env_specs
    >>> from torchrl_swb import SWBConfig, SWBWorldModel
    >>> from torchrl_swb.imagination import ImaginationEnv
    >>> from torchrl_swb.reward import RewardHead
    >>> model = SWBWorldModel(SWBConfig.tiny(num_actions=3))
    >>> env = ImaginationEnv(model, RewardHead.for_model(model, 3), num_actions=3, num_particles=2, seed=0)
    >>> check_env_specs(env)
    >>> td = env.reset(env.fake_tensordict().expand(5).clone())   # 5 imagined futures at once
    >>> td["action"] = torch.randint(3, (5,))
    >>> env.step(td)["next", "reward"].shape
    torch.Size([5, 1])
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import ModelBasedEnvBase

from . import keys
from .reward import RewardHead

__all__ = ["BeliefTransition", "ImaginationEnv"]


class BeliefTransition(TensorDictModuleBase):
    """``(belief, action) -> (belief', reward)``: one prior step of every particle and the weighted
    predicted reward (the world model of :class:`ImaginationEnv`)."""

    def __init__(self, model, reward_head: RewardHead, *, generator: torch.Generator | None = None):
        super().__init__()
        self.in_keys = [keys.BELIEF, "action"]
        self.out_keys = [keys.BELIEF, "reward"]
        self.model, self.reward_head, self.generator = model, reward_head, generator

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        belief = tensordict[keys.BELIEF]
        action = tensordict["action"]
        if action.dim() > belief.batch_dims - 1:  # [*B, 1] categorical or [*B, A] one-hot -> index [*B]
            action = action.argmax(-1) if action.shape[-1] > 1 else action.squeeze(-1)
        action = action.long().to(belief.device)
        uses = self.model.config.num_actions > 0
        nb, _ = self.model.generate(belief, 1, action.unsqueeze(-1) if uses else None, generator=self.generator,
                                    render=False)
        nb = nb[(slice(None),) * (belief.batch_dims - 1) + (0,)]  # [*B, 1, K] -> [*B, K]
        r = self.reward_head.predict(self.model, belief, action, nb)  # [*B, K]
        w = torch.softmax(belief[keys.LOG_WEIGHTS], -1)
        tensordict.set(keys.BELIEF, nb)
        tensordict.set("reward", (w * r).sum(-1, keepdim=True))
        return tensordict


class ImaginationEnv(ModelBasedEnvBase):
    """A TorchRL env over a world model's belief (module docstring).

    Args:
        model: the world model (SWB or AESMC), frozen and put in eval mode.
        reward_head: a :class:`~torchrl_swb.reward.RewardHead` for that model.

    Keyword Args:
        num_actions: A, the discrete actions of the env the model was trained on.
        num_particles: K of the belief a reset builds when it is given none (default 10).
        seed: seeds the prior's draws (``None``: torch's global generator).
        device: torch device of the specs (default cpu).

    A reset with a ``"belief"`` entry in its input starts from that belief (any leading batch, any
    K); without one it starts from ``model.init_belief`` of the env's batch. The env never ends an
    episode by itself (``done`` is False); cap rollouts with ``max_steps``.
    """

    def __init__(self, model, reward_head: RewardHead, *, num_actions: int, num_particles: int = 10,
                 seed: int | None = None, device="cpu", batch_size=None):
        if isinstance(num_actions, bool) or not isinstance(num_actions, int) or num_actions < 1:
            raise ValueError(f"num_actions must be an int >= 1, got {num_actions!r}")
        if reward_head.num_actions != num_actions:
            raise ValueError(f"reward_head takes {reward_head.num_actions} actions but num_actions is {num_actions}")
        m_actions = model.config.num_actions
        if m_actions not in (0, num_actions):
            raise ValueError(f"the model takes {m_actions} actions but num_actions is {num_actions}")
        if isinstance(num_particles, bool) or not isinstance(num_particles, int) or num_particles < 1:
            raise ValueError(f"num_particles must be an int >= 1, got {num_particles!r}")
        model.eval()
        reward_head.eval()
        dev = next(model.parameters()).device  # the prior draws where the model is
        self._generator = None if seed is None else torch.Generator(device=dev).manual_seed(int(seed))
        transition = BeliefTransition(model, reward_head, generator=self._generator)
        super().__init__(transition, device=device, batch_size=batch_size)
        self.model, self.num_particles = model, num_particles
        B = tuple(self.batch_size)
        from .transform import _spec_like

        self.observation_spec = Composite({keys.BELIEF: _spec_like(model.init_belief(B, num_particles), device)},
                                          shape=B)
        self.action_spec = Categorical(num_actions, shape=B, dtype=torch.long, device=device)
        self.reward_spec = Unbounded(B + (1,), device=device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and keys.BELIEF in tensordict.keys():
            belief = tensordict[keys.BELIEF].clone()
            batch = tuple(belief.batch_size[:-1])
        else:
            batch = tuple(tensordict.batch_size) if tensordict is not None else tuple(self.batch_size)
            belief = self.model.init_belief(batch, self.num_particles)
        out = TensorDict({keys.BELIEF: belief}, batch_size=batch, device=self.device)
        for key in self.full_done_spec.keys(True, True):
            out.set(key, torch.zeros(batch + (1,), dtype=torch.bool, device=self.device))
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            if self._generator is None:
                self._generator = torch.Generator(device=next(self.model.parameters()).device)
                self.world_model.generator = self._generator
            self._generator.manual_seed(int(seed))
