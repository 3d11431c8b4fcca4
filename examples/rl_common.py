"""Pieces shared by ``examples/a2c.py`` and ``examples/ppo.py``: RL on the SWB belief (paper §5, §6.2).

The agent never sees a frame: ``SWBTransform`` turns the pixels of every env into a particle belief
(key ``"belief"``) with a frozen world model, and the actor and the critic each start with their
own trainable :class:`~torchrl_swb.agent.BeliefEncoder`. Everything after that is stock TorchRL.

    world model  = load_world_model(...)           # a checkpoint, a shipped name, or random (smoke only)
    env          = make_env(...)                   # TransformedEnv(ParallelEnv(n, gym), Compose(SWB, ...))
    actor, critic = make_actor_critic(...)          # ProbabilisticActor / ValueOperator over the belief
    record.evaluate(frames, actor, eval_env)        # one episode per eval env; rewards and the belief picture
    save_checkpoint(path, ...), RunRecord           # atomic files in the run's folder
    close_run(collector, train_env, eval_env)       # in a ``finally``: no ParallelEnv worker outlives the run

Collector processes (``collector.num_workers``, ``collector.sync``; :func:`make_collector`): with the
defaults (1, true) the training env is built here and one stock ``Collector`` steps it in this
process. With ``num_workers`` W > 1 (or ``sync=false``) the training env is a :class:`WorkerEnvs`,
one picklable factory per worker, and TorchRL's ``MultiSyncCollector`` (``MultiAsyncCollector``)
runs W worker processes: each builds its own env of ``env.num_envs // W`` envs with its own belief
transform and its own copy of the world model (a transform's model lives where the env lives, as
TorchRL's docs place transforms in worker-built envs). ``collector.frames_per_batch`` stays the
frames of one batch in all. The policy reaches the workers through TorchRL's weight sync scheme
(``SharedMemWeightSyncScheme(atomic=True)``, pushed by ``collector.update_policy_weights_()``);
more modules of the workers' envs (DVRL's trained world model) through schemes of their own
(``make_collector(worker_models=...)``).

Gradients: the world model is frozen (``SWBTransform`` computes the belief without gradients), so
the losses' gradients stop at the belief and train only the two encoders and their heads.

Belief pictures: at every evaluation :class:`RunRecord` logs the belief of the first evaluation
episode (env 0 of the greedy rollout, played to its end) through the TorchRL logger, as
``eval/belief`` (an animation of every step) and ``eval/belief_strip`` (every 5th step), with
:func:`torchrl_swb.viz.log_belief`: the episode's frames and actions are filtered again with the
run's world model and K (seed 0), so the picture is a fresh draw of the belief the agent read on
that episode, with each particle's lineage (the transform keeps no ancestors). The CSV logger
puts them under ``logger.out/logs/EXP/videos/eval/``; ``logger.pictures=false`` turns them off.

Nothing here reads a hydra config: every function takes plain keyword arguments (except
:func:`build_run`, :func:`collector_settings` and :func:`start_training`, which read the scripts'
config, and :func:`collector_throughput`, which loads one).
"""
from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import time
import warnings
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs import Compose, ExplorationType, ParallelEnv, RewardSum, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torchrl.weight_update import SharedMemWeightSyncScheme

from torchrl_swb.agent import BeliefEncoder
from torchrl_swb.config import SWBConfig
from torchrl_swb.data import is_package_env
from torchrl_swb.envs import make_torchrl_env
from torchrl_swb.external import make_pixel_env
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.transform import SWBTransform, env_seeds
from torchrl_swb.viz import episode_from_rollout, log_belief

#: keys of the two embeddings (distinct, so the critic never overwrites the actor's in a batch)
ACTOR_EMBEDDING, CRITIC_EMBEDDING, LOGITS = "actor_belief_embedding", "critic_belief_embedding", "logits"
EPISODE_REWARD = "episode_reward"
NUM_GAME_ACTIONS = 9  # the Branching Sprites Game's Discrete(9)
BATCHED_ENVS = {"parallel": ParallelEnv, "serial": SerialEnv}
PRETRAIN_HINT = (
    "pretrain one with `python examples/pretrain.py` (writes outputs/pretrain/model.pt) and pass "
    "world_model.checkpoint=outputs/pretrain/model.pt; world_model.random_init=true runs with an "
    "untrained model (smoke tests only)"
)


# ---------------------------------------------------------------------------------- world model
def load_world_model(*, checkpoint: str | None = None, pretrained: str | None = None, random_init: bool = False,
                     random_init_preset: str = "sprites") -> SWBWorldModel:
    """The frozen world model of the belief: ``checkpoint`` if given, else ``pretrained``.

    Keyword Args:
        checkpoint: a file written by ``SWBWorldModel.save`` (``examples/pretrain.py``'s model.pt).
        pretrained: a shipped name for :meth:`SWBWorldModel.from_pretrained`.
        random_init: ignore both and build an untrained ``SWBConfig.<random_init_preset>()`` model;
            the belief then carries no knowledge of objects (smoke tests only).

    Raises:
        FileNotFoundError: neither ``checkpoint`` nor ``pretrained`` resolves to a file.
        ValueError: an unknown ``random_init_preset``.
    """
    if random_init:
        if random_init_preset not in ("sprites", "tiny"):
            raise ValueError(f"world_model.random_init_preset must be 'sprites' or 'tiny', got {random_init_preset!r}")
        warnings.warn(
            "\n" + "!" * 78 + f"\n!! world_model.random_init=true: the world model is UNTRAINED "
            f"(SWBConfig.{random_init_preset}()).\n!! The belief means nothing; use this for smoke tests only.\n"
            + "!" * 78, stacklevel=2)
        return SWBWorldModel(getattr(SWBConfig, random_init_preset)())
    if checkpoint:
        if not Path(checkpoint).is_file():
            raise FileNotFoundError(f"world_model.checkpoint={checkpoint!r}: no such file; {PRETRAIN_HINT}")
        return SWBWorldModel.load(checkpoint)
    if pretrained:
        try:
            return SWBWorldModel.from_pretrained(pretrained)
        except ValueError as err:  # no shipped file of that name
            raise FileNotFoundError(f"world_model.pretrained={pretrained!r}: {err}; {PRETRAIN_HINT}") from None
    raise FileNotFoundError(f"neither world_model.checkpoint nor world_model.pretrained is set; {PRETRAIN_HINT}")


