"""``python -m experiments.critic_embedding``: the critic's last hidden layer over greedy play, embedded
in 2-D (the paper's Figure 4), from a real training checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_train import tiny_cfg

from bicnet.agent import build_env, build_learner, load_learner
from bicnet.checkpoint import save_checkpoint
from bicnet.config import TrainConfig
from experiments import critic_embedding
from experiments.train import SerialTrainer, checkpoint_payload, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.slow(8)
def test_the_embedding_of_a_trained_critic_is_drawn_with_its_extreme_states(tmp_path, capsys):
    # one-step returns: in this tiny run (64 steps) the default's three-step ones left the layer dead, which
    # t-SNE cannot embed (the next test)
    train(tiny_cfg(tmp_path / "run", n_step=1), steps=64, progress=False)
    checkpoint = str(tmp_path / "run" / "checkpoint.pt")
    learner, cfg, _ = load_learner(checkpoint)
    data = critic_embedding.collect(learner, cfg, 60)
    assert data["hidden"].shape == (len(data["q"]), cfg.hidden) and 0 < len(data["q"]) <= 60
    # the kept Q is the critic's own, for the policy's action, on those states
    assert data["frames"]["high"][0] == pytest.approx(float(data["q"].max()))
    assert data["frames"]["low"][0] == pytest.approx(float(data["q"].min()))
    assert data["frames"]["high"][1].size[0] > 0

    out, summary = tmp_path / "fig4.png", tmp_path / "fig4.json"
    assert critic_embedding.main([checkpoint, "--steps", "60", "--out", str(out), "--json", str(summary)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    got = json.loads(summary.read_text())
    assert got["states"] == len(data["q"]) and got["q_low"] <= got["q_mean"] <= got["q_high"]
    assert f"{out}: {got['states']:,} states" in capsys.readouterr().out


def test_the_hidden_vector_is_the_input_of_the_critics_output_layer():
    cfg = TrainConfig(scenario="3m_vs_1sz", hidden=8)
    learner = build_learner(cfg, build_env(cfg, 2, seed=0, stochastic_attack=False))
    layer = critic_embedding.final_layer(learner.critic)
    seen = []
    layer.register_forward_hook(lambda m, inputs, out: seen.append((inputs[0], out)))
    env = build_env(cfg, 2, seed=0, stochastic_attack=False)
    obs, alive = torch.as_tensor(env.observe()), torch.as_tensor(env.alive)
    q = learner.critic(obs, torch.as_tensor(learner.act(env.observe(), env.alive)), alive)
    hidden, out = seen[-1]
    assert hidden.shape == (2, 3, 8)
    # exact: one forward pass, the hooked layer's output is the very tensor the critic returns as Q
    np.testing.assert_array_equal(out.squeeze(-1).detach().numpy(), q.detach().numpy())


def test_a_team_of_several_unit_types_and_a_bad_step_count_are_refused(tmp_path, capsys):
    cfg = TrainConfig(scenario="2ds_2t_vs_1u", hidden=8)
    learner = build_learner(cfg, build_env(cfg, 1, seed=0, stochastic_attack=False))
    with pytest.raises(ValueError, match="output layers \\(one per unit type\\)"):
        critic_embedding.final_layer(learner.critic)
    assert critic_embedding.main(["whatever.pt", "--steps", "5"]) == 2
    assert "--steps must be at least 10" in capsys.readouterr().err


def test_a_layer_dead_on_every_state_is_refused_with_the_reason_not_embedded(tmp_path, capsys):
    trainer = SerialTrainer(tiny_cfg(tmp_path / "run"))
    with torch.no_grad():  # a critic of zeros: every hidden ReLU gives 0 on every state
        for p in trainer.learner.critic.parameters():
            p.zero_()
    checkpoint = str(save_checkpoint(tmp_path / "dead.pt", checkpoint_payload(trainer)))
    out = tmp_path / "fig4.png"
    assert critic_embedding.main([checkpoint, "--steps", "60", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "takes 1 distinct value(s) over 60 states" in err and "dead" in err, err
    assert not out.exists()
    with pytest.raises(ValueError, match="3 distinct value"):
        critic_embedding.embed(np.repeat(np.eye(3), 5, axis=0))
    assert critic_embedding.embed(np.random.default_rng(0).normal(size=(12, 4)), seed=0).shape == (12, 2)
