"""``bicnet reproduce GRID.toml`` (the command: reproduce_cli.py): every run of an experiment grid, J at a
time, resumable.

A grid file (``experiments/grids/*.toml``, format in docs/reproduce.md) names combats x models x
seeds (x variants of the config) and one or more budgets of env steps. Each run is a child process
``bicnet train --serial`` on one torch thread, in ``RUNS_DIR/GRID/LABEL/COMBAT-sSEED/`` (LABEL: the
model, or MODEL-VARIANT), the layout of ``experiments/runs_table.py``, its output in ``train.log``
there. Run again, the command skips what is finished and resumes the rest from their checkpoints:

- finished at a budget means a held-out test (``test.json``) at that budget, or a result JSON of it
  in the grid's results folder (a ``test.json`` alone is not enough: a run stopped by Ctrl-C also
  tests what it has);
- each finished run's small result (config, evaluations, held-out test; never a checkpoint) is
  written into the grid's results folder as soon as it finishes, to be committed as they come;
- a run or a result trained with another config than the grid's now is an error that names it,
  before anything starts: results of two configs are never mixed.

With several budgets a run trains to the smallest, is tested and recorded, then goes on from its
checkpoint to the next (``total_steps``, which only the learning-rate decay reads, is the largest).

Ctrl-C (or SIGTERM) sends each run one SIGINT: it evaluates, checkpoints and tests what it has, and
the command says how to resume. If this process is killed outright, its runs die with it
(``control.supervisor``: each child gets SIGTERM when its parent dies) and resume from their last
checkpoint; resuming is exact (tests/test_train.py), so a grid that was killed ends with the results
of one that was not, but for the extra evaluation a Ctrl-C makes where it stopped.

``--report`` renders a Markdown file and a PNG per combat from the results folder alone (no runs
needed): the held-out final win rate per combat x model, its mean over seeds with a 95 % t-interval,
the best kept policies' mean, the paper's number where the grid names one, and the runs not finished.
"""

from __future__ import annotations

import contextlib
import difflib
import json
import os
import re
import signal
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.live import Live
from rich.text import Text

from bicnet import config as cfgmod
from bicnet.report import duration
from experiments import collapse, runs_table

if TYPE_CHECKING:  # imported where a run starts: redis and ZeroMQ come with it
    import subprocess

    from control.supervisor import Supervisor

GRID_KEYS = ("name", "title", "description", "budget", "eval_every", "test_episodes", "combats", "models", "seeds",
             "results", "report", "config", "variants", "paper", "transfer", "curves")
REQUIRED = ("name", "budget", "eval_every", "test_episodes", "combats", "models", "seeds", "results", "report")
# TrainConfig fields that the grid sets per run, so a [config] or variant table may not
GRID_FIELDS = {"scenario": "combats", "model": "models", "seed": "seeds", "run_dir": "--runs-dir",
               "eval_every": "eval_every", "test_episodes": "test_episodes"}
NAME = re.compile(r"^[A-Za-z0-9_.][A-Za-z0-9_.-]*$")  # grid and variant names: folder names
DEFAULT_VARIANT = "default"
TRAIN_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # one thread a run: J runs share J cores
POLL = 0.5  # seconds between looks at the runs
STATUS_EVERY = 60.0  # seconds between status lines in a log (no live view)


class GridError(ValueError):
    """A grid file, or the runs and results on disk, that the command cannot go on with."""


# ---------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Run:
    """One cell of the grid: a model (and variant) on a combat with a seed, its config validated."""

    label: str  # its folder: the model, or MODEL-VARIANT
    model: str
    variant: str
    combat: str  # the scenario's name: a built-in name or a scenario file's stem
    seed: int
    cfg: cfgmod.TrainConfig = field(compare=False, repr=False)

    @property
    def name(self) -> str:
        return f"{self.combat}-s{self.seed}"

    @property
    def dir(self) -> Path:
        return Path(self.cfg.run_dir)

    def __str__(self) -> str:
        return f"{self.label}/{self.name}"


@dataclass(frozen=True)
class Grid:
    path: Path
    name: str
    title: str
    description: str
    budgets: tuple[int, ...]  # ascending
    combats: tuple[str, ...]  # built-in names, or scenario files resolved against the grid file's folder
    models: tuple[str, ...]
    seeds: tuple[int, ...]
    variants: dict[str, dict]  # name -> TrainConfig overrides
    config: dict  # TrainConfig overrides of every run, eval_every and test_episodes included
    results: Path
    report: Path
    paper: dict[str, dict[str, float]]  # combat -> model -> the paper's win rate
    paper_source: str
    transfer: dict[str, tuple[str, ...]] = field(default_factory=dict)  # combat -> combats its final policies play
    curves: dict[str, tuple[str, ...]] = field(default_factory=dict)  # combat -> quantities drawn besides the win rate

    def runs(self, runs_root: Path, execution: dict | None = None) -> list[Run]:
        """Every run under ``runs_root``, in the order they start: seed by seed (a grid cut short has
        every cell at its first seeds rather than a few cells at all of them), and within a seed the
        models, variants and combats in the grid's order. ``execution``: settings of how the runs are
        computed (``config.EXECUTION_FIELDS``), for every run."""
        runs = []
        for seed in self.seeds:
            for model in self.models:
                for variant, overrides in self.variants.items():
                    label = model if variant == DEFAULT_VARIANT else f"{model}-{variant}"
                    for combat in self.combats:
                        run_dir = runs_root.resolve() / self.name / label / f"{combat_name(combat)}-s{seed}"
                        cfg = _run_config(self, combat, model, seed, {**overrides, **(execution or {})}, run_dir)
                        runs.append(Run(label, model, variant, combat_name(combat), seed, cfg))
        return runs

    def result_variant(self, run: Run, budget: int) -> str:
        """The folder of a run's result: its label, with the budget when the grid has several."""
        return run.label if len(self.budgets) == 1 else f"{run.label}-{budget}"

    def result_path(self, run: Run, budget: int) -> Path:
        return runs_table.result_path(self.results, self.result_variant(run, budget), run.combat, run.seed)