# ------------------------------------------------------------------------------------------ envs
def make_belief_env(env_id: str, transform, *, image_size: int, num_envs: int = 4, batched: str = "parallel",
                    seed: int = 0, max_steps: int = 100, observable: bool = False, transforms=(),
                    external: dict | None = None) -> TransformedEnv:
    """``TransformedEnv(ParallelEnv(num_envs, gym env), Compose(transform, RewardSum, StepCounter))``.

    ``env_id`` is a package id, or any other env (``env.external``: its options, as
    :func:`torchrl_swb.external.make_pixel_env` takes them; README "Your own env").

    ``transform`` is the belief transform (``SWBTransform``, or ``DVRLTransform`` for the DVRL
    baseline; ``None``: none, the agent reads the frames), ``transforms`` more after it; it sits outside the batched env, so its model runs once per step for all envs in
    this process (TORCHRL_NOTES). The envs render ``image_size`` frames.

    Raises:
        ValueError: ``batched`` not "parallel" / "serial" or ``num_envs < 1``.
    """
    if batched not in BATCHED_ENVS:
        raise ValueError(f"env.batched must be one of {sorted(BATCHED_ENVS)}, got {batched!r}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"env.num_envs must be a positive int, got {num_envs!r}")
    if is_package_env(env_id) and not external:
        factory = functools.partial(make_torchrl_env, env_id, ground_truth=False, image_size=image_size,
                                    max_steps=max_steps, observable=observable)  # picklable for spawn
    else:
        if is_package_env(env_id):
            raise ValueError(f"env.external is for an env that is not the package's; {env_id!r} is one of its own")
        if observable:
            raise ValueError("env.observable is the Branching Sprites Game's option; the env is another one")
        external = {k: v for k, v in (external or {}).items() if k != "ground_truth"}  # the agent reads no truth
        factory = functools.partial(make_pixel_env, env_id, image_size=image_size, max_steps=max_steps, **external)
    belief = [] if transform is None else [transform]
    env = TransformedEnv(BATCHED_ENVS[batched](num_envs, factory),
                         Compose(*belief, *transforms, RewardSum(), StepCounter()))
    try:
        env.set_seed(seed)
    except BaseException:  # a batched env left open keeps its workers (and the interpreter) alive
        env.close()
        raise
    return env


def model_image_size(model, image_size: int | None) -> int:
    """The frame size the world model reads; ``image_size`` (from the config) must be it or ``None``.

    Raises:
        ValueError: for an ``image_size`` other than the model's.
    """
    size = model.config.image_size
    if image_size is not None and image_size != size:
        raise ValueError(f"env.image_size={image_size} but the world model reads {size}x{size} frames: "
                         f"set env.image_size={size} (or null) or use a model of that size")
    return size


def make_env(env_id: str, model: SWBWorldModel, *, num_envs: int = 4, batched: str = "parallel",
             num_particles: int = 10, num_files: int | None = None, seed: int = 0, max_steps: int = 100,
             image_size: int | None = None, observable: bool = False, external: dict | None = None,
             isolated: bool = True) -> TransformedEnv:
    """:func:`make_belief_env` with an ``SWBTransform`` of ``model``. ``image_size=None`` takes the model's;
    ``isolated``: as ``SWBTransform``'s (``False``: one batched filter step for all the envs).

    Raises:
        ValueError: ``batched`` not "parallel" / "serial", ``num_envs < 1``, or an ``image_size``
            other than the model's.
    """
    size = model_image_size(model, image_size)
    transform = SWBTransform(model, num_particles=num_particles, num_files=num_files, seed=seed, isolated=isolated)
    return make_belief_env(env_id, transform, image_size=size, num_envs=num_envs, batched=batched, seed=seed,
                           max_steps=max_steps, observable=observable, external=external)


def num_actions_of(env_id, external: dict | None) -> int:
    """The number of discrete actions of the run's env (the game's 9 for a package id without options)."""
    if is_package_env(env_id) and not external:
        return NUM_GAME_ACTIONS if "Game" in env_id else make_torchrl_env(env_id).action_spec.space.n
    from torchrl_swb.external import make_pixel_gym

    env = make_pixel_gym(env_id, **{k: v for k, v in (external or {}).items() if k != "ground_truth"})
    try:
        return int(env.action_space.n)
    finally:
        env.close()


# ---------------------------------------------------------------------------------------- agent
#: what the agent reads: the belief of the world model, the game's true state (the ceiling row), or
#: the frames through a CNN -> LSTM (the recurrent baseline without a world model)
AGENT_INPUTS = ("belief", "oracle", "lstm")


def world_model_label(wm) -> str:
    """The world model a run's belief comes from: its checkpoint path, else its shipped name."""
    return str(wm.checkpoint) if wm.checkpoint else f"pretrained:{wm.pretrained}"


def make_cached_env(path, *, num_envs: int, seed: int, max_steps: int, observable: bool, num_particles: int | None,
                    model_label: str | None, pixels: bool = False, transforms=(),
                    num_episodes: int | None = None) -> TransformedEnv:
    """Training env that replays a belief cache (:class:`torchrl_swb.game.CachedGameEnv`, random
    episode order) with ``RewardSum`` and ``StepCounter``. The cache must have been recorded with the
    run's settings (``observable``, ``max_steps``, K and world model when the agent reads the belief).

    Raises:
        FileNotFoundError: no cache at ``path``. ValueError: a cache recorded with other settings.
    """
    from torchrl_swb.game import CachedGameEnv, cache_meta

    meta = cache_meta(path)
    want = {"observable": bool(observable), "max_steps": max_steps}
    if pixels:
        want["pixels"] = True
    if num_particles is not None:
        want.update(belief=True, num_particles=num_particles)
        if meta.get("model") is not None and model_label is not None:
            want["model"] = model_label
    wrong = {k: (meta.get(k), v) for k, v in want.items() if meta.get(k) != v}
    if wrong:
        raise ValueError(f"env.cache={str(path)!r} was recorded with other settings (cache, run): {wrong}")
    return TransformedEnv(CachedGameEnv(path, num_envs=num_envs, order="random", seed=seed, num_episodes=num_episodes),
                          Compose(*transforms, RewardSum(), StepCounter()))


def make_oracle_env(*, num_envs: int, seed: int, max_steps: int, observable: bool) -> TransformedEnv:
    """The live game with its true state as the agent's input (``"oracle"``, no world model)."""
    from torchrl_swb.game import make_game_env

    env = make_game_env(None, num_envs=num_envs, seed=seed, max_steps=max_steps, observable=observable)
    env.append_transform(RewardSum())
    env.append_transform(StepCounter())
    return env


def live_env(agent_input: str, env_id, *, num_envs: int, batched: str, seed: int, max_steps: int,
             observable: bool, model=None, env_kwargs: dict | None = None, lstm_actor=None,
             image_size: int | None = None, external: dict | None = None) -> TransformedEnv:
    """The live env of one agent input (:data:`AGENT_INPUTS`): the game with its true state
    (``"oracle"``), the frames with the pixel LSTM's transforms of ``lstm_actor`` (``"lstm"``), or
    the SWB belief of ``model`` (``"belief"``, :func:`make_env` with ``env_kwargs``). A module-level
    function, so that a ``functools.partial`` of it is the picklable env factory of a collector
    worker (:func:`worker_env_factories`)."""
    if agent_input == "oracle":
        return make_oracle_env(num_envs=num_envs, seed=seed, max_steps=max_steps, observable=observable)
    if agent_input == "lstm":
        from torchrl_swb.baselines.pixel_lstm import lstm_transforms

        return make_belief_env(env_id, None, image_size=image_size, num_envs=num_envs, batched=batched,
                               seed=seed, max_steps=max_steps, observable=observable,
                               transforms=lstm_transforms(lstm_actor), external=external)
    return make_env(env_id, model, num_envs=num_envs, batched=batched, seed=seed, **(env_kwargs or {}))


class WorkerEnvs:
    """The training env of a multi-process collector: one picklable factory per collector worker
    (``factories[w]()`` builds worker w's env, in that worker's process: its batched env, its belief
    transform and its copy of the world model). Nothing of it runs in this process, so there is
    nothing to close here (the collector's shutdown ends the workers and their envs); it still
    answers ``is_closed`` and ``close()`` as the envs :func:`close_run` closes."""

    is_closed = True

    def __init__(self, factories, *, envs_per_worker: int):
        self.factories, self.envs_per_worker = list(factories), int(envs_per_worker)

    def __len__(self) -> int:
        return len(self.factories)

    def close(self) -> None:
        pass


def worker_env_factories(make, *, num_envs: int, num_workers: int, seed: int, **kwargs) -> WorkerEnvs:
    """``num_workers`` factories ``functools.partial(make, num_envs=num_envs // num_workers, seed=s_w,
    **kwargs)`` (``make`` and ``kwargs`` picklable: a module-level function, models, plain values).

    Seeds: worker w's env is seeded ``s_w = env_seeds(seed, num_envs)[w * num_envs // num_workers]``,
    the seed env ``w * num_envs // num_workers`` gets in a one-process ``SerialEnv(num_envs)`` seeded
    ``seed`` (TorchRL's chain ``torchrl._utils.seed_generator``: env i + 1 gets what env i's
    ``set_seed`` returns). So the workers' envs get the seeds of the one-process run's envs, all
    different, and :func:`make_collector`'s ``collector.set_seed(seed)`` (TorchRL: worker w + 1 is
    seeded with what worker w's env returned) seeds them the same again and also seeds each worker's
    torch and numpy RNG (the policy's action draws) with its ``s_w``.
    """
    per_worker = num_envs // num_workers
    seeds = env_seeds(seed, num_envs)[::per_worker]
    return WorkerEnvs([functools.partial(make, num_envs=per_worker, seed=s, **kwargs) for s in seeds],
                      envs_per_worker=per_worker)


def collector_settings(cfg) -> tuple[int, bool]:
    """``(collector.num_workers, collector.sync)`` of a run's config (defaults 1 and true), checked
    before anything is built. ``(1, true)``: one stock ``Collector`` in this process (the env built
    here); otherwise worker processes (:func:`make_collector`).

    Raises:
        ValueError: naming the key: ``num_workers`` not a positive int or not a divisor of
            ``env.num_envs``; ``sync`` not a bool; worker processes with ``env.cache`` (a cache
            replay computes no belief: nothing to spread over processes).
    """
    workers, sync = cfg.collector.get("num_workers", 1), cfg.collector.get("sync", True)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"collector.num_workers must be a positive int (1: collect in this process), got {workers!r}")
    if not isinstance(sync, bool):
        raise ValueError(f"collector.sync must be true or false, got {sync!r}")
    num_envs = cfg.env.num_envs
    if workers > 1 and isinstance(num_envs, int) and not isinstance(num_envs, bool) and num_envs % workers:
        raise ValueError(f"collector.num_workers={workers} must divide env.num_envs={num_envs}: each worker "
                         f"process steps env.num_envs // collector.num_workers envs")
    if (workers > 1 or not sync) and cfg.env.get("cache"):
        raise ValueError(f"collector.num_workers={workers}, collector.sync={str(sync).lower()}: worker processes "
                         "collect from live envs, but env.cache replays a recorded belief (nothing to compute in "
                         "them); use collector.num_workers=1 collector.sync=true with env.cache")
    return workers, sync


