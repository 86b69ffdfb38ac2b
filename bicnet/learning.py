"""The update loop: sample a minibatch -> update the learner -> send back priorities -> publish.

``UpdateLoop.update`` is one update of the serial trainer and of the learner service alike: the
learning rates at their scheduled point, a minibatch from the replay (the in-process buffer or the
replay server), ``Learner.update`` (with a prioritised replay's importance weights), the
minibatch's |TD errors| back as its new priorities (a prioritised replay only), and, every
``publish_every`` updates, the publish hook (the service sends the weights to the actors). It also
holds what else the learning owns: the minibatch sampler's generator and, for GMEZO, the
zero-order exploration that moves on the finished episodes' returns.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from bicnet.agent import zero_order_exploration
from bicnet.algorithm import Learner, UpdateMetrics
from bicnet.noise import linear_schedule


def lr_fraction(cfg, env_steps: int) -> float:
    """Where the learning rates stand after ``env_steps``: 1 at the start, ``lr_final`` from total_steps on."""
    return linear_schedule(1.0, cfg.lr_final, cfg.total_steps, env_steps)


def td_priorities(learner, batch: dict[str, np.ndarray], eps: float = 1e-3) -> np.ndarray:
    """Each transition's |TD error| (mean over the agents alive in it, after the update), plus ``eps``
    so that no transition stops being sampled: the priorities of a prioritised replay."""
    with torch.no_grad():
        b = learner._tensors(batch)
        error = (learner.critic(b["obs"], b["action"], b["alive"]) - learner.critic_targets(b)).abs()
        alive = b["alive"].float()
        per_transition = (error * alive).sum(1) / alive.sum(1).clamp(min=1.0)
    return per_transition.cpu().numpy().astype(np.float32) + eps


class UpdateLoop:
    """See the module docstring. ``replay``: ``sample(batch_size, rng)`` and ``update_priorities``
    (the ``bicnet.replay_buffer.Replay`` protocol); ``prioritized()`` says whether it is prioritised
    now (a replay server's counters tell); ``publish`` is called every ``publish_every`` updates."""

    def __init__(self, cfg, learner: Learner, replay, *, prioritized: Callable[[], bool] = lambda: False,
                 publish: Callable[[], None] | None = None, publish_every: int = 1):
        self.cfg, self.learner, self.replay = cfg, learner, replay
        self.prioritized, self.publish, self.publish_every = prioritized, publish, int(publish_every)
        self.zero_order = zero_order_exploration(cfg, learner)  # GMEZO: rounds of finished episodes
        self.rng = np.random.default_rng(cfg.seed)  # the minibatches'

    def update(self, env_steps: int) -> UpdateMetrics:
        """One update at ``env_steps`` into the run (the learning rates' schedule)."""
        cfg = self.cfg
        self.learner.scale_lr(lr_fraction(cfg, env_steps))
        batch, indices = self.replay.sample(cfg.batch_size, self.rng)
        prioritized = self.prioritized()
        # a prioritised replay's importance weights correct the bias of its sampling
        weights = getattr(self.replay, "last_weights", None) if prioritized else None
        metrics = self.learner.update(batch, weights)
        if prioritized:
            self.replay.update_priorities(indices, td_priorities(self.learner, batch))
        if self.publish is not None and self.learner.updates % self.publish_every == 0:
            self.publish()
        return metrics

    def episode_finished(self, episode_return: float) -> None:
        """A finished episode's return, for GMEZO's zero-order step (nothing for the other models)."""
        if self.zero_order is not None:
            self.zero_order.episode_finished(episode_return)

    # ------------------------------------------------------------------ save / restore
    def state_dict(self) -> dict:
        """The learner (networks, targets, optimisers, counters), the generators, the zero-order state."""
        return {"learner": self.learner.state_dict(), "rng": self.rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
                "zero_order": self.zero_order.state_dict() if self.zero_order is not None else None}

    def load_state_dict(self, state: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        if self.zero_order is not None and state.get("zero_order") is not None:  # older checkpoints: a fresh round
            self.zero_order.load_state_dict(state["zero_order"])
