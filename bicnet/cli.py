"""The ``bicnet`` command line: one subcommand per job, each defined in the module that does it.

A subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``; ``main`` only wires
them together, so each job's flags live next to its code.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

# subcommand -> (module, one-line help)
SUBCOMMANDS = {
    "up": ("control.up", "the whole service on one machine (Redis, MLflow, replay, actors, learner), with a live view"),
    "ui": ("control.dashboard", "a run's MLflow dashboard (win-rate curves, GIFs), during the run or after it"),
    "eval": ("experiments.evaluate",
             "win rate of a script or a checkpoint against the built-in AI; Table 1's rule grid"),
    "record": ("experiments.record", "record one episode of a scenario as an animated GIF"),
    "bench": ("experiments.bench",
              "benchmarks: sim (the simulator), learner (update, inference), system (the service)"),
    "train": ("experiments.train", "train BiCNet or a baseline (--serial: in this one process)"),
    "guess": ("experiments.guess", "the paper's guessing game (Table 2): train and test a model"),
    "reproduce": ("experiments.reproduce_cli",
                  "an experiment grid (experiments/grids/*.toml), J runs at a time, resumable; --report: its tables "
                  "(no grid: docs/paper.md)"),
    "replay": ("replay.cli", "the replay server: actors' transitions in, learners' minibatches out (ZeroMQ)"),
    "learner": ("learner.service", "the learner service: trains from the replay server, publishes weights, MLflow"),
    "actors": ("actors.service", "N actor processes: combats with the current policy -> the replay server"),
    "keys": ("control.keys", "CURVE keys: the replay server's key pair and the client keys it admits"),
    "evaluator": ("learner.evaluator", "evaluates each new weights version: 100 greedy games vs the built-in AI"),
}


def build_parser(commands: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand, or with ``commands`` of those only: a subcommand's module (and
    with it torch, MLflow, ...) is imported only to build its own flags, so that ``bicnet --help``
    and a service that needs neither start fast. The others are listed with their help."""
    parser = argparse.ArgumentParser(prog="bicnet", description="BiCNet multi-agent training on Brood War combat.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if commands is None or name in commands:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    return parser


def _command(argv: list[str]) -> list[str]:
    """The subcommand ``argv`` names (its first word that is one), as a list for ``build_parser``."""
    return [word for word in argv[:1] if word in SUBCOMMANDS]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command(argv)).parse_args(argv)
    # Ctrl-C (SIGINT) is a clean stop in every command, also where the shell that started it ignores
    # SIGINT (a `&` job in a script): Python keeps an inherited SIG_IGN and would never raise
    # KeyboardInterrupt, so `bicnet up` would run on, deaf to the stop it was sent.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:  # a second Ctrl-C, or one a command does not handle itself
        print(f"bicnet {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, KeyError) as err:  # bad user input: a clear message, no traceback
        message = err.args[0] if err.args else str(err)
        print(f"bicnet {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