def build_run(cfg) -> tuple:
    """The pieces both scripts build from their hydra config, in order: the world model
    (``cfg.world_model``; ``None`` when ``agent.input=oracle``), the training env (``cfg.env``; a
    replay of ``env.cache`` when set; a :class:`WorkerEnvs` of factories when the collector runs
    worker processes, :func:`collector_settings`), the serial evaluation env (always live, in this
    process; ``cfg.logger.num_test_episodes`` envs, seeds + 1000) and the actor and critic
    (``cfg.model``). Returns ``(model, train_env, eval_env, actor, critic)``.

    Raises:
        ValueError: an unknown ``agent.input``; ``env.cache`` recorded with other settings; bad
            ``collector.num_workers`` / ``collector.sync``.
    """
    wm = cfg.world_model
    agent_input = cfg.get("agent", {}).get("input", "belief")
    if agent_input not in AGENT_INPUTS:
        raise ValueError(f"agent.input must be one of {list(AGENT_INPUTS)}, got {agent_input!r}")
    num_workers, sync = collector_settings(cfg)
    cache = cfg.env.get("cache")
    model = None
    if agent_input == "belief":
        model = load_world_model(checkpoint=wm.checkpoint, pretrained=wm.pretrained, random_init=wm.random_init,
                                 random_init_preset=wm.random_init_preset)
    ext = cfg.env.get("external")
    external = OmegaConf.to_container(ext, resolve=True) if ext else None
    env_kwargs = dict(num_particles=wm.num_particles, num_files=wm.num_files, max_steps=cfg.env.max_steps,
                      image_size=cfg.env.image_size, observable=cfg.env.observable, external=external,
                      isolated=bool(wm.get("isolated", True)))

    lstm = None
    actor = image_size = None
    if agent_input == "lstm":  # the networks first: every env gets its own InitTracker and primer
        from torchrl.data import Categorical

        from torchrl_swb.baselines.pixel_lstm import PixelLSTMConfig, lstm_transforms, make_lstm_actor_critic

        image_size = cfg.env.image_size or 64
        n_actions = num_actions_of(cfg.env.id, external)
        actor, critic, _ = make_lstm_actor_critic(
            n_actions, Categorical(n_actions, dtype=torch.int64),
            PixelLSTMConfig(image_size=image_size, embedding_dim=cfg.model.embedding_dim,
                            lstm_hidden=cfg.model.hidden_dim, head_hidden=cfg.model.hidden_dim))
        lstm = functools.partial(lstm_transforms, actor)

    # live(num_envs=, batched=, seed=): a partial of the module-level live_env, so that it also is
    # the picklable factory of a collector worker's env (with the world model in it)
    live = functools.partial(live_env, agent_input, cfg.env.id, max_steps=cfg.env.max_steps,
                             observable=cfg.env.observable, model=model, env_kwargs=env_kwargs, lstm_actor=actor,
                             image_size=image_size, external=external)

    if cache:
        train_env = make_cached_env(cache, num_envs=cfg.env.num_envs, seed=cfg.env.seed, max_steps=cfg.env.max_steps,
                                    observable=cfg.env.observable,
                                    num_particles=wm.num_particles if agent_input == "belief" else None,
                                    model_label=None if wm.random_init else world_model_label(wm),
                                    pixels=agent_input == "lstm", transforms=lstm() if lstm else (),
                                    num_episodes=cfg.env.get("cache_episodes"))
    elif num_workers > 1 or not sync:  # each worker process builds its own env (worker_env_factories: the seeds)
        train_env = worker_env_factories(live, num_envs=cfg.env.num_envs, num_workers=num_workers,
                                         seed=cfg.env.seed, batched=cfg.env.batched)
    else:
        train_env = live(num_envs=cfg.env.num_envs, batched=cfg.env.batched, seed=cfg.env.seed)
    eval_env = None
    try:
        eval_env = live(num_envs=cfg.logger.num_test_episodes, batched="serial", seed=cfg.env.seed + 1000)
        # the actor's action spec: the training env's, or (worker processes) the evaluation env's, the same game's
        spec_env = eval_env if isinstance(train_env, WorkerEnvs) else train_env
        if agent_input == "oracle":
            actor, critic = make_oracle_actor_critic(eval_env.observation_spec["oracle"].shape[-1],
                                                     spec_env.action_spec.n, spec_env.action_spec,
                                                     embedding_dim=cfg.model.embedding_dim,
                                                     hidden_dim=cfg.model.hidden_dim)
        elif agent_input == "belief":
            actor, critic = make_actor_critic(model.config, spec_env.action_spec.n, spec_env.action_spec,
                                              embedding_dim=cfg.model.embedding_dim, hidden_dim=cfg.model.hidden_dim)
    except BaseException:  # no worker of the training env left running
        with contextlib.suppress(Exception):
            close_run(None, train_env, eval_env)
        raise
    return model, train_env, eval_env, actor, critic


