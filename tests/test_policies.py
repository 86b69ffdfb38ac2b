"""The scripted policies, each on a small layout whose right answer is worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from combat import policies
from combat import scenarios as sc
from combat.engine import ATTACK, ATTACK_MOVE, HOLD, MOVE, NOOP, Combat, Commands


def scenario_text(ours, enemy, width=640, height=640) -> str:
    lines = ['name = "t"', "[map]", f"width = {width}", f"height = {height}"]
    for side, units in (("ours", ours), ("enemy", enemy)):
        for kind, x, y in units:
            lines += [f"[[{side}.groups]]", f'unit = "{kind}"', "count = 1", f"x = {x}", f"y = {y}",
                      "jitter = 0"]
    return "\n".join(lines)


def make(ours, enemy, batch=1, **kw) -> Combat:
    c = Combat(sc.parse(scenario_text(ours, enemy, **kw)), batch)
    c.reset(np.arange(batch), np.arange(batch))
    return c


def order(c: Combat, orders: dict) -> None:
    cmd = Commands.noop(c.batch, c.n_units)
    cmd.point[:] = c.pos
    for unit, (code, target) in orders.items():
        cmd.order[:, unit], cmd.target[:, unit] = code, target
    c.command(cmd)


MARINES = [("marine", 100, 200), ("marine", 100, 300), ("marine", 100, 400)]
ZERGLINGS = [("zergling", 500, 150), ("zergling", 500, 250), ("zergling", 500, 350), ("zergling", 500, 450)]


def test_weakest_orders_every_unit_onto_the_lowest_health_enemy():
    # Enemies are units 3..6. Combat 0: hp 30, 12, 20 and unit 6 dead -> everyone attacks unit 4.
    # Combat 1: hp 35, 35, 9, 35 -> everyone attacks unit 5. Dead or not, units 0..2 all get ATTACK.
    c = make(MARINES, ZERGLINGS, batch=2)
    c.hp[0, 3:] = [30, 12, 20, 0]
    c.alive[0, 6] = False  # a dead unit at 0 hp must not be the "weakest"
    c.hp[1, 3:] = [35, 35, 9, 35]
    cmd = policies.weakest(c, 0)
    assert (cmd.order[:, :3] == ATTACK).all()
    assert cmd.target[0, :3].tolist() == [4, 4, 4]
    assert cmd.target[1, :3].tolist() == [5, 5, 5]
    assert (cmd.order[:, 3:] == NOOP).all()  # the other side is left alone


def test_weakest_counts_shields_as_health():
    # Zealot at 20 hp + 60 shield = 80 against a Marine at 30 + 0: the Marine is weaker (unit 3).
    # With the Zealot's shield gone (20 + 0), the Zealot is (unit 2).
    c = make([("marine", 100, 200), ("marine", 100, 300)], [("marine", 500, 200), ("zealot", 500, 300)])
    c.hp[0, 2], c.hp[0, 3] = 30, 20
    assert policies.weakest(c, 0).target[0, :2].tolist() == [2, 2]
    c.shield[0, 3] = 0
    assert policies.weakest(c, 0).target[0, :2].tolist() == [3, 3]


def test_closest_orders_each_unit_onto_its_nearest_enemy():
    # M0 (100, 100), M1 (100, 540), M2 (560, 320); enemies Z3 (300, 120), Z4 (300, 500), Z5 (420, 320).
    # Edge gaps: M0-Z3 = 200 - 16.5 = 183.5, M0-Z5 = |(320 - 16.5, 220 - 18)| = 363; M1-Z4 = 183.5;
    # M2-Z5 = 140 - 16.5 = 123.5, M2-Z3 = |(243.5, 182)| = 304. So targets 3, 4, 5.
    c = make([("marine", 100, 100), ("marine", 100, 540), ("marine", 560, 320)],
             [("zergling", 300, 120), ("zergling", 300, 500), ("zergling", 420, 320)])
    cmd = policies.closest(c, 0)
    assert (cmd.order[0, :3] == ATTACK).all()
    assert cmd.target[0, :3].tolist() == [3, 4, 5]
    # Kill Z5: M2 now has Z3 at 304 and Z4 at |(243.5, 162)| = 292.5 -> Z4.
    c.alive[0, 5], c.hp[0, 5] = False, 0
    assert policies.closest(c, 0).target[0, :3].tolist() == [3, 4, 4]


def test_builtin_attack_moves_toward_the_enemy_when_nothing_is_in_range():
    # Two Marines at x=100, one Zergling at (560, 300): 460 px away, beyond every reach. Both get
    # ATTACK_MOVE aimed at the Zergling (the only enemy, so its position is both the nearest enemy and
    # the enemies' centre); stepping it brings them closer.
    c = make([("marine", 100, 250), ("marine", 100, 350)], [("zergling", 560, 300)])
    cmd = policies.builtin(c, 0)
    assert (cmd.order[0, :2] == ATTACK_MOVE).all()
    assert cmd.point[0, :2].tolist() == [[560.0, 300.0]] * 2
    assert cmd.order[0, 2] == NOOP
    before = np.linalg.norm(c.pos[0, :2] - c.pos[0, 2], axis=-1)
    order(c, {2: (HOLD, -1)})
    c.command(cmd)
    c.advance(4)
    after = np.linalg.norm(c.pos[0, :2] - c.pos[0, 2], axis=-1)
    assert (after < before - 10).all()  # 4 frames at 4 px: about 16 px closer each


def test_builtin_leaves_a_unit_that_is_shooting_alone():
    # Marine and Zergling 100 px apart (gap 100 - 16.5 = 83.5 <= 128): once the Marine has the Zergling
    # as its target, builtin gives it no new order (NOOP) and it keeps firing.
    c = make([("marine", 100, 300)], [("zergling", 200, 300)])
    order(c, {0: (ATTACK, 1), 1: (HOLD, -1)})
    c.step_frame()
    cmd = policies.builtin(c, 0)
    assert cmd.order[0, 0] == NOOP


def test_builtin_unit_that_is_hit_turns_on_its_attacker_and_near_allies_join():
    # M0 (100, 300) chases a Zergling Z far away at (600, 300) (ATTACK, out of range). An enemy Marine
    # E at (100, 180) shoots M0 in frame 0 (gap 120 - 20 = 100 <= 128). M1 (100, 390) holds 90 px from
    # M0 (within 96) with nothing in range (E is 210 - 20 = 190 away); M2 (100, 500) holds 200 px
    # from M0. builtin: M0 -> ATTACK E (hit, its own target out of range); M1 -> ATTACK E (helps);
    # M2 -> ATTACK_MOVE (too far to help, nothing in range).
    c = make([("marine", 100, 300), ("marine", 100, 390), ("marine", 100, 500)],
             [("zergling", 600, 300), ("marine", 100, 180)])
    Z, E = 3, 4
    order(c, {0: (ATTACK, Z), 1: (HOLD, -1), 2: (HOLD, -1), Z: (HOLD, -1), E: (ATTACK, 0)})
    c.step_frame()
    assert c.hp[0, 0] == 34.0 and c.last_attacker[0, 0] == E
    cmd = policies.builtin(c, 0)
    assert cmd.order[0, 0] == ATTACK and cmd.target[0, 0] == E
    assert cmd.order[0, 1] == ATTACK and cmd.target[0, 1] == E
    assert cmd.order[0, 2] == ATTACK_MOVE
    # carried out, M0 shoots back once its cooldown allows (it is in range of E already)
    c.command(cmd)
    c.advance(2)
    assert c.hp[0, E] == 34.0


def test_builtin_unit_hit_while_its_own_target_is_in_range_keeps_it():
    # M0 shoots Z (in range, gap 83.5) and E shoots M0: M0 is not turned (NOOP), it keeps on Z.
    c = make([("marine", 100, 300)], [("zergling", 200, 300), ("marine", 100, 180)])
    order(c, {0: (ATTACK, 1), 1: (HOLD, -1), 2: (ATTACK, 0)})
    c.step_frame()
    assert c.last_attacker[0, 0] == 2
    assert policies.builtin(c, 0).order[0, 0] == NOOP


@pytest.mark.parametrize(("cooldown", "gap", "runs"), [(10, 30, True), (0, 30, False), (10, 200, False)])
def test_hit_and_run_steps_away_from_a_melee_enemy_while_cooling_down(cooldown, gap, runs):
    # Marine at (300, 300), Zergling gap px to its right (centre 300 + 16.5 + gap). The Zergling's reach
    # is 15: slack = gap - 15. The Marine is in danger when slack < 40 (margin) + 5.49 (fastest unit)
    # * 2 (frame skip) = 50.98, and runs if its cooldown is also above the frame skip (2).
    #   cooldown 10, gap 30: slack 15 -> runs: MOVE straight away from the Zergling, to (300 - d, 300)
    #     with d (64 now) more than a frame's 4 px (300 px from every wall is beyond the 96 px at which
    #     the flight bends toward the centre);
    #   cooldown 0: ready -> ATTACK the Zergling;  gap 200: slack 185, safe -> ATTACK.
    c = make([("marine", 300, 300)], [("zergling", 300 + 16.5 + gap, 300)])
    c.cooldown[0, 0] = cooldown
    cmd = policies.hit_and_run(c, 0)
    if runs:
        assert cmd.order[0, 0] == MOVE
        x, y = cmd.point[0, 0]
        assert y == pytest.approx(300.0, abs=1e-4) and x < 300 - 4
        order(c, {1: (HOLD, -1)})
        c.command(cmd)
        c.step_frame()
        assert c.pos[0, 0].tolist() == pytest.approx([296.0, 300.0])  # 4 px away from the Zergling
    else:
        assert cmd.order[0, 0] == ATTACK and cmd.target[0, 0] == 1


def test_hit_and_run_flees_away_from_two_melee_enemies():
    # Zerglings to the right (gap 20) and below (gap 20) of a cooling Marine at (300, 300): each pulls
    # with weight 1 / max(gap, 8) = 1/20 along its centre offset, (36.5, 0) and (0, 38); the flight
    # points up-left, at atan(38 / 36.5) = 46.15 degrees, so both coordinates drop alike.
    c = make([("marine", 300, 300)], [("zergling", 336.5, 300), ("zergling", 300, 338)])
    c.cooldown[0, 0] = 12
    cmd = policies.hit_and_run(c, 0)
    assert cmd.order[0, 0] == MOVE
    x, y = cmd.point[0, 0]
    assert x < 300 - 4 and y < 300 - 4
    assert math.degrees(math.atan2(300 - y, 300 - x)) == pytest.approx(46.15, abs=0.05)


def test_hold_orders_hold_in_place():
    c = make(MARINES, ZERGLINGS)
    cmd = policies.hold(c, 0)
    assert (cmd.order[0, :3] == HOLD).all() and (cmd.order[0, 3:] == NOOP).all()
    c.command(cmd)
    before = c.pos.copy()
    c.advance(10)
    assert np.array_equal(c.pos[0, :3], before[0, :3])


def test_unknown_policy_lists_the_known_ones():
    with pytest.raises(KeyError) as err:
        policies.get("nope")
    for name in policies.POLICIES:
        assert name in str(err.value)
