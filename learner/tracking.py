"""MLflow tracking of a training run: one MLflow run per training, resumed by id after a restart.

``Tracker`` wraps ``mlflow.tracking.MlflowClient`` (no fluent global state, so the learner and the
evaluator can both write to one run from their own processes). The tracking URI is any MLflow
store: ``http://host:5000`` (a server, as ``bicnet up`` starts), ``sqlite:///path/mlflow.db`` or a
``file:`` directory. Params are the run's whole config; metric steps are env steps.
"""

from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path
from typing import Any

from control.process import Backoff

log = logging.getLogger("bicnet.tracking")
SERVER_TIMEOUT = 180.0  # seconds a starting tracking server may take (a first start migrates its database)

EXPERIMENT = "bicnet"
# MLflow 3's UI shows an experiment of no declared kind as a GenAI app's (evaluation runs, an
# assistant panel); this tag makes it the model-training view
EXPERIMENT_TAGS = {"mlflow.experimentKind": "custom_model_development"}

# MLflow's run page groups the charts into sections by the part of a metric's name before "/", the
# sections in alphabetical order and the charts of each too: these names put the evaluation's win
# rate first. The processes report the names on the left (the learner's status in Redis uses them too).
METRIC_NAMES = {
    "eval_win_rate": "eval/win_rate",
    "test_win_rate_best": "held_out/best_win_rate", "test_win_rate_final": "held_out/final_win_rate",
    **{k: f"learner/{k}" for k in ("critic_loss", "actor_loss", "mean_q", "critic_grad_norm", "actor_grad_norm")},
    **{k: f"service/{k}" for k in ("env_steps_s", "updates_s", "updates", "weights_version", "replay_size",
                                   "replay_wait_share", "actors_alive", "weights_lag", "nonfinite_refused",
                                   "skipped_updates", "replay_refused_values")},
    "train_win_rate": "training/win_rate", "episode_return": "training/episode_return",
    "episode_length": "training/episode_length", "replay_won_share": "training/replay_won_share",
}


def mlflow_name(key: str) -> str:
    """The name under which a reported metric ``key`` is logged to MLflow (``METRIC_NAMES``)."""
    return METRIC_NAMES.get(key, key)


# The run's description on its MLflow page (the tag MLflow shows as the run's notes): what each metric is.
RUN_DESCRIPTION = """\
Training of a multiagent policy on a combat scenario; every metric's step is env steps.

- `eval/win_rate`: win rate of the greedy policy against the built-in AI over the evaluation games (100 by
  default), for each evaluated weights version. The curve to watch.
- `held_out/best_win_rate`, `held_out/final_win_rate`: at the run's end (or when it is stopped), the best
  evaluated and the final policy on held-out games (`test_episodes`); artifacts `best/best_policy.pt` and
  `eval/test.json`.
- `learner/`: `critic_loss`, `actor_loss`, `mean_q`, `critic_grad_norm`, `actor_grad_norm`, means over the
  updates since the last point; a mean Q that runs away shows here first.
- `service/`: `env_steps_s`, `updates_s` (rates since the last point), `updates`, `weights_version`
  (counters), `replay_size` (transitions in the replay server), `replay_wait_share` (the learner's time
  waiting for it), `actors_alive`, `weights_lag` (versions the actors act behind the learner),
  `nonfinite_refused` (weights versions not published because a tensor was not finite), `skipped_updates`
  (updates that took no step because a loss or a gradient was not finite), `replay_refused_values` (actors'
  batches the replay server refused: a non-finite value or an action out of range): all should stay 0.
- `training/`: `win_rate`, `episode_return`, `episode_length` of the actors' training episodes (with
  exploration noise), over the last 100; `replay_won_share`, the share of the replay's transitions
  from won episodes.
- `diagnostics/` (the evaluator, on fixed states from games of the built-in AI): `attack_share`,
  `near_threshold` (attack decisions within 0.1 of the 0.5 threshold), `flip_share` (decisions
  changed since the last evaluation), `aim_shift` (how far the aimed points moved since then, in aim
  radii), `saturated` (action entries whose pre-sigmoid value is beyond
  +-4), `mean_abs_logit`.
- `tactics/` (the evaluator, over its greedy games; combat/tactics.py, docs/tactics.md): the paper's
  Figures 6-10 as numbers, each of `combat.tactics.METRICS` that applies to the combat (collisions,
  hit and run, damage spread and taken, enemy target switches, focus targets, overkill, loads, unloads, rescues).

Artifacts: `eval/` a GIF per evaluation and the held-out test, `best/` the best policy, `checkpoints/`,
`model/` the final checkpoint, `win_rate.png` the curve.
"""

# MLflow's usage telemetry would try to reach MLflow's servers from every training process (and
# flush at exit, which holds a stopping service up); a user who wants it sets the variable to false.
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
# An MLflow server that is down would otherwise hold every call up for minutes of HTTP retries.
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")


