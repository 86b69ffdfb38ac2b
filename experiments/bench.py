"""``bicnet bench sim``: the simulator's speed and memory, per scenario and batch size;
``bicnet bench learner``: the cost of a learner update and of a batched actor inference (``--compile``:
the compiled update beside today's, in the same rounds); ``bicnet bench train``: a whole serial run,
eager and compiled side by side (``bench_train``); ``bicnet bench up``: ``bicnet up`` against the serial
trainer on the same run (``experiments/bench_up.py``).

A benchmark step is what training does: validate a batch of continuous actions, turn them into
commands, run the enemy's built-in AI, advance ``frame_skip`` frames, compute rewards and the next
observations. Reported per (scenario, B):

- env-steps/s: combat steps per wall second (B per batched step);
- unit-game-seconds/s: units x simulated game seconds per wall second (23.81 frames = 1 s), the
  figure that compares fairly across simulators with different ticks;
- peak MB: the largest memory numpy held while stepping (tracemalloc), with the process's peak
  resident size for context.

Run it on one core (the CLI pins BLAS/OpenMP to one thread; numpy's element-wise code is
single-threaded anyway). Each batched step is timed on its own and the median is reported (with
the best step beside it), so the stalls of a shared machine do not skew the figure.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import time
import tracemalloc
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from combat import scenarios
from combat.env import CombatEnv
from combat.units import FRAMES_PER_SECOND

BATCHES = (1, 64, 1024)


def bench_one(name: str, batch: int, seconds: float = 1.0) -> dict:
    CombatEnv(name, 1).step_policy("builtin")  # compile (or load) the kernels outside the measurement
    tracemalloc.start()  # the env's own arrays plus the working memory of two steps
    env = CombatEnv(name, batch, seed=0, stochastic_attack=True)
    rs = np.random.default_rng(0)
    space = env.action_space
    actions = rs.uniform(space.low, space.high, (8, batch, env.n_agents, space.size)).astype(np.float32)
    env.step(actions[0])
    env.step(actions[1])
    peak = tracemalloc.get_traced_memory()[1] - actions.nbytes
    tracemalloc.stop()
    times = []
    start = time.perf_counter()
    while len(times) < 5 or time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        env.step(actions[len(times) % len(actions)])
        times.append(time.perf_counter() - t0)
    step_time = float(np.median(times))  # the median step: robust to a shared machine's stalls
    units = env.scenario.n_ours + env.scenario.n_enemy
    game_seconds_per_step = env.frame_skip / FRAMES_PER_SECOND
    return {
        "scenario": name, "batch": batch, "units": units, "steps_timed": len(times),
        "ms_per_batched_step": 1000.0 * step_time,
        "best_ms_per_batched_step": 1000.0 * min(times),
        "env_steps_per_s": batch / step_time,
        "unit_game_seconds_per_s": batch / step_time * units * game_seconds_per_step,
        "peak_mb": peak / 2**20,
    }


def bench_learner(model: str = "bicnet", scenario: str = "5m_vs_5m", batch: int = 32, infer_batch: int = 1024,
                  repeats: int = 50, hidden: int | None = None, compile: bool = False) -> dict:
    """Median cost of one learner update (batch ``batch``), of one greedy actor inference for
    ``infer_batch`` combats and of the simulator's batched step at the same B.

    The three are timed in turn within each of ``repeats`` rounds, so a stall of a shared machine
    hits all of them alike; the ratio reported is the median of the rounds' inference/step ratios.
    With ``compile`` a second learner, the same but compiled, updates in every round too: its median,
    the time its first updates took (the compile), and the median of the rounds' eager/compiled ratios.
    """
    import torch

    from bicnet.agent import build_learner
    from bicnet.config import TrainConfig

    cfg = TrainConfig(scenario=scenario, model=model, **({} if hidden is None else {"hidden": hidden}))
    env = CombatEnv(scenario, infer_batch, seed=0, stochastic_attack=cfg.stochastic_attack)
    learner = build_learner(cfg, env)
    minibatch = _minibatch(env, batch)
    obs, alive = env.observe(), env.alive
    actions = np.clip(learner.act(obs, alive), env.action_space.low, env.action_space.high)
    jobs = {"update": lambda: learner.update(minibatch), "inference": lambda: learner.act(obs, alive),
            "sim_step": lambda: env.step(actions)}
    compile_s = None
    if compile:
        fast = build_learner(dataclasses.replace(cfg, compile=True), env)
        jobs["compiled_update"] = lambda: fast.update(minibatch)
        t0 = time.perf_counter()
        for _ in range(3):  # every graph an update runs (the critic with and without its weights' gradient)
            fast.update(minibatch)
        compile_s = time.perf_counter() - t0
    times: dict[str, list[float]] = {k: [] for k in jobs}
    for job in jobs.values():  # warm-up: first calls allocate and (for the sim) compile
        job()
    for _ in range(repeats):
        for name, job in jobs.items():
            t0 = time.perf_counter()
            job()
            times[name].append(time.perf_counter() - t0)
    ms = {k: 1000.0 * float(np.median(v)) for k, v in times.items()}
    ratio = float(np.median(np.array(times["inference"]) / np.array(times["sim_step"])))
    result = {"model": model, "scenario": scenario, "hidden": cfg.hidden, "torch_threads": torch.get_num_threads(),
              "repeats": repeats, "update_batch": batch, "update_ms": ms["update"], "inference_batch": infer_batch,
              "inference_ms": ms["inference"], "sim_step_ms": ms["sim_step"], "inference_over_sim_step": ratio}
    if compile:
        result.update(compiled_update_ms=ms["compiled_update"], compile_s=compile_s, update_speedup=float(
            np.median(np.array(times["update"]) / np.array(times["compiled_update"]))))
    return result


def bench_train(scenario: str = "5m_vs_5m", steps: int = 100_000, chunk: int = 2_000, model: str = "bicnet",
                seed: int = 0, run_dir: str = "runs/bench-train", show_progress: bool = True, **changes) -> dict:
    """Two serial runs of the default config to ``steps`` env steps, today's eager update and the
    compiled one (``compile``), advanced in turn ``chunk`` env steps at a time in this one process, so
    that a shared machine's slow spells fall on both alike. Everything a run does is timed: acting,
    updates, evaluations, checkpoints, and at the end the held-out test of its best and final policy.
    The compiled run's time includes its compile (its first update), also reported alone.
    ``changes``: other config values than the defaults, for both runs."""
    import torch

    from bicnet import config as cfgmod
    from bicnet.evaluation import held_out_test
    from experiments.train import SerialTrainer, iterate

    paths = {"eager": False, "compiled": True}
    runs = {}
    for name, compiled in paths.items():
        cfg = cfgmod.apply_overrides(cfgmod.TrainConfig(), {  # checked: a bad scenario or model is named
            **changes, "scenario": scenario, "model": model, "seed": seed, "total_steps": steps, "compile": compiled,
            "run_dir": str(Path(run_dir) / name)}, source="bicnet bench train")
        Path(cfg.run_dir).mkdir(parents=True, exist_ok=True)
        trainer = SerialTrainer(cfg)
        runs[name] = {"trainer": trainer, "loop": iterate(trainer, Path(cfg.run_dir), steps), "seconds": 0.0,
                      "first_update_s": None}
    with Progress(disable=not show_progress) as bar:
        tasks = {name: bar.add_task(f"{name} {model} on {scenario}", total=steps) for name in runs}
        while any(r["trainer"].env_steps < steps for r in runs.values()):
            for name, r in runs.items():
                trainer, until = r["trainer"], min(steps, r["trainer"].env_steps + chunk)
                t0 = time.perf_counter()
                for _ in r["loop"]:
                    if r["first_update_s"] is None and trainer.learner.updates:
                        r["first_update_s"] = time.perf_counter() - t0  # learning's start: the compile
                    if trainer.env_steps >= until:
                        break
                r["seconds"] += time.perf_counter() - t0
                bar.update(tasks[name], completed=trainer.env_steps)
        for r in runs.values():
            trainer = r["trainer"]
            t0 = time.perf_counter()
            test = held_out_test(trainer.cfg, trainer.learner.delivered, trainer.evaluations[-1], trainer.best,
                                 Path(trainer.cfg.run_dir))
            r["seconds"] += time.perf_counter() - t0
            r["test"] = test
    out = {"scenario": scenario, "model": model, "seed": seed, "steps": steps, "chunk": chunk,
           "torch_threads": torch.get_num_threads(), "builtin_test_win_rate": runs["eager"]["test"]["builtin_win_rate"]}
    for name, r in runs.items():
        out[name] = {"seconds": r["seconds"], "first_update_s": r["first_update_s"],
                     "updates": r["trainer"].learner.updates,
                     "final_test_win_rate": r["test"]["final"]["test_win_rate"],
                     "best_test_win_rate": r["test"]["best"]["test_win_rate"],
                     "evaluations": [e["win_rate"] for e in r["trainer"].evaluations]}
    out["speedup"] = out["eager"]["seconds"] / out["compiled"]["seconds"]
    return out


def _minibatch(env: CombatEnv, batch: int) -> dict[str, np.ndarray]:
    """A replay-format minibatch of ``batch`` transitions from the env's first observations."""
    n, a = env.n_agents, env.action_dim
    rs = np.random.default_rng(0)
    obs = env.observe()
    pick = lambda: obs[rs.integers(0, len(obs), batch)]  # noqa: E731
    return {
        "obs": pick(), "next_obs": pick(), "alive": np.ones((batch, n), bool),
        "next_alive": np.ones((batch, n), bool), "done": np.zeros(batch, bool),
        "reward": rs.normal(scale=0.03, size=(batch, n)).astype(np.float32),
        "action": rs.uniform(env.action_space.low, env.action_space.high, (batch, n, a)).astype(np.float32),
    }


