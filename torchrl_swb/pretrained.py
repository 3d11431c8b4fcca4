"""The shipped pretrained checkpoints: their names, what each one is for, and where its file is.

The files are the repository's ``checkpoints/NAME.pt``. That folder installs as the package
``torchrl_swb.checkpoints`` (see ``setup.cfg``), so a wheel carries them and
:func:`checkpoint_path` finds them through :mod:`importlib.resources`, in an editable install
and in a normal one alike. ``python -m torchrl_swb.pretrained`` prints a table of them.

Importing this module imports no torch (only :func:`main` reads the files).

>>> from torchrl_swb.pretrained import PRETRAINED, checkpoint_path, list_pretrained
>>> list_pretrained()[:3]
['branching_sprites', 'maze', 'foodchase']
>>> PRETRAINED["maze"].env_id, PRETRAINED["aesmc_sprites_probe"].kind
('swb/Maze-v0', 'probe')
>>> checkpoint_path("maze").name, checkpoint_path("maze").is_file()
('maze.pt', True)
"""
from __future__ import annotations

import importlib.resources
from dataclasses import dataclass
from pathlib import Path

__all__ = ["PRETRAINED", "Pretrained", "checkpoint_path", "list_pretrained", "main"]

_SPRITES = "swb/BranchingSprites-NoSpawn2-v0"


@dataclass(frozen=True)
class Pretrained:
    """One shipped checkpoint."""

    name: str  #: the file is ``checkpoints/{name}.pt``
    kind: str  #: ``"SWB"`` (an SWBWorldModel), ``"AESMC"`` (an AESMCWorldModel), ``"probe"`` (a PositionProbe) or ``"reward"`` (a RewardHead)
    world: str  #: ``"sprites"``, ``"maze"``, ``"foodchase"`` (as ``benchmarks/tracking_quick.py --world``) or ``"minigrid"`` (``benchmarks/own_env.py --world``)
    env_id: str  #: the gymnasium id it was trained on and is evaluated on (a worked example's: ``torchrl_swb.external.EXAMPLE_ENVS``)
    about: str  #: one line


#: The shipped checkpoints, the SWB world models of the three worlds first.
PRETRAINED: dict[str, Pretrained] = {p.name: p for p in (
    Pretrained("branching_sprites", "SWB", "sprites", _SPRITES, "the shipped Branching Sprites world model"),
    Pretrained("maze", "SWB", "maze", "swb/Maze-v0", "the maze world model"),
    Pretrained("foodchase", "SWB", "foodchase", "swb/FoodChase3D-v0", "the Food Chase 3D world model"),
    Pretrained("branching_sprites_colour", "SWB", "sprites", _SPRITES,
               "Branching Sprites drawn in their colours (re-attachment 0.74 < 0.8; docs/experiments/appearance.md)"),
    Pretrained("branching_sprites_clock", "SWB", "sprites", _SPRITES,
               "branching_sprites_colour with a learned appearance clock: hidden sprites' current colour "
               "imagined (docs/experiments/appearance.md)"),
    Pretrained("branching_sprites_motion", "SWB", "sprites", _SPRITES,
               "branching_sprites with a learned branch motion prior instead of the hand-set walk (grey; "
               "docs/experiments/imagination.md)"),
    Pretrained("branching_sprites_clock_motion", "SWB", "sprites", _SPRITES,
               "branching_sprites_clock with a learned branch motion prior: hidden sprites imagined without "
               "the hand-set walk (docs/experiments/imagination.md)"),
    Pretrained("maze_motion", "SWB", "maze", "swb/Maze-v0",
               "maze with a learned step motion prior (the walls around a hidden enemy, its what): hidden "
               "enemies imagined along the corridors (docs/experiments/imagination.md)"),
    Pretrained("maze_reasoning", "SWB", "maze", "swb/MazeReasoning-v0",
               "the maze's reasoning variant (four walkers, six goal cells; the reasoning table, "
               "docs/experiments/planning.md)"),
    Pretrained("gswm_like_sprites", "SWB", "sprites", _SPRITES,
               "baseline: GSWM-like (no object permanence, K = 1 in training)"),
    Pretrained("ablation_no_match_interaction", "SWB", "sprites", _SPRITES,
               "ablation: no interaction summary in the file-slot matching"),
    Pretrained("ablation_no_glimpse", "SWB", "sprites", _SPRITES, "ablation: no glimpses"),
    Pretrained("aesmc_sprites", "AESMC", "sprites", _SPRITES, "baseline: AESMC (unstructured belief)"),
    Pretrained("aesmc_sprites_probe", "probe", "sprites", _SPRITES,
               "the position probe read out of aesmc_sprites' frozen belief"),
    Pretrained("aesmc_maze", "AESMC", "maze", "swb/Maze-v0", "baseline: AESMC on the maze (same data and budget as maze)"),
    Pretrained("aesmc_maze_probe", "probe", "maze", "swb/Maze-v0",
               "the position probe read out of aesmc_maze's frozen belief"),
    Pretrained("aesmc_maze_reasoning", "AESMC", "maze", "swb/MazeReasoning-v0",
               "baseline: AESMC on the reasoning variant (same data and wall-clock budget as maze_reasoning)"),
    Pretrained("aesmc_foodchase", "AESMC", "foodchase", "swb/FoodChase3D-v0",
               "baseline: AESMC on Food Chase (same data and budget as foodchase)"),
    Pretrained("aesmc_foodchase_probe", "probe", "foodchase", "swb/FoodChase3D-v0",
               "the position probe read out of aesmc_foodchase's frozen belief"),
    Pretrained("maze_swb_reward", "reward", "maze", "swb/Maze-v0",
               "the reward head of maze (planning: torchrl_swb.reward, examples/plan.py)"),
    Pretrained("maze_aesmc_reward", "reward", "maze", "swb/Maze-v0", "the reward head of aesmc_maze"),
    Pretrained("minigrid_dynamic_obstacles", "SWB", "minigrid", "minigrid:MiniGrid-Dynamic-Obstacles-8x8-v0",
               "MiniGrid Dynamic Obstacles with flicker 0.5, an env nobody here wrote "
               "(torchrl_swb.external.example_env; docs/experiments/own_env.md)"),
)}