def default_uri(run_dir: str | os.PathLike) -> str:
    """A SQLite store under the run directory, used when no tracking URI is given."""
    return f"sqlite:///{(Path(run_dir) / 'mlflow.db').resolve()}"


def artifact_location(uri: str) -> str | None:
    """For a SQLite store, artifacts in a folder beside the database (MLflow's default is ./mlruns
    under whatever the working directory happens to be); for a server, its own choice (None)."""
    if not uri.startswith("sqlite:///"):
        return None
    return (Path(uri.removeprefix("sqlite:///")).parent / "artifacts").resolve().as_uri()


class Tracker:
    """One MLflow run: ``start`` (new or resumed), ``log_metrics``, ``log_artifact``, ``finish``."""

    def __init__(self, uri: str, experiment: str = EXPERIMENT):
        from mlflow.tracking import MlflowClient

        self.uri = uri
        self.client = MlflowClient(tracking_uri=uri)
        self.experiment = experiment
        self.run_id: str | None = None
        self.backoff = Backoff(f"MLflow at {uri}", max_delay=30.0, logger=log)

    def _experiment_id(self) -> str:
        found = self.client.get_experiment_by_name(self.experiment)
        if found is None:
            return self.client.create_experiment(self.experiment, artifact_location=artifact_location(self.uri),
                                                 tags=EXPERIMENT_TAGS)
        for key, value in EXPERIMENT_TAGS.items():  # an experiment made before the tags existed
            if found.tags.get(key) != value:
                self.client.set_experiment_tag(found.experiment_id, key, value)
        return found.experiment_id

    def wait_for_server(self, timeout: float = SERVER_TIMEOUT) -> None:
        """Until an HTTP tracking server answers its health check (``bicnet up`` starts the learner
        while the server is still starting); a store on disk needs no wait. ConnectionError after
        ``timeout`` seconds."""
        if not self.uri.startswith(("http://", "https://")):
            return
        from control.supervisor import http_ok

        deadline, said = time.monotonic() + timeout, False
        while True:
            try:
                if http_ok(f"{self.uri}/health"):
                    return
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise ConnectionError(f"MLflow at {self.uri} did not answer its health check within {timeout:.0f} s")
            if not said:
                log.info("waiting for MLflow at %s", self.uri)
                said = True
            time.sleep(0.25)

    def start(self, *, params: dict[str, Any], name: str, run_id: str | None = None) -> str:
        """Open a new run with ``params``, or (``run_id``) resume that run; returns the run id."""
        self.wait_for_server()
        if run_id is not None:
            self.client.get_run(run_id)  # an unknown id fails here, clearly, before training starts
            self.client.update_run(run_id, status="RUNNING")
            self.run_id = run_id
            return run_id
        run = self.client.create_run(self._experiment_id(), run_name=name,
                                     tags={"bicnet.service": "learner", "mlflow.note.content": RUN_DESCRIPTION})
        self.run_id = run.info.run_id
        from mlflow.entities import Param

        items = [Param(k, str(v)) for k, v in sorted(params.items())]
        for i in range(0, len(items), 100):  # MLflow takes at most 100 params per batch
            self.client.log_batch(self.run_id, params=items[i:i + 100])
        return self.run_id

    def log_metrics(self, metrics: dict[str, float | None], step: int) -> None:
        """Log the finite numbers of ``metrics`` at ``step`` (env steps), under their MLflow names
        (``mlflow_name``); None and NaN are left out."""
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(mlflow_name(k), float(v), now, int(step)) for k, v in metrics.items()
                 if v is not None and math.isfinite(float(v))]
        if items:
            self._call(self.client.log_batch, self.run_id, metrics=items)

    def log_artifact(self, path: str | os.PathLike, artifact_path: str | None = None) -> None:
        self._call(self.client.log_artifact, self.run_id, str(path), artifact_path)

    def _call(self, fn, *args, **kwargs) -> None:
        """Tracking never stops training: while the store fails, what would be logged is dropped
        (one log line when it starts failing, one when it works again)."""
        if not self.backoff.ready():
            return
        try:
            fn(*args, **kwargs)
            self.backoff.succeeded()
        except Exception as err:  # MLflow raises its own, HTTP and database errors alike
            self.backoff.failed(err)

    def finish(self, status: str = "FINISHED") -> None:
        """Mark the run ``status``. A store that is gone by then (its server stopped first, as when
        ``bicnet up`` itself is killed) costs a warning, not the learner's clean exit: the run then
        stays RUNNING, and a resumed learner takes it up again."""
        if self.run_id is None:
            return
        try:
            self.client.set_terminated(self.run_id, status=status)
        except Exception as err:  # MLflow raises its own, HTTP and database errors alike
            log.warning("MLflow run %s not marked %s: the tracking store is unreachable (%s: %s)", self.run_id,
                        status, type(err).__name__, str(err).splitlines()[0] if str(err) else "")
