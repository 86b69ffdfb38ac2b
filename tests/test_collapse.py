"""Falls and stays of a grid's runs (experiments/collapse.py): what issue 18 counts as a collapse."""

from experiments.collapse import collapse_lines, falls_and_stays


def _evaluations(rates, flips=None, biases=None):
    return [{"env_steps": 4000 * (i + 1), "win_rate": rate,
             "diagnostics": {"flip_share": None if flips is None else flips[i],
                             "q_bias": None if biases is None else biases[i]}}
            for i, rate in enumerate(rates)]


def test_a_fall_is_a_loss_right_after_a_win_and_a_stay_two_wins_in_a_row():
    evaluations = _evaluations([0.0, 0.85, 0.30, 0.95, 0.80, 0.31, 0.90, 0.10])
    falls, stays = falls_and_stays(evaluations)
    assert [e["env_steps"] for e in falls] == [12000, 32000]  # 0.31 after 0.80 is neither
    assert [e["env_steps"] for e in stays] == [20000]
    assert falls_and_stays(_evaluations([0.79, 0.0, 1.0])) == ([], [])


def test_the_table_counts_falls_stays_finals_at_the_goal_and_the_medians_at_each():
    runs = [{"evaluations": _evaluations([1.0, 0.0, 1.0, 1.0], flips=[None, 0.5, 0.2, 0.1],
                                         biases=[0.0, 2.0, None, -1.0]), "test": {"final": 0.95}},
            {"evaluations": _evaluations([0.9, 0.2], flips=[None, 0.3], biases=[0.0, 1.0]), "test": {"final": 0.2}}]
    lines = collapse_lines([("3m_vs_1sz", "bicnet", runs), ("2m_vs_1sz", "bicnet", [])], lambda r: r["test"]["final"])
    rows = [line for line in lines if line.startswith("| 3m_vs_1sz")]
    assert len(rows) == 1 and not any(line.startswith("| 2m_vs_1sz") for line in lines)  # no results: no row
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[2:5] == ["1 of 2", "2", "1"]
    # flips at the falls 0.5 and 0.3, at the stay 0.1; Q bias at the falls 2.0 and 1.0, at the stay -1.0
    assert cells[5] == "- / -"  # no exploring win rate measured in these
    assert cells[6] == "0.40 (2) / 0.10 (1)" and cells[8] == "+1.50 (2) / -1.00 (1)"
    assert collapse_lines([("3m_vs_1sz", "bicnet", [{"test": {"final": 1.0}}])], lambda r: 1.0) == []
