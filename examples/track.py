"""Track fresh episodes with a pretrained SWB world model: belief pictures, GIFs and quick metrics.

Installed (``pip install torchrl_swb``), the same job is the console script ``swb-track``
(``swb-track --help`` lists its options); ``python -m torchrl_swb.examples.track`` too.

    python examples/track.py                                        # the shipped branching_sprites model
    python examples/track.py model.checkpoint=outputs/pretrain/model.pt filter.num_particles=30

Episodes come from ``reset(seed=10000 + e)`` (seeds no recording uses). For each of the first
``viz.episodes`` episodes it writes ``OUT/episodeE.png`` (observations on top, the last 8 positions
of every active file of every particle below, coloured by id; filled = visible, hollow = hidden;
ground truth as white crosses) and ``OUT/episodeE.gif``; over all episodes the quick tracking
figures of :mod:`torchrl_swb.tracking` go to ``OUT/metrics.json`` beside the bars of the
world-model issue.
"""
import json
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from torchrl_swb.evaluate import heldout_episodes, tracking_figures
from torchrl_swb.model import SWBWorldModel
from torchrl_swb.tracking import QUALITY_BARS, meets_quality_bar
from torchrl_swb.viz import belief_figure_from_model


def load_model(cfg: DictConfig) -> SWBWorldModel:
    """The model named by ``model.checkpoint`` (a file) or ``model.pretrained`` (a shipped name)."""
    if cfg.model.checkpoint:
        return SWBWorldModel.load(cfg.model.checkpoint)
    if cfg.model.pretrained:
        return SWBWorldModel.from_pretrained(cfg.model.pretrained)
    raise ValueError("set model.checkpoint (a file from examples/pretrain.py) or model.pretrained (a shipped name)")


@hydra.main(config_path=".", config_name="track", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(int(cfg.threads))
    t0 = time.time()
    model = load_model(cfg).eval()
    S = model.config.image_size
    env_id = OmegaConf.to_container(cfg.env.id, resolve=True) if OmegaConf.is_config(cfg.env.id) else cfg.env.id
    ext = cfg.env.get("external")
    probs = cfg.env.get("action_probs")
    episodes = heldout_episodes(env_id, num_episodes=cfg.env.episodes, steps=cfg.env.steps, image_size=S,
                                min_steps=cfg.env.get("min_steps"), action_probs=None if probs is None else list(probs),
                                **(OmegaConf.to_container(ext, resolve=True) if ext else {}))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    K, N = cfg.filter.num_particles, cfg.filter.num_files
    for e in tqdm(range(min(cfg.viz.episodes, cfg.env.episodes)), desc="belief pictures", unit="episode"):
        png, gif = belief_figure_from_model(model, episodes[e], num_particles=K, path=out / f"episode{e}",
                                            seed=cfg.filter.seed, segments=cfg.viz.segments)
        print(f"episode {e}: {png}, {gif}")
    if "gt_position" not in episodes.keys():  # an env without a ground-truth reader: how well it explains the frames
        from torchrl_swb.evaluate import fit_figures

        figures = fit_figures(model, episodes, num_particles=K, seed=cfg.filter.seed)
        (out / "metrics.json").write_text(json.dumps({"env": env_id, "figures": figures}, indent=2, default=float))
        print(", ".join(f"{k} {v:.4g}" for k, v in figures.items()) + f"; wrote {out / 'metrics.json'}")
        return
    figures = tracking_figures(model, episodes, num_particles=K, num_files=N, seed=cfg.filter.seed,
                               min_gap=int(cfg.get("figures", {}).get("min_gap", 10)))
    figures["meets_bar"] = meets_quality_bar(figures)
    summary = {"env": env_id, "episodes": cfg.env.episodes, "steps": cfg.env.steps, "num_particles": K,
               "model": cfg.model.checkpoint or cfg.model.pretrained, "min_gap": int(cfg.get("figures", {}).get("min_gap", 10)),
               "bars": {k: list(v) for k, v in QUALITY_BARS.items()},
               "figures": figures, "seconds": round(time.time() - t0, 1)}
    (out / "metrics.json").write_text(json.dumps(summary, indent=2, default=float))
    for k, (op, bar) in QUALITY_BARS.items():
        print(f"{k:28s} {figures[k]:.3f}  (bar {op} {bar}: {'met' if figures['meets_bar'][k] else 'not met'})")
    print(f"wrote {out / 'metrics.json'} in {summary['seconds']} s")


if __name__ == "__main__":
    main()
