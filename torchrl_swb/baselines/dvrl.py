"""DVRL, the task-aware AESMC baseline of the RL experiments (Igl et al. 2018; paper §6.2).

The paper: "For AESMC, we train the world model jointly with the reward loss as done in DVRL. We
will refer to this agent simply as DVRL." The pieces, all stock TorchRL around them:

* :class:`DVRLTransform`: the :class:`~torchrl_swb.transform.SWBTransform` of an
  :class:`~torchrl_swb.baselines.aesmc.AESMCWorldModel` that is being **trained**: it filters
  without gradients (collection) but never freezes the model, and it records the state of its
  random generator before every env step, so that the update can replay the same draws.
* :class:`AESMCBeliefEncoder`: a permutation-invariant encoding of the AESMC particle belief, the
  first module of the actor and of the critic.
* :func:`refilter`: re-runs the filter **with gradients** over a collected batch ``[*E, T]``
  (episode boundaries included) and writes the beliefs back into it.
* :class:`DVRLLoss`: the joint loss ``RL loss + λ · (−ELBO)`` on one collected batch: re-filter,
  advantage (no grad) on the re-filtered beliefs, the stock RL loss (e.g. ``A2CLoss``) whose
  gradients flow through the beliefs into the world model, plus the ELBO of the same filter run.

Re-filtering. The collector runs the transform under no_grad, so the beliefs it stores carry no
graph. For a batch ``[*E, T]`` (TorchRL ``Collector`` output: root ``belief`` b_t, ``pixels``
x_t, ``action`` a_t, ``("next", "pixels")`` x_{t+1}, ``("next", "done")``):

1. b_0 is the stored ``belief[..., 0]``, **detached** (it was computed before this batch, with
   the weights of an earlier update: exactly what the policy acted on);
2. for t = 0 .. T-1: ``("next", belief)[t] = filter_step(b_t, x_{t+1}, a_t)``;
3. where ``("next", "done")[t]`` the collector reset that env, so b_{t+1} = ``filter_step(init_belief,
   pixels[t+1], 0)`` (a fresh belief of the new episode's first frame); elsewhere b_{t+1} =
   ``("next", belief)[t]``.

With ``draw_states`` (recorded by :class:`DVRLTransform`, one per step of the batch) the generator
is set to the collector's state before every step and the reset filter runs on the whole env batch
as the transform's ``_reset`` does, so with unchanged weights the re-filtered beliefs equal the
collected ones (the policy gradient stays on-policy) and carry gradients. Without it the draws are
fresh: the beliefs are another sample of the same filter.

Sync. The transform holds the very module the optimizer trains and sits outside the batched env
(``TransformedEnv(ParallelEnv(...), DVRLTransform(model))``), so every batch is collected with the
latest weights. Multi-process collectors (``MultiSyncCollector``) copy the env into each worker:
examples/dvrl.py (``collector.num_workers``) then sends the world model's weights to the workers
after every update by TorchRL's weight sync schemes, each worker writes its draw states and a
checksum of its weights into the batch, and the update re-filters each worker's rows with them
(``WorkerDVRLTransform``, ``WorkerDVRLLoss`` there); ``MultiAsyncCollector`` is refused.

Gradient window and what it leaves out (written down here): back-propagation is truncated at the
batch (T steps, from the stored b_0); when a batch starts with the first frame of an episode,
that frame's belief is the stored one, so its ELBO term and its gradient are left out (the
belief was computed with the previous update's weights, so a re-filtered one would differ from
what the policy saw). Ancestor indices carry no gradient (the usual AESMC bias).

Example:
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel
    >>> from torchrl_swb.envs import make_torchrl_env
    >>> _ = torch.manual_seed(0)
    >>> model = AESMCWorldModel(AESMCConfig.tiny())
    >>> transform = DVRLTransform(model, num_particles=3, seed=0)
    >>> env = TransformedEnv(make_torchrl_env("swb/BranchingSpritesGame-v0", ground_truth=False,
    ...                                       image_size=32, max_steps=4), transform)
    >>> _ = env.set_seed(0)
    >>> _ = transform.pop_draw_states()                          # forget the draws of anything before
    >>> batch = env.rollout(6, break_when_any_done=False)        # one reset after step 3
    >>> out = refilter(model, batch, draw_states=transform.pop_draw_states())
    >>> torch.allclose(out.batch["next", "belief", "latent"], batch["next", "belief", "latent"])
    True
    >>> torch.allclose(out.batch["belief", "latent"], batch["belief", "latent"])
    True
    >>> out.batch["next", "belief", "latent"].requires_grad, out.elbo_terms.shape  # 6 steps + 1 reset
    (True, torch.Size([7]))
"""
from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from .. import keys
from ..transform import SWBTransform
from .aesmc import HIDDEN, LATENT, LOG_WEIGHTS, AESMCWorldModel

