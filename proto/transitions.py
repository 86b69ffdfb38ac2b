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

``ReplaySpec`` gives N, D and A (and, where known, the action space's bounds); ``check_batch`` is
the one check a batch passes before it is stored, sent or learned from (the in-process replay, the
replay server and the wire messages): shapes and dtypes, then values (``check_values``): every float
finite, every action within the bounds. One NaN reward in a minibatch makes every weight of the
actor and the critic NaN for good, so nothing non-finite may reach a replay.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

Batch = dict[str, np.ndarray]

FIELDS = ("obs", "action", "reward", "next_obs", "done", "alive", "next_alive")


@dataclass(frozen=True)
class ReplaySpec:
    """Per-transition shapes: ``n_agents`` agents, ``obs_dim`` features, ``action_dim`` action dims;
    ``action_low`` / ``action_high`` (A floats each, optional): the action space, which every stored
    action must lie in. The bounds come from the scenario, not from a saved state, so two specs of
    one shape are equal whatever their bounds."""

    n_agents: int
    obs_dim: int
    action_dim: int
    action_low: tuple[float, ...] | None = field(default=None, compare=False)
    action_high: tuple[float, ...] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        for name in ("n_agents", "obs_dim", "action_dim"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ReplaySpec.{name} must be a positive integer, got {value!r}")
        if (self.action_low is None) != (self.action_high is None):
            raise ValueError("ReplaySpec: give both action_low and action_high, or neither")
        if self.action_low is not None:
            low, high = (np.asarray(v, np.float32) for v in (self.action_low, self.action_high))
            if low.shape != (self.action_dim,) or high.shape != (self.action_dim,) or not (low <= high).all():
                raise ValueError(f"ReplaySpec: action_low and action_high must be {self.action_dim} floats each with "
                                 f"low <= high, got {self.action_low!r} and {self.action_high!r}")
            object.__setattr__(self, "action_low", tuple(float(v) for v in low))
            object.__setattr__(self, "action_high", tuple(float(v) for v in high))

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
    check_values(batch, spec)
    return int(length or 0)


class UnfitValues(ValueError):
    """A batch of the right shapes whose values cannot be learned from; ``kind`` says which check:
    ``"nonfinite"`` (NaN or inf in a float field) or ``"range"`` (an action outside the action space)."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


FLOAT_FIELDS = tuple(name for name, (_, dtype) in ReplaySpec(1, 1, 1).fields().items() if dtype.kind == "f")


def check_values(batch: Batch, spec: ReplaySpec) -> None:
    """UnfitValues naming the field and the first offending transition if a float is not finite or
    an action lies outside ``spec``'s bounds (when it has them). Shapes must have been checked."""
    for name in FLOAT_FIELDS:
        values = batch[name]
        if not np.isfinite(values).all():
            bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
            raise UnfitValues("nonfinite", f"transition batch field {name!r} holds non-finite values (NaN or inf) in "
                                           f"{int(bad.sum())} of {len(values)} transitions, the first at index "
                                           f"{int(np.argmax(bad))}")
    if spec.action_low is not None and len(batch["action"]):
        action = batch["action"]
        low, high = np.asarray(spec.action_low, np.float32), np.asarray(spec.action_high, np.float32)
        outside = (action < low) | (action > high)
        if outside.any():
            t, agent, k = (int(i[0]) for i in np.nonzero(outside))
            count = int(outside.reshape(len(action), -1).any(axis=1).sum())
            raise UnfitValues("range", f"transition batch field 'action' lies outside the action space in {count} "
                                       f"of {len(action)} transitions: transition {t}, agent {agent}, entry {k} is "
                                       f"{float(action[t, agent, k])!r}, the range is [{low[k]}, {high[k]}]")
