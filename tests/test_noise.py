"""OUNoise: OU statistics, reset masks, seeding and bit-for-bit resumption; schedule and clipping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bicnet.noise import OUNoise, apply, linear_schedule


def test_update_rule_is_the_ou_step():
    noise = OUNoise((2, 3, 2), theta=0.3, sigma=0.5, dt=0.1, mu=1.0, seed=4)
    x0 = noise.x.copy()
    np.testing.assert_array_equal(x0, 1.0)  # starts at mu
    eps = np.random.default_rng(4).standard_normal((2, 3, 2))
    out = noise.sample()
    expected = x0 + 0.3 * (1.0 - x0) * 0.1 + 0.5 * math.sqrt(0.1) * eps
    np.testing.assert_allclose(out, expected.astype(np.float32))
    assert out.dtype == np.float32 and out.shape == (2, 3, 2)
    out[:] = 99  # a copy
    assert not np.any(noise.x == 99)


def test_mean_reverts_to_mu_and_stationary_std():
    theta, sigma, mu = 0.15, 0.2, 0.3
    noise = OUNoise((64, 5, 2), theta=theta, sigma=sigma, mu=mu, seed=0)
    noise.x[...] = 5.0  # far from mu
    noise.sigma = 0.0  # noise-free: pure exponential decay toward mu
    for _ in range(10):
        noise.sample()
    np.testing.assert_allclose(noise.x, mu + (5.0 - mu) * (1 - theta) ** 10)
    noise.sigma = sigma
    for _ in range(200):  # burn-in to stationarity
        noise.sample()
    samples = np.stack([noise.sample() for _ in range(2000)])  # (2000, 64, 5, 2)
    assert abs(samples.mean() - mu) < 0.01
    std = samples.std()
    exact = sigma / math.sqrt(theta * (2 - theta))  # the dt=1 AR(1) stationary std
    assert abs(std - exact) / exact < 0.03
    assert abs(std - sigma / math.sqrt(2 * theta)) / (sigma / math.sqrt(2 * theta)) < 0.08  # continuous approx
    # autocorrelation at lag 1 is 1 - theta
    a, b = samples[:-1].ravel() - mu, samples[1:].ravel() - mu
    assert abs((a * b).mean() / (a * a).mean() - (1 - theta)) < 0.01


def test_reset_mask():
    noise = OUNoise((4, 3, 2), theta=0.15, sigma=0.2, mu=np.array([0.5, -0.5]), seed=1)
    for _ in range(5):
        noise.sample()
    before = noise.x.copy()
    mask = np.array([True, False, True, False])
    noise.reset(mask)
    np.testing.assert_array_equal(noise.x[mask], np.broadcast_to([0.5, -0.5], (2, 3, 2)))
    np.testing.assert_array_equal(noise.x[~mask], before[~mask])
    # per-agent mask
    noise.sample()
    before = noise.x.copy()
    agent_mask = np.zeros((4, 3), bool)
    agent_mask[1, 2] = True
    noise.reset(agent_mask)
    np.testing.assert_array_equal(noise.x[1, 2], [0.5, -0.5])
    keep = ~agent_mask
    np.testing.assert_array_equal(noise.x[keep], before[keep])
    noise.reset()
    np.testing.assert_array_equal(noise.x, np.broadcast_to([0.5, -0.5], (4, 3, 2)))
    with pytest.raises(ValueError, match="does not match"):
        noise.reset(np.ones(3, bool))
    with pytest.raises(ValueError, match="boolean"):
        noise.reset(np.ones(4, np.int64))


def test_same_seed_same_noise_other_seed_other_noise():
    a = OUNoise((3, 2, 2), 0.15, 0.2, seed=7)
    b = OUNoise((3, 2, 2), 0.15, 0.2, seed=7)
    c = OUNoise((3, 2, 2), 0.15, 0.2, seed=8)
    sa = [a.sample() for _ in range(5)]
    sb = [b.sample() for _ in range(5)]
    sc = [c.sample() for _ in range(5)]
    for x, y in zip(sa, sb, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(sa[-1], sc[-1])


def test_state_round_trip_continues_bit_for_bit():
    a = OUNoise((3, 2, 2), 0.15, 0.2, seed=11)
    for _ in range(7):
        a.sample()
    a.reset(np.array([False, True, False]))
    a.sigma = 0.13
    state = a.state_dict()
    b = OUNoise((3, 2, 2), 0.5, 0.9, seed=999)  # other params and seed: all overwritten
    b.load_state_dict(state)
    assert (b.theta, b.sigma, b.dt) == (0.15, 0.13, 1.0)
    for _ in range(10):
        np.testing.assert_array_equal(a.sample(), b.sample())
    np.testing.assert_array_equal(a.x, b.x)
    # the saved state is a snapshot: sampling afterwards did not change it
    c = OUNoise((3, 2, 2), 0.15, 0.2, seed=0)
    c.load_state_dict(state)
    d = OUNoise((3, 2, 2), 0.15, 0.2, seed=0)
    d.load_state_dict(state)
    np.testing.assert_array_equal(c.sample(), d.sample())
    with pytest.raises(ValueError, match="shape"):
        OUNoise((2, 2, 2), 0.15, 0.2).load_state_dict(state)


def test_sigma_validation():
    noise = OUNoise((1, 1, 1), 0.15, 0.2, seed=0)
    with pytest.raises(ValueError, match="sigma"):
        noise.sigma = -0.1
    with pytest.raises(ValueError, match="dt"):
        OUNoise((1,), 0.15, 0.2, dt=0.0)


def test_linear_schedule():
    assert linear_schedule(0.2, 0.05, 100, 0) == 0.2
    assert linear_schedule(0.2, 0.05, 100, -5) == 0.2
    assert linear_schedule(0.2, 0.05, 100, 50) == pytest.approx(0.125)
    assert linear_schedule(0.2, 0.05, 100, 100) == pytest.approx(0.05)
    assert linear_schedule(0.2, 0.05, 100, 10_000) == pytest.approx(0.05)
    assert linear_schedule(0.2, 0.05, 0, 0) == 0.05


def test_apply_clips_into_range_keeping_dtype():
    actions = np.array([[0.9, -0.9, 0.0]], np.float32)
    noise = np.array([[0.5, -0.5, 0.25]])
    out = apply(actions, noise, -1.0, 1.0)
    np.testing.assert_allclose(out, [[1.0, -1.0, 0.25]])
    assert out.dtype == np.float32
    np.testing.assert_array_equal(actions, np.array([[0.9, -0.9, 0.0]], np.float32))  # input untouched
    out = apply(actions, noise, np.array([-1.0, -0.5, 0.0]), np.array([1.0, 0.5, 0.1]))
    np.testing.assert_allclose(out, [[1.0, -0.5, 0.1]])