__all__ = [
    "AGGREGATIONS",
    "AESMCBeliefEncoder",
    "DVRLTransform",
    "RefilterOutput",
    "refilter",
    "DVRLLoss",
]

#: how :class:`AESMCBeliefEncoder` pools its particle features
AGGREGATIONS = ("mean", "weighted")


def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, o))


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


# -------------------------------------------------------------------------------- encoder ---
class AESMCBeliefEncoder(TensorDictModuleBase):
    """Encode an AESMC belief ``[*B, K]`` into ``[*B, out_features]``, invariant to particle order.

    Per particle k: ``g_k = particle_mlp([state_mlp([z_k, h_k]), w_k])`` with ``w_k`` the normalised
    weight (softmax of ``log_weights``); then ``mean_k g_k`` (``aggregation="mean"``, as SWB's
    :class:`~torchrl_swb.agent.BeliefEncoder`) or ``Σ_k w_k g_k`` (``"weighted"``: the belief's
    expectation of g); then ``out_mlp``. Each MLP is Linear-ReLU-Linear.

    How this differs from Igl et al. (2018): DVRL summarises the particle set with a GRU run over
    the K particles (an order-dependent summary; each particle also fed the frame's encoding).
    Here the pooling is permutation invariant (DeepSets) and reads only the belief (z, h, w), so
    the DVRL agent and the SWB agents of :mod:`examples.rl_common` read their beliefs the same way
    and differ in the belief only.

    Args:
        latent_dim, hidden_dim: the model's ``Dz`` and ``Dh`` (``model.config``); or use
            :meth:`for_model`.
        out_features: size of the embedding.

    Keyword Args:
        hidden: width of the MLPs.
        in_key: the belief key; out_key: the embedding key (an actor and a critic that each have
            their own encoder need distinct ``out_key`` values).
        aggregation: ``"mean"`` or ``"weighted"``.

    Gradients flow into the encoder's parameters **and into the belief's tensors**: that is how
    the RL loss reaches the world model in :class:`DVRLLoss`.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel
        >>> model = AESMCWorldModel(AESMCConfig.tiny())
        >>> enc = AESMCBeliefEncoder.for_model(model, out_features=16, hidden=32)
        >>> td = TensorDict({"belief": model.init_belief([2], num_particles=3)}, [2])
        >>> enc(td)["belief_embedding"].shape
        torch.Size([2, 16])

    Raises:
        ValueError: non-positive sizes or an unknown ``aggregation``.
    """

    def __init__(self, latent_dim: int, hidden_dim: int, out_features: int = 128, *, hidden: int = 128,
                 in_key=keys.BELIEF, out_key="belief_embedding", aggregation: str = "mean"):
        super().__init__()
        for name, v in (("latent_dim", latent_dim), ("hidden_dim", hidden_dim), ("out_features", out_features),
                        ("hidden", hidden)):
            _positive_int(name, v)
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
        self.in_keys, self.out_keys = [in_key], [out_key]
        self.latent_dim, self.hidden_dim, self.aggregation = latent_dim, hidden_dim, aggregation
        self.state_mlp = _mlp(latent_dim + hidden_dim, hidden, hidden)
        self.particle_mlp = _mlp(hidden + 1, hidden, hidden)
        self.out_mlp = _mlp(hidden, hidden, out_features)

    @classmethod
    def for_model(cls, model: AESMCWorldModel, out_features: int = 128, **kwargs) -> "AESMCBeliefEncoder":
        """An encoder sized for ``model``'s belief."""
        if not isinstance(model, AESMCWorldModel):
            raise TypeError(f"model must be an AESMCWorldModel, got {type(model).__name__}")
        return cls(model.config.latent_dim, model.config.hidden_dim, out_features, **kwargs)

    def encode(self, belief) -> torch.Tensor:
        """``belief`` TensorDict ``[*B, K]`` (log_weights, latent, hidden) -> ``[*B, out_features]``.

        Raises:
            TypeError: not an AESMC belief TensorDict. ValueError: latent / hidden sizes other
                than the encoder's.
        """
        if (not isinstance(belief, TensorDictBase) or belief.batch_dims < 1
                or not {LOG_WEIGHTS, LATENT, HIDDEN} <= set(belief.keys())):
            raise TypeError("AESMCBeliefEncoder reads an AESMC belief: a TensorDict [*B, K] with log_weights, "
                            f"latent and hidden, got {type(belief).__name__}"
                            + (f" with keys {sorted(belief.keys())}" if isinstance(belief, TensorDictBase) else ""))
        z, h = belief[LATENT], belief[HIDDEN]
        if z.shape[-1] != self.latent_dim or h.shape[-1] != self.hidden_dim:
            raise ValueError(f"belief latent / hidden sizes {z.shape[-1]} / {h.shape[-1]} differ from the encoder's "
                             f"{self.latent_dim} / {self.hidden_dim} (build it with AESMCBeliefEncoder.for_model)")
        w = belief[LOG_WEIGHTS].softmax(-1).unsqueeze(-1)  # [*B, K, 1]
        g = self.particle_mlp(torch.cat((self.state_mlp(torch.cat((z, h), -1)), w), -1))  # [*B, K, H]
        pooled = g.mean(-2) if self.aggregation == "mean" else (w * g).sum(-2)
        return self.out_mlp(pooled)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.encode(tensordict.get(self.in_keys[0])))
        return tensordict


