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

from combat import kernels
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


def _unit_features(combat: Combat, rows) -> np.ndarray:
    """(b, U, F) state of every unit of the combats ``rows``, shared by the own and neighbour blocks:
    hp, shield, cooldown, sieged, riding, then the type one-hot."""
    t = combat.table
    hp = combat.hp[rows]
    feats = np.zeros(hp.shape + (5 + len(TYPE_NAMES),), np.float32)
    feats[..., 0] = hp / t.hp
    feats[..., 1] = combat.shield[rows] / np.maximum(t.shield, 1)  # 0 for units without shields
    feats[..., 2] = combat.cooldown[rows] / np.float32(COOLDOWN_SCALE)
    feats[..., 3] = combat.sieged[rows]
    feats[..., 4] = combat.carrier[rows] >= 0
    np.put_along_axis(feats, 5 + combat.type_index()[rows][..., None].astype(np.int64), 1.0, axis=-1)
    return feats


def observe(combat: Combat, team: int, k_allies: int, k_enemies: int, time_fraction: np.ndarray,
            rows: np.ndarray | None = None) -> np.ndarray:
    """(B, N, D) observations of ``team``'s agents, laid out as ``feature_names`` lists them; only
    of the combats ``rows`` (b, N, D) when given, as after resetting a few of them."""
    t = combat.table
    units = np.flatnonzero(t.team == team)
    others = np.flatnonzero(t.team != team)
    if rows is None:
        rows = slice(None)
        dx, dy, centre, _ = combat.geometry()
    else:
        dx, dy, centre, _ = kernels.pairwise(combat.pos[rows], t.half)
    feats = _unit_features(combat, rows)
    pos, alive, busy = combat.pos[rows], combat.alive[rows], combat.busy[rows]
    mode = combat.mode[rows][:, units]
    n_types = len(TYPE_NAMES)
    width = len(OWN) + n_types + (k_allies + k_enemies) * (len(OTHER) + n_types) + len(GLOBAL)
    obs = np.empty((len(pos), len(units), width), np.float32)
    size = np.array([combat.scenario.width, combat.scenario.height], np.float32)
    max_range = t.max_range[mode, units[None, :]].max(-1)
    kernels.observe(obs, feats, pos, size, alive, busy, max_range, t.speed[mode, units],
                    health(combat)[rows], units, others, dx, dy, centre, k_allies, k_enemies,
                    np.asarray(time_fraction, np.float32)[rows], np.float32(SCALE))
    return obs


def nearest(combat: Combat, units: np.ndarray, group: np.ndarray, k: int, exclude_self: bool):
    """Each unit's k nearest living members of ``group`` by centre distance: global unit indices
    (B, N, k), -1 where there are fewer, and the mask of filled slots."""
    centre = combat.geometry()[2]
    idx = kernels.nearest_k(centre, combat.alive, units, group, k, exclude_self)
    return idx, idx >= 0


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
