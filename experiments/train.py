"""``bicnet train --serial``: the whole learning loop in one process (Algorithm 1 of the paper).

A batch of ``num_envs`` combats is stepped with the actor's actions plus Ornstein-Uhlenbeck noise;
every transition goes through the replay interface; the learner updates from minibatches once
``learning_starts`` transitions are in; the greedy policy is evaluated against the built-in AI on
a schedule; checkpoints hold everything needed to continue exactly where a run stopped.

The greedy policy swings from one evaluation to the next, so a run also keeps the best one it has
evaluated (``keep_best``, ``best_policy.pt``). Choosing it on the evaluation games and reporting it
on the same games would flatter it, so at the end both the best and the final policy play
``test_episodes`` held-out test games (``TEST_SEED``), and ``test.json`` gives both.

The serial trainer is the distributed service in one process: the same acting loop
(``bicnet.exploration.Explorer``) with the in-process replay as its adder, the same update loop
(``bicnet.learning.UpdateLoop``) on that replay.
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from bicnet import config as cfgmod
from bicnet import diagnostics, machine
from bicnet.agent import SERIAL_KEYS, build_env, build_learner
from bicnet.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from bicnet.decision_noise import decision_noise
from bicnet.evaluation import (
    BEST_POLICY,
    EVAL_SEED,
    BestPolicy,
    actor_beside_average,
    evaluate_with_tactics,
    held_out_test,
    plays_the_actor_beside_the_average,
)
from bicnet.exploration import TRAIN_WINDOW, Explorer, action_noise_sigma
from bicnet.learning import UpdateLoop
from bicnet.noise import OUNoise
from bicnet.nstep import NStepTransitions
from bicnet.outputs import output_dir
from bicnet.param_noise import parameter_noise
from bicnet.plots import plot_curve
from bicnet.replay_buffer import UniformReplay, replay_spec
from bicnet.report import evaluation_line, summary_lines
from combat.env import CombatEnv

DIAGNOSTIC_GAMES = 20  # greedy games of the actor for the critic's bias, games of the built-in AI for the probe
PREFERENCE_STATES = 2048  # replay states on which the critic compares the best kept policy with the actor


class SerialTrainer:
    """Everything a serial run holds, with ``state_dict`` / ``load_state_dict`` for checkpoints: the
    acting loop (``Explorer``) with the in-process replay as its adder, and the update loop
    (``UpdateLoop``) on that replay: the distributed service's two loops in one process."""

    def __init__(self, cfg):
        self.cfg = cfg
        torch.manual_seed(cfg.seed)
        self.env = build_env(cfg, cfg.num_envs, seed=cfg.seed, stochastic_attack=cfg.stochastic_attack)
        self.learner = build_learner(cfg, self.env)
        space = self.env.action_space
        noise = OUNoise((cfg.num_envs, self.env.n_agents, space.size), theta=cfg.ou_theta, sigma=cfg.ou_sigma,
                        seed=cfg.seed)
        self.replay = UniformReplay(cfg.replay_size, replay_spec(self.env))
        self.explorer = Explorer(self.env, self.learner.exploring, noise, self.replay.insert,
                                 NStepTransitions(cfg.n_step, cfg.gamma), cfg.executed_decisions,
                                 cfg.decision_flip, parameter_noise(cfg, self.learner.actor, cfg.seed),
                                 decision_noise(cfg, self.env, cfg.seed), cfg.noise_free_envs)
        self.updates = UpdateLoop(cfg, self.learner, self.replay)
        self.env_steps = 0
        self.episodes: list[dict] = []  # finished training episodes: won, return, length, env_steps
        self.evaluations: list[dict] = []  # env_steps, win_rate, diagnostics, tactics
        self.best = BestPolicy(Path(cfg.run_dir) / BEST_POLICY)  # the policy of the best evaluation so far
        self.test: dict | None = None  # the held-out test of the final and the best policy, once the run is done
        self.stopped_early = False  # by Ctrl-C
        self.probe: diagnostics.DecisionProbe | None = None  # fixed states, for the decisions' flips

    # ------------------------------------------------------------------ one iteration
    def step(self) -> dict | None:
        """One env step of every combat, then ``updates_per_step`` updates once the replay holds enough."""
        cfg = self.cfg
        _, _, finished = self.explorer.step(action_noise_sigma(cfg, self.env_steps))
        for episode in finished:
            self.episodes.append({"won": episode.won, "return": episode.return_, "length": episode.length,
                                  "env_steps": self.env_steps})
            self.updates.episode_finished(episode.return_)
        self.env_steps += cfg.num_envs
        metrics = None
        if len(self.replay) >= max(cfg.learning_starts, cfg.batch_size):
            for _ in range(cfg.updates_per_step):
                metrics = asdict(self.updates.update(self.env_steps))
        return metrics

    def diagnose(self) -> dict:
        """The run's diagnostics now (``bicnet.diagnostics``): the critic against the returns that
        followed, the delivered policy's decisions on fixed states, the replay, the noise."""
        cfg = self.cfg
        games = CombatEnv(cfg.scenario, DIAGNOSTIC_GAMES, seed=EVAL_SEED, frame_skip=cfg.frame_skip,
                          max_steps=cfg.max_steps, reward=cfg.reward, reward_k=cfg.reward_k, auto_reset=False)
        probe, space = self.decision_probe(), self.env.action_space
        return {**diagnostics.q_bias(self.learner, games, cfg.gamma, DIAGNOSTIC_GAMES),
                **diagnostics.policy_stats(self.learner.delivered, probe.obs, probe.alive, space.low, space.high,
                                           self.learner.actor.periodic),
                **probe.changes(self.learner.delivered),
                "replay_won_share": diagnostics.won_share(self.episodes, len(self.replay)),
                "train_win_rate": diagnostics.train_win_rate(
                    self.episodes, self.evaluations[-1]["env_steps"] if self.evaluations else 0),
                "noise_flip_share": self.explorer.noise_flip_share(),
                "noise_std": self.explorer.noise.stationary_std, **self._param_noise_stats()}

    def critic_preference(self) -> dict:
        """``bicnet.diagnostics.critic_preference`` of the best kept policy against the actor now, on states
        spread over the replay ({} before a best is kept)."""
        if self.best.weights is None or not len(self.replay):
            return {}
        return diagnostics.critic_preference(self.learner, self.best.weights,
                                             self.replay.evenly_spaced(PREFERENCE_STATES))

    def _param_noise_stats(self) -> dict:
        """The weight noise's latest draw: its distance from the actor and the decisions it changed."""
        noise = self.explorer.param_noise
        stats = {} if noise is None else {"param_noise_distance": noise.distance, "param_noise_changed": noise.changed}
        if self.explorer.decision_noise is not None:
            stats["decision_noise_changed"] = self.explorer.decision_noise.changed
        return stats

    def decision_probe(self) -> diagnostics.DecisionProbe:
        """The fixed states on which the attack decisions of successive evaluations are compared:
        those of games of the built-in AI (made at the first call)."""
        if self.probe is None:
            cfg = self.cfg
            self.probe = diagnostics.DecisionProbe.of_scripted_games(
                CombatEnv(cfg.scenario, DIAGNOSTIC_GAMES, seed=EVAL_SEED, frame_skip=cfg.frame_skip,
                          max_steps=cfg.max_steps, auto_reset=False))
        return self.probe

    def recent_win_rate(self, window: int = TRAIN_WINDOW) -> float | None:
        recent = self.episodes[-window:]
        return float(np.mean([e["won"] for e in recent])) if recent else None

    # ------------------------------------------------------------------ save / restore
    def state_dict(self) -> dict:
        return {**self.updates.state_dict(), **self.explorer.state_dict(), "replay": self.replay.state_dict(),
                "env_steps": self.env_steps, "episodes": self.episodes, "evaluations": self.evaluations,
                "best_policy": self.best.state_dict(),
                "probe_decisions": None if self.probe is None else self.probe.last,
                "probe_points": None if self.probe is None else self.probe.last_points}

    def load_state_dict(self, state: dict) -> None:
        self.updates.load_state_dict(state)
        self.explorer.load_state_dict(state)
        self.replay.load_state_dict(state["replay"])
        self.env_steps = int(state["env_steps"])
        self.episodes, self.evaluations = list(state["episodes"]), list(state["evaluations"])
        if state.get("best_policy") is not None:  # older checkpoints: no best kept yet
            self.best.load_state_dict(state["best_policy"], self.cfg)
        if state.get("probe_decisions") is not None:  # the flips go on counting from the saved decisions
            self.decision_probe().last = np.asarray(state["probe_decisions"])
        if state.get("probe_points") is not None:  # (a checkpoint before aim_shift has none: None next)
            self.decision_probe().last_points = np.asarray(state["probe_points"])


