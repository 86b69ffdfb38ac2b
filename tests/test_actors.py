"""actors: the noise spread, one exploring step, an actor run serially against a real redis-server."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from waiting import until

import proto
from actors.actor import ActorWorker, noise_scale
from bicnet import config as cfgmod
from bicnet.agent import build_env
from bicnet.exploration import explore
from bicnet.noise import OUNoise
from bicnet.replay_buffer import UniformReplay
from control import coordination as co
from proto.transitions import ReplaySpec, check_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# one-step entries: the tests count what is sent by the env step (test_nstep.py has actors with n-step ones)
CFG = cfgmod.from_dict({"scenario": "3m_vs_1sz", "num_envs": 4, "max_steps": 12, "hidden": 16, "seed": 3, "n_step": 1})


class BufferAdder:
    """The in-process adder: an actor run serially in one process feeds a local buffer."""

    def __init__(self, env):
        self.replay = UniformReplay(10_000, ReplaySpec(env.n_agents, env.obs_dim, env.action_space.size))

    def add(self, batch):
        self.replay.insert(batch)


def _actor(coord=None, **kw):
    env = build_env(CFG, 1, seed=0, stochastic_attack=False)
    return ActorWorker(CFG, kw.pop("actor_id", 0), BufferAdder(env), coord, **kw)


def test_noise_spread_runs_from_full_sigma_down_to_the_spread():
    scales = [noise_scale(i, 5, 0.2) for i in range(5)]
    assert scales[0] == 1.0 and scales[-1] == pytest.approx(0.2)
    assert all(a > b for a, b in zip(scales, scales[1:], strict=False))  # geometric, decreasing
    assert noise_scale(0, 1, 0.2) == 1.0
    with pytest.raises(ValueError, match="outside 0..3"):
        noise_scale(4, 4, 0.2)
    with pytest.raises(ValueError, match="spread"):
        noise_scale(0, 2, 0.0)


def test_by_default_every_actor_explores_at_the_runs_full_sigma():
    """As the serial trainer does (docs/training.md, hypothesis 16: with a spread of 0.2, `make up` ended on
    a winning policy on 0 of 5 runs, without it on 5 of 5)."""
    from actors.service import ActorSettings

    spread = ActorSettings().noise_spread
    assert [noise_scale(i, 4, spread) for i in range(4)] == [1.0] * 4
    assert _actor(actor_id=2, num_actors=3).noise_factor == 1.0


def test_explore_returns_a_transition_batch_that_fits_the_replay():
    env = build_env(CFG, 4, seed=0, stochastic_attack=True)
    space = env.action_space
    noise = OUNoise((4, env.n_agents, space.size), theta=0.15, sigma=5.0, seed=0)  # huge: clipping must hold
    obs, alive = env.observe(), env.alive
    for _ in range(15):  # past max_steps: some combats end and restart
        r, batch, greedy = explore(env, lambda o, m: np.zeros((4, env.n_agents, space.size), np.float32), noise,
                                   obs, alive)
        assert (greedy == 0).all()  # what the noise was added to
        assert check_batch(batch, ReplaySpec(env.n_agents, env.obs_dim, space.size)) == 4
        assert (batch["action"] >= space.low).all() and (batch["action"] <= space.high).all()
        assert batch["obs"] is obs and np.array_equal(batch["next_obs"], r.next_obs)
        assert not (batch["done"] & r.truncated).any()  # truncation is not termination: the critic bootstraps
        if r.done.any():
            assert (noise.x[r.done] == 0).all()  # finished combats restart their noise at mu
        obs, alive = r.obs, r.alive


@pytest.mark.slow(6)
def test_actor_waits_for_weights_then_picks_up_each_new_version_and_reports(redis_server):
    coord = co.Coordinator(redis_server.url)
    actor = _actor(coord, actor_id=1, num_actors=3, heartbeat_every=0.0, noise_spread=0.2)
    import threading

    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    assert not actor.wait_for_weights(stop, poll=0.05)  # nothing published: it waits until stopped
    assert coord.actors()[1].weights_version == -1  # registered while waiting
    source = _actor().policy.network
    coord.publish_weights(co.weights_message(source, version=0, model="bicnet"), env_steps=0, updates=0)
    assert actor.wait_for_weights(threading.Event()) and actor.weights_version == 0
    for a, b in zip(actor.policy.network.parameters(), source.parameters(), strict=True):
        assert torch.equal(a, b)
    actor.step()
    assert len(actor.adder.replay) == CFG.num_envs and actor.env_steps == CFG.num_envs

    with torch.no_grad():
        for p in source.parameters():
            p.add_(0.5)
    coord.publish_weights(co.weights_message(source, version=1, model="bicnet"), env_steps=4, updates=20)
    deadline = time.monotonic() + 10
    while actor.weights_version != 1 and time.monotonic() < deadline:
        actor.step()  # the new version is loaded between steps
    assert actor.weights_version == 1
    for a, b in zip(actor.policy.network.parameters(), source.parameters(), strict=True):
        assert torch.equal(a, b)

    while actor.episodes < CFG.num_envs:
        actor.step()
    episodes, _ = coord.read_episodes()
    assert len(episodes) == actor.episodes and {e.actor_id for e in episodes} == {1}
    assert sum(e.length for e in episodes) <= actor.env_steps
    assert all(1 <= e.length <= CFG.max_steps for e in episodes) and {e.weights_version for e in episodes} <= {0, 1}
    beat = coord.actors()[1]
    assert beat.env_steps == actor.env_steps and beat.weights_version == 1
    assert actor.noise_factor == pytest.approx(noise_scale(1, 3, 0.2))
    assert actor.sigma() <= CFG.ou_sigma * actor.noise_factor


def test_actors_have_their_own_seeds_and_stop_when_the_run_is_finished(redis_server):
    coord = co.Coordinator(redis_server.url)
    a, b = (_actor(coord, actor_id=i, num_actors=2, heartbeat_every=0.0) for i in (0, 1))
    assert a.seed != b.seed and not np.array_equal(a.explorer.obs, b.explorer.obs)
    a.step()
    assert not a.stopped
    coord.set_status({"state": "finished"})
    a.step()
    assert a.stopped


def test_actor_keeps_acting_through_a_redis_crash_and_reports_afterwards(redis_server):
    coord = co.Coordinator(redis_server.url, timeout=1.0)
    actor = _actor(coord, actor_id=2, num_actors=3, heartbeat_every=0.0)
    actor.redis_backoff.initial = actor.redis_backoff.max_delay = 0.05
    actor.watcher.backoff.initial = actor.watcher.backoff.max_delay = 0.05
    actor.step()
    redis_server.kill()
    for _ in range(20):  # > max_steps: episodes finish while Redis is gone
        actor.step()
    assert len(actor.adder.replay) == 21 * CFG.num_envs  # the transitions kept flowing
    assert actor.redis_backoff.down and len(actor.pending) == actor.episodes > 0
    redis_server.start()  # back, and empty
    coord.publish_weights(co.weights_message(_actor().policy.network, version=5, model="bicnet"), env_steps=0,
                          updates=0)
    deadline = time.monotonic() + 10
    while (actor.pending or actor.weights_version != 5) and time.monotonic() < deadline:
        time.sleep(0.05)
        actor.step()
    assert not actor.pending and not actor.redis_backoff.down and actor.weights_version == 5
    episodes, _ = coord.read_episodes()
    assert len(episodes) == actor.episodes  # none lost: queued during the outage, sent after it
    assert 2 in coord.actors()


def test_weights_of_another_model_are_refused_with_a_clear_error(redis_server):
    coord = co.Coordinator(redis_server.url)
    actor = _actor(coord)
    wrong = proto.Weights(version=0, model="commnet", tensors={"w": np.zeros(2, np.float32)})
    coord.publish_weights(wrong, env_steps=0, updates=0)
    with pytest.raises(ValueError, match="of model 'commnet', this process runs 'bicnet'"):
        actor.step()


def test_bad_flags_are_refused_with_a_clear_message(capsys):
    from bicnet.cli import main

    assert main(["actors", "--num-actors", "0"]) == 2
    assert "--num-actors must be at least 1, got 0" in capsys.readouterr().err
    assert main(["actors", "--heartbeat-ttl", "1", "--heartbeat-every", "2"]) == 2
    assert "--heartbeat-ttl (1.0) must be longer than --heartbeat-every (2.0)" in capsys.readouterr().err
    assert main(["actors", "--chunk-kb", "-1"]) == 2
    assert "--chunk-kb and --chunk-delay must be non-negative" in capsys.readouterr().err
    assert main(["learner", "--publish-every", "0"]) == 2
    assert "--publish-every must be at least 1" in capsys.readouterr().err
    assert main(["evaluator", "--every", "0"]) == 2
    assert "--every must be at least 1" in capsys.readouterr().err
    import torch

    if not torch.cuda.is_available():
        assert main(["learner", "--device", "cuda"]) == 2
        assert "bicnet learner: error: device 'cuda': this torch" in capsys.readouterr().err


def test_actor_waits_out_a_replay_server_restart_and_loses_no_batch(caplog):
    import threading

    from control.supervisor import free_port
    from replay.client import ReplayAdder
    from replay.server import ReplayServer

    ingest, sample = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    spec = ReplaySpec(3, 227, 3)
    server = ReplayServer(spec, 1_000, ingest, sample).start()
    adder = ReplayAdder(ingest, 0, timeout=0.5)
    actor = ActorWorker(CFG, 0, adder, stop=threading.Event())
    try:
        actor.step()
        adder.flush(10)
        server.stop()
        steps = adder.credit + 10  # past the send window: the adder must block
        done = threading.Thread(target=lambda: [actor.step() for _ in range(steps)])
        done.start()
        deadline = time.monotonic() + 30
        while not actor.replay_backoff.down and time.monotonic() < deadline:
            time.sleep(0.05)
        assert actor.replay_backoff.down and done.is_alive()  # blocked, retrying: not dropping
        server = ReplayServer(spec, 1_000, ingest, sample).start()  # back, empty, same address
        done.join(60)
        assert not done.is_alive() and not actor.replay_backoff.down
        adder.flush(30)
        assert server.stats()["inserted"] == steps * CFG.num_envs  # every batch sent after the crash arrived
        assert "replay server not taking batches (TimeoutError: waited" in caplog.text
        assert "replay server taking batches again" in caplog.text
    finally:
        actor.stop.set()
        adder.close()
        server.stop()


def test_an_actor_held_by_the_replay_server_keeps_beating_and_takes_up_new_weights(redis_server):
    """Blocked in its add (here: no server yet; the rate limiter holds an actor the same way), the actor
    stays in the registry past the heartbeat's time to live and loads a version published meanwhile."""
    import threading

    from control.supervisor import free_port
    from replay.client import ReplayAdder
    from replay.server import ReplayServer

    coord = co.Coordinator(redis_server.url)
    source = _actor().policy.network
    coord.publish_weights(co.weights_message(source, version=0, model="bicnet"), env_steps=0, updates=0)
    ingest, sample = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    adder = ReplayAdder(ingest, 0, timeout=0.3)
    actor = ActorWorker(CFG, 0, adder, coord, heartbeat_every=0.2, heartbeat_ttl=1.0, stop=threading.Event())
    server = None
    try:
        assert actor.wait_for_weights(threading.Event()) and actor.weights_version == 0
        steps = adder.credit + 2  # past the send window: the adder blocks
        done = threading.Thread(target=lambda: [actor.step() for _ in range(steps)])
        done.start()
        until(lambda: actor.replay_backoff.down, "the actor blocked in its add", 30)
        coord.publish_weights(co.weights_message(source, version=1, model="bicnet"), env_steps=8, updates=4)
        until(lambda: actor.weights_version == 1, "version 1 loaded while held", 10)
        time.sleep(1.5)  # longer than the heartbeat's time to live
        assert done.is_alive() and 0 in coord.actors()  # still held, still registered
        server = ReplayServer(ReplaySpec(3, 227, 3), 1_000, ingest, sample).start()
        done.join(60)
        assert not done.is_alive()
    finally:
        actor.stop.set()
        adder.close()
        if server is not None:
            server.stop()


