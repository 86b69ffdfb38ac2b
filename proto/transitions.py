"""The transition schema every part shares: what one batch of transitions holds, and its check.

A *transition batch* is a dict of numpy arrays sharing a leading axis ``T`` (T transitions, e.g.
the B combats of one ``CombatEnv.step``), for N agents with D observation features and A action
dimensions:

    obs         (T, N, D) float32   observation acted on
    action      (T, N, A) float32   action taken (after noise and clipping)
    reward      (T, N)    float32   reward of the step
    next_obs    (T, N, D) float32   observation the step ended in (``StepResult.next_obs``)
    done        (T,)      bool      the episode *terminated* (elimination); False on truncation
                                    by the step limit, so the critic still bootstraps there
    alive       (T, N)    bool      agents alive in ``obs``
    next_alive  (T, N)    bool      agents alive in ``next_obs``

``ReplaySpec`` gives N, D and A; ``check_batch`` is the one check a batch passes before it is
stored, sent or learned from (the in-process replay, the replay server and the wire messages).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

Batch = dict[str, np.ndarray]

FIELDS = ("obs", "action", "reward", "next_obs", "done", "alive", "next_alive")


@dataclass(frozen=True)
class ReplaySpec:
    """Per-transition shapes: ``n_agents`` agents, ``obs_dim`` features, ``action_dim`` action dims."""

    n_agents: int
    obs_dim: int
    action_dim: int

    def __post_init__(self) -> None:
        for name in ("n_agents", "obs_dim", "action_dim"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ReplaySpec.{name} must be a positive integer, got {value!r}")

    def fields(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """``{field: (shape of one transition, dtype)}`` in the order of ``FIELDS``."""
        n, d, a = int(self.n_agents), int(self.obs_dim), int(self.action_dim)
        f32, b = np.dtype(np.float32), np.dtype(np.bool_)
        return {
            "obs": ((n, d), f32),
            "action": ((n, a), f32),
            "reward": ((n,), f32),
            "next_obs": ((n, d), f32),
            "done": ((), b),
            "alive": ((n,), b),
            "next_alive": ((n,), b),
        }


def check_batch(batch: Any, spec: ReplaySpec) -> int:
    """T, the number of transitions in ``batch``; ValueError naming the field if any does not fit ``spec``."""
    if not isinstance(batch, dict):
        raise ValueError(f"a transition batch must be a dict of numpy arrays, got {type(batch).__name__}")
    fields = spec.fields()
    missing = [k for k in fields if k not in batch]
    extra = [k for k in batch if k not in fields]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing field(s) {', '.join(missing)}")
        if extra:
            parts.append(f"unknown field(s) {', '.join(map(str, extra))}")
        raise ValueError(f"transition batch: {'; '.join(parts)}")
    length: int | None = None
    for name, (shape, dtype) in fields.items():
        value = batch[name]
        if not isinstance(value, np.ndarray):
            raise ValueError(f"transition batch field {name!r} must be a numpy array, got {type(value).__name__}")
        if value.dtype != dtype:
            raise ValueError(f"transition batch field {name!r} must have dtype {dtype}, got {value.dtype}")
        if value.ndim != 1 + len(shape) or value.shape[1:] != shape:
            want = "(" + ", ".join(["T", *map(str, shape)]) + ("," if not shape else "") + ")"
            raise ValueError(f"transition batch field {name!r} must have shape {want}, got {value.shape}")
        if length is None:
            length = value.shape[0]
        elif value.shape[0] != length:
            raise ValueError(
                f"transition batch field {name!r} has {value.shape[0]} transitions, the others {length}"
            )
    return int(length or 0)
