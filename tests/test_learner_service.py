"""learner: the learner service and the evaluator in one process, with a real redis-server and a real
MLflow SQLite store (the replay is an in-process buffer here; tests/test_service_e2e.py runs the real
replay server and every service as its own process)."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from tolerances import same_weights

from actors.actor import ActorWorker
from bicnet import config as cfgmod
from bicnet import machine
from bicnet.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from bicnet.evaluation import load_policy
from bicnet.replay_buffer import UniformReplay
from control import coordination as co
from learner.evaluator import Evaluator
from learner.service import LearnerService, LearnerSettings
from learner.tracking import Tracker, mlflow_name
from proto.transitions import ReplaySpec

pytestmark = pytest.mark.usefixtures("one_torch_thread")

BASE = {"scenario": "3m_vs_1sz", "num_envs": 4, "max_steps": 10, "hidden": 16, "batch_size": 16,
        "learning_starts": 32, "total_steps": 100_000, "checkpoint_every": 100_000, "eval_episodes": 4,
        "test_episodes": 4, "seed": 1}


class SharedBuffer:
    """One in-process buffer the actor adds to and the learner samples from."""

    def __init__(self, cfg):
        self.replay = UniformReplay(5_000, ReplaySpec(3, 227, 3))  # 3m_vs_1sz's shapes

    def add(self, batch):
        self.replay.insert(batch)


def _cfg(tmp_path, **changes):
    return cfgmod.from_dict({**BASE, "run_dir": str(tmp_path / "run"), **changes})


def _service(cfg, redis_server, mlflow_uri, buffer, **settings):
    settings = LearnerSettings(**{"publish_every": 5, "status_every": 0.0, "log_every": 1e9, **settings})
    return LearnerService(cfg, co.Coordinator(redis_server.url), buffer.replay, Tracker(mlflow_uri), settings)


def _train(service, actor, updates):
    """Step actor and learner in turn until the learner has made ``updates`` updates."""
    for _ in range(20 * updates + 100):
        if service.learner.updates >= updates:
            return
        actor.step()
        service.step()
    raise AssertionError(f"only {service.learner.updates} updates")


def _setup(tmp_path, redis_server, mlflow_uri, **changes):
    cfg = _cfg(tmp_path, **changes)
    buffer = SharedBuffer(cfg)
    service = _service(cfg, redis_server, mlflow_uri, buffer)
    service.start()
    actor = ActorWorker(cfg, 0, buffer, co.Coordinator(redis_server.url), heartbeat_every=0.0)
    return cfg, buffer, service, actor


@pytest.mark.slow(5)
def test_learner_publishes_metadata_and_versions_counts_env_steps_and_logs_to_mlflow(tmp_path, redis_server,
                                                                                    mlflow_uri):
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri)
    coord = service.coord
    meta = coord.run_metadata()
    assert meta.run_id == service.run_id and meta.mlflow_run_id == service.mlflow_run_id
    assert cfgmod.from_dict(meta.config) == cfg  # actors rebuild the very same config
    assert coord.weights_version() == 0 and actor.wait_for_weights(threading.Event())

    _train(service, actor, 20)
    assert service.version == 4 == coord.weights_version()  # every publish_every = 5 updates
    assert service.learner.updates <= len(buffer.replay) / cfg.num_envs  # at most the serial trainer's ratio
    service._talk_to_redis()
    assert service.env_steps == sum(e["length"] for e in service.episodes) > 0  # counted from the actors' reports
    assert service.env_steps <= actor.env_steps
    service.log_metrics()
    status = coord.status()
    assert status["state"] == "running" and int(status["updates"]) == 20 and int(status["actors_alive"]) == 1

    client = MlflowClient(mlflow_uri)
    run = client.get_run(service.mlflow_run_id)
    assert run.data.params["scenario"] == "3m_vs_1sz" and run.data.params["service.publish_every"] == "5"
    assert set(cfgmod.FIELD_NAMES) <= set(run.data.params)  # the whole config
    for name in ("critic_loss", "actor_loss", "mean_q", "train_win_rate", "replay_size", "updates_s",
                 "env_steps_s", "weights_lag", "episode_return"):
        history = client.get_metric_history(service.mlflow_run_id, mlflow_name(name))
        steps = [m.step for m in history]
        assert steps[-1] == service.env_steps and steps == sorted(steps), name  # step = env steps
    assert client.get_metric_history(service.mlflow_run_id, "service/updates")[-1].value == 20


def test_restarted_learner_resumes_its_run_counters_and_versions(tmp_path, redis_server, mlflow_uri):
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri)
    _train(service, actor, 10)
    service._talk_to_redis()
    service.stop()  # final checkpoint, MLflow run left KILLED (not finished)
    before = {k: getattr(service, k) for k in ("run_id", "mlflow_run_id", "env_steps", "version")}
    updates, params = service.learner.updates, [p.detach().clone() for p in service.learner.actor.parameters()]
    service.publish()  # published after the checkpoint: the restarted learner must go past it
    client = MlflowClient(mlflow_uri)
    assert client.get_run(before["mlflow_run_id"]).info.status == "KILLED"

    again = _service(cfg, redis_server, mlflow_uri, buffer)
    again.start()
    assert {k: getattr(again, k) for k in ("run_id", "mlflow_run_id", "env_steps")} == \
        {k: before[k] for k in ("run_id", "mlflow_run_id", "env_steps")}
    assert again.learner.updates == updates
    for a, b in zip(again.learner.actor.parameters(), params, strict=True):
        assert torch.equal(a, b)
    assert again.version == before["version"] + 2 == again.coord.weights_version()
    assert client.get_run(before["mlflow_run_id"]).info.status == "RUNNING"
    assert again.coord.run_metadata().run_id == before["run_id"]
    assert len(client.search_runs([client.get_experiment_by_name("bicnet").experiment_id])) == 1
    _train(again, actor, updates + 5)
    again._talk_to_redis()
    assert again.env_steps > before["env_steps"]  # episodes read after the checkpoint's stream position
    # each start recorded the machine it trained on from there (bicnet.machine), as the serial trainer does
    record = json.loads((tmp_path / "run" / machine.RECORD).read_text())
    assert [m["from_env_steps"] for m in record] == [0, before["env_steps"]] and before["env_steps"] > 0
    assert record[1] == {**machine.fingerprint(), "from_env_steps": before["env_steps"]}


def test_env_steps_played_after_the_last_update_label_the_last_weights_at_the_stop(tmp_path, redis_server,
                                                                                  mlflow_uri):
    """A resumed run's last env steps can all arrive before its first update: the final test must
    still be of the weights at the run's end, labelled with its env steps (CI, stop 26)."""
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri)
    _train(service, actor, 5)
    service.publish()
    service._talk_to_redis()
    published = service.coord.weights_info()
    updates = service.learner.updates
    for _ in range(3 * cfg.max_steps):  # episodes end, and the learner does not update
        actor.step()
    service._talk_to_redis()
    assert service.env_steps > published["env_steps"] and service.learner.updates == updates
    service.stop()
    info = service.coord.weights_info()
    assert info["version"] == published["version"] + 1 and info["env_steps"] == service.env_steps
    assert info["updates"] == updates  # the same weights: no update was made for the label