def combat_name(combat: str) -> str:
    """A combat's name in folders and tables: a built-in scenario's name, a scenario file's stem."""
    return Path(combat).stem if cfgmod._is_scenario_file(combat) else combat


def load_grid(path: str | Path) -> Grid:
    """The grid of a TOML file, every key and every run's config checked (GridError naming the problem)."""
    path = Path(path)
    data = _read(path)
    _known_keys(data, GRID_KEYS, f"{path}")
    missing = [key for key in REQUIRED if key not in data]
    if missing:
        raise GridError(f"{path}: missing {', '.join(repr(k) for k in missing)} (docs/reproduce.md: the grid format)")
    name = _string(data, "name", path)
    if not NAME.match(name):
        raise GridError(f"{path}: name {name!r} must be a folder name (letters, digits, '_', '.', '-')")
    eval_every = _integer(data["eval_every"], "eval_every", path)
    config = {**_overrides(data.get("config", {}), f"{path} [config]"), "eval_every": eval_every,
              "test_episodes": _integer(data["test_episodes"], "test_episodes", path)}
    combats, models = _combats(data, path), _models(data, path)
    names = [combat_name(c) for c in combats]
    grid = Grid(path=path, name=name, title=_string(data, "title", path, name),
                description=_string(data, "description", path, ""), budgets=_budgets(data, path, eval_every),
                combats=combats, models=models, seeds=_seeds(data, path), variants=_variants(data, path),
                config=config, results=_path(data, "results", path), report=_path(data, "report", path),
                **_paper(data, path, names, models), transfer=_transfer(data, path, names),
                curves=_curve_names(data, path, names))
    grid.runs(Path("runs"))  # every run's config is valid: checked here, before anything starts
    return grid


