"""The multiagent deterministic actor-critic of the paper (Eq. 7, Eq. 8, Algorithm 1), in one place.

For a minibatch of transitions ``(s, a, r, s', done)`` with per-agent rewards ``r_i`` and alive masks:

- critic (Eq. 8): regress every ``Q_i(s, a)`` on ``y_i = r_i + λ (1 - done) alive'_i Q'_i(s', a'(s'))``,
  where ``Q'`` and ``a'`` are the target networks; agents dead in ``s`` are left out of the loss,
  and an agent dead in ``s'`` has no future (its bootstrap term is zero);
- actor (Eq. 7): ascend ``Σ_i Q_i(s, a_θ(s))`` over the living agents. The gradient of every ``Q_i``
  reaches every agent's action ``a_j`` through the critic's communication layer, and from there
  every agent's parameters through the actor's;
- targets: soft updates ``θ' ← τ θ + (1 - τ) θ'``; Adam for both networks.

``Learner`` is what the serial trainer and the distributed learner both run; it knows nothing of
environments, replay or processes.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass
class UpdateMetrics:
    critic_loss: float
    actor_loss: float
    mean_q: float


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``target ← tau · source + (1 - tau) · target``, parameter by parameter (buffers copied)."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters(), strict=True):
            t.mul_(1.0 - tau).add_(s, alpha=tau)
        for t, s in zip(target.buffers(), source.buffers(), strict=True):
            t.copy_(s)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


class Learner:
    """Actor, critic, their targets and optimisers, and the update of Algorithm 1."""

    def __init__(self, actor: nn.Module, critic: nn.Module, *, actor_lr: float = 0.002, critic_lr: float = 0.002,
                 gamma: float = 0.99, tau: float = 0.01, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.actor = actor.to(self.device)
        self.critic = critic.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=critic_lr)
        self.gamma, self.tau = gamma, tau
        self.updates = 0

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, obs: np.ndarray, alive: np.ndarray) -> np.ndarray:
        """Greedy actions (B, N, A) for observations (B, N, D), as numpy."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        m = torch.as_tensor(alive, dtype=torch.bool, device=self.device)
        return self.actor(o, m).cpu().numpy()

    # ------------------------------------------------------------------ learning
    def _tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        out = {}
        for key, value in batch.items():
            dtype = torch.bool if value.dtype == np.bool_ else torch.float32
            out[key] = torch.as_tensor(value, dtype=dtype, device=self.device)
        return out

    def critic_targets(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        """``y_i = r_i + λ (1 - done) alive'_i Q'_i(s', a'(s'))`` (B, N)."""
        with torch.no_grad():
            next_action = self.actor_target(b["next_obs"], b["next_alive"])
            next_q = self.critic_target(b["next_obs"], next_action, b["next_alive"])
            keep = (~b["done"]).float()[:, None] * b["next_alive"].float()
            return b["reward"] + self.gamma * keep * next_q

    def update(self, batch: dict[str, np.ndarray]) -> UpdateMetrics:
        """One critic step, one actor step and the soft target updates on a minibatch."""
        b = self._tensors(batch)
        alive = b["alive"].float()

        y = self.critic_targets(b)
        q = self.critic(b["obs"], b["action"], b["alive"])
        critic_loss = _masked_mean((q - y) ** 2, alive)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # Σ_i Q_i(s, a_θ(s)) over living agents, averaged over the batch: every Q_i reaches every a_j.
        q_pi = self.critic(b["obs"], self.actor(b["obs"], b["alive"]), b["alive"])
        actor_loss = -((q_pi * alive).sum(1)).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

        soft_update(self.actor_target, self.actor, self.tau)
        soft_update(self.critic_target, self.critic, self.tau)
        self.updates += 1
        return UpdateMetrics(critic_loss.item(), actor_loss.item(), _masked_mean(q.detach(), alive).item())

    # ------------------------------------------------------------------ save / restore
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(), "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])
