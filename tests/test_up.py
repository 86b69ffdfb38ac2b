"""``bicnet up`` as a user runs it: real redis-server, MLflow server, replay, learner, evaluator, actors.

One run is interrupted with SIGINT (Ctrl-C) once the learner has published new weights: everything stops
cleanly after a final checkpoint. The same command again resumes from that checkpoint, in the same
MLflow run, and finishes its step budget by itself.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from summaries import assert_summary

SCENARIO = "3m_vs_1sz"
SMALL = ["--hidden", "16", "--num-envs", "4", "--learning-starts", "64", "--eval-episodes", "8", "--test-episodes", "8",
         "--checkpoint-every", "100000", "--eval-every", "400"]


def _up_argv(run_dir: Path, steps: int) -> list[str]:
    return [sys.executable, "-m", "bicnet.cli", "up", "--scenario", SCENARIO, "--num-actors", "1", "--steps",
            str(steps), "--run-dir", str(run_dir), "--no-live", *SMALL]


def _up(run_dir: Path, steps: int, *, sigint_ignored: bool = False) -> subprocess.Popen:
    """``bicnet up`` in the background; ``sigint_ignored``: started as a script's `&` job is, with SIGINT
    ignored, which Python keeps unless the program sets its own handler."""
    ignore = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint_ignored else None
    return subprocess.Popen(_up_argv(run_dir, steps), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=ignore)  # noqa: PLW1509 (a signal disposition, nothing that locks)


def _wait_for(path: Path, pattern: str, process: subprocess.Popen, timeout: float) -> re.Match:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            match = re.search(pattern, path.read_text(errors="replace"))
            if match:
                return match
        if process.poll() is not None:
            pytest.fail(f"bicnet up exited ({process.returncode}) before {pattern!r} appeared in {path}:\n"
                        f"{process.stdout.read()}")
        time.sleep(0.5)
    process.send_signal(signal.SIGINT)  # a clean stop: no service left behind
    try:
        out = process.communicate(timeout=120)[0]
    except subprocess.TimeoutExpired:
        process.kill()
        out = process.communicate()[0]
    pytest.fail(f"{pattern!r} did not appear in {path} within {timeout:.0f} s:\n{out}")


def _mlflow_run(run_dir: Path):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{run_dir / 'mlflow' / 'mlflow.db'}")
    runs = [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]
    assert len(runs) == 1, f"expected one MLflow run, found {len(runs)}"
    return client, runs[0]


@pytest.mark.parametrize("flags, message", [
    (["--steps", "10", "--total-steps", "20"], "--steps 10 and --total-steps 20 disagree"),
    (["--num-actors", "0"], "--num-actors must be at least 1, got 0"),
    (["--scenario", "nope"], "unknown scenario 'nope'"),
])
def test_up_refuses_bad_flags_before_starting_anything(tmp_path, capsys, flags, message):
    from bicnet import cli

    assert cli.main(["up", "--run-dir", str(tmp_path / "run"), *flags]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run" / "logs").exists()


def test_up_refuses_servers_that_do_not_answer_and_a_missing_gpu_before_starting_anything(tmp_path, capsys):
    import torch

    from bicnet import cli
    from control.supervisor import free_port

    nobody = free_port()  # nothing listens there
    refused = {
        "--redis-url": (f"redis://127.0.0.1:{nobody}/0", "no Redis answers there"),
        "--mlflow-uri": (f"http://127.0.0.1:{nobody}", "no MLflow server answers there"),
    }
    if not torch.cuda.is_available():
        refused["--device"] = ("cuda", "sees no CUDA GPU; use --device cpu")
    for flag, (value, message) in refused.items():
        assert cli.main(["up", "--run-dir", str(tmp_path / "run"), flag, value]) == 2
        err = capsys.readouterr().err
        assert f"bicnet up: error: {flag if flag != '--device' else 'device'}" in err and message in err, err
        assert not (tmp_path / "run").exists()


def test_a_service_that_cannot_start_is_one_error_line_that_says_why(tmp_path, capsys, monkeypatch, redis_server,
                                                                     mlflow_uri):
    from bicnet.cli import build_parser
    from control import up
    from control.supervisor import Service

    def broken_replay(cfg, **kwargs):
        parts = real_services(cfg, **kwargs)
        parts["replay"] = Service("replay", [sys.executable, "-c", "print('replay: no room for its snapshot'); "
                                             "raise SystemExit(3)"], ready_line="replay server ready")
        return parts

    real_services = up.services
    monkeypatch.setattr(up, "services", broken_replay)
    args = build_parser().parse_args(["up", "--run-dir", str(tmp_path / "run"), "--redis-url", redis_server.url,
                                      "--mlflow-uri", mlflow_uri, "--no-live"])
    assert up.run(args) == 1
    err = capsys.readouterr().err
    assert "bicnet up: error: replay exited with code 3 before it was ready" in err
    assert "no room for its snapshot" in err  # the end of its log says why
    assert "Traceback" not in err
    assert [p.name for p in (tmp_path / "run" / "logs").iterdir()] == ["replay.log"]  # nothing after it started


@pytest.mark.slow(130)
def test_up_stops_cleanly_on_ctrl_c_and_resumes_in_the_same_mlflow_run(tmp_path):
    run_dir = tmp_path / "run"
    logs = run_dir / "logs"

    first = _up(run_dir, steps=1_000_000, sigint_ignored=True)  # Ctrl-C stops it even so
    _wait_for(logs / "learner.log", r"learner ready", first, timeout=300)
    _wait_for(logs / "evaluator.log", r"weights version [1-9]\d* \(", first, timeout=300)  # weights rise
    passwords = [_redis_password(run_dir)]
    _assert_no_process_shows(passwords[0])  # Redis's password is in no argv that ps shows
    first.send_signal(signal.SIGINT)
    out, _ = first.communicate(timeout=240)
    outputs = [out]
    assert first.returncode == 0, out
    assert "stopping: the learner writes a final checkpoint" in out
    stopped_at = int(re.findall(r"checkpoint at (\d+) env steps", (logs / "learner.log").read_text())[-1])
    assert stopped_at > 0 and (run_dir / "checkpoint.pt").exists()
    assert "replay snapshot" in (logs / "replay.log").read_text()  # the replay server stopped cleanly too
    # the summary of a stopped run: how far it got, the policy so far tested on held-out games, how to go on
    assert re.search(rf"stopped at {stopped_at:,} of 1,000,000 env steps", out), out
    assert "the run was stopped; its last weights (version" in (logs / "evaluator.log").read_text()
    _assert_summary(out, run_dir, episodes=8)
    assert "run the same command again to resume" in out
    port = _dashboard_port(out)
    _, run = _mlflow_run(run_dir)
    first_run_id = run.info.run_id

    second = _up(run_dir, steps=stopped_at + 400)
    out, _ = second.communicate(timeout=400)
    assert second.returncode == 0, out
    passwords.append(_redis_password(run_dir))
    outputs.append(out)
    assert passwords[1] != passwords[0]  # a new one at every start
    assert _dashboard_port(out) == port  # the run keeps its dashboard's port
    learner_log = (logs / "learner.log").read_text()
    assert re.search(rf"learner ready: .*MLflow run {first_run_id}\b.*, {stopped_at} env steps", learner_log), \
        learner_log[-2000:]
    finished = re.search(r"bicnet up: bicnet on 3m_vs_1sz: ([\d,]+) env steps, ([\d,]+) updates in ", out)
    assert finished, out
    assert int(finished.group(1).replace(",", "")) >= stopped_at + 400 and int(finished.group(2).replace(",", "")) > 0
    test = _assert_summary(out, run_dir, episodes=8)
    assert test["final"]["env_steps"] >= stopped_at + 400  # the final policy: the last weights, not the last evaluated
    assert "the learner finished the run; its last weights (version" in (logs / "evaluator.log").read_text()

    again = _up(run_dir, steps=stopped_at + 400)  # nothing left to train: said at once, no service started
    out, _ = again.communicate(timeout=120)
    assert again.returncode == 0, out
    assert re.search(rf"already at [\d,]+ env steps of its {stopped_at + 400:,}.*nothing to train", out), out
    saved = (run_dir / "config.toml").read_text()
    other = subprocess.run([*_up_argv(run_dir, stopped_at + 800), "--hidden", "32"], capture_output=True, text=True,
                           timeout=120)  # networks of another shape: refused, and the run's config left as it was
    assert other.returncode == 2 and "saved with hidden 16 (this run: 32)" in other.stderr, other.stderr
    assert (run_dir / "config.toml").read_text() == saved

    client, run = _mlflow_run(run_dir)  # still the one run
    assert run.info.run_id == first_run_id
    assert run.data.params["scenario"] == SCENARIO and run.data.params["hidden"] == "16"
    assert "eval/win_rate" in run.data.tags["mlflow.note.content"]  # the run's description says what is what
    assert client.get_experiment(run.info.experiment_id).tags["mlflow.experimentKind"] == "custom_model_development"
    steps = [m.step for m in client.get_metric_history(first_run_id, "service/env_steps_s")]
    assert steps and max(steps) > stopped_at, "metrics of the resumed part are logged with env steps as step"

    _assert_the_dashboard_serves_the_runs_gifs(run_dir, port, first_run_id)
    shown = [*outputs, *(f.read_text(errors="replace") for f in logs.iterdir()), (run_dir / "config.toml").read_text(),
             json.dumps(run.data.params), json.dumps(run.data.tags)]
    for password in passwords:  # in no log line, no output, no MLflow param or tag
        assert not [text for text in shown if password in text]


def _redis_password(run_dir: Path) -> str:
    """The private Redis's password, from the config file ``bicnet up`` wrote for it."""
    found = re.search(r"^requirepass (\S+)$", (run_dir / "redis" / "redis.conf").read_text(), re.M)
    assert found and len(found.group(1)) >= 24
    return found.group(1)