def _head(in_features: int, out_features: int, hidden: int) -> MLP:
    return MLP(in_features=in_features, out_features=out_features, num_cells=[hidden], activation_class=nn.Tanh)


def make_actor_critic(config: SWBConfig, num_actions: int, action_spec=None, *, embedding_dim: int = 128,
                      hidden_dim: int = 128) -> tuple[ProbabilisticActor, TensorDictSequential]:
    """A categorical actor and a state-value critic, each with its own BeliefEncoder (paper §5).

    actor:  belief [*B, K] -> BeliefEncoder -> MLP -> logits [*B, A] -> Categorical -> action, action_log_prob
    critic: belief [*B, K] -> BeliefEncoder -> MLP -> state_value [*B, 1]

    Raises:
        ValueError: ``num_actions < 2``.
    """
    if num_actions < 2:
        raise ValueError(f"num_actions must be >= 2 for a policy to choose, got {num_actions}")
    actor_body = TensorDictSequential(
        BeliefEncoder(config, out_features=embedding_dim, hidden=hidden_dim, out_key=ACTOR_EMBEDDING),
        TensorDictModule(_head(embedding_dim, num_actions, hidden_dim), in_keys=[ACTOR_EMBEDDING], out_keys=[LOGITS]),
    )
    actor = ProbabilisticActor(actor_body, in_keys=[LOGITS], spec=action_spec,
                               distribution_class=torch.distributions.Categorical, return_log_prob=True)
    critic = TensorDictSequential(
        BeliefEncoder(config, out_features=embedding_dim, hidden=hidden_dim, out_key=CRITIC_EMBEDDING),
        ValueOperator(_head(embedding_dim, 1, hidden_dim), in_keys=[CRITIC_EMBEDDING]),
    )
    return actor, critic


