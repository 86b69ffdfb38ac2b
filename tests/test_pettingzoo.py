"""The PettingZoo ParallelEnv wrapper around one combat."""

import sys
import types

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test
from PIL import Image

from combat import scenarios as sc
from combat.actions import ActionError
from combat.env import CombatEnv
from combat.pettingzoo import CombatParallelEnv, agent_names

MIXED = """
name = "mixed"
[map]
width = 640
height = 640
[[ours.groups]]
unit = "marine"
count = 2
x = 200
y = 320
[[ours.groups]]
unit = "siege_tank"
count = 1
x = 160
y = 320
[[enemy.groups]]
unit = "zergling"
count = 1
x = 500
y = 320
"""


def _random_episode(env, seed):
    """Play one episode with sampled actions; returns the last step's five dicts and the step count."""
    env.reset(seed=seed)
    for space in env.action_spaces.values():
        space.seed(seed)
    steps = 0
    while env.agents:
        last = env.step({a: env.action_space(a).sample() for a in env.agents})
        steps += 1
    return last, steps


def test_parallel_api_test_passes():
    parallel_api_test(CombatParallelEnv("3m_vs_1sz", seed=0), num_cycles=1000)


def test_parallel_api_test_passes_heterogeneous():
    parallel_api_test(CombatParallelEnv("2ds_2t_vs_1u", seed=0, max_steps=60), num_cycles=100)


def test_agent_names_are_type_and_index():
    assert CombatParallelEnv("3m_vs_1sz", seed=0).possible_agents == ["marine_0", "marine_1", "marine_2"]
    assert agent_names(("dropship", "dropship", "siege_tank")) == ["dropship_0", "dropship_1", "siege_tank_0"]


def test_random_episode_on_3m_vs_1sz_ends_with_no_agents():
    env = CombatParallelEnv("3m_vs_1sz", seed=0)
    (obs, rewards, terms, truncs, infos), steps = _random_episode(env, seed=3)
    assert env.agents == [] and 0 < steps <= env.env.max_steps
    assert all(terms[a] or truncs[a] for a in terms)
    assert set(obs) == set(rewards) == set(terms) == set(truncs) == set(infos)
    info = next(iter(infos.values()))
    assert info["length"] == steps and isinstance(info["won"], bool)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_step_limit_truncates_every_agent():
    env = CombatParallelEnv("3m_vs_1sz", seed=0, max_steps=3)
    env.reset()
    for _ in range(3):
        obs, rewards, terms, truncs, infos = env.step({})
    assert env.agents == []
    assert all(truncs.values()) and not any(terms.values())


def test_spaces_contain_the_observations_and_samples():
    env = CombatParallelEnv("3m_vs_1sz", seed=0)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        for agent, o in obs.items():
            assert o.shape == (env.env.obs_dim,) and o.dtype == np.float32
            assert env.observation_space(agent).contains(o)
        obs = env.step({a: env.action_space(a).sample() for a in env.agents})[0]
    assert env.observation_space("marine_0") is env.observation_space("marine_0")


def test_heterogeneous_scenario_gives_four_entries_to_dropships_and_tanks():
    env = CombatParallelEnv("2ds_2t_vs_1u", seed=0)
    assert env.possible_agents == ["dropship_0", "dropship_1", "siege_tank_0", "siege_tank_1"]
    for agent in env.possible_agents:
        space = env.action_space(agent)
        assert space.shape == (4,)
        np.testing.assert_array_equal(space.low, [0, -1, 0, 0])
        np.testing.assert_array_equal(space.high, [1, 1, 1, 1])


def test_mixed_team_pads_the_short_actions():
    env = CombatParallelEnv(sc.parse(MIXED), seed=0, max_steps=5)
    assert [env.action_space(a).shape for a in env.possible_agents] == [(3,), (3,), (4,)]
    env.reset()
    obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert set(obs) == {"marine_0", "marine_1", "siege_tank_0"}


