"""The replay server: actors' transition batches in, learners' minibatches out, over ZeroMQ.

Sockets (both ROUTER, so every reply goes back to the peer that asked; clients are DEALERs):

- *ingest* (actors): ``TransitionBatch`` -> ``Ack``. Back-pressure is credit-based: each Ack carries
  ``credit``, the number of batches an actor may have unacknowledged, and a batch is acknowledged
  only once stored (cumulatively: one Ack "up to seq" answers all the batches handled in one turn).
  A server that cannot keep up, or a rate limiter that holds inserts back, stops acknowledging and
  so blocks the actors; nothing is dropped. ``StatsRequest`` is answered at once
  (clients use it as a liveness probe).
- *sample* (learners): ``SampleRequest`` -> ``SampleBatch`` (held while the rate limiter or
  ``min_size_to_sample`` forbid sampling), ``PriorityUpdate`` (no reply), ``StatsRequest`` -> ``Stats``.

Every message is checked (proto, then the scenario's shapes, then its values: finite floats, actions
in the action space); a bad one is refused with an ``Ack(ok=False)`` or ``Error`` naming the problem,
counted in ``refused_*`` (batches refused for their values also per actor, ``refused_values.actor<id>``,
the actor named in the log), and the server goes on.
Sequence numbers are tracked per actor session: a jump counts the missing batches in ``gaps``
(until a late resend fills them: the cumulative Ack never passes a missing batch); a
number seen before (a resend after a reconnect) is acknowledged but not stored (``duplicates``).

One thread does all of it (``serve_forever``), so the table needs no locks; ``start`` runs it in a
background thread, ``stop`` ends it. Snapshots (``replay.snapshot``) are taken every
``snapshot_every`` seconds (written by a helper thread) and at ``stop``, and restored at start.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from control.keys import Authenticator, ServerKeys, handshake_failures, watch_handshakes
from proto import (
    Ack,
    Error,
    MessageTooLarge,
    PriorityUpdate,
    ProtocolError,
    SampleBatch,
    SampleRequest,
    Stats,
    StatsRequest,
    TransitionBatch,
    VersionMismatch,
    decode,
    encode,
)
from proto.transitions import ReplaySpec, UnfitValues
from replay import snapshot
from replay.buffers import PrioritizedReplay, make_table
from replay.ratelimit import RateLimiter

log = logging.getLogger("replay")
MAX_PER_WAKE = 256  # messages handled from one socket before looking at the other: neither side starves


class ReplayServer:
    def __init__(self, spec: ReplaySpec, capacity: int, ingest_endpoint: str = "tcp://*:5555",
                 sample_endpoint: str = "tcp://*:5556", *, prioritized: bool = False, alpha: float = 0.6,
                 beta: float = 0.4, samples_per_insert: float | None = None, min_size_to_sample: int = 1,
                 spi_tolerance: float | None = None, snapshot_path: str | Path | None = None,
                 snapshot_every: float | None = None, credit: int = 32, max_message_bytes: int = 64 << 20,
                 seed: int = 0, context: zmq.Context | None = None, curve: ServerKeys | None = None):
        if not isinstance(credit, int) or credit < 1:
            raise ValueError(f"credit must be a positive integer, got {credit!r}")
        if snapshot_every is not None and not snapshot_every > 0:
            raise ValueError(f"snapshot_every must be a positive number of seconds, got {snapshot_every!r}")
        self.spec, self.credit, self.max_message_bytes = spec, credit, int(max_message_bytes)
        per = {"alpha": alpha, "beta": beta} if prioritized else {}
        self.table = make_table(capacity, spec, prioritized, **per)
        self.limiter = RateLimiter(samples_per_insert, min_size_to_sample, spi_tolerance)
        self.rng = np.random.default_rng(seed)
        self.snapshot_path = Path(snapshot_path) if snapshot_path else None
        self.snapshot_every = snapshot_every
        self.counters = {key: 0 for key in (
            "batches", "sampled", "sample_requests", "gaps", "duplicates", "refused_malformed", "refused_version",
            "refused_oversized", "refused_shape", "refused_nonfinite", "refused_range", "refused_priority",
            "refused_unauthenticated", "priority_updates", "insert_waits", "sample_waits", "snapshots", "restored",
            "bytes_in", "internal_errors", "late")}
        self.sequences: dict[tuple[int, int], int] = {}  # (actor_id, session) -> last seq
        self.unfit_by_actor: dict[str, int] = {}  # "refused_values.actor<id>" -> batches refused for their values
        self.missing: dict[tuple[int, int], set[int]] = {}  # (actor_id, session) -> skipped seqs a resend may fill
        self.restored_from: Path | None = None
        if self.snapshot_path is not None and self.snapshot_path.exists():
            self.restore(self.snapshot_path)
        self._pending_inserts: deque = deque()  # (identity, TransitionBatch) held by the rate limiter
        self._pending_samples: deque = deque()  # (identity, SampleRequest)
        self.busy_s = 0.0  # CPU seconds spent handling messages: bytes_in / busy_s is what this server can take
        self._acks: dict = {}  # identity -> the highest seq stored for it and not yet acknowledged
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: threading.Thread | None = None
        self._started = time.monotonic()
        self.server_id = secrets.randbits(52) + 1  # new at every start (fits a float in Stats exactly)
        self.context = context or zmq.Context.instance()
        self.curve, self._zap_domain, self._authenticator = curve, f"replay-{self.server_id}".encode(), None
        if curve is not None:  # CURVE: encrypted, and only the clients on the allow-list are admitted
            self._authenticator = Authenticator.register(self.context, self._zap_domain, curve.allowed)
        self.ingest = self._bind(ingest_endpoint)
        self.sample_socket = self._bind(sample_endpoint)
        self._handshakes = [watch_handshakes(self.ingest), watch_handshakes(self.sample_socket)]
        self.ingest_endpoint = self.ingest.getsockopt_string(zmq.LAST_ENDPOINT)
        self.sample_endpoint = self.sample_socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def _bind(self, endpoint: str) -> zmq.Socket:
        socket = self.context.socket(zmq.ROUTER)
        socket.setsockopt(zmq.LINGER, 0)
        # replies to a peer that went away are dropped instead of raising (it reconnects as a new peer)
        socket.setsockopt(zmq.ROUTER_MANDATORY, 0)
        # a frame far beyond the limit is cut off by ZeroMQ itself before it fills memory; up to the
        # limit's double it arrives and is refused and counted here
        socket.setsockopt(zmq.MAXMSGSIZE, 2 * self.max_message_bytes)
        if self.curve is not None:
            socket.curve_server = True
            socket.curve_secretkey, socket.curve_publickey = self.curve.secret, self.curve.public
            socket.zap_domain = self._zap_domain
        try:
            socket.bind(endpoint)
        except zmq.ZMQError as err:
            socket.close()
            raise ValueError(f"replay server cannot bind {endpoint}: {err}") from None
        return socket

    # ------------------------------------------------------------------------------ the loop
    def serve_forever(self) -> None:
        """Serve until ``stop``; then a last snapshot (if a path is set) and the sockets close."""
        poller = zmq.Poller()
        poller.register(self.ingest, zmq.POLLIN)
        poller.register(self.sample_socket, zmq.POLLIN)
        for monitor in self._handshakes:
            poller.register(monitor, zmq.POLLIN)
        next_snapshot = time.monotonic() + (self.snapshot_every or float("inf"))
        try:
            while not self._stop.is_set():
                events = dict(poller.poll(50))  # short: stop() and the snapshot clock are checked between
                busy_from = time.thread_time()  # this thread's CPU: what the work costs, not time preempted
                if self.ingest in events:
                    self._drain(self.ingest, self._on_ingest)
                if self.sample_socket in events:
                    self._drain(self.sample_socket, self._on_sample)
                for monitor in self._handshakes:
                    if monitor in events:  # a peer without an admitted key (or without CURVE at all)
                        self.counters["refused_unauthenticated"] += len(handshake_failures(monitor))
                self._serve_pending()
                self._send_acks()
                self.busy_s += time.thread_time() - busy_from
                if time.monotonic() >= next_snapshot:
                    self._snapshot_in_background()
                    next_snapshot = time.monotonic() + self.snapshot_every
        finally:
            if self._writer is not None:
                self._writer.join()
            if self.snapshot_path is not None:
                self.save_snapshot(self.snapshot_path)
            for socket, monitor in zip((self.ingest, self.sample_socket), self._handshakes, strict=True):
                socket.disable_monitor()
                monitor.close(linger=0)
                socket.close(linger=0)
            if self._authenticator is not None:
                self._authenticator.unregister(self._zap_domain)

    def start(self) -> ReplayServer:
        """Serve in a background thread (in-process use and tests); ``stop`` ends it."""
        self._thread = threading.Thread(target=self.serve_forever, name="replay-server", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 30.0) -> None:
        """Ask the loop to end (it snapshots first); waits for the thread ``start`` made."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise TimeoutError(f"replay server did not stop within {timeout} s")

    def _drain(self, socket: zmq.Socket, handler) -> None:
        for _ in range(MAX_PER_WAKE):
            try:
                frames = socket.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            try:
                handler(frames[0].bytes, frames[1:])  # the identity as bytes: cheaper to send back and to key by
            except Exception as err:  # a bug of ours must not take the server down for every actor
                self.counters["internal_errors"] += 1
                log.exception("replay server: internal error handling a message")
                self._reply(socket, frames[0].bytes, Error(error=f"replay server internal error: {err!r}"))

    def _reply(self, socket: zmq.Socket, identity, msg) -> None:
        socket.send_multipart([identity, *encode(msg)], copy=False)

    def _read(self, socket: zmq.Socket, identity, body: list, expect: tuple):
        """The decoded message, or None after refusing it (an Error reply and a count)."""
        self.counters["bytes_in"] += sum(len(f) for f in body)
        try:
            return decode(body, expect=expect, max_bytes=self.max_message_bytes)
        except ProtocolError as err:
            kind = "version" if isinstance(err, VersionMismatch) else \
                "oversized" if isinstance(err, MessageTooLarge) else "malformed"
            self._refuse(socket, identity, kind, Error(error=f"refused: {err}"))
            return None

    def _refuse(self, socket: zmq.Socket, identity, kind: str, reply) -> None:
        self.counters[f"refused_{kind}"] += 1
        if self.counters[f"refused_{kind}"] <= 10:  # the first few in the log; all of them in the counters
            log.warning("replay server refused a message (%s): %s", kind, reply.error)
        self._reply(socket, identity, reply)

    # ------------------------------------------------------------------------------ ingest
    def _on_ingest(self, identity, body: list) -> None:
        msg = self._read(self.ingest, identity, body, (TransitionBatch, StatsRequest))
        if isinstance(msg, StatsRequest):
            self._reply(self.ingest, identity, self._stats_message(msg.request_id))
        elif msg is not None:
            if self._pending_inserts or not self.limiter.can_insert():
                self.counters["insert_waits"] += 1
                self._pending_inserts.append((identity, msg))
            else:
                self._insert(identity, msg)

    def _insert(self, identity, msg: TransitionBatch) -> None:
        if self._track_sequence(msg):
            try:
                self.table.insert(msg.batch)  # checks shapes, then values; stores nothing if one is off
            except ValueError as err:
                kind = err.kind if isinstance(err, UnfitValues) else "shape"
                if kind != "shape":  # a sender of poisoned data: named, counted on its own
                    self._count_unfit(msg.actor_id, kind, err)
                self._refuse(self.ingest, identity, kind, Ack(seq=msg.seq, ok=False, credit=self.credit,
                                                              error=f"refused: {err}", server_id=self.server_id))
                return
            self.limiter.inserted += len(msg.batch["done"])
            self.counters["batches"] += 1
        self._acks[identity] = self._acknowledged((msg.actor_id, msg.session))

    def _count_unfit(self, actor_id: int, kind: str, err: Exception) -> None:
        """Per actor: ``refused_values.actor<id>`` in the stats, and a log line naming the actor the first time."""
        key = f"refused_values.actor{actor_id}"
        self.unfit_by_actor[key] = self.unfit_by_actor.get(key, 0) + 1
        if self.unfit_by_actor[key] == 1:
            log.warning("replay server refuses the batches of actor %d that cannot be learned from (%s): %s; "
                        "its later refusals are counted in %s", actor_id, kind, err, key)

    def _acknowledged(self, key: tuple[int, int]) -> int:
        """The seq up to which every batch of session ``key`` is stored: an Ack is cumulative, so it
        must not pass a batch still missing, or its sender would never resend that one."""
        missing = self.missing.get(key)
        return min(missing) - 1 if missing else self.sequences[key]

    def _send_acks(self) -> None:
        """One cumulative Ack per actor for all its batches stored since the last: "up to seq" (a session's
        batches are handled in order), so a burst of batches costs one reply."""
        for identity, seq in self._acks.items():
            self._reply(self.ingest, identity, Ack(seq=seq, ok=True, credit=self.credit, server_id=self.server_id))
        self._acks.clear()

    def _track_sequence(self, msg: TransitionBatch) -> bool:
        """False for a batch seen before (a resend). A jump counts the skipped batches in ``gaps`` until a
        resend fills them (after a reconnect, batches queued for the old connection can arrive after
        later ones): a filled one is stored, counted in ``late`` and no longer in ``gaps``."""
        key = (msg.actor_id, msg.session)
        last = self.sequences.get(key)
        missing = self.missing.setdefault(key, set())
        if last is not None and msg.seq <= last:
            if msg.seq in missing:
                missing.discard(msg.seq)
                self.counters["gaps"] -= 1
                self.counters["late"] += 1
                return True
            self.counters["duplicates"] += 1
            return False
        if last is not None and msg.seq > last + 1:
            self.counters["gaps"] += msg.seq - last - 1
            missing.update(range(max(last + 1, msg.seq - self.credit), msg.seq))
        self.sequences[key] = msg.seq
        # A sender has at most ``credit`` batches unacknowledged: one missing from further back than that
        # cannot come any more (it stays counted in gaps) and must not hold the acknowledgements back.
        for seq in [s for s in missing if s <= msg.seq - self.credit]:
            missing.discard(seq)
        return True

    # ------------------------------------------------------------------------------ sampling
    def _on_sample(self, identity, body: list) -> None:
        msg = self._read(self.sample_socket, identity, body, (SampleRequest, PriorityUpdate, StatsRequest))
        if isinstance(msg, SampleRequest):
            self.counters["sample_requests"] += 1
            if self._pending_samples or not self.limiter.can_sample(len(self.table)):
                self.counters["sample_waits"] += 1
                self._pending_samples.append((identity, msg))
            else:
                self._send_sample(identity, msg)
        elif isinstance(msg, PriorityUpdate):
            try:
                self.table.update_priorities(msg.indices, msg.priorities)
                self.counters["priority_updates"] += 1
            except ValueError as err:
                self._refuse(self.sample_socket, identity, "priority", Error(error=f"refused: {err}"))
        elif isinstance(msg, StatsRequest):
            self._reply(self.sample_socket, identity, self._stats_message(msg.request_id))

    def _send_sample(self, identity, msg: SampleRequest) -> None:
        batch, ids, weights = self.table.sample_weighted(msg.batch_size, self.rng)
        self.limiter.sampled += msg.batch_size
        self.counters["sampled"] += msg.batch_size
        self._reply(self.sample_socket, identity,
                    SampleBatch(request_id=msg.request_id, batch=batch, indices=ids, weights=weights,
                                server_id=self.server_id))

    def _serve_pending(self) -> None:
        """Admit held inserts and samples as far as the rate limiter now allows (each unblocks the other)."""
        progress = True
        while progress:
            progress = False
            while self._pending_inserts and self.limiter.can_insert():
                self._insert(*self._pending_inserts.popleft())
                progress = True
            while self._pending_samples and self.limiter.can_sample(len(self.table)):
                self._send_sample(*self._pending_samples.popleft())
                progress = True

    # ------------------------------------------------------------------------------ stats
    def stats(self) -> dict[str, float]:
        """Counters: size, capacity, inserted (transitions), batches, sampled, gaps, duplicates,
        refused (all kinds) and refused_* by kind, pending inserts/samples, ..."""
        values: dict[str, float] = {**self.counters, **self.unfit_by_actor}
        values.update(
            size=len(self.table), capacity=self.table.capacity, inserted=self.table.inserted,
            refused=sum(v for k, v in self.counters.items() if k.startswith("refused_")),
            actors=len({actor for actor, _ in self.sequences}), sessions=len(self.sequences),
            numbered=sum(seq + 1 for seq in self.sequences.values()),  # batches the senders numbered so far
            pending_inserts=len(self._pending_inserts), pending_samples=len(self._pending_samples),
            stale_priority_updates=self.table.stale_updates, credit=self.credit,
            prioritized=int(isinstance(self.table, PrioritizedReplay)),
            uptime_s=time.monotonic() - self._started, server_id=self.server_id, busy_s=self.busy_s,
        )
        return values

    def _stats_message(self, request_id: int) -> Stats:
        return Stats(request_id=request_id, values=self.stats())

    # ------------------------------------------------------------------------------ snapshots
    def state(self) -> dict[str, Any]:
        """Everything a restart needs: the table, the rate limiter, counters and sequence numbers."""
        keys = list(self.sequences)
        return {
            "table": self.table.state_dict(),
            "limiter": self.limiter.state(),
            "counters": dict(self.counters),
            "sequences": {"actor": np.array([a for a, _ in keys], np.int64),
                          "session": np.array([s for _, s in keys], np.int64),
                          "seq": np.array(list(self.sequences.values()), np.int64)},
        }

    def save_snapshot(self, path: str | Path, state: dict[str, Any] | None = None) -> None:
        t0 = time.monotonic()
        state = state if state is not None else self.state()
        size = snapshot.save(path, state)
        self.counters["snapshots"] += 1
        # the transitions in the file: a background write's table has grown meanwhile
        log.info("replay snapshot: %d transitions, %.1f MB in %.2f s -> %s", state["table"]["size"], size / 1e6,
                 time.monotonic() - t0, path)

    def _snapshot_in_background(self) -> None:
        """Copy the state here (consistent: the loop is not running meanwhile), write it in a thread."""
        if self._writer is not None and self._writer.is_alive():
            return  # the last one is still being written: skip this turn rather than queue copies
        state = self.state()
        self._writer = threading.Thread(target=self.save_snapshot, args=(self.snapshot_path, state),
                                        name="replay-snapshot", daemon=True)
        self._writer.start()

    def restore(self, path: str | Path) -> None:
        """Load a snapshot; ValueError naming the file if it is corrupt or for another spec or capacity."""
        state = snapshot.load(path)
        try:
            self.table.load_state_dict(state["table"])
            self.limiter.load(state["limiter"])
            for key, value in state["counters"].items():
                if key in self.counters:
                    self.counters[key] = int(value)
            seqs = state["sequences"]
            actors, sessions, last = (np.atleast_1d(seqs[k]) for k in ("actor", "session", "seq"))
        except (KeyError, TypeError) as err:
            raise ValueError(f"replay snapshot {path} lacks an entry ({err}): not written by this server?") from None
        except ValueError as err:
            raise ValueError(f"replay snapshot {path} does not fit this server: {err}") from None
        self.sequences = {(int(a), int(s)): int(q) for a, s, q in zip(actors, sessions, last, strict=True)}
        self.counters["restored"] = len(self.table)
        self.restored_from = Path(path)
