"""The Redis coordination plane: weights, the actor registry, run metadata, episode results, evaluations.

Every process of a training run (learner, actors, evaluator, ``bicnet up``'s live view) talks to one
Redis. Values that are messages are ``proto`` messages (msgpack header + raw little-endian arrays,
joined into one buffer with ``proto.wire.join``); nothing is pickled. Keys, under a namespace prefix
(``bicnet:`` unless told otherwise, so that one Redis can hold several runs side by side):

    {ns}run               string   RunMetadata: run id, scenario, model, the full TrainConfig, MLflow
                                   run id. Written by the learner at start; actors and the evaluator
                                   read it instead of being given the config by hand.
    {ns}weights           string   Weights of the latest version (actor network only)
    {ns}weights:info      hash     version, env_steps, updates, time of those weights; written in the
                                   same MULTI/EXEC as {ns}weights, so both always agree
    {ns}weights:new       channel  pub/sub: the new version number, published after each new weights;
                                   actors check it between env steps (and fall back to reading
                                   {ns}weights:info after any reconnect, so a missed message is harmless)
    {ns}actor:{id}        string   Heartbeat of actor {id}, with a TTL: an actor that stops beating
                                   drops out of the registry by itself
    {ns}episodes          stream   one entry per finished training episode, field "m": EpisodeResult
                                   (capped at about ``STREAM_MAXLEN`` entries)
    {ns}evals             stream   one entry per evaluation, plain fields: version, env_steps,
                                   win_rate, episodes, gif (path of the recorded episode or "")
    {ns}average_restart   string   Weights the evaluator asks the learner to restart its policy average
                                   from (config average_restart: their actor out-won the average); the
                                   learner takes it (read and deleted in one MULTI/EXEC) and loads the actor
    {ns}actor_rollback    string   Weights the evaluator asks the learner to restart its actor from (config
                                   actor_rollback: their average out-won the actor); taken the same way,
                                   the learner loads their average into its actor
    {ns}delivered         hash     version, policy: "actor" or "average", whichever won more of that
                                   version's evaluation (config policy_choice "better"); the learner delivers it
    {ns}learner:status    hash     the learner's live numbers: state, env_steps, updates, updates_s,
                                   env_steps_s, replay_size, train_win_rate, eval_win_rate,
                                   weights_version, actors_alive, nonfinite_refused, skipped_updates,
                                   replay_refused_values, time

Redis going away is expected (a restart, a network blip): ``Backoff`` spaces the retries of a caller
that keeps working meanwhile and logs the outage once and the recovery once.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
import urllib.parse
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import redis

import proto
from control.process import Backoff
from control.settings import add_flags, setting

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"
NAMESPACE = "bicnet:"
STREAM_MAXLEN = 100_000
PUBLISH_EVERY = 20  # updates between two weights versions, by default (the learner's publish_every)
REDIS_ERRORS = (redis.ConnectionError, redis.TimeoutError, ConnectionRefusedError, OSError)

log = logging.getLogger("control.coordination")


# ---------------------------------------------------------------------- message <-> Redis value
def to_bytes(message: proto.Message) -> bytes:
    """One Redis value holding a proto message."""
    return proto.encode_bytes(message)


def from_bytes(cls: type, data: bytes | None) -> Any:
    """The ``cls`` message stored in ``data`` (None stays None); proto.ProtocolError if it is not one."""
    if data is None:
        return None
    return proto.decode(data, expect=cls)


class Coordinator:
    """One process's view of the coordination plane (see the module docstring for the keys)."""

    def __init__(self, url: str = DEFAULT_REDIS_URL, *, namespace: str = NAMESPACE, timeout: float = 5.0):
        self.url, self.ns = redact(url), namespace  # the URL as logs show it: without its password
        # Short socket timeouts: a dead Redis must fail a call quickly, never hang an actor's loop.
        self.redis = redis.Redis.from_url(url, socket_timeout=timeout, socket_connect_timeout=timeout,
                                          health_check_interval=30)

    def key(self, *parts: Any) -> str:
        return self.ns + ":".join(str(p) for p in parts)

    def ping(self) -> bool:
        return bool(self.redis.ping())

    def close(self) -> None:
        self.redis.close()

    # ------------------------------------------------------------------ run metadata
    def publish_run(self, meta: proto.RunMetadata) -> None:
        self.redis.set(self.key("run"), to_bytes(meta))

    def has_run(self) -> bool:
        """Whether run metadata is stored (False after Redis restarted empty, which a client's
        transparent reconnect may never report as an error)."""
        return bool(self.redis.exists(self.key("run")))

    def clear_run(self) -> None:
        """Forget the run metadata of a stopped part (Redis kept it): the actors and the evaluator of
        the next part wait until its learner, resumed and ready, announces the run again, rather than
        play on the old weights while the learner starts and count those steps against the budget."""
        self.redis.delete(self.key("run"), *(self.key(kind) for kind in RESTARTS), self.key("delivered"))

    def run_metadata(self) -> proto.RunMetadata | None:
        return from_bytes(proto.RunMetadata, self.redis.get(self.key("run")))

    def wait_run_metadata(self, stop: threading.Event, *, poll: float = 0.5) -> proto.RunMetadata | None:
        """The run metadata once a learner has written it (None if ``stop`` is set first); Redis
        being down meanwhile is waited out, not an error."""
        backoff = Backoff(f"redis {self.url}", logger=log)
        announced = False
        while not stop.is_set():
            if backoff.ready():
                try:
                    meta = self.run_metadata()
                    backoff.succeeded()
                    if meta is not None:
                        return meta
                    if not announced:
                        log.info("waiting for a learner to publish the run metadata at %s", self.key("run"))
                        announced = True
                except REDIS_ERRORS as err:
                    backoff.failed(err)
            stop.wait(poll)
        return None

    # ------------------------------------------------------------------ weights
    def publish_weights(self, weights: proto.Weights, *, env_steps: int, updates: int) -> None:
        """Store ``weights`` as the latest version and notify subscribers (one atomic transaction)."""
        info = {"version": weights.version, "env_steps": int(env_steps), "updates": int(updates), "time": time.time()}
        with self.redis.pipeline(transaction=True) as pipe:
            pipe.set(self.key("weights"), to_bytes(weights))
            pipe.hset(self.key("weights", "info"), mapping=info)
            pipe.publish(self.key("weights", "new"), str(weights.version))
            pipe.execute()

    def weights_info(self) -> dict[str, float] | None:
        """version, env_steps, updates, time of the latest weights, or None if none was published."""
        raw = self.redis.hgetall(self.key("weights", "info"))
        if not raw:
            return None
        info = {k.decode(): float(v) for k, v in raw.items()}
        for name in ("version", "env_steps", "updates"):
            info[name] = int(info[name])
        return info

    def weights_version(self) -> int | None:
        raw = self.redis.hget(self.key("weights", "info"), "version")
        return None if raw is None else int(raw)

    def fetch_weights(self) -> proto.Weights | None:
        return from_bytes(proto.Weights, self.redis.get(self.key("weights")))

    def watch_weights(self) -> WeightsWatcher:
        return WeightsWatcher(self)

    # ------------------------------------------------------------------ actor registry
    def heartbeat(self, beat: proto.Heartbeat, ttl: float) -> None:
        self.redis.set(self.key("actor", beat.actor_id), to_bytes(beat), px=max(1, int(ttl * 1000)))

    def actors(self) -> dict[int, proto.Heartbeat]:
        """The actors whose heartbeat has not expired, by id."""
        keys = sorted(self.redis.scan_iter(match=self.key("actor", "*"), count=1000))
        if not keys:
            return {}
        beats = [from_bytes(proto.Heartbeat, v) for v in self.redis.mget(keys) if v is not None]
        return {b.actor_id: b for b in beats}

    # ------------------------------------------------------------------ episode results
    def report_episodes(self, results: Iterable[proto.EpisodeResult]) -> None:
        with self.redis.pipeline(transaction=False) as pipe:
            for result in results:
                pipe.xadd(self.key("episodes"), {"m": to_bytes(result)}, maxlen=STREAM_MAXLEN, approximate=True)
            pipe.execute()

    def read_episodes(self, after: str = "0-0", count: int = 10_000) -> tuple[list[proto.EpisodeResult], str]:
        """Episode results after stream id ``after`` (oldest first) and the id to read after next."""
        entries = self.redis.xread({self.key("episodes"): after}, count=count)
        results = []
        for _, items in entries:
            for entry_id, fields in items:
                after = entry_id.decode()
                results.append(from_bytes(proto.EpisodeResult, fields[b"m"]))
        return results, after

    def stream_end(self, name: str) -> str:
        """The id of the newest entry of stream ``name`` ("0-0" if empty): where a new run starts reading,
        so that a previous run's results in the same namespace are not counted as its own."""
        newest = self.redis.xrevrange(self.key(name), count=1)
        return newest[0][0].decode() if newest else "0-0"

    # ------------------------------------------------------------------ evaluations
    def report_eval(self, *, version: int, env_steps: int, win_rate: float, episodes: int, gif: str = "") -> None:
        fields = {"version": version, "env_steps": env_steps, "win_rate": win_rate, "episodes": episodes, "gif": gif}
        self.redis.xadd(self.key("evals"), fields, maxlen=STREAM_MAXLEN, approximate=True)

    def read_evals(self, after: str = "0-0") -> tuple[list[dict], str]:
        """Evaluation results after stream id ``after`` (oldest first) and the id to read after next."""
        results = []
        for _, items in self.redis.xread({self.key("evals"): after}, count=10_000):
            for entry_id, fields in items:
                after = entry_id.decode()
                f = {k.decode(): v.decode() for k, v in fields.items()}
                results.append({"version": int(f["version"]), "env_steps": int(f["env_steps"]),
                                "win_rate": float(f["win_rate"]), "episodes": int(f["episodes"]), "gif": f["gif"]})
        return results, after

    # ------------------------------------------------------------------ learner status (live view)
    def set_status(self, status: dict[str, Any]) -> None:
        self.redis.hset(self.key("learner", "status"), mapping={k: _scalar(v) for k, v in status.items()})

    def status(self) -> dict[str, str]:
        return {k.decode(): v.decode() for k, v in self.redis.hgetall(self.key("learner", "status")).items()}

    def learner_state(self) -> str | None:
        """'running', 'stopped' or 'finished' once a learner has reported, else None."""
        raw = self.redis.hget(self.key("learner", "status"), "state")
        return None if raw is None else raw.decode()

    # ------------------------------------------------------------------ the end of a stopped run
    def request_restart(self, kind: str, weights: proto.Weights) -> None:
        """The evaluator, ``kind`` one of ``RESTARTS``: the learner's policy average is to restart from the
        actor of ``weights`` ("average_restart"), or its actor from their average ("actor_rollback")."""
        self.redis.set(self.key(_restart_kind(kind)), to_bytes(weights))

    def take_restart(self, kind: str) -> proto.Weights | None:
        """The learner: the weights a restart of ``kind`` was asked from, once (None if none)."""
        pipe = self.redis.pipeline()
        pipe.get(self.key(_restart_kind(kind)))
        pipe.delete(self.key(_restart_kind(kind)))
        raw, _ = pipe.execute()
        return from_bytes(proto.Weights, raw)

    def set_delivered(self, version: int, policy: str) -> None:
        """The evaluator (``policy_choice`` "better"): the learner is to deliver ``policy``, "actor" or
        "average", which won more of weights ``version``'s evaluation."""
        self.redis.hset(self.key("delivered"), mapping={"version": version, "policy": policy})

    def delivered(self) -> str | None:
        """The learner: "actor" or "average", as the evaluator last said (None if it has not)."""
        raw = self.redis.hget(self.key("delivered"), "policy")
        return None if raw is None else raw.decode()

    def request_final_test(self) -> None:
        """Ask the evaluator to test the policies now, as at a run's end (``bicnet up`` at Ctrl-C,
        once the learner has stopped and published its last weights)."""
        self.redis.set(self.key("final_test"), 1)

    def final_test_requested(self) -> bool:
        return bool(self.redis.exists(self.key("final_test")))

    def clear_final_test(self) -> None:
        """A (resumed) learner's run goes on: an old request no longer holds."""
        self.redis.delete(self.key("final_test"))


