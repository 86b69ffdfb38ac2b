"""``CombatEnv``: B combats of one scenario behind a batched reset/step interface.

Our side (team 0) is played by the caller, through continuous actions (``step``), discrete
commands (``step_commands``) or a scripted policy (``step_policy``); the enemy side is played by
its scripted policy (``builtin`` unless the scenario says otherwise). One env step is
``frame_skip`` engine frames.

Combats end independently: when one side is eliminated (won or lost) or after ``max_steps``
steps (truncated, counted as not won). A finished combat is reset at once with the next episode
number (with ``auto_reset=False`` it stays frozen in its final state until ``reset``);
``StepResult.next_obs`` holds the observation the step ended in and ``obs`` the one to act on
next, so transitions for replay are ``(obs_before, action, reward, next_obs, done)``.

Randomness: episode ``e`` of an env seeded ``s`` draws everything from the key ``s + e``, and
slot ``i`` of a fresh batch plays episode ``i`` first, and finished slots take the next episode
numbers in slot order. The first episodes of a batch of B combats with seed ``s`` are therefore
the same as B separate runs of one combat with seeds ``s, s + 1, ..., s + B - 1``, and every
episode ``e`` is the same combat whatever the batch size.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from combat import actions as act
from combat import observations as ob
from combat import policies
from combat import scenarios as sc
from combat.engine import Combat, Commands

REWARDS = ("global", "local")


@dataclass
class StepResult:
    obs: np.ndarray  # (B, N, D) observation to act on next (a fresh episode's where ``done``)
    alive: np.ndarray  # (B, N) agents alive in ``obs``
    reward: np.ndarray  # (B, N) reward of the step just taken
    done: np.ndarray  # (B,) the step ended the episode (elimination or step limit)
    truncated: np.ndarray  # (B,) ended by the step limit, not by elimination
    won: np.ndarray  # (B,) ended with every enemy dead and some of ours alive
    next_obs: np.ndarray  # (B, N, D) the observation the step ended in
    next_alive: np.ndarray  # (B, N) agents alive in ``next_obs``
    length: np.ndarray  # (B,) steps the finished episode lasted (0 where not done)
    episode_return: np.ndarray  # (B,) mean over agents of the finished episode's return


class CombatEnv:
    """Batched combats with the paper's observation, action and reward interfaces."""

    def __init__(self, scenario: str | sc.Scenario, batch_size: int = 1, *, seed: int = 0,
                 frame_skip: int | None = None, max_steps: int | None = None, reward: str = "global",
                 reward_k: int = 3, k_allies: int = 5, k_enemies: int = 5, aim_radius: float = 320.0,
                 stochastic_attack: bool = False, enemy_policy: str | None = None, auto_reset: bool = True):
        self.scenario = scenario if isinstance(scenario, sc.Scenario) else sc.load(scenario)
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; known rewards: {', '.join(REWARDS)}")
        self.batch_size = batch_size
        self.seed = int(seed)
        self.frame_skip = frame_skip or self.scenario.frame_skip
        self.max_steps = max_steps or self.scenario.max_steps
        self.reward_kind, self.reward_k = reward, reward_k
        self.k_allies, self.k_enemies = k_allies, k_enemies
        self.aim_radius = aim_radius
        self.stochastic_attack = stochastic_attack
        self.enemy_policy = policies.get(enemy_policy or self.scenario.enemy.policy)
        self.auto_reset = auto_reset
        # called with the slots about to be reset, while they still hold their episode's final state
        # (a reset inside ``step`` happens before the caller sees it: combat.tactics keeps that state)
        self.reset_listeners: list[Callable[[np.ndarray], None]] = []
        self.combat = Combat(self.scenario, batch_size)
        self.action_space = act.action_space(self.combat, team=0)
        self.n_agents = self.scenario.n_ours
        self.obs_dim = len(ob.feature_names(k_allies, k_enemies))
        self.steps = np.zeros(batch_size, np.int64)
        self.finished = np.zeros(batch_size, bool)  # over and frozen (only without auto_reset)
        self.episode = np.zeros(batch_size, np.int64)
        self._returns = np.zeros(batch_size, np.float64)
        self._next_episode = 0
        self.reset()

    @property
    def action_dim(self) -> int:
        return self.action_space.size

    # ------------------------------------------------------------ reset
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset every combat (slot i plays episode i); returns the first observations."""
        if seed is not None:
            self.seed = int(seed)
        self._next_episode = 0
        self._reset_slots(np.arange(self.batch_size))
        return self.observe()

    def _reset_slots(self, index: np.ndarray) -> None:
        episodes = self._next_episode + np.arange(len(index))
        self._next_episode += len(index)
        self.episode[index] = episodes
        self.steps[index] = 0
        self.finished[index] = False
        self._returns[index] = 0
        for listener in self.reset_listeners:
            listener(index)
        self.combat.reset(index, self.seed + episodes)

    # ------------------------------------------------------------ views
    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """(B, N, D) observations of our agents (only of the combats ``rows`` when given)."""
        return ob.observe(self.combat, 0, self.k_allies, self.k_enemies, self.steps / self.max_steps, rows)

    @property
    def alive(self) -> np.ndarray:
        return self.combat.alive[:, : self.n_agents].copy()

    # ------------------------------------------------------------ step
    def step(self, actions) -> StepResult:
        """One step with continuous actions (B, N, A); a malformed array raises ActionError."""
        arr = act.validate(actions, self.batch_size, self.action_space)
        cmd = act.to_commands(self.combat, arr, team=0, aim_radius=self.aim_radius,
                              stochastic=self.stochastic_attack)
        return self._advance(cmd)

    def step_commands(self, commands: Commands) -> StepResult:
        """One step with discrete commands for all units (orders to enemy units are dropped)."""
        mine = self.combat.table.team == 0
        commands.order[:, ~mine] = -1
        return self._advance(commands)

    def step_policy(self, name: str, interval: int = 1) -> StepResult:
        """One step with our side played by the scripted policy ``name``, which decides on every
        ``interval``-th step of each combat and leaves its orders standing in between."""
        cmd = policies.get(name)(self.combat, 0)
        if interval > 1:
            cmd.order[self.steps % interval != 0] = -1
        return self._advance(cmd)

    def _advance(self, ours: Commands) -> StepResult:
        c = self.combat
        enemy = self.enemy_policy(c, 1)
        mine = c.table.team == 0
        merged = Commands(np.where(mine, ours.order, enemy.order), np.where(mine, ours.target, enemy.target),
                          np.where(mine[:, None], ours.point, enemy.point))
        prev_health = ob.health(c)
        if self.reward_kind == "local":
            near = self._top_k()
        running = ~self.finished
        merged.order[~running] = -1
        c.command(merged)
        c.advance(self.frame_skip, running)
        self.steps += running
        if self.reward_kind == "global":
            reward = np.repeat(ob.global_reward(prev_health, c, 0)[:, None], self.n_agents, 1)
        else:
            reward = ob.local_reward(prev_health, c, 0, self.reward_k, *near)
        reward = reward.astype(np.float32)
        ours_alive, theirs_alive = c.team_alive(0), c.team_alive(1)
        won = ours_alive & ~theirs_alive
        eliminated = ~ours_alive | ~theirs_alive
        truncated = ~eliminated & (self.steps >= self.max_steps)
        done = (eliminated | truncated) & running
        reward *= running[:, None]
        self._returns += reward.mean(1)
        next_obs, next_alive = self.observe(), self.alive
        length = np.where(done, self.steps, 0)
        episode_return = np.where(done, self._returns, 0.0)
        finished = np.flatnonzero(done)
        obs, alive = next_obs, next_alive
        if not self.auto_reset:
            self.finished |= done
        elif finished.size:  # the fresh episodes' first observations replace the final ones
            self._reset_slots(finished)
            obs, alive = next_obs.copy(), self.alive
            obs[finished] = self.observe(finished)
        return StepResult(obs, alive, reward, done, truncated, won, next_obs, next_alive, length, episode_return)

    def _top_k(self):
        c = self.combat
        units = np.flatnonzero(c.table.team == 0)
        others = np.flatnonzero(c.table.team != 0)
        allies = ob.nearest(c, units, units, self.reward_k, exclude_self=False)
        enemies = ob.nearest(c, units, others, self.reward_k, exclude_self=False)
        return allies, enemies
