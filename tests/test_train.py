"""The serial trainer: exact resume from checkpoints, the ``bicnet train`` / ``bicnet eval`` commands and
their refusals of bad checkpoints. Tiny runs only (3 Marines, 2 combats, a few dozen env steps)."""

from __future__ import annotations

import contextlib
import io
import json
import re

import numpy as np
import pytest
import torch
from summaries import assert_summary
from tolerances import assert_float32_close, same_weights

from bicnet import algorithm, cli, diagnostics, machine
from bicnet import config as cfgmod
from bicnet.checkpoint import load_checkpoint, save_checkpoint
from bicnet.evaluation import BEST_POLICY, TEST_SEED, BestPolicy, evaluate_policy, evaluate_with_tactics, held_out_test
from bicnet.machine import RECORD as MACHINES
from bicnet.machine import arithmetic_probe, fingerprint
from experiments.train import SerialTrainer, checkpoint_payload, iterate, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = dict(scenario="3m_vs_1sz", num_envs=2, batch_size=8, learning_starts=16, hidden=16, max_steps=20,
            replay_size=1000, eval_every=10**6, checkpoint_every=10**6, eval_episodes=2, test_episodes=2,
            total_steps=64)
TINY_FLAGS = ["--scenario", "3m_vs_1sz", "--num-envs", "2", "--batch-size", "8", "--learning-starts", "16",
              "--hidden", "16", "--max-steps", "30", "--eval-every", "1000000", "--checkpoint-every", "1000000",
              "--eval-episodes", "4", "--test-episodes", "4", "--replay-size", "1000"]


