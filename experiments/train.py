"""``bicnet train --serial``: the whole learning loop in one process (Algorithm 1 of the paper).

A batch of ``num_envs`` combats is stepped with the actor's actions plus Ornstein-Uhlenbeck noise;
every transition goes through the replay interface; the learner updates from minibatches once
``learning_starts`` transitions are in; the greedy policy is evaluated against the built-in AI on
a schedule; checkpoints hold everything needed to continue exactly where a run stopped.

The greedy policy swings from one evaluation to the next, so a run also keeps the best one it has
evaluated (``keep_best``, ``best_policy.pt``). Choosing it on the evaluation games and reporting it
on the same games would flatter it, so at the end both the best and the final policy play
``test_episodes`` held-out test games (``TEST_SEED``), and ``test.json`` gives both.

The distributed service runs the same ``Learner`` with a replay server in place of the in-process
buffer and actor processes in place of the loop's acting half.
"""

from __future__ import annotations

import contextlib
import functools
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
from bicnet import networks
from bicnet.algorithm import Learner, ZeroOrderExploration
from bicnet.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from bicnet.noise import OUNoise, linear_schedule
from bicnet.nstep import NStepTransitions
from bicnet.outputs import output_dir
from bicnet.replay_buffer import UniformReplay
from bicnet.report import summary_lines
from combat.env import CombatEnv
from proto.transitions import ReplaySpec

EVAL_SEED = 1_000_000  # the evaluations' combats (keys 1,000,000 on, far above any actor's): they pick the best
TEST_SEED = 2_000_000  # held-out test combats: they judge the best and the final policy


def build_env(cfg, batch: int, *, seed: int, stochastic_attack: bool) -> CombatEnv:
    return CombatEnv(cfg.scenario, batch, seed=seed, frame_skip=cfg.frame_skip, max_steps=cfg.max_steps,
                     reward=cfg.reward, reward_k=cfg.reward_k, stochastic_attack=stochastic_attack)


def build_learner(cfg, env: CombatEnv) -> Learner:
    space = env.action_space
    kinds = env.scenario.ours.unit_names
    type_ids = [sorted(set(kinds)).index(k) for k in kinds] if len(set(kinds)) > 1 else None
    common = dict(n_agents=env.n_agents, hidden=cfg.hidden, rnn=cfg.rnn, type_ids=type_ids,
                  action_dims=space.dims, periodic=space.periodic if cfg.circular_angle else None)
    actor = networks.make_actor(cfg.model, env.obs_dim, space.low, space.high, **common)
    critic = networks.make_critic(cfg.model, env.obs_dim, space.low, space.high, **common)
    critic2 = networks.make_critic(cfg.model, env.obs_dim, space.low, space.high, **common) if cfg.twin_critic else None
    # n-step replay entries already hold n discounted rewards: bootstrap n steps ahead
    return Learner(actor, critic, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, gamma=cfg.gamma ** cfg.n_step,
                   tau=cfg.tau, device=cfgmod.resolve_device(cfg.device), reward_scale=cfg.reward_scale,
                   grad_clip=cfg.grad_clip or None, action_reg=cfg.action_reg, critic2=critic2,
                   target_noise=cfg.target_noise,
                   target_noise_clip=cfg.target_noise_clip, policy_delay=cfg.policy_delay,
                   policy_average=cfg.policy_average)


def evaluate_policy(learner: Learner, cfg, episodes: int, seed: int = EVAL_SEED, scenario: str | None = None) -> float:
    """Greedy win rate against the built-in AI over ``episodes`` combats (attack when p > 0.5)."""
    env = build_env(cfg if scenario is None else _with(cfg, scenario=scenario), min(episodes, 100), seed=seed,
                    stochastic_attack=False)
    obs, alive = env.observe(), env.alive
    won = np.full(episodes, -1, np.int8)
    while (won < 0).any():
        episode = env.episode.copy()
        step = env.step(learner.act(obs, alive, policy=True))
        for slot in np.flatnonzero(step.done & (episode < episodes)):
            won[episode[slot]] = step.won[slot]
        obs, alive = step.obs, step.alive
    return float(won.mean())


@functools.lru_cache(maxsize=16)
def _builtin_win_rate(scenario: str, frame_skip: int, max_steps: int, episodes: int, seed: int) -> float:
    from experiments.evaluate import play

    return play(scenario, "builtin", episodes, seed=seed, frame_skip=frame_skip, max_steps=max_steps).win_rate


