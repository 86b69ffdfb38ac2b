"""The tactics of the paper's Figures 6-10, measured on a batched combat for team 0 (ours).

A ``TacticsMeter`` watches a ``Combat`` step by step (``before_step`` before the step's commands,
``after_step`` once its frames are played) and sums, per combat, what it sees over each episode;
``result`` gives the metrics over the episodes counted so far. ``METRICS`` says in one line what
each one counts and which figure it stands for; docs/tactics.md says how to read them.

Everything is read from the engine's state at step boundaries (the env's ``frame_skip`` frames
apart), with numpy over the whole batch. A metric that does not apply to a combat (no transports,
fewer than two own ground units, no shot fired) is None, not 0.
"""

from __future__ import annotations

import numpy as np

from combat import kernels
from combat.engine import Combat
from combat.policies import kite_danger
from combat.units import COOLDOWN_JITTER

METRICS = {
    "collisions": "pairs of own ground units overlapping by more than COLLISION_PX at a step's end (the engine "
                  "pushes them apart in the next frame), per episode; Fig. 6: falls with training",
    "collision_rate": "the same pairs per step",
    "hit_and_run": "share of agent-steps in danger with the weapon cooling (hit_and_run's rule) in which the unit "
                   "moved away from its nearest threat; Fig. 7",
    "damage_top_share": "share of the team's damage taken that the most damaged unit took (1/N: spread evenly, "
                        "1: all on one), mean over episodes with damage; Fig. 8: cover attack spreads it",
    "damage_taken": "share of the team's hit points and shields lost, per episode",
    "enemy_switches": "times an enemy shot at another of our units while its previous one still lived, per "
                      "episode; Fig. 8: the enemy drawn from one Dragoon to the next",
    "focus_targets": "distinct enemies among the targets of our units' last volley (shots within a weapon "
                     "cooldown), per step; Fig. 9: few = focus fire",
    "overkill": "share of the damage we shot that went beyond the hit points and shields of the enemies it "
                "killed; Fig. 9: focus fire without overkill keeps it low",
    "loads": "units loaded into our transports per episode; Fig. 10",
    "unloads": "units unloaded from our transports per episode; Fig. 10",
    "rescue_share": "share of the loads whose cargo was hit in the UNDER_ATTACK_FRAMES before its step; Fig. 10: "
                    "the Tank under attack carried away",
}

# The engine pushes overlapping pairs apart half the overlap each; where several press together the pushes
# leave float residues of a fraction of a pixel, while a unit that walks into another overlaps it by part of a
# frame's move (a Marine: 4 px).
COLLISION_PX = 1.0  # (chosen)
UNDER_ATTACK_FRAMES = 24  # a second of game time: longer than an Ultralisk's 15-frame cooldown (chosen)
RETREAT_SHARE = 0.25  # of a step's move away from the threat that counts as moving away: more than a push (chosen)

# per-combat sums over the running episode, columns of TacticsMeter._sums
_SUMS = ("steps", "collisions", "kite_steps", "kite_retreats", "volley_steps", "volley_targets", "shot_damage",
         "overkill_damage", "enemy_switches", "loads", "unloads", "rescues")
_COL = {name: i for i, name in enumerate(_SUMS)}


