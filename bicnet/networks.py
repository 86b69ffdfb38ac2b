"""Actor and critic networks of BiCNet (Peng et al. 2017) and of the paper's learned baselines.

Every network works on an explicit agent axis:

- ``obs``: (B, N, D) float, one observation per agent;
- ``alive``: (B, N) bool, which agents are alive;
- ``actions``: (B, N, A), actions in the range [``low``, ``high``] given at construction;
- ``q``: (B, N), one Q_i per agent (the paper's Eq. 5: one Bellman equation per agent).

``Actor.forward(obs, alive)`` returns actions already squashed into the action range by one rule,
``action = low + (high - low) * sigmoid(x)`` (clamped to [low, high] against float rounding), so
the result can go straight to ``CombatEnv.step`` or ``GuessingEnv.step``.

Circular entries. ``periodic`` (length A, optional) marks entries whose range is one turn of a
circle, such as the combat action's angle. The sigmoid would put the direction at the two ends
of the range, ±π (for our side, placed west: away from the enemy), where it saturates and its
gradient vanishes. A periodic entry instead spans two turns and wraps,
``low + (high - low) · ((2 sigmoid(x) - 1/2) mod 1)``: 0 still means x = 0, and every direction is
reached with |x| ≤ 1.1. Critics (and GMEZO's recurrence) see it as ``(cos, sin)`` of the angle,
so the two ends of the range, one direction, are one input.

Dead agents. Before any communication between agents, a dead agent's per-agent features (its
encoder output; for GMEZO also the action it passes on; for FC its observation and action) are
set to zero, so nothing a dead agent observes (or, in the critic, is said to do) reaches a
living agent. Only the fact that a slot is dead does: a dead slot still takes one step of the
recurrence over agents, with a zero input. Dead agents' actions are ``low`` (in range, constant,
no gradient) and their Q values are 0; a trainer masks them out of its losses with ``alive``.

Team layout. ``type_ids`` (length N, e.g. Dropships 0, Siege Tanks 1) gives heterogeneous teams
one encoder and one head per type (``nn.ModuleList``) around one shared communication layer,
as the paper suggests ("limiting the parameter sharing only to the same types of the units").
``action_dims`` (length N) says how many leading action entries mean something for each agent
(``combat.actions.ActionSpace.dims``); the entries beyond are set to ``low`` by the actor and
are zeroed in the critic's input. With both ``None`` every agent is of one type and uses all A
entries, and every model but ``fc`` runs any number of agents. A layout given at construction
ties a network to that team size; ``forward(..., type_ids=..., action_dims=...)`` can run it on
another team for one call (e.g. a type-0-only team through a two-type network).

Models (``MODELS``; build them with ``make_actor`` / ``make_critic``):

- ``bicnet``: per-agent encoder, bidirectional GRU/LSTM across the agent axis in the fixed agent
  order (the paper's social convention), per-agent head. The critic encodes (obs_i, action_i).
  All parameters are shared across agents, so the count does not depend on N.
- ``commnet``: Sukhbaatar et al. (2016): K = 2 communication steps,
  ``h_i <- tanh(H_k h_i + C_k c_i)`` with ``c_i`` the mean of the other living agents' ``h_j``.
- ``ind``: independent controllers: a shared per-agent MLP, no communication.
- ``fc``: one MLP over the concatenated team (N·D -> N·A; critic N·(D+A) -> N), for one N only.
- ``gmezo``: the paper's GMEZO comparison: greedy MDP (agents act in order, each seeing the
  previous agent's action through a forward-only recurrence) and episodic zero-order noise on
  the last layer of the critic (``GMEZOCritic.perturb``).
- ``sl_mlp``: the guessing game's supervised baseline (Table 2): a per-agent MLP with one hidden
  layer of 10 units that sees only its own observation; no critic.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import contextmanager

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "MODELS",
    "RNNS",
    "COMM_STEPS",
    "SL_MLP_HIDDEN",
    "Actor",
    "Critic",
    "BiCNetActor",
    "BiCNetCritic",
    "CommNet",
    "CommNetActor",
    "CommNetCritic",
    "IndActor",
    "IndCritic",
    "FCActor",
    "FCCritic",
    "GMEZOActor",
    "GMEZOCritic",
    "SLMLPActor",
    "PerType",
    "NoisyLinear",
    "make_actor",
    "make_critic",
]

MODELS = ("bicnet", "commnet", "ind", "fc", "gmezo", "sl_mlp")
RNNS = ("gru", "lstm")
COMM_STEPS = 2  # CommNet's K
SL_MLP_HIDDEN = 10  # Table 2's "supervised MLP with 10 hidden nodes"

_IntSeq = Sequence[int] | np.ndarray | torch.Tensor | None
_BoolSeq = Sequence[bool] | np.ndarray | None


# ---------------------------------------------------------------------------- building blocks
def mlp(sizes: Sequence[int], *, last_activation: bool, layer_norm: bool = False) -> nn.Sequential:
    """Linear layers of ``sizes`` with ReLU between them (and after the last one if asked); with
    ``layer_norm`` each ReLU is preceded by a LayerNorm of the layer's output."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(n_in, n_out))
        if last_activation or i < len(sizes) - 2:
            layers.extend([nn.LayerNorm(n_out), nn.ReLU()] if layer_norm else [nn.ReLU()])
    return nn.Sequential(*layers)


