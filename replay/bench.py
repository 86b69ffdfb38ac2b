"""Replay server throughput, beside raw ZeroMQ measured in the same run.

- *raw ZeroMQ*: a child process PUSHes ``message_kb`` messages as fast as it can to a PULL socket
  here, over TCP loopback: the ceiling any ZeroMQ service on this machine can reach.
- *replay ingest*: ``senders`` child processes stream transition batches of the same size (5m_vs_5m shapes,
  T transitions to ``message_kb``) through a ``ReplayAdder`` to a ``ReplayServer`` in another
  child process: decoding, checks, sequence numbers, the copy into the table and the
  acknowledgements included; the rate is read from the server's stats, and so is the server
  thread's CPU time, whose ratio to the bytes taken in is the server's own capacity (the end-to-end
  rate is bounded by the senders too, and, on a small shared machine, by the scheduler).
  Twice: one message per batch added, and as actors send (``chunk_kb``: the adder gathers batches
  into messages of that size), beside raw ZeroMQ in messages of that size too.
- *replay sample*: a ``RemoteReplay`` (prefetching) here draws minibatches from the filled server.

Each figure is the median over ``repeats`` windows of ``seconds`` after a warm-up (the first
messages pay for page faults and connection set-up). ``bicnet bench system`` calls
``ingest_benchmark``; ``python -m replay.bench`` prints it.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import statistics
import time
from pathlib import Path

import numpy as np
import zmq

SCENARIO_SPEC = (5, 227, 3)  # 5m_vs_5m: agents, obs features, action dims (checked in the tests)


def _spec():
    from proto.transitions import ReplaySpec

    return ReplaySpec(*SCENARIO_SPEC)


def transitions_per_message(message_kb: float) -> int:
    spec = _spec()
    per = sum(int(np.prod(shape)) * dtype.itemsize for shape, dtype in spec.fields().values())
    return max(1, round(message_kb * 1024 / per))


def make_batch(t: int, seed: int = 0) -> dict[str, np.ndarray]:
    rs = np.random.default_rng(seed)
    out = {}
    for name, (shape, dtype) in _spec().fields().items():
        out[name] = rs.random((t, *shape)) < 0.5 if dtype == np.bool_ else rs.normal(size=(t, *shape)).astype(dtype)
    return out


# --------------------------------------------------------------------------- senders (child processes)

def _push_forever(endpoint: str, nbytes: int) -> None:
    sock = zmq.Context.instance().socket(zmq.PUSH)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    payload = zmq.Frame(np.random.default_rng(0).bytes(nbytes))
    while True:
        sock.send(payload, copy=False)


def _curve(curve_dir: str | None, side: str):
    """The keys of a CURVE run (``curve_dir``) for the ``"server"`` or a ``"client"``; None without CURVE."""
    from control.keys import client_keys, server_keys

    return None if curve_dir is None else server_keys(curve_dir) if side == "server" else client_keys(curve_dir)


def _add_forever(endpoint: str, t: int, actor_id: int = 0, chunk_bytes: int = 0, curve_dir: str | None = None) -> None:
    from replay.client import ReplayAdder

    adder = ReplayAdder(endpoint, actor_id=actor_id, timeout=60, chunk_bytes=chunk_bytes,
                        curve=_curve(curve_dir, "client"))
    batch = make_batch(t)
    while True:
        adder.add(batch)


def _child(target, *args) -> mp.Process:
    process = mp.get_context("spawn").Process(target=target, args=args, daemon=True)
    process.start()
    return process


def _stop(process: mp.Process) -> None:
    process.terminate()
    process.join(10)
    if process.is_alive():
        process.kill()
        process.join()


# --------------------------------------------------------------------------- measurements

def _windows(read_counter, seconds: float, repeats: int, warmup: float, timeout: float = 120.0) -> list[float]:
    """Rates of ``read_counter()`` over ``repeats`` windows of ``seconds``, after it first moves and ``warmup``."""
    deadline = time.monotonic() + timeout
    while read_counter() == 0:
        if time.monotonic() > deadline:
            raise TimeoutError("benchmark sender never got going (did its process start?)")
        time.sleep(0.01)
    time.sleep(warmup)
    rates = []
    for _ in range(repeats):
        c0, t0 = read_counter(), time.perf_counter()
        time.sleep(seconds)
        rates.append((read_counter() - c0) / (time.perf_counter() - t0))
    return rates


def raw_zmq(seconds: float, repeats: int, nbytes: int, warmup: float = 0.5) -> list[float]:
    """Raw PUSH/PULL message rates (messages/s), one per window."""
    sock = zmq.Context.instance().socket(zmq.PULL)
    sock.setsockopt(zmq.LINGER, 0)
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    sender = _child(_push_forever, f"tcp://127.0.0.1:{port}", nbytes)
    count = 0
    try:
        end_by = time.monotonic() + 120
        # receive here in the main thread; windows are timed from the counter, read in between
        marks: list[tuple[float, int]] = []
        started = None
        while time.monotonic() < end_by:
            if not sock.poll(1000):
                continue
            sock.recv(copy=False)
            count += 1
            now = time.perf_counter()
            if started is None:
                started = now
            elif now - started >= warmup and (not marks or now - marks[-1][0] >= seconds):
                marks.append((now, count))
                if len(marks) > repeats:
                    break
        return [(c1 - c0) / (t1 - t0) for (t0, c0), (t1, c1) in zip(marks, marks[1:], strict=False)]
    finally:
        _stop(sender)
        sock.close()


def _serve(spec_args, capacity: int, endpoints, curve_dir: str | None = None) -> None:
    """A replay server in its own process, as in production; its endpoints go back through ``endpoints``."""
    from proto.transitions import ReplaySpec
    from replay.server import ReplayServer

    server = ReplayServer(ReplaySpec(*spec_args), capacity, "tcp://127.0.0.1:*", "tcp://127.0.0.1:*",
                          curve=_curve(curve_dir, "server"))
    endpoints.put((server.ingest_endpoint, server.sample_endpoint))
    server.serve_forever()


def _server_process(capacity: int, curve_dir: str | None = None) -> tuple[mp.Process, str, str]:
    endpoints = mp.get_context("spawn").Queue()
    process = _child(_serve, SCENARIO_SPEC, capacity, endpoints, curve_dir)
    ingest, sample = endpoints.get(timeout=120)
    return process, ingest, sample


def replay_ingest(seconds: float, repeats: int, t: int, sample_endpoint: str, ingest_endpoint: str,
                  senders: int = 1, chunk_bytes: int = 0, first_actor: int = 0, curve_dir: str | None = None) -> dict:
    """Transition rates into the replay server (transitions/s, one per window, from its stats), and the
    server's CPU per byte over the windows (its ``busy_s``): what it could take with a core to itself."""
    from replay.client import RemoteReplay

    children = [_child(_add_forever, ingest_endpoint, t, first_actor + i, chunk_bytes, curve_dir)
                for i in range(senders)]
    seen: list[dict] = []

    def inserted() -> int:
        seen.append(remote.stats())
        return seen[-1]["inserted"]

    try:
        with RemoteReplay(sample_endpoint, timeout=30, curve=_curve(curve_dir, "client")) as remote:
            rates = _windows(inserted, seconds, repeats, warmup=max(1.0, seconds))
    finally:
        for child in children:
            _stop(child)
    first, last = seen[-2 * repeats], seen[-1]  # the stats read at the start of the first window, at the end
    busy = last["busy_s"] - first["busy_s"]
    batches = last["batches"] - first["batches"]
    return {"rates": rates, "bytes_per_cpu_s": (last["bytes_in"] - first["bytes_in"]) / busy if busy > 0 else None,
            "busy_share": busy / (last["uptime_s"] - first["uptime_s"]),
            "transitions_per_message": (last["inserted"] - first["inserted"]) / batches if batches else None}