def _run_train(args) -> int:
    import torch

    from bicnet.outputs import output_dir, output_file

    _check_positive(steps=args.steps, chunk=args.chunk)
    out = output_file(args.out, "--out") if args.out else None
    output_dir(args.run_dir, "--run-dir")
    torch.set_num_threads(1)  # one core, as the serial trainer's figures in docs/ are
    r = bench_train(args.scenario, args.steps, args.chunk, args.model, args.seed, args.run_dir,
                    show_progress=not args.json)
    if out is not None:
        out.write_text(json.dumps(r, indent=1))
    if args.json:
        print(json.dumps(r, indent=1))
        return 0
    for name in ("eager", "compiled"):
        x = r[name]
        print(f"{name:>8}: {x['seconds']:.0f} s for {r['steps']:,} env steps ({x['updates']:,} updates; learning's "
              f"first chunk {x['first_update_s']:.1f} s), held-out win rate final {x['final_test_win_rate']:.3f}, "
              f"best {x['best_test_win_rate']:.3f}")
    print(f"compiled run {r['speedup']:.2f}x faster (built-in AI {r['builtin_test_win_rate']:.3f} on the same games)")
    return 0


def _run_up(args) -> int:
    from bicnet.outputs import output_file
    from experiments import bench_up

    _check_positive(steps=args.steps, num_actors=args.num_actors, test_episodes=args.test_episodes,
                    **({} if args.eval_every is None else {"eval_every": args.eval_every}))
    out = output_file(args.out, "--out") if args.out else None
    r = bench_up.bench_up(args.scenario, args.steps, args.num_actors, args.eval_every, args.test_episodes, args.seed,
                          args.work_dir)
    if out is not None:
        out.write_text(json.dumps(r, indent=1))
    print(json.dumps(r, indent=1)) if args.json else bench_up.print_result(r)
    return 0


