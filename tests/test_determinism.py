"""Determinism: a combat's trajectory is a function of its seed alone.

The convention (``combat/env.py``): episode ``e`` of an env seeded ``s`` draws everything from the key
``s + e``; slot ``i`` of a fresh batch plays episode ``i`` first, and a slot that finishes is given
the next unused episode number. So slot ``i`` of a batch, from the moment it starts episode ``e``,
must follow the trajectory of a fresh one-combat env seeded ``s + e``, bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from combat.env import CombatEnv

STEPS = 100


def state(env: CombatEnv, slot: int | None = None) -> dict[str, np.ndarray]:
    """Every per-combat array of the engine (and the env's step/episode counters), copied.

    ``slot`` picks one combat, keeping the batch axis (length 1) so that it compares with a
    one-combat env.
    """
    c = env.combat
    out = {k: v for k, v in vars(c).items()
           if isinstance(v, np.ndarray) and not k.startswith("_") and v.ndim >= 1 and v.shape[0] == c.batch
           and k not in ("spawn_offsets", "spawn_jitter", "bounds_low", "bounds_high")}
    out["env_steps"] = env.steps
    out = {k: np.array(v, copy=True) for k, v in out.items()}
    if slot is not None:
        out = {k: v[slot:slot + 1] for k, v in out.items()}
    return out


def assert_same(a: dict, b: dict, where: str) -> None:
    assert a.keys() == b.keys(), where
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, f"{where}: {k}"
        # bit for bit: compare the raw bytes (NaN-safe, -0.0 vs 0.0 counts as different)
        assert a[k].tobytes() == b[k].tobytes(), f"{where}: {k} differs"


def random_actions(env: CombatEnv, steps: int, seed: int) -> np.ndarray:
    """(steps, B, N, A) uniform actions within the bounds."""
    g = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    return g.uniform(low, high, (steps, env.batch_size, env.n_agents, env.action_dim)).astype(np.float32)


def run(env: CombatEnv, steps: int, policy: str | None = None, actions: np.ndarray | None = None):
    """States after reset and after every step, plus the step results."""
    states, results = [state(env)], []
    for t in range(steps):
        r = env.step_policy(policy) if policy else env.step(actions[t])
        states.append(state(env))
        results.append(r)
    return states, results


CASES = [
    # (scenario, policy or None for random continuous actions, env options)
    ("5m_vs_5m", "builtin", {}),
    ("5m_vs_5m", "hit_and_run", {}),
    ("10m_vs_13z", "weakest", {}),
    ("2ds_2t_vs_1u", None, {"stochastic_attack": True}),
    ("5m_vs_5m", None, {"stochastic_attack": True}),
]


@pytest.mark.parametrize(("name", "policy", "options"), CASES)
def test_same_seed_same_trajectory_bit_for_bit(name, policy, options):
    # Two envs built alike and driven alike give the same arrays after every one of 100 steps.
    envs = [CombatEnv(name, 3, seed=11, **options) for _ in range(2)]
    actions = random_actions(envs[0], STEPS, seed=5) if policy is None else None
    (sa, ra), (sb, rb) = (run(e, STEPS, policy, actions) for e in envs)
    for t, (x, y) in enumerate(zip(sa, sb, strict=True)):
        assert_same(x, y, f"step {t}")
    for t, (x, y) in enumerate(zip(ra, rb, strict=True)):
        for field in ("obs", "reward", "done", "won", "next_obs"):
            assert getattr(x, field).tobytes() == getattr(y, field).tobytes(), f"step {t}: {field}"


@pytest.mark.parametrize(("name", "policy", "options"), [CASES[0], CASES[4]])
def test_different_seeds_differ(name, policy, options):
    # The start positions are jittered per seed (5m_vs_5m: 8 px), so they differ from step 0; the
    # trajectories keep differing.
    envs = [CombatEnv(name, 2, seed=s, **options) for s in (0, 1000)]
    actions = random_actions(envs[0], 30, seed=5) if policy is None else None
    (sa, _), (sb, _) = (run(e, 30, policy, actions) for e in envs)
    assert not np.array_equal(sa[0]["pos"], sb[0]["pos"])
    assert not np.array_equal(sa[-1]["pos"], sb[-1]["pos"])
    assert not np.array_equal(sa[-1]["hp"], sb[-1]["hp"]) or not np.array_equal(sa[-1]["cooldown"],
                                                                                  sb[-1]["cooldown"])


def test_stochastic_attack_draws_depend_on_the_seed():
    # act = 0.5 everywhere: each agent attacks with probability 1/2, drawn from (seed, frame, unit).
    # Over 20 steps of 3 combats the attack/move choices of two seeds must not all agree, and the
    # same seed repeats them exactly.
    from combat import actions as act

    def orders(seed):
        env = CombatEnv("5m_vs_5m", 3, seed=seed, stochastic_attack=True)
        a = np.full((3, env.n_agents, env.action_dim), 0.5, np.float32)
        out = []
        for _ in range(20):
            cmd = act.to_commands(env.combat, a, stochastic=True)
            out.append(cmd.order[:, : env.n_agents].copy())
            env.step(a)
        return np.stack(out)

    o0, o0b, o1 = orders(0), orders(0), orders(1)
    assert np.array_equal(o0, o0b)
    assert not np.array_equal(o0, o1)
    assert 0.2 < (o0 == o0.max()).mean() < 0.8  # both outcomes occur


BATCH_CASES = [
    # 2m_vs_1sz ends by elimination after about 50 steps, at a different step in each slot, so the
    # slots reset at different times and take interleaved episode numbers.
    ("2m_vs_1sz", "builtin", {}),
    # 5m_vs_5m: some end by elimination, others by the step limit (truncation) at 75.
    ("5m_vs_5m", "closest", {"max_steps": 75}),
    # random continuous actions with stochastic attacks; every episode is truncated at 30 steps.
    ("5m_vs_5m", None, {"stochastic_attack": True, "max_steps": 30}),
    # Dropships and Tanks under random actions: loads, unloads, siege and unsiege transitions.
    ("2ds_2t_vs_1u", None, {"stochastic_attack": True, "max_steps": 40}),
]


@pytest.mark.parametrize(("name", "policy", "options"), BATCH_CASES)
def test_batch_equals_separate_runs_including_after_auto_reset(name, policy, options):
    seed, batch = 40, 8
    env = CombatEnv(name, batch, seed=seed, **options)
    actions = random_actions(env, STEPS, seed=9) if policy is None else None
    # Record the batch: the state after every step, and which episode each slot then plays.
    states = [state(env)]
    episodes = [env.episode.copy()]
    for t in range(STEPS):
        env.step_policy(policy) if policy else env.step(actions[t])
        states.append(state(env))
        episodes.append(env.episode.copy())
    episodes = np.stack(episodes)  # (STEPS + 1, B)
    assert episodes[0].tolist() == list(range(batch))  # slot i starts with episode i
    resets = int(episodes[-1].max()) + 1 - batch
    assert resets >= batch, "the case must exercise auto-reset in every slot"

    # Every (slot, episode) segment against a fresh one-combat env seeded seed + episode.
    checked = 0
    for slot in range(batch):
        t = 0
        while t <= STEPS:
            e = int(episodes[t, slot])
            end = t
            while end + 1 <= STEPS and episodes[end + 1, slot] == e:
                end += 1
            single = CombatEnv(name, 1, seed=seed + e, **options)
            ref = state(single)
            for k in range(t, end + 1):
                if k > t:
                    single.step_policy(policy) if policy else single.step(actions[k - 1, slot:slot + 1])
                    ref = state(single)
                mine = {n: v[slot:slot + 1] for n, v in states[k].items()}
                assert_same(mine, ref, f"slot {slot} episode {e} step {k}")
                checked += 1
            t = end + 1
    assert checked == batch * (STEPS + 1)


@pytest.mark.parametrize("name", ["5m_vs_5m", "20m_vs_30z", "2ds_2t_vs_1u"])
def test_first_observation_does_not_depend_on_batch_size(name):
    # Slot i of a batch seeded s sees what a one-combat env seeded s + i sees.
    seed = 21
    big = CombatEnv(name, 6, seed=seed)
    obs = big.observe()
    for i in range(6):
        one = CombatEnv(name, 1, seed=seed + i)
        assert one.observe()[0].tobytes() == obs[i].tobytes(), i
    # and a different batch size (3) agrees on the slots it has
    assert CombatEnv(name, 3, seed=seed).observe().tobytes() == obs[:3].tobytes()
    # reset(seed) on an env brings it back to the same first observation
    big.step_policy("builtin")
    assert big.reset(seed).tobytes() == obs.tobytes()