def _read(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise GridError(f"{path}: no such grid file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise GridError(f"{path}: the grid file cannot be read: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise GridError(f"{path}: not valid TOML: {err}") from None


def _known_keys(table: dict, allowed: tuple[str, ...], where: str) -> None:
    for key in table:
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f"; known keys: {', '.join(allowed)}"
            raise GridError(f"{where}: unknown key {key!r}{hint}")


def _string(data: dict, key: str, path: Path, default: str | None = None) -> str:
    """A string (a required one unless ``default`` says what its absence means)."""
    value = data.get(key, default)
    if not isinstance(value, str) or (default is None and not value.strip()):
        raise GridError(f"{path}: {key} must be a non-empty string, got {value!r}")
    return value


def _integer(value, key: str, path: Path, minimum: int = 1) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise GridError(f"{path}: {key} must be an integer >= {minimum}, got {value!r}")
    return value


def _integers(data: dict, key: str, path: Path, minimum: int = 1) -> list[int]:
    """An integer or a non-empty list of them."""
    values = data[key] if isinstance(data[key], list) else [data[key]]
    if not values:
        raise GridError(f"{path}: {key} is an empty list")
    return [_integer(value, key, path, minimum) for value in values]


def _budgets(data: dict, path: Path, eval_every: int) -> tuple[int, ...]:
    budgets = tuple(sorted(set(_integers(data, "budget", path))))
    for budget in budgets:
        if budget % eval_every:
            raise GridError(f"{path}: budget {budget} is not a multiple of eval_every {eval_every}: each budget "
                            "ends on an evaluation of the schedule")
    return budgets


def _seeds(data: dict, path: Path) -> tuple[int, ...]:
    seeds = _integers(data, "seeds", path, minimum=0)
    if len(set(seeds)) != len(seeds):
        raise GridError(f"{path}: seeds {seeds} repeat a seed")
    return tuple(seeds)


def _strings(data: dict, key: str, path: Path) -> list[str]:
    values = data[key]
    if not isinstance(values, list) or not values or not all(isinstance(v, str) and v for v in values):
        raise GridError(f"{path}: {key} must be a non-empty list of strings, got {values!r}")
    return values


def _path(data: dict, key: str, path: Path) -> Path:
    """A path of the grid file, relative to the file's folder."""
    return (path.parent / _string(data, key, path)).resolve()


def _combats(data: dict, path: Path, key: str = "combats") -> tuple[str, ...]:
    """Built-in names as they are, scenario files resolved against the grid's folder; each one loads."""
    combats = []
    for combat in _strings(data, key, path):
        if cfgmod._is_scenario_file(combat):
            combat = str((path.parent / combat).resolve())
        try:
            cfgmod.apply_overrides(cfgmod.TrainConfig(), {"scenario": combat})
        except cfgmod.ConfigError as err:
            raise GridError(f"{path}: {key}: {str(err).removeprefix('invalid config: ')}") from None
        combats.append(combat)
    names = [combat_name(c) for c in combats]
    if len(set(names)) != len(names):
        raise GridError(f"{path}: combats {names} repeat a name (a scenario file's name is its stem)")
    return tuple(combats)


def _transfer(data: dict, path: Path, combats: list[str]) -> dict[str, tuple[str, ...]]:
    """``[transfer]``: a combat of the grid -> the combats (names or files) its runs' final policies
    are also tested on, each loading."""
    table = data.get("transfer", {})
    if not isinstance(table, dict):
        raise GridError(f"{path}: transfer must be a table of combat = [combats to test on]")
    transfer = {}
    for combat in table:
        if combat not in combats:
            raise GridError(f"{path}: [transfer] {combat!r} is not one of the grid's combats ({', '.join(combats)})")
        transfer[combat] = _combats(table, path, combat)
    return transfer


def _curve_names(data: dict, path: Path, combats: list[str]) -> dict[str, tuple[str, ...]]:
    """``curves``: quantities of the evaluations, ``diagnostics.NAME`` (bicnet/diagnostics.py: the
    critic's mean Q, ...) or ``tactics.NAME`` (combat/tactics.py), each drawn as a figure per combat:
    a list (for every combat) or a table of combat = [quantities]. By combat name."""
    from combat.tactics import METRICS

    table = data.get("curves", [])
    if not isinstance(table, dict):
        table = {combat: table for combat in combats} if table else {}
    curves = {}
    for combat in table:
        if combat not in combats:
            raise GridError(f"{path}: curves: {combat!r} is not one of the grid's combats ({', '.join(combats)})")
        names = _strings(table, combat, path)
        for name in names:
            part, _, key = name.partition(".")
            if part not in ("diagnostics", "tactics") or not key:
                raise GridError(f"{path}: curves: {name!r} must be diagnostics.NAME or tactics.NAME")
            if part == "tactics" and key not in METRICS:
                raise GridError(f"{path}: curves: unknown tactic {key!r}; tactics: {', '.join(METRICS)}")
        curves[combat] = tuple(names)
    return curves


def _models(data: dict, path: Path) -> tuple[str, ...]:
    models = _strings(data, "models", path)
    for model in models:
        if model not in cfgmod.MODELS:
            raise GridError(f"{path}: models: unknown model {model!r}; models: {', '.join(cfgmod.MODELS)}")
    if len(set(models)) != len(models):
        raise GridError(f"{path}: models {models} repeat a model")
    return tuple(models)


def _overrides(table, where: str) -> dict:
    """TrainConfig overrides, checked as bicnet/config.py checks a config file: known keys, types, values."""
    if not isinstance(table, dict):
        raise GridError(f"{where}: must be a table of config settings, got {table!r}")
    table = {key.replace("-", "_"): value for key, value in table.items()}
    for key in table:
        if key in GRID_FIELDS:
            raise GridError(f"{where}: {key!r} is set by the grid, per run: give {GRID_FIELDS[key]} instead")
    try:
        cfg = cfgmod.apply_overrides(cfgmod.TrainConfig(), table, source=where)
    except cfgmod.ConfigError as err:
        raise GridError(str(err)) from None
    if not cfg.keep_best:
        raise GridError(f"{where}: keep_best = false leaves a run without its held-out test, which is its result")
    return table


def _variants(data: dict, path: Path) -> dict[str, dict]:
    variants = data.get("variants", {DEFAULT_VARIANT: {}})
    if not isinstance(variants, dict) or not variants:
        raise GridError(f"{path}: variants must be a table of variant name -> config settings, got {variants!r}")
    for name in variants:
        if not NAME.match(name):
            raise GridError(f"{path}: variant name {name!r} must be a folder name (letters, digits, '_', '.', '-')")
    return {name: _overrides(table, f"{path} [variants.{name}]") for name, table in variants.items()}


def _paper(data: dict, path: Path, combats: list[str], models: tuple[str, ...]) -> dict:
    """The paper's numbers: ``[paper]`` with an optional ``source`` and a table per combat of model = win rate."""
    table = data.get("paper", {})
    if not isinstance(table, dict):
        raise GridError(f"{path}: paper must be a table of combat -> {{model = win rate}}, got {table!r}")
    table = dict(table)
    source = table.pop("source", "the paper")
    if not isinstance(source, str):
        raise GridError(f"{path} [paper]: source must be a string, got {source!r}")
    paper = {}
    for combat, numbers in table.items():
        where = f"{path} [paper.{combat}]"
        if combat not in combats:
            raise GridError(f"{where}: {combat!r} is not a combat of the grid ({', '.join(combats)})")
        if not isinstance(numbers, dict):
            raise GridError(f"{where}: must be a table of model = win rate, got {numbers!r}")
        for model, value in numbers.items():
            if model not in models:
                raise GridError(f"{where}: {model!r} is not a model of the grid ({', '.join(models)})")
            if not isinstance(value, int | float) or isinstance(value, bool) or not 0 <= value <= 1:
                raise GridError(f"{where}: {model} must be a win rate in [0, 1], got {value!r}")
        paper[combat] = {model: float(value) for model, value in numbers.items()}
    return {"paper": paper, "paper_source": source}


def _run_config(grid: Grid, combat: str, model: str, seed: int, overrides: dict, run_dir: Path) -> cfgmod.TrainConfig:
    settings = {"total_steps": grid.budgets[-1], **grid.config, **overrides, "scenario": combat, "model": model,
                "seed": seed, "run_dir": str(run_dir)}
    where = f"{grid.path} ({model} on {combat_name(combat)}, seed {seed})"
    try:
        return cfgmod.apply_overrides(cfgmod.TrainConfig(), settings, source=where)
    except cfgmod.ConfigError as err:
        raise GridError(str(err) if str(err).startswith(where) else f"{where}: {err}") from None


# ---------------------------------------------------------------------- what is on disk
def _read_json(path: Path):
    """A JSON file's content, or None if it is missing or cut short (a run killed as it wrote it)."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def tested_at(test: dict | None) -> int:
    """The env steps of a held-out test (``test.json``): where its final policy stood; 0 without one."""
    return int(test["final"]["env_steps"]) if test else 0


def progress(run: Run) -> int:
    """How far a run has got: the env steps of its last evaluation (0 if none yet)."""
    evaluations = _read_json(run.dir / "evaluations.json")
    return int(evaluations[-1]["env_steps"]) if evaluations else 0


def config_differences(saved: dict, cfg: cfgmod.TrainConfig) -> list[str]:
    """Where a run's saved config (config.toml, or a result's) differs from ``cfg``, but for how it
    is computed (``config.EXECUTION_FIELDS``: where the run lies, its device, compiled or not) and
    where its scenario file lies (compared by name). A setting the saved config lacks is what it ran
    with before the field existed (``config.ABSENT_MEANS``, else the default: a field added to TrainConfig
    since, at the default, changes nothing the run did). Nor is
    ``total_steps`` where neither run decays its learning rates (``lr_final`` 1), the one thing it
    sets: so the runs of a grid whose largest budget grows go on from their checkpoints."""
    want = cfgmod.to_dict(cfg)
    got = {**cfgmod.to_dict(cfgmod.DEFAULTS), **cfgmod.ABSENT_MEANS, **saved,
           "scenario": combat_name(str(saved.get("scenario", "")))}
    want["scenario"] = combat_name(want["scenario"])
    ignored = set(cfgmod.EXECUTION_FIELDS) | ({"total_steps"} if got["lr_final"] == want["lr_final"] == 1 else set())
    return [f"{key} {got[key]!r} (the grid: {value!r})" for key, value in want.items()
            if key not in ignored and got[key] != value]


def _mismatch(what: Path, differences: list[str]) -> str:
    return (f"{what}: trained with another config than the grid's now: {'; '.join(differences)}. Move it away "
            "(and its run or result) to run it anew, or give the grid its old settings back")


def saved_results(grid: Grid, run: Run) -> dict[int, dict]:
    """The run's finished results in the grid's result files, by budget, each checked against the
    grid's config (GridError naming the file if it was trained otherwise)."""
    results = {}
    for budget in grid.budgets:
        path = grid.result_path(run, budget)
        result = _read_json(path)
        if result is None or tested_at(result.get("test")) < budget:
            continue
        differences = config_differences(result["config"], run.cfg)
        if differences:
            raise GridError(_mismatch(path, differences))
        results[budget] = result
    return results


def unrecorded(grid: Grid, run: Run, saved: dict[int, dict]) -> int | None:
    """The budget that the run's folder has finished (its held-out test) without a result file:
    a reproduce killed between a run's end and its record."""
    reached = [budget for budget in grid.budgets if budget <= tested_at(_read_json(run.dir / "test.json"))]
    return reached[-1] if reached and reached[-1] not in saved else None


def check_run_dir(run: Run) -> None:
    """GridError if the run's folder holds a run of another config."""
    saved = run.dir / "config.toml"
    if saved.exists():
        differences = config_differences(tomllib.loads(saved.read_text()), run.cfg)
        if differences:
            raise GridError(_mismatch(run.dir, differences))


def result_of(grid: Grid, run: Run, budget: int) -> dict:
    """The small result of a run whose folder has just finished ``budget`` (``runs_table``'s, with
    the evaluations up to its test and the grid's cell)."""
    result = runs_table.run_result(run.dir, variant=grid.result_variant(run, budget))
    reached = tested_at(result["test"])
    result["evaluations"] = [e for e in result["evaluations"] if e["env_steps"] <= reached]
    result["grid"] = {"name": grid.name, "model": run.model, "variant": run.variant, "label": run.label,
                      "budget": budget}
    return result


@dataclass
class Plan:
    """The grid's runs, what they have finished and what is left."""

    runs: list[Run]
    done: dict[Run, dict[int, dict]]  # finished results by run and budget
    left: dict[Run, list[int]]  # the budgets a run has still to reach (none: the run is done)
    steps: dict[Run, int]  # where each run stood when planned
    unrecorded: list[tuple[Run, int]]  # finished in the run's folder, without a result file yet

    @property
    def total(self) -> int:
        return sum(len(b) for b in self.left.values()) + self.finished

    @property
    def finished(self) -> int:
        return sum(len(r) for r in self.done.values())

    def record(self, grid: Grid, run: Run, budget: int) -> Path:
        """Write the result of ``run`` at ``budget`` into the grid's results folder; its path."""
        self.done[run][budget] = result_of(grid, run, budget)
        if budget in self.left.get(run, ()):
            self.left[run].remove(budget)
            if not self.left[run]:
                del self.left[run]
        return runs_table.write_result(self.done[run][budget], grid.results)


def plan(grid: Grid, runs: list[Run]) -> Plan:
    """Check every run folder and result against the grid and list what is left; GridError (before
    any run starts) for a run or result of another config, or a run past a budget it has no result of."""
    todo = Plan(runs, {}, {}, {}, [])
    for run in runs:
        check_run_dir(run)
        todo.done[run] = saved_results(grid, run)
        todo.steps[run] = progress(run)
        budget = unrecorded(grid, run, todo.done[run])
        if budget is not None:
            todo.done[run][budget] = result_of(grid, run, budget)
            todo.unrecorded.append((run, budget))
        left = [budget for budget in grid.budgets if budget not in todo.done[run]]
        if left and todo.steps[run] > left[0]:
            raise GridError(f"{run.dir}: at {todo.steps[run]:,} env steps, past its budget {left[0]:,} that has no "
                            f"result ({grid.result_path(run, left[0])}): move the run away to train it anew")
        if left:
            todo.left[run] = left
    return todo


# ---------------------------------------------------------------------- running
@dataclass
class Child:
    """A run's training process, to its next budget."""

    run: Run
    budget: int
    supervisor: Supervisor  # its log, its session
    process: subprocess.Popen
    started: float
    start_steps: int
    steps: int = 0  # where it stood at the last look

    def look(self) -> int:
        self.steps = max(self.steps, progress(self.run))
        return self.steps


@dataclass
class Throughput:
    """Env steps per second of one run, measured on the runs so far (finished and going)."""

    steps: int = 0
    seconds: float = 0.0

    def rate(self, running: list[Child]) -> float | None:
        now = time.monotonic()
        steps = self.steps + sum(c.steps - c.start_steps for c in running if c.steps > c.start_steps)
        seconds = self.seconds + sum(now - c.started for c in running if c.steps > c.start_steps)
        return steps / seconds if steps > 0 else None


def train_argv(run: Run, budget: int) -> list[str]:
    """The child's command: the run's config file (written by ``start``), its budget, its checkpoint."""
    argv = [sys.executable, "-m", "bicnet.cli", "train", "--serial", "--config", str(run.dir / "config.toml"),
            "--steps", str(budget)]
    checkpoint = run.dir / "checkpoint.pt"
    return argv + (["--resume", str(checkpoint)] if checkpoint.exists() else [])


def start(run: Run, budget: int, echo) -> Child:
    """Start a run's trainer to ``budget`` in its own session, its output appended to its train.log."""
    from control.supervisor import Service, Supervisor  # redis and ZeroMQ: only when something runs

    cfgmod.save(run.cfg, run.dir / "config.toml")
    argv = train_argv(run, budget)
    supervisor = Supervisor(run.dir, max_restarts=0, echo=echo)
    with open(run.dir / "train.log", "a") as log:
        log.write(f"--- bicnet reproduce, {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(argv)}\n")
    process = supervisor.start(Service("train", argv, env=TRAIN_ENV), wait=False)
    steps = progress(run)
    echo(f"start {run} to {budget:,} env steps, {how(run, steps)}; log {run.dir / 'train.log'}")
    return Child(run, budget, supervisor, process, time.monotonic(), steps, steps)


def how(run: Run, steps: int) -> str:
    if not (run.dir / "checkpoint.pt").exists():
        return "from the start"
    return "resuming from its checkpoint" + (f" (last evaluation at {steps:,})" if steps else "")


def wait_for_old_trainers(runs: list[Run], echo) -> None:
    """Wait until no trainer of an earlier, killed reproduce still works in one of these runs'
    folders (on Linux they die with it; elsewhere they may train on to their end)."""
    import psutil

    configs = {str(run.dir / "config.toml") for run in runs}
    while True:
        old = [p for p in psutil.process_iter(["pid", "cmdline"]) if set(p.info["cmdline"] or ()) & configs]
        if not old:
            return
        echo(f"waiting for {len(old)} trainer(s) of an earlier run of this grid to stop: pids "
             f"{', '.join(str(p.pid) for p in old)}")
        psutil.wait_procs(old, timeout=30)


@contextlib.contextmanager
def grid_lock(folder: Path):
    """One ``bicnet reproduce`` of a grid at a time: the lock is the process's, gone when it dies."""
    import fcntl

    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".reproduce.lock", "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            raise GridError(f"another bicnet reproduce runs this grid in {folder} (pid {lock.read().strip()}); "
                            "wait for it or stop it first") from None
        lock.truncate(0)
        lock.write(str(os.getpid()))
        lock.flush()
        yield


