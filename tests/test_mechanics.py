"""Each mechanic of the combat engine against numbers worked out by hand.

Unit data used below (``combat/units.py``, from ``shared/reference/broodwar-units.md``):

  unit        hp  shield armour size   box (w x h)  weapon
  marine      40    0      0    small  17 x 20      6 Normal, cooldown 15, range 128
  zergling    35    0      0    small  16 x 16      5 Normal, cooldown 8, range 15
  zealot     100   60      1    small  23 x 19      2 x 8 Normal, cooldown 22, range 15
  dragoon    100   80      1    large  32 x 32      20 Explosive, cooldown 30, range 128
  ultralisk  400    0      1    large  38 x 32      20 Normal, cooldown 15, range 25
  mutalisk   120    0      0    small  44 x 44      9 Normal, cooldown 30, range 96, bounces 1/3, 1/9
  dropship   150    0      1    large  49 x 37      no weapon, 8 cargo slots
  siege tank 150    0      1    large  32 x 32      30 Explosive / sieged 70 Explosive, min 64, max 384

Units are placed one per group with jitter 0 so that every position is exact, and most tests give
explicit orders (ATTACK, HOLD, MOVE to the spot a unit stands on) so that only the mechanic under
test acts in the frames that are checked.
"""

from __future__ import annotations

import numpy as np
import pytest

from combat import rng
from combat import scenarios as sc
from combat.engine import (
    ATTACK,
    HOLD,
    IDLE,
    LOAD,
    LOAD_FRAMES,
    LOAD_REACH,
    MOVE,
    SIEGE,
    UNLOAD,
    UNLOAD_FRAMES,
    UNSIEGE,
    Combat,
    Commands,
)
from combat.units import COOLDOWN_JITTER, UNIT_TYPES

SCAN_WINDOW = 20  # frames: longer than the cycle (15) at which an idle unit looks for targets


# ----------------------------------------------------------------------------- helpers
def scenario_text(ours, enemy, width=640, height=640, name="t") -> str:
    """A scenario with one group (count 1, jitter 0) per ``(unit, x, y)`` or ``(unit, x, y, count)``."""
    lines = [f'name = "{name}"', "[map]", f"width = {width}", f"height = {height}"]
    for side, units in (("ours", ours), ("enemy", enemy)):
        for unit in units:
            kind, x, y = unit[:3]
            count = unit[3] if len(unit) > 3 else 1
            lines += [f"[[{side}.groups]]", f'unit = "{kind}"', f"count = {count}", f"x = {x}", f"y = {y}",
                      "spacing = 0", "jitter = 0"]
    return "\n".join(lines)


def make(ours, enemy, batch=1, seed=0, **kw) -> Combat:
    combat = Combat(sc.parse(scenario_text(ours, enemy, **kw)), batch)
    combat.reset(np.arange(batch), seed + np.arange(batch))
    return combat


def order(combat: Combat, orders: dict) -> None:
    """Give ``{unit: (order, target)}`` to every combat of the batch; MOVE/HOLD aim at the unit's own spot."""
    cmd = Commands.noop(combat.batch, combat.n_units)
    cmd.point[:] = combat.pos
    for unit, (code, target) in orders.items():
        cmd.order[:, unit] = code
        cmd.target[:, unit] = target
    combat.command(cmd)


def stand_still(combat: Combat, units) -> None:
    """MOVE orders to the spot each unit stands on: no automatic targeting in the next frame."""
    order(combat, {u: (MOVE, -1) for u in units})


def shot_frames(seed: int, unit: int, cooldown: int, shots: int, first: int = 0) -> list[int]:
    """Frames of a unit's shots when it can fire every time its cooldown ends.

    A shot in frame f sets the cooldown to ``cooldown + jitter`` with the jitter drawn as the engine
    does (``COOLDOWN_JITTER[hash64(seed, f, unit, 7) % 4]``); the cooldown loses 1 at the start of
    every frame and the unit fires in the frame it reaches 0, so the next shot is in frame
    ``f + cooldown + jitter``.
    """
    frames = [first]
    for _ in range(shots - 1):
        f = frames[-1]
        jitter = COOLDOWN_JITTER[int(rng.hash64(np.int64(seed), np.int64(f), np.int64(unit), 7) % 4)]
        frames.append(f + cooldown + jitter)
    return frames


