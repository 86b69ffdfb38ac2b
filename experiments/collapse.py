"""Falls and stays of a grid's runs: how often a policy that wins loses it again (issue 18).

A *fall* is an evaluation at or under ``LOW`` right after one at or above ``HIGH`` (one evaluation
interval before); a *stay* is two evaluations in a row at or above ``HIGH``. Beside their counts, the
diagnostics measured at them (``bicnet/diagnostics.py``), as medians: what changed in the greedy
policy since the previous evaluation and how far the critic's Q of the greedy actions was from their
return. ``bicnet reproduce GRID --report`` puts the table in every grid's report.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable

HIGH, LOW = 0.80, 0.30
FINAL_GOAL = 0.9  # issue 18's target for the final policy
# (diagnostic, how the table names it)
MEASURED = (("flip_share", "decisions flipped"), ("aim_shift", "aim moved (radii)"), ("q_bias", "Q bias"))


def falls_and_stays(evaluations: list[dict]) -> tuple[list[dict], list[dict]]:
    """The evaluations that are falls and those that are stays (see the module's docstring)."""
    falls, stays = [], []
    for before, now in zip(evaluations, evaluations[1:]):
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
