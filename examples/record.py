"""Record a dataset of random-policy episodes through TorchRL, then draw one episode.

Installed (``pip install torchrl_swb``), the same job is the console script ``swb-record``
(``swb-record --help`` lists its options); ``python -m torchrl_swb.examples.record`` too.

    python examples/record.py                                  # the embedded default
    python examples/record.py env.id=swb/BranchingSprites-Spawn4-v0 record.num_episodes=1000 \
        env.max_steps=100 record.out=data/spawn4

The dataset is a memory-mapped TensorDict [episodes, T] (see torchrl_swb.data); a killed
recording leaves only a hidden ``.NAME.partial-PID`` folder, never a dataset that looks complete.
"""
import hydra
from omegaconf import DictConfig, OmegaConf

from torchrl_swb.data import is_package_env, load_dataset, record_dataset
from torchrl_swb.viz import save_episode


@hydra.main(config_path=".", config_name="record", version_base="1.3")
def main(cfg: DictConfig) -> None:
    # --- record -------------------------------------------------------------------------------
    env_id = OmegaConf.to_container(cfg.env.id, resolve=True) if OmegaConf.is_config(cfg.env.id) else cfg.env.id
    external = cfg.env.get("external")
    if is_package_env(env_id):
        if external:
            raise ValueError(f"env.external is for an env that is not the package's; {env_id!r} is one of its own")
        env_kwargs = {"image_size": cfg.env.image_size, "segments": cfg.env.segments}
    else:
        if cfg.env.segments:
            raise ValueError("env.segments needs one of the package's envs (they draw each object alone)")
        env_kwargs = {"image_size": cfg.env.image_size, **(OmegaConf.to_container(external, resolve=True) or {})}
    probs = cfg.record.get("action_probs")
    path = record_dataset(
        env_id,
        cfg.record.out,
        num_episodes=cfg.record.num_episodes,
        max_steps=cfg.env.max_steps,
        num_envs=cfg.env.num_envs,
        seed=cfg.record.seed,
        env_kwargs=env_kwargs,
        overwrite=cfg.record.overwrite,
        progress=cfg.record.progress,
        action_probs=None if probs is None else list(probs),
    )
    dataset = load_dataset(path)
    print(f"dataset {path}: {tuple(dataset.batch_size)} [episodes, T], {dataset.bytes() / 2**20:.1f} MiB")

    # --- picture ------------------------------------------------------------------------------
    if cfg.viz.enabled:
        png, gif = save_episode(dataset[cfg.viz.episode], cfg.viz.out, every=cfg.viz.every)
        print(f"episode {cfg.viz.episode}: {png} (strip), {gif}")


if __name__ == "__main__":
    main()
