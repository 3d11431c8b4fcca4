"""Object-file dynamics: file-file GNN, prior / posterior heads, imagination, RNN and ID update.

Paper: §4.2.1 ("State Inference", "Imagination", "Discovery and Deletion"), §4.2.2 (the file
weight w^file) and the appendix "SPACE-based Implementation" ("Foreground Generation",
"Foreground Inference", "Position Prediction via Velocity Offset", the ID update). Sizes of the
object state z^obj follow the hyper-parameter table: depth 1, scale 2, velocity 2, what 32,
dynamics 8; position (2) is not sampled but follows ``position = previous + velocity``.

Everything is batched over leading dims ``[*B, K, N, ...]`` (envs, particles, files); nothing
loops over K or N. The layout of a sampled z^obj vector (``[..., Dobj]``, Dobj = 5 + Dw + Dd) is
``(depth 1, scale 2, velocity 2, what Dw, dynamics Dd)``; :func:`file_features` packs a file into
the ``[..., Ds]`` state vector (Ds = 8 + Dw + Dd) that the GNN and the RNN read.

Gradients: z^obj is reparameterised (``loc + scale * eps``), so it carries gradients to the head
that produced it (posterior for visible files, prior for imagined ones). The visibility sample
z^vis is discrete and carries none; its log-probabilities (``log_q_vis``, ``log_ratio_vis``) do,
for REINFORCE. IDs and counters are integers and carry none.

Appearance clock (:class:`AppearanceClock`, ``SWBConfig.appearance_clock_dim`` > 0; not in the paper):
a second, small recurrent state per file that reads the file's `what` and visibility at every step
and predicts its next `what`; a hidden file's imagined `what` follows that prediction. It is fitted
after pretraining (:func:`torchrl_swb.refit.fit_appearance_clock`) on the filter's own `what`
sequences, so an appearance that changes on a schedule (a colour that alternates while nobody
sees it) can be imagined; the file RNN's state h was measured to hold little of such a schedule.

Mixture prior (``PriorHead(velocity_components=M)``, M > 1; not in the paper): the prior's velocity
is a mixture of M diagonal Gaussians (:class:`MixtureFileStats`); its density is
log Σ_m π_m N(v; μ_m, σ_m) (:func:`mixture_log_prob`), a prior draw picks the component from
Categorical(π) with a uniform (no gradient through the choice) and reparameterises the velocity
from the chosen component. M = 1 is the paper's single Gaussian (:class:`FileStats`), unchanged.

Branch motion (:class:`BranchMotion`, ``SWBConfig.branch_motion`` B > 0; not in the paper): a hidden
file's position follows one of B learned recurrent trajectories, the branch drawn once per hidden
phase (each step's draw is from the branches' posterior given the file's own imagined path, which
is the same thing); fitted after pretraining (:func:`torchrl_swb.refit.fit_branch_motion`) by the
exact likelihood, summed over the branches, of open-loop spans of the filter's own positions.

Step motion (:class:`StepMotion`, ``SWBConfig.branch_motion_kind = "step"``; not in the paper): the
same place in the filter, but a mixture over the *next step* at every hidden step, from a recurrent
state that reads the file's own (imagined) path and, with ``branch_motion_context`` > 0, a crop of
the background image around it; a world whose objects choose again at every junction (the maze's
corridors) needs the choice per step, not once per hidden phase.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_float, check_shape, normal_log_prob
from .glimpse import crop

__all__ = [
    "file_state_dim",
    "file_features",
    "FileInteraction",
    "FileStats",
    "MixtureFileStats",
    "velocity_mixture",
    "mixture_log_prob",
    "mixture_moments",
    "sample_mixture_velocity",
    "file_log_prob",
    "PriorHead",
    "PosteriorHead",
    "FileSample",
    "sample_files",
    "FileRNN",
    "AppearanceClock",
    "BranchMotion",
    "StepMotion",
    "assign_ids",
    "update_invisible_steps",
    "capacity_full",
    "free_longest_invisible",
    "delete_invisible",
    "reset_files",
]

_GEOM = 5  # depth 1 + scale 2 + velocity 2 at the start of z^obj
_VEL = slice(3, 5)  # the velocity dims of z^obj


def _expect_shape(name: str, t: torch.Tensor, shape: tuple[int, ...], layout: str) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``t.shape == shape``."""
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {layout} = {tuple(shape)}, got {tuple(t.shape)}")


