"""experiments/runs_table.py: finished runs become small JSON results and a Markdown table."""

from __future__ import annotations

import json

from experiments.runs_table import collect, table


def _run(root, variant, name, final, evaluations, finished=True):
    run = root / variant / name
    run.mkdir(parents=True)
    (run / "config.toml").write_text('scenario = "3m_vs_1sz"\nseed = 1\n')
    (run / "evaluations.json").write_text(json.dumps([{"env_steps": 4000 * (i + 1), "win_rate": w}
                                                      for i, w in enumerate(evaluations)]))
    (run / "checkpoint.pt").write_bytes(b"heavy")
    if finished:
        (run / "test.json").write_text(json.dumps({"final": {"test_win_rate": final}, "best": {"test_win_rate": 1.0}}))


def test_finished_runs_are_collected_without_checkpoints_and_tabled(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "results"
    _run(runs, "flip", "3m_vs_1sz-s1", 0.95, [0.0, 1.0])
    _run(runs, "flip", "3m_vs_1sz-s3", 0.25, [0.0, 0.5])
    _run(runs, "flip", "3m_vs_1sz-s4", 0.0, [0.0], finished=False)  # stopped: its curve, no held-out test
    written = collect(runs, out)
    assert sorted(p.name for p in written) == ["3m_vs_1sz-s1.json", "3m_vs_1sz-s3.json", "3m_vs_1sz-s4.json"]
    saved = json.loads(written[0].read_text())
    assert saved["seed"] == 1 and saved["config"]["scenario"] == "3m_vs_1sz" and "checkpoint" not in json.dumps(saved)
    text = table(out)
    assert "| flip | 3m_vs_1sz | 1 | 0.00 1.00 | 0.95 | 1.00 |" in text
    assert "| flip | 3m_vs_1sz | 4 | 0.00 | stopped at 4,000 | - |" in text
    assert "mean of 2 finished | final >= 0.9 on 1 of 2 | **0.60** |" in text  # the mean of 0.95 and 0.25
