"""``bicnet bench system``: the distributed service's throughput, measured on real processes.

For each actor count (default 1, 2 and 4) a fresh redis-server, replay server, learner and
``bicnet actors`` run with no rate limiter (every process as fast as it can, unlike ``bicnet up``,
which holds actors to the learner's pace). After a warm-up (the learner updating, every actor
beating) a window of ``--seconds`` measures:

- env steps/s end to end: transitions the replay server took in (one per combat step);
- learner updates/s, and the share of its time spent waiting for minibatches (the learner's own
  ``replay_wait_share`` metric, median over the window);
- weight-broadcast latency: for each weights version the learner publishes (``weights:info``
  holds its publication time), the time until every actor's heartbeat reports that version or a
  later one. Actors beat every ``HEARTBEAT`` s for the benchmark, so a latency is known to within
  that plus the poll interval.

Then the replay server's ingest alone against a raw ZeroMQ PUSH/PULL loopback baseline, both in
this run (``replay.bench``). Everything shares this machine's cores: compare ratios within one run.
"""

from __future__ import annotations

import contextlib
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from bicnet import config as cfgmod
from control.coordination import Coordinator
from control.keys import client_keys
from control.supervisor import Supervisor, redis_service

HEARTBEAT = 0.05  # seconds between actor heartbeats during the benchmark
POLL = 0.01  # seconds between polls of Redis for versions and heartbeats
WARMUP_TIMEOUT = 300.0


def bench_config(scenario: str, run_dir: Path) -> cfgmod.TrainConfig:
    return replace(cfgmod.TrainConfig(), scenario=scenario, run_dir=str(run_dir), total_steps=10**12,
                   eval_every=10**12, checkpoint_every=10**12)


@contextlib.contextmanager
def running(cfg: cfgmod.TrainConfig, num_actors: int, *, rate_limit: bool, heartbeat: float, heartbeat_ttl: float,
            max_restarts: int = 0, redis_password: str | None = None) -> Iterator[tuple]:
    """Redis, the replay server, ``num_actors`` actors and the learner of ``cfg`` (wired as ``bicnet up``
    wires them, in ``cfg.run_dir``), warmed up (the learner updating, every actor beating); yields
    ``(supervisor, coord, replay stats client, MLflow URI)`` and stops them all after."""
    from control.up import services
    from replay.client import RemoteReplay

    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    cfgmod.save(cfg, run_dir / "config.toml")
    supervisor = Supervisor(run_dir / "logs", max_restarts=max_restarts)
    mlflow_uri = f"sqlite:///{(run_dir / 'mlflow.db').resolve()}"
    try:
        service, redis_url = redis_service(run_dir / "redis", password=redis_password)
        supervisor.start(service)
        parts = services(cfg, num_actors=num_actors, redis_url=redis_url, mlflow_uri=mlflow_uri, rate_limit=rate_limit,
                         actor_flags=("--heartbeat-every", str(heartbeat), "--heartbeat-ttl", str(heartbeat_ttl)))
        for name in ("replay", "actors", "learner"):
            supervisor.start(parts[name], wait=name == "replay")
        for name in ("learner", "actors"):
            supervisor.wait_ready(name)
        coord = Coordinator(redis_url)
        stats_client = RemoteReplay(parts["replay"].argv[parts["replay"].argv.index("--sample") + 1], timeout=30,
                                    curve=client_keys(parts["replay"].env["BICNET_CURVE_DIR"]))
        try:
            _warm_up(coord, supervisor, num_actors)
            yield supervisor, coord, stats_client, mlflow_uri
        finally:
            stats_client.close()
            coord.close()
    finally:
        supervisor.stop_all()


def end_to_end(num_actors: int, *, scenario: str = "5m_vs_5m", seconds: float = 20.0, work_dir: Path,
               progress=None) -> dict:
    """One measurement with ``num_actors`` actor processes (see the module docstring)."""
    cfg = bench_config(scenario, work_dir / f"actors-{num_actors}")
    with running(cfg, num_actors, rate_limit=False, heartbeat=HEARTBEAT, heartbeat_ttl=3) as (supervisor, coord,
                                                                                             stats_client, uri):
        return _measure(coord, stats_client, supervisor, num_actors, seconds, uri, progress)


