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
from omegaconf import DictConfig

from torchrl_swb.data import load_dataset, record_dataset
from torchrl_swb.viz import save_episode


@hydra.main(config_path=".", config_name="record", version_base="1.3")
def main(cfg: DictConfig) -> None:
    # --- record -------------------------------------------------------------------------------
    path = record_dataset(
        cfg.env.id,
        cfg.record.out,
        num_episodes=cfg.record.num_episodes,
        max_steps=cfg.env.max_steps,
        num_envs=cfg.env.num_envs,
        seed=cfg.record.seed,
        env_kwargs={"image_size": cfg.env.image_size, "segments": cfg.env.segments},
        overwrite=cfg.record.overwrite,
        progress=cfg.record.progress,
    )
    dataset = load_dataset(path)
    print(f"dataset {path}: {tuple(dataset.batch_size)} [episodes, T], {dataset.bytes() / 2**20:.1f} MiB")

    # --- picture ------------------------------------------------------------------------------
    if cfg.viz.enabled:
        png, gif = save_episode(dataset[cfg.viz.episode], cfg.viz.out, every=cfg.viz.every)
        print(f"episode {cfg.viz.episode}: {png} (strip), {gif}")


if __name__ == "__main__":
    main()
