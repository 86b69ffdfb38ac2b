"""The batched Brood War combat engine: ``B`` independent combats advanced frame by frame.

Every state array has the combat axis first and the unit axis second, ``(B, U, ...)``; units are
ordered ours first, then the enemy's. A frame is a fixed sequence of array operations with no
Python loop over combats or units:

1. timers: weapon cooldowns count down; siege, load and unload transitions complete;
2. geometry: centre and bounding-box (edge-to-edge) distances between all pairs of units;
3. ground units that overlap are pushed apart; air units fly over everything;
4. targets: units with an automatic order (idle, attack-move, hold) acquire the closest enemy in
   range and keep it while it lives;
5. fire: a unit whose target is within weapon range and whose cooldown is zero fires; all hits of
   the frame are resolved together (shields, then armour, then size, then the 0.5 minimum), in
   attacker order for hits on the same target, plus the Zealot's second hit, the Mutalisk's
   bounces and Siege Tank splash (own units included);
6. movement: units that did not fire move toward their target or their ordered point at their
   speed, within the map;
7. deaths: units at zero hit points die, and so does the cargo of a dead transport.

Mechanics left out, on purpose: acceleration and turning, attack animations and projectile
flight time, vision and fog of war (units see the whole map), pathing around terrain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from combat import kernels, rng
from combat.scenarios import Scenario
from combat.units import COOLDOWN_JITTER, SIZE_MULTIPLIER, TYPE_INDEX, UNIT_TYPES, UnitType, Weapon

# Orders a unit can hold. NOOP in a command keeps the unit's current order.
NOOP, IDLE, MOVE, ATTACK, ATTACK_MOVE, HOLD, LOAD, UNLOAD, SIEGE, UNSIEGE = range(-1, 9)
ORDER_NAMES = ("idle", "move", "attack", "attack_move", "hold", "load", "unload", "siege", "unsiege")
_AUTO_TARGET = (IDLE, ATTACK_MOVE, HOLD)


def order_in(order: np.ndarray, codes: tuple[int, ...]) -> np.ndarray:
    """``order_in(order, codes)`` for order codes, by table lookup (much faster on small ints)."""
    table = np.zeros(len(ORDER_NAMES) + 1, bool)
    table[np.asarray(codes) + 1] = True
    return table[order + 1]

# Transitions that take time (the unit can neither move nor fire meanwhile).
_NONE, _LOADING, _UNLOADING, _SIEGING, _UNSIEGING = range(5)
LOAD_FRAMES = 12  # chosen: a short pick-up, as a Dropship hovering over a Tank takes in the game
UNLOAD_FRAMES = 16  # chosen
LOAD_REACH = 24.0  # px between centres at which a transport can pick a unit up (chosen)

GUARD_SCAN_FRAMES = 15  # an idle unit looks for targets once every 15 frames, from a random phase [bwapi AI]

_INF = np.float32(np.inf)
_TARGET_CODES = np.array([IDLE, ATTACK, ATTACK_MOVE, HOLD], np.int64)


@dataclass
class Commands:
    """Orders for every unit of a batch; ``order == NOOP`` leaves a unit's current order alone."""

    order: np.ndarray  # (B, U) int8, one of the order codes
    target: np.ndarray  # (B, U) int16, a unit index (ATTACK: the enemy; LOAD: the cargo), else -1
    point: np.ndarray  # (B, U, 2) float32, px (MOVE, ATTACK_MOVE)

    @classmethod
    def noop(cls, batch: int, units: int) -> Commands:
        return cls(np.full((batch, units), NOOP, np.int8), np.full((batch, units), -1, np.int16),
                   np.zeros((batch, units, 2), np.float32))