class _Stop:
    """The stop signals (SIGINT, SIGTERM, SIGHUP), counted by the handler and passed on to the runs
    by the loop (``forward``): the handler itself only counts, so a signal never lands in the middle
    of starting a run."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self):
        self.count = 0
        self.forwarded = 0

    def __call__(self, signum, frame):
        self.count += 1

    @property
    def pending(self) -> bool:
        return self.count > self.forwarded

    def forward(self, running: list[Child], echo) -> None:
        """One SIGINT to each run per signal: the first stops it cleanly, a second at once."""
        for child in running:
            child.process.send_signal(signal.SIGINT)
        if self.forwarded == 0:
            echo(f"stopping {len(running)} run(s): each evaluates, checkpoints and tests what it has "
                 "(Ctrl-C again to stop them at once, at their last checkpoint)")
        else:
            echo("stopping at once: the runs resume from their last checkpoint")
        self.forwarded = self.count

    def __enter__(self):
        self.previous = [signal.signal(s, self) for s in self.SIGNALS]
        return self

    def __exit__(self, *exc):
        for s, handler in zip(self.SIGNALS, self.previous, strict=True):
            signal.signal(s, handler)
        return False


def execute(grid: Grid, todo: Plan, *, jobs: int, again: str) -> int:
    """Train what is left, ``jobs`` runs at a time; 0 when all is done, 130 if stopped, 1 if a run failed."""
    console = Console()
    live = console.is_terminal

    def echo(line: str) -> None:
        if live:
            console.print(line, markup=False, highlight=False)
        else:
            print(line, flush=True)

    for run, budget in todo.unrecorded:
        echo(f"recorded {run} at {budget:,} env steps (finished before) -> {todo.record(grid, run, budget)}")
    for run, targets in missing_transfers(grid, todo):
        run_transfer_tests(grid, todo, run, targets, echo)
    queue = sorted(todo.left, key=lambda run: todo.steps[run] == 0)  # the started ones first
    running: list[Child] = []
    failed: list[str] = []
    measured = Throughput()
    last_status = time.monotonic()
    view = Live(console=console, refresh_per_second=2, transient=True) if live else contextlib.nullcontext()
    with _Stop() as stop, view:
        echo(status_line(grid, todo, running, queue, measured, jobs))
        while running or (queue and not stop.count):
            if stop.pending:
                stop.forward(running, echo)
            while not stop.count and queue and len(running) < jobs:
                run = queue.pop(0)
                running.append(start(run, todo.left[run][0], echo))
            _sleep(POLL, stop)
            for child in [c for c in running if c.process.poll() is not None]:
                running.remove(child)
                reached = _take_in(grid, todo, child, measured, echo, stopping=bool(stop.count))
                for run, targets in missing_transfers(grid, todo) if reached and not stop.count else ():
                    run_transfer_tests(grid, todo, run, targets, echo)
                if reached and child.run in todo.left:
                    queue.insert(0, child.run)  # its next budget, on from its checkpoint
                elif not reached and not stop.count:
                    failed.append(str(child.run))
            for child in running:
                child.look()
            if live:
                view.update(Text(status_line(grid, todo, running, queue, measured, jobs)))
            elif time.monotonic() - last_status >= STATUS_EVERY:
                echo(status_line(grid, todo, running, queue, measured, jobs))
                last_status = time.monotonic()
        echo(status_line(grid, todo, running, queue, measured, jobs))
    if stop.count:
        print(f"stopped: {todo.finished} of {todo.total} runs done; resume with: {again}", flush=True)
        return 130
    if failed:
        print(f"{len(failed)} run(s) failed: {', '.join(failed)}. Fix the cause and run again: {again}", flush=True)
        return 1
    print(f"all {todo.total} runs of {grid.name} done; the report: {again} --report", flush=True)
    return 0


def _sleep(seconds: float, stop: _Stop) -> None:
    """Sleep, but return within 50 ms of a stop signal, to pass it on at once."""
    end = time.monotonic() + seconds
    while time.monotonic() < end and not stop.pending:
        time.sleep(0.05)


def _take_in(grid: Grid, todo: Plan, child: Child, measured: Throughput, echo, *, stopping: bool) -> bool:
    """A child that exited: its result recorded if it reached its budget (True), else a line saying
    where it stopped (False; a failure unless this command is stopping)."""
    run, budget, code = child.run, child.budget, child.process.returncode
    seconds = time.monotonic() - child.started
    test = _read_json(run.dir / "test.json")
    if tested_at(test) < budget:
        stopped = f"at {progress(run):,} env steps of {budget:,}"
        if stopping:
            echo(f"stopped {run} {stopped}; it resumes from its checkpoint")
        else:
            echo(f"FAILED {run}: exited with code {code} {stopped}; the end of {run.dir / 'train.log'}:\n"
                 f"{child.supervisor.log_tail('train')}")
        return False
    measured.steps += tested_at(test) - child.start_steps
    measured.seconds += seconds
    path = todo.record(grid, run, budget)
    echo(f"done {run} at {budget:,} env steps in {duration(seconds)}: held-out final "
         f"{test['final']['test_win_rate']:.2f}, best {test['best']['test_win_rate']:.2f} ({test['episodes']} "
         f"games) -> {path}")
    return True


def status_line(grid: Grid, todo: Plan, running: list[Child], queue: list[Run], measured: Throughput,
                jobs: int) -> str:
    """Runs done / running / left, where the running ones stand, and the time left at the rate so far."""
    left = todo.total - todo.finished - len(running)
    now = ", ".join(f"{c.run} {c.steps:,}/{c.budget:,}" for c in running)
    rate = measured.rate(running)
    eta = "- (measured once a run has evaluated)"
    if not todo.left:
        eta = "none"
    elif rate:
        remaining = sum(todo.left[c.run][-1] - c.steps for c in running)
        remaining += sum(todo.left[r][-1] - todo.steps[r] for r in queue)
        busy = min(jobs, len(running) + len(queue)) or 1
        eta = f"{duration(remaining / (rate * busy))} at {rate:,.0f} env steps/s a run"
    return (f"{grid.name}: {todo.finished} done, {len(running)} running, {left} left of {todo.total}"
            + (f" ({now})" if now else "") + f"; time left {eta}")


# ---------------------------------------------------------------------- train small, test large
def missing_transfers(grid: Grid, todo: Plan) -> list[tuple[Run, list[str]]]:
    """The finished runs (at the grid's largest budget) whose result lacks a test on a combat that
    ``[transfer]`` names for theirs, with those combats."""
    budget, missing = grid.budgets[-1], []
    for run in todo.runs:
        result, targets = todo.done[run].get(budget), grid.transfer.get(run.combat, ())
        if result is not None:
            want = [t for t in targets if combat_name(t) not in result.get("transfer", {})]
            if want:
                missing.append((run, want))
    return missing


def run_transfer_tests(grid: Grid, todo: Plan, run: Run, targets: list[str], echo) -> None:
    """The run's final policy (its checkpoint, at the largest budget) on each of ``targets``, on the
    held-out games of those combats (the seed and number of the grid's tests, the built-in AI's
    rate on them beside it), added to its result file. Without the checkpoint (the run trained on
    another machine) it says so and leaves the result as it is."""
    from bicnet.evaluation import TEST_SEED, builtin_win_rate, evaluate_policy, load_policy

    checkpoint, budget = run.dir / "checkpoint.pt", grid.budgets[-1]
    if not checkpoint.exists():
        echo(f"transfer: {run} has no checkpoint here ({checkpoint}): its tests on "
             f"{', '.join(combat_name(t) for t in targets)} wait for a machine that has it")
        return
    result, episodes = todo.done[run][budget], grid.config["test_episodes"]
    transfer = dict(result.get("transfer", {}))
    for target in targets:
        echo(f"transfer: {run}'s final policy on {combat_name(target)} ({episodes} held-out games) ...")
        try:
            policy, cfg = load_policy(str(checkpoint), scenario=target)
        except ValueError as err:  # FC: its networks' size is tied to the team it trained with
            transfer[combat_name(target)] = {"cannot": str(err)}
            echo(f"transfer: {run} cannot play {combat_name(target)}: {err}")
            continue
        tested = {"final_test_win_rate": evaluate_policy(policy, cfg, episodes, seed=TEST_SEED),
                  "builtin_win_rate": builtin_win_rate(cfg, episodes, TEST_SEED), "episodes": episodes,
                  "seed": TEST_SEED}
        transfer[combat_name(target)] = tested
        echo(f"transfer: {run} on {combat_name(target)}: {tested['final_test_win_rate']:.2f} "
             f"(built-in AI {tested['builtin_win_rate']:.2f})")
    result["transfer"] = transfer
    runs_table.write_result(result, grid.results)


# ---------------------------------------------------------------------- the report
def report(grid: Grid, runs_root: Path, found: tuple[list[Run], dict] | None = None) -> list[Path]:
    """The grid's Markdown report and a PNG per combat, from its result files alone (or ``found``,
    ``grid_results`` already read); the files written."""
    from bicnet.plots import plot_bands  # matplotlib: only for the report

    runs, results = found or grid_results(grid, runs_root)
    lines = _report_head(grid, runs, results) + _summary(grid, runs, results) + transfer_lines(grid, runs, results)
    lines += collapse.collapse_lines(_finished_cells(grid, runs, results), final_rate)
    written = [grid.report]
    for combat in dict.fromkeys(run.combat for run in runs):
        cells = cell_results(grid, [r for r in runs if r.combat == combat], results)
        lines += _combat_section(grid, combat, cells)
        curves = curves_of(cells)
        if curves:
            png = figure_path(grid, combat)
            baseline = builtin_rate(cells)
            plot_bands(curves, png, f"{combat}: mean and range over seeds", baseline=baseline,
                       baseline_label="built-in AI (held-out games)")
            lines += [f"![{combat}]({png.name})", ""]
            written.append(png)
        for quantity in grid.curves.get(combat, ()):
            curves = curves_of(cells, quantity)
            if curves:
                png = figure_path(grid, combat, quantity)
                plot_bands(curves, png, f"{combat}: {quantity}, mean and range over seeds", ylabel=quantity)
                lines += [f"![{combat}: {quantity}]({png.name})", ""]
                written.append(png)
    lines += _unfinished(grid, runs, results) + machine_lines(results)
    grid.report.write_text("\n".join(lines).rstrip() + "\n")
    return written


def machine_lines(results: dict) -> list[str]:
    """The machines the finished results trained on, by ``arithmetic`` fingerprint (bicnet/machine.py):
    a run replays its results exactly only on a machine of the same fingerprint. Nothing before the
    results record machines."""
    seen: dict[str, tuple[dict, set]] = {}
    unrecorded = set()
    for (run, _budget), result in results.items():
        for machine in result.get("machines") or []:
            seen.setdefault(machine["arithmetic"], (machine, set()))[1].add(str(run))
        if not result.get("machines"):
            unrecorded.add(str(run))
    if not seen:
        return []
    lines = ["## Machines", "", "The finished runs trained on these machines (a run resumed on another counts under "
             "each); a run replays exactly only on a machine of the same arithmetic fingerprint.", "",
             "| arithmetic | CPU | torch, capability | runs |", "|---|---|---|---|"]
    for arithmetic, (machine, names) in seen.items():
        lines.append(f"| `{arithmetic}` | {machine['cpu']} | {machine['torch']}, {machine['cpu_capability']} | "
                     f"{len(names)} |")
    if unrecorded:
        lines.append(f"| - | not recorded (run before the record existed) | | {len(unrecorded)} |")
    return lines + [""]


def _finished_cells(grid: Grid, runs: list[Run], results: dict) -> list[tuple[str, str, list[dict]]]:
    """(combat, label, the finished results of its seeds at the largest budget), in the grid's order."""
    cells: dict[tuple[str, str], list[dict]] = {}
    for run in runs:
        finished = results.get((run, grid.budgets[-1]))
        cells.setdefault((run.combat, run.label), []).extend([finished] if finished else [])
    return [(combat, label, found) for (combat, label), found in cells.items()]


