"""Scripted policies for either side, as discrete commands computed from the engine's state.

A policy is a function ``policy(combat, team) -> Commands`` called once per env step; it orders
the living units of ``team`` and leaves every other unit alone (``NOOP``).

- ``builtin``: the game's own unit AI (OpenBW): attack-move toward the enemy; a unit acquires the
  closest enemy within its acquisition range and keeps attacking it; a unit that is hit while it
  has no target in range turns on its attacker, and idle allies within 96 px join it.
- ``weakest``: every unit attacks the living enemy with the least hit points plus shields.
- ``closest``: every unit attacks the enemy closest to it.
- ``hit_and_run``: attack the closest enemy when the weapon is ready; while it cools down, step
  away from any enemy that threatens to reach it (the kiting a player does against melee units).
- ``hold``: every unit holds its position and fires at what comes into range.
"""

from __future__ import annotations

import numpy as np

from combat import kernels
from combat.engine import ATTACK, ATTACK_MOVE, HOLD, IDLE, MOVE, Combat, Commands, order_in
from combat.scenarios import POLICY_NAMES

HELP_RADIUS = 96.0  # px: allies this close to a unit that is hit join the fight [openbw]
_INF = np.float32(np.inf)


def _team_commands(combat: Combat, team: int) -> tuple[Commands, np.ndarray]:
    mine = (combat.table.team == team)[None, :] & combat.on_map
    return Commands.noop(combat.batch, combat.n_units), mine


def _enemy_centroid(combat: Combat, team: int) -> np.ndarray:
    """(B, 2) centre of the enemy's living units (the map centre when none are left)."""
    foes = (combat.table.team != team)[None, :] & combat.on_map
    n = foes.sum(1, keepdims=True)
    centre = np.array([combat.scenario.width / 2, combat.scenario.height / 2], np.float32)
    total = (combat.pos * foes[..., None]).sum(1)
    return np.where(n > 0, total / np.maximum(n, 1), centre).astype(np.float32)


def builtin(combat: Combat, team: int) -> Commands:
    """Retaliation, calls for help and attack-move, per unit, in a compiled kernel:

    - a unit hit since the last decision that has no target in weapon range turns on its attacker;
    - a unit with no target and no enemy of its own within weapon range answers the first ally
      within ``HELP_RADIUS`` that was hit (those that have one take it when they next look around,
      so a call for help brings reinforcements rather than turning the whole group on one unit);
    - everyone else with nothing to shoot attack-moves toward its nearest enemy, unless its side
      stands on guard (units placed on a map without an attack order), where it waits.
    """
    t = combat.table
    _, _, centre, edge = combat.geometry()
    mine = (t.team == team)[None, :] & combat.on_map
    foe = (t.team != team)[None, :] & combat.on_map
    start = (combat.scenario.ours if team == 0 else combat.scenario.enemy).start
    order, target, point = kernels.builtin_ai(
        mine, foe, combat.target, combat.last_attacker, combat.since_hit, combat.order, combat.attackable(),
        edge, centre, combat.mode, t.max_range, combat.pos, combat.scenario.frame_skip, np.float32(HELP_RADIUS),
        start == "guard", _ADVANCE_FROM, ATTACK, ATTACK_MOVE)
    return Commands(order, target, point)


_ADVANCE_FROM = order_in(np.arange(-1, 9), (IDLE, MOVE, HOLD))  # orders (+1) that give way to an attack-move


def _nearest_enemy_position(combat: Combat, team: int, centre: np.ndarray) -> np.ndarray:
    """(B, U, 2) where each of ``team``'s units' nearest living enemy stands (its own position if none)."""
    t = combat.table
    units, foes = np.flatnonzero(t.team == team), np.flatnonzero(t.team != team)
    nearest = kernels.nearest_k(centre, combat.on_map, units, foes, 1, False)[..., 0]
    point = combat.pos.copy()
    found = nearest >= 0
    point[:, units] = np.where(found[..., None], combat.pos[combat._rows, np.maximum(nearest, 0)], point[:, units])
    return point


def _attack_by_score(combat: Combat, team: int, score: np.ndarray) -> Commands:
    """Every unit attacks the attackable enemy with the lowest ``score`` (B, U, U)."""
    cmd, mine = _team_commands(combat, team)
    attackable = combat.attackable()
    score = np.where(attackable, score, _INF)
    choice = score.argmin(2)
    ok = mine & attackable[combat._rows, combat._cols, choice]
    cmd.order[ok] = ATTACK
    cmd.target[ok] = choice[ok]
    # A unit with nothing it can attack goes toward the enemy and takes what comes.
    rest = mine & ~ok & (combat.order != ATTACK_MOVE)
    cmd.order[rest] = ATTACK_MOVE
    cmd.point[:] = _enemy_centroid(combat, team)[:, None, :]
    return cmd


