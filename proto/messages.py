"""Every message of the service, defined once as a dataclass, with its checks.

A message's fields are of three sorts, told apart by their annotation:

- scalars (``int``, ``float``, ``bool``, ``str``, ``str | None``, ``dict``): in the msgpack header;
- ``np.ndarray``: one raw frame, named after the field;
- ``dict[str, np.ndarray]`` (a transition batch, a state dict): one raw frame per entry, named
  ``field/key``.

``encode`` and ``decode`` run the same ``check`` (types first, then each message's own rules), so a
sender learns of a bad message before it leaves and a receiver never sees one that slipped through.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from proto.transitions import ReplaySpec
from proto.wire import ProtocolError, join, pack, split, unpack

# transition field -> (dtype, dimensions), from the replay buffer's own spec; the scenario's sizes are
# the replay server's check, not the protocol's
TRANSITION_FIELDS = {name: (dtype, 1 + len(shape)) for name, (shape, dtype) in ReplaySpec(1, 1, 1).fields().items()}
_INT64 = (-(2**63), 2**63 - 1)


class Message:
    """Base of all messages: ``KIND`` names it on the wire; ``check`` raises ProtocolError if a field is bad."""

    KIND: ClassVar[str]

    def check(self) -> None:
        """The message's own rules beyond field types (shapes that must agree, ranges)."""


def _kinds(cls) -> dict[str, str]:
    """``{field: sort}`` with sort one of int, float, bool, str, optstr, dict, array, arrays (cached)."""
    cached = _FIELD_SORTS.get(cls)
    if cached is None:
        hints = typing.get_type_hints(cls)
        cached = {f.name: _sort(cls.KIND, f.name, hints[f.name]) for f in dataclasses.fields(cls)}
        _FIELD_SORTS[cls] = cached
    return cached


_FIELD_SORTS: dict[type, dict[str, str]] = {}
_SORTS = {int: "int", float: "float", bool: "bool", str: "str", str | None: "optstr", dict: "dict",
          np.ndarray: "array", dict[str, np.ndarray]: "arrays"}


def _sort(kind: str, name: str, hint: Any) -> str:
    for annotation, sort in _SORTS.items():
        if hint == annotation:
            return sort
    raise TypeError(f"{kind}.{name}: unsupported annotation {hint!r}")


def _check_scalar(kind: str, name: str, sort: str, value: Any) -> Any:
    """``value`` as the wire carries it; ProtocolError naming the field if it has the wrong type."""
    if sort == "int":
        if isinstance(value, np.integer):
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool) or not _INT64[0] <= value <= _INT64[1]:
            raise ProtocolError(f"{kind}.{name} must be a 64-bit integer, got {value!r}")
    elif sort == "float":
        if isinstance(value, int | np.integer | np.floating) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, float):
            raise ProtocolError(f"{kind}.{name} must be a number, got {value!r}")
    elif sort == "bool":
        if isinstance(value, np.bool_):
            value = bool(value)
        if not isinstance(value, bool):
            raise ProtocolError(f"{kind}.{name} must be a boolean, got {value!r}")
    elif sort in ("str", "optstr"):
        if not (isinstance(value, str) or (sort == "optstr" and value is None)):
            raise ProtocolError(f"{kind}.{name} must be a string{' or None' if sort == 'optstr' else ''}, "
                                f"got {type(value).__name__}")
    elif sort == "dict":
        _check_plain(f"{kind}.{name}", value)
    return value


def _check_plain(where: str, value: Any, depth: int = 0) -> None:
    """Only msgpack's own types (no extension types, no objects) in a free-form dict such as a config."""
    if depth > 16:
        raise ProtocolError(f"{where} is nested too deeply")
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise ProtocolError(f"{where}: keys must be strings, got {key!r}")
            _check_plain(f"{where}.{key}", item, depth + 1)
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_plain(f"{where}[{i}]", item, depth + 1)
    elif depth == 0:
        raise ProtocolError(f"{where} must be a dict, got {type(value).__name__}")
    elif value is not None and not isinstance(value, bool | int | float | str):
        raise ProtocolError(f"{where} must be a plain value (bool, int, float, str, None, list, dict), "
                            f"got {type(value).__name__}")