def figure_path(grid: Grid, combat: str, quantity: str = "win_rate") -> Path:
    """The report's PNG of a combat's curves of ``quantity`` (``evaluation_value``)."""
    suffix = "" if quantity == "win_rate" else "-" + quantity.replace(".", "-")
    return grid.report.with_name(f"{grid.report.stem}-{combat}{suffix}.png")


def grid_results(grid: Grid, runs_root: Path) -> tuple[list[Run], dict[tuple[Run, int], dict]]:
    """The grid's runs and its finished results, keyed by (run, budget)."""
    runs = grid.runs(runs_root)
    return runs, {(run, budget): result for run in runs for budget, result in saved_results(grid, run).items()}


def _report_head(grid: Grid, runs: list[Run], results: dict) -> list[str]:
    total = len(runs) * len(grid.budgets)
    return [f"# {grid.title}", "", *([grid.description, ""] if grid.description else []),
            f"Rendered by `bicnet reproduce {grid.path} --report` from the result files in "
            f"`{os.path.relpath(grid.results, grid.report.parent)}`: **{len(results)} of {total} runs finished**. "
            "Each row: "
            f"the final policy's win rate on {grid.config['test_episodes']} held-out test games against the built-in "
            "AI (the same games for every run of a combat), as the mean over the finished seeds and its 95 % "
            "t-interval (mean ± t(0.975, n − 1) · s / √n, clipped to [0, 1]); *best kept*: the mean of the same "
            "test of each run's best evaluated policy; *paper*: " + (grid.paper_source if grid.paper else "-") + ". "
            "The figures: the greedy evaluations during training (mean over seeds, the band from the lowest to the "
            "highest seed).", ""]


