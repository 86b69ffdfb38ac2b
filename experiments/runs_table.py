"""Collect finished serial runs into small JSON results and render them as a Markdown table.

    python -m experiments.runs_table collect RUNS_ROOT OUT_DIR   # RUNS_ROOT/VARIANT/SCENARIO-sSEED/ ->
                                                                 # OUT_DIR/VARIANT/SCENARIO-sSEED.json
    python -m experiments.runs_table table OUT_DIR              # one row per variant and combat

A run's JSON holds what the docs show and nothing heavy: its flags (config.toml), every evaluation
with its diagnostics (evaluations.json) and the held-out test (test.json); never the checkpoints.
"""

from __future__ import annotations

import json
import re
import statistics
import sys
import tomllib
from pathlib import Path

RUN_NAME = re.compile(r"(?P<scenario>.+)-s(?P<seed>\d+)$")


def collect(root: Path, out: Path) -> list[Path]:
    """One JSON per run under ``root`` that has evaluated at least once; a run without a held-out
    test (stopped, or still going) has ``test`` None. Returns the files written."""
    written = []
    for evaluations in sorted(root.glob("*/*/evaluations.json")):
        run = evaluations.parent
        match = RUN_NAME.match(run.name)
        if match is None:
            continue
        test = run / "test.json"
        result = {"variant": run.parent.name, "scenario": match["scenario"], "seed": int(match["seed"]),
                  "config": tomllib.loads((run / "config.toml").read_text()),
                  "evaluations": json.loads(evaluations.read_text()),
                  "test": json.loads(test.read_text()) if test.exists() else None}
        path = out / run.parent.name / f"{run.name}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=1) + "\n")
        written.append(path)
    return written


def table(out: Path) -> str:
    """Markdown: per variant and combat, each seed's evaluations and held-out final / best, and the means."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for path in sorted(out.glob("*/*.json")):
        run = json.loads(path.read_text())
        groups.setdefault((run["variant"], run["scenario"]), []).append(run)
    lines = ["| variant | combat | seed | evaluations (100 games, every 4k steps) | held-out final | held-out best |",
             "|---|---|---|---|---|---|"]
    for (variant, scenario), runs in sorted(groups.items()):
        for run in sorted(runs, key=lambda r: r["seed"]):
            curve = " ".join(f"{e['win_rate']:.2f}" for e in run["evaluations"])
            test = run["test"]
            held_out = (f"{test['final']['test_win_rate']:.2f} | {test['best']['test_win_rate']:.2f}" if test else
                        f"stopped at {run['evaluations'][-1]['env_steps']:,} | -")
            lines.append(f"| {variant} | {scenario} | {run['seed']} | {curve} | {held_out} |")
        tested = [r["test"] for r in runs if r["test"]]
        if tested:
            finals = [t["final"]["test_win_rate"] for t in tested]
            kept = sum(f >= 0.9 for f in finals)
            lines.append(f"| **{variant}** | {scenario} | mean of {len(tested)} finished | final >= 0.9 on {kept} of "
                         f"{len(tested)} | **{statistics.mean(finals):.2f}** | "
                         f"{statistics.mean(t['best']['test_win_rate'] for t in tested):.2f} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if len(argv) == 3 and argv[0] == "collect":
        for path in collect(Path(argv[1]), Path(argv[2])):
            print(path)
        return 0
    if len(argv) == 2 and argv[0] == "table":
        print(table(Path(argv[1])))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
