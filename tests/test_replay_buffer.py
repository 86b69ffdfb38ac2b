"""UniformReplay: FIFO eviction, all-or-nothing shape checks, sampling, state round trip."""

from __future__ import annotations

import numpy as np
import pytest

from bicnet.replay_buffer import Replay, UniformReplay
from proto.transitions import FIELDS, ReplaySpec

SPEC = ReplaySpec(n_agents=3, obs_dim=4, action_dim=2)


def batch(start: int, t: int, spec: ReplaySpec = SPEC) -> dict[str, np.ndarray]:
    """T transitions whose every value encodes its global index ``start + i`` (reward = index)."""
    n, d, a = spec.n_agents, spec.obs_dim, spec.action_dim
    idx = np.arange(start, start + t)
    return {
        "obs": np.broadcast_to(idx[:, None, None], (t, n, d)).astype(np.float32),
        "action": np.broadcast_to(-idx[:, None, None], (t, n, a)).astype(np.float32),
        "reward": np.broadcast_to(idx[:, None], (t, n)).astype(np.float32),
        "next_obs": np.broadcast_to(idx[:, None, None] + 0.5, (t, n, d)).astype(np.float32),
        "done": idx % 2 == 0,
        "alive": np.broadcast_to((idx % 3 != 0)[:, None], (t, n)).copy(),
        "next_alive": np.broadcast_to((idx % 5 != 0)[:, None], (t, n)).copy(),
    }


def stored_ids(replay: UniformReplay) -> list[int]:
    return [int(r) for r in replay.oldest_first()["reward"][:, 0]]


def test_evenly_spaced_transitions_span_the_stored_ones_oldest_first():
    replay = UniformReplay(8, SPEC)
    replay.insert(batch(0, 11))  # wrapped: 3-10 stored
    assert [int(r) for r in replay.evenly_spaced(3)["reward"][:, 0]] == [3, 6, 10]
    assert [int(r) for r in replay.evenly_spaced(100)["reward"][:, 0]] == list(range(3, 11))  # all, once each
    assert set(replay.evenly_spaced(2)) == set(FIELDS)


def test_protocol():
    assert isinstance(UniformReplay(4, SPEC), Replay)


def test_fifo_eviction_order():
    replay = UniformReplay(5, SPEC)
    replay.insert(batch(0, 3))
    assert len(replay) == 3 and stored_ids(replay) == [0, 1, 2]
    replay.insert(batch(3, 4))  # wraps: 0 and 1 evicted first
    assert len(replay) == 5 and replay.full
    assert stored_ids(replay) == [2, 3, 4, 5, 6]
    replay.insert(batch(7, 1))
    assert stored_ids(replay) == [3, 4, 5, 6, 7]
    replay.insert(batch(8, 12))  # more than the capacity at once: only the newest survive
    assert stored_ids(replay) == [15, 16, 17, 18, 19]
    assert replay.inserted == 20
    rows = replay.oldest_first()  # every field stayed aligned with its transition
    ids = np.arange(15, 20)
    np.testing.assert_array_equal(rows["obs"][:, 0, 0], ids)
    np.testing.assert_array_equal(rows["next_obs"][:, 2, 3], ids + 0.5)
    np.testing.assert_array_equal(rows["action"][:, 1, 1], -ids)
    np.testing.assert_array_equal(rows["done"], ids % 2 == 0)
    np.testing.assert_array_equal(rows["alive"][:, 0], ids % 3 != 0)
    np.testing.assert_array_equal(rows["next_alive"][:, 0], ids % 5 != 0)


def test_empty_insert_is_a_no_op():
    replay = UniformReplay(5, SPEC)
    replay.insert(batch(0, 0))
    assert len(replay) == 0 and replay.inserted == 0


