"""experiments/noise_probe.py: a policy's games greedy and with the training's noise on its entries."""

import json

import numpy as np
from test_train import tiny_cfg

from bicnet.checkpoint import save_checkpoint
from bicnet.evaluation import evaluate_policy
from experiments import noise_probe
from experiments.train import SerialTrainer, checkpoint_payload


def test_the_probe_plays_the_evaluations_games_greedy_and_with_noise_on_each_entry(tmp_path, capsys):
    trainer = SerialTrainer(tiny_cfg(tmp_path, scenario="2ds_2t_vs_1u", max_steps=40))
    for _ in range(3):
        trainer.step()
    path = save_checkpoint(tmp_path / "checkpoint.pt", checkpoint_payload(trainer))
    result = noise_probe.probe(str(path), sigma=0.3, episodes=6)
    ways = result["ways"]
    assert list(ways) == ["greedy", "noise on all", "noise on act", "noise on angle", "noise on distance",
                          "noise on mode"]
    # no noise is the evaluation itself: the same games and the same policy's actions (the noise adds exactly 0),
    # and a win rate is a count of won games over 6: exact on any CPU
    assert ways["greedy"]["win_rate"] == evaluate_policy(trainer.learner.delivered, trainer.cfg, 6)
    assert all(0.0 <= w["win_rate"] <= 1.0 and w["loads"] is not None for w in ways.values())
    entries = np.ones(4, np.float32)
    _, greedy = noise_probe.play_with_noise(trainer.learner.delivered, trainer.cfg, 0 * entries, 0.3, 6)
    _, noisy = noise_probe.play_with_noise(trainer.learner.delivered, trainer.cfg, entries, 0.3, 6)
    assert greedy != noisy  # the noise moved the games
    assert noise_probe.main([str(path), "--sigma", "0.3", "--episodes", "6", "--json"]) == 0
    # the same probe run again the same way on this machine: the same numbers
    assert json.loads(capsys.readouterr().out)["ways"]["greedy"] == ways["greedy"]
