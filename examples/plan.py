"""Plan with a pretrained world model in its game: random shooting or MCTS-lite on the belief.

Installed, the same job is the console script ``swb-plan`` (``swb-plan --help``);
``python -m torchrl_swb.examples.plan`` too.

    python examples/plan.py                                         # the maze, the shipped SWB model, K = 10
    python examples/plan.py world=foodchase planner.kind=mcts
    python examples/plan.py planner.simulator=true                  # the planner over copies of the env (the ceiling)

The env is ``TransformedEnv(make_torchrl_env(id), SWBTransform(model, K))``; the planner is a
TensorDict module policy (:mod:`torchrl_swb.planner`) over an
:class:`~torchrl_swb.imagination.ImaginationEnv` of the world model and its reward head. Each
episode's return is printed; ``OUT/summary.json`` holds them, ``OUT/episodeE.gif`` the observations
with the imagined futures drawn over them.
"""
import json
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig
from tqdm import tqdm

WORLDS = {"maze": ("swb/Maze-v0", 5), "foodchase": ("swb/FoodChase3D-v0", 9)}
KINDS = {"swb": "", "aesmc": "aesmc_"}


def load(cfg: DictConfig):
    """``(world model, reward head)`` named by the config (shipped files by default)."""
    from torchrl_swb import AESMCWorldModel, SWBWorldModel
    from torchrl_swb.pretrained import checkpoint_path
    from torchrl_swb.reward import load_reward_head

    if cfg.world not in WORLDS:
        raise ValueError(f"world must be one of {sorted(WORLDS)}, got {cfg.world!r}")
    if cfg.model.kind not in KINDS:
        raise ValueError(f"model.kind must be one of {sorted(KINDS)}, got {cfg.model.kind!r}")
    path = cfg.model.checkpoint or checkpoint_path(f"{KINDS[cfg.model.kind]}{cfg.world}")
    model = (SWBWorldModel if cfg.model.kind == "swb" else AESMCWorldModel).load(path).eval()
    head_path = cfg.model.reward_head
    if not head_path:
        name = f"{cfg.world}_{cfg.model.kind}_reward"
        try:
            head_path = checkpoint_path(name)
        except ValueError:
            raise ValueError(f"no shipped reward head {name!r}: fit one with `python benchmarks/planning.py --world "
                             f"{cfg.world} --rows {cfg.model.kind}_K10_rs --episodes 0` and pass "
                             f"model.reward_head=outputs/planning/heads/{name}.pt") from None
    head, _ = load_reward_head(head_path)
    return model, head


def make_planner(cfg: DictConfig, model, head, gym_env, num_actions: int, seed: int):
    from torchrl_swb.imagination import ImaginationEnv
    from torchrl_swb.planner import BeliefSimulator, MCTSPlanner, RandomShootingPlanner, TrueSimulator

    p = cfg.planner
    if p.simulator == "true":
        sim = TrueSimulator(gym_env)
    elif p.simulator == "belief":
        sim = BeliefSimulator(ImaginationEnv(model, head, num_actions=num_actions, num_particles=int(p.num_particles),
                                             seed=seed))
    else:
        raise ValueError(f"planner.simulator must be belief or true, got {p.simulator!r}")
    kw = dict(num_actions=num_actions, num_futures=int(p.num_futures), depth=int(p.depth), gamma=float(p.gamma), seed=seed)
    if p.kind == "rs":
        planner = RandomShootingPlanner(sim, **kw)
    elif p.kind == "mcts":
        planner = MCTSPlanner(sim, tree_depth=int(p.tree_depth), wave=int(p.wave), **kw)
    else:
        raise ValueError(f"planner.kind must be rs or mcts, got {p.kind!r}")
    planner.record = True
    return planner


def run_episode(cfg: DictConfig, model, head, seed: int, gif_path: Path | None) -> dict:
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import step_mdp

    from torchrl_swb.envs import make_torchrl_env
    from torchrl_swb.transform import SWBTransform
    from torchrl_swb.viz import futures_overlay

    env_id, A = WORLDS[cfg.world]
    base = make_torchrl_env(env_id, ground_truth=False, max_steps=int(cfg.env.max_steps),
                            image_size=model.config.image_size)  # the frames the model reads
    belief = cfg.planner.simulator == "belief"
    env = TransformedEnv(base, SWBTransform(model, num_particles=int(cfg.planner.num_particles), seed=seed)) \
        if belief else base
    frames, total, steps, seconds, actions = [], 0.0, 0, [], []
    try:
        env.set_seed(seed)
        planner = make_planner(cfg, model, head, base._env, A, seed)
        td = env.reset()
        for _ in tqdm(range(int(cfg.env.max_steps)), desc=f"episode seed {seed}", unit="step", leave=False):
            t0 = time.perf_counter()
            td = planner(td)
            seconds.append(time.perf_counter() - t0)
            actions.append(int(td["action"]))
            if gif_path is not None:
                if planner.last_futures is not None:
                    first, pos, active = planner.last_futures
                    frames.append(futures_overlay(td["pixels"], pos, active, chosen=int(td["action"]), first=first))
                else:
                    frames.append(np.kron(td["pixels"].numpy(), np.ones((4, 4, 1), dtype=np.uint8)))
            td = env.step(td)
            total += float(td["next", "reward"].sum())
            steps += 1
            if bool(td["next", "done"].any()):
                break
            td = step_mdp(td)
    finally:
        env.close()
    if gif_path is not None and frames:
        import imageio.v3 as iio

        iio.imwrite(gif_path, np.stack(frames), extension=".gif", duration=100, loop=0)
    return {"seed": seed, "return": total, "steps": steps, "actions": actions,
            "decision_s": float(np.median(seconds)) if seconds else 0.0}


@hydra.main(config_path=".", config_name="plan", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(int(cfg.seed))
    model, head = load(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = []
    for e in range(int(cfg.env.episodes)):
        seed = int(cfg.env.seed) + e
        rec = run_episode(cfg, model, head, seed, out / f"episode{e}.gif" if cfg.gif else None)
        episodes.append(rec)
        print(f"episode {e} (seed {seed}): return {rec['return']:+.3f} in {rec['steps']} steps, "
              f"{rec['decision_s']:.3f} s a decision" + (f"; {out / f'episode{e}.gif'}" if cfg.gif else ""))
    returns = [r["return"] for r in episodes]
    summary = {"world": cfg.world, "model": cfg.model.kind, "planner": dict(cfg.planner), "episodes": episodes,
               "mean_return": float(np.mean(returns))}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"mean return {summary['mean_return']:+.3f} over {len(returns)} episodes; wrote {out / 'summary.json'}")


if __name__ == "__main__":
    main()
