"""``GuessingEnv``: the paper's guessing game, behind the same batched interface as ``CombatEnv``.

Peng et al. (2017, section "simpler game") strip the combat down to what communication alone
must solve: "this simpler game consists of n agents. At each round, each agent observes a
randomly generated number (sampled in range [-10, 10] under truncated Gaussian) as its input,
and nothing else. The goal for each agent is to output the sum over the inputs that all the
agents observed. Each agent receives reward based on the difference between the sum and their
prediction (action output)."

Our choices, where the paper leaves them open:

- The numbers are drawn from a Gaussian of mean ``mean`` = 0 and ``sigma`` = 5 truncated to
  [``low``, ``high``] = [-10, 10], i.e. to two standard deviations, by rejection sampling (95 % of
  draws are accepted). The paper gives neither the mean nor the width.
- "Reward based on the difference" is ``-|action - target|`` (``reward="abs"``, the quantity the
  paper's Table 2 reports), or ``-(action - target) ** 2`` with ``reward="squared"``.
- The action is one real number per agent in [``n * low``, ``n * high``], the range of the sum.

An episode is one round: every step is ``done``, and the next step plays a new round. So
``StepResult.next_obs`` is the observation the step was taken on (there is no later state) and
``obs`` that of the next round. ``alive`` is always True, ``won`` and ``truncated`` always False.

Randomness follows ``CombatEnv``: round (episode) ``e`` of an env seeded ``s`` draws agent ``i``'s
number from the counter-based key ``(s + e, i)``, slot ``j`` of a fresh batch plays episode ``j``
and each step hands the slots the next ``B`` episode numbers in slot order. Step ``k`` of slot
``j`` therefore plays episode ``k * B + j``, whatever else runs in the batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from combat import rng
from combat.actions import check_actions
from combat.env import StepResult

REWARDS = ("abs", "squared")
_TOLERANCE = 1e-5  # how far outside the action range a float32 rounding may land


@dataclass(frozen=True)
class GuessActionSpace:
    """The guessing game's action layout, duck-typed like ``actions.ActionSpace``: one entry each."""

    dims: tuple[int, ...]
    low: np.ndarray
    high: np.ndarray

    @property
    def size(self) -> int:
        return 1


def truncated_normal(keys: np.ndarray, agents: np.ndarray, mean: float, sigma: float,
                     low: float, high: float) -> np.ndarray:
    """Normal(mean, sigma) draws restricted to [low, high], one per broadcast (key, agent) pair.

    Rejection sampling: attempt ``a`` draws a Box-Muller normal from the uniforms at
    ``(key, agent, a, 0)`` and ``(key, agent, a, 1)``; a draw's first attempt in range is kept. Each
    draw depends only on its own counters, so it is the same in any batch.
    """
    keys, agents = np.broadcast_arrays(np.asarray(keys, np.int64), np.asarray(agents, np.int64))
    out = np.full(keys.shape, np.nan)
    todo = np.ones(keys.shape, bool)
    attempt = 0
    while todo.any():
        k, i = keys[todo], agents[todo]
        u1 = 1.0 - rng.uniform(k, i, attempt, 0)  # in (0, 1]: log is finite
        u2 = rng.uniform(k, i, attempt, 1)
        z = mean + sigma * np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
        ok = (z >= low) & (z <= high)
        idx = np.flatnonzero(todo)[ok]
        out.flat[idx] = z[ok]
        todo.flat[idx] = False
        attempt += 1
    return out


def acceptance(mean: float, sigma: float, low: float, high: float) -> float:
    """The probability that a Normal(mean, sigma) draw lands in [low, high]."""
    cdf = lambda x: 0.5 * (1.0 + math.erf((x - mean) / (sigma * math.sqrt(2.0))))  # noqa: E731
    return cdf(high) - cdf(low)


