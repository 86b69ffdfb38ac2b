"""The compiled update (config ``compile``: ``torch.compile`` of the networks an update runs) learns
what the eager update learns, within float32 rounding, and a compiled run resumes exactly.

The tests compile with the "aot_eager" backend: the graphs that inductor would compile, forward and
backward, traced and run by torch's own kernels, so that no test pays inductor's C++ build (minutes
on a cold cache). ``bicnet bench learner --compile`` and ``bicnet bench train`` run inductor itself
(docs/bench-learner.md).
"""

from __future__ import annotations

import json

import pytest
import torch
from test_train import default_updates
from tolerances import assert_float32_close
from torch._dynamo.utils import counters

from bicnet import algorithm, cli
from bicnet.agent import build_learner
from bicnet.config import TrainConfig
from combat.env import CombatEnv
from experiments.bench import _minibatch, bench_train

# one worker traces the graphs once for all of them (the resume test's compiled case too): the
# shapes are those of tests/test_train.py's tiny runs (3m_vs_1sz, hidden 16, batch 8)
pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.xdist_group("compile")]


@pytest.fixture(autouse=True)
def aot_eager(monkeypatch):
    monkeypatch.setattr(algorithm, "COMPILE_BACKEND", "aot_eager")


def _learner(compile: bool, model: str, seed: int = 0, **extra):
    cfg = TrainConfig(scenario="3m_vs_1sz", model=model, hidden=16, compile=compile, **extra)
    env = CombatEnv(cfg.scenario, 16, seed=0)
    torch.manual_seed(seed)
    return build_learner(cfg, env), _minibatch(env, 8)


def _flat(state, prefix=""):
    """Every tensor of a nested state dict, by its path."""
    if isinstance(state, torch.Tensor):
        return {prefix: state}
    if isinstance(state, dict):
        return {k: v for key, value in state.items() for k, v in _flat(value, f"{prefix}/{key}").items()}
    if isinstance(state, list | tuple):
        return {k: v for i, value in enumerate(state) for k, v in _flat(value, f"{prefix}/{i}").items()}
    return {}


@pytest.mark.slow(8)
@pytest.mark.parametrize("model, extra", [("bicnet", {}), ("gmezo", {}),
                                          ("bicnet", {"twin_critic": True, "target_noise": 0.1, "rnn": "lstm",
                                                      "policy_delay": 2, "policy_average": 0.01})],
                         ids=["bicnet", "gmezo", "stabilisers-lstm"])
def test_compiled_updates_follow_the_eager_ones(model, extra):
    # another learner of the same networks compiled first: the graphs it leaves must take each
    # learner's own weights as inputs, not hold the first one's
    other, batch = _learner(True, model, seed=1, **extra)
    other.update(batch)
    graphs = counters["stats"]["unique_graphs"]
    eager, _ = _learner(False, model, **extra)
    fast, _ = _learner(True, model, **extra)
    assert fast._run(fast.actor) is not fast.actor and eager._run(eager.actor) is eager.actor
    results = {}
    for name, learner in (("eager", eager), ("compiled", fast)):
        torch.manual_seed(7)  # the target noise's draws
        results[name] = [learner.update(batch) for _ in range(6)]
    assert counters["stats"]["unique_graphs"] == graphs  # no graph compiled again for the second learner
    assert graphs > 0
    for e, c in zip(results["eager"], results["compiled"], strict=True):  # the same computation, other kernels
        assert_float32_close(c.critic_loss, e.critic_loss)
        assert_float32_close(c.mean_q, e.mean_q)
        assert_float32_close(c.actor_loss, e.actor_loss)
        assert e.skipped is c.skipped is False
    a, b = _flat(eager.state_dict()), _flat(fast.state_dict())
    assert a.keys() == b.keys()  # the compiled twins add nothing to a checkpoint (no "_orig_mod." entries)
    for key in a:
        assert_float32_close(b[key], a[key], msg=key)
    # every actor step folds into the policy average (on by default); policy_delay 2 halves the actor steps
    assert (fast.updates, fast.averaged) == (eager.updates, eager.averaged) == (6, 3 if extra else 6)
    eager.load_state_dict(fast.state_dict())  # a compiled run's checkpoint resumes without compile


def test_bench_learner_compile_times_both_updates_in_the_same_rounds(capsys):
    assert cli.main(["bench", "learner", "--scenario", "3m_vs_1sz", "--hidden", "8", "--infer-batch", "8",
                     "--repeats", "3", "--compile", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    for key in ("update_ms", "compiled_update_ms", "compile_s", "update_speedup"):
        assert r[key] > 0, key


@pytest.mark.slow(6)
def test_bench_train_runs_the_eager_and_the_compiled_run_to_the_same_step(tmp_path):
    tiny = dict(num_envs=2, batch_size=8, learning_starts=16, hidden=16, max_steps=20, replay_size=1000,
                eval_every=24, checkpoint_every=10**6, eval_episodes=2, test_episodes=2)
    r = bench_train("3m_vs_1sz", steps=48, chunk=20, run_dir=str(tmp_path), show_progress=False, **tiny)
    for name in ("eager", "compiled"):
        x = r[name]
        assert x["updates"] == default_updates(48, 2, 16)
        assert len(x["evaluations"]) == 2 and x["seconds"] > 0 and x["first_update_s"] > 0
        assert (tmp_path / name / "test.json").exists()
    assert r["speedup"] == pytest.approx(r["eager"]["seconds"] / r["compiled"]["seconds"])
    assert 0 <= r["builtin_test_win_rate"] <= 1


@pytest.mark.parametrize("flags, message", [(["--model", "fooo"], "key 'model' must be one of 'bicnet'"),
                                            (["--scenario", "5m_vs_55m"], "unknown scenario '5m_vs_55m'"),
                                            (["--steps", "0"], "--steps must be a positive integer, got 0")])
def test_bench_train_refuses_a_bad_setting_naming_it(tmp_path, capsys, flags, message):
    assert cli.main(["bench", "train", "--run-dir", str(tmp_path), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bicnet bench: error: ") and message in err, err
    assert not list(tmp_path.iterdir())  # no run was started