def make_oracle_actor_critic(in_features: int, num_actions: int, action_spec=None, *, embedding_dim: int = 128,
                             hidden_dim: int = 128) -> tuple[ProbabilisticActor, TensorDictSequential]:
    """:func:`make_actor_critic` with the game's true state (``"oracle"``, ``[*B, in_features]``) in
    place of the belief: each encoder is an MLP (``hidden_dim`` -> ``embedding_dim``), the heads the same."""
    if num_actions < 2:
        raise ValueError(f"num_actions must be >= 2 for a policy to choose, got {num_actions}")

    def encoder(out_key):
        return TensorDictModule(MLP(in_features=in_features, out_features=embedding_dim, num_cells=[hidden_dim],
                                    activation_class=nn.ReLU), in_keys=["oracle"], out_keys=[out_key])

    actor_body = TensorDictSequential(
        encoder(ACTOR_EMBEDDING),
        TensorDictModule(_head(embedding_dim, num_actions, hidden_dim), in_keys=[ACTOR_EMBEDDING], out_keys=[LOGITS]),
    )
    actor = ProbabilisticActor(actor_body, in_keys=[LOGITS], spec=action_spec,
                               distribution_class=torch.distributions.Categorical, return_log_prob=True)
    critic = TensorDictSequential(encoder(CRITIC_EMBEDDING),
                                  ValueOperator(_head(embedding_dim, 1, hidden_dim), in_keys=[CRITIC_EMBEDDING]))
    return actor, critic


# ------------------------------------------------------------------------------------ evaluation
def finished_episode_rewards(batch: TensorDictBase) -> torch.Tensor:
    """Episode rewards (RewardSum) of the episodes that end in a collected batch ``[*B, T]``."""
    done = batch["next", "done"].squeeze(-1)
    return batch["next", EPISODE_REWARD].squeeze(-1)[done]


