"""``bicnet bench learner``: what it measures and how it reports it (the timings themselves are not tested)."""

from __future__ import annotations

import json

import pytest

from bicnet import cli
from experiments.bench import bench_learner

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_bench_learner_json_reports_the_three_costs_and_their_ratio(capsys):
    args = ["bench", "learner", "--scenario", "3m_vs_1sz", "--hidden", "8", "--infer-batch", "16", "--repeats", "3",
            "--json"]
    assert cli.main(args) == 0
    r = json.loads(capsys.readouterr().out)
    assert (r["model"], r["scenario"], r["hidden"], r["torch_threads"]) == ("bicnet", "3m_vs_1sz", 8, 1)
    assert (r["update_batch"], r["inference_batch"], r["repeats"]) == (32, 16, 3)
    for key in ("update_ms", "inference_ms", "sim_step_ms", "inference_over_sim_step"):
        assert r[key] > 0, key


def test_bench_learner_text_names_the_model_and_batch(capsys):
    assert cli.main(["bench", "learner", "--scenario", "3m_vs_1sz", "--model", "commnet", "--hidden", "8",
                     "--infer-batch", "8", "--repeats", "2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("commnet (hidden 8) on 3m_vs_1sz (1 torch thread, median of 2): update (batch 32)"), out
    assert "actor inference (B=8)" in out and "ratio" in out


def test_bench_learner_uses_the_training_configs_hidden_size_by_default():
    from bicnet.config import TrainConfig

    r = bench_learner("ind", "3m_vs_1sz", infer_batch=4, repeats=1)
    assert r["hidden"] == TrainConfig().hidden


@pytest.mark.parametrize("flag", ["--repeats", "--infer-batch", "--hidden", "--threads"])
def test_bench_learner_refuses_a_non_positive_setting(capsys, flag):
    assert cli.main(["bench", "learner", flag, "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bicnet bench: error: ") and f"{flag} must be a positive integer, got 0" in err, err
