"""DVRL: A2C whose AESMC world model is trained with the agent (paper §6.2; Igl et al. 2018).

Installed (``pip install torchrl_swb``), the same job is the console script ``swb-dvrl``
(``swb-dvrl --help`` lists its options); ``python -m torchrl_swb.examples.dvrl`` too.

    python examples/dvrl.py                                       # the game, AESMC matched to SWB, from scratch
    python examples/dvrl.py logger.out=RUN resume=true            # continue a killed run from RUN/checkpoint.pt
    python examples/dvrl.py env.observable=true                   # the fully observable game
    python examples/dvrl.py model.checkpoint=outputs/aesmc/model.pt   # start from a pretrained AESMC
    python examples/dvrl.py model.preset=tiny model.num_particles=3 env.batched=serial env.num_envs=2 \\
        env.max_steps=10 collector.frames_per_batch=20 collector.total_frames=200 \\
        logger.num_test_episodes=2 logger.out=/tmp/dvrl threads=1           # smoke run
    python examples/dvrl.py collector.num_workers=2                  # 2 collector processes of 2 envs each

The paper's "task-aware" baseline: "For AESMC, we train the world model jointly with the reward
loss as done in DVRL". The recipe of examples/a2c.py with the world model inside the loss:
env = ParallelEnv of the game -> DVRLTransform (the AESMC filter, K particles per env, run without
gradients, never frozen) -> RewardSum, StepCounter; actor and critic each encode the belief with an
AESMCBeliefEncoder; Collector -> DVRLLoss (re-filter the batch with gradients, replaying the
collector's draws; GAE under no_grad; A2CLoss; + lambda * -ELBO) -> one Adam step over actor, critic
and world model, the agent's and the world model's gradients clipped separately. The transform holds
the very model the optimizer trains, so the collector always filters with the latest weights.

Collector processes (``collector.num_workers=W > 1``, sync only): every worker builds its own env
with a :class:`WorkerDVRLTransform` over its own copy of the world model. After every update
``collector.update_policy_weights_(weights_dict={"policy": None, WORLD_MODEL_ID: None})`` sends the
actor's and the world model's weights to the workers by TorchRL's weight sync schemes
(``rl_common.make_collector``; the world model's id is its path in a worker,
``"env.transform[0].model"``), and waits until every worker has them. Each worker writes its
generator states (the draws the update replays) and a checksum of the weights it filtered with into
the batch; the update re-filters each worker's rows with that worker's draws
(:class:`WorkerDVRLLoss`) after checking that every worker filtered with the trainer's weights
(:func:`check_worker_weights`, which stops the run otherwise).

Writes into ``logger.out``: ``summary.json`` ({frames, eval_rewards, train_reward_curve, losses}),
``checkpoint.pt`` (every ``logger.checkpoint_interval`` frames and ``logger.checkpoint_minutes``;
actor, critic, optimizer, the curves so far and the RNG state, world model), ``world_model.pt``
(``AESMCWorldModel.load``) and ``logs/`` (the TorchRL logger's files).
"""
import itertools
import math
import time
from pathlib import Path

import hydra
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

if __package__:  # torchrl_swb.examples.dvrl: the swb-dvrl console script
    from . import rl_common as rl
else:  # python examples/dvrl.py: examples/ is on sys.path
    import rl_common as rl

from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel, parameter_count
from torchrl_swb.baselines.dvrl import AGGREGATIONS, AESMCBeliefEncoder, DVRLLoss, DVRLTransform, refilter
from torchrl_swb.config import SWBConfig

PRESETS = ("sprites", "tiny")
#: what a collector worker's transform writes at every step (collector.num_workers > 1): the state of its
#: generator before the step's filter, and the checksum of the world model it filtered with
DRAW_STATE, WORLD_MODEL_CHECKSUM = "draw_state", "world_model_checksum"
#: the world model's path in a collector worker (its Collector's env, the Compose's first transform):
#: the model_id of its TorchRL weight sync scheme
WORLD_MODEL_ID = "env.transform[0].model"


