"""control.supervisor: real child processes, a real redis-server."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import redis

from control.supervisor import Service, ServiceError, Supervisor, free_port, redis_service


def _python(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


SERVER = """
    import signal, sys, time
    def bye(*_):
        print("stopping cleanly", flush=True)
        sys.exit(0)
    signal.signal(signal.SIGTERM, bye)
    time.sleep(0.3)
    print("worker ready", flush=True)
    while True:
        time.sleep(0.05)
"""


def test_start_waits_for_the_ready_line_and_stop_sends_sigterm(tmp_path):
    sup = Supervisor(tmp_path / "logs")
    process = sup.start(Service("worker", _python(SERVER), ready_line="worker ready", ready_timeout=30))
    assert process.poll() is None and sup.ready("worker")
    assert "worker ready" in sup.log_tail("worker")
    assert sup.stop_all() == {"worker": 0}  # exit code 0: it handled SIGTERM
    assert "stopping cleanly" in (tmp_path / "logs" / "worker.log").read_text()


def test_a_service_that_ignores_sigterm_is_killed(tmp_path):
    stubborn = ("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                "print('up', flush=True); time.sleep(60)")
    sup = Supervisor(tmp_path / "logs", echo=lambda _: None)
    sup.start(Service("stubborn", _python(stubborn), ready_line="up", stop_timeout=0.5))
    assert sup.stop("stubborn") == -signal.SIGKILL


def test_a_service_that_exits_before_ready_is_reported_with_its_log(tmp_path):
    sup = Supervisor(tmp_path / "logs")
    with pytest.raises(ServiceError, match=r"broken exited with code 3 before it was ready(.|\n)*bad config"):
        sup.start(Service("broken", _python("print('bad config'); raise SystemExit(3)"), ready_line="ready"))


def test_a_service_that_never_gets_ready_times_out(tmp_path):
    sup = Supervisor(tmp_path / "logs")
    with pytest.raises(ServiceError, match="slow was not ready after 1 s"):
        sup.start(Service("slow", _python("import time; time.sleep(30)"), ready_line="ready", ready_timeout=1))
    sup.stop_all()


def test_check_restarts_a_killed_service_until_max_restarts(tmp_path):
    messages = []
    sup = Supervisor(tmp_path / "logs", max_restarts=1, echo=messages.append)
    first = sup.start(Service("worker", _python(SERVER), ready_line="worker ready"))
    assert sup.check() == []
    first.send_signal(signal.SIGKILL)
    first.wait()
    assert sup.check() == ["worker"]
    assert sup.alive("worker") and sup.running["worker"].process.pid != first.pid
    assert "worker exited with code -9; restarting it" in messages[0]
    sup.running["worker"].process.kill()
    sup.running["worker"].process.wait()
    with pytest.raises(ServiceError, match="restarted 1 times already"):
        sup.check()
    sup.stop_all()


@pytest.mark.slow(5)
def test_a_service_that_ran_stable_after_seconds_starts_a_fresh_restart_count(tmp_path):
    sup = Supervisor(tmp_path / "logs", max_restarts=1, stable_after=1.0, echo=lambda _: None)
    sup.start(Service("worker", _python(SERVER), ready_line="worker ready"))
    for _ in range(3):  # three crashes, each after a stable second: never "restarted 1 times already"
        time.sleep(1.2)
        sup.running["worker"].process.kill()
        sup.running["worker"].process.wait()
        assert sup.check() == ["worker"]
    sup.running["worker"].process.kill()  # at once, this time: the one restart allowed is used up
    sup.running["worker"].process.wait()
    with pytest.raises(ServiceError, match="restarted 1 times already"):
        sup.check()
    sup.stop_all()


def _gone(pid: int) -> bool:
    """Whether process ``pid`` is dead (a zombie that nobody reaped yet counts as dead)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_what_a_killed_service_leaves_of_its_process_group_is_killed_before_the_restart(tmp_path):
    # like `mlflow server`, whose uvicorn worker outlived it on its port and failed every restart
    pids = tmp_path / "worker.pid"
    leader = f"""
        import os, sys, time
        if os.fork() == 0:
            open({str(pids)!r}, "a").write(f"{{os.getpid()}}\\n")
            while True:
                time.sleep(0.05)
        print("server ready", flush=True)
        while True:
            time.sleep(0.05)
    """
    sup = Supervisor(tmp_path / "logs", echo=lambda _: None)
    first = sup.start(Service("server", _python(leader), ready_line="server ready"))
    deadline = time.monotonic() + 10
    while not pids.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    orphan = int(pids.read_text().split()[0])
    first.kill()
    first.wait()
    assert not _gone(orphan)  # the leader's death alone leaves its worker running
    assert sup.check() == ["server"]
    deadline = time.monotonic() + 5
    while not _gone(orphan) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(orphan)
    sup.stop_all()
    time.sleep(0.5)
    assert all(_gone(int(pid)) for pid in pids.read_text().split())  # the second worker went with stop_all


