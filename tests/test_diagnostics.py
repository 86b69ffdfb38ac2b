"""The diagnostics a run measures at every evaluation (``bicnet.diagnostics``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bicnet import config as cfgmod
from bicnet import diagnostics
from bicnet.agent import build_learner
from bicnet.noise import OUNoise
from combat.actions import ACTION_HIGH, ACTION_LOW
from combat.env import CombatEnv

pytestmark = pytest.mark.usefixtures("one_torch_thread")

LOW, HIGH = ACTION_LOW[:3], ACTION_HIGH[:3]


class FixedPolicy:
    """A policy whose actions are given: (B, N, A), the same whatever it is shown."""

    def __init__(self, actions: np.ndarray):
        self.actions = actions

    def act(self, obs, alive):
        return self.actions


def test_logits_invert_the_actors_squash():
    z = np.array([[-5.0, 0.0, 3.0]], np.float32)
    actions = LOW + (HIGH - LOW) / (1 + np.exp(-z))
    np.testing.assert_allclose(diagnostics.logits(actions, LOW, HIGH), z, atol=1e-4)


def test_policy_stats_count_the_living_agents_decisions():
    actions = np.array([[[0.55, 0.0, 0.5], [0.9, 0.999, 0.5], [0.2, 0.0, 0.5]]], np.float32)  # 1 combat, 3 agents
    alive = np.array([[True, True, False]])
    stats = diagnostics.policy_stats(FixedPolicy(actions), None, alive, LOW, HIGH)
    assert stats["attack_share"] == 1.0  # both living agents attack; the dead one is not counted
    assert stats["near_threshold"] == 0.5  # 0.55 is within 0.1 of 0.5, 0.9 is not
    assert stats["saturated"] == pytest.approx(1 / 6)  # the angle 0.999 (logit 7.6) of 6 entries
    periodic = np.array([False, True, False])
    assert diagnostics.policy_stats(FixedPolicy(actions), None, alive, LOW, HIGH, periodic)["saturated"] == 0.0


def test_the_probe_counts_decisions_that_changed_since_the_last_call_and_how_far_the_aim_moved():
    alive = np.array([[True, True], [True, False]])
    probe = diagnostics.DecisionProbe(np.zeros((2, 2, 1), np.float32), alive)
    # act, angle (times pi), distance (aim radii): east at 1, west at 0.5, ...
    first = np.array([[[0.9, 0.0, 1.0], [0.1, 1.0, 0.5]], [[0.9, 0.5, 1.0], [0.9, 0.0, 1.0]]], np.float32)
    assert probe.changes(FixedPolicy(first)) == {"flip_share": None, "aim_shift": None}  # nothing to compare yet
    second = first.copy()
    second[0, 1, 0] = 0.8  # one of the three living decisions flips
    second[0, 0, 1] = -1.0  # east to west at one aim radius: 2 radii apart
    second[1, 1] = [0.1, 1.0, 0.0]  # a dead agent's decision and aim do not count
    changes = probe.changes(FixedPolicy(second))
    assert changes["flip_share"] == pytest.approx(1 / 3)
    assert changes["aim_shift"] == pytest.approx(2 / 3, abs=1e-6)  # float32 cos(pi) of the angles: 1e-7
    # exact: the same actions again, each point's difference with itself
    assert probe.changes(FixedPolicy(second)) == {"flip_share": 0.0, "aim_shift": 0.0}


def test_the_probe_of_scripted_games_holds_states_of_every_game():
    env = CombatEnv("3m_vs_1sz", 3, seed=5, auto_reset=False, max_steps=40)
    probe = diagnostics.DecisionProbe.of_scripted_games(env, every=4)
    assert probe.obs.shape[1:] == (3, env.obs_dim) and probe.alive.shape == probe.obs.shape[:2]
    assert len(probe.obs) >= 3 and len(probe.obs) <= 3 * (40 // 4 + 1)


def test_the_critics_bias_is_its_q_against_the_returns_that_followed(tmp_path):
    """With gamma 0 the return of a step is its reward: a critic made to say a constant c has a
    bias of c minus the mean scaled reward of the same games, played again here."""
    cfg = cfgmod.from_dict({"scenario": "3m_vs_1sz", "hidden": 16, "max_steps": 200, "run_dir": str(tmp_path)})
    env = CombatEnv(cfg.scenario, 4, seed=9, max_steps=200, auto_reset=False)
    torch.manual_seed(0)
    learner = build_learner(cfg, env)
    with torch.no_grad():
        for p in learner.critic.parameters():
            p.zero_()
        learner.critic.head.copies[0][-1].bias.fill_(2.0)
    got = diagnostics.q_bias(learner, env, gamma=0.0, episodes=4)
    replay = CombatEnv(cfg.scenario, 4, seed=9, max_steps=200, auto_reset=False)
    obs, alive, rewards, done, finished = replay.observe(), replay.alive, [], np.zeros(4, bool), np.zeros(4, bool)
    while not done.all():
        step = replay.step(learner.act(obs, alive))
        rewards.append((learner.reward_scale * step.reward)[alive & ~done[:, None]])
        finished |= step.done & ~step.truncated & ~done
        done |= step.done
        obs, alive = step.obs, step.alive
    assert finished.all(), "the untrained Marines lose every game within the step limit: every step counts"
    assert got["mean_q"] == pytest.approx(2.0)
    assert got["mean_return"] == pytest.approx(float(np.concatenate(rewards).mean()), rel=1e-5)
    assert got["q_bias"] == pytest.approx(got["mean_q"] - got["mean_return"])


def test_the_critics_preference_for_the_best_kept_policy_is_its_q_of_their_actions_against_the_actors(tmp_path):
    """The best kept policy against the actor on the same states: no gain where it is the actor; swapped, the
    gain changes sign and the states the critic prefers change sides; a critic that says a constant prefers
    neither."""
    cfg = cfgmod.from_dict({"scenario": "3m_vs_1sz", "hidden": 16, "run_dir": str(tmp_path)})
    env = CombatEnv(cfg.scenario, 16, seed=3)
    states = {"obs": env.observe(), "alive": env.alive}
    torch.manual_seed(0)
    learner = build_learner(cfg, env)
    torch.manual_seed(1)
    other = build_learner(cfg, env).actor.state_dict()
    actor = {k: v.clone() for k, v in learner.actor.state_dict().items()}
    assert diagnostics.critic_preference(learner, actor, states) == {"best_q_gain": 0.0, "best_preferred": 0.0}
    forward = diagnostics.critic_preference(learner, other, states)
    learner.actor.load_state_dict(other)
    back = diagnostics.critic_preference(learner, actor, states)
    assert forward["best_q_gain"] != 0.0
    assert back["best_q_gain"] == pytest.approx(-forward["best_q_gain"], rel=1e-5)
    assert back["best_preferred"] + forward["best_preferred"] == pytest.approx(1.0)
    with torch.no_grad():
        for p in learner.critic.parameters():
            p.zero_()
    assert diagnostics.critic_preference(learner, actor, states) == {"best_q_gain": 0.0, "best_preferred": 0.0}


def test_the_replays_won_share_counts_the_newest_transitions():
    episodes = [{"won": True, "length": 50}, {"won": False, "length": 30}, {"won": True, "length": 20}]
    assert diagnostics.won_share(episodes, 1000) == pytest.approx(70 / 100)
    assert diagnostics.won_share(episodes, 40) == pytest.approx(20 / 40)  # the newest 20 won, 20 of 30 lost
    assert diagnostics.won_share([], 10) is None


def test_the_ou_noises_stationary_std_is_what_the_noise_does():
    noise = OUNoise((20_000,), theta=0.15, sigma=0.1, seed=0)
    for _ in range(200):  # about 30 / theta: long past the start at mu
        x = noise.sample()
    assert float(x.std()) == pytest.approx(noise.stationary_std, rel=0.03)


def test_the_exploring_win_rate_counts_the_episodes_since_the_last_evaluation():
    episodes = [{"won": w, "length": 10, "env_steps": s} for w, s in
                [(True, 100), (True, 3900), (False, 4000), (True, 4100), (False, 7000), (False, 8000)]]
    assert diagnostics.train_win_rate(episodes, 4000) == pytest.approx(1 / 3)  # ended at 4,100, 7,000, 8,000
    assert diagnostics.train_win_rate(episodes, 0) == pytest.approx(3 / 6)
    assert diagnostics.train_win_rate(episodes, 8000) is None
