"""The replay server over real ZeroMQ sockets on loopback: in a thread, and as a real ``bicnet replay``
child process that is stopped, killed and restarted."""

from __future__ import annotations

import copy
import os
import signal
import sys
import time

import msgpack
import numpy as np
import pytest
import zmq
from test_replay_tables import SPEC, make_batch

from control.supervisor import Service, Supervisor, free_port
from proto import (
    PROTOCOL_VERSION,
    Error,
    PriorityUpdate,
    ProtocolError,
    SampleRequest,
    Stats,
    StatsRequest,
    TransitionBatch,
    decode,
    encode,
)
from proto.transitions import ReplaySpec
from replay import snapshot
from replay.client import RemoteReplay, ReplayAdder, ReplayRefused
from replay.server import ReplayServer

LOOPBACK = "tcp://127.0.0.1:*"


@pytest.fixture
def serve():
    """``serve(**options)``: a ReplayServer for SPEC on loopback ports, serving in a thread; stopped after."""
    servers = []

    def start(capacity=1000, **options):
        servers.append(ReplayServer(SPEC, capacity, LOOPBACK, LOOPBACK, **options).start())
        return servers[-1]

    yield start
    for server in servers:
        server.stop()


@pytest.fixture
def raw():
    """``raw(endpoint)``: a bare DEALER socket, to send whatever bytes a test likes."""
    sockets = []

    def connect(endpoint):
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, 10_000)  # a missing reply fails the test instead of hanging it
        sock.connect(endpoint)
        sockets.append(sock)
        return sock

    yield connect
    for sock in sockets:
        sock.close()


def ask(sock, frames):
    sock.send_multipart(frames)
    return decode(sock.recv_multipart())


def stats(sock):
    reply = ask(sock, encode(StatsRequest(request_id=5)))
    assert isinstance(reply, Stats) and reply.request_id == 5
    return reply.values


def test_transitions_flow_in_and_sample_back_bit_identical(serve):
    server = serve()
    sent = [make_batch(start, 6, seed=7) for start in range(0, 60, 6)]
    with ReplayAdder(server.ingest_endpoint, actor_id=1) as adder, \
            RemoteReplay(server.sample_endpoint, prefetch=3, timeout=10) as remote:
        for batch in sent:
            adder.add(batch)
        adder.flush(timeout=10)
        assert len(remote) == 60
        everything = {name: np.concatenate([b[name] for b in sent]) for name in sent[0]}
        for _ in range(5):
            batch, ids = remote.sample(16)
            assert batch["obs"].flags.writeable and remote.last_weights.tolist() == [1.0] * 16
            for name, values in batch.items():
                expected = everything[name][ids]
                assert values.dtype == expected.dtype and values.tobytes() == expected.tobytes(), name
        info = remote.stats()
    assert info["inserted"] == 60 and info["batches"] == 10 and info["gaps"] == 0 and info["refused"] == 0
    assert info["sampled"] >= 80 and info["wait_time"] >= 0


def _damaged_messages():
    good = encode(TransitionBatch(actor_id=0, seq=0, batch=make_batch(0, 4)))
    truncated = [good[0], bytes(good[1])[:-3], *good[2:]]
    header = msgpack.unpackb(good[0])
    header[1] = PROTOCOL_VERSION + 7
    other_version = [msgpack.packb(header), *good[1:]]
    big = encode(TransitionBatch(actor_id=0, seq=0, batch=make_batch(0, 2000)))  # ~500 kB > the 100 kB limit
    return [
        ("garbage", [b"\x00\xffnot msgpack at all"], "refused_malformed", "not a bicnet message"),
        ("empty frame", [b""], "refused_malformed", "not a bicnet message"),
        ("truncated", truncated, "refused_malformed", "truncated"),
        ("missing frame", good[:-1], "refused_malformed", "describes 7 array"),
        ("other version", other_version, "refused_version",
         f"peer speaks version {PROTOCOL_VERSION + 7}, this side speaks {PROTOCOL_VERSION}"),
        ("oversized", big, "refused_oversized", "exceeds the limit of 100000 bytes"),
        ("wrong kind", encode(SampleRequest(request_id=1, batch_size=4)), "refused_malformed",
         "unexpected message type 'SampleRequest'"),
    ]


DAMAGED = _damaged_messages()