class BroadcastWatch:
    """Weights broadcast latency: for each version the learner publishes (``weights:info`` holds its
    publication time), the time until the last actor's heartbeat reports it or a later one; only
    versions published after the watch began count. ``poll`` once per look at Redis."""

    def __init__(self, coord: Coordinator, num_actors: int | None = None):
        self.coord, self.num_actors, self.since = coord, num_actors, time.time()
        self.published: dict[int, float] = {}  # version -> publication time (wall clock)
        self.reached: dict[int, float] = {}  # version -> when every actor first reported it (or a later one)

    def poll(self) -> None:
        info = self.coord.weights_info()
        if info and int(info["version"]) not in self.published:
            self.published[int(info["version"])] = float(info["time"])
        beats = self.coord.actors()
        if beats and (self.num_actors is None or len(beats) == self.num_actors):
            lowest = min(b.weights_version for b in beats.values())
            for version in self.published:
                if version <= lowest and version not in self.reached:
                    self.reached[version] = time.time()

    def latencies(self) -> list[float]:
        return [self.reached[v] - self.published[v] for v in self.reached if self.published[v] >= self.since]


def broadcast_latencies(coord: Coordinator, seconds: float, *, every: float = 0.05,
                        check: Callable[[], object] = lambda: None) -> list[float]:
    """The broadcast latencies (s) of the versions published within the next ``seconds`` (``BroadcastWatch``);
    ``check`` runs between looks (a supervisor's restarts)."""
    watch, end = BroadcastWatch(coord), time.monotonic() + seconds
    while time.monotonic() < end:
        check()
        watch.poll()
        time.sleep(every)
    return watch.latencies()


def _warm_up(coord: Coordinator, supervisor: Supervisor, num_actors: int) -> None:
    deadline = time.monotonic() + WARMUP_TIMEOUT
    while time.monotonic() < deadline:
        supervisor.check()
        status = coord.status()
        if int(float(status.get("updates", 0) or 0)) > 0 and len(coord.actors()) == num_actors:
            return
        time.sleep(0.2)
    raise TimeoutError(f"the learner did not update or not all {num_actors} actors beat within {WARMUP_TIMEOUT:.0f} s")


def _measure(coord, stats_client, supervisor, num_actors, seconds, mlflow_uri, progress) -> dict:
    inserted0, updates0 = stats_client.stats()["inserted"], float(coord.status()["updates"])
    t0 = time.monotonic()
    watch = BroadcastWatch(coord, num_actors)
    task = progress.add_task(f"{num_actors} actor(s)", total=seconds) if progress else None
    while (elapsed := time.monotonic() - t0) < seconds:
        supervisor.check()
        watch.poll()
        if progress:
            progress.update(task, completed=elapsed)
        time.sleep(POLL)
    dt = time.monotonic() - t0
    inserted, updates = stats_client.stats()["inserted"], float(coord.status()["updates"])
    latencies = watch.latencies()
    return {
        "actors": num_actors,
        "env_steps_per_s": (inserted - inserted0) / dt,
        "updates_per_s": (updates - updates0) / dt,
        "learner_wait_share": _median_metric(mlflow_uri, "replay_wait_share", since=watch.since),
        "broadcast_latency_ms_median": 1000 * statistics.median(latencies) if latencies else None,
        "broadcast_latency_ms_max": 1000 * max(latencies) if latencies else None,
        "versions_measured": len(latencies),
        "seconds": dt,
    }


def _median_metric(uri: str, key: str, *, since: float) -> float | None:
    from mlflow.tracking import MlflowClient

    from learner.tracking import mlflow_name

    client = MlflowClient(uri)
    runs = [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]
    values = [m.value for r in runs for m in client.get_metric_history(r.info.run_id, mlflow_name(key))
              if m.timestamp / 1000 >= since]
    return statistics.median(values) if values else None


