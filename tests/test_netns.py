"""Across machines, simulated here (issue 20): the actors in a network namespace of their own, joined
to Redis and the replay server by a veth pair; 50 ms of delay each way, then the link cut for 6 s
(longer than the actors' heartbeat TTL of 5 s) and restored.

The delay: ``tc netem`` where the kernel has it (with 2 % loss); this machine's kernel has no netem
("Specified qdisc kind is unknown"), so there the actors' connections go through a proxy on the
host's end of the veth that holds every chunk 50 ms in each direction (loss cannot be made above
TCP, which would resend it anyway). The cut is the veth going down, either way.

The promises: the actors keep sending through the delay and reconnect after the cut; the replay
server's gaps close (every batch the cut held back is resent) and resends are counted as duplicates,
not stored twice; the learner trains on and its weights reach the actors. The figures (weight
broadcast latency under delay, time to the first batch after the link is back, gaps, duplicates)
are printed for docs/service.md. Only the namespace and addresses the test made itself; all of it is
removed at the end, even when the test fails. Needs root and ``ip netns`` (skipped without).
"""

from __future__ import annotations

import asyncio
import os
import secrets
import shutil
import statistics
import subprocess
import sys
import threading
import time

import pytest
import waiting

from control import coordination as co
from control.keys import client_keys, init_keys
from control.supervisor import Service, Supervisor, free_port, redis_service
from experiments.bench_system import broadcast_latencies
from replay.client import RemoteReplay

pytestmark = pytest.mark.slow(70)

WAIT = 120.0
CUT_S = 6.0  # the link is down longer than the actors' heartbeat TTL (5 s): they drop out and come back
TRAIN_FLAGS = ["--scenario", "3m_vs_1sz", "--hidden", "16", "--num-envs", "4", "--max-steps", "30",
               "--batch-size", "32", "--learning-starts", "64", "--total-steps", "10000000",
               "--checkpoint-every", "100000", "--eval-episodes", "4", "--test-episodes", "4", "--seed", "7"]


def _run(*argv: str) -> None:
    subprocess.run(argv, check=True, capture_output=True, timeout=30)


class Namespace:
    """A network namespace joined to this one by a veth pair: ``host_ip`` here, ``ns_ip`` inside."""

    def __init__(self):
        tag = secrets.token_hex(3)
        self.name, self.host_if, self.ns_if = f"bicnet-{tag}", f"bnh{tag}", f"bnn{tag}"
        subnet = int(tag[:2], 16)  # 10.231.X.0/30: a subnet of the test's own, nothing else's
        self.host_ip, self.ns_ip = f"10.231.{subnet}.1", f"10.231.{subnet}.2"

    def create(self) -> Namespace:
        _run("ip", "netns", "add", self.name)
        _run("ip", "link", "add", self.host_if, "type", "veth", "peer", "name", self.ns_if)
        _run("ip", "link", "set", self.ns_if, "netns", self.name)
        _run("ip", "addr", "add", f"{self.host_ip}/30", "dev", self.host_if)
        _run("ip", "link", "set", self.host_if, "up")
        self.inside("ip", "addr", "add", f"{self.ns_ip}/30", "dev", self.ns_if)
        self.inside("ip", "link", "set", self.ns_if, "up")
        self.inside("ip", "link", "set", "lo", "up")
        return self

    def inside(self, *argv: str) -> None:
        _run("ip", "netns", "exec", self.name, *argv)

    def netem(self, *spec: str) -> None:
        """The same netem on both ends (each delays what it sends)."""
        _run("tc", "qdisc", "replace", "dev", self.host_if, "root", "netem", *spec)
        self.inside("tc", "qdisc", "replace", "dev", self.ns_if, "root", "netem", *spec)

    def link(self, up: bool) -> None:
        _run("ip", "link", "set", self.host_if, "up" if up else "down")

    def remove(self) -> None:
        subprocess.run(["ip", "netns", "del", self.name], capture_output=True, timeout=30)  # takes its veth end along
        subprocess.run(["ip", "link", "del", self.host_if], capture_output=True, timeout=30)


class DelayProxy:
    """TCP from ``listen`` (host, port) to ``upstream``, every chunk held ``delay`` seconds each way, in order."""

    def __init__(self, listen: tuple[str, int], upstream: tuple[str, int], delay: float):
        self.listen, self.upstream, self.delay = listen, upstream, delay
        self.loop = asyncio.new_event_loop()
        ready = threading.Event()
        threading.Thread(target=self._run, args=(ready,), daemon=True).start()
        ready.wait(10)

    def _run(self, ready: threading.Event) -> None:
        asyncio.set_event_loop(self.loop)
        self.server = self.loop.run_until_complete(asyncio.start_server(self._connect, *self.listen))
        ready.set()
        self.loop.run_forever()

    async def _connect(self, reader, writer) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.upstream)
        except OSError:
            writer.close()
            return
        await asyncio.gather(self._pump(reader, up_writer), self._pump(up_reader, writer), return_exceptions=True)

    async def _pump(self, reader, writer) -> None:
        queue: asyncio.Queue = asyncio.Queue()

        async def deliver():
            while (item := await queue.get()) is not None:
                due, data = item
                await asyncio.sleep(max(0.0, due - self.loop.time()))
                writer.write(data)
                await writer.drain()
            writer.close()

        sender = asyncio.ensure_future(deliver())
        try:
            while data := await reader.read(1 << 16):
                queue.put_nowait((self.loop.time() + self.delay, data))
        finally:
            queue.put_nowait(None)
            await sender

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.server.close)
        self.loop.call_soon_threadsafe(self.loop.stop)