# ------------------------------------------------------------------------------------ settings
def check_settings(cfg) -> None:
    """Refuse bad values before anything is built, naming the setting."""
    if cfg.model.preset not in PRESETS:
        raise ValueError(f"model.preset must be one of {PRESETS}, got {cfg.model.preset!r}")
    k = cfg.model.num_particles
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"model.num_particles must be a positive int, got {k!r}")
    if not (isinstance(cfg.model.alpha, (int, float)) and 0 < cfg.model.alpha <= 1):
        raise ValueError(f"model.alpha must be in (0, 1], got {cfg.model.alpha!r}")
    lam = cfg.loss.elbo_coeff
    if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not math.isfinite(lam) or lam < 0:
        raise ValueError(f"loss.elbo_coeff must be a finite number >= 0, got {lam!r}")
    if cfg.agent.aggregation not in AGGREGATIONS:
        raise ValueError(f"agent.aggregation must be one of {AGGREGATIONS}, got {cfg.agent.aggregation!r}")
    for name in ("max_grad_norm", "world_model_max_grad_norm"):
        value = cfg.optim[name]
        if not isinstance(value, (int, float)) or not value > 0:
            raise ValueError(f"optim.{name} must be > 0, got {value!r}")
    rl.check_batch_sizes(frames_per_batch=cfg.collector.frames_per_batch, num_envs=cfg.env.num_envs,
                         total_frames=cfg.collector.total_frames)
    _, sync = rl.collector_settings(cfg)
    if not sync:
        raise ValueError("collector.sync=false is refused by dvrl: its update re-filters every batch with the draws "
                         "and the world model that collected it, but an asynchronous worker collects while the world "
                         "model trains (a batch of stale, even mixed, weights); use collector.sync=true")


# --------------------------------------------------------------------------------- world model
def build_world_model(*, preset: str = "sprites", checkpoint: str | None = None,
                      overrides: dict | None = None) -> AESMCWorldModel:
    """``AESMCWorldModel.load(checkpoint)`` if given, else a fresh model of the preset (with overrides).

    ``sprites`` is ``AESMCConfig.matched_to(SWBConfig.sprites())`` (capacity matched to SWB).

    Raises:
        FileNotFoundError: ``checkpoint`` names no file. ValueError: an unknown preset, overrides
            beside a checkpoint, or a file that is not an AESMC checkpoint.
    """
    overrides = dict(overrides or {})
    if checkpoint:
        if overrides:
            raise ValueError(f"model.overrides {overrides} cannot change a loaded model.checkpoint={checkpoint!r}")
        if not Path(checkpoint).is_file():
            raise FileNotFoundError(f"model.checkpoint={checkpoint!r}: no such file; train one with "
                                    "`python examples/pretrain.py model.kind=aesmc` or leave it null to train from scratch")
        return AESMCWorldModel.load(checkpoint)
    if preset not in PRESETS:
        raise ValueError(f"model.preset must be one of {PRESETS}, got {preset!r}")
    config = AESMCConfig.matched_to(SWBConfig.sprites()) if preset == "sprites" else AESMCConfig.tiny()
    return AESMCWorldModel(config.replace(**overrides) if overrides else config)


# ------------------------------------------------------------------------------------------ envs
def model_checksum(model: nn.Module) -> torch.Tensor:
    """An exact fingerprint of ``model``'s weights: the sum of the bit patterns of all its parameters and
    buffers read as integers (int64, 0-dim). Integer sums are exact, so two processes holding the same
    weights get the same value whatever their thread counts (a float sum may round differently); any
    change of a weight changes it (but a permutation of values would not)."""
    total = torch.zeros((), dtype=torch.int64)
    for t in itertools.chain(model.parameters(), model.buffers()):
        flat = t.detach().contiguous().reshape(-1)
        ints = {1: torch.int8, 2: torch.int16, 4: torch.int32, 8: torch.int64}[flat.element_size()]
        total += flat.view(ints).sum(dtype=torch.int64)
    return total


