"""Parameter-space exploration noise (``bicnet.param_noise``): the acting loop plays a perturbed copy of
the actor, redrawn every ``every`` steps from the actor's current weights, at a scale that adapts to
the target distance; the actor itself is never touched."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bicnet import config as cfgmod
from bicnet.agent import build_env, build_policy
from bicnet.exploration import Explorer
from bicnet.noise import OUNoise
from bicnet.nstep import NStepTransitions
from bicnet.param_noise import INITIAL_SCALE, ParameterNoise, parameter_noise

CFG = cfgmod.from_dict({"scenario": "3m_vs_1sz", "max_steps": 40, "hidden": 16, "ou_sigma": 0.0,
                        "param_noise": 0.1, "param_noise_every": 5})


def _explorer(cfg=CFG, seed=3):
    torch.manual_seed(seed)
    env = build_env(cfg, 8, seed=seed, stochastic_attack=False)
    policy = build_policy(cfg, env)
    noise = OUNoise((8, env.n_agents, env.action_space.size), theta=0.15, sigma=0.0, seed=seed)
    stored = []
    explorer = Explorer(env, policy, noise, stored.append, NStepTransitions(1, 0.99),
                        param_noise=parameter_noise(cfg, policy.network, seed))
    return explorer, policy, stored


def _flat(network) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in network.parameters()])


def test_off_by_default_and_refuses_bad_settings():
    assert parameter_noise(cfgmod.TrainConfig(), torch.nn.Linear(2, 2), 0) is None
    with pytest.raises(ValueError, match="param_noise must be in"):
        cfgmod.from_dict({"param_noise": 1.5})
    with pytest.raises(ValueError, match="param_noise_every must be a positive integer"):
        cfgmod.from_dict({"param_noise_every": 0})


def test_the_loop_plays_a_perturbed_copy_redrawn_every_k_steps_and_leaves_the_actor_alone():
    explorer, policy, stored = _explorer()
    actor_before = _flat(policy.network).clone()
    draws = []
    for _ in range(12):
        explorer.step(0.0)
        draws.append(_flat(explorer.param_noise.perturbed).clone())
    assert torch.equal(_flat(policy.network), actor_before)  # the actor itself is never perturbed
    assert not torch.equal(draws[0], actor_before)
    # one draw for steps 0-4, the next for 5-9, a third from step 10
    assert all(torch.equal(draws[i], draws[0]) for i in range(5))
    assert all(torch.equal(draws[i], draws[5]) for i in range(5, 10)) and not torch.equal(draws[5], draws[0])
    assert not torch.equal(draws[10], draws[5])
    # what was stored is what the perturbed copy did (OU noise off): not the actor's greedy actions; exact,
    # as the copy's forward on the same batch is repeated as it was played
    batch = stored[-1]
    played = explorer.param_noise.act(batch["obs"], batch["alive"])
    np.testing.assert_array_equal(batch["action"], played)
    assert not np.array_equal(batch["action"], policy.act(batch["obs"], batch["alive"]))


def test_the_scale_adapts_until_the_perturbed_actions_lie_at_the_target_distance():
    """From a scale far too small and one far too large, the draws' median distance settles at the
    target: single draws scatter widely at one scale, so the median over the last 60 is checked."""
    cfg = cfgmod.apply_overrides(CFG, {"param_noise_every": 1})
    for start in (INITIAL_SCALE, 1.0):
        explorer, policy, _ = _explorer(cfg)
        explorer.param_noise.scale = start
        distances = []
        for _ in range(150):
            explorer.step(0.0)
            distances.append(explorer.param_noise.distance)
        median = float(np.median(distances[-50:]))
        assert 0.6 * cfg.param_noise < median < 1.6 * cfg.param_noise, (start, median)
        assert float(np.median(distances[:5])) < 0.5 * cfg.param_noise if start < 0.1 else \
            float(np.median(distances[:5])) > 2 * cfg.param_noise  # it did start far off


def test_state_round_trip_continues_the_same_draws():
    first, _, _ = _explorer()
    for _ in range(7):  # mid-way through the second draw
        first.step(0.0)
    saved = first.param_noise.state_dict()
    second = ParameterNoise(first.policy.network, target=CFG.param_noise, every=CFG.param_noise_every, seed=99)
    second.load_state_dict(saved)
    obs, alive = first.obs, first.alive
    low, high = first.env.action_space.low, first.env.action_space.high
    for _ in range(8):
        first.param_noise.step(first.policy.network, obs, alive, low, high)
        second.step(first.policy.network, obs, alive, low, high)
        assert torch.equal(_flat(first.param_noise.perturbed), _flat(second.perturbed))
    assert first.param_noise.scale == second.scale


def test_the_serial_trainer_reports_the_latest_draw_in_its_evaluation_line(tmp_path):
    from bicnet.report import evaluation_line
    from experiments.train import SerialTrainer

    cfg = cfgmod.from_dict({"scenario": "3m_vs_1sz", "num_envs": 2, "hidden": 16, "max_steps": 20,
                            "learning_starts": 10**6, "param_noise": 0.1, "param_noise_every": 4,
                            "run_dir": str(tmp_path)})
    trainer = SerialTrainer(cfg)
    for _ in range(6):
        trainer.step()
    stats = trainer._param_noise_stats()
    assert stats["param_noise_distance"] == trainer.explorer.param_noise.distance > 0
    assert 0 <= stats["param_noise_changed"] <= 1
    line = evaluation_line({"env_steps": 12, "win_rate": 0.0, "diagnostics": stats})
    assert f"weight noise {100 * stats['param_noise_distance']:.0f}% of the range" in line
    assert SerialTrainer(cfgmod.apply_overrides(cfg, {"param_noise": 0.0}))._param_noise_stats() == {}