class TacticsMeter:
    """Sums team 0's tactics over the episodes of a batched ``combat``; ``frame_skip``: frames per step."""

    def __init__(self, combat: Combat, frame_skip: int | None = None):
        self.combat = c = combat
        t = c.table
        self.frame_skip = frame_skip or c.scenario.frame_skip
        self.n = n = c.scenario.n_ours
        b = c.batch
        ground = np.flatnonzero(~t.is_air[:n])
        self._pairs = np.array([(i, j) for k, i in enumerate(ground) for j in ground[k + 1:]], np.int64).reshape(-1, 2)
        # the engine pushes a pair apart when its centres are closer than the sum of their radii
        self._touch = t.radius[self._pairs[:, 0]] + t.radius[self._pairs[:, 1]] - COLLISION_PX
        self._max_health = t.hp[:n] + t.shield[:n]
        self.has_transports = bool((t.capacity[:n] > 0).any())
        # (mode, our unit, victim): the damage of one attack, its weapon's less the victim's armour, times
        # the size factor, at least 0.5 a hit (the engine's rule without shields, which take the damage
        # before armour)
        per_hit = np.maximum(np.maximum(t.damage[:, :n] - t.armor, 0) * t.mult[:, :n], 0.5)
        self._attack_damage = np.where(t.can_attack[:, :n], per_hit * t.hits[:, :n], 0)
        # a volley: what each unit shot within its weapon's cooldown (any mode), in steps
        cooldown = t.cooldown[:, :n].max(axis=(0, 2)) + max(COOLDOWN_JITTER)
        self._volley_steps = np.ceil(cooldown / self.frame_skip).astype(np.int64)
        self._sums = np.zeros((b, len(_SUMS)))
        self._damage = np.zeros((b, n))  # damage taken by each of our units this episode
        self._last_volley = np.full((b, n), -1, np.int64)  # each unit's last target ...
        self._volley_age = np.full((b, n), 1 << 30, np.int64)  # ... and the steps since it shot it
        self._enemy_last = np.full((b, c.n_units - n), -1, np.int64)  # each enemy's last target
        self.episodes = 0
        self._totals = np.zeros(len(_SUMS))
        self._top_shares: list[float] = []
        self._taken: list[float] = []
        self._pre: dict[str, np.ndarray] = {}
        self._final: tuple[np.ndarray, dict[str, np.ndarray]] | None = None
        self._reset_rows = np.zeros(b, bool)

    @classmethod
    def for_env(cls, env) -> TacticsMeter:
        """A meter of ``env``'s combats that also sees how the episodes that ``env`` resets inside its
        step ended (their last step counts too): it listens to the env's resets."""
        meter = cls(env.combat, env.frame_skip)
        env.reset_listeners.append(meter.keep_final)
        return meter

    # ------------------------------------------------------------ watching
    def before_step(self) -> None:
        """Note the state the step starts from (call it before the step's commands)."""
        c = self.combat
        n = self.n
        if self._reset_rows.any():  # combats reset outside a step (env.reset): their new episodes start clean
            self._clear(self._reset_rows)
            self._final = None
        _, _, _, edge = c.geometry()
        threat, run = kite_danger(c, 0)
        step_move = c.by_mode(c.table.speed, c.mode)[:, :n] * self.frame_skip
        run = run[:, :n] & (step_move > 0)  # a sieged Tank cannot run
        nearest = np.where(threat[:, :n], edge[:, :n], np.inf).argmin(2)  # its nearest threat
        away = c.pos[:, :n] - c.pos[c._rows, nearest]
        away /= np.maximum(np.sqrt((away * away).sum(-1, keepdims=True)), 1e-6)
        self._pre = {"pos": c.pos[:, :n].copy(), "run": run, "away": away, "step_move": step_move,
                     "health": c.hp + c.shield, "alive": c.alive.copy()}
        if self.has_transports:
            self._pre |= {"carrier": c.carrier[:, :n].copy(), "since_hit": c.since_hit[:, :n].copy()}

    def after_step(self, done: np.ndarray, counted: np.ndarray | None = None) -> None:
        """Add the step just played; ``done`` (B,) the combats whose episode it ended, of which
        ``counted`` (default: all) enter the metrics."""
        done = np.asarray(done, bool)
        counted = done if counted is None else np.asarray(counted, bool)
        post = self._post_state()
        sums, pre = self._sums, self._pre
        sums[:, _COL["steps"]] += 1
        sums[:, _COL["collisions"]] += self._collisions(post)
        self._hit_and_run(post, sums)
        self._damage += np.maximum(pre["health"][:, : self.n] - (post["hp"] + post["shield"])[:, : self.n], 0)
        self._shots(post, sums)
        if self.has_transports:
            self._transports(post, sums)
        self._count(counted)
        ended = done | self._reset_rows
        if ended.any():
            self._clear(ended)

    # ------------------------------------------------------------ one step's measures
    def _collisions(self, post: dict) -> np.ndarray:
        """(B,) own ground pairs on the map that overlap by more than ``COLLISION_PX``."""
        if not len(self._pairs):
            return np.zeros(self.combat.batch)
        i, j = self._pairs[:, 0], self._pairs[:, 1]
        on_map = post["on_map"]
        return ((post["pair_distance"] < self._touch) & on_map[:, i] & on_map[:, j]).sum(1)

    def _hit_and_run(self, post: dict, sums: np.ndarray) -> None:
        pre = self._pre
        moved = ((post["pos"][:, : self.n] - pre["pos"]) * pre["away"]).sum(-1)
        kiting = pre["run"] & post["on_map"][:, : self.n]
        sums[:, _COL["kite_steps"]] += kiting.sum(1)
        sums[:, _COL["kite_retreats"]] += (kiting & (moved >= RETREAT_SHARE * pre["step_move"])).sum(1)

    def _shots(self, post: dict, sums: np.ndarray) -> None:
        """Volleys and overkill of our shots, target switches of the enemy's."""
        n, c = self.n, self.combat
        shots = post["shots"]
        ours, theirs = shots[:, :n], shots[:, n:]
        fired = ours >= 0
        self._last_volley = np.where(fired, ours, self._last_volley)
        self._volley_age = np.where(fired, 0, self._volley_age + 1)
        volley = np.where((self._volley_age < self._volley_steps) & post["alive"][:, :n], self._last_volley, -1)
        targets = _distinct(volley)
        sums[:, _COL["volley_steps"]] += targets > 0
        sums[:, _COL["volley_targets"]] += targets
        if fired.any():
            self._overkill(post, ours, fired, sums)
        switched = (theirs >= 0) & (self._enemy_last >= 0) & (theirs != self._enemy_last)
        switched &= post["alive"][c._rows, np.maximum(self._enemy_last, 0)]
        sums[:, _COL["enemy_switches"]] += switched.sum(1)
        self._enemy_last = np.where(theirs >= 0, theirs, self._enemy_last)

    def _overkill(self, post: dict, ours: np.ndarray, fired: np.ndarray, sums: np.ndarray) -> None:
        """Damage shot beyond the health of the enemies it killed (``_attack_damage`` a shot); units
        cannot shoot the dead, so all of it is in the frame of the kill."""
        c = self.combat
        u = c.n_units
        target = np.maximum(ours, 0)
        damage = np.where(fired, self._attack_damage[c.mode[:, : self.n], np.arange(self.n), target], 0)
        key = (c._rows * u + target)[fired]
        received = np.bincount(key, damage[fired], minlength=c.batch * u).reshape(c.batch, u)
        killed = self._pre["alive"] & ~post["alive"]
        sums[:, _COL["shot_damage"]] += damage.sum(1)
        sums[:, _COL["overkill_damage"]] += np.where(killed, np.maximum(received - self._pre["health"], 0), 0).sum(1)

    def _transports(self, post: dict, sums: np.ndarray) -> None:
        pre = self._pre
        before, after = pre["carrier"], post["carrier"][:, : self.n]
        alive = post["alive"][:, : self.n]
        loaded = (before < 0) & (after >= 0) & alive
        sums[:, _COL["loads"]] += loaded.sum(1)
        sums[:, _COL["unloads"]] += ((before >= 0) & (after < 0) & alive).sum(1)
        sums[:, _COL["rescues"]] += (loaded & (pre["since_hit"] <= UNDER_ATTACK_FRAMES)).sum(1)

    # ------------------------------------------------------------ episodes
    def keep_final(self, index: np.ndarray) -> None:
        """Keep the final state of the combats ``index`` that are about to be reset."""
        index = np.asarray(index, np.int64)
        c = self.combat
        kept = {"pos": c.pos[index].copy(), "alive": c.alive[index].copy(), "carrier": c.carrier[index].copy(),
                "hp": c.hp[index].copy(), "shield": c.shield[index].copy(), "shots": c.step_shots[index].copy()}
        self._final = (index, kept)
        self._reset_rows[index] = True

    def _post_state(self) -> dict[str, np.ndarray]:
        """The state the step ended in: the combat's, with the final state of those reset since."""
        c = self.combat
        i, j = self._pairs[:, 0], self._pairs[:, 1]
        # the env's observation has computed the geometry of where the step ended (but in combats reset since)
        post = {"pos": c.pos, "alive": c.alive, "carrier": c.carrier, "hp": c.hp, "shield": c.shield,
                "shots": c.step_shots, "pair_distance": c.geometry()[2][:, i, j]}
        if self._final is not None:
            index, kept = self._final
            post = {k: v.copy() for k, v in post.items()}
            for k, v in kept.items():
                post[k][index] = v
            post["pair_distance"][index] = kernels.pairwise(kept["pos"], c.table.half)[2][:, i, j]
            self._final = None
        post["on_map"] = post["alive"] & (post["carrier"] < 0)
        return post

    def _count(self, counted: np.ndarray) -> None:
        """Add the episodes that the combats ``counted`` (B,) have just finished to the metrics."""
        rows = np.flatnonzero(counted)
        if not rows.size:
            return
        self.episodes += rows.size
        self._totals += self._sums[rows].sum(0)
        damage = self._damage[rows]
        total = damage.sum(1)
        self._taken += list(total / self._max_health.sum())
        if self.n > 1:
            self._top_shares += list(damage.max(1)[total > 0] / total[total > 0])

    def _clear(self, ended: np.ndarray) -> None:
        """Forget the running episodes of the combats ``ended`` (B,): they start anew."""
        self._sums[ended] = 0
        self._damage[ended] = 0
        self._last_volley[ended] = -1
        self._volley_age[ended] = 1 << 30
        self._enemy_last[ended] = -1
        self._reset_rows[ended] = False

    def result(self) -> dict[str, float | None]:
        """The metrics (``METRICS``) over the counted episodes; None where a metric has nothing to measure."""
        s = dict(zip(_SUMS, self._totals, strict=True))
        episodes = self.episodes or None

        def ratio(num: float, den: float | None) -> float | None:
            return float(num / den) if den else None

        return {
            "collisions": ratio(s["collisions"], episodes if len(self._pairs) else None),
            "collision_rate": ratio(s["collisions"], s["steps"] if len(self._pairs) else None),
            "hit_and_run": ratio(s["kite_retreats"], s["kite_steps"]),
            "damage_top_share": float(np.mean(self._top_shares)) if self._top_shares else None,
            "damage_taken": float(np.mean(self._taken)) if self._taken else None,
            "enemy_switches": ratio(s["enemy_switches"], episodes),
            "focus_targets": ratio(s["volley_targets"], s["volley_steps"]),
            "overkill": ratio(s["overkill_damage"], s["shot_damage"]),
            "loads": ratio(s["loads"], episodes if self.has_transports else None),
            "unloads": ratio(s["unloads"], episodes if self.has_transports else None),
            "rescue_share": ratio(s["rescues"], s["loads"]),
        }


def _distinct(targets: np.ndarray) -> np.ndarray:
    """(B,) how many distinct values >= 0 each row of ``targets`` (B, N) holds."""
    s = np.sort(targets, axis=1)
    new = np.concatenate([s[:, :1] >= 0, (s[:, 1:] != s[:, :-1]) & (s[:, 1:] >= 0)], axis=1)
    return new.sum(1)

