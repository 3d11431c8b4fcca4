"""``BeliefEncoder``: a permutation-invariant encoding of the particle belief (paper §5).

file MLP (shared) -> mean over the N files of a particle -> concatenate the particle weight ->
particle MLP (shared) -> mean over the K particles -> MLP. Inactive files are masked out of the
file mean (a particle with none gives a zero mean). A ``TensorDictModule`` reading ``"belief"`` and
writing ``"belief_embedding"``, so it is the first module of an actor or critic.

Example:
    >>> from tensordict import TensorDict
    >>> from torchrl_swb import SWBConfig, SWBWorldModel
    >>> from torchrl_swb.agent import BeliefEncoder
    >>> cfg = SWBConfig.tiny()
    >>> td = TensorDict({"belief": SWBWorldModel(cfg).init_belief([2], 3)}, [2])   # 2 envs, K = 3
    >>> BeliefEncoder(cfg, out_features=16)(td)["belief_embedding"].shape
    torch.Size([2, 16])

    For an existing agent that reads one flat observation vector, put the encoder first:
    ``TensorDictSequential(BeliefEncoder(model.config), agent_reading("belief_embedding"))``.
"""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

from . import keys
from .config import SWBConfig

#: file fields the encoder reads, with their sizes from the config
_FIELDS = (keys.POSITION, keys.SCALE, keys.DEPTH, keys.VELOCITY, keys.WHAT, keys.DYNAMICS)


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o))


class BeliefEncoder(TensorDictModuleBase):
    """Encode a belief TensorDict ``[*B, K]`` into ``[*B, out_features]`` (paper §5).

    Args:
        config: the world model's :class:`~torchrl_swb.config.SWBConfig` (``model.config``).

    Keyword Args:
        out_features: size of the embedding.
        hidden: width of the MLPs.
        in_key: the belief key; out_key: the embedding key. An actor and a critic that each
            have their own encoder need distinct ``out_key`` values, or the second overwrites
            the first's embedding in collected batches.
        use_hidden: also feed each file's RNN state (default False: the file's latent state only).

    Gradients: flow to the encoder's parameters and into the belief's tensors (detach them, as
    the transform does, to keep the world model frozen).
    """

    def __init__(self, config: SWBConfig, out_features: int = 128, *, hidden: int = 128, in_key=keys.BELIEF,
                 out_key="belief_embedding", use_hidden: bool = False):
        super().__init__()
        if not isinstance(config, SWBConfig):
            raise TypeError(f"config must be an SWBConfig (model.config), got {type(config).__name__}")
        self.in_keys, self.out_keys = [in_key], [out_key]
        self.use_hidden = use_hidden
        c = config
        file_dim = 2 + 2 + 1 + 2 + c.what_dim + c.dynamics_dim + 1 + (c.hidden_dim if use_hidden else 0)
        self.file_mlp = _mlp(file_dim, hidden, hidden)
        self.particle_mlp = _mlp(hidden + 1, hidden, hidden)
        self.out_mlp = _mlp(hidden, hidden, out_features)

    def encode(self, belief) -> torch.Tensor:
        """``belief`` TensorDict ``[*B, K]`` -> ``[*B, out_features]``."""
        files = belief[keys.FILES]
        parts = [files[k].float() for k in _FIELDS] + [files[keys.VISIBLE].float().unsqueeze(-1)]
        if self.use_hidden:
            parts.append(files[keys.HIDDEN])
        x = torch.cat(parts, -1)  # [*B, K, N, Dfile]
        active = (files[keys.ID] > 0).unsqueeze(-1).float()  # [*B, K, N, 1]
        h = self.file_mlp(x) * active
        h = h.sum(-2) / active.sum(-2).clamp_min(1.0)  # mean over active files [*B, K, H]
        w = belief[keys.LOG_WEIGHTS].softmax(-1).unsqueeze(-1)  # [*B, K, 1]
        p = self.particle_mlp(torch.cat((h, w), -1)).mean(-2)  # mean over particles [*B, H]
        return self.out_mlp(p)

    def forward(self, tensordict):
        tensordict.set(self.out_keys[0], self.encode(tensordict.get(self.in_keys[0])))
        return tensordict
