"""The wire protocol: every message round-trips bit-identically; every kind of bad input is refused
with a ProtocolError that names the problem."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import proto
from proto import (
    PROTOCOL_VERSION,
    Ack,
    EpisodeResult,
    Error,
    Heartbeat,
    PriorityUpdate,
    ProtocolError,
    RunMetadata,
    SampleBatch,
    SampleRequest,
    Stats,
    StatsRequest,
    TransitionBatch,
    Weights,
    decode,
    encode,
    encode_bytes,
)
from proto.transitions import FIELDS
from proto.wire import MAGIC, pack


def transitions(t=4, n=5, d=7, a=3, seed=0):
    rs = np.random.default_rng(seed)
    return {
        "obs": rs.normal(size=(t, n, d)).astype(np.float32),
        "action": rs.uniform(-1, 1, (t, n, a)).astype(np.float32),
        "reward": rs.normal(size=(t, n)).astype(np.float32),
        "next_obs": rs.normal(size=(t, n, d)).astype(np.float32),
        "done": rs.random(t) < 0.5,
        "alive": rs.random((t, n)) < 0.8,
        "next_alive": rs.random((t, n)) < 0.7,
    }


def every_message():
    batch = transitions()
    return [
        TransitionBatch(actor_id=3, seq=17, batch=batch, session=2**63 + 5 - 2**63),
        Ack(seq=17, ok=False, credit=8, error="obs has the wrong shape"),
        Error(error="not a bicnet message"),
        SampleRequest(request_id=9, batch_size=32),
        SampleBatch(request_id=9, batch=batch, indices=np.arange(4, dtype=np.int64) * 3,
                    weights=np.array([1, 0.5, 0.25, 1], np.float32)),
        PriorityUpdate(indices=np.array([1, 5], np.int64), priorities=np.array([0.5, 2.0])),
        StatsRequest(request_id=4),
        Stats(request_id=4, values={"size": 10, "inserted": 12, "mean_priority": 0.5}),
        Weights(version=7, model="bicnet", tensors={"actor.w": np.ones((3, 2), np.float32),
                                                    "actor.b": np.zeros(0, np.float32)}),
        EpisodeResult(actor_id=1, won=True, return_=-3.25, length=120, weights_version=6, env_steps=10_000),
        Heartbeat(actor_id=1, pid=4242, env_steps=10_000, weights_version=6, time=1.7e9),
        RunMetadata(run_id="abc", scenario="5m_vs_5m", model="bicnet",
                    config={"lr": 1e-3, "hidden": [64, 64], "name": None, "nested": {"on": True}},
                    mlflow_run_id="f00"),
    ]


def same(a, b):
    """Field-by-field equality with numpy arrays compared bit for bit (dtype, shape and bytes)."""
    assert type(a) is type(b)
    for name, value in vars(a).items():
        other = getattr(b, name)
        if isinstance(value, dict) and value and isinstance(next(iter(value.values())), np.ndarray):
            assert value.keys() == other.keys(), name
            for key in value:
                same_array(value[key], other[key])
        elif isinstance(value, np.ndarray):
            same_array(value, other)
        else:
            assert value == other, name


def same_array(a, b):
    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("msg", every_message(), ids=lambda m: m.KIND)
def test_every_message_round_trips_as_frames_and_as_one_buffer(msg):
    same(decode(encode(msg)), msg)
    same(decode(encode_bytes(msg)), msg)
    assert decode(encode(msg), expect=type(msg)).KIND == msg.KIND


@pytest.mark.parametrize("msg", every_message(), ids=lambda m: m.KIND)
def test_every_message_round_trips_packed_in_one_data_frame(msg):
    frames = encode(msg, packed=True)
    assert len(frames) == min(2, len(encode(msg)))  # the header, and one data frame if there are arrays
    same(decode([bytes(f) for f in frames]), msg)
    same(decode(encode_bytes(msg)), msg)


def test_packed_arrays_are_aligned_and_a_damaged_data_frame_is_refused():
    frames = encode(TransitionBatch(actor_id=0, seq=0, batch=transitions()), packed=True)
    assert len(frames) == 2
    for array in decode(frames).batch.values():
        assert array.ctypes.data % 16 == 0 or array.nbytes == 0
    with pytest.raises(ProtocolError, match=r"array 'batch/next_alive': .* of a \d+-byte data frame \(truncated\?\)"):
        decode([frames[0], bytes(frames[1])[:-1]])
    with pytest.raises(ProtocolError, match="the data frame has .* bytes, its arrays fill"):
        decode([frames[0], bytes(frames[1]) + b"\0"])
    header = msgpack.unpackb(frames[0])
    header[4][1][3] += 16
    with pytest.raises(ProtocolError, match="'batch/action': packed at offset"):
        decode([msgpack.packb(header), frames[1]])
    header[4][1] = header[4][1][:3]
    with pytest.raises(ProtocolError, match=r"expected \[name, dtype, shape, offset\]"):
        decode([msgpack.packb(header), frames[1]])
    with pytest.raises(ProtocolError, match="packed in one frame but 2 data frame"):
        decode([frames[0], frames[1], b""])


def test_a_layout_checked_once_still_refuses_a_look_alike_of_other_types():
    """Decoding remembers packed layouts it has checked; a header whose shape says 4.0 where the
    checked one said 4 (equal in Python, not on the wire) is checked afresh and refused."""
    frames = encode(TransitionBatch(actor_id=0, seq=0, batch=transitions()), packed=True)
    decode(frames)  # the layout is now known
    header = msgpack.unpackb(frames[0])
    header[4][0][2][0] = float(header[4][0][2][0])
    with pytest.raises(ProtocolError, match="bad size 4.0"):
        decode([msgpack.packb(header), frames[1]])
    header[4][0][2][0] = 4
    decode([msgpack.packb(header), frames[1]])  # the same layout again: fine
    with pytest.raises(ProtocolError, match=r"array 'batch/next_alive': .* \(truncated\?\)"):
        decode([frames[0], bytes(frames[1])[:-1]])  # a known layout, a short frame: named as before


def test_packing_into_a_reused_buffer_gives_the_same_bytes_and_zeroes_the_gaps():
    msg = TransitionBatch(actor_id=0, seq=0, batch=transitions(t=3))
    fresh = encode(msg, packed=True)
    buffer = np.full(1 << 16, 0xAB, np.uint8)  # stale bytes a reused buffer may hold
    reused = encode(msg, packed=True, into=buffer)
    assert bytes(reused[1]) == bytes(fresh[1]) and reused[1].base is buffer
    data, end = bytes(reused[1]), 0
    for name, dtype, shape, offset in msgpack.unpackb(reused[0])[4]:
        assert data[end:offset] == bytes(offset - end), f"alignment gap before {name} not zeroed"
        end = offset + int(np.prod(shape)) * np.dtype(dtype).itemsize
    same(decode(reused), msg)
    small = np.zeros(8, np.uint8)
    assert encode(msg, packed=True, into=small)[1].base is not small  # too small: a fresh buffer


def test_every_message_kind_of_the_contract_is_defined():
    assert set(proto.MESSAGES) >= {"TransitionBatch", "Ack", "SampleRequest", "SampleBatch", "PriorityUpdate",
                                   "StatsRequest", "Stats", "Weights", "EpisodeResult", "Heartbeat", "RunMetadata"}
    assert tuple(proto.TRANSITION_FIELDS) == FIELDS


def test_arrays_go_as_raw_little_endian_frames_and_come_back_as_read_only_views():
    big_endian = np.arange(6, dtype=">f4").reshape(2, 3)
    frames = encode(Weights(version=0, model="m", tensors={"w": big_endian}))
    assert bytes(frames[1]) == np.arange(6, dtype="<f4").tobytes()
    got = decode([bytes(f) for f in frames]).tensors["w"]  # as a socket delivers them
    np.testing.assert_array_equal(got, big_endian)
    assert not got.flags.writeable


def test_a_peer_of_another_version_is_refused_naming_both_versions():
    frames = encode(StatsRequest(request_id=1))
    header = msgpack.unpackb(frames[0])
    header[1] = PROTOCOL_VERSION + 1
    with pytest.raises(ProtocolError, match=rf"version {PROTOCOL_VERSION + 1}.*speaks {PROTOCOL_VERSION}"):
        decode([msgpack.packb(header)])


@pytest.mark.parametrize("frames, match", [
    ([b"\xc1garbage"], "not valid msgpack"),
    ([msgpack.packb({"kind": "Ack"})], "magic"),
    ([msgpack.packb([MAGIC, PROTOCOL_VERSION, "Ack"])], "malformed"),
    ([], "empty message"),
    ([msgpack.packb([MAGIC, PROTOCOL_VERSION, "Nope", {}, []])], "unknown message type 'Nope'"),
    ([msgpack.packb([MAGIC, PROTOCOL_VERSION, "Ack", {"seq": 1, "ok": True}, []])], "missing field 'credit'"),
    ([msgpack.packb([MAGIC, PROTOCOL_VERSION, "Ack", {"seq": "1", "ok": True, "credit": 1}, []])],
     r"Ack.seq must be a 64-bit integer"),
    ([msgpack.packb([MAGIC, PROTOCOL_VERSION, "Ack", {"seq": 1, "ok": True, "credit": 1, "x": 2}, []])],
     "unknown field"),
    ([msgpack.packb([MAGIC, PROTOCOL_VERSION, "Error", {"error": "e"}, [["a", "|O", [1]]]]), b"12345678"],
     "dtype '|O' is not allowed"),
    ([msgpack.packb([MAGIC, PROTOCOL_VERSION, "Error", {"error": "e"}, [["a", "<f4", [2]]]])],
     "describes 1 array"),
    ([msgpack.packb([MAGIC, PROTOCOL_VERSION, "Error", {"error": "e"}, [["a", "<f4", [-2]]]]), b""], "bad size"),
    ([msgpack.packb([MAGIC, PROTOCOL_VERSION, "Error", {"error": "e"}, [["a", "<f4", [2]]]]), b"12345678"],
     "unexpected array 'a'"),
])
def test_malformed_messages_are_refused_with_the_reason(frames, match):
    with pytest.raises(ProtocolError, match=match):
        decode(frames)


def test_a_truncated_array_frame_is_refused():
    frames = encode(TransitionBatch(actor_id=0, seq=0, batch=transitions()))
    frames[1] = bytes(frames[1])[:-4]
    with pytest.raises(ProtocolError, match=r"array 'batch/obs': 556 bytes received.*needs 560 \(truncated\?\)"):
        decode(frames)
    with pytest.raises(ProtocolError, match="not valid msgpack"):
        decode(encode_bytes(StatsRequest())[:-1])


def test_oversized_messages_and_unexpected_kinds_are_refused():
    frames = encode(TransitionBatch(actor_id=0, seq=0, batch=transitions(t=64)))
    with pytest.raises(ProtocolError, match="exceeds the limit of 1000 bytes"):
        decode(frames, max_bytes=1000)
    with pytest.raises(ProtocolError, match="exceeds the limit of 1000 bytes"):
        decode(encode_bytes(TransitionBatch(actor_id=0, seq=0, batch=transitions(t=64))), max_bytes=1000)
    with pytest.raises(ProtocolError, match="unexpected message type 'TransitionBatch' here"):
        decode(frames, expect=(SampleRequest, StatsRequest))


@pytest.mark.parametrize("field, value, match", [
    ("obs", np.zeros((4, 5, 7), np.float64), "obs must have dtype float32, got float64"),
    ("done", np.zeros((4, 1), bool), "done must have 1 dimension"),
    ("reward", np.zeros((3, 5), np.float32), "reward has 3 transitions, obs has 4"),
    ("alive", np.zeros((4, 6), bool), "alive has 6 agents, obs has 5"),
    ("next_obs", np.zeros((4, 5, 8), np.float32), "next_obs has shape"),
    ("action", np.zeros((4, 5, 3), object), "action must have dtype float32, got object"),
    ("action", [[0.0]], "must be a numpy array"),
])
def test_transition_batches_with_bad_fields_are_refused_on_encode_and_on_decode(field, value, match):
    batch = transitions() | {field: value}
    with pytest.raises(ProtocolError, match=match):
        encode(TransitionBatch(actor_id=0, seq=0, batch=batch))
    if isinstance(value, np.ndarray) and value.dtype != object:  # the same batch hand-packed past encode's check
        frames = pack("TransitionBatch", {"actor_id": 0, "seq": 0, "session": 0},
                      {f"batch/{k}": v for k, v in batch.items()})
        with pytest.raises(ProtocolError, match=match):
            decode(frames)


def test_object_arrays_cannot_be_packed():
    with pytest.raises(ProtocolError, match="dtype object cannot go on the wire"):
        pack("Error", {"error": ""}, {"a": np.array([{"x": 1}], dtype=object)})


def test_missing_and_unknown_transition_fields_are_named():
    batch = transitions()
    del batch["alive"]
    batch["extra"] = np.zeros(4, np.float32)
    with pytest.raises(ProtocolError, match="missing alive; unknown extra"):
        encode(TransitionBatch(actor_id=0, seq=0, batch=batch))


@pytest.mark.parametrize("msg, match", [
    (Weights(version=1, model="m", tensors={"w": np.zeros(3, np.float64)}), r"tensors\['w'\] must have dtype float32"),
    (Weights(version=-1, model="m", tensors={}), "version must be >= 0"),
    (PriorityUpdate(indices=np.array([1, 2]), priorities=np.array([1.0, np.nan])), "finite and non-negative"),
    (PriorityUpdate(indices=np.array([1, 2]), priorities=np.array([1.0, -1.0])), "finite and non-negative"),
    (PriorityUpdate(indices=np.array([1, 2]), priorities=np.array([1.0])), "priorities has 1 entries, expected 2"),
    (PriorityUpdate(indices=np.array([1.0]), priorities=np.array([1.0])), "indices must have dtype int64"),
    (SampleBatch(request_id=0, batch=transitions(), indices=np.arange(3), weights=np.ones(4, np.float32)),
     "indices has 3 entries, expected 4"),
    (SampleRequest(request_id=0, batch_size=0), "batch_size must be in"),
    (Stats(request_id=0, values={"size": "ten"}), r"values\['size'\] must be a number"),
    (RunMetadata(run_id="r", scenario="s", model="m", config={"f": object()}), "config.f must be a plain value"),
    (RunMetadata(run_id="r", scenario="s", model="m", config={1: 2}), "keys must be strings"),
    (RunMetadata(run_id="r", scenario="s", model="m", mlflow_run_id=3), "mlflow_run_id must be a string or None"),
    (EpisodeResult(actor_id=0, won=1, return_=0.0, length=1, weights_version=0, env_steps=0), "won must be a boolean"),
    (EpisodeResult(actor_id=0, won=True, return_=float("inf"), length=1, weights_version=0, env_steps=0),
     "return_ must be finite"),
    (Heartbeat(actor_id=0, pid=1, env_steps=0, weights_version=0, time="now"), "time must be a number"),
    (TransitionBatch(actor_id=2**64, seq=0, batch=transitions()), "actor_id must be a 64-bit integer"),
])
def test_bad_fields_are_refused_naming_the_field(msg, match):
    with pytest.raises(ProtocolError, match=match):
        encode(msg)


def test_numpy_scalars_are_accepted_as_plain_numbers():
    msg = decode(encode(Heartbeat(actor_id=np.int64(2), pid=1, env_steps=np.int32(5), weights_version=0,
                                  time=np.float32(1.5))))
    assert msg.actor_id == 2 and type(msg.actor_id) is int and msg.time == 1.5


@settings(max_examples=150, deadline=None)
@given(cut=st.integers(0, 10_000), flip=st.integers(0, 10_000), which=st.integers(0, 11))
def test_damaged_messages_raise_only_protocol_errors(cut, flip, which):
    """Any truncation or flipped byte of any message either decodes or raises ProtocolError, nothing else."""
    data = bytearray(encode_bytes(every_message()[which]))
    data[flip % len(data)] ^= 0x5A
    for damaged in (bytes(data), bytes(data[: cut % len(data)])):
        try:
            decode(damaged)
        except ProtocolError:
            pass
