"""Checkpoints: exact round trip (torch module + Adam, numpy arrays and RNGs), clear errors, atomic writes."""

from __future__ import annotations

import collections
import pickle

import numpy as np
import pytest
import torch

from bicnet import checkpoint as ckpt
from bicnet.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from bicnet.config import TrainConfig, to_dict
from bicnet.noise import OUNoise
from bicnet.replay_buffer import UniformReplay
from proto.transitions import ReplaySpec


def trained_module_and_adam(seed: int = 0):
    torch.manual_seed(seed)
    module = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.BatchNorm1d(8), torch.nn.GRUCell(8, 3))
    opt = torch.optim.Adam(module.parameters(), lr=0.002)
    for _ in range(3):
        opt.zero_grad()
        module(torch.randn(5, 4)).pow(2).sum().backward()
        opt.step()
    return module, opt


def assert_same(a, b):
    """Deep equality that also demands identical types, dtypes and shapes."""
    assert type(a) is type(b), (type(a), type(b))
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert torch.equal(a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b)
    else:
        assert a == b


def test_round_trip_module_adam_numpy_and_rng(tmp_path):
    module, opt = trained_module_and_adam()
    rng = np.random.default_rng(123)
    rng.standard_normal(10)
    arrays = {
        "f32": np.arange(12, dtype=np.float32).reshape(3, 4),
        "f64_T": np.arange(6.0).reshape(2, 3).T,  # non-contiguous
        "f16": np.array([1.5, -2.25], np.float16),
        "i64": np.array([[-(2**62), 2**62]], np.int64),
        "u32": np.array([0, 2**32 - 1], np.uint32),  # no torch counterpart here: stored as bytes
        "u64": np.array([2**64 - 1], np.uint64),
        "big_endian": np.array([1.0, 2.0], ">f8"),
        "bool": np.array([[True, False]]),
        "empty": np.zeros((0, 3), np.float32),
        "scalar0d": np.array(3, np.int16),
        "c128": np.array([1 + 2j]),
        "str": np.array(["ab", "c"]),
    }
    cfg = TrainConfig(hidden=16)
    payload = {
        "model": "bicnet",
        "config": to_dict(cfg),
        "actor": module.state_dict(),
        "actor_opt": opt.state_dict(),
        "arrays": arrays,
        "np_scalar": np.float32(0.25),
        "rng_state": rng.bit_generator.state,
        "rng": rng,
        "mt_state": np.random.MT19937(5).state,
        "legacy": np.random.RandomState(9),
        "torch_rng": torch.get_rng_state(),
        "counters": {"step": 12345, "episodes": 17, "best": float("nan"), "tuple": (1, 2.5, "x", None)},
        "set": {1, 2},
    }
    path = save_checkpoint(tmp_path / "ckpt.pt", payload)
    # the file itself loads with weights_only=True (what load_checkpoint relies on)
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["format"] == "bicnet-checkpoint" and raw["version"] == ckpt.VERSION and raw["model"] == "bicnet"

    back = load_checkpoint(path, expect_model="bicnet")
    assert back["format"] == "bicnet-checkpoint" and back["version"] == ckpt.VERSION
    assert back["config"] == to_dict(cfg)
    for name, arr in arrays.items():
        assert_same(back["arrays"][name], arr)
        assert back["arrays"][name].dtype == arr.dtype and back["arrays"][name].shape == arr.shape
    assert isinstance(back["np_scalar"], np.float32) and back["np_scalar"] == np.float32(0.25)
    assert_same(back["actor"], module.state_dict())
    assert isinstance(back["actor"], collections.OrderedDict)
    assert back["actor"]._metadata == module.state_dict()._metadata
    assert_same(back["actor_opt"], opt.state_dict())
    assert back["rng_state"] == rng.bit_generator.state
    assert_same(back["mt_state"], np.random.MT19937(5).state)
    np.testing.assert_array_equal(back["rng"].standard_normal(5), rng.standard_normal(5))
    np.testing.assert_array_equal(back["legacy"].rand(3), np.random.RandomState(9).rand(3))
    assert torch.equal(back["torch_rng"], torch.get_rng_state())
    assert_same(back["counters"], payload["counters"])
    assert back["set"] == {1, 2}

    # the restored states drive a fresh module and optimizer to the same next step
    module2, opt2 = trained_module_and_adam(seed=1)
    module2.load_state_dict(back["actor"])
    opt2.load_state_dict(back["actor_opt"])
    x = torch.randn(5, 4)
    for m, o in ((module, opt), (module2, opt2)):
        o.zero_grad()
        m(x).pow(2).sum().backward()
        o.step()
    for p, q in zip(module.parameters(), module2.parameters(), strict=True):
        assert torch.equal(p, q)


