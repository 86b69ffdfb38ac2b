"""``bicnet reproduce``: a grid of real child trainers, killed and resumed, ends with the results of a
grid that was not; finished runs are skipped; bad grids are refused before anything starts; the
report renders from result files alone. Tiny runs only (3 Marines, 4 combats, a few hundred steps)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import psutil
import pytest

from bicnet import cli, diagnostics
from bicnet import config as cfgmod
from bicnet.evaluation import TEST_SEED, builtin_win_rate, evaluate_policy, load_policy
from experiments import reproduce, runs_table
from experiments.train import train

BUDGET, EVERY = 768, 384
# two runs; a checkpoint every 8 batched steps, so that a kill lands after one, far from the end
GRID = f"""\
name = "tiny"
budget = {BUDGET}
eval_every = {EVERY}
test_episodes = 4
combats = ["3m_vs_1sz"]
models = ["bicnet"]
seeds = [0, 1]
results = "results"
report = "report/tiny.md"

[config]
num_envs = 4
batch_size = 8
learning_starts = 16
hidden = 16
max_steps = 30
replay_size = 1000
eval_episodes = 4
checkpoint_every = 32
updates_per_step = 1
"""
RUNS = ("3m_vs_1sz-s0", "3m_vs_1sz-s1")
SINCE_LAST = diagnostics.SINCE_LAST_EVALUATION


def write_grid(folder, text: str = GRID):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tiny.toml").write_text(text)
    return folder / "tiny.toml"


def launch(grid, *extra) -> subprocess.Popen:
    """``bicnet reproduce`` as a user runs it, in a session of its own (its process group is killable)."""
    argv = [sys.executable, "-m", "bicnet.cli", "reproduce", str(grid), "--jobs", "2",
            "--runs-dir", str(grid.parent / "runs"), *extra]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)


def finish(process: subprocess.Popen, timeout: float = 150) -> tuple[int, str]:
    out, _ = process.communicate(timeout=timeout)
    return process.returncode, out


def run_dirs(grid):
    return [grid.parent / "runs" / "tiny" / "bicnet" / name for name in RUNS]


def results(grid) -> dict[str, dict]:
    return {name: json.loads((grid.parent / "results" / "bicnet" / f"{name}.json").read_text()) for name in RUNS}


def wait_until(condition, what: str, process: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if process.poll() is not None:
            pytest.fail(f"bicnet reproduce exited ({process.returncode}) before {what}:\n{process.stdout.read()}")
        assert time.monotonic() < deadline, f"no {what} after {timeout} s"
        time.sleep(0.05)


def trainers(grid) -> list[psutil.Process]:
    """The live trainers of the grid's runs (zombies, whose parent died, do not count)."""
    runs = str(grid.parent / "runs")
    found = []
    for p in psutil.process_iter(["cmdline", "status"]):
        cmdline = p.info["cmdline"] or []
        if "train" in cmdline and any(runs in part for part in cmdline) and p.info["status"] != psutil.STATUS_ZOMBIE:
            found.append(p)
    return found


class Uninterrupted:
    """The tiny grid run once from start to end, in the background: it trains beside the first
    phases of the interrupted grid, and ``grid()`` waits for it where it is needed."""

    def __init__(self, folder):
        self.folder = write_grid(folder)
        self.process = launch(self.folder)
        self.out: str | None = None

    def grid(self):
        if self.out is None:
            code, self.out = finish(self.process)
            assert code == 0, self.out
            assert self.out.count("done bicnet/3m_vs_1sz-s") == 2 and "all 2 runs of tiny done" in self.out, self.out
        return self.folder


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    background = Uninterrupted(tmp_path_factory.mktemp("uninterrupted"))
    yield background
    if background.process.poll() is None:  # a test failed before it waited
        background.process.send_signal(signal.SIGINT)
        background.process.communicate(timeout=120)


