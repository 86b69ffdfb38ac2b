"""What every service process shares, whatever it talks to: flag defaults from the environment,
a clean stop on SIGTERM/SIGINT, one log line per record, the ready line a supervisor waits for, a
fast exit, and the back-off that rides out an outage of Redis, the replay server or MLflow."""

from __future__ import annotations

import gc
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger("bicnet.process")


class Backoff:
    """Exponential back-off between retries of something that fails (Redis, the replay server).

    ``ready()`` says whether to try now; ``failed(err)`` logs the first failure of an outage (one
    line, not one per retry) and doubles the wait up to ``max_delay``; ``succeeded()`` logs the
    recovery once and resets the wait.
    """

    def __init__(self, what: str, *, initial: float = 0.2, max_delay: float = 5.0,
                 clock: Callable[[], float] = time.monotonic, logger: logging.Logger = log,
                 problem: str = "unreachable", recovered: str = "reachable again"):
        self.what, self.initial, self.max_delay, self.clock, self.log = what, initial, max_delay, clock, logger
        self.problem, self.recovered = problem, recovered  # the words of the two log lines
        self.delay = 0.0
        self.next_try = 0.0
        self.failures = 0  # in the current outage
        self.outages = 0  # over this object's life

    @property
    def down(self) -> bool:
        return self.failures > 0

    def ready(self) -> bool:
        return self.clock() >= self.next_try

    def failed(self, err: BaseException) -> None:
        if self.failures == 0:
            self.outages += 1
            self.log.warning("%s %s (%s: %s); retrying with back-off", self.what, self.problem, type(err).__name__,
                             err)
        self.failures += 1
        self.delay = min(self.max_delay, self.delay * 2 if self.delay else self.initial)
        self.next_try = self.clock() + self.delay

    def succeeded(self) -> None:
        if self.failures:
            self.log.warning("%s %s after %d failed tries", self.what, self.recovered, self.failures)
        self.failures, self.delay, self.next_try = 0, 0.0, 0.0


# ---------------------------------------------------------------------- what every service shares
def env_default(name: str, fallback: Any) -> Any:
    """The default of a flag: environment variable ``name`` if set, else ``fallback`` (a flag wins over both).

    Give the flag a ``type``: argparse converts a string default with it when that command is parsed,
    so a malformed variable is reported like a malformed flag, naming the flag.
    """
    return os.environ.get(name, fallback)


def stop_on_signals() -> threading.Event:
    """An event set by SIGTERM or SIGINT, so that a service's loop ends cleanly (final checkpoint, ...)."""
    stop = threading.Event()

    def handler(signum, _frame):
        if not stop.is_set():  # a process group's signal and its parent's may both arrive: say it once
            log.info("received %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def setup_logging(name: str) -> None:
    """One line per record on stderr, prefixed with the service's name (child logs are read by people)."""
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {name} %(levelname)s %(message)s",
                        datefmt="%H:%M:%S", force=True)


def skip_exit_gc() -> None:
    """Call as a service returns: the interpreter's last garbage collection over torch, MLflow and
    numba's object graphs takes seconds on a busy machine, and a supervisor waits for the exit."""
    gc.freeze()  # everything alive now is left to the OS, which frees the whole process at once


def ready(line: str) -> None:
    """The one line a supervisor waits for: printed, flushed, at once."""
    print(line, flush=True)

