"""The guessing game: targets, the truncated-Gaussian draws, rewards, seeding and bad actions."""

import math

import numpy as np
import pytest

from combat.actions import ActionError
from combat.guessing import GuessingEnv, acceptance, truncated_normal


def _truncated_normal_cdf(x, mean=0.0, sigma=5.0, low=-10.0, high=10.0):
    phi = lambda v: 0.5 * (1 + math.erf((v - mean) / (sigma * math.sqrt(2))))  # noqa: E731
    return (phi(x) - phi(low)) / (phi(high) - phi(low))


def test_interface_sizes_and_dtypes():
    env = GuessingEnv(n_agents=4, batch_size=3, seed=1)
    obs = env.reset()
    assert (env.n_agents, env.obs_dim, env.action_dim) == (4, 1, 1)
    assert (env.action_low, env.action_high) == (-40.0, 40.0)
    assert obs.shape == (3, 4, 1) and obs.dtype == np.float32
    assert env.targets.shape == (3, 4)
    assert env.action_space.size == 1 and env.action_space.dims == (1,) * 4


def test_targets_are_the_sum_of_all_observations():
    env = GuessingEnv(n_agents=5, batch_size=8, seed=3)
    obs = env.reset()[..., 0].astype(np.float64)
    np.testing.assert_allclose(env.targets, np.repeat(obs.sum(1, keepdims=True), 5, 1), rtol=0, atol=1e-9)


def test_observations_stay_in_range():
    env = GuessingEnv(n_agents=5, batch_size=2000, seed=0)
    obs = env.reset()
    assert obs.min() >= -10 and obs.max() <= 10
    assert obs.min() < -9 and obs.max() > 9  # the whole range is used


def test_draws_follow_the_truncated_gaussian():
    keys, agents = np.arange(100_000)[:, None], np.arange(2)[None, :]
    draws = truncated_normal(keys, agents, 0.0, 5.0, -10.0, 10.0).ravel()
    # Var of N(0, s^2) truncated to [-a, a]: s^2 (1 - 2 (a/s) pdf(a/s) / (2 cdf(a/s) - 1)).
    pdf2 = math.exp(-2) / math.sqrt(2 * math.pi)
    std = 5 * math.sqrt(1 - 2 * 2 * pdf2 / acceptance(0, 1, -2, 2))
    assert abs(draws.mean()) < 0.05
    assert abs(draws.std() - std) < 0.05
    grid = np.linspace(-10, 10, 41)
    empirical = np.searchsorted(np.sort(draws), grid, side="right") / draws.size
    expected = np.array([_truncated_normal_cdf(x) for x in grid])
    assert np.abs(empirical - expected).max() < 0.01  # Kolmogorov-Smirnov distance


def test_reward_is_minus_absolute_error_and_perfect_guess_scores_zero():
    env = GuessingEnv(n_agents=3, batch_size=4, seed=2)
    target = env.targets
    perfect = env.step(target[..., None])
    assert (perfect.reward == 0).all()
    env.reset()
    offset = np.array([0.5, -2.0, 3.0])
    result = env.step((target + offset)[..., None])
    np.testing.assert_allclose(result.reward, -np.abs(np.broadcast_to(offset, (4, 3))), atol=1e-5)
    np.testing.assert_allclose(result.episode_return, result.reward.mean(1), atol=1e-6)


def test_squared_reward():
    env = GuessingEnv(n_agents=2, batch_size=1, seed=0, reward="squared")
    result = env.step((env.targets + 3.0)[..., None])
    np.testing.assert_allclose(result.reward, [[-9.0, -9.0]], atol=1e-4)


def test_every_step_is_a_whole_episode():
    env = GuessingEnv(n_agents=2, batch_size=3, seed=0)
    first = env.reset()
    result = env.step(np.zeros((3, 2, 1)))
    assert result.done.all() and not result.truncated.any() and not result.won.any()
    assert result.alive.all() and result.next_alive.all() and (result.length == 1).all()
    np.testing.assert_array_equal(result.next_obs, first)
    np.testing.assert_array_equal(result.obs, env.observe())
    assert not np.array_equal(result.obs, first)
    np.testing.assert_array_equal(env.episode, [3, 4, 5])


def test_deterministic_by_seed():
    def rounds(seed):
        env = GuessingEnv(n_agents=3, batch_size=2, seed=seed)
        return [env.step(np.zeros((2, 3, 1))).next_obs for _ in range(4)]

    np.testing.assert_array_equal(rounds(7), rounds(7))
    assert not np.array_equal(rounds(7)[0], rounds(8)[0])
    env = GuessingEnv(n_agents=3, batch_size=2, seed=7)
    env.step(np.zeros((2, 3, 1)))
    np.testing.assert_array_equal(env.reset(seed=7), rounds(7)[0])


def test_batch_equals_single_runs_by_episode_number():
    """Step k of slot j plays episode k * B + j: the same round a single env plays at step k * B + j."""
    b, steps = 3, 4
    batch = GuessingEnv(n_agents=5, batch_size=b, seed=11)
    batched = np.stack([batch.step(np.zeros((b, 5, 1))).next_obs for _ in range(steps)])  # (K, B, N, 1)
    single = GuessingEnv(n_agents=5, batch_size=1, seed=11)
    alone = np.stack([single.step(np.zeros((1, 5, 1))).next_obs[0] for _ in range(steps * b)])
    np.testing.assert_array_equal(batched.reshape(steps * b, 5, 1), alone)
    # and slot j of a fresh batch is a single env seeded seed + j
    np.testing.assert_array_equal(GuessingEnv(5, 1, seed=12).observe()[0], batch.reset()[1])


@pytest.mark.parametrize("actions, words", [
    (np.zeros((2, 3)), "shape"),
    (np.zeros((2, 3, 2)), "shape"),
    (np.zeros((1, 3, 1)), "shape"),
    (np.where(np.arange(6).reshape(2, 3, 1) == 4, np.nan, 0.0), "finite"),
    (np.where(np.arange(6).reshape(2, 3, 1) == 1, np.inf, 0.0), "finite"),
    (np.full((2, 3, 1), 31.0), "outside"),
    ([["a"]], "numeric"),
])
def test_bad_actions_raise_and_change_nothing(actions, words):
    env = GuessingEnv(n_agents=3, batch_size=2, seed=5)
    obs, targets, episode = env.observe(), env.targets, env.episode.copy()
    with pytest.raises(ActionError, match=words):
        env.step(actions)
    np.testing.assert_array_equal(env.observe(), obs)
    np.testing.assert_array_equal(env.targets, targets)
    np.testing.assert_array_equal(env.episode, episode)


def test_bad_action_message_names_the_entry():
    env = GuessingEnv(n_agents=3, batch_size=2)
    actions = np.zeros((2, 3, 1))
    actions[1, 2, 0] = np.nan
    with pytest.raises(ActionError, match=r"actions\[1, 2, 0\]"):
        env.step(actions)


@pytest.mark.parametrize("kwargs", [
    {"n_agents": 0}, {"low": 5, "high": -5}, {"sigma": 0}, {"sigma": 0.1, "mean": 50}, {"reward": "l1"},
])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        GuessingEnv(**kwargs)