# ---------------------------------------------------------------------- killed, resumed == uninterrupted
@pytest.mark.slow(40)
def test_a_killed_and_interrupted_grid_resumes_to_the_results_of_an_uninterrupted_one(tmp_path, uninterrupted):
    grid = write_grid(tmp_path)
    dirs = run_dirs(grid)

    # 1. SIGKILL of the whole process group of reproduce, once both runs have a checkpoint: its
    # trainers die with it (they live in sessions of their own, and get SIGTERM when it dies)
    process = launch(grid)
    wait_until(lambda: all((d / "checkpoint.pt").exists() for d in dirs), "a checkpoint of each run", process)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait(30)
    deadline = time.monotonic() + 30
    while trainers(grid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert trainers(grid) == [], "trainers outlived their killed reproduce"
    assert not any((d / "test.json").exists() for d in dirs), "a run finished before the kill: nothing to resume"
    assert not (tmp_path / "results").exists() or not list((tmp_path / "results").rglob("*.json"))

    # 2. resumed from the checkpoints, then Ctrl-C (SIGINT to reproduce alone): each run stops at a
    # step boundary, evaluates, checkpoints and tests what it has
    started = time.time()
    process = launch(grid)
    wait_until(lambda: all(d.joinpath("checkpoint.pt").stat().st_mtime > started for d in dirs),
               "a new checkpoint of each resumed run", process)
    process.send_signal(signal.SIGINT)
    code, out = finish(process)
    assert code == 130, out
    assert out.count("resuming from its checkpoint") == 2, out
    assert "stopping 2 run(s)" in out and f"resume with: bicnet reproduce {grid}" in out, out
    stopped_at = {}
    for name, d in zip(RUNS, dirs, strict=True):
        stopped_at[name] = json.loads((d / "test.json").read_text())["final"]["env_steps"]
        assert 0 < stopped_at[name] < BUDGET, (name, stopped_at[name], out)
    assert trainers(grid) == []

    # 3. resumed to the end
    code, out = finish(launch(grid))
    assert code == 0 and out.count("resuming from its checkpoint") == 2, out
    for d in dirs:  # each start of a trainer, as train.log has it: from scratch once, then twice resumed
        starts = [line for line in (d / "train.log").read_text().splitlines() if line.startswith("--- bicnet")]
        assert ["--resume" in line for line in starts] == [False, True, True], starts

    want, got = results(uninterrupted.grid()), results(grid)
    for name in RUNS:
        assert_same_result(got[name], want[name], stopped_at[name])


def assert_same_result(got: dict, want: dict, stopped_at: int) -> None:
    """Equal but for what the trainer's resume does not promise: a run stopped by Ctrl-C evaluates
    where it stopped (one evaluation more, which may become its best), and the next evaluation's
    counts since the previous one then differ (tests/test_train.py excludes the same)."""
    assert got["config"] == {**want["config"], "run_dir": got["config"]["run_dir"]}
    assert got["grid"] == want["grid"] and (got["variant"], got["scenario"], got["seed"]) == \
        (want["variant"], want["scenario"], want["seed"])
    assert got["test"]["final"] == want["test"]["final"]
    # every start of the trainer recorded its machine: the killed and resumed run three times, from 0 on
    assert [m["from_env_steps"] for m in want["machines"]] == [0]
    starts = [m["from_env_steps"] for m in got["machines"]]
    assert len(starts) == 3 and starts[0] == 0 and starts == sorted(starts), starts
    assert all(m == dict(want["machines"][0], from_env_steps=m["from_env_steps"]) for m in got["machines"])
    assert got["test"]["builtin_win_rate"] == want["test"]["builtin_win_rate"]
    if got["test"]["best"]["env_steps"] != want["test"]["best"]["env_steps"]:
        assert got["test"]["best"]["env_steps"] == stopped_at, (got["test"], want["test"])
    want_steps = [e["env_steps"] for e in want["evaluations"]]
    assert want_steps == [EVERY, BUDGET]
    got_steps = [e["env_steps"] for e in got["evaluations"]]
    assert [s for s in got_steps if s not in want_steps] == ([] if stopped_at in want_steps else [stopped_at])
    assert runs_table.scheduled(got["evaluations"], got["config"]) == \
        [e for e in got["evaluations"] if e["env_steps"] in want_steps]
    whole = 0
    for k, step in enumerate(want_steps):
        mine = got["evaluations"][got_steps.index(step)]
        theirs = want["evaluations"][k]
        before_mine = got_steps[got_steps.index(step) - 1] if got_steps.index(step) else None
        before_theirs = want_steps[k - 1] if k else None
        same = True
        if before_mine != before_theirs:
            mine, theirs, same = without_since_last(mine), without_since_last(theirs), False
        if kept_before(got["evaluations"], step) != kept_before(want["evaluations"], step):  # the stop's is kept
            mine, theirs, same = without_the_best_kept(mine), without_the_best_kept(theirs), False
        whole += same
        assert mine == theirs, step
    assert whole >= 1  # the last evaluation follows the same one in both runs: equal in everything


def without_since_last(evaluation: dict) -> dict:
    return dict(evaluation, diagnostics={k: v for k, v in evaluation["diagnostics"].items() if k not in SINCE_LAST})


def kept_before(evaluations: list[dict], step: int) -> int | None:
    """The env steps of the best policy a run kept when it evaluated at ``step`` (ties go to the later)."""
    best = None
    for e in evaluations:
        if e["env_steps"] >= step:
            break
        if best is None or e["win_rate"] >= best["win_rate"]:
            best = e
    return None if best is None else best["env_steps"]


def without_the_best_kept(evaluation: dict) -> dict:
    return dict(evaluation, diagnostics={k: v for k, v in evaluation["diagnostics"].items()
                                         if k not in diagnostics.OF_THE_BEST_KEPT})


# ---------------------------------------------------------------------- finished runs are skipped
@pytest.mark.slow(12)
def test_a_finished_grid_is_skipped_without_recomputing_anything(uninterrupted):
    grid = uninterrupted.grid()
    files = sorted(p for p in grid.parent.rglob("*") if p.is_file())
    before = {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in files}
    code, out = finish(launch(grid))
    assert code == 0, out
    assert "tiny: all 2 runs done, nothing to run" in out and "start " not in out, out
    assert {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in files} == before
    listed = subprocess.run([sys.executable, "-m", "bicnet.cli", "reproduce", str(grid), "--list",
                             "--runs-dir", str(grid.parent / "runs")], capture_output=True, text=True)
    assert listed.returncode == 0 and f"bicnet/3m_vs_1sz-s1: done at {BUDGET}" in listed.stdout, listed
    assert "tiny: 2 of 2 runs done, 0 to run" in listed.stdout


# ---------------------------------------------------------------------- train small, test large
@pytest.mark.slow(15)
def test_transfer_plays_the_final_policies_on_another_combat_into_the_results_and_the_report(tmp_path, uninterrupted):
    shutil.copytree(uninterrupted.grid().parent, tmp_path / "g")
    grid = write_grid(tmp_path / "g", GRID.replace("[config]", '[transfer]\n3m_vs_1sz = ["5m_vs_5m"]\n[config]'))
    first, second = run_dirs(grid)
    (second / "checkpoint.pt").unlink()  # as if it had trained on another machine
    code, out = finish(launch(grid))
    assert code == 0, out
    assert "transfer: bicnet/3m_vs_1sz-s0 on 5m_vs_5m: " in out, out
    assert f"transfer: bicnet/3m_vs_1sz-s1 has no checkpoint here ({second / 'checkpoint.pt'})" in out, out
    got = results(grid)
    assert "transfer" not in got["3m_vs_1sz-s1"]
    tested = got["3m_vs_1sz-s0"]["transfer"]["5m_vs_5m"]
    # the same games, the same policy: exactly what `bicnet eval --checkpoint ... --scenario` plays
    policy, cfg = load_policy(str(first / "checkpoint.pt"), scenario="5m_vs_5m")
    assert tested == {"final_test_win_rate": evaluate_policy(policy, cfg, 4, seed=TEST_SEED),
                      "builtin_win_rate": builtin_win_rate(cfg, 4, TEST_SEED), "episodes": 4, "seed": TEST_SEED}
    assert cli.main(["reproduce", str(grid), "--runs-dir", str(grid.parent / "runs"), "--report"]) == 0
    report = (grid.parent / "report" / "tiny.md").read_text()
    assert "## Train small, test large: the final policies at 768 env steps on another combat" in report
    assert f"| 3m_vs_1sz | 5m_vs_5m | bicnet | 1 | {tested['final_test_win_rate']:.2f} (one seed) | - | " in report


def test_a_final_policy_that_cannot_command_the_other_team_is_recorded_as_such(tmp_path):
    text = GRID.replace('models = ["bicnet"]', 'models = ["fc"]').replace(
        "[config]", '[transfer]\n3m_vs_1sz = ["5m_vs_5m"]\n[config]')
    grid = reproduce.load_grid(write_grid(tmp_path, text))
    run = grid.runs(tmp_path / "runs")[0]
    train(run.cfg, steps=32, progress=False)  # a real FC checkpoint: its input layer is sized for 3 Marines
    result = fake_result(run, [0.5, 0.5], final=0.5, best=0.5)
    todo = reproduce.Plan([run], {run: {BUDGET: result}}, {}, {run: BUDGET}, [])
    assert reproduce.missing_transfers(grid, todo) == [(run, ["5m_vs_5m"])]
    said = []
    reproduce.run_transfer_tests(grid, todo, run, ["5m_vs_5m"], said.append)
    saved = json.loads((tmp_path / "results" / "fc" / "3m_vs_1sz-s0.json").read_text())
    cannot = saved["transfer"]["5m_vs_5m"]["cannot"]
    assert "(fc, trained on 3m_vs_1sz) cannot command 5m_vs_5m" in cannot and cannot in said[-1], said
    assert reproduce.missing_transfers(grid, todo) == []  # not tried again
    assert f"| 3m_vs_1sz | 5m_vs_5m | fc | - | cannot: {cannot} | - | - |" in "\n".join(
        reproduce.transfer_lines(grid, [run], {(run, BUDGET): saved}))


# ---------------------------------------------------------------------- bad grids
@pytest.mark.parametrize("change, message", [
    (('models = ["bicnet"]', 'models = ["bicnett"]'), "models: unknown model 'bicnett'; models: bicnet, commnet"),
    (('combats = ["3m_vs_1sz"]', 'combats = ["3m_vs_1zz"]'), "combats: unknown scenario '3m_vs_1zz'; known"),
    (('combats = ["3m_vs_1sz"]', 'combats = ["nowhere.toml"]'), "nowhere.toml"),
    (("hidden = 16", "hiden = 16"), "[config]: unknown key 'hiden' (did you mean 'hidden'?)"),
    (("hidden = 16", 'hidden = "16"'), "[config]: key 'hidden' must be an integer, got str '16'"),
    (("hidden = 16", "seed = 3"), "[config]: 'seed' is set by the grid, per run: give seeds instead"),
    (("hidden = 16", "keep_best = false"), "keep_best = false leaves a run without its held-out test"),
    (("seeds = [0, 1]", "seed = [0, 1]"), "unknown key 'seed' (did you mean 'seeds'?)"),
    (("seeds = [0, 1]", "seeds = [0, 0]"), "seeds [0, 0] repeat a seed"),
    (("seeds = [0, 1]", "seeds = []"), "seeds is an empty list"),
    ((f"budget = {BUDGET}", "budget = 400"), f"budget 400 is not a multiple of eval_every {EVERY}"),
    ((f"budget = {BUDGET}", "budget = 0"), "budget must be an integer >= 1, got 0"),
    (('results = "results"\n', ""), "missing 'results'"),
    ((f"budget = {BUDGET}", "budget = "), "not valid TOML: Invalid value (at line 2"),
    (("[config]", '[variants]\navg = {policy_averag = 0.1}\n[config]'),
     "[variants.avg]: unknown key 'policy_averag' (did you mean 'policy_average'?)"),
    (("[config]", '[paper]\n3m_vs_1sz = {comnet = 0.5}\n[config]'), "'comnet' is not a model of the grid"),
    (("[config]", '[paper]\n5m_vs_5m = {bicnet = 0.5}\n[config]'), "'5m_vs_5m' is not a combat of the grid"),
    (("[config]", '[transfer]\n5m_vs_5m = ["15m_vs_16m"]\n[config]'),
     "[transfer] '5m_vs_5m' is not one of the grid's combats (3m_vs_1sz)"),
    (("[config]", '[transfer]\n3m_vs_1sz = ["5m_vs_55m"]\n[config]'), "3m_vs_1sz: unknown scenario '5m_vs_55m'"),
])
def test_a_bad_grid_is_refused_naming_the_problem_before_anything_runs(tmp_path, capsys, change, message):
    grid = write_grid(tmp_path, GRID.replace(*change))
    assert cli.main(["reproduce", str(grid), "--runs-dir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"bicnet reproduce: error: {grid}") and message in err, err
    assert not (tmp_path / "runs").exists() and not (tmp_path / "results").exists()


def test_a_missing_grid_file_is_named(tmp_path, capsys):
    assert cli.main(["reproduce", str(tmp_path / "nope.toml")]) == 2
    assert f"error: {tmp_path / 'nope.toml'}: no such grid file" in capsys.readouterr().err


def test_a_run_or_a_result_of_another_config_is_an_error_naming_it(tmp_path, capsys):
    grid = write_grid(tmp_path)
    run = reproduce.load_grid(grid).runs(tmp_path / "runs")[1]
    cfgmod.save(cfgmod.apply_overrides(run.cfg, {"hidden": 32}), run.dir / "config.toml")
    argv = ["reproduce", str(grid), "--runs-dir", str(tmp_path / "runs")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert f"{run.dir}: trained with another config than the grid's now: hidden 32 (the grid: 16)" in err, err
    assert not list((tmp_path / "runs").rglob("train.log"))  # nothing started

    (run.dir / "config.toml").unlink()
    result = fake_result(run, [0.5, 0.5], final=0.5, best=0.5)
    result["config"]["actor_lr"] = 0.001
    runs_table.write_result(result, tmp_path / "results")
    assert cli.main(argv) == 2
    path = tmp_path / "results" / "bicnet" / "3m_vs_1sz-s1.json"
    assert f"{path}: trained with another config than the grid's now: actor_lr 0.001 (the grid: 0.002)" in \
        capsys.readouterr().err


def test_how_a_run_is_computed_is_no_difference_of_config(tmp_path):
    grid = reproduce.load_grid(write_grid(tmp_path))
    eager, compiled = grid.runs(tmp_path / "runs")[1], grid.runs(tmp_path / "runs", {"compile": True})[1]
    assert (eager.cfg.compile, compiled.cfg.compile) == (False, True)
    saved = {**cfgmod.to_dict(eager.cfg), "device": "cuda", "run_dir": "elsewhere"}
    assert reproduce.config_differences(saved, compiled.cfg) == []  # a grid goes on compiled, or on another device
    assert reproduce.config_differences({**saved, "hidden": 32}, compiled.cfg) == ["hidden 32 (the grid: 16)"]


def test_a_saved_config_that_lacks_a_newer_field_ran_with_its_value_from_before_the_field(tmp_path):
    run = reproduce.load_grid(write_grid(tmp_path)).runs(tmp_path / "runs")[0]
    saved = {k: v for k, v in cfgmod.to_dict(run.cfg).items() if k != "average_restart"}  # saved before session 19
    restarting = replace(run.cfg, average_restart=0.2)
    assert reproduce.config_differences(saved, restarting) == ["average_restart 0.0 (the grid: 0.2)"]
    assert reproduce.config_differences(saved, replace(run.cfg, average_restart=0.0)) == []


def test_a_larger_budget_is_no_difference_unless_the_learning_rates_decay_over_it(tmp_path):
    grown = reproduce.load_grid(write_grid(tmp_path, GRID.replace(f"budget = {BUDGET}", f"budget = [{BUDGET}, 1536]")))
    run = grown.runs(tmp_path / "runs")[0]
    assert run.cfg.total_steps == 1536
    saved = {**cfgmod.to_dict(run.cfg), "total_steps": BUDGET}  # a run of the grid before it grew
    assert reproduce.config_differences(saved, run.cfg) == []  # total_steps sets nothing else
    decaying = reproduce.load_grid(write_grid(tmp_path, GRID.replace(f"budget = {BUDGET}", "budget = [768, 1536]")
                                              .replace("[config]", "[config]\nlr_final = 0.5"))).runs(tmp_path / "r")[0]
    saved = {**cfgmod.to_dict(decaying.cfg), "total_steps": BUDGET}
    assert reproduce.config_differences(saved, decaying.cfg) == [f"total_steps {BUDGET} (the grid: 1536)"]


# ---------------------------------------------------------------------- the report, from result files alone
def fake_result(run, curve: list[float], *, final: float, best: float, extra: dict | None = None,
                machines: list[dict] | None = None) -> dict:
    """A finished run's result file as reproduce writes it, with ``curve`` evaluated every EVERY steps."""
    evaluations = [{"env_steps": EVERY * (k + 1), "win_rate": w, "diagnostics": {}} for k, w in enumerate(curve)]
    if extra:  # an evaluation off the schedule (where a Ctrl-C stopped the run)
        evaluations.insert(0, {"env_steps": 100, "diagnostics": {}, **extra})
    steps = evaluations[-1]["env_steps"]
    return {"variant": run.label, "scenario": run.combat, "seed": run.seed, "config": cfgmod.to_dict(run.cfg),
            "evaluations": evaluations,
            "test": {"episodes": 4, "seed": 2_000_000, "builtin_win_rate": 0.25,
                     "final": {"env_steps": steps, "evaluation_win_rate": curve[-1], "test_win_rate": final},
                     "best": {"env_steps": steps, "evaluation_win_rate": max(curve), "test_win_rate": best}},
            "grid": {"name": "tiny", "model": run.model, "variant": run.variant, "label": run.label,
                     "budget": steps}, **({"machines": machines} if machines else {})}


def machine(arithmetic: str, cpu: str, from_env_steps: int = 0) -> dict:
    return {"from_env_steps": from_env_steps, "cpu": cpu, "torch": "2.13.0+cpu", "numpy": "2.4.6",
            "cpu_capability": "AVX2", "torch_threads": 1, "arithmetic": arithmetic}


def test_the_report_renders_markdown_and_a_png_from_result_files_alone(tmp_path):
    text = GRID.replace("seeds = [0, 1]", "seeds = [0, 1, 2]").replace('models = ["bicnet"]',
                                                                       'models = ["bicnet", "commnet"]')
    grid = write_grid(tmp_path, text + '\n[paper]\nsource = "the paper, Table 1"\n3m_vs_1sz = {bicnet = 0.64}\n')
    runs = {(r.model, r.seed): r for r in reproduce.load_grid(grid).runs(tmp_path / "runs")}
    machines = {0: [machine("aaaaaaaaaaaa", "CPU A")], 1: [machine("aaaaaaaaaaaa", "CPU A"),
                                                             machine("bbbbbbbbbbbb", "CPU B", 256)]}
    for seed, final, best in ((0, 0.6, 0.9), (1, 0.7, 1.0), (2, 0.8, 0.8)):
        extra = {"win_rate": 1.0} if seed == 0 else None
        runs_table.write_result(fake_result(runs["bicnet", seed], [0.2, final], final=final, best=best, extra=extra,
                                            machines=machines.get(seed)), tmp_path / "results")
    runs_table.write_result(fake_result(runs["commnet", 0], [0.1, 0.5], final=0.5, best=0.5), tmp_path / "results")

    argv = ["reproduce", str(grid), "--report", "--runs-dir", str(tmp_path / "runs")]
    assert cli.main(argv) == 0
    assert not (tmp_path / "runs").exists()  # no runs needed, none made
    report = (tmp_path / "report" / "tiny.md").read_text()
    assert "**4 of 6 runs finished**" in report and "the paper, Table 1" in report
    assert "The built-in AI on the same held-out games: 0.25." in report
    # mean 0.70, s 0.10, t(0.975, 2) = 4.303: +- 0.248
    assert f"| bicnet | {BUDGET} | 3 of 3 | **0.70** [0.45, 0.95] | 0.90 | 0.64 | 0.60 0.70 0.80 |" in report, report
    assert f"| commnet | {BUDGET} | 1 of 3 | 0.50 (one seed) | 0.50 | - | 0.50 |" in report, report
    assert f"- `commnet/3m_vs_1sz-s1` to {BUDGET} env steps: not started here" in report
    assert "![3m_vs_1sz](tiny-3m_vs_1sz.png)" in report
    assert (tmp_path / "report" / "tiny-3m_vs_1sz.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # seed 1 resumed on machine B: it counts under both; two results record no machine
    assert "| `aaaaaaaaaaaa` | CPU A | 2.13.0+cpu, AVX2 | 2 |" in report, report
    assert "| `bbbbbbbbbbbb` | CPU B | 2.13.0+cpu, AVX2 | 1 |" in report, report
    assert "| - | not recorded (run before the record existed) | | 2 |" in report, report


def test_the_report_draws_the_curves_the_grid_names(tmp_path):
    text = GRID.replace("[config]", 'curves = ["diagnostics.mean_q", "tactics.collisions"]\n[config]')
    grid = write_grid(tmp_path, text)
    runs = reproduce.load_grid(grid).runs(tmp_path / "runs")
    for run, q, collisions in zip(runs, ([1.0, 2.0], [3.0, 5.0]), ([0.5, None], [1.5, 2.5]), strict=True):
        result = fake_result(run, [0.2, 0.4], final=0.4, best=0.4)
        for evaluation, q_value, count in zip(result["evaluations"], q, collisions, strict=True):
            evaluation["diagnostics"]["mean_q"] = q_value
            evaluation["tactics"] = {"collisions": count}
        runs_table.write_result(result, tmp_path / "results")
    assert cli.main(["reproduce", str(grid), "--report", "--runs-dir", str(tmp_path / "runs")]) == 0
    report = (tmp_path / "report" / "tiny.md").read_text()
    for name in ("diagnostics-mean_q", "tactics-collisions"):
        png = tmp_path / "report" / f"tiny-3m_vs_1sz-{name}.png"
        assert f"]({png.name})" in report and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    loaded = reproduce.load_grid(grid)
    results = {(run, BUDGET): reproduce.saved_results(loaded, run)[BUDGET] for run in runs}
    cells = reproduce.cell_results(loaded, runs, results)
    assert reproduce.curves_of(cells, "diagnostics.mean_q") == {"bicnet": ([EVERY, BUDGET], [[1.0, 2.0], [3.0, 5.0]])}
    # a step where a seed has no value (a tactic of units the combat lacks) is left out
    assert reproduce.curves_of(cells, "tactics.collisions") == {"bicnet": ([EVERY], [[0.5], [1.5]])}


@pytest.mark.parametrize("curve, message", [("mean_q", "'mean_q' must be diagnostics.NAME or tactics.NAME"),
                                            ("tactics.colisions", "unknown tactic 'colisions'; tactics: ")])
def test_a_curve_the_evaluations_have_not_is_refused(tmp_path, capsys, curve, message):
    grid = write_grid(tmp_path, GRID.replace("[config]", f'curves = ["{curve}"]\n[config]'))
    assert cli.main(["reproduce", str(grid), "--list", "--runs-dir", str(tmp_path / "runs")]) == 2
    assert message in capsys.readouterr().err


def test_only_runs_the_runs_its_patterns_match_and_refuses_one_that_matches_none(tmp_path, capsys):
    grid = write_grid(tmp_path)
    runs = ["--runs-dir", str(tmp_path / "runs")]
    assert cli.main(["reproduce", str(grid), "--list", *runs, "--only", "bicnet/*-s1"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in listed[:-1]] == ["bicnet/3m_vs_1sz-s1"]
    assert listed[-1].startswith("tiny: 0 of 1 runs done")
    assert cli.main(["reproduce", str(grid), "--list", *runs, "--only", "*-s1", "--only", "*-s0"]) == 0
    assert [line.split(":")[0] for line in capsys.readouterr().out.splitlines()[:-1]] == [f"bicnet/{r}" for r in RUNS]
    assert cli.main(["reproduce", str(grid), "--list", *runs, "--only", "commnet/*"]) == 2
    err = capsys.readouterr().err
    assert "--only 'commnet/*' matches no run" in err and "labels: bicnet" in err


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[1] / "experiments" / "grids").glob("*.toml")),
                         ids=lambda p: p.stem)
def test_every_shipped_grid_loads_and_its_runs_are_valid(path, tmp_path):
    grid = reproduce.load_grid(path)
    runs = grid.runs(tmp_path)
    assert len(runs) == len(grid.combats) * len(grid.models) * len(grid.variants) * len(grid.seeds)
    assert grid.results.is_relative_to(Path(__file__).parents[1] / "docs")  # results are committed, in docs/


def test_the_t_interval_and_the_schedule():
    assert runs_table.mean_interval([0.5]) == (0.5, None)
    mean, half = runs_table.mean_interval([0.6, 0.7, 0.8])
    assert mean == pytest.approx(0.7) and half == pytest.approx(4.303 * 0.1 / 3 ** 0.5)
    mean, half = runs_table.mean_interval([0.0, 1.0] * 30)  # 59 degrees of freedom: t 2.001
    assert half == pytest.approx(2.001 * (60 / 59) ** 0.5 * 0.5 / 60 ** 0.5, rel=1e-3)
    evaluations = [{"env_steps": s} for s in (96, 100, 192, 196, 384)]
    kept = runs_table.scheduled(evaluations, {"eval_every": 96, "num_envs": 4})
    assert [e["env_steps"] for e in kept] == [96, 192, 384]


# ---------------------------------------------------------------------- docs/paper.md
def test_the_paper_page_puts_each_grid_beside_the_papers_numbers(tmp_path):
    """``bicnet reproduce --report``'s page from fake result files of a Table 1 and a tactics grid: the
    means with their intervals beside the paper's and the rule-based columns, the goals counted on what
    finished, Figure 3's first evaluations above the built-in AI, the tactic metrics first and last."""
    from experiments import paper

    table1 = write_grid(tmp_path / "t1", GRID.replace('combats = ["3m_vs_1sz"]', 'combats = ["10m_vs_13z", "5m_vs_5m"]')
                        .replace('models = ["bicnet"]', 'models = ["bicnet", "commnet"]')
                        + '\n[paper]\nsource = "Table 1"\n10m_vs_13z = {bicnet = 0.64, commnet = 0.44}\n'
                        '5m_vs_5m = {bicnet = 0.92, commnet = 0.95}\n')
    tactics = write_grid(tmp_path / "tac", GRID.replace("[config]", 'curves = ["tactics.collision_rate"]\n[config]'))
    runs = {(r.combat, r.model, r.seed): r for r in reproduce.load_grid(table1).runs(tmp_path / "runs")}
    for key, curve in {("10m_vs_13z", "bicnet", 0): [0.2, 0.7], ("10m_vs_13z", "bicnet", 1): [0.6, 0.8],
                       ("10m_vs_13z", "commnet", 0): [0.1, 0.3], ("5m_vs_5m", "bicnet", 0): [0.5, 0.5],
                       ("5m_vs_5m", "commnet", 0): [0.6, 0.96]}.items():
        result = fake_result(runs[key], curve, final=curve[-1], best=max(curve))
        runs_table.write_result(result, tmp_path / "t1" / "results")
    tactic_runs = reproduce.load_grid(tactics).runs(tmp_path / "runs")
    for run, collisions in zip(tactic_runs, ([0.4, 0.1], [0.2, 0.1]), strict=True):
        result = fake_result(run, [0.5, 1.0], final=1.0, best=1.0)
        for evaluation, rate in zip(result["evaluations"], collisions, strict=True):
            evaluation["tactics"] = {"collision_rate": rate}
        runs_table.write_result(result, tmp_path / "tac" / "results")
    rules = tmp_path / "rules.json"
    rules.write_text(json.dumps({"results": [{"scenario": "10m_vs_13z", "policy": "builtin", "win_rate": 0.49,
                                              "paper": 0.55}]}))
    out = tmp_path / "docs" / "paper.md"
    out.parent.mkdir()

    written = paper.render(tmp_path / "runs", out, grids={"table1": table1, "tactics": tactics}, rules=rules,
                           fig4=tmp_path / "none.json")
    page = out.read_text()
    assert out in written and (tmp_path / "t1" / "report" / "tiny.md").exists()  # each grid's report too
    # mean 0.75, s 0.0707, t(0.975, 1) = 12.71: +- 0.635
    assert "| 10m_vs_13z | 0.49 / 0.55 | - | - | 0.30 (1) / 0.44 | **0.75** [0.11, 1.00] (2) / 0.64 |" in page, page
    assert "| 5m_vs_5m | - | - | - | 0.96 (1) / 0.95 | 0.50 (1) / 0.92 |" in page, page
    assert "at or above the paper's BiCNet: **1 of 2** combats measured (10m_vs_13z)" in page
    assert "best of the 2 models: **1 of 2** combats with every model measured (10m_vs_13z)" in page
    # the last half's evaluations (one each here: 0.7 and 0.8), the final / best kept tests
    assert "| 10m_vs_13z | 0.30 - 0.30; 0.30 / 0.30 | 0.75 - 0.75; 0.75 / 0.75 |" in page, page
    # Figure 3: the first evaluation at or above the built-in AI's held-out 0.25, each seed
    assert f"| bicnet | 2 | {BUDGET:,}, {EVERY:,} |" in page and f"| commnet | 1 | {BUDGET:,} |" in page, page
    assert (tmp_path / "docs" / "paper-fig3.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    row = "| Figure 6 | 3m_vs_1sz | 2 of 2 | **1.00** [1.00, 1.00] | tactics.collision_rate | 0.30 | 0.10 |"
    assert row in page, page
    assert "Not measured: `python -m experiments.critic_embedding" in page  # no Figure 4 result: said, not faked


def test_reproduce_without_a_grid_only_reports(capsys):
    assert cli.main(["reproduce"]) == 2
    assert "name the grid to run" in capsys.readouterr().err