def _netem_here() -> bool:
    probe = Namespace()
    try:
        probe.create()
        probe.netem("delay", "1ms")
        return True
    except subprocess.CalledProcessError:
        return False
    finally:
        probe.remove()


def _usable() -> str | None:
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("tc") is None:
        return "needs root, ip and tc"
    probe = Namespace()
    try:
        probe.create()
    except (subprocess.CalledProcessError, OSError) as err:
        return f"network namespaces unavailable here: {err}"
    finally:
        probe.remove()
    return None


def _actors_follow(coord: co.Coordinator, version: int) -> bool:
    # the cut outlasts the heartbeat's TTL: until the actor's next heartbeat, no actor is listed at all
    actors = coord.actors().values()
    return bool(actors) and min(b.weights_version for b in actors) > version


def until(predicate, what: str, sup: Supervisor, timeout: float = WAIT):
    return waiting.until(predicate, what, timeout, check=sup.check, logs=lambda: waiting.service_logs(sup))


@pytest.mark.skipif(bool(reason := _usable()), reason=reason or "")
def test_actors_behind_a_slow_lossy_link_that_is_cut_reconnect_and_nothing_is_stored_twice(tmp_path):
    netem = _netem_here()
    ns = Namespace().create()
    sup = Supervisor(tmp_path / "logs", max_restarts=0, echo=lambda line: None)
    proxies: list[DelayProxy] = []
    try:
        keys = init_keys(tmp_path / "keys")
        redis_port, ingest_port = free_port(), free_port()
        redis, url = redis_service(tmp_path / "redis", port=redis_port, password=secrets.token_urlsafe(16))
        ingest, sample = f"tcp://127.0.0.1:{ingest_port}", f"tcp://127.0.0.1:{free_port()}"
        # what the actors reach: the host's end of the veth, delayed by a proxy there where netem is missing
        remote = {}
        for name, port in (("redis", redis_port), ("ingest", ingest_port)):
            remote[name] = free_port()
            proxies.append(DelayProxy((ns.host_ip, remote[name]), ("127.0.0.1", port), 0.0 if netem else 0.05))
        env = {"BICNET_CURVE_DIR": str(keys), "BICNET_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1",
               "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}", "BICNET_RUN_DIR": str(tmp_path / "run")}
        sup.start(redis)
        bicnet = [sys.executable, "-m", "bicnet.cli"]
        sup.start(Service("replay", [*bicnet, "replay", "--scenario", "3m_vs_1sz", "--capacity", "20000",
                                     "--ingest", ingest, "--sample", sample], env=env,
                          ready_line="replay server ready", ready_timeout=WAIT), wait=False)
        sup.start(Service("learner", [*bicnet, "learner", *TRAIN_FLAGS, "--publish-every", "5",
                                      "--replay-sample", sample], env={**env, "BICNET_REDIS_URL": url},
                          ready_line="learner ready", ready_timeout=WAIT), wait=False)
        remote_url = url.replace(f"127.0.0.1:{redis_port}", f"{ns.host_ip}:{remote['redis']}")
        sup.start(Service("actors", ["ip", "netns", "exec", ns.name, *bicnet, "actors", "--num-actors", "1",
                                     "--replay-ingest", f"tcp://{ns.host_ip}:{remote['ingest']}",
                                     "--heartbeat-every", "0.2", "--heartbeat-ttl", "5"],
                          env={**env, "BICNET_REDIS_URL": remote_url}, ready_line="actors ready",
                          ready_timeout=WAIT), wait=False)
        for name in ("replay", "learner", "actors"):
            sup.wait_ready(name)
        coord = co.Coordinator(url, timeout=2.0)
        with RemoteReplay(sample, timeout=30, curve=client_keys(keys)) as replay:
            stats = replay.stats
            until(lambda: coord.weights_version() >= 2 and stats()["inserted"] > 200, "training under way", sup)

            if netem:
                ns.netem("delay", "50ms", "loss", "2%")  # 100 ms round trip, lost packets resent by TCP
            before = stats()["inserted"]
            latencies = broadcast_latencies(coord, 6.0)
            assert stats()["inserted"] > before, "nothing came through the slow link"
            assert latencies, "no weights version reached the actor under delay"

            ns.link(False)
            time.sleep(CUT_S)
            cut = stats()
            ns.link(True)
            back = time.monotonic()
            until(lambda: stats()["inserted"] > cut["inserted"], "a batch after the link is back", sup)
            reconnect_s = time.monotonic() - back
            version = coord.weights_version()
            until(lambda: stats()["gaps"] == 0 and coord.weights_version() > version + 1
                  and _actors_follow(coord, version),
                  "the gaps closed, the learner publishing and the actor following", sup)
            final = stats()
        counts = {k: final[k] for k in ("inserted", "batches", "numbered", "gaps", "duplicates", "late", "refused")}
        print(f"\nnetns fault test ({'netem, 2 % loss' if netem else 'delay proxy'}): weights broadcast latency "
              f"under 50 ms delay each way: median "
              f"{1000 * statistics.median(latencies):.0f} ms, max {1000 * max(latencies):.0f} ms over "
              f"{len(latencies)} versions; first batch {reconnect_s:.1f} s after the {CUT_S:.0f} s cut ended; {counts}")
        assert final["refused"] == 0 and final["gaps"] == 0
        # nothing stored twice, nothing lost: with no gap left, every batch the actor numbered is stored once
        assert final["batches"] == final["numbered"] > 0 and final["inserted"] == final["size"]
    finally:
        sup.stop_all()
        for proxy in proxies:
            proxy.close()
        ns.remove()
