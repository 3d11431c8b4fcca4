"""torchrl_swb: Structured World Belief (Singh et al., ICML 2021) as a TorchRL plug-in.

``import torchrl_swb`` registers the package's gymnasium ids (``swb/...``) and nothing heavier:
the public names below are imported from their submodules on first use, e.g.
``torchrl_swb.SWBWorldModel.from_pretrained("branching_sprites")`` or
``from torchrl_swb import SWBConfig, SWBTransform`` (which import ``torchrl_swb.model``,
``torchrl_swb.config`` and ``torchrl_swb.transform`` then, and torch with them).
"""
from __future__ import annotations

import importlib

from . import envs  # noqa: F401  (registers the gymnasium ids)

__version__ = "0.1.0"

#: public name -> the submodule that defines it (a name equal to its submodule's is that module).
_LAZY = {
    # the world model
    "SWBConfig": "config",
    "FilterConfig": "config",
    "SWBWorldModel": "model",
    "keys": "keys",
    # shipped checkpoints
    "list_pretrained": "pretrained",
    "checkpoint_path": "pretrained",
    # TorchRL: environments, the belief transform, the agent's belief encoder
    "make_torchrl_env": "envs",
    "ENV_IDS": "envs",
    "SWBTransform": "transform",
    "BeliefEncoder": "agent",
    # data, pretraining, evaluation
    "record_dataset": "data",
    "load_dataset": "data",
    "TrainConfig": "train",
    "refit_prior": "refit",
    "heldout_episodes": "evaluate",
    "filter_episodes": "evaluate",
    "tracking_figures": "evaluate",
    "belief_metrics": "evaluate",
    "colour_figures": "appearance",
    "QUALITY_BARS": "tracking",
    "meets_quality_bar": "tracking",
    # planning and reasoning on the belief
    "RewardHead": "reward",
    "load_reward_head": "reward",
    "ImaginationEnv": "imagination",
    "BeliefSimulator": "planner",
    "TrueSimulator": "planner",
    "RandomShootingPlanner": "planner",
    "MCTSPlanner": "planner",
    "BeliefClassifier": "reasoning",
    # baselines
    "AESMCConfig": "baselines",
    "AESMCWorldModel": "baselines",
    "PositionProbe": "baselines",
    "DVRLTransform": "baselines.dvrl",
    "DVRLLoss": "baselines.dvrl",
    "AESMCBeliefEncoder": "baselines.dvrl",
}

__all__ = sorted([*_LAZY, "envs", "__version__"])


def __getattr__(name: str):
    try:
        module_name = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    module = importlib.import_module(f".{module_name}", __name__)
    value = module if module_name == name else getattr(module, name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return list(__all__)
