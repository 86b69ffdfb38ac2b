"""Experience replay behind one small interface (Acme's adder/table split, in-process).

Transition batches follow ``proto.transitions`` (the fields, their shapes and dtypes, and the check
every batch passes). ``Replay`` is the protocol a trainer talks to; ``UniformReplay`` is the
in-process implementation, a preallocated numpy ring buffer with FIFO eviction and uniform
sampling. A prioritised or remote replay implements the same protocol.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from proto.transitions import Batch, ReplaySpec, check_batch


def replay_spec(env) -> ReplaySpec:
    """What the transitions of ``env`` (a ``combat.env.CombatEnv``) look like, its action space
    included: what every replay checks. Here, away from torch, so that a replay server starts light."""
    space = env.action_space
    return ReplaySpec(env.n_agents, env.obs_dim, space.size, tuple(space.low), tuple(space.high))


@runtime_checkable
class Replay(Protocol):
    """What a trainer needs from a replay: add transition batches, sample, feed back priorities."""

    def insert(self, batch: Batch) -> None:
        """Store a batch of T transitions (see the module doc for the fields)."""
        ...

    def sample(self, batch_size: int, rng: np.random.Generator) -> tuple[Batch, np.ndarray]:
        """``batch_size`` transitions (the same fields, leading axis ``batch_size``) and their indices."""
        ...

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """New priorities for sampled transitions (by the indices ``sample`` returned)."""
        ...

    def __len__(self) -> int:
        """Transitions currently stored."""
        ...


class UniformReplay:
    """A ring buffer of ``capacity`` transitions: FIFO eviction, uniform sampling with replacement.

    ``insert`` checks every field against ``spec`` first and stores nothing if any is wrong.
    ``sample`` returns copies and the slot indices they came from; ``update_priorities`` is a
    no-op here (uniform sampling has no priorities) and only checks its arguments agree.
    """

    def __init__(self, capacity: int, spec: ReplaySpec):
        if not isinstance(capacity, int | np.integer) or isinstance(capacity, bool) or capacity < 1:
            raise ValueError(f"replay capacity must be a positive integer, got {capacity!r}")
        if not isinstance(spec, ReplaySpec):
            raise ValueError(f"spec must be a ReplaySpec, got {type(spec).__name__}")
        self.capacity = int(capacity)
        self.spec = spec
        self._storage: Batch = {
            name: np.zeros((self.capacity, *shape), dtype) for name, (shape, dtype) in spec.fields().items()
        }
        self._pos = 0  # slot the next transition goes to
        self._size = 0  # slots filled
        self.inserted = 0  # transitions inserted over the buffer's life (evicted ones included)

    def __len__(self) -> int:
        return self._size

    @property
    def full(self) -> bool:
        return self._size == self.capacity

    def insert(self, batch: Batch) -> None:
        t = check_batch(batch, self.spec)
        if t == 0:
            return
        self.inserted += t
        skip = max(0, t - self.capacity)  # more than fits: only the newest `capacity` survive anyway
        self._pos = (self._pos + skip) % self.capacity
        t -= skip
        slots = (self._pos + np.arange(t)) % self.capacity
        for name, store in self._storage.items():
            store[slots] = batch[name][skip:]
        self._pos = (self._pos + t) % self.capacity
        self._size = min(self.capacity, self._size + t)

    def sample(self, batch_size: int, rng: np.random.Generator) -> tuple[Batch, np.ndarray]:
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay")
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        indices = rng.integers(0, self._size, size=batch_size, dtype=np.int64)
        return {name: store[indices] for name, store in self._storage.items()}, indices

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """No-op: uniform sampling ignores priorities (the shapes must still agree)."""
        if np.shape(indices) != np.shape(priorities):
            raise ValueError(
                f"indices and priorities must have the same shape, got {np.shape(indices)} and {np.shape(priorities)}"
            )

    def oldest_first(self) -> Batch:
        """Copies of the stored transitions in insertion order, oldest first."""
        return self._copies(np.arange(self._size))

    def evenly_spaced(self, n: int) -> Batch:
        """Copies of ``n`` stored transitions (all, if fewer are stored) spread evenly over the insertion
        order, oldest first: states like a uniform sample's, drawn without the run's random numbers."""
        return self._copies(np.unique(np.linspace(0, self._size - 1, min(n, self._size)).astype(np.int64)))

    def _copies(self, ages: np.ndarray) -> Batch:
        """The transitions at these places in the insertion order (0: the oldest stored)."""
        start = self._pos if self.full else 0
        order = (start + ages) % self.capacity
        return {name: store[order] for name, store in self._storage.items()}

    # -- checkpointing

    def state_dict(self) -> dict[str, Any]:
        """Counters, spec and copies of the filled slots (numpy arrays), for ``load_state_dict``."""
        return {
            "capacity": self.capacity,
            "spec": {"n_agents": int(self.spec.n_agents), "obs_dim": int(self.spec.obs_dim),
                     "action_dim": int(self.spec.action_dim)},
            "pos": self._pos,
            "size": self._size,
            "inserted": self.inserted,
            "storage": {name: store[: self._size].copy() for name, store in self._storage.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()`` output exactly; ValueError if it is for another capacity or spec."""
        spec = ReplaySpec(**state["spec"])
        if spec != self.spec or int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"replay state is for capacity {state['capacity']} and {spec}, "
                f"this replay has capacity {self.capacity} and {self.spec}"
            )
        size, pos = int(state["size"]), int(state["pos"])
        if not (0 <= size <= self.capacity and 0 <= pos < self.capacity and (size == self.capacity or pos == size)):
            raise ValueError(f"replay state has inconsistent counters size={size}, pos={pos}")
        storage = state["storage"]
        check_batch({name: np.asarray(storage[name]) for name in storage}, self.spec)
        for name, store in self._storage.items():
            values = np.asarray(storage[name])
            if values.shape[0] != size:
                raise ValueError(f"replay state field {name!r} holds {values.shape[0]} transitions, expected {size}")
            store[:size] = values
            store[size:] = 0
        self._size, self._pos, self.inserted = size, pos, int(state["inserted"])