@pytest.mark.parametrize("name, frames, counter, text", DAMAGED, ids=[case[0] for case in DAMAGED])
def test_bad_messages_to_the_ingest_socket_are_refused_counted_and_the_server_keeps_serving(
        serve, raw, name, frames, counter, text):
    server = serve(max_message_bytes=100_000)
    sock = raw(server.ingest_endpoint)
    reply = ask(sock, frames)
    assert isinstance(reply, Error) and text in reply.error
    counts = stats(sock)
    assert counts[counter] == 1 and counts["refused"] == 1 and counts["size"] == 0
    with ReplayAdder(server.ingest_endpoint, actor_id=2) as adder:  # business as usual afterwards
        adder.add(make_batch(0, 4))
        adder.flush(timeout=10)
    assert stats(sock)["size"] == 4


def test_the_sample_socket_refuses_bad_messages_and_bad_priority_ids(serve, raw):
    server = serve()
    sock = raw(server.sample_endpoint)
    reply = ask(sock, [b"\x92\x01"])
    assert isinstance(reply, Error) and "not a bicnet message" in reply.error
    reply = ask(sock, encode(TransitionBatch(actor_id=0, seq=0, batch=make_batch(0, 2))))
    assert isinstance(reply, Error) and "unexpected message type 'TransitionBatch'" in reply.error
    reply = ask(sock, encode(PriorityUpdate(indices=np.array([3]), priorities=np.array([1.0]))))
    assert isinstance(reply, Error) and "ids must be in 0..-1" in reply.error
    counts = stats(sock)
    assert counts["refused_malformed"] == 2 and counts["refused_priority"] == 1


def test_batches_of_the_wrong_scenario_shape_are_refused_naming_the_field(serve):
    server = serve()
    wrong = make_batch(0, 3, spec=ReplaySpec(SPEC.n_agents, SPEC.obs_dim + 1, SPEC.action_dim))
    with ReplayAdder(server.ingest_endpoint, actor_id=4) as adder:
        adder.add(wrong)
        with pytest.raises(ReplayRefused, match=r"refused batch 0 of actor 4: refused: .*'obs' must have shape"):
            adder.flush(timeout=10)
        adder.add(make_batch(3, 3))
        adder.flush(timeout=10)
    info = server.stats()
    assert info["refused_shape"] == 1 and info["size"] == 3 and info["gaps"] == 0


def _send(sock, seq: int, session: int = 77):
    return ask(sock, encode(TransitionBatch(actor_id=9, seq=seq, batch=make_batch(seq * 2, 2), session=session)))


def test_sequence_gaps_are_counted_and_resends_are_not_stored_twice(serve, raw):
    server = serve()
    sock = raw(server.ingest_endpoint)
    # 2 and 3 went missing, 1 comes again: the cumulative Ack stays at 1 (below the first missing batch)
    for seq, acked in ((0, 0), (1, 1), (4, 1), (1, 1), (5, 1)):
        reply = _send(sock, seq)
        assert reply.ok and reply.seq == acked
    _send(sock, 0, session=78)  # a restarted actor
    counts = stats(sock)
    assert counts["gaps"] == 2 and counts["duplicates"] == 1 and counts["size"] == 10
    assert counts["actors"] == 1 and counts["sessions"] == 2


def test_missing_batches_that_arrive_late_are_stored_and_release_the_ack(serve, raw):
    """After a reconnect, batches queued for the old connection can arrive after later ones."""
    server = serve()
    sock = raw(server.ingest_endpoint)
    for seq in (0, 3, 4):
        _send(sock, seq)
    assert _send(sock, 2).seq == 0  # 1 is still missing
    assert _send(sock, 1).seq == 4  # everything up to 4 is stored now
    assert _send(sock, 2).seq == 4  # a second copy is a duplicate
    counts = stats(sock)
    assert counts["gaps"] == 0 and counts["late"] == 2 and counts["duplicates"] == 1 and counts["size"] == 10


def test_a_batch_missing_beyond_the_credit_window_no_longer_holds_the_ack(serve, raw):
    server = serve()
    sock = raw(server.ingest_endpoint)
    _send(sock, 0)
    credit = _send(sock, 2).credit  # 1 is missing
    for seq in range(3, credit + 1):
        assert _send(sock, seq).seq == 0
    assert _send(sock, credit + 1).seq == credit + 1  # no sender can still hold batch 1: given up on
    assert stats(sock)["gaps"] == 1


