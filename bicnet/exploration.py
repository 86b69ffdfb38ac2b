"""The acting loop: observe -> act with exploration noise -> step the combats -> add the transitions.

``Explorer.step`` is what the serial trainer does at every iteration and what every actor process
does: one batched env step with the policy's actions plus Ornstein-Uhlenbeck noise scaled to the
action ranges, the transitions (n-step ones with ``n_step > 1``: ``bicnet/nstep.py``) handed to an
adder (the in-process replay's ``insert`` or an actor's send to the replay server), and the episodes
that finished. The caller owns the schedule: the noise's sigma at this step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from statistics import NormalDist
from typing import TYPE_CHECKING, Any

import numpy as np

from bicnet.noise import OUNoise, linear_schedule
from bicnet.nstep import NStepTransitions
from combat.env import CombatEnv, StepResult
from proto.transitions import Batch

if TYPE_CHECKING:
    from bicnet.decision_noise import StateDecisionNoise
    from bicnet.param_noise import ParameterNoise
    from bicnet.policy import Policy

TRAIN_WINDOW = 100  # finished training episodes in a run's running win rate (the serial trainer's and the service's)


def action_noise_sigma(cfg, env_steps: int) -> float:
    """The OU noise's sigma after ``env_steps`` of the run: the linear schedule, or 0 for GMEZO (its
    exploration is the critic's parameter noise)."""
    if cfg.model == "gmezo":
        return 0.0
    return linear_schedule(cfg.ou_sigma, cfg.ou_sigma_final, cfg.ou_decay_steps, env_steps)


def add_noise(action: np.ndarray, noise: np.ndarray, low, high, periodic=None) -> np.ndarray:
    """``action + noise · (high - low)`` back in range (float32): clipped, or for the ``periodic``
    entries wrapped around (a direction pushed past west comes back in from the other end)."""
    noisy = action + noise * (high - low)
    if periodic is not None:
        noisy = np.where(periodic, low + np.mod(noisy - low, high - low), noisy)
    return np.clip(noisy, low, high).astype(np.float32)


def decision_flips(noise: OUNoise, sample: np.ndarray, share: float) -> np.ndarray | None:
    """Where exploration takes the other decision: where the OU process is beyond the quantile that
    it exceeds ``share`` of the time, so in stretches of steps (a retreat lasts), at a rate that does
    not hang on how sure the policy is. None where there is nothing to flip."""
    if share <= 0 or noise.sigma <= 0:
        return None
    return sample / noise.stationary_std > NormalDist().inv_cdf(1.0 - share)


def explore(env: CombatEnv, act, noise: OUNoise, obs: np.ndarray, alive: np.ndarray, periodic=None,
            executed_decisions: bool = False, decision_flip: float = 0.0, noise_free: int = 0):
    """One env step with ``act(obs, alive)`` plus OU noise scaled to the action ranges, as the serial
    trainer and every actor process explore; entries marked ``periodic`` (the actor's circular
    angle) wrap around, the others are clipped. With ``executed_decisions`` the decision entries
    (attack, mode) are stepped and stored as the 0 or 1 the engine executes: the critic then learns
    the value of each choice, not a step at 0.5 that has no slope away from it; the noise then
    explores them by taking the other choice in ``decision_flip`` of the agent-steps
    (``decision_flips``), instead of through the sum ``p + noise``, which a sure policy
    (p near 0 or 1) never moves across 0.5. The first ``noise_free`` combats get no OU noise: they play
    the greedy policy itself, so the replay (and the critic) also see what it does exactly.

    Returns the ``StepResult``, the transition batch of the step (the replay buffer's 7 fields) and
    the greedy actions the noise was added to. Finished combats get their noise reset.
    """
    greedy = act(obs, alive)
    space = env.action_space
    sample = noise.sample()
    sample[:noise_free] = 0.0
    action = add_noise(greedy, sample, space.low, space.high, periodic)
    if executed_decisions:
        flips = decision_flips(noise, sample, decision_flip)
        if flips is not None:  # the greedy choice, or the other one where the noise says so
            action = np.where(space.snapped(env.stochastic_attack), (greedy > 0.5) ^ flips, action)
        action = space.as_executed(action, stochastic=env.stochastic_attack).astype(np.float32)
    r = env.step(action)
    batch = {"obs": obs, "action": action, "reward": r.reward, "next_obs": r.next_obs,
             "done": r.done & ~r.truncated, "alive": alive, "next_alive": r.next_alive}
    noise.reset(r.done)
    return r, batch, greedy


@dataclass(frozen=True)
class FinishedEpisode:
    """An episode that ended in the last step: its outcome, its return (our side's, Eq. 1) and length."""

    won: bool
    return_: float
    length: int


