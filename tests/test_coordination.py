"""control.coordination against a real redis-server: metadata, weights, registry, streams, outages."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest
import torch

import proto
from control import coordination as co
from control import process


def _meta(run_id="r1"):
    return proto.RunMetadata(run_id=run_id, scenario="3m_vs_1sz", model="bicnet", config={"scenario": "3m_vs_1sz"},
                             mlflow_run_id="m1")


def _weights(version, value=1.0):
    return proto.Weights(version=version, model="bicnet", tensors={"w": np.full((2, 3), value, np.float32)})


def _until(predicate, timeout=10.0):
    """Poll ``predicate`` until it is true (its value) or ``timeout`` passes (AssertionError)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"condition not met within {timeout} s")


def test_run_metadata_round_trip_and_waiting_for_it(redis_server):
    coord = co.Coordinator(redis_server.url)
    assert coord.run_metadata() is None
    stop = threading.Event()
    threading.Timer(0.3, lambda: coord.publish_run(_meta())).start()
    got = coord.wait_run_metadata(stop, poll=0.05)
    assert got == _meta()
    stop.set()
    assert co.Coordinator(redis_server.url, namespace="other:").wait_run_metadata(stop) is None  # stop wins


def test_namespaces_keep_runs_apart(redis_server):
    a, b = co.Coordinator(redis_server.url, namespace="a:"), co.Coordinator(redis_server.url, namespace="b:")
    a.publish_run(_meta("run-a"))
    assert b.run_metadata() is None and a.run_metadata().run_id == "run-a"


def test_weights_publish_fetch_and_notification(redis_server):
    coord = co.Coordinator(redis_server.url)
    watcher = coord.watch_weights()
    assert watcher.poll() is None and coord.fetch_weights() is None and coord.weights_info() is None
    coord.publish_weights(_weights(0), env_steps=10, updates=0)
    coord.publish_weights(_weights(1, 2.0), env_steps=20, updates=5)
    assert _until(watcher.poll) == 1  # the newest of the two announcements
    assert watcher.poll() is None  # nothing new since
    got = coord.fetch_weights()
    assert got.version == 1 and np.array_equal(got.tensors["w"], np.full((2, 3), 2.0, np.float32))
    info = coord.weights_info()
    assert (info["version"], info["env_steps"], info["updates"]) == (1, 20, 5)


def test_watcher_survives_a_redis_crash_and_reads_what_it_missed(redis_server, caplog):
    coord = co.Coordinator(redis_server.url, timeout=1.0)
    watcher = coord.watch_weights()
    watcher.backoff.initial = 0.01
    assert watcher.poll() is None
    redis_server.kill()
    with caplog.at_level(logging.WARNING):
        assert watcher.poll() is None and watcher.backoff.down
        redis_server.start()  # back, empty
        coord.publish_weights(_weights(7), env_steps=1, updates=1)  # announced while we were not subscribed
        assert _until(watcher.poll) == 7  # read from the stored version after resubscribing
    assert sum("unreachable" in r.message for r in caplog.records) == 1
    assert sum("reachable again" in r.message for r in caplog.records) == 1


def test_heartbeats_register_actors_and_expire(redis_server):
    coord = co.Coordinator(redis_server.url)
    beat = proto.Heartbeat(actor_id=3, pid=123, env_steps=40, weights_version=2, time=time.time())
    coord.heartbeat(beat, ttl=0.3)
    coord.heartbeat(proto.Heartbeat(actor_id=5, pid=124, env_steps=0, weights_version=0, time=0.0), ttl=60)
    assert sorted(coord.actors()) == [3, 5] and coord.actors()[3] == beat
    _until(lambda: sorted(coord.actors()) == [5])  # actor 3 stopped beating: gone by itself


def test_episode_stream_is_read_once_in_order(redis_server):
    coord = co.Coordinator(redis_server.url)
    results = [proto.EpisodeResult(actor_id=i % 2, won=i % 3 == 0, return_=float(i), length=10 + i,
                                   weights_version=1, env_steps=8 * i) for i in range(5)]
    coord.report_episodes(results[:3])
    first, cursor = coord.read_episodes()
    coord.report_episodes(results[3:])
    second, cursor = coord.read_episodes(cursor)
    assert first + second == results
    assert coord.read_episodes(cursor)[0] == []


def test_evaluations_and_status(redis_server):
    coord = co.Coordinator(redis_server.url)
    coord.report_eval(version=4, env_steps=1000, win_rate=0.25, episodes=100, gif="/x.gif")
    evals, _ = coord.read_evals()
    assert evals == [{"version": 4, "env_steps": 1000, "win_rate": 0.25, "episodes": 100, "gif": "/x.gif"}]
    assert coord.learner_state() is None
    coord.set_status({"state": "running", "env_steps": 12, "eval_win_rate": None, "ok": True})
    assert coord.status() == {"state": "running", "env_steps": "12", "eval_win_rate": "", "ok": "1"}
    assert coord.learner_state() == "running"


