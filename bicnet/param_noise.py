"""Parameter-space exploration noise (Plappert et al. 2018, "Parameter Space Noise for Exploration").

The acting loop plays a copy of the actor whose weights carry Gaussian noise, redrawn from the
actor's current weights every ``every`` env steps. A perturbed weight changes what the policy does
in a state the same way each time that state comes back, so the noise can try a behaviour that
depends on the state (move away while the weapon cools down) for a whole stretch of play; noise
added to the actions is drawn apart from the state and cannot (docs/training.md, issue 18:
hypothesis 6). The scale adapts, as in the paper, so that the perturbed policy's actions lie
``target`` (RMS, as a fraction of each entry's range) from the actor's on the states being played.
Exploration noise stays its own module: the actor and the learner know nothing of it.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from bicnet.policy import Policy

INITIAL_SCALE = 0.01  # std of the first draw, per weight; the adaptation takes it from there
# The paper's rule: the scale grows by this factor after a draw nearer than the target, shrinks by it
# after one farther, so it settles where half the draws are nearer (single draws scatter by 10x at
# one scale). The paper adapts by 1.01 every episode; a run here draws about 100 times in 40k env
# steps, and at 1.05 the scale had not reached a target of 0.3 by 24k steps (distance 0.03).
ADAPT = 1.2


class ParameterNoise:
    """``act`` plays the perturbed actor; ``step(network, obs, alive, low, high)`` before each env step
    redraws the perturbation every ``every`` steps and adapts its scale."""

    def __init__(self, network: nn.Module, *, target: float, every: int, seed: int):
        if not 0 < target < 1:
            raise ValueError(f"parameter noise target must be in (0, 1), got {target}")
        if every < 1:
            raise ValueError(f"parameter noise every must be >= 1, got {every}")
        self.perturbed = copy.deepcopy(network).requires_grad_(False)
        self.policy = Policy(self.perturbed)
        self.target, self.every = float(target), int(every)
        self.scale = INITIAL_SCALE
        self.distance: float | None = None  # of the latest draw, for the diagnostics
        self.changed: float | None = None  # share of living agents whose attack decision the latest draw changed
        self.generator = torch.Generator().manual_seed(int(seed))
        self.steps = 0

    def act(self, obs: np.ndarray, alive: np.ndarray) -> np.ndarray:
        return self.policy.act(obs, alive)

    def step(self, network: nn.Module, obs: np.ndarray, alive: np.ndarray, low, high) -> None:
        """Every ``every``-th call: a new perturbation of ``network``'s weights, and the scale moved
        toward the one that puts the perturbed actions ``target`` from ``network``'s on ``obs``."""
        if self.steps % self.every == 0:
            self._perturb(network)
            self.distance, self.changed = self._distance(network, obs, alive, low, high)
            if self.distance is not None:
                self.scale = self.scale * ADAPT if self.distance < self.target else self.scale / ADAPT
        self.steps += 1

    def _perturb(self, network: nn.Module) -> None:
        with torch.no_grad():
            for mine, source in zip(self.perturbed.parameters(), network.parameters(), strict=True):
                noise = torch.randn(source.shape, generator=self.generator).to(source.device)
                mine.copy_(source + self.scale * noise)
            for mine, source in zip(self.perturbed.buffers(), network.buffers(), strict=True):
                mine.copy_(source)

    def _distance(self, network: nn.Module, obs, alive, low, high) -> tuple[float | None, float | None]:
        """RMS over the living agents' entries of (perturbed - actor) / range, and the share of them
        whose attack decision differs; None, None if none is alive."""
        if not np.any(alive):
            return None, None
        clean, noisy = Policy(network).act(obs, alive), self.act(obs, alive)
        diff = (noisy - clean) / (np.asarray(high) - np.asarray(low))
        changed = (noisy[..., 0] > 0.5) != (clean[..., 0] > 0.5)
        return float(np.sqrt(np.mean(diff[alive] ** 2))), float(changed[alive].mean())

    # ------------------------------------------------------------------ save / restore
    def state_dict(self) -> dict:
        return {"perturbed": self.perturbed.state_dict(), "scale": self.scale, "distance": self.distance,
                "changed": self.changed, "generator": self.generator.get_state(), "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        self.perturbed.load_state_dict(state["perturbed"])
        self.scale, self.distance, self.steps = float(state["scale"]), state["distance"], int(state["steps"])
        self.changed = state.get("changed")  # not in the first checkpoints with it
        self.generator.set_state(state["generator"])


def parameter_noise(cfg, network: nn.Module, seed: int) -> ParameterNoise | None:
    """The config's parameter noise on ``network`` (``param_noise``, ``param_noise_every``), or None when off."""
    if not cfg.param_noise:
        return None
    return ParameterNoise(network, target=cfg.param_noise, every=cfg.param_noise_every, seed=seed)