class WorkerDVRLTransform(DVRLTransform):
    """The :class:`DVRLTransform` of a collector worker's env (``collector.num_workers > 1``).

    The worker's generator states cannot be popped by the trainer (``pop_draw_states`` is another
    process's), so every reset and step writes them into the data instead: ``DRAW_STATE`` (uint8,
    ``[*B, state size]``) is the state of the generator before that step's (reset's) filter, the same
    for every env of the worker (one generator filters them all), so ``("next", DRAW_STATE)[..., t]``
    is the ``draw_states[t]`` of :func:`refilter`; ``WORLD_MODEL_CHECKSUM`` (int64 ``[*B, 1]``) is
    :func:`model_checksum` of the weights it filtered with. Nothing is recorded in the transform.
    """

    def __init__(self, model: AESMCWorldModel, **kwargs):
        super().__init__(model, record_draws=False, **kwargs)
        self._state_size = self.generator.get_state().numel()

    def transform_observation_spec(self, observation_spec):
        observation_spec = super().transform_observation_spec(observation_spec)
        shape, device = tuple(observation_spec.shape), observation_spec.device
        observation_spec[DRAW_STATE] = Unbounded((*shape, self._state_size), dtype=torch.uint8, device=device)
        observation_spec[WORLD_MODEL_CHECKSUM] = Unbounded((*shape, 1), dtype=torch.int64, device=device)
        return observation_spec

    def _tag(self, data, state: torch.Tensor):
        batch = tuple(data.batch_size)
        data.set(DRAW_STATE, state.expand(*batch, state.numel()).clone())
        data.set(WORLD_MODEL_CHECKSUM, model_checksum(self.model).expand(*batch, 1).clone())
        return data

    def _reset(self, tensordict, tensordict_reset):
        state = self.generator.get_state()
        return self._tag(super()._reset(tensordict, tensordict_reset), state)

    def _step(self, tensordict, next_tensordict):
        state = self.generator.get_state()
        return self._tag(super()._step(tensordict, next_tensordict), state)


def make_env(env_id: str, model: AESMCWorldModel, *, num_envs: int = 4, batched: str = "parallel",
             num_particles: int = 10, alpha: float = 1.0, seed: int = 0, max_steps: int = 100,
             image_size: int | None = None, observable: bool = False, external: dict | None = None,
             record_draws: bool = True, worker: bool = False) -> tuple[TransformedEnv, DVRLTransform]:
    """``rl_common.make_belief_env`` with a DVRLTransform of ``model``, and that transform (outside the
    batched env: the model runs in this process, on the live weights). ``worker``: a
    :class:`WorkerDVRLTransform` (a collector worker's env; ``record_draws`` ignored).

    Raises:
        ValueError: ``batched`` not "parallel" / "serial", ``num_envs < 1``, or an ``image_size``
            other than the model's.
    """
    size = rl.model_image_size(model, image_size)
    if worker:
        transform = WorkerDVRLTransform(model, num_particles=num_particles, alpha=alpha, seed=seed)
    else:
        transform = DVRLTransform(model, num_particles=num_particles, alpha=alpha, seed=seed, record_draws=record_draws)
    env = rl.make_belief_env(env_id, transform, image_size=size, num_envs=num_envs, batched=batched, seed=seed,
                             max_steps=max_steps, observable=observable, external=external)
    return env, transform


def make_worker_env(*, env_id: str, model: AESMCWorldModel, **kwargs) -> TransformedEnv:
    """The env of one collector worker (:func:`make_env` with ``worker=True``), built in the worker's
    process from a pickled copy of ``model`` (the weight sync scheme of ``WORLD_MODEL_ID`` then gives
    it the trainer's weights, before the first batch and after every update)."""
    return make_env(env_id, model, worker=True, **kwargs)[0]


def worker_draw_states(rows) -> list[torch.Tensor]:
    """The ``draw_states`` of :func:`refilter` for the rows ``[n, T]`` of one collector worker: the
    generator states its :class:`WorkerDVRLTransform` wrote, one per step.

    Raises:
        ValueError: the rows do not come from one worker (their envs' states differ).
    """
    states = rows.get(("next", DRAW_STATE))  # [n, T, S]
    if not bool((states == states[:1]).all()):
        raise ValueError("the rows of a worker hold different generator states: they are not one worker's envs")
    # clones, not views of the batch: torch's Generator.set_state reads a state tensor from the start of its
    # storage, and a view at an offset (any step but the first) crashes the process (torch 2.13, CPU)
    return [state.clone() for state in states[0].unbind(0)]


