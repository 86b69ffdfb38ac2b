"""``bicnet bench up``'s measurements: the CPU seconds of a real process tree by service, and the
training rate of a run's progress. (The benchmark itself starts ``bicnet up`` and a serial run:
minutes, not a test.)"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import pytest

from experiments.bench_up import CpuMeter, _rate

BURN = "import time\nt = time.process_time()\nwhile time.process_time() - t < {seconds}: pass\n"


def _tree() -> subprocess.Popen:
    """A command whose children are named as bicnet up's services are: a learner whose flags name
    MLflow, and an actors parent with one actor child (spawned: no bicnet.cli of its own)."""
    child = f"import subprocess, sys\np = subprocess.Popen([sys.executable, '-c', {BURN.format(seconds=0.6)!r}])\n"
    root = textwrap.dedent(f"""
        import subprocess, sys
        procs = [subprocess.Popen([sys.executable, '-c', {BURN.format(seconds=0.6)!r}, 'bicnet.cli', 'learner',
                                   '--mlflow-uri', 'http://127.0.0.1:1']),
                 subprocess.Popen([sys.executable, '-c', {child + 'p.wait()'!r}, 'bicnet.cli', 'actors'])]
        for p in procs:
            p.wait()
    """)
    return subprocess.Popen([sys.executable, "-c", root])


@pytest.mark.slow(3)
def test_the_cpu_meter_adds_each_process_to_its_service():
    proc = _tree()
    meter = CpuMeter(proc.pid)
    deadline = time.monotonic() + 30
    while proc.poll() is None and time.monotonic() < deadline:
        meter.sample()
        time.sleep(0.05)
    assert proc.returncode == 0
    cpu = meter.by_label()
    assert set(cpu) == {"command", "learner", "actors", "actor"}, cpu  # a learner is not MLflow for its flags
    # each burner is seen up to its last sample (0.05 s before it ended) or a little after start-up
    assert cpu["learner"] >= 0.4 and cpu["actor"] >= 0.4, cpu
    assert cpu["actors"] < 0.4 and cpu["command"] < 0.4, cpu  # the parents only wait
    assert list(cpu) == sorted(cpu, key=lambda k: -cpu[k])  # the biggest first


def test_the_training_rate_is_measured_from_a_fifth_of_the_steps_to_the_end():
    points = [(0.0, 0, 0), (10.0, 1000, 0), (20.0, 2000, 100), (30.0, 6000, 1100), (40.0, 10000, 2100),
              (50.0, 10400, 2200)]
    rate = _rate(points, 10000)
    assert rate == {"env_steps_s": (10000 - 2000) / 20.0, "updates_s": (2100 - 100) / 20.0}
    serial = _rate([(t, s, None) for t, s, _ in points], 10000)  # the serial trainer reports no updates
    assert serial == {"env_steps_s": 400.0, "updates_s": None}
    assert _rate(points[:2], 10000) == {"env_steps_s": None, "updates_s": None}  # never got to a fifth