# ------------------------------------------------------------------------------ transform ---
class DVRLTransform(SWBTransform):
    """:class:`~torchrl_swb.transform.SWBTransform` for a world model that is trained while it filters.

    Differences from ``SWBTransform``: the model is **not** frozen (its mode and ``requires_grad``
    are left alone, so an optimizer can train the very module this transform holds: the
    collector is always in sync with the latest weights), the filter always runs under
    ``torch.no_grad`` (collection builds no graph; :func:`refilter` recomputes the beliefs with
    gradients at update time), a seed is required, and the state of the transform's generator is
    recorded before every env step (:meth:`pop_draw_states`), so that :func:`refilter` can replay
    the collector's draws exactly.

    Args:
        model: the :class:`~torchrl_swb.baselines.aesmc.AESMCWorldModel` being trained.

    Keyword Args:
        num_particles: K.
        seed: seeds the transform's own generator (an int: the draws must be replayable).
        alpha: resampling α of the filter (default 1, plain resampling as in DVRL); :class:`DVRLLoss`
            re-filters with the same value.
        in_keys, out_key, action_key: as :class:`~torchrl_swb.transform.SWBTransform`.
        record_draws: record generator states (turn off for an evaluation env).
        max_records: keep at most this many recorded states (the oldest are dropped).

    Raises:
        TypeError: ``model`` is not an AESMCWorldModel. ValueError: a bad seed, α or size.
    """

    def __init__(self, model: AESMCWorldModel, *, num_particles: int = 10, seed: int = 0, alpha: float = 1.0,
                 in_keys: Sequence = ("pixels",), out_key=keys.BELIEF, action_key="action",
                 record_draws: bool = True, max_records: int = 4096):
        if not isinstance(model, AESMCWorldModel):
            raise TypeError(f"DVRLTransform trains an AESMCWorldModel, got {type(model).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(f"seed must be an int (the update replays the transform's draws), got {seed!r}")
        if not (isinstance(alpha, (int, float)) and 0.0 < alpha <= 1.0):
            raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
        _positive_int("max_records", max_records)
        super().__init__(model, num_particles=num_particles, in_keys=in_keys, out_key=out_key,
                         action_key=action_key, alpha=float(alpha), seed=seed, frozen=False)
        self.record_draws = bool(record_draws)
        self._draw_states: deque = deque(maxlen=max_records)

    def _filter(self, belief, pixels, action):
        model = self.model
        device = next(model.parameters()).device
        with torch.no_grad():
            new, _ = model.filter_step(belief.to(device), pixels.to(device),
                                       None if action is None else action.to(device), alpha=self.alpha,
                                       generator=self.generator)
        return new.to(pixels.device)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.record_draws:
            self._draw_states.append(self.generator.get_state())
        return super()._step(tensordict, next_tensordict)

    def pop_draw_states(self) -> list[torch.Tensor]:
        """The generator states recorded before each env step since the last call (oldest first), cleared."""
        states = list(self._draw_states)
        self._draw_states.clear()
        return states


# ------------------------------------------------------------------------------ refilter ---
class RefilterOutput(NamedTuple):
    """Result of :func:`refilter`.

    ``batch``: a copy of the input ``[*E, T]`` whose ``belief`` and ``("next", "belief")`` are the
    re-filtered beliefs (with gradients); ``elbo_terms`` ``[n]``: log p̂(x | x_<) of every frame
    filtered (the T next frames of every env, then the first frame of every episode that starts
    inside the batch); ``elbo``: their mean (scalar); ``resets``: bool ``[*E, T]``, the steps that
    start a new episode.
    """

    batch: TensorDictBase
    elbo_terms: torch.Tensor
    elbo: torch.Tensor
    resets: torch.Tensor


def _where(mask: torch.Tensor, a: TensorDictBase, b: TensorDictBase) -> TensorDictBase:
    """``a`` where ``mask`` ``[*E]`` else ``b`` (belief TensorDicts ``[*E, K]``), differentiable."""
    return a.apply(lambda x, y: torch.where(mask.reshape(mask.shape + (1,) * (x.dim() - mask.dim())), x, y), b)


def refilter(model: AESMCWorldModel, batch: TensorDictBase, *, alpha: float = 1.0,
             draw_states: Sequence[torch.Tensor] | None = None, generator: torch.Generator | None = None,
             belief_key=keys.BELIEF, pixels_key="pixels", action_key="action",
             done_key=("next", "done")) -> RefilterOutput:
    """Re-run ``model``'s filter with gradients over a collected batch ``[*E, T]`` (module docstring).

    Args:
        model: the AESMC world model whose transform collected ``batch``.
        batch: TensorDict ``[*E, T]`` (time last, as a ``Collector`` yields it) with ``belief``,
            ``pixels``, ``("next", "pixels")``, ``done_key`` and (iff the model uses actions)
            ``action``.

    Keyword Args:
        alpha: resampling α (the transform's).
        draw_states: the ``T`` generator states :meth:`DVRLTransform.pop_draw_states` recorded
            while collecting ``batch`` (one per step): replays the collector's draws exactly.
        generator: the generator of fresh draws when ``draw_states`` is None (default torch's).
        belief_key, pixels_key, action_key, done_key: where the entries are.

    Returns:
        :class:`RefilterOutput`. The input ``batch`` is not modified.

    Raises:
        TypeError: ``batch`` is not a TensorDict with a time dim. KeyError: a missing entry
            (the message names it). ValueError: ``draw_states`` of another length than T, a
            padded batch (``split_trajs=True``), a bad α. RuntimeError: the replay consumed
            another number of draws than the collection (it does not match the batch).
    """
    if not isinstance(model, AESMCWorldModel):
        raise TypeError(f"model must be an AESMCWorldModel, got {type(model).__name__}")
    if not isinstance(batch, TensorDictBase) or batch.batch_dims < 1:
        raise TypeError("batch must be a collected TensorDict [*E, T] (time last), got "
                        f"{type(batch).__name__}" + (f" of batch size {tuple(batch.batch_size)}"
                                                     if isinstance(batch, TensorDictBase) else ""))
    if not (isinstance(alpha, (int, float)) and 0.0 < alpha <= 1.0):
        raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
    if ("collector", "mask") in batch.keys(True):
        raise ValueError("batch holds ('collector', 'mask'): padded trajectories (split_trajs=True) are not "
                         "supported; collect with split_trajs=False")
    needed = [belief_key, pixels_key, ("next", pixels_key), done_key]
    if model.config.num_actions > 0:
        needed.append(action_key)
    present = set(batch.keys(True))
    missing = [k for k in needed if (k if isinstance(k, str) else tuple(k)) not in present]
    if missing:
        raise KeyError(f"refilter needs {missing} in the batch (a Collector batch of an env with a DVRLTransform; "
                       f"compact_obs=True drops ('next', {pixels_key!r}))")
    E, T = tuple(batch.batch_size[:-1]), batch.batch_size[-1]
    if draw_states is not None:
        draw_states = list(draw_states)
        if len(draw_states) != T:
            raise ValueError(f"draw_states holds {len(draw_states)} generator states but the batch has T = {T} steps "
                             "(pop the transform's states once per collected batch, after clearing them before "
                             "the collector starts)")
        generator = torch.Generator()
    model._check_belief(batch[..., 0].get(belief_key))
    K = batch.get(belief_key).batch_size[-1]
    done = batch.get(done_key)
    if done.shape == batch.batch_size + (1,):
        done = done.squeeze(-1)
    if done.shape != batch.batch_size:
        raise ValueError(f"batch[{done_key!r}] must be [*E, T] or [*E, T, 1], got {tuple(done.shape)}")
    done = done.bool()
    use_actions = model.config.num_actions > 0
    zero_action = torch.zeros(E, dtype=torch.long) if use_actions else None

    belief = batch[..., 0].get(belief_key).detach()  # b_0: what the policy acted on
    roots, nexts, terms = [], [], []
    resets = torch.zeros(batch.batch_size, dtype=torch.bool, device=done.device)
    for t in range(T):  # a loop over time only
        step = batch[..., t]  # [*E]
        if draw_states is not None:
            generator.set_state(draw_states[t])
        roots.append(belief)
        nxt, out = model.filter_step(belief, step.get(("next", pixels_key)),
                                     step.get(action_key) if use_actions else None, alpha=alpha, generator=generator)
        nexts.append(nxt)
        terms.append(out.elbo_term.reshape(-1))
        belief = nxt
        mask = done[..., t]
        if t + 1 < T and bool(mask.any()):  # the collector reset these envs: a fresh belief of the new frame
            fresh, fresh_out = model.filter_step(model.init_belief(E, K), batch[..., t + 1].get(pixels_key),
                                                 zero_action, alpha=alpha, generator=generator)
            belief = _where(mask, fresh, nxt)
            terms.append(fresh_out.elbo_term[mask].reshape(-1))
            resets[..., t + 1] = mask
        if draw_states is not None and t + 1 < T and not torch.equal(generator.get_state(), draw_states[t + 1]):
            raise RuntimeError(f"refilter: the replay of the collector's draws went out of step after step {t}: the "
                               "batch and draw_states do not belong together (or the collection filtered another "
                               "number of times than one step plus one reset)")
    d = len(E)
    new = batch.exclude(belief_key, ("next", belief_key))
    new.set(belief_key, torch.stack(roots, d))
    new.set(("next", belief_key), torch.stack(nexts, d))
    elbo_terms = torch.cat(terms)
    return RefilterOutput(new, elbo_terms, elbo_terms.mean(), resets)


# ---------------------------------------------------------------------------------- loss ---
class DVRLLoss(nn.Module):
    """Task-aware training: ``RL loss + elbo_coeff · (−ELBO)`` on one collected batch (Igl et al. 2018).

    ``forward(batch)``: :func:`refilter` the batch with gradients, compute the advantage on the
    re-filtered beliefs under no_grad (``value_estimator``, e.g. TorchRL's ``GAE``; default the RL
    loss's own), run the stock ``rl_loss`` (e.g. ``A2CLoss``) on the flattened batch (its gradients
    flow through the beliefs into the world model) and add ``loss_elbo = elbo_coeff · (−ELBO)``.
    The output holds the RL loss's entries, ``loss_elbo`` and ``elbo`` (detached; nats per frame).
    Sum every ``loss_*`` entry and back-propagate.

    Args:
        rl_loss: a TorchRL loss module (its actor and critic read the belief).
        world_model: the :class:`~torchrl_swb.baselines.aesmc.AESMCWorldModel`, or the
            :class:`DVRLTransform` that collects with it (then its α and keys are taken).

    Keyword Args:
        elbo_coeff: λ >= 0 (0: only the RL loss trains the world model).
        elbo_per_pixel: λ multiplies the ELBO divided by the number of pixel values 3·S² (default;
            the per-frame ELBO of a 64 x 64 frame at σ = 0.05 is of order 10⁴ nats, which would
            drown the O(1) A2C terms); False: λ multiplies the per-frame ELBO.
        value_estimator: computes ``advantage`` / ``value_target`` (under no_grad).
        alpha, belief_key, pixels_key, action_key, done_key: as :func:`refilter` (ignored when a
            transform is given).

    Example:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.modules import ProbabilisticActor, ValueOperator
        >>> from torchrl.objectives import A2CLoss
        >>> from torchrl.objectives.value import GAE
        >>> from tensordict.nn import TensorDictModule, TensorDictSequential
        >>> from torchrl_swb.baselines.aesmc import AESMCConfig, AESMCWorldModel
        >>> from torchrl_swb.envs import make_torchrl_env
        >>> _ = torch.manual_seed(0)
        >>> model = AESMCWorldModel(AESMCConfig.tiny())
        >>> transform = DVRLTransform(model, num_particles=2, seed=0)
        >>> env = TransformedEnv(make_torchrl_env("swb/BranchingSpritesGame-v0", ground_truth=False,
        ...                                       image_size=32, max_steps=5), transform)
        >>> enc = lambda key: AESMCBeliefEncoder.for_model(model, 8, hidden=8, out_key=key)
        >>> actor = ProbabilisticActor(TensorDictSequential(enc("a_emb"), TensorDictModule(
        ...     torch.nn.Linear(8, 9), ["a_emb"], ["logits"])), in_keys=["logits"], spec=env.action_spec,
        ...     distribution_class=torch.distributions.Categorical, return_log_prob=True)
        >>> critic = TensorDictSequential(enc("c_emb"), ValueOperator(torch.nn.Linear(8, 1), in_keys=["c_emb"]))
        >>> loss = DVRLLoss(A2CLoss(actor, critic), transform, elbo_coeff=1.0,
        ...                 value_estimator=GAE(gamma=0.9, lmbda=0.9, value_network=critic))
        >>> _ = transform.pop_draw_states()
        >>> with torch.no_grad():
        ...     batch = env.rollout(5, actor, break_when_any_done=False)
        >>> out = loss(batch, draw_states=transform.pop_draw_states())
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_critic', 'loss_elbo', 'loss_entropy', 'loss_objective']
        >>> out["loss_objective"].backward()                         # the policy gradient alone ...
        >>> model.encoder.net[0].weight.grad.abs().sum() > 0         # ... reaches the world model
        tensor(True)

    Raises:
        TypeError: ``world_model`` is neither a model nor a DVRLTransform.
        ValueError: a negative or non-finite ``elbo_coeff``.
    """

    def __init__(self, rl_loss: nn.Module, world_model, *, elbo_coeff: float = 1.0, elbo_per_pixel: bool = True,
                 value_estimator=None, alpha: float = 1.0, belief_key=keys.BELIEF, pixels_key="pixels",
                 action_key="action", done_key=("next", "done")):
        super().__init__()
        if isinstance(world_model, DVRLTransform):
            t = world_model
            world_model, alpha, belief_key, pixels_key, action_key = (t.model, t.alpha, t.out_keys[0], t.in_keys[0],
                                                                       t.action_key)
        if not isinstance(world_model, AESMCWorldModel):
            raise TypeError(f"world_model must be an AESMCWorldModel or a DVRLTransform, got {type(world_model).__name__}")
        if (isinstance(elbo_coeff, bool) or not isinstance(elbo_coeff, (int, float)) or not math.isfinite(elbo_coeff)
                or elbo_coeff < 0):
            raise ValueError(f"elbo_coeff must be a finite number >= 0, got {elbo_coeff!r}")
        if not (isinstance(alpha, (int, float)) and 0.0 < alpha <= 1.0):
            raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
        self.rl_loss, self.world_model = rl_loss, world_model
        self.value_estimator = value_estimator
        self.elbo_coeff, self.elbo_per_pixel, self.alpha = float(elbo_coeff), bool(elbo_per_pixel), float(alpha)
        self.keys = dict(belief_key=belief_key, pixels_key=pixels_key, action_key=action_key, done_key=done_key)

    def forward(self, batch: TensorDictBase, draw_states: Sequence[torch.Tensor] | None = None,
                generator: torch.Generator | None = None) -> TensorDict:
        """The joint loss terms of one collected batch ``[*E, T]`` (see the class docstring).

        Args:
            batch: the collector's batch (not modified).
            draw_states: as :func:`refilter` (exact replay of the collection's beliefs).
            generator: fresh draws when ``draw_states`` is None.
        """
        refiltered = refilter(self.world_model, batch, alpha=self.alpha, draw_states=draw_states,
                              generator=generator, **self.keys)
        data = refiltered.batch
        estimator = self.value_estimator if self.value_estimator is not None else self.rl_loss.value_estimator
        with torch.no_grad():  # targets and advantages carry no gradient
            data = estimator(data)
        out = self.rl_loss(data.reshape(-1))
        elbo = refiltered.elbo
        scale = 3 * self.world_model.config.image_size ** 2 if self.elbo_per_pixel else 1
        out.set("loss_elbo", -self.elbo_coeff * elbo / scale)
        out.set("elbo", elbo.detach())
        return out
