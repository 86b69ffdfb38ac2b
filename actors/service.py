"""``bicnet actors --num-actors N``: N actor processes, supervised, restarted when they crash.

The parent process starts actor ``i`` (0 <= i < N) as a child process (multiprocessing, spawn) and
checks on them twice a second: a child that died of a signal or an error is started again with the
same actor id (after a short delay that doubles while it keeps crashing); one that exited 0 (the
learner finished the run) is not. SIGTERM or SIGINT stops every child (SIGTERM, then SIGKILL after a
grace period) and then the parent.

Each child reads the run's scenario, model and config from the Redis run metadata (waiting for a
learner to write it), waits for the first weights, then steps its combats until it is stopped, the
learner reports the run finished, or its parent disappears.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import os
import threading
import time
from dataclasses import dataclass

from control import coordination as co
from control import process
from control import settings as st
from control.settings import setting

log = logging.getLogger("bicnet.actors")

DEFAULT_INGEST = "tcp://127.0.0.1:5555"
# seconds an add may wait for the replay server before the actor reports (heartbeat, weights) and retries:
# below the heartbeat's time to live (5 s), so that an actor the rate limiter holds stays in the registry
ADD_TIMEOUT = 2.0
DEFAULT_CHUNK_KB = 256  # transitions gathered per message: a few env steps' worth (docs/replay.md, "Throughput")


# ---------------------------------------------------------------------- one child
def actor_main(actor_id: int, num_actors: int, options: dict) -> None:
    """The body of one actor child process (a spawn target: plain arguments only)."""
    process.setup_logging(f"actor {actor_id}")
    stop = process.stop_on_signals()  # first: a SIGTERM during the slow imports below still stops cleanly
    import torch

    torch.set_num_threads(1)  # many actors share the cores; tiny networks gain nothing from threads
    parent = os.getppid()
    coord = co.Coordinator(options["redis_url"], namespace=options["namespace"])
    meta = coord.wait_run_metadata(stop)
    if meta is None:
        return
    from actors.actor import ActorWorker
    from bicnet import config as cfgmod
    from control.keys import client_keys
    from replay.client import ReplayAdder

    cfg = cfgmod.from_dict(meta.config)
    curve = client_keys(options["curve_dir"]) if options.get("curve_dir") else None
    adder = ReplayAdder(options["ingest"], actor_id, timeout=ADD_TIMEOUT, chunk_bytes=int(options["chunk_kb"] * 1024),
                        max_delay=options["chunk_delay"], curve=curve)
    actor = ActorWorker(cfg, actor_id, adder, coord, num_actors=num_actors, noise_spread=options["noise_spread"],
                  heartbeat_every=options["heartbeat_every"], heartbeat_ttl=options["heartbeat_ttl"], stop=stop)
    log.info("run %s: %s on %s, %d combats, sigma x %.3f, seed %d; waiting for weights", meta.run_id, cfg.model,
             cfg.scenario, cfg.num_envs, actor.noise_factor, actor.seed)
    try:
        if actor.wait_for_weights(stop):
            log.info("acting with weights version %d", actor.weights_version)
        while not (stop.is_set() or actor.stopped or os.getppid() != parent):
            actor.step()
        log.info("stopping after %d env steps, %d episodes (weights version %d)", actor.env_steps, actor.episodes,
                 actor.weights_version)
    finally:
        actor.close()
        coord.close()
    process.skip_exit_gc()


# ---------------------------------------------------------------------- the pool
class ActorPool:
    """N actor child processes by id; ``check()`` restarts those that crashed."""

    def __init__(self, num_actors: int, options: dict, *, max_delay: float = 30.0):
        if num_actors < 1:
            raise ValueError(f"--num-actors must be at least 1, got {num_actors}")
        self.num_actors, self.options, self.max_delay = num_actors, options, max_delay
        self.ctx = mp.get_context("spawn")
        self.procs: dict[int, mp.Process] = {}
        self.restarts = {i: 0 for i in range(num_actors)}
        self.delay = {i: 0.0 for i in range(num_actors)}
        self.not_before: dict[int, float | None] = {i: None for i in range(num_actors)}  # a restart is due then
        self.started_at = {i: 0.0 for i in range(num_actors)}
        self.done: set[int] = set()  # exited 0: the run is over for them

    def start(self, actor_id: int) -> None:
        proc = self.ctx.Process(target=actor_main, args=(actor_id, self.num_actors, self.options),
                                name=f"actor-{actor_id}", daemon=False)
        proc.start()
        self.procs[actor_id] = proc
        self.started_at[actor_id] = time.monotonic()

    def start_all(self) -> None:
        for i in range(self.num_actors):
            self.start(i)

    def check(self) -> list[int]:
        """Restart the actors that died (not those that exited 0); returns their ids."""
        restarted, now = [], time.monotonic()
        for i, proc in self.procs.items():
            if i in self.done or proc.is_alive():
                continue
            if proc.exitcode == 0:
                self.done.add(i)
                continue
            if self.not_before[i] is None:  # just noticed: schedule the restart
                # the delay doubles while it keeps crashing; one that ran a while starts short again
                previous = 0.0 if now - self.started_at[i] > 60 else self.delay[i]
                self.delay[i] = min(self.max_delay, previous * 2 if previous else 0.5)
                self.not_before[i] = now + self.delay[i]
                log.warning("actor %d (pid %d) died with exit code %s; restarting it in %.1f s", i, proc.pid,
                            proc.exitcode, self.delay[i])
            if now >= self.not_before[i]:
                self.not_before[i] = None
                self.restarts[i] += 1
                self.start(i)
                restarted.append(i)
        return restarted

    @property
    def finished(self) -> bool:
        return len(self.done) == self.num_actors

    def stop(self, grace: float = 10.0) -> None:
        for proc in self.procs.values():
            if proc.is_alive():
                proc.terminate()
        deadline = time.monotonic() + grace
        for i, proc in self.procs.items():
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                log.warning("actor %d did not stop within %.0f s of SIGTERM; killing it", i, grace)
                proc.kill()
                proc.join(5)


# ---------------------------------------------------------------------- the command
@dataclass
class ActorSettings:
    """The actor processes' settings (``control.settings``: each a flag and a variable)."""

    num_actors: int = setting(1, "actor processes to run", env="NUM_ACTORS", low=1)
    replay_ingest: str = setting(DEFAULT_INGEST, "the replay server's ingest endpoint", env="BICNET_REPLAY_INGEST")
    curve_dir: str | None = setting(None, "CURVE key directory (`bicnet keys init`): the replay server's public "
                                    "key and this client's key pair", env="BICNET_CURVE_DIR")
    noise_spread: float = setting(1.0, "actor i of N scales the OU sigma by spread^(i/(N-1)) (1: all alike)",
                                  env="BICNET_NOISE_SPREAD", low=0, open_low=True, high=1)
    chunk_kb: float = setting(DEFAULT_CHUNK_KB, "transitions are sent in messages of about this many KB, several "
                              "env steps each; 0 sends every step alone", env="BICNET_ACTOR_CHUNK_KB")
    chunk_delay: float = setting(0.2, "seconds a transition may wait for its message to fill",
                                 env="BICNET_ACTOR_CHUNK_DELAY")
    heartbeat_every: float = setting(1.0, "seconds between heartbeats", env="BICNET_HEARTBEAT_EVERY", low=0)
    heartbeat_ttl: float = setting(5.0, "seconds a heartbeat stays in the registry", env="BICNET_HEARTBEAT_TTL",
                                   low=0, open_low=True)

    def check(self) -> None:
        if not self.chunk_kb >= 0 or not self.chunk_delay >= 0:
            raise ValueError(f"--chunk-kb and --chunk-delay must be non-negative, got {self.chunk_kb} and "
                             f"{self.chunk_delay}")
        if self.heartbeat_ttl <= self.heartbeat_every:
            raise ValueError(f"--heartbeat-ttl ({self.heartbeat_ttl}) must be longer than --heartbeat-every "
                             f"({self.heartbeat_every})")


