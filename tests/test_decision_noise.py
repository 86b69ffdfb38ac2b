"""State-dependent decision noise (``bicnet.decision_noise``): the yes/no decisions pushed in logit space
by a random linear function of the observation, the same push for the same state within a draw, new
draws at episode starts and every ``every`` steps, the share it changes held at its target."""

from __future__ import annotations

import numpy as np
import pytest

from bicnet import config as cfgmod
from bicnet.decision_noise import StateDecisionNoise, decision_noise
from combat.env import CombatEnv

DECISIONS = np.array([True, False, False, True])


def _noise(**kw) -> StateDecisionNoise:
    return StateDecisionNoise(3, 6, DECISIONS, **{"share": 0.2, "every": 4, "seed": 1, **kw})


def _inputs(rng, p: float = 0.7):
    obs = rng.random((3, 2, 6))
    greedy = np.full((3, 2, 4), p, np.float32)
    return greedy, obs, np.ones((3, 2), bool)


def test_off_by_default_and_refuses_bad_settings():
    env = CombatEnv("3m_vs_1sz", 2)
    assert decision_noise(cfgmod.TrainConfig(), env, 0) is None
    assert decision_noise(cfgmod.from_dict({"decision_noise": 0.1}), env, 0).weights.shape == (2, 1, env.obs_dim)
    with pytest.raises(ValueError, match="decision_noise must be in"):
        cfgmod.from_dict({"decision_noise": 0.6})
    with pytest.raises(ValueError, match="decision_noise_every must be a positive integer"):
        cfgmod.from_dict({"decision_noise_every": 0})


def test_only_the_decisions_move_and_a_state_gets_the_same_push_within_a_draw():
    noise = _noise(every=100)
    noise.scale = 2.0
    greedy, obs, alive = _inputs(np.random.default_rng(0))
    first = noise.apply(greedy, obs, alive)
    np.testing.assert_array_equal(first[..., ~DECISIONS], greedy[..., ~DECISIONS])
    assert not np.allclose(first[..., DECISIONS], greedy[..., DECISIONS])
    assert ((first >= 0) & (first <= 1)).all()
    noise.scale = 2.0  # undo the step's adaptation: the same draw, the same scale
    np.testing.assert_array_equal(noise.apply(greedy, obs, alive), first)
    other = obs.copy()
    other[:, 0, 2] += 1.0  # another state (one feature, e.g. a cooldown, moved)
    noise.scale = 2.0
    assert not np.array_equal(noise.apply(greedy, other, alive)[:, 0], first[:, 0])


def test_new_draws_at_an_episode_start_and_every_k_steps():
    noise = _noise(every=4)
    greedy, obs, alive = _inputs(np.random.default_rng(0))
    noise.apply(greedy, obs, alive)
    before = noise.weights.copy()
    noise.reset(np.array([False, True, False]))  # combat 1's episode ended
    assert np.array_equal(noise.weights[[0, 2]], before[[0, 2]]) and not np.array_equal(noise.weights[1], before[1])
    for _ in range(3):
        noise.apply(greedy, obs, alive)
    kept = noise.weights.copy()
    noise.apply(greedy, obs, alive)  # the fifth step: past every=4, all combats draw anew
    assert not np.any(np.isclose(noise.weights, kept))


def test_the_share_it_changes_settles_at_its_target_from_far_below_and_far_above():
    rng = np.random.default_rng(2)
    for scale in (1e-3, 50.0):
        noise = _noise(share=0.2, every=10)
        noise.scale = scale
        shares = []
        for _ in range(600):
            greedy, obs, alive = _inputs(rng, p=float(rng.uniform(0.6, 0.95)))
            pushed = noise.apply(greedy, obs, alive)
            shares.append(float(((pushed[..., DECISIONS] > 0.5) != (greedy[..., DECISIONS] > 0.5)).mean()))
        assert 0.12 < np.mean(shares[-200:]) < 0.28, (scale, np.mean(shares[-200:]))
        assert abs(noise.changed - np.mean(shares[-200:])) < 0.1


def test_state_round_trip_continues_the_same_draws():
    rng = np.random.default_rng(3)
    first = _noise()
    steps = [_inputs(rng) for _ in range(12)]
    for greedy, obs, alive in steps[:5]:
        first.apply(greedy, obs, alive)
    second = _noise(seed=77)
    second.load_state_dict(first.state_dict())
    for greedy, obs, alive in steps[5:]:
        np.testing.assert_array_equal(first.apply(greedy, obs, alive), second.apply(greedy, obs, alive))
        first.reset(np.array([True, False, False]))
        second.reset(np.array([True, False, False]))
    assert first.scale == second.scale
