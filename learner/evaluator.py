"""``bicnet evaluator``: the greedy policy of each new weights version against the built-in AI.

A process of its own, so that training never waits for evaluation. It reads the run metadata from
Redis, then whenever a weights version at least ``--every`` versions past the last one it evaluated
is announced (it always takes the latest, skipping versions published while it was busy), it
plays ``eval_episodes`` greedy games (100 by default, the paper's count) with
``bicnet.evaluation.evaluate_with_tactics``, records one more greedy episode as a GIF, and writes the result
to the Redis ``evals`` stream, from which the learner logs ``eval_win_rate`` to MLflow. The GIF goes
to MLflow as an artifact of the run (``eval/``) directly from here, when a tracking URI is known, and
so do the tactic metrics of those games (``tactics/``, ``combat.tactics``) and the decisions'
diagnostics (``diagnostics/``).

Like the serial trainer it keeps the best policy it has evaluated (``keep_best``):
``OUT_DIR/best_policy.pt`` (also to MLflow, ``best/``), which a restarted evaluator of the same run
picks up again; and once the learner has finished (or ``bicnet up`` stopped the run), it evaluates
the last weights the learner published, whether or not a version was due, then tests that final
and the best policy on held-out games (``test.json``; MLflow metrics ``test_win_rate_final`` and
``test_win_rate_best``), as ``bicnet train --serial`` does.
"""

from __future__ import annotations

import argparse
import logging
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import proto
from bicnet import config as cfgmod
from bicnet import diagnostics
from bicnet.agent import build_env, build_policy
from bicnet.checkpoint import CheckpointError
from bicnet.evaluation import (
    BEST_POLICY,
    EVAL_SEED,
    TEST_RESULT,
    BestPolicy,
    actor_beside_average,
    evaluate_with_tactics,
    held_out_test,
    plays_the_actor_beside_the_average,
)
from combat.env import CombatEnv
from control import coordination as co
from control import process
from control import settings as st
from control.settings import setting

log = logging.getLogger("bicnet.evaluator")

PROBE_GAMES = 20  # games of the built-in AI whose states the decisions are compared on


def record_greedy_episode(policy, cfg, path: str | Path, *, seed: int = EVAL_SEED, scale: float = 0.6) -> Path:
    """Play one greedy episode of ``cfg.scenario`` with ``policy.act`` and write it as a GIF."""
    from bicnet.recording import play_and_record

    return play_and_record(cfg.scenario, cfg.model, seed, path, max_steps=cfg.max_steps, frame_skip=cfg.frame_skip,
                           scale=scale, max_frames=150, act=policy.act, progress=False).gif