def test_a_checkpoint_of_another_run_is_refused(tmp_path, redis_server, mlflow_uri):
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri)
    service.checkpoint()
    other = replace(cfg, hidden=32)
    with pytest.raises(CheckpointError, match="hidden 16 .this run: 32.; use another --run-dir"):
        _service(other, redis_server, mlflow_uri, SharedBuffer(other)).start()


def test_non_finite_weights_are_counted_and_not_published(tmp_path, redis_server, mlflow_uri, caplog):
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri)
    with torch.no_grad():
        next(service.learner.actor.parameters()).view(-1)[0] = float("nan")
    assert service.publish() is False
    assert service.nonfinite_refused == 1 and service.version == 0 == service.coord.weights_version()
    assert "not publishing weights" in caplog.text and "non-finite" in caplog.text
    service._talk_to_redis()
    assert service.coord.status()["nonfinite_refused"] == "1"


def test_evaluator_scores_a_version_records_a_gif_and_the_learner_logs_it(tmp_path, redis_server, mlflow_uri):
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri)
    coord = co.Coordinator(redis_server.url)
    evaluator = Evaluator(cfg, coord, tmp_path / "eval", every=2)
    evaluator.mlflow = (None, service.mlflow_run_id)  # the URI comes from the learner's status
    service._talk_to_redis()
    watcher = coord.watch_weights()
    result = evaluator.poll(watcher)
    assert result["version"] == 0 and result["episodes"] == 4 and 0 <= result["win_rate"] <= 1
    assert open(result["gif"], "rb").read(6) in (b"GIF87a", b"GIF89a")
    service.publish()
    assert evaluator.poll(watcher) is None  # version 1: not due with every=2
    service.publish()
    assert evaluator.poll(watcher)["version"] == 2

    service._talk_to_redis()
    assert [e["version"] for e in service.evaluations] == [0, 2]
    client = MlflowClient(mlflow_uri)
    assert len(client.get_metric_history(service.mlflow_run_id, "eval/win_rate")) == 2
    gifs = [a.path for a in client.list_artifacts(service.mlflow_run_id, "eval")]
    assert gifs == ["eval/eval_v00000.gif", "eval/eval_v00002.gif"]


