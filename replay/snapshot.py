"""Replay snapshots: one ``.npz`` file (numpy arrays only, read with ``allow_pickle=False``), written
atomically (a temporary file in the same folder, fsync, rename), so a crash mid-write leaves the
previous snapshot intact.

Layout: ``format`` (``FORMAT``), then every entry of the server's state with nested dicts flattened
to ``a/b`` keys and numbers stored as 0-d arrays (``load`` turns them back into Python numbers).
Arrays of ``compress.COMPRESS_FROM`` bytes and more (the stored transitions) are one Zstandard
frame each (``bicnet.compress``): ``a/b`` then holds the frame's bytes (uint8) and ``a/b@dtype``,
``a/b@shape`` say what it decodes to. Format 1 (before compression) still loads.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from bicnet import compress

FORMAT = 2  # 2: large arrays compressed
READS = (1, 2)
_DTYPE, _SHAPE = "@dtype", "@shape"  # key suffixes of a compressed entry's description


def _flatten(state: dict[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for key, value in state.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}/"))
        else:
            array = np.asarray(value)
            if array.dtype == object:
                raise TypeError(f"snapshot entry {prefix}{key} is not numeric")  # a bug here, never user input
            if _DTYPE in key or _SHAPE in key:
                raise ValueError(f"snapshot entry {prefix}{key}: '@' names are reserved")  # a bug, never user input
            if array.nbytes >= compress.COMPRESS_FROM:
                out[prefix + key + _DTYPE] = np.array(array.dtype.str)
                out[prefix + key + _SHAPE] = np.array(array.shape, np.int64)
                array = np.frombuffer(compress.pack(array), np.uint8)
            out[prefix + key] = array
    return out


def _decompress(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``arrays`` with every compressed entry decoded (its ``@dtype`` and ``@shape`` keys gone)."""
    out = {key: value for key, value in arrays.items() if not key.endswith((_DTYPE, _SHAPE))}
    for key in out:
        if key + _DTYPE in arrays:
            out[key] = compress.unpack(out[key], str(arrays[key + _DTYPE]), tuple(arrays[key + _SHAPE].tolist()))
    return out


def _unflatten(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    state: dict[str, Any] = {}
    for key, array in arrays.items():
        *parents, leaf = key.split("/")
        node = state
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = array.item() if array.ndim == 0 else array
    return state


def save(path: str | os.PathLike, state: dict[str, Any]) -> int:
    """Write ``state`` to ``path`` atomically; the file's size in bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, format=np.int64(FORMAT), **_flatten(state))
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a snapshot is as readable as any file we write
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path.stat().st_size


def load(path: str | os.PathLike) -> dict[str, Any]:
    """The state ``save`` wrote; ValueError naming the file if it is corrupt or not a snapshot."""
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError("a single array, not an .npz archive")
        with data:
            arrays = {key: data[key] for key in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as err:
        raise ValueError(f"replay snapshot {path} is corrupt or not a snapshot ({type(err).__name__}: {err})") from None
    if "format" not in arrays:
        raise ValueError(f"replay snapshot {path} is not a replay snapshot (no format entry)")
    found = int(arrays.pop("format"))
    if found not in READS:
        raise ValueError(f"replay snapshot {path} has format {found}, this server reads formats "
                         f"{', '.join(map(str, READS))}")
    try:
        arrays = _decompress(arrays)
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"replay snapshot {path} is corrupt ({err})") from None
    return _unflatten(arrays)
