"""Gymnasium ids of the package, registered with string entry points (registering is free)."""
from __future__ import annotations

import gymnasium as gym

_SPRITES = "torchrl_swb.envs.branching_sprites:BranchingSpritesEnv"

#: id -> (entry point, default kwargs). One table, so an id is spelled once.
ENV_IDS: dict[str, tuple[str, dict]] = {
    "swb/BranchingSprites-NoSpawn2-v0": (_SPRITES, {"variant": "nospawn2"}),
    "swb/BranchingSprites-Spawn2-v0": (_SPRITES, {"variant": "spawn2"}),
    "swb/BranchingSprites-Spawn4-v0": (_SPRITES, {"variant": "spawn4"}),
    "swb/BranchingSpritesGame-v0": (_SPRITES, {"variant": "game"}),
    "swb/FoodChase3D-v0": ("torchrl_swb.envs.foodchase3d:FoodChase3DEnv", {}),
    "swb/Billiards-v0": ("torchrl_swb.envs.billiards:BilliardsEnv", {}),
    "swb/Maze-v0": ("torchrl_swb.envs.maze:MazeEnv", {"variant": "game"}),
    "swb/MazeReasoning-v0": ("torchrl_swb.envs.maze:MazeEnv", {"variant": "reasoning"}),
}


def register_envs() -> None:
    """Register every id of :data:`ENV_IDS` once (idempotent)."""
    for env_id, (entry_point, kwargs) in ENV_IDS.items():
        if env_id in gym.registry:
            continue
        # No max_episode_steps: each env truncates itself at its own `max_steps` kwarg, so
        # `gym.make(id, max_steps=50)` needs no second TimeLimit setting.
        gym.register(id=env_id, entry_point=entry_point, kwargs=dict(kwargs))