class Evaluator:
    """Evaluates weights versions of one run; ``run(stop)`` is the service, ``evaluate`` one evaluation."""

    def __init__(self, cfg, coord: co.Coordinator, out_dir: str | Path, *, every: int = 1,
                 episodes: int | None = None, tracker=None, gif: bool = True, run_id: str | None = None):
        # the weights it loads are the delivered policy (the average, if any) into a plain actor
        self.cfg = replace(cfg, device="cpu")  # the run's own (its best_policy.pt records it)
        self.coord, self.out_dir, self.every, self.tracker, self.gif = coord, Path(out_dir), every, tracker, gif
        self.episodes = episodes or cfg.eval_episodes
        self.policy = build_policy(self.cfg, build_env(self.cfg, 1, seed=0, stochastic_attack=False))
        self.beside = plays_the_actor_beside_the_average(cfg)  # the actor plays too (restarts, policy_choice)
        self.actor = None  # the actor's network, for that
        self.mlflow: tuple[str | None, str | None] = (None, None)  # (URI or None: the learner's, run id)
        self.last_version: int | None = None
        self.results: list[dict] = []
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.run_id = run_id
        self.best = BestPolicy(self.out_dir / BEST_POLICY)  # the policy of the best evaluation so far
        self._pick_up_saved_best()
        self.test: dict | None = None  # the held-out test of the final and the best policy, once the run is done
        self.probe: diagnostics.DecisionProbe | None = None  # fixed states, for the decisions' flips

    def _pick_up_saved_best(self) -> None:
        """The best a previous evaluator of this same run kept, so that a restart does not forget it."""
        if self.run_id is None:
            return
        try:
            saved = self.best.load_file()
        except CheckpointError as err:
            log.warning("ignoring %s: %s", self.best.path, err)
            saved = None
        if saved is None or saved.get("run_id") != self.run_id:  # another run's: overwritten by the first evaluation
            self.best = BestPolicy(self.best.path)
            return
        log.info("the best policy so far: %s (%d env steps, win rate %.2f)", self.best.path, saved["env_steps"],
                 saved["win_rate"])

    def _tracker(self):
        """The learner's MLflow run, opened at the first GIF (the learner's status names its store)."""
        uri, run_id = self.mlflow
        if self.tracker is None and run_id:
            from learner.tracking import Tracker

            uri = uri or self.coord.status().get("mlflow_uri")
            if uri:
                self.tracker = Tracker(uri)
                self.tracker.run_id = run_id
        return self.tracker

    def due(self, version: int | None) -> bool:
        return version is not None and (self.last_version is None or version >= self.last_version + self.every)

    def evaluate(self, weights: proto.Weights, env_steps: int) -> dict:
        """Play the games, record the GIF, write the result to Redis (and the GIF, the tactic metrics and
        the diagnostics to MLflow); the result, with the tactic metrics under ``tactics``."""
        co.load_weights(self.policy.network, weights, model=self.cfg.model, delivered=True)
        win, tactics = evaluate_with_tactics(self.policy, self.cfg, self.episodes)
        beside, actor_tactics = self._the_actor_beside_the_average(weights, win)
        if beside.get("delivered") == "actor":  # what the run delivers is that actor now
            win, tactics = beside["actor_win_rate"], actor_tactics
        gif = ""
        if self.gif:
            path = record_greedy_episode(self.policy, self.cfg, self.out_dir / f"eval_v{weights.version:05d}.gif")
            gif = str(path)
            tracker = self._tracker()
            if tracker is not None:
                tracker.log_artifact(path, "eval")
        if self.cfg.keep_best:
            self._keep_if_best(win, env_steps, weights.version)
        self._log_diagnostics(env_steps)
        self._log_tactics(tactics, env_steps)
        result = {"version": weights.version, "env_steps": env_steps, "win_rate": win, "episodes": self.episodes,
                  "gif": gif}
        self.coord.report_eval(**result)
        result["tactics"] = tactics  # not in the Redis stream: the learner logs nothing of it
        result.update(beside)
        self.results.append(result)
        self.last_version = weights.version
        log.info("weights version %d (%d env steps): win rate %.2f over %d greedy games", weights.version,
                 env_steps, win, self.episodes)
        return result

    def _the_actor_beside_the_average(self, weights: proto.Weights, average_win: float) -> tuple[dict, dict | None]:
        """``bicnet.evaluation.actor_beside_average`` on the actor of ``weights`` where an option asks for it,
        and what it decides, told to the learner over Redis: restart the average from that actor
        (``average_restart``), the actor from that average (``actor_rollback``), or deliver the actor or the
        average (``policy_choice`` "better"); where the
        actor is delivered, this evaluator's policy is that actor. (At the run's last evaluation the learner
        has stopped: the decision is in the test and the best policy written here, not in the learner's
        checkpoint.) ``({}, None)`` when off."""
        if not self.beside or not any(name.startswith(co.AVERAGE_PREFIX) for name in weights.tensors):
            return {}, None
        if self.actor is None:
            self.actor = build_policy(self.cfg, build_env(self.cfg, 1, seed=0, stochastic_attack=False))
        co.load_weights(self.actor.network, weights, model=self.cfg.model)
        record, actor_tactics = actor_beside_average(self.actor, self.cfg, average_win, self.episodes,
                                                     best_win=self.best.win_rate)
        if record["actor_rolled_back"]:
            self.coord.request_restart("actor_rollback", weights if record["rolled_back_to"] == "average"
                                       else self._best_as_weights())
        if record["average_restarted"]:
            self.coord.request_restart("average_restart", weights)
        elif self.cfg.policy_choice == "better":
            self.coord.set_delivered(weights.version, record["delivered"])
        if record["delivered"] == "actor":
            co.load_weights(self.policy.network, weights, model=self.cfg.model)
            log.info("weights version %d: the actor wins %.2f, the average %.2f: %s", weights.version,
                     record["actor_win_rate"], average_win,
                     "the average restarts from the actor" if record["average_restarted"] else "the actor is delivered")
        return record, actor_tactics

    def _best_as_weights(self) -> proto.Weights:
        """The best policy kept, as the weights a rollback to it loads."""
        return co.state_weights(self.best.weights, version=self.best.record.get("weights_version", 0),
                                model=self.cfg.model)

    def _log_diagnostics(self, env_steps: int) -> None:
        """The policy's decisions on fixed states (``bicnet.diagnostics``) to MLflow, ``diagnostics/``."""
        tracker = self._tracker()
        if tracker is None:
            return
        if self.probe is None:  # games of the built-in AI: states a combat passes through
            cfg = self.cfg
            self.probe = diagnostics.DecisionProbe.of_scripted_games(CombatEnv(
                cfg.scenario, PROBE_GAMES, seed=EVAL_SEED, frame_skip=cfg.frame_skip, max_steps=cfg.max_steps,
                auto_reset=False))
        space = build_env(self.cfg, 1, seed=0, stochastic_attack=False).action_space
        stats = diagnostics.policy_stats(self.policy, self.probe.obs, self.probe.alive, space.low, space.high,
                                         self.policy.periodic)
        stats.update(self.probe.changes(self.policy))
        tracker.log_metrics({f"diagnostics/{k}": v for k, v in stats.items()}, step=env_steps)

    def _log_tactics(self, tactics: dict[str, float | None], env_steps: int) -> None:
        """The tactic metrics of the evaluation's games (``combat.tactics.METRICS``) to MLflow, ``tactics/``;
        those that do not apply to the combat (None) are left out."""
        tracker = self._tracker()
        if tracker is not None:
            tracker.log_metrics({f"tactics/{k}": v for k, v in tactics.items()}, step=env_steps)

    def _keep_if_best(self, win: float, env_steps: int, version: int) -> None:
        if self.best.offer(win, env_steps, self.cfg, self.policy.network, run_id=self.run_id,
                           weights_version=version):
            tracker = self._tracker()
            if tracker is not None:
                tracker.log_artifact(self.best.path, "best")

    def finish(self) -> dict | None:
        """The held-out test of the last evaluated (final) and the best policy; None without a best."""
        if not (self.cfg.keep_best and self.best.record is not None and self.results):
            return None
        self.test = held_out_test(self.cfg, self.policy, self.results[-1], self.best, self.out_dir)
        final, best = self.test["final"], self.test["best"]
        log.info("held-out test on %d games: final policy %.2f, best policy (%d env steps) %.2f", self.test["episodes"],
                 final["test_win_rate"], best["env_steps"], best["test_win_rate"])
        tracker = self._tracker()
        if tracker is not None:
            tracker.log_artifact(self.out_dir / TEST_RESULT, "eval")
            tracker.log_metrics({"test_win_rate_final": final["test_win_rate"],
                                 "test_win_rate_best": best["test_win_rate"]}, step=final["env_steps"])
        return self.test

    def poll(self, watcher: co.WeightsWatcher) -> dict | None:
        """Evaluate the latest weights if a due version was announced; the result, or None."""
        if not self.due(watcher.poll()):
            return None
        return self.evaluate_latest(due_only=True)

    def evaluate_latest(self, *, due_only: bool = False) -> dict | None:
        """Evaluate the latest published weights unless they are evaluated already (or, with
        ``due_only``, not ``every`` versions past the last evaluation); the result, or None."""
        info, weights = self.coord.weights_info(), self.coord.fetch_weights()
        if weights is None or (self.last_version is not None and weights.version <= self.last_version):
            return None
        if due_only and not self.due(weights.version):
            return None
        # info and weights are read apart: env_steps belongs to the version info names, close enough if newer
        return self.evaluate(weights, info["env_steps"] if info else 0)

    def run_is_over(self) -> str | None:
        """Why the final test is due: the learner finished the run, or ``bicnet up`` stopped it (Ctrl-C)."""
        if self.coord.learner_state() == "finished":
            return "the learner finished the run"
        if self.coord.final_test_requested():
            return "the run was stopped"
        return None

    def run(self, stop: threading.Event, poll: float = 0.2) -> None:
        watcher = self.coord.watch_weights()
        backoff = process.Backoff("evaluator: redis", logger=log)
        while not stop.is_set():
            if backoff.ready():
                try:
                    self.poll(watcher)
                    why = self.run_is_over()
                    if why:
                        final = self.evaluate_latest()  # the final weights, whether or not a version was due
                        tracker = self._tracker()
                        if final is not None and tracker is not None:  # the learner, gone, logs no more
                            tracker.log_metrics({"eval_win_rate": final["win_rate"]}, step=final["env_steps"])
                        last = self.results[-1] if self.results else None
                        log.info("%s; its last weights%s are evaluated", why,
                                 f" (version {last['version']}, {last['env_steps']} env steps)" if last else "")
                        self.finish()
                        break
                    backoff.succeeded()
                except co.REDIS_ERRORS as err:
                    backoff.failed(err)
            stop.wait(poll)
        watcher.close()


