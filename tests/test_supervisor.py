"""bicnet.supervisor: real child processes, a real redis-server."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import redis

from bicnet.supervisor import Service, ServiceError, Supervisor, free_port, redis_service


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


def test_services_die_with_a_killed_supervisor(tmp_path):
    """A supervisor killed by SIGKILL leaves no service behind (PR_SET_PDEATHSIG on Linux)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux only")
    pid_file = tmp_path / "child.pid"
    child = SERVER.replace('print("worker ready", flush=True)',
                           f'open({str(pid_file)!r}, "w").write(str(os.getpid())); print("worker ready", flush=True)')
    child = child.replace("import signal, sys, time", "import os, signal, sys, time")
    parent_code = (f"from bicnet.supervisor import Service, Supervisor\n"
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