@pytest.mark.parametrize(
    "field, value, pattern",
    [
        ("obs", np.zeros((2, 3, 5), np.float32), r"'obs' must have shape \(T, 3, 4\)"),
        ("obs", np.zeros((2, 3, 4), np.float64), r"'obs' must have dtype float32"),
        ("action", np.zeros((2, 3), np.float32), r"'action' must have shape \(T, 3, 2\)"),
        ("reward", np.zeros((2, 3, 1), np.float32), r"'reward' must have shape \(T, 3\)"),
        ("done", np.zeros((2, 1), bool), r"'done' must have shape \(T,\)"),
        ("done", np.zeros(2, np.int64), r"'done' must have dtype bool"),
        ("alive", np.zeros((2, 3), np.float32), r"'alive' must have dtype bool"),
        ("next_alive", np.ones((3, 3), bool), r"'next_alive' has 3 transitions, the others 2"),
        ("next_obs", [[0.0]], r"'next_obs' must be a numpy array"),
    ],
)
def test_bad_field_rejected_and_nothing_stored(field, value, pattern):
    replay = UniformReplay(4, SPEC)
    replay.insert(batch(0, 3))
    before = replay.state_dict()
    bad = batch(100, 2)
    bad[field] = value
    with pytest.raises(ValueError, match=pattern):
        replay.insert(bad)
    after = replay.state_dict()
    assert (after["pos"], after["size"], after["inserted"]) == (before["pos"], before["size"], before["inserted"])
    for name in FIELDS:
        np.testing.assert_array_equal(after["storage"][name], before["storage"][name])
    assert stored_ids(replay) == [0, 1, 2]


def test_missing_and_extra_fields_rejected():
    replay = UniformReplay(4, SPEC)
    b = batch(0, 2)
    del b["next_alive"]
    with pytest.raises(ValueError, match="missing field.*next_alive"):
        replay.insert(b)
    b = batch(0, 2)
    b["truncated"] = np.zeros(2, bool)
    with pytest.raises(ValueError, match="unknown field.*truncated"):
        replay.insert(b)
    assert len(replay) == 0


def test_sample_shapes_dtypes_and_uniformity():
    replay = UniformReplay(10, SPEC)
    with pytest.raises(ValueError, match="empty"):
        replay.sample(2, np.random.default_rng(0))
    replay.insert(batch(0, 7))
    out, indices = replay.sample(32, np.random.default_rng(0))
    assert set(out) == set(FIELDS)
    assert out["obs"].shape == (32, 3, 4) and out["obs"].dtype == np.float32
    assert out["next_obs"].shape == (32, 3, 4)
    assert out["action"].shape == (32, 3, 2) and out["action"].dtype == np.float32
    assert out["reward"].shape == (32, 3) and out["reward"].dtype == np.float32
    assert out["done"].shape == (32,) and out["done"].dtype == np.bool_
    assert out["alive"].shape == out["next_alive"].shape == (32, 3) and out["alive"].dtype == np.bool_
    assert indices.shape == (32,) and indices.min() >= 0 and indices.max() < 7
    np.testing.assert_array_equal(out["reward"][:, 0], indices)  # indices point at the returned rows
    out["obs"][:] = -1  # a copy: the buffer is unchanged
    assert stored_ids(replay) == list(range(7))
    # same generator state, same sample
    again, idx2 = replay.sample(32, np.random.default_rng(0))
    np.testing.assert_array_equal(indices, idx2)
    # uniform over the filled slots only
    _, many = replay.sample(70_000, np.random.default_rng(1))
    counts = np.bincount(many, minlength=10)
    assert counts[7:].sum() == 0
    assert np.all(np.abs(counts[:7] / 70_000 - 1 / 7) < 0.01)


def test_update_priorities_is_a_checked_no_op():
    replay = UniformReplay(4, SPEC)
    replay.insert(batch(0, 4))
    _, idx = replay.sample(3, np.random.default_rng(0))
    replay.update_priorities(idx, np.ones(3))
    with pytest.raises(ValueError, match="same shape"):
        replay.update_priorities(idx, np.ones(2))
    assert stored_ids(replay) == [0, 1, 2, 3]


