"""``bicnet eval`` and ``bicnet bench sim``: intervals, reproducibility, the CLI's text and JSON."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bicnet import cli
from bicnet.evaluation import play, wilson_interval
from experiments.evaluate import PAPER_RULES, mean_abs_difference


def test_wilson_interval_against_hand_computed_values():
    # p = 0.5, n = 100, z = 1.96: centre 0.5, half-width 1.96*sqrt(0.25/100 + 1.96²/40000)/(1 + 1.96²/100)
    low, high = wilson_interval(50, 100)
    assert low == pytest.approx(0.4038, abs=1e-4) and high == pytest.approx(0.5962, abs=1e-4)
    # All wins: the upper bound is 1 and the lower one n / (n + z²).
    low, high = wilson_interval(100, 100)
    assert high == 1.0 and low == pytest.approx(100 / (100 + 1.959964**2), abs=1e-6)
    assert wilson_interval(0, 100)[0] == 0.0


def test_a_win_rate_does_not_depend_on_the_batch_size():
    one = play("3m_vs_1zl", "closest", 6, seed=5, batch=1)
    many = play("3m_vs_1zl", "closest", 6, seed=5, batch=6)
    assert (one.wins, one.mean_length) == (many.wins, many.mean_length)


def test_hit_and_run_beats_the_zealot_that_plain_scripts_lose_to():
    assert play("3m_vs_1zl", "hit_and_run", 20).win_rate >= 0.9
    assert play("3m_vs_1zl", "closest", 20).win_rate <= 0.2


def test_mean_abs_difference_is_the_mean_over_the_paper_cells():
    results = [play("5m_vs_5m", p, 4) for p in ("builtin", "weakest")]
    expected = sum(abs(r.win_rate - PAPER_RULES["5m_vs_5m"][r.policy]) for r in results) / 2
    assert mean_abs_difference(results) == pytest.approx(expected)


def test_eval_prints_the_win_rate_with_its_interval(capsys):
    assert cli.main(["eval", "--scenario", "3m_vs_1sz", "--policy", "hit_and_run", "--episodes", "10"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("3m_vs_1sz, policy hit_and_run: win rate ") and "95% CI" in out


def test_eval_json_and_a_user_scenario_file(tmp_path, capsys):
    scenario = tmp_path / "duel.toml"
    scenario.write_text("""
name = "duel"
[map]
width = 320
height = 320
[[ours.groups]]
unit = "dragoon"
count = 1
x = 100
y = 160
[[enemy.groups]]
unit = "marine"
count = 1
x = 220
y = 160
""")
    assert cli.main(["eval", "--scenario", str(scenario), "--policy", "closest", "--episodes", "5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    # A Dragoon (100 HP, 80 shields, 20 explosive = 10 per hit on a Marine) beats one Marine every time.
    assert result["scenario"] == "duel" and result["episodes"] == 5 and result["win_rate"] == 1.0
    assert 0 <= result["ci_low"] <= result["win_rate"] <= result["ci_high"] <= 1


def test_eval_rejects_unknown_names_with_the_known_ones(capsys):
    assert cli.main(["eval", "--scenario", "6m_vs_6m"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario '6m_vs_6m'" in err and "5m_vs_5m" in err
    assert cli.main(["eval", "--policy", "smartest", "--episodes", "1"]) == 2
    assert "known policies: builtin" in capsys.readouterr().err


@pytest.mark.slow(5)
def test_rule_table_json_has_the_grid_and_the_difference(capsys):
    assert cli.main(["eval", "--table", "rule", "--episodes", "2", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    cells = {(r["scenario"], r["policy"]) for r in table["results"]}
    assert cells == {(s, p) for s in PAPER_RULES for p in ("builtin", "weakest", "closest")}
    diffs = [abs(r["win_rate"] - r["paper"]) for r in table["results"]]
    assert table["mean_abs_difference"] == pytest.approx(sum(diffs) / len(diffs))


def test_bench_sim_reports_speed_and_memory(capsys):
    args = ["bench", "sim", "--scenario", "5m_vs_5m", "--batch", "1", "--batch", "8", "--seconds", "0.05", "--json"]
    assert cli.main(args) == 0
    rows = json.loads(capsys.readouterr().out)["results"]
    assert [(r["scenario"], r["batch"]) for r in rows] == [("5m_vs_5m", 1), ("5m_vs_5m", 8)]
    for r in rows:
        assert r["env_steps_per_s"] > 0 and r["peak_mb"] > 0
        # 10 units, 2 frames of 1/23.81 s per step
        assert r["unit_game_seconds_per_s"] == pytest.approx(r["env_steps_per_s"] * 10 * 2 / (1000 / 42))


@pytest.mark.parametrize("name", ["4m_vs_2zl", "5m_vs_1u", "6m_vs_10z"])
def test_our_own_combats_are_lost_by_the_plain_scripts_and_won_by_kiting(name):
    """experiments/combats/README.md's claim, on 20 games each (measured on 100: kiting 1.00 / 0.99 / 0.76)."""
    path = str(Path(__file__).parents[1] / "experiments" / "combats" / f"{name}.toml")
    assert play(path, "builtin", 20).win_rate <= 0.1  # 0.00 of 100 when written; a game may go the other way
    assert play(path, "weakest", 20).win_rate <= 0.1  # on another CPU's rounding
    assert play(path, "hit_and_run", 20).win_rate >= 0.5
