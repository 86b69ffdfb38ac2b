"""Falls and stays of a grid's runs: how often a policy that wins loses it again (issue 18).

A *fall* is an evaluation at or under ``LOW`` right after one at or above ``HIGH`` (one evaluation
interval before); a *stay* is two evaluations in a row at or above ``HIGH``. Beside their counts, the
diagnostics measured at them (``bicnet/diagnostics.py``), as medians: what changed in the greedy
policy since the previous evaluation and how far the critic's Q of the greedy actions was from their
return. ``bicnet reproduce GRID --report`` puts the table in every grid's report.

    python -m experiments.collapse RUNS_DIR_OR_CHECKPOINT [...]

reads the runs' checkpoints (each checkpoint.pt under the folders named, or the files named) instead
(runs older than the ``train_win_rate`` diagnostic have their training episodes saved there) and prints,
per run and over all, the greedy against the exploring win rate at the falls and the stays.
"""

from __future__ import annotations

import statistics
import sys
from collections.abc import Callable
from pathlib import Path

HIGH, LOW = 0.80, 0.30
FINAL_GOAL = 0.9  # issue 18's target for the final policy
# (diagnostic, how the table names it)
MEASURED = (("train_win_rate", "exploring wins"), ("flip_share", "decisions flipped"),
            ("aim_shift", "aim moved (radii)"), ("q_bias", "Q bias"))


def falls_and_stays(evaluations: list[dict]) -> tuple[list[dict], list[dict]]:
    """The evaluations that are falls and those that are stays (see the module's docstring)."""
    falls, stays = [], []
    for before, now in zip(evaluations, evaluations[1:], strict=False):  # each with the one after it
        if before["win_rate"] >= HIGH:
            if now["win_rate"] <= LOW:
                falls.append(now)
            elif now["win_rate"] >= HIGH:
                stays.append(now)
    return falls, stays


def median_of(evaluations: list[dict], name: str) -> str:
    """The median of a diagnostic over ``evaluations`` where it was measured, with how many it was."""
    values = [e["diagnostics"][name] for e in evaluations if (e.get("diagnostics") or {}).get(name) is not None]
    if not values:
        return "-"
    return f"{statistics.median(values):+.2f} ({len(values)})" if name == "q_bias" else \
        f"{statistics.median(values):.2f} ({len(values)})"


def collapse_lines(rows: list[tuple[str, str, list[dict]]], final: Callable[[dict], float]) -> list[str]:
    """A Markdown section: per (combat, label, finished results) a row of finals at the goal (``final``:
    a result's held-out final win rate), falls, stays and the diagnostics at each. Nothing if no result
    has evaluations."""
    rows = [(combat, label, results) for combat, label, results in rows if results]
    if not any(r.get("evaluations") for _, _, results in rows for r in results):
        return []
    head = " | ".join(f"{title}: falls / stays" for _, title in MEASURED)
    lines = ["## Falls and stays", "",
             f"A *fall*: an evaluation at or under {LOW:.2f} right after one at or above {HIGH:.2f}; a *stay*: two "
             f"at or above {HIGH:.2f} in a row. Final at the goal: the held-out final win rate at or above "
             f"{FINAL_GOAL} (issue 18). The diagnostics (docs/training.md): their median at the falls and at the "
             "stays, over the evaluations where they were measured (how many in brackets).", "",
             f"| combat | model | final >= {FINAL_GOAL} | falls | stays | {head} |",
             "|---" * (5 + len(MEASURED)) + "|"]
    for combat, label, results in rows:
        falls, stays = [], []
        for result in results:
            f, s = falls_and_stays(result.get("evaluations") or [])
            falls += f
            stays += s
        at_goal = sum(final(r) >= FINAL_GOAL for r in results)
        measured = " | ".join(f"{median_of(falls, name)} / {median_of(stays, name)}" for name, _ in MEASURED)
        lines.append(f"| {combat} | {label} | {at_goal} of {len(results)} | {len(falls)} | {len(stays)} | {measured} |")
    return lines + [""]


def with_exploring_rates(evaluations: list[dict], episodes: list[dict]) -> list[dict]:
    """``evaluations`` with each one's ``train_win_rate`` filled in from the run's saved training
    episodes where the run did not measure it."""
    from bicnet.diagnostics import train_win_rate

    filled, since = [], 0
    for evaluation in evaluations:
        measured = dict(evaluation.get("diagnostics") or {})
        if measured.get("train_win_rate") is None:
            ended = [e for e in episodes if e["env_steps"] <= evaluation["env_steps"]]
            measured["train_win_rate"] = train_win_rate(ended, since)
        filled.append({**evaluation, "diagnostics": measured})
        since = evaluation["env_steps"]
    return filled


def main(argv: list[str]) -> int:
    from bicnet.checkpoint import load_checkpoint

    missing = [arg for arg in argv if not Path(arg).exists()]
    if not argv or missing:
        print("usage: python -m experiments.collapse RUNS_DIR_OR_CHECKPOINT [...] (folders with runs' checkpoint.pt "
              f"files below them, or the files){'; not found: ' + ', '.join(missing) if missing else ''}",
              file=sys.stderr)
        return 2
    paths = [p for arg in map(Path, argv) for p in (sorted(arg.rglob("checkpoint.pt")) if arg.is_dir() else [arg])]
    falls, stays = [], []
    for path in paths:
        state = load_checkpoint(str(path))["state"]
        evaluations = with_exploring_rates(state["evaluations"], state["episodes"])
        f, s = falls_and_stays(evaluations)
        falls, stays = falls + f, stays + s
        shown = " ".join(f"{e['win_rate']:.2f}/" + _rate(e["diagnostics"]["train_win_rate"]) for e in evaluations)
        print(f"{path.parent}: greedy/exploring {shown}")
    for name, found in (("falls", falls), ("stays", stays)):
        print(f"{name}: {len(found)}; median greedy win rate {_median([e['win_rate'] for e in found])}, exploring "
              f"{median_of(found, 'train_win_rate')}")
    return 0


def _rate(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _median(values: list[float]) -> str:
    return _rate(statistics.median(values) if values else None)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