def _split_fields(msg: Message) -> tuple[dict, dict[str, np.ndarray]]:
    fields, arrays = {}, {}
    for name, sort in _kinds(type(msg)).items():
        value = getattr(msg, name)
        if sort == "array":
            arrays[name] = value
        elif sort == "arrays":
            if not isinstance(value, dict):
                raise ProtocolError(f"{msg.KIND}.{name} must be a dict of numpy arrays, got {type(value).__name__}")
            for key, array in value.items():
                if not isinstance(key, str) or not key:
                    raise ProtocolError(f"{msg.KIND}.{name}: keys must be non-empty strings, got {key!r}")
                arrays[f"{name}/{key}"] = array
        else:
            fields[name] = _check_scalar(msg.KIND, name, sort, value)
    return fields, arrays


def encode(msg: Message, packed: bool = False, into: np.ndarray | None = None) -> list:
    """The frames of ``msg`` (header first) for ``send_multipart(frames, copy=False)``; checked first.

    ``packed``: all arrays copied into one frame instead of one zero-copy frame each (see
    ``proto.wire.pack``, also for ``into``); ``decode`` reads both."""
    if not isinstance(msg, Message):
        raise ProtocolError(f"only proto messages can be encoded, got {type(msg).__name__}")
    fields, arrays = _split_fields(msg)
    for name, array in arrays.items():
        if not isinstance(array, np.ndarray):
            raise ProtocolError(f"{msg.KIND}.{name} must be a numpy array, got {type(array).__name__}")
    msg.check()
    return pack(msg.KIND, fields, arrays, packed, into)


def encode_bytes(msg: Message) -> bytes:
    """``msg`` as one buffer (Redis values, files); ``decode`` reads it back."""
    return join(encode(msg))


def decode(data, expect: type[Message] | tuple[type[Message], ...] | None = None,
           max_bytes: int | None = None) -> Message:
    """The message in ``data`` (a frame list from ``encode`` or a buffer from ``encode_bytes``).

    ``expect`` restricts the accepted kinds; ``max_bytes`` refuses larger messages. Arrays are
    views of the received buffers, read-only for bytes and zmq frames (``np.array(a)`` copies). Raises
    ProtocolError naming the problem: not a message, version, unknown or unexpected kind, a field
    missing or of the wrong type, an array of the wrong dtype, size or shape.
    """
    frames = split(data, max_bytes) if isinstance(data, bytes | bytearray | memoryview) else data
    kind, fields, arrays = unpack(frames, max_bytes)
    cls = MESSAGES.get(kind)
    if cls is None:
        raise ProtocolError(f"unknown message type {kind!r} (known: {', '.join(MESSAGES)})")
    if expect is not None and not issubclass(cls, expect):
        names = ", ".join(c.KIND for c in (expect if isinstance(expect, tuple) else (expect,)))
        raise ProtocolError(f"unexpected message type {kind!r} here (expected {names})")
    return _build(cls, fields, arrays)


def _build(cls: type[Message], fields: dict, arrays: dict[str, np.ndarray]) -> Message:
    values: dict[str, Any] = {}
    sorts = _kinds(cls)
    grouped: dict[str, dict[str, np.ndarray]] = {n: {} for n, s in sorts.items() if s == "arrays"}
    for name, array in arrays.items():
        group, _, key = name.partition("/")
        if key and group in grouped:
            grouped[group][key] = array
        elif not key and sorts.get(name) == "array":
            values[name] = array
        else:
            raise ProtocolError(f"{cls.KIND}: unexpected array {name!r}")
    values.update(grouped)
    unknown = set(fields) - set(sorts)
    if unknown:
        raise ProtocolError(f"{cls.KIND}: unknown field(s) {', '.join(sorted(map(str, unknown)))}")
    for name, sort in sorts.items():
        if sort in ("array", "arrays"):
            if name not in values:
                raise ProtocolError(f"{cls.KIND}: missing array {name!r}")
        elif name not in fields:
            raise ProtocolError(f"{cls.KIND}: missing field {name!r}")
        else:
            values[name] = _check_scalar(cls.KIND, name, sort, fields[name])
    msg = cls(**values)
    msg.check()
    return msg