@pytest.mark.parametrize("n_inserted", [0, 3, 9])
def test_state_round_trip(n_inserted):
    replay = UniformReplay(5, SPEC)
    if n_inserted:
        replay.insert(batch(0, n_inserted))
    state = replay.state_dict()
    restored = UniformReplay(5, SPEC)
    restored.load_state_dict(state)
    assert len(restored) == len(replay) and restored.inserted == replay.inserted
    assert stored_ids(restored) == stored_ids(replay)
    # both continue identically: the same next inserts evict the same rows, the same samples
    replay.insert(batch(50, 2))
    restored.insert(batch(50, 2))
    assert stored_ids(restored) == stored_ids(replay)
    a, ia = replay.sample(16, np.random.default_rng(3))
    b, ib = restored.sample(16, np.random.default_rng(3))
    np.testing.assert_array_equal(ia, ib)
    for name in FIELDS:
        np.testing.assert_array_equal(a[name], b[name])


def test_state_for_another_spec_or_capacity_is_rejected():
    replay = UniformReplay(5, SPEC)
    replay.insert(batch(0, 2))
    with pytest.raises(ValueError, match="capacity"):
        UniformReplay(6, SPEC).load_state_dict(replay.state_dict())
    with pytest.raises(ValueError, match="capacity"):
        UniformReplay(5, ReplaySpec(3, 5, 2)).load_state_dict(replay.state_dict())


def test_bad_construction():
    with pytest.raises(ValueError, match="capacity"):
        UniformReplay(0, SPEC)
    with pytest.raises(ValueError, match="obs_dim"):
        ReplaySpec(3, 0, 2)


BOUNDED = ReplaySpec(3, 4, 2, action_low=(-1.0, 0.0), action_high=(1.0, 1.0))


def _in_bounds(t: int) -> dict[str, np.ndarray]:
    b = batch(0, t, BOUNDED)
    b["action"] = np.broadcast_to(np.array([0.5, 0.25], np.float32), (t, 3, 2)).copy()
    return b


@pytest.mark.parametrize("table", ["uniform", "ring"])
@pytest.mark.parametrize("field", ["obs", "action", "reward", "next_obs"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_a_non_finite_value_is_refused_naming_the_field_and_nothing_stored(table, field, value):
    """Issue 20: one NaN reward in a minibatch poisons every weight; nothing non-finite gets in."""
    from replay.buffers import RingReplay

    replay = (UniformReplay if table == "uniform" else RingReplay)(8, BOUNDED)
    replay.insert(_in_bounds(2))
    bad = _in_bounds(3)
    bad[field].reshape(3, -1)[2, -1] = value
    with pytest.raises(ValueError, match=rf"'{field}' holds non-finite values \(NaN or inf\) in 1 of 3 transitions, "
                                         r"the first at index 2") as refused:
        replay.insert(bad)
    assert refused.value.kind == "nonfinite" and len(replay) == 2 and replay.inserted == 2


@pytest.mark.parametrize("table", ["uniform", "ring"])
def test_an_action_outside_the_action_space_is_refused(table):
    from replay.buffers import RingReplay

    replay = (UniformReplay if table == "uniform" else RingReplay)(8, BOUNDED)
    edges = _in_bounds(2)
    edges["action"][0] = [-1.0, 0.0]  # the bounds themselves are in range
    edges["action"][1] = [1.0, 1.0]
    replay.insert(edges)
    bad = _in_bounds(2)
    bad["action"][1, 2, 1] = 1.0000001
    with pytest.raises(ValueError, match=r"'action' lies outside the action space in 1 of 2 transitions: transition 1, "
                                         r"agent 2, entry 1 is 1\.00000\d*, the range is \[0\.0, 1\.0\]") as refused:
        replay.insert(bad)
    assert refused.value.kind == "range" and len(replay) == 2
    unbounded = UniformReplay(8, SPEC)  # a spec without bounds checks finiteness only
    unbounded.insert({**bad, "action": np.full((2, 3, 2), 7.0, np.float32)})
    assert len(unbounded) == 2


def test_a_spec_compares_by_shape_and_checks_its_bounds():
    assert BOUNDED == SPEC  # a saved state of one shape loads whatever bounds the scenario gives now
    with pytest.raises(ValueError, match="both action_low and action_high"):
        ReplaySpec(3, 4, 2, action_low=(0.0, 0.0))
    with pytest.raises(ValueError, match="must be 2 floats each with low <= high"):
        ReplaySpec(3, 4, 2, action_low=(0.0, 2.0), action_high=(1.0, 1.0))
