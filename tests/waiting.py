"""Waiting for real processes in tests: every wait has a deadline, and a failed one says what the
services logged last."""

from __future__ import annotations

import time

from control import coordination as co


def service_logs(supervisor, lines: int = 15) -> str:
    """The last ``lines`` of every service ``supervisor`` runs, for a failure message."""
    return "\n".join(f"--- {name}\n{supervisor.log_tail(name, lines)}" for name in list(supervisor.running))


def until(predicate, what: str, timeout: float, *, check=lambda: None, logs=lambda: ""):
    """Poll ``predicate`` (a Redis outage counts as not yet) until it returns something true, which is
    returned, or ``timeout`` s pass: then AssertionError naming ``what``, with ``logs()``. ``check``
    runs before each poll (a supervisor's restarts, which also raise when a service died)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        check()
        try:
            value = predicate()
        except co.REDIS_ERRORS:
            value = None
        if value:
            return value
        time.sleep(0.25)
    raise AssertionError(f"not within {timeout:.0f} s: {what}\n{logs()}")
