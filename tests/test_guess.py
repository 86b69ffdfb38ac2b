"""``bicnet guess``: short, bounded training runs on the guessing game and the command's output."""

import copy
import json
import math
from dataclasses import asdict

import numpy as np
import pytest
import torch
from tolerances import assert_float32_close

from bicnet import networks
from bicnet.algorithm import Learner, ZeroOrderExploration
from bicnet.cli import main
from experiments import guess

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def references():
    """Test-set errors of guessing 0 and of guessing one's own number, by team size."""
    return {n: guess.reference_errors(n) for n in (3, 5)}


def test_reference_errors_match_the_analytic_ones(references):
    for n, (zero, own) in references.items():
        analytic = guess.analytic_errors(n)
        assert zero == pytest.approx(analytic["zero_guess"], rel=0.03)
        assert own == pytest.approx(analytic["own_number"], rel=0.03)


@pytest.fixture(scope="module")
def bicnet_3():
    """A short BiCNet run (~15 s, default settings) on 3 agents."""
    return guess.train("bicnet", 3, updates=1200, seed=0)


@pytest.mark.slow(52)
def test_bicnet_learns_far_better_than_a_zero_guess(references, bicnet_3):
    """The short run beats guessing 0 by a wide margin, and guessing one's own number (the best an
    agent can do without communication) too: the agents communicate. Measured with 1,200 updates:
    0.044 / 0.20 (seeds 0 / 1) against 2.48 for guessing 0 and 2.03 for one's own number."""
    zero, own = references[3]
    mean, std = guess.evaluate(bicnet_3, 3)
    assert np.isfinite([mean, std]).all()
    assert mean < 0.15 * zero
    assert mean < 0.2 * own


def test_bicnet_middle_agent_learns_too(references, bicnet_3):
    """The middle agent's critic must see both halves of the team (the critic's MLP head on the
    Bi-RNN): its error is as far under the no-communication bound as the end agents'.
    Measured by position: 0.043, 0.044, 0.044 (seed 0); 0.21, 0.17, 0.22 (seed 1)."""
    _, own = references[3]
    env = guess._env(3, guess.TEST_STEPS, guess.TEST_SEED)
    obs = env.reset()
    with torch.no_grad():
        out = bicnet_3(torch.as_tensor(obs), torch.ones(obs.shape[:2], dtype=torch.bool))[..., 0]
    per_agent = np.abs(out.numpy() - env.targets).mean(0)
    assert per_agent.shape == (3,)
    assert per_agent.max() < 0.15 * own
    assert per_agent[1] < 2 * per_agent[[0, 2]].min()


@pytest.mark.slow(4)
def test_sl_mlp_reaches_its_analytic_optimum(references):
    """SL-MLP sees only its own number: its optimum is to guess it, error E|sum of the others|."""
    zero, own = references[5]
    policy = guess.train("sl_mlp", 5, updates=800, seed=0)
    mean, _ = guess.evaluate(policy, 5)
    assert mean == pytest.approx(own, rel=0.03)
    assert mean == pytest.approx(guess.analytic_errors(5)["own_number"], rel=0.04)
    assert mean < zero


def test_policy_speaks_raw_units():
    """GuessPolicy maps raw numbers to raw guesses, inside the env's action range."""
    policy = guess.train("sl_mlp", 4, updates=5, seed=0)
    out = policy(torch.full((2, 4, 1), 10.0), torch.ones(2, 4, dtype=torch.bool))
    assert out.shape == (2, 4, 1)
    bound = guess.ACTION_RANGE * guess.target_std(4)
    assert bound < 4 * 10  # inside the env's range of the sum
    assert out.abs().max() <= bound + 1e-4


def test_training_restores_torch_threads():
    torch.set_num_threads(2)
    guess.train("ind", 3, updates=2, seed=0, settings=guess.GuessSettings(threads=1, batch=8))
    assert torch.get_num_threads() == 2
    torch.set_num_threads(1)


def test_validation_returns_the_best_actor_seen():
    """With validation on, the returned actor scores the best validation reward of the run."""
    st = guess.GuessSettings(batch=16, validate_every=5, validation_rounds=200)
    torch.manual_seed(0)
    policy = guess.train("ind", 3, updates=30, seed=0, settings=st)
    v = guess._Validator(policy.actor, 3, 200)
    assert v.check() >= v.best - 1e-9  # the restored weights are the best of the run, so re-checking matches


