"""One actor: a batch of combats stepped with the current policy plus its own OU noise.

``ActorWorker.step()`` is one batched env step: pick up a newer weights version if one was
announced, then the acting loop every actor and the serial trainer share (``bicnet.exploration.
Explorer``: act, step, send the transitions, n-step ones with ``n_step > 1``, to the replay through
the adder, any object with ``.add(batch)``: a ``replay.client.ReplayAdder`` or, serially in one
process, an in-process buffer's adder), then report finished episodes and, when due, a heartbeat.
The same class runs inside ``bicnet actors``' child processes and, in tests and debugging,
directly in one process.

Exploration is spread across actors as Ape-X spreads its epsilons: actor i of N scales the run's
scheduled OU sigma by ``spread ** (i / (N - 1))``, so actor 0 explores with the full sigma and the
last with ``spread`` times it (``noise_scale``). Each actor's combats and noise have their own seed,
``cfg.seed + 10_000 * (actor_id + 1)``.

Redis may go away at any time: episode results wait in a bounded queue and heartbeats are skipped
until it is back (one log line each way); the replay adder reconnects on its own.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace

import proto
from bicnet.agent import build_env, build_policy
from bicnet.decision_noise import decision_noise
from bicnet.exploration import Explorer, action_noise_sigma
from bicnet.noise import OUNoise
from bicnet.nstep import NStepTransitions
from bicnet.param_noise import parameter_noise
from control.coordination import REDIS_ERRORS, Coordinator, load_weights
from control.process import Backoff
from proto.transitions import Batch

log = logging.getLogger("bicnet.actor")

SEED_STRIDE = 10_000
MAX_PENDING_EPISODES = 10_000


def actor_seed(base_seed: int, actor_id: int) -> int:
    return int(base_seed) + SEED_STRIDE * (int(actor_id) + 1)


def noise_scale(actor_id: int, num_actors: int, spread: float) -> float:
    """The factor on the run's OU sigma for actor ``actor_id`` of ``num_actors`` (1 down to ``spread``)."""
    if not 0 <= actor_id < num_actors:
        raise ValueError(f"actor id {actor_id} is outside 0..{num_actors - 1}")
    if not 0 < spread <= 1:
        raise ValueError(f"noise spread must be in (0, 1], got {spread}")
    return 1.0 if num_actors == 1 else float(spread ** (actor_id / (num_actors - 1)))