# ---------------------------------------------------------------------- the command
def train(cfg, *, steps: int | None = None, resume: str | None = None, progress: bool = True) -> SerialTrainer:
    """Run (or continue) a serial training run to ``cfg.total_steps`` env steps; returns the trainer."""
    run_dir = Path(cfg.run_dir)
    payload = load_checkpoint(resume, expect_model=cfg.model) if resume else None  # refuse a bad file first
    if payload is not None and payload.get("kind") == "policy":
        raise CheckpointError(f"checkpoint {resume!r} holds a policy alone (a run's {BEST_POLICY}), which cannot "
                              f"resume training: resume from the run's checkpoint.pt")
    trainer = SerialTrainer(cfg)
    if payload is not None:
        _resume(trainer, payload, resume)
    run_dir.mkdir(parents=True, exist_ok=True)
    cfgmod.save(cfg, run_dir / "config.toml")
    total = steps if steps is not None else cfg.total_steps
    if trainer.env_steps < total:
        machine.record(run_dir, trainer.env_steps)
    start, start_steps, start_updates = time.perf_counter(), trainer.env_steps, trainer.learner.updates
    columns = [TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f}"),
               TextColumn("{task.fields[info]}"), TimeElapsedColumn()]
    with _stop_at_a_step_boundary() as stop, Progress(*columns, disable=not progress) as bar:
        task = bar.add_task(f"train {cfg.model} on {cfg.scenario}", total=total, completed=trainer.env_steps,
                            info="")
        metrics = None
        for step_metrics, evaluation in iterate(trainer, run_dir, total, stop):
            metrics = step_metrics or metrics
            if evaluation is not None:
                bar.console.print(evaluation_line(evaluation))
            elapsed = max(time.perf_counter() - start, 1e-9)
            recent = trainer.recent_win_rate()
            last_eval = trainer.evaluations[-1]["win_rate"] if trainer.evaluations else None
            bar.update(task, completed=trainer.env_steps, info=(
                f"{(trainer.env_steps - start_steps) / elapsed:,.0f} steps/s  "
                f"{(trainer.learner.updates - start_updates) / elapsed:,.0f} updates/s  "
                f"win (train) {'-' if recent is None else f'{recent:.2f}'}  "
                f"win (eval) {'-' if last_eval is None else f'{last_eval:.2f}'}  " + _learning_info(metrics)))
    trainer.stopped_early = trainer.env_steps < total
    try:
        if trainer.stopped_early:  # Ctrl-C: what was trained so far is evaluated, kept and tested, as at the end
            print(f"stopping at {trainer.env_steps:,} env steps: evaluating the policy so far, a checkpoint, the "
                  "held-out test (Ctrl-C again to skip them) ...", flush=True)
            if not trainer.evaluations or trainer.evaluations[-1]["env_steps"] != trainer.env_steps:
                _evaluate(trainer, run_dir, restarts=False)
            save_checkpoint(run_dir / "checkpoint.pt", checkpoint_payload(trainer))
        if cfg.keep_best and trainer.best.record is not None:
            trainer.test = held_out_test(cfg, trainer.learner.delivered, trainer.evaluations[-1], trainer.best, run_dir)
    except KeyboardInterrupt:
        print("stopped at once: no held-out test; the last checkpoint is the one saved before", flush=True)
    return trainer


