"""Collect finished serial runs into small JSON results and render them as a Markdown table.

    python -m experiments.runs_table collect RUNS_ROOT OUT_DIR   # RUNS_ROOT/VARIANT/SCENARIO-sSEED/ ->
                                                                 # OUT_DIR/VARIANT/SCENARIO-sSEED.json
    python -m experiments.runs_table table OUT_DIR              # one row per variant and combat

A run's JSON holds what the docs show and nothing heavy: its flags (config.toml), every evaluation
with its diagnostics (evaluations.json), the held-out test (test.json) and the machines it trained on
(machines.json); never the checkpoints.
``bicnet reproduce`` (experiments/reproduce.py) writes the same JSON, run by run, and summarises it
with ``mean_interval`` and ``scheduled``.
"""

from __future__ import annotations

import json
import math
import re
import statistics
import sys
import tomllib
from pathlib import Path

RUN_NAME = re.compile(r"(?P<scenario>.+)-s(?P<seed>\d+)$")

# t(0.975, df) for df = 1 ... 30: the half-width of a 95 % interval of a mean over a few seeds
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def run_result(run: Path, variant: str | None = None) -> dict | None:
    """The small result of the run directory ``run`` (named SCENARIO-sSEED, in a folder named after
    its variant unless ``variant`` says otherwise): None if it has not evaluated yet. A run without a
    held-out test (stopped, or still going) has ``test`` None."""
    match = RUN_NAME.match(run.name)
    evaluations, test, machines = run / "evaluations.json", run / "test.json", run / "machines.json"
    if match is None or not evaluations.exists():
        return None
    result = {"variant": variant or run.parent.name, "scenario": match["scenario"], "seed": int(match["seed"]),
              "config": tomllib.loads((run / "config.toml").read_text()),
              "evaluations": json.loads(evaluations.read_text()),
              "test": json.loads(test.read_text()) if test.exists() else None}
    if machines.exists():  # older runs have none
        result["machines"] = json.loads(machines.read_text())
    return result


def result_path(out: Path, variant: str, scenario: str, seed: int) -> Path:
    """Where a run's result lies under ``out``: OUT/VARIANT/SCENARIO-sSEED.json."""
    return out / variant / f"{scenario}-s{seed}.json"


def write_result(result: dict, out: Path) -> Path:
    """``result`` written under ``out`` (folders made); its path."""
    path = result_path(out, result["variant"], result["scenario"], result["seed"])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")
    return path


def collect(root: Path, out: Path) -> list[Path]:
    """One JSON per run under ``root`` that has evaluated at least once (see ``run_result``).
    Returns the files written."""
    results = (run_result(evaluations.parent) for evaluations in sorted(root.glob("*/*/evaluations.json")))
    return [write_result(result, out) for result in results if result is not None]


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


def mean_interval(values: list[float]) -> tuple[float, float | None]:
    """The mean of ``values`` and the half-width of its 95 % t-interval (None for a single value):
    t(0.975, n - 1) s / sqrt(n), with s the sample standard deviation; past 30 degrees of freedom
    t is taken as 1.96 + 2.4 / df (within 0.003 of the exact quantile)."""
    mean = statistics.fmean(values)
    if len(values) < 2:
        return mean, None
    df = len(values) - 1
    t = T975[df - 1] if df <= len(T975) else 1.96 + 2.4 / df
    return mean, t * statistics.stdev(values) / math.sqrt(len(values))


def scheduled(evaluations: list[dict], config: dict) -> list[dict]:
    """The evaluations a run makes on its schedule, those of an uninterrupted run: each one's last
    batched step (``num_envs`` env steps) crossed a multiple of ``eval_every``. A run stopped by
    Ctrl-C also evaluates where it stopped; that one is left out here, so that the evaluations of
    several seeds line up."""
    every, batch = config["eval_every"], config["num_envs"]
    return [e for e in evaluations if e["env_steps"] // every > (e["env_steps"] - batch) // every]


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