def test_back_pressure_blocks_a_fast_sender_and_nothing_is_dropped(serve):
    server = ReplayServer(SPEC, 1000, LOOPBACK, LOOPBACK, credit=2)  # not serving yet: nothing is acknowledged
    try:
        adder = ReplayAdder(server.ingest_endpoint, actor_id=0, initial_credit=2, timeout=0.5)
        adder.add(make_batch(0, 1))
        adder.add(make_batch(1, 1))
        with pytest.raises(TimeoutError, match=r"waited 0.5 s for a place in the send window .*2 batches unack"):
            adder.add(make_batch(2, 1))  # blocks instead of sending past the window, then gives up
        server.start()
        adder.timeout = 10.0
        for i in range(2, 400):
            adder.add(make_batch(i, 1))
            assert adder.in_flight <= 2
        adder.flush(timeout=10)
        adder.close()
    finally:
        server.stop()
    info = server.stats()
    assert info["inserted"] == 400 and info["batches"] == 400 and info["gaps"] == 0 and info["duplicates"] == 0
    np.testing.assert_array_equal(server.table.oldest_first()["reward"][:, 0], np.arange(400))  # in order


ROW_BYTES = sum(v.nbytes for v in make_batch(0, 1).values())  # one transition of SPEC


def test_a_chunking_adder_gathers_batches_into_few_messages_in_order(serve):
    server = serve()
    with ReplayAdder(server.ingest_endpoint, actor_id=0, chunk_bytes=8 * ROW_BYTES, max_delay=60) as adder:
        for i in range(0, 41, 1):
            adder.add(make_batch(i, 1))
        assert adder.held == 1  # 5 chunks of 8 went out; the 41st waits for more
        adder.add(make_batch(41, 3))
        adder.add(make_batch(44, 20))  # does not fit the chunk's room: it closes the chunk, then one of its own
        adder.flush(timeout=10)
        assert adder.held == 0 and adder.in_flight == 0
    info = server.stats()
    assert info["inserted"] == 64 and info["batches"] == 7 and info["gaps"] == 0
    np.testing.assert_array_equal(server.table.oldest_first()["reward"][:, 0], np.arange(64))


def test_a_chunk_goes_out_after_max_delay_and_at_close(serve):
    server = serve()
    adder = ReplayAdder(server.ingest_endpoint, actor_id=0, chunk_bytes=1 << 20, max_delay=0.05)
    adder.add(make_batch(0, 2))
    time.sleep(0.1)
    adder.add(make_batch(2, 2))  # the chunk is older than max_delay: it goes, with this batch in it
    assert adder.held == 0
    adder.add(make_batch(4, 1))
    adder.close(flush_timeout=10)  # what is gathered is sent before the socket closes
    deadline = time.monotonic() + 10
    while server.stats()["inserted"] < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert server.stats()["inserted"] == 5 and server.stats()["batches"] == 2


def test_a_chunking_adder_under_back_pressure_takes_no_batch_twice(serve):
    server = ReplayServer(SPEC, 1000, LOOPBACK, LOOPBACK, credit=1)  # not serving yet: nothing is acknowledged
    taken = 0
    try:
        adder = ReplayAdder(server.ingest_endpoint, actor_id=0, initial_credit=1, timeout=0.3,
                            chunk_bytes=2 * ROW_BYTES, max_delay=60)
        with pytest.raises(TimeoutError, match="a place in the send window"):
            while True:
                adder.add(make_batch(taken, 1))
                taken += 1
        assert taken == 4  # a chunk in flight, a finished one waiting for the window; the 5th is refused
        server.start()
        adder.timeout = 10.0
        for i in range(taken, 50):  # the refused batch again, then more: as an actor retries
            adder.add(make_batch(i, 1))
        adder.flush(timeout=10)
        adder.close()
    finally:
        server.stop()
    info = server.stats()
    assert info["inserted"] == 50 and info["duplicates"] == 0 and info["gaps"] == 0
    np.testing.assert_array_equal(server.table.oldest_first()["reward"][:, 0], np.arange(50))


def test_a_chunking_adder_still_refuses_a_bad_batch_naming_the_field(serve):
    server = serve()
    with ReplayAdder(server.ingest_endpoint, actor_id=0, chunk_bytes=1 << 20) as adder:
        adder.add(make_batch(0, 2))
        bad = make_batch(2, 2)
        bad["reward"] = bad["reward"].astype(np.float64)
        with pytest.raises(ProtocolError, match="reward must have dtype float32"):
            adder.add(bad)
        with pytest.raises(ValueError, match="chunk_bytes must be a non-negative integer"):
            ReplayAdder(server.ingest_endpoint, actor_id=0, chunk_bytes=-1)


