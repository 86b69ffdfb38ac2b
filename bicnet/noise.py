"""Ornstein-Uhlenbeck exploration noise for continuous actions, kept outside the policy.

``OUNoise`` runs one independent OU process per action component of a batch of combats,
shaped ``(num_envs, N, A)``:

    x <- x + theta * (mu - x) * dt + sigma * sqrt(dt) * eps,    eps ~ N(0, 1)

With ``dt = 1`` this is the AR(1) process ``x <- (1 - theta) x + sigma eps``, whose stationary
standard deviation is ``sigma / sqrt(theta (2 - theta))`` (the continuous-time value
``sigma / sqrt(2 theta)``, 4% smaller for theta = 0.15). The processes of combats that finished
are reset to ``mu`` with ``reset(mask)``; ``sigma`` can be changed at any time (for example by
``linear_schedule``); ``state_dict`` captures the processes and the generator so a resumed run
draws the same noise bit for bit.

    noise = OUNoise((num_envs, n_agents, action_dim), theta=0.15, sigma=0.2, seed=seed)
    noise.sigma = linear_schedule(0.2, 0.05, 50_000, step)
    actions = apply(policy_actions, noise.sample(), -1.0, 1.0)
    noise.reset(result.done)
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np


def linear_schedule(start: float, end: float, steps: int, t: int | float) -> float:
    """``start`` at ``t <= 0``, moving linearly to ``end`` at ``t = steps`` and staying there after."""
    if steps <= 0:
        return float(end)
    frac = min(max(float(t) / steps, 0.0), 1.0)
    return float(start + (end - start) * frac)


def apply(actions: np.ndarray, noise: np.ndarray, low: float | np.ndarray, high: float | np.ndarray) -> np.ndarray:
    """``actions + noise`` clipped into ``[low, high]``, in the dtype of ``actions`` (a new array)."""
    actions = np.asarray(actions)
    out = np.clip(actions + noise, low, high)
    return out.astype(actions.dtype if np.issubdtype(actions.dtype, np.floating) else out.dtype, copy=False)


def _nonnegative(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"OU {name} must be a finite number >= 0, got {value}")
    return value


class OUNoise:
    """Independent OU processes over an array of ``shape``, started (and reset) at ``mu``.

    ``seed`` seeds this noise's own ``numpy.random.Generator`` (None: fresh OS entropy). The
    state is float64; ``sample`` returns float32 copies (``dtype`` to change that).
    """

    def __init__(self, shape: tuple[int, ...] | int, theta: float, sigma: float, dt: float = 1.0,
                 mu: float | np.ndarray = 0.0, seed: int | np.random.SeedSequence | None = None,
                 dtype: Any = np.float32):
        self.shape = (int(shape),) if np.isscalar(shape) else tuple(int(s) for s in shape)
        if any(s < 0 for s in self.shape):
            raise ValueError(f"OU shape must be non-negative, got {self.shape}")
        self.theta = theta
        self.sigma = sigma
        self.dt = dt
        try:
            self.mu = np.broadcast_to(np.asarray(mu, np.float64), self.shape).copy()
        except ValueError:
            raise ValueError(f"OU mu of shape {np.shape(mu)} does not broadcast to {self.shape}") from None
        self.dtype = np.dtype(dtype)
        self.rng = np.random.default_rng(seed)
        self.x = self.mu.copy()

    # theta, sigma and dt are validated whenever they are set
    @property
    def theta(self) -> float:
        return self._theta

    @theta.setter
    def theta(self, value: float) -> None:
        self._theta = _nonnegative("theta", value)

    @property
    def sigma(self) -> float:
        return self._sigma

    @sigma.setter
    def sigma(self, value: float) -> None:
        self._sigma = _nonnegative("sigma", value)

    @property
    def dt(self) -> float:
        return self._dt

    @dt.setter
    def dt(self, value: float) -> None:
        value = _nonnegative("dt", value)
        if value == 0:
            raise ValueError("OU dt must be > 0")
        self._dt = value

    @property
    def stationary_std(self) -> float:
        """The processes' stationary standard deviation for the current sigma (module docstring);
        inf where theta * dt is outside (0, 2), where the process has none."""
        a = self.theta * self.dt
        return self.sigma * math.sqrt(self.dt) / math.sqrt(a * (2 - a)) if 0 < a < 2 else math.inf

    def sample(self) -> np.ndarray:
        """Advance every process one step and return the new values (a copy)."""
        eps = self.rng.standard_normal(self.shape)
        self.x += self.theta * (self.mu - self.x) * self.dt + self.sigma * math.sqrt(self.dt) * eps
        return self.x.astype(self.dtype, copy=True)

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Put the processes back at ``mu``: all of them, or those where ``mask`` is True.

        ``mask`` is boolean and shaped like the leading axes of ``shape``: ``(num_envs,)`` resets
        whole combats (e.g. ``StepResult.done``), ``(num_envs, N)`` single agents.
        """
        if mask is None:
            self.x[...] = self.mu
            return
        mask = np.asarray(mask)
        if mask.dtype != np.bool_:
            raise ValueError(f"OU reset mask must be boolean, got dtype {mask.dtype}")
        if mask.shape != self.shape[: mask.ndim]:
            raise ValueError(f"OU reset mask of shape {mask.shape} does not match the leading axes of {self.shape}")
        self.x[mask] = self.mu[mask]

    def state_dict(self) -> dict[str, Any]:
        """Processes, parameters and the generator's state (plain numbers, numpy arrays, a dict)."""
        return {
            "shape": list(self.shape),
            "theta": self.theta,
            "sigma": self.sigma,
            "dt": self.dt,
            "mu": self.mu.copy(),
            "x": self.x.copy(),
            "rng": copy.deepcopy(self.rng.bit_generator.state),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()`` output: the next ``sample`` is the one the saved noise would have drawn."""
        shape = tuple(int(s) for s in state["shape"])
        if shape != self.shape:
            raise ValueError(f"OU state is for shape {shape}, this noise has shape {self.shape}")
        x = np.asarray(state["x"], np.float64)
        mu = np.asarray(state["mu"], np.float64)
        if x.shape != shape or mu.shape != shape:
            raise ValueError(f"OU state arrays have shapes x={x.shape}, mu={mu.shape}, expected {shape}")
        rng_state = copy.deepcopy(state["rng"])
        name = rng_state["bit_generator"]
        if name != type(self.rng.bit_generator).__name__:
            self.rng = np.random.Generator(getattr(np.random, name)())
        self.rng.bit_generator.state = rng_state
        self.theta, self.sigma, self.dt = state["theta"], state["sigma"], state["dt"]
        self.x, self.mu = x.copy(), mu.copy()