def test_evaluator_keeps_its_best_policy_across_a_restart_and_tests_it_at_the_end(tmp_path, redis_server,
                                                                                   mlflow_uri):
    from bicnet.evaluation import TEST_SEED, evaluate_policy, load_policy

    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri)
    coord = co.Coordinator(redis_server.url)
    out = tmp_path / "eval"
    evaluator = Evaluator(cfg, coord, out, gif=False, run_id="run-a")
    evaluator.mlflow = (None, service.mlflow_run_id)
    service._talk_to_redis()
    watcher = coord.watch_weights()
    first = evaluator.poll(watcher)
    assert evaluator.best.record == {"env_steps": first["env_steps"], "win_rate": first["win_rate"], "run_id": "run-a",
                                     "weights_version": 0}
    kept = load_checkpoint(out / "best_policy.pt")
    assert (kept["kind"], kept["weights_version"], kept["run_id"]) == ("policy", 0, "run-a")
    evaluator._keep_if_best(-1.0, 10**6, 99)  # worse than any win rate: the kept policy stays
    assert load_checkpoint(out / "best_policy.pt")["weights_version"] == 0
    # a restarted evaluator of the same run remembers its best; one of another run starts afresh
    again = Evaluator(cfg, coord, out, gif=False, run_id="run-a").best
    assert again.record == evaluator.best.record
    assert all(torch.equal(again.weights[k], v) for k, v in evaluator.best.weights.items())
    assert Evaluator(cfg, coord, out, gif=False, run_id="run-b").best.record is None

    _train(service, actor, 12)
    service.publish()
    second = evaluator.poll(watcher)
    assert second["version"] == service.version > 0
    best_version = service.version if second["win_rate"] >= first["win_rate"] else 0  # ties: the later one
    assert load_checkpoint(out / "best_policy.pt")["weights_version"] == best_version

    test = evaluator.finish()
    assert test["final"]["env_steps"] == second["env_steps"] and test["episodes"] == 4
    assert test["best"]["evaluation_win_rate"] == max(first["win_rate"], second["win_rate"])
    best = load_policy(out / "best_policy.pt")[0]
    assert test["best"]["test_win_rate"] == evaluate_policy(best, cfg, 4, seed=TEST_SEED)
    assert test["final"]["test_win_rate"] == evaluate_policy(evaluator.policy, cfg, 4, seed=TEST_SEED)
    client = MlflowClient(mlflow_uri)
    run = client.get_run(service.mlflow_run_id)
    assert run.data.metrics["held_out/best_win_rate"] == test["best"]["test_win_rate"]
    assert run.data.metrics["held_out/final_win_rate"] == test["final"]["test_win_rate"]
    assert [a.path for a in client.list_artifacts(service.mlflow_run_id, "best")] == ["best/best_policy.pt"]
    assert "eval/test.json" in [a.path for a in client.list_artifacts(service.mlflow_run_id, "eval")]


