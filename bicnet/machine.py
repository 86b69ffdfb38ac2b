"""Which machine a run trained on, and whether its float arithmetic matches another's.

A run replays exactly (same seed, same config, same results) only on a machine that rounds as the
first one did: torch picks its kernels by CPU capability (AVX2, AVX-512) and thread count, and a
different kernel sums in a different order. ``fingerprint()`` names the machine and, in
``arithmetic``, hashes the bits of one fixed, seeded BiCNet forward and backward pass and a few
numpy functions the simulator uses: two machines with the same ``arithmetic`` ran those the same
way; two with different ones cannot be expected to replay each other's runs step for step.
"""
from __future__ import annotations

import functools
import hashlib
import json
import platform
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from .networks import make_actor, make_critic

RECORD = "machines.json"  # in a run's folder: the fingerprint of each machine it trained on, from which step

_PROBE_AGENTS, _PROBE_OBS, _PROBE_ACTIONS, _PROBE_BATCH = 5, 24, 3, 16


def cpu_model() -> str:
    """The CPU's model name as /proc/cpuinfo gives it (else what ``platform`` knows)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def arithmetic_probe() -> bytes:
    """The raw bits of a seeded BiCNet actor and critic forward and backward pass (batch 16, 5 agents,
    hidden 32) and of numpy's sqrt, arctan2 and exp on seeded inputs: the same bytes wherever the
    arithmetic is the same. Runs under a fixed seed without touching the caller's RNG state."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        low, high = -np.ones(_PROBE_ACTIONS, np.float32), np.ones(_PROBE_ACTIONS, np.float32)
        actor = make_actor("bicnet", _PROBE_OBS, low, high, n_agents=_PROBE_AGENTS, hidden=32)
        critic = make_critic("bicnet", _PROBE_OBS, low, high, n_agents=_PROBE_AGENTS, hidden=32)
        obs = torch.randn(_PROBE_BATCH, _PROBE_AGENTS, _PROBE_OBS)
        alive = torch.ones(_PROBE_BATCH, _PROBE_AGENTS, dtype=torch.bool)
        actions = actor(obs, alive)
        q = critic(obs, actions, alive)
        q.sum().backward()
        grads = [p.grad for p in actor.parameters() if p.grad is not None]
        tensors = [actions, q] + grads
        torch_bits = b"".join(t.detach().contiguous().numpy().tobytes() for t in tensors)
    x = np.random.default_rng(0).normal(size=(2, 4096)).astype(np.float32)
    numpy_bits = np.concatenate([np.sqrt(np.abs(x[0])), np.arctan2(x[0], x[1]), np.exp(x[1])]).tobytes()
    return torch_bits + numpy_bits


def fingerprint() -> dict:
    """The machine as a run's results record it: CPU, library versions, torch's CPU capability and
    threads, and ``arithmetic``, a short hash of ``arithmetic_probe()``."""
    return {"cpu": cpu_model(), "torch": torch.__version__, "numpy": np.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch_threads": torch.get_num_threads(),
            "arithmetic": _arithmetic(torch.get_num_threads(), torch.backends.cpu.get_cpu_capability())}


@functools.lru_cache(maxsize=8)
def _arithmetic(threads: int, capability: str) -> str:
    """The probe's hash, once per process for each thread count and CPU capability it runs under (every
    start of a run records it; the probe builds two networks)."""
    return hashlib.sha256(arithmetic_probe()).hexdigest()[:12]


def _say(line: str) -> None:
    print(line, flush=True)


def record(run_dir: Path, env_steps: int, warn: Callable[[str], None] = _say) -> None:
    """Append this machine's fingerprint, from ``env_steps`` on, to the run's machines.json (the serial
    trainer and the learner service, at each start): a run resumed elsewhere says from which step its
    arithmetic is another machine's. An unreadable record cannot stop a run: it is kept aside, ``warn``
    says so, and a new one begins."""
    path = Path(run_dir) / RECORD
    try:
        entries = json.loads(path.read_text()) if path.exists() else []
        if not isinstance(entries, list):
            raise ValueError("not a list")
    except ValueError as error:  # json's errors and UnicodeDecodeError are ValueErrors
        aside = path.with_name(RECORD + ".unreadable")
        path.replace(aside)
        warn(f"{path} is unreadable ({error}): moved to {aside.name}, a new record begun")
        entries = []
    entries.append({"from_env_steps": int(env_steps), **fingerprint()})
    path.write_text(json.dumps(entries, indent=1) + "\n")