def weakest(combat: Combat, team: int) -> Commands:
    health = (combat.hp + combat.shield)[:, None, :]
    tie = np.arange(combat.n_units, dtype=np.float32) * 1e-3  # lowest index among equals
    return _attack_by_score(combat, team, np.broadcast_to(health + tie, (combat.batch,) + (combat.n_units,) * 2))


def closest(combat: Combat, team: int) -> Commands:
    return _attack_by_score(combat, team, combat.geometry()[3])


KITE_MARGIN = 40.0  # px beyond an enemy's reach at which a kiting unit feels safe (chosen)


def kite_danger(combat: Combat, team: int) -> tuple[np.ndarray, np.ndarray]:
    """``(threat, run)``: threat (B, me, enemy), whether the enemy can attack me; run (B, U), the units
    of ``team`` on the map whose weapon is still cooling down after this step while an enemy is within
    ``KITE_MARGIN`` plus a step's move of reaching them: those that ``hit_and_run`` moves away (and
    that ``combat.tactics`` watches for moving away)."""
    t = combat.table
    _, _, _, edge = combat.geometry()
    # Enemies that can hit me, and how far they are from being able to, for the team's units alone
    # (a team's units are consecutive: ours first, then the enemy's).
    threat = np.swapaxes(combat.attackable(), 1, 2)
    reach = np.swapaxes(combat.by_mode(t.max_range, combat.mode), 1, 2)  # enemy's range against me
    units = np.flatnonzero(t.team == team)
    rows = slice(units[0], units[-1] + 1)
    slack = np.where(threat[:, rows], edge[:, rows] - reach[:, rows], _INF)
    run = np.zeros(combat.alive.shape, bool)
    run[:, rows] = ((slack.min(2) < KITE_MARGIN + t.speed.max() * combat.scenario.frame_skip)
                    & (combat.cooldown[:, rows] > combat.scenario.frame_skip) & combat.on_map[:, rows])
    return threat, run


def hit_and_run(combat: Combat, team: int) -> Commands:
    cmd = closest(combat, team)
    dx, dy, _, edge = combat.geometry()
    threat_to_me, run = kite_danger(combat, team)
    if run.any():
        # Flee along the sum of directions away from the threats, bent toward the map centre near walls.
        w = np.where(threat_to_me, 1.0 / np.maximum(edge, 8.0), 0.0)
        away = -np.stack([(w * dx).sum(2), (w * dy).sum(2)], -1)
        size = np.array([combat.scenario.width, combat.scenario.height], np.float32)
        to_centre = size / 2 - combat.pos
        wall = np.clip(1.0 - np.minimum(combat.pos, size - combat.pos) / 96.0, 0, 1).max(-1, keepdims=True)
        away = away / np.maximum(np.linalg.norm(away, axis=-1, keepdims=True), 1e-6)
        to_centre = to_centre / np.maximum(np.linalg.norm(to_centre, axis=-1, keepdims=True), 1e-6)
        heading = away + 1.5 * wall * to_centre
        heading /= np.maximum(np.linalg.norm(heading, axis=-1, keepdims=True), 1e-6)
        flee_point = combat.pos + heading * 64.0
        cmd.order[run] = MOVE
        cmd.point[run] = flee_point[run]
        cmd.target[run] = -1
    return cmd


def hold(combat: Combat, team: int) -> Commands:
    cmd, mine = _team_commands(combat, team)
    cmd.order[mine & (combat.order != HOLD)] = HOLD
    cmd.point[:] = combat.pos
    return cmd


POLICIES = {"builtin": builtin, "weakest": weakest, "closest": closest, "hit_and_run": hit_and_run, "hold": hold}
if tuple(POLICIES) != POLICY_NAMES:  # the names a scenario file may give
    raise ImportError(f"combat.policies.POLICIES {tuple(POLICIES)} and scenarios.POLICY_NAMES {POLICY_NAMES} differ")


def get(name: str):
    try:
        return POLICIES[name]
    except KeyError:
        raise KeyError(f"unknown policy {name!r}; known policies: {', '.join(POLICIES)}") from None
