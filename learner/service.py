"""``bicnet learner``: trains from the replay server, publishes weights, tracks the run in MLflow.

At start the learner resumes from ``{run_dir}/checkpoint.pt`` if there is one (same run id, same
MLflow run, step counters, networks, optimisers and stream positions), else opens a new MLflow
run with the whole config as params. It then writes the run metadata to Redis (actors and the
evaluator read it) and publishes its weights, and loops:

- once the replay holds ``learning_starts`` transitions: sample a minibatch, ``Learner.update``, and
  for a prioritised replay send back the minibatch's |TD errors| as its new priorities;
  at most ``updates_per_insert`` updates per transition in the replay (by default the serial
  trainer's ratio, ``updates_per_step / num_envs``), so that slow actors are not over-fitted to;
- every ``publish_every`` updates: publish the actor's weights as the next version, unless a
  tensor is not finite (then it is logged, counted as ``nonfinite_refused``, and not published);
- every ``status_every`` seconds: read the episode stream (env steps are the summed lengths of the
  actors' finished episodes) and the evaluation stream, write the status hash;
- every ``log_every`` seconds: MLflow metrics at step = env steps;
- every ``checkpoint_every`` env steps, at ``total_steps`` and on SIGTERM/SIGINT: an atomic
  checkpoint (also logged as an MLflow artifact, with the win-rate curve PNG).

When env steps reach ``total_steps`` the status says ``finished`` (actors then stop), the final
model is logged, and the MLflow run is closed. Redis outages are ridden out: training goes on, and
the metadata and weights are written again once Redis is back.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import proto
from bicnet import config as cfgmod
from bicnet import machine
from bicnet.diagnostics import won_share
from bicnet.exploration import TRAIN_WINDOW
from control import coordination as co
from control import process
from control import settings as st
from control.settings import setting

log = logging.getLogger("bicnet.learner")

DEFAULT_SAMPLE = "tcp://127.0.0.1:5556"
SAMPLE_TIMEOUT = 5.0  # seconds a minibatch may take before the learner logs and goes on
RATE_WINDOW = 5.0  # seconds over which the status hash's rates are measured
STATS_TIMEOUT = 1.0  # seconds for the replay's counters: the server answers them at once when it is up


@dataclass
class LearnerSettings:
    """The learner service's own settings (the algorithm's are TrainConfig's; ``control.settings``:
    each a flag and a variable)."""

    replay_sample: str = setting(DEFAULT_SAMPLE, "the replay server's sample endpoint", env="BICNET_REPLAY_SAMPLE")
    curve_dir: str | None = setting(None, "CURVE key directory (`bicnet keys init`): the replay server's public "
                                    "key and this client's key pair", env="BICNET_CURVE_DIR")
    mlflow_uri: str | None = setting(None, "MLflow tracking URI (none: a SQLite store in the run dir)",
                                     env="MLFLOW_TRACKING_URI")
    experiment: str = setting("bicnet", "MLflow experiment name", env="BICNET_EXPERIMENT")
    publish_every: int = setting(co.PUBLISH_EVERY, "updates between weight publications",
                                 env="BICNET_PUBLISH_EVERY", low=1)
    updates_per_insert: float | None = setting(None, "most updates per transition inserted (none: updates_per_step "
                                               "/ num_envs; 0: no limit)", env="BICNET_UPDATES_PER_INSERT", low=0)
    prefetch: int = setting(4, "minibatches the replay client prefetches", env="BICNET_PREFETCH", low=1)
    torch_threads: int = setting(1, "CPU threads of torch: the networks are small and the cores are shared with "
                                 "actors, where more threads make updates slower, not faster",
                                 env="BICNET_TORCH_THREADS", low=1)
    status_every: float = setting(1.0, "seconds between reads of the episode stream and writes of the status hash",
                                  env="BICNET_STATUS_EVERY", low=0, open_low=True)
    log_every: float = setting(5.0, "seconds between MLflow metric logs", env="BICNET_LOG_EVERY", low=0,
                               open_low=True)


class LearnerService:
    """The learner's state and loop; ``run(stop)`` is the service, ``step()`` one iteration of it."""

    def __init__(self, cfg, coord: co.Coordinator, replay, tracker, settings: LearnerSettings | None = None):
        import torch

        from bicnet.agent import build_env, build_learner
        from bicnet.learning import UpdateLoop

        self.cfg, self.coord, self.replay, self.tracker = cfg, coord, replay, tracker
        self.settings = settings or LearnerSettings()
        torch.manual_seed(cfg.seed)
        self.learner = build_learner(cfg, build_env(cfg, 1, seed=cfg.seed, stochastic_attack=False))
        # the update loop the serial trainer runs too, on the replay server, publishing every publish_every updates
        self.updates = UpdateLoop(cfg, self.learner, replay, prioritized=lambda: bool(self._replay_counter(
            "prioritized")), publish=self._publish_if_redis, publish_every=self.settings.publish_every)
        self.run_dir = Path(cfg.run_dir)
        self.checkpoint_path = self.run_dir / "checkpoint.pt"
        self.run_id = uuid.uuid4().hex[:12]
        self.mlflow_run_id: str | None = None
        self.env_steps = 0
        self.version = -1  # latest published weights version
        self.nonfinite_refused = 0
        self.average_restarts = 0  # of the policy average, asked by the evaluator (average_restart)
        self.actor_rollbacks = 0  # of the actor to its average, asked by the evaluator (actor_rollback)
        self.episodes: list[dict] = []  # won, return, length, env_steps, actor_id, weights_version
        self.evaluations: list[dict] = []  # env_steps, win_rate, version
        self.cursors = {"episodes": "0-0", "evals": "0-0"}  # Redis stream positions read so far
        self._latest: proto.Weights | None = None  # the last weights this process published
        self._latest_at = (-1, -1)  # the updates and env steps they had seen
        self._announced = False  # metadata and weights are in Redis
        self._counters: dict[str, float] = {}
        self._counters_at = -1.0
        self.redis_backoff = process.Backoff("learner: redis", logger=log)
        self.replay_backoff = process.Backoff("learner: replay server", logger=log)
        self._window = _Window()  # between MLflow logs
        self._status_window = _Window()  # for the live rates in the status hash
        self._rates: dict = {"env_steps_s": None, "updates_s": None}
        self._next_status = self._next_log = 0.0
        self._next_ckpt = cfg.checkpoint_every
        self.learning = False
        self.stopping = False

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        if self.checkpoint_path.exists():
            self._resume()
        else:
            self.mlflow_run_id = self.tracker.start(params=_params(self.cfg, self.settings),
                                                    name=f"{self.cfg.model}-{self.cfg.scenario}-{self.run_id}")
            try:
                self.cursors = {name: self.coord.stream_end(name) for name in self.cursors}
            except co.REDIS_ERRORS as err:  # Redis not up yet: then it holds nothing old either
                self.redis_backoff.failed(err)
        self._next_ckpt = (self.env_steps // self.cfg.checkpoint_every + 1) * self.cfg.checkpoint_every
        for window in (self._window, self._status_window):  # rates count from here, not from zero
            window.env_steps, window.updates = self.env_steps, self.learner.updates
        cfgmod.save(self.cfg, self.run_dir / "config.toml")
        if self.env_steps < self.cfg.total_steps:  # the machine that trains from here (bicnet.machine)
            machine.record(self.run_dir, self.env_steps, warn=log.warning)
        self._talk_to_redis()

    def metadata(self) -> proto.RunMetadata:
        return proto.RunMetadata(run_id=self.run_id, scenario=self.cfg.scenario, model=self.cfg.model,
                                 config=cfgmod.to_dict(self.cfg), mlflow_run_id=self.mlflow_run_id)

    def _announce(self) -> None:
        """Write the run metadata and publish the weights (again, after a Redis outage: Redis may have
        come back empty). Versions go on from the highest one stored, which after a restart may be
        past this checkpoint's."""
        self.coord.clear_final_test()
        self.coord.publish_run(self.metadata())
        if self._latest is None:
            published = self.coord.weights_version()
            self.version = max(self.version, published if published is not None else -1)
            self.publish()
        else:
            self.coord.publish_weights(self._latest, env_steps=self.env_steps, updates=self.learner.updates)
        self._announced = True

    # ------------------------------------------------------------------ weights
    def publish(self) -> bool:
        """Publish the actor's weights as the next version; False (and counted) if any is not finite."""
        weights = co.weights_message(self.learner.actor, version=self.version + 1, model=self.cfg.model,
                                     average=self.learner.actor_average)
        bad = co.nonfinite_tensors(weights)
        if bad:
            self.nonfinite_refused += 1
            log.error("not publishing weights after update %d: non-finite values in %s (%d refused so far)",
                      self.learner.updates, ", ".join(bad[:5]), self.nonfinite_refused)
            return False
        self.coord.publish_weights(weights, env_steps=self.env_steps, updates=self.learner.updates)
        self.version = weights.version
        self._latest, self._latest_at = weights, (self.learner.updates, self.env_steps)
        return True

    def _publish_final(self) -> None:
        try:
            self.publish()
        except co.REDIS_ERRORS as err:
            log.warning("the last weights (update %d) are not published: redis unreachable (%s)",
                        self.learner.updates, err)

    # ------------------------------------------------------------------ the loop
    def step(self) -> bool:
        """One iteration: an update if the replay allows one, and whatever is due; False once finished."""
        updated = self._train()
        now = time.monotonic()
        if now >= self._next_status:
            self._next_status = now + self.settings.status_every
            self._talk_to_redis()
        if now >= self._next_log:
            self._next_log = now + self.settings.log_every
            self.log_metrics()
        if self.env_steps >= self._next_ckpt and not self.finished:  # the final one is stop()'s
            self._next_ckpt = (self.env_steps // self.cfg.checkpoint_every + 1) * self.cfg.checkpoint_every
            self.checkpoint()
        if not updated:
            time.sleep(0.01)  # nothing to learn from yet: do not spin
        return not self.finished

    @property
    def finished(self) -> bool:
        return self.env_steps >= self.cfg.total_steps

    def state(self) -> str:
        """What the status tells the others. "finished" only from stop(), after the final weights are
        published: the evaluator tests the latest weights as soon as it reads it."""
        if not self.stopping:
            return "running"
        return "finished" if self.finished else "stopped"

    def _train(self) -> bool:
        if not self.replay_backoff.ready():
            return False
        try:
            updated = self._update()
            if updated:  # a minibatch came: the server is there
                self.replay_backoff.succeeded()
            return updated
        except TimeoutError as err:  # the replay server is away or holds minibatches back: wait it out
            self.replay_backoff.failed(err)
            return False

    def _update(self) -> bool:
        cfg = self.cfg
        if not self.learning:
            size = self._replay_counter("size")
            self.learning = size is not None and size >= max(cfg.learning_starts, cfg.batch_size)
            if not self.learning:
                return False
        if not self._may_update():
            return False
        metrics = dataclasses.asdict(self.updates.update(self.env_steps))
        if metrics.pop("skipped"):  # the networks were left as they were: nothing of it enters the means
            if self.learner.skipped <= 10 or self.learner.skipped % 1000 == 0:
                log.error("update %d skipped: its minibatch gave a non-finite loss or gradient (%d skipped so far); "
                          "the weights and the optimisers' state are the last good ones", self.learner.updates,
                          self.learner.skipped)
        else:
            self._window.add(metrics)
        return True

    def _publish_if_redis(self) -> None:
        """The update loop's publish hook: the weights to Redis, unless Redis is away (then later)."""
        if not self.redis_backoff.ready():
            return
        try:
            self.publish()
        except co.REDIS_ERRORS as err:
            self.redis_backoff.failed(err)

    def _may_update(self) -> bool:
        ratio = self.settings.updates_per_insert
        ratio = self.cfg.updates_per_step / self.cfg.num_envs if ratio is None else ratio
        if ratio <= 0:
            return True
        inserted = self._replay_counter("inserted")
        return inserted is None or self.learner.updates < ratio * inserted

    def _replay_counter(self, name: str) -> float | None:
        """A counter of the replay (size, inserted) from its stats, asked at most every 0.2 s."""
        stats = getattr(self.replay, "stats", None)
        if not callable(stats):  # an in-process buffer (uniform)
            return {"size": len(self.replay), "inserted": getattr(self.replay, "inserted", None)}.get(name)
        now = time.monotonic()
        if now - self._counters_at > 0.2 and self.replay_backoff.ready():
            self._counters_at = now
            try:
                self._counters = stats(timeout=STATS_TIMEOUT)
            except TimeoutError as err:  # keep the last numbers, and ask again after a back-off
                self.replay_backoff.failed(err)
        return self._counters.get(name)

    def _talk_to_redis(self) -> None:
        if not self.redis_backoff.ready():
            return
        try:
            if self.redis_backoff.down or not self._announced or not self.coord.has_run():
                self._announce()
            self._read_streams()
            self._restart_if_asked()
            self._deliver_as_the_evaluator_says()
            self.coord.set_status(self.status())
            self.redis_backoff.succeeded()
        except co.REDIS_ERRORS as err:
            self.redis_backoff.failed(err)

    def _read_streams(self) -> None:
        results, self.cursors["episodes"] = self.coord.read_episodes(self.cursors["episodes"])
        for r in results:
            self.env_steps += r.length
            self.episodes.append({"won": r.won, "return": r.return_, "length": r.length, "env_steps": self.env_steps,
                                  "actor_id": r.actor_id, "weights_version": r.weights_version})
            self.updates.episode_finished(r.return_)
        evals, self.cursors["evals"] = self.coord.read_evals(self.cursors["evals"])
        for e in evals:
            self.evaluations.append({"env_steps": e["env_steps"], "win_rate": e["win_rate"], "version": e["version"]})
            self.tracker.log_metrics({"eval_win_rate": e["win_rate"]}, step=e["env_steps"])
            log.info("evaluation of weights version %d (%d env steps): win rate %.2f over %d games", e["version"],
                     e["env_steps"], e["win_rate"], e["episodes"])

    def _restart_if_asked(self) -> None:
        """The evaluator's requests, each from the weights it evaluated (checked first: this run's model,
        finite, this network's shapes): ``average_restart``, the policy average becomes their actor and
        averages on; ``actor_rollback``, the actor becomes their average and learns on."""
        if self.learner.actor_average is None:
            return
        for kind, into, what, why in (
                ("average_restart", self.learner.actor_average, "the policy average", "the actor out-won it"),
                ("actor_rollback", self.learner.actor, "the actor", "the average out-won it")):
            weights = self.coord.take_restart(kind)
            if weights is None:
                continue
            problem = ", ".join(co.nonfinite_tensors(weights)[:5])
            if not problem:
                try:  # the rollback loads the message's average, the restart its actor
                    co.load_weights(into, weights, model=self.cfg.model, delivered=kind == "actor_rollback")
                except ValueError as err:
                    problem = str(err)
            if problem:
                log.error("not restarting %s from weights version %d: %s", what, weights.version, problem)
                continue
            if kind == "average_restart":
                self.average_restarts += 1
            else:
                self.actor_rollbacks += 1
            log.info("%s restarts from weights version %d (%s)", what, weights.version, why)

    def _deliver_as_the_evaluator_says(self) -> None:
        """``policy_choice`` "better": the actor or its average, whichever won more of the last evaluation,
        is what this learner's checkpoints deliver (``bicnet eval`` plays it)."""
        if self.cfg.policy_choice != "better" or self.learner.actor_average is None:
            return
        policy = self.coord.delivered()
        if policy in ("actor", "average"):
            self.learner.deliver_actor = policy == "actor"
        elif policy is not None:
            log.error("ignoring the evaluator's choice of the delivered policy: %r is neither actor nor average",
                      policy)

    # ------------------------------------------------------------------ numbers
    def train_win_rate(self) -> float | None:
        recent = self.episodes[-TRAIN_WINDOW:]
        return float(np.mean([e["won"] for e in recent])) if recent else None

    def actor_numbers(self) -> dict:
        """actors_alive (unexpired heartbeats) and weights_lag (mean versions behind the latest)."""
        actors = self.coord.actors()
        lags = [self.version - b.weights_version for b in actors.values()]
        return {"actors_alive": len(actors), "weights_lag": float(np.mean(lags)) if lags else None}

    def status(self) -> dict:
        rates = self._status_rates()
        return {
            "state": self.state(), "run_id": self.run_id,
            "mlflow_run_id": self.mlflow_run_id or "", "mlflow_uri": self.tracker.uri,
            "env_steps": self.env_steps, "updates": self.learner.updates,
            "updates_s": rates["updates_s"], "env_steps_s": rates["env_steps_s"], "replay_size": self.replay_size(),
            "train_win_rate": self.train_win_rate(),
            "eval_win_rate": self.evaluations[-1]["win_rate"] if self.evaluations else None,
            "weights_version": self.version, **self.actor_numbers(),
            "nonfinite_refused": self.nonfinite_refused, "skipped_updates": self.learner.skipped,
            "average_restarts": self.average_restarts, "actor_rollbacks": self.actor_rollbacks,
            "replay_refused_values": self.replay_refused_values(), "time": time.time(),
        }

    def _status_rates(self) -> dict:
        """env steps/s and updates/s over the last ``RATE_WINDOW`` seconds or more (episode reports
        come in lumps: a shorter window jumps about)."""
        window = self._status_window
        if time.monotonic() - window.t >= RATE_WINDOW:
            self._rates = window.flush(self.env_steps, self.learner.updates, None)
        return self._rates

    def replay_size(self) -> int | None:
        size = self._replay_counter("size")
        return int(size) if size is not None else None

    def replay_refused_values(self) -> int | None:
        """Batches the replay server refused for their values (non-finite, actions out of range)."""
        counts = [self._replay_counter(k) for k in ("refused_nonfinite", "refused_range")]
        return None if None in counts else int(sum(counts))

    def log_metrics(self) -> None:
        """Losses, Q, rates, win rate, replay size and actors' weight lag at step = env steps."""
        recent = self.episodes[-TRAIN_WINDOW:]
        metrics = self._window.flush(self.env_steps, self.learner.updates, getattr(self.replay, "wait_time", None))
        metrics.update({
            "train_win_rate": self.train_win_rate(),
            "episode_return": float(np.mean([e["return"] for e in recent])) if recent else None,
            "episode_length": float(np.mean([e["length"] for e in recent])) if recent else None,
            "replay_size": self.replay_size(), "updates": self.learner.updates, "weights_version": self.version,
            "nonfinite_refused": self.nonfinite_refused, "skipped_updates": self.learner.skipped,
            "replay_refused_values": self.replay_refused_values(),
            "replay_won_share": won_share(self.episodes, self.replay_size() or 0),
        })
        try:
            metrics.update(self.actor_numbers())
        except co.REDIS_ERRORS:
            pass  # the outage is logged by the status path
        self.tracker.log_metrics(metrics, step=self.env_steps)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {**self.updates.state_dict(), "env_steps": self.env_steps, "version": self.version,
                "nonfinite_refused": self.nonfinite_refused, "average_restarts": self.average_restarts,
                "actor_rollbacks": self.actor_rollbacks,
                "episodes": self.episodes, "evaluations": self.evaluations, "cursors": dict(self.cursors),
                "run_id": self.run_id, "mlflow_run_id": self.mlflow_run_id}

    def load_state_dict(self, state: dict) -> None:
        self.updates.load_state_dict(state)
        self.env_steps, self.version = int(state["env_steps"]), int(state["version"])
        self.nonfinite_refused = int(state["nonfinite_refused"])
        self.average_restarts = int(state.get("average_restarts", 0))  # (none in older checkpoints)
        self.actor_rollbacks = int(state.get("actor_rollbacks", 0))
        self.episodes, self.evaluations = list(state["episodes"]), list(state["evaluations"])
        self.cursors = dict(state["cursors"])
        self.run_id, self.mlflow_run_id = state["run_id"], state["mlflow_run_id"]

    @property
    def zero_order(self):
        """GMEZO's zero-order exploration (the update loop's), or None."""
        return self.updates.zero_order

    def checkpoint(self) -> Path:
        """Write the checkpoint atomically, and the curve PNG; both also go to MLflow."""
        from bicnet.checkpoint import save_checkpoint
        from bicnet.plots import plot_curve

        save_checkpoint(self.checkpoint_path, {"model": self.cfg.model, "config": cfgmod.to_dict(self.cfg),
                                               "state": self.state_dict()})
        self.tracker.log_artifact(self.checkpoint_path, "checkpoints")
        if self.episodes or self.evaluations:  # an empty plot says nothing
            plot_curve(self, self.run_dir / "win_rate.png")
            self.tracker.log_artifact(self.run_dir / "win_rate.png")
        log.info("checkpoint at %d env steps, %d updates -> %s", self.env_steps, self.learner.updates,
                 self.checkpoint_path)
        return self.checkpoint_path

    def _resume(self) -> None:
        from bicnet.checkpoint import load_checkpoint

        payload = load_checkpoint(self.checkpoint_path, expect_model=self.cfg.model)
        from bicnet.agent import check_same_run

        check_same_run(payload, self.cfg, self.checkpoint_path)
        self.load_state_dict(payload["state"])
        self.mlflow_run_id = self.tracker.start(params={}, name="", run_id=self.mlflow_run_id)
        log.info("resumed run %s from %s: %d env steps, %d updates, weights version %d, MLflow run %s", self.run_id,
                 self.checkpoint_path, self.env_steps, self.learner.updates, self.version, self.mlflow_run_id)

    # ------------------------------------------------------------------ the service
    def run(self, stop: threading.Event) -> None:
        while not stop.is_set() and self.step():
            pass
        self.stop()

    def stop(self) -> None:
        """Final checkpoint, status and numbers; the final model and curve to MLflow when finished."""
        self.stopping = True
        if self._latest is not None and self._latest_at != (self.learner.updates, self.env_steps):
            # the evaluator tests exactly the weights of the final checkpoint, under its env steps: even when
            # the last env steps came without an update (a resumed run's few steps can arrive all at once)
            self._publish_final()
        self._talk_to_redis()
        self.log_metrics()
        path = self.checkpoint()
        if self.finished:
            self.tracker.log_artifact(path, "model")
        self.tracker.finish("FINISHED" if self.finished else "KILLED")
        log.info("%s at %d env steps, %d updates, weights version %d",
                 "finished" if self.finished else "stopped", self.env_steps, self.learner.updates, self.version)


class _Window:
    """Sums of update metrics and the counters at the last flush: means and rates per interval."""

    def __init__(self):
        self.sums: dict[str, float] = {}
        self.n = 0
        self.t = time.monotonic()
        self.env_steps = self.updates = 0
        self.wait = None

    def add(self, metrics: dict) -> None:
        for k, v in metrics.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
        self.n += 1

    def rates(self, env_steps: int, updates: int) -> dict:
        dt = max(time.monotonic() - self.t, 1e-9)
        return {"env_steps_s": (env_steps - self.env_steps) / dt, "updates_s": (updates - self.updates) / dt}

    def flush(self, env_steps: int, updates: int, wait_time: float | None) -> dict:
        dt = max(time.monotonic() - self.t, 1e-9)
        out = self.rates(env_steps, updates)
        out.update({k: v / self.n for k, v in self.sums.items()} if self.n else {})
        if wait_time is not None:
            out["replay_wait_share"] = (wait_time - self.wait) / dt if self.wait is not None else None
            self.wait = wait_time
        self.sums, self.n, self.t, self.env_steps, self.updates = {}, 0, time.monotonic(), env_steps, updates
        return out


# the service settings that shape the training (not where things are: no URL goes into MLflow)
PARAM_SETTINGS = ("publish_every", "updates_per_insert", "status_every", "log_every")


def _params(cfg, settings: LearnerSettings) -> dict:
    return {**cfgmod.to_dict(cfg), **{f"service.{k}": getattr(settings, k) for k in PARAM_SETTINGS}}


# ---------------------------------------------------------------------- the command
def add_arguments(p: argparse.ArgumentParser) -> None:
    cfgmod.add_cli_flags(p)
    co.add_redis_flag(p)
    st.add_flags(p, LearnerSettings)


def config_from_args(args):
    """TrainConfig from flags; ``--run-dir`` falls back to BICNET_RUN_DIR before the config default."""
    if args.run_dir is None and os.environ.get("BICNET_RUN_DIR"):
        args.run_dir = os.environ["BICNET_RUN_DIR"]
    return cfgmod.from_args(args)


def run(args) -> int:
    settings = st.from_args(LearnerSettings, args)
    cfg = config_from_args(args)
    cfgmod.resolve_device(cfg.device)  # a GPU this machine lacks: one error line, before anything starts
    process.setup_logging("learner")
    import torch

    torch.set_num_threads(settings.torch_threads)
    stop = process.stop_on_signals()
    from control.keys import client_keys
    from learner.tracking import Tracker, default_uri
    from replay.client import RemoteReplay

    Path(cfg.run_dir).mkdir(parents=True, exist_ok=True)
    tracker = Tracker(settings.mlflow_uri or default_uri(cfg.run_dir), settings.experiment)
    coord = co.Coordinator(co.redis_url(args), namespace=args.namespace)
    curve = client_keys(settings.curve_dir) if settings.curve_dir else None
    replay = RemoteReplay(settings.replay_sample, prefetch=settings.prefetch, timeout=SAMPLE_TIMEOUT, curve=curve)
    service = LearnerService(cfg, coord, replay, tracker, settings)
    try:
        service.start()
        process.ready(f"learner ready: run {service.run_id} ({cfg.model} on {cfg.scenario}), MLflow run "
                      f"{service.mlflow_run_id} at {tracker.uri}, {service.env_steps} env steps, weights version "
                      f"{service.version}, redis {co.redact(args.redis_url)}, replay {settings.replay_sample}")
        service.run(stop)
    finally:
        replay.close()
        coord.close()
    process.skip_exit_gc()
    return 0