@dataclass
class EvaluatorSettings:
    """The evaluator's settings (``control.settings``: each a flag and a variable)."""

    every: int = setting(1, "evaluate every this many weights versions, the latest one each time",
                         env="BICNET_EVAL_EVERY", low=1)
    episodes: int | None = setting(None, "greedy games per evaluation (none: the run's eval_episodes, 100)",
                                   env="BICNET_EVAL_EPISODES", low=1)
    mlflow_uri: str | None = setting(None, "MLflow tracking URI for the GIFs (none: the learner's, from its status "
                                     "in Redis)", env="MLFLOW_TRACKING_URI")
    out_dir: str | None = setting(None, "where the GIFs go (none: RUN_DIR/eval)", env="BICNET_EVAL_DIR")
    gif: bool = setting(True, "record one greedy episode of every evaluation as a GIF", env="BICNET_EVAL_GIF")


def add_arguments(p: argparse.ArgumentParser) -> None:
    co.add_redis_flag(p)
    st.add_flags(p, EvaluatorSettings)


def run(args) -> int:
    settings = st.from_args(EvaluatorSettings, args)
    process.setup_logging("evaluator")
    import torch

    torch.set_num_threads(1)
    stop = process.stop_on_signals()
    coord = co.Coordinator(co.redis_url(args), namespace=args.namespace)
    meta = coord.wait_run_metadata(stop)
    if meta is None:
        return 0
    cfg = cfgmod.from_dict(meta.config)
    evaluator = Evaluator(cfg, coord, settings.out_dir or Path(cfg.run_dir) / "eval", every=settings.every,
                          episodes=settings.episodes, gif=settings.gif, run_id=meta.run_id)
    evaluator.mlflow = (settings.mlflow_uri, meta.mlflow_run_id)
    process.ready(f"evaluator ready: run {meta.run_id} ({cfg.model} on {cfg.scenario}), {evaluator.episodes} games "
                  f"every {settings.every} weights version(s), redis {co.redact(args.redis_url)}")
    evaluator.run(stop)
    coord.close()
    process.skip_exit_gc()
    return 0