def replay_sample(sample_endpoint: str, seconds: float, repeats: int, batch_size: int,
                  curve_dir: str | None = None) -> tuple[list[float], float]:
    """Minibatch rates (minibatches/s) through a prefetching RemoteReplay, and the share of time it waited."""
    from replay.client import RemoteReplay

    with RemoteReplay(sample_endpoint, prefetch=8, timeout=30, curve=_curve(curve_dir, "client")) as remote:
        count = 0
        remote.sample(batch_size)  # the first request starts the prefetching
        t0, wait0 = time.perf_counter(), remote.wait_time
        marks = [(t0, 0)]
        while len(marks) <= repeats:
            remote.sample(batch_size)
            count += 1
            now = time.perf_counter()
            if now - marks[-1][0] >= seconds:
                marks.append((now, count))
        wait_share = (remote.wait_time - wait0) / (time.perf_counter() - t0)
    return [(c1 - c0) / (t1 - t0) for (t0, c0), (t1, c1) in zip(marks, marks[1:], strict=False)], wait_share


def ingest_benchmark(seconds: float = 2.0, message_kb: float = 64, repeats: int = 3, capacity: int = 50_000,
                     sample_batch: int = 32, senders: int = 1, chunk_kb: float = 256, curve: bool = False) -> dict:
    """Replay ingest (transitions/s, MB/s) and sampling beside raw ZeroMQ PUSH/PULL, medians of ``repeats``:
    one message per ``message_kb`` batch, then (``chunk_kb`` > 0) the same batches gathered into
    ``chunk_kb`` messages, as ``bicnet actors`` sends them. With ``curve`` every replay connection is
    CURVE-encrypted and authenticated (fresh keys), as under ``bicnet up``; raw ZeroMQ stays plain."""
    if curve:
        import tempfile

        from control.keys import init_keys

        with tempfile.TemporaryDirectory(prefix="bicnet-bench-keys-") as tmp:
            return _ingest_benchmark(seconds, message_kb, repeats, capacity, sample_batch, senders, chunk_kb,
                                     str(init_keys(Path(tmp) / "keys")))
    return _ingest_benchmark(seconds, message_kb, repeats, capacity, sample_batch, senders, chunk_kb, None)