def test_gmezo_perturbs_the_critic_for_the_actor_objective_only():
    """Learner.update regresses the clean Q and lets the actor climb the perturbed one."""
    torch.manual_seed(0)
    low, high = np.array([-4.0], np.float32), np.array([4.0], np.float32)

    def learner():
        torch.manual_seed(0)
        return Learner(networks.make_actor("gmezo", 1, low, high, n_agents=3, hidden=8),
                       networks.make_critic("gmezo", 1, low, high, n_agents=3, hidden=8), gamma=0.0)

    rs = np.random.default_rng(0)
    batch = {"obs": rs.normal(size=(4, 3, 1)).astype(np.float32), "action": rs.uniform(-4, 4, (4, 3, 1)).astype(
        np.float32), "reward": rs.normal(size=(4, 3)).astype(np.float32), "done": np.ones(4, bool),
        "alive": np.ones((4, 3), bool), "next_alive": np.ones((4, 3), bool)}
    batch["next_obs"] = batch["obs"]
    clean, noisy = learner(), learner()
    obs, actions, alive = (torch.as_tensor(batch[k]) for k in ("obs", "action", "alive"))
    q_clean = noisy.critic(obs, actions, alive)
    noisy.critic.perturb(1.0, torch.Generator().manual_seed(1))
    assert not torch.allclose(noisy.critic(obs, actions, alive), q_clean)  # the noise is on...
    with noisy.critic.perturbation(False):
        assert torch.equal(noisy.critic(obs, actions, alive), q_clean)  # ... and off where asked
    a, b = clean.update(batch), noisy.update(batch)
    assert a.critic_loss == b.critic_loss  # the regression saw the clean Q
    assert a.actor_loss != b.actor_loss  # the actor's objective the perturbed one
    assert not torch.allclose(noisy.critic(obs, actions, alive), clean.critic(obs, actions, alive))


def test_zero_order_steps_follow_the_rounds_return_and_resume_exactly():
    low, high = np.array([-4.0], np.float32), np.array([4.0], np.float32)
    critic = networks.make_critic("gmezo", 1, low, high, n_agents=3, hidden=8)
    zo = ZeroOrderExploration(critic, scale=0.1, lr=0.5, episodes_per_round=2, seed=0)
    weights = [w.clone() for w in critic.last_layer_weights()]
    zo.episode_finished(1.0)
    assert all(torch.equal(w, v) for w, v in zip(critic.last_layer_weights(), weights, strict=True))  # mid-round
    first = [u.clone() for u in zo.directions]
    zo.episode_finished(3.0)  # round mean 2.0 = the first baseline: a zero step, then a new direction
    assert all(torch.equal(w, v) for w, v in zip(critic.last_layer_weights(), weights, strict=True))
    assert not torch.equal(zo.directions[0], first[0])
    saved = copy.deepcopy(zo.state_dict())
    u = [d.clone() for d in zo.directions]
    zo.episode_finished(12.0)
    zo.episode_finished(12.0)  # mean 12 above the baseline 2 -> 3: w moves by 0.5 * 9 along u
    for w, v, d in zip(critic.last_layer_weights(), weights, u, strict=True):
        torch.testing.assert_close(w, v + 4.5 * d)
    after = [w.clone() for w in critic.last_layer_weights()]
    for w, v in zip(critic.last_layer_weights(), weights, strict=True):
        w.data.copy_(v)
    zo.load_state_dict(saved)
    zo.episode_finished(12.0)
    zo.episode_finished(12.0)
    assert all(torch.equal(w, v) for w, v in zip(critic.last_layer_weights(), after, strict=True))
    with pytest.raises(ValueError, match="needs GMEZO's critic"):
        ZeroOrderExploration(networks.make_critic("bicnet", 1, low, high, n_agents=3, hidden=8), scale=0.1, lr=0.1)


@pytest.mark.parametrize("model", ["gmezo", "ind", "commnet"])
def test_every_rl_model_trains(model):
    policy = guess.train(model, 3, updates=3, seed=0, settings=guess.GuessSettings(batch=8, validate_every=1))
    mean, std = guess.evaluate(policy, 3, test_steps=100)
    assert math.isfinite(mean) and math.isfinite(std)


