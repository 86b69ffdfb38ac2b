"""Reading the end-of-run summary (``bicnet.report``) back, for the tests of ``up`` and ``train``."""

import re
from pathlib import Path

import pytest

# a rate printed with two decimals is within half its last digit of the true one (0.875 prints 0.88), and the
# float64 difference of the two may exceed that half by a rounding
PRINTED = 0.005 + 1e-9


def assert_summary(out: str, test: dict, best_path: Path, prefix: str = "") -> None:
    """The summary in ``out`` has the best, final and built-in AI lines of ``test`` (a ``test.json``),
    in that order, and names ``best_path``, which exists."""
    n = test["episodes"]
    best = re.search(rf"{prefix}best policy: +win rate ([\d.]+) on {n} held-out games \(it scored ([\d.]+) in its "
                     rf"evaluation at ([\d,]+) env steps\) -> (\S+)", out)
    final = re.search(rf"{prefix}final policy: win rate ([\d.]+) on the same games \(([\d,]+) env steps\)", out)
    builtin = re.search(rf"{prefix}built-in AI: +win rate ([\d.]+) on the same games", out)
    assert best and final and builtin and best.start() < final.start() < builtin.start(), out
    assert float(best.group(1)) == pytest.approx(test["best"]["test_win_rate"], abs=PRINTED)
    assert float(best.group(2)) == pytest.approx(test["best"]["evaluation_win_rate"], abs=PRINTED)
    assert int(best.group(3).replace(",", "")) == test["best"]["env_steps"]
    assert Path(best.group(4)) == best_path and best_path.exists()
    assert float(final.group(1)) == pytest.approx(test["final"]["test_win_rate"], abs=PRINTED)
    assert int(final.group(2).replace(",", "")) == test["final"]["env_steps"]
    assert float(builtin.group(1)) == pytest.approx(test["builtin_win_rate"], abs=PRINTED)