def record_shots(combat: Combat, shooter: int, frames: int, victim: int | None = None):
    """Run ``frames`` frames: the frames in which ``shooter`` fired, the victim's (hp, shield) after each."""
    shots, after = [], []
    for f in range(frames):
        combat.step_frame()
        if combat.fired_at[0, shooter] >= 0:
            shots.append(f)
            if victim is not None:
                after.append((float(combat.hp[0, victim]), float(combat.shield[0, victim])))
    return shots, after


# ----------------------------------------------------------------------------- damage
@pytest.mark.parametrize("seed", range(12))
def test_marine_kills_zergling_in_six_shots_within_the_jitter_bounds(seed):
    # Marine at x=100, Zergling at x=240: edge gap = 140 - 8.5 - 8 = 123.5 <= 128, so the Marine fires
    # in frame 0. 35 hp / 6 per shot = 5.83: five shots leave 35 - 30 = 5 hp, the sixth kills.
    # Shots are 15 + jitter (-1..+2) frames apart, so shot 6 comes in frame 5 * 14 = 70 .. 5 * 17 = 85.
    # The Zergling holds (range 15) and never reaches the Marine.
    c = make([("marine", 100, 100)], [("zergling", 240, 100)], seed=seed)
    order(c, {0: (ATTACK, 1), 1: (HOLD, -1)})
    shots, after = record_shots(c, 0, 100, victim=1)
    assert [hp for hp, _ in after] == [29.0, 23.0, 17.0, 11.0, 5.0, 0.0]
    assert len(shots) == 6 and not c.alive[0, 1]
    gaps = np.diff(shots)
    assert shots[0] == 0
    assert ((gaps >= 15 + min(COOLDOWN_JITTER)) & (gaps <= 15 + max(COOLDOWN_JITTER))).all(), gaps
    assert 70 <= shots[-1] <= 85
    assert c.hp[0, 0] == 40  # the Zergling never hit back


def test_marine_kill_frame_is_exact_for_a_known_seed():
    # With seed 3 the jitter of each shot is drawn from hash64(3, frame, unit 0, 7) % 4; the kill is
    # the sixth shot, in frame shot_frames(...)[5]. The frame counter then reads that frame + 1.
    seed = 3
    expected = shot_frames(seed, unit=0, cooldown=15, shots=6)
    c = make([("marine", 100, 100)], [("zergling", 240, 100)], seed=seed)
    order(c, {0: (ATTACK, 1), 1: (HOLD, -1)})
    kill = None
    for f in range(100):
        c.step_frame()
        if not c.alive[0, 1]:
            kill = f
            break
    assert kill == expected[5]
    assert c.frame[0] == expected[5] + 1
    # and the jitter made a difference somewhere in the first 12 seeds (it is not always 0)
    kills = {shot_frames(s, 0, 15, 6)[5] for s in range(12)}
    assert len(kills) > 1


def test_jitter_spreads_over_all_four_values():
    # Over many (seed, frame) keys, hash64 % 4 picks every entry of COOLDOWN_JITTER about equally.
    draws = rng.hash64(np.arange(400)[:, None], np.arange(50)[None, :], 0, 7) % 4
    counts = np.bincount(draws.ravel().astype(np.int64), minlength=4)
    assert counts.min() > 0.2 * draws.size


def test_dragoon_explosive_damage_on_a_marine_is_halved():
    # 20 Explosive against a Small unit: 20 * 0.5 = 10 per hit (Marine armour 0); 40 hp -> 4 hits.
    # Dragoon at x=100, Marine at x=230: gap = 130 - 16 - 8.5 = 105.5 <= 128.
    c = make([("dragoon", 100, 100)], [("marine", 230, 100)])
    order(c, {0: (ATTACK, 1), 1: (HOLD, -1)})  # the Marine shoots back: only into the Dragoon's shields
    shots, after = record_shots(c, 0, 140, victim=1)
    assert [hp for hp, _ in after] == [30.0, 20.0, 10.0, 0.0]
    assert not c.alive[0, 1]
    # cooldown 30 + jitter: shot 4 no later than frame 3 * 32 = 96
    assert shots[-1] <= 96


