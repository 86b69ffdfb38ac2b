"""CombatEnv: observation layout, the paper's rewards, episode ends, bad input and the action mapping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from combat import actions as act
from combat import observations as ob
from combat import scenarios as sc
from combat.engine import ATTACK, MOVE, Commands
from combat.env import CombatEnv


def scenario(ours, enemy, width=640, height=640, **episode) -> sc.Scenario:
    lines = ['name = "t"', "[map]", f"width = {width}", f"height = {height}"]
    if episode:
        lines += ["[episode]"] + [f"{k} = {v}" for k, v in episode.items()]
    for side, units in (("ours", ours), ("enemy", enemy)):
        for kind, x, y in units:
            lines += [f"[[{side}.groups]]", f'unit = "{kind}"', "count = 1", f"x = {x}", f"y = {y}",
                      "jitter = 0"]
    return sc.parse("\n".join(lines))


def attack_commands(env: CombatEnv, targets: dict) -> Commands:
    cmd = Commands.noop(env.batch_size, env.combat.n_units)
    for unit, target in targets.items():
        cmd.order[:, unit], cmd.target[:, unit] = ATTACK, target
    return cmd


def snapshot(env: CombatEnv) -> dict:
    out = {k: np.array(v, copy=True) for k, v in vars(env.combat).items() if isinstance(v, np.ndarray)}
    out.update(env_steps=env.steps.copy(), env_episode=env.episode.copy(), env_returns=env._returns.copy())
    return out


# ----------------------------------------------------------------------------- observations
def test_observation_size_is_fixed_whatever_the_team_sizes():
    # 3 vs 1, 5 vs 5, 20 vs 30: one vector length, the number of named features for k = 5 + 5.
    sizes = {}
    for name in ("3m_vs_1sz", "5m_vs_5m", "20m_vs_30z"):
        env = CombatEnv(name, 2, seed=0)
        obs = env.observe()
        assert obs.shape[:2] == (2, env.n_agents)
        assert obs.dtype == np.float32 and np.isfinite(obs).all()
        sizes[name] = obs.shape[2]
        r = env.step_policy("builtin")
        assert r.obs.shape == r.next_obs.shape == obs.shape
    assert len(set(sizes.values())) == 1, sizes
    assert sizes["5m_vs_5m"] == len(ob.feature_names(5, 5)) == CombatEnv("5m_vs_5m").obs_dim


def test_dead_agents_observe_zeros_and_are_not_alive():
    # Agent 1 of combat 0 is brought to 0 hp; the next frame's death pass kills it. Its observation is
    # all zeros and alive is False; the other agents live on, and agent 0 sees one ally fewer.
    env = CombatEnv("5m_vs_5m", 2, seed=3, enemy_policy="hold")
    names = ob.feature_names(env.k_allies, env.k_enemies)
    present = [i for i, n in enumerate(names) if n.startswith("ally") and n.endswith("_present")]
    before = env.observe()
    assert before[0, 0, present].sum() == 4  # 4 other Marines
    env.combat.hp[0, 1] = 0.0
    r = env.step_policy("hold")
    assert not r.done.any()
    assert not r.next_alive[0, 1] and not r.alive[0, 1]
    assert (r.next_obs[0, 1] == 0).all() and (r.obs[0, 1] == 0).all()
    assert r.next_alive[0, [0, 2, 3, 4]].all() and r.next_alive[1].all()
    assert (np.abs(r.next_obs[0, [0, 2, 3, 4]]).sum(-1) > 0).all()
    assert r.next_obs[0, 0, present].sum() == 3
    assert r.next_obs[0, 0, names.index("own_alive")] == 1.0


# ----------------------------------------------------------------------------- rewards
# Ours: M0 (100, 300), M1 (100, 400). Enemy: E0 Marine (230, 300), E1 Zealot (230, 420).
# Gaps: M0-E0 = 130 - 17 = 113; M1-E1 = |(130 - 20, 20 - 19.5)| = 110; E0-M1 = |(113, 80)| = 138.
# In the step's first frame M0 shoots E0 (6), M1 shoots E1 (6, into the shield), and E0, holding,
# shoots the closest Marine, M0 (6); the Zealot (range 15) holds. Cooldowns of 15 allow one shot each
# in the 2 frames of the step. Health = (hp + shield) / (max hp + max shield):
#   E0: 6 / 40 = 0.15;  E1: 6 / 160 = 0.0375;  M0: 6 / 40 = 0.15;  M1: 0.
REWARD_UNITS = ([("marine", 100, 300), ("marine", 100, 400)], [("marine", 230, 300), ("zealot", 230, 420)])


def reward_env(**kw) -> CombatEnv:
    return CombatEnv(scenario(*REWARD_UNITS), 1, seed=0, enemy_policy="hold", **kw)


def test_global_reward_is_enemy_health_loss_minus_ours():
    # Eq. (1): mean enemy loss (0.15 + 0.0375) / 2 = 0.09375 minus our mean loss (0.15 + 0) / 2 = 0.075
    # -> 0.01875, the same for both agents.
    env = reward_env(reward="global")
    r = env.step_commands(attack_commands(env, {0: 2, 1: 3}))
    c = env.combat
    assert c.hp[0].tolist() == [34.0, 40.0, 34.0, 100.0] and c.shield[0, 3] == 54.0
    assert r.reward[0] == pytest.approx([0.01875, 0.01875], abs=1e-6)
    # a step in which nothing is hit gives 0
    r = env.step_commands(Commands.noop(1, 4))
    assert r.reward[0] == pytest.approx([0.0, 0.0], abs=1e-7)


@pytest.mark.parametrize(("k", "expected"), [(1, [0.0, 0.0375]), (2, [0.01875, 0.01875])])
def test_local_reward_uses_each_agents_top_k(k, expected):
    # Eq. (4), top-K by centre distance at the start of the step, the agent itself among its allies.
    # M0's nearest enemy is E0 (130 vs |(130, 120)| = 176.9), M1's is E1 (|(130, 20)| = 131.5 vs
    # |(130, 100)| = 164).
    #   K=1: M0: loss(E0) - loss(M0) = 0.15 - 0.15 = 0;  M1: loss(E1) - loss(M1) = 0.0375 - 0 = 0.0375.
    #   K=2: both see both sides: 0.09375 - 0.075 = 0.01875 (the global reward).
    env = reward_env(reward="local", reward_k=k)
    r = env.step_commands(attack_commands(env, {0: 2, 1: 3}))
    assert r.reward[0] == pytest.approx(expected, abs=1e-6)


# ----------------------------------------------------------------------------- episode ends
def test_episode_is_won_when_every_enemy_dies():
    # A Marine shoots a Zergling left with 6 hp in the first frame (gap 100 - 16.5 = 83.5): it dies.
    env = CombatEnv(scenario([("marine", 100, 300)], [("zergling", 200, 300)]), 1, seed=0,
                    enemy_policy="hold")
    env.combat.hp[0, 1] = 6.0
    r = env.step_commands(attack_commands(env, {0: 1}))
    assert r.done[0] and r.won[0] and not r.truncated[0]
    assert r.length[0] == 1
    assert r.next_alive[0, 0]
    # the slot was reset at once: the next obs is a fresh episode's, the Zergling back at 35 hp
    assert env.episode[0] == 1 and env.steps[0] == 0 and env.combat.hp[0, 1] == 35.0


def test_episode_is_lost_when_our_side_dies():
    env = CombatEnv(scenario([("marine", 100, 300)], [("marine", 200, 300)]), 1, seed=0, enemy_policy="hold")
    env.combat.hp[0, 0] = 6.0
    r = env.step_policy("hold")
    assert r.done[0] and not r.won[0] and not r.truncated[0]


def test_step_limit_truncates_and_is_not_a_win():
    # Units 500 px apart holding: nobody fires; with max_steps 3 the third step ends the episode.
    env = CombatEnv(scenario([("marine", 60, 300)], [("marine", 560, 300)]), 2, seed=0, max_steps=3,
                    enemy_policy="hold")
    for _ in range(2):
        r = env.step_policy("hold")
        assert not r.done.any()
    r = env.step_policy("hold")
    assert r.done.all() and r.truncated.all() and not r.won.any()
    assert r.length.tolist() == [3, 3]
    assert r.episode_return.tolist() == [0.0, 0.0]


# ----------------------------------------------------------------------------- bad input
def _bad_actions(env):
    good = np.full((env.batch_size, env.n_agents, env.action_dim), 0.5, np.float32)
    nan = good.copy()
    nan[1, 2, 1] = np.nan
    inf = good.copy()
    inf[0, 0, 0] = np.inf
    high = good.copy()
    high[0, 3, 2] = 1.5
    low = good.copy()
    low[1, 0, 1] = -1.2
    return [
        (good[:, :, :2], "shape"),
        (good[:1], "shape"),
        (good.reshape(-1), "shape"),
        (nan, "finite"),
        (inf, "finite"),
        (high, "outside [0, 1] (distance)"),
        (low, "outside [-1, 1] (angle)"),
        ([["a"]], "numeric"),
    ]


@pytest.mark.parametrize("case", range(8))
def test_bad_actions_raise_and_leave_the_combat_untouched(case):
    env = CombatEnv("5m_vs_5m", 2, seed=0)
    env.step_policy("builtin")
    actions, words = _bad_actions(env)[case]
    before = snapshot(env)
    with pytest.raises(act.ActionError) as err:
        env.step(actions)
    assert words in str(err.value)
    after = snapshot(env)
    assert before.keys() == after.keys()
    for k in before:
        assert np.array_equal(before[k], after[k], equal_nan=True), k


def test_bad_action_message_names_the_entry():
    env = CombatEnv("5m_vs_5m", 2, seed=0)
    a = np.full((2, 5, 3), 0.5, np.float32)
    a[1, 2, 1] = np.nan
    with pytest.raises(act.ActionError, match=r"actions\[1, 2, 1\]"):
        env.step(a)


def _group(**over) -> str:
    fields = {"unit": '"marine"', "count": 2, "x": 100, "y": 100}
    fields.update(over)
    return "\n".join(f"{k} = {v}" for k, v in fields.items())


def _scenario_file(ours_group: str, enemy_group: str = _group(), extra: str = "") -> str:
    return (f'name = "bad"\n[map]\nwidth = 640\nheight = 480\n{extra}\n'
            f"[[ours.groups]]\n{ours_group}\n[[enemy.groups]]\n{_group()}\n[[enemy.groups]]\n{enemy_group}\n")


@pytest.mark.parametrize(("text", "field", "reason"), [
    (_scenario_file(_group(count=0)), "ours.groups[0].count", "between 1 and 200"),
    (_scenario_file(_group(count=2.5)), "ours.groups[0].count", "integer"),
    (_scenario_file(_group(), _group(unit='"hydralisk"')), "enemy.groups[1].unit", "unknown unit type"),
    (_scenario_file(_group(x=700)), "ours.groups[0].x", "between 0"),
    (_scenario_file(_group(formation='"circle"')), "ours.groups[0].formation", "must be one of"),
    (_scenario_file(_group(colour='"red"')), "ours.groups[0].colour", "unknown field"),
    (_scenario_file(_group(), extra="[episode]\nframe_skip = 0"), "episode.frame_skip", "between 1"),
    (_scenario_file(_group()).replace("height = 480\n", ""), "map.height", "is required"),
    ('name = "bad"\n[map]\nwidth = 640\nheight = 480\n[[ours.groups]]\n' + _group(), "enemy", "is required"),
    ("name = 'bad'\nmap = [", "", "not valid TOML"),
])
def test_bad_scenario_is_rejected_with_field_and_reason(text, field, reason):
    with pytest.raises(sc.ScenarioError) as err:
        sc.parse(text, source="bad.toml")
    message = str(err.value)
    assert field in message and reason in message and "bad.toml" in message


def test_bad_scenario_file_on_disk_names_the_file(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(_scenario_file(_group(count=0)))
    with pytest.raises(sc.ScenarioError, match=r"mine\.toml.*ours\.groups\[0\]\.count"):
        CombatEnv(str(path))
    with pytest.raises(sc.ScenarioError, match="does not exist"):
        sc.load(str(tmp_path / "missing.toml"))


def test_unknown_scenario_name_lists_the_known_ones():
    with pytest.raises(sc.ScenarioError) as err:
        CombatEnv("6m_vs_6m")
    message = str(err.value)
    assert "6m_vs_6m" in message
    known = sc.builtin_names()
    assert "5m_vs_5m" in known and len(known) >= 5
    for name in known:
        assert name in message


# ----------------------------------------------------------------------------- continuous actions
# One Marine at (100, 320) and Zerglings E0 at (400, 200), E1 at (400, 440); aim_radius 320. The
# aimed point is (100, 320) + distance * 320 * (cos, sin)(angle * pi).
#   Aim at (350, 420): offset (250, 100), |.| = 269.26 -> distance 0.84143, angle atan2(100, 250) / pi
#   = 0.12113. To E1's box: (50 - 8, 20 - 8) -> 43.7 px; to E0's: (42, 212) -> 216 px. Nearest: E1.
#   Aim at (350, 230): offset (250, -90) -> E0 (box gap (42, 22) = 47.4) is nearest (E1: (42, 202)).
def _aim(dx, dy):
    return math.atan2(dy, dx) / math.pi, math.hypot(dx, dy) / 320.0


@pytest.mark.parametrize(("dx", "dy", "enemy"), [(250, 100, 2), (250, -90, 1)])
def test_continuous_action_above_half_attacks_the_enemy_nearest_the_aim(dx, dy, enemy):
    env = CombatEnv(scenario([("marine", 100, 320)], [("zergling", 400, 200), ("zergling", 400, 440)]), 1,
                    seed=0, enemy_policy="hold")
    angle, distance = _aim(dx, dy)
    env.step(np.array([[[0.9, angle, distance]]], np.float32))
    c = env.combat
    assert c.order[0, 0] == ATTACK and c.target[0, 0] == enemy
    # the Marine chases its target: 2 frames at 4 px per frame toward it
    to_enemy = c.pos[0, enemy] - np.array([100.0, 320.0])
    expected = np.array([100.0, 320.0]) + 8.0 * to_enemy / np.linalg.norm(to_enemy)
    assert c.pos[0, 0] == pytest.approx(expected, abs=1e-3)


@pytest.mark.parametrize("act_value", [0.1, 0.49])
def test_continuous_action_below_half_moves_toward_the_aimed_point(act_value):
    env = CombatEnv(scenario([("marine", 100, 320)], [("zergling", 400, 200), ("zergling", 400, 440)]), 1,
                    seed=0, enemy_policy="hold")
    angle, distance = _aim(250, 100)
    env.step(np.array([[[act_value, angle, distance]]], np.float32))
    c = env.combat
    assert c.order[0, 0] == MOVE
    assert c.point[0, 0] == pytest.approx([350.0, 420.0], abs=1e-3)
    # 2 frames at 4 px: (100, 320) + 8 * (250, 100) / 269.26 = (107.428, 322.971)
    assert c.pos[0, 0] == pytest.approx([107.428, 322.971], abs=1e-3)
    assert (c.hp[0] == [40.0, 35.0, 35.0]).all()  # nobody was attacked


def test_aimed_point_is_clipped_to_the_map():
    # Aim straight west (angle 1 -> pi) a full 320 px from x=100: (-220, 320) -> clipped to (0, 320).
    env = CombatEnv(scenario([("marine", 100, 320)], [("zergling", 400, 200)]), 1, seed=0,
                    enemy_policy="hold")
    cmd = act.to_commands(env.combat, np.array([[[0.1, 1.0, 1.0]]], np.float32))
    assert cmd.order[0, 0] == MOVE
    assert cmd.point[0, 0] == pytest.approx([0.0, 320.0], abs=1e-3)


def test_dropship_action_loads_the_tank_nearest_the_aim_then_unloads_it():
    # Dropship D (100, 100), Tank T (200, 100); the Ultralisk holds far away. D acts with act 0.9 aimed
    # at (230, 130), 30 px past T: T is the own loadable unit nearest the aim, so D gets LOAD T and
    # flies to T itself (not to the aimed point, 42 px from T, where it could not reach it). At 5.47 px
    # per frame it is within 24 px after 14 frames; the 12-frame load ends in frame 26, the second
    # frame of step 14 (2 frames per step). Then act 0.1 with mode 0.9 unloads: 16 frames = 8 steps.
    env = CombatEnv(scenario([("dropship", 100, 100), ("siege_tank", 200, 100)], [("ultralisk", 900, 600)],
                             width=1024), 1, seed=0, enemy_policy="hold")
    assert env.action_dim == 4
    angle, distance = _aim(130, 30)
    a = np.array([[[0.9, angle, distance, 0.0], [0.1, 0.0, 0.0, 0.0]]], np.float32)
    for _ in range(13):
        env.step(a)
    assert env.combat.carrier[0, 1] == -1
    env.step(a)
    assert env.combat.carrier[0, 1] == 0 and not env.combat.on_map[0, 1]
    unload = np.array([[[0.1, 0.0, 0.0, 0.9], [0.1, 0.0, 0.0, 0.0]]], np.float32)
    for _ in range(7):
        env.step(unload)
        assert env.combat.carrier[0, 1] == 0
    env.step(unload)
    assert env.combat.carrier[0, 1] == -1 and env.combat.on_map[0, 1]
