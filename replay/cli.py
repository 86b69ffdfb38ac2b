"""``bicnet replay``: run the replay server until SIGTERM or SIGINT (then a last snapshot, exit 0).

Every setting (``ReplaySettings``) is a flag and an environment variable (the flag wins). It
prints one line starting "replay server ready" once it listens.
"""

from __future__ import annotations

import argparse
import threading
from dataclasses import dataclass

from control import settings as st
from control.process import ready, setup_logging, stop_on_signals
from control.settings import setting
from proto.transitions import ReplaySpec

DEFAULT_INGEST_BIND = "tcp://*:5555"
DEFAULT_SAMPLE_BIND = "tcp://*:5556"


@dataclass
class ReplaySettings:
    """The replay server's settings (``control.settings``: each a flag and a variable)."""

    scenario: str = setting("5m_vs_5m", "the combat whose transition shapes are accepted", env="BICNET_SCENARIO")
    ingest: str = setting(DEFAULT_INGEST_BIND, "where actors send transitions", env="BICNET_REPLAY_INGEST_BIND")
    sample: str = setting(DEFAULT_SAMPLE_BIND, "where learners sample", env="BICNET_REPLAY_SAMPLE_BIND")
    curve_dir: str | None = setting(None, "CURVE key directory (`bicnet keys init`): encrypted connections, only "
                                    "the admitted clients (none: open to anyone who reaches the ports)",
                                    env="BICNET_CURVE_DIR")
    capacity: int = setting(100_000, "transitions kept, oldest evicted first", env="BICNET_REPLAY_CAPACITY", low=1)
    prioritized: bool = setting(False, "proportional prioritised sampling (PER)", env="BICNET_REPLAY_PRIORITIZED")
    alpha: float = setting(0.6, "PER priority exponent", env="BICNET_REPLAY_ALPHA", low=0)
    beta: float = setting(0.4, "PER importance-weight exponent", env="BICNET_REPLAY_BETA", low=0)
    samples_per_insert: float | None = setting(None, "rate limiter: sampled transitions per inserted one (none: no "
                                               "limit)", env="BICNET_REPLAY_SAMPLES_PER_INSERT", low=0,
                                               open_low=True)
    spi_tolerance: float | None = setting(None, "rate limiter band, in sampled transitions (none: 1000 x "
                                          "samples-per-insert)", env="BICNET_REPLAY_SPI_TOLERANCE", low=0)
    min_size_to_sample: int = setting(1, "sample requests wait until the replay holds this many transitions",
                                      env="BICNET_REPLAY_MIN_SIZE_TO_SAMPLE", low=1)
    snapshot: str | None = setting(None, "snapshot file (.npz), restored at start if it exists",
                                   env="BICNET_REPLAY_SNAPSHOT")
    snapshot_every: float | None = setting(None, "seconds between snapshots (none: only at shutdown)",
                                           env="BICNET_REPLAY_SNAPSHOT_EVERY", low=0, open_low=True)
    credit: int = setting(32, "batches an actor may have unacknowledged", env="BICNET_REPLAY_CREDIT", low=1)
    max_message_mb: float = setting(64.0, "larger messages are refused (MB)", env="BICNET_REPLAY_MAX_MESSAGE_MB",
                                    low=0, open_low=True)
    seed: int = setting(0, "seed of the sampling", env="BICNET_REPLAY_SEED", low=0)

    def check(self) -> None:
        if self.snapshot_every is not None and self.snapshot is None:
            raise ValueError("--snapshot-every needs --snapshot (or BICNET_REPLAY_SNAPSHOT): where to write it")


def spec_for_scenario(scenario: str) -> ReplaySpec:
    """The transitions of ``scenario`` (a name or a TOML path), as the actors' env produces them."""
    from bicnet.replay_buffer import replay_spec
    from combat.env import CombatEnv

    return replay_spec(CombatEnv(scenario, 1))


def add_arguments(p: argparse.ArgumentParser) -> None:
    st.add_flags(p, ReplaySettings)


def run(args: argparse.Namespace) -> int:
    from control.keys import server_keys
    from replay.server import ReplayServer

    settings = st.from_args(ReplaySettings, args)
    setup_logging("replay")
    spec = spec_for_scenario(settings.scenario)
    stop = stop_on_signals()
    s = settings
    server = ReplayServer(
        spec, s.capacity, s.ingest, s.sample, prioritized=s.prioritized, alpha=s.alpha, beta=s.beta,
        samples_per_insert=s.samples_per_insert, spi_tolerance=s.spi_tolerance, min_size_to_sample=s.min_size_to_sample,
        snapshot_path=s.snapshot, snapshot_every=s.snapshot_every, credit=s.credit,
        max_message_bytes=int(s.max_message_mb * 2**20), seed=s.seed,
        curve=server_keys(s.curve_dir) if s.curve_dir else None)
    restored = f", restored {len(server.table)} transitions from {server.restored_from}" if server.restored_from else ""
    ready(f"replay server ready: ingest {server.ingest_endpoint}, sample {server.sample_endpoint}, "
          f"{settings.scenario} ({spec.n_agents} agents, obs {spec.obs_dim}, action {spec.action_dim}), capacity "
          f"{settings.capacity}, {'prioritized' if settings.prioritized else 'uniform'}{restored}")
    threading.Thread(target=lambda: (stop.wait(), server.stop(timeout=0)), daemon=True).start()
    server.serve_forever()  # returns after stop(): the last snapshot is written by then
    print(f"replay server stopped: {len(server.table)} transitions"
          + (f", snapshot {server.snapshot_path}" if server.snapshot_path else ""), flush=True)
    return 0
