"""Reading the end-of-run summary (``bicnet.report``) back, for the tests of ``up`` and ``train``."""

import re
from pathlib import Path

import pytest


def assert_summary(out: str, test: dict, best_path: Path, prefix: str = "") -> None:
    """The summary in ``out`` has the best, final and built-in AI lines of ``test`` (a ``test.json``),
    in that order, and names ``best_path``, which exists."""
    n = test["episodes"]
    best = re.search(rf"{prefix}best policy: +win rate ([\d.]+) on {n} held-out games \(it scored ([\d.]+) in its "
                     rf"evaluation at ([\d,]+) env steps\) -> (\S+)", out)
    final = re.search(rf"{prefix}final policy: win rate ([\d.]+) on the same games \(([\d,]+) env steps\)", out)
    builtin = re.search(rf"{prefix}built-in AI: +win rate ([\d.]+) on the same games", out)
    assert best and final and builtin and best.start() < final.start() < builtin.start(), out
    assert float(best.group(1)) == pytest.approx(test["best"]["test_win_rate"], abs=0.005)
    assert float(best.group(2)) == pytest.approx(test["best"]["evaluation_win_rate"], abs=0.005)
    assert int(best.group(3).replace(",", "")) == test["best"]["env_steps"]
    assert Path(best.group(4)) == best_path and best_path.exists()
    assert float(final.group(1)) == pytest.approx(test["final"]["test_win_rate"], abs=0.005)
    assert int(final.group(2).replace(",", "")) == test["final"]["env_steps"]
    assert float(builtin.group(1)) == pytest.approx(test["builtin_win_rate"], abs=0.005)