def check_worker_weights(batch, model: AESMCWorldModel, *, num_workers: int, frames: int) -> None:
    """Every worker's rows of ``batch`` ``[num_envs, T]`` were filtered with ``model``'s weights as they
    are now (the weights of the last update, which the workers got before they collected).

    Raises:
        RuntimeError: naming the worker whose checksum differs (the weights did not reach it).
    """
    expected = int(model_checksum(model))
    for w, rows in enumerate(batch.get(("next", WORLD_MODEL_CHECKSUM)).chunk(num_workers, 0)):
        got = sorted({int(v) for v in rows.reshape(-1)})
        if got != [expected]:
            raise RuntimeError(f"dvrl: collector worker {w} filtered the batch ending at {frames} frames with other "
                               f"world-model weights than the trainer's (checksums {got}, trainer {expected}): the "
                               f"update did not reach it, and its batch cannot be re-filtered as collected")


# ----------------------------------------------------------------------------------------- agent
def _head(in_features: int, out_features: int, hidden: int) -> MLP:
    return MLP(in_features=in_features, out_features=out_features, num_cells=[hidden], activation_class=nn.Tanh)


def make_actor_critic(model: AESMCWorldModel, num_actions: int, action_spec=None, *, embedding_dim: int = 128,
                      hidden_dim: int = 128, aggregation: str = "mean"):
    """A categorical actor and a state-value critic, each with its own AESMCBeliefEncoder.

    actor:  belief [*B, K] -> AESMCBeliefEncoder -> MLP -> logits [*B, A] -> Categorical -> action
    critic: belief [*B, K] -> AESMCBeliefEncoder -> MLP -> state_value [*B, 1]
    """
    if num_actions < 2:
        raise ValueError(f"num_actions must be >= 2 for a policy to choose, got {num_actions}")

    def encoder(key):
        return AESMCBeliefEncoder.for_model(model, embedding_dim, hidden=hidden_dim, out_key=key,
                                            aggregation=aggregation)

    actor_body = TensorDictSequential(
        encoder(rl.ACTOR_EMBEDDING),
        TensorDictModule(_head(embedding_dim, num_actions, hidden_dim), in_keys=[rl.ACTOR_EMBEDDING],
                         out_keys=[rl.LOGITS]),
    )
    actor = ProbabilisticActor(actor_body, in_keys=[rl.LOGITS], spec=action_spec,
                               distribution_class=torch.distributions.Categorical, return_log_prob=True)
    critic = TensorDictSequential(
        encoder(rl.CRITIC_EMBEDDING),
        ValueOperator(_head(embedding_dim, 1, hidden_dim), in_keys=[rl.CRITIC_EMBEDDING]))
    return actor, critic


# ------------------------------------------------------------------------------------- update
class WorkerDVRLLoss(DVRLLoss):
    """:class:`DVRLLoss` on the batch of a ``MultiSyncCollector`` of ``num_workers`` workers
    (``cat_results=0``: worker w's envs are the rows ``w * n`` ... ``(w + 1) * n - 1``).

    Each worker filtered its envs with its own generator (one batched filter step per step), so the
    rows of each worker are re-filtered apart with that worker's draws (:func:`worker_draw_states`),
    the re-filtered rows put back together, and then the joint terms computed on the whole batch
    as ``DVRLLoss.forward`` does (advantage, RL loss, ``loss_elbo`` on the mean of all the ELBO
    terms). ``draw_states`` / ``generator`` are not taken: the draws are in the batch.
    """

    def __init__(self, rl_loss: nn.Module, world_model: AESMCWorldModel, *, num_workers: int, **kwargs):
        super().__init__(rl_loss, world_model, **kwargs)
        self.num_workers = int(num_workers)

    def forward(self, batch, draw_states=None, generator=None):
        if draw_states is not None or generator is not None:
            raise ValueError("WorkerDVRLLoss reads every worker's draws from the batch; pass no draw_states or generator")
        parts = [refilter(self.world_model, rows, alpha=self.alpha, draw_states=worker_draw_states(rows), **self.keys)
                 for rows in batch.chunk(self.num_workers, 0)]
        data = torch.cat([part.batch for part in parts], 0)
        elbo = torch.cat([part.elbo_terms for part in parts]).mean()
        estimator = self.value_estimator if self.value_estimator is not None else self.rl_loss.value_estimator
        with torch.no_grad():  # targets and advantages carry no gradient
            data = estimator(data)
        out = self.rl_loss(data.reshape(-1))
        scale = 3 * self.world_model.config.image_size ** 2 if self.elbo_per_pixel else 1
        out.set("loss_elbo", -self.elbo_coeff * elbo / scale)
        out.set("elbo", elbo.detach())
        return out


