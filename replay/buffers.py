"""The replay server's tables: a FIFO ring with uniform sampling and a proportional prioritised one.

Both extend ``bicnet.replay_buffer.UniformReplay`` (its storage, checks and ``state_dict``) with:

- inserts as at most two slice copies per field (the ring wraps once at most), not a scatter;
- *ids*: the position of a transition in the stream of everything ever inserted. ``sample`` hands
  ids out and ``update_priorities`` takes them back, so a priority that arrives after its
  transition was evicted is recognised and dropped instead of landing on the newcomer in its slot.
  Slot of id ``i``: ``i % capacity`` (the ring's position always equals ``inserted % capacity``).
- ``sample_weighted``: ids and importance weights beside the batch (all 1 when uniform).

``PrioritizedReplay`` is Schaul et al. (2016), proportional variant: ``P(i) = p_i^a / sum p^a`` with
``p_i = priority + eps``, new transitions at the largest priority so far, stratified sampling over a
sum tree, importance weights ``(N P(i))^-b`` divided by their largest possible value (from a min tree).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bicnet.replay_buffer import UniformReplay
from proto.transitions import Batch, ReplaySpec, check_batch, check_values


class RingReplay(UniformReplay):
    """``UniformReplay`` with slice inserts, ids and ``sample_weighted`` (see the module doc)."""

    def __init__(self, capacity: int, spec: ReplaySpec):
        super().__init__(capacity, spec)
        self.stale_updates = 0  # priority updates for transitions already evicted
        for store in self._storage.values():
            store.fill(0)  # claim the memory now: the first fill then runs at full speed, not page fault by fault
        self._fields = tuple((name, shape, dtype) for name, (shape, dtype) in spec.fields().items())

    def _length(self, batch: Batch) -> int:
        """T, by a quick look that accepts exactly what ``check_batch`` accepts; ``check_batch`` (and its
        message naming the field) where anything looks off. Once per insert: worth the few lines."""
        if type(batch) is dict and len(batch) == len(self._fields):
            t = None
            for name, shape, dtype in self._fields:
                value = batch.get(name)
                if type(value) is not np.ndarray or value.dtype != dtype or value.shape[1:] != shape \
                        or value.ndim != len(shape) + 1 or (t is not None and value.shape[0] != t):
                    break
                t = value.shape[0]
            else:
                check_values(batch, self.spec)
                return t
        return check_batch(batch, self.spec)

    def insert(self, batch: Batch) -> None:
        t = self._length(batch)
        if t == 0:
            return
        skip = max(0, t - self.capacity)  # more than fits: only the newest `capacity` survive anyway
        n, pos = t - skip, (self._pos + skip) % self.capacity
        first = min(n, self.capacity - pos)
        for name, store in self._storage.items():
            values = batch[name]
            if skip == 0 and first == n:  # the usual case: one contiguous copy
                store[pos:pos + n] = values
            else:
                store[pos:pos + first] = values[skip:skip + first]
                store[:n - first] = values[skip + first:]
        self._stored(pos, n)
        self.inserted += t
        self._pos = (pos + n) % self.capacity
        self._size = min(self.capacity, self._size + n)

    def _stored(self, pos: int, n: int) -> None:
        """Hook: ``n`` transitions were written from slot ``pos`` on (wrapping)."""

    def ids_of(self, slots: np.ndarray) -> np.ndarray:
        """The id of the transition now in each of ``slots``."""
        newest = self.inserted - 1
        return newest - (newest - slots) % self.capacity

    def slots_of(self, ids: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(slots, live)`` for ``ids``: ``live`` is False where the id was evicted; ValueError for an
        id that was never handed out."""
        ids = np.asarray(ids)
        if ids.dtype.kind not in "iu" or ids.ndim != 1:
            raise ValueError(f"replay ids must be a 1-d integer array, got {ids.dtype} of shape {ids.shape}")
        if ids.size and (ids.min() < 0 or ids.max() >= self.inserted):
            raise ValueError(f"replay ids must be in 0..{self.inserted - 1} (transitions inserted so far), "
                             f"got {ids.min()}..{ids.max()}")
        live = ids >= self.inserted - self._size
        return ids % self.capacity, live

    def _draw(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``(slots, importance weights)`` of a minibatch."""
        return rng.integers(0, self._size, size=batch_size, dtype=np.int64), np.ones(batch_size, np.float32)

    def sample_weighted(self, batch_size: int, rng: np.random.Generator) -> tuple[Batch, np.ndarray, np.ndarray]:
        """``(batch, ids, weights)`` of ``batch_size`` transitions drawn with replacement."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay")
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        slots, weights = self._draw(batch_size, rng)
        batch = {name: store[slots] for name, store in self._storage.items()}
        return batch, self.ids_of(slots), weights

    def sample(self, batch_size: int, rng: np.random.Generator) -> tuple[Batch, np.ndarray]:
        batch, ids, _ = self.sample_weighted(batch_size, rng)
        return batch, ids

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """No priorities when uniform: only checks that the arguments agree (and counts stale ids)."""
        self._checked_update(indices, priorities)

    def _checked_update(self, ids: Any, priorities: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(slots, priorities)`` of the live ``ids``; ValueError for mismatched or bad arguments."""
        priorities = np.asarray(priorities, dtype=np.float64)
        if np.shape(ids) != priorities.shape:
            raise ValueError(f"indices and priorities must have the same shape, got {np.shape(ids)} "
                             f"and {priorities.shape}")
        if not np.all(np.isfinite(priorities)) or np.any(priorities < 0):
            raise ValueError("priorities must be finite and non-negative")
        slots, live = self.slots_of(ids)
        self.stale_updates += int(np.count_nonzero(~live))
        return slots[live], priorities[live]


class SegmentTree:
    """A complete binary tree over ``capacity`` leaves whose nodes hold ``op`` of their children.

    Updates recompute each touched parent from its two children (no running sums), so float error
    does not build up over millions of updates.
    """

    def __init__(self, capacity: int, op: np.ufunc, neutral: float):
        self.size = 1 << max(0, int(capacity - 1).bit_length())
        self.op, self.neutral = op, neutral
        self.tree = np.full(2 * self.size, neutral, np.float64)

    def set(self, leaves: np.ndarray, values: np.ndarray) -> None:
        nodes = leaves + self.size
        self.tree[nodes] = values
        nodes = np.unique(nodes // 2)
        while nodes[0] >= 1:
            self.tree[nodes] = self.op(self.tree[2 * nodes], self.tree[2 * nodes + 1])
            if nodes[0] == 1:
                break
            nodes = np.unique(nodes // 2)

    def leaves(self, leaves: np.ndarray) -> np.ndarray:
        return self.tree[leaves + self.size]

    @property
    def root(self) -> float:
        return float(self.tree[1])

    def find_prefix(self, mass: np.ndarray) -> np.ndarray:
        """For a sum tree: the leaf where each cumulative ``mass`` falls (never a zero leaf)."""
        nodes = np.ones(mass.shape, np.int64)
        mass = mass.astype(np.float64, copy=True)
        while nodes[0] < self.size:
            left = 2 * nodes
            left_mass = self.tree[left]
            # go right only into mass that exists: rounding must not walk into empty leaves
            right = (mass >= left_mass) & (self.tree[left + 1] > 0)
            mass = np.where(right, mass - left_mass, mass)
            nodes = np.where(right, left + 1, left)
        return nodes - self.size


class PrioritizedReplay(RingReplay):
    """Proportional prioritised replay (see the module doc): ``alpha`` shapes priorities, ``beta``
    corrects the bias, ``eps`` keeps every transition reachable."""

    def __init__(self, capacity: int, spec: ReplaySpec, alpha: float = 0.6, beta: float = 0.4, eps: float = 1e-6):
        super().__init__(capacity, spec)
        for name, value in (("alpha", alpha), ("beta", beta), ("eps", eps)):
            if not np.isfinite(value) or value < 0 or (name == "eps" and value == 0):
                raise ValueError(f"prioritized replay {name} must be a finite number "
                                 f"{'> 0' if name == 'eps' else '>= 0'}, got {value!r}")
        self.alpha, self.beta, self.eps = float(alpha), float(beta), float(eps)
        self._sum = SegmentTree(self.capacity, np.add, 0.0)
        self._min = SegmentTree(self.capacity, np.minimum, np.inf)
        self.max_priority = 1.0  # p^alpha given to new transitions: they are replayed at least once soon

    def _stored(self, pos: int, n: int) -> None:
        self._set((pos + np.arange(n)) % self.capacity, np.full(n, self.max_priority))

    def _set(self, slots: np.ndarray, scaled: np.ndarray) -> None:
        if slots.size:
            self._sum.set(slots, scaled)
            self._min.set(slots, scaled)

    def _draw(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        total = self._sum.root
        # stratified: one draw in each of batch_size equal slices of the total mass
        mass = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
        slots = self._sum.find_prefix(np.minimum(mass, np.nextafter(total, 0)))
        probs = self._sum.leaves(slots) / total
        worst = self._min.root / total  # the smallest probability: its weight is the largest
        weights = (probs / worst) ** -self.beta
        return slots, weights.astype(np.float32)

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        slots, values = self._checked_update(indices, priorities)
        scaled = (values + self.eps) ** self.alpha
        if scaled.size:
            self.max_priority = max(self.max_priority, float(scaled.max()))
        self._set(slots, scaled)

    def priorities(self) -> np.ndarray:
        """``p^alpha`` of the filled slots (slot order), for snapshots and tests."""
        return self._sum.leaves(np.arange(self._size))

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["priorities"] = self.priorities().copy()
        state["max_priority"] = self.max_priority
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        # a uniform table's snapshot has no priorities: all start equal, as new transitions do
        scaled = np.asarray(state.get("priorities", np.ones(self._size)), np.float64)
        if scaled.shape != (self._size,) or not np.all(np.isfinite(scaled)) or np.any(scaled <= 0):
            raise ValueError(f"replay state priorities must be {self._size} positive numbers, got shape {scaled.shape}")
        self._sum = SegmentTree(self.capacity, np.add, 0.0)
        self._min = SegmentTree(self.capacity, np.minimum, np.inf)
        self._set(np.arange(self._size), scaled)
        self.max_priority = float(state.get("max_priority", 1.0))


def make_table(capacity: int, spec: ReplaySpec, prioritized: bool = False, **per: float) -> RingReplay:
    """The server's table: ``PrioritizedReplay(**per)`` or the uniform ``RingReplay``."""
    return PrioritizedReplay(capacity, spec, **per) if prioritized else RingReplay(capacity, spec)