def _assert_no_process_shows(secret: str) -> None:
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            assert secret.encode() not in cmdline.read_bytes(), cmdline
        except OSError:  # gone meanwhile
            pass


def _assert_summary(out: str, run_dir: Path, episodes: int) -> dict:
    """The summary agrees with the evaluator's test.json and says how to look at the run again."""
    test = json.loads((run_dir / "eval" / "test.json").read_text())
    assert test["episodes"] == episodes
    assert_summary(out, test, run_dir / "eval" / "best_policy.pt", prefix="bicnet up: ")
    assert f"look at the run again: bicnet ui {run_dir}" in out
    return test


def _dashboard_port(out: str) -> int:
    found = re.search(r"MLflow dashboard at http://127\.0\.0\.1:(\d+)", out)
    assert found, out
    return int(found.group(1))


def _assert_the_dashboard_serves_the_runs_gifs(run_dir: Path, port: int, run_id: str) -> None:
    """``bicnet ui RUN_DIR`` after the run: on the run's port, with its artifacts (the GIFs), and a
    second one on the same port is refused with a clear error."""
    ui = subprocess.Popen([sys.executable, "-m", "bicnet.cli", "ui", str(run_dir)], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    try:
        line = ""
        deadline = time.monotonic() + 180
        while "the MLflow dashboard of" not in line and time.monotonic() < deadline and ui.poll() is None:
            line = ui.stdout.readline()
        assert f"at http://127.0.0.1:{port}" in line, line
        url = f"http://127.0.0.1:{port}/api/2.0/mlflow/artifacts/list?run_id={run_id}&path=eval"
        with urllib.request.urlopen(url, timeout=30) as response:
            files = [f["path"] for f in json.load(response).get("files", [])]
        assert any(f.endswith(".gif") for f in files) and "eval/test.json" in files, files
        taken = subprocess.run([sys.executable, "-m", "bicnet.cli", "ui", str(run_dir)], capture_output=True,
                               text=True, timeout=120)
        assert taken.returncode == 2 and f"port {port} (the dashboard port of" in taken.stderr, taken.stderr
    finally:
        ui.send_signal(signal.SIGINT)
        ui.communicate(timeout=60)
    assert ui.returncode == 0


def test_a_resumed_part_waits_for_its_learner_rather_than_playing_on_what_redis_kept(redis_server):
    """What Redis kept of a stopped part (its run metadata, the evaluator's test request) is cleared
    when the next part starts: its actors and evaluator wait until the resumed learner announces the
    run. Before, the actors played on the old weights while the learner started, and those env steps
    could use up a short resume's whole budget before its first update."""
    import threading

    import proto
    from control import coordination as co
    from control.up import _clear_previous_part

    coord = co.Coordinator(redis_server.url)
    meta = proto.RunMetadata(run_id="r1", scenario=SCENARIO, model="bicnet", config={}, mlflow_run_id="m1")
    coord.publish_run(meta)  # the stopped part's
    coord.request_final_test()
    _clear_previous_part(redis_server.url)
    assert coord.run_metadata() is None and not coord.final_test_requested()
    announced = threading.Event()

    def learner_ready():
        announced.set()
        coord.publish_run(meta)

    threading.Timer(0.3, learner_ready).start()
    assert coord.wait_run_metadata(threading.Event(), poll=0.05) == meta and announced.is_set()  # an actor waits


def test_a_learner_stopped_before_the_end_is_restarted_and_the_watch_ends_when_it_has_finished(tmp_path,
                                                                                            redis_server):
    # A learner stand-in (a real child process, talking to a real Redis through the learner's API):
    # the first time it stops early (someone sent it SIGTERM), the second time it finishes the run.
    from bicnet import config as cfgmod
    from control.live import watch
    from control.supervisor import Service, Supervisor

    learner = f"""
import redis
from control.coordination import Coordinator
starts = redis.Redis.from_url({redis_server.url!r}).incr("test:starts")
state, steps = ("stopped", 400) if starts == 1 else ("finished", 1000)
Coordinator({redis_server.url!r}).set_status({{"state": state, "env_steps": steps, "eval_win_rate": 0.5}})
print("learner ready", flush=True)
"""
    messages = []
    supervisor = Supervisor(tmp_path / "logs", echo=messages.append)
    supervisor.start(Service("learner", [sys.executable, "-c", learner], ready_line="learner ready"))
    cfg = cfgmod.TrainConfig(total_steps=1000)
    status = watch(supervisor, redis_server.url, cfg, num_actors=1, live=False, poll=0.1)
    assert status["state"] == "finished" and status["env_steps"] == "1000"
    assert len(messages) == 1 and "learner stopped at 400 of 1000 env steps; restarting it" in messages[0], messages
    assert redis_server.client().get("test:starts") == b"2"
    supervisor.stop_all()


def test_the_services_of_a_run_use_its_keys_and_no_keys_is_the_old_open_wiring(tmp_path):
    """Issue 20: by default the replay server, the actors and the learner get the run's CURVE key directory
    (made once, the same on a resume) and Redis's URL only in their environment; ``--no-keys`` (one
    trusted host) leaves them as they were."""
    from bicnet import config as cfgmod
    from control.keys import server_keys
    from control.up import services

    cfg = cfgmod.from_dict({"scenario": SCENARIO, "run_dir": str(tmp_path / "run")})
    url = "redis://:pw-123@127.0.0.1:6399/0"
    keyed = services(cfg, num_actors=1, redis_url=url, mlflow_uri="http://127.0.0.1:1")
    keys = tmp_path / "run" / "keys"
    assert {name for name, s in keyed.items() if s.env.get("BICNET_CURVE_DIR") == str(keys)} == \
        {"replay", "actors", "learner"}
    assert len(server_keys(keys).allowed) == 1
    first = (keys / "server.key_secret").read_bytes()
    services(cfg, num_actors=1, redis_url=url, mlflow_uri="http://127.0.0.1:1")
    assert (keys / "server.key_secret").read_bytes() == first  # a resume keeps the run's keys
    assert all("pw-123" not in " ".join(s.argv) for s in keyed.values())
    assert {name for name, s in keyed.items() if s.env.get("BICNET_REDIS_URL") == url} == \
        {"actors", "evaluator", "learner"}
    cfg2 = cfgmod.from_dict({"scenario": SCENARIO, "run_dir": str(tmp_path / "open")})
    open_ = services(cfg2, num_actors=1, redis_url="redis://127.0.0.1:6399/0", mlflow_uri="http://127.0.0.1:1",
                     keys=False)
    assert not any("BICNET_CURVE_DIR" in s.env for s in open_.values()) and not (tmp_path / "open" / "keys").exists()