class ActorWorker:
    """See the module docstring. ``coord`` may be None (no weights updates, no reports: a bare actor);
    ``stop`` (a threading.Event) ends a wait for the replay server."""

    def __init__(self, cfg, actor_id: int, adder, coord: Coordinator | None = None, *, num_actors: int = 1,
                 noise_spread: float = 1.0, heartbeat_every: float = 1.0, heartbeat_ttl: float = 5.0,
                 stop=None, clock: Callable[[], float] = time.monotonic):
        import torch

        self.cfg = replace(cfg, device="cpu")  # actors act on CPU; the learner may train on a GPU
        self.actor_id, self.num_actors, self.adder, self.coord, self.clock = actor_id, num_actors, adder, coord, clock
        self.noise_factor = noise_scale(actor_id, num_actors, noise_spread)
        self.heartbeat_every, self.heartbeat_ttl = heartbeat_every, heartbeat_ttl
        self.seed = actor_seed(cfg.seed, actor_id)
        torch.manual_seed(self.seed)
        self.env = build_env(self.cfg, self.cfg.num_envs, seed=self.seed, stochastic_attack=self.cfg.stochastic_attack)
        self.policy = build_policy(self.cfg, self.env)  # the actor network alone: the published weights go in
        shape = (self.cfg.num_envs, self.env.n_agents, self.env.action_space.size)
        noise = OUNoise(shape, theta=self.cfg.ou_theta, sigma=self.cfg.ou_sigma, seed=self.seed)
        self.explorer = Explorer(self.env, self.policy, noise, self.send,
                                 NStepTransitions(self.cfg.n_step, self.cfg.gamma), self.cfg.executed_decisions,
                                 self.cfg.decision_flip, parameter_noise(self.cfg, self.policy.network, self.seed),
                                 decision_noise(self.cfg, self.env, self.seed), self.cfg.noise_free_envs)
        self.weights_version = -1  # -1: the network's random initialisation, never published
        self.env_steps = 0
        self.episodes = 0
        self.stopped = False  # the learner said the run is finished
        self.pending: deque[proto.EpisodeResult] = deque(maxlen=MAX_PENDING_EPISODES)
        self.watcher = coord.watch_weights() if coord is not None else None
        # the log line already names the actor (``setup_logging``)
        self.redis_backoff = Backoff("redis", logger=log)
        # a send times out when the server is down and when its rate limiter holds batches back
        self.replay_backoff = Backoff("replay server", logger=log, problem="not taking batches",
                                      recovered="taking batches again")
        self.stop = stop
        self.next_beat = 0.0

    # ------------------------------------------------------------------ weights
    def load(self, weights: proto.Weights) -> None:
        load_weights(self.policy.network, weights, model=self.cfg.model)
        self.weights_version = weights.version

    def refresh_weights(self) -> bool:
        """Load the published weights if they differ from ours; True if they were loaded."""
        if self.coord is None:
            return False
        announced = self.watcher.poll()
        if announced is None or announced == self.weights_version:
            return False
        try:
            weights = self.coord.fetch_weights()
        except REDIS_ERRORS as err:
            self.redis_backoff.failed(err)
            return False
        if weights is None or weights.version == self.weights_version:
            return False
        self.load(weights)
        return True

    def wait_for_weights(self, stop, poll: float = 0.2) -> bool:
        """Block until a first weights version is loaded (True) or ``stop`` is set (False)."""
        while not stop.is_set():
            if self.refresh_weights() or self.weights_version >= 0:
                return True
            self.report()  # registered meanwhile, with weights version -1
            stop.wait(poll)
        return False

    # ------------------------------------------------------------------ acting
    def sigma(self) -> float:
        """The scheduled OU sigma, on this actor's estimate of the run's env steps, times its spread factor."""
        return self.noise_factor * action_noise_sigma(self.cfg, self.env_steps * self.num_actors)

    def step(self) -> Batch:
        """One batched env step (see the module docstring); returns its one-step transition batch (what
        is sent: the same, or with ``n_step > 1`` the n-step transitions that became complete)."""
        self.refresh_weights()
        _, batch, finished = self.explorer.step(self.sigma())
        self.env_steps += self.cfg.num_envs
        for episode in finished:
            self.episodes += 1
            self.pending.append(proto.EpisodeResult(
                actor_id=self.actor_id, won=episode.won, return_=episode.return_, length=episode.length,
                weights_version=max(self.weights_version, 0), env_steps=self.env_steps))
        self.report()
        return batch

    def send(self, batch: Batch) -> bool:
        """Add ``batch`` to the replay, retrying while the server is away (nothing is dropped) unless
        ``self.stop`` is set meanwhile; True once it was taken."""
        while True:
            try:
                self.adder.add(batch)
                self.replay_backoff.succeeded()
                return True
            except TimeoutError as err:  # the adder waited its timeout: server down, or holding back
                self.replay_backoff.failed(err)
                self.report()  # heartbeats go on: a waiting actor is alive
                self.refresh_weights()  # and it acts on the newest weights once the batch is taken
                if self.stop is not None and self.stop.is_set():
                    return False

    # ------------------------------------------------------------------ reporting
    def report(self) -> None:
        """Send queued episode results and, when due, a heartbeat; a Redis outage only delays them."""
        if self.coord is None or not self.redis_backoff.ready():
            return
        try:
            if self.pending:
                self.coord.report_episodes(list(self.pending))
                self.pending.clear()
            if self.clock() >= self.next_beat:
                self.coord.heartbeat(self.heartbeat(), self.heartbeat_ttl)
                self.stopped = self.coord.learner_state() == "finished"
                self.next_beat = self.clock() + self.heartbeat_every
            self.redis_backoff.succeeded()
        except REDIS_ERRORS as err:
            self.redis_backoff.failed(err)

    def heartbeat(self) -> proto.Heartbeat:
        return proto.Heartbeat(actor_id=self.actor_id, pid=os.getpid(), env_steps=self.env_steps,
                               weights_version=self.weights_version, time=time.time())

    def close(self, flush_timeout: float = 2.0) -> None:
        """Stop watching for weights; hand the replay what the adder still holds (up to ``flush_timeout``
        s: a server that is gone cannot take it), then close it."""
        if self.watcher is not None:
            self.watcher.close()
        flush = getattr(self.adder, "flush", None)
        if flush is not None:
            try:
                flush(timeout=flush_timeout)
            except (TimeoutError, ValueError) as err:  # ValueError: the server refused what was held
                log.warning("%s; closing anyway", err)
        close = getattr(self.adder, "close", None)
        if close is not None:
            close()
