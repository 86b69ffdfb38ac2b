"""``bicnet reproduce``: the command of experiments/reproduce.py (a grid run, listed or reported), and
with ``--report`` and no grid, every grid of the paper and docs/paper.md (experiments/paper.py)."""

from __future__ import annotations

import fnmatch

from bicnet.outputs import output_dir, output_file
from experiments import paper, reproduce


def add_arguments(p) -> None:
    p.add_argument("grid", metavar="GRID.toml", nargs="?", help="the grid file (experiments/grids/*.toml; "
                   "docs/reproduce.md); left out with --report: every grid of the paper and docs/paper.md")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time, one process and one torch thread each "
                   "(default: 1; 2 on a 2-core machine)")
    p.add_argument("--runs-dir", default="runs", metavar="DIR",
                   help="where the runs go: DIR/GRID/LABEL/COMBAT-sSEED/ (default: runs)")
    p.add_argument("--compile", action="store_true", help="the runs' updates compiled (config compile: BiCNet's "
                   "1.3x faster, docs/bench-learner.md; runs and results of either kind resume and count alike)")
    p.add_argument("--only", action="append", default=[], metavar="PATTERN",
                   help="run (or list) only the runs whose LABEL/COMBAT-sSEED matches this shell pattern, e.g. "
                   "'bicnet-defaultavg/*' or '*/3m_vs_1sz-s[5-9]'; repeat for several (default: every run)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--report", action="store_true", help="render the grid's Markdown report and PNG figures from "
                      "its result files (no runs needed) and exit")
    what.add_argument("--list", "--dry-run", dest="list", action="store_true",
                      help="list every run, done or what it would do, and exit")


def run(args) -> int:
    if args.jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {args.jobs}")
    runs_root = output_dir(args.runs_dir, "--runs-dir")
    if args.grid is None:
        if not args.report:
            raise ValueError("name the grid to run (GRID.toml: experiments/grids/), or --report alone for every grid "
                             "of the paper and docs/paper.md")
        for path in paper.render(runs_root):
            print(path)
        return 0
    grid = reproduce.load_grid(args.grid)
    runs = selected(grid.runs(runs_root, {"compile": True} if args.compile else None), args.only, grid)
    if args.report:
        output_dir(grid.report.parent, f"{grid.path}: report").mkdir(parents=True, exist_ok=True)
        output_file(grid.report, f"{grid.path}: report", ".md")
        for path in reproduce.report(grid, runs_root):
            print(path)
        return 0
    if args.list:
        for line in listing(grid, reproduce.plan(grid, runs)):
            print(line)
        return 0
    output_dir(grid.results, f"{grid.path}: results")
    again = f"bicnet reproduce {args.grid} --runs-dir {args.runs_dir} --jobs {args.jobs}" + (
        " --compile" if args.compile else "") + "".join(f" --only '{pattern}'" for pattern in args.only)
    todo = reproduce.plan(grid, runs)  # only reads: a finished grid is left as it is, lock file and all
    if not todo.left and not todo.unrecorded and not reproduce.missing_transfers(grid, todo):
        print(f"{grid.name}: all {todo.total} runs done, nothing to run; the report: {again} --report")
        return 0
    with reproduce.grid_lock(runs_root / grid.name):
        reproduce.wait_for_old_trainers(runs, print)
        return reproduce.execute(grid, reproduce.plan(grid, runs), jobs=args.jobs, again=again)


def selected(runs: list[reproduce.Run], patterns: list[str], grid: reproduce.Grid) -> list[reproduce.Run]:
    """The runs whose ``LABEL/COMBAT-sSEED`` matches one of ``patterns`` (all of them without any), in
    the grid's order; a pattern that matches no run is an error that lists what there is."""
    if not patterns:
        return runs
    for pattern in patterns:
        if not any(fnmatch.fnmatchcase(str(run), pattern) for run in runs):
            labels = sorted({run.label for run in runs})
            raise ValueError(f"--only {pattern!r} matches no run of {grid.path} (runs are LABEL/COMBAT-sSEED, "
                             f"e.g. {runs[0]}; labels: {', '.join(labels)})")
    return [run for run in runs if any(fnmatch.fnmatchcase(str(run), pattern) for pattern in patterns)]


def listing(grid: reproduce.Grid, todo: reproduce.Plan) -> list[str]:
    """A line per run: the budgets it has finished, and what a run of the grid would do with it."""
    lines = []
    for run in todo.runs:
        state = [f"done at {', '.join(f'{b:,}' for b in sorted(todo.done[run]))}"] if todo.done[run] else []
        if run in todo.left:
            steps = ", ".join(f"{b:,}" for b in todo.left[run])
            state.append(f"to {steps} env steps, {reproduce.how(run, todo.steps[run])}")
        lines.append(f"{run}: {'; '.join(state)}")
    return lines + [f"{grid.name}: {todo.finished} of {todo.total} runs done, {todo.total - todo.finished} to run "
                    f"(runs in {todo.runs[0].dir.parents[1]}, results in {grid.results})"]
