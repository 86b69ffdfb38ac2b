"""Training checkpoints: one torch file, written atomically, read back with ``weights_only=True``.

A checkpoint is a dict:

    {"format": "bicnet-checkpoint", "version": 1, "model": "bicnet", "config": {...}, ...}

where the other keys are whatever the caller put in the payload: module and optimizer
state_dicts, numpy arrays, RNG states, counters, nested dicts/lists/tuples of these.

Loading uses only ``torch.load(path, map_location="cpu", weights_only=True)``, which refuses
arbitrary pickled objects. So that numpy data still loads that way, ``save_checkpoint`` encodes

* numpy arrays as small tagged dicts holding a tensor (or the raw bytes for dtypes torch lacks),
  their dtype string and shape; numpy scalars likewise. Arrays of ``compress.COMPRESS_FROM``
  bytes (1 MiB) and more, in practice the replay, are stored as a Zstandard frame instead: a
  5m_vs_5m checkpoint with a full replay went from 918 MB to 50 MB (docs/training.md);
* ``numpy.random.Generator`` / ``RandomState`` objects as their bit generator's state (a dict of
  Python ints, with numpy arrays for MT19937's key);

and ``load_checkpoint`` decodes them back: arrays come back as numpy arrays of the same dtype and
shape, bit for bit, and generators as new generators in the saved state. A
``bit_generator.state`` dict saved as is comes back as the same dict. Tensors come back on CPU.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import pickle
import re
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bicnet import compress

FORMAT = "bicnet-checkpoint"
VERSION = 1
_TAG = "__bicnet__"  # key marking an encoded numpy object; reserved in payload dicts

# numpy dtypes that torch.from_numpy takes and Tensor.numpy() gives back unchanged (native byte order)
_TORCH_NATIVE = {np.dtype(t) for t in (np.bool_, np.uint8, np.int8, np.int16, np.int32, np.int64,
                                       np.float16, np.float32, np.float64, np.complex64, np.complex128)}
_LEAVES = (type(None), bool, int, float, complex, str, bytes, torch.device, torch.dtype)


class CheckpointError(ValueError):
    """A file is missing, truncated or corrupt, not a bicnet checkpoint, or of another model."""


# ----------------------------------------------------------------------------- encoding

def _encode_array(arr: np.ndarray, where: str) -> dict[str, Any]:
    if arr.dtype.hasobject or arr.dtype.fields is not None or arr.dtype.subdtype is not None:
        raise TypeError(f"{where}: numpy arrays of dtype {arr.dtype} cannot be checkpointed")
    arr = np.asarray(arr, order="C")  # not ascontiguousarray, which turns 0-d arrays into 1-d
    if arr.nbytes >= compress.COMPRESS_FROM:
        data = torch.frombuffer(bytearray(compress.pack(arr)), dtype=torch.uint8)
        kind = "zstd"
    elif arr.dtype in _TORCH_NATIVE:
        data = torch.from_numpy(arr.copy())
        kind = "tensor"
    else:  # e.g. uint16/uint32/uint64, big-endian, strings: keep the exact bytes
        raw = arr.tobytes()
        data = torch.frombuffer(bytearray(raw), dtype=torch.uint8) if raw else torch.empty(0, dtype=torch.uint8)
        kind = "bytes"
    return {_TAG: "ndarray", "dtype": arr.dtype.str, "shape": list(arr.shape), "kind": kind, "data": data}


def _encode(obj: Any, where: str) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach()
    if isinstance(obj, np.ndarray):
        return _encode_array(obj, where)
    if isinstance(obj, np.generic):
        return {_TAG: "npscalar", "value": _encode_array(np.asarray(obj), where)}
    if isinstance(obj, np.random.Generator):
        return {_TAG: "generator", "state": _encode(obj.bit_generator.state, where)}
    if isinstance(obj, np.random.RandomState):
        return {_TAG: "randomstate", "state": _encode(obj.get_state(legacy=False), where)}
    if isinstance(obj, torch.Size):
        return obj
    if isinstance(obj, _LEAVES):
        return obj
    if isinstance(obj, dict):
        if _TAG in obj:
            raise ValueError(f"{where}: the key {_TAG!r} is reserved by the checkpoint format")
        out = collections.OrderedDict() if isinstance(obj, collections.OrderedDict) else {}
        for key, value in obj.items():
            if not isinstance(key, str | int | float | bool | tuple) and key is not None:
                raise TypeError(f"{where}: dict key {key!r} of type {type(key).__name__} cannot be checkpointed")
            out[key] = _encode(value, f"{where}.{key}")
        if hasattr(obj, "_metadata"):  # module state_dicts carry per-submodule versions here
            out._metadata = obj._metadata  # type: ignore[attr-defined]
        return out
    if isinstance(obj, list | tuple):
        items = [_encode(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return items if isinstance(obj, list) else tuple(items)
    if isinstance(obj, set | frozenset) and all(isinstance(v, _LEAVES) for v in obj):
        return set(obj)
    raise TypeError(
        f"{where}: objects of type {type(obj).__name__} cannot be checkpointed "
        "(use tensors, numpy arrays, numbers, strings, and dicts/lists/tuples of these)"
    )


def _decode_array(d: dict[str, Any]) -> np.ndarray:
    dtype, shape, data = np.dtype(d["dtype"]), tuple(int(s) for s in d["shape"]), d["data"]
    if d["kind"] == "tensor":
        arr = data.numpy()
        if arr.dtype != dtype:
            raise ValueError(f"array stored as {arr.dtype}, expected {dtype}")
        return arr.reshape(shape).copy()
    if d["kind"] == "zstd":
        return compress.unpack(data.numpy(), dtype, shape)
    if d["kind"] != "bytes":
        raise ValueError(f"unknown array encoding {d['kind']!r}")
    return np.frombuffer(data.numpy().tobytes(), dtype=dtype).reshape(shape).copy()


def _decode(obj: Any) -> Any:
    if isinstance(obj, dict):
        tag = obj.get(_TAG)
        if tag == "ndarray":
            return _decode_array(obj)
        if tag == "npscalar":
            return _decode_array(obj["value"])[()]
        if tag == "generator":
            state = _decode(obj["state"])
            gen = np.random.Generator(getattr(np.random, state["bit_generator"])())
            gen.bit_generator.state = state
            return gen
        if tag == "randomstate":
            rs = np.random.RandomState()
            rs.set_state(_decode(obj["state"]))
            return rs
        if tag is not None:
            raise ValueError(f"unknown encoded object {tag!r}")
        out = collections.OrderedDict() if isinstance(obj, collections.OrderedDict) else {}
        for key, value in obj.items():
            out[key] = _decode(value)
        if hasattr(obj, "_metadata"):
            out._metadata = obj._metadata  # type: ignore[attr-defined]
        return out
    if isinstance(obj, torch.Size):
        return obj
    if isinstance(obj, list):
        return [_decode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_decode(v) for v in obj)
    return obj


# ----------------------------------------------------------------------------- save / load

def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically; returns the path.

    ``payload`` needs ``"model"`` (the model name, a string) and may hold ``"config"`` (a dict, or
    a dataclass such as ``TrainConfig``, stored as its dict) and any other keys. ``"format"`` and
    ``"version"`` are added here and so are reserved. The file is written to a temporary file in
    the same directory, flushed to disk, then moved over ``path`` with ``os.replace``: a reader
    sees the old file or the new one, never a partial one, and a failed save leaves no file behind.
    Parent directories are created.
    """
    path = Path(path)
    if not isinstance(payload, dict):
        raise TypeError(f"checkpoint payload must be a dict, got {type(payload).__name__}")
    for key in ("format", "version"):
        if key in payload:
            raise ValueError(f"checkpoint payload key {key!r} is reserved (save_checkpoint sets it)")
    model = payload.get("model")
    if not isinstance(model, str) or not model:
        raise ValueError(f"checkpoint payload needs 'model', the model name as a string; got {model!r}")
    body = dict(payload)
    config = body.get("config")
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        body["config"] = dataclasses.asdict(config)
    elif config is not None and not isinstance(config, dict):
        raise TypeError(f"checkpoint 'config' must be a dict or a dataclass, got {type(config).__name__}")
    encoded = {"format": FORMAT, "version": VERSION}
    encoded.update(_encode(body, "payload"))  # encoding errors raise before any file is touched

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(encoded, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable; not possible everywhere (e.g. some filesystems, Windows)
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
    return path


def load_checkpoint(path: str | os.PathLike, *, expect_model: str | None = None) -> dict[str, Any]:
    """The checkpoint at ``path``: the saved payload plus its ``"format"`` and ``"version"`` keys.

    Numpy arrays, scalars and generators are decoded back to numpy; tensors are on CPU. Raises
    CheckpointError (naming the file) if it is missing, truncated or corrupt, not a bicnet
    checkpoint, of a newer format version, or, with ``expect_model``, of another model.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r}: no such file")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is never unpickled
        raise CheckpointError(f"checkpoint {str(path)!r}: cannot be read: not a torch archive (truncated, "
                              f"corrupt, or another kind of file)")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # torch's own message suggests weights_only=False, which bicnet never does: name what it refused
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
        what = f" (it found {found.group(1)})" if found else ""
        raise CheckpointError(
            f"checkpoint {str(path)!r}: cannot be loaded with weights_only=True: it is corrupt, or holds Python "
            f"objects other than tensors and plain data{what}, which bicnet does not unpickle"
        ) from err
    except Exception as err:  # a damaged archive, an unreadable file, ...
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"checkpoint {str(path)!r}: cannot be read (truncated, corrupt, or not a torch file): {first}"
        ) from err
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {str(path)!r}: not a bicnet checkpoint (no {FORMAT!r} format marker)")
    version = raw.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= VERSION:
        raise CheckpointError(
            f"checkpoint {str(path)!r}: format version {version!r} is not one this code reads (1 to {VERSION})"
        )
    model = raw.get("model")
    if not isinstance(model, str):
        raise CheckpointError(f"checkpoint {str(path)!r}: no model name")
    if expect_model is not None and model != expect_model:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is of model {model!r}, expected {expect_model!r}"
        )
    try:
        return _decode(raw)
    except Exception as err:
        raise CheckpointError(f"checkpoint {str(path)!r}: malformed contents: {err}") from err