# ---------------------------------------------------------------------------------------- checks

def _need(cond: bool, text: str) -> None:
    if not cond:
        raise ProtocolError(text)


def _check_vector(kind: str, name: str, array: np.ndarray, dtypes: tuple, length: int | None = None) -> None:
    _need(array.dtype in [np.dtype(d) for d in dtypes],
          f"{kind}.{name} must have dtype {' or '.join(str(np.dtype(d)) for d in dtypes)}, got {array.dtype}")
    _need(array.ndim == 1, f"{kind}.{name} must be one-dimensional, got shape {array.shape}")
    if length is not None:
        _need(array.shape[0] == length, f"{kind}.{name} has {array.shape[0]} entries, expected {length}")


def check_transitions(kind: str, batch: dict[str, np.ndarray]) -> int:
    """T, the transitions in ``batch``; ProtocolError unless it has exactly the 7 fields, their dtypes
    and dimensions, and shapes that agree with each other (T everywhere, N agents, obs == next_obs)."""
    missing = [k for k in TRANSITION_FIELDS if k not in batch]
    extra = [k for k in batch if k not in TRANSITION_FIELDS]
    _need(not missing and not extra, f"{kind}: transition fields must be {', '.join(TRANSITION_FIELDS)}"
          + (f"; missing {', '.join(missing)}" if missing else "") + (f"; unknown {', '.join(extra)}" if extra else ""))
    for name, (dtype, ndim) in TRANSITION_FIELDS.items():  # plain ifs: this runs on every batch
        value = batch[name]
        if value.dtype != dtype:
            raise ProtocolError(f"{kind}.{name} must have dtype {np.dtype(dtype)}, got {value.dtype}")
        if value.ndim != ndim:
            raise ProtocolError(f"{kind}.{name} must have {ndim} dimension(s), got shape {value.shape}")
    t, n = batch["obs"].shape[:2]
    for name, value in batch.items():
        if value.shape[0] != t:
            raise ProtocolError(f"{kind}.{name} has {value.shape[0]} transitions, obs has {t}")
        if value.ndim > 1 and value.shape[1] != n:
            raise ProtocolError(f"{kind}.{name} has {value.shape[1]} agents, obs has {n}")
    if batch["next_obs"].shape != batch["obs"].shape:
        raise ProtocolError(f"{kind}.next_obs has shape {batch['next_obs'].shape}, obs has {batch['obs'].shape}")
    return int(t)


# -------------------------------------------------------------------------------------- messages

@dataclass
class TransitionBatch(Message):
    """Actor -> replay: T transitions; ``seq`` counts the batches of one adder ``session`` from 0."""

    KIND: ClassVar[str] = "TransitionBatch"
    actor_id: int
    seq: int
    batch: dict[str, np.ndarray]
    session: int = 0  # random per ReplayAdder, so a restarted actor's seq 0 is not taken for a duplicate

    def check(self) -> None:
        _need(self.actor_id >= 0 and self.seq >= 0, f"{self.KIND}: actor_id and seq must be >= 0")
        check_transitions(self.KIND, self.batch)


@dataclass
class Ack(Message):
    """Replay -> actor: every batch up to ``seq`` stored (ok), or batch ``seq`` refused (``error`` says why);
    ``credit`` is how many batches the actor may have unacknowledged (the back-pressure window)."""

    KIND: ClassVar[str] = "Ack"
    seq: int
    ok: bool
    credit: int
    error: str = ""
    server_id: int = 0  # random per server start: a client that sees it change knows its in-flight work is lost


@dataclass
class Error(Message):
    """Reply to a message that could not even be read (no seq to acknowledge); the text says why."""

    KIND: ClassVar[str] = "Error"
    error: str


@dataclass
class SampleRequest(Message):
    """Learner -> replay: one minibatch of ``batch_size`` transitions, answered with ``request_id``."""

    KIND: ClassVar[str] = "SampleRequest"
    request_id: int
    batch_size: int

    def check(self) -> None:
        _need(1 <= self.batch_size <= 1 << 20, f"{self.KIND}.batch_size must be in 1..{1 << 20}, "
                                               f"got {self.batch_size}")