def test_learner_finishes_at_total_steps_with_final_model_and_curve(tmp_path, redis_server, mlflow_uri):
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri, total_steps=60)
    stop = threading.Event()
    for _ in range(200):
        actor.step()
        if not service.step():
            break
    assert service.finished and service.env_steps >= 60
    # past its total, but not "finished" to the evaluator before stop() has published the final weights
    assert service.coord.learner_state() == "running"
    service.run(stop)  # returns at once: finished
    assert service.coord.learner_state() == "finished"
    assert int(service.coord.weights_info()["updates"]) == service.learner.updates  # the final weights are out
    actor.step()
    assert actor.stopped  # actors read it from the status and stop
    client = MlflowClient(mlflow_uri)
    assert client.get_run(service.mlflow_run_id).info.status == "FINISHED"
    artifacts = {a.path for a in client.list_artifacts(service.mlflow_run_id)}
    assert {"model", "checkpoints", "win_rate.png"} <= artifacts
    assert np.frombuffer((tmp_path / "run" / "win_rate.png").read_bytes()[:4], np.uint8).tolist() == [137, 80, 78, 71]


def test_learner_trains_from_a_prioritised_replay_server_and_sends_priorities(tmp_path, redis_server, mlflow_uri):
    from control.supervisor import free_port
    from replay.client import RemoteReplay, ReplayAdder
    from replay.server import ReplayServer

    cfg = _cfg(tmp_path)
    ingest, sample = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    server = ReplayServer(ReplaySpec(3, 227, 3), 5_000, ingest, sample, prioritized=True).start()
    remote = RemoteReplay(sample, prefetch=2, timeout=10)
    adder = ReplayAdder(ingest, 0, timeout=10)
    try:
        service = LearnerService(cfg, co.Coordinator(redis_server.url), remote, Tracker(mlflow_uri),
                                 LearnerSettings(publish_every=5, status_every=0.0, log_every=1e9))
        service.start()
        actor = ActorWorker(cfg, 0, adder, co.Coordinator(redis_server.url))
        _train(service, actor, 10)
        stats = remote.stats()
        assert stats["priority_updates"] >= 9 and stats["prioritized"] == 1
        assert 0 < service.replay_size() <= stats["size"]  # read a moment ago
    finally:
        adder.close()
        remote.close()
        server.stop()


def test_a_failing_tracking_store_never_stops_training(mlflow_uri, caplog):
    tracker = Tracker(mlflow_uri)
    run_id = tracker.start(params={"a": 1}, name="x")
    tracker.run_id = "no-such-run"  # every call now fails in the store
    tracker.log_metrics({"loss": 1.0}, step=1)
    tracker.log_artifact(__file__)  # skipped: backing off
    assert tracker.backoff.down and "MLflow at" in caplog.text and "unreachable" in caplog.text
    tracker.run_id, tracker.backoff.next_try = run_id, 0.0
    tracker.log_metrics({"loss": 2.0}, step=2)
    assert not tracker.backoff.down
    assert [m.value for m in MlflowClient(mlflow_uri).get_metric_history(run_id, "loss")] == [2.0]
    tracker.run_id = "no-such-run"
    tracker.finish("KILLED")  # the store is gone as the learner stops: a warning, not an exception
    assert "MLflow run no-such-run not marked KILLED" in caplog.text


def test_a_new_run_does_not_count_a_previous_runs_episodes(tmp_path, redis_server, mlflow_uri):
    import proto

    coord = co.Coordinator(redis_server.url)
    old = proto.EpisodeResult(actor_id=0, won=True, return_=1.0, length=50, weights_version=3, env_steps=50)
    coord.report_episodes([old] * 4)
    coord.report_eval(version=3, env_steps=200, win_rate=1.0, episodes=10)
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri)
    while actor.episodes == 0:
        actor.step()
    service._talk_to_redis()
    assert service.episodes and service.evaluations == []
    assert service.env_steps == sum(e["length"] for e in service.episodes) < 200
    assert all(e["length"] <= cfg.max_steps for e in service.episodes)  # none of the old 50-step ones