def test_final_observation_is_the_end_not_a_new_episode():
    env = CombatParallelEnv("3m_vs_1sz", seed=0)
    (obs, _, terms, _, infos), _ = _random_episode(env, seed=1)
    combat = env.combat
    assert env.env.finished[0] and env.env.episode[0] == 0  # frozen, not restarted
    # the engine still holds the finished combat: one side is gone
    assert not (combat.team_alive(0)[0] and combat.team_alive(1)[0])
    final = env.env.observe()[0]
    for agent, o in obs.items():
        np.testing.assert_array_equal(o, final[env.possible_agents.index(agent)])
    dead = [a for a in obs if not combat.alive[0, env.possible_agents.index(a)]]
    assert all(terms[a] for a in dead) and all(not obs[a].any() for a in dead)  # the dead observe zeros
    fresh, _ = env.reset()
    assert env.agents == env.possible_agents and env.combat.alive[0].all()
    assert all(fresh[a][0] == 1 for a in fresh)  # own_alive


def test_episodes_follow_the_combat_env_seeding():
    """Episode k after reset(seed=s) is episode k of CombatEnv seeded s (held actions: move nowhere)."""
    zen = CombatParallelEnv("3m_vs_1sz", max_steps=4)
    base = CombatEnv("3m_vs_1sz", 1, seed=9, max_steps=4)
    first, _ = zen.reset(seed=9)
    np.testing.assert_array_equal(first["marine_0"], base.observe()[0, 0])
    for _ in range(4):
        result = base.step(np.zeros((1, 3, 3)))
        zen.step({})
    second, _ = zen.reset()
    np.testing.assert_array_equal(np.stack([second[a] for a in zen.possible_agents]), result.obs[0])
    assert not np.array_equal(second["marine_0"], first["marine_0"])  # a new episode, not a replay
    again, _ = zen.reset(seed=9)
    np.testing.assert_array_equal(again["marine_0"], first["marine_0"])


def test_missing_agents_get_the_default_action():
    one, two = CombatParallelEnv("3m_vs_1sz", seed=4), CombatParallelEnv("3m_vs_1sz", seed=4)
    one.reset(), two.reset()
    a = one.step({})
    b = two.step({agent: np.zeros(3, np.float32) for agent in two.agents})
    for x, y in zip(a[0].values(), b[0].values(), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("action, words", [
    (np.zeros(4), "shape"), (np.array([0.5, np.nan, 0.0]), "finite"), (np.array([0.5, 2.0, 0.0]), "angle"),
])
def test_bad_actions_raise_naming_the_agent(action, words):
    env = CombatParallelEnv("3m_vs_1sz", seed=0)
    env.reset()
    with pytest.raises(ActionError, match=f"marine_1.*{words}"):
        env.step({"marine_1": action})
    assert env.env.steps[0] == 0
    with pytest.raises(KeyError, match="unknown agent"):
        env.step({"zergling_0": np.zeros(3)})


def test_render_without_render_mode_is_none():
    env = CombatParallelEnv("3m_vs_1sz", seed=0)
    env.reset()
    assert env.render() is None


def test_rgb_array_render_uses_render_frame(monkeypatch):
    seen = []

    def render_frame(combat, index):
        seen.append((combat, index))
        return Image.new("RGB", (8, 6), (int(combat.alive[index].sum()), 0, 0))

    monkeypatch.setitem(sys.modules, "combat.render", types.SimpleNamespace(render_frame=render_frame))
    env = CombatParallelEnv("3m_vs_1sz", seed=0, render_mode="rgb_array")
    env.reset()
    frame = env.render()
    assert frame.shape == (6, 8, 3) and frame.dtype == np.uint8
    assert frame[0, 0, 0] == 4  # 3 marines and 1 zergling alive
    assert seen == [(env.combat, 0)]


def test_rgb_array_render_after_the_last_step_shows_the_end(monkeypatch):
    def render_frame(combat, index):
        return Image.new("RGB", (2, 2), (int(combat.alive[index].sum()), 0, 0))

    monkeypatch.setitem(sys.modules, "combat.render", types.SimpleNamespace(render_frame=render_frame))
    env = CombatParallelEnv("3m_vs_1sz", seed=0, render_mode="rgb_array")
    _random_episode(env, seed=1)
    alive = env.combat.alive[0]
    assert not (alive[:3].any() and alive[3])  # one side is gone
    assert env.render()[0, 0, 0] == alive.sum() < 4


def test_rgb_array_render_of_the_real_renderer():
    pytest.importorskip("combat.render")
    env = CombatParallelEnv("3m_vs_1sz", seed=0, render_mode="rgb_array")
    env.reset()
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8 and frame.std() > 0


def test_unknown_render_mode_is_refused():
    with pytest.raises(ValueError, match="render_mode"):
        CombatParallelEnv("3m_vs_1sz", render_mode="human")