def _summary(grid: Grid, runs: list[Run], results: dict) -> list[str]:
    """Table 1's shape, for a grid of several combats and models: a row per combat, a column per
    label, the mean held-out final win rate at the largest budget (the paper's beside it)."""
    labels = list(dict.fromkeys(run.label for run in runs))
    combats = list(dict.fromkeys(run.combat for run in runs))
    if len(combats) < 2 or len(labels) < 2:
        return []
    budget = grid.budgets[-1]
    lines = [f"## Summary: the held-out final win rate at {budget:,} env steps, mean over seeds", "",
             "| combat | " + " | ".join(labels) + " |", "|---" * (len(labels) + 1) + "|"]
    for combat in combats:
        row = []
        for label in labels:
            cell = [run for run in runs if run.combat == combat and run.label == label]
            finals = [final_rate(results[run, budget]) for run in cell if (run, budget) in results]
            text = f"{sum(finals) / len(finals):.2f}" if finals else "-"
            if finals and len(finals) < len(cell):
                text += f" [{len(finals)} of {len(cell)} seeds]"
            paper = grid.paper.get(combat, {}).get(cell[0].model)
            row.append(text + ("" if paper is None else f" (paper {rate_text(paper)})"))
        lines.append(f"| {combat} | " + " | ".join(row) + " |")
    return lines + [""]


