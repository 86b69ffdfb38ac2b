"""N-step transitions: what the serial trainer and every actor put into replay when ``n_step > 1``.

One-step transitions ``(s_t, a_t, r_t, s_{t+1})`` become ``(s_t, a_t, R_t, s_{t+n})`` with
``R_t = sum_{k<n} gamma^k r_{t+k}``, and the learner bootstraps with ``gamma^n`` (``build_learner``
passes it), as in the distributed DDPG of Barth-Maron et al. (2018, D4PG) and Acme's n-step adder.
Rewards travel n steps back in one update instead of n updates.

Per combat (a row of the batch) and per agent:

- an episode that ends by elimination inside the window ends the sum there; the transition is
  terminal (``done``), so nothing is bootstrapped;
- an agent that dies inside the window stops collecting rewards where it died, and its
  ``next_alive`` is false, so its target is its rewards up to its death (as a one-step chain of
  the same transitions would give it);
- a window that the step limit cuts before its n-th step is dropped: its bootstrap would need
  ``gamma^k`` for ``k < n``, which the replay's seven fields cannot say. Those are the last n - 1
  transitions of truncated combats only.

The transitions of the last n - 1 steps wait in the window; ``state_dict`` holds them, so that a
resumed serial run continues exactly.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from proto.transitions import Batch


class NStepTransitions:
    """``push`` one-step batches of B combats stepped together; get n-step batches back."""

    def __init__(self, n: int, gamma: float):
        if int(n) < 1:
            raise ValueError(f"n_step must be at least 1, got {n}")
        self.n, self.gamma = int(n), float(gamma)
        self.window: deque[tuple[Batch, np.ndarray]] = deque()

    def push(self, batch: Batch, ended: np.ndarray) -> Batch | None:
        """Add one step (``ended``: (B,) the step ended the combat, by elimination or the step
        limit); returns the n-step transitions that start n - 1 steps back, or None while the
        window fills up or when every one of them was cut by the step limit."""
        if self.n == 1:
            return batch
        self.window.append((batch, np.asarray(ended, bool).copy()))
        if len(self.window) < self.n:
            return None
        out = self._oldest()
        self.window.popleft()
        return out

    def _oldest(self) -> Batch | None:
        first = self.window[0][0]
        reward = np.zeros_like(first["reward"])
        nxt = {k: first[k].copy() for k in ("next_obs", "next_alive", "done")}
        running = np.ones(len(reward), bool)  # the first transition's combat has not ended yet
        keep = np.ones(len(reward), bool)
        for k, (step, ended) in enumerate(self.window):
            collects = running[:, None] & step["alive"]
            reward += np.where(collects, np.float32(self.gamma ** k) * step["reward"], np.float32(0))
            for key, value in nxt.items():
                value[running] = step[key][running]
            if k < self.n - 1:
                keep &= ~(running & ended & ~step["done"])  # cut short by the step limit
            running &= ~ended
        if not keep.any():
            return None
        out = {"obs": first["obs"], "action": first["action"], "reward": reward.astype(np.float32),
               "alive": first["alive"], **nxt}
        return {key: value[keep] for key, value in out.items()}

    # ------------------------------------------------------------------ save / restore
    def state_dict(self) -> dict[str, Any]:
        return {"n": self.n, "window": [{"batch": dict(b), "ended": e} for b, e in self.window]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["n"]) != self.n:
            raise ValueError(f"the saved n-step window is for n_step {state['n']}, this run has n_step {self.n}")
        self.window = deque((dict(w["batch"]), np.asarray(w["ended"], bool)) for w in state["window"])
