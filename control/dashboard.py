"""``bicnet ui [RUN_DIR]``: a run's MLflow dashboard, during the run or after it.

A run of ``bicnet up`` keeps its MLflow store in ``RUN_DIR/mlflow`` (``mlflow.db``, the SQLite
store, and ``artifacts/``, the GIFs, curves and checkpoints) and its dashboard's port in
``RUN_DIR/mlflow/port``, chosen at the first start: ``bicnet up`` serves the dashboard there on
every resume and ``bicnet ui`` serves it there afterwards, so a bookmark keeps working. The server
is MLflow's own (``mlflow server``) with the store and the artifact folder both given: a plain
``mlflow ui --backend-store-uri`` lists the runs but none of their artifacts.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
from pathlib import Path

PORT_FILE = "port"


def store_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "mlflow"


def dashboard_port(run_dir: str | Path, requested: int | None = None) -> int:
    """The run's dashboard port: ``requested`` (then kept for the run), else the one the run keeps,
    else a free one chosen now and kept. ValueError, naming the port and where it is kept, if
    something else listens there."""
    from control.supervisor import free_port

    path = store_dir(run_dir) / PORT_FILE
    if requested is not None and not 1 <= requested <= 65535:
        raise ValueError(f"--dashboard-port must be a TCP port (1-65535), got {requested}")
    port = requested or _kept_port(path) or free_port()
    if not port_is_free(port):
        origin = f"the dashboard port of {run_dir}, kept in {path}" if requested is None else "asked for"
        raise ValueError(f"port {port} ({origin}) is in use: stop what listens there (another bicnet ui or up of "
                         f"this run?), or choose another port with --dashboard-port")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"{port}\n")
    return port


def _kept_port(path: Path) -> int | None:
    if not path.exists():
        return None
    text = path.read_text().strip()
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise ValueError(f"{path} should hold the run's dashboard port, holds {text[:40]!r}: delete it to choose anew")
    return int(text)


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a server could listen on ``port`` now. SO_REUSEADDR, as servers set it: the closed
    connections of a stopped dashboard (TIME_WAIT) do not hold the port, a live listener does."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def run_page(base: str, experiment_id: str, run_id: str) -> str:
    """A run's page in MLflow 3's model-training view: the URL says so, since its default (kept by
    the browser) is the GenAI view, which shows a training run as an "evaluation run"."""
    return f"{base}/#/experiments/{experiment_id}/runs/{run_id}/model-metrics?workflowType=machine_learning"


def run_pages(base: str) -> list[tuple[str, str]]:
    """``(run name, page)`` of every run the MLflow server at ``base`` holds, through its REST API."""
    experiments = _post(base, "experiments/search", {"max_results": 1000}).get("experiments", [])
    ids = [e["experiment_id"] for e in experiments]
    runs = _post(base, "runs/search", {"experiment_ids": ids, "max_results": 1000}).get("runs", []) if ids else []
    return [(r["info"].get("run_name", r["info"]["run_id"]), run_page(base, r["info"]["experiment_id"],
                                                                      r["info"]["run_id"])) for r in runs]


def _post(base: str, endpoint: str, body: dict) -> dict:
    import json
    import urllib.request

    request = urllib.request.Request(f"{base}/api/2.0/mlflow/{endpoint}", data=json.dumps(body).encode(),
                                     headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(request, timeout=30) as response:  # noqa: S310 (a loopback URL we built)
        return json.load(response)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", nargs="?", default=None,
                   help="a run directory of bicnet up (default: the only one under runs/)")
    p.add_argument("--port", type=int, default=None,
                   help="serve on this port (and keep it for the run); default: the run's own port")


def find_run_dir(given: str | None, runs: Path = Path("runs")) -> Path:
    """The run directory to show: ``given``, or the only run of ``bicnet up`` under ``runs/``."""
    if given is not None:
        run_dir = Path(given)
        if not (store_dir(run_dir) / "mlflow.db").exists():
            raise ValueError(f"{run_dir} holds no MLflow store ({store_dir(run_dir) / 'mlflow.db'}): give the run "
                             f"directory of a bicnet up run")
        return run_dir
    found = sorted(p.parent.parent for p in runs.glob("*/mlflow/mlflow.db")) if runs.is_dir() else []
    if len(found) != 1:
        listed = ", ".join(map(str, found)) if found else "none"
        raise ValueError(f"give the run directory (runs of bicnet up under {runs}/: {listed})")
    return found[0]


def run(args: argparse.Namespace) -> int:
    from control.supervisor import Supervisor, mlflow_service

    run_dir = find_run_dir(args.run_dir).resolve()
    port = dashboard_port(run_dir, args.port)
    supervisor = Supervisor(run_dir / "logs", echo=lambda line: print(f"bicnet ui: {line}", flush=True))
    service, uri = mlflow_service(store_dir(run_dir), port, name="dashboard")
    try:
        supervisor.start(service)
        print(f"bicnet ui: the MLflow dashboard of {run_dir} at {uri} (Ctrl-C to stop it)", flush=True)
        for name, page in run_pages(uri):
            print(f"bicnet ui: run {name}: {page}", flush=True)
        while supervisor.alive("dashboard"):
            threading.Event().wait(1.0)
        print(f"bicnet ui: the dashboard stopped (log: {supervisor.log_dir / 'dashboard.log'})", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        supervisor.stop_all()