def test_sample_requests_wait_until_the_replay_holds_min_size_to_sample(serve):
    server = serve(min_size_to_sample=8)
    with RemoteReplay(server.sample_endpoint, prefetch=1, timeout=0.5) as remote, \
            ReplayAdder(server.ingest_endpoint, actor_id=0, timeout=10) as adder:
        adder.add(make_batch(0, 4))
        adder.flush()
        with pytest.raises(TimeoutError, match="no minibatch from the replay server"):
            remote.sample(4)  # 4 < 8: the request waits on the server
        assert server.stats()["pending_samples"] == 1
        adder.add(make_batch(4, 4))
        remote.timeout = 10.0
        batch, ids = remote.sample(4)  # the request that waited
    assert server.stats()["sample_waits"] == 1 and ids.max() < 8


def test_the_rate_limiter_holds_inserts_back_until_the_learner_samples(serve):
    server = serve(samples_per_insert=1.0, min_size_to_sample=8, spi_tolerance=0.0)
    with ReplayAdder(server.ingest_endpoint, actor_id=0, timeout=10) as adder:
        for i in range(4):
            adder.add(make_batch(4 * i, 4))
        # the first 8 transitions owe no samples (the offset), 12 owe 4: the fourth batch waits
        with pytest.raises(TimeoutError, match="alive but holds the batches back"):
            adder.flush(timeout=0.5)
        assert server.stats()["pending_inserts"] == 1 and len(server.table) == 12
        with RemoteReplay(server.sample_endpoint, prefetch=1, timeout=10) as remote:
            remote.sample(4)  # 4 samples pay for the 4 extra transitions: the last batch goes in
            adder.flush(timeout=10)
    info = server.stats()
    assert info["inserted"] == 16 and info["insert_waits"] == 1


def test_prioritized_server_samples_by_the_learners_priorities(serve):
    server = serve(prioritized=True, alpha=1.0, beta=1.0)
    with ReplayAdder(server.ingest_endpoint, actor_id=0) as adder, \
            RemoteReplay(server.sample_endpoint, prefetch=2, timeout=10) as remote:
        for i in range(4):
            adder.add(make_batch(5 * i, 5))
        adder.flush(timeout=10)
        remote.update_priorities(np.arange(20), np.where(np.arange(20) == 7, 1000.0, 1e-3))
        assert remote.stats()["priority_updates"] == 1  # the stats reply comes after the update was applied
        for _ in range(2):
            remote.sample(64)  # drop what was prefetched before the update
        batch, ids, weights = remote.sample_weighted(256)
    share = np.mean(ids == 7)
    assert share > 0.95
    np.testing.assert_array_equal(batch["reward"][:, 0], ids)
    assert weights[ids == 7].max() < 1e-3 < weights[ids != 7].min() if (ids != 7).any() else True


def test_snapshots_restore_the_table_counters_and_sequences(serve, raw, tmp_path):
    path = tmp_path / "replay.npz"
    first = ReplayServer(SPEC, 50, LOOPBACK, LOOPBACK, prioritized=True, snapshot_path=path).start()
    with ReplayAdder(first.ingest_endpoint, actor_id=3) as adder:
        for i in range(3):
            adder.add(make_batch(20 * i, 20))
        adder.flush(timeout=10)
    first.table.update_priorities(np.array([15, 59]), np.array([4.0, 0.5]))
    first.stop()
    second = serve(capacity=50, prioritized=True, snapshot_path=path)
    assert second.restored_from == path and second.stats()["restored"] == 50
    for name, values in first.table.oldest_first().items():
        np.testing.assert_array_equal(second.table.oldest_first()[name], values)
    np.testing.assert_array_equal(second.table.priorities(), first.table.priorities())
    assert second.sequences == first.sequences and second.stats()["inserted"] == 60
    session = next(iter(first.sequences))[1]
    reply = ask(raw(second.ingest_endpoint),
                encode(TransitionBatch(actor_id=3, seq=2, batch=make_batch(0, 20), session=session)))
    assert reply.ok and second.stats()["duplicates"] == 1  # a resend of a batch the snapshot holds


def test_a_background_snapshot_logs_the_transitions_it_holds(tmp_path, caplog):
    import logging

    server = ReplayServer(SPEC, 50, LOOPBACK, LOOPBACK)
    server.table.insert(make_batch(0, 10))
    state = server.state()  # copied, as the loop does, before the write in a thread ...
    server.table.insert(make_batch(10, 10))  # ... while the table goes on filling
    with caplog.at_level(logging.INFO, logger="replay"):
        server.save_snapshot(tmp_path / "s.npz", state)
    assert "replay snapshot: 10 transitions" in caplog.text, caplog.text
    assert snapshot.load(tmp_path / "s.npz")["table"]["size"] == 10


