"""A recurrent pixel actor-critic (CNN -> LSTM -> heads): the POMDP baseline without a world model.

This is the agent a TorchRL user would reach for on a partially observed pixel task when there
is no world model to filter with: a small CNN encodes each frame, a
:class:`~torchrl.modules.LSTMModule` integrates the encodings over time, and two heads read the
LSTM output: a categorical actor (logits) and a state-value critic. It follows TorchRL's
recurrent recipe throughout; nothing in it is specific to this package except the default key.

The pieces (:func:`make_lstm_actor_critic` builds them):

* **trunk** (shared): ``pixels`` (uint8 ``[*B, H, W, 3]``, HWC, as the package's envs write it)
  -> float in [0, 1], CHW -> CNN -> ``"pixel_embedding"`` -> LSTM -> ``"lstm_embedding"``. The
  LSTM reads ``"recurrent_state_h"`` / ``"recurrent_state_c"`` and ``"is_init"`` and writes the
  new state to ``("next", "recurrent_state_h")`` / ``("next", "recurrent_state_c")``.
* **actor**: ``ProbabilisticActor(TensorDictSequential(trunk, logits head))`` with a
  ``torch.distributions.Categorical`` over ``num_actions`` and ``return_log_prob=True``.
* **critic**: ``TensorDictSequential(trunk, ValueOperator(value head))`` -> ``"state_value"``.

The actor and the critic hold the **same** trunk object, so its parameters are shared: an
:class:`~torchrl.objectives.A2CLoss` built from them lists each trunk parameter once in
``loss.parameters()``, and with its default ``separate_losses=False`` both the policy and the
value loss train the trunk (``separate_losses=True`` would detach the shared parameters in the
critic's loss, so only the policy loss would train the trunk).

What a caller must do:

1. **Append the transforms.** The third return value is ``[InitTracker(), primer]``; append
   them to the env (``TransformedEnv(env, Compose(*transforms))``). ``InitTracker`` writes
   ``"is_init"`` (True on the first step of every episode) and the LSTM's
   ``TensorDictPrimer`` registers the recurrent state keys in the env's specs and zeroes them
   on every reset. The env must provide ``"pixels"``.
2. **Collect in step mode.** Outside :class:`~torchrl.modules.set_recurrent_mode` the LSTM runs
   one step per call, zeroing the incoming state where ``is_init`` is set (that is what a
   ``Collector`` / ``env.rollout`` does). Note that a ``Collector`` closes its env by itself
   once ``total_frames`` are collected: close it with ``if not env.is_closed: env.close()``.
3. **Run GAE and the loss in recurrent mode on the ``[B, T]`` batch.** Under
   ``set_recurrent_mode(True)`` the LSTM replays the whole time dimension (the last batch dim)
   in one call, starting from the state stored at the first step and cutting the sequence at
   every ``is_init`` (a stored state there is used as is, so it must be the primer's zeros,
   which it is in collected data). :func:`recurrent_advantage` runs a value estimator (e.g.
   ``GAE``) that way under ``torch.no_grad()``; :func:`recurrent_loss` runs the loss module that
   way. TorchRL's loss modules already enter recurrent mode in their ``forward``, but value
   estimators do **not**. In step mode the LSTM would instead restart every step from the
   state stored in the batch at collection time: with the collection-time weights that gives
   the same numbers, but once the weights have changed (several epochs over a batch, a replay
   buffer) those states are stale, and no gradient flows through time. Recurrent mode
   recomputes the states with the current weights and back-propagates through the ``T`` steps.
   GAE must also be built with ``deactivate_vmap=True`` (or ``shifted=True``): in recurrent
   mode the LSTM branches on the values of ``is_init`` (to split the batch at resets), which
   ``torch.vmap`` (GAE's default way of running the value net on the root and ``"next"`` halves
   together) cannot trace, whether or not the batch has resets; :func:`recurrent_advantage`
   raises a ValueError that says so instead of vmap's error.

Example:
    >>> import functools
    >>> import torch
    >>> from torchrl.envs import Compose, SerialEnv, TransformedEnv
    >>> from torchrl_swb.baselines.pixel_lstm import PixelLSTMConfig, make_lstm_actor_critic
    >>> from torchrl_swb.envs import make_torchrl_env
    >>> _ = torch.manual_seed(0)
    >>> config = PixelLSTMConfig(image_size=32, channels=(4, 8), embedding_dim=16,
    ...                          lstm_hidden=16, head_hidden=16)
    >>> actor, critic, transforms = make_lstm_actor_critic(9, config=config)
    >>> factory = functools.partial(make_torchrl_env, "swb/BranchingSpritesGame-v0",
    ...                             ground_truth=False, image_size=32, max_steps=5)
    >>> env = TransformedEnv(SerialEnv(2, factory), Compose(*transforms))
    >>> try:
    ...     _ = env.set_seed(0)
    ...     rollout = env.rollout(5, actor)
    ... finally:
    ...     env.close()
    >>> rollout["logits"].shape, rollout["next", "recurrent_state_h"].shape
    (torch.Size([2, 5, 9]), torch.Size([2, 5, 1, 16]))
    >>> bool(rollout["is_init"][:, 0].all()), bool(rollout["is_init"][:, 1:].any())
    (True, False)
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

__all__ = [
    "PIXELS",
    "PIXEL_EMBEDDING",
    "LSTM_EMBEDDING",
    "RECURRENT_H",
    "RECURRENT_C",
    "IS_INIT",
    "LOGITS",
    "PixelLSTMConfig",
    "PixelEncoder",
    "make_lstm_actor_critic",
    "recurrent_loss",
    "recurrent_advantage",
]

#: input key: uint8 frames ``[*B, H, W, 3]`` (HWC), as the package's envs write them
PIXELS = "pixels"
#: the CNN's output, the LSTM's input
PIXEL_EMBEDDING = "pixel_embedding"
#: the LSTM's output, read by both heads
LSTM_EMBEDDING = "lstm_embedding"
#: the recurrent state keys (``("next", key)`` is the state after the step)
RECURRENT_H = "recurrent_state_h"
RECURRENT_C = "recurrent_state_c"
#: written by :class:`~torchrl.envs.InitTracker`
IS_INIT = "is_init"
#: the actor's logits
LOGITS = "logits"


def _check_positive_int(name: str, value, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class PixelLSTMConfig:
    """Sizes of the recurrent pixel actor-critic.

    Attributes:
        image_size: side S of the square input frames ``[*B, S, S, 3]``.
        channels: output channels of the conv layers (3x3, stride 2, padding 1, ReLU each; every
            layer halves the side, rounding up).
        embedding_dim: size of the CNN's frame embedding (the LSTM's input).
        lstm_hidden: hidden size of the (single-layer) LSTM.
        head_hidden: width of the hidden layer of the actor's and of the critic's MLP head.
    """

    image_size: int = 64
    channels: tuple[int, ...] = (16, 32, 32)
    embedding_dim: int = 128
    lstm_hidden: int = 128
    head_hidden: int = 128

    def __post_init__(self):
        _check_positive_int("image_size", self.image_size, minimum=4)
        channels = self.channels
        if isinstance(channels, (str, bytes)) or not isinstance(channels, Sequence):
            raise ValueError(
                f"channels must be a non-empty sequence of ints >= 1, got {channels!r}"
            )
        channels = tuple(channels)
        if not channels or any(
            isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in channels
        ):
            raise ValueError(
                f"channels must be a non-empty sequence of ints >= 1, got {self.channels!r}"
            )
        object.__setattr__(self, "channels", channels)
        _check_positive_int("embedding_dim", self.embedding_dim)
        _check_positive_int("lstm_hidden", self.lstm_hidden)
        _check_positive_int("head_hidden", self.head_hidden)

    @property
    def feature_side(self) -> int:
        """Side of the last conv layer's feature map."""
        side = self.image_size
        for _ in self.channels:
            side = math.ceil(side / 2)
        return side