def iterate(trainer: SerialTrainer, run_dir: Path, total: int, stop: threading.Event | None = None):
    """The run's loop to ``total`` env steps (or until ``stop`` is set): one ``trainer.step()``, then
    the evaluation and the checkpoint when they are due; yields each step's update metrics (None
    before learning starts) and its evaluation's entry (None when there was none)."""
    cfg = trainer.cfg
    next_eval = (trainer.env_steps // cfg.eval_every + 1) * cfg.eval_every
    next_ckpt = (trainer.env_steps // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    while trainer.env_steps < total and not (stop is not None and stop.is_set()):
        metrics, evaluation = trainer.step(), None
        if trainer.env_steps >= next_eval or trainer.env_steps >= total:
            evaluation = _evaluate(trainer, run_dir, restarts=trainer.env_steps < cfg.total_steps)
            next_eval += cfg.eval_every
        if trainer.env_steps >= next_ckpt or trainer.env_steps >= total:
            save_checkpoint(run_dir / "checkpoint.pt", checkpoint_payload(trainer))
            next_ckpt += cfg.checkpoint_every
        yield metrics, evaluation


@contextlib.contextmanager
def _stop_at_a_step_boundary():
    """A first Ctrl-C (SIGINT) sets the event the loop checks between iterations, so that nothing is
    left half-updated (a soft update, an Adam step); a second one raises KeyboardInterrupt at once.
    Outside the main thread (where signals cannot be caught) the event is never set."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


def _evaluate(trainer: SerialTrainer, run_dir: Path, restarts: bool = True) -> dict:
    """An evaluation of the delivered policy now, with the run's diagnostics and the tactic metrics of
    its games (``combat.tactics``): recorded, offered as the best, drawn and written; the evaluation's entry.
    With ``average_restart``, ``actor_rollback`` or ``policy_choice`` "better" the actor plays beside the average;
    without ``restarts`` neither restart is made: off the schedule (at a Ctrl-C), so that the resumed run trains
    as an uninterrupted one, and at the run's last evaluation, since nothing trains after it (the final policy
    is the one evaluated there, as in the service, whose learner has stopped by then)."""
    cfg, learner = trainer.cfg, trainer.learner
    learner.deliver_actor = False  # the average plays first
    win, tactics = evaluate_with_tactics(learner.delivered, cfg, cfg.eval_episodes)
    preference = trainer.critic_preference()  # of the actor as evaluated, before a rollback replaces it
    beside, actor_tactics = _the_actor_beside_the_average(trainer, win, restarts=restarts)
    if beside.get("delivered") == "actor":
        win, tactics = beside["actor_win_rate"], actor_tactics
    entry = {"env_steps": trainer.env_steps, "win_rate": win, "diagnostics": {**trainer.diagnose(), **preference},
             "tactics": tactics, **beside}
    trainer.evaluations.append(entry)
    if cfg.keep_best:
        trainer.best.offer(win, trainer.env_steps, cfg, learner.policy)
    plot_curve(trainer, run_dir / "win_rate.png")
    (run_dir / "evaluations.json").write_text(json.dumps(trainer.evaluations, indent=1))
    return entry


def _the_actor_beside_the_average(trainer: SerialTrainer, average_win: float,
                                  restarts: bool = True) -> tuple[dict, dict | None]:
    """``bicnet.evaluation.actor_beside_average`` where an option asks for it, and what it decides: the
    average restarts from the actor, the actor from the average or the best kept (only with ``restarts``), or
    the actor is delivered until the next evaluation; ``({}, None)`` else."""
    cfg, learner = trainer.cfg, trainer.learner
    if not plays_the_actor_beside_the_average(cfg):
        return {}, None
    record, actor_tactics = actor_beside_average(learner.exploring, cfg, average_win, cfg.eval_episodes,
                                                 best_win=trainer.best.win_rate, restarts=restarts)
    if record["average_restarted"]:
        learner.restart_average()
    if record["actor_rolled_back"]:
        learner.rollback_actor(trainer.best.weights if record["rolled_back_to"] == "best" else None)
    learner.deliver_actor = record["delivered"] == "actor" and not record["average_restarted"]
    return record, actor_tactics


def _learning_info(metrics: dict | None) -> str:
    """The last update's mean Q and losses for the progress bar: a critic that stays at its initial
    output, or a Q that runs away, shows here before the win rate says anything."""
    if metrics is None:
        return "learning not started"
    return f"Q {metrics['mean_q']:+.2f}  critic loss {metrics['critic_loss']:.3g}"


def _resume(trainer: SerialTrainer, payload: dict, path: str) -> None:
    """Load a checkpoint's state into ``trainer``; CheckpointError (a ValueError) if it does not fit."""
    try:
        trainer.load_state_dict(payload["state"])
    except (RuntimeError, ValueError, KeyError, TypeError) as err:
        saved = payload.get("config") if isinstance(payload.get("config"), dict) else {}
        differ = [f"{k} {saved[k]!r} (this run: {getattr(trainer.cfg, k)!r})" for k in SERIAL_KEYS
                  if k in saved and saved[k] != getattr(trainer.cfg, k)]
        lines = str(err).strip().splitlines()
        detail = ("it was saved with " + ", ".join(differ)) if differ else (lines[0] if lines else type(err).__name__)
        message = f"checkpoint {str(path)!r} does not fit this run's networks and buffers: {detail}"
        raise CheckpointError(message) from err


def checkpoint_payload(trainer: SerialTrainer) -> dict:
    return {"model": trainer.cfg.model, "config": cfgmod.to_dict(trainer.cfg), "state": trainer.state_dict()}


def add_arguments(p) -> None:
    p.add_argument("--serial", action="store_true", help="train in this one process (required: the distributed "
                   "service is `bicnet up`)")
    p.add_argument("--steps", type=int, help="env steps to train to (default: total_steps)")
    p.add_argument("--resume", help="continue from this checkpoint")
    cfgmod.add_cli_flags(p)


def run(args) -> int:
    if not args.serial:
        raise ValueError("bicnet train trains in one process: give --serial. The distributed service (replay, "
                         "actors, learner, evaluator) is `bicnet up`, with the same config flags")
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be a positive number of env steps, got {args.steps}")
    cfg = cfgmod.from_args(args)
    cfgmod.resolve_device(cfg.device)  # a GPU this machine lacks: stop here, not in the first update
    output_dir(cfg.run_dir, "--run-dir")
    started = time.time()
    trainer = train(cfg, steps=args.steps, resume=args.resume)
    run_dir = Path(cfg.run_dir)
    lines = summary_lines(model=cfg.model, scenario=cfg.scenario, env_steps=trainer.env_steps,
                          total_steps=args.steps or cfg.total_steps, updates=trainer.learner.updates,
                          seconds=time.time() - started, test=trainer.test, best_path=run_dir / BEST_POLICY,
                          again=f"the curve {run_dir / 'win_rate.png'}, the evaluations {run_dir / 'evaluations.json'}",
                          resume=f"add --resume {run_dir / 'checkpoint.pt'} to the same command")
    for line in lines:
        print(line)
    return 0

