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

The paper's "task-aware" baseline: "For AESMC, we train the world model jointly with the reward
loss as done in DVRL". The recipe of examples/a2c.py with the world model inside the loss:
env = ParallelEnv of the game -> DVRLTransform (the AESMC filter, K particles per env, run without
gradients, never frozen) -> RewardSum, StepCounter; actor and critic each encode the belief with an
AESMCBeliefEncoder; Collector -> DVRLLoss (re-filter the batch with gradients, replaying the
collector's draws; GAE under no_grad; A2CLoss; + lambda * -ELBO) -> one Adam step over actor, critic
and world model, the agent's and the world model's gradients clipped separately. The transform holds
the very model the optimizer trains, so the collector always filters with the latest weights.

Writes into ``logger.out``: ``summary.json`` ({frames, eval_rewards, train_reward_curve, losses}),
``checkpoint.pt`` (every ``logger.checkpoint_interval`` frames and ``logger.checkpoint_minutes``;
actor, critic, optimizer, the curves so far and the RNG state, world model), ``world_model.pt``
(``AESMCWorldModel.load``) and ``logs/`` (the TorchRL logger's files).
"""
import math
import time
from pathlib import Path

import hydra
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

if __package__:  # torchrl_swb.examples.dvrl: the swb-dvrl console script
    from . import rl_common as rl
else:  # python examples/dvrl.py: examples/ is on sys.path
    import rl_common as rl

from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel, parameter_count
from torchrl_swb.baselines.dvrl import AGGREGATIONS, AESMCBeliefEncoder, DVRLLoss, DVRLTransform
from torchrl_swb.config import SWBConfig

PRESETS = ("sprites", "tiny")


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
def make_env(env_id: str, model: AESMCWorldModel, *, num_envs: int = 4, batched: str = "parallel",
             num_particles: int = 10, alpha: float = 1.0, seed: int = 0, max_steps: int = 100,
             image_size: int | None = None, observable: bool = False, external: dict | None = None,
             record_draws: bool = True) -> tuple[TransformedEnv, DVRLTransform]:
    """``rl_common.make_belief_env`` with a DVRLTransform of ``model``, and that transform (outside the
    batched env: the model runs in this process, on the live weights).

    Raises:
        ValueError: ``batched`` not "parallel" / "serial", ``num_envs < 1``, or an ``image_size``
            other than the model's.
    """
    size = rl.model_image_size(model, image_size)
    transform = DVRLTransform(model, num_particles=num_particles, alpha=alpha, seed=seed, record_draws=record_draws)
    env = rl.make_belief_env(env_id, transform, image_size=size, num_envs=num_envs, batched=batched, seed=seed,
                             max_steps=max_steps, observable=observable, external=external)
    return env, transform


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
    train_env, transform = make_env(cfg.env.id, model, num_envs=cfg.env.num_envs, batched=cfg.env.batched,
                                    seed=cfg.env.seed, **env_kwargs)
    eval_env = collector = None
    try:
        eval_env, _ = make_env(cfg.env.id, model, num_envs=cfg.logger.num_test_episodes, batched="serial",
                               seed=cfg.env.seed + 1000, record_draws=False, **env_kwargs)
        actor, critic = make_actor_critic(model, train_env.action_spec.n, train_env.action_spec,
                                          embedding_dim=cfg.agent.embedding_dim, hidden_dim=cfg.agent.hidden_dim,
                                          aggregation=cfg.agent.aggregation)

        # --- algorithm: A2C + lambda * -ELBO on re-filtered beliefs ------------------------------------
        advantage = GAE(gamma=cfg.loss.gamma, lmbda=cfg.loss.gae_lambda, value_network=critic,
                        average_gae=cfg.loss.average_gae)
        a2c = A2CLoss(actor_network=actor, critic_network=critic, entropy_coeff=cfg.loss.entropy_coeff,
                      critic_coeff=cfg.loss.critic_coeff, loss_critic_type=cfg.loss.loss_critic_type)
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
                                                     settings=settings, eval_env=eval_env, world_model=model)
        transform.pop_draw_states()  # the collection of the first batch starts here
        pbar = tqdm.tqdm(total=cfg.collector.total_frames, initial=frames, disable=not cfg.logger.progress)
        for batch in collector or []:  # [num_envs, frames_per_batch // num_envs]
            before, frames = frames, frames + batch.numel()
            losses = joint_step(loss_module, optimizer, batch, transform.pop_draw_states(), agent_params=agent_params,
                                world_model_params=world_model_params, max_grad_norm=cfg.optim.max_grad_norm,
                                world_model_max_grad_norm=cfg.optim.world_model_max_grad_norm)
            rl.check_finite(losses, frames)
            record.train_batch(frames, batch, losses)
            collector.update_policy_weights_()
            if rl.crossed(cfg.logger.test_interval, before, frames):
                mean = record.evaluate(frames, actor, eval_env, max_steps=cfg.env.max_steps)
                pbar.set_postfix(eval_reward=f"{mean:.2f}", elbo=f"{losses['elbo']:.0f}")
            if clock.due(before, frames):
                checkpoint(frames)
            pbar.update(batch.numel())
        pbar.close()
        if collector is not None:
            collector.shutdown()

        # --- final evaluation, checkpoint, summary --------------------------------------------------------
        path = rl.finish_run(record, actor, eval_env, frames=frames, max_steps=cfg.env.max_steps, checkpoint=checkpoint)
        print(f"dvrl: {frames} frames in {time.time() - t0:.0f} s; eval reward {record.eval_rewards[0]['mean']:.2f} -> "
              f"{record.eval_rewards[-1]['mean']:.2f}; last loss {record.losses[-1]['loss']:.4f}, "
              f"elbo {record.losses[-1]['elbo']:.1f}; wrote {path}")
    finally:  # every process ends: the collector's and the envs' workers (ParallelEnv)
        rl.close_run(collector, train_env, eval_env)


if __name__ == "__main__":
    main()