def test_a_gmezo_learner_steps_its_zero_order_exploration_on_the_actors_episodes(tmp_path, redis_server,
                                                                                 mlflow_uri):
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri, model="gmezo")
    assert actor.sigma() == 0.0  # GMEZO's actors play without OU noise: it explores in parameter space
    first = [u.clone() for u in service.zero_order.directions]
    _train(service, actor, 10)
    service._talk_to_redis()
    rounds = len(service.episodes) // cfg.num_envs
    assert rounds >= 1 and service.zero_order.baseline is not None  # rounds of num_envs episodes were scored
    assert not torch.equal(service.zero_order.directions[0], first[0])  # and each drew a new perturbation
    service.stop()
    again = _service(cfg, redis_server, mlflow_uri, buffer)
    again.start()
    a, b = again.zero_order.state_dict(), service.zero_order.state_dict()
    assert a["baseline"] == b["baseline"] and a["returns"] == b["returns"]
    assert all(torch.equal(x, y) for x, y in zip(a["directions"], b["directions"], strict=True))
    assert again.learner.critic.noisy_layers()[0].perturbed  # the round's noise is back on the critic


def test_with_a_policy_average_actors_explore_with_the_actor_and_the_evaluator_plays_the_average(
        tmp_path, redis_server, mlflow_uri):
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri, policy_average=0.05)
    _train(service, actor, 12)
    assert service.learner.averaged == 12
    assert service.publish()
    while not actor.refresh_weights():
        pass
    coord = co.Coordinator(redis_server.url)
    evaluator = Evaluator(cfg, coord, tmp_path / "eval", gif=False)
    assert evaluator.poll(coord.watch_weights())["version"] == service.version

    def same(a, b) -> bool:
        return all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    assert same(actor.policy.network, service.learner.actor)
    assert same(evaluator.policy.network, service.learner.actor_average)
    assert not same(service.learner.actor, service.learner.actor_average)


def test_with_policy_choice_better_the_learner_delivers_what_won_more_of_the_evaluators_games(
        tmp_path, redis_server, mlflow_uri, caplog):
    """policy_choice "better" through Redis: the evaluator delivers the actor where it won more (and says so),
    the average on a tie; the learner's checkpoint then delivers the same; a choice it cannot read is logged."""
    from bicnet.evaluation import load_policy

    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri, policy_average=0.05,
                                         policy_choice="better")
    _train(service, actor, 12)
    assert service.publish()
    coord = co.Coordinator(redis_server.url)
    evaluator = Evaluator(cfg, coord, tmp_path / "eval", gif=False)
    result = evaluator.poll(coord.watch_weights())
    assert result["delivered"] == ("actor" if result["actor_win_rate"] > result["average_win_rate"] else "average")
    weights = coord.fetch_weights()

    def params(module):
        return [p.detach().clone() for p in module.parameters()]
    average, actor_then = params(service.learner.actor_average), params(service.learner.actor)
    tie, _ = evaluator._the_actor_beside_the_average(weights, result["actor_win_rate"])
    service._talk_to_redis()
    assert tie["delivered"] == "average" and coord.delivered() == "average" and not service.learner.deliver_actor
    assert all(torch.equal(p, q) for p, q in zip(params(evaluator.policy.network), average, strict=True))

    won, _ = evaluator._the_actor_beside_the_average(weights, result["actor_win_rate"] - 0.01)
    assert won["delivered"] == "actor" and not won["average_restarted"] and coord.delivered() == "actor"
    assert all(torch.equal(p, q) for p, q in zip(params(evaluator.policy.network), actor_then, strict=True))
    service._talk_to_redis()
    assert service.learner.deliver_actor
    service.checkpoint()
    delivered = params(load_policy(service.checkpoint_path)[0].network)
    assert all(torch.equal(p, q) for p, q in zip(delivered, params(service.learner.actor), strict=True))
    assert coord.take_restart("average_restart") is None  # a choice is no restart

    coord.redis.hset(coord.key("delivered"), "policy", "both")
    service._talk_to_redis()
    assert service.learner.deliver_actor and "'both' is neither actor nor average" in caplog.text


def _evaluated_once(tmp_path, redis_server, mlflow_uri, **overrides):
    """A learner with a policy average, trained 12 updates and published, and an evaluator that has played
    those weights once: (service, actor, coordinator, evaluator, the weights, the evaluation's result)."""
    cfg, _, service, actor = _setup(tmp_path, redis_server, mlflow_uri, policy_average=0.05, **overrides)
    _train(service, actor, 12)
    assert service.publish()
    coord = co.Coordinator(redis_server.url)
    evaluator = Evaluator(cfg, coord, tmp_path / "eval", gif=False)
    weights = coord.fetch_weights()
    return service, actor, coord, evaluator, weights, evaluator.poll(coord.watch_weights())


