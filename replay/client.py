"""Clients of the replay server: ``ReplayAdder`` for actors, ``RemoteReplay`` for learners.

``ReplayAdder.add`` sends one ``TransitionBatch`` and returns at once while the server's credit
(the number of unacknowledged batches it allows) lasts; past it, ``add`` blocks until an Ack frees
a place, up to ``timeout`` seconds, then raises ``TimeoutError`` saying whether the server is
silent or alive and holding back (its rate limiter). Batches are kept until acknowledged and sent
again after a reconnect (see ``replay.connection``), so a server restart loses nothing the client
still held.

With ``chunk_bytes`` the adder gathers consecutive batches into one message of about that size
(or whatever it holds after ``max_delay`` seconds, or at ``flush``): each message costs both ends
a fixed price in Python (encode, decode, checks, acknowledgement), so a few large messages carry
far more transitions per second than many small ones (docs/replay.md, "Throughput"). A batch
that raises ``TimeoutError`` was not taken: the caller adds it again.

``RemoteReplay`` implements ``bicnet.replay_buffer.Replay``: a background thread keeps ``prefetch``
sample requests in flight, so ``sample`` usually returns a minibatch that is already there;
``wait_time`` adds up the seconds it did have to wait.
"""

from __future__ import annotations

import itertools
import math
import queue
import secrets
import threading
import time
from collections import OrderedDict, deque
from typing import Any

import numpy as np
import zmq

from control.keys import ClientKeys
from proto import (
    Ack,
    Error,
    PriorityUpdate,
    ProtocolError,
    SampleBatch,
    SampleRequest,
    Stats,
    StatsRequest,
    TransitionBatch,
    check_transitions,
    encode,
)
from proto.transitions import Batch
from proto.wire import ALIGN
from replay.connection import Link


class ReplayRefused(ValueError):
    """The replay server refused a batch or request; the text is the server's reason."""