def test_a_corrupt_or_mismatched_snapshot_is_refused_naming_the_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ValueError, match=r"bad\.npz is corrupt or not a snapshot"):
        ReplayServer(SPEC, 10, LOOPBACK, LOOPBACK, snapshot_path=bad)
    good = tmp_path / "good.npz"
    server = ReplayServer(SPEC, 10, LOOPBACK, LOOPBACK, snapshot_path=good)
    server.table.insert(make_batch(0, 4))
    server.start().stop()
    other = ReplaySpec(SPEC.n_agents + 1, SPEC.obs_dim, SPEC.action_dim)
    with pytest.raises(ValueError, match=r"good\.npz does not fit this server: replay state is for capacity 10"):
        ReplayServer(other, 10, LOOPBACK, LOOPBACK, snapshot_path=good)
    with pytest.raises(ValueError, match="capacity 10 .* this replay has capacity 20"):
        ReplayServer(SPEC, 20, LOOPBACK, LOOPBACK, snapshot_path=good)


def test_snapshot_files_compress_large_arrays_and_read_format_1(tmp_path):
    obs = np.zeros((2000, 5, 200), np.float32)  # 8 MB, mostly constant like real observations
    obs[..., :20] = np.random.default_rng(0).standard_normal((2000, 5, 20))
    state = {"table": {"capacity": 2000, "storage": {"obs": obs, "done": np.zeros(2000, bool)}}}
    size = snapshot.save(tmp_path / "s.npz", state)
    assert size < obs.nbytes / 4
    back = snapshot.load(tmp_path / "s.npz")
    assert back["table"]["capacity"] == 2000 and set(back["table"]["storage"]) == {"obs", "done"}
    np.testing.assert_array_equal(back["table"]["storage"]["obs"], obs)
    assert back["table"]["storage"]["obs"].dtype == np.float32
    old = tmp_path / "old.npz"  # written before compression: format 1, arrays as they are
    np.savez(old, format=np.int64(1), **{"table/capacity": np.array(2000), "table/storage/obs": obs})
    np.testing.assert_array_equal(snapshot.load(old)["table"]["storage"]["obs"], obs)
    with np.load(tmp_path / "s.npz") as data:
        entries = {key: data[key] for key in data.files}
    blob = entries["table/storage/obs"].copy()
    blob[len(blob) // 2] ^= 0xFF
    np.savez(tmp_path / "bad.npz", **{**entries, "table/storage/obs": blob})
    with pytest.raises(ValueError, match=r"bad\.npz is corrupt \(compressed array is corrupt"):
        snapshot.load(tmp_path / "bad.npz")


def test_snapshots_are_taken_on_a_schedule(serve, tmp_path):
    server = serve(snapshot_path=tmp_path / "s.npz", snapshot_every=0.05)
    wait_until(lambda: server.stats()["snapshots"] >= 2)
    assert snapshot.load(tmp_path / "s.npz")["table"]["capacity"] == 1000


# ----------------------------------------------------------------------------- a real child process

def wait_until(condition, seconds=60.0):
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.05)


def replay_service(tmp_path, ingest: int, sample: int) -> Service:
    argv = [sys.executable, "-m", "bicnet.cli", "replay", "--scenario", "2m_vs_1sz", "--capacity", "5000",
            "--ingest", f"tcp://127.0.0.1:{ingest}", "--sample", f"tcp://127.0.0.1:{sample}",
            "--snapshot-every", "0.2"]
    env = {"BICNET_REPLAY_SNAPSHOT": str(tmp_path / "replay.npz"), "OMP_NUM_THREADS": "1"}
    return Service("replay", argv, ready_line="replay server ready", env=env, ready_timeout=120, stop_timeout=20)