def test_a_value_that_is_not_a_message_is_refused(redis_server):
    coord = co.Coordinator(redis_server.url)
    coord.redis.set(coord.key("weights"), b"\x93garbage")
    with pytest.raises(proto.ProtocolError, match="not"):
        coord.fetch_weights()
    coord.publish_run(_meta())
    coord.redis.set(coord.key("weights"), coord.redis.get(coord.key("run")))  # a message, of the wrong kind
    with pytest.raises(proto.ProtocolError, match="unexpected message type 'RunMetadata'"):
        coord.fetch_weights()


def test_weights_of_a_network_round_trip_and_refusals():
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    msg = co.weights_message(net, version=3, model="bicnet")
    assert msg.version == 3 and set(msg.tensors) == set(net.state_dict())
    other = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    co.load_weights(other, proto.decode(proto.encode_bytes(msg), expect=proto.Weights), model="bicnet")
    for a, b in zip(net.parameters(), other.parameters(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="of model 'bicnet', this process runs 'commnet'"):
        co.load_weights(other, msg, model="commnet")
    with pytest.raises(ValueError, match="do not fit"):
        co.load_weights(torch.nn.Linear(3, 5), msg, model="bicnet")
    assert co.nonfinite_tensors(msg) == []
    msg.tensors["1.bias"][0] = np.nan
    assert co.nonfinite_tensors(msg) == ["1.bias"]


def test_weights_carry_the_policy_average_which_only_the_delivered_load_takes():
    def net(fill: float):
        module = torch.nn.Linear(3, 2)
        with torch.no_grad():
            for p in module.parameters():
                p.fill_(fill)
        return module
    msg = proto.decode(proto.encode_bytes(co.weights_message(net(1.0), version=1, model="bicnet", average=net(2.0))),
                       expect=proto.Weights)
    assert set(msg.tensors) == {"weight", "bias", "average.weight", "average.bias"}
    explorer, evaluator = net(0.0), net(0.0)
    co.load_weights(explorer, msg, model="bicnet")  # actors explore with the actor itself
    co.load_weights(evaluator, msg, model="bicnet", delivered=True)  # the evaluator plays the average
    assert float(explorer.weight.detach()[0, 0]) == 1.0 and float(evaluator.weight.detach()[0, 0]) == 2.0
    plain = co.weights_message(net(1.0), version=2, model="bicnet")
    co.load_weights(evaluator, plain, model="bicnet", delivered=True)  # no average: the actor is the policy
    assert float(evaluator.weight.detach()[0, 0]) == 1.0


def test_backoff_doubles_up_to_the_cap_and_logs_each_outage_once(caplog):
    now = [0.0]
    backoff = process.Backoff("thing", initial=0.5, max_delay=2.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING):
        delays = []
        for _ in range(5):
            assert backoff.ready()
            backoff.failed(ConnectionError("refused"))
            assert not backoff.ready()
            delays.append(backoff.delay)
            now[0] += backoff.delay
        backoff.succeeded()
        backoff.failed(ConnectionError("again"))
    assert delays == [0.5, 1.0, 2.0, 2.0, 2.0]
    assert backoff.delay == 0.5 and backoff.outages == 2
    messages = [r.message for r in caplog.records]
    assert sum("unreachable" in m for m in messages) == 2 and sum("reachable again after 5" in m for m in messages) == 1


@pytest.mark.parametrize("url, shown", [
    ("redis://:s3cr%2Ft@10.0.0.5:6379/0", "redis://:***@10.0.0.5:6379/0"),
    ("redis://bicnet:pw@redis:6379/1", "redis://bicnet:***@redis:6379/1"),
    ("redis://127.0.0.1:6379/0", "redis://127.0.0.1:6379/0"),
])
def test_a_urls_password_is_never_shown(url, shown):
    assert co.redact(url) == shown
    assert co.Coordinator(url).url == shown  # what its back-off log lines name


def test_a_password_put_into_a_url_round_trips_through_redis_py(redis_server):
    url = co.with_password(redis_server.url.replace(f":{redis_server.password}@", ""), redis_server.password)
    assert url == redis_server.url and co.Coordinator(url).ping()


def test_a_service_takes_redis_password_from_a_file(redis_server, tmp_path):
    """Compose and Kubernetes mount the password as a secret file; the URL itself carries none."""
    import argparse

    parser = argparse.ArgumentParser()
    co.add_redis_flag(parser)
    bare = redis_server.url.replace(f":{redis_server.password}@", "")
    secret = tmp_path / "redis_password"
    secret.write_text(redis_server.password + "\n")
    args = parser.parse_args(["--redis-url", bare, "--redis-password-file", str(secret)])
    assert co.Coordinator(co.redis_url(args)).ping()
    secret.write_text("")
    with pytest.raises(ValueError, match="is empty"):
        co.redis_url(args)
    with pytest.raises(ValueError, match="No such file"):
        co.redis_url(parser.parse_args(["--redis-password-file", str(tmp_path / "none")]))