def bench_system(actor_counts=(1, 2, 4), *, scenario: str = "5m_vs_5m", seconds: float = 20.0,
                 ingest_seconds: float = 3.0, show_progress: bool = True) -> dict:
    from replay.bench import ingest_benchmark

    results: dict = {"scenario": scenario, "end_to_end": []}
    with tempfile.TemporaryDirectory(prefix="bicnet-bench-") as tmp, \
            Progress(disable=not show_progress, transient=True) as progress:
        for n in actor_counts:
            results["end_to_end"].append(end_to_end(n, scenario=scenario, seconds=seconds, work_dir=Path(tmp),
                                                    progress=progress))
    results["replay_ingest"] = ingest_benchmark(seconds=ingest_seconds)
    results["replay_ingest_curve"] = ingest_benchmark(seconds=ingest_seconds, curve=True)  # what encryption costs
    return results


def print_table(results: dict, console: Console | None = None) -> None:
    console = console or Console()
    table = Table(title=f"bicnet bench system ({results['scenario']}, no rate limit)")
    for column in ("actors", "env steps/s", "learner updates/s", "learner waiting", "broadcast ms (median / max)"):
        table.add_column(column, justify="right")
    for r in results["end_to_end"]:
        wait = "-" if r["learner_wait_share"] is None else f"{100 * r['learner_wait_share']:.0f} %"
        lat = ("-" if r["broadcast_latency_ms_median"] is None else
               f"{r['broadcast_latency_ms_median']:.0f} / {r['broadcast_latency_ms_max']:.0f} "
               f"({r['versions_measured']} versions)")
        table.add_row(str(r["actors"]), f"{r['env_steps_per_s']:,.0f}", f"{r['updates_per_s']:,.1f}", wait, lat)
    console.print(table)
    r = results["replay_ingest"]
    ingest = Table(title=f"replay ingest ({r['message_kb']:g} KB messages, {r['transitions_per_message']} transitions "
                   f"each, {r['senders']} sender)")
    ingest.add_column("path")
    for column in ("MB/s", "transitions/s", "share of raw ZeroMQ (64 KB)"):
        ingest.add_column(column, justify="right")
    ingest.add_row("raw ZeroMQ PUSH/PULL", f"{r['zmq_push_pull_mb_s']:,.0f}", "-", "1.00")
    ingest.add_row("replay server, one message per batch", f"{r['replay_ingest_mb_s']:,.0f}",
                   f"{r['replay_ingest_transitions_s']:,.0f}", f"{r['replay_share_of_zmq']:.2f}")
    if "chunked_ingest_mb_s" in r:
        chunk = f"{r['chunk_kb']:g} KB"
        ingest.add_row(f"replay server, {chunk} chunks (as actors send)", f"{r['chunked_ingest_mb_s']:,.0f}",
                       f"{r['chunked_ingest_transitions_s']:,.0f}", f"{r['chunked_share_of_zmq']:.2f}")
        ingest.add_row(f"raw ZeroMQ PUSH/PULL, {chunk} messages", f"{r['zmq_push_pull_chunk_mb_s']:,.0f}",
                       "-", f"{r['zmq_push_pull_chunk_mb_s'] / r['zmq_push_pull_mb_s']:.2f}")
        ingest.add_row("replay server capacity (bytes per CPU second of its loop), chunks",
                       f"{r['chunked_server_capacity_mb_s']:,.0f}", "-",
                       f"{r['chunked_server_capacity_mb_s'] / r['zmq_push_pull_mb_s']:.2f}")
    ingest.add_row("replay sampling (batch 32)", "-", f"{r['sample_transitions_s']:,.0f}", "-")
    c = results.get("replay_ingest_curve")
    if c is not None:  # the same, every replay connection under CURVE (encrypted, authenticated)
        ingest.add_row("replay server, one message per batch, CURVE", f"{c['replay_ingest_mb_s']:,.0f}",
                       f"{c['replay_ingest_transitions_s']:,.0f}",
                       f"{c['replay_ingest_mb_s'] / r['zmq_push_pull_mb_s']:.2f}")
        if "chunked_ingest_mb_s" in c:
            ingest.add_row(f"replay server, {c['chunk_kb']:g} KB chunks, CURVE", f"{c['chunked_ingest_mb_s']:,.0f}",
                           f"{c['chunked_ingest_transitions_s']:,.0f}",
                           f"{c['chunked_ingest_mb_s'] / r['zmq_push_pull_mb_s']:.2f}")
        ingest.add_row("replay sampling (batch 32), CURVE", "-", f"{c['sample_transitions_s']:,.0f}", "-")
    console.print(ingest)
