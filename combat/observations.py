"""Per-agent observations of fixed size, whatever the team sizes, and the paper's two rewards.

An agent's observation is the concatenation of

- its own features (``OWN``),
- the ``k_allies`` nearest living allies and the ``k_enemies`` nearest living enemies, each slot
  ``present`` (0 where there are fewer units than slots) with relative position, distance and
  the unit's state (``OTHER``),
- a summary shared by the whole team (``GLOBAL``),

so one network serves a team of 3 or of 30. Distances are divided by ``SCALE`` px, health by the
unit's maximum, cooldowns by ``COOLDOWN_SCALE`` frames. Dead agents observe zeros.
"""

from __future__ import annotations

import numpy as np

from combat.engine import Combat
from combat.units import TYPE_NAMES

SCALE = 320.0  # px
COOLDOWN_SCALE = 30.0  # frames
OWN = ("alive", "hp", "shield", "cooldown", "x", "y", "sieged", "riding", "busy", "range", "speed")
OTHER = ("present", "dx", "dy", "distance", "hp", "shield", "cooldown", "sieged", "riding")
GLOBAL = ("allies_alive", "enemies_alive", "ally_health", "enemy_health", "time")


def feature_names(k_allies: int, k_enemies: int) -> list[str]:
    types = [f"type_{n}" for n in TYPE_NAMES]
    names = [f"own_{f}" for f in OWN + tuple(types)]
    for side, k in (("ally", k_allies), ("enemy", k_enemies)):
        names += [f"{side}{j}_{f}" for j in range(k) for f in OTHER + tuple(types)]
    return names + [f"global_{f}" for f in GLOBAL]


def health(combat: Combat) -> np.ndarray:
    """(B, U) hit points plus shields as a fraction of the unit's maximum."""
    t = combat.table
    return (combat.hp + combat.shield) / (t.hp + t.shield)


def _unit_features(combat: Combat) -> np.ndarray:
    """(B, U, F) state of every unit, shared by the own and the neighbour blocks."""
    t = combat.table
    types = np.eye(len(TYPE_NAMES), dtype=np.float32)[combat.type_index()]
    hp = combat.hp / t.hp
    shield = np.where(t.shield > 0, combat.shield / np.maximum(t.shield, 1), 0)
    cooldown = combat.cooldown / COOLDOWN_SCALE
    base = np.stack([hp, shield, cooldown, combat.sieged, combat.carrier >= 0], -1).astype(np.float32)
    return np.concatenate([base, types], -1)


def observe(combat: Combat, team: int, k_allies: int, k_enemies: int, time_fraction: np.ndarray) -> np.ndarray:
    """(B, N, D) observations of ``team``'s agents."""
    t = combat.table
    units = np.flatnonzero(t.team == team)
    others = np.flatnonzero(t.team != team)
    feats = _unit_features(combat)
    mode = combat.mode
    size = np.array([combat.scenario.width, combat.scenario.height], np.float32)
    alive = combat.alive[:, units]
    max_range = t.max_range[mode[:, units], units[None, :]].max(-1) if len(units) else 0
    own = np.concatenate([
        alive[..., None].astype(np.float32),
        feats[:, units, :3],
        combat.pos[:, units] / size,
        feats[:, units, 3:5],
        (combat.busy[:, units] > 0)[..., None],
        (max_range / SCALE)[..., None],
        (t.speed[mode[:, units], units] / 8.0)[..., None],
        feats[:, units, 5:],
    ], -1).astype(np.float32)
    blocks = [own]
    for group, k, exclude_self in ((units, k_allies, True), (others, k_enemies, False)):
        blocks.append(_neighbours(combat, feats, units, group, k, exclude_self))
    h = health(combat)
    n_ours, n_them = max(len(units), 1), max(len(others), 1)
    summary = np.stack([
        combat.alive[:, units].sum(1) / n_ours, combat.alive[:, others].sum(1) / n_them,
        h[:, units].mean(1), h[:, others].mean(1), time_fraction,
    ], -1).astype(np.float32)
    blocks.append(np.broadcast_to(summary[:, None, :], (combat.batch, len(units), summary.shape[-1])))
    obs = np.concatenate(blocks, -1)
    obs *= alive[..., None]
    return obs


def nearest(combat: Combat, units: np.ndarray, group: np.ndarray, k: int, exclude_self: bool):
    """Each unit's k nearest living members of ``group``: global unit indices (B, N, k') and a
    present mask, k' = min(k, len(group)), by centre distance from the shared geometry."""
    centre = combat.geometry()[2]
    dist = centre[:, units][:, :, group]  # (B, N, G)
    valid = np.broadcast_to(combat.alive[:, None, group], dist.shape)
    if exclude_self:
        valid = valid & (units[:, None] != group[None, :])
    key = np.where(valid, dist, np.inf)
    kk = min(k, len(group))
    order = np.argsort(key, axis=2, kind="stable")[:, :, :kk]
    present = np.take_along_axis(valid, order, 2)
    return group[order], present


def _neighbours(combat, feats, units, group, k, exclude_self) -> np.ndarray:
    b, n = combat.batch, len(units)
    width = len(OTHER) + len(TYPE_NAMES)
    out = np.zeros((b, n, k, width), np.float32)
    if len(group):
        idx, present = nearest(combat, units, group, k, exclude_self)
        kk = idx.shape[2]
        rows = np.arange(b)[:, None, None]
        dx, dy, centre, _ = combat.geometry()
        me = units[None, :, None]
        slot = out[:, :, :kk]
        slot[..., 0] = present
        slot[..., 1] = dx[rows, me, idx] / SCALE
        slot[..., 2] = dy[rows, me, idx] / SCALE
        slot[..., 3] = centre[rows, me, idx] / SCALE
        slot[..., 4:] = feats[rows, idx]
        slot *= present[..., None]
    return out.reshape(b, n, k * width)


def global_reward(prev_health: np.ndarray, combat: Combat, team: int) -> np.ndarray:
    """Eq. (1): the enemies' mean loss of health minus ours, over the step; (B,) for the team."""
    t = combat.table
    loss = prev_health - health(combat)
    return loss[:, t.team != team].mean(1) - loss[:, t.team == team].mean(1)


def local_reward(prev_health: np.ndarray, combat: Combat, team: int, k: int,
                 near_allies: np.ndarray, near_enemies: np.ndarray) -> np.ndarray:
    """Eq. (4): per agent, the mean health lost by its top-K enemies minus that of its top-K allies.

    The top-K lists are the K nearest living units of each side at the start of the step, the
    agent itself counted among its allies (the paper's "agents it interacts with").
    """
    loss = prev_health - health(combat)
    ally_idx, ally_ok = near_allies  # global unit indices (B, N, K)
    enemy_idx, enemy_ok = near_enemies
    rows = np.arange(loss.shape[0])[:, None, None]
    ally_loss, enemy_loss = loss[rows, ally_idx], loss[rows, enemy_idx]
    mean = lambda x, ok: (x * ok).sum(2) / np.maximum(ok.sum(2), 1)  # noqa: E731
    return mean(enemy_loss, enemy_ok) - mean(ally_loss, ally_ok)
