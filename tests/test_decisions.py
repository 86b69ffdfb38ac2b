"""Executed decisions (``executed_decisions``): the attack and mode entries explored and stored as the
0 or 1 the engine executes, explored by ``decision_flip``, and valued by the critic's target the same way."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tolerances import assert_float32_close

from bicnet import config as cfgmod
from bicnet.agent import build_env, build_learner
from bicnet.exploration import decision_flips, explore
from bicnet.noise import OUNoise
from combat.env import CombatEnv

TANKS = cfgmod.from_dict({"scenario": "2ds_2t_vs_1u", "max_steps": 30, "hidden": 8})


def test_as_executed_snaps_the_decision_entries_only():
    space = CombatEnv("2ds_2t_vs_1u", 1, seed=0).action_space
    assert space.decisions.tolist() == [True, False, False, True]  # act, angle, distance, mode
    actions = np.array([[[0.51, 0.3, 0.7, 0.49], [0.2, -0.9, 0.1, 0.9]]], np.float32)
    got = space.as_executed(actions)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got[..., space.decisions].astype(int), [[[1, 0], [0, 1]]])  # the choices
    assert_float32_close(got[..., ~space.decisions], actions[..., ~space.decisions])  # the rest passes through
    kept = space.as_executed(actions, stochastic=True)  # the attack is drawn from act: act stays
    assert_float32_close(kept[..., 0], actions[..., 0])
    np.testing.assert_array_equal(kept[..., 3].astype(int), [[0, 1]])


def _explore_random_actions(env: CombatEnv, steps: int, sigma: float, seed: int, **options):
    """``explore`` ``env`` for ``steps`` steps with uniformly random "greedy" actions and OU noise of
    ``sigma``; yields each step's ``(result, transition batch, greedy actions)``."""
    space = env.action_space
    shape = (env.batch_size, env.n_agents, space.size)
    noise = OUNoise(shape, theta=0.15, sigma=sigma, seed=seed)
    rng = np.random.default_rng(seed)
    obs, alive = env.observe(), env.alive
    for _ in range(steps):
        act = rng.uniform(space.low, space.high, shape).astype(np.float32)
        r, batch, greedy = explore(env, lambda o, m, a=act: a, noise, obs, alive, **options)
        yield r, batch, greedy
        obs, alive = r.obs, r.alive


def test_explore_stores_what_the_engine_executed():
    """The stored actions are 0/1 on the decisions, and stepping them again is the same step."""
    env, twin = CombatEnv("2ds_2t_vs_1u", 3, seed=4), CombatEnv("2ds_2t_vs_1u", 3, seed=4)
    space = env.action_space
    for r, batch, _ in _explore_random_actions(env, 20, 0.3, seed=1, executed_decisions=True):
        stored = batch["action"]
        assert set(np.unique(stored[..., space.decisions])) <= {0.0, 1.0}
        assert (stored >= space.low).all() and (stored <= space.high).all()
        again = twin.step(stored)  # the same combats stepped with the same actions: the same computation
        np.testing.assert_array_equal(again.reward, r.reward)
        np.testing.assert_array_equal(again.obs, r.obs)


def test_decision_flips_come_at_their_share_in_stretches_whatever_the_policys_confidence():
    noise = OUNoise((4000, 3, 3), theta=0.15, sigma=0.1, seed=0)
    flips = np.stack([decision_flips(noise, noise.sample(), 0.1) for _ in range(400)])[100:]  # past the start
    assert flips.mean() == pytest.approx(0.1, abs=0.01)
    stretches = (flips[1:] & ~flips[:-1]).sum()
    assert flips.sum() / stretches > 2.0  # a flip lasts a few steps: long enough to step back
    assert decision_flips(noise, noise.sample(), 0.0) is None
    noise.sigma = 0.0  # GMEZO explores otherwise: no flips
    assert decision_flips(noise, noise.sample(), 0.1) is None

    env = CombatEnv("3m_vs_1sz", 64, seed=0, max_steps=1000)
    space = env.action_space
    noise = OUNoise((64, env.n_agents, space.size), theta=0.15, sigma=0.1, seed=2)
    sure = np.tile(np.array([0.999, 0.0, 0.5], np.float32), (64, env.n_agents, 1))  # attack, almost surely
    taken = []
    obs, alive = env.observe(), env.alive
    for t in range(150):
        r, batch, _ = explore(env, lambda o, m: sure, noise, obs, alive, executed_decisions=True, decision_flip=0.1)
        if t >= 50:
            taken.append(batch["action"][..., 0][alive])
        obs, alive = r.obs, r.alive
    not_attacking = 1.0 - np.concatenate(taken).mean()
    assert not_attacking == pytest.approx(0.1, abs=0.03)  # the noise alone (p + noise) would never cross 0.5