def _expect_tensor(name: str, t, dtype: torch.dtype, shape: tuple[int, ...], layout: str) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``t`` is a tensor of ``dtype`` and ``shape``."""
    if not isinstance(t, torch.Tensor) or t.dtype != dtype or tuple(t.shape) != tuple(shape):
        got = f"{t.dtype} {tuple(t.shape)}" if isinstance(t, torch.Tensor) else type(t).__name__
        raise ValueError(f"{name} must be a {dtype} tensor of shape {layout} = {tuple(shape)}, got {got}")


def file_state_dim(what_dim: int = 32, dynamics_dim: int = 8) -> int:
    """Size Ds of :func:`file_features`: position 2, scale 2, depth 1, velocity 2, what, dynamics, visible 1.

    >>> file_state_dim()
    48
    """
    return 8 + what_dim + dynamics_dim


def file_features(
    position: torch.Tensor,
    scale: torch.Tensor,
    depth: torch.Tensor,
    velocity: torch.Tensor,
    what: torch.Tensor,
    dynamics: torch.Tensor,
    visible: torch.Tensor,
) -> torch.Tensor:
    """Pack a file's state z = (z^obj, position, z^vis) into one vector ``[*B, K, N, Ds]``.

    Args:
        position, scale, velocity: ``[*B, K, N, 2]``; depth ``[*B, K, N, 1]``;
        what ``[*B, K, N, Dw]``; dynamics ``[*B, K, N, Dd]``; visible ``[*B, K, N]`` (bool or float).

    Returns:
        ``[*B, K, N, 8 + Dw + Dd]`` in the order of the arguments (visible last, as 0/1).

    Raises:
        ValueError: if the leading dims ``[*B, K, N]`` or the fixed sizes do not match.

    >>> f = file_features(*(torch.zeros(3, n) for n in (2, 2, 1, 2, 4, 2)), torch.ones(3, dtype=torch.bool))
    >>> f.shape, f[0, -1].item()
    (torch.Size([3, 14]), 1.0)
    """
    dims = check_shape("position", position, (2,), "[*B, K, N, 2]")
    for name, t, d in (("scale", scale, 2), ("depth", depth, 1), ("velocity", velocity, 2)):
        if check_shape(name, t, (d,), f"[*B, K, N, {d}]") != dims:
            raise ValueError(f"{name} must have shape {dims + (d,)}, got {tuple(t.shape)}")
    for name, t in (("what", what), ("dynamics", dynamics)):
        if check_shape(name, t, (None,), "[*B, K, N, D]") != dims:
            raise ValueError(f"{name} must have leading shape {dims}, got {tuple(t.shape)}")
    if tuple(visible.shape) != dims:
        raise ValueError(f"visible must have shape {dims} ([*B, K, N]), got {tuple(visible.shape)}")
    vis = visible.to(position.dtype).unsqueeze(-1)
    return torch.cat((position, scale, depth, velocity, what, dynamics, vis), dim=-1)


# --------------------------------------------------------------------------------------------
# File-file interaction (GNN)
# --------------------------------------------------------------------------------------------


class FileInteraction(nn.Module):
    """GNN over the N files of each particle: e_n = GNN(z_{t-1,1:N}, h_{t-1,1:N}, e^bg_{1:N}, a).

    Paper: appendix "Foreground Generation / Inference", e^file-interaction = GNN_θ(z, h, e^bg);
    the action (optional) conditions the dynamics of the agent-object games (§6). Node
    u_n = MLP(z_n, h_n, e^bg_n, a); message m_n = Σ_{n' ≠ n, active n'} f(u_n, u_n');
    e_n = MLP(u_n, m_n). Inactive files (id = 0) send nothing, no file sends to itself; every
    file (inactive ones too) receives. The first edge layer is split, W_a u_n + W_b u_n', so the
    pairs ``[*, N, N, 2 Du]`` are never built; only the hidden ``[*, N, N, H]`` is, and the
    second edge layer is applied after the masked sum (it is linear), on ``[*, N, H]``.

    Args:
        state_dim: size Ds of the file state (:func:`file_state_dim`, 48 in the paper's sizes).

    Keyword Args:
        hidden_dim: RNN state size Dh (128).
        bg_dim: size of the per-file background context e^bg (0 = background off).
        action_dim: size A of the action vector (0 = no action; one-hot a discrete action).
        node_dim, message_dim: widths of the node embedding and the edge MLP.
        out_dim: size De of e^file-interaction.

    Gradients: flow to all inputs (but not through ``active``) and parameters.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> gnn = FileInteraction(6, hidden_dim=4, node_dim=8, message_dim=8, out_dim=5)
        >>> z, h = torch.randn(2, 3, 4, 6), torch.randn(2, 3, 4, 4)      # [B, K, N, Ds], [B, K, N, Dh]
        >>> active = torch.tensor([True, True, False, False]).expand(2, 3, 4)
        >>> e = gnn(z, h, active)
        >>> e.shape
        torch.Size([2, 3, 4, 5])
        >>> z2 = z.clone(); z2[..., 2, :] += 1.0                         # an inactive file moves
        >>> torch.equal(gnn(z2, h, active)[..., :2, :], e[..., :2, :])   # active files do not see it
        True
    """

    def __init__(
        self,
        state_dim: int,
        *,
        hidden_dim: int = 128,
        bg_dim: int = 0,
        action_dim: int = 0,
        node_dim: int = 128,
        message_dim: int = 128,
        out_dim: int = 128,
    ) -> None:
        super().__init__()
        self.state_dim, self.hidden_dim = state_dim, hidden_dim
        self.bg_dim, self.action_dim, self.out_dim = bg_dim, action_dim, out_dim
        # node MLP; its first layer is split per input so the action is broadcast lazily
        self.node_z = nn.Linear(state_dim, node_dim)
        self.node_h = nn.Linear(hidden_dim, node_dim, bias=False)
        self.node_bg = nn.Linear(bg_dim, node_dim, bias=False) if bg_dim else None
        self.node_a = nn.Linear(action_dim, node_dim, bias=False) if action_dim else None
        self.node_out = nn.Linear(node_dim, node_dim)
        # edge MLP f(u_n, u_n') = W2 act(W_recv u_n + W_send u_n' + b1) + b2
        self.edge_recv = nn.Linear(node_dim, message_dim)
        self.edge_send = nn.Linear(node_dim, message_dim, bias=False)
        self.edge_out = nn.Linear(message_dim, message_dim)
        # output MLP on (u_n, m_n)
        self.out_u = nn.Linear(node_dim, node_dim)
        self.out_m = nn.Linear(message_dim, node_dim, bias=False)
        self.out = nn.Linear(node_dim, out_dim)

    def forward(
        self,
        state: torch.Tensor,
        hidden: torch.Tensor,
        active: torch.Tensor,
        *,
        bg_context: torch.Tensor | None = None,
        action: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Interact the files of every particle.

        Args:
            state: previous file states z_{t-1} ``[*B, K, N, Ds]``.
            hidden: previous RNN states h_{t-1} ``[*B, K, N, Dh]``.
            active: ``[*B, K, N]`` bool, ``ids > 0``: which files send messages.

        Keyword Args:
            bg_context: e^bg ``[*B, K, N, bg_dim]``; required iff ``bg_dim > 0``.
            action: ``[*B, K, A]`` float (``[*B, 1, A]`` is broadcast over particles);
                required iff ``action_dim > 0``.

        Returns:
            e^file-interaction ``[*B, K, N, De]``.

        Raises:
            ValueError: on a shape that does not match, or a missing / unexpected input.
            TypeError: on a wrong dtype.
        """
        check_float("state", state)
        dims = check_shape("state", state, (self.state_dim,), "[*B, K, N, Ds]", min_batch=2)
        _expect_shape("hidden", hidden, dims + (self.hidden_dim,), "[*B, K, N, Dh]")
        _expect_tensor("active", active, torch.bool, dims, "[*B, K, N]")
        pre = self.node_z(state) + self.node_h(hidden)  # [*B, K, N, Du]
        if self.node_bg is not None:
            if bg_context is None:
                raise ValueError("bg_context [*B, K, N, bg_dim] is required: the module was built with bg_dim > 0")
            _expect_shape("bg_context", bg_context, dims + (self.bg_dim,), "[*B, K, N, bg_dim]")
            pre = pre + self.node_bg(bg_context)
        elif bg_context is not None:
            raise ValueError("bg_context given but the module was built with bg_dim=0")
        if self.node_a is not None:
            if action is None:
                raise ValueError("action [*B, K, A] is required: the module was built with action_dim > 0")
            k = action.shape[-2] if action.dim() >= 2 and action.shape[-2] == 1 else dims[-2]
            _expect_shape("action", action, dims[:-2] + (k, self.action_dim), "[*B, K or 1, A]")
            pre = pre + self.node_a(action).unsqueeze(-2)  # [*B, K|1, 1, Du], broadcast over N
        elif action is not None:
            raise ValueError("action given but the module was built with action_dim=0")
        u = self.node_out(F.celu(pre))  # [*B, K, N, Du]
        # edges: receiver n (dim -3), sender n' (dim -2); only [*, N, N, H] is materialised
        n_files = dims[-1]
        eye = torch.eye(n_files, dtype=torch.bool, device=state.device)  # [N, N]
        mask = (active.unsqueeze(-2) & ~eye).to(u.dtype)  # [*B, K, N(recv), N(send)]
        # ReLU here (CELU elsewhere): this is the one [*, N, N, H] activation, and exp-based CELU
        # cost ~6x ReLU on it (measured, 1 thread)
        hid = torch.relu_(self.edge_recv(u).unsqueeze(-2) + self.edge_send(u).unsqueeze(-3))  # [*B, K, N, N, H]
        summed = (mask.unsqueeze(-2) @ hid).squeeze(-2)  # [*B, K, N, 1, N] @ [.., N, N, H] -> [*B, K, N, H]
        count = mask.sum(-1, keepdim=True)  # [*B, K, N, 1] senders per receiver
        msg = F.linear(summed, self.edge_out.weight) + count * self.edge_out.bias  # [*B, K, N, H]
        return self.out(F.celu(self.out_u(u) + self.out_m(msg)))  # [*B, K, N, De]


# --------------------------------------------------------------------------------------------
# Prior and posterior heads
# --------------------------------------------------------------------------------------------


class FileStats(NamedTuple):
    """Parameters of the file distributions: z^obj ~ Normal(loc, scale), z^vis ~ Bernoulli(logits).

    Paper: appendix "Foreground Inference" (μ^obj, σ^obj, ρ^vis of the prior and the posterior).
    ``loc``, ``scale``: ``[*B, K, N, Dobj]``; ``vis_logits``: ``[*B, K, N]`` (ρ^vis). A prior whose
    velocity is a mixture is a :class:`MixtureFileStats` (the same three fields first).

    >>> s = FileStats(torch.zeros(2, 10), torch.ones(2, 10), torch.zeros(2))
    >>> s._replace(vis_logits=torch.ones(2)).vis_logits.tolist()
    [1.0, 1.0]
    """

    loc: torch.Tensor
    scale: torch.Tensor
    vis_logits: torch.Tensor


class MixtureFileStats(NamedTuple):
    """:class:`FileStats` whose velocity (dims 3:5 of z^obj) is a mixture of M diagonal Gaussians.

    Not in the paper (``SWBConfig.prior_velocity_components`` M > 1). ``loc``, ``scale``
    ``[*B, K, N, Dobj]`` and ``vis_logits`` ``[*B, K, N]`` as :class:`FileStats`; every dim but the
    velocity is the Normal(loc, scale) of :class:`FileStats`. The velocity is
    Σ_m π_m N(μ_m, diag σ_m²) with ``mix_logits`` ``[*B, K, N, M]`` (π = softmax), ``mix_loc`` and
    ``mix_scale`` ``[*B, K, N, M, 2]``. ``loc[..., 3:5]`` / ``scale[..., 3:5]`` hold the mixture's
    mean and per-axis std (:func:`mixture_moments`), a summary only: densities and draws use the
    mixture (:func:`file_log_prob`, :func:`sample_files`). A separate type, so a plain
    :class:`FileStats` keeps its three fields (code that unpacks or iterates it is unchanged).

    >>> s = MixtureFileStats(torch.zeros(10), torch.ones(10), torch.zeros(()), torch.zeros(3),
    ...                      torch.zeros(3, 2), torch.ones(3, 2))
    >>> velocity_mixture(s)[0].shape, velocity_mixture(FileStats(*s[:3])) is None
    (torch.Size([3]), True)
    """

    loc: torch.Tensor
    scale: torch.Tensor
    vis_logits: torch.Tensor
    mix_logits: torch.Tensor
    mix_loc: torch.Tensor
    mix_scale: torch.Tensor


def velocity_mixture(stats) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """``(mix_logits, mix_loc, mix_scale)`` of a :class:`MixtureFileStats`, ``None`` for a :class:`FileStats`."""
    logits = getattr(stats, "mix_logits", None)
    return None if logits is None else (logits, stats.mix_loc, stats.mix_scale)


def mixture_log_prob(v: torch.Tensor, logits: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """log Σ_m π_m N(v; μ_m, diag σ_m²), π = softmax(logits): ``v [.., D]``, ``logits [.., M]``,
    ``loc``, ``scale`` ``[.., M, D]`` -> ``[..]``. The same density as ``torch.distributions.MixtureSameFamily(
    Categorical(logits), Independent(Normal(loc, scale), 1))``.

    >>> v = torch.tensor([0.3, -0.2])
    >>> one = mixture_log_prob(v, torch.zeros(1), torch.zeros(1, 2), torch.ones(1, 2))
    >>> torch.allclose(one, torch.distributions.Normal(0.0, 1.0).log_prob(v).sum())
    True
    """
    comp = normal_log_prob(v.unsqueeze(-2), loc, scale).sum(-1)  # [.., M]
    return torch.logsumexp(logits.log_softmax(-1) + comp, -1)


def mixture_moments(logits: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and per-axis std of the mixture: Σ π μ and sqrt(Σ π (σ² + μ²) − mean²), ``[.., D]`` each.

    >>> mean, std = mixture_moments(torch.zeros(2), torch.tensor([[-1.0], [1.0]]), torch.zeros(2, 1) + 0.5)
    >>> mean.item(), round(std.item(), 4)          # sqrt(0.25 + 1)
    (0.0, 1.118)
    """
    pi = logits.softmax(-1).unsqueeze(-1)  # [.., M, 1]
    mean = (pi * loc).sum(-2)
    second = (pi * (scale**2 + loc**2)).sum(-2)
    return mean, (second - mean**2).clamp_min(0.0).sqrt().maximum(scale.min(-2).values)


def with_mixture_moments(stats: MixtureFileStats) -> MixtureFileStats:
    """``stats`` with ``loc`` / ``scale`` dims 3:5 set to the mixture's :func:`mixture_moments` (a summary)."""
    mean, std = mixture_moments(stats.mix_logits, stats.mix_loc, stats.mix_scale)
    loc = torch.cat((stats.loc[..., :3], mean, stats.loc[..., 5:]), -1)
    scale = torch.cat((stats.scale[..., :3], std, stats.scale[..., 5:]), -1)
    return stats._replace(loc=loc, scale=scale)


def sample_mixture_velocity(
    logits: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, eps: torch.Tensor, uniform: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """A draw from the mixture: the component c ~ Categorical(softmax(logits)) by inverse CDF of
    ``uniform [..]`` in [0, 1), then v = μ_c + σ_c ``eps [.., D]``. Returns ``(v [.., D], c [..] long)``.

    Gradients: v is reparameterised w.r.t. the chosen component's μ_c, σ_c; the choice c is
    discrete and passes none (the logits are detached here; they learn through the density).

    >>> logits = torch.log(torch.tensor([0.25, 0.75]))
    >>> loc, scale = torch.tensor([[-1.0, 0.0], [1.0, 0.0]]), torch.ones(2, 2)
    >>> v, c = sample_mixture_velocity(logits, loc, scale, torch.zeros(2), torch.tensor(0.2))
    >>> c.item(), v.tolist()
    (0, [-1.0, 0.0])
    """
    cdf = logits.detach().softmax(-1).cumsum(-1)  # [.., M]
    c = (uniform.unsqueeze(-1) >= cdf[..., :-1]).sum(-1)  # [..] in [0, M): #thresholds passed
    idx = c[..., None, None].expand(*c.shape, 1, loc.shape[-1])  # [.., 1, D]
    mu, sigma = loc.gather(-2, idx).squeeze(-2), scale.gather(-2, idx).squeeze(-2)
    return mu + sigma * eps, c


def file_log_prob(z: torch.Tensor, stats) -> torch.Tensor:
    """log p(z^obj) summed over Dobj ``[*B, K, N]`` under :class:`FileStats` (Normal) or
    :class:`MixtureFileStats` (Normal on every dim but the velocity, the mixture on the velocity).

    >>> s = FileStats(torch.zeros(10), torch.ones(10), torch.zeros(()))
    >>> z = torch.randn(10)
    >>> m = MixtureFileStats(*s, torch.zeros(1), torch.zeros(1, 2), torch.ones(1, 2))
    >>> torch.allclose(file_log_prob(z, s), file_log_prob(z, m))
    True
    """
    mix = velocity_mixture(stats)
    if mix is None:
        return _normal_log_prob(z, stats.loc, stats.scale)
    other = normal_log_prob(z, stats.loc, stats.scale)  # [.., Dobj]
    rest = other[..., :3].sum(-1) + other[..., 5:].sum(-1)
    return rest + mixture_log_prob(z[..., _VEL], *mix)


class _Head(nn.Module):
    """MLP from inputs to ``FileStats`` (σ = softplus + floor)."""

    def __init__(self, in_dim: int, obj_dim: int, hidden: int, min_std: float) -> None:
        super().__init__()
        self.obj_dim, self.min_std = obj_dim, min_std
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.CELU(), nn.Linear(hidden, 2 * obj_dim + 1))

    def stats(self, x: torch.Tensor) -> FileStats:
        out = self.mlp(x)  # [*B, K, N, 2 Dobj + 1]
        loc, raw, vis = out.split((self.obj_dim, self.obj_dim, 1), dim=-1)
        return FileStats(loc, F.softplus(raw) + self.min_std, vis.squeeze(-1))


class PriorHead(_Head):
    """Dynamics prior p_θ(z^obj, z^vis | s_{t-1}) = MLP_θ(e^file-interaction).

    Paper: appendix "Foreground Inference", μ^obj,prior, σ^obj,prior, ρ^vis,prior = MLP_θ(e_n).

    With ``velocity_components`` M > 1 (not in the paper) the velocity is a mixture of M
    Gaussians: a second linear layer ``mixture`` on the MLP's hidden features (after its CELU)
    gives, per component, a logit, a mean offset and a raw-std offset; component m has mean
    μ_base + offset_m and std softplus(raw_base + raw_m) + min_std, where μ_base, raw_base are the
    MLP's own velocity outputs (so the mixture shares the single Gaussian's output and only adds
    per-component offsets: an M = 1 model's weights warm-start it). Output: :class:`MixtureFileStats`.
    With M = 1 the module, its parameters and its outputs are the paper's head's exactly.

    Args:
        in_dim: size De of e^file-interaction.

    Keyword Args:
        what_dim, dynamics_dim: sizes of what (32) and dynamics (8); Dobj = 5 + what + dynamics.
        hidden: MLP width.
        min_std: floor added to softplus for σ.
        velocity_components: M >= 1, the velocity's mixture components (1: a single Gaussian).

    Example:
        >>> _ = torch.manual_seed(0)
        >>> p = PriorHead(5, what_dim=3, dynamics_dim=2, hidden=8)(torch.randn(2, 3, 4, 5))
        >>> p.loc.shape, p.vis_logits.shape, bool((p.scale > 0).all())
        (torch.Size([2, 3, 4, 10]), torch.Size([2, 3, 4]), True)
        >>> m = PriorHead(5, what_dim=3, dynamics_dim=2, hidden=8, velocity_components=3)(torch.randn(2, 4, 5))
        >>> m.mix_logits.shape, m.mix_loc.shape, m.mix_scale.shape
        (torch.Size([2, 4, 3]), torch.Size([2, 4, 3, 2]), torch.Size([2, 4, 3, 2]))
    """

    def __init__(
        self,
        in_dim: int,
        *,
        what_dim: int = 32,
        dynamics_dim: int = 8,
        hidden: int = 128,
        min_std: float = 1e-3,
        velocity_components: int = 1,
    ) -> None:
        super().__init__(in_dim, _GEOM + what_dim + dynamics_dim, hidden, min_std)
        if not isinstance(velocity_components, int) or isinstance(velocity_components, bool) or velocity_components < 1:
            raise ValueError(f"velocity_components must be an int >= 1, got {velocity_components!r}")
        self.in_dim, self.velocity_components = in_dim, velocity_components
        M = velocity_components
        # per component: logit 1, mean offset 2, raw-std offset 2 (laid out as [M | 2M | 2M])
        self.mixture = nn.Linear(hidden, 5 * M) if M > 1 else None

    def start_mixture(self, spread: float) -> None:
        """Start the mixture as (almost) the single Gaussian: equal weights, std offsets 0 and the
        component means on a ring of radius ``spread`` around the base mean (angles 2πm/M + π/4),
        the layer's weights 0. The offsets break the components' symmetry (identical components
        would get identical gradients) and average to 0. No-op with M = 1."""
        if self.mixture is None:
            return
        M = self.velocity_components
        angle = 2 * math.pi * torch.arange(M, dtype=torch.float64) / M + math.pi / 4
        with torch.no_grad():
            self.mixture.weight.zero_()
            self.mixture.bias.zero_()
            ring = torch.stack((angle.cos(), angle.sin()), -1) * spread  # [M, 2]
            self.mixture.bias[M:3 * M] = ring.reshape(-1).to(self.mixture.bias.dtype)

    def forward(self, e: torch.Tensor) -> FileStats | MixtureFileStats:
        """``e [*B, K, N, De]`` -> :class:`FileStats` (``[*B, K, N, Dobj]``, ``[*B, K, N]``), or with
        M > 1 :class:`MixtureFileStats` (``mix_*`` ``[*B, K, N, M(, 2)]``).

        Raises:
            ValueError, TypeError: if ``e`` is not a float ``[*B, K, N, in_dim]``.
        """
        check_float("e", e)
        check_shape("e", e, (self.in_dim,), "[*B, K, N, De]")
        if self.mixture is None:
            return self.stats(e)
        h = self.mlp[:-1](e)  # [*B, K, N, hidden]: the hidden features
        loc, raw, vis = self.mlp[-1](h).split((self.obj_dim, self.obj_dim, 1), dim=-1)
        M = self.velocity_components
        logits, off, raw_off = self.mixture(h).split((M, 2 * M, 2 * M), dim=-1)
        mix_loc = loc[..., None, _VEL] + off.unflatten(-1, (M, 2))  # [*B, K, N, M, 2]
        mix_scale = F.softplus(raw[..., None, _VEL] + raw_off.unflatten(-1, (M, 2))) + self.min_std
        stats = MixtureFileStats(loc, F.softplus(raw) + self.min_std, vis.squeeze(-1), logits, mix_loc, mix_scale)
        return with_mixture_moments(stats)


class PosteriorHead(_Head):
    """Proposal q_φ(z^obj, z^vis | s_{t-1}, x_t) = MLP_φ(e^file-interaction, e^glimpse).

    Paper: appendix "Foreground Inference", μ^obj,post, σ^obj,post, ρ^vis,post = MLP_φ(e_n, e^glimpse_n).
    The glimpse encoding is any vector of size ``glimpse_dim`` (the paper's glimpse CNN gives
    128; an ablation without glimpse can pass the matched slot instead).

    Args:
        in_dim: size De of e^file-interaction.
        glimpse_dim: size Dg of the glimpse encoding.

    Keyword Args:
        what_dim, dynamics_dim, hidden, min_std: as :class:`PriorHead`.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> q = PosteriorHead(5, 7, what_dim=3, dynamics_dim=2, hidden=8)
        >>> q(torch.randn(2, 3, 4, 5), torch.randn(2, 3, 4, 7)).loc.shape
        torch.Size([2, 3, 4, 10])
    """

    def __init__(
        self,
        in_dim: int,
        glimpse_dim: int,
        *,
        what_dim: int = 32,
        dynamics_dim: int = 8,
        hidden: int = 128,
        min_std: float = 1e-3,
    ) -> None:
        super().__init__(in_dim + glimpse_dim, _GEOM + what_dim + dynamics_dim, hidden, min_std)
        self.in_dim, self.glimpse_dim = in_dim, glimpse_dim

    def forward(self, e: torch.Tensor, glimpse: torch.Tensor) -> FileStats:
        """``e [*B, K, N, De]``, ``glimpse [*B, K, N, Dg]`` -> :class:`FileStats`.

        Raises:
            ValueError, TypeError: if the shapes (or the float dtype of ``e``) do not match.
        """
        check_float("e", e)
        dims = check_shape("e", e, (self.in_dim,), "[*B, K, N, De]")
        _expect_shape("glimpse", glimpse, dims + (self.glimpse_dim,), "[*B, K, N, Dg]")
        return self.stats(torch.cat((e, glimpse), dim=-1))


# --------------------------------------------------------------------------------------------
# Sampling: visibility, imagination, velocity offset, log-densities of the file weight
# --------------------------------------------------------------------------------------------


class FileSample(NamedTuple):
    """One sampled file update (shapes ``[*B, K, N, ...]``).

    ``visible`` bool ``[*B, K, N]``; ``z_obj`` ``[.., Dobj]`` (raw sample, layout of the module
    docstring); ``depth [.., 1]``, ``scale [.., 2]`` (squashed into ``scale_range``),
    ``velocity [.., 2]``, ``what [.., Dw]``, ``dynamics [.., Dd]``, ``position [.., 2]``;
    ``log_ratio_obj``, ``log_ratio_vis``, ``log_q_vis`` ``[*B, K, N]``. Paper: §4.2.1, §4.2.2.

    >>> FileSample._fields[:2], FileSample._fields[-3:]
    (('visible', 'z_obj'), ('log_ratio_obj', 'log_ratio_vis', 'log_q_vis'))
    """

    visible: torch.Tensor
    z_obj: torch.Tensor
    depth: torch.Tensor
    scale: torch.Tensor
    velocity: torch.Tensor
    what: torch.Tensor
    dynamics: torch.Tensor
    position: torch.Tensor
    log_ratio_obj: torch.Tensor
    log_ratio_vis: torch.Tensor
    log_q_vis: torch.Tensor


def _normal_log_prob(z: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return normal_log_prob(z, loc, scale).sum(-1)


def _bernoulli_log_prob(v: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    return -F.binary_cross_entropy_with_logits(logits, v, reduction="none")  # as torch.distributions.Bernoulli


def _check_stats(name: str, s: FileStats) -> tuple[int, ...]:
    dims = check_shape(f"{name}.loc", s.loc, (None,), "[*B, K, N, Dobj]", min_batch=1)
    if tuple(s.scale.shape) != tuple(s.loc.shape) or tuple(s.vis_logits.shape) != dims:
        raise ValueError(
            f"{name}: scale must match loc {tuple(s.loc.shape)} and vis_logits must be {dims}, "
            f"got {tuple(s.scale.shape)} and {tuple(s.vis_logits.shape)}"
        )
    mix = velocity_mixture(s)
    if mix is not None:
        logits, loc, scale = mix
        M = logits.shape[-1] if logits.dim() else 0
        if tuple(logits.shape) != dims + (M,) or tuple(loc.shape) != dims + (M, 2) or tuple(scale.shape) != dims + (M, 2):
            raise ValueError(
                f"{name}: mix_logits must be {dims + (M,)} ([*B, K, N, M]) and mix_loc, mix_scale {dims + (M, 2)}, "
                f"got {tuple(logits.shape)}, {tuple(loc.shape)} and {tuple(scale.shape)}"
            )
    return dims


def wrap_coordinate(x: torch.Tensor) -> torch.Tensor:
    """``x`` wrapped into [-1, 1) (period 2); the gradient is 1 everywhere but at the seam.

    Also the shortest signed difference on the circle when applied to a difference.

    >>> [round(v, 6) for v in wrap_coordinate(torch.tensor([0.5, 1.0, 1.3, -1.2, 2.0])).tolist()]  # float32
    [0.5, -1.0, -0.7, 0.8, 0.0]
    """
    return torch.remainder(x + 1.0, 2.0) - 1.0


def sample_files(
    prior: FileStats,
    posterior: FileStats | None,
    position_prev: torch.Tensor,
    *,
    what_dim: int = 32,
    scale_range: tuple[float, float] | None = (0.02, 1.0),
    eps: torch.Tensor | None = None,
    uniform: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    prior_visible: FileStats | None = None,
    wrap_x: bool = False,
    clamp_position: bool = False,
    mix_uniform: torch.Tensor | None = None,
) -> FileSample:
    """Sample z^vis, then z^obj from the posterior where visible and from the prior elsewhere.

    Paper: §4.2.1 "Imagination" (q^{z^vis} p^{1 - z^vis}), §4.2.2 w^file, appendix "Position
    Prediction via Velocity Offset". z^vis ~ Bernoulli(ρ^post) (``uniform < sigmoid(ρ)``);
    z^obj = loc + scale * eps of the chosen distribution; position = position_prev + velocity.
    With ``posterior=None`` (generation) everything is drawn from the prior and both log-ratios
    are 0. ``log_ratio_obj`` = log p(z^obj) − log q(z^obj) summed over Dobj for visible files and
    exactly 0 for imagined ones (q = p there, so it is set to 0, not computed);
    ``log_ratio_vis`` = log p(z^vis) − log q(z^vis).

    A :class:`MixtureFileStats` prior (velocity mixture, not in the paper): a prior draw's velocity
    comes from the component c ~ Categorical(π) that ``mix_uniform`` picks (inverse CDF), as
    μ_c + σ_c eps[3:5] (:func:`sample_mixture_velocity`), and the density of visible files' z^obj
    is the mixture's on the velocity (:func:`file_log_prob`). The same ``mix_uniform`` picks the
    component of ``prior`` and of ``prior_visible``. With a :class:`FileStats` prior nothing of
    this runs and no extra noise is drawn.

    Args:
        prior: :class:`FileStats` of p_θ, ``[*B, K, N, Dobj]`` / ``[*B, K, N]``.
        posterior: :class:`FileStats` of q_φ, same shapes, or ``None``.
        position_prev: previous positions ``[*B, K, N, 2]``.

    Keyword Args:
        what_dim: size of what in z^obj (dynamics is the rest).
        scale_range: ``(lo, hi)``: scale = lo + (hi − lo) sigmoid(z^scale); ``None`` keeps it raw.
        eps: standard normal noise ``[*B, K, N, Dobj]``; drawn if ``None``.
        uniform: U[0, 1) noise ``[*B, K, N]`` for z^vis; drawn if ``None``.
        generator: for the drawn noise.
        prior_visible: p(z^obj | z^vis = 1) when it differs from p(z^obj | z^vis = 0) (``prior``):
            the density of the weight for visible files, and what generation draws them from
            (``vis_logits`` are always ``prior``'s). ``None``: ``prior`` for both (the paper).
        wrap_x: the x coordinate lives on a circle: position x is wrapped into [-1, 1)
            (:func:`wrap_coordinate`).
        clamp_position: a world with walls: position = clamp(position_prev + velocity, -1, 1) per
            axis (y only with ``wrap_x``), so a file imagined against a wall stays at it.
        mix_uniform: U[0, 1) noise ``[*B, K, N]`` picking the mixture component of a
            :class:`MixtureFileStats` prior; drawn (after ``eps`` and ``uniform``) if ``None``.

    Returns:
        :class:`FileSample`.

    Raises:
        ValueError: on shapes that do not match.

    Gradients: z^obj (and so position, scale, ...) is reparameterised: gradients reach the
    posterior's loc/scale for visible files and the prior's for imagined ones. ``visible`` is
    a discrete sample without gradient, and the choice posterior/prior passes none. ``log_q_vis``
    and ``log_ratio_vis`` carry gradients to ρ (REINFORCE score and weight); ``log_ratio_obj``
    to both heads and through z. With a mixture prior an imagined velocity reaches the chosen
    component's μ_c, σ_c only: the component choice is discrete and passes none (no score term
    for it: the weight of an imagined file is 0 whatever the component); the mixture logits
    and every component get gradients through ``log_ratio_obj`` of visible files.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> p = FileStats(torch.zeros(2, 3, 10), torch.ones(2, 3, 10), torch.zeros(2, 3))
        >>> q = FileStats(torch.ones(2, 3, 10), torch.ones(2, 3, 10), torch.tensor([-30.0, 30.0, 0.0]).expand(2, 3))
        >>> s = sample_files(p, q, torch.zeros(2, 3, 2), what_dim=3)
        >>> s.visible[0].tolist()[:2], s.log_ratio_obj[0, 0].item()      # file 0 imagined: ratio 0
        ([False, True], 0.0)
        >>> torch.equal(s.position, torch.zeros(2, 3, 2) + s.velocity)
        True
    """
    dims = _check_stats("prior", prior)
    if posterior is not None:
        _check_stats("posterior", posterior)
        if velocity_mixture(posterior) is not None:
            raise ValueError("posterior must be a FileStats: only the prior's velocity may be a mixture")
        _expect_shape("posterior.loc", posterior.loc, tuple(prior.loc.shape), "[*B, K, N, Dobj] of prior.loc")
    _expect_shape("position_prev", position_prev, dims + (2,), "[*B, K, N, 2]")
    obj_dim = prior.loc.shape[-1]
    dyn_dim = obj_dim - _GEOM - what_dim
    if dyn_dim < 0:
        raise ValueError(f"prior.loc has Dobj = {obj_dim} < 5 + what_dim = {_GEOM + what_dim}")
    like = prior.loc
    if eps is None:
        eps = torch.randn(like.shape, generator=generator, dtype=like.dtype, device=like.device)
    _expect_shape("eps", eps, tuple(like.shape), "[*B, K, N, Dobj]")
    if uniform is None:
        uniform = torch.rand(dims, generator=generator, dtype=like.dtype, device=like.device)
    _expect_shape("uniform", uniform, dims, "[*B, K, N]")
    mix = velocity_mixture(prior)
    if mix is not None and mix_uniform is None:
        mix_uniform = torch.rand(dims, generator=generator, dtype=like.dtype, device=like.device)
    if mix is not None:
        _expect_shape("mix_uniform", mix_uniform, dims, "[*B, K, N]")

    def draw(stats) -> torch.Tensor:  # z^obj ~ stats with the noise eps (and mix_uniform)
        z = stats.loc + stats.scale * eps  # [*B, K, N, Dobj]
        m = velocity_mixture(stats)
        if m is None:
            return z
        v, _ = sample_mixture_velocity(*m, eps[..., _VEL], mix_uniform)
        return torch.cat((z[..., :3], v, z[..., 5:]), -1)

    src = prior if posterior is None else posterior
    visible = uniform < torch.sigmoid(src.vis_logits.detach())  # [*B, K, N] bool, no gradient
    vis_f = visible.to(like.dtype)
    log_q_vis = _bernoulli_log_prob(vis_f, src.vis_logits)  # [*B, K, N]
    z_prior = draw(prior)  # [*B, K, N, Dobj]
    pv = prior if prior_visible is None else prior_visible
    if prior_visible is not None:
        _expect_shape("prior_visible.loc", pv.loc, tuple(prior.loc.shape), "[*B, K, N, Dobj] of prior.loc")
        if velocity_mixture(pv) is not None:
            _check_stats("prior_visible", pv)
            if mix is None:
                raise ValueError("prior_visible has a velocity mixture but prior has none")
    zero = torch.zeros(dims, dtype=like.dtype, device=like.device)
    if posterior is None:
        z = z_prior if prior_visible is None else torch.where(visible.unsqueeze(-1), draw(pv), z_prior)
        log_ratio_obj, log_ratio_vis = zero, zero
    else:
        z_post = posterior.loc + posterior.scale * eps  # [*B, K, N, Dobj]
        z = torch.where(visible.unsqueeze(-1), z_post, z_prior)
        diff = file_log_prob(z, pv) - _normal_log_prob(z, posterior.loc, posterior.scale)
        log_ratio_obj = torch.where(visible, diff, zero)  # exactly 0 where imagined
        log_ratio_vis = _bernoulli_log_prob(vis_f, prior.vis_logits) - log_q_vis
    depth, scale, velocity, what, dynamics = z.split((1, 2, 2, what_dim, dyn_dim), dim=-1)
    if scale_range is not None:
        lo, hi = scale_range
        scale = lo + (hi - lo) * torch.sigmoid(scale)
    position = position_prev + velocity  # velocity offset
    if clamp_position:
        position = torch.cat((position[..., :1] if wrap_x else position[..., :1].clamp(-1.0, 1.0),
                              position[..., 1:].clamp(-1.0, 1.0)), -1)
    if wrap_x:
        position = torch.cat((wrap_coordinate(position[..., :1]), position[..., 1:]), -1)
    return FileSample(
        visible, z, depth, scale, velocity, what, dynamics, position, log_ratio_obj, log_ratio_vis, log_q_vis
    )


# --------------------------------------------------------------------------------------------
# RNN update
# --------------------------------------------------------------------------------------------


class FileRNN(nn.Module):
    """h_t = GRUCell(z_t, h_{t-1}) for every file, batched over ``[*B, K, N]``.

    Paper: §4.1 h_{t,n} = RNN_θ(z_{t,n}, h_{t-1,n}). A file that binds to an object starts from
    the initial state 0 (``reset``); an inactive file keeps state 0 (``active``).

    Args:
        input_dim: size of z_t (e.g. :func:`file_state_dim`).

    Keyword Args:
        hidden_dim: size Dh (128).

    Gradients: flow to z_t, h_{t-1} (except where reset) and the GRU parameters.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> rnn = FileRNN(6, hidden_dim=4)
        >>> z, h = torch.randn(2, 3, 4, 6), torch.randn(2, 3, 4, 4)
        >>> active = torch.tensor([True, True, True, False]).expand(2, 3, 4)
        >>> h1 = rnn(z, h, active=active)
        >>> h1.shape, bool((h1[..., 3, :] == 0).all())
        (torch.Size([2, 3, 4, 4]), True)
    """

    def __init__(self, input_dim: int, *, hidden_dim: int = 128) -> None:
        super().__init__()
        self.input_dim, self.hidden_dim = input_dim, hidden_dim
        self.cell = nn.GRUCell(input_dim, hidden_dim)

    def forward(
        self,
        z: torch.Tensor,
        hidden: torch.Tensor,
        *,
        reset: torch.Tensor | None = None,
        active: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Update ``hidden [*B, K, N, Dh]`` with ``z [*B, K, N, Din]``.

        Keyword Args:
            reset: ``[*B, K, N]`` bool: files whose h_{t-1} is replaced by 0 (newly bound files).
            active: ``[*B, K, N]`` bool: files that are active after the step; the others get 0.

        Returns:
            h_t ``[*B, K, N, Dh]``.

        Raises:
            ValueError: on shapes that do not match.
        """
        check_float("z", z)
        dims = check_shape("z", z, (self.input_dim,), "[*B, K, N, Din]")
        _expect_shape("hidden", hidden, dims + (self.hidden_dim,), "[*B, K, N, Dh]")
        for name, m in (("reset", reset), ("active", active)):
            if m is not None:
                _expect_tensor(name, m, torch.bool, dims, "[*B, K, N]")
        if reset is not None:
            hidden = hidden.masked_fill(reset.unsqueeze(-1), 0.0)
        h = self.cell(z.reshape(-1, self.input_dim), hidden.reshape(-1, self.hidden_dim))  # [B*K*N, Dh]
        h = h.view(*dims, self.hidden_dim)  # [*B, K, N, Dh]
        if active is not None:
            h = h.masked_fill(~active.unsqueeze(-1), 0.0)
        return h


class AppearanceClock(nn.Module):
    """A learned per-file predictor of the next `what`: c_t = GRUCell([what_t, visible_t], c_{t-1}),
    what_{t+1} ~ N(what_t + μ(c_t, what_t), σ(c_t, what_t)) (not in the paper).

    The filter gives a hidden file the mean :meth:`predict` as its `what` (std 1e-4) and feeds the
    clock that imagined `what` with visible 0, so the state keeps running while nobody sees the
    object; a visible file feeds the posterior's `what`. :func:`torchrl_swb.refit.fit_appearance_clock`
    fits it on the filter's `what` sequences with open-loop spans (the filter's exact use).

    Args:
        what_dim: size of `what`.

    Keyword Args:
        hidden_dim: size C of the clock state (the config's ``appearance_clock_dim``).
        mlp_dim: width of the prediction MLP.
        min_std: floor of σ.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> clock = AppearanceClock(3, hidden_dim=4)
        >>> what, state = torch.randn(2, 5, 3), torch.zeros(2, 5, 4)
        >>> state = clock.update(what, torch.ones(2, 5, dtype=torch.bool), state)
        >>> loc, scale = clock.stats(state, what)
        >>> loc.shape, bool((scale > 0).all()), bool(torch.equal(clock.predict(state, what), loc))
        (torch.Size([2, 5, 3]), True, True)
    """

    def __init__(self, what_dim: int, *, hidden_dim: int = 64, mlp_dim: int = 128, min_std: float = 1e-2) -> None:
        super().__init__()
        for name, v in (("what_dim", what_dim), ("hidden_dim", hidden_dim), ("mlp_dim", mlp_dim)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        self.what_dim, self.hidden_dim, self.min_std = what_dim, hidden_dim, float(min_std)
        self.cell = nn.GRUCell(what_dim + 1, hidden_dim)
        self.head = nn.Sequential(nn.Linear(hidden_dim + what_dim, mlp_dim), nn.CELU(), nn.Linear(mlp_dim, 2 * what_dim))

    def update(self, what: torch.Tensor, visible: torch.Tensor, state: torch.Tensor, *,
               reset: torch.Tensor | None = None, active: torch.Tensor | None = None) -> torch.Tensor:
        """c_t from ``what [*B, N, Dw]``, ``visible [*B, N]`` and c_{t-1} ``state [*B, N, C]``;
        ``reset`` (bool ``[*B, N]``): start from 0; ``active``: the others are set to 0."""
        check_float("what", what)
        dims = check_shape("what", what, (self.what_dim,), "[*B, N, Dw]")
        _expect_shape("state", state, dims + (self.hidden_dim,), "[*B, N, C]")
        _expect_tensor("visible", visible, torch.bool, dims, "[*B, N]")
        for name, m in (("reset", reset), ("active", active)):
            if m is not None:
                _expect_tensor(name, m, torch.bool, dims, "[*B, N]")
        if reset is not None:
            state = state.masked_fill(reset.unsqueeze(-1), 0.0)
        x = torch.cat((what, visible.unsqueeze(-1).to(what.dtype)), -1)
        c = self.cell(x.reshape(-1, self.what_dim + 1), state.reshape(-1, self.hidden_dim)).view(*dims, self.hidden_dim)
        if active is not None:
            c = c.masked_fill(~active.unsqueeze(-1), 0.0)
        return c

    def stats(self, state: torch.Tensor, what: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of what_{t+1} given c_t ``state [*B, N, C]`` and what_t ``what [*B, N, Dw]``."""
        delta, raw = self.head(torch.cat((state, what), -1)).chunk(2, -1)
        return what + delta, F.softplus(raw) + self.min_std

    def predict(self, state: torch.Tensor, what: torch.Tensor) -> torch.Tensor:
        """The imagined what_{t+1}: the mean of :meth:`stats`."""
        return self.stats(state, what)[0]


def _check_motion_inputs(position: torch.Tensor, **flags: torch.Tensor) -> tuple[int, ...]:
    """The checks of a motion prior's ``update``: ``position [.., 2]`` float, each flag bool ``[..]``;
    returns ``[..]``."""
    check_float("position", position)
    dims = check_shape("position", position, (2,), "[.., 2]")
    for name, m in flags.items():
        _expect_tensor(name, m, torch.bool, dims, "[..]")
    return dims


class BranchMotion(nn.Module):
    """A learned multi-modal motion prior for hidden files: a discrete branch latent per hidden
    phase, each branch a recurrent trajectory of the position (not in the paper).

    While a file is visible, one GRU state reads its positions (teacher-forced):
    m_t = GRUCell([p_t, 1, 0_B], m_{t-1}), from 0 at its birth; a file seen again after a hidden
    phase goes on from the state of its branch of highest weight. At the first hidden step (the position drawn by the file prior) the
    state reads [p_t, 0, 0_B] and gives the branch prior π = softmax(W m_t) over B branches; each
    branch b then rolls its own copy of the state on its own mean, with no observation:
    μ^b_{t+1} = μ^b_t + Δ(m^b_t, e_b), σ^b_{t+1} = softplus(·) + ``min_std``,
    m^b_{t+1} = GRUCell([μ^b_{t+1}, 0, e_b], m^b_t). The hidden file's position is
    p_t ~ Σ_b r^b_t N(μ^b_t, σ^b_t) with r^b_t ∝ π_b Π_{j<t} N(p_j; μ^b_j, σ^b_j), the branch's
    posterior given the file's own imagined path: drawing each step from that mixture is exact
    ancestral sampling of "b ~ π once, then p_t ~ N(μ^b_t, σ^b_t) at every hidden step", so a
    particle stays on the branch it drew once the branches have parted, and K particles split
    over the branches. Fitted after pretraining by :func:`torchrl_swb.refit.fit_branch_motion`,
    by the exact marginal likelihood over the branches of open-loop spans (no sampling).

    The per-file state (``keys.BRANCH_MOTION``) is ``[.., B, C + 3]``: per branch the GRU state
    (C), the mean position μ^b (2) and log π_b + Σ log N (1).

    Args:
        branches: B.

    Keyword Args:
        hidden_dim: C.
        mlp_dim: width of the step MLP.
        min_std: floor of σ.
        init_spread: the branches' step in y starts spread evenly over ±this (a learned offset per
            branch added to the MLP's step), so that they can specialise.
        init_std: σ at the start (the same offsets), narrow enough that a span picks its branch.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> motion = BranchMotion(3, hidden_dim=8)
        >>> state = torch.zeros(2, 4, 3, 8 + 3)
        >>> p, on = torch.rand(2, 4, 2), torch.ones(2, 4, dtype=torch.bool)
        >>> state = motion.update(p, on, state, was_visible=~on, was_hidden=~on, active=on)   # born visible
        >>> state = motion.update(p, ~on, state, was_visible=on, was_hidden=~on, active=on)   # just hidden
        >>> logits, loc, scale = motion.next_position(state)
        >>> logits.shape, loc.shape, bool(torch.allclose(logits.logsumexp(-1), torch.zeros(2, 4), atol=1e-6))
        (torch.Size([2, 4, 3]), torch.Size([2, 4, 3, 2]), True)
    """

    def __init__(self, branches: int, *, hidden_dim: int = 64, mlp_dim: int = 128, min_std: float = 5e-3,
                 init_spread: float = 0.02, init_std: float = 0.05) -> None:
        super().__init__()
        for name, v in (("branches", branches), ("hidden_dim", hidden_dim), ("mlp_dim", mlp_dim)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        self.branches, self.hidden_dim, self.min_std = branches, hidden_dim, float(min_std)
        self.cell = nn.GRUCell(3 + branches, hidden_dim)
        self.branch_head = nn.Linear(hidden_dim, branches)
        self.step_head = nn.Sequential(nn.Linear(hidden_dim + branches, mlp_dim), nn.CELU(), nn.Linear(mlp_dim, 4))
        # per-branch step offsets, starting spread in y over (-spread, spread): the branches start apart, so
        # a span that turns is explained by one of them and they specialise (identical branches stay identical)
        offset = torch.zeros(branches, 4)
        offset[:, 2:] = math.log(math.expm1(init_std))  # σ starts near init_std (softplus(0) = 0.69 would blur every branch)
        if branches > 1:
            offset[:, 1] = init_spread * torch.linspace(-1.0, 1.0, branches)
        self.branch_offset = nn.Parameter(offset)

    @property
    def state_dim(self) -> int:
        """C + 3: the last dim of the per-file state ``[.., B, C + 3]``."""
        return self.hidden_dim + 3

    @property
    def state_shape(self) -> tuple[int, int]:
        """``(B, C + 3)``: the per-file state's trailing shape."""
        return (self.branches, self.state_dim)

    context = 0  #: reads no background context (the interface of :class:`StepMotion`)
    reads_context = False
    predicts_first_hidden_step = False  #: the file prior draws the step a file vanishes at (π needs that step)

    def _split(self, state: torch.Tensor):
        _expect_shape("state", state, tuple(state.shape[:-2]) + (self.branches, self.state_dim), "[.., B, C + 3]")
        return state[..., : self.hidden_dim], state[..., self.hidden_dim: self.hidden_dim + 2], state[..., -1]

    def _cell(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return self.cell(x.reshape(-1, x.shape[-1]), h.reshape(-1, self.hidden_dim)).view(*h.shape)

    def next_position(self, state: torch.Tensor, *, position: torch.Tensor | None = None,
                      wrap_x: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(log r [.., B], μ [.., B, 2], σ [.., B, 2])`` of the next position of a hidden file from
        its state ``[.., B, C + 3]``: the branches' normalised log posterior weights and each
        branch's Gaussian (x wrapped into [-1, 1) with ``wrap_x``). ``position`` is not read (each
        branch rolls on its own mean; the argument is :class:`StepMotion`'s interface)."""
        h, mean, logw = self._split(state)
        eye = torch.eye(self.branches, dtype=h.dtype, device=h.device).expand(*h.shape[:-1], self.branches)
        delta, raw = (self.step_head(torch.cat((h, eye), -1)) + self.branch_offset).chunk(2, -1)
        loc = mean + delta
        if wrap_x:
            loc = torch.cat((wrap_coordinate(loc[..., :1]), loc[..., 1:]), -1)
        return logw.log_softmax(-1), loc, F.softplus(raw) + self.min_std

    def branch_log_prior(self, h: torch.Tensor) -> torch.Tensor:
        """log π ``[.., B]`` from the state ``h [.., C]`` of the first hidden step."""
        return self.branch_head(h).log_softmax(-1)

    def update(self, position: torch.Tensor, visible: torch.Tensor, state: torch.Tensor, *, was_visible: torch.Tensor,
               was_hidden: torch.Tensor, active: torch.Tensor, wrap_x: bool = False,
               outlier: float = 0.0, context: torch.Tensor | None = None) -> torch.Tensor:
        """The state after step t from the file's drawn ``position [.., 2]``, ``visible [..]`` (bool),
        the state of t − 1 ``[.., B, C + 3]`` and the file's flags at t − 1 (``was_visible``: active
        and visible; ``was_hidden``: active and hidden, so its position now came from this prior);
        ``active`` [..]: the others are set to 0. ``outlier`` ε > 0 (fitting only): each hidden
        step's density in the log weights is (1 − ε) N + ε / 4 (uniform over the image), so a rare
        jump of the filter's target does not widen σ; the filter uses 0. ``context`` is not read."""
        dims = _check_motion_inputs(position, visible=visible, was_visible=was_visible, was_hidden=was_hidden,
                                    active=active)
        h, mean, logw = self._split(state)
        _expect_shape("state", state, dims + (self.branches, self.state_dim), "[.., B, C + 3]")
        B, dt = self.branches, position.dtype
        # the visible (or just hidden) path: one state reading the position, continuing the visible
        # state, or on a return the state of the branch of highest weight; a new file starts at 0
        best = logw.argmax(-1)[..., None, None].expand(*dims, 1, self.hidden_dim)
        back = h.gather(-2, best).squeeze(-2)
        base = torch.where(was_visible[..., None], h[..., 0, :],
                           torch.where(was_hidden[..., None], back, torch.zeros_like(back)))
        flag = visible.unsqueeze(-1).to(dt)
        shared = self._cell(torch.cat((position, flag, position.new_zeros(*dims, B)), -1), base)  # [.., C]
        # the open-loop path: every branch on its own mean
        log_r, loc, scale = self.next_position(state, wrap_x=wrap_x)
        diff = position.unsqueeze(-2) - loc
        if wrap_x:
            diff = torch.cat((wrap_coordinate(diff[..., :1]), diff[..., 1:]), -1)
        lp = normal_log_prob(diff, torch.zeros_like(diff), scale).sum(-1)  # [.., B]
        if outlier > 0:
            lp = torch.logaddexp(lp + math.log1p(-outlier), torch.full_like(lp, math.log(outlier / 4)))
        eye = torch.eye(B, dtype=dt, device=position.device).expand(*dims, B, B)
        rolled = self._cell(torch.cat((loc, torch.zeros_like(loc[..., :1]), eye), -1), h)  # [.., B, C]
        hidden = ~visible
        cont = (was_hidden & hidden)[..., None]
        new_h = torch.where(cont[..., None], rolled, shared.unsqueeze(-2).expand_as(h))
        new_mean = torch.where(cont[..., None], loc, position.unsqueeze(-2).expand_as(loc))
        start = self.branch_log_prior(shared)
        new_logw = torch.where(cont, logw + lp, torch.where((hidden & ~was_hidden)[..., None], start, torch.zeros_like(start)))
        out = torch.cat((new_h, new_mean, new_logw.unsqueeze(-1)), -1)
        return out.masked_fill(~active[..., None, None], 0.0)


class StepMotion(nn.Module):
    """A learned autoregressive motion prior for hidden files: at every hidden step a mixture of M
    Gaussians over the next step, from a recurrent state of the file's path and the background
    around it (not in the paper).

    At every step an active file's state reads its position, its visibility and (with
    ``context`` g > 0) a g × g crop of the background image centred on the position, of side
    ``context_size`` (a fraction of the image; the walls around it) and (with ``what_dim`` > 0) its
    `what`: m_t = GRUCell([p_t, z^vis_t, f(crop_t), what_t], m_{t-1}), from 0 at its birth, the file's own state
    continuing through a hidden phase and back (no reset on a return). A hidden file's next
    position is p_{t+1} ~ Σ_j π_j N(p_t + Δ_j, σ_j) with (π, Δ, σ) = MLP(m_t): the mixture is
    drawn again at every step from the state that read the file's own imagined path, so K
    particles of a hidden file spread over the ways it may have taken (a corridor walk turns at
    every junction; :class:`BranchMotion` draws its branch once per hidden phase). The mixture
    also draws the step at which a file vanishes (from the state of its last visible step), so
    the imagined path starts where the object was, not where the file prior's broad step lands. Fitted after
    pretraining by :func:`torchrl_swb.refit.fit_branch_motion` on the same open-loop spans,
    teacher-forced (the state reads the filter's positions of the span; each hidden step is
    scored under the mixture of the step before).

    The per-file state (``keys.BRANCH_MOTION``) is ``[.., 1, C + 3]``: the GRU state (C), the
    position it last read (2) and the log density of the hidden steps so far (1), the layout
    :class:`BranchMotion` uses with one branch, so that :func:`torchrl_swb.refit.motion_nll`
    scores either.

    Args:
        components: M.

    Keyword Args:
        hidden_dim: C.
        mlp_dim: width of the step MLP and of the context encoder.
        min_std: floor of σ.
        context: g, the crop side in pixels (0: no context; the model needs a background image).
        context_size: the crop's side as a fraction of the image (1 = the whole image).
        channels: the background image's channels.
        what_dim: > 0: the state also reads the file's `what` of this size at every step.
        init_spread: the components' means start evenly on a circle of this radius (so that
            they can specialise).
        init_std: σ at the start.

    Example:
        >>> _ = torch.manual_seed(0)
        >>> motion = StepMotion(4, hidden_dim=8, context=4)
        >>> state = torch.zeros(2, 3, *motion.state_shape)
        >>> p, on = torch.rand(2, 3, 2) * 2 - 1, torch.ones(2, 3, dtype=torch.bool)
        >>> bg = torch.rand(2, 3, 64, 64)   # [*B, C, H, W]: one background image per batch element
        >>> ctx = motion.crop_context(bg, p)   # [2, 3, 3 * 4 * 4]
        >>> state = motion.update(p, on, state, was_visible=~on, was_hidden=~on, active=on, context=ctx)
        >>> logits, loc, scale = motion.next_position(state, position=p)
        >>> logits.shape, loc.shape, bool(torch.allclose(logits.logsumexp(-1), torch.zeros(2, 3), atol=1e-6))
        (torch.Size([2, 3, 4]), torch.Size([2, 3, 4, 2]), True)
    """

    def __init__(self, components: int, *, hidden_dim: int = 64, mlp_dim: int = 128, min_std: float = 5e-3,
                 context: int = 0, context_size: float = 0.5, channels: int = 3, what_dim: int = 0,
                 init_spread: float = 0.05, init_std: float = 0.05) -> None:
        super().__init__()
        for name, v, lo in (("components", components, 1), ("hidden_dim", hidden_dim, 1), ("mlp_dim", mlp_dim, 1),
                            ("context", context, 0), ("channels", channels, 1), ("what_dim", what_dim, 0)):
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
        if not 0 < context_size <= 2:
            raise ValueError(f"context_size must be in (0, 2], got {context_size!r}")
        self.components, self.hidden_dim, self.min_std = components, hidden_dim, float(min_std)
        self.context, self.context_size, self.channels = context, float(context_size), channels
        self.what_dim = what_dim
        ctx_dim = 0
        if context:
            ctx_dim = 32
            self.context_encoder = nn.Sequential(nn.Linear(channels * context * context, mlp_dim), nn.CELU(),
                                                 nn.Linear(mlp_dim, ctx_dim))
        self.cell = nn.GRUCell(3 + ctx_dim + what_dim, hidden_dim)
        self.step_head = nn.Sequential(nn.Linear(hidden_dim, mlp_dim), nn.CELU(), nn.Linear(mlp_dim, 5 * components))
        offset = torch.zeros(components, 5)
        angle = 2 * math.pi * torch.arange(components) / components
        if components > 1:
            offset[:, 1], offset[:, 2] = init_spread * angle.cos(), init_spread * angle.sin()
        offset[:, 3:] = math.log(math.expm1(init_std))
        self.component_offset = nn.Parameter(offset)

    predicts_first_hidden_step = True  #: the mixture also draws the step a file vanishes at

    @property
    def state_dim(self) -> int:
        """C + 3: the last dim of the per-file state ``[.., 1, C + 3]``."""
        return self.hidden_dim + 3

    @property
    def state_shape(self) -> tuple[int, int]:
        """``(1, C + 3)``: the per-file state's trailing shape."""
        return (1, self.state_dim)

    @property
    def context_features(self) -> int:
        """C_bg · g · g + D_what: the size of :meth:`crop_context`'s output (0: it reads nothing)."""
        return self.channels * self.context * self.context + self.what_dim

    @property
    def reads_context(self) -> bool:
        """Whether :meth:`update` needs ``context`` (a background crop, the file's `what`, or both)."""
        return self.context_features > 0

    def crop_context(self, image: torch.Tensor | None, position: torch.Tensor,
                     what: torch.Tensor | None = None) -> torch.Tensor:
        """What :meth:`update` reads besides the position, ``[*B, *S, C g g + D_what]``: the
        flattened background crop around each ``position [*B, *S, 2]`` from ``image
        [*B, C, H, W]`` (one image per leading index, the crops of any ``*S`` files; zeros
        outside the image; with ``context`` > 0), then the file's ``what [*B, *S, D_what]``
        (with ``what_dim`` > 0: the object's appearance, so that the prior can move a file by
        what it is)."""
        if not self.reads_context:
            raise ValueError("this StepMotion reads no context (context = 0 and what_dim = 0)")
        check_float("position", position)
        parts = []
        if self.context:
            if image is None:
                raise ValueError("this StepMotion reads a background crop: image must be given")
            check_float("image", image)
            size = position.new_full(position.shape, self.context_size)
            parts.append(crop(image, torch.cat((position, size), -1), self.context).flatten(-3))  # [*B, *S, C g g]
        if self.what_dim:
            if what is None:
                raise ValueError("this StepMotion reads the file's what: what must be given")
            _expect_shape("what", what, tuple(position.shape[:-1]) + (self.what_dim,), "[*B, *S, D_what]")
            parts.append(what)
        return torch.cat(parts, -1)

    def _split(self, state: torch.Tensor):
        _expect_shape("state", state, tuple(state.shape[:-2]) + self.state_shape, "[.., 1, C + 3]")
        s = state[..., 0, :]
        return s[..., : self.hidden_dim], s[..., self.hidden_dim: self.hidden_dim + 2], s[..., -1]

    def next_position(self, state: torch.Tensor, *, position: torch.Tensor | None = None,
                      wrap_x: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(log π [.., M], μ [.., M, 2], σ [.., M, 2])`` of the next position of a hidden file:
        μ_j = p + Δ_j from ``position`` p ``[.., 2]`` (default: the position the state last read)."""
        h, last, _ = self._split(state)
        p = last if position is None else position
        out = self.step_head(h).view(*h.shape[:-1], self.components, 5) + self.component_offset
        loc = p.unsqueeze(-2) + out[..., 1:3]
        if wrap_x:
            loc = torch.cat((wrap_coordinate(loc[..., :1]), loc[..., 1:]), -1)
        return out[..., 0].log_softmax(-1), loc, F.softplus(out[..., 3:]) + self.min_std

    def update(self, position: torch.Tensor, visible: torch.Tensor, state: torch.Tensor, *, was_visible: torch.Tensor,
               was_hidden: torch.Tensor, active: torch.Tensor, wrap_x: bool = False, outlier: float = 0.0,
               context: torch.Tensor | None = None) -> torch.Tensor:
        """The state after step t from the file's ``position [.., 2]``, ``visible [..]``, the state
        of t − 1 ``[.., 1, C + 3]``, its flags at t − 1 (as :meth:`BranchMotion.update`) and, with
        a context, :meth:`crop_context` at the position ``[.., C g g]``. A file hidden now adds
        log [(1 − ε) Σ_j π_j N(p_t; μ_j, σ_j) + ε / 4] (``outlier`` ε, fitting only) to the
        state's log density, which starts at the first hidden step (that step is the prior's
        too: the filter draws a file that vanishes from this mixture, not the file prior)."""
        dims = _check_motion_inputs(position, visible=visible, was_visible=was_visible, was_hidden=was_hidden,
                                    active=active)
        _expect_shape("state", state, dims + self.state_shape, "[.., 1, C + 3]")
        if self.reads_context:
            if context is None:
                raise ValueError("this StepMotion reads a background context: pass context=crop_context(image, position)")
            _expect_shape("context", context, dims + (self.context_features,), "[.., C g g + D_what]")
        h, _, logw = self._split(state)
        log_pi, loc, scale = self.next_position(state, wrap_x=wrap_x)
        diff = position.unsqueeze(-2) - loc
        if wrap_x:
            diff = torch.cat((wrap_coordinate(diff[..., :1]), diff[..., 1:]), -1)
        lp = (log_pi + normal_log_prob(diff, torch.zeros_like(diff), scale).sum(-1)).logsumexp(-1)  # [..]
        if outlier > 0:
            lp = torch.logaddexp(lp + math.log1p(-outlier), torch.full_like(lp, math.log(outlier / 4)))
        hidden = ~visible
        logw = torch.where(hidden & was_hidden, logw + lp, torch.where(hidden & was_visible, lp, torch.zeros_like(lp)))
        base = torch.where((was_visible | was_hidden)[..., None], h, torch.zeros_like(h))
        x = [position, visible.unsqueeze(-1).to(position.dtype)]
        if self.context:
            x.append(self.context_encoder(context[..., : self.context_features - self.what_dim]))
        if self.what_dim:
            x.append(context[..., self.context_features - self.what_dim:])
        x = torch.cat(x, -1)
        new_h = self.cell(x.reshape(-1, x.shape[-1]), base.reshape(-1, self.hidden_dim)).view(*base.shape)
        out = torch.cat((new_h, position, logw.unsqueeze(-1)), -1).unsqueeze(-2)
        return out.masked_fill(~active[..., None, None], 0.0)


# --------------------------------------------------------------------------------------------
# IDs, invisibility counter, deletion
# --------------------------------------------------------------------------------------------


def _check_ids(ids: torch.Tensor, name: str = "ids") -> tuple[int, ...]:
    shape = tuple(ids.shape) if isinstance(ids, torch.Tensor) and ids.dim() >= 1 else ()
    _expect_tensor(name, ids, torch.long, shape or (-1,), "[*B, K, N]")
    return shape


def _check_mask(name: str, m: torch.Tensor, dims: tuple[int, ...], layout: str = "[*B, K, N]") -> None:
    _expect_tensor(name, m, torch.bool, dims, layout)


def assign_ids(ids: torch.Tensor, visible: torch.Tensor, next_id: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Give a new ID to every file visible for the first time; carry the others.

    Paper: appendix "Foreground Inference", i_t = new_id() if z^vis = 1 and i_{t-1} = null, else
    i_{t-1}. New files of one particle get consecutive IDs ``next_id, next_id + 1, ...`` in file
    order (a cumsum over N); ``next_id`` only grows, so an ID is never reused within a particle
    (keep ``next_id`` in the belief and resample it with the particle). The ID is deterministic
    given (z^vis, i_{t-1}): log q(i) = 0 and, with a flat p(i), w^ID = 1.

    Args:
        ids: ``[*B, K, N]`` long, 0 = inactive.
        visible: ``[*B, K, N]`` bool.
        next_id: ``[*B, K]`` long, the next ID to hand out (start at 1).

    Returns:
        ``(ids [*B, K, N], next_id [*B, K])``.

    Raises:
        ValueError: on a wrong shape or dtype.

    Example:
        >>> ids = torch.tensor([[0, 3, 0, 0]])
        >>> vis = torch.tensor([[True, True, False, True]])
        >>> new, nxt = assign_ids(ids, vis, torch.tensor([5]))
        >>> new.tolist(), nxt.tolist()
        ([[5, 3, 0, 6]], [7])
    """
    dims = _check_ids(ids)
    _check_mask("visible", visible, dims)
    _expect_tensor("next_id", next_id, torch.long, dims[:-1], "[*B, K]")
    new = (ids == 0) & visible  # [*B, K, N]
    rank = new.long().cumsum(-1) - 1  # [*B, K, N], 0-based order among the new files
    out = torch.where(new, next_id.unsqueeze(-1) + rank, ids)
    return out, next_id + new.sum(-1)


def update_invisible_steps(counter: torch.Tensor, visible: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """Count consecutive invisible steps of active files: +1 if active and invisible, else 0.

    Paper: §4.2.1 "Discovery and Deletion" (the invisibility counter).

    Args:
        counter: ``[*B, K, N]`` long; visible, active: ``[*B, K, N]`` bool (after the step).

    Returns:
        the new counter ``[*B, K, N]`` long.

    Example:
        >>> c = torch.tensor([2, 2, 2])
        >>> update_invisible_steps(c, torch.tensor([False, True, False]), torch.tensor([True, True, False])).tolist()
        [3, 0, 0]
    """
    dims = _check_ids(counter, "counter")
    _check_mask("visible", visible, dims)
    _check_mask("active", active, dims)
    return torch.where(active & ~visible, counter + 1, torch.zeros_like(counter))


def capacity_full(ids: torch.Tensor) -> torch.Tensor:
    """``[*B, K]`` bool: every file of the particle is active (``ids [*B, K, N] > 0``).

    Paper: §4.2.1 "Discovery and Deletion" ("when the file capacity is full").

    >>> capacity_full(torch.tensor([[1, 2], [0, 3]])).tolist()
    [True, False]
    """
    _check_ids(ids)
    return (ids > 0).all(-1)


def free_longest_invisible(
    ids: torch.Tensor, counter: torch.Tensor, capacity_full_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Free (id -> 0) the file invisible the longest in each particle that needs room.

    Paper: §4.2.1 "Discovery and Deletion", the optional rule: when the file capacity is full and
    a new object needs a file, delete the file that has been invisible the longest. A particle is
    touched only where ``capacity_full_mask`` is set and its largest counter is > 0 (a file that
    is visible now is never freed); ties go to the lowest file index.

    Args:
        ids: ``[*B, K, N]`` long; counter: ``[*B, K, N]`` long (:func:`update_invisible_steps`).
        capacity_full_mask: ``[*B, K]`` bool, e.g. ``capacity_full(ids) & needs_new_file``.

    Returns:
        ``(ids [*B, K, N], freed [*B, K, N] bool)``; reset the freed files' state with :func:`reset_files`.

    Example:
        >>> ids, c = torch.tensor([[1, 2, 3], [1, 2, 3]]), torch.tensor([[0, 4, 1], [0, 4, 1]])
        >>> new, freed = free_longest_invisible(ids, c, torch.tensor([True, False]))
        >>> new.tolist(), freed.tolist()
        ([[1, 0, 3], [1, 2, 3]], [[False, True, False], [False, False, False]])
    """
    dims = _check_ids(ids)
    _expect_tensor("counter", counter, torch.long, dims, "[*B, K, N]")
    _check_mask("capacity_full_mask", capacity_full_mask, dims[:-1], "[*B, K]")
    best, arg = counter.max(-1)  # [*B, K] each; first index on ties
    do = capacity_full_mask & (best > 0)  # [*B, K]
    freed = F.one_hot(arg, dims[-1]).bool() & do.unsqueeze(-1)  # [*B, K, N]
    return ids.masked_fill(freed, 0), freed


def delete_invisible(ids: torch.Tensor, visible: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """GSWM-like rule (object permanence off): a file is deleted when it is invisible.

    Paper: §3 "Object Permanence" (previous models delete the file of an invisible object),
    the GSWM baseline of §6. Active invisible files get id 0.

    Args:
        ids: ``[*B, K, N]`` long; visible: ``[*B, K, N]`` bool.

    Returns:
        ``(ids [*B, K, N], deleted [*B, K, N] bool)``; reset the deleted files' state with :func:`reset_files`.

    Example:
        >>> new, deleted = delete_invisible(torch.tensor([4, 5, 0]), torch.tensor([True, False, False]))
        >>> new.tolist(), deleted.tolist()
        ([4, 0, 0], [False, True, False])
    """
    dims = _check_ids(ids)
    _check_mask("visible", visible, dims)
    deleted = (ids > 0) & ~visible
    return ids.masked_fill(deleted, 0), deleted


def reset_files(files: Mapping[str, torch.Tensor], mask: torch.Tensor):
    """Zero every field of the files selected by ``mask`` (freed or deleted files).

    Paper: §3 "Object Files": an inactive file is unbound, its state back to the initial one.

    Args:
        files: a mapping (dict or TensorDict of batch ``[*B, K, N]``) of tensors ``[*B, K, N, ...]``.
        mask: ``[*B, K, N]`` bool.

    Returns:
        the same kind of mapping with the masked files set to 0 (False for bool fields).

    Example:
        >>> out = reset_files({"id": torch.tensor([3, 4]), "what": torch.ones(2, 2)}, torch.tensor([False, True]))
        >>> out["id"].tolist(), out["what"].tolist()
        ([3, 0], [[1.0, 1.0], [0.0, 0.0]])
    """
    dims = tuple(mask.shape)
    if mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool tensor [*B, K, N], got {mask.dtype}")

    def zero(t: torch.Tensor) -> torch.Tensor:
        if tuple(t.shape[: len(dims)]) != dims:
            raise ValueError(f"every field must have leading shape {dims} (mask), got {tuple(t.shape)}")
        return t.masked_fill(mask.view(dims + (1,) * (t.dim() - len(dims))), 0)

    if hasattr(files, "apply"):  # TensorDict
        return files.apply(zero)
    return {k: zero(v) for k, v in files.items()}
