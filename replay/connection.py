"""A client's connection to the replay server: a ZeroMQ DEALER that notices a dead server and reconnects.

ZeroMQ reconnects TCP by itself but drops whatever was in flight to a server that died, and cannot
tell a slow server (rate-limited, busy) from a dead one. So while replies are awaited, a silence of
``probe_after`` seconds sends a ``StatsRequest`` probe, which the server answers at once even when
it withholds acknowledgements; a second silence closes the socket, opens a fresh one and calls
``on_reconnect`` so the owner resends what was not acknowledged (the server drops duplicates by
sequence number).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import zmq

from proto import Message, Stats, StatsRequest, decode, encode

PROBE_ID = -1  # request_id of liveness probes; their replies never reach the owner


class Link:
    def __init__(self, endpoint: str, on_reconnect: Callable[[], None] = lambda: None, *,
                 probe_after: float = 2.0, context: zmq.Context | None = None, max_bytes: int = 1 << 30):
        if not isinstance(endpoint, str) or "://" not in endpoint:
            raise ValueError(f"replay endpoint must look like tcp://host:port, got {endpoint!r}")
        if not probe_after > 0:
            raise ValueError(f"probe_after must be positive, got {probe_after!r}")
        self.endpoint, self.on_reconnect = endpoint, on_reconnect
        self.probe_after, self.max_bytes = probe_after, max_bytes
        self.context = context or zmq.Context.instance()
        self.reconnects = 0
        self.last_heard = time.monotonic()  # when the server last said anything
        self._probing = False
        self._next_check = self.last_heard + probe_after
        self.socket = self._open()

    def _open(self) -> zmq.Socket:
        socket = self.context.socket(zmq.DEALER)
        socket.setsockopt(zmq.LINGER, 0)
        socket.setsockopt(zmq.RECONNECT_IVL, 100)
        socket.setsockopt(zmq.RECONNECT_IVL_MAX, 1000)
        socket.connect(self.endpoint)
        return socket

    def send(self, frames: list) -> None:
        self.socket.send_multipart(frames, copy=False)

    def send_message(self, msg: Message) -> None:
        self.send(encode(msg))

    def poll(self, timeout: float, expecting: bool = True) -> Message | None:
        """The next message from the server within ``timeout`` seconds, or None. While ``expecting``
        replies, silences are probed and a dead server is reconnected to (see the module doc)."""
        end = time.monotonic() + timeout
        while True:
            now = time.monotonic()
            wait = max(0.0, min(end, self._next_check) - now) if expecting else max(0.0, end - now)
            if self.socket.poll(int(wait * 1000) + (wait > 0)):
                msg = decode(self.socket.recv_multipart(copy=False), max_bytes=self.max_bytes)
                self._heard()
                if isinstance(msg, Stats) and msg.request_id == PROBE_ID:
                    continue
                return msg
            now = time.monotonic()
            if expecting and now >= self._next_check:
                self._on_silence(now)
            if now >= end:
                return None

    def _heard(self) -> None:
        self.last_heard = time.monotonic()
        self._probing = False
        self._next_check = self.last_heard + self.probe_after

    def _on_silence(self, now: float) -> None:
        if self._probing:  # the probe went unanswered too: the server is gone or restarting
            self.reconnect()
        else:
            self.send_message(StatsRequest(request_id=PROBE_ID))
            self._probing = True
        self._next_check = now + self.probe_after

    def reconnect(self) -> None:
        """A fresh socket (what the old one held in flight is dropped), then ``on_reconnect``."""
        self.socket.close(linger=0)
        self.socket = self._open()
        self._probing = False
        self.reconnects += 1
        self.on_reconnect()

    def silent_for(self) -> float:
        return time.monotonic() - self.last_heard

    def close(self) -> None:
        self.socket.close(linger=0)
