"""The distributed service end to end: every part its own process, started by its CLI command.

A real redis-server, ``bicnet replay``, ``bicnet learner`` (on a real MLflow SQLite store),
``bicnet evaluator`` and ``bicnet actors --num-actors 2`` train on a small combat (3m_vs_1sz, short
episodes). The tests run in order on that one cluster, each checking one promise: transitions flow,
weights versions rise and the actors pick them up, episodes are counted and metrics land in MLflow;
a SIGKILLed actor is restarted; actors ride out a Redis crash; a restarted learner resumes its run.
Every wait has a deadline; nothing asserts a speed.
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
import time

import pytest
import waiting
from mlflow.tracking import MlflowClient

from bicnet.checkpoint import load_checkpoint
from control import coordination as co
from control.supervisor import Service, Supervisor, free_port
from learner.tracking import mlflow_name

pytestmark = pytest.mark.slow(80)  # the module, on one cluster: its tests run in order on one worker

WAIT = 120.0  # seconds any one promise may take on a loaded 2-core machine

TRAIN_FLAGS = ["--scenario", "3m_vs_1sz", "--hidden", "16", "--num-envs", "4", "--max-steps", "30",
               "--batch-size", "32", "--learning-starts", "64", "--total-steps", "10000000",
               "--checkpoint-every", "400", "--eval-episodes", "10", "--test-episodes", "10", "--seed", "5"]


def bicnet(*args: str) -> list[str]:
    return [sys.executable, "-m", "bicnet.cli", *args]


def until(predicate, what: str, timeout: float = WAIT):
    """``waiting.until``, a failure showing the running cluster's last log lines."""
    return waiting.until(predicate, what, timeout,
                         logs=lambda: Cluster.current.logs() if Cluster.current is not None else "")


class Cluster:
    current: Cluster | None = None  # the one running, whose logs a failed wait shows

    def __init__(self, root, redis, mlflow_uri):
        self.root, self.redis, self.mlflow_uri = root, redis, mlflow_uri
        self.run_dir = root / "run"
        self.sup = Supervisor(root / "logs", max_restarts=0)
        ingest, sample = free_port(), free_port()
        self.env = {"BICNET_REDIS_URL": redis.url, "BICNET_REPLAY_INGEST": f"tcp://127.0.0.1:{ingest}",
                    "BICNET_REPLAY_SAMPLE": f"tcp://127.0.0.1:{sample}", "MLFLOW_TRACKING_URI": mlflow_uri,
                    "BICNET_RUN_DIR": str(self.run_dir), "BICNET_TORCH_THREADS": "1"}
        self.replay = Service("replay", bicnet("replay", "--scenario", "3m_vs_1sz", "--capacity", "20000",
                                               "--ingest", f"tcp://127.0.0.1:{ingest}",
                                               "--sample", f"tcp://127.0.0.1:{sample}"),
                              ready_line="replay server ready", env=self.env, ready_timeout=WAIT)
        self.learner = Service("learner", bicnet("learner", *TRAIN_FLAGS, "--publish-every", "5", "--log-every", "1"),
                               ready_line="learner ready", env=self.env, ready_timeout=WAIT)
        self.evaluator = Service("evaluator", bicnet("evaluator", "--every", "3"), ready_line="evaluator ready",
                                 env=self.env, ready_timeout=WAIT)
        self.actors = Service("actors", bicnet("actors", "--num-actors", "2", "--heartbeat-ttl", "3"),
                              ready_line="actors ready", env=self.env, ready_timeout=WAIT)
        self.coord = co.Coordinator(redis.url, timeout=2.0)

    def start(self):
        services = (self.replay, self.learner, self.actors, self.evaluator)
        for service in services:
            self.sup.start(service, wait=False)  # side by side, in any order: each waits for what it needs
        for service in services:
            self.sup.wait_ready(service.name)
        return self

    def status(self) -> dict:
        return self.coord.status()

    def logs(self) -> str:
        return waiting.service_logs(self.sup)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, _empty_mlflow_db):
    from conftest import RedisProcess

    root = tmp_path_factory.mktemp("e2e")
    (root / "mlflow").mkdir()
    shutil.copy(_empty_mlflow_db, root / "mlflow" / "mlflow.db")
    redis = RedisProcess(root / "redis").start()
    c = Cluster.current = Cluster(root, redis, f"sqlite:///{root / 'mlflow' / 'mlflow.db'}")
    try:
        c.start()
        yield c
    except BaseException:
        print(c.logs())
        raise
    finally:
        c.sup.stop_all()
        redis.stop()
        Cluster.current = None


