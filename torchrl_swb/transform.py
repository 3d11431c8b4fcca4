"""``SWBTransform``: a TorchRL env transform that turns pixels into a particle belief.

The transform keeps one belief per env in the tensordict (key ``"belief"``): it is initialised from
the first frame on reset and updated in ``_step`` from (belief_t, action_t, pixels_{t+1}) with the
world model's :meth:`~torchrl_swb.model.SWBWorldModel.filter_step`. The belief is declared in the
observation spec and in the full state spec (the pattern of TorchRL's ``RewardSum``), so
``check_env_specs`` passes and batched envs carry it. Put it **outside** a batched env:
``TransformedEnv(ParallelEnv(n, make_env), SWBTransform(model))`` runs the model once per step for
all envs in the trainer's process.

Example:
    >>> import functools, torch
    >>> from torchrl.envs import TransformedEnv, check_env_specs
    >>> from torchrl_swb import SWBConfig, SWBWorldModel
    >>> from torchrl_swb.envs import make_torchrl_env
    >>> from torchrl_swb.transform import SWBTransform
    >>> model = SWBWorldModel(SWBConfig.tiny())               # 32 x 32 images
    >>> env = TransformedEnv(make_torchrl_env("swb/BranchingSpritesGame-v0", image_size=32, max_steps=5),
    ...                      SWBTransform(model, num_particles=3, seed=0))
    >>> td = env.rollout(4)
    >>> td["belief", "log_weights"].shape, td["next", "belief", "files", "position"].shape
    (torch.Size([4, 3]), torch.Size([4, 3, 3, 2]))
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from . import keys
from .config import FilterConfig
from .model import SWBWorldModel


def _spec_like(td: TensorDictBase, device) -> Composite:
    """An unbounded Composite spec with the shapes and dtypes of ``td`` (nested)."""
    spec = Composite(shape=td.batch_size, device=device)
    for key, value in td.items():
        if isinstance(value, TensorDictBase):
            spec[key] = _spec_like(value, device)
        else:
            spec[key] = Unbounded(value.shape, dtype=value.dtype, device=device)
    return spec


class SWBTransform(Transform):
    """Maintain a Structured World Belief per env (paper §5: the belief is the agent's state).

    Args:
        model: a pretrained :class:`~torchrl_swb.model.SWBWorldModel`, or the unstructured
            baseline :class:`~torchrl_swb.baselines.aesmc.AESMCWorldModel` (its belief holds
            ``log_weights``, ``latent`` and ``hidden`` instead of ``files``).

    Keyword Args:
        num_particles: K at test time (default 10).
        num_files: N at test time (default: the model's).
        in_keys: the pixel key (one; default ``["pixels"]``), uint8 ``[*B, H, W, 3]``.
        out_key: where the belief goes (default ``"belief"``).
        action_key: the action read in ``_step`` when the model conditions on actions.
        alpha: resampling α of the filter (default 1: plain resampling).
        seed: seeds the transform's own generator (determinism); ``None`` = torch's global RNG.
        frozen: put the model in eval mode without gradients (default True).
        filter_config: the filter's inference settings, a :class:`~torchrl_swb.config.FilterConfig`
            (default: the model's own, ``model.filter_config``: a shipped model's are the ones
            chosen for its world). SWB models only.

    Raises:
        TypeError: if ``model`` is neither an SWBWorldModel nor an AESMCWorldModel.
        ValueError: for more than one in_key, a missing pixel key, or pixels whose shape or dtype
            the model cannot read (raised when the transform is attached to an env).
    """

    def __init__(self, model: SWBWorldModel, *, num_particles: int = 10, num_files: int | None = None,
                 in_keys: Sequence = ("pixels",), out_key=keys.BELIEF, action_key="action", alpha: float = 1.0,
                 seed: int | None = None, frozen: bool = True, filter_config: FilterConfig | None = None):
        from .baselines.aesmc import AESMCWorldModel

        if not isinstance(model, (SWBWorldModel, AESMCWorldModel)):
            raise TypeError(f"model must be an SWBWorldModel (or an AESMCWorldModel), got {type(model).__name__}")
        if isinstance(model, AESMCWorldModel) and (num_files is not None or filter_config is not None):
            raise ValueError("num_files and filter_config apply to SWB's object files; an AESMC belief has none")
        if filter_config is not None:
            model.belief_filter(filter_config)  # a FilterConfig this model can run (raises now, not at reset)
        in_keys = list(in_keys)
        if len(in_keys) != 1:
            raise ValueError(f"in_keys must name one pixel key, got {in_keys}")
        if not isinstance(num_particles, int) or num_particles < 1:
            raise ValueError(f"num_particles must be a positive int, got {num_particles!r}")
        super().__init__(in_keys=in_keys, out_keys=[out_key])
        self.model = model
        self.num_particles, self.num_files = num_particles, num_files
        self.action_key, self.alpha, self.frozen = action_key, alpha, frozen
        self.filter_config = filter_config
        self._filter_kwargs = {} if filter_config is None else {"filter_config": filter_config}
        self.generator = None if seed is None else torch.Generator().manual_seed(seed)
        if frozen:
            model.eval()
            model.requires_grad_(False)

    # ------------------------------------------------------------------------------ specs
    def _belief_spec(self, batch_size, device) -> Composite:
        with torch.no_grad():
            template = self.model.init_belief(tuple(batch_size), self.num_particles, self.num_files, **self._filter_kwargs)
        return _spec_like(template, device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        (pixel_key,) = self.in_keys
        if pixel_key not in observation_spec.keys(True):
            raise ValueError(f"SWBTransform: the env has no pixel key {pixel_key!r} (observation keys: "
                             f"{list(observation_spec.keys(True))}); set in_keys")
        pix = observation_spec[pixel_key]
        S = self.model.config.image_size
        batch = tuple(observation_spec.shape)
        if pix.dtype != torch.uint8 or tuple(pix.shape[len(batch):]) != (S, S, 3):
            raise ValueError(f"SWBTransform: {pixel_key!r} is {pix.dtype} {tuple(pix.shape[len(batch):])} but the "
                             f"model reads uint8 ({S}, {S}, 3) frames (its image_size is {S})")
        observation_spec[self.out_keys[0]] = self._belief_spec(observation_spec.shape, observation_spec.device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        state_spec[self.out_keys[0]] = self._belief_spec(input_spec.shape, input_spec.device)
        input_spec["full_state_spec"] = state_spec
        return input_spec

    # ---------------------------------------------------------------------------- filtering
    def _filter(self, belief, pixels, action):
        model = self.model
        model_device = next(model.parameters()).device
        a = action if model.config.num_actions > 0 else None
        with torch.set_grad_enabled(not self.frozen):
            new, _ = model.filter_step(belief.to(model_device), pixels.to(model_device),
                                       None if a is None else a.to(model_device), alpha=self.alpha,
                                       generator=self.generator, **self._filter_kwargs)
        return new.to(pixels.device)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # a fresh belief for the whole batch: TorchRL restores the envs that did not reset
        pixels = tensordict_reset.get(self.in_keys[0])
        batch = tuple(tensordict_reset.batch_size)
        device = next(self.model.parameters()).device
        belief = self.model.init_belief(batch, self.num_particles, self.num_files, **self._filter_kwargs).to(device)
        action = None
        if self.model.config.num_actions > 0:  # no action before the first frame: action 0
            action = torch.zeros(batch, dtype=torch.long, device=device)
        tensordict_reset.set(self.out_keys[0], self._filter(belief, pixels, action))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        belief = tensordict.get(self.out_keys[0])
        pixels = next_tensordict.get(self.in_keys[0])
        action = tensordict.get(self.action_key, None) if self.model.config.num_actions > 0 else None
        next_tensordict.set(self.out_keys[0], self._filter(belief, pixels, action))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "SWBTransform is a recursive filter: it needs the belief of the previous step, which only an env "
            "provides. Append it to an env (TransformedEnv(env, SWBTransform(model))) and roll the env out; "
            "beliefs stored in a replay buffer are already in its samples."
        )