class PixelEncoder(nn.Module):
    """CNN of one frame: uint8 ``[*B, S, S, 3]`` (HWC) -> float ``[*B, embedding_dim]``.

    uint8 frames are scaled by 1/255; floating frames are taken to be in [0, 1] already. Any
    number of leading batch dims is accepted (step mode ``[B]``, recurrent mode ``[B, T]``).
    """

    def __init__(self, config: PixelLSTMConfig):
        super().__init__()
        self.image_size = config.image_size
        layers: list[nn.Module] = []
        in_channels = 3
        for out_channels in config.channels:
            layers += [nn.Conv2d(in_channels, out_channels, 3, stride=2, padding=1), nn.ReLU()]
            in_channels = out_channels
        self.conv = nn.Sequential(*layers)
        self.project = nn.Sequential(
            nn.Flatten(),
            nn.Linear(in_channels * config.feature_side**2, config.embedding_dim),
            nn.ReLU(),
        )

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        S = self.image_size
        if pixels.ndim < 3 or tuple(pixels.shape[-3:]) != (S, S, 3):
            raise ValueError(
                f"pixels must be [*B, {S}, {S}, 3] (HWC frames of side image_size={S}), "
                f"got shape {tuple(pixels.shape)}"
            )
        batch = pixels.shape[:-3]
        x = pixels.reshape(-1, S, S, 3)
        if x.dtype == torch.uint8:
            x = x.float() / 255.0
        elif not x.is_floating_point():
            raise ValueError(f"pixels must be uint8 or floating point, got {pixels.dtype}")
        x = x.permute(0, 3, 1, 2)  # HWC -> CHW
        return self.project(self.conv(x)).reshape(*batch, -1)