def test_marine_on_zealot_fills_the_shields_first_then_armour_applies():
    # 6 Normal per shot. Shields take the whole hit, unmodified: 10 shots take the 60 shield points
    # and leave hp at 100. Then each shot does 6 - 1 (armour) = 5: shot 11 -> 95, 12 -> 90, 13 -> 85.
    # Marine x=100, Zealot x=220: gap = 120 - 8.5 - 11.5 = 100 <= 128; the Zealot holds (range 15).
    c = make([("marine", 100, 100)], [("zealot", 220, 100)])
    order(c, {0: (ATTACK, 1), 1: (HOLD, -1)})
    _, after = record_shots(c, 0, 13 * 17, victim=1)
    expected = [(100.0, 60.0 - 6 * k) for k in range(1, 11)] + [(95.0, 0.0), (90.0, 0.0), (85.0, 0.0)]
    assert after[:13] == expected


def test_zealot_deals_two_hits_and_armour_applies_to_each():
    # Zealot against a Marine (armour 0): 8 + 8 = 16, 40 -> 24.
    # Zealot against an Ultralisk (armour 1): (8 - 1) + (8 - 1) = 14, 400 -> 386 (not 16 - 1 = 15).
    # Zealot x=100; Marine at x=125: gap = 25 - 11.5 - 8.5 = 5 <= 15 (centres 25 apart > the radii
    # 10.5 + 9.25, so no push). Ultralisk at x=135 in the second combat: gap = 35 - 11.5 - 19 = 4.5.
    for victim, x, hp_after in (("marine", 125, 24.0), ("ultralisk", 135, 386.0)):
        c = make([("zealot", 100, 100)], [(victim, x, 100)])
        order(c, {0: (ATTACK, 1), 1: (MOVE, -1)})
        c.step_frame()
        assert c.fired_at[0, 0] == 1
        assert c.hp[0, 1] == hp_after, victim


def test_half_point_minimum_when_armour_swallows_the_hit():
    # A Zergling's 5 Normal against armour 5: 5 - 5 = 0 -> the 0.5 minimum; against armour 7 the
    # same. No stock unit has that armour, so the victim's armour is raised in this combat's table.
    c = make([("zergling", 100, 100)], [("marine", 400, 100), ("marine", 400, 200)])
    c.table.armor[1] = 5.0
    c.table.armor[2] = 7.0
    b, a = np.array([0, 0]), np.array([0, 0])
    v = np.array([1, 2])
    c._apply_hits(b, a, v, np.array([5.0, 5.0], np.float32), np.array([1.0, 1.0], np.float32))
    assert c.hp[0, 1] == 40 - 0.5
    assert c.hp[0, 2] == 40 - 0.5
    # Explosive (x0.5) against the armour-5 Marine: (20 - 5) * 0.5 = 7.5, above the minimum.
    c._apply_hits(b[:1], a[:1], v[:1], np.array([20.0], np.float32), np.array([0.5], np.float32))
    assert c.hp[0, 1] == 39.5 - 7.5


def test_no_minimum_for_a_hit_that_did_shield_damage():
    # A Zergling's 5 on a Zealot with 4 shield left: 4 go to the shield, 1 passes, 1 - 1 armour = 0.
    # The hit did shield damage, so there is no 0.5 floor: hp stays at 100.
    # Zergling x=100, Zealot x=130: gap = 30 - 8 - 11.5 = 10.5 <= 15.
    c = make([("zergling", 100, 100)], [("zealot", 130, 100)])
    c.shield[0, 1] = 4.0
    order(c, {0: (ATTACK, 1), 1: (MOVE, -1)})
    c.step_frame()
    assert c.fired_at[0, 0] == 1
    assert c.shield[0, 1] == 0.0
    assert c.hp[0, 1] == 100.0


