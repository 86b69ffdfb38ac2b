"""``bicnet replay``: run the replay server until SIGTERM or SIGINT (then a last snapshot, exit 0).

Every flag has an environment variable (the flag wins): BICNET_SCENARIO, BICNET_REPLAY_INGEST_BIND,
BICNET_REPLAY_SAMPLE_BIND, BICNET_REPLAY_CAPACITY, BICNET_REPLAY_SNAPSHOT,
BICNET_REPLAY_SNAPSHOT_EVERY. It prints one line starting "replay server ready" once it listens.
"""

from __future__ import annotations

import argparse
import threading

from control.process import env_default, ready, setup_logging, stop_on_signals
from proto.transitions import ReplaySpec

DEFAULT_INGEST_BIND = "tcp://*:5555"
DEFAULT_SAMPLE_BIND = "tcp://*:5556"


def spec_for_scenario(scenario: str) -> ReplaySpec:
    """The transition shapes of ``scenario`` (a name or a TOML path), as the actors' env produces them."""
    from combat.env import CombatEnv

    env = CombatEnv(scenario, 1)
    return ReplaySpec(env.n_agents, env.obs_dim, env.action_space.size)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=env_default("BICNET_SCENARIO", "5m_vs_5m"),
                   help="the combat whose transition shapes are accepted (env BICNET_SCENARIO; default: %(default)s)")
    p.add_argument("--ingest", default=env_default("BICNET_REPLAY_INGEST_BIND", DEFAULT_INGEST_BIND),
                   help="where actors send transitions (env BICNET_REPLAY_INGEST_BIND; default: %(default)s)")
    p.add_argument("--sample", default=env_default("BICNET_REPLAY_SAMPLE_BIND", DEFAULT_SAMPLE_BIND),
                   help="where learners sample (env BICNET_REPLAY_SAMPLE_BIND; default: %(default)s)")
    p.add_argument("--capacity", type=int, default=int(env_default("BICNET_REPLAY_CAPACITY", 100_000)),
                   help="transitions kept, oldest evicted first (env BICNET_REPLAY_CAPACITY; default: %(default)s)")
    p.add_argument("--prioritized", action="store_true", help="proportional prioritised sampling (PER)")
    p.add_argument("--alpha", type=float, default=0.6, help="PER priority exponent (default: %(default)s)")
    p.add_argument("--beta", type=float, default=0.4, help="PER importance-weight exponent (default: %(default)s)")
    p.add_argument("--samples-per-insert", type=float, default=None,
                   help="rate limiter: sampled transitions per inserted one (default: no limit)")
    p.add_argument("--spi-tolerance", type=float, default=None,
                   help="rate limiter band, in sampled transitions (default: 1000 x samples-per-insert)")
    p.add_argument("--min-size-to-sample", type=int, default=1,
                   help="sample requests wait until the replay holds this many transitions (default: %(default)s)")
    p.add_argument("--snapshot", default=env_default("BICNET_REPLAY_SNAPSHOT", None),
                   help="snapshot file (.npz), restored at start if it exists (env BICNET_REPLAY_SNAPSHOT)")
    p.add_argument("--snapshot-every", type=float, default=_float_or_none(env_default("BICNET_REPLAY_SNAPSHOT_EVERY",
                                                                                      None)),
                   help="seconds between snapshots (env BICNET_REPLAY_SNAPSHOT_EVERY; default: only at shutdown)")
    p.add_argument("--credit", type=int, default=32, help="batches an actor may have unacknowledged (default: 32)")
    p.add_argument("--max-message-mb", type=float, default=64.0,
                   help="larger messages are refused (default: %(default)s MB)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling (default: %(default)s)")


def _float_or_none(text):
    return None if text in (None, "") else float(text)


def run(args: argparse.Namespace) -> int:
    from replay.server import ReplayServer

    setup_logging("replay")
    spec = spec_for_scenario(args.scenario)
    if args.snapshot_every is not None and args.snapshot is None:
        raise ValueError("--snapshot-every needs --snapshot (or BICNET_REPLAY_SNAPSHOT): where to write it")
    stop = stop_on_signals()
    server = ReplayServer(
        spec, args.capacity, args.ingest, args.sample, prioritized=args.prioritized, alpha=args.alpha, beta=args.beta,
        samples_per_insert=args.samples_per_insert, spi_tolerance=args.spi_tolerance,
        min_size_to_sample=args.min_size_to_sample, snapshot_path=args.snapshot, snapshot_every=args.snapshot_every,
        credit=args.credit, max_message_bytes=int(args.max_message_mb * 2**20), seed=args.seed)
    restored = f", restored {len(server.table)} transitions from {server.restored_from}" if server.restored_from else ""
    ready(f"replay server ready: ingest {server.ingest_endpoint}, sample {server.sample_endpoint}, "
          f"{args.scenario} ({spec.n_agents} agents, obs {spec.obs_dim}, action {spec.action_dim}), capacity "
          f"{args.capacity}, {'prioritized' if args.prioritized else 'uniform'}{restored}")
    threading.Thread(target=lambda: (stop.wait(), server.stop(timeout=0)), daemon=True).start()
    server.serve_forever()  # returns after stop(): the last snapshot is written by then
    print(f"replay server stopped: {len(server.table)} transitions"
          + (f", snapshot {server.snapshot_path}" if server.snapshot_path else ""), flush=True)
    return 0