def default_updates(env_steps: int, num_envs: int, learning_starts: int) -> int:
    """The default config's updates in a short run: n-step entries are stored from the n-th batched step on,
    ``num_envs`` a step (before any combat ends), and from the step that brings ``learning_starts`` of them
    every batched step makes ``updates_per_step``."""
    default = cfgmod.TrainConfig()
    first = learning_starts // num_envs + default.n_step - 1
    return (env_steps // num_envs - first + 1) * default.updates_per_step


TINY_UPDATES = default_updates(64, 2, 16)  # TINY_FLAGS' run of 64 env steps


def tiny_cfg(run_dir, **changes) -> cfgmod.TrainConfig:
    return cfgmod.from_dict({**TINY, "run_dir": str(run_dir), **changes})


def assert_same(a, b, where="state"):
    """Deep, exact equality of (nested) state: tensors, arrays, dicts, lists and plain values."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        b = np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), (where, list(a), list(b))
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, (where, a, b)


def assert_same_env(x, y):
    """Every array of two envs and of their combats, not only those the checkpoint knows of."""
    for owner, u, v in (("env", x, y), ("combat", x.combat, y.combat)):
        arrays = [k for k, value in vars(u).items() if isinstance(value, np.ndarray)]
        assert len(arrays) >= (4 if owner == "env" else 19)
        for k in arrays:
            np.testing.assert_array_equal(getattr(u, k), getattr(v, k), err_msg=f"{owner}.{k}")


def run_cli(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ---------------------------------------------------------------------------- exploration noise
def test_exploration_noise_wraps_the_circular_angle_and_clips_the_rest():
    from bicnet.exploration import add_noise

    low, high = np.array([0.0, -1.0, 0.0], np.float32), np.array([1.0, 1.0, 1.0], np.float32)
    action = np.array([[[0.9, 0.9, 0.9]]], np.float32)
    noise = np.array([[[0.1, 0.1, 0.2]]], np.float32)  # times the ranges (1, 2, 1): +0.1, +0.2, +0.2
    plain = add_noise(action, noise, low, high)
    np.testing.assert_allclose(plain, [[[1.0, 1.0, 1.0]]])
    wrapped = add_noise(action, noise, low, high, periodic=np.array([False, True, False]))
    np.testing.assert_allclose(wrapped, [[[1.0, -0.9, 1.0]]], atol=1e-6)  # 0.9 + 0.2 = 1.1 -> -0.9 on the circle
    assert wrapped.dtype == np.float32


# ---------------------------------------------------------------------------- resume == uninterrupted
STABILISERS = {"twin_critic": True, "target_noise": 0.1, "policy_delay": 2, "policy_average": 0.01}


# gmezo: its zero-order exploration state too; stabilisers: the twin critic, the target noise's draws, the
# policy delay and the policy average
@pytest.mark.slow(6)
@pytest.mark.parametrize("model, extra", [("bicnet", {}), ("gmezo", {}), ("bicnet", STABILISERS),
                                          ("bicnet", {"circular_angle": True}), ("bicnet", {"n_step": 1}),
                                          ("bicnet", {"param_noise": 0.1, "param_noise_every": 5}),
                                          ("bicnet", {"decision_noise": 0.1, "decision_noise_every": 5}),
                                          pytest.param("bicnet", {"compile": True},
                                                       marks=pytest.mark.xdist_group("compile"))],
                         ids=["bicnet", "gmezo", "stabilisers", "circular", "nstep", "paramnoise", "decisionnoise",
                              "compiled"])
def test_resume_from_train_checkpoint_equals_an_uninterrupted_run(tmp_path, monkeypatch, model, extra):
    if extra.get("compile"):  # traced as inductor would compile it, run by torch's kernels (tests/test_compile.py)
        monkeypatch.setattr(algorithm, "COMPILE_BACKEND", "aot_eager")
    whole = train(tiny_cfg(tmp_path / "whole", model=model, **extra), steps=64, progress=False)

    cfg = tiny_cfg(tmp_path / "split", model=model, **extra)
    train(cfg, steps=32, progress=False)
    torch.manual_seed(12345)  # whatever the global RNGs hold before the resume must not matter
    np.random.seed(54321)
    resumed = train(cfg, steps=64, resume=str(tmp_path / "split" / "checkpoint.pt"), progress=False)

    assert whole.env_steps == resumed.env_steps == 64
    assert whole.learner.updates == resumed.learner.updates
    if "n_step" not in extra:  # the default's n-step entries (TINY_UPDATES counts for them)
        assert whole.learner.updates == TINY_UPDATES
    assert len(whole.episodes) > 0  # combats ended and were reset inside the run (max_steps 20)
    a, b = whole.state_dict(), resumed.state_dict()
    # the split run also evaluated at its stop (32 steps), which may have become its best; the final
    # evaluation is the same
    assert [e["env_steps"] for e in b.pop("evaluations")] == [32, 64]
    assert [e["env_steps"] for e in a.pop("evaluations")] == [64]
    assert a.pop("best_policy")["record"]["env_steps"] == 64
    assert b.pop("best_policy")["record"]["env_steps"] in (32, 64)
    # ... except what counts since the previous evaluation, which the split run had at 32 steps, and what
    # the critic says of the best kept so far, which the whole run had none of
    last_whole, last_resumed = (dict(e, diagnostics=dict(e["diagnostics"])) for e in
                                (whole.evaluations[-1], resumed.evaluations[-1]))
    for key in diagnostics.SINCE_LAST_EVALUATION:
        last_whole["diagnostics"].pop(key), last_resumed["diagnostics"].pop(key)
    assert set(diagnostics.OF_THE_BEST_KEPT) <= set(last_resumed["diagnostics"])
    for key in diagnostics.OF_THE_BEST_KEPT:
        last_whole["diagnostics"].pop(key, None), last_resumed["diagnostics"].pop(key)
    assert last_whole == last_resumed
    assert whole.evaluations[-1]["diagnostics"]["flip_share"] is None  # its first evaluation
    assert resumed.evaluations[-1]["diagnostics"]["flip_share"] is not None  # counted from the saved decisions
    assert resumed.evaluations[-1]["diagnostics"]["aim_shift"] is not None  # and the saved aimed points
    assert_same(a, b)  # actor, critic, targets, Adam, replay, noise, RNGs, env and combats, episodes
    assert_same_env(whole.env, resumed.env)
    # each start recorded its machine: the resumed run twice, from 0 and from 32 env steps, alike here
    whole_machines, split_machines = (json.loads((tmp_path / name / MACHINES).read_text())
                                      for name in ("whole", "split"))
    assert [m["from_env_steps"] for m in whole_machines] == [0]
    assert [m["from_env_steps"] for m in split_machines] == [0, 32]
    assert split_machines[0] == dict(split_machines[1], from_env_steps=0) == whole_machines[0]
    # and the checkpoint the resumed run wrote at its end holds that state
    saved = load_checkpoint(tmp_path / "split" / "checkpoint.pt", expect_model=model)["state"]
    saved.pop("evaluations")
    saved.pop("best_policy")
    assert_same(a, saved, "checkpoint")
    if extra == STABILISERS:  # the twin critic and the policy average were trained and saved with the rest
        assert "critic2" in saved["learner"] and "actor_average" in saved["learner"]
        assert whole.learner.averaged == TINY_UPDATES // 2  # an actor step every other update
    if model == "gmezo":  # rounds of episodes ended, and each moved the critic's last layer and its noise
        assert whole.updates.zero_order.baseline is not None and len(whole.episodes) >= cfg.num_envs
        assert whole.explorer.noise.sigma == 0.0  # parameter-space exploration: no OU noise
    if extra.get("circular_angle"):
        assert whole.learner.actor.periodic == (False, True, False)
    if cfg.n_step > 1:  # the checkpoint held the n - 1 steps waiting in the window
        assert len(saved["n_step"]["window"]) == cfg.n_step - 1
        assert whole.learner.gamma == pytest.approx(cfg.gamma ** cfg.n_step)
        assert whole.learner.updates > 0 and len(whole.replay) < whole.env_steps
    else:  # one-step entries: one stored per combat and env step
        assert saved["n_step"]["window"] == [] and len(whole.replay) == whole.env_steps


def test_the_machine_record_survives_an_unreadable_file_and_the_probe_leaves_the_rngs_alone(tmp_path, capsys):
    torch.manual_seed(7)
    before = torch.get_rng_state()
    first = fingerprint()
    assert torch.equal(torch.get_rng_state(), before)  # a run's seeded stream is not moved by its record
    assert arithmetic_probe() == arithmetic_probe()  # one computation, repeated on one machine: bit for bit
    assert fingerprint() == first and re.fullmatch(r"[0-9a-f]{12}", first["arithmetic"])
    assert first["torch"] == torch.__version__ and first["torch_threads"] == torch.get_num_threads()
    (tmp_path / MACHINES).write_text("{half a record")
    machine.record(tmp_path, 96)
    assert "unreadable" in capsys.readouterr().out
    assert (tmp_path / (MACHINES + ".unreadable")).read_text() == "{half a record"  # kept, not overwritten
    assert [m["from_env_steps"] for m in json.loads((tmp_path / MACHINES).read_text())] == [96]


def test_resume_mid_fight_before_learning_starts_steps_in_lockstep(tmp_path):
    """Split inside one long episode, after the first shots and before the first update."""
    cfg = tiny_cfg(tmp_path, max_steps=200)
    first = SerialTrainer(cfg)
    for _ in range(6):  # 12 env steps: the units are fighting, nothing learnt yet
        assert first.step() is None
    assert (first.env.combat.since_hit < 100).any() and first.replay.oldest_first()["reward"].any()
    save_checkpoint(tmp_path / "mid.pt", checkpoint_payload(first))
    torch.manual_seed(7)
    np.random.seed(7)
    second = SerialTrainer(cfg)
    second.load_state_dict(load_checkpoint(tmp_path / "mid.pt", expect_model="bicnet")["state"])
    for _ in range(14):
        m1, m2 = first.step(), second.step()
        assert m1 == m2
    assert first.learner.updates > 0 and not first.episodes  # still the same episodes
    assert_same(first.state_dict(), second.state_dict())
    assert_same_env(first.env, second.env)


def test_a_resumed_run_that_starts_differently_is_noticed(tmp_path):
    """Control for the tests above: the comparison is sensitive to a single extra env step."""
    cfg = tiny_cfg(tmp_path)
    first, second = SerialTrainer(cfg), SerialTrainer(cfg)
    for _ in range(10):
        first.step()
        second.step()
    second.step()
    second.env_steps = first.env_steps
    with pytest.raises(AssertionError):
        assert_same(first.state_dict(), second.state_dict())


# ---------------------------------------------------------------------------- refusals of bad checkpoints
@pytest.fixture(scope="module")
def bad_checkpoints(tmp_path_factory):
    """A garbage file, a truncated real checkpoint, a plain torch state_dict and an 'ind' checkpoint."""
    root = tmp_path_factory.mktemp("bad")
    trainer = SerialTrainer(tiny_cfg(root / "ind", model="ind"))
    save_checkpoint(root / "ind.pt", checkpoint_payload(trainer))
    (root / "garbage.pt").write_bytes(b"this is not a checkpoint\x00\x01" * 10)
    data = (root / "ind.pt").read_bytes()
    (root / "truncated.pt").write_bytes(data[: len(data) // 2])
    torch.save(torch.nn.Linear(3, 2).state_dict(), root / "plain.pt")
    return root


def _no_cuda_here():
    return [] if torch.cuda.is_available() else [(["--device", "cuda"], "device 'cuda': this torch")]


@pytest.mark.parametrize("flags, message", [
    (["--steps", "-5"], "--steps must be a positive number of env steps, got -5"),
    (["--steps", "0"], "--steps must be a positive number of env steps, got 0"),
    *_no_cuda_here(),
])
def test_train_refuses_bad_flags_before_it_writes_anything(capsys, tmp_path, flags, message):
    code, out, err = run_cli(capsys, "train", "--serial", *TINY_FLAGS, "--run-dir", tmp_path / "run", *flags)
    assert code == 2 and message in err, err
    assert not (tmp_path / "run").exists()


def test_train_without_serial_points_to_the_service(capsys, tmp_path):
    code, out, err = run_cli(capsys, "train", *TINY_FLAGS, "--run-dir", tmp_path / "run")
    assert code == 2 and "give --serial" in err and "bicnet up" in err, err


@pytest.mark.parametrize("name, message", [
    ("garbage.pt", r"cannot be (loaded|read)"),
    ("truncated.pt", r"cannot be (loaded|read)"),
    ("plain.pt", r"not a bicnet checkpoint"),
    ("ind.pt", r"is of model 'ind', expected 'bicnet'"),
])
def test_train_resume_refuses_bad_checkpoints(capsys, tmp_path, bad_checkpoints, name, message):
    path = bad_checkpoints / name
    code, out, err = run_cli(capsys, "train", "--serial", *TINY_FLAGS, "--model", "bicnet", "--steps", "64",
                             "--run-dir", tmp_path / "run", "--resume", path)
    assert code == 2
    assert err.startswith("bicnet train: error: checkpoint ")
    assert str(path) in err and re.search(message, err), err
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()  # a refused resume writes nothing


@pytest.mark.parametrize("name, message", [
    ("garbage.pt", r"cannot be (loaded|read)"),
    ("truncated.pt", r"cannot be (loaded|read)"),
    ("plain.pt", r"not a bicnet checkpoint"),
])
def test_eval_refuses_bad_checkpoints(capsys, bad_checkpoints, name, message):
    path = bad_checkpoints / name
    code, out, err = run_cli(capsys, "eval", "--checkpoint", path, "--episodes", "2")
    assert code == 2
    assert err.startswith("bicnet eval: error: checkpoint ")
    assert str(path) in err and re.search(message, err), err


def test_train_resume_refuses_a_checkpoint_of_other_networks(capsys, tmp_path, bad_checkpoints):
    """Same model, other hidden size: a clear message naming the difference, not a size-mismatch traceback."""
    trainer = SerialTrainer(tiny_cfg(tmp_path / "h16", hidden=16))
    save_checkpoint(tmp_path / "h16.pt", checkpoint_payload(trainer))
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.toml").write_text("# the run's own config\n")
    code, out, err = run_cli(capsys, "train", "--serial", *TINY_FLAGS, "--hidden", "32", "--steps", "64",
                             "--run-dir", tmp_path / "run", "--resume", tmp_path / "h16.pt")
    assert code == 2
    assert "does not fit" in err and "hidden 16 (this run: 32)" in err, err
    assert (tmp_path / "run" / "config.toml").read_text() == "# the run's own config\n"  # left alone


def test_train_resume_refuses_a_checkpoint_of_another_n_step(capsys, tmp_path):
    """Its replay holds one-step entries: mixing them with three-step ones would bootstrap them wrongly."""
    save_checkpoint(tmp_path / "n1.pt", checkpoint_payload(SerialTrainer(tiny_cfg(tmp_path / "n1", hidden=16,
                                                                                   n_step=1))))
    code, out, err = run_cli(capsys, "train", "--serial", *TINY_FLAGS, "--n-step", "3", "--steps", "64",
                             "--run-dir", tmp_path / "run", "--resume", tmp_path / "n1.pt")
    assert code == 2
    assert "does not fit" in err and "n_step 1 (this run: 3)" in err, err


# ---------------------------------------------------------------------------- the commands end to end
@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """``bicnet train --serial`` of BiCNet on 3m_vs_1sz for 64 env steps: (run dir, exit code, stdout)."""
    run_dir = tmp_path_factory.mktemp("cli") / "run"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(["train", "--serial", *TINY_FLAGS, "--model", "bicnet", "--steps", "64",
                         "--run-dir", str(run_dir)])
    return run_dir, code, out.getvalue()


def test_train_command_writes_the_run(cli_run):
    run_dir, code, out = cli_run
    assert code == 0
    assert re.search(rf"^bicnet on 3m_vs_1sz: 64 env steps, {TINY_UPDATES} updates in \d+ s$", out, re.M), out
    assert f"look at the run again: the curve {run_dir / 'win_rate.png'}" in out
    for name in ("checkpoint.pt", "config.toml", "win_rate.png", "evaluations.json", BEST_POLICY, "test.json",
                 MACHINES):
        assert (run_dir / name).is_file(), name
    assert (run_dir / "win_rate.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    evaluations = json.loads((run_dir / "evaluations.json").read_text())
    assert [e["env_steps"] for e in evaluations] == [64]
    assert 0.0 <= evaluations[0]["win_rate"] <= 1.0
    assert {"q_bias", "mean_q", "mean_return", "near_threshold", "flip_share", "aim_shift", "saturated",
            "replay_won_share", "train_win_rate", "noise_flip_share", "noise_std"} <= set(evaluations[0]["diagnostics"])
    # and in the output
    assert re.search(r"evaluation at 64 env steps: win rate \d\.\d\d \(exploring (-|\d\.\d\d), actor \d\.\d\d\) "
                     r"\| Q ", out), out
    cfg = cfgmod.load_toml(run_dir / "config.toml")
    assert (cfg.model, cfg.scenario, cfg.hidden, cfg.num_envs, cfg.run_dir) == ("bicnet", "3m_vs_1sz", 16, 2,
                                                                                  str(run_dir))
    payload = load_checkpoint(run_dir / "checkpoint.pt", expect_model="bicnet")
    assert payload["config"] == cfgmod.to_dict(cfg)
    assert payload["state"]["env_steps"] == 64 and payload["state"]["learner"]["updates"] == TINY_UPDATES


def test_eval_runs_a_bicnet_checkpoint_on_another_team_size(capsys, cli_run):
    run_dir, code, _ = cli_run
    assert code == 0
    code, out, err = run_cli(capsys, "eval", "--checkpoint", run_dir / "checkpoint.pt", "--scenario", "5m_vs_5m",
                             "--episodes", "2", "--json")
    assert code == 0, err
    result = json.loads(out)
    assert (result["scenario"], result["model"], result["episodes"]) == ("5m_vs_5m", "bicnet", 2)
    assert result["wins"] in (0, 1, 2) and result["win_rate"] == result["wins"] / 2
    from bicnet.evaluation import play  # the bar: the built-in AI on exactly these games

    assert result["builtin_win_rate"] == play("5m_vs_5m", "builtin", 2, seed=0, frame_skip=2, max_steps=30).win_rate


def test_record_plays_a_checkpoints_greedy_policy_into_a_gif(capsys, cli_run, tmp_path):
    from PIL import Image

    from bicnet.evaluation import load_policy
    from combat.env import CombatEnv

    run_dir, code, _ = cli_run
    assert code == 0
    out = tmp_path / "learned.gif"
    code, stdout, err = run_cli(capsys, "record", "--checkpoint", run_dir / "checkpoint.pt", "--out", out,
                                "--max-steps", "40")
    assert code == 0, err
    line = re.search(r"3m_vs_1sz, policy bicnet from \S+, seed 0: (won|lost|ran out of steps) in (\d+) steps", stdout)
    assert line, stdout
    policy, cfg = load_policy(run_dir / "checkpoint.pt")  # the same greedy episode, unrecorded
    env = CombatEnv(cfg.scenario, 1, seed=0, frame_skip=cfg.frame_skip, max_steps=40, auto_reset=False)
    obs, alive = env.observe(), env.alive
    while not (r := env.step(policy.act(obs, alive))).done[0]:
        obs, alive = r.obs, r.alive
    assert int(r.length[0]) == int(line.group(2))
    with Image.open(out) as im:
        assert im.n_frames == int(line.group(2)) + 1


def test_a_checkpoint_with_a_policy_average_delivers_the_average(tmp_path):
    """eval and record play the run's policy average, not the last actor; the serial trainer's
    evaluations played it too."""
    from bicnet.evaluation import load_policy

    trainer = train(tiny_cfg(tmp_path, policy_average=0.05), steps=64, progress=False)
    policy, cfg = load_policy(tmp_path / "checkpoint.pt")
    assert cfg == trainer.cfg and cfg.policy_average  # the run's own config; a plain actor network holds the average
    delivered = params_of(policy.network)
    assert all(torch.equal(p, q) for p, q in zip(delivered, params_of(trainer.learner.actor_average), strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(delivered, params_of(trainer.learner.actor), strict=True))
    env = trainer.env  # the same weights (exact, above) in another module instance: equal within float32 rounding
    assert_float32_close(policy.act(env.observe(), env.alive), trainer.learner.act(env.observe(), env.alive,
                                                                                    policy=True))


def test_the_average_restarts_from_the_actor_only_where_the_actor_wins_by_the_margin(tmp_path):
    """average_restart: the actor plays the evaluation's games beside the average; short of the margin the
    average is left as it was, at the margin it becomes the actor, and the entry says what was measured."""
    from experiments.train import _the_actor_beside_the_average

    trainer = SerialTrainer(tiny_cfg(tmp_path, policy_average=0.05, average_restart=0.5, policy_choice="average"))
    for _ in range(25):
        trainer.step()
    average = [p.clone() for p in params_of(trainer.learner.actor_average)]
    assert not all(torch.equal(p, q) for p, q in zip(average, params_of(trainer.learner.actor), strict=True))
    actor_win, _ = evaluate_with_tactics(trainer.learner.exploring, trainer.cfg, trainer.cfg.eval_episodes)
    # the average's win rate as if measured: just short of the margin below the actor's, then past it
    short, _ = _the_actor_beside_the_average(trainer, actor_win - 0.49)
    assert short == {"average_win_rate": actor_win - 0.49, "actor_win_rate": actor_win, "average_restarted": False,
                     "actor_rolled_back": False, "delivered": "average"}
    assert all(torch.equal(p, q) for p, q in zip(params_of(trainer.learner.actor_average), average, strict=True))
    restart, tactics = _the_actor_beside_the_average(trainer, actor_win - 0.51)
    assert restart["average_restarted"] and tactics is not None
    from bicnet.report import evaluation_line
    assert f"actor {actor_win:.2f}: the average restarts from it" in evaluation_line(
        {"env_steps": 50, "win_rate": actor_win, **restart})
    assert all(torch.equal(p, q) for p, q in zip(params_of(trainer.learner.actor_average),
                                                  params_of(trainer.learner.actor), strict=True))
    trainer.step()  # and it goes on averaging from there
    assert not all(torch.equal(p, q) for p, q in zip(params_of(trainer.learner.actor_average),
                                                      params_of(trainer.learner.actor), strict=True))
    off = SerialTrainer(tiny_cfg(tmp_path / "off", policy_average=0.05, policy_choice="average", actor_rollback=0.0))
    assert _the_actor_beside_the_average(off, -1.0) == ({}, None)  # neither option: the actor plays no extra games


def test_the_actor_rolls_back_to_the_average_only_where_the_average_wins_by_the_margin(tmp_path):
    """actor_rollback: short of the margin the actor is left as it was; at it the actor becomes the average
    (the average untouched), and both learn on from there."""
    from bicnet.report import evaluation_line
    from experiments.train import _the_actor_beside_the_average

    trainer = SerialTrainer(tiny_cfg(tmp_path, policy_average=0.05, actor_rollback=0.5, policy_choice="better"))
    for _ in range(25):
        trainer.step()
    learner = trainer.learner
    actor, average = ([p.clone() for p in params_of(net)] for net in (learner.actor, learner.actor_average))
    assert not same_weights(actor, average)
    actor_win, _ = evaluate_with_tactics(learner.exploring, trainer.cfg, trainer.cfg.eval_episodes)
    short, _ = _the_actor_beside_the_average(trainer, actor_win + 0.49)
    assert not short["actor_rolled_back"] and short["delivered"] == "average"
    assert same_weights(learner.actor, actor)
    # off the schedule (the evaluation at a Ctrl-C) nothing is restarted: the resumed run trains as an unstopped one
    stop, _ = _the_actor_beside_the_average(trainer, actor_win + 0.51, restarts=False)
    assert not stop["actor_rolled_back"] and stop["delivered"] == "average" and same_weights(learner.actor, actor)
    back, _ = _the_actor_beside_the_average(trainer, actor_win + 0.51)
    assert back["actor_rolled_back"] and back["delivered"] == "average" and not back["average_restarted"]
    assert f"actor {actor_win:.2f}: it restarts from the average" in evaluation_line(
        {"env_steps": 50, "win_rate": actor_win + 0.51, **back})
    assert same_weights(learner.actor, average)
    assert same_weights(learner.actor_average, average)
    trainer.step()  # the actor learns on from the average
    assert not same_weights(learner.actor, average)
    with pytest.raises(ValueError, match="actor_rollback 0.2 needs a policy average"):
        cfgmod.from_dict({"policy_average": 0.0, "actor_rollback": 0.2})


def test_with_rollback_to_best_the_actor_restarts_from_the_better_of_the_best_kept_and_the_average(tmp_path):
    """rollback_to "best" (hypothesis 30): where the best kept policy won more than the average, the actor
    restarts from it once it out-wins the actor by the margin; where the average won more, from the average;
    short of the margin, from neither. The average and the kept policy are untouched."""
    from bicnet.report import evaluation_line
    from experiments.train import _the_actor_beside_the_average

    trainer = SerialTrainer(tiny_cfg(tmp_path, policy_average=0.05, actor_rollback=0.5, policy_choice="better",
                                     rollback_to="best"))
    for _ in range(25):
        trainer.step()
    learner, best = trainer.learner, trainer.best
    kept = learner.actor_target  # an actor unlike the actor and the average, offered as the best kept
    best.offer(0.0, trainer.env_steps, trainer.cfg, kept)
    kept_weights, average = params_of(kept), params_of(learner.actor_average)
    actor = params_of(learner.actor)
    assert not same_weights(kept_weights, actor) and not same_weights(average, actor)

    def actor_win() -> float:
        return evaluate_with_tactics(learner.exploring, trainer.cfg, trainer.cfg.eval_episodes)[0]

    won = actor_win()
    best.record["win_rate"] = won + 0.49  # short of the margin, the average lower still
    short, _ = _the_actor_beside_the_average(trainer, won + 0.2)
    assert not short["actor_rolled_back"] and "rolled_back_to" not in short and same_weights(learner.actor, actor)
    best.record["win_rate"] = won + 0.6  # the kept policy won more than the average, by the margin
    back, _ = _the_actor_beside_the_average(trainer, won + 0.51)
    assert back["actor_rolled_back"] and back["rolled_back_to"] == "best" and back["delivered"] == "average"
    assert same_weights(learner.actor, kept_weights) and same_weights(learner.actor_average, average)
    assert f"actor {won:.2f}: it restarts from the best policy kept" in evaluation_line(
        {"env_steps": 50, "win_rate": won + 0.51, **back})
    won = actor_win()  # the kept policy's, now
    best.record["win_rate"] = won + 0.3  # the average won more than the kept policy: the actor takes the average
    to_average, _ = _the_actor_beside_the_average(trainer, won + 0.5)
    assert to_average["actor_rolled_back"] and to_average["rolled_back_to"] == "average"
    assert same_weights(learner.actor, average)
    assert_same(best.weights, {k: v.detach().clone() for k, v in kept.state_dict().items()})  # the kept one as it was
    with pytest.raises(ValueError, match="rollback_to 'best' needs the best policy kept"):
        tiny_cfg(tmp_path, rollback_to="best", keep_best=False)
    with pytest.raises(ValueError, match="rollback_to"):
        tiny_cfg(tmp_path, rollback_to="newest")


def test_the_runs_last_evaluation_restarts_nothing_so_the_final_policy_is_the_one_it_evaluated(tmp_path):
    """A rollback asked at the run's last evaluation is not made (nothing trains after it, and the service's
    learner has stopped by then): the final test plays the policy that evaluation measured, not the best kept
    one an actor rolled back to (a run of hypothesis 30 ended on its best that way). Earlier ones are made."""
    cfg = tiny_cfg(tmp_path, policy_average=0.05, actor_rollback=0.2, rollback_to="best", eval_every=32,
                   total_steps=64)
    trainer = SerialTrainer(cfg)
    trainer.best.offer(2.0, 0, cfg, trainer.learner.actor_target)  # a kept policy no evaluation can match
    for _ in iterate(trainer, tmp_path, cfg.total_steps):
        pass
    assert [e["actor_rolled_back"] for e in trainer.evaluations] == [True, False]
    # beside, the critic's view of that kept policy against the actor, measured before the rollback
    assert all(isinstance(e["diagnostics"]["best_q_gain"], float) for e in trainer.evaluations)
    actor_after = params_of(trainer.learner.actor)
    assert not same_weights(actor_after, list(trainer.best.weights[name] for name, _ in
                                              trainer.learner.actor.named_parameters()))


def test_with_policy_choice_better_the_run_delivers_whichever_won_more_and_a_checkpoint_keeps_it(tmp_path):
    from bicnet.evaluation import load_policy
    from experiments.train import _the_actor_beside_the_average

    trainer = SerialTrainer(tiny_cfg(tmp_path, policy_average=0.05, policy_choice="better"))
    for _ in range(25):
        trainer.step()
    learner = trainer.learner
    actor_win, _ = evaluate_with_tactics(learner.exploring, trainer.cfg, trainer.cfg.eval_episodes)
    record, _ = _the_actor_beside_the_average(trainer, actor_win)  # a tie: the average stays
    assert record["delivered"] == "average" and learner.policy is learner.actor_average
    record, tactics = _the_actor_beside_the_average(trainer, actor_win - 0.01)
    assert record["delivered"] == "actor" and not record["average_restarted"] and tactics is not None
    assert learner.policy is learner.actor and learner.actor_average is not None  # the average goes on
    save_checkpoint(tmp_path / "c.pt", checkpoint_payload(trainer))
    delivered = params_of(load_policy(tmp_path / "c.pt")[0].network)
    assert all(torch.equal(p, q) for p, q in zip(delivered, params_of(learner.actor), strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(delivered, params_of(learner.actor_average), strict=True))


@pytest.mark.parametrize("field", ["average_restart", "average_anchor"])
def test_what_works_on_the_policy_average_needs_one(field):
    with pytest.raises(ValueError, match=f"{field} 0.2 needs a policy average"):
        cfgmod.from_dict({"policy_average": 0.0, field: 0.2})
    with pytest.raises(ValueError, match=f"{field} must be"):
        cfgmod.from_dict({field: -0.1})


def test_a_run_keeps_the_policy_of_its_best_evaluation(tmp_path):
    """A worse evaluation leaves best_policy.pt alone, a tie or a better one replaces it; what it
    holds is the delivered policy (the average) of that moment, which ``bicnet eval`` plays."""
    from bicnet.evaluation import load_policy

    trainer = SerialTrainer(tiny_cfg(tmp_path, policy_average=0.05))
    path = tmp_path / BEST_POLICY

    def advance(steps):
        for _ in range(steps):
            trainer.step()
        return [p.clone() for p in params_of(trainer.learner.policy)]

    def kept():
        return params_of(load_policy(path)[0].network)

    best = BestPolicy(path)

    def offer(win_rate):
        return best.offer(win_rate, trainer.env_steps, trainer.cfg, trainer.learner.policy)

    at_first = advance(20)
    assert offer(0.5) and best.record == {"env_steps": 40, "win_rate": 0.5}
    assert all(torch.equal(p, q) for p, q in zip(kept(), at_first, strict=True))
    later = advance(5)
    assert not all(torch.equal(p, q) for p, q in zip(later, at_first, strict=True))  # it learned meanwhile
    assert not offer(0.3) and best.record == {"env_steps": 40, "win_rate": 0.5}  # worse: kept as it was
    assert all(torch.equal(p, q) for p, q in zip(kept(), at_first, strict=True))
    assert offer(0.5) and best.record == {"env_steps": 50, "win_rate": 0.5}  # a tie: the longer-trained policy
    assert all(torch.equal(p, q) for p, q in zip(kept(), later, strict=True))
    saved = load_checkpoint(path)
    assert (saved["kind"], saved["env_steps"], saved["win_rate"]) == ("policy", 50, 0.5)
    # a resume into another run directory writes the file there again, from the checkpoint's state
    moved = BestPolicy(tmp_path / "elsewhere" / BEST_POLICY)
    moved.load_state_dict(load_checkpoint_roundtrip(best.state_dict(), tmp_path / "state.pt"), trainer.cfg)
    assert moved.record == best.record
    # weights copied through a file, no arithmetic: bit for bit on any machine
    assert all(torch.equal(p, q) for p, q in zip(params_of(load_policy(moved.path)[0].network), later, strict=True))


def test_the_best_and_the_final_policy_are_tested_on_held_out_games(tmp_path):
    from bicnet.evaluation import play

    trainer = SerialTrainer(tiny_cfg(tmp_path, test_episodes=3))
    for _ in range(20):
        trainer.step()
    best = BestPolicy(tmp_path / BEST_POLICY)
    best.offer(1.0, trainer.env_steps, trainer.cfg, trainer.learner.policy)
    for _ in range(10):
        trainer.step()
    final = {"env_steps": trainer.env_steps, "win_rate": 0.25}
    result = held_out_test(trainer.cfg, trainer.learner.delivered, final, best, tmp_path)
    assert json.loads((tmp_path / "test.json").read_text()) == result
    assert (result["episodes"], result["seed"]) == (3, TEST_SEED)
    assert result["final"]["env_steps"] == 60 and result["final"]["evaluation_win_rate"] == 0.25
    assert result["best"]["env_steps"] == 40 and result["best"]["evaluation_win_rate"] == 1.0
    cfg = trainer.cfg
    assert result["final"]["test_win_rate"] == evaluate_policy(trainer.learner.delivered, cfg, 3, seed=TEST_SEED)
    from bicnet.evaluation import load_policy

    best = load_policy(tmp_path / BEST_POLICY)[0]
    assert result["best"]["test_win_rate"] == evaluate_policy(best, cfg, 3, seed=TEST_SEED)
    # the bar on those same games: the built-in AI playing our side
    builtin = play(cfg.scenario, "builtin", 3, seed=TEST_SEED, frame_skip=cfg.frame_skip, max_steps=cfg.max_steps)
    assert result["builtin_win_rate"] == builtin.win_rate


def test_train_reports_the_held_out_test_and_refuses_to_resume_from_a_policy(capsys, cli_run, tmp_path):
    run_dir, code, out = cli_run
    assert code == 0
    test = json.loads((run_dir / "test.json").read_text())
    assert test["episodes"] == 4 and test["best"]["env_steps"] == test["final"]["env_steps"] == 64
    assert_summary(out, test, run_dir / BEST_POLICY)
    code, out, err = run_cli(capsys, "train", "--serial", *TINY_FLAGS, "--steps", "96", "--run-dir", tmp_path / "on",
                             "--resume", run_dir / BEST_POLICY)
    assert code == 2
    assert "holds a policy alone" in err and "resume from the run's checkpoint.pt" in err, err
    assert not (tmp_path / "on").exists()


def load_checkpoint_roundtrip(state, path):
    save_checkpoint(path, {"model": "bicnet", "config": {}, "state": state})
    return load_checkpoint(path)["state"]


def test_the_built_in_ai_bar_is_played_on_the_evaluations_own_games():
    from bicnet.evaluation import EVAL_SEED, builtin_win_rate, play

    cfg = cfgmod.from_dict({"scenario": "5m_vs_5m", "frame_skip": 2, "max_steps": 800})
    bar = builtin_win_rate(cfg, 20)
    assert 0.0 < bar < 1.0  # a real bar on 5m_vs_5m (0.826 over 10,000 games)
    assert bar == play("5m_vs_5m", "builtin", 20, seed=EVAL_SEED).win_rate
    assert builtin_win_rate(cfg, 20, seed=5) == play("5m_vs_5m", "builtin", 20, seed=5).win_rate


def test_no_keep_best_keeps_and_tests_nothing(tmp_path):
    trainer = train(tiny_cfg(tmp_path, keep_best=False), steps=32, progress=False)
    assert trainer.best.record is None and trainer.test is None and len(trainer.evaluations) == 1
    assert not (tmp_path / BEST_POLICY).exists() and not (tmp_path / "test.json").exists()


def params_of(module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


@pytest.fixture(scope="module")
def fc_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("fc")
    trainer = SerialTrainer(tiny_cfg(root, model="fc", max_steps=30))
    return save_checkpoint(root / "fc.pt", checkpoint_payload(trainer))


def test_eval_runs_an_fc_checkpoint_on_its_own_team(capsys, fc_checkpoint):
    code, out, err = run_cli(capsys, "eval", "--checkpoint", fc_checkpoint, "--episodes", "2", "--json")
    assert code == 0, err
    assert json.loads(out)["scenario"] == "3m_vs_1sz"


def test_eval_refuses_an_fc_checkpoint_on_another_team_size(capsys, fc_checkpoint):
    code, out, err = run_cli(capsys, "eval", "--checkpoint", fc_checkpoint, "--scenario", "5m_vs_5m",
                             "--episodes", "2")
    assert code == 2
    assert err.startswith("bicnet eval: error: ")
    assert "fc" in err and "3m_vs_1sz" in err and "5m_vs_5m" in err, err


# ---------------------------------------------------------------------------- it learns, and keeps it
TAKE_OFF_BY = 28_000  # the first evaluation at or above KEEP must come by here
KEEP, KEEP_EVALUATIONS = 0.8, 3  # ... and the three after it (12,000 env steps, where the falls measured came) ...
COLLAPSE = 0.3  # ... never fall to this (the measured collapses went to 0.01-0.3), and the last is back at KEEP


@pytest.mark.learning
@pytest.mark.slow(230)
def test_bicnet_learns_to_kite_the_super_zergling_and_its_final_policy_keeps_it(tmp_path):
    """The default config on 3m_vs_1sz: the greedy policy goes from losing every game to winning
    nearly all of them, where random actions and the plain scripts win none (random: 0.00 over 306
    games; `bicnet eval --table easy`: 0.00); winning needs kiting. Then the *final* policy keeps it
    (issue 18): none of the three evaluations after the first at or above 0.8 (12,000 env steps, about
    6,000 updates later) falls to 0.3 or under, the last of them is back at 0.8 or above, and the final
    policy wins at least 0.8 of the held-out games.

    Measured (evaluations of 100 games every 4,000 steps; docs/results/issue18-grid/; the test's budget is the
    grid's 40,000, so on one machine it plays the grid's run): the default (hypothesis 31: three-step returns,
    twice the updates per env step, the better of the actor and its average delivered, the actor rolled back to
    the average where the average wins by 0.2) passes on each of the grid's ten seeds, the first evaluation at
    0.8 coming at 8k-24k; seed 2, one of the two first to take off, keeps it short: 0.00, **1.00** (8k), 1.00, 1.00,
    1.00 (20k); seed 0 0.00, 0.00, 0.01, 0.53, **1.00** (20k), 1.00, 1.00, 0.99. Under the default before it
    (hypothesis 28, one-step returns) seed 0 went 0.00, **0.89** (8k), 0.72, 0.78, 0.94; without the rollback
    (hypothesis 25) the same to 20k, then 0.76 and 0.09 at 28k; the default before the policy average (the actor
    itself, `bicnet` in the grid) 0.00, 0.16, 0.00, 0.63, **0.88** (20k), then **0.01** at 24k: the collapse this
    test fails on. The step at which DDPG takes off is sensitive to float rounding (a change that only reordered
    the actor's backward pass moved it by 4,000 steps), so the budget leaves room to reach 0.8 (``TAKE_OFF_BY``).
    """
    cfg = cfgmod.from_dict({"scenario": "3m_vs_1sz", "total_steps": TAKE_OFF_BY + 4_000 * KEEP_EVALUATIONS,
                            "eval_every": 4_000, "checkpoint_every": 100_000, "eval_episodes": 100,
                            "test_episodes": 100, "seed": 2, "run_dir": str(tmp_path)})
    assert cfg.policy_average > 0 and cfg.actor_rollback > 0 and cfg.n_step == 3  # the default's average, rollback
    trainer = SerialTrainer(cfg)
    untrained = evaluate_policy(trainer.learner.delivered, cfg, 100)
    rates, took_off = [], None
    for _, evaluation in iterate(trainer, tmp_path, cfg.total_steps):  # the serial trainer's own loop
        if evaluation is None:
            continue
        rates.append(evaluation["win_rate"])
        if took_off is None and evaluation["win_rate"] >= KEEP:
            took_off = len(rates) - 1
        if took_off is None and trainer.env_steps >= TAKE_OFF_BY:
            break
        if took_off is not None and len(rates) - 1 - took_off == KEEP_EVALUATIONS:
            break
    assert untrained == 0.0
    assert took_off is not None, f"no evaluation reached {KEEP} by {TAKE_OFF_BY:,} env steps: {rates}"
    after = rates[took_off + 1:]
    assert len(after) == KEEP_EVALUATIONS and min(after) > COLLAPSE and after[-1] >= KEEP, rates
    assert [e["env_steps"] for e in trainer.evaluations] == list(range(4_000, trainer.env_steps + 1, 4_000))
    # the default's updates per batched step from 1,000 stored entries on; a combat just reset stores its
    # n-step entries sooner, so learning may start up to n - 2 steps before default_updates counts
    fewest = default_updates(trainer.env_steps, cfg.num_envs, cfg.learning_starts)
    assert trainer.learner.updates % cfg.updates_per_step == 0
    assert fewest <= trainer.learner.updates < fewest + cfg.updates_per_step * (cfg.n_step - 1)
    test = held_out_test(cfg, trainer.learner.delivered, trainer.evaluations[-1], trainer.best, tmp_path)
    assert test["final"]["test_win_rate"] >= KEEP, test  # the final policy, on games it was not chosen on


@pytest.mark.slow(4)
def test_learning_rates_decay_linearly_to_lr_final(tmp_path):
    cfg = tiny_cfg(tmp_path, lr_final=0.25, total_steps=64)
    trainer = train(cfg, steps=32, progress=False)  # half-way: 1 - 0.75 / 2 of the start
    assert trainer.learner.updates > 0
    assert trainer.learner.actor_opt.param_groups[0]["lr"] == pytest.approx(cfg.actor_lr * 0.625)
    assert trainer.learner.critic_opt.param_groups[0]["lr"] == pytest.approx(cfg.critic_lr * 0.625)
    trainer = train(cfg, steps=96, resume=str(tmp_path / "checkpoint.pt"), progress=False)  # past total_steps
    assert trainer.learner.actor_opt.param_groups[0]["lr"] == pytest.approx(cfg.actor_lr * 0.25)


def test_ctrl_c_stops_a_serial_run_with_its_policy_evaluated_kept_and_tested(tmp_path):
    """Ctrl-C: what was trained so far is evaluated, checkpointed and tested on held-out games, and
    the summary says how far the run got and how to resume it."""
    import signal
    import subprocess
    import sys
    import time

    run_dir = tmp_path / "run"
    argv = [sys.executable, "-m", "bicnet.cli", "train", "--serial", *TINY_FLAGS, "--steps", "1000000",
            "--run-dir", str(run_dir)]
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while not (run_dir / "config.toml").exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.2)
    time.sleep(3.0)  # it trains a while
    process.send_signal(signal.SIGINT)
    out, _ = process.communicate(timeout=120)
    assert process.returncode == 0, out
    payload = load_checkpoint(run_dir / "checkpoint.pt", expect_model="bicnet")
    steps = payload["state"]["env_steps"]
    assert steps > 0 and payload["state"]["evaluations"][-1]["env_steps"] == steps  # evaluated where it stopped
    assert re.search(rf"^bicnet on 3m_vs_1sz: stopped at {steps:,} of 1,000,000 env steps \(0%\)", out, re.M), out
    test = json.loads((run_dir / "test.json").read_text())
    assert test["final"]["env_steps"] == steps
    assert_summary(out, test, run_dir / BEST_POLICY)
    assert f"add --resume {run_dir / 'checkpoint.pt'} to the same command to resume" in out