class Explorer:
    """The acting loop (module docstring): ``policy`` acts on ``env`` with ``noise``; ``add`` takes
    the transition batches; ``n_step`` makes n-step transitions of them."""

    def __init__(self, env: CombatEnv, policy: Policy, noise: OUNoise, add: Callable[[Batch], Any],
                 n_step: NStepTransitions, executed_decisions: bool = False, decision_flip: float = 0.0,
                 param_noise: ParameterNoise | None = None, decision_noise: StateDecisionNoise | None = None,
                 noise_free: int = 0):
        self.env, self.policy, self.noise, self.add, self.n_step = env, policy, noise, add, n_step
        self.noise_free = noise_free  # combats that play without the OU noise (``explore``)
        self.executed_decisions, self.decision_flip = executed_decisions, decision_flip  # ``explore``'s
        self.param_noise = param_noise  # plays a perturbed copy of the policy's network instead, when given
        self.decision_noise = decision_noise  # moves the decisions as a function of the state, when given
        self.obs, self.alive = env.observe(), env.alive
        self.noise_flips = [0, 0]  # agent-steps whose attack decision the noise flipped, agent-steps acted

    def step(self, sigma: float) -> tuple[StepResult, Batch, list[FinishedEpisode]]:
        """One env step with noise ``sigma``: its result, its one-step transitions, the finished episodes."""
        self.noise.sigma = sigma
        act = self.policy.act
        if self.param_noise is not None:
            space = self.env.action_space
            self.param_noise.step(self.policy.network, self.obs, self.alive, space.low, space.high)
            act = self.param_noise.act
        if self.decision_noise is not None:
            act = self._with_decision_noise(act)
        r, batch, greedy = explore(self.env, act, self.noise, self.obs, self.alive, self.policy.periodic,
                                    self.executed_decisions, self.decision_flip, self.noise_free)
        flipped = (greedy[..., 0] > 0.5) != (batch["action"][..., 0] > 0.5)
        self.noise_flips[0] += int(flipped[self.alive].sum())
        self.noise_flips[1] += int(self.alive.sum())
        if self.decision_noise is not None:
            self.decision_noise.reset(r.done)
        ready = self.n_step.push(batch, r.done)
        if ready is not None:
            self.add(ready)
        self.obs, self.alive = r.obs, r.alive
        finished = [FinishedEpisode(bool(r.won[slot]), float(r.episode_return[slot]), int(r.length[slot]))
                    for slot in np.flatnonzero(r.done)]
        return r, batch, finished

    def _with_decision_noise(self, act):
        def pushed(obs, alive):
            return self.decision_noise.apply(act(obs, alive), obs, alive)
        return pushed

    def noise_flip_share(self) -> float | None:
        """The share of agent-steps since the last call whose attack decision the noise flipped."""
        flipped, acted = self.noise_flips
        self.noise_flips = [0, 0]
        return flipped / acted if acted else None

    # ------------------------------------------------------------------ save / restore
    def state_dict(self) -> dict:
        """The noise, the n-step window, the combats, what the policy acts on next and the noise's flips
        counted so far (a resumed run's next evaluation counts them since the same evaluation)."""
        state = {"noise": self.noise.state_dict(), "n_step": self.n_step.state_dict(), "env": _env_state(self.env),
                 "obs": self.obs, "alive": self.alive, "noise_flips": list(self.noise_flips)}
        if self.param_noise is not None:
            state["param_noise"] = self.param_noise.state_dict()
        if self.decision_noise is not None:
            state["decision_noise"] = self.decision_noise.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.noise.load_state_dict(state["noise"])
        self.n_step.load_state_dict(state.get("n_step", {"n": 1, "window": []}))  # older checkpoints: one-step
        _load_env_state(self.env, state["env"])
        self.obs, self.alive = np.asarray(state["obs"]), np.asarray(state["alive"])
        self.noise_flips = [int(n) for n in state.get("noise_flips", (0, 0))]  # older checkpoints: from the resume
        if self.param_noise is not None and "param_noise" in state:  # else: a fresh draw at the next step
            self.param_noise.load_state_dict(state["param_noise"])
        if self.decision_noise is not None and "decision_noise" in state:
            self.decision_noise.load_state_dict(state["decision_noise"])


_ENV_FIELDS = ("steps", "episode", "finished", "_returns")
_COMBAT_FIELDS = ("seed", "frame", "pos", "hp", "shield", "alive", "cooldown", "order", "target", "point", "sieged",
                  "busy", "pending", "carrier", "last_attacker", "since_hit", "fired_at", "step_shots", "scan_phase")


def _env_state(env: CombatEnv) -> dict:
    """Every array of the env and its combats, so that a resumed run steps the same combats."""
    state = {f: getattr(env, f).copy() for f in _ENV_FIELDS}
    state["_next_episode"] = env._next_episode
    state["combat"] = {f: getattr(env.combat, f).copy() for f in _COMBAT_FIELDS}
    return state


def _load_env_state(env: CombatEnv, state: dict) -> None:
    for f in _ENV_FIELDS:
        getattr(env, f)[...] = state[f]
    env._next_episode = int(state["_next_episode"])
    for f in _COMBAT_FIELDS:
        getattr(env.combat, f)[...] = state["combat"][f]
