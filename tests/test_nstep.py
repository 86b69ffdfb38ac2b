"""N-step transitions (bicnet/nstep.py): sums, cuts at terminals and deaths, dropped truncations, state."""

from __future__ import annotations

import numpy as np
import pytest

from actors.actor import ActorWorker
from bicnet import config as cfgmod
from bicnet.agent import build_env, build_learner
from bicnet.nstep import NStepTransitions

G = 0.9


def step(t: int, reward, alive, done=(False, False, False)) -> dict:
    """One batched step of 3 combats x 2 agents; observations encode (combat, step) to be traced."""
    b = 3
    obs = np.array([[[10.0 * c + t]] * 2 for c in range(b)], np.float32)  # (3, 2, 1)
    return {"obs": obs, "action": obs + 0.5, "reward": np.asarray(reward, np.float32),
            "next_obs": obs + 1, "done": np.asarray(done, bool), "alive": np.asarray(alive, bool),
            "next_alive": np.asarray(alive, bool)}


def test_three_step_sums_stop_at_terminals_and_deaths_and_drop_truncated_windows():
    ns = NStepTransitions(3, G)
    both = [[True, True]] * 3
    # combat 0 runs on; in it agent 1 dies during step 0 (alive before it, not after).
    # combat 1 ends by elimination at step 1; combat 2 hits the step limit at step 0.
    s0 = step(0, [[1, 1], [1, 1], [1, 1]], both)
    s0["next_alive"][0, 1] = False
    s1 = step(1, [[2, 2], [2, 2], [5, 5]], [[True, False], [True, True], [True, True]], done=(False, True, False))
    s2 = step(2, [[4, 4], [7, 7], [5, 5]], [[True, False], [True, True], [True, True]])
    ended = [np.array([False, False, True]), np.array([False, True, False]), np.array([False, False, False])]
    assert ns.push(s0, ended[0]) is None and ns.push(s1, ended[1]) is None
    out = ns.push(s2, ended[2])
    assert out is not None and len(out["obs"]) == 2  # combat 2's window was cut by the step limit: dropped
    np.testing.assert_array_equal(out["obs"][:, 0, 0], [0.0, 10.0])  # combats 0 and 1 at step 0
    np.testing.assert_allclose(out["reward"][0], [1 + G * 2 + G * G * 4, 1])  # agent 1 collected until its death
    np.testing.assert_allclose(out["reward"][1], [1 + G * 2, 1 + G * 2])  # the combat ended at step 1
    np.testing.assert_array_equal(out["next_obs"][:, 0, 0], [3.0, 12.0])  # after step 2; combat 1's last obs
    np.testing.assert_array_equal(out["done"], [False, True])
    np.testing.assert_array_equal(out["next_alive"], [[True, False], [True, True]])
    np.testing.assert_array_equal(out["action"], s0["action"][:2])
    assert out["reward"].dtype == np.float32
    # a limit reached on the window's last step leaves the bootstrap exactly n steps ahead: kept
    s3 = step(3, [[1, 1]] * 3, both)
    out = ns.push(s3, np.array([False, False, True]))
    assert len(out["obs"]) == 3
    np.testing.assert_array_equal(out["obs"][:, 0, 0], [1.0, 11.0, 21.0])
    # combat 1's new episode started at step 2 and does not leak into the window of step 1
    np.testing.assert_allclose(out["reward"][1], [2, 2])


def test_one_step_is_the_batch_itself():
    ns = NStepTransitions(1, G)
    s = step(0, [[1, 1]] * 3, [[True, True]] * 3)
    assert ns.push(s, np.ones(3, bool)) is s and not ns.window


def test_the_window_is_saved_and_restored_and_refused_for_another_n():
    a, b = NStepTransitions(3, G), NStepTransitions(3, G)
    steps = [step(t, np.full((3, 2), t + 1.0), [[True, True]] * 3) for t in range(4)]
    ended = np.zeros(3, bool)
    for s in steps[:2]:
        a.push(s, ended)
    b.load_state_dict(a.state_dict())
    for s in steps[2:]:
        x, y = a.push(s, ended), b.push(s, ended)
        for key in x:
            np.testing.assert_array_equal(x[key], y[key])
    with pytest.raises(ValueError, match="n_step 3, this run has n_step 2"):
        NStepTransitions(2, G).load_state_dict(a.state_dict())
    with pytest.raises(ValueError, match="n_step must be at least 1"):
        NStepTransitions(0, G)


def test_the_config_learner_and_actors_use_n_step():
    with pytest.raises(cfgmod.ConfigError, match="n_step must be a positive integer"):
        cfgmod.from_dict({"n_step": 0})
    cfg = cfgmod.from_dict({"scenario": "3m_vs_1sz", "num_envs": 2, "hidden": 8, "n_step": 4, "max_steps": 30})
    assert build_learner(cfg, build_env(cfg, 1, seed=0, stochastic_attack=False)).gamma == pytest.approx(cfg.gamma ** 4)

    class Collect:
        def __init__(self):
            self.batches = []

        def add(self, batch):
            self.batches.append(batch)

    adder = Collect()
    actor = ActorWorker(cfg, 0, adder)
    for _ in range(10):
        actor.step()
    # 10 steps of 2 combats: the first 3 steps only fill the window, then one batch per step
    assert len(adder.batches) == 7
    assert all(len(b["obs"]) <= 2 for b in adder.batches) and sum(len(b["obs"]) for b in adder.batches) == 14
