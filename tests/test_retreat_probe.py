"""experiments.retreat_probe: hit_and_run's retreat laid over an actor's actions, and the probe end to end."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bicnet import config as cfgmod
from bicnet.agent import build_env, build_learner
from experiments import retreat_probe

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CFG = cfgmod.from_dict({"scenario": "experiments/combats/4m_vs_2zl.toml", "hidden": 8, "max_steps": 60})


def test_the_rule_replaces_only_the_retreating_agents_actions_with_a_move_away():
    env = build_env(CFG, 8, seed=1, stochastic_attack=False)
    env.reset()
    alive = env.alive
    attack = np.zeros((8, env.n_agents, env.action_space.size), np.float32)
    attack[..., 0] = 1.0
    seen = 0
    for _ in range(60):
        out, retreating = retreat_probe.retreat_actions(env, attack, alive)
        assert not (retreating & ~alive).any()
        np.testing.assert_array_equal(out[~retreating], attack[~retreating])  # the others keep their action
        if retreating.any():
            seen += int(retreating.sum())
            assert (out[retreating][:, 0] == 0).all() and (out[retreating][:, 2] == 1).all()
            # the aimed point lies away from the nearest living enemy
            c = env.combat
            b, i = map(int, np.argwhere(retreating)[0])
            enemies = c.pos[b, (c.table.team != 0) & c.on_map[b]]
            nearest = enemies[np.argmin(((enemies - c.pos[b, i]) ** 2).sum(-1))] - c.pos[b, i]
            angle = out[b, i, 1] * np.pi
            assert np.cos(angle) * nearest[0] + np.sin(angle) * nearest[1] < 0
        alive = env.step(out).alive
    assert seen > 0  # Zealots reached Marines whose weapons were cooling


def test_the_probe_measures_an_actor_and_its_critic():
    """On an actor made to attack always (its last layer's attack bias high, whatever the random
    initialisation), so that the Zealots close in and the rule has states to act in."""
    env = build_env(CFG, 1, seed=0, stochastic_attack=False)
    learner = build_learner(CFG, env)
    with torch.no_grad():
        [m for m in learner.actor.modules() if isinstance(m, torch.nn.Linear)][-1].bias[0] = 20.0
    assert (learner.act(env.observe(), env.alive)[..., 0] > 0.5).all()
    alone, ruled = retreat_probe.win_rate(learner, CFG, 4, None), retreat_probe.win_rate(learner, CFG, 4, 1.0)
    assert 0 <= alone <= 1 and 0 <= ruled <= 1
    pref = retreat_probe.critic_preference(learner, cfgmod.apply_overrides(CFG, {"max_steps": 200}), 8)
    assert pref["agent_steps"] > 0 and 0 <= pref["prefers_retreat"] <= 1 and np.isfinite(pref["median_gap"])
    # exploring with decision flips: a sure attacker moves where the flips say so, a tenth of the time
    flips = cfgmod.apply_overrides(CFG, {"executed_decisions": True, "decision_flip": 0.1})
    moves = retreat_probe.exploring_moves(learner, flips, 0, combats=4, steps=40)
    assert 0.03 < moves["move_share"] < 0.3 and moves["away_while_cooling_share"] <= moves["away_share"] <= 1
