"""The replay server's parts without sockets: ring and prioritised tables, the rate limiter, snapshots."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bicnet.replay_buffer import Replay, UniformReplay
from proto.transitions import ReplaySpec
from replay import snapshot
from replay.buffers import PrioritizedReplay, RingReplay, SegmentTree
from replay.ratelimit import RateLimiter

SPEC = ReplaySpec(n_agents=3, obs_dim=4, action_dim=2)


def make_batch(start: int, t: int, spec: ReplaySpec = SPEC, seed: int = 0) -> dict[str, np.ndarray]:
    """T random transitions; ``reward[:, 0]`` is the global index ``start + i`` so tests can tell them apart.
    Actions lie in the spec's action space (in [-1, 1] for a spec without one)."""
    rs = np.random.default_rng(seed + start)
    n, d, a = spec.n_agents, spec.obs_dim, spec.action_dim
    low, high = (-1.0, 1.0) if spec.action_low is None else (np.array(spec.action_low), np.array(spec.action_high))
    reward = rs.normal(size=(t, n)).astype(np.float32)
    reward[:, 0] = np.arange(start, start + t)
    return {"obs": rs.normal(size=(t, n, d)).astype(np.float32),
            "action": rs.uniform(low, high, (t, n, a)).astype(np.float32),
            "reward": reward,
            "next_obs": rs.normal(size=(t, n, d)).astype(np.float32),
            "done": rs.random(t) < 0.3,
            "alive": rs.random((t, n)) < 0.8,
            "next_alive": rs.random((t, n)) < 0.7}


@settings(max_examples=60, deadline=None)
@given(capacity=st.integers(1, 9), sizes=st.lists(st.integers(0, 13), min_size=1, max_size=8))
def test_ring_inserts_store_exactly_what_the_uniform_replay_stores(capacity, sizes):
    ring, plain = RingReplay(capacity, SPEC), UniformReplay(capacity, SPEC)
    start = 0
    for t in sizes:
        ring.insert(make_batch(start, t))
        plain.insert(make_batch(start, t))
        start += t
    assert (len(ring), ring.inserted, ring._pos) == (len(plain), plain.inserted, plain._pos)
    for name, values in plain.oldest_first().items():
        np.testing.assert_array_equal(ring.oldest_first()[name], values, err_msg=name)


def test_ids_name_transitions_and_evicted_ids_are_recognised():
    ring = RingReplay(5, SPEC)
    ring.insert(make_batch(0, 7))  # ids 2..6 survive
    assert isinstance(ring, Replay)
    batch, ids, weights = ring.sample_weighted(50, np.random.default_rng(0))
    assert set(ids.tolist()) == {2, 3, 4, 5, 6}
    np.testing.assert_array_equal(batch["reward"][:, 0], ids)  # the id is the transition's global index
    np.testing.assert_array_equal(weights, 1)
    slots, live = ring.slots_of(np.array([0, 1, 2, 6]))
    np.testing.assert_array_equal(live, [False, False, True, True])
    ring.update_priorities(np.array([0, 6]), np.array([1.0, 2.0]))
    assert ring.stale_updates == 1
    with pytest.raises(ValueError, match=r"ids must be in 0\.\.6"):
        ring.update_priorities(np.array([7]), np.array([1.0]))
    with pytest.raises(ValueError, match="same shape"):
        ring.update_priorities(np.array([3, 4]), np.array([1.0]))
    with pytest.raises(ValueError, match="finite and non-negative"):
        ring.update_priorities(np.array([3]), np.array([np.nan]))


def test_segment_trees_hold_sums_and_minima_of_their_leaves():
    rs = np.random.default_rng(1)
    values = rs.random(13)
    total, low = SegmentTree(13, np.add, 0.0), SegmentTree(13, np.minimum, np.inf)
    for tree in (total, low):
        tree.set(np.arange(13), values)
        tree.set(np.array([4, 4, 9]), np.array([0.5, 0.5, 0.25]))
    values[[4, 9]] = 0.5, 0.25
    assert total.root == pytest.approx(values.sum()) and low.root == values.min()
    cumulative = np.cumsum(values)
    mass = rs.random(1000) * values.sum()
    np.testing.assert_array_equal(total.find_prefix(mass), np.searchsorted(cumulative, mass, side="right"))


