"""``bicnet bench soak``: the service as ``bicnet up`` runs it (rate limiter, keys, restarts on), for
a long while, sampled every minute: does anything grow, stall or fall over?

Each sample: every service's resident memory (its whole process tree: the actors' parent and its
children), the replay server's gaps, duplicates and size, the learner's updates and its share of
time waiting for minibatches, restarts, and between samples the weights broadcast latency (from a
version's publication, ``weights:info``, to the last actor's heartbeat reporting it). The summary
gives each service's memory slope (MB per minute, least squares over the samples after the first
``warmup_minutes``: flat is the goal) and the latency percentiles. Results: JSON (``--out``).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import psutil
from rich.progress import Progress

from control.coordination import Coordinator
from control.supervisor import Supervisor
from experiments.bench_system import bench_config, broadcast_latencies, running

SERVICES = ("redis", "replay", "learner", "actors")


def tree_rss_mb(pid: int) -> float:
    """Resident memory of a process and all its descendants, in MB (0 if it is gone)."""
    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0.0
    total = 0
    for proc in procs:
        try:
            total += proc.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total / 2**20


def slope_mb_per_min(samples: list[dict], name: str, warmup_minutes: float, *, full: bool = False) -> float | None:
    """Least-squares MB per minute of ``name`` over the samples after ``warmup_minutes`` (with ``full``:
    over those taken once the replay stopped growing, which leaves out the table filling up)."""
    largest = max((s["replay"]["size"] for s in samples), default=0)
    points = [(s["minute"], s["rss_mb"][name]) for s in samples if s["minute"] >= warmup_minutes
              and (not full or s["replay"]["size"] == largest)]
    if len(points) < 3:
        return None
    x, y = np.array(points).T
    return float(np.polyfit(x, y, 1)[0])


def soak(num_actors: int = 16, minutes: float = 30.0, *, scenario: str = "3m_vs_1sz", warmup_minutes: float = 5.0,
         every: float = 60.0, work_dir: Path | None = None, show_progress: bool = True, **config) -> dict:
    """``config``: TrainConfig fields to change (a smoke test's smaller networks and earlier start)."""
    samples: list[dict] = []
    latencies: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bicnet-soak-") as tmp:
        cfg = replace(bench_config(scenario, Path(work_dir or tmp) / "soak"), **config)
        # crashed services come back, as under bicnet up, and are counted
        with running(cfg, num_actors, rate_limit=True, heartbeat=0.2, heartbeat_ttl=5, max_restarts=3,
                     redis_password="soak") as (supervisor, coord, replay, _), \
                Progress(disable=not show_progress, transient=True) as progress:
            task = progress.add_task(f"soak, {num_actors} actors", total=minutes * 60)
            start = time.monotonic()
            while (elapsed := time.monotonic() - start) < minutes * 60:
                latencies += broadcast_latencies(coord, every, check=supervisor.check)
                samples.append(_sample(elapsed / 60, supervisor, coord, replay))
                progress.update(task, completed=min(time.monotonic() - start, minutes * 60))
    return _summary(samples, latencies, num_actors, minutes, scenario, warmup_minutes)


def _sample(minute: float, supervisor: Supervisor, coord: Coordinator, replay) -> dict:
    stats, status = replay.stats(), coord.status()
    return {
        "minute": round(minute, 2),
        "rss_mb": {name: round(tree_rss_mb(supervisor.running[name].process.pid), 1) for name in SERVICES},
        "restarts": {name: supervisor.running[name].restarts for name in SERVICES},
        "replay": {k: stats[k] for k in ("size", "inserted", "gaps", "duplicates", "refused", "late")},
        "learner": {"updates": int(float(status.get("updates") or 0)),
                    "env_steps": int(float(status.get("env_steps") or 0))},
        "actors_alive": len(coord.actors()),
    }


def _summary(samples, latencies, num_actors, minutes, scenario, warmup_minutes) -> dict:
    ms = sorted(1000 * x for x in latencies)
    pct = (lambda q: ms[min(len(ms) - 1, int(q * len(ms)))] if ms else None)  # noqa: E731
    return {
        "scenario": scenario, "num_actors": num_actors, "minutes": minutes, "warmup_minutes": warmup_minutes,
        "memory_slope_mb_per_min": {name: slope_mb_per_min(samples, name, warmup_minutes) for name in SERVICES},
        "memory_slope_replay_full_mb_per_min": {name: slope_mb_per_min(samples, name, warmup_minutes, full=True)
                                                for name in SERVICES},
        "broadcast_latency_ms": {"p50": pct(0.5), "p90": pct(0.9), "p99": pct(0.99), "max": ms[-1] if ms else None,
                                 "versions": len(ms)},
        "restarts": samples[-1]["restarts"] if samples else None,
        "final_replay": samples[-1]["replay"] if samples else None,
        "min_actors_alive": min((s["actors_alive"] for s in samples), default=None),
        "updates_per_s": _rate(samples, "updates"), "env_steps_per_s": _rate(samples, "env_steps"),
        "samples": samples,
    }


def _rate(samples, key) -> float | None:
    if len(samples) < 2:
        return None
    a, b = samples[0], samples[-1]
    return (b["learner"][key] - a["learner"][key]) / max(60 * (b["minute"] - a["minute"]), 1e-9)


def _slopes(values: dict) -> str:
    return ", ".join(f"{k} {v:+.2f}" if v is not None else f"{k} -" for k, v in values.items())


def print_summary(result: dict) -> None:
    lat = result["broadcast_latency_ms"]
    latency = (f"{lat['p50']:.0f}/{lat['p90']:.0f}/{lat['p99']:.0f} ms over {lat['versions']} versions"
               if lat["versions"] else "no version measured")
    rates = (f"{result['updates_per_s']:.1f} updates/s, {result['env_steps_per_s']:.0f} env steps/s"
             if result["updates_per_s"] is not None else "too short for rates")
    print(f"bicnet bench soak: {result['num_actors']} actors on {result['scenario']} for {result['minutes']:g} min; "
          f"memory slope (MB/min after {result['warmup_minutes']:g} min): "
          f"{_slopes(result['memory_slope_mb_per_min'])}; once the replay is full: "
          f"{_slopes(result['memory_slope_replay_full_mb_per_min'])}; broadcast latency p50/p90/p99 {latency}; "
          f"restarts {result['restarts']}; replay {result['final_replay']}; {rates}")