class UnitTable:
    """Per-unit constants of one scenario, laid out as arrays for the engine.

    Weapon values are per (mode, attacker, victim), mode 1 being siege mode, because which weapon
    hits a unit depends on whether it flies, and a Siege Tank's weapon on its mode.
    """

    def __init__(self, names: tuple[str, ...], n_ours: int):
        types = [UNIT_TYPES[n] for n in names]
        self.n_units = n = len(types)
        self.team = np.array([0] * n_ours + [1] * (n - n_ours), np.int8)
        self.has_siege = any(t.siege_type for t in types)
        modes = [types, [UNIT_TYPES[t.siege_type] if t.siege_type else t for t in types]]
        if not self.has_siege:
            modes = modes[:1]
        self.type_index = np.array([[TYPE_INDEX[t.name] for t in m] for m in modes], np.int16)  # (M, U)
        f32 = np.float32
        self.hp = np.array([t.hp for t in types], f32)
        self.shield = np.array([t.shield for t in types], f32)
        self.armor = np.array([t.armor for t in types], f32)
        self.size = np.array([t.size for t in types], np.int8)
        self.is_air = np.array([t.is_air for t in types])
        self.half = np.array([[t.width / 2, t.height / 2] for t in types], f32)  # (U, 2)
        self.radius = np.array([(t.width + t.height) / 4 for t in types], f32)
        self.cargo_size = np.array([t.cargo_size for t in types], np.int8)
        self.capacity = np.array([t.cargo_capacity for t in types], np.int8)
        self.siege_frames = np.array([t.siege_frames for t in types], np.int16)
        self.can_siege = np.array([t.siege_type is not None for t in types]) & (np.array([t.speed for t in types]) > 0)
        self.speed = np.array([[t.speed for t in m] for m in modes], f32)  # (M, U)
        self.acquire = np.array([[t.acquire for t in m] for m in modes], f32)
        self.has_shields = bool((self.shield > 0).any())

        enemy = self.team[:, None] != self.team[None, :]
        shape = (len(modes), n, n)
        self.can_attack = np.zeros(shape, bool)  # an enemy this unit has a weapon for
        self.damage = np.zeros(shape, f32)
        self.mult = np.ones(shape, f32)
        self.max_range = np.zeros(shape, f32)
        self.min_range = np.zeros(shape, f32)
        self.cooldown = np.zeros(shape, np.int16)
        self.hits = np.ones(shape, np.int8)
        self.weapons: list[list[list[Weapon | None]]] = []
        for m, mtypes in enumerate(modes):
            rows = []
            for a, at in enumerate(mtypes):
                row = [self._weapon(at, v) for v in types]
                rows.append(row)
                for v, w in enumerate(row):
                    if w is None:
                        continue
                    self.can_attack[m, a, v] = enemy[a, v]
                    self.damage[m, a, v] = w.damage
                    self.mult[m, a, v] = SIZE_MULTIPLIER[w.damage_type][types[v].size]
                    self.max_range[m, a, v] = w.max_range
                    self.min_range[m, a, v] = w.min_range
                    self.cooldown[m, a, v] = w.cooldown
                    self.hits[m, a, v] = w.hits
            self.weapons.append(rows)
        # Mutalisk bounce and siege splash, per (mode, attacker); both kinds are rare, so the
        # engine only runs their code when a scenario has them.
        self.bounce = [[(w.bounce, w.bounce_radius) if (w := self._any_weapon(t)) and w.bounce else None
                        for t in m] for m in modes]
        self.splash = [[w.splash if (w := self._any_weapon(t)) and w.splash else None for t in m] for m in modes]
        self.has_bounce = any(x for m in self.bounce for x in m)
        self.has_splash = any(x for m in self.splash for x in m)
        self.max_hits = int(self.hits.max())

    @staticmethod
    def _weapon(attacker: UnitType, victim: UnitType) -> Weapon | None:
        return attacker.air if victim.is_air else attacker.ground

    @staticmethod
    def _any_weapon(t: UnitType) -> Weapon | None:
        return t.ground or t.air