@pytest.mark.parametrize("dragoon_first", [True, False])
def test_simultaneous_hits_split_the_shield_in_attacker_order(dragoon_first):
    # A Zealot with 4 shield points left is hit in the same frame by a Dragoon (20 Explosive, x0.5 on
    # Small) and a Marine (6 Normal); the lower unit index hits first.
    # Dragoon first: shield 4 absorbed, (20 - 4 - 1) * 0.5 = 7.5; Marine: 6 - 1 = 5 -> 12.5 hp lost.
    # Marine first: shield 4 absorbed, 6 - 4 - 1 = 1; Dragoon: (20 - 1) * 0.5 = 9.5 -> 10.5 hp lost.
    # Dragoon at (200, 300): gap to the Zealot at (300, 300) = 100 - 16 - 11.5 = 72.5;
    # Marine at (300, 200): gap = 100 - 10 - 9.5 = 80.5. Both within 128.
    dragoon, marine = ("dragoon", 200, 300), ("marine", 300, 200)
    ours = [dragoon, marine] if dragoon_first else [marine, dragoon]
    c = make(ours, [("zealot", 300, 300)])
    c.shield[0, 2] = 4.0
    order(c, {0: (ATTACK, 2), 1: (ATTACK, 2), 2: (HOLD, -1)})
    c.step_frame()
    assert (c.fired_at[0, :2] == 2).all()
    assert c.shield[0, 2] == 0.0
    assert c.hp[0, 2] == pytest.approx(100 - (12.5 if dragoon_first else 10.5))


# ----------------------------------------------------------------------------- siege tank
def test_siege_splash_hits_own_units_by_ring_but_not_air():
    # Sieged tank T at (100, 300) fires at the enemy Marine E at (300, 300) (gap 200 - 16 - 8.5 = 175.5,
    # within 64..384). The shell lands on E's centre; a unit in ring r takes 70 * fraction, then armour,
    # then the size multiplier (Explosive: Small 0.5, Large 1.0). Box distance = from the impact point to
    # the unit's box:
    #   E (the target)                         full shell: 70 * 0.5 = 35      -> 40 - 35 = 5
    #   A own Marine (300, 281): 19 - 10 = 9    <= 10: 100%: 70 * 0.5 = 35     -> 5
    #   B own Marine (271.5, 300): 28.5-8.5=20  <= 25:  50%: 35 * 0.5 = 17.5   -> 22.5
    #   C own Marine (343.5, 300): 43.5-8.5=35  <= 40:  25%: 17.5 * 0.5 = 8.75 -> 31.25
    #   D own Marine (300, 355): 55 - 10 = 45   > 40: untouched                -> 40
    #   G own Tank (346, 336): gap (30, 20), |.| = 36.06 <= 40: 25%: 17.5 - 1 armour = 16.5 -> 133.5
    #   P own Dropship (300, 300), air: splash only hits ground units         -> 150
    # All centres are at least the sum of radii apart (Marine 9.25, Tank 16), so nothing is pushed.
    ours = [("siege_tank", 100, 300), ("marine", 300, 281), ("marine", 271.5, 300), ("marine", 343.5, 300),
            ("marine", 300, 355), ("siege_tank", 346, 336), ("dropship", 300, 300)]
    c = make(ours, [("marine", 300, 300)])
    c.sieged[0, 0] = True
    enemy = 7
    stand_still(c, range(1, 8))
    order(c, {0: (ATTACK, enemy)})
    c.step_frame()
    assert c.fired_at[0, 0] == enemy
    assert (c.fired_at[0, 1:] == -1).all()  # nobody else fired
    assert c.hp[0].tolist() == [150.0, 5.0, 22.5, 31.25, 40.0, 133.5, 150.0, 5.0]


def test_splash_never_hits_the_shooter():
    # The engine cannot fire inside 64 px, so the shooter is never near its own impact in play; call
    # the splash step directly with an impact on a unit touching the tank. Tank T (100, 300), own
    # Marine M at (125, 300): M's box is 25 - 8.5 = 16.5 from T's centre; impact on M's centre, T's box
    # is 25 - 16 = 9 px from it (ring 1). M takes the full shell: 70 * 0.5 = 35; T takes nothing.
    c = make([("siege_tank", 100, 300), ("marine", 125, 300)], [("marine", 500, 300)])
    c.sieged[0, 0] = True
    b, a, v = np.array([0]), np.array([0]), np.array([1])
    c._splash(b, a, v, np.array([1]), np.array([70.0], np.float32))
    assert c.hp[0, 0] == 150.0
    assert c.hp[0, 1] == 5.0