class PerType(nn.Module):
    """One copy of a per-agent module for each unit type; agent i uses copy ``type_idx[i]``.

    With one type this is just the module. With several, every copy runs on every agent and each
    agent's row is picked from its own type's copy (``gather``), so a copy only ever influences,
    and only gets gradients from, the agents of its type.
    """

    def __init__(self, n_types: int, make: Callable[[], nn.Module]):
        super().__init__()
        self.copies = nn.ModuleList(make() for _ in range(n_types))

    def forward(self, x: torch.Tensor, type_idx: torch.Tensor | None) -> torch.Tensor:
        if len(self.copies) == 1:
            return self.copies[0](x)
        out = torch.stack([m(x) for m in self.copies], dim=-2)  # (B, N, T, F)
        index = type_idx.view(1, -1, 1, 1).expand(out.shape[0], -1, 1, out.shape[-1])
        return out.gather(-2, index).squeeze(-2)


class NoisyLinear(nn.Linear):
    """A linear layer whose weight can carry a fixed perturbation: ``W + noise`` (bias unperturbed)."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__(in_features, out_features)
        self.register_buffer("noise", torch.zeros_like(self.weight), persistent=False)
        self.perturbed = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight = self.weight + self.noise if self.perturbed else self.weight
        return F.linear(x, weight, self.bias)


def _recurrent(rnn: str, n_in: int, hidden: int, *, bidirectional: bool) -> nn.Module:
    cls = nn.GRU if rnn == "gru" else nn.LSTM
    return cls(n_in, hidden, batch_first=True, bidirectional=bidirectional)


def _masked(x: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Zero the rows (B, N, F) of dead agents (``where``, not a product, so NaN/inf cannot leak)."""
    return torch.where(alive[..., None], x, torch.zeros((), dtype=x.dtype, device=x.device))