def test_the_critics_target_values_the_executed_choice_of_the_target_policy():
    cfg = cfgmod.apply_overrides(TANKS, {"executed_decisions": True})
    env = build_env(cfg, 4, seed=0, stochastic_attack=False)
    learner, plain = build_learner(cfg, env), build_learner(TANKS, env)
    assert learner.decision_mask.tolist() == env.action_space.decisions.tolist()
    assert plain.decision_mask is None
    obs = env.observe()
    batch = {"obs": obs, "action": np.zeros((4, env.n_agents, 4), np.float32), "reward": np.ones((4, env.n_agents),
             np.float32), "next_obs": obs, "done": np.zeros(4, bool), "alive": env.alive, "next_alive": env.alive}
    b = learner._tensors(batch)
    with torch.no_grad():
        a = learner.actor_target(b["next_obs"], b["next_alive"])
        snapped = torch.where(learner.decision_mask, (a > 0.5).float(), a)
        expected = learner.reward_scale + learner.gamma * learner.critic_target(b["next_obs"], snapped, b["next_alive"])
    assert_float32_close(learner.critic_targets(b), expected)  # the same sum, written out here
    assert not torch.equal(snapped, a)  # the snap changed the action the target values


@pytest.mark.parametrize("executed", [False, True])
def test_noise_free_combats_play_and_store_the_greedy_action_itself(executed):
    env = CombatEnv("3m_vs_1sz", 6, seed=0)
    space = env.action_space
    for _, batch, greedy in _explore_random_actions(env, 10, 0.2, seed=3, executed_decisions=executed,
                                                    decision_flip=0.1 if executed else 0.0, noise_free=2):
        expected = space.as_executed(greedy) if executed else greedy
        # exact: the greedy numbers passed through (plus a noise of exactly 0), no second computation of them
        np.testing.assert_array_equal(batch["action"][:2], expected[:2])
        assert (batch["action"][2:] != expected[2:]).any()  # the others explore
    with pytest.raises(ValueError, match="noise_free_envs must be in"):
        cfgmod.from_dict({"noise_free_envs": 8, "num_envs": 8})


def test_the_noises_flip_count_is_saved_with_the_explorer():
    """A run resumed from a checkpoint between two evaluations counts the noise's flips since the same
    evaluation as the run that went on (found by the grid's kill-and-resume test, on a stop that fell on
    an evaluation's step)."""
    from bicnet.exploration import Explorer
    from bicnet.nstep import NStepTransitions
    from bicnet.policy import Policy

    cfg = cfgmod.from_dict({"scenario": "3m_vs_1sz", "hidden": 8})
    policy = Policy(build_learner(cfg, CombatEnv("3m_vs_1sz", 1, seed=0)).actor, "cpu")  # one for both

    def explorer(seed=0):
        env = CombatEnv("3m_vs_1sz", 4, seed=seed)
        noise = OUNoise((4, env.n_agents, env.action_space.size), theta=0.15, sigma=0.3, seed=seed)
        return Explorer(env, policy, noise, lambda batch: None, NStepTransitions(1, 0.99))

    going_on, resumed = explorer(), explorer(seed=1)
    for _ in range(12):
        going_on.step(0.3)
    resumed.load_state_dict(going_on.state_dict())
    for _ in range(5):
        going_on.step(0.3), resumed.step(0.3)
    share = going_on.noise_flip_share()
    assert share is not None and share > 0
    assert resumed.noise_flip_share() == share  # the same counts: the same computation