@pytest.mark.slow(19)
def test_a_killed_and_restarted_replay_server_restores_its_snapshot_and_clients_reconnect(tmp_path):
    from replay.cli import spec_for_scenario

    spec = spec_for_scenario("2m_vs_1sz")
    service = replay_service(tmp_path, free_port(), free_port())
    ingest, sample = service.argv[service.argv.index("--ingest") + 1], service.argv[service.argv.index("--sample") + 1]
    supervisor = Supervisor(tmp_path / "logs", echo=lambda line: None)
    supervisor.start(service)
    adder = ReplayAdder(ingest, actor_id=0, timeout=60, probe_after=0.3)
    remote = RemoteReplay(sample, prefetch=2, timeout=60, probe_after=0.3)
    try:
        for i in range(5):
            adder.add(make_batch(10 * i, 10, spec=spec))
        adder.flush()
        remote.sample(8)
        assert supervisor.stop("replay") == 0  # SIGTERM: a last snapshot, exit 0
        assert "replay server stopped: 50 transitions" in (tmp_path / "logs" / "replay.log").read_text()

        adder.add(make_batch(50, 10, spec=spec))  # held by the adder until the server is back
        supervisor.start(service)
        assert "restored 50 transitions" in supervisor.log_tail("replay")
        adder.flush()
        batch, ids = remote.sample(8)  # the prefetcher's requests died with the server: it re-issued them
        assert batch["obs"].shape == (8, spec.n_agents, spec.obs_dim)
        info = remote.stats()
        assert info["size"] == 60 and info["restored"] == 50 and info["gaps"] == 0

        # now SIGKILL after two more scheduled snapshots (no last snapshot), while the server is frozen
        # (SIGSTOP) with a batch and sample requests sitting unread in its sockets: they die with it
        snapshots = info["snapshots"]
        wait_until(lambda: remote.stats()["snapshots"] >= snapshots + 2 and remote.prefetched == 2)
        process = supervisor.running["replay"].process
        os.killpg(process.pid, signal.SIGSTOP)
        adder.add(make_batch(60, 10, spec=spec))
        for _ in range(2):
            remote.sample(8)  # the two prefetched; the prefetcher's new requests go to the frozen server
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(10)
        supervisor.start(service)
        adder.flush()
        remote.sample(8)
        info = remote.stats()
        assert info["restored"] == 60 and info["size"] == 70 and info["gaps"] == 0
        assert adder.link.resends >= 1 and info["resends"] >= 1  # what ZeroMQ lost, the clients sent again
    finally:
        adder.close()
        remote.close()
        supervisor.stop_all()