def test_the_evaluator_restarts_the_learners_policy_average_from_the_actor_it_found_better(
        tmp_path, redis_server, mlflow_uri, caplog):
    """average_restart through Redis: short of the margin nothing is asked; past it the evaluator plays the
    actor from then on and the learner's average becomes the actor of that version (not of its own newer one);
    a request that does not fit this run is refused, logged, and changes nothing."""
    service, actor, coord, evaluator, weights, result = _evaluated_once(tmp_path, redis_server, mlflow_uri,
                                                                        average_restart=0.5)
    assert result["version"] == weights.version and result["average_win_rate"] <= 1.0
    assert result["average_restarted"] == (result["actor_win_rate"] - result["average_win_rate"] >= 0.5)

    def same(a, b) -> bool:
        return all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    evaluated_actor = [p.clone() for p in service.learner.actor.parameters()]
    _train(service, actor, 14)  # the learner moves on before the evaluator asks
    assert not all(torch.equal(p, q) for p, q in zip(service.learner.actor.parameters(), evaluated_actor,
                                                      strict=True))
    short, _ = evaluator._the_actor_beside_the_average(weights, result["actor_win_rate"] - 0.49)
    assert not short["average_restarted"] and coord.take_restart("average_restart") is None
    assert not same(evaluator.policy.network, service.learner.actor)  # still the average

    record, tactics = evaluator._the_actor_beside_the_average(weights, result["actor_win_rate"] - 0.51)
    assert record["average_restarted"] and tactics is not None
    assert all(torch.equal(p, q) for p, q in zip(evaluator.policy.network.parameters(), evaluated_actor,
                                                  strict=True))  # it delivers that actor now
    service._talk_to_redis()
    assert service.average_restarts == 1 and service.status()["average_restarts"] == 1
    assert all(torch.equal(p, q) for p, q in zip(service.learner.actor_average.parameters(), evaluated_actor,
                                                  strict=True))
    assert coord.take_restart("average_restart") is None  # taken once

    bad = co.weights_message(service.learner.actor, version=99, model="commnet")
    coord.request_restart("average_restart", bad)
    service._talk_to_redis()
    assert service.average_restarts == 1 and "not restarting the policy average from weights version 99" in caplog.text
    assert all(torch.equal(p, q) for p, q in zip(service.learner.actor_average.parameters(), evaluated_actor,
                                                  strict=True))


def test_the_evaluator_rolls_the_learners_actor_back_to_the_average_it_found_better(
        tmp_path, redis_server, mlflow_uri, caplog):
    """actor_rollback through Redis: short of the margin nothing is asked; past it the learner's actor becomes
    the average of the evaluated version (not its own newer one), counted, kept in the checkpoint's state; a
    request that does not fit this run is refused, logged, and changes nothing; an unknown kind is an error."""
    service, actor, coord, evaluator, weights, result = _evaluated_once(tmp_path, redis_server, mlflow_uri,
                                                                        actor_rollback=0.5)
    assert result["actor_rolled_back"] == (result["average_win_rate"] - result["actor_win_rate"] >= 0.5)
    coord.take_restart("actor_rollback")  # whatever the first evaluation asked: the cases below are set by hand

    def params(module):
        return [p.detach().clone() for p in module.parameters()]
    evaluated_average = params(service.learner.actor_average)
    _train(service, actor, 14)  # the learner moves on before the evaluator asks
    short, _ = evaluator._the_actor_beside_the_average(weights, result["actor_win_rate"] + 0.49)
    assert not short["actor_rolled_back"] and coord.take_restart("actor_rollback") is None
    record, _ = evaluator._the_actor_beside_the_average(weights, result["actor_win_rate"] + 0.51)
    assert record["actor_rolled_back"] and record["delivered"] == "average"
    assert coord.take_restart("average_restart") is None  # the other request is not made
    service._talk_to_redis()
    assert service.actor_rollbacks == 1 and service.status()["actor_rollbacks"] == 1
    assert service.state_dict()["actor_rollbacks"] == 1
    assert same_weights(service.learner.actor, evaluated_average)
    assert coord.take_restart("actor_rollback") is None  # taken once
    # the evaluator's best policy reads back (`bicnet eval`, the final test): it records the run's own config
    # (a make up of session 25 lost its final test where it recorded none of the average and the rollback)
    policy, saved = load_policy(str(evaluator.best.path))
    assert saved == evaluator.cfg and saved.actor_rollback and saved.policy_average  # the config round-trips
    old = load_checkpoint(evaluator.best.path)  # as those evaluators wrote it: read back too, the same weights
    old["config"].update(policy_average=0.0)
    save_checkpoint(tmp_path / "old_best.pt", {k: v for k, v in old.items() if k not in ("format", "version")})
    again, _ = load_policy(str(tmp_path / "old_best.pt"))
    assert same_weights(again.network, params(policy.network))

    bad = co.weights_message(service.learner.actor, version=99, model="commnet")
    coord.request_restart("actor_rollback", bad)
    service._talk_to_redis()
    assert service.actor_rollbacks == 1 and "not restarting the actor from weights version 99" in caplog.text
    assert same_weights(service.learner.actor, evaluated_average)
    with pytest.raises(ValueError, match="a restart is one of"):
        coord.request_restart("critic_restart", bad)


