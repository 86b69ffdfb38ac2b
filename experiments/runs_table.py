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
    """One JSON per finished run (one with a test.json) under ``root``; returns the files written."""
    written = []
    for test in sorted(root.glob("*/*/test.json")):
        run = test.parent
        match = RUN_NAME.match(run.name)
        if match is None:
            continue
        result = {"variant": run.parent.name, "scenario": match["scenario"], "seed": int(match["seed"]),
                  "config": tomllib.loads((run / "config.toml").read_text()),
                  "evaluations": json.loads((run / "evaluations.json").read_text()),
                  "test": json.loads(test.read_text())}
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
            lines.append(f"| {variant} | {scenario} | {run['seed']} | {curve} | "
                         f"{run['test']['final']['test_win_rate']:.2f} | {run['test']['best']['test_win_rate']:.2f} |")
        finals = [r["test"]["final"]["test_win_rate"] for r in runs]
        bests = [r["test"]["best"]["test_win_rate"] for r in runs]
        kept = sum(f >= 0.9 for f in finals)
        lines.append(f"| **{variant}** | {scenario} | mean of {len(runs)} | final >= 0.9 on {kept} of {len(runs)} | "
                     f"**{statistics.mean(finals):.2f}** | {statistics.mean(bests):.2f} |")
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