@pytest.mark.slow(6)
def test_bicnet_replay_refuses_a_corrupt_snapshot_with_a_clear_error(tmp_path):
    import subprocess

    (tmp_path / "replay.npz").write_bytes(b"garbage")
    service = replay_service(tmp_path, free_port(), free_port())
    result = subprocess.run(service.argv, env={**os.environ, **service.env}, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2
    assert f"bicnet replay: error: replay snapshot {tmp_path / 'replay.npz'} is corrupt" in result.stderr


def test_a_batch_with_a_nan_or_an_action_out_of_range_is_refused_counted_per_actor_and_named(caplog):
    """Issue 20: well-formed batches carrying NaN used to be stored. With the scenario's action space in
    its spec, the server refuses them (and actions outside it), counts them by kind and by actor, names
    the actor in one log line, and goes on storing good batches."""
    spec = ReplaySpec(SPEC.n_agents, SPEC.obs_dim, SPEC.action_dim, (-1.0, -1.0), (1.0, 1.0))
    server = ReplayServer(spec, 100, LOOPBACK, LOOPBACK).start()
    try:
        for actor_id, (field, value) in enumerate([("reward", np.nan), ("next_obs", np.inf), ("action", 2.0)], 1):
            bad = make_batch(0, 4)
            bad[field].reshape(4, -1)[1, 0] = value
            with ReplayAdder(server.ingest_endpoint, actor_id=actor_id) as adder:
                for _ in range(2):
                    adder.add(bad)
                    with pytest.raises(ReplayRefused, match=rf"of actor {actor_id}: refused: .*'{field}'"):
                        adder.flush(timeout=10)
                adder.add(make_batch(10 * actor_id, 3))
                adder.flush(timeout=10)
        info = server.stats()
        assert info["refused_nonfinite"] == 4 and info["refused_range"] == 2 and info["refused"] == 6
        assert [info[f"refused_values.actor{i}"] for i in (1, 2, 3)] == [2, 2, 2]
        assert info["size"] == 9 and np.isfinite(server.table.oldest_first()["reward"]).all()
    finally:
        server.stop()
    named = [r.getMessage() for r in caplog.records if "refuses the batches of actor" in r.getMessage()]
    assert len(named) == 3 and "actor 1 " in named[0] and "refused_values.actor1" in named[0], named


# ---------------------------------------------------------------------------- CURVE: keyed peers only
def test_bicnet_keys_writes_a_key_directory_and_refuses_to_overwrite_it(tmp_path, capsys):
    import stat

    from bicnet.cli import main

    keys = tmp_path / "keys"
    assert main(["keys", "init", str(keys)]) == 0
    assert main(["keys", "add", str(keys), "bench-1"]) == 0
    names = sorted(str(p.relative_to(keys)) for p in keys.rglob("*") if p.is_file())
    assert names == ["bench-1.key", "bench-1.key_secret", "client.key", "client.key_secret", "redis_password",
                     "server.key", "server.key_secret"]
    for secret in [*keys.glob("*.key_secret"), keys / "redis_password"]:
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600, secret
    from control.keys import server_keys

    assert len(server_keys(keys).allowed) == 2  # client and bench-1
    capsys.readouterr()
    before = {p.name: p.read_bytes() for p in keys.iterdir()}
    assert main(["keys", "init", str(keys)]) == 2
    assert "already holds keys" in capsys.readouterr().err
    assert main(["keys", "init", str(keys), "--exist-ok"]) == 0  # what a deployment's start runs: nothing changes
    assert {p.name: p.read_bytes() for p in keys.iterdir()} == before
    (keys / "server.key_secret").write_text("garbage")
    assert main(["keys", "init", str(keys), "--exist-ok"]) == 2
    assert "cannot read the CURVE key" in capsys.readouterr().err
    assert main(["keys", "add", str(tmp_path / "none"), "x"]) == 2
    assert "holds no server key" in capsys.readouterr().err


def test_a_curve_server_admits_listed_keys_only_and_says_why_to_the_others(tmp_path):
    """Issue 20: with CURVE keys the replay server's sockets are encrypted and admit only clients whose
    key is on its allow-list; a stranger's key and a client without keys are refused, counted, and told
    why (not that the server is down)."""
    from control.keys import client_keys, init_keys, server_keys

    keys, strangers = init_keys(tmp_path / "keys"), init_keys(tmp_path / "strangers")
    server = ReplayServer(SPEC, 100, LOOPBACK, LOOPBACK, curve=server_keys(keys)).start()
    try:
        with ReplayAdder(server.ingest_endpoint, actor_id=1, curve=client_keys(keys)) as adder:
            adder.add(make_batch(0, 5))
            adder.flush(timeout=10)
        with RemoteReplay(server.sample_endpoint, timeout=10, curve=client_keys(keys)) as remote:
            batch, _ = remote.sample(4)
            assert batch["obs"].shape == (4, SPEC.n_agents, SPEC.obs_dim)
        from dataclasses import replace

        wrong = replace(client_keys(strangers), server=client_keys(keys).server)  # knows the server, is not listed
        for curve, why in ((wrong, "does not admit this client's CURVE key"),
                           (None, "it expects CURVE keys and this client has none")):
            with ReplayAdder(server.ingest_endpoint, actor_id=2, timeout=3, probe_after=0.5, curve=curve) as adder:
                adder.add(make_batch(5, 5))
                with pytest.raises(TimeoutError, match=why):
                    adder.flush()
        with RemoteReplay(server.sample_endpoint, timeout=3, probe_after=0.5, curve=wrong) as remote:
            with pytest.raises(TimeoutError, match="does not admit this client's CURVE key"):
                remote.sample(4)
        info = server.stats()
        assert info["size"] == 5  # nothing of the refused clients got in
        assert info["refused_unauthenticated"] >= 3
    finally:
        server.stop()


# ---------------------------------------------------------------------------- a wire fuzz run
def _hostile_messages(rng: np.random.Generator, valid: list, count: int):
    """``count`` messages no server may store or choke on: random bytes, damaged and lying headers
    (shapes, dtypes, kinds, versions), too many frames, deep msgpack, and well-formed batches that
    carry NaN or an action outside the action space. Each is refused by construction."""
    header = msgpack.unpackb(valid[0])

    def lie(change) -> list:
        h = copy.deepcopy(header)
        change(h)
        return [msgpack.packb(h), *valid[1:]]

    def pick(options: list):  # not rng.choice: a numpy string drops a trailing NUL, and "TransitionBatch\0" is meant
        return options[int(rng.integers(0, len(options)))]

    def nested(depth: int) -> bytes:
        return b"\x91" * depth + b"\xc0"  # a list in a list in ... (msgpack fixarray of one)

    kinds = [
        lambda: [rng.bytes(int(rng.integers(0, 300)))],
        lambda: [rng.bytes(40), *valid[1:]],
        lambda: lie(lambda h: h[4][int(rng.integers(0, 7))].__setitem__(2, [int(rng.integers(3, 9)), 99])),
        lambda: lie(lambda h: h[4][int(rng.integers(0, 7))].__setitem__(1, pick(["<f8", "|O", "<U4"]))),
        lambda: lie(lambda h: h.__setitem__(2, pick(["Weights", "Nope", "", "TransitionBatch\x00"]))),
        lambda: lie(lambda h: h.__setitem__(1, int(rng.integers(2, 10**6)))),
        lambda: lie(lambda h: h[3].__setitem__("seq", str(rng.bytes(4)))),
        lambda: lie(lambda h: h.__setitem__(4, h[4][: int(rng.integers(0, 6))])),
        lambda: [valid[0], *valid[1:], *([b"x"] * int(rng.integers(1, 300)))],
        lambda: [nested(int(rng.integers(200, 5000)))],
        lambda: [msgpack.packb(["bicnet", PROTOCOL_VERSION, "TransitionBatch", {}, [["batch/obs", "<f4", [10**12]]]]),
                 b"\x00" * 16],
    ]
    for i in range(count):
        yield kinds[i % len(kinds)]()


def _poisoned(spec, rng, actor_id: int) -> list:
    """A well-formed batch, the first of its actor (so not taken for a resend), with NaN or inf or an action
    out of range."""
    batch = make_batch(0, 3, spec=spec)
    if rng.random() < 0.5:
        batch["reward"][1, 0] = rng.choice([np.nan, np.inf, -np.inf])
    else:
        batch["action"][2, 0, 0] = 7.5
    return encode(TransitionBatch(actor_id=actor_id, seq=0, batch=batch))


@pytest.mark.slow(15)
def test_a_real_replay_server_refuses_thousands_of_hostile_messages_and_serves_on(tmp_path):
    """Issue 20's fuzz run, bounded: 2,000 hostile messages at each socket of a real ``bicnet replay``
    process (loopback), a few hundred of them well-formed batches with NaN or an action out of range.
    The server stays up, refuses and counts every one, stores none, then answers stats and stores a
    valid batch."""
    from replay.cli import spec_for_scenario

    spec = spec_for_scenario("2m_vs_1sz")
    rng = np.random.default_rng(20)
    service = replay_service(tmp_path, free_port(), free_port())
    ingest, sample = service.argv[service.argv.index("--ingest") + 1], service.argv[service.argv.index("--sample") + 1]
    supervisor = Supervisor(tmp_path / "logs", echo=lambda line: None, max_restarts=0)
    supervisor.start(service)
    sockets = []
    try:
        valid = encode(TransitionBatch(actor_id=0, seq=0, batch=make_batch(0, 3, spec=spec)))
        sent = 0
        deadline = time.monotonic() + 120
        for endpoint in (ingest, sample):
            sock = zmq.Context.instance().socket(zmq.DEALER)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.SNDTIMEO, 10_000)
            sock.connect(endpoint)
            sockets.append(sock)
            messages = list(_hostile_messages(rng, valid, 2000))
            if endpoint == ingest:
                messages += [_poisoned(spec, rng, 100 + i) for i in range(300)]
            for frames in messages:
                sock.send_multipart(frames)
                sent += 1
                while sock.poll(0):  # take the replies as they come: the server answers every message
                    sock.recv_multipart()
            assert time.monotonic() < deadline, "the fuzz run took too long"
        assert supervisor.alive("replay")
        probe = sockets[0]
        for _ in range(100):  # until every message has been handled (the probe is answered after them)
            counts = ask(probe, encode(StatsRequest(request_id=1)))
            while not isinstance(counts, Stats):
                counts = decode(probe.recv_multipart())
            if counts.values["refused"] >= sent:
                break
            time.sleep(0.1)
        values = counts.values
        assert values["refused"] == sent and values["size"] == 0 and values["internal_errors"] == 0, values
        assert values["refused_nonfinite"] + values["refused_range"] == 300
        with ReplayAdder(ingest, actor_id=3, timeout=30) as adder:  # business as usual
            adder.add(make_batch(0, 5, spec=spec))
            adder.flush()
        with RemoteReplay(sample, timeout=30) as remote:
            assert remote.stats()["size"] == 5
        assert "Traceback" not in (tmp_path / "logs" / "replay.log").read_text()
    finally:
        for sock in sockets:
            sock.close()
        supervisor.stop_all()