def test_transitions_flow_versions_rise_actors_follow_and_metrics_land_in_mlflow(cluster):
    c = cluster
    meta = until(c.coord.run_metadata, "run metadata in Redis")
    assert meta.scenario == "3m_vs_1sz" and meta.config["num_envs"] == 4 and meta.mlflow_run_id
    until(lambda: int(c.status().get("updates", 0)) > 0, "the learner updating")
    until(lambda: c.coord.weights_version() >= 3, "weights version 3")
    version = c.coord.weights_version()
    until(lambda: len(c.coord.actors()) == 2 and all(b.weights_version >= version for b in c.coord.actors().values()),
          f"both actors running weights version {version}")
    status = until(lambda: (s := c.status()) and int(s["env_steps"]) > 0 and s["actors_alive"] == "2" and s,
                   "episodes counted, both actors in the learner's status")
    assert int(status["replay_size"]) > 0
    # both actors' episodes in the stream (one may still be in its first episode when the status says 2 alive)
    until(lambda: {e.actor_id for e in c.coord.read_episodes()[0]} == {0, 1}, "episodes of both actors")
    evals = until(lambda: c.coord.read_evals()[0], "an evaluation")
    assert evals[0]["episodes"] == 10 and os.path.exists(evals[0]["gif"])

    client = MlflowClient(c.mlflow_uri)
    until(lambda: client.get_metric_history(meta.mlflow_run_id, "learner/critic_loss"), "losses in MLflow")
    until(lambda: client.get_metric_history(meta.mlflow_run_id, "eval/win_rate"), "eval win rate in MLflow")
    run = client.get_run(meta.mlflow_run_id)
    assert run.data.params["scenario"] == "3m_vs_1sz" and run.data.params["hidden"] == "16"
    for name in ("train_win_rate", "env_steps_s", "updates_s", "replay_size", "mean_q", "weights_lag"):
        history = client.get_metric_history(meta.mlflow_run_id, mlflow_name(name))
        assert history and all(0 <= m.step <= int(c.status()["env_steps"]) for m in history), name


def test_an_actor_killed_with_sigkill_is_restarted_with_its_id(cluster):
    c = cluster
    victim = until(lambda: c.coord.actors().get(0), "actor 0's heartbeat")
    os.kill(victim.pid, signal.SIGKILL)
    reborn = until(lambda: (b := c.coord.actors().get(0)) is not None and b.pid != victim.pid and b,
                   "actor 0 back with a new pid")
    until(lambda: (b := c.coord.actors().get(0)) and b.env_steps > 0 and b.weights_version >= 0,
          "the restarted actor 0 acting")
    assert reborn.actor_id == 0 and c.sup.alive("actors")
    assert "died with exit code -9; restarting it" in c.sup.log_tail("actors", 50)


def test_actors_ride_out_a_redis_crash(cluster):
    c = cluster
    before = until(lambda: len(b := c.coord.actors()) == 2 and b, "two heartbeats")
    pids = {i: b.pid for i, b in before.items()}
    c.redis.kill()  # nothing saved: it comes back empty
    time.sleep(1.0)
    c.redis.start()
    after = until(lambda: len(b := c.coord.actors()) == 2 and b, "both actors beating again")
    assert {i: b.pid for i, b in after.items()} == pids  # the same processes: they reconnected, nobody restarted them
    until(c.coord.run_metadata, "the learner writing its run metadata again")
    version = until(c.coord.weights_version, "weights in Redis again")
    until(lambda: all(b.weights_version >= version for b in c.coord.actors().values()), "actors on the new weights")
    until(lambda: c.coord.read_episodes()[0], "episode reports again")
    assert c.sup.alive("actors") and c.sup.alive("learner")


def test_a_restarted_learner_resumes_its_run(cluster):
    c = cluster
    meta = c.coord.run_metadata()
    until(lambda: int(c.status().get("updates", 0)) > 0, "updates")
    assert c.sup.stop("learner") == 0  # SIGTERM: a final checkpoint, then exit 0
    state = load_checkpoint(c.run_dir / "checkpoint.pt")["state"]
    steps, updates, version = state["env_steps"], state["learner"]["updates"], state["version"]
    assert state["run_id"] == meta.run_id and steps > 0 and updates > 0

    c.sup.start(c.learner)
    assert f"run {meta.run_id}" in c.sup.log_tail("learner", 5) and f"{steps} env steps" in c.sup.log_tail("learner", 5)
    until(lambda: int(c.status().get("updates", 0)) > updates, f"updates going on past {updates}")
    assert int(c.status()["env_steps"]) >= steps and c.coord.weights_version() > version
    assert c.coord.run_metadata().mlflow_run_id == meta.mlflow_run_id
    client = MlflowClient(c.mlflow_uri)
    runs = client.search_runs([client.get_experiment_by_name("bicnet").experiment_id])
    assert [r.info.run_id for r in runs] == [meta.mlflow_run_id]  # the same run, not a new one
    assert runs[0].info.status == "RUNNING"


def test_every_service_stops_cleanly_on_sigterm(cluster):
    codes = cluster.sup.stop_all()
    assert codes == {"evaluator": 0, "learner": 0, "actors": 0, "replay": 0}, cluster.logs()
    assert cluster.coord.learner_state() == "stopped"  # not finished: a restart resumes
    client = MlflowClient(cluster.mlflow_uri)
    run_id = cluster.coord.run_metadata().mlflow_run_id
    assert client.get_run(run_id).info.status == "KILLED"
    assert {a.path for a in client.list_artifacts(run_id)} >= {"checkpoints", "win_rate.png", "eval"}