def builtin_win_rate(cfg, episodes: int, seed: int = EVAL_SEED) -> float:
    """The built-in AI's own win rate on exactly the games ``evaluate_policy`` plays with these
    arguments: the fair bar for a policy on them (100 games vary by +-0.08 around the combat's rate)."""
    return _builtin_win_rate(cfg.scenario, cfg.frame_skip, cfg.max_steps, episodes, seed)


def _with(cfg, **changes):
    from dataclasses import replace

    return replace(cfg, **changes)


def zero_order_exploration(cfg, learner: Learner) -> ZeroOrderExploration | None:
    """GMEZO explores in parameter space: episodic noise on its critic's last layer, in rounds of
    ``num_envs`` finished episodes (the serial trainer's and the distributed learner's alike)."""
    if cfg.model != "gmezo":
        return None
    return ZeroOrderExploration(learner.critic, scale=cfg.zo_scale, lr=cfg.zo_lr, episodes_per_round=cfg.num_envs,
                                seed=cfg.seed)


def lr_fraction(cfg, env_steps: int) -> float:
    """Where the learning rates stand after ``env_steps``: 1 at the start, ``lr_final`` from total_steps on."""
    return linear_schedule(1.0, cfg.lr_final, cfg.total_steps, env_steps)


def action_noise_sigma(cfg, env_steps: int) -> float:
    """The OU noise's sigma after ``env_steps`` of the run: the linear schedule, or 0 for GMEZO (its
    exploration is the critic's parameter noise)."""
    if cfg.model == "gmezo":
        return 0.0
    return linear_schedule(cfg.ou_sigma, cfg.ou_sigma_final, cfg.ou_decay_steps, env_steps)


def add_noise(action: np.ndarray, noise: np.ndarray, low, high, periodic=None) -> np.ndarray:
    """``action + noise · (high - low)`` back in range (float32): clipped, or for the ``periodic``
    entries wrapped around (a direction pushed past west comes back in from the other end)."""
    noisy = action + noise * (high - low)
    if periodic is not None:
        noisy = np.where(periodic, low + np.mod(noisy - low, high - low), noisy)
    return np.clip(noisy, low, high).astype(np.float32)


def explore(env: CombatEnv, act, noise: OUNoise, obs: np.ndarray, alive: np.ndarray, periodic=None):
    """One env step with ``act(obs, alive)`` plus OU noise scaled to the action ranges, as the serial
    trainer and every actor process explore; entries marked ``periodic`` (the actor's circular
    angle) wrap around, the others are clipped.

    Returns the ``StepResult`` and the transition batch of the step (the replay buffer's 7 fields).
    Finished combats get their noise reset.
    """
    action = add_noise(act(obs, alive), noise.sample(), env.action_space.low, env.action_space.high, periodic)
    r = env.step(action)
    batch = {"obs": obs, "action": action, "reward": r.reward, "next_obs": r.next_obs,
             "done": r.done & ~r.truncated, "alive": alive, "next_alive": r.next_alive}
    noise.reset(r.done)
    return r, batch