def _scalar(value: Any) -> str | int | float:
    if value is None:
        return ""
    if isinstance(value, bool | np.bool_):
        return int(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


# ---------------------------------------------------------------------- weights <-> networks
AVERAGE_PREFIX = "average."  # a Weights tensor of the policy average (config policy_average), not the actor
# what the evaluator may ask the learner to restart (config average_restart, actor_rollback): the key of each
RESTARTS = ("average_restart", "actor_rollback")


def _restart_kind(kind: str) -> str:
    if kind not in RESTARTS:
        raise ValueError(f"a restart is one of {RESTARTS}, not {kind!r}")
    return kind


def weights_message(module, *, version: int, model: str, average=None) -> proto.Weights:
    """The float32 numpy copy of ``module``'s state dict as a Weights message; with ``average``
    (the learner's policy average) its tensors ride along, their names prefixed ``average.``."""
    tensors = _arrays(module.state_dict())
    if average is not None:
        tensors.update(_arrays(average.state_dict(), AVERAGE_PREFIX))
    return proto.Weights(version=int(version), model=model, tensors=tensors)


def state_weights(state: dict, *, version: int, model: str) -> proto.Weights:
    """A network's state dict (a run's best kept policy) as a Weights message of a plain actor."""
    return proto.Weights(version=int(version), model=model, tensors=_arrays(state))


def _arrays(state: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """The float32 numpy copy of a state dict's tensors, their names prefixed."""
    import torch

    return {prefix + name: t.detach().to("cpu", torch.float32).numpy().copy() for name, t in state.items()}


def nonfinite_tensors(weights: proto.Weights) -> list[str]:
    """Names of the tensors holding a NaN or an infinity (weights that must not be published)."""
    return [name for name, t in weights.tensors.items() if not np.isfinite(t).all()]


def load_weights(module, weights: proto.Weights, *, model: str, delivered: bool = False) -> None:
    """Copy ``weights`` into ``module``: the actor's tensors (what actors explore with), or with
    ``delivered`` the policy the run delivers (the policy average where the message has one, which
    the evaluator plays); ValueError naming the problem if they are another model's."""
    import torch

    if weights.model != model:
        raise ValueError(f"weights version {weights.version} are of model {weights.model!r}, "
                         f"this process runs {model!r}")
    averaged = {name[len(AVERAGE_PREFIX):]: t for name, t in weights.tensors.items() if name.startswith(AVERAGE_PREFIX)}
    actor = {name: t for name, t in weights.tensors.items() if not name.startswith(AVERAGE_PREFIX)}
    chosen = averaged if delivered and averaged else actor
    state = {name: torch.from_numpy(np.array(t)) for name, t in chosen.items()}
    try:
        module.load_state_dict(state)
    except RuntimeError as err:
        raise ValueError(f"weights version {weights.version} do not fit this {model} network: "
                         f"{str(err).splitlines()[0]}") from None


class WeightsWatcher:
    """Tells a loop, without blocking it, that a new weights version is out.

    ``poll()`` drains the pub/sub channel and returns the newest version announced since the last
    call (None if none). After a Redis outage the subscription is renewed and the stored version
    read directly, since notifications sent meanwhile are lost.
    """

    def __init__(self, coord: Coordinator):
        self.coord = coord
        self.channel = coord.key("weights", "new")
        self._pubsub = None
        self.backoff = Backoff(f"weights subscription on {coord.url}", logger=log)

    def poll(self) -> int | None:
        if not self.backoff.ready():
            return None
        try:
            fresh = self._pubsub is None
            if fresh:
                self._pubsub = self.coord.redis.pubsub(ignore_subscribe_messages=True)
                self._pubsub.subscribe(self.channel)
            newest = self.coord.weights_version() if fresh else None  # what we may have missed
            while (message := self._pubsub.get_message(timeout=0)) is not None:
                if message.get("type") == "message":
                    version = int(message["data"])
                    newest = version if newest is None else max(newest, version)
            self.backoff.succeeded()
            return newest
        except REDIS_ERRORS as err:
            self.backoff.failed(err)
            self.close()
            return None

    def close(self) -> None:
        if self._pubsub is not None:
            try:
                self._pubsub.close()
            except REDIS_ERRORS:
                pass
            self._pubsub = None


def redact(url: str) -> str:
    """``url`` with its password, if it has one, as ``***``: the only form a log line, an error or
    MLflow may show (``redis://:secret@host:6379/0`` -> ``redis://:***@host:6379/0``)."""
    parts = urllib.parse.urlsplit(url)
    if not parts.password:
        return url
    host = parts.netloc.rsplit("@", 1)[1]
    return urllib.parse.urlunsplit(parts._replace(netloc=f"{parts.username or ''}:***@{host}"))


def with_password(url: str, password: str) -> str:
    """``url`` (``redis://host:port/db``) with ``password`` for Redis's default user."""
    parts = urllib.parse.urlsplit(url)
    host = parts.netloc.rsplit("@", 1)[-1]
    return urllib.parse.urlunsplit(parts._replace(netloc=f":{urllib.parse.quote(password, safe='')}@{host}"))


@dataclass
class RedisSettings:
    """Where a service finds the run's Redis (``control.settings``: each a flag and a variable)."""

    redis_url: str = setting(DEFAULT_REDIS_URL, "Redis of the coordination plane (with a password: "
                             "redis://:PASSWORD@host:port/db; better given in the variable, which ps does not show)",
                             env="BICNET_REDIS_URL")
    redis_password_file: str | None = setting(None, "a file holding Redis's password (a compose or Kubernetes "
                                              "secret), put into the URL", env="BICNET_REDIS_PASSWORD_FILE")
    namespace: str = setting(NAMESPACE, "prefix of this run's Redis keys", env="BICNET_NAMESPACE")


def redis_url(args) -> str:
    """The Redis URL of a service's ``RedisSettings`` flags, with the password of ``--redis-password-file``."""
    if not args.redis_password_file:
        return args.redis_url
    try:
        password = Path(args.redis_password_file).read_text().strip()
    except OSError as err:
        raise ValueError(f"--redis-password-file {args.redis_password_file}: {err.strerror}") from None
    if not password:
        raise ValueError(f"--redis-password-file {args.redis_password_file} is empty")
    return with_password(args.redis_url, password)


def add_redis_flag(parser: argparse.ArgumentParser) -> None:
    """``--redis-url`` and ``--namespace`` (``RedisSettings``)."""
    add_flags(parser, RedisSettings)