def joint_step(loss: DVRLLoss, optimizer, batch, draw_states, *, agent_params, world_model_params,
               max_grad_norm: float, world_model_max_grad_norm: float) -> dict[str, float]:
    """One Adam step on the sum of DVRLLoss's ``loss_*`` terms; the agent's and the world model's
    gradients are clipped by norm separately. Returns the detached terms, ``elbo``, ``entropy`` and
    both pre-clip gradient norms as floats."""
    out = loss(batch, draw_states=draw_states)
    names = [k for k in out.keys() if k.startswith("loss_")]
    total = sum(out[k] for k in names)
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    grad_norm = nn.utils.clip_grad_norm_(agent_params, max_grad_norm)
    wm_grad_norm = nn.utils.clip_grad_norm_(world_model_params, world_model_max_grad_norm)
    optimizer.step()
    logged = {k: float(out[k].detach()) for k in names + [k for k in ("entropy", "elbo") if k in out.keys()]}
    return {**logged, "loss": float(total.detach()), "grad_norm": float(grad_norm),
            "world_model_grad_norm": float(wm_grad_norm)}


@hydra.main(config_path=".", config_name="dvrl", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    # Denormal floats: the gradients of a fresh AESMC decoder, scaled by the per-pixel ELBO, fall
    # below 1e-38, and CPU convolution backward on them ran 8.6x slower (4.5 s vs 0.52 s an 80-frame update)
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.env.seed)
    t0 = time.time()
    check_settings(cfg)

    # --- world model, envs, agent ----------------------------------------------------------------
    model = build_world_model(preset=cfg.model.preset, checkpoint=cfg.model.checkpoint,
                              overrides=OmegaConf.to_container(cfg.model.overrides))
    model.train()
    env_kwargs = dict(num_particles=cfg.model.num_particles, alpha=float(cfg.model.alpha),
                      max_steps=cfg.env.max_steps, image_size=cfg.env.image_size, observable=cfg.env.observable,
                      external=OmegaConf.to_container(cfg.env.external, resolve=True) if cfg.env.get("external") else None)
    num_workers, _ = rl.collector_settings(cfg)
    if num_workers > 1:  # every worker process builds its env (and world model copy); no transform here
        train_env, transform = rl.worker_env_factories(
            make_worker_env, num_envs=cfg.env.num_envs, num_workers=num_workers, seed=cfg.env.seed, env_id=cfg.env.id,
            model=model, batched=cfg.env.batched, **env_kwargs), None
    else:
        train_env, transform = make_env(cfg.env.id, model, num_envs=cfg.env.num_envs, batched=cfg.env.batched,
                                        seed=cfg.env.seed, **env_kwargs)
    eval_env = collector = None
    try:
        eval_env, _ = make_env(cfg.env.id, model, num_envs=cfg.logger.num_test_episodes, batched="serial",
                               seed=cfg.env.seed + 1000, record_draws=False, **env_kwargs)
        spec_env = eval_env if transform is None else train_env  # worker processes: the evaluation env's spec
        actor, critic = make_actor_critic(model, spec_env.action_spec.n, spec_env.action_spec,
                                          embedding_dim=cfg.agent.embedding_dim, hidden_dim=cfg.agent.hidden_dim,
                                          aggregation=cfg.agent.aggregation)

        # --- algorithm: A2C + lambda * -ELBO on re-filtered beliefs ------------------------------------
        advantage = GAE(gamma=cfg.loss.gamma, lmbda=cfg.loss.gae_lambda, value_network=critic,
                        average_gae=cfg.loss.average_gae)
        a2c = A2CLoss(actor_network=actor, critic_network=critic, entropy_coeff=cfg.loss.entropy_coeff,
                      critic_coeff=cfg.loss.critic_coeff, loss_critic_type=cfg.loss.loss_critic_type)
        if transform is None:  # worker processes: each worker's rows re-filtered with its own draws
            loss_module = WorkerDVRLLoss(a2c, model, num_workers=num_workers, alpha=float(cfg.model.alpha),
                                         elbo_coeff=float(cfg.loss.elbo_coeff), elbo_per_pixel=cfg.loss.elbo_per_pixel,
                                         value_estimator=advantage)
        else:
            loss_module = DVRLLoss(a2c, transform, elbo_coeff=float(cfg.loss.elbo_coeff),
                                   elbo_per_pixel=cfg.loss.elbo_per_pixel, value_estimator=advantage)
        agent_params = list(a2c.parameters())
        world_model_params = list(model.parameters())
        assert not {id(p) for p in agent_params} & {id(p) for p in world_model_params}
        wm_lr = cfg.optim.world_model_lr if cfg.optim.world_model_lr is not None else cfg.optim.lr
        optimizer = torch.optim.Adam([{"params": agent_params}, {"params": world_model_params, "lr": wm_lr}],
                                     lr=cfg.optim.lr, eps=cfg.optim.eps)
        record = rl.RunRecord(cfg.logger.out, backend=cfg.logger.backend, exp_name=cfg.logger.exp_name,
                              resume=bool(cfg.resume), num_particles=cfg.model.num_particles,
                              belief_model=model if cfg.logger.get("pictures", True) else None)
        settings = OmegaConf.to_container(cfg, resolve=True)
        print(f"dvrl: AESMC world model {parameter_count(model):,} parameters "
              f"({cfg.model.checkpoint or cfg.model.preset}), K = {cfg.model.num_particles}, "
              f"elbo_coeff = {cfg.loss.elbo_coeff}")

        def checkpoint(frames):
            rl.save_checkpoint(record.out / "checkpoint.pt", actor=actor, critic=critic, optimizer=optimizer,
                               frames=frames, world_model_config=model.config, settings=settings, record=record,
                               extra={"world_model": model.state_dict()})
            model.save(record.out / "world_model.pt")

        # --- training loop ---------------------------------------------------------------------------------
        frames, collector, clock = rl.start_training(cfg, "dvrl", train_env=train_env, actor=actor,
                                                     critic=critic, optimizer=optimizer, record=record,
                                                     settings=settings, eval_env=eval_env, world_model=model,
                                                     worker_models=None if transform is not None else {WORLD_MODEL_ID: model})
        if transform is not None:
            transform.pop_draw_states()  # the collection of the first batch starts here
        pbar = tqdm.tqdm(total=cfg.collector.total_frames, initial=frames, disable=not cfg.logger.progress)
        for batch in collector or []:  # [num_envs, frames_per_batch // num_envs]
            before, frames = frames, frames + batch.numel()
            if transform is None:  # the workers' draws are in the batch; they filtered with the trainer's weights
                check_worker_weights(batch, model, num_workers=num_workers, frames=frames)
            losses = joint_step(loss_module, optimizer, batch, None if transform is None else transform.pop_draw_states(),
                                agent_params=agent_params, world_model_params=world_model_params,
                                max_grad_norm=cfg.optim.max_grad_norm,
                                world_model_max_grad_norm=cfg.optim.world_model_max_grad_norm)
            rl.check_finite(losses, frames)
            record.train_batch(frames, batch, losses)
            if transform is None:  # the actor's and the world model's new weights to every worker (TorchRL's schemes)
                collector.update_policy_weights_(weights_dict={"policy": None, WORLD_MODEL_ID: None})
            else:
                collector.update_policy_weights_()
            if rl.crossed(cfg.logger.test_interval, before, frames):
                mean = record.evaluate(frames, actor, eval_env, max_steps=cfg.env.max_steps)
                pbar.set_postfix(eval_reward=f"{mean:.2f}", elbo=f"{losses['elbo']:.0f}")
            if clock.due(before, frames):
                checkpoint(frames)
            pbar.update(batch.numel())
        pbar.close()
        if collector is not None:  # its workers too (collector.num_workers > 1)
            rl.shutdown_collector(collector)

        # --- final evaluation, checkpoint, summary --------------------------------------------------------
        path = rl.finish_run(record, actor, eval_env, frames=frames, max_steps=cfg.env.max_steps, checkpoint=checkpoint)
        print(f"dvrl: {frames} frames in {time.time() - t0:.0f} s; eval reward {record.eval_rewards[0]['mean']:.2f} -> "
              f"{record.eval_rewards[-1]['mean']:.2f}; last loss {record.losses[-1]['loss']:.4f}, "
              f"elbo {record.losses[-1]['elbo']:.1f}; wrote {path}")
    finally:  # every process ends: the collector's and the envs' workers (ParallelEnv)
        rl.close_run(collector, train_env, eval_env)


if __name__ == "__main__":
    main()