def transfer_lines(grid: Grid, runs: list[Run], results: dict) -> list[str]:
    """Train small, test large: per ``[transfer]`` pair and label, the final policies on the other
    combat, beside the runs trained there (the same held-out games) and the built-in AI on them."""
    if not grid.transfer:
        return []
    budget = grid.budgets[-1]
    lines = [f"## Train small, test large: the final policies at {budget:,} env steps on another combat", "",
             "| trained on | tested on | model | seeds | on the other combat, mean [95 % interval] | trained there, "
             "final | built-in AI there |", "|---|---|---|---|---|---|---|"]
    for source, targets in grid.transfer.items():
        for target in map(combat_name, targets):
            for label in dict.fromkeys(run.label for run in runs):
                entries = [results[run, budget]["transfer"][target] for run in runs
                           if run.combat == source and run.label == label and (run, budget) in results
                           and target in results[run, budget].get("transfer", {})]
                tested = [t for t in entries if "cannot" not in t]
                direct = [final_rate(results[run, budget]) for run in runs if run.combat == target
                          and run.label == label and (run, budget) in results]
                if entries and not tested:
                    lines.append(f"| {source} | {target} | {label} | - | cannot: {entries[0]['cannot']} | - | - |")
                if not tested:
                    continue
                builtin = sum(t["builtin_win_rate"] for t in tested) / len(tested)
                there = (f"{sum(direct) / len(direct):.2f} ({len(direct)} seed{'s' if len(direct) > 1 else ''})"
                         if direct else "-")
                rates = [t["final_test_win_rate"] for t in tested]
                lines.append(f"| {source} | {target} | {label} | {len(tested)} | {with_interval(rates)} | {there} | "
                             f"{builtin:.2f} |")
    return lines + [""]