def test_prioritized_sampling_follows_the_priorities_and_weights_correct_for_them():
    replay = PrioritizedReplay(8, SPEC, alpha=1.0, beta=0.5, eps=1e-9)
    replay.insert(make_batch(0, 4))
    replay.update_priorities(np.arange(4), np.array([1.0, 2.0, 3.0, 4.0]))
    _, ids, weights = replay.sample_weighted(40_000, np.random.default_rng(0))
    freq = np.bincount(ids, minlength=4) / ids.size
    np.testing.assert_allclose(freq, [0.1, 0.2, 0.3, 0.4], atol=0.01)
    # w_i = (N P_i)^-beta / max_j (N P_j)^-beta = (p_min / p_i)^beta
    np.testing.assert_allclose(weights, (1.0 / (ids + 1.0)) ** 0.5, rtol=1e-5)


def test_new_transitions_come_in_at_the_largest_priority_and_zero_priority_is_never_drawn():
    replay = PrioritizedReplay(6, SPEC, alpha=1.0, eps=1e-12)
    replay.insert(make_batch(0, 3))
    replay.update_priorities(np.arange(3), np.array([0.0, 5.0, 0.0]))
    replay.insert(make_batch(3, 1))
    np.testing.assert_allclose(replay.priorities(), [1e-12, 5.0, 1e-12, 5.0])
    _, ids, _ = replay.sample_weighted(10_000, np.random.default_rng(0))
    assert set(ids.tolist()) == {1, 3}


def test_prioritized_state_round_trips_and_a_uniform_snapshot_loads_with_equal_priorities():
    replay = PrioritizedReplay(6, SPEC)
    replay.insert(make_batch(0, 8))
    replay.update_priorities(np.array([3, 5]), np.array([0.1, 9.0]))
    other = PrioritizedReplay(6, SPEC)
    other.load_state_dict(replay.state_dict())
    np.testing.assert_array_equal(other.priorities(), replay.priorities())
    a, b = (r.sample_weighted(64, np.random.default_rng(3)) for r in (replay, other))
    np.testing.assert_array_equal(a[1], b[1])
    uniform = RingReplay(6, SPEC)
    uniform.insert(make_batch(0, 4))
    other.load_state_dict(uniform.state_dict())
    np.testing.assert_array_equal(other.priorities(), np.ones(4))
    with pytest.raises(ValueError, match="eps must be a finite number > 0"):
        PrioritizedReplay(4, SPEC, eps=0.0)


def test_rate_limiter_keeps_samples_per_insert_within_the_band():
    limiter = RateLimiter(samples_per_insert=2.0, min_size_to_sample=10, tolerance=4.0)
    assert limiter.can_insert() and not limiter.can_sample(size=9)
    limiter.inserted = 10
    assert limiter.can_sample(size=10)  # diff 0: inside the band
    limiter.inserted = 13  # owes 6 samples: 2 above the band
    assert not limiter.can_insert() and limiter.can_sample(size=13)
    limiter.sampled = 12  # 6 - 12 = -6: below the band
    assert limiter.can_insert() and not limiter.can_sample(size=13)
    unlimited = RateLimiter(min_size_to_sample=3)
    unlimited.inserted, unlimited.sampled = 3, 10**9
    assert unlimited.can_insert() and unlimited.can_sample(3) and not unlimited.can_sample(2)
    with pytest.raises(ValueError, match="samples_per_insert must be a positive number"):
        RateLimiter(samples_per_insert=0.0)


def test_snapshots_round_trip_and_bad_files_are_refused_naming_the_file(tmp_path):
    state = {"table": {"storage": {"obs": np.arange(6, dtype=np.float32).reshape(2, 3)}, "size": 2},
             "max_priority": 2.5}
    path = tmp_path / "snap.npz"
    snapshot.save(path, state)
    back = snapshot.load(path)
    np.testing.assert_array_equal(back["table"]["storage"]["obs"], state["table"]["storage"]["obs"])
    assert back["table"]["size"] == 2 and back["max_priority"] == 2.5
    assert [p.name for p in tmp_path.iterdir()] == ["snap.npz"]  # no temporary file left behind
    (tmp_path / "garbage.npz").write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match=r"garbage\.npz is corrupt or not a snapshot"):
        snapshot.load(tmp_path / "garbage.npz")
    truncated = tmp_path / "cut.npz"
    truncated.write_bytes(path.read_bytes()[:-50])
    with pytest.raises(ValueError, match=r"cut\.npz is corrupt"):
        snapshot.load(truncated)
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    with pytest.raises(ValueError, match="no format entry"):
        snapshot.load(tmp_path / "other.npz")
    np.save(tmp_path / "single.npy", np.zeros(2))
    with pytest.raises(ValueError, match="not an .npz archive"):
        snapshot.load(tmp_path / "single.npy")