def test_an_actor_sends_chunks_of_several_steps_and_hands_over_the_rest_at_close():
    from control.supervisor import free_port
    from replay.client import ReplayAdder
    from replay.server import ReplayServer

    spec = ReplaySpec(3, 227, 3)
    server = ReplayServer(spec, 1_000, f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}").start()
    step_bytes = CFG.num_envs * sum(int(np.prod(shape)) * dtype.itemsize for shape, dtype in spec.fields().values())
    adder = ReplayAdder(server.ingest_endpoint, 0, timeout=10, chunk_bytes=3 * step_bytes, max_delay=60)
    actor = ActorWorker(CFG, 0, adder)
    try:
        for _ in range(10):
            actor.step()
        assert adder.held == CFG.num_envs  # 3 chunks of 3 steps went out, the 10th step waits for company
        actor.close()  # ... and is handed over here
        deadline = time.monotonic() + 10
        while server.stats()["inserted"] < 10 * CFG.num_envs and time.monotonic() < deadline:
            time.sleep(0.01)
        info = server.stats()
        assert info["inserted"] == 10 * CFG.num_envs and info["batches"] == 4
    finally:
        server.stop()


def test_a_malformed_environment_variable_is_named_like_a_flag(monkeypatch, capsys):
    from bicnet.cli import main

    monkeypatch.setenv("NUM_ACTORS", "four")
    with pytest.raises(SystemExit):
        main(["actors"])
    assert "--num-actors: invalid int value: 'four'" in capsys.readouterr().err