def test_with_rollback_to_best_the_evaluator_sends_the_learner_the_best_policy_it_kept(
        tmp_path, redis_server, mlflow_uri):
    """rollback_to "best" through Redis: where the kept policy out-won the actor by the margin, and the average
    by anything, the learner's actor becomes the kept policy (sent as a plain actor's weights), counted."""
    service, actor, coord, evaluator, weights, result = _evaluated_once(tmp_path, redis_server, mlflow_uri,
                                                                        actor_rollback=0.5, rollback_to="best")
    coord.take_restart("actor_rollback")  # whatever the first evaluation asked: the case below is set by hand
    kept = {k: v.clone() for k, v in evaluator.best.weights.items()}
    evaluator.best.weights = {k: v + 0.25 for k, v in kept.items()}  # a kept policy unlike this version's
    evaluator.best.record["win_rate"] = result["actor_win_rate"] + 0.6
    _train(service, actor, 14)
    rollbacks = service.actor_rollbacks
    record, _ = evaluator._the_actor_beside_the_average(weights, result["actor_win_rate"] + 0.51)
    assert record["actor_rolled_back"] and record["rolled_back_to"] == "best"
    service._talk_to_redis()
    assert service.actor_rollbacks == rollbacks + 1
    assert same_weights(service.learner.actor, [p + 0.25 for name, p in kept.items()
                                                 if name in dict(service.learner.actor.named_parameters())])


