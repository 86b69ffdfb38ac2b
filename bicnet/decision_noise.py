"""State-dependent exploration of the yes/no decisions (attack, mode): issue 18, hypothesis 8.

Noise drawn apart from the state flips a decision at random steps, and a retreat taken at random
steps wins nothing: on 4m_vs_2zl the retreat pays only when it is taken every time the weapon cools
(docs/training.md, "Why the kiting combats are not learned"). Here each combat draws a random linear
function of the agent's observation, ``delta_i = w_b . o_i``, which moves each decision in logit
space, ``p' = sigmoid(logit(p) + delta_i)``: within a draw the same state gets the same push, so a
draw that happens to weigh the own cooldown or an enemy's distance turns the decision the same way
whenever that state comes back, for a whole stretch of play. In the spirit of gSDE (Raffin et al.
2021, "Smooth Exploration for Robotic Reinforcement Learning"), on the decision alone and with the
observation as its features. ``w_b`` is redrawn at each episode's start and every ``every`` steps;
its scale adapts (x/÷ ``ADAPT`` a step) so that the decisions it changes are ``share`` of the living
agents'. The OU noise still goes on top (``bicnet.exploration.explore``).
"""

from __future__ import annotations

import numpy as np

ADAPT = 1.02  # per step: the scale follows the share changed within a hundred steps or so
INITIAL_SCALE = 0.1  # per unit of |o_i| (about 5 for a combat's observation): a push of about 0.5 at first
SMOOTH = 0.01  # the reported share changed: a running mean over about a hundred steps
EPS = 1e-4  # decisions are clipped into [EPS, 1 - EPS] before the logit


class StateDecisionNoise:
    """``apply(greedy, obs, alive)`` moves the decision entries; ``reset(done)`` after each env step.
    ``changed``: the share of the living agents' decisions changed, a running mean over the steps."""

    def __init__(self, combats: int, obs_dim: int, decisions: np.ndarray, *, share: float, every: int, seed: int):
        if not 0 < share < 0.5:
            raise ValueError(f"decision noise share must be in (0, 0.5), got {share}")
        if every < 1:
            raise ValueError(f"decision noise every must be >= 1, got {every}")
        self.decisions = np.flatnonzero(np.asarray(decisions, bool))
        self.share, self.every = float(share), int(every)
        self.scale = INITIAL_SCALE
        self.changed: float | None = None
        self.rng = np.random.default_rng(seed)
        self.weights = np.zeros((combats, len(self.decisions), obs_dim))
        self.steps = 0
        self._draw(np.ones(combats, bool))

    def _draw(self, rows: np.ndarray) -> None:
        """New directions for the combats ``rows``: standard normal, so that the push's std is ``scale |o_i|``."""
        self.weights[rows] = self.rng.standard_normal((int(rows.sum()), *self.weights.shape[1:]))

    def apply(self, greedy: np.ndarray, obs: np.ndarray, alive: np.ndarray) -> np.ndarray:
        """``greedy`` (B, N, A) with its decision entries (in [0, 1]) pushed by the combat's draw."""
        if self.steps and self.steps % self.every == 0:
            self._draw(np.ones(len(self.weights), bool))
        self.steps += 1
        out = greedy.copy()
        p = np.clip(greedy[..., self.decisions], EPS, 1 - EPS)
        push = self.scale * np.einsum("bkd,bnd->bnk", self.weights, obs)
        moved = 1.0 / (1.0 + np.exp(-(np.log(p / (1 - p)) + push)))
        out[..., self.decisions] = moved
        changed = (moved > 0.5) != (p > 0.5)
        if np.any(alive):
            now = float(changed[alive].mean())
            self.scale = self.scale * ADAPT if now < self.share else self.scale / ADAPT
            self.changed = now if self.changed is None else (1 - SMOOTH) * self.changed + SMOOTH * now
        return out.astype(greedy.dtype)

    def reset(self, done: np.ndarray) -> None:
        """A fresh draw for the combats whose episode just ended."""
        done = np.asarray(done, bool)
        if done.any():
            self._draw(done)

    # ------------------------------------------------------------------ save / restore
    def state_dict(self) -> dict:
        return {"weights": self.weights.copy(), "scale": self.scale, "changed": self.changed, "steps": self.steps,
                "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.weights = np.asarray(state["weights"], np.float64).copy()
        self.scale, self.changed, self.steps = float(state["scale"]), state["changed"], int(state["steps"])
        self.rng.bit_generator.state = state["rng"]


def decision_noise(cfg, env, seed: int) -> StateDecisionNoise | None:
    """The config's state-dependent decision noise for ``env`` (``decision_noise``, ``decision_noise_every``),
    or None when off."""
    if not cfg.decision_noise:
        return None
    return StateDecisionNoise(env.batch_size, env.obs_dim, env.action_space.decisions, share=cfg.decision_noise,
                              every=cfg.decision_noise_every, seed=seed)