def test_round_trip_noise_and_replay_states(tmp_path):
    noise = OUNoise((2, 3, 2), 0.15, 0.2, seed=3)
    noise.sample()
    replay = UniformReplay(4, ReplaySpec(3, 2, 2))
    rows = {
        "obs": np.random.default_rng(0).standard_normal((3, 3, 2)).astype(np.float32),
        "action": np.ones((3, 3, 2), np.float32), "reward": np.ones((3, 3), np.float32),
        "next_obs": np.zeros((3, 3, 2), np.float32), "done": np.array([True, False, True]),
        "alive": np.ones((3, 3), bool), "next_alive": np.zeros((3, 3), bool),
    }
    replay.insert(rows)
    path = save_checkpoint(tmp_path / "c.pt", {"model": "bicnet", "noise": noise.state_dict(),
                                               "replay": replay.state_dict()})
    back = load_checkpoint(path)
    noise2 = OUNoise((2, 3, 2), 0.15, 0.2, seed=0)
    noise2.load_state_dict(back["noise"])
    np.testing.assert_array_equal(noise.sample(), noise2.sample())
    replay2 = UniformReplay(4, ReplaySpec(3, 2, 2))
    replay2.load_state_dict(back["replay"])
    for name, value in replay.oldest_first().items():
        np.testing.assert_array_equal(replay2.oldest_first()[name], value)


def _replay_like(rows: int) -> np.ndarray:
    """Observations shaped like a replay's: a few varying features, most of them constant zeros."""
    obs = np.zeros((rows, 5, 200), np.float32)
    obs[..., :20] = np.random.default_rng(1).standard_normal((rows, 5, 20))
    return obs


def test_large_arrays_are_stored_compressed_and_come_back_exactly(tmp_path):
    obs = _replay_like(2000)  # 8 MB
    ids = np.arange(300_000, dtype=np.uint64)  # a dtype torch lacks, also over the threshold
    small = np.arange(10, dtype=np.float32)
    path = save_checkpoint(tmp_path / "c.pt", {"model": "bicnet", "obs": obs, "ids": ids, "small": small})
    assert path.stat().st_size < (obs.nbytes + ids.nbytes) / 4  # stored raw it would be larger than both
    back = load_checkpoint(path)
    for name, value in (("obs", obs), ("ids", ids), ("small", small)):
        assert back[name].dtype == value.dtype and back[name].shape == value.shape
        np.testing.assert_array_equal(back[name], value)
    back["obs"][0, 0, 0] = 7.0  # a writable copy of its own
    assert torch.load(path, weights_only=True)["obs"]["kind"] == "zstd"
    assert torch.load(path, weights_only=True)["small"]["kind"] == "tensor"


def _with_array_entry(tmp_path, name: str, entry: dict):
    path = tmp_path / name
    torch.save({"format": "bicnet-checkpoint", "version": 1, "model": "bicnet", "obs": entry}, path)
    return path