def add_arguments(p: argparse.ArgumentParser) -> None:
    st.add_flags(p, ActorSettings)
    co.add_redis_flag(p)


def run(args) -> int:
    settings = st.from_args(ActorSettings, args)
    process.setup_logging("actors")
    options = {"redis_url": co.redis_url(args), "namespace": args.namespace, "ingest": settings.replay_ingest,
               "noise_spread": settings.noise_spread, "heartbeat_every": settings.heartbeat_every,
               "heartbeat_ttl": settings.heartbeat_ttl, "chunk_kb": settings.chunk_kb,
               "chunk_delay": settings.chunk_delay, "curve_dir": settings.curve_dir}
    pool = ActorPool(settings.num_actors, options)
    stop = process.stop_on_signals()
    pool.start_all()
    process.ready(f"actors ready: {settings.num_actors} actor process(es), pids "
                  f"{' '.join(str(p.pid) for p in pool.procs.values())}, redis {co.redact(args.redis_url)}, "
                  f"replay {settings.replay_ingest}")
    return supervise(pool, stop)


def supervise(pool: ActorPool, stop: threading.Event, every: float = 0.5) -> int:
    try:
        while not stop.is_set() and not pool.finished:
            pool.check()
            stop.wait(every)
    finally:
        pool.stop()
    log.info("all actors stopped (restarts: %s)", ", ".join(f"{i}: {n}" for i, n in pool.restarts.items()))
    process.skip_exit_gc()
    return 0
