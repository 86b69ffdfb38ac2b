"""The live view of ``bicnet up``: the learner's status in Redis, refreshed every second.

``watch`` also keeps the services alive (``Supervisor.check`` restarts a crashed one) and returns
the learner's last status once the learner has finished (exited with 0).
"""

from __future__ import annotations

import time

from rich.console import Console, Group
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table

from control.coordination import REDIS_ERRORS, Coordinator
from control.supervisor import Supervisor

PRINT_EVERY = 10.0  # seconds between status lines without a live view


def status_number(status: dict, key: str, fmt: str = ",.0f") -> str:
    """A number of the learner's status (Redis hands back strings), formatted; "-" if it has none."""
    try:
        return format(float(status[key]), fmt)
    except (KeyError, ValueError):
        return "-"


def status_line(status: dict, actors_alive: int, num_actors: int, total_steps: int) -> str:
    """One line of the numbers a user watches."""
    n = status_number
    return (f"{status.get('state', 'starting')}: env steps {n(status, 'env_steps')}/{total_steps:,}  "
            f"{n(status, 'env_steps_s')} steps/s  {n(status, 'updates_s', ',.1f')} updates/s  "
            f"win rate train {n(status, 'train_win_rate', '.2f')} eval {n(status, 'eval_win_rate', '.2f')}"
            f"  replay {n(status, 'replay_size')}  weights v{status.get('weights_version', '-')}"
            f"  actors alive {actors_alive}/{num_actors}")


def render(status: dict, actors_alive: int, num_actors: int, cfg, dashboard: str | None, services: dict) -> Group:
    table = Table(title=f"bicnet up: {cfg.model} on {cfg.scenario}", show_header=False, min_width=60)
    table.add_column(style="bold")
    table.add_column()
    steps = float(status.get("env_steps", 0) or 0)
    rows = [
        ("state", status.get("state", "starting")),
        ("env steps", f"{status_number(status, 'env_steps')} / {cfg.total_steps:,}"),
        ("env steps/s", status_number(status, "env_steps_s")),
        ("updates", f"{status_number(status, 'updates')}  ({status_number(status, 'updates_s', ',.1f')}/s)"),
        ("win rate (training episodes)", status_number(status, "train_win_rate", ".2f")),
        ("win rate (evaluation, greedy)", status_number(status, "eval_win_rate", ".2f")),
        ("replay size", status_number(status, "replay_size")),
        ("refused (bad values, skipped updates)", f"{status_number(status, 'replay_refused_values')} batches, "
                                                  f"{status_number(status, 'skipped_updates')} updates"),
        ("weights version", status.get("weights_version", "-")),
        ("actors alive", f"{actors_alive} / {num_actors}"),
        ("services", "  ".join(f"{n} {'up' if ok else 'DOWN'}" for n, ok in services.items())),
        ("dashboard", dashboard or "-"),
    ]
    for name, value in rows:
        table.add_row(name, str(value))
    return Group(table, ProgressBar(total=max(cfg.total_steps, 1), completed=min(steps, cfg.total_steps), width=60))


def watch(supervisor: Supervisor, redis_url: str, cfg, *, num_actors: int, live: bool = True,
          dashboard: str | None = None, poll: float = 1.0) -> dict:
    """Show the run until the learner finishes; returns its last status. A learner that exits
    cleanly before the run's end (someone sent it SIGTERM) is restarted: it resumes from its
    checkpoint, and the run goes on."""
    coord = Coordinator(redis_url, timeout=2.0)
    status: dict = {}
    actors_alive = 0
    last_print = 0.0
    console = Console()
    try:
        with Live(console=console, refresh_per_second=2, transient=False) if live else _NoLive() as view:
            while True:
                supervisor.check()
                try:
                    status, actors_alive = coord.status() or status, len(coord.actors())
                except REDIS_ERRORS:
                    status = {**status, "state": "redis unreachable"}
                if supervisor.finished("learner"):
                    try:  # what it wrote last, as it exited (the read above may predate it)
                        status = coord.status() or status
                    except REDIS_ERRORS:
                        pass
                    if status.get("state") == "finished":
                        break
                    supervisor.restart("learner", f"stopped at {status.get('env_steps', '?')} of "
                                                  f"{cfg.total_steps} env steps")
                services = {n: supervisor.alive(n) or supervisor.finished(n) for n in supervisor.running}
                if live:
                    view.update(render(status, actors_alive, num_actors, cfg, dashboard, services))
                elif time.monotonic() - last_print >= PRINT_EVERY:
                    print(status_line(status, actors_alive, num_actors, cfg.total_steps), flush=True)
                    last_print = time.monotonic()
                time.sleep(poll)
        return status
    finally:
        coord.close()


class _NoLive:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