def final_rate(result: dict) -> float:
    return result["test"]["final"]["test_win_rate"]


def rate_text(value: float) -> str:
    """A win rate with two decimals, or three where two would round it to 0.00 (the paper's FC, .001)."""
    return f"{value:.3f}" if 0 < value < 0.005 else f"{value:.2f}"


def cell_results(grid: Grid, runs: list[Run], results: dict) -> dict[tuple[str, str, int], list[dict]]:
    """Per (label, model, budget), the finished results over seeds."""
    cells: dict[tuple[str, str, int], list[dict]] = {}
    for run in runs:
        for budget in grid.budgets:
            cells.setdefault((run.label, run.model, budget), [])
            if (run, budget) in results:
                cells[(run.label, run.model, budget)].append(results[(run, budget)])
    return cells


def _combat_section(grid: Grid, combat: str, cells: dict) -> list[str]:
    builtin = builtin_rate(cells)
    lines = [f"## {combat}", ""]
    if builtin is not None:
        lines += [f"The built-in AI on the same held-out games: {builtin:.2f}.", ""]
    return lines + combat_table(grid, combat, cells)


def combat_table(grid: Grid, combat: str, cells: dict) -> list[str]:
    """A combat's table: per label and budget, the held-out finals over seeds, the best kept, the paper's."""
    lines = ["| model | budget | seeds | final, mean [95 % interval] | best kept, mean | paper | each seed's final |",
              "|---|---|---|---|---|---|---|"]
    for (label, model, budget), results in cells.items():
        paper = grid.paper.get(combat, {}).get(model)
        paper_text = "-" if paper is None else rate_text(paper)
        seeds = f"{len(results)} of {len(grid.seeds)}"
        if not results:
            lines.append(f"| {label} | {budget:,} | {seeds} | - | - | {paper_text} | - |")
            continue
        finals = [final_rate(r) for r in results]
        best = [r["test"]["best"]["test_win_rate"] for r in results]
        each = " ".join(f"{f:.2f}" for f in finals)
        lines.append(f"| {label} | {budget:,} | {seeds} | {with_interval(finals)} | "
                     f"{runs_table.mean_interval(best)[0]:.2f} | {paper_text} | {each} |")
    return lines + [""]


def with_interval(values: list[float]) -> str:
    mean, half = runs_table.mean_interval(values)
    if half is None:
        return f"{mean:.2f} (one seed)"
    return f"**{mean:.2f}** [{max(0.0, mean - half):.2f}, {min(1.0, mean + half):.2f}]"


def builtin_rate(cells: dict) -> float | None:
    rates = [r["test"]["builtin_win_rate"] for results in cells.values() for r in results]
    return sum(rates) / len(rates) if rates else None


def evaluation_value(evaluation: dict, quantity: str) -> float | None:
    """An evaluation's ``win_rate``, or its ``diagnostics.NAME`` / ``tactics.NAME`` (None where it has none)."""
    if quantity == "win_rate":
        return evaluation["win_rate"]
    part, _, key = quantity.partition(".")
    return (evaluation.get(part) or {}).get(key)


def curves_of(cells: dict, quantity: str = "win_rate") -> dict[str, tuple[list[int], list[list[float]]]]:
    """Per label, the evaluations' ``quantity`` (``evaluation_value``) at its largest budget with finished runs,
    on the steps where every seed has a value."""
    curves = {}
    for (label, _, _), results in sorted(cells.items(), key=lambda item: -item[0][2]):
        if label in curves or not results:
            continue
        series = [{e["env_steps"]: evaluation_value(e, quantity)
                   for e in runs_table.scheduled(r["evaluations"], r["config"])
                   if evaluation_value(e, quantity) is not None} for r in results]
        steps = sorted(set.intersection(*(set(s) for s in series)))
        if steps:
            curves[label] = (steps, [[s[step] for step in steps] for s in series])
    return {label: curves[label] for label in dict.fromkeys(k[0] for k in cells) if label in curves}


def _unfinished(grid: Grid, runs: list[Run], results: dict) -> list[str]:
    missing = [(run, budget) for run in runs for budget in grid.budgets if (run, budget) not in results]
    if not missing:
        return []
    lines = ["## Not finished", "", f"{len(missing)} runs have no result yet:", ""]
    for run, budget in missing:
        steps = progress(run)
        where = f"at {steps:,} env steps in the runs folder here" if steps else "not started here"
        lines.append(f"- `{run}` to {budget:,} env steps: {where}")
    return lines + [""]