class ReplayAdder:
    """Streams transition batches of actor ``actor_id`` to the server's ingest ``endpoint``."""

    def __init__(self, endpoint: str, actor_id: int, *, timeout: float = 60.0, probe_after: float = 2.0,
                 initial_credit: int = 4, chunk_bytes: int = 0, max_delay: float = 0.2,
                 context: zmq.Context | None = None, curve: ClientKeys | None = None):
        if not isinstance(actor_id, int) or actor_id < 0:
            raise ValueError(f"actor_id must be a non-negative integer, got {actor_id!r}")
        if not isinstance(chunk_bytes, int) or chunk_bytes < 0:
            raise ValueError(f"chunk_bytes must be a non-negative integer, got {chunk_bytes!r}")
        if not max_delay >= 0:
            raise ValueError(f"max_delay must be a non-negative number of seconds, got {max_delay!r}")
        self.actor_id, self.timeout = actor_id, float(timeout)
        self.chunk_bytes, self.max_delay = chunk_bytes, float(max_delay)
        self.session = secrets.randbits(63)  # a restarted actor is a new session: its seq 0 is no resend
        self.seq = 0  # the sequence number of the next message encoded
        self.credit = initial_credit  # until the server's first Ack says how many it allows
        self._unacked: OrderedDict[int, list[bytes]] = OrderedDict()
        self._chunk: _Chunk | None = None  # batches being gathered (chunk_bytes > 0)
        self._ready: deque[tuple] = deque()  # encoded chunks not sent yet (the window was full)
        self._buffers: list[np.ndarray] = []  # chunk data frames the server has acknowledged, for reuse
        self._resent_below = 0  # messages under this seq may have been sent twice: their buffers are not reused
        self.acked = 0
        self.link = Link(endpoint, self._resend, probe_after=probe_after, context=context, curve=curve)

    def add(self, batch: Batch) -> None:
        """Send ``batch`` (the 7 transition fields, leading axis T) as the next sequence number (or, with
        ``chunk_bytes``, as part of the next message)."""
        if self.chunk_bytes:
            self._add_to_chunk(batch)
            return
        # packed: one data frame (cheaper to send than seven), and a copy of its own, so the caller may
        # reuse its arrays at once while this one waits for its Ack (and perhaps a resend)
        message = self._encode(batch)
        try:
            self._wait(self._window_open, "a place in the send window")
        except Exception:  # a timeout, or the server refusing an earlier batch: this one was not taken
            self.seq -= 1  # so the caller's next add goes under the same number
            raise
        self._send(message)

    def _add_to_chunk(self, batch: Batch) -> None:
        self._send_ready(block=True)  # first what earlier adds finished: until then this batch is not taken
        if self._chunk is not None and not self._chunk.same_layout(batch):
            self._finish_chunk()
            self._chunk = None  # another layout, or no arrays at all
        if self._chunk is None and _Chunk.usable(batch):
            # a new layout is checked now (the batches that join it share it), so a bad batch is refused by
            # its own add, naming the field, and not by a later one when the chunk is encoded
            check_transitions(TransitionBatch.KIND, batch)
            self._chunk = _Chunk(batch, self.chunk_bytes)
        if self._chunk is None:
            self._ready.append(self._encode(batch))  # not a transition batch: encode refuses it, naming why
        else:
            if not self._chunk.has_room(batch):
                self._finish_chunk()
            self._chunk.append(batch)
            if self._chunk.full or self._chunk.age() >= self.max_delay:
                self._finish_chunk()
        self._send_ready(block=False)

    def _finish_chunk(self) -> None:
        if self._chunk is not None and self._chunk.size:
            # encode copies (the chunk's arrays are reused) into a frame buffer the server has acknowledged
            into = self._buffers.pop() if self._buffers else np.empty(self._chunk.frame_bytes, np.uint8)
            self._ready.append(self._encode(self._chunk.batch(), into))
            self._chunk.clear()

    def _send_ready(self, block: bool, timeout: float | None = None) -> None:
        while self._ready:
            if block:
                self._wait(self._window_open, "a place in the send window", timeout)
            else:
                self._take_acks(0.0)
                if not self._window_open():
                    return
            self._send(self._ready.popleft())

    def _encode(self, batch: Batch, into: np.ndarray | None = None) -> tuple[int, list, int]:
        """``(seq, frames, transitions)`` of the next message; seq only moves once encoding succeeded."""
        frames = encode(TransitionBatch(actor_id=self.actor_id, seq=self.seq, batch=batch, session=self.session),
                        packed=True, into=into)
        self.seq += 1
        return self.seq - 1, frames, len(batch["done"])

    def _send(self, message: tuple[int, list, int]) -> None:
        seq, frames, _ = message
        self.link.send(frames)
        self._unacked[seq] = frames

    def _window_open(self) -> bool:
        return len(self._unacked) < self.credit

    def flush(self, timeout: float | None = None) -> None:
        """Send what is gathered and wait until the server has acknowledged every batch."""
        self._finish_chunk()
        self._send_ready(block=True, timeout=timeout)
        self._wait(lambda: not self._unacked, "acknowledgement of every batch", timeout)

    @property
    def in_flight(self) -> int:
        """Messages sent and not acknowledged yet."""
        return len(self._unacked)

    @property
    def held(self) -> int:
        """Transitions taken by ``add`` and not sent yet (gathered into a chunk, or waiting for the window)."""
        return (self._chunk.size if self._chunk is not None else 0) + sum(t for _, _, t in self._ready)

    def _wait(self, ready, what: str, timeout: float | None = None) -> None:
        self._take_acks(0.0)
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while not ready():
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(self._timeout_text(what, timeout))
            self._take_acks(left)

    def _take_acks(self, timeout: float) -> None:
        """Handle what the server sent within ``timeout`` s (returns after the first message, or at once
        with 0 once nothing is waiting)."""
        msg = self.link.poll(timeout, expecting=bool(self._unacked))
        while msg is not None:
            if isinstance(msg, Ack):
                self.credit = max(1, msg.credit)
                if msg.ok:  # cumulative: every batch up to seq is stored
                    while self._unacked and next(iter(self._unacked)) <= msg.seq:
                        self._recycle(*self._unacked.popitem(last=False))
                        self.acked += 1
                else:
                    self._unacked.pop(msg.seq, None)
                    raise ReplayRefused(f"replay server {self.link.endpoint} refused batch {msg.seq} of actor "
                                        f"{self.actor_id}: {msg.error}")
            elif isinstance(msg, Error):
                raise ReplayRefused(f"replay server {self.link.endpoint} could not read a message: {msg.error}")
            msg = self.link.poll(0.0, expecting=bool(self._unacked))

    def _recycle(self, seq: int, frames: list) -> None:
        """Keep an acknowledged chunk's data buffer: the server has it, nothing reads it any more. Not one
        sent twice (a resend): a second copy may still wait in a ZeroMQ queue."""
        base = getattr(frames[-1], "base", None)
        if seq >= self._resent_below and self._chunk is not None and isinstance(base, np.ndarray) \
                and base.nbytes == self._chunk.frame_bytes and len(self._buffers) < 4:
            self._buffers.append(base)

    def _resend(self) -> None:
        self._resent_below = self.seq
        for frames in self._unacked.values():
            self.link.send(frames)

    def _timeout_text(self, what: str, timeout: float | None) -> str:
        waited = self.timeout if timeout is None else timeout
        silent = self.link.silent_for()
        state = (self.link.refusal() or
                 (f"it has said nothing for {silent:.0f} s (is it running at {self.link.endpoint}?)"
                  if silent > 2 * self.link.probe_after else
                  "it is alive but holds the batches back (its samples-per-insert rate limiter waits for the learner)"))
        return (f"waited {waited:g} s for {what} from the replay server "
                f"({len(self._unacked)} batches unacknowledged, credit {self.credit}): {state}")

    def close(self, flush_timeout: float = 0.0) -> None:
        """Close the socket, after waiting up to ``flush_timeout`` s for outstanding acknowledgements."""
        try:
            if flush_timeout > 0 and (self._unacked or self.held):
                self.flush(flush_timeout)
        finally:
            self.link.close()

    def __enter__(self) -> ReplayAdder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Chunk:
    """Consecutive transition batches of one layout copied into preallocated arrays of about ``nbytes``."""

    def __init__(self, first: Batch, nbytes: int):
        self.layout = {name: (a.shape[1:], a.dtype) for name, a in first.items()}
        row = sum(math.prod(shape) * dtype.itemsize for shape, dtype in self.layout.values())
        self.row_bytes, self.nbytes = max(1, row), nbytes
        self.capacity = -(-nbytes // self.row_bytes) + len(first["done"])  # the target, plus one more batch
        self.arrays = {name: np.empty((self.capacity, *shape), dtype) for name, (shape, dtype) in self.layout.items()}
        self.size = 0
        self.started = time.monotonic()

    @staticmethod
    def usable(batch: Batch) -> bool:
        """A dict of numpy arrays with at least one dimension and ``done`` among them (else encode
        it alone: its checks name what is wrong)."""
        return type(batch) is dict and "done" in batch and all(
            type(a) is np.ndarray and a.ndim >= 1 and len(a) == len(batch["done"]) for a in batch.values())

    def same_layout(self, batch: Batch) -> bool:
        """Arrays of this chunk's fields, dtypes and per-transition shapes, with one T (plain loop: per add)."""
        if type(batch) is not dict or batch.keys() != self.layout.keys():
            return False
        t = len(batch["done"]) if type(batch["done"]) is np.ndarray and batch["done"].ndim else -1
        for name, a in batch.items():
            shape, dtype = self.layout[name]
            if type(a) is not np.ndarray or a.ndim == 0 or len(a) != t or a.shape[1:] != shape or a.dtype != dtype:
                return False
        return True

    @property
    def frame_bytes(self) -> int:
        """The packed data frame of a full chunk, with room for the alignment gaps."""
        return self.capacity * self.row_bytes + ALIGN * len(self.layout)

    def has_room(self, batch: Batch) -> bool:
        return self.size + len(batch["done"]) <= self.capacity

    def append(self, batch: Batch) -> None:
        if self.size + len(batch["done"]) > self.capacity:  # a batch larger than any before: grow
            self.capacity = self.size + len(batch["done"])
            grown = {name: np.empty((self.capacity, *a.shape[1:]), a.dtype) for name, a in self.arrays.items()}
            for name, a in self.arrays.items():
                grown[name][:self.size] = a[:self.size]
            self.arrays = grown
        if not self.size:
            self.started = time.monotonic()
        t = len(batch["done"])
        for name, a in batch.items():
            self.arrays[name][self.size:self.size + t] = a
        self.size += t

    @property
    def full(self) -> bool:
        return self.size * self.row_bytes >= self.nbytes

    def age(self) -> float:
        return time.monotonic() - self.started

    def batch(self) -> Batch:
        return {name: a[:self.size] for name, a in self.arrays.items()}

    def clear(self) -> None:
        self.size = 0


class RemoteReplay:
    """The ``Replay`` protocol over the server's sample ``endpoint``, with ``prefetch`` minibatches in flight.

    ``sample`` ignores its ``rng``: the server draws (with its own seed). Minibatch arrays are
    writable copies owned by the caller. ``last_weights`` holds the importance weights of the last
    minibatch (all 1 unless the server is prioritised); ``sample_weighted`` returns them too.
    """

    def __init__(self, endpoint: str, prefetch: int = 4, *, timeout: float = 60.0, probe_after: float = 2.0,
                 context: zmq.Context | None = None, curve: ClientKeys | None = None):
        if not isinstance(prefetch, int) or prefetch < 1:
            raise ValueError(f"prefetch must be a positive integer, got {prefetch!r}")
        self.endpoint, self.prefetch, self.timeout = endpoint, prefetch, float(timeout)
        self.context = context or zmq.Context.instance()
        self.wait_time = 0.0  # seconds sample() spent waiting for a minibatch
        self.last_weights: np.ndarray | None = None
        self._ready: queue.Queue = queue.Queue()  # (batch_size, batch, ids, weights) or an exception
        self._replies: queue.Queue = queue.Queue()  # Stats replies
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._batch_size: int | None = None
        pipe_name = f"inproc://remote-replay-{id(self)}-{secrets.token_hex(4)}"
        self._pipe = self.context.socket(zmq.PAIR)  # this side: the caller's thread, under _lock
        self._pipe.setsockopt(zmq.LINGER, 0)
        self._pipe.bind(pipe_name)
        self._worker = _Prefetcher(endpoint, pipe_name, prefetch, probe_after, self.context, self._ready,
                                   self._replies, curve)
        self._worker.start()

    # --------------------------------------------------------------------- the Replay protocol
    def sample(self, batch_size: int, rng: np.random.Generator | None = None) -> tuple[Batch, np.ndarray]:
        batch, ids, _ = self.sample_weighted(batch_size)
        return batch, ids

    def sample_weighted(self, batch_size: int) -> tuple[Batch, np.ndarray, np.ndarray]:
        """``(batch, ids, importance weights)`` of one minibatch of ``batch_size`` transitions."""
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        if batch_size != self._batch_size:
            self._command([b"size", batch_size.to_bytes(8, "little")])
            self._batch_size = batch_size
        t0 = time.perf_counter()
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                item = self._ready.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.wait_time += time.perf_counter() - t0
                raise TimeoutError(f"no minibatch from the replay server at {self.endpoint} in {self.timeout:.0f} s: "
                                   + (self._worker.refusal or "is it running, does it hold enough transitions, or "
                                                              "does its rate limiter wait for actors?")) from None
            if isinstance(item, Exception):
                raise item
            self._command([b"took"])
            size, batch, ids, weights = item
            if size == batch_size:  # minibatches prefetched for an older batch size are dropped
                break
        self.wait_time += time.perf_counter() - t0
        self.last_weights = weights
        return batch, ids, weights

    @property
    def prefetched(self) -> int:
        """Minibatches that arrived and wait for ``sample``."""
        return self._ready.qsize()

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        msg = PriorityUpdate(indices=np.asarray(indices, np.int64), priorities=np.asarray(priorities, np.float32))
        self._command([b"send", *encode(msg)])

    def insert(self, batch: Batch) -> None:
        raise NotImplementedError("RemoteReplay only samples; actors add transitions with replay.client.ReplayAdder")

    def __len__(self) -> int:
        return int(self.stats()["size"])

    def stats(self, timeout: float | None = None) -> dict[str, Any]:
        """The server's counters (size, inserted, gaps, refused, ...) plus this client's wait_time and
        reconnects; TimeoutError if the server does not answer."""
        request_id = next(self._ids)
        self._command([b"stats", request_id.to_bytes(8, "little")])
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            try:
                reply = self._replies.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"the replay server at {self.endpoint} did not answer a stats request "
                                   f"in {self.timeout:.0f} s ({self._worker.refusal or 'is it running?'})") from None
            if isinstance(reply, Exception):
                raise reply
            if reply.request_id == request_id:
                return dict(reply.values, wait_time=self.wait_time, reconnects=self._worker.reconnects,
                            resends=self._worker.resends)

    def _command(self, frames: list) -> None:
        if not self._worker.is_alive():
            raise RuntimeError(f"RemoteReplay for {self.endpoint} is closed")
        with self._lock:
            self._pipe.send_multipart(frames, copy=False)

    def close(self) -> None:
        if self._worker.is_alive():
            with self._lock:
                self._pipe.send_multipart([b"stop"])
            self._worker.join(10)
        self._pipe.close(linger=0)

    def __enter__(self) -> RemoteReplay:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Prefetcher(threading.Thread):
    """Owns the DEALER: keeps ``prefetch`` sample requests in flight, forwards the caller's messages."""

    def __init__(self, endpoint, pipe_name, prefetch, probe_after, context, ready, replies, curve=None):
        super().__init__(name="remote-replay-prefetch", daemon=True)
        self.endpoint, self.pipe_name, self.prefetch, self.probe_after = endpoint, pipe_name, prefetch, probe_after
        self.curve = curve
        self.refusal: str | None = None  # why the server turned this client away at the handshake, if it did
        self.context, self.ready, self.replies = context, ready, replies
        self.outstanding: dict[int, int] = {}  # request_id -> batch_size
        self.stats_wanted: set[int] = set()  # request_ids of stats requests not yet answered
        self.batch_size: int | None = None
        self.ids = itertools.count(1)
        self.reconnects = self.resends = 0

    def run(self) -> None:
        pipe = self.context.socket(zmq.PAIR)
        pipe.setsockopt(zmq.LINGER, 0)
        pipe.connect(self.pipe_name)
        link = Link(self.endpoint, lambda: self._reissue(link), probe_after=self.probe_after, context=self.context,
                    curve=self.curve)
        try:
            while True:
                self._top_up(link)
                wait = link.tick(expecting=bool(self.outstanding or self.stats_wanted))
                poller = zmq.Poller()  # anew each time: a reconnect replaces the link's socket
                poller.register(pipe, zmq.POLLIN)
                poller.register(link.socket, zmq.POLLIN)
                events = dict(poller.poll(int(wait * 1000) + 1))
                if pipe in events and not self._command(pipe.recv_multipart(copy=False), link):
                    return
                self._receive(link)
                self.reconnects, self.resends = link.reconnects, link.resends
                self.refusal = link.refusal()
        finally:
            link.close()
            pipe.close(linger=0)

    def _receive(self, link: Link) -> None:
        while True:
            try:
                msg = link.receive()
            except ProtocolError as err:
                self.ready.put(ProtocolError(f"unreadable reply from the replay server at {self.endpoint}: {err}"))
                continue
            if msg is None:
                return
            self._deliver(msg)

    def _top_up(self, link: Link) -> None:
        while self.batch_size and len(self.outstanding) + self.ready.qsize() < self.prefetch:
            request_id = next(self.ids)
            self.outstanding[request_id] = self.batch_size
            link.send_message(SampleRequest(request_id=request_id, batch_size=self.batch_size))

    def _reissue(self, link: Link) -> None:
        for request_id, size in self.outstanding.items():
            link.send_message(SampleRequest(request_id=request_id, batch_size=size))
        for request_id in self.stats_wanted:
            link.send_message(StatsRequest(request_id=request_id))

    def _command(self, frames: list, link: Link) -> bool:
        verb = frames[0].bytes
        if verb == b"stop":
            return False
        if verb == b"took":  # the caller took a minibatch: the loop tops the requests up again
            return True
        if verb == b"size":
            self.batch_size = int.from_bytes(frames[1].bytes, "little")
        elif verb == b"stats":
            request_id = int.from_bytes(frames[1].bytes, "little")
            self.stats_wanted.add(request_id)
            link.send_message(StatsRequest(request_id=request_id))
        elif verb == b"send":
            link.send(frames[1:])
        return True

    def _deliver(self, msg) -> None:
        if isinstance(msg, SampleBatch):
            size = self.outstanding.pop(msg.request_id, None)
            if size is not None:  # a reply to a request re-issued after a reconnect may come twice
                batch = {name: np.array(value) for name, value in msg.batch.items()}  # writable, owned
                self.ready.put((size, batch, np.array(msg.indices), np.array(msg.weights)))
        elif isinstance(msg, Stats):
            self.stats_wanted.discard(msg.request_id)
            self.replies.put(msg)
        elif isinstance(msg, Error):
            error = ReplayRefused(f"replay server {self.endpoint} refused a request: {msg.error}")
            self.ready.put(error)