def _mlp_head(in_features: int, hidden: int, out_features: int) -> nn.Module:
    return nn.Sequential(
        nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, out_features)
    )


def make_lstm_actor_critic(
    num_actions: int,
    action_spec=None,
    config: PixelLSTMConfig | None = None,
):
    """The recurrent pixel actor and critic (one shared CNN+LSTM trunk) and the env transforms.

    Args:
        num_actions: number of discrete actions (the actor's ``"action"`` is an int64 index).
        action_spec: optional TorchRL spec of the action (e.g. a ``Categorical(n=num_actions)``),
            given to the ``ProbabilisticActor``. Its ``space.n``, where it has one, must equal
            ``num_actions``.
        config: sizes; :class:`PixelLSTMConfig` ``()`` when None.

    Returns:
        ``(actor, critic, transforms)``: ``actor`` a
        :class:`~torchrl.modules.ProbabilisticActor` writing ``"logits"``, ``"action"`` and
        its log-probability; ``critic`` a ``TensorDictSequential`` writing ``"state_value"``;
        ``transforms`` the list ``[InitTracker(), primer]`` to append to the env. Both networks
        contain the same trunk module (shared parameters); each call also writes
        ``"pixel_embedding"``, ``"lstm_embedding"`` and ``("next", "recurrent_state_h"/"_c")``.

    Raises:
        ValueError: ``num_actions`` < 2, a ``config`` that is not a :class:`PixelLSTMConfig`, or an
            ``action_spec`` of another number of actions.
    """
    from torchrl.envs import InitTracker
    from torchrl.modules import LSTMModule, ProbabilisticActor, ValueOperator

    if isinstance(num_actions, bool) or not isinstance(num_actions, int) or num_actions < 2:
        raise ValueError(f"num_actions must be an int >= 2, got {num_actions!r}")
    if config is None:
        config = PixelLSTMConfig()
    elif not isinstance(config, PixelLSTMConfig):
        raise ValueError(f"config must be a PixelLSTMConfig or None, got {type(config).__name__}")
    if action_spec is not None:
        n = getattr(getattr(action_spec, "space", None), "n", None)
        if n is not None and int(n) != num_actions:
            raise ValueError(
                f"action_spec has {int(n)} actions but num_actions={num_actions}"
            )

    encoder = TensorDictModule(
        PixelEncoder(config), in_keys=[PIXELS], out_keys=[PIXEL_EMBEDDING]
    )
    lstm = LSTMModule(
        input_size=config.embedding_dim,
        hidden_size=config.lstm_hidden,
        in_keys=[PIXEL_EMBEDDING, RECURRENT_H, RECURRENT_C],
        out_keys=[LSTM_EMBEDDING, ("next", RECURRENT_H), ("next", RECURRENT_C)],
    )
    trunk = TensorDictSequential(encoder, lstm)

    logits_head = TensorDictModule(
        _mlp_head(config.lstm_hidden, config.head_hidden, num_actions),
        in_keys=[LSTM_EMBEDDING],
        out_keys=[LOGITS],
    )
    actor = ProbabilisticActor(
        TensorDictSequential(trunk, logits_head),
        in_keys=[LOGITS],
        out_keys=["action"],
        spec=action_spec,
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )
    value_head = ValueOperator(
        _mlp_head(config.lstm_hidden, config.head_hidden, 1), in_keys=[LSTM_EMBEDDING]
    )
    critic = TensorDictSequential(trunk, value_head)

    transforms = [InitTracker(), lstm.make_tensordict_primer()]
    return actor, critic, transforms


