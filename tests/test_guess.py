"""``bicnet guess``: short, bounded training runs on the guessing game and the command's output."""

import json
import math

import numpy as np
import pytest
import torch

from bicnet import guess, networks
from bicnet.algorithm import Learner
from bicnet.cli import main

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
    guess.train("ind", 3, updates=2, seed=0, settings=guess.Settings(threads=1, batch=8))
    assert torch.get_num_threads() == 2
    torch.set_num_threads(1)


def test_validation_returns_the_best_actor_seen():
    """With validation on, the returned actor scores the best validation reward of the run."""
    st = guess.Settings(batch=16, validate_every=5, validation_rounds=200)
    torch.manual_seed(0)
    policy = guess.train("ind", 3, updates=30, seed=0, settings=st)
    v = guess._Validator(policy.actor, 3, 200)
    assert v.check() >= v.best - 1e-9  # the restored weights are the best of the run, so re-checking matches


def test_gmezo_perturbs_the_critic_for_the_actor_objective_only():
    """The perturbation is on where the actions carry the actor's gradient, off for the regression."""
    torch.manual_seed(0)
    low, high = np.array([-4.0], np.float32), np.array([4.0], np.float32)
    actor = networks.make_actor("gmezo", 1, low, high, n_agents=3, hidden=8)
    critic = networks.make_critic("gmezo", 1, low, high, n_agents=3, hidden=8)
    learner = Learner(actor, critic, gamma=0.0)
    switch = guess._GMEZOSwitch(learner.critic)
    obs, alive = torch.randn(4, 3, 1), torch.ones(4, 3, dtype=torch.bool)
    actions = torch.rand(4, 3, 1) * 8 - 4
    clean = learner.critic(obs, actions, alive)
    learner.critic.perturb(1.0, torch.Generator().manual_seed(1))
    switch.active = True
    assert torch.equal(learner.critic(obs, actions, alive), clean)  # the regression: clean Q
    assert not torch.allclose(learner.critic(obs, actions.clone().requires_grad_(True), alive), clean)
    switch.active = False
    assert torch.equal(learner.critic(obs, actions.clone().requires_grad_(True), alive), clean)
    learner.critic.clear_perturbation()


@pytest.mark.parametrize("model", ["gmezo", "ind", "commnet"])
def test_every_rl_model_trains(model):
    policy = guess.train(model, 3, updates=3, seed=0, settings=guess.Settings(batch=8, validate_every=1))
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


@pytest.mark.parametrize("argv", [["guess", "--agents", "1"], ["guess", "--updates", "0"]])
def test_guess_rejects_bad_arguments(argv, capsys):
    assert main(argv) == 2
    assert "bicnet guess: error" in capsys.readouterr().err


def test_the_actor_rate_falls_with_the_team_beyond_five_agents():
    assert guess.actor_lr_for(3) == guess.actor_lr_for(5) == guess.DEFAULTS.actor_lr
    assert guess.actor_lr_for(10) == pytest.approx(guess.DEFAULTS.actor_lr / 2)
    assert guess.actor_lr_for(20) == pytest.approx(guess.DEFAULTS.actor_lr / 4)