class GuessingEnv:
    """B independent guessing games of ``n_agents`` agents; every step is a whole episode."""

    def __init__(self, n_agents: int = 5, batch_size: int = 1, *, seed: int = 0, low: float = -10.0,
                 high: float = 10.0, mean: float = 0.0, sigma: float = 5.0, reward: str = "abs"):
        self._check_settings(n_agents, batch_size, low, high, mean, sigma, reward)
        self.n_agents = int(n_agents)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.low, self.high = float(low), float(high)
        self.mean, self.sigma = float(mean), float(sigma)
        self.reward_kind = reward
        self.obs_dim = 1
        self.action_dim = 1
        self.action_low = self.n_agents * self.low
        self.action_high = self.n_agents * self.high
        self.action_space = GuessActionSpace((1,) * self.n_agents, np.array([self.action_low], np.float32),
                                             np.array([self.action_high], np.float32))
        self.episode = np.zeros(self.batch_size, np.int64)
        self._numbers = np.zeros((self.batch_size, self.n_agents), np.float64)
        self._next_episode = 0
        self.reset()

    @staticmethod
    def _check_settings(n_agents, batch_size, low, high, mean, sigma, reward) -> None:
        """Refuse settings that would make the game meaningless or the rejection sampler spin."""
        if int(n_agents) < 1 or int(batch_size) < 1:
            raise ValueError(f"n_agents and batch_size must be at least 1, got {n_agents} and {batch_size}")
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"need finite low < high, got low={low}, high={high}")
        if not (math.isfinite(mean) and math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"need a finite mean and sigma > 0, got mean={mean}, sigma={sigma}")
        if acceptance(mean, sigma, low, high) < 1e-3:
            raise ValueError(f"Normal({mean}, {sigma}) almost never lands in [{low}, {high}]; "
                             "move the mean into the range or widen sigma")
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; known rewards: {', '.join(REWARDS)}")

    # ------------------------------------------------------------ reset
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start every slot on a new round (slot i plays episode i); returns the observations."""
        if seed is not None:
            self.seed = int(seed)
        self._next_episode = 0
        self._new_rounds()
        return self.observe()

    def _new_rounds(self) -> None:
        """Give every slot the next episode number, in slot order, and draw its numbers."""
        self.episode = self._next_episode + np.arange(self.batch_size, dtype=np.int64)
        self._next_episode += self.batch_size
        agents = np.arange(self.n_agents)
        draws = truncated_normal(self.seed + self.episode[:, None], agents[None, :], self.mean, self.sigma,
                                 self.low, self.high)
        # Round to float32 so that the target is exactly the sum of what the agents observe.
        self._numbers = draws.astype(np.float32).astype(np.float64)

    # ------------------------------------------------------------ views
    def observe(self) -> np.ndarray:
        """(B, N, 1) float32: each agent's own number of the current round."""
        return self._numbers.astype(np.float32)[..., None]

    @property
    def targets(self) -> np.ndarray:
        """(B, N) float64: every agent's target, the sum of all the agents' numbers of the round."""
        total = self._numbers.sum(1, keepdims=True)
        return np.repeat(total, self.n_agents, 1)

    @property
    def alive(self) -> np.ndarray:
        return np.ones((self.batch_size, self.n_agents), bool)

    # ------------------------------------------------------------ step
    def step(self, actions) -> StepResult:
        """Score the guesses (B, N, 1) against the round's sum and start the next round."""
        guess = self._validate(actions)[..., 0]
        error = guess - self.targets
        loss = np.abs(error) if self.reward_kind == "abs" else error ** 2
        reward = (0.0 - loss).astype(np.float32)  # 0.0 - x: a perfect guess scores 0, not -0
        next_obs, alive = self.observe(), self.alive
        self._new_rounds()
        b = self.batch_size
        return StepResult(
            obs=self.observe(), alive=alive, reward=reward, done=np.ones(b, bool),
            truncated=np.zeros(b, bool), won=np.zeros(b, bool), next_obs=next_obs, next_alive=alive.copy(),
            length=np.ones(b, np.int64), episode_return=reward.mean(1).astype(np.float64),
        )

    def _validate(self, actions) -> np.ndarray:
        """The actions as float64 (B, N, 1), or an ActionError that names what is wrong."""
        return check_actions(actions, (self.batch_size, self.n_agents, 1), self.action_low, self.action_high,
                             ("the range of the sum",), dtype=np.float64, tol=_TOLERANCE)