def test_corrupt_or_mislabelled_compressed_arrays_are_refused(tmp_path):
    obs = _replay_like(1000)
    good = torch.load(save_checkpoint(tmp_path / "c.pt", {"model": "bicnet", "obs": obs}), weights_only=True)["obs"]
    flipped = good["data"].clone()
    flipped[len(flipped) // 2] ^= 0xFF
    cases = {
        "flipped.pt": ({**good, "data": flipped}, "obs|corrupt|checksum"),
        "cut.pt": ({**good, "data": good["data"][: len(good["data"]) // 2]}, "corrupt|different size"),
        "shape.pt": ({**good, "shape": [1000, 5, 199]}, r"holds 4000000 bytes, expected 3980000"),
        "kind.pt": ({**good, "kind": "lz9"}, "unknown array encoding 'lz9'"),
    }
    for name, (entry, message) in cases.items():
        with pytest.raises(CheckpointError, match=rf"{name}.*malformed contents.*({message})"):
            load_checkpoint(_with_array_entry(tmp_path, name, entry))


def test_large_arrays_saved_uncompressed_by_older_versions_still_load(tmp_path):
    obs = _replay_like(1000)
    old = {"__bicnet__": "ndarray", "dtype": obs.dtype.str, "shape": list(obs.shape), "kind": "tensor",
           "data": torch.from_numpy(obs.copy())}
    np.testing.assert_array_equal(load_checkpoint(_with_array_entry(tmp_path, "old.pt", old))["obs"], obs)


def test_config_dataclass_is_stored_as_dict(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"model": "fc", "config": TrainConfig(model="fc")})
    assert load_checkpoint(path)["config"]["model"] == "fc"


def test_truncated_file_raises(tmp_path):
    module, opt = trained_module_and_adam()
    path = save_checkpoint(tmp_path / "c.pt", {"model": "bicnet", "actor": module.state_dict()})
    data = path.read_bytes()
    for cut in (len(data) // 2, 10, 0):
        bad = tmp_path / f"cut{cut}.pt"
        bad.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match=rf"cut{cut}\.pt.*(cannot be read|cannot be loaded)"):
            load_checkpoint(bad)


def test_garbage_and_missing_file_raise(tmp_path):
    bad = tmp_path / "notes.txt"
    bad.write_text("hello, not a checkpoint\n" * 20)
    with pytest.raises(CheckpointError, match="notes.txt.*not a torch archive"):
        load_checkpoint(bad)
    noise = tmp_path / "noise.pt"
    noise.write_bytes(np.random.default_rng(0).bytes(1000))
    with pytest.raises(CheckpointError, match="noise.pt.*not a torch archive"):
        load_checkpoint(noise)
    with pytest.raises(CheckpointError, match="no such file"):
        load_checkpoint(tmp_path / "nope.pt")


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_non_checkpoint_torch_files_raise(tmp_path):
    plain = tmp_path / "weights.pt"
    torch.save({"weight": torch.ones(2)}, plain)  # loads, but has no format marker
    with pytest.raises(CheckpointError, match="weights.pt.*not a bicnet checkpoint"):
        load_checkpoint(plain)
    pickled = tmp_path / "object.pt"
    torch.save({"format": "bicnet-checkpoint", "version": 1, "model": "bicnet", "obj": torch.nn.Linear(2, 2)},
               pickled)  # a whole module object: refused by weights_only
    refused = r"object.pt.*weights_only.*found torch\.nn\.modules\.linear\.Linear"
    with pytest.raises(CheckpointError, match=refused) as err:
        load_checkpoint(pickled)
    assert "weights_only` set to `False" not in str(err.value)  # torch's advice to unpickle is not passed on
    with pickled.open("wb") as f:
        pickle.dump([1, 2, 3], f)  # a plain pickle, not a torch file
    with pytest.raises(CheckpointError, match="object.pt"):
        load_checkpoint(pickled)
    future = tmp_path / "future.pt"
    torch.save({"format": "bicnet-checkpoint", "version": 99, "model": "bicnet"}, future)
    with pytest.raises(CheckpointError, match="future.pt.*version 99"):
        load_checkpoint(future)


def test_other_model_raises(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"model": "commnet", "config": {}})
    assert load_checkpoint(path, expect_model="commnet")["model"] == "commnet"
    with pytest.raises(CheckpointError, match=r"c\.pt.*model 'commnet', expected 'bicnet'"):
        load_checkpoint(path, expect_model="bicnet")


def test_bad_payloads_are_rejected_before_writing(tmp_path):
    path = tmp_path / "c.pt"
    with pytest.raises(ValueError, match="model"):
        save_checkpoint(path, {"config": {}})
    with pytest.raises(ValueError, match="reserved"):
        save_checkpoint(path, {"model": "bicnet", "version": 3})
    with pytest.raises(TypeError, match=r"payload\.state\.obj.*object"):
        save_checkpoint(path, {"model": "bicnet", "state": {"obj": object()}})
    with pytest.raises(TypeError, match="dtype object"):
        save_checkpoint(path, {"model": "bicnet", "a": np.array([None])})
    assert list(tmp_path.iterdir()) == []


def test_failed_save_leaves_no_partial_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "c.pt", {"model": "bicnet", "step": 1})
    old = path.read_bytes()
    real_save = torch.save

    def failing_save(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04 partial bytes")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"model": "bicnet", "step": 2})
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(tmp_path / "new.pt", {"model": "bicnet", "step": 2})
    monkeypatch.setattr(ckpt.torch, "save", real_save)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]  # no temp file, no new.pt
    assert path.read_bytes() == old
    assert load_checkpoint(path)["step"] == 1
    save_checkpoint(path, {"model": "bicnet", "step": 3})  # overwriting works
    assert load_checkpoint(path)["step"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]