@dataclass
class SampleBatch(Message):
    """Replay -> learner: a minibatch, the buffer ``indices`` it came from and importance ``weights``
    (all 1 for uniform sampling)."""

    KIND: ClassVar[str] = "SampleBatch"
    request_id: int
    batch: dict[str, np.ndarray]
    indices: np.ndarray
    weights: np.ndarray
    server_id: int = 0  # as in Ack

    def check(self) -> None:
        t = check_transitions(self.KIND, self.batch)
        _check_vector(self.KIND, "indices", self.indices, (np.int64,), t)
        _check_vector(self.KIND, "weights", self.weights, (np.float32,), t)


@dataclass
class PriorityUpdate(Message):
    """Learner -> replay: new priorities (finite, >= 0) for the sampled ``indices``."""

    KIND: ClassVar[str] = "PriorityUpdate"
    indices: np.ndarray
    priorities: np.ndarray

    def check(self) -> None:
        _check_vector(self.KIND, "indices", self.indices, (np.int64,))
        _check_vector(self.KIND, "priorities", self.priorities, (np.float32, np.float64), self.indices.shape[0])
        _need(bool(np.all(np.isfinite(self.priorities)) and np.all(self.priorities >= 0)),
              f"{self.KIND}.priorities must be finite and non-negative")


@dataclass
class StatsRequest(Message):
    """Anyone -> replay: the server's counters (also a liveness probe: answered at once)."""

    KIND: ClassVar[str] = "StatsRequest"
    request_id: int = 0


@dataclass
class Stats(Message):
    """Replay -> asker: ``values`` maps counter names (size, capacity, inserted, gaps, refused, ..., server_id)
    to numbers."""

    KIND: ClassVar[str] = "Stats"
    request_id: int
    values: dict

    def check(self) -> None:
        for key, value in self.values.items():
            _need(isinstance(value, int | float) and not isinstance(value, bool),
                  f"{self.KIND}.values[{key!r}] must be a number, got {value!r}")


@dataclass
class Weights(Message):
    """Learner -> Redis -> actors: the policy's parameters, ``tensors`` as name -> float32 array."""

    KIND: ClassVar[str] = "Weights"
    version: int
    model: str
    tensors: dict[str, np.ndarray]

    def check(self) -> None:
        _need(self.version >= 0, f"{self.KIND}.version must be >= 0, got {self.version}")
        for name, value in self.tensors.items():
            _need(value.dtype.kind == "f" and value.dtype.itemsize == 4,  # either byte order: encode makes it <f4
                  f"{self.KIND}.tensors[{name!r}] must have dtype float32, got {value.dtype}")


@dataclass
class EpisodeResult(Message):
    """Actor -> Redis -> learner: one finished training episode."""

    KIND: ClassVar[str] = "EpisodeResult"
    actor_id: int
    won: bool
    return_: float  # "return" is a Python keyword
    length: int
    weights_version: int
    env_steps: int

    def check(self) -> None:
        _need(math.isfinite(self.return_), f"{self.KIND}.return_ must be finite, got {self.return_}")
        _need(self.length >= 0 and self.env_steps >= 0, f"{self.KIND}: length and env_steps must be >= 0")


@dataclass
class Heartbeat(Message):
    """Actor -> Redis: alive, with its progress; ``time`` is the sender's Unix time."""

    KIND: ClassVar[str] = "Heartbeat"
    actor_id: int
    pid: int
    env_steps: int
    weights_version: int
    time: float


@dataclass
class RunMetadata(Message):
    """Learner -> Redis -> actors, evaluator: what the run is (``config``: the TrainConfig as a plain dict)."""

    KIND: ClassVar[str] = "RunMetadata"
    run_id: str
    scenario: str
    model: str
    config: dict = field(default_factory=dict)
    mlflow_run_id: str | None = None


MESSAGES: dict[str, type[Message]] = {
    cls.KIND: cls for cls in (TransitionBatch, Ack, Error, SampleRequest, SampleBatch, PriorityUpdate,
                              StatsRequest, Stats, Weights, EpisodeResult, Heartbeat, RunMetadata)
}
