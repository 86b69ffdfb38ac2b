"""``bicnet bench up``: ``bicnet up`` against the serial trainer on the same run.

Both train the same config (default ``5m_vs_5m``) to the same env steps with the same evaluations,
one after the other on this machine, each as a user runs it: a child process, the whole command.
They make the same number of updates per env step (``updates_per_step`` per ``num_envs``: the
serial trainer by construction, the learner held to it by its own limit and the replay's
samples-per-insert rate limiter). Measured from outside:

- the whole command's wall time (start-up, training, the held-out test, shut-down);
- the training rate: env steps/s and updates/s between the moments the run passed 20 % and
  100 % of its env steps (the serial trainer's evaluation lines; the learner's status in Redis);
- where the CPU goes: each process's CPU seconds (psutil, sampled every ``SAMPLE`` s), by service.

The benchmark starts the Redis that ``bicnet up`` uses (``--redis-url``), to read the learner's
status; it is counted among ``bicnet up``'s processes. Compare the two within one run of the
benchmark: a shared machine's speed changes between runs.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
from rich.console import Console
from rich.table import Table

from control.coordination import Coordinator
from control.supervisor import Supervisor, redis_service

SAMPLE = 0.5  # seconds between looks at the processes and the learner's status
WINDOW_FROM = 0.2  # the training rate is measured from this share of the env steps to the end
EVAL_LINE = re.compile(r"evaluation at ([\d,]+) env steps")


def run_flags(scenario: str, steps: int, eval_every: int, test_episodes: int, seed: int, run_dir: Path) -> list[str]:
    """The config flags both commands get: the same run."""
    return ["--scenario", scenario, "--total-steps", str(steps), "--eval-every", str(eval_every),
            "--test-episodes", str(test_episodes), "--checkpoint-every", str(steps), "--seed", str(seed),
            "--run-dir", str(run_dir)]


class CpuMeter:
    """CPU seconds of a process tree, by service: the largest user + system time seen of each pid."""

    def __init__(self, root: int, extra: tuple[int, ...] = ()):
        self.root, self.extra = root, extra
        self.seen: dict[int, tuple[str, float]] = {}

    def sample(self) -> None:
        try:
            root = psutil.Process(self.root)
            procs = [root, *root.children(recursive=True), *(psutil.Process(p) for p in self.extra)]
        except psutil.NoSuchProcess:
            return
        labels = {}
        for proc in procs:
            try:
                times = proc.cpu_times()
                labels[proc.pid] = label = self._label(proc, labels)
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            self.seen[proc.pid] = (label, max(self.seen.get(proc.pid, ("", 0.0))[1], times.user + times.system))

    def _label(self, proc: psutil.Process, labels: dict[int, str]) -> str:
        argv = proc.cmdline()
        if proc.pid == self.root:
            return "command"
        if not argv and proc.pid in self.seen:  # an ended process not yet reaped shows no argv: it keeps its label
            return self.seen[proc.pid][0]
        if "bicnet.cli" in argv:  # a service (before the names below: its flags may name MLflow)
            return argv[argv.index("bicnet.cli") + 1]
        text = " ".join(argv)
        if "redis-server" in text:
            return "redis"
        if "mlflow" in text or "uvicorn" in text or "gunicorn" in text:
            return "mlflow"
        parent = labels.get(proc.ppid(), "other")
        return "actor" if parent == "actors" else parent

    def by_label(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for label, seconds in self.seen.values():
            out[label] = out.get(label, 0.0) + seconds
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def _rate(points: list[tuple[float, int, int]], steps: int) -> dict:
    """env steps/s and updates/s between the first point at or past ``WINDOW_FROM`` of ``steps`` and
    the first at ``steps``; points are (time, env steps, updates)."""
    start = next((p for p in points if p[1] >= WINDOW_FROM * steps), None)
    end = next((p for p in points if p[1] >= steps), points[-1] if points else None)
    if start is None or end is None or end[0] <= start[0]:
        return {"env_steps_s": None, "updates_s": None}
    dt = end[0] - start[0]
    updates = None if end[2] is None or start[2] is None else (end[2] - start[2]) / dt
    return {"env_steps_s": (end[1] - start[1]) / dt, "updates_s": updates}


def _finish(proc: subprocess.Popen, meter: CpuMeter, started: float, points: list, steps: int, log: Path) -> dict:
    if proc.returncode != 0:
        raise RuntimeError(f"the command exited with code {proc.returncode}; its output: {log}")
    out = log.read_text(errors="replace")
    summary = re.search(r"([\d,]+) env steps, ([\d,]+) updates in ", out)
    if summary is None:
        raise RuntimeError(f"the command printed no summary; its output: {log}")
    env_steps, updates = (int(g.replace(",", "")) for g in summary.groups())
    return {"wall_s": time.monotonic() - started, "env_steps": env_steps, "updates": updates,
            "updates_per_env_step": updates / max(env_steps, 1), **_rate(points, steps),
            "cpu_s": meter.by_label()}


def serial_run(flags: list[str], steps: int, work: Path) -> dict:
    """``bicnet train --serial``: its progress from its evaluation lines (updates: at the end only)."""
    log = work / "serial.out"
    started = time.monotonic()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "bicnet.cli", "train", "--serial", *flags], stdout=out,
                                stderr=subprocess.STDOUT, env=env)
    meter, points, pending = CpuMeter(proc.pid), [], ""
    with open(log, errors="replace") as output:  # read on from where the last look stopped
        while proc.poll() is None:
            meter.sample()
            pending += output.read()
            *lines, pending = pending.split("\n")  # a line still being written waits for the next look
            for m in EVAL_LINE.finditer("\n".join(lines)):
                points.append((time.monotonic(), int(m.group(1).replace(",", "")), None))
            time.sleep(SAMPLE)
    return _finish(proc, meter, started, points, steps, log)


def up_run(flags: list[str], steps: int, num_actors: int, work: Path) -> dict:
    """``bicnet up`` with a Redis of the benchmark's own: its progress from the learner's status."""
    supervisor = Supervisor(work / "bench-logs")
    service, url = redis_service(work / "redis")
    redis = supervisor.start(service)
    coord = Coordinator(url)
    log = work / "up.out"
    try:
        started = time.monotonic()
        with open(log, "w") as out:
            proc = subprocess.Popen([sys.executable, "-m", "bicnet.cli", "up", *flags, "--num-actors",
                                     str(num_actors), "--no-live", "--redis-url", url], stdout=out,
                                    stderr=subprocess.STDOUT)
        meter, points, ready = CpuMeter(proc.pid, extra=(redis.pid,)), [], None
        while proc.poll() is None:
            meter.sample()
            status = coord.status() or {}
            if "env_steps" in status:
                ready = ready or time.monotonic()
                points.append((time.monotonic(), int(float(status["env_steps"])), int(float(status["updates"]))))
            time.sleep(SAMPLE)
        result = _finish(proc, meter, started, points, steps, log)
        result["start_up_s"] = None if ready is None else ready - started
        return result
    finally:
        coord.close()
        supervisor.stop_all()


def bench_up(scenario: str = "5m_vs_5m", steps: int = 20_000, num_actors: int = 1, eval_every: int | None = None,
             test_episodes: int = 100, seed: int = 0, work_dir: str | None = None) -> dict:
    eval_every = eval_every or max(1, steps // 5)
    work = Path(work_dir or tempfile.mkdtemp(prefix="bicnet-bench-up-"))
    work.mkdir(parents=True, exist_ok=True)
    out = {"scenario": scenario, "steps": steps, "num_actors": num_actors, "eval_every": eval_every,
           "test_episodes": test_episodes, "seed": seed, "cpus": os.cpu_count(), "work_dir": str(work)}
    out["serial"] = serial_run(run_flags(scenario, steps, eval_every, test_episodes, seed, work / "serial"), steps,
                               work)
    out["up"] = up_run(run_flags(scenario, steps, eval_every, test_episodes, seed, work / "up"), steps, num_actors,
                       work)
    out["wall_ratio"] = out["serial"]["wall_s"] / out["up"]["wall_s"]
    s, u = out["serial"]["env_steps_s"], out["up"]["env_steps_s"]
    out["training_rate_ratio"] = None if not (s and u) else u / s
    return out


def print_result(r: dict, console: Console | None = None) -> None:
    console = console or Console(width=120)
    table = Table(title=f"bicnet up ({r['num_actors']} actor(s)) against the serial trainer: {r['scenario']}, "
                  f"{r['steps']:,} env steps, {r['cpus']} CPUs")
    for col in ("", "wall s", "env steps/s (training)", "updates/s (training)", "updates per env step",
                "CPU s by process"):
        table.add_column(col, justify="left" if col in ("", "CPU s by process") else "right")
    for name in ("serial", "up"):
        x = r[name]
        fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
        table.add_row(name, f"{x['wall_s']:.0f}", fmt(x["env_steps_s"], ",.0f"), fmt(x["updates_s"], ".1f"),
                      f"{x['updates_per_env_step']:.3f}", ", ".join(f"{k} {v:.0f}" for k, v in x["cpu_s"].items()))
    console.print(table)
    rate = r["training_rate_ratio"]
    console.print(f"bicnet up: {r['wall_ratio']:.2f}x the serial trainer's speed over the whole command"
                  + ("" if rate is None else f", {rate:.2f}x its training rate") +
                  ("" if r["up"].get("start_up_s") is None else f"; its start-up {r['up']['start_up_s']:.0f} s"))