@torch.no_grad()
def evaluation_rollout(actor, env: TransformedEnv, *, max_steps: int) -> TensorDictBase:
    """One episode per env of ``env`` with the greedy (mode) action: the rollout ``[E, max_steps]``."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(max_steps, actor, auto_reset=True, break_when_any_done=False)


def rollout_rewards(rollout: TensorDictBase, max_steps: int) -> list[float]:
    """The total rewards of the episodes that end in an evaluation rollout.

    Raises:
        RuntimeError: no episode ended within ``max_steps`` steps (``max_steps`` below the env's).
    """
    rewards = finished_episode_rewards(rollout)  # the game truncates every episode at env.max_steps
    if rewards.numel() == 0:
        raise RuntimeError(f"no evaluation episode ended within {max_steps} steps: pass the env's max_steps")
    return [float(r) for r in rewards]


def evaluate(actor, env: TransformedEnv, *, max_steps: int) -> list[float]:
    """One episode per env of ``env`` with the greedy (mode) action; returns their total rewards.

    Raises:
        RuntimeError: no episode ended within ``max_steps`` steps (``max_steps`` below the env's).
    """
    return rollout_rewards(evaluation_rollout(actor, env, max_steps=max_steps), max_steps)


def close_run(collector=None, *envs) -> None:
    """Shut the collector down and close every env not closed yet (``None`` entries skipped).

    Call it in a ``finally``: a ``ParallelEnv`` left open keeps its worker processes, and the
    interpreter then hangs at exit (so would a multi-process collector's workers:
    :func:`shutdown_collector` ends them, and their envs with them). Every step runs even when an
    earlier one fails; the first error is raised at the end.
    """
    errors = []
    if collector is not None:
        try:
            shutdown_collector(collector)
        except Exception as err:  # noqa: BLE001 - the envs are still closed below
            errors.append(err)
    for env in envs:
        try:
            if env is not None and not env.is_closed:
                env.close()
        except Exception as err:  # noqa: BLE001
            errors.append(err)
    if errors:
        raise errors[0]


# ------------------------------------------------------------------------------------ run files
def _atomic(path: Path, write) -> Path:
    from torchrl_swb.data import remove_stale_temporaries

    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, names=[path.name])  # what killed writers of this file left
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    write(tmp)
    os.replace(tmp, path)
    return path


def save_checkpoint(path, *, actor, critic, optimizer, frames: int, world_model_config: SWBConfig | None,
                    settings: dict, record: "RunRecord | None" = None, extra: dict | None = None) -> Path:
    """Write actor, critic and optimizer state atomically (a temporary file, then ``os.replace``).

    With ``record`` the file also holds the curves so far and torch's RNG state, everything
    :func:`resume_run` needs. ``extra``: more entries for the same file (``examples/dvrl.py`` adds
    the trained world model's ``state_dict``); they may not replace the standard ones.
    """
    state = {"format": "torchrl_swb.rl_agent", "frames": frames, "actor": actor.state_dict(),
             "critic": critic.state_dict(), "optimizer": optimizer.state_dict(),
             "world_model_config": None if world_model_config is None else world_model_config.to_dict(),
             "settings": settings}
    if record is not None:
        state.update(record=record.state(), rng=torch.get_rng_state())
    clash = sorted(set(extra or {}) & set(state))
    if clash:
        raise ValueError(f"save_checkpoint: extra entries {clash} would replace standard ones")
    state.update(extra or {})
    return _atomic(Path(path), lambda tmp: torch.save(state, tmp))


#: settings a resumed run may change: where and how it logs, its frame budget, its threads and
#: collector processes (the envs restart from a reset anyway)
RESUMABLE_CHANGES = ("logger", "collector.total_frames", "collector.num_workers", "threads", "resume")
#: settings added after checkpoints were written without them: such a checkpoint ran with these values
SETTING_DEFAULTS = {"collector.num_workers": 1, "collector.sync": True}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def resume_run(path, *, actor, critic, optimizer, record: "RunRecord", settings: dict, world_model=None) -> int:
    """Continue a run from its ``checkpoint.pt``: load actor, critic, optimizer (and ``world_model``'s
    weights, saved as the checkpoint's ``world_model`` entry), the curves so far and the RNG state;
    returns the frames already done.

    The envs restart from a reset (episodes under way when the checkpoint was written are not
    continued). Only :data:`RESUMABLE_CHANGES` may differ from the run's settings. The file is read
    with ``weights_only=True`` (no pickled code runs); the rows a CSV logger got after the
    checkpoint's frames (logged by the killed run after its last checkpoint) are dropped, as they
    come again.

    Raises:
        FileNotFoundError: no checkpoint at ``path``. ValueError: not a resumable agent checkpoint
            (one written before the curves were saved in it, or one that needs pickled code: refused,
            not run), or other settings than the run's (the message lists them).
    """
    from torchrl_swb.train import truncate_csv_logs

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"resume=true but there is no checkpoint at {str(path)!r}; start with resume=false")
    try:
        state = torch.load(path, weights_only=True)
    except Exception as err:  # not a torch file, or one that needs pickled code (never run)
        raise ValueError(f"{str(path)!r} is not an agent checkpoint this code reads (weights only, no pickled "
                         f"code): {err}") from None
    if not isinstance(state, dict) or state.get("format") != "torchrl_swb.rl_agent" or "record" not in state:
        raise ValueError(f"{str(path)!r} is not a resumable agent checkpoint (no curves or RNG state in it)")
    free = lambda key: any(key == c or key.startswith(c + ".") for c in RESUMABLE_CHANGES)  # noqa: E731
    old, new = _flat(state["settings"]), _flat(settings)
    old = {**{k: v for k, v in SETTING_DEFAULTS.items() if k in new}, **old}  # a checkpoint older than the key
    changed = sorted(k for k in set(old) | set(new) if not free(k) and old.get(k) != new.get(k))
    if changed:
        raise ValueError(f"resume=true: the settings differ from the checkpoint's at {changed} "
                         f"(only {list(RESUMABLE_CHANGES)} may change)")
    actor.load_state_dict(state["actor"])
    critic.load_state_dict(state["critic"])
    optimizer.load_state_dict(state["optimizer"])
    if world_model is not None:
        world_model.load_state_dict(state["world_model"])
    record.load_state(state["record"])
    torch.set_rng_state(state["rng"])
    if record.logger is not None:
        truncate_csv_logs(record.logger, int(state["frames"]))
    return int(state["frames"])


def start_training(cfg, name: str, *, train_env, actor, critic, optimizer, record: "RunRecord", settings: dict,
                   eval_env, world_model=None, worker_models: dict | None = None):
    """The start of a training loop: resume (``cfg.resume``) or evaluate the untrained policy, then
    the collector for the frames left (``None`` when none are; :func:`make_collector`: a stock
    ``Collector`` of ``train_env``, or worker processes when ``train_env`` is a :class:`WorkerEnvs`)
    and the :class:`CheckpointClock`. ``worker_models``: more modules of the workers' envs to keep
    in sync (:func:`make_collector`).

    Returns ``(frames done, collector, clock)``.
    """
    frames = 0
    if cfg.resume:  # continue a killed run from its checkpoint (the envs restart from a reset)
        frames = resume_run(record.out / "checkpoint.pt", actor=actor, critic=critic, optimizer=optimizer,
                            record=record, settings=settings, world_model=world_model)
        print(f"{name}: resumed at {frames} frames from {record.out / 'checkpoint.pt'}")
    else:
        record.evaluate(frames, actor, eval_env, max_steps=cfg.env.max_steps)  # the untrained policy
    remaining = cfg.collector.total_frames - frames
    if remaining <= 0:
        collector = None
    elif isinstance(train_env, WorkerEnvs):  # after the resume: the workers start from the loaded weights
        collector = make_collector(train_env, actor, frames_per_batch=cfg.collector.frames_per_batch,
                                   total_frames=remaining, sync=cfg.collector.get("sync", True), seed=cfg.env.seed,
                                   worker_models=worker_models)
    else:
        collector = Collector(train_env, actor, frames_per_batch=cfg.collector.frames_per_batch,
                              total_frames=remaining, auto_register_policy_transforms=False)
    return frames, collector, CheckpointClock(cfg.logger.checkpoint_interval, cfg.logger.checkpoint_minutes)


def _mp_context():
    """The multiprocessing context TorchRL's collectors start their workers with (its queues must
    be of the same context as the processes they are pickled into)."""
    try:
        from torchrl._utils import _get_mp_ctx
    except ImportError:  # pragma: no cover - a TorchRL without the helper: its default, spawn
        import multiprocessing

        return multiprocessing.get_context("spawn")
    return _get_mp_ctx()


def make_collector(train_env: WorkerEnvs, policy, *, frames_per_batch: int, total_frames: int, sync: bool = True,
                   seed: int | None = None, worker_models: dict | None = None):
    """TorchRL's multi-process collector over the worker factories of ``train_env``.

    ``sync=True``: ``MultiSyncCollector`` (``cat_results=0``): every worker collects
    ``frames_per_batch // W`` frames of its ``envs_per_worker`` envs, after the ``update_policy_weights_()``
    of the previous batch (the workers wait between batches), and the batch is their rows one after
    the other, ``[env.num_envs, T]`` as the one-process ``Collector`` yields it (worker w's envs are
    rows ``w * envs_per_worker`` ...). ``sync=False``: ``MultiAsyncCollector``: every batch is one
    worker's ``frames_per_batch`` frames, ``[envs_per_worker, frames_per_batch // envs_per_worker]``,
    collected while this process trains (with the weights of the last update that reached it).

    Weights: the policy goes to the workers by TorchRL's ``SharedMemWeightSyncScheme(atomic=True)``
    (the v0.16 default, asked for here): each worker keeps a private copy, and
    ``collector.update_policy_weights_()`` copies the trainer's weights into a shared-memory staging
    buffer, tells the workers, and (sync scheme) waits until every worker has copied them (between two
    of its policy calls). ``worker_models`` (``{model_id: module}``) adds a scheme of the same kind per
    module of the workers' envs, ``model_id`` its path from a worker's ``Collector`` (e.g.
    ``"env.transform[0].model"``: the first transform's model) and ``module`` the trainer's copy.
    TorchRL resolves such ids in the workers (``Collector._update_local_model``), but the sender, the
    multi collector, holds no env to resolve them in, so those schemes are initialised on the sender
    here, from ``module`` (TorchRL's pre-initialised form, ``init_on_sender(model=..., devices=...)``);
    push them with ``collector.update_policy_weights_(weights_dict={"policy": None, model_id: None})``.

    ``seed``: ``collector.set_seed(seed)`` (see :func:`worker_env_factories`). Threads: this process
    keeps its torch threads (TorchRL would lower them by the number of workers); every worker runs one.
    Call :func:`shutdown_collector` (or :func:`close_run`) to end the workers.
    """
    if not isinstance(train_env, WorkerEnvs):
        raise TypeError(f"make_collector takes the WorkerEnvs of build_run, got {type(train_env).__name__}")
    num_workers = len(train_env)
    schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
    for model_id, module in (worker_models or {}).items():
        scheme = SharedMemWeightSyncScheme(atomic=True)
        scheme.init_on_sender(model_id=model_id, model=module, devices=[torch.device("cpu")] * num_workers,
                              ctx=_mp_context())
        schemes[model_id] = scheme
    kwargs = dict(frames_per_batch=frames_per_batch, total_frames=total_frames, auto_register_policy_transforms=False,
                  weight_sync_schemes=schemes, num_threads=torch.get_num_threads(), num_sub_threads=1,
                  use_buffers=True)  # the envs' specs are static
    threads = torch.get_num_threads()
    try:
        if sync:
            collector = MultiSyncCollector(train_env.factories, policy, cat_results=0, **kwargs)
        else:
            collector = MultiAsyncCollector(train_env.factories, policy, **kwargs)
    except BaseException:  # TorchRL ends the workers it started; the schemes' queues are ended here
        for scheme in schemes.values():
            with contextlib.suppress(Exception):
                scheme.shutdown()
        torch.set_num_threads(threads)
        raise
    try:
        if seed is not None:
            collector.set_seed(seed)
    except BaseException:
        shutdown_collector(collector)
        raise
    finally:
        torch.set_num_threads(threads)
    return collector


def shutdown_collector(collector) -> None:
    """``collector.shutdown()`` (a multi-process collector's: its workers and their envs end), then its
    weight sync schemes' shutdown, keeping this process's torch threads.

    TorchRL 0.15's multi-process shutdown ends the workers but leaves the sender side of its schemes
    (their queues, the feeder threads of those queues) to the schemes' ``__del__``; run at interpreter
    exit, that ``__del__`` puts a message in a queue, which starts a feeder thread while the
    interpreter shuts down, and the process can hang there. It also raises this process's torch
    threads by the number of workers; they are set back. Safe to call twice.
    """
    threads = torch.get_num_threads()
    try:
        collector.shutdown()
    finally:
        try:
            for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
                scheme.shutdown()  # idempotent (the scheme remembers it)
        finally:
            if torch.get_num_threads() != threads:
                torch.set_num_threads(threads)


def collector_throughput(num_workers: int = 1, *, frames: int = 2000, sync: bool = True, overrides=(),
                         config: str = "a2c") -> dict:
    """Frames per second of an RL example's collection alone, for benchmarks (``benchmarks/scaling.py``).

    Builds the run of ``examples/<config>.yaml`` with the hydra-style ``overrides`` (e.g.
    ``["world_model.random_init=true", "env.num_envs=4"]``) and ``collector.num_workers``,
    ``collector.sync``, ``collector.total_frames=frames``, as the script does (:func:`build_run`, the
    stock ``Collector`` or :func:`make_collector`), then collects ``frames`` frames, calling
    ``collector.update_policy_weights_()`` after every batch as the scripts do, without training.
    Runs in this process with the config's ``threads`` (the workers: one each); with worker
    processes, call it under ``if __name__ == "__main__":`` (they are spawned).

    Returns:
        ``{"num_workers", "sync", "frames", "batches", "startup_s"`` (world model, envs, collector: the
        workers' start, imports and first reset included), ``"collect_s"`` (all batches),
        ``"fps"`` (``frames / collect_s``), ``"fps_after_first"`` (the batches after the first)``}``.
    """
    cfg = OmegaConf.merge(OmegaConf.load(Path(__file__).with_name(f"{config}.yaml")),
                          OmegaConf.from_dotlist([*overrides, f"collector.num_workers={num_workers}",
                                                  f"collector.sync={str(bool(sync)).lower()}",
                                                  f"collector.total_frames={frames}"]))
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.env.seed)
    check_batch_sizes(frames_per_batch=cfg.collector.frames_per_batch, num_envs=cfg.env.num_envs,
                      total_frames=cfg.collector.total_frames)
    started = time.perf_counter()
    model, train_env, eval_env, actor, critic = build_run(cfg)
    collector = None
    try:
        if isinstance(train_env, WorkerEnvs):
            collector = make_collector(train_env, actor, frames_per_batch=cfg.collector.frames_per_batch,
                                       total_frames=frames, sync=cfg.collector.sync, seed=cfg.env.seed)
        else:
            collector = Collector(train_env, actor, frames_per_batch=cfg.collector.frames_per_batch,
                                  total_frames=frames, auto_register_policy_transforms=False)
        ready = time.perf_counter()
        done, batches, first = 0, 0, None
        for batch in collector:
            done, batches = done + batch.numel(), batches + 1
            if first is None:
                first = (time.perf_counter(), done)
            collector.update_policy_weights_()
        end = time.perf_counter()
    finally:
        close_run(collector, train_env, eval_env)
        torch.set_num_threads(threads)
    after = end - first[0]
    return {"num_workers": num_workers, "sync": bool(sync), "frames": done, "batches": batches,
            "startup_s": ready - started, "collect_s": end - ready, "fps": done / (end - ready),
            "fps_after_first": (done - first[1]) / after if after > 0 else float("nan")}


class CheckpointClock:
    """When a run writes its checkpoint: past every ``interval`` frames and every ``minutes`` of wall clock
    (0 or ``None``: never by time), so a slow run (DVRL: ~8 frames/s here) loses little when killed."""

    def __init__(self, interval: int, minutes: float | None = None):
        self.interval, self.seconds = interval, 60.0 * float(minutes or 0)
        self.last = time.time()

    def due(self, before: int, frames: int) -> bool:
        if crossed(self.interval, before, frames) or (self.seconds > 0 and time.time() - self.last >= self.seconds):
            self.last = time.time()
            return True
        return False


class RunRecord:
    """The curves of a run, the TorchRL logger (``get_logger``: csv, tensorboard, wandb, or none) and the summary.

    ``summary.json`` = ``{frames, eval_rewards: [{frames, mean, episodes}], train_reward_curve:
    [{frames, mean}], losses: [{frames, loss_*...}]}``, written atomically at :meth:`finish`.

    With ``belief_model`` (and a logger), :meth:`evaluate` also logs the belief picture of the
    first evaluation episode, filtered with ``num_particles`` particles (the module docstring).
    """

    def __init__(self, out, *, backend: str, exp_name: str, resume: bool = False, belief_model=None,
                 num_particles: int = 10):
        from torchrl.record.loggers import get_logger

        from torchrl_swb.train import set_aside_logs

        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        if not resume and backend not in ("", "none", None):  # a fresh run: the old logs kept beside, not appended to
            set_aside_logs(self.out / "logs", exp_name)
        self.logger = None if backend in ("", "none", None) else get_logger(
            backend, logger_name=str(self.out / "logs"), experiment_name=exp_name)
        self.eval_rewards, self.train_reward_curve, self.losses = [], [], []
        self.belief_model, self.num_particles = belief_model, num_particles
        self.started, self.wall_before = time.time(), 0.0  # wall clock of this process, and of the run before a resume

    def wall_s(self) -> float:
        """Seconds the run has taken so far, the parts before a resume included."""
        return self.wall_before + time.time() - self.started

    def log(self, frames: int, **scalars: float) -> None:
        if self.logger is not None:
            for name, value in scalars.items():
                self.logger.log_scalar(name, float(value), step=frames)

    def train_batch(self, frames: int, batch: TensorDictBase, losses: dict[str, float]) -> None:
        rewards = finished_episode_rewards(batch)
        if rewards.numel():
            mean = float(rewards.mean())
            self.train_reward_curve.append({"frames": frames, "mean": mean})
            self.log(frames, **{"train/reward": mean})
        self.losses.append({"frames": frames, **losses})
        self.log(frames, **{f"train/{k}": v for k, v in losses.items()})

    def evaluation(self, frames: int, episode_rewards: list[float]) -> float:
        mean = sum(episode_rewards) / len(episode_rewards)
        self.eval_rewards.append({"frames": frames, "mean": mean, "episodes": episode_rewards})
        self.log(frames, **{"eval/reward": mean})
        return mean

    def evaluate(self, frames: int, actor, env: TransformedEnv, *, max_steps: int) -> float:
        """Greedy episodes on ``env`` (:func:`evaluation_rollout`): their rewards into the curves and
        the logger (:meth:`evaluation`), and the belief picture of env 0's episode into the logger
        (``eval/belief``, ``eval/belief_strip`` at ``frames``). Returns the mean episode reward."""
        rollout = evaluation_rollout(actor, env, max_steps=max_steps)
        mean = self.evaluation(frames, rollout_rewards(rollout, max_steps))
        if self.logger is not None and self.belief_model is not None:
            log_belief(self.logger, self.belief_model, episode_from_rollout(rollout), step=frames,
                       num_particles=self.num_particles, name="eval/belief")
        return mean

    def state(self) -> dict:
        """The curves so far (plain lists, for a checkpoint)."""
        return {"eval_rewards": self.eval_rewards, "train_reward_curve": self.train_reward_curve,
                "losses": self.losses, "wall_s": self.wall_s()}

    def load_state(self, state: dict) -> None:
        self.eval_rewards = list(state["eval_rewards"])
        self.train_reward_curve = list(state["train_reward_curve"])
        self.losses = list(state["losses"])
        self.wall_before = float(state.get("wall_s", 0.0))

    def finish(self, frames: int, **extra) -> Path:
        summary = {"frames": frames, "eval_rewards": self.eval_rewards,
                   "train_reward_curve": self.train_reward_curve, "losses": self.losses, **extra}
        return _atomic(self.out / "summary.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=1)))


def check_batch_sizes(*, frames_per_batch: int, num_envs: int, total_frames: int) -> None:
    """Refuse batch sizes the collector would silently round, naming the setting."""
    if frames_per_batch < num_envs or frames_per_batch % num_envs:
        raise ValueError(f"collector.frames_per_batch={frames_per_batch} must be a positive multiple of "
                         f"env.num_envs={num_envs} (each batch holds frames_per_batch // num_envs steps per env)")
    if total_frames < frames_per_batch:
        raise ValueError(f"collector.total_frames={total_frames} is below collector.frames_per_batch={frames_per_batch}")


def crossed(interval: int, before: int, after: int) -> bool:
    """Whether a frame count going from ``before`` to ``after`` passed a multiple of ``interval`` (> 0)."""
    return interval > 0 and before // interval < after // interval


def gradient_step(loss_module, optimizer, batch: TensorDictBase, *, max_grad_norm: float) -> dict[str, float]:
    """One Adam step on the sum of the stock loss's ``loss_*`` terms, gradients clipped by norm.

    Returns the detached terms (and ``entropy``, ``grad_norm``) as floats.
    """
    out = loss_module(batch)
    names = [k for k in out.keys() if k.startswith("loss_")]
    total = sum(out[k] for k in names)
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    grad_norm = nn.utils.clip_grad_norm_(loss_module.parameters(), max_grad_norm)
    optimizer.step()
    logged = {k: float(out[k].detach()) for k in names + (["entropy"] if "entropy" in out.keys() else [])}
    return {**logged, "loss": float(total.detach()), "grad_norm": float(grad_norm)}


def check_finite(losses: dict[str, float], frames: int) -> None:
    """Stop a run whose loss became NaN or infinite, naming the term."""
    bad = {k: v for k, v in losses.items() if not math.isfinite(v)}
    if bad:
        raise FloatingPointError(f"non-finite loss at {frames} frames: {bad}")


def finish_run(record: "RunRecord", actor, eval_env, *, frames: int, max_steps: int, checkpoint) -> Path:
    """End of a training run: a last evaluation (unless one ran at ``frames``), close the eval env,
    a last checkpoint (``checkpoint(frames)``) and the summary; returns the summary's path."""
    if record.eval_rewards[-1]["frames"] != frames:
        record.evaluate(frames, actor, eval_env, max_steps=max_steps)
    close_run(None, eval_env)
    checkpoint(frames)
    return record.finish(frames, wall_s=record.wall_s())