def test_sieged_tank_cannot_fire_inside_its_minimum_range():
    # Enemy Marine at x = 100 + 16 + 8.5 + 40 = 164.5 from a sieged tank at x=100: gap 40 < 64.
    # The tank neither fires (over 100 frames) nor moves (speed 0 sieged); the Marine shoots it.
    c = make([("siege_tank", 100, 300)], [("marine", 164.5, 300)])
    c.sieged[0, 0] = True
    order(c, {0: (ATTACK, 1)})
    shots, _ = record_shots(c, 0, 100)
    assert shots == []
    assert c.hp[0, 1] == 40.0
    assert c.hp[0, 0] < 150.0  # the Marine did fire (5 per shot after armour)
    assert tuple(c.pos[0, 0]) == (100.0, 300.0)


def test_sieged_tank_fires_at_64_px_and_takes_a_target_beyond_a_closer_one_inside_min_range():
    # Gap exactly 64 (Marine at 100 + 24.5 + 64 = 188.5): in range, the tank fires in frame 0.
    c = make([("siege_tank", 100, 300)], [("marine", 188.5, 300)])
    c.sieged[0, 0] = True
    order(c, {0: (ATTACK, 1), 1: (HOLD, -1)})
    c.step_frame()
    assert c.fired_at[0, 0] == 1
    assert c.hp[0, 1] == 40 - 35  # 70 Explosive on Small
    # Left to itself (idle), a sieged tank with a Marine 40 px away (inside 64) and another 200 px
    # away (x = 100 + 24.5 + 200 = 324.5) shoots the far one (within one guard scan cycle) rather than
    # lock onto the near one, which it could never fire at.
    c = make([("siege_tank", 100, 300)], [("marine", 164.5, 300), ("marine", 324.5, 300)])
    c.sieged[0, 0] = True
    order(c, {1: (HOLD, -1), 2: (HOLD, -1)})
    shots, _ = record_shots(c, 0, SCAN_WINDOW)
    assert len(shots) == 1
    assert c.hp[0, 2] == 5.0 and c.hp[0, 1] == 40.0


@pytest.mark.parametrize("first", ["siege", "unsiege"])
def test_siege_and_unsiege_take_siege_frames_without_moving_or_firing(first):
    # siege_frames = 65. The order sets busy = 65; busy loses 1 at the start of every frame and the
    # change happens when it reaches 0: in the 65th frame after the order (frame index 64). In the 64
    # frames before, the tank fires at nothing and moves nowhere, and new orders are ignored.
    # Enemy Marine at gap 150 (x = 100 + 24.5 + 150 = 274.5): within both tank ranges (224, 64..384),
    # beyond the Marine's 128, which holds.
    frames = UNIT_TYPES["siege_tank"].siege_frames
    assert frames == 65
    c = make([("siege_tank", 100, 300)], [("marine", 274.5, 300)])
    order(c, {1: (HOLD, -1)})
    if first == "unsiege":
        c.sieged[0, 0] = True
    start = c.pos[0, 0].copy()
    order(c, {0: (SIEGE if first == "siege" else UNSIEGE, -1)})
    for f in range(frames - 1):
        if f == 10:  # an order in the middle of the transition is ignored
            cmd = Commands.noop(1, 2)
            cmd.order[0, 0], cmd.point[0, 0] = MOVE, (300.0, 500.0)
            c.command(cmd)
        c.step_frame()
        assert c.fired_at[0, 0] == -1, f
        assert c.sieged[0, 0] == (first == "unsiege"), f
    assert (c.pos[0, 0] == start).all()
    assert c.hp[0, 1] == 40.0
    c.step_frame()  # frame 64: the change happens, and the tank may fire in that very frame
    assert c.sieged[0, 0] == (first == "siege")
    assert c.busy[0, 0] == 0
    # after the change it is a working tank again: idle, it takes the Marine within a scan cycle
    c.advance(SCAN_WINDOW)
    assert c.hp[0, 1] < 40.0


