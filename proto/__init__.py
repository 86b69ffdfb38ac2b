"""The wire protocol of the distributed service: every message defined once, msgpack + raw numpy frames.

Use::

    from proto import TransitionBatch, Weights, encode, decode, encode_bytes

    frames = encode(TransitionBatch(actor_id=3, seq=0, batch=batch))   # [header, *array buffers]
    socket.send_multipart(frames, copy=False)
    msg = decode(socket.recv_multipart(copy=False), expect=TransitionBatch, max_bytes=64 << 20)

    redis.set("weights", encode_bytes(Weights(version=7, model="bicnet",
                                              tensors={k: v.numpy() for k, v in state_dict.items()})))
    w = decode(redis.get("weights"), expect=Weights)                   # w.tensors: name -> float32 array

``decode`` raises ``ProtocolError`` (a ValueError) naming the problem: not a bicnet message, the
peer's and our ``PROTOCOL_VERSION``, an unknown or unexpected type, a missing or mistyped field, an
array whose bytes do not match its dtype and shape. Decoded arrays are views of the received
buffers, read-only for bytes and zmq frames (``np.array(a)`` copies). Arrays travel as raw
little-endian C-order bytes; nothing is pickled and object dtypes cannot be sent.

Messages (fields; a ``batch`` is the 7 transition fields of ``bicnet.replay_buffer.FIELDS``:
obs, action, reward, next_obs float32 and done, alive, next_alive bool, leading axis T):

=================  ====================================================================  =====================
message            fields                                                                between
=================  ====================================================================  =====================
TransitionBatch    actor_id, seq, batch, session (random per adder)                       actor -> replay
Ack                seq, ok, credit (batches allowed in flight), error, server_id          replay -> actor
Error              error (reply to a message that could not be read)                      replay -> anyone
SampleRequest      request_id, batch_size                                                 learner -> replay
SampleBatch        request_id, batch, indices (int64), weights (float32, PER), server_id  replay -> learner
PriorityUpdate     indices (int64), priorities (float32/64, finite, >= 0)                 learner -> replay
StatsRequest       request_id                                                             anyone -> replay
Stats              request_id, values (name -> number: size, inserted, gaps, refused...)  replay -> anyone
Weights            version, model, tensors (name -> float32 array)                        learner -> Redis
EpisodeResult      actor_id, won, return_, length, weights_version, env_steps             actor -> Redis
Heartbeat          actor_id, pid, env_steps, weights_version, time (Unix seconds)         actor -> Redis
RunMetadata        run_id, scenario, model, config (plain dict), mlflow_run_id (or None)  learner -> Redis
=================  ====================================================================  =====================
"""

from proto.messages import (
    MESSAGES,
    TRANSITION_FIELDS,
    Ack,
    EpisodeResult,
    Error,
    Heartbeat,
    Message,
    PriorityUpdate,
    RunMetadata,
    SampleBatch,
    SampleRequest,
    Stats,
    StatsRequest,
    TransitionBatch,
    Weights,
    check_transitions,
    decode,
    encode,
    encode_bytes,
)
from proto.wire import PROTOCOL_VERSION, MessageTooLarge, ProtocolError, VersionMismatch

__all__ = [
    "MESSAGES", "PROTOCOL_VERSION", "TRANSITION_FIELDS", "Ack", "EpisodeResult", "Error", "Heartbeat", "Message",
    "PriorityUpdate", "ProtocolError", "RunMetadata", "SampleBatch", "SampleRequest", "Stats", "StatsRequest",
    "TransitionBatch", "VersionMismatch", "MessageTooLarge", "Weights", "check_transitions", "decode", "encode",
    "encode_bytes",
]
