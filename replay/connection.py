"""A client's connection to the replay server: a ZeroMQ DEALER that notices a dead server and reconnects.

ZeroMQ reconnects TCP by itself but drops whatever was in flight to a server that died, and cannot
tell a slow server (rate-limited, busy) from a dead one. So while replies are awaited, a silence of
``probe_after`` seconds sends a ``StatsRequest`` probe, which the server answers at once even when
it withholds acknowledgements; a second silence closes the socket, opens a fresh one and calls
``on_reconnect`` so the owner resends what was not acknowledged (the server drops duplicates by
sequence number). Replies carry the server's random ``server_id``; a new one means the server
restarted, and what was in flight is sent again at once too.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import zmq

from control.keys import ClientKeys, handshake_failures, watch_handshakes
from proto import Message, Stats, StatsRequest, decode, encode

log = logging.getLogger("replay.client")
PROBE_ID = -1  # request_id of liveness probes; their replies never reach the owner


class Link:
    def __init__(self, endpoint: str, on_reconnect: Callable[[], None] = lambda: None, *,
                 probe_after: float = 2.0, context: zmq.Context | None = None, max_bytes: int = 1 << 30,
                 curve: ClientKeys | None = None):
        if not isinstance(endpoint, str) or "://" not in endpoint:
            raise ValueError(f"replay endpoint must look like tcp://host:port, got {endpoint!r}")
        if not probe_after > 0:
            raise ValueError(f"probe_after must be positive, got {probe_after!r}")
        self.endpoint, self.on_reconnect, self.curve = endpoint, on_reconnect, curve
        self.handshake_failure: int | None = None  # the kind of the last failed security handshake
        self.probe_after, self.max_bytes = probe_after, max_bytes
        self.context = context or zmq.Context.instance()
        self.reconnects = 0  # fresh sockets after a silence
        self.resends = 0  # times in-flight work was sent again (after a reconnect or a server restart)
        self.server_id: int | None = None
        self._restart_seen = False
        self.last_heard = time.monotonic()  # when the server last said anything
        self._probing = False
        self._outage_logged = False
        self._next_check = self.last_heard + probe_after
        self.socket = self._open()

    def _open(self) -> zmq.Socket:
        socket = self.context.socket(zmq.DEALER)
        socket.setsockopt(zmq.LINGER, 0)
        socket.setsockopt(zmq.RECONNECT_IVL, 100)
        socket.setsockopt(zmq.RECONNECT_IVL_MAX, 1000)
        if self.curve is not None:
            self.curve.apply(socket)
        self._handshakes = watch_handshakes(socket)
        socket.connect(self.endpoint)
        return socket

    def refusal(self) -> str | None:
        """Why the server turned this client away at the handshake, if it did: a sentence for an error."""
        failures = handshake_failures(self._handshakes)
        if failures:
            self.handshake_failure = failures[-1]
        if self.handshake_failure is None:
            return None
        if self.handshake_failure == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
            return (f"the replay server at {self.endpoint} does not admit this client's CURVE key (it is not on "
                    "the server's allow-list: `bicnet keys add` puts a client's key there)")
        return (f"the security handshake with the replay server at {self.endpoint} fails: "
                + ("it expects CURVE keys and this client has none (--curve-dir)" if self.curve is None else
                   "this client uses CURVE keys and the server has none, or another server key"))

    def _close_socket(self) -> None:
        self.socket.disable_monitor()
        self._handshakes.close(linger=0)
        self.socket.close(linger=0)

    def send(self, frames: list) -> None:
        """Send, never blocking: a socket with no server to send to (down, or its handshake refused)
        drops the message, and the owner sends again what was not answered when a reconnect calls it."""
        try:
            self.socket.send_multipart(frames, copy=False, flags=zmq.NOBLOCK)
        except zmq.Again:
            pass

    def send_message(self, msg: Message) -> None:
        self.send(encode(msg))

    def poll(self, timeout: float, expecting: bool = True) -> Message | None:
        """The next message from the server within ``timeout`` seconds, or None. While ``expecting``
        replies, silences are probed and a dead server is reconnected to (see the module doc)."""
        end = time.monotonic() + timeout
        while True:
            msg = self.receive()
            if msg is not None:
                return msg
            wait = min(end - time.monotonic(), self.tick(expecting))
            if wait <= 0 and time.monotonic() >= end:
                return None
            self.socket.poll(int(max(0.0, wait) * 1000) + 1)

    def receive(self) -> Message | None:
        """A message that has arrived (probe replies are taken in here), or None at once."""
        self._after_restart()
        while self.socket.poll(0):
            msg = decode(self.socket.recv_multipart(copy=False), max_bytes=self.max_bytes)
            self._heard()
            self._check_server(msg)
            if not (isinstance(msg, Stats) and msg.request_id == PROBE_ID):
                return msg
        return None

    def tick(self, expecting: bool) -> float:
        """Probe or reconnect if the server has been silent too long while ``expecting`` replies;
        the seconds until the next check is due (to bound the caller's wait)."""
        self._after_restart()
        now = time.monotonic()
        if not expecting:
            self._next_check = max(self._next_check, now + self.probe_after)  # idle silence is no sign of death
            return self.probe_after
        if now >= self._next_check:
            self._on_silence(now)
        return max(0.0, self._next_check - now)

    def _heard(self) -> None:
        if self._outage_logged:
            log.warning("replay server %s answers again", self.endpoint)
        self.last_heard = time.monotonic()
        self.handshake_failure = None  # it answered: this connection's handshake went through
        self._probing = self._outage_logged = False
        self._next_check = self.last_heard + self.probe_after

    def _check_server(self, msg: Message) -> None:
        """A new ``server_id`` means the server restarted: what it had not answered is lost, even where
        ZeroMQ reconnected the old socket by itself before any probe noticed."""
        server_id = msg.values.get("server_id") if isinstance(msg, Stats) else getattr(msg, "server_id", None)
        if not server_id:
            return
        if self.server_id is not None and server_id != self.server_id:
            log.warning("replay server %s restarted: sending again what it had not answered", self.endpoint)
            self._restart_seen = True  # acted on at the next receive or tick, once the owner has taken msg
        self.server_id = server_id

    def _after_restart(self) -> None:
        if self._restart_seen:
            self._restart_seen = False
            self.resends += 1
            self.on_reconnect()

    def _on_silence(self, now: float) -> None:
        if self._probing:  # the probe went unanswered too: the server is gone or restarting
            self.reconnect()
        else:
            self.send_message(StatsRequest(request_id=PROBE_ID))
            self._probing = True
        self._next_check = now + self.probe_after

    def reconnect(self) -> None:
        """A fresh socket (what the old one held in flight is dropped), then ``on_reconnect``."""
        if not self._outage_logged:  # one line per outage, however many tries it takes
            refused = self.refusal()
            log.warning("replay server %s silent for %.1f s: reconnecting%s", self.endpoint, self.silent_for(),
                        f" ({refused})" if refused else "")
            self._outage_logged = True
        self._close_socket()
        self.socket = self._open()
        self._probing = False
        self.reconnects += 1
        self.resends += 1
        self.on_reconnect()

    def silent_for(self) -> float:
        return time.monotonic() - self.last_heard

    def close(self) -> None:
        self._close_socket()