class Combat:
    """The state of ``batch`` independent combats of one scenario and the frame that advances them."""

    def __init__(self, scenario: Scenario, batch: int):
        if batch < 1:
            raise ValueError(f"batch size must be at least 1, got {batch}")
        self.scenario = scenario
        self.batch = batch
        self.table = table = UnitTable(scenario.unit_names, scenario.n_ours)
        self.n_units = u = table.n_units
        self.spawn_offsets, self.spawn_jitter = _spawn_layout(scenario)
        self.bounds_low = table.half  # (U, 2): a unit's centre stays this far inside the map
        self.bounds_high = np.array([scenario.width, scenario.height], np.float32) - table.half
        b = batch
        self.seed = np.zeros(b, np.int64)
        self.frame = np.zeros(b, np.int64)  # frames since the combat's start
        self.pos = np.zeros((b, u, 2), np.float32)
        self.hp = np.zeros((b, u), np.float32)
        self.shield = np.zeros((b, u), np.float32)
        self.alive = np.zeros((b, u), bool)
        self.cooldown = np.zeros((b, u), np.int16)
        self.order = np.zeros((b, u), np.int8)
        self.target = np.full((b, u), -1, np.int16)
        self.point = np.zeros((b, u, 2), np.float32)
        self.sieged = np.zeros((b, u), bool)
        self.busy = np.zeros((b, u), np.int16)  # frames left of a transition
        self.pending = np.zeros((b, u), np.int8)  # which transition
        self.carrier = np.full((b, u), -1, np.int16)  # the transport a unit rides in, else -1
        self.last_attacker = np.full((b, u), -1, np.int16)  # who hit this unit last
        self.since_hit = np.full((b, u), 10_000, np.int32)  # frames since that hit
        self.fired_at = np.full((b, u), -1, np.int16)  # target of a shot this frame
        self.step_shots = np.full((b, u), -1, np.int16)  # last target shot at during advance() (pictures)
        self.scan_phase = np.zeros((b, u), np.int16)  # when in the guard cycle an idle unit scans
        self._geometry = None  # cache of geometry(), dropped whenever a unit moves
        self._geometry_pos = None
        self._rows = np.arange(b)[:, None]
        self._cols = np.arange(u)[None, :]

    # ---------------------------------------------------------------- reset
    def reset(self, index: np.ndarray, seed: np.ndarray) -> None:
        """Start new combats in the batch slots ``index``, each from its own seed (its random key)."""
        index = np.asarray(index, np.int64)
        if index.size == 0:
            return
        t = self.table
        self.seed[index] = seed
        self.frame[index] = 0
        units = np.arange(self.n_units)
        noise = np.stack([rng.uniform(self.seed[index, None], units, 1),
                          rng.uniform(self.seed[index, None], units, 2)], axis=-1)
        jitter = (noise * 2 - 1).astype(np.float32) * self.spawn_jitter[None, :, None]
        self.pos[index] = np.clip(self.spawn_offsets + jitter, self.bounds_low, self.bounds_high)
        self._geometry = None
        self.hp[index] = t.hp
        self.shield[index] = t.shield
        self.alive[index] = True
        for arr, value in ((self.cooldown, 0), (self.order, IDLE), (self.target, -1), (self.sieged, False),
                           (self.busy, 0), (self.pending, _NONE), (self.carrier, -1),
                           (self.last_attacker, -1), (self.since_hit, 10_000), (self.fired_at, -1),
                           (self.step_shots, -1)):
            arr[index] = value
        self.point[index] = self.pos[index]

    # ---------------------------------------------------------------- views
    @property
    def mode(self) -> np.ndarray:
        """(B, U) weapon/speed mode: 1 for a sieged tank, else 0."""
        return self.sieged.astype(np.int8) if self.table.has_siege else np.zeros(self.alive.shape, np.int8)

    @property
    def on_map(self) -> np.ndarray:
        """(B, U) alive and not riding in a transport: can act and be targeted."""
        return self.alive & (self.carrier < 0)

    def by_mode(self, arr: np.ndarray, mode: np.ndarray) -> np.ndarray:
        """``arr[mode, unit, ...]`` for every (combat, unit); (1, U, ...) when no unit changes mode."""
        return arr[0][None] if not self.table.has_siege else arr[mode, self._cols]

    def pick(self, arr: np.ndarray, mode: np.ndarray, other: np.ndarray) -> np.ndarray:
        """``arr[mode, unit, other[b, unit]]`` for a (mode, unit, unit) table, as (B, U)."""
        return arr[0][self._cols, other] if not self.table.has_siege else arr[mode, self._cols, other]

    def type_index(self) -> np.ndarray:
        """(B, U) index into ``units.TYPE_NAMES`` (sieged tanks have their own type)."""
        return self.table.type_index[self.mode, self._cols]

    def team_alive(self, team: int) -> np.ndarray:
        """(B,) whether any unit of ``team`` still lives."""
        return self.alive[:, self.table.team == team].any(axis=1)

    def geometry(self):
        """Pairwise (B, U, U) centre offsets dx, dy (from row unit to column unit), centre and edge distances.

        Cached until a unit moves, so the policies, the observations and the next frame share it.
        """
        if self._geometry is None or not np.array_equal(self._geometry_pos, self.pos):
            self._geometry_pos = self.pos.copy()
            self._geometry = kernels.pairwise(self.pos, self.table.half)
        return self._geometry

    def attackable(self) -> np.ndarray:
        """(B, U, U) whether row unit has a weapon for column unit, an enemy on the map."""
        return self.by_mode(self.table.can_attack, self.mode) & self.on_map[:, None, :]

    # ---------------------------------------------------------------- commands
    def command(self, cmd: Commands) -> None:
        """Give orders; orders to dead units, riders and units in a transition are ignored."""
        t = self.table
        give = (cmd.order != NOOP) & self.on_map & (self.busy == 0)
        if not give.any():
            return
        order = np.where(give, cmd.order, self.order).astype(np.int8)
        target = np.where(give, cmd.target, self.target).astype(np.int16)
        # An order that does not aim at a unit clears the target so that automatic orders acquire anew.
        target = np.where(give & ~order_in(cmd.order, (ATTACK, LOAD)), -1, target)
        self.point = np.where(give[..., None], cmd.point, self.point)
        siege = give & (cmd.order == SIEGE) & t.can_siege & ~self.sieged
        unsiege = give & (cmd.order == UNSIEGE) & self.sieged
        cargo_count = self._cargo_count()
        unload = give & (cmd.order == UNLOAD) & (cargo_count > 0)
        for mask, kind, frames in ((siege, _SIEGING, t.siege_frames), (unsiege, _UNSIEGING, t.siege_frames),
                                   (unload, _UNLOADING, UNLOAD_FRAMES)):
            self.busy = np.where(mask, frames, self.busy).astype(np.int16)
            self.pending = np.where(mask, kind, self.pending).astype(np.int8)
        instant = give & order_in(cmd.order, (SIEGE, UNSIEGE, UNLOAD))
        order[instant] = IDLE
        self.order, self.target = order, target

    def _cargo_count(self) -> np.ndarray:
        """(B, U) cargo slots in use in each transport."""
        rides = self.alive & (self.carrier >= 0)
        b, u = np.nonzero(rides)
        used = np.zeros(self.alive.shape, np.int32)
        np.add.at(used, (b, self.carrier[b, u]), self.table.cargo_size[u])
        return used

    # ---------------------------------------------------------------- the frame
    def advance(self, frames: int, running: np.ndarray | None = None) -> None:
        """Advance ``frames`` frames; ``step_shots`` then holds each unit's last shot over them."""
        self.step_shots.fill(-1)
        for _ in range(frames):
            self.step_frame(running)

    def step_frame(self, running: np.ndarray | None = None) -> None:
        """Advance every combat in the batch by one frame (``running`` masks combats that are over)."""
        t = self.table
        self.fired_at.fill(-1)
        np.subtract(self.cooldown, 1, out=self.cooldown, where=self.cooldown > 0)
        self.since_hit += 1
        if t.has_siege or t.capacity.any():
            self._transitions()
        mode = self.mode
        on_map = self.on_map
        dx, dy, centre, edge = self.geometry()
        self._push_apart(dx, dy, centre, on_map if running is None else on_map & running[:, None], mode)

        attackable = self.by_mode(t.can_attack, mode) & on_map[:, None, :]
        has_target, in_range = kernels.update_targets(
            self.order, self.target, edge, attackable, mode, t.max_range, t.min_range, t.acquire, self.frame,
            self.scan_phase, GUARD_SCAN_FRAMES, _TARGET_CODES)
        target = np.maximum(self.target, 0)
        free = on_map & (self.busy == 0)
        if running is not None:
            free &= running[:, None]
        fire = free & in_range & (self.cooldown == 0)
        if fire.any():
            self._fire(fire, target, mode, centre, attackable)
        self._move(free & ~in_range, has_target, target, mode, centre)
        self._die()
        self.frame += 1 if running is None else running

    def _transitions(self) -> None:
        """Count down siege, load and unload transitions and complete those that end now."""
        ticking = self.busy > 0
        if not ticking.any():
            return
        self.busy = np.where(ticking, self.busy - 1, 0).astype(np.int16)
        done = ticking & (self.busy == 0)
        kind = np.where(done, self.pending, _NONE)
        self.sieged = np.where(kind == _SIEGING, True, np.where(kind == _UNSIEGING, False, self.sieged))
        loading = (kind == _LOADING) & self.alive
        if loading.any():
            b, u = np.nonzero(loading)
            cargo = self.target[b, u]
            ok = (cargo >= 0) & self.alive[b, cargo] & (self.carrier[b, cargo] < 0) & ~self.sieged[b, cargo]
            self.carrier[b[ok], cargo[ok]] = u[ok]
            self.target[b, u] = -1
            self.order[b, u] = IDLE
        unloading = (kind == _UNLOADING) & self.alive
        if unloading.any():
            rides = self.carrier >= 0
            leaving = rides & unloading[self._rows, np.maximum(self.carrier, 0)]
            b, u = np.nonzero(leaving)
            # Riders step off to either side, alternating among the riders of each transport (counted
            # within the combat, so that a combat does not depend on the others of its batch).
            ship = np.maximum(self.carrier, 0)
            mates = leaving[:, :, None] & leaving[:, None, :] & (ship[:, :, None] == ship[:, None, :])
            rank = np.tril(mates, -1).sum(-1)[b, u]  # riders of the same transport before this one
            slot = rank % 2 * 2 - 1
            self.pos[b, u] = self.pos[b, self.carrier[b, u]] + np.stack([slot * 12.0, np.zeros(len(u))], -1)
            self.carrier[b, u] = -1
            self._geometry = None
            self.order[b, u] = IDLE
            self.point[b, u] = self.pos[b, u]
            self.target[b, u] = -1
        self.pending = np.where(done, _NONE, self.pending).astype(np.int8)

    def _push_apart(self, dx, dy, centre, on_map, mode) -> None:
        """Separate overlapping ground units: each moves half the overlap away from the other."""
        t = self.table
        obstacle = on_map & ~t.is_air
        movable = obstacle & (self.by_mode(t.speed, mode) > 0)
        if kernels.push_apart(self.pos, dx, dy, centre, t.radius, movable, obstacle):
            np.clip(self.pos, self.bounds_low, self.bounds_high, out=self.pos)
            self._geometry = None

    def _fire(self, fire, target, mode, centre, attackable) -> None:
        t = self.table
        b, a = np.nonzero(fire)
        v = target[b, a].astype(np.int64)
        m = mode[b, a]
        self.fired_at[b, a] = v
        self.step_shots[b, a] = v
        jitter = np.asarray(COOLDOWN_JITTER)[
            (rng.hash64(self.seed[b], self.frame[b], a, 7) % len(COOLDOWN_JITTER)).astype(np.int64)]
        self.cooldown[b, a] = t.cooldown[m, a, v] + jitter
        self.last_attacker[b, v] = a
        self.since_hit[b, v] = 0
        damage = t.damage[m, a, v]
        splash = np.zeros(len(a), bool)
        if t.has_splash:
            splash = np.array([t.splash[mi][ai] is not None for mi, ai in zip(m, a, strict=True)], bool)
        direct = ~splash
        for k in range(t.max_hits):  # the Zealot's two hits are two hits
            one = direct & (t.hits[m, a, v] > k)
            self._apply_hits(b[one], a[one], v[one], damage[one], t.mult[m[one], a[one], v[one]])
        if t.has_bounce:
            self._bounce(b, a, v, m, damage, centre, attackable)
        if splash.any():
            self._splash(b[splash], a[splash], v[splash], m[splash], damage[splash])

    def _bounce(self, b, a, v, m, damage, centre, attackable) -> None:
        """Mutalisk glaive: up to two more enemies, each the closest to the last one hit, within range."""
        t = self.table
        spec = [t.bounce[mi][ai] for mi, ai in zip(m, a, strict=True)]
        sel = np.array([s is not None for s in spec], bool)
        if not sel.any():
            return
        b, a, v, m, damage = b[sel], a[sel], v[sel], m[sel], damage[sel]
        fractions = [s for s in spec if s is not None]
        hit = np.zeros((len(a), self.n_units), bool)
        hit[np.arange(len(a)), v] = True
        last = v
        for k in range(max(len(f[0]) for f in fractions)):
            frac = np.array([f[0][k] if k < len(f[0]) else 0.0 for f in fractions], np.float32)
            radius = np.array([f[1] for f in fractions], np.float32)
            ok = attackable[b, a] & ~hit & (centre[b, last] <= radius[:, None])
            dist = np.where(ok, centre[b, last], _INF)
            nxt = dist.argmin(axis=1)
            found = ok[np.arange(len(a)), nxt] & (frac > 0)
            self._apply_hits(b[found], a[found], nxt[found], damage[found] * frac[found],
                             t.mult[m[found], a[found], nxt[found]])
            hit[np.arange(len(a))[found], nxt[found]] = True
            last = np.where(found, nxt, last)

    def _splash(self, b, a, v, m, damage) -> None:
        """Siege Tank shells: every ground unit near the impact, own units included, by ring."""
        t = self.table
        rings = [t.splash[mi][ai] for mi, ai in zip(m, a, strict=True)]
        impact = self.pos[b, v]  # (n, 2)
        gap = np.maximum(np.abs(self.pos[b] - impact[:, None, :]) - t.half[None], 0)
        dist = np.sqrt((gap ** 2).sum(-1))  # impact point to each unit's box, (n, U)
        frac = np.zeros(dist.shape, np.float32)
        for i, ring in enumerate(rings):  # rings per shooter: a handful of tanks at most
            for radius, f in reversed(ring):
                frac[i] = np.where(dist[i] <= radius, f, frac[i])
        victims = self.on_map[b] & ~t.is_air[None, :]
        victims[np.arange(len(a)), a] = False  # the shooter itself is never hit
        frac *= victims
        frac[np.arange(len(a)), v] = 1.0  # the target takes the full shell
        i, u = np.nonzero(frac)
        self._apply_hits(b[i], a[i], u, damage[i] * frac[i, u], t.mult[m[i], a[i], u])

    def _apply_hits(self, b, a, v, raw, mult) -> None:
        """Resolve one hit per (b, a, v) triple: shields first, then armour and size, then the 0.5 floor.

        Hits on the same unit in the same frame are taken in attacker order, so the shield that
        one hit leaves is what the next one meets.
        """
        if len(b) == 0:
            return
        t = self.table
        u = self.n_units
        key = b.astype(np.int64) * u + v
        raw = raw.astype(np.float32)
        absorbed = np.zeros_like(raw)
        if t.has_shields:
            order = np.lexsort((a, key))
            key_s, raw_s = key[order], raw[order]
            total = np.cumsum(raw_s)
            first = np.r_[True, key_s[1:] != key_s[:-1]]
            start = np.maximum.accumulate(np.where(first, np.arange(len(key_s)), 0))
            before = total - raw_s - (total[start] - raw_s[start])  # shield met by earlier hits
            shield = self.shield.reshape(-1)[key_s]
            taken = np.minimum(shield, before + raw_s) - np.minimum(shield, before)
            absorbed[order] = np.maximum(taken, 0)
        passed = raw - absorbed
        hp_damage = np.maximum(passed - t.armor[v], 0) * mult
        hp_damage = np.where(absorbed > 0, hp_damage, np.maximum(hp_damage, 0.5))
        n = self.hp.size
        self.shield.reshape(-1)[:] -= np.bincount(key, absorbed, minlength=n).astype(np.float32)
        self.hp.reshape(-1)[:] -= np.bincount(key, hp_damage, minlength=n).astype(np.float32)

    def _move(self, may_move, has_target, target, mode, centre) -> None:
        t = self.table
        order = self.order
        chase = has_target & (order != HOLD)
        fetch = (order == LOAD) & (self.target >= 0)  # a transport on a LOAD order flies to its cargo
        goal = np.where((chase | fetch)[..., None], self.pos[self._rows, target], self.point)
        going = may_move & (chase | (~has_target & order_in(order, (MOVE, ATTACK_MOVE, LOAD))))
        if order.max() >= LOAD:
            self._load_reach(centre)
            order = self.order  # _load_reach ends the LOAD orders it cannot carry out
            going &= (self.busy == 0) & (chase | order_in(order, (MOVE, ATTACK_MOVE, LOAD)))
        speed = self.by_mode(t.speed, mode)
        if self.carrier.max() >= 0:
            going &= self.carrier < 0
        dist = kernels.move_toward(self.pos, goal.astype(np.float32), np.broadcast_to(speed, going.shape),
                                   going, self.bounds_low, self.bounds_high)
        self._geometry = None
        arrived = going & ~chase & (dist <= speed) & order_in(order, (MOVE, ATTACK_MOVE))
        self.order = np.where(arrived, IDLE, order).astype(np.int8)
        if self.carrier.max() >= 0:
            b, u = np.nonzero(self.carrier >= 0)
            self.pos[b, u] = self.pos[b, self.carrier[b, u]]

    def _load_reach(self, centre) -> None:
        """A transport on a LOAD order that reaches its cargo starts loading it."""
        t = self.table
        loading = (self.order == LOAD) & self.on_map & (self.busy == 0)
        if not loading.any():
            return
        cargo = np.maximum(self.target, 0)
        rows, cols = self._rows, self._cols
        ok = (loading & (self.target >= 0) & self.on_map[rows, cargo] & ~self.sieged[rows, cargo]
              & (t.team[cargo] == t.team[cols]) & (t.cargo_size[cargo] > 0)
              & (self._cargo_count() + t.cargo_size[cargo] <= t.capacity[cols]))
        self.order = np.where(loading & ~ok, IDLE, self.order).astype(np.int8)
        reached = ok & (centre[rows, cols, cargo] <= LOAD_REACH)
        self.busy = np.where(reached, LOAD_FRAMES, self.busy).astype(np.int16)
        self.pending = np.where(reached, _LOADING, self.pending).astype(np.int8)
        # The order stays LOAD while loading: it keeps the cargo in ``target`` (an IDLE order would
        # drop it, as a target that is no enemy); the transition ends the order.

    def _die(self) -> None:
        dead = self.alive & (self.hp <= 0)
        if self.carrier.max() >= 0:  # riders die with their transport
            rides = self.carrier >= 0
            dead |= rides & self.alive & dead[self._rows, np.maximum(self.carrier, 0)]
        if dead.any():
            self.alive &= ~dead
            self.hp = np.where(dead, 0.0, self.hp).astype(np.float32)
            self.shield = np.where(dead, 0.0, self.shield).astype(np.float32)
            self.carrier = np.where(dead, -1, self.carrier).astype(np.int16)