def _check_batch(batch, name: str) -> None:
    if not isinstance(batch, TensorDictBase):
        raise ValueError(f"{name} must be a TensorDict, got {type(batch).__name__}")
    if batch.batch_dims < 1:
        raise ValueError(
            f"{name} must have a time dimension (batch_size [*B, T], time last), "
            f"got batch_size {tuple(batch.batch_size)}"
        )
    if IS_INIT not in batch.keys():
        raise ValueError(
            f"{name} has no {IS_INIT!r} key: append InitTracker() (the first of the transforms "
            "make_lstm_actor_critic returns) to the env"
        )


def recurrent_loss(loss_module: nn.Module, batch: TensorDictBase) -> TensorDictBase:
    """The loss TensorDict of ``loss_module`` (e.g. ``A2CLoss``) on a collected ``[*B, T]`` batch.

    Runs inside ``set_recurrent_mode(True)``, so the LSTM replays each row of the batch in time
    order from the recurrent state stored at its first step, cut at every ``is_init``.
    (TorchRL's ``LossModule.forward`` enters recurrent mode too; this makes it explicit and
    holds for any callable.) The advantage must have been computed the same way first:
    :func:`recurrent_advantage`.

    Args:
        loss_module: a TorchRL loss module built from the actor and critic of
            :func:`make_lstm_actor_critic`.
        batch: a collected batch, time as its last dim, with ``"is_init"`` and the recurrent
            state keys (from the transforms of :func:`make_lstm_actor_critic`) and the
            advantage keys the loss reads.

    Returns:
        The loss module's output (``loss_objective``, ``loss_critic``, ...).
    """
    from torchrl.modules import set_recurrent_mode

    _check_batch(batch, "batch")
    with set_recurrent_mode(True):
        return loss_module(batch)


def recurrent_advantage(advantage_module: nn.Module, batch: TensorDictBase) -> TensorDictBase:
    """Runs a value estimator (e.g. ``GAE``) on a ``[*B, T]`` batch in recurrent mode, no grad.

    TorchRL value estimators do not enter recurrent mode themselves: in step mode the LSTM
    would restart every step from the state stored in the batch at collection time (stale once
    the weights have changed). This runs
    ``advantage_module(batch)`` under ``torch.no_grad()`` and ``set_recurrent_mode(True)``; it
    writes ``"advantage"`` / ``"value_target"`` (and ``"state_value"``) into ``batch``.

    Args:
        advantage_module: e.g. ``GAE(gamma=..., lmbda=..., value_network=critic,
            deactivate_vmap=True)``.
        batch: a collected batch, time as its last dim.

    Returns:
        ``batch`` (updated in place).

    Raises:
        ValueError: ``advantage_module`` would run its value net through ``torch.vmap``
            (``deactivate_vmap=False`` and ``shifted=False``), which cannot trace the
            recurrent LSTM (it branches on the values of ``is_init``); or ``batch`` is not a
            ``[*B, T]`` TensorDict with ``"is_init"``.
    """
    from torchrl.modules import set_recurrent_mode

    _check_batch(batch, "batch")
    if getattr(advantage_module, "deactivate_vmap", True) is False and not getattr(
        advantage_module, "shifted", False
    ):
        raise ValueError(
            "advantage_module must be built with deactivate_vmap=True (or shifted=True) for a "
            "recurrent value network: in recurrent mode the LSTM branches on the values of "
            "is_init, which torch.vmap cannot trace"
        )
    with torch.no_grad(), set_recurrent_mode(True):
        advantage_module(batch)
    return batch


def lstm_transforms(actor) -> list:
    """Fresh ``[InitTracker(), primer]`` for one more env of the same actor (a transform belongs to
    one env: the training and the evaluation env each need their own).

    Raises:
        ValueError: ``actor`` holds no ``LSTMModule``.
    """
    from torchrl.envs import InitTracker
    from torchrl.modules import LSTMModule

    lstm = next((m for m in actor.modules() if isinstance(m, LSTMModule)), None)
    if lstm is None:
        raise ValueError("actor holds no LSTMModule (build it with make_lstm_actor_critic)")
    return [InitTracker(), lstm.make_tensordict_primer()]

