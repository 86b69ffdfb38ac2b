"""Lossless compression of large numpy arrays (Zstandard), for checkpoints and replay snapshots.

A serial run's checkpoint holds its whole replay: on 5m_vs_5m, 100,000 transitions of 5 agents x 227
observation features, twice (obs and next_obs), 917 MB. Most features are constant (type one-hots
of absent unit types, absent neighbours), so Zstandard at level 1 shrinks the observations about 24
times at about 900 MB/s on one core, and the whole checkpoint from 918 MB to 50 MB
(docs/training.md); zlib at its fastest level reached 11 times at 280 MB/s. Every frame carries
its content size and a checksum, so a truncated or corrupted blob is refused rather than decoded
to wrong numbers.
"""

from __future__ import annotations

import numpy as np
import zstandard

LEVEL = 1  # level 3 compressed replay data no better (23.6x against 23.7x), and more slowly
COMPRESS_FROM = 1 << 20  # bytes: smaller arrays are not worth a frame (callers store them as they are)


def pack(arr: np.ndarray) -> bytes:
    """The bytes of ``arr`` (C order) as one Zstandard frame with its size and a checksum."""
    data = np.ascontiguousarray(arr).reshape(-1).view(np.uint8)
    return zstandard.ZstdCompressor(level=LEVEL, write_checksum=True, write_content_size=True).compress(data)


def unpack(blob: bytes | bytearray | memoryview, dtype: np.dtype | str, shape: tuple[int, ...]) -> np.ndarray:
    """A new array of ``dtype`` and ``shape`` decoded from ``pack``'s frame; ValueError naming the
    problem if the frame is corrupt or does not hold exactly that many bytes."""
    out = np.empty(tuple(int(s) for s in shape), np.dtype(dtype))
    flat = out.reshape(-1).view(np.uint8)
    try:
        params = zstandard.get_frame_parameters(blob)
        if params.content_size != flat.nbytes:
            raise ValueError(f"compressed array holds {params.content_size} bytes, expected {flat.nbytes} "
                             f"({out.dtype} {list(out.shape)})")
        with zstandard.ZstdDecompressor().stream_reader(blob, read_across_frames=False) as reader:
            filled, view = 0, memoryview(flat)
            while filled < flat.nbytes:
                got = reader.readinto(view[filled:])
                if not got:
                    break
                filled += got
            if filled != flat.nbytes or reader.read(1):
                raise ValueError(f"compressed array decoded to a different size than the {flat.nbytes} bytes "
                                 f"it declares")
    except zstandard.ZstdError as err:
        raise ValueError(f"compressed array is corrupt: {err}") from None
    return out
