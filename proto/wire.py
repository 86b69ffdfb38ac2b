"""The framing every message shares: a msgpack header frame, then one raw frame per numpy array.

Header (msgpack array): ``[MAGIC, version, kind, fields, arrays]`` where ``fields`` is a map of the
message's scalar fields and ``arrays`` a list of ``[name, dtype, shape]``, one per following frame,
or, *packed*, of ``[name, dtype, shape, offset]`` into one following frame that holds them all
(in order, each at the next multiple of ``ALIGN``, nothing after the last).
The magic and the version come first so that a peer of any other layout is still told both
versions. Arrays travel as raw little-endian bytes (C order); decoding wraps the received buffer
with ``np.frombuffer`` (no copy), after checking that its length is exactly what dtype and shape
say. Nothing is ever pickled and object dtypes cannot be expressed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
MAGIC = "bicnet"

# dtypes a message may carry, by their wire name (explicitly little-endian)
DTYPES = {
    name: np.dtype(name) for name in ("<f4", "<f8", "<i8", "<i4", "<u8", "<u4", "|u1", "|i1", "|b1", "<i2", "<u2")
}
MAX_NDIM = 8
MAX_ARRAYS = 4096
MAX_HEADER_BYTES = 4 << 20
MAX_LAYOUTS = 256  # packing plans and checked packed layouts kept (a peer with ever new shapes resets them)
ALIGN = 16  # packed arrays start at multiples of this, so numpy views of them are aligned


class ProtocolError(ValueError):
    """A message that cannot be accepted: the text names what is wrong (type, version, size, shape, dtype)."""


class VersionMismatch(ProtocolError):
    """The peer speaks another protocol version (the text names both)."""


class MessageTooLarge(ProtocolError):
    """The message is larger than the receiver's limit."""


def wire_dtype(dtype: np.dtype) -> str:
    """The wire name of ``dtype`` (little-endian); ProtocolError for a dtype the protocol does not carry."""
    little = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).byteorder == ">" else np.dtype(dtype)
    name = little.str
    if name not in DTYPES:
        raise ProtocolError(f"dtype {np.dtype(dtype)} cannot go on the wire (allowed: {', '.join(DTYPES)})")
    return name


def array_frame(name: str, value: Any) -> tuple[list, np.ndarray]:
    """``([name, dtype, shape], contiguous little-endian array)`` for one numpy array."""
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"array {name!r} must be a numpy array, got {type(value).__name__}")
    dtype = wire_dtype(value.dtype)
    array = np.ascontiguousarray(value, dtype=DTYPES[dtype])  # a no-op for the usual C-order native arrays
    return [name, dtype, list(array.shape)], array


