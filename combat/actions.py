"""The learned agents' continuous actions, as in the paper, turned into engine commands.

Every agent acts with a vector whose first three entries are the paper's:

  0. ``act`` in [0, 1]: the probability of attacking (a Dropship: of loading a unit);
  1. ``angle`` in [-1, 1]: the direction of the aimed point, times pi radians (0 = east, +y = south);
  2. ``distance`` in [0, 1]: how far away the aimed point is, times ``aim_radius`` px.

and types with a mode have a fourth:

  3. ``mode`` in [0, 1]: a Siege Tank wants siege mode when it is above 0.5; a Dropship unloads its
     cargo when it is above 0.5 (and it is not loading).

An attacking agent attacks the enemy nearest to the aimed point; otherwise it moves toward the
point. Whether it attacks is drawn from ``act`` while training (``stochastic=True``), and is
``act > 0.5`` when greedy. A Dropship that loads picks up the own loadable unit nearest to the
aimed point. Entries beyond a type's own are ignored but must still be in range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from combat import kernels, rng
from combat.engine import ATTACK, HOLD, LOAD, MOVE, SIEGE, UNLOAD, UNSIEGE, Combat, Commands

ACTION_NAMES = ("act", "angle", "distance", "mode")
DECISION_NAMES = ("act", "mode")  # read as yes/no: above 0.5 or not
ACTION_LOW = np.array([0.0, -1.0, 0.0, 0.0], np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 1.0, 1.0], np.float32)
_INF = np.float32(np.inf)


class ActionError(ValueError):
    """A malformed action array; the combat is left untouched."""


@dataclass(frozen=True)
class ActionSpace:
    """The per-agent action layout of one team: ``dims[i]`` entries of the vector mean something."""

    dims: tuple[int, ...]

    @property
    def size(self) -> int:
        return max(self.dims)

    @property
    def low(self) -> np.ndarray:
        return ACTION_LOW[: self.size]

    @property
    def high(self) -> np.ndarray:
        return ACTION_HIGH[: self.size]

    @property
    def decisions(self) -> np.ndarray:
        """(A,) bool: the entries the engine reads as a yes/no at 0.5 (``act``, ``mode``)."""
        return np.array([name in DECISION_NAMES for name in ACTION_NAMES[: self.size]])

    def snapped(self, stochastic: bool = False) -> np.ndarray:
        """(A,) bool: the decision entries whose yes/no the engine reads at 0.5; with ``stochastic``
        (the attack drawn from ``act``) all but ``act``."""
        snap = self.decisions.copy()
        snap[0] &= not stochastic
        return snap

    def as_executed(self, actions: np.ndarray, *, stochastic: bool = False) -> np.ndarray:
        """``actions`` with each ``snapped`` entry replaced by the 0 or 1 that the engine executes for it."""
        return np.where(self.snapped(stochastic), (actions > 0.5).astype(actions.dtype), actions)

    @property
    def periodic(self) -> np.ndarray:
        """(A,) bool: the entries that are a direction (``angle``), whose two ends are one direction."""
        return np.array([name == "angle" for name in ACTION_NAMES[: self.size]])


def action_space(combat: Combat, team: int = 0) -> ActionSpace:
    t = combat.table
    units = np.flatnonzero(t.team == team)
    dims = tuple(4 if (t.can_siege[u] or t.capacity[u] > 0) else 3 for u in units)
    return ActionSpace(dims)


def check_actions(actions, shape: tuple[int, ...], low, high, names, dtype=np.float32, tol: float = 1e-5):
    """``actions`` as an array of ``shape`` clipped into [low, high], or an ActionError that names the
    problem: not numeric, the wrong shape, a NaN or inf, or an entry outside its range (``names[k]``
    names the last axis' entry k, ``low``/``high`` broadcast over that axis)."""
    try:
        arr = np.asarray(actions, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise ActionError(f"actions must be a numeric array: {err}") from None
    if arr.shape != shape:
        raise ActionError(f"actions must have shape (batch, agents, action) = {shape}, got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ActionError(f"actions{list(where)} is {arr[where]}: actions must be finite (no NaN or inf)")
    low, high = np.broadcast_to(low, shape[-1:]), np.broadcast_to(high, shape[-1:])
    out = (arr < low - tol) | (arr > high + tol)
    if out.any():
        where = tuple(int(i) for i in np.argwhere(out)[0])
        k = where[-1]
        raise ActionError(f"actions{list(where)} = {arr[where]:.6g} is outside [{low[k]:g}, {high[k]:g}] "
                          f"({names[k]})")
    return np.clip(arr, low, high)


def validate(actions, batch: int, space: ActionSpace) -> np.ndarray:
    """The actions as float32 (B, N, A), or an ActionError that names what is wrong."""
    return check_actions(actions, (batch, len(space.dims), space.size), space.low, space.high, ACTION_NAMES)


def to_commands(combat: Combat, actions: np.ndarray, *, team: int = 0, aim_radius: float = 320.0,
                stochastic: bool = False) -> Commands:
    """Commands for ``team`` from validated actions (B, N, A)."""
    t = combat.table
    units = np.flatnonzero(t.team == team)
    b_count, n = actions.shape[:2]
    pos = combat.pos[:, units]
    angle = actions[..., 1] * np.pi
    aim = pos + np.stack([np.cos(angle), np.sin(angle)], -1) * (actions[..., 2:3] * aim_radius)
    size = np.array([combat.scenario.width, combat.scenario.height], np.float32)
    aim = np.clip(aim, 0, size).astype(np.float32)
    if stochastic:
        draw = rng.uniform(combat.seed[:, None], combat.frame[:, None], units[None, :], 11)
        act = draw < actions[..., 0]
    else:
        act = actions[..., 0] > 0.5
    mode_wish = actions[..., 3] > 0.5 if actions.shape[2] > 3 else np.zeros((b_count, n), bool)

    # The unit (enemy to attack, or own cargo to load) nearest to each aimed point.
    attackable = combat.attackable()
    enemy = kernels.nearest_to_points(aim, combat.pos, t.half, attackable, units)
    can_attack = enemy >= 0
    transport = t.capacity[units] > 0
    can_load = np.zeros((b_count, n), bool)
    cargo = np.full((b_count, n), -1, np.int64)
    if transport.any():
        loadable = combat.on_map & ~combat.sieged & (t.cargo_size > 0) & (t.team == team)
        candidates = np.zeros(attackable.shape, bool)
        candidates[:, units[transport]] = loadable[:, None, :]
        cargo = kernels.nearest_to_points(aim, combat.pos, t.half, candidates, units)
        can_load = cargo >= 0

    order = np.full((b_count, n), MOVE, np.int8)
    target = np.full((b_count, n), -1, np.int16)
    attack = act & can_attack
    order[attack] = ATTACK
    target[attack] = enemy[attack]
    load = transport & act & can_load
    order[load] = LOAD
    target[load] = cargo[load]
    order[transport & ~load & mode_wish] = UNLOAD
    siegeable = t.can_siege[units]
    sieged = combat.sieged[:, units]
    order[(siegeable & mode_wish & ~sieged)] = SIEGE
    order[(siegeable & ~mode_wish & sieged)] = UNSIEGE
    order[sieged & mode_wish & (order == MOVE)] = HOLD  # a sieged tank cannot move: it holds

    cmd = Commands.noop(b_count, combat.n_units)
    cmd.order[:, units] = order
    cmd.target[:, units] = target
    cmd.point[:, units] = aim
    return cmd