def test_a_service_that_exits_with_0_has_finished_and_is_not_restarted(tmp_path):
    sup = Supervisor(tmp_path / "logs")
    done = sup.start(Service("job", _python("print('ready', flush=True)"), ready_line="ready"))
    done.wait()
    assert sup.check() == [] and sup.finished("job") and not sup.alive("job")
    assert sup.running["job"].process.pid == done.pid


def test_redis_service_is_a_real_private_redis(tmp_path):
    sup = Supervisor(tmp_path / "logs")
    service, url = redis_service(tmp_path / "redis")
    sup.start(service)
    try:
        client = redis.Redis.from_url(url)
        client.set("k", b"v")
        assert client.get("k") == b"v"
        assert client.config_get("save")["save"] == "60 1"  # it saves its data: a restart is not empty
    finally:
        sup.stop_all()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            redis.Redis.from_url(url, socket_connect_timeout=0.2).ping()
        except redis.ConnectionError:
            break
        time.sleep(0.1)
    else:
        pytest.fail("redis-server still answers after stop_all")


def test_a_private_redis_with_a_password_refuses_clients_without_it_and_keeps_it_out_of_ps(tmp_path):
    """Issue 20: ``bicnet up``'s Redis has a password; it is in a file only its owner reads, not in the argv."""
    import stat

    sup = Supervisor(tmp_path / "logs")
    service, url = redis_service(tmp_path / "redis", password="pa55-word_x")
    assert url.startswith("redis://:pa55-word_x@127.0.0.1:") and not any("pa55" in a for a in service.argv)
    conf = tmp_path / "redis" / "redis.conf"
    assert stat.S_IMODE(conf.stat().st_mode) == 0o600
    sup.start(service)
    try:
        assert redis.Redis.from_url(url).ping()
        anonymous = redis.Redis.from_url(url.replace(":pa55-word_x@", ""))
        with pytest.raises(redis.AuthenticationError):
            anonymous.get("k")
        with pytest.raises(redis.AuthenticationError):
            redis.Redis.from_url(url.replace("pa55-word_x", "guess")).ping()
        cmdline = Path(f"/proc/{sup.running['redis'].process.pid}/cmdline").read_bytes()
        assert b"pa55" not in cmdline
    finally:
        sup.stop_all()


def test_services_die_with_a_killed_supervisor(tmp_path):
    """A supervisor killed by SIGKILL leaves no service behind (PR_SET_PDEATHSIG on Linux)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux only")
    pid_file = tmp_path / "child.pid"
    child = SERVER.replace('print("worker ready", flush=True)',
                           f'open({str(pid_file)!r}, "w").write(str(os.getpid())); print("worker ready", flush=True)')
    child = child.replace("import signal, sys, time", "import os, signal, sys, time")
    parent_code = (f"from control.supervisor import Service, Supervisor\n"
                   f"import sys, time\n"
                   f"sup = Supervisor({str(tmp_path / 'logs')!r})\n"
                   f"sup.start(Service('worker', {_python(child)!r}, ready_line='worker ready'))\n"
                   f"print('started', flush=True)\n"
                   f"time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True)
    assert parent.stdout.readline().strip() == "started"
    worker_pid = int(pid_file.read_text())
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _running(worker_pid):
        time.sleep(0.1)
    assert not _running(worker_pid), "the service outlived its killed supervisor"


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie waiting for init to reap it counts as gone
        return f.read().split()[2] != "Z"


def test_free_port_can_be_bound():
    import socket

    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