# ----------------------------------------------------------------------------- Mutalisk
def test_mutalisk_bounce_hits_a_second_and_third_enemy_at_a_third_and_a_ninth():
    # Mutalisk (100, 300) attacks enemy Marine M1 (180, 300): gap 80 - 22 - 8.5 = 49.5 <= 96.
    # Bounce 1: the enemy closest to M1 within 96 (centres): M2 (180, 360), 60 away -> 9/3 = 3.
    # Bounce 2: the enemy closest to M2 not yet hit, within 96: M3 (180, 420), 60 away -> 9/9 = 1.
    # M4 (180, 540) is 120 from M3: untouched. Own Marine O (240, 300), 60 from M1: never bounced to.
    # Marines: armour 0, Small, Normal x1. Expected hp: M1 31, M2 37, M3 39, M4 40, O 40.
    c = make([("mutalisk", 100, 300), ("marine", 240, 300)],
             [("marine", 180, 300), ("marine", 180, 360), ("marine", 180, 420), ("marine", 180, 540)])
    stand_still(c, range(1, 6))
    order(c, {0: (ATTACK, 2)})
    c.step_frame()
    assert c.fired_at[0, 0] == 2
    assert c.hp[0, 1:] == pytest.approx([40.0, 31.0, 37.0, 39.0, 40.0])


def test_mutalisk_bounce_on_armoured_targets_has_the_half_point_floor():
    # Against Ultralisks (armour 1, Large, Normal x1): 9 - 1 = 8; 3 - 1 = 2; 1 - 1 = 0 -> 0.5.
    # U1 (180, 300): gap 80 - 22 - 19 = 39; U2 (180, 360) and U3 (180, 420) 60 apart (> 2 * 17.5).
    c = make([("mutalisk", 100, 300)],
             [("ultralisk", 180, 300), ("ultralisk", 180, 360), ("ultralisk", 180, 420)])
    stand_still(c, range(1, 4))
    order(c, {0: (ATTACK, 1)})
    c.step_frame()
    assert c.hp[0, 1:] == pytest.approx([392.0, 398.0, 399.5], abs=1e-4)


# ----------------------------------------------------------------------------- transports
def _load_tank(batch=1):
    # Dropship D (100, 100), Tank T (200, 100), Ultralisk U far away at (900, 100) on a 1024 map.
    # D flies to T at 5.47 px per frame: after 14 frames (frames 0..13) it is 100 - 14 * 5.47 = 23.42
    # <= 24 px (LOAD_REACH) away (after 13 it was 28.89). Frame 14 sees it in reach and starts the
    # 12-frame load (busy = 12); busy reaches 0 in frame 14 + 12 = 26, which puts T aboard.
    c = make([("dropship", 100, 100), ("siege_tank", 200, 100)], [("ultralisk", 900, 100)], width=1024,
             batch=batch)
    order(c, {0: (LOAD, 1), 1: (HOLD, -1), 2: (ATTACK, 1)})
    return c


def test_dropship_loads_a_tank_which_then_cannot_be_targeted():
    assert LOAD_FRAMES == 12 and LOAD_REACH == 24.0
    c = _load_tank()
    assert c.attackable()[0, 2, 1]  # before: the Ultralisk can attack the Tank
    c.advance(14)
    assert c.pos[0, 0, 0] == pytest.approx(100 + 14 * 5.47, abs=1e-3)
    assert c.busy[0, 0] == 0  # not yet: reach is seen at the start of frame 14
    c.advance(26 - 14)  # frames 14..25
    assert c.carrier[0, 1] == -1 and c.busy[0, 0] == 1
    assert c.pos[0, 0, 0] == pytest.approx(100 + 14 * 5.47, abs=1e-3)  # hovering while it loads
    c.step_frame()  # frame 26
    assert c.carrier[0, 1] == 0
    assert not c.on_map[0, 1] and c.alive[0, 1]
    assert not c.attackable()[0, 2, 1]
    assert c.order[0, 0] == IDLE and c.target[0, 0] == -1  # the LOAD order ends with the load
    # The Ultralisk's attack order has lost its target: it stops, targets nothing, never hits the Tank.
    c.step_frame()
    assert c.target[0, 2] == -1 and c.order[0, 2] == IDLE
    u_pos = c.pos[0, 2].copy()
    c.advance(60)
    assert (c.pos[0, 2] == u_pos).all()
    assert c.hp[0, 1] == 150.0
    assert (c.pos[0, 1] == c.pos[0, 0]).all()  # the rider is where its transport is


