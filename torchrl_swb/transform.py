"""``SWBTransform``: a TorchRL env transform that turns pixels into a particle belief.

The transform keeps one belief per env in the tensordict (key ``"belief"``): it is initialised from
the first frame on reset and updated in ``_step`` from (belief_t, action_t, pixels_{t+1}) with the
world model's :meth:`~torchrl_swb.model.SWBWorldModel.filter_step`. The belief is declared in the
observation spec and in the full state spec (the pattern of TorchRL's ``RewardSum``), so
``check_env_specs`` passes and batched envs carry it. Put it **outside** a batched env:
``TransformedEnv(ParallelEnv(n, make_env), SWBTransform(model))`` runs the model in the trainer's
process.

Seeding and isolation (see :class:`SWBTransform`): ``env.set_seed(s)`` re-seeds the transform too,
and each env of a batch draws from its own generator, so an env's beliefs are those of a single-env
run of that env with its seed, whatever the other envs of the batch do.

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

import math
import numbers
from typing import Sequence

import torch
from tensordict import TensorDictBase
from torchrl._utils import seed_generator
from torchrl.data import Binary, Categorical, Composite, MultiCategorical, MultiOneHot, OneHot, Unbounded
from torchrl.envs import EnvBase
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


def env_seeds(seed: int, num_envs: int, static_seed: bool = False) -> list[int]:
    """The seeds TorchRL's ``SerialEnv`` / ``ParallelEnv`` give their ``num_envs`` (single) envs on
    ``set_seed(seed)``: env 0 gets ``seed``, env i + 1 what env i's ``set_seed`` returned
    (``torchrl._utils.seed_generator``; the same seed for all with ``static_seed``)."""
    seeds = [int(seed)]
    for _ in range(num_envs - 1):
        seeds.append(seeds[-1] if static_seed else seed_generator(seeds[-1]))
    return seeds


class _SeedHook:
    """``env.set_seed`` of the TransformedEnv that holds an :class:`SWBTransform`: the env's own
    ``set_seed`` (TorchRL 0.15's ``TransformedEnv.set_seed`` seeds the base env only), then the
    transform's :meth:`SWBTransform._set_seed` with the same arguments. Installed on the env's
    instance when the transform is attached; a plain object, so the env still pickles."""

    def __init__(self, env: EnvBase, transform: "SWBTransform", inner=None):
        self.env, self.transform, self.inner = env, transform, inner  # inner: an instance hook before this one

    def __call__(self, seed: int | None = None, static_seed: bool = False):
        if self.inner is not None:
            out = self.inner(seed, static_seed=static_seed)
        else:
            out = type(self.env).set_seed(self.env, seed, static_seed=static_seed)
        if self.transform._attached_env() is self.env:  # not if the transform has moved to another env
            self.transform._set_seed(seed, static_seed=static_seed)
        return out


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
        action_key: the action read in ``_step`` when the model conditions on actions
            (``num_actions > 0``; a model without actions ignores it).
        alpha: resampling α of the filter (default 1: plain resampling).
        seed: seeds the transform's generators (determinism); ``None`` = torch's global RNG until
            the env is seeded. See "Seeding" below.
        frozen: put the model in eval mode without gradients (default True).
        filter_config: the filter's inference settings, a :class:`~torchrl_swb.config.FilterConfig`
            (default: the model's own, ``model.filter_config``: a shipped model's are the ones
            chosen for its world). SWB models only.
        resize: read frames of any size (default False: the model's ``[S, S, 3]`` uint8 only, refused
            otherwise): each frame is cropped (``crop``) and area-resized to the model's S by
            :func:`torchrl_swb.external.model_frames` before the filter reads it, as the
            recording of a foreign env did (the env's own pixels are left as they are).
        layout: ``"hwc"`` (default, ``[*B, H, W, C]``) or ``"chw"`` (``[*B, C, H, W]``); with
            ``"chw"`` or ``resize=True`` the frames may be uint8 (0-255) or float (0-1), with 1,
            3 or 4 channels.
        crop: ``(top, left, height, width)`` taken before resizing, or ``None``.
        isolated: each env of a batch draws from its own generator (default; see "Isolation").
            ``False``: one batched ``filter_step`` per step with one shared generator, about 2-3x
            less filter time on CPU, but env i's draws then depend on the batch around it (its
            beliefs equal a single-env run's in distribution only).
        device: where the filter runs (e.g. ``"cuda"``): the model is moved there and the
            transform's generators are made there; the pixels and actions are copied to it and
            the beliefs come back on the pixels' device. ``None``: the model's device as it is.

    Seeding:
        ``env.set_seed(s)`` on the TransformedEnv that holds the transform (or on any env that
        seeds it) re-seeds the transform as well: env i of the batch then draws from its own
        generator, seeded ``seed + s_i`` (``seed`` the transform's, 0 if ``None``; taken modulo
        2**64), where ``s_i`` is the seed TorchRL gives env i: ``s`` for a single env, and for a
        ``SerialEnv`` / ``ParallelEnv`` of single envs the chain of :func:`env_seeds`. Before any
        ``set_seed``, the transform draws as if ``set_seed(0)`` had been called (with a ``seed``;
        with ``seed=None``, from torch's global RNG, one draw for the whole batch). With
        ``isolated=False`` one generator, ``self.generator``, seeded ``seed + s``, draws for all.
        ``set_seed(None)`` leaves the generators alone. Hence ``set_seed(s)`` then a rollout gives
        the same beliefs each time, and a new ``seed + s`` gives others.

    Isolation:
        Each env is filtered with its own generator (one ``filter_step`` per env), and a reset
        filters only the envs that reset; an env skipped by a partial step keeps its belief. So the
        beliefs of env i of a batched env are bit for bit those of a single-env run of the same env
        with the transform's ``seed`` and ``s_i``, through the resets of the other envs. (A single
        batched ``filter_step`` with one shared generator cannot promise this: env i's draws would
        depend on the batch size and on the other envs' resets.) The price: n ``filter_step`` calls
        of one env instead of one of n (measured 2.1x the filter time for 8 envs, K = 10, SWB
        sprites, one CPU thread; 3.2x for 4 envs of the tiny test model). ``isolated=False``, and
        subclasses that override ``_filter`` (:class:`~torchrl_swb.baselines.dvrl.DVRLTransform`,
        whose update replays one generator's states), keep one shared generator and a batched
        ``filter_step`` per step and per reset (a reset re-filters the whole batch; TorchRL keeps
        the beliefs of the envs that did not reset).

    Raises:
        TypeError: if ``model`` is neither an SWBWorldModel nor an AESMCWorldModel.
        ValueError: for more than one in_key; when the transform is attached to an env (the
            ``TransformedEnv`` is built, and again whenever its specs are computed): a missing
            pixel key, pixels whose shape or dtype the model cannot read, or an action space that
            does not fit the model (not a ``Categorical`` / ``OneHot`` of ``num_actions``
            actions); at a step, before the base env steps: an action the model cannot read
            (:meth:`~torchrl_swb.model.SWBWorldModel.onehot_action`).
    """

    def __init__(self, model: SWBWorldModel, *, num_particles: int = 10, num_files: int | None = None,
                 in_keys: Sequence = ("pixels",), out_key=keys.BELIEF, action_key="action", alpha: float = 1.0,
                 seed: int | None = None, frozen: bool = True, filter_config: FilterConfig | None = None,
                 isolated: bool = True, resize: bool = False, layout: str = "hwc", crop=None, device=None):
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
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral)):
            raise ValueError(f"seed must be an int or None, got {seed!r}")
        if not isinstance(isolated, bool):
            raise ValueError(f"isolated must be True or False, got {isolated!r}")
        if not isinstance(resize, bool):
            raise ValueError(f"resize must be True or False, got {resize!r}")
        if layout not in ("hwc", "chw"):
            raise ValueError(f"layout must be 'hwc' or 'chw', got {layout!r}")
        if crop is not None and not resize:
            raise ValueError("crop needs resize=True (a cropped frame is resized to the model's size)")
        super().__init__(in_keys=in_keys, out_keys=[out_key])
        if device is not None:  # the filter runs where the model is; beliefs come back on the pixels' device
            model.to(torch.device(device))
        self.resize, self.layout, self.crop = resize, layout, crop
        self._converts = resize or layout != "hwc"
        self.model = model
        self.num_particles, self.num_files = num_particles, num_files
        self.action_key, self.alpha, self.frozen = action_key, alpha, frozen
        self.filter_config = filter_config
        self._filter_kwargs = {} if filter_config is None else {"filter_config": filter_config}
        self.seed, self.isolated = None if seed is None else int(seed), isolated
        #: the shared generator (``seed + s``; a single env's; see "Seeding"), None = torch's global RNG
        self.generator = None if seed is None else self._new_generator().manual_seed(self._derived_seed(0))
        self._env_seed = None if seed is None else (0, False)  # (s, static_seed) the generators derive from
        self._env_generators: list[torch.Generator] | None = None  # one per env, built at the first use
        if frozen:
            model.eval()
            model.requires_grad_(False)

    # ---------------------------------------------------------------------------- seeding
    def _derived_seed(self, env_seed: int) -> int:
        return ((self.seed or 0) + int(env_seed)) % 2**64

    def _set_seed(self, seed: int | None, static_seed: bool = False) -> None:
        """Re-seed the transform from the env's seed (see "Seeding" in the class docstring).

        Called by ``env.set_seed(seed, static_seed)`` of the env that holds the transform; ``None``
        leaves the generators as they are."""
        if seed is None:
            return
        seed = int(seed)
        self._env_seed = (seed, bool(static_seed))
        self._env_generators = None  # rebuilt from the new seed at the next reset or step
        if self.generator is None or self.generator.device != self._model_device():
            self.generator = self._new_generator()
        self.generator.manual_seed(self._derived_seed(seed))  # in place: holders of self.generator follow

    def _model_device(self) -> torch.device:
        return next(self.model.parameters()).device

    def _new_generator(self) -> torch.Generator:
        """A generator on the model's device (the filter draws there: a CUDA model needs a CUDA one)."""
        return torch.Generator(device=self._model_device())

    def _draws_per_env(self) -> bool:
        """Per-env generators (``isolated``), unless torch's global RNG is in use (no seed yet) or a
        subclass draws its own way (it overrides ``_filter``)."""
        return self.isolated and self._env_seed is not None and type(self)._filter is SWBTransform._filter

    def _generators(self, batch: tuple[int, ...]) -> list[torch.Generator]:
        n = math.prod(batch)
        if self._env_generators is None or len(self._env_generators) != n:
            seed, static = self._env_seed
            if batch == ():  # a single env: the shared generator is its own
                self._env_generators = [self.generator]
            else:
                self._env_generators = [self._new_generator().manual_seed(self._derived_seed(s))
                                        for s in env_seeds(seed, n, static)]
        return self._env_generators

    # ------------------------------------------------------------------------- attaching
    def _attached_env(self) -> EnvBase | None:
        """The env that holds this transform (through Composes), None when it is not attached."""
        ref = self.__dict__.get("_container")
        node = ref() if ref is not None else None
        while node is not None and not isinstance(node, EnvBase):
            ref = node.__dict__.get("_container")
            node = ref() if ref is not None else None
        return node

    def set_container(self, container) -> None:
        super().set_container(container)
        env = self._attached_env()
        if env is None:
            return
        hook = env.__dict__.get("set_seed")
        h = hook
        while isinstance(h, _SeedHook) and h.transform is not self:
            h = h.inner
        if not (isinstance(h, _SeedHook) and h.transform is self):
            env.__dict__["set_seed"] = _SeedHook(env, self, hook)
        # TorchRL computes an env's specs lazily, at the first spec access (a reset reads none): check
        # the env the transform sees (its parent: the base env and the transforms before this one) now
        parent = self.parent
        if parent is not None:
            self._check_pixel_spec(parent.full_observation_spec)
            self._check_action_spec(parent.full_action_spec)

    def _check_pixel_spec(self, observation_spec: Composite) -> None:
        """Refuse an env whose pixels the model cannot read (ValueError)."""
        (pixel_key,) = self.in_keys
        obs_keys = list(observation_spec.keys(True, True))
        if pixel_key not in observation_spec.keys(True):
            raise ValueError(f"SWBTransform: the env has no pixel key {pixel_key!r} (observation keys: "
                             f"{obs_keys}); set in_keys")
        pix = observation_spec[pixel_key]
        S = self.model.config.image_size
        batch = tuple(observation_spec.shape)
        if self._converts:
            shape = tuple(pix.shape[len(batch):])
            C = shape[-1] if self.layout == "hwc" else (shape[0] if shape else None)
            ok_dtype = pix.dtype == torch.uint8 or pix.dtype.is_floating_point
            want = "[H, W, C]" if self.layout == "hwc" else "[C, H, W]"
            if len(shape) != 3 or C not in (1, 3, 4) or not ok_dtype:
                raise ValueError(f"SWBTransform: {pixel_key!r} is {pix.dtype} {shape} but with layout={self.layout!r} "
                                 f"the transform reads {want} frames, uint8 or float, with 1, 3 or 4 channels")
            H, W = shape[:2] if self.layout == "hwc" else shape[1:]
            if not self.resize and (H, W) != (S, S):
                raise ValueError(f"SWBTransform: {pixel_key!r} is {H} x {W} but the model reads {S} x {S}; pass "
                                 "resize=True to resize the frames")
            if self.crop is not None:
                from .external import _check_crop

                _check_crop(self.crop, H, W)
            return
        if pix.dtype != torch.uint8 or tuple(pix.shape[len(batch):]) != (S, S, 3):
            raise ValueError(f"SWBTransform: {pixel_key!r} is {pix.dtype} {tuple(pix.shape[len(batch):])} but the "
                             f"model reads uint8 ({S}, {S}, 3) frames (its image_size is {S}); pass resize=True "
                             "(and layout='chw' for [C, H, W] frames) to convert them")

    def _check_action_spec(self, action_spec: Composite) -> None:
        """Refuse an env whose action space does not fit the model (ValueError); a model without
        actions takes any."""
        A = self.model.config.num_actions
        if A == 0:  # the model ignores actions
            return
        key = self.action_key
        if key not in action_spec.keys(True):
            raise ValueError(f"SWBTransform: the model conditions on {A} actions but the env has no action "
                             f"{key!r} (action keys: {list(action_spec.keys(True, True))}); set action_key")
        spec = action_spec[key]
        batch = tuple(action_spec.shape)
        shape = tuple(spec.shape[len(batch):])
        discrete = isinstance(spec, (Categorical, OneHot)) and not isinstance(spec, (MultiCategorical, MultiOneHot,
                                                                                      Binary))
        n = spec.space.n if discrete else None
        fits = discrete and ((isinstance(spec, Categorical) and shape in ((), (1,))) or
                             (isinstance(spec, OneHot) and shape == (n,)))
        if not fits:
            raise ValueError(f"SWBTransform: the model conditions on {A} actions but the env's action {key!r} is "
                             f"{type(spec).__name__} of shape {shape}; it needs a Categorical or a OneHot of "
                             f"{A} actions")
        if n != A:
            raise ValueError(f"SWBTransform: the env has {n} actions ({key!r}: {type(spec).__name__} with n={n}) "
                             f"but the model conditions on num_actions={A}; use a model of this env")

    # ------------------------------------------------------------------------------ specs
    def _belief_spec(self, batch_size, device) -> Composite:
        with torch.no_grad():
            template = self.model.init_belief(tuple(batch_size), self.num_particles, self.num_files, **self._filter_kwargs)
        return _spec_like(template, device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._check_pixel_spec(observation_spec)
        observation_spec[self.out_keys[0]] = self._belief_spec(observation_spec.shape, observation_spec.device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        self._check_action_spec(input_spec["full_action_spec"])
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        state_spec[self.out_keys[0]] = self._belief_spec(input_spec.shape, input_spec.device)
        input_spec["full_state_spec"] = state_spec
        return input_spec

    # ------------------------------------------------------------------------- the action
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Check the action before the base env steps (``TransformedEnv._step`` runs the inverse pass
        first): a refused step leaves the env, and the belief, as they were."""
        A = self.model.config.num_actions
        if A > 0:
            action = tensordict.get(self.action_key, None)
            if action is None:
                if not self.missing_tolerance:
                    raise ValueError(f"SWBTransform refused the step (the env did not step): no action "
                                     f"{self.action_key!r} in the input, and the model conditions on {A} actions")
            else:
                try:
                    SWBWorldModel.onehot_action(action, tuple(tensordict.batch_size), A)
                except ValueError as err:
                    raise ValueError(f"SWBTransform refused the step (the env did not step): {err}") from None
        return tensordict

    # ---------------------------------------------------------------------------- filtering
    def _filter_with(self, belief, pixels, action, generator):
        model = self.model
        model_device = self._model_device()
        if generator is not None and generator.device != model_device:
            raise RuntimeError(f"SWBTransform: the model moved to {model_device} after its generators were made on "
                               f"{generator.device}; pass device= to SWBTransform, or call env.set_seed(...) again "
                               "after moving the model")
        a = action if model.config.num_actions > 0 else None
        with torch.set_grad_enabled(not self.frozen):
            new, _ = model.filter_step(belief.to(model_device), pixels.to(model_device),
                                       None if a is None else a.to(model_device), alpha=self.alpha,
                                       generator=generator, **self._filter_kwargs)
        return new.to(pixels.device)

    def _filter(self, belief, pixels, action):
        """One batched ``filter_step`` with the shared generator (torch's global RNG before any seed)."""
        return self._filter_with(belief, pixels, action, self.generator)

    def _filter_envs(self, belief, pixels, action, which: torch.Tensor | None, keep=None):
        """``filter_step`` per env, each with its own generator, of the envs in ``which`` (``[n]``
        bool over the flattened batch, None = all); the others get ``keep`` (default ``belief``)."""
        batch = tuple(belief.batch_size[:-1])
        gens = self._generators(batch)
        keep = belief if keep is None else keep
        if batch == ():
            return self._filter_with(belief, pixels, action, gens[0]) if which is None or bool(which.all()) \
                else keep.to(pixels.device)
        n, K = math.prod(batch), belief.batch_size[-1]
        flat_belief, flat_keep = belief.reshape(n, K), keep.reshape(n, K)
        flat_pixels = pixels.reshape(n, *pixels.shape[len(batch):])
        flat_action = None if action is None else action.reshape(n, *action.shape[len(batch):])
        out = [self._filter_with(flat_belief[i], flat_pixels[i], None if flat_action is None else flat_action[i],
                                 gens[i]) if which is None or bool(which[i]) else flat_keep[i].to(pixels.device)
               for i in range(n)]
        return torch.stack(out, 0).reshape(*batch, K)

    @staticmethod
    def _mask(data: TensorDictBase, key: str, batch: tuple[int, ...]) -> torch.Tensor | None:
        """``data[key]`` (``_reset`` / ``_step``, ``[*B]`` or ``[*B, 1]``) as ``[n]`` bool, None if absent."""
        mask = data.get(key, None) if data is not None else None
        if mask is None:
            return None
        return mask.reshape(max(math.prod(batch), 1), -1).any(-1)

    def _pixels(self, tensordict: TensorDictBase):
        pixels = tensordict.get(self.in_keys[0], None)
        if pixels is None:
            raise ValueError(f"SWBTransform: the env has no pixel key {self.in_keys[0]!r} (its keys: "
                             f"{list(tensordict.keys(True, True))}); set in_keys")
        if self._converts:
            from .external import model_frames

            pixels = model_frames(pixels, self.model.config.image_size, layout=self.layout, crop=self.crop)
        return pixels

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        pixels = self._pixels(tensordict_reset)
        batch = tuple(tensordict_reset.batch_size)
        device = next(self.model.parameters()).device
        belief = self.model.init_belief(batch, self.num_particles, self.num_files, **self._filter_kwargs).to(device)
        action = None
        if self.model.config.num_actions > 0:  # no action before the first frame: action 0
            action = torch.zeros(batch, dtype=torch.long, device=device)
        if self._draws_per_env():  # only the envs that reset draw; the others keep theirs (TorchRL restores them)
            which = self._mask(tensordict, "_reset", batch)
            keep = None if which is None else tensordict.get(self.out_keys[0], None)
            new = self._filter_envs(belief, pixels, action, which,
                                    None if keep is None or keep.batch_size != belief.batch_size else keep)
        else:  # a fresh belief for the whole batch: TorchRL restores the envs that did not reset
            new = self._filter(belief, pixels, action)
        tensordict_reset.set(self.out_keys[0], new)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        belief = tensordict.get(self.out_keys[0])
        pixels = self._pixels(next_tensordict)
        action = tensordict.get(self.action_key, None) if self.model.config.num_actions > 0 else None
        if self._draws_per_env():
            batch = tuple(belief.batch_size[:-1])
            new = self._filter_envs(belief, pixels, action, self._mask(tensordict, "_step", batch))
        else:
            new = self._filter(belief, pixels, action)
        next_tensordict.set(self.out_keys[0], new)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "SWBTransform is a recursive filter: it needs the belief of the previous step, which only an env "
            "provides. Append it to an env (TransformedEnv(env, SWBTransform(model))) and roll the env out; "
            "beliefs stored in a replay buffer are already in its samples."
        )