class SerialTrainer:
    """Everything a serial run holds, with ``state_dict`` / ``load_state_dict`` for checkpoints."""

    def __init__(self, cfg):
        self.cfg = cfg
        torch.manual_seed(cfg.seed)
        self.env = build_env(cfg, cfg.num_envs, seed=cfg.seed, stochastic_attack=cfg.stochastic_attack)
        self.learner = build_learner(cfg, self.env)
        space = self.env.action_space
        self.noise = OUNoise((cfg.num_envs, self.env.n_agents, space.size), theta=cfg.ou_theta, sigma=cfg.ou_sigma,
                             seed=cfg.seed)
        self.replay = UniformReplay(cfg.replay_size, ReplaySpec(self.env.n_agents, self.env.obs_dim, space.size))
        self.n_step = NStepTransitions(cfg.n_step, cfg.gamma)
        self.zero_order = zero_order_exploration(cfg, self.learner)
        self.rng = np.random.default_rng(cfg.seed)
        self.env_steps = 0
        self.episodes: list[dict] = []  # finished training episodes: won, return, length, env_steps
        self.evaluations: list[dict] = []  # env_steps, win_rate
        self.best = BestPolicy(Path(cfg.run_dir) / BEST_POLICY)  # the policy of the best evaluation so far
        self.test: dict | None = None  # the held-out test of the final and the best policy, once the run is done
        self.stopped_early = False  # by Ctrl-C
        self.obs, self.alive = self.env.observe(), self.env.alive

    # ------------------------------------------------------------------ one iteration
    def step(self) -> dict | None:
        cfg = self.cfg
        self.noise.sigma = action_noise_sigma(cfg, self.env_steps)
        r, batch = explore(self.env, self.learner.act, self.noise, self.obs, self.alive, self.learner.actor.periodic)
        batch = self.n_step.push(batch, r.done)
        if batch is not None:
            self.replay.insert(batch)
        for slot in np.flatnonzero(r.done):
            self.episodes.append({"won": bool(r.won[slot]), "return": float(r.episode_return[slot]),
                                  "length": int(r.length[slot]), "env_steps": self.env_steps})
            if self.zero_order is not None:
                self.zero_order.episode_finished(float(r.episode_return[slot]))
        self.obs, self.alive = r.obs, r.alive
        self.env_steps += cfg.num_envs
        metrics = None
        if len(self.replay) >= max(cfg.learning_starts, cfg.batch_size):
            self.learner.scale_lr(lr_fraction(cfg, self.env_steps))
            for _ in range(cfg.updates_per_step):
                batch, _ = self.replay.sample(cfg.batch_size, self.rng)
                metrics = asdict(self.learner.update(batch))
        return metrics

    def recent_win_rate(self, window: int = 50) -> float | None:
        recent = self.episodes[-window:]
        return float(np.mean([e["won"] for e in recent])) if recent else None

    # ------------------------------------------------------------------ save / restore
    def state_dict(self) -> dict:
        return {
            "learner": self.learner.state_dict(), "noise": self.noise.state_dict(),
            "replay": self.replay.state_dict(), "n_step": self.n_step.state_dict(), "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(), "env_steps": self.env_steps,
            "episodes": self.episodes, "evaluations": self.evaluations,
            "best_policy": self.best.state_dict(),
            "env": _env_state(self.env), "obs": self.obs, "alive": self.alive,
            "zero_order": self.zero_order.state_dict() if self.zero_order is not None else None,
        }

    def load_state_dict(self, state: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        self.noise.load_state_dict(state["noise"])
        self.replay.load_state_dict(state["replay"])
        self.n_step.load_state_dict(state.get("n_step", {"n": 1, "window": []}))  # older checkpoints: one-step
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        self.env_steps = int(state["env_steps"])
        self.episodes, self.evaluations = list(state["episodes"]), list(state["evaluations"])
        if state.get("best_policy") is not None:  # older checkpoints: no best kept yet
            self.best.load_state_dict(state["best_policy"], self.cfg)
        _load_env_state(self.env, state["env"])
        self.obs, self.alive = np.asarray(state["obs"]), np.asarray(state["alive"])
        if self.zero_order is not None and state.get("zero_order") is not None:  # older checkpoints: a fresh round
            self.zero_order.load_state_dict(state["zero_order"])


_ENV_FIELDS = ("steps", "episode", "finished", "_returns")
_COMBAT_FIELDS = ("seed", "frame", "pos", "hp", "shield", "alive", "cooldown", "order", "target", "point", "sieged",
                  "busy", "pending", "carrier", "last_attacker", "since_hit", "fired_at", "step_shots", "scan_phase")


def _env_state(env: CombatEnv) -> dict:
    """Every array of the env and its combats, so that a resumed run steps the same combats."""
    state = {f: getattr(env, f).copy() for f in _ENV_FIELDS}
    state["_next_episode"] = env._next_episode
    state["combat"] = {f: getattr(env.combat, f).copy() for f in _COMBAT_FIELDS}
    return state


def _load_env_state(env: CombatEnv, state: dict) -> None:
    for f in _ENV_FIELDS:
        getattr(env, f)[...] = state[f]
    env._next_episode = int(state["_next_episode"])
    for f in _COMBAT_FIELDS:
        getattr(env.combat, f)[...] = state["combat"][f]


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
    next_eval = (trainer.env_steps // cfg.eval_every + 1) * cfg.eval_every
    next_ckpt = (trainer.env_steps // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    start, start_steps, start_updates = time.perf_counter(), trainer.env_steps, trainer.learner.updates
    columns = [TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f}"),
               TextColumn("{task.fields[info]}"), TimeElapsedColumn()]
    with _stop_at_a_step_boundary() as stop, Progress(*columns, disable=not progress) as bar:
        task = bar.add_task(f"train {cfg.model} on {cfg.scenario}", total=total, completed=trainer.env_steps,
                            info="")
        metrics = None
        while trainer.env_steps < total and not stop.is_set():
            metrics = trainer.step() or metrics
            if trainer.env_steps >= next_eval or trainer.env_steps >= total:
                _evaluate(trainer, run_dir)
                next_eval += cfg.eval_every
            if trainer.env_steps >= next_ckpt or trainer.env_steps >= total:
                save_checkpoint(run_dir / "checkpoint.pt", checkpoint_payload(trainer))
                next_ckpt += cfg.checkpoint_every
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
                _evaluate(trainer, run_dir)
            save_checkpoint(run_dir / "checkpoint.pt", checkpoint_payload(trainer))
        if cfg.keep_best and trainer.best.record is not None:
            trainer.test = held_out_test(cfg, trainer.learner, trainer.evaluations[-1], trainer.best, run_dir)
    except KeyboardInterrupt:
        print("stopped at once: no held-out test; the last checkpoint is the one saved before", flush=True)
    return trainer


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


def _evaluate(trainer: SerialTrainer, run_dir: Path) -> None:
    """An evaluation of the delivered policy now: recorded, offered as the best, drawn and written."""
    cfg = trainer.cfg
    win = evaluate_policy(trainer.learner, cfg, cfg.eval_episodes)
    trainer.evaluations.append({"env_steps": trainer.env_steps, "win_rate": win})
    if cfg.keep_best:
        trainer.best.offer(win, trainer.env_steps, cfg, trainer.learner.policy)
    plot_curve(trainer, run_dir / "win_rate.png")
    (run_dir / "evaluations.json").write_text(json.dumps(trainer.evaluations, indent=1))


BEST_POLICY = "best_policy.pt"
TEST_RESULT = "test.json"


class BestPolicy:
    """The delivered policy of a run's best evaluation so far (ties go to the later, longer-trained
    policy): in memory, in checkpoints, and as the file ``path``, which ``bicnet eval --checkpoint``
    plays but which cannot resume a run. The serial trainer and the distributed evaluator both keep
    theirs this way."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.record: dict | None = None  # env_steps, win_rate (and whatever else the keeper noted)
        self.weights: dict | None = None  # the policy's state_dict

    def offer(self, win_rate: float, env_steps: int, cfg, policy: torch.nn.Module, **notes) -> bool:
        """Keep ``policy`` (and write the file) if ``win_rate`` is at least the best so far."""
        if self.record is not None and win_rate < self.record["win_rate"]:
            return False
        self.record = {"env_steps": env_steps, "win_rate": win_rate, **notes}
        self.weights = {k: v.detach().clone() for k, v in policy.state_dict().items()}
        self._write(cfg)
        return True

    def _write(self, cfg) -> None:
        save_checkpoint(self.path, {"model": cfg.model, "config": cfgmod.to_dict(cfg), "kind": "policy",
                                    **self.record, "state": {"learner": {"actor": self.weights}}})

    def state_dict(self) -> dict:
        return {"record": self.record, "weights": self.weights}

    def load_state_dict(self, state: dict, cfg) -> None:
        """Restore from a checkpoint; the file is written again where it is missing (a resume into
        another run directory)."""
        self.record, self.weights = state["record"], state["weights"]
        if self.record is not None and not self.path.exists():
            self._write(cfg)

    def load_file(self) -> dict | None:
        """Take the record and weights of an existing file (a restarted keeper); its payload, or None."""
        if not self.path.exists():
            return None
        saved = load_checkpoint(self.path)
        self.weights = saved["state"]["learner"]["actor"]
        self.record = {k: v for k, v in saved.items() if k not in ("format", "version", "model", "config", "kind",
                                                                    "state")}
        return saved


def held_out_test(cfg, final_learner: Learner, final: dict, best: BestPolicy, out_dir: Path,
                  episodes: int | None = None) -> dict:
    """The final policy (``final_learner``, evaluated as ``final``) and the kept ``best`` one on
    ``episodes`` (default ``test_episodes``) held-out test games: the result, also written to
    ``out_dir/test.json``."""
    from experiments.evaluate import load_policy

    episodes = episodes or cfg.test_episodes
    final_test = evaluate_policy(final_learner, cfg, episodes, seed=TEST_SEED)
    record = best.record
    if record["env_steps"] == final["env_steps"]:  # the final policy is the best one
        best_test = final_test
    else:
        best_test = evaluate_policy(load_policy(str(best.path))[0], cfg, episodes, seed=TEST_SEED)
    result = {"episodes": episodes, "seed": TEST_SEED, "builtin_win_rate": builtin_win_rate(cfg, episodes, TEST_SEED),
              "final": {"env_steps": final["env_steps"], "evaluation_win_rate": final["win_rate"],
                        "test_win_rate": final_test},
              "best": {"env_steps": record["env_steps"], "evaluation_win_rate": record["win_rate"],
                       "test_win_rate": best_test}}
    (out_dir / TEST_RESULT).write_text(json.dumps(result, indent=1))
    return result


def _learning_info(metrics: dict | None) -> str:
    """The last update's mean Q and losses for the progress bar: a critic that stays at its initial
    output, or a Q that runs away, shows here before the win rate says anything."""
    if metrics is None:
        return "learning not started"
    return f"Q {metrics['mean_q']:+.2f}  critic loss {metrics['critic_loss']:.3g}"


# what a state is tied to
_SHAPE_KEYS = ("scenario", "hidden", "rnn", "circular_angle", "num_envs", "replay_size", "n_step")


def _resume(trainer: SerialTrainer, payload: dict, path: str) -> None:
    """Load a checkpoint's state into ``trainer``; CheckpointError (a ValueError) if it does not fit."""
    try:
        trainer.load_state_dict(payload["state"])
    except (RuntimeError, ValueError, KeyError, TypeError) as err:
        saved = payload.get("config") if isinstance(payload.get("config"), dict) else {}
        differ = [f"{k} {saved[k]!r} (this run: {getattr(trainer.cfg, k)!r})" for k in _SHAPE_KEYS
                  if k in saved and saved[k] != getattr(trainer.cfg, k)]
        lines = str(err).strip().splitlines()
        detail = ("it was saved with " + ", ".join(differ)) if differ else (lines[0] if lines else type(err).__name__)
        message = f"checkpoint {str(path)!r} does not fit this run's networks and buffers: {detail}"
        raise CheckpointError(message) from err


def checkpoint_payload(trainer: SerialTrainer) -> dict:
    return {"model": trainer.cfg.model, "config": cfgmod.to_dict(trainer.cfg), "state": trainer.state_dict()}


def plot_curve(trainer: SerialTrainer, path: Path) -> None:
    """The evaluation win rate (and the training episodes' running win rate) against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    if trainer.episodes:
        won = np.array([e["won"] for e in trainer.episodes], float)
        at = np.array([e["env_steps"] for e in trainer.episodes])
        k = min(50, len(won))
        ax.plot(at[k - 1:], np.convolve(won, np.ones(k) / k, "valid"), alpha=0.5, label=f"training (last {k})")
    if trainer.evaluations:
        ax.plot([e["env_steps"] for e in trainer.evaluations], [e["win_rate"] for e in trainer.evaluations], "o-",
                label=f"greedy, {trainer.cfg.eval_episodes} games")
        ax.axhline(builtin_win_rate(trainer.cfg, trainer.cfg.eval_episodes), color="grey", ls="--", lw=1,
                   label="built-in AI on these games")
        if trainer.cfg.keep_best:  # the kept one: the best, the latest of ties
            best = max(reversed(trainer.evaluations), key=lambda e: e["win_rate"])
            ax.plot([best["env_steps"]], [best["win_rate"]], "*", ms=12, color="gold", mec="black", label="best kept")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("env steps")
    ax.set_ylabel("win rate vs built-in AI")
    ax.set_title(f"{trainer.cfg.model} on {trainer.cfg.scenario}")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_runs(run_dirs: list[str], path: str | Path, title: str, baseline: float | None = None,
              labels: list[str] | None = None) -> None:
    """The greedy win-rate curves (``evaluations.json``) of several runs in one PNG, labelled by model
    (or ``labels``), with an optional horizontal line (the built-in AI's own win rate on the combat)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k, run in enumerate(map(Path, run_dirs)):
        evals = json.loads((run / "evaluations.json").read_text())
        label = labels[k] if labels else cfgmod.load_toml(run / "config.toml").model
        ax.plot([e["env_steps"] for e in evals], [e["win_rate"] for e in evals], "o-", ms=3, label=label)
    if baseline is not None:
        ax.axhline(baseline, color="grey", ls="--", lw=1, label="built-in AI vs built-in AI")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("env steps")
    ax.set_ylabel("greedy win rate vs built-in AI")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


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