def test_dropship_unloads_after_unload_frames():
    # After the load (27 frames), UNLOAD sets busy = 16; the Tank is back in the 16th frame, 12 px to
    # the Dropship's left (the first rider's side), idle, and can be targeted again.
    assert UNLOAD_FRAMES == 16
    c = _load_tank()
    c.advance(27)
    assert c.carrier[0, 1] == 0
    order(c, {0: (UNLOAD, -1)})
    c.advance(UNLOAD_FRAMES - 1)
    assert c.carrier[0, 1] == 0
    c.step_frame()
    assert c.carrier[0, 1] == -1 and c.on_map[0, 1]
    assert c.pos[0, 1].tolist() == pytest.approx([c.pos[0, 0, 0] - 12.0, c.pos[0, 0, 1]])
    assert c.attackable()[0, 2, 1]


def test_riders_step_off_to_either_side_counted_per_transport():
    # Two combats unload in the same frame: each one's single rider steps off to the left (x - 12),
    # whatever the other combat does.
    c = _load_tank(batch=2)
    c.advance(27)
    assert (c.carrier[:, 1] == 0).all()
    order(c, {0: (UNLOAD, -1)})
    c.advance(UNLOAD_FRAMES)
    assert c.pos[:, 1, 0].tolist() == pytest.approx((c.pos[:, 0, 0] - 12.0).tolist())
    # Two Tanks in one Dropship: they step off 12 px to the left and right, 24 px apart, and in the same
    # frame the push-apart separates them to the sum of their radii, 16 + 16 = 32: x - 16 and x + 16.
    c = make([("dropship", 300, 300), ("siege_tank", 300, 300), ("siege_tank", 300, 300)],
             [("marine", 900, 600)], width=1024)
    c.carrier[0, 1:3] = 0
    order(c, {0: (UNLOAD, -1), 3: (HOLD, -1)})
    c.advance(UNLOAD_FRAMES)
    assert (c.carrier[0, 1:3] == -1).all()
    assert c.pos[0, 1:3, 0].tolist() == pytest.approx([300 - 16.0, 300 + 16.0])


def test_riders_die_with_their_transport():
    # Load the Tank, then an enemy Marine shoots the Dropship, left with 5 hp: 6 - 1 armour = 5 -> dead,
    # and the Tank inside (150 hp, untouched) dies with it.
    c = make([("dropship", 100, 100), ("siege_tank", 200, 100)], [("marine", 300, 300)])
    order(c, {0: (LOAD, 1), 1: (HOLD, -1), 2: (HOLD, -1)})
    c.advance(27)
    assert c.carrier[0, 1] == 0
    c.hp[0, 0] = 5.0
    order(c, {2: (ATTACK, 0)})
    for _ in range(60):
        c.step_frame()
        if not c.alive[0, 0]:
            break
    assert not c.alive[0, 0]
    assert not c.alive[0, 1] and c.hp[0, 1] == 0 and c.carrier[0, 1] == -1


# ----------------------------------------------------------------------------- geometry
def test_ground_units_spawned_on_one_point_are_pushed_apart():
    # Three Marines on one point (spacing 0). Radius = (17 + 20) / 4 = 9.25, so two Marines need
    # centres 18.5 apart. Coincident centres are pushed along x by unit order: each unit moves half
    # the overlap of every pair, 9.25 px per pair, so they end at x = 300 - 18.5, 300, 300 + 18.5.
    c = make([("marine", 300, 300, 3)], [("zergling", 600, 600)])
    order(c, {3: (HOLD, -1)})
    c.advance(3)
    x = np.sort(c.pos[0, :3, 0])
    assert x == pytest.approx([281.5, 300.0, 318.5])
    d = np.linalg.norm(c.pos[0, :3, None] - c.pos[0, None, :3], axis=-1)
    assert (d[np.triu_indices(3, 1)] >= 18.5 - 1e-4).all()