def test_guess_json_through_the_cli(capsys):
    assert main(["guess", "--agents", "5", "--model", "sl_mlp", "--updates", "20", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"model", "agents", "mean_abs_error", "std_abs_error", "test_steps", "updates", "seconds",
                        "zero_guess_error", "own_number_error", "paper"}
    assert (out["model"], out["agents"], out["test_steps"], out["updates"]) == ("sl_mlp", 5, 10_000, 20)
    assert out["paper"] == [2.82, 2.38]
    assert out["mean_abs_error"] > 0 and out["std_abs_error"] > 0 and out["seconds"] > 0
    assert out["zero_guess_error"] > out["own_number_error"] > 0


def test_guess_json_without_a_paper_figure(capsys):
    assert main(["guess", "--agents", "3", "--model", "ind", "--updates", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["paper"] is None and out["agents"] == 3


@pytest.mark.parametrize("argv", [["guess", "--agents", "1"], ["guess", "--updates", "0"],
                                  ["guess", "--table", "--jobs", "0"], ["guess", "--jobs", "2"]])
def test_guess_rejects_bad_arguments(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "bicnet guess: error" in err and ("--jobs" in err) == ("--jobs" in argv)


def test_the_actor_rate_falls_with_the_team_beyond_five_agents():
    assert guess.actor_lr_for(3) == guess.actor_lr_for(5) == guess.DEFAULTS.actor_lr
    assert guess.actor_lr_for(10) == pytest.approx(guess.DEFAULTS.actor_lr / 2)
    assert guess.actor_lr_for(20) == pytest.approx(guess.DEFAULTS.actor_lr / 4)


def _png_size(path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


@pytest.fixture(scope="module")
def curved_runs():
    """Two short runs with validation every 100 updates: SL-MLP on 3 agents, IND on 4."""
    st = guess.GuessSettings(validation_rounds=200)
    return [guess.run_one("sl_mlp", 3, updates=300, progress=False, settings=st),
            guess.run_one("ind", 4, updates=200, progress=False, settings=guess.GuessSettings(batch=32))]


@pytest.mark.slow(4)
def test_a_run_records_its_validation_curve(curved_runs):
    """One point per validation play; the run learns along it, and the returned (best) policy's test
    error is that of the curve's best point, not of its last."""
    sl = curved_runs[0]
    assert [k for k, _ in sl.curve] == [100, 200, 300]
    errors = [e for _, e in sl.curve]
    assert all(math.isfinite(e) and e > 0 for e in errors)
    assert errors[-1] < errors[0]
    assert sl.mean_abs_error == pytest.approx(min(errors), rel=0.1)  # 200 validation rounds against 10,000
    assert sl.first_update_under(errors[0]) == 100
    assert sl.first_update_under(min(errors)) == sl.curve[errors.index(min(errors))][0]
    assert sl.first_update_under(min(errors) / 2) is None


def test_the_curves_plot_a_panel_per_team_size(curved_runs, tmp_path):
    one, two = tmp_path / "one.png", tmp_path / "two.png"
    guess.plot_curves(curved_runs[:1], one)
    guess.plot_curves(curved_runs, two)
    (w1, h1), (w2, h2) = _png_size(one), _png_size(two)
    assert h1 == h2 and w2 > 1.6 * w1


@pytest.mark.slow(4)
def test_guess_plot_and_curve_through_the_cli(capsys, tmp_path):
    path = tmp_path / "curve.png"
    assert main(["guess", "--agents", "5", "--model", "sl_mlp", "--updates", "200", "--plot", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"validation curve: {path}" in out and "validation never reached the paper's figure" in out
    assert _png_size(path)[0] > 200
    assert main(["guess", "--agents", "5", "--model", "sl_mlp", "--updates", "200", "--json"]) == 0
    curve = json.loads(capsys.readouterr().out)["curve"]
    assert [k for k, _ in curve] == [100, 200] and all(e > 0 for _, e in curve)
    # the paper's IND (13.92 on 5 agents) is worse than guessing 0: reached at the first validation
    assert main(["guess", "--agents", "5", "--model", "ind", "--updates", "100"]) == 0
    assert "validation first reached the paper's figure at update 100" in capsys.readouterr().out


@pytest.mark.parametrize("plot", ["curve.txt", "no/such/dir/curve.png"])
def test_guess_refuses_a_bad_plot_path_before_training(plot, capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(guess, "train", lambda *a, **k: pytest.fail("trained before checking --plot"))
    assert main(["guess", "--plot", str(tmp_path / plot)]) == 2
    err = capsys.readouterr().err
    assert "bicnet guess: error" in err and "--plot" in err


ADDITIVE = (0.6, 1.6)  # bounds on x2's weight over x1's in the message to agent 3 (trained: 0.71-0.95, fresh: 2.0-2.1)


def test_bicnet_messages_add_up_as_in_figure_5(bicnet_3, tmp_path):
    """The paper's Figure 5: agent 1's message to agent 2 grows with its number, and the message
    agents 1-2 pass to agent 3 is "additive", weighing both numbers alike. Measured on the 1,200-update
    fixture: 0.42 x1 (R² 0.999); 0.39 x1 + 0.37 x2 (R² 0.999) (seed 1: 0.46 x1 + 0.33 x2)."""
    one, two = guess.plot_messages(bicnet_3, tmp_path / "fig5.png")
    assert _png_size(tmp_path / "fig5.png")[0] > 500
    assert one.senders == 1 and len(one.coefficients) == 1 and one.coefficients[0] > 0
    assert one.r2 > 0.95 and one.variance_share > 0.5
    assert two.senders == 2 and len(two.coefficients) == 2 and min(two.coefficients) > 0
    assert ADDITIVE[0] < two.coefficients[1] / two.coefficients[0] < ADDITIVE[1]
    assert two.r2 > 0.9


def test_an_untrained_bicnet_does_not_add_up():
    """The same measure on fresh weights fails the test above: the untrained recurrent layer weighs
    the nearer agent twice as much (0.04 x1 + 0.08 x2 on seeds 0 and 1)."""
    torch.manual_seed(0)
    fresh = guess.train("bicnet", 3, updates=1, seed=0, settings=guess.GuessSettings(batch=8))
    two = guess.message_fits(fresh)[0][1]
    assert not ADDITIVE[0] < two.coefficients[1] / two.coefficients[0] < ADDITIVE[1]


@pytest.mark.slow(6)
def test_guess_messages_through_the_cli(capsys, tmp_path):
    path = tmp_path / "m.png"
    assert main(["guess", "--agents", "3", "--model", "bicnet", "--updates", "100", "--messages", str(path),
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [m["senders"] for m in out["messages"]] == [1, 2]
    assert [len(m["coefficients"]) for m in out["messages"]] == [1, 2]
    assert path.exists()


@pytest.mark.parametrize("argv", [["--model", "commnet"], ["--agents", "2"], ["--table"]])
def test_guess_messages_need_a_bicnet_chain_of_three(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(guess, "train", lambda *a, **k: pytest.fail("trained before checking --messages"))
    assert main(["guess", *argv, "--messages", str(tmp_path / "m.png")]) == 2
    assert "--messages draws what BiCNet's agents pass" in capsys.readouterr().err


@pytest.mark.slow(25)
def test_the_table_through_the_cli_on_two_processes_is_the_table_on_one_printed_and_drawn(capsys, tmp_path,
                                                                                          monkeypatch):
    """``bicnet guess --table --jobs 2``: child processes (spawned) give every cell, in the table's order,
    with the serial run's results; both tables are printed and the curves drawn, a panel per team size.
    (One table on two processes serves both: spawning them costs more than the cells' two updates.)"""
    parallel, table_results = [], guess.table_results
    monkeypatch.setattr(guess, "table_results", lambda **kw: parallel.extend(table_results(**kw)) or parallel)
    path = tmp_path / "table.png"
    assert main(["guess", "--table", "--updates", "2", "--jobs", "2", "--plot", str(path)]) == 0
    out = capsys.readouterr().out
    assert "ours / paper" in out and "Validation first at or under the paper's figure" in out
    assert f"validation curves: {path}" in out and "on 2 processes" in out
    width, height = _png_size(path)
    assert width > 2.5 * height  # one panel per team size, side by side

    serial = table_results(updates=2, jobs=1, progress=False)
    cells = [(m, n) for n in guess.TABLE_AGENTS for m in guess.TABLE_MODELS]
    assert [(r.model, r.agents) for r in parallel] == [(r.model, r.agents) for r in serial] == cells
    for one, two in zip(serial, parallel, strict=True):  # other processes: equal within float32 rounding
        a, b = asdict(one), asdict(two)
        for key in a.keys() - {"seconds", "mean_abs_error", "std_abs_error", "curve"}:
            assert b[key] == a[key], key  # model, team, steps, updates, the reference errors (numpy only)
        assert [k for k, _ in two.curve] == [k for k, _ in one.curve]
        assert_float32_close([e for _, e in two.curve], [e for _, e in one.curve])
        assert_float32_close([two.mean_abs_error, two.std_abs_error], [one.mean_abs_error, one.std_abs_error])
    assert len({r.mean_abs_error for r in serial}) == len(cells)  # 15 different runs, not one result 15 times