def _unknown(name: str) -> ValueError:
    return ValueError(f"no pretrained checkpoint named {name!r}; available: {list(PRETRAINED)}")


def checkpoint_path(name: str) -> Path:
    """The file of the shipped checkpoint ``name`` (any kind, see :data:`PRETRAINED`).

    Raises:
        ValueError: an unknown ``name`` (the message lists the available names).
        FileNotFoundError: a known name whose file is missing from this installation.
    """
    if name not in PRETRAINED:
        raise _unknown(name)
    filename = f"{name}.pt"
    try:  # the installed package data (a wheel, or an editable install that maps the package)
        resource = importlib.resources.files("torchrl_swb.checkpoints") / filename
        if resource.is_file():
            return Path(str(resource))
    except ModuleNotFoundError:  # an editable install made before setup.cfg mapped the package
        pass
    path = Path(__file__).resolve().parents[1] / "checkpoints" / filename  # a source checkout
    if path.is_file():
        return path
    raise FileNotFoundError(f"the shipped checkpoint {name!r} ({filename}) is not in this installation")


def list_pretrained() -> list[str]:
    """The names of the shipped SWB world models (for :meth:`SWBWorldModel.from_pretrained`)."""
    return [name for name, p in PRETRAINED.items() if p.kind == "SWB"]


def _row(p: Pretrained) -> list[str]:
    import torch

    path = checkpoint_path(p.name)
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    cfg = ckpt.get("config") or ckpt.get("hparams") or {}
    size = cfg.get("image_size")
    return [p.name, p.kind, p.world, f"{size} x {size}" if size else "—", str(cfg.get("num_files") or "—"),
            str(cfg["num_actions"]) if "num_actions" in cfg else "—", p.env_id,
            f"{path.stat().st_size / 1e6:.1f}"]


def main() -> None:
    """Print a markdown table of the shipped checkpoints (read from the files themselves)."""
    header = ["name", "kind", "world", "image size", "N (num_files)", "actions", "env id", "MB"]
    rows = [header, ["---"] * len(header)] + [_row(p) for p in PRETRAINED.values()]
    print("\n".join("| " + " | ".join(r) + " |" for r in rows))


if __name__ == "__main__":
    main()