def _ingest_benchmark(seconds, message_kb, repeats, capacity, sample_batch, senders, chunk_kb, curve_dir) -> dict:
    nbytes, chunk_bytes = int(message_kb * 1024), int(chunk_kb * 1024)
    t = transitions_per_message(message_kb)
    batch_bytes = sum(v.nbytes for v in make_batch(t).values())
    zmq_rates = raw_zmq(seconds, repeats, nbytes)
    zmq_chunk_rates = raw_zmq(seconds, repeats, chunk_bytes) if chunk_bytes else []
    server, ingest, sample = _server_process(capacity, curve_dir)
    try:
        single = replay_ingest(seconds, repeats, t, sample, ingest, senders, curve_dir=curve_dir)
        chunked = replay_ingest(seconds, repeats, t, sample, ingest, senders, chunk_bytes, first_actor=senders,
                                curve_dir=curve_dir) if chunk_bytes else None
        sample_rates, wait_share = replay_sample(sample, seconds, repeats, sample_batch, curve_dir)
        from replay.client import RemoteReplay

        with RemoteReplay(sample, timeout=30, curve=_curve(curve_dir, "client")) as remote:
            counters = remote.stats()
    finally:
        _stop(server)
    row_bytes = batch_bytes / t  # one transition
    zmq_mb_s = statistics.median(zmq_rates) * nbytes / 1e6
    ingest_t_s = statistics.median(single["rates"])
    ingest_mb_s = ingest_t_s * row_bytes / 1e6
    result = {
        "message_kb": message_kb, "transitions_per_message": t, "senders": senders, "batch_bytes": batch_bytes,
        "zmq_push_pull_mb_s": zmq_mb_s, "zmq_push_pull_msgs_s": statistics.median(zmq_rates),
        "replay_ingest_transitions_s": ingest_t_s, "replay_ingest_batches_s": ingest_t_s / t,
        "replay_ingest_mb_s": ingest_mb_s, "replay_share_of_zmq": ingest_mb_s / zmq_mb_s,
        "replay_server_busy_share": single["busy_share"],
        "replay_server_capacity_mb_s": (single["bytes_per_cpu_s"] or 0.0) / 1e6,
        "sample_batch": sample_batch, "sample_minibatches_s": statistics.median(sample_rates),
        "sample_transitions_s": statistics.median(sample_rates) * sample_batch,
        "sample_wait_share": wait_share,
        "runs": {"zmq_msgs_s": zmq_rates, "ingest_transitions_s": single["rates"],
                 "sample_minibatches_s": sample_rates},
        "seconds": seconds, "repeats": repeats, "capacity": capacity, "chunk_kb": chunk_kb,
        "curve": curve_dir is not None,
        "gaps": counters["gaps"], "duplicates": counters["duplicates"], "refused": counters["refused"],
    }
    if chunked is not None:
        chunk_mb_s = statistics.median(chunked["rates"]) * row_bytes / 1e6
        zmq_chunk_mb_s = statistics.median(zmq_chunk_rates) * chunk_bytes / 1e6
        result.update({
            "zmq_push_pull_chunk_mb_s": zmq_chunk_mb_s,
            "chunked_ingest_transitions_s": statistics.median(chunked["rates"]),
            "chunked_ingest_mb_s": chunk_mb_s,
            "chunked_transitions_per_message": chunked["transitions_per_message"],
            "chunked_share_of_zmq": chunk_mb_s / zmq_mb_s,  # against the 64 KB baseline
            "chunked_share_of_zmq_same_size": chunk_mb_s / zmq_chunk_mb_s,
            "chunked_server_busy_share": chunked["busy_share"],
            "chunked_server_capacity_mb_s": (chunked["bytes_per_cpu_s"] or 0.0) / 1e6,
        })
        result["runs"].update(zmq_chunk_msgs_s=zmq_chunk_rates, chunked_ingest_transitions_s=chunked["rates"])
    return result


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--message-kb", type=float, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--senders", type=int, default=1, help="actor processes sending at once")
    parser.add_argument("--chunk-kb", type=float, default=256, help="message size of the chunked run (0: skip it)")
    parser.add_argument("--curve", action="store_true", help="the replay's connections under CURVE")
    args = parser.parse_args()
    print(json.dumps(ingest_benchmark(args.seconds, args.message_kb, args.repeats, senders=args.senders,
                                      chunk_kb=args.chunk_kb, curve=args.curve), indent=2))