def _check_positive(**values: int) -> None:
    bad = [f"--{k.replace('_', '-')} must be a positive integer, got {v}" for k, v in values.items() if v < 1]
    if bad:
        raise ValueError("; ".join(bad))


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    learner = sub.add_parser("learner", help="cost of a learner update and of a batched actor inference")
    learner.add_argument("--model", default="bicnet")
    learner.add_argument("--scenario", default="5m_vs_5m")
    learner.add_argument("--hidden", type=int, help="hidden units (default: the training config's)")
    learner.add_argument("--infer-batch", type=int, default=1024, help="combats per actor inference and sim step")
    learner.add_argument("--repeats", type=int, default=50, help="timed rounds (update, inference, sim step)")
    learner.add_argument("--threads", type=int, default=1, help="torch threads (default 1, like the simulator)")
    learner.add_argument("--compile", action="store_true", help="also time the compiled update (torch.compile) in "
                         "the same rounds: both medians and their ratio")
    learner.add_argument("--json", action="store_true")
    train = sub.add_parser("train", help="a whole serial training run, eager and compiled update side by side "
                           "(alternating chunks in one process): wall time of each and the ratio")
    train.add_argument("--scenario", default="5m_vs_5m")
    train.add_argument("--model", default="bicnet")
    train.add_argument("--steps", type=int, default=100_000, help="env steps of each run (default: 100,000)")
    train.add_argument("--chunk", type=int, default=2_000, help="env steps a run advances before the other's turn")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--run-dir", default="runs/bench-train", help="the two runs' directories go under this")
    train.add_argument("--out", help="also write the result here (JSON)")
    train.add_argument("--json", action="store_true", help="print JSON instead of a summary")
    system = sub.add_parser("system", help="the distributed service end to end (real processes): env steps/s with "
                            "1, 2, 4 actors, learner updates/s and waiting, weight-broadcast latency, replay ingest")
    system.add_argument("--actors", type=int, action="append", help="actor counts (repeatable; default 1, 2, 4)")
    system.add_argument("--scenario", default="5m_vs_5m")
    system.add_argument("--seconds", type=float, default=20.0, help="measurement window per actor count")
    system.add_argument("--json", action="store_true", help="print JSON instead of a table")
    up = sub.add_parser("up", help="bicnet up against the serial trainer on the same run (same config, env steps "
                        "and replay ratio): wall time, training rate, CPU seconds by process")
    up.add_argument("--scenario", default="5m_vs_5m")
    up.add_argument("--steps", type=int, default=20_000, help="env steps of each run (default: 20,000)")
    up.add_argument("--num-actors", type=int, default=1, help="bicnet up's actor processes (default 1)")
    up.add_argument("--eval-every", type=int, help="env steps between evaluations (default: a fifth of --steps)")
    up.add_argument("--test-episodes", type=int, default=100, help="held-out games at the end of each run")
    up.add_argument("--seed", type=int, default=0)
    up.add_argument("--work-dir", help="the runs go here (default: a new temporary folder)")
    up.add_argument("--out", help="also write the result here (JSON)")
    up.add_argument("--json", action="store_true", help="print JSON instead of a table")
    soak = sub.add_parser("soak", help="the service as bicnet up runs it, for a long while: memory of every process "
                          "each minute (its slope), restarts, replay gaps and duplicates, broadcast latency")
    soak.add_argument("--num-actors", type=int, default=16)
    soak.add_argument("--minutes", type=float, default=30.0)
    soak.add_argument("--scenario", default="3m_vs_1sz")
    soak.add_argument("--out", help="write the samples and the summary here (JSON)")
    sim = sub.add_parser("sim", help="simulator speed and memory per scenario and batch size")
    sim.add_argument("--scenario", action="append", help="only these scenarios (repeatable; default all)")
    sim.add_argument("--batch", type=int, action="append", help=f"only these batch sizes (default {BATCHES})")
    sim.add_argument("--seconds", type=float, default=1.0, help="wall time per measurement")
    sim.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args) -> int:
    if args.what == "system":
        from experiments import bench_system

        counts = tuple(args.actors or (1, 2, 4))
        _check_positive(**{f"actors ({n})": n for n in counts})
        results = bench_system.bench_system(counts, scenario=args.scenario, seconds=args.seconds,
                                            show_progress=not args.json)
        print(json.dumps(results, indent=1)) if args.json else bench_system.print_table(results)
        return 0
    if args.what == "soak":
        from bicnet.outputs import output_file
        from experiments import soak

        _check_positive(num_actors=args.num_actors)
        if not args.minutes > 0:
            raise ValueError(f"--minutes must be positive, got {args.minutes}")
        out = output_file(args.out, "--out") if args.out else None
        result = soak.soak(args.num_actors, args.minutes, scenario=args.scenario)
        if out is not None:
            out.write_text(json.dumps(result, indent=1))
        soak.print_summary(result)
        return 0
    if args.what == "train":
        return _run_train(args)
    if args.what == "up":
        return _run_up(args)
    if args.what == "learner":
        import torch

        hidden = 1 if args.hidden is None else args.hidden
        _check_positive(hidden=hidden, infer_batch=args.infer_batch, repeats=args.repeats, threads=args.threads)
        torch.set_num_threads(args.threads)
        r = bench_learner(args.model, args.scenario, infer_batch=args.infer_batch, repeats=args.repeats,
                          hidden=args.hidden, compile=args.compile)
        compiled = ("" if not args.compile else f"; compiled update {r['compiled_update_ms']:.2f} ms, "
                    f"{r['update_speedup']:.2f}x faster (compiled in {r['compile_s']:.1f} s)")
        print(json.dumps(r) if args.json else
              f"{r['model']} (hidden {r['hidden']}) on {r['scenario']} ({r['torch_threads']} torch thread"
              f"{'s' if r['torch_threads'] != 1 else ''}, median of {r['repeats']}): update (batch "
              f"{r['update_batch']}) {r['update_ms']:.2f} ms{compiled}; actor inference (B={r['inference_batch']}) "
              f"{r['inference_ms']:.2f} ms vs simulator step {r['sim_step_ms']:.2f} ms "
              f"(ratio {r['inference_over_sim_step']:.2f})")
        return 0
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    names = args.scenario or scenarios.builtin_names()
    batches = args.batch or list(BATCHES)
    rows = []
    with Progress(disable=args.json, transient=True) as bar:
        task = bar.add_task("bench", total=len(names) * len(batches))
        for name in names:
            for b in batches:
                bar.update(task, description=f"{name} B={b}")
                rows.append(bench_one(name, b, args.seconds))
                bar.advance(task)
    max_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.json:
        print(json.dumps({"results": rows, "process_max_rss_mb": max_rss_mb}, indent=1))
        return 0
    table = Table(title="bicnet bench sim (one core)")
    for col in ("scenario", "B", "units", "ms/step", "best ms", "env-steps/s", "unit-game-s/s", "peak MB"):
        table.add_column(col, justify="left" if col == "scenario" else "right")
    for r in rows:
        table.add_row(r["scenario"], str(r["batch"]), str(r["units"]), f"{r['ms_per_batched_step']:.2f}",
                      f"{r['best_ms_per_batched_step']:.2f}",
                      f"{r['env_steps_per_s']:,.0f}", f"{r['unit_game_seconds_per_s']:,.0f}", f"{r['peak_mb']:.1f}")
    console = Console(width=max(Console().width, 120))  # wide enough for every column
    console.print(table)
    console.print(f"process peak resident memory: {max_rss_mb:.0f} MB")
    return 0