def _aligned(offset: int) -> int:
    return -(-offset // ALIGN) * ALIGN


def pack(kind: str, fields: dict, arrays: dict[str, np.ndarray], packed: bool = False,
         into: np.ndarray | None = None) -> list:
    """Frames ``[header, *buffers]`` ready for ``socket.send_multipart(frames, copy=False)``: one frame
    per array (zero-copy views), or with ``packed`` all arrays copied into one frame (each at an
    offset rounded up to ``ALIGN``), which costs a copy but saves the per-frame price of ZeroMQ and
    pyzmq: the better choice for many small arrays, such as a transition batch.

    ``into``: a uint8 array the packed frame is written to (its first bytes) when it is large
    enough: a sender that reuses its buffers spares the kernel's page faults on every fresh one."""
    if packed and arrays:
        specs, entries, size = _pack_plan(arrays)
        # not zero-filled (a second pass over a large frame): only the gaps are, below
        data = into[:size] if into is not None and into.dtype == np.uint8 and into.size >= size \
            else np.empty(size, np.uint8)
        end = 0
        for (_, dtype, count, offset, shape), value in zip(entries, arrays.values(), strict=True):
            data[end:offset] = 0  # alignment padding: no stale memory goes on the wire
            # the copy converts byte order and gathers a non-contiguous array on the way
            data[offset:offset + count * dtype.itemsize].view(dtype).reshape(shape)[...] = value
            end = offset + count * dtype.itemsize
        return [_header(kind, fields, specs), data]
    specs, buffers = [], []
    for name, value in arrays.items():
        spec, array = array_frame(name, value)
        specs.append(spec)
        buffers.append(memoryview(array).cast("B") if array.size else b"")
    return [_header(kind, fields, specs), *buffers]


def _header(kind: str, fields: dict, specs: list) -> bytes:
    try:
        return msgpack.packb([MAGIC, PROTOCOL_VERSION, kind, fields, specs], use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as err:
        raise ProtocolError(f"{kind}: a field cannot be encoded with msgpack: {err}") from None


# Packing plans by (name, dtype, shape) of every array: a sender packs the same layout again and again.
_PLANS: dict[tuple, tuple[list, tuple, int]] = {}


def _pack_plan(arrays: dict[str, np.ndarray]) -> tuple[list, tuple, int]:
    """``(header specs, (name, wire dtype, count, offset, shape) per array, total bytes)`` (cached)."""
    try:
        key = tuple((name, value.dtype, value.shape) for name, value in arrays.items())
    except AttributeError:  # not all numpy arrays: array_frame below names the culprit
        key = None
    plan = _PLANS.get(key) if key is not None else None
    if plan is None:
        specs, entries, offset = [], [], 0
        for name, value in arrays.items():
            spec, array = array_frame(name, value)
            offset = _aligned(offset)
            specs.append([*spec, offset])
            entries.append((name, array.dtype, array.size, offset, array.shape))
            offset += array.nbytes
        plan = (specs, tuple(entries), offset)
        if len(_PLANS) >= MAX_LAYOUTS:
            _PLANS.clear()
        _PLANS[key] = plan
    return plan


def _unpack_header(frame) -> list:
    if len(frame) > MAX_HEADER_BYTES:
        raise ProtocolError(f"message header of {len(frame)} bytes exceeds the limit of {MAX_HEADER_BYTES}")
    try:
        header = msgpack.unpackb(frame, raw=False, strict_map_key=True, use_list=True)
    except Exception as err:  # msgpack raises several unrelated types for garbage; all mean the same here
        raise ProtocolError(f"not a bicnet message: the header is not valid msgpack ({type(err).__name__})") from None
    if not isinstance(header, list) or len(header) < 2 or header[0] != MAGIC:
        raise ProtocolError("not a bicnet message: the header does not start with the bicnet magic")
    if header[1] != PROTOCOL_VERSION:
        raise VersionMismatch(
            f"protocol version mismatch: the peer speaks version {header[1]!r}, this side speaks {PROTOCOL_VERSION}"
        )
    if len(header) != 5 or not isinstance(header[2], str) or not isinstance(header[3], dict) \
            or not isinstance(header[4], list):
        raise ProtocolError("malformed bicnet header: expected [magic, version, kind, fields, arrays]")
    return header


def _shape(name: str, shape: Any) -> tuple[int, ...]:
    if not isinstance(shape, list) or len(shape) > MAX_NDIM:
        raise ProtocolError(f"array {name!r}: shape must be a list of at most {MAX_NDIM} sizes, got {shape!r}")
    for n in shape:
        if type(n) is not int or n < 0 or n > 2**40:  # type(), not isinstance: bool is an int
            raise ProtocolError(f"array {name!r}: bad size {n!r} in shape {shape!r}")
    return tuple(shape)


def _array(spec: Any, frame, offset: int | None = None) -> tuple[str, np.ndarray]:
    """One array: the whole ``frame``, or (packed) the bytes from ``offset`` that its shape needs."""
    # the hot path of every message: plain checks, messages built only on failure
    if type(spec) is not list or len(spec) != 3 + (offset is not None) or type(spec[0]) is not str:
        layout = "[name, dtype, shape, offset]" if offset is not None else "[name, dtype, shape]"
        raise ProtocolError(f"malformed array description {spec!r}: expected {layout}")
    name, dtype, shape = spec[:3]
    dt = DTYPES.get(dtype) if type(dtype) is str else None
    if dt is None:
        raise ProtocolError(f"array {name!r}: dtype {dtype!r} is not allowed (allowed: {', '.join(DTYPES)})")
    shape = _shape(name, shape)
    buf = memoryview(frame)
    expected = math.prod(shape) * dt.itemsize  # exact Python ints: no overflow for any shape _shape allows
    if offset is not None:
        if spec[3] != offset:
            raise ProtocolError(f"array {name!r}: packed at offset {spec[3]!r}, expected {offset}")
        if offset + expected > buf.nbytes:
            raise ProtocolError(f"array {name!r}: shape {shape} of {dt} needs bytes {offset}..{offset + expected} "
                                f"of a {buf.nbytes}-byte data frame (truncated?)")
        buf = buf[offset:offset + expected]
    elif buf.nbytes != expected:
        raise ProtocolError(
            f"array {name!r}: {buf.nbytes} bytes received, shape {shape} of {dt} needs {expected} (truncated?)"
        )
    return name, np.frombuffer(buf, dtype=dt).reshape(shape)


def unpack(frames: Sequence, max_bytes: int | None = None) -> tuple[str, dict, dict[str, np.ndarray]]:
    """``(kind, fields, arrays)`` from ``pack``'s frames (bytes, memoryviews or zmq Frames); ProtocolError if bad."""
    if not isinstance(frames, list | tuple) or not frames:
        raise ProtocolError("empty message: expected at least a header frame")
    if max_bytes is not None:
        total = sum(map(len, frames))  # bytes: frames are bytes, zmq Frames or byte memoryviews
        if total > max_bytes:
            raise MessageTooLarge(f"message of {total} bytes exceeds the limit of {max_bytes} bytes")
    _, _, kind, fields, specs = _unpack_header(memoryview(frames[0]))
    packed = bool(specs) and type(specs[0]) is list and len(specs[0]) == 4
    data_frames = 1 if packed else len(specs)
    if len(specs) > MAX_ARRAYS or len(frames) - 1 != data_frames:
        raise ProtocolError(f"{kind}: the header describes {len(specs)} array(s){' packed in one frame' * packed} "
                            f"but {len(frames) - 1} data frame(s) came")
    if packed:
        return kind, fields, _packed_arrays(kind, specs, frames[1])
    arrays: dict[str, np.ndarray] = {}
    for i, spec in enumerate(specs):
        name, array = _array(spec, frames[1 + i])
        if name in arrays:
            raise ProtocolError(f"{kind}: array {name!r} appears twice")
        arrays[name] = array
    return kind, fields, arrays


# Packed layouts already checked, by the exact msgpack bytes of their array list (bytes, not the list:
# 7 and 7.0 and True compare equal in Python but not on the wire). A sender repeats one layout for
# every batch, so the per-array checks run once per layout instead of once per message.
_LAYOUTS: dict[bytes, tuple[int, tuple]] = {}


def _packed_arrays(kind: str, specs: list, frame) -> dict[str, np.ndarray]:
    """The arrays of one packed data ``frame`` described by ``specs``; ProtocolError if they do not fit."""
    key = msgpack.packb(specs, use_bin_type=True)
    layout = _LAYOUTS.get(key)
    if layout is None:
        layout = _check_layout(kind, specs, frame)
        if len(_LAYOUTS) >= MAX_LAYOUTS:  # a peer sending ever new shapes must not grow this without bound
            _LAYOUTS.clear()
        _LAYOUTS[key] = layout
    size, entries = layout
    if len(frame) != size:
        _check_layout(kind, specs, frame)  # raises, naming the array that does not fit (or the extra bytes)
    buf = memoryview(frame)
    return {name: np.frombuffer(buf, dt, count, offset).reshape(shape) for name, dt, count, offset, shape in entries}


def _check_layout(kind: str, specs: list, frame) -> tuple[int, tuple]:
    """``(bytes the arrays fill, (name, dtype, count, offset, shape) per array)``, every spec checked."""
    entries, names, offset = [], set(), 0
    for spec in specs:
        offset = _aligned(offset)
        name, array = _array(spec, frame, offset)
        if name in names:
            raise ProtocolError(f"{kind}: array {name!r} appears twice")
        names.add(name)
        entries.append((name, array.dtype, array.size, offset, array.shape))
        offset += array.nbytes
    if len(frame) != offset:
        raise ProtocolError(f"{kind}: the data frame has {len(frame)} bytes, its arrays fill {offset}")
    return offset, tuple(entries)


def join(frames: Sequence) -> bytes:
    """One buffer holding all ``frames`` (for Redis values and files), read back by ``split``."""
    return msgpack.packb([bytes(f) if not isinstance(f, bytes) else f for f in frames], use_bin_type=True)


def split(data: bytes | bytearray | memoryview, max_bytes: int | None = None) -> list:
    """The frames ``join`` packed into ``data``; ProtocolError if it is not such a buffer."""
    if max_bytes is not None and len(data) > max_bytes:
        raise MessageTooLarge(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        frames = msgpack.unpackb(data, raw=False, use_list=True, max_bin_len=len(data))
    except Exception as err:  # see _unpack_header
        raise ProtocolError(f"not a bicnet message buffer: not valid msgpack ({type(err).__name__})") from None
    if not isinstance(frames, list) or not all(isinstance(f, bytes) for f in frames):
        raise ProtocolError("not a bicnet message buffer: expected a msgpack list of binary frames")
    return frames