@pytest.mark.slow(6)
def test_poisoned_batches_are_refused_by_a_real_replay_server_and_training_goes_on(tmp_path, redis_server,
                                                                                   mlflow_uri):
    """Issue 20: an actor's batch with a NaN reward reaches a real replay server (ZeroMQ on loopback)
    beside an honest actor's; the server refuses it, the learner trains on, every published version
    stays finite, and the refusals show in the learner's status and MLflow."""
    from replay.cli import spec_for_scenario
    from replay.client import RemoteReplay, ReplayAdder, ReplayRefused
    from replay.server import ReplayServer

    cfg = _cfg(tmp_path)
    spec = spec_for_scenario(cfg.scenario)
    server = ReplayServer(spec, 5_000, "tcp://127.0.0.1:*", "tcp://127.0.0.1:*").start()
    replay = RemoteReplay(server.sample_endpoint, timeout=10)
    honest = ReplayAdder(server.ingest_endpoint, actor_id=0, timeout=10)
    hostile = ReplayAdder(server.ingest_endpoint, actor_id=7, timeout=10)
    poisoned = {name: np.zeros((4, *shape), dtype) for name, (shape, dtype) in spec.fields().items()}
    poisoned["reward"][2, 1] = np.nan  # well-formed, of the scenario's shapes, and one NaN
    try:
        settings = LearnerSettings(publish_every=5, status_every=0.0, log_every=1e9)
        service = LearnerService(cfg, co.Coordinator(redis_server.url), replay, Tracker(mlflow_uri), settings)
        service.start()
        actor = ActorWorker(cfg, 0, honest, co.Coordinator(redis_server.url), heartbeat_every=0.0)
        versions = []
        for step in range(2000):
            if service.learner.updates >= 15:
                break
            actor.step()
            honest.flush(timeout=10)
            if step % 5 == 0:
                hostile.add(poisoned)
                with pytest.raises(ReplayRefused, match="'reward' holds non-finite values"):
                    hostile.flush(timeout=10)
            service.step()
            weights = service.coord.fetch_weights()
            if weights is not None and weights.version not in versions:
                versions.append(weights.version)
                assert not co.nonfinite_tensors(weights), weights.version
        assert service.learner.updates >= 15 and len(versions) >= 3 and service.learner.skipped == 0
        refused = server.stats()["refused_values.actor7"]
        assert refused >= 1 and server.stats()["refused_nonfinite"] == refused
        assert np.isfinite(server.table.oldest_first()["reward"]).all()
        time.sleep(0.3)  # the learner reads the replay's counters at most every 0.2 s
        assert service.status()["replay_refused_values"] == refused  # what its status in Redis (the live view) shows
        service.log_metrics()
        history = MlflowClient(mlflow_uri).get_metric_history(service.mlflow_run_id, "service/replay_refused_values")
        assert int(history[-1].value) == refused  # a count, which MLflow keeps as a float
    finally:
        for closable in (honest, hostile, replay):
            closable.close()
        server.stop()


def test_a_poisoned_minibatch_skips_its_update_logs_it_and_counts_it_in_mlflow(tmp_path, redis_server, mlflow_uri,
                                                                                 caplog):
    """Past the replay's checks (here: written into its memory directly), the learner's own guard: the
    update takes no step, the weights stay finite and are published, the skip is logged and counted."""
    cfg, buffer, service, actor = _setup(tmp_path, redis_server, mlflow_uri)
    _train(service, actor, 5)
    buffer.replay._storage["reward"][: len(buffer.replay)] = np.nan  # every minibatch from now on is poisoned
    for _ in range(5):
        service.step()
    assert service.learner.skipped >= 1 and service.learner.updates > 5
    assert all(torch.isfinite(p).all() for p in service.learner.actor.parameters())
    assert service.publish() and not co.nonfinite_tensors(service.coord.fetch_weights())
    assert any("skipped: its minibatch gave a non-finite loss" in r.getMessage() for r in caplog.records)
    service.log_metrics()
    history = MlflowClient(mlflow_uri).get_metric_history(service.mlflow_run_id, "service/skipped_updates")
    assert int(history[-1].value) == service.learner.skipped  # a count, which MLflow keeps as a float


def test_the_tracker_waits_for_a_tracking_server_that_is_still_starting(caplog):
    """``bicnet up`` starts the learner beside the MLflow server: the learner waits for its health check."""
    import http.server
    import threading
    import time

    from control.supervisor import free_port

    class Health(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (the name http.server calls)
            self.send_response(200 if self.path == "/health" else 404)
            self.end_headers()

        def log_message(self, *args):
            pass

    caplog.set_level("INFO", logger="bicnet.tracking")
    port = free_port()
    tracker = Tracker(f"http://127.0.0.1:{port}")
    with pytest.raises(ConnectionError, match=rf"MLflow at http://127.0.0.1:{port} did not answer"):
        tracker.wait_for_server(timeout=0.3)  # nobody listens yet

    server = None

    def start_late():
        nonlocal server
        time.sleep(1.0)
        server = http.server.HTTPServer(("127.0.0.1", port), Health)
        server.serve_forever()

    threading.Thread(target=start_late, daemon=True).start()
    started = time.monotonic()
    try:
        tracker.wait_for_server(timeout=30)
        assert time.monotonic() - started >= 0.9  # it did wait for the server to come up
        assert f"waiting for MLflow at http://127.0.0.1:{port}" in caplog.text
    finally:
        while server is None:
            time.sleep(0.05)
        server.shutdown()