def test_push_apart_reaches_the_radii_for_a_crowd():
    # Eight Marines on one point settle at least 2 * 9.25 = 18.5 apart (checked with 0.1 px slack).
    c = make([("marine", 300, 300, 8)], [("zergling", 600, 600)])
    order(c, {8: (HOLD, -1)})
    c.advance(10)
    d = np.linalg.norm(c.pos[0, :8, None] - c.pos[0, None, :8], axis=-1)
    assert d[np.triu_indices(8, 1)].min() >= 18.5 - 0.1


def test_air_units_overlap_freely():
    # Two Wraiths on one point stay there, and a Marine under them is not pushed either.
    c = make([("wraith", 300, 300, 2), ("marine", 300, 300)], [("zergling", 600, 600)])
    order(c, {3: (HOLD, -1)})
    c.advance(5)
    assert c.pos[0, :3].tolist() == [[300.0, 300.0]] * 3


def test_units_stay_inside_the_map():
    # Spawned on the corner (0, 0), a Marine's centre is clipped to its half box (8.5, 10); ordered to
    # (-100, 800) on a 640 x 640 map it ends at (8.5, 640 - 10). Four Marines pushed apart on the
    # corner stay within the bounds too.
    c = make([("marine", 0, 0), ("marine", 0, 0, 4)], [("zergling", 600, 600)])
    assert c.pos[0, 0].tolist() == [8.5, 10.0]
    cmd = Commands.noop(1, c.n_units)
    cmd.order[0, 0], cmd.point[0, 0] = MOVE, (-100.0, 800.0)
    cmd.order[0, 5] = HOLD
    c.command(cmd)
    for _ in range(200):
        c.step_frame()
        assert (c.pos[0, :5] >= [8.5, 10.0]).all() and (c.pos[0, :5] <= [640 - 8.5, 640 - 10.0]).all()
    assert c.pos[0, 0].tolist() == [8.5, 630.0]


@pytest.mark.parametrize(("dx", "dy", "fires"),
                         [(128, 0, True), (129, 0, False), (75, 100, True), (78, 104, False)])
def test_range_is_measured_between_bounding_boxes(dx, dy, fires):
    # Marine at (100, 100), Zergling's box edge (dx, dy) px away from the Marine's box: its centre is at
    # 100 + 8.5 + 8 + dx, 100 + 10 + 8 + dy. Gap 128 -> fires in frame 0; gap 129 -> not (it steps
    # closer instead). Diagonal: |(75, 100)| = 125 -> fires; |(78, 104)| = 130 -> not.
    # (Centre to centre, 128 would already be out of reach.)
    c = make([("marine", 100, 100)], [("zergling", 100 + 16.5 + dx, 100 + 18 + dy)])
    order(c, {0: (ATTACK, 1), 1: (HOLD, -1)})
    c.step_frame()
    assert (c.fired_at[0, 0] == 1) == fires
    assert (c.hp[0, 1] == 35 - 6) == fires
    assert (c.pos[0, 0].tolist() != [100.0, 100.0]) == (not fires)  # out of range, it moves in


@pytest.mark.parametrize("cargo", ["enemy", "sieged", "full"])
def test_a_load_order_that_cannot_be_carried_out_ends_at_once(cargo):
    # LOAD aimed at an enemy Marine, at a sieged Tank, or at a third Tank when two (4 + 4 slots) fill
    # the Dropship's 8: the order ends (IDLE) in the first frame and the Dropship stays where it is.
    ours = [("dropship", 100, 100), ("siege_tank", 200, 100), ("siege_tank", 300, 300),
            ("siege_tank", 300, 400)]
    c = make(ours, [("marine", 200, 200)], width=1024)
    order(c, {u: (HOLD, -1) for u in range(1, 5)})
    if cargo == "full":
        c.carrier[0, 2] = c.carrier[0, 3] = 0  # two Tanks already aboard
    if cargo == "sieged":
        c.sieged[0, 1] = True
    order(c, {0: (LOAD, 4 if cargo == "enemy" else 1)})
    start = c.pos[0, 0].copy()
    c.step_frame()
    assert c.order[0, 0] == IDLE
    c.advance(30)
    assert (c.pos[0, 0] == start).all()
    assert c.carrier[0, 1] == -1