# ---------------------------------------------------------------------------- argument checks
def _action_range(action_low, action_high) -> tuple[torch.Tensor, torch.Tensor]:
    low = np.atleast_1d(np.asarray(action_low, np.float32))
    high = np.atleast_1d(np.asarray(action_high, np.float32))
    if low.ndim != 1 or low.shape != high.shape:
        raise ValueError(f"action_low and action_high must be 1-d of one length A, got shapes {low.shape} "
                         f"and {high.shape}")
    if not (np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
        raise ValueError(f"need finite action_low < action_high in every entry, got {low} and {high}")
    return torch.from_numpy(low.copy()), torch.from_numpy(high.copy())


def _int_list(values, name: str) -> list[int]:
    arr = np.asarray(values.tolist() if isinstance(values, torch.Tensor) else values)
    if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must be a non-empty 1-d sequence of ints (one per agent), got {values!r}")
    return [int(v) for v in arr]


def _check_type_ids(type_ids, n_types: int | None) -> list[int]:
    ids = _int_list(type_ids, "type_ids")
    if min(ids) < 0 or (n_types is not None and max(ids) >= n_types):
        known = f"0..{n_types - 1}" if n_types is not None else "non-negative"
        raise ValueError(f"type_ids must be {known} (this network has {n_types} types), got {ids}")
    return ids


def _check_periodic(periodic, action_dim: int) -> list[bool]:
    """``periodic`` as A bools (all False for None), or ValueError naming the problem."""
    if periodic is None:
        return [False] * action_dim
    flags = np.asarray(periodic)
    if flags.dtype != np.bool_ or flags.shape != (action_dim,):
        raise ValueError(f"periodic must be {action_dim} bools (one per action entry), got {periodic!r}")
    return [bool(f) for f in flags]


def _check_action_dims(action_dims, action_dim: int) -> list[int]:
    dims = _int_list(action_dims, "action_dims")
    if min(dims) < 1 or max(dims) > action_dim:
        raise ValueError(f"action_dims must be in 1..{action_dim} (the action size), got {dims}")
    return dims


def _check_common(obs_dim: int, n_agents: int, hidden: int, rnn: str) -> None:
    if int(obs_dim) < 1 or int(n_agents) < 1 or int(hidden) < 1:
        raise ValueError(f"obs_dim, n_agents and hidden must be at least 1, got {obs_dim}, {n_agents}, {hidden}")
    if rnn not in RNNS:
        raise ValueError(f"unknown rnn {rnn!r}; known: {', '.join(RNNS)}")


# ---------------------------------------------------------------------------- shared base
class _TeamNet(nn.Module):
    """What actors and critics share: the action range, the team layout and input checks."""

    model = ""  # the name in MODELS

    def __init__(self, obs_dim: int, action_low, action_high, *, n_agents: int, hidden: int = 64,
                 rnn: str = "gru", type_ids: _IntSeq = None, action_dims: _IntSeq = None, periodic: _BoolSeq = None):
        super().__init__()
        _check_common(obs_dim, n_agents, hidden, rnn)
        low, high = _action_range(action_low, action_high)
        self.obs_dim, self.action_dim = int(obs_dim), int(low.numel())
        self.n_agents, self.hidden, self.rnn = int(n_agents), int(hidden), rnn
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        circle = _check_periodic(periodic, self.action_dim)
        self.periodic = tuple(circle) if any(circle) else None
        self.register_buffer("periodic_mask", torch.tensor(circle) if self.periodic else None, persistent=False)
        # what critics and GMEZO's recurrence see of an action: A entries, one more (the sine) per circular one
        self.action_features = self.action_dim + sum(circle)

        ids = None if type_ids is None else _check_type_ids(type_ids, None)
        dims = None if action_dims is None else _check_action_dims(action_dims, self.action_dim)
        for name, layout in (("type_ids", ids), ("action_dims", dims)):
            if layout is not None and len(layout) != self.n_agents:
                raise ValueError(f"{name} has {len(layout)} entries but n_agents is {self.n_agents}")
        self.n_types = 1 if ids is None else max(ids) + 1
        self.type_ids = None if ids is None else tuple(ids)
        self.action_dims = None if dims is None else tuple(dims)
        # The layout as tensors (not in the state_dict: a trained network loads into another team).
        self.register_buffer("type_idx", None if ids is None else torch.tensor(ids), persistent=False)
        self.register_buffer("meaningful", None if dims is None else self._meaningful(dims, "cpu"),
                             persistent=False)

    def _meaningful(self, dims: list[int], device) -> torch.Tensor:
        """(N, A) bool: entry k of agent i means something (k < action_dims[i])."""
        return torch.arange(self.action_dim, device=device)[None, :] < torch.tensor(dims, device=device)[:, None]

    def _layout(self, n: int, device, type_ids: _IntSeq, action_dims: _IntSeq):
        """``(type_idx (N,) long or None, meaningful (N, A) bool or None)`` for a team of ``n``."""
        if type_ids is not None:
            ids = _check_type_ids(type_ids, self.n_types)
            type_idx = torch.tensor(ids, device=device) if self.n_types > 1 else None
        else:
            ids, type_idx = self.type_ids, self.type_idx
        if action_dims is not None:
            dims = _check_action_dims(action_dims, self.action_dim)
            meaningful = self._meaningful(dims, device)
        else:
            dims, meaningful = self.action_dims, self.meaningful
        for name, layout in (("type_ids", ids), ("action_dims", dims)):
            if layout is not None and len(layout) != n:
                raise ValueError(f"this {self.model} network's {name} describe a team of {len(layout)} agents, "
                                 f"got {n}; pass {name}= to forward for another team")
        return type_idx, meaningful

    def _check_inputs(self, obs: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
        if obs.dim() != 3 or obs.shape[-1] != self.obs_dim:
            raise ValueError(f"obs must be (batch, agents, {self.obs_dim}), got {tuple(obs.shape)}")
        if tuple(alive.shape) != tuple(obs.shape[:2]):
            raise ValueError(f"alive must be (batch, agents) = {tuple(obs.shape[:2])}, got {tuple(alive.shape)}")
        return alive.to(device=obs.device, dtype=torch.bool)

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions in [low, high] mapped to [-1, 1]."""
        return 2.0 * (actions - self.low) / (self.high - self.low) - 1.0

    def features(self, actions: torch.Tensor, meaningful: torch.Tensor | None = None) -> torch.Tensor:
        """What critics and GMEZO's recurrence see of actions (..., A): ``normalize``d, circular entries
        as their angle's cosine in place and its sine appended (..., action_features); entries that
        mean nothing (``meaningful`` False) are zeros."""
        a = self.normalize(actions)
        mask = meaningful
        if self.periodic is not None:
            turn = torch.pi * a[..., self.periodic_mask]
            a = torch.cat([torch.where(self.periodic_mask, torch.cos(torch.pi * a), a), torch.sin(turn)], -1)
            if mask is not None:
                mask = torch.cat([mask, mask[..., self.periodic_mask]], -1)
        return a if mask is None else torch.where(mask, a, torch.zeros((), dtype=a.dtype, device=a.device))


class Actor(_TeamNet):
    """Deterministic multiagent policy: ``forward(obs (B,N,D), alive (B,N)) -> actions (B,N,A)``.

    Subclasses implement ``pre_squash`` (unbounded (B, N, A)); the base squashes with
    ``low + (high - low) * sigmoid(x)`` and sets dead agents and meaningless entries to ``low``.
    """

    def forward(self, obs: torch.Tensor, alive: torch.Tensor, *, type_ids: _IntSeq = None,
                action_dims: _IntSeq = None) -> torch.Tensor:
        alive = self._check_inputs(obs, alive)
        type_idx, meaningful = self._layout(obs.shape[1], obs.device, type_ids, action_dims)
        return self.finish(self.pre_squash(obs, alive, type_idx), alive, meaningful)

    def pre_squash(self, obs: torch.Tensor, alive: torch.Tensor, type_idx: torch.Tensor | None) -> torch.Tensor:
        raise NotImplementedError

    def squash(self, x: torch.Tensor) -> torch.Tensor:
        unit = torch.sigmoid(x)
        if self.periodic is not None:  # two turns, wrapped: no direction sits at a saturated end
            unit = torch.where(self.periodic_mask, torch.remainder(2.0 * unit - 0.5, 1.0), unit)
        return torch.clamp(self.low + (self.high - self.low) * unit, self.low, self.high)

    def finish(self, x: torch.Tensor, alive: torch.Tensor, meaningful: torch.Tensor | None) -> torch.Tensor:
        """Squashed actions, ``low`` for dead agents and for entries beyond an agent's action_dims."""
        keep = alive[..., None] if meaningful is None else alive[..., None] & meaningful
        return torch.where(keep, self.squash(x), self.low)


class Critic(_TeamNet):
    """Multiagent Q network: ``forward(obs (B,N,D), actions (B,N,A), alive (B,N)) -> q (B,N)``.

    Subclasses implement ``q_values`` on the per-agent input ``concat(obs_i, features(a_i))``
    (meaningless entries zeroed); the base zeroes dead agents' Q. ``layer_norm`` puts a LayerNorm
    before every hidden ReLU of the critic's MLPs (not in the paper; Ball et al. 2023 show it bounds
    how far Q can extrapolate past the data, the over-estimate an actor climbs into).
    """

    def __init__(self, obs_dim, action_low, action_high, *, layer_norm: bool = False, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        self.layer_norm = bool(layer_norm)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, alive: torch.Tensor, *, type_ids: _IntSeq = None,
                action_dims: _IntSeq = None) -> torch.Tensor:
        alive = self._check_inputs(obs, alive)
        if tuple(actions.shape) != (*obs.shape[:2], self.action_dim):
            raise ValueError(f"actions must be (batch, agents, {self.action_dim}) = "
                             f"{(*obs.shape[:2], self.action_dim)}, got {tuple(actions.shape)}")
        type_idx, meaningful = self._layout(obs.shape[1], obs.device, type_ids, action_dims)
        q = self.q_values(torch.cat([obs, self.features(actions, meaningful)], -1), alive, type_idx)
        return torch.where(alive, q, torch.zeros((), dtype=q.dtype, device=q.device))

    def pair_encoder(self) -> PerType:
        """The per-agent (per-type) encoder of ``concat(obs_i, features(a_i))`` that BiCNet's, CommNet's,
        IND's and GMEZO's critics start with: two ReLU layers of ``hidden`` units."""
        h = self.hidden
        return PerType(self.n_types, lambda: mlp([self.obs_dim + self.action_features, h, h], last_activation=True,
                                                 layer_norm=self.layer_norm))

    def q_values(self, x: torch.Tensor, alive: torch.Tensor, type_idx: torch.Tensor | None) -> torch.Tensor:
        raise NotImplementedError


# ---------------------------------------------------------------------------- BiCNet
class BiCNetActor(Actor):
    """encoder (per type) -> bidirectional RNN across agents (shared) -> head (per type) -> squash."""

    model = "bicnet"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        h, a = self.hidden, self.action_dim
        self.encoder = PerType(self.n_types, lambda: mlp([self.obs_dim, h, h], last_activation=True))
        self.comm = _recurrent(self.rnn, h, h, bidirectional=True)
        self.head = PerType(self.n_types, lambda: mlp([2 * h, h, a], last_activation=False))

    def messages(self, obs: torch.Tensor, alive: torch.Tensor, type_idx: torch.Tensor | None = None) -> torch.Tensor:
        """The recurrent layer's states (B, N, 2h): ``[..., :h]`` at agent i is the forward message
        that agents 0..i pass on to agent i + 1, ``[..., h:]`` the backward one from agents i..N-1."""
        e = _masked(self.encoder(obs, type_idx), alive)  # dead agents send zeros
        return self.comm(e)[0]

    def pre_squash(self, obs, alive, type_idx):
        return self.head(self.messages(obs, alive, type_idx), type_idx)


class BiCNetCritic(Critic):
    """encoder of (obs_i, a_i) (per type) -> bidirectional RNN across agents -> MLP head (per type) -> Q_i.

    The head is an MLP, not one linear layer: with a linear head Q_i would be a *sum* of a function
    of agents 0..i (the forward state) and one of agents i..N-1 (the backward state), which cannot
    express a Q that couples both halves, such as the guessing game's -|a_i - Σ_j x_j| for a middle
    agent (docs/guessing.md). The paper's guessing-game net is likewise "Bi-RNN ... followed by a MLP".
    """

    model = "bicnet"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        h = self.hidden
        self.encoder = self.pair_encoder()
        self.comm = _recurrent(self.rnn, h, h, bidirectional=True)
        self.head = PerType(self.n_types, lambda: mlp([2 * h, h, 1], last_activation=False, layer_norm=self.layer_norm))

    def q_values(self, x, alive, type_idx):
        z, _ = self.comm(_masked(self.encoder(x, type_idx), alive))
        return self.head(z, type_idx).squeeze(-1)


# ---------------------------------------------------------------------------- CommNet
class CommNet(nn.Module):
    """K steps of ``h_i <- tanh(H_k h_i + C_k c_i)``, ``c_i`` = mean of the other living agents' h_j."""

    def __init__(self, hidden: int, steps: int = COMM_STEPS):
        super().__init__()
        self.H = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(steps))
        self.C = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(steps))

    def forward(self, h: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
        m = alive.to(h.dtype)[..., None]  # (B, N, 1)
        h = _masked(h, alive)
        others = (m.sum(1, keepdim=True) - m).clamp(min=1.0)  # living agents other than i (at least 1)
        for H, C in zip(self.H, self.C, strict=True):
            c = (h.sum(1, keepdim=True) - h) / others  # h of dead agents is 0, so this sums the living others
            h = _masked(torch.tanh(H(h) + C(c)), alive)
        return h


class CommNetActor(Actor):
    model = "commnet"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        h, a = self.hidden, self.action_dim
        self.encoder = PerType(self.n_types, lambda: mlp([self.obs_dim, h, h], last_activation=True))
        self.comm = CommNet(h)
        self.head = PerType(self.n_types, lambda: mlp([h, h, a], last_activation=False))

    def pre_squash(self, obs, alive, type_idx):
        return self.head(self.comm(self.encoder(obs, type_idx), alive), type_idx)


class CommNetCritic(Critic):
    model = "commnet"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        h = self.hidden
        self.encoder = self.pair_encoder()
        self.comm = CommNet(h)
        self.head = PerType(self.n_types, lambda: nn.Linear(h, 1))

    def q_values(self, x, alive, type_idx):
        return self.head(self.comm(self.encoder(x, type_idx), alive), type_idx).squeeze(-1)


# ---------------------------------------------------------------------------- IND
class IndActor(Actor):
    """Independent controllers: one per-agent MLP (per type), no communication."""

    model = "ind"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        h, a = self.hidden, self.action_dim
        self.encoder = PerType(self.n_types, lambda: mlp([self.obs_dim, h, h], last_activation=True))
        self.head = PerType(self.n_types, lambda: mlp([h, h, a], last_activation=False))

    def pre_squash(self, obs, alive, type_idx):
        return self.head(self.encoder(obs, type_idx), type_idx)


class IndCritic(Critic):
    model = "ind"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        h = self.hidden
        self.encoder = self.pair_encoder()
        self.head = PerType(self.n_types, lambda: nn.Linear(h, 1))

    def q_values(self, x, alive, type_idx):
        return self.head(self.encoder(x, type_idx), type_idx).squeeze(-1)


# ---------------------------------------------------------------------------- FC
class _FixedTeam:
    """FC's check: the network only takes the team size it was built for."""

    def _check_team(self, n: int) -> None:
        if n != self.n_agents:
            raise ValueError(f"the fc network is built for exactly {self.n_agents} agents, got {n}; "
                             "build (and train) another one for this team size")


class FCActor(_FixedTeam, Actor):
    """One MLP over the concatenated team: N·D -> N·A (dead agents' observations zeroed first).

    ``type_ids`` are accepted but unused: each agent has its own input and output slots already.
    """

    model = "fc"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        n, h = self.n_agents, self.hidden
        self.net = mlp([n * self.obs_dim, h, h, n * self.action_dim], last_activation=False)

    def pre_squash(self, obs, alive, type_idx):
        b, n, _ = obs.shape
        self._check_team(n)
        return self.net(_masked(obs, alive).reshape(b, -1)).view(b, n, self.action_dim)


class FCCritic(_FixedTeam, Critic):
    """One MLP over the concatenated team: N·(D+A) -> N Q values."""

    model = "fc"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        n, h = self.n_agents, self.hidden
        self.net = mlp([n * (self.obs_dim + self.action_features), h, h, n], last_activation=False,
                       layer_norm=self.layer_norm)

    def q_values(self, x, alive, type_idx):
        b, n, _ = x.shape
        self._check_team(n)
        return self.net(_masked(x, alive).reshape(b, -1))


# ---------------------------------------------------------------------------- GMEZO
class GMEZOActor(Actor):
    """Greedy MDP: agents decide in the fixed order 0..N-1, agent i after seeing agent i-1's action.

    ``h_i = cell(concat(encoder(obs_i), features(a_{i-1})), h_{i-1})``, ``a_i = squash(head(h_i))``,
    with ``a_{-1} = 0`` and a dead agent passing on a zero action. The recurrence is forward only,
    so agent i's action depends on agents 0..i and never on later ones. A Python loop over agents.
    """

    model = "gmezo"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        h, a = self.hidden, self.action_dim
        self.encoder = PerType(self.n_types, lambda: mlp([self.obs_dim, h, h], last_activation=True))
        self.cell = (nn.GRUCell if self.rnn == "gru" else nn.LSTMCell)(h + self.action_features, h)
        self.head = PerType(self.n_types, lambda: mlp([h, h, a], last_activation=False))

    def forward(self, obs, alive, *, type_ids=None, action_dims=None):
        alive = self._check_inputs(obs, alive)
        b, n, _ = obs.shape
        type_idx, meaningful = self._layout(n, obs.device, type_ids, action_dims)
        e = _masked(self.encoder(obs, type_idx), alive)
        state = obs.new_zeros(b, self.hidden)
        cell_state = obs.new_zeros(b, self.hidden)  # LSTM only
        prev = obs.new_zeros(b, self.action_features)
        actions = []
        for i in range(n):
            x = torch.cat([e[:, i], prev], -1)
            if self.rnn == "gru":
                state = self.cell(x, state)
            else:
                state, cell_state = self.cell(x, (state, cell_state))
            t_i = None if type_idx is None else type_idx[i : i + 1]
            m_i = None if meaningful is None else meaningful[i : i + 1]
            a_i = self.finish(self.head(state[:, None], t_i), alive[:, i : i + 1], m_i)  # (B, 1, A)
            actions.append(a_i)
            keep = alive[:, i : i + 1, None] if m_i is None else alive[:, i : i + 1, None] & m_i
            prev = self.features(a_i, keep.expand(-1, -1, self.action_dim))[:, 0]
        return torch.cat(actions, 1)


class GMEZOCritic(Critic):
    """Like BiCNet's critic with a forward-only RNN, and episodic noise on its last layer's weights.

    Zero-order exploration (Usunier et al. 2016) as a trainer uses it: at the start of every
    episode (for a batch of parallel combats: of every new round of episodes) call
    ``directions = critic.perturb(scale, generator)``; the noise stays on every forward until the
    next ``perturb`` or ``clear_perturbation``. Use the perturbed critic for the actor's
    objective (the actor climbs one consistent perturbed Q for the whole episode, exploring in
    parameter space instead of with action noise), and clear it for the critic's own TD
    regression and its targets. At the episode's end the zero-order step on the last layer is
    ``w += lr * (episode_return - baseline) * u`` for ``w, u in zip(critic.last_layer_weights(),
    directions)``. ``directions`` is one unit vector over all last-layer weights together.
    """

    model = "gmezo"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        h = self.hidden
        self.encoder = self.pair_encoder()
        self.comm = _recurrent(self.rnn, h, h, bidirectional=False)
        # an MLP head like BiCNet's critic; only its last layer carries the zero-order noise
        norm = [nn.LayerNorm(h)] if self.layer_norm else []
        self.head = PerType(self.n_types, lambda: nn.Sequential(nn.Linear(h, h), *norm, nn.ReLU(), NoisyLinear(h, 1)))

    def q_values(self, x, alive, type_idx):
        z, _ = self.comm(_masked(self.encoder(x, type_idx), alive))
        return self.head(z, type_idx).squeeze(-1)

    def last_layer_weights(self) -> list[nn.Parameter]:
        """The weights that ``perturb`` perturbs: the last layer of each type's head."""
        return [layer.weight for layer in self.noisy_layers()]

    def noisy_layers(self) -> list[NoisyLinear]:
        """The noisy last layer of each type's head."""
        return [copy[-1] for copy in self.head.copies]

    @torch.no_grad()
    def perturb(self, scale: float, generator: torch.Generator | None = None) -> list[torch.Tensor]:
        """Draw a new noise direction u (uniform on the unit sphere of the last-layer weights) and
        perturb those weights by ``scale * u`` until the next call; returns u, per last layer."""
        layers = self.noisy_layers()
        device = generator.device if generator is not None else layers[0].weight.device
        draws = [torch.randn(tuple(layer.weight.shape), generator=generator, device=device) for layer in layers]
        norm = torch.sqrt(sum((d**2).sum() for d in draws))
        directions = [(d / norm).to(layer.weight) for d, layer in zip(draws, layers, strict=True)]
        for layer, u in zip(layers, directions, strict=True):
            layer.noise.copy_(float(scale) * u)
            layer.perturbed = True
        return directions

    @torch.no_grad()
    def clear_perturbation(self) -> None:
        """Remove the noise: the critic computes exactly what it did before ``perturb``."""
        for layer in self.noisy_layers():
            layer.noise.zero_()
            layer.perturbed = False

    @contextmanager
    def perturbation(self, on: bool):
        """Within the block the drawn noise counts (``on``) or not: ``Learner.update`` runs the TD
        regression clean and the actor's objective perturbed. Nothing changes if none is drawn."""
        layers = self.noisy_layers()
        drawn = [layer.perturbed for layer in layers]
        for layer, has_noise in zip(layers, drawn, strict=True):
            layer.perturbed = on and has_noise
        try:
            yield
        finally:
            for layer, has_noise in zip(layers, drawn, strict=True):
                layer.perturbed = has_noise


# ---------------------------------------------------------------------------- SL-MLP
class SLMLPActor(Actor):
    """Table 2's supervised baseline: own observation -> 10 ReLU units -> action (``hidden`` is unused)."""

    model = "sl_mlp"

    def __init__(self, obs_dim, action_low, action_high, **kw):
        super().__init__(obs_dim, action_low, action_high, **kw)
        self.net = PerType(self.n_types, lambda: mlp([self.obs_dim, SL_MLP_HIDDEN, self.action_dim],
                                                     last_activation=False))

    def pre_squash(self, obs, alive, type_idx):
        return self.net(obs, type_idx)


# ---------------------------------------------------------------------------- factories
_ACTORS = {"bicnet": BiCNetActor, "commnet": CommNetActor, "ind": IndActor, "fc": FCActor,
           "gmezo": GMEZOActor, "sl_mlp": SLMLPActor}
_CRITICS = {"bicnet": BiCNetCritic, "commnet": CommNetCritic, "ind": IndCritic, "fc": FCCritic,
            "gmezo": GMEZOCritic}


def _check_model(model: str) -> None:
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; known models: {', '.join(MODELS)}")


def make_actor(model: str, obs_dim: int, action_low, action_high, *, n_agents: int, hidden: int = 64,
               rnn: str = "gru", type_ids: _IntSeq = None, action_dims: _IntSeq = None,
               periodic: _BoolSeq = None) -> Actor:
    """The actor of ``model`` (one of ``MODELS``) for observations of ``obs_dim`` and actions in
    [``action_low``, ``action_high``] (length-A arrays). ``n_agents`` fixes the team size only for
    ``fc`` and for a given ``type_ids``/``action_dims`` layout; ``rnn`` ("gru"/"lstm") is used by
    ``bicnet`` and ``gmezo``; ``hidden`` is unused by ``sl_mlp`` (10 units); ``periodic`` marks the
    circular entries (the module docstring)."""
    _check_model(model)
    return _ACTORS[model](obs_dim, action_low, action_high, n_agents=n_agents, hidden=hidden, rnn=rnn,
                          type_ids=type_ids, action_dims=action_dims, periodic=periodic)


def make_critic(model: str, obs_dim: int, action_low, action_high, *, n_agents: int, hidden: int = 64,
                rnn: str = "gru", type_ids: _IntSeq = None, action_dims: _IntSeq = None,
                periodic: _BoolSeq = None, layer_norm: bool = False) -> Critic:
    """The critic of ``model`` (same arguments as ``make_actor``; ``layer_norm``: ``Critic``); ``sl_mlp``
    has none."""
    _check_model(model)
    if model == "sl_mlp":
        raise ValueError("sl_mlp is the guessing game's supervised baseline (regression on the targets): "
                         "it has no critic")
    return _CRITICS[model](obs_dim, action_low, action_high, n_agents=n_agents, hidden=hidden, rnn=rnn,
                           type_ids=type_ids, action_dims=action_dims, periodic=periodic, layer_norm=layer_norm)
