"""PPO on the Structured World Belief: the agent reads the belief, never the frame (paper §5, §6.2).

Installed (``pip install torchrl_swb``), the same job is the console script ``swb-ppo``
(``swb-ppo --help`` lists its options); ``python -m torchrl_swb.examples.ppo`` too.

    python examples/ppo.py world_model.checkpoint=outputs/pretrain/model.pt          # the game
    python examples/ppo.py logger.out=RUN resume=true                                # continue a killed run from RUN/checkpoint.pt
    python examples/ppo.py world_model.checkpoint=outputs/pretrain/model.pt env.observable=true
    python examples/ppo.py world_model.random_init=true world_model.random_init_preset=tiny \\
        env.batched=serial env.num_envs=2 env.max_steps=10 collector.frames_per_batch=40 \\
        collector.total_frames=200 loss.mini_batch_size=20 logger.num_test_episodes=2 logger.out=/tmp/ppo

TorchRL's stock recipe (sota-implementations/ppo) with the belief in front:
env = ParallelEnv of the game -> SWBTransform (frozen world model, K particles per env) ->
RewardSum, StepCounter; actor and critic each encode the belief with a BeliefEncoder; Collector ->
for each epoch: GAE (no grad) -> replay buffer of the batch -> ClipPPOLoss on minibatches drawn
without replacement -> Adam with clipped gradients. ``collector.num_workers=W`` collects in W worker
processes instead, each with its own envs and SWBTransform (rl_common.make_collector).

Writes into ``logger.out``: ``summary.json`` ({frames, eval_rewards, train_reward_curve, losses}),
``checkpoint.pt`` (every ``logger.checkpoint_interval`` frames and ``logger.checkpoint_minutes``;
actor, critic, optimizer, the curves so far and the RNG state) and ``logs/`` (the TorchRL logger's files).
"""
import time

import hydra
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

if __package__:  # torchrl_swb.examples.ppo: the swb-ppo console script
    from . import rl_common as rl
else:  # python examples/ppo.py: examples/ is on sys.path
    import rl_common as rl


@hydra.main(config_path=".", config_name="ppo", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.env.seed)
    t0 = time.time()
    rl.check_batch_sizes(frames_per_batch=cfg.collector.frames_per_batch, num_envs=cfg.env.num_envs,
                         total_frames=cfg.collector.total_frames)
    if cfg.loss.mini_batch_size < 1 or cfg.collector.frames_per_batch % cfg.loss.mini_batch_size:
        raise ValueError(f"loss.mini_batch_size={cfg.loss.mini_batch_size} must divide "
                         f"collector.frames_per_batch={cfg.collector.frames_per_batch}")
    num_mini_batches = cfg.collector.frames_per_batch // cfg.loss.mini_batch_size

    if cfg.agent.input == "lstm":
        raise ValueError("agent.input=lstm runs with examples/a2c.py (PPO's minibatches would cut the LSTM's sequences)")
    # --- world model, envs, agent ----------------------------------------------------------------
    model, train_env, eval_env, actor, critic = rl.build_run(cfg)
    collector = None
    try:
        # --- algorithm: GAE + clipped PPO on minibatches -----------------------------------------------
        advantage = GAE(gamma=cfg.loss.gamma, lmbda=cfg.loss.gae_lambda, value_network=critic,
                        average_gae=cfg.loss.average_gae)
        loss_module = ClipPPOLoss(actor_network=actor, critic_network=critic, clip_epsilon=cfg.loss.clip_epsilon,
                                  entropy_coeff=cfg.loss.entropy_coeff, critic_coeff=cfg.loss.critic_coeff,
                                  loss_critic_type=cfg.loss.loss_critic_type,
                                  normalize_advantage=cfg.loss.normalize_advantage)
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.optim.lr, eps=cfg.optim.eps)
        buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.collector.frames_per_batch),
                                        sampler=SamplerWithoutReplacement(), batch_size=cfg.loss.mini_batch_size)
        record = rl.RunRecord(cfg.logger.out, backend=cfg.logger.backend, exp_name=cfg.logger.exp_name,
                              resume=bool(cfg.resume), num_particles=cfg.world_model.num_particles,
                              belief_model=model if cfg.logger.get("pictures", True) else None)
        settings = OmegaConf.to_container(cfg, resolve=True)

        def checkpoint(frames):
            rl.save_checkpoint(record.out / "checkpoint.pt", actor=actor, critic=critic, optimizer=optimizer,
                               frames=frames, world_model_config=None if model is None else model.config,
                               settings=settings, record=record)

        # --- training loop ---------------------------------------------------------------------------------
        frames, collector, clock = rl.start_training(cfg, "ppo", train_env=train_env, actor=actor,
                                                     critic=critic, optimizer=optimizer, record=record,
                                                     settings=settings, eval_env=eval_env)
        pbar = tqdm.tqdm(total=cfg.collector.total_frames, initial=frames, disable=not cfg.logger.progress)
        for batch in collector or []:  # [num_envs, frames_per_batch // num_envs]
            before, frames = frames, frames + batch.numel()
            steps = []
            for _ in range(cfg.loss.ppo_epochs):
                with torch.no_grad():  # advantages from the critic of this epoch
                    batch = advantage(batch)
                buffer.extend(batch.reshape(-1))  # overwrites the previous epoch's copy
                for _ in range(num_mini_batches):
                    steps.append(rl.gradient_step(loss_module, optimizer, buffer.sample(),
                                                  max_grad_norm=cfg.optim.max_grad_norm))
            losses = {k: sum(s[k] for s in steps) / len(steps) for k in steps[0]}  # mean over minibatches
            rl.check_finite(losses, frames)
            record.train_batch(frames, batch, losses)
            collector.update_policy_weights_()
            if rl.crossed(cfg.logger.test_interval, before, frames):
                mean = record.evaluate(frames, actor, eval_env, max_steps=cfg.env.max_steps)
                pbar.set_postfix(eval_reward=f"{mean:.2f}")
            if clock.due(before, frames):
                checkpoint(frames)
            pbar.update(batch.numel())
        pbar.close()
        if collector is not None:  # its workers too (collector.num_workers > 1)
            rl.shutdown_collector(collector)

        # --- final evaluation, checkpoint, summary --------------------------------------------------------
        path = rl.finish_run(record, actor, eval_env, frames=frames, max_steps=cfg.env.max_steps, checkpoint=checkpoint)
        print(f"ppo: {frames} frames in {time.time() - t0:.0f} s; eval reward {record.eval_rewards[0]['mean']:.2f} -> "
              f"{record.eval_rewards[-1]['mean']:.2f}; last loss {record.losses[-1]['loss']:.4f}; wrote {path}")
    finally:  # every process ends: the collector's and the envs' workers (ParallelEnv)
        rl.close_run(collector, train_env, eval_env)


if __name__ == "__main__":
    main()