def _spawn_layout(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(U, 2) start positions of the units before jitter, and (U,) jitter amplitudes."""
    positions, jitter = [], []
    for facing, team in ((1.0, scenario.ours), (-1.0, scenario.enemy)):
        for g in team.groups:
            k = np.arange(g.count, dtype=np.float32)
            if g.formation == "column":
                off = np.stack([np.zeros_like(k), (k - (g.count - 1) / 2) * g.spacing], -1)
            elif g.formation == "line":
                off = np.stack([(k - (g.count - 1) / 2) * g.spacing, np.zeros_like(k)], -1)
            else:  # grid: columns of up to ceil(sqrt(n)) units
                rows = int(np.ceil(np.sqrt(g.count)))
                col, row = k // rows, k % rows
                off = np.stack([(col - (np.ceil(g.count / rows) - 1) / 2) * g.spacing,
                                (row - (rows - 1) / 2) * g.spacing], -1)
            # A team's formation faces the other (ours look east, the enemy west): a grid fills from
            # its back row, so unit order runs from the rear to the front of the enemy's ranks.
            off[:, 0] *= -facing
            positions.append(off + np.array([g.x, g.y], np.float32))
            jitter.append(np.full(g.count, g.jitter, np.float32))
    return np.concatenate(positions).astype(np.float32), np.concatenate(jitter)
