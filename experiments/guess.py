"""``bicnet guess``: the paper's guessing game (Table 2), trained with the library's own learner.

Every agent sees one number; every agent's target is the sum of all of them; the reward is
``-|action - target|``. Each round is a one-step episode, so the critic regresses ``Q_i`` on the
reward itself (``done`` is always true, ``gamma = 0``) and the actor ascends ``Σ_i Q_i``: the same
``Learner`` that trains on combats. Rounds are fresh draws, so no replay is needed: each update
learns from a new batch of rounds played with Gaussian exploration noise.

The numbers are a Gaussian of width ``SIGMA`` truncated to [-10, 10]. Inside the training loop
everything is in units of the target's spread ``s = SIGMA · sqrt(N)``: the networks see each number
divided by ``SIGMA``, output a guess in units of ``s`` within ``[-ACTION_RANGE, ACTION_RANGE]``, and
the critic regresses on ``-|a - target| / s``, so that one set of hyper-parameters serves every
team size. ``GuessPolicy`` puts the scales back: raw numbers in, raw guesses out. The best policy
of a run on fixed validation rounds is the one returned (``validate_every``), so a late collapse
does not decide the result.

Models: ``sl_mlp`` (the paper's supervised baseline: a per-agent MLP of 10 hidden units, L1
regression on the target, its own number only), ``ind`` (the same information, actor-critic),
``commnet`` and ``bicnet`` (communicating actor-critics), ``gmezo`` (the greedy MDP with episodic
zero-order exploration, ``networks.GMEZOCritic``; no action noise by default).

Pictures: ``plot_curves`` (``--plot``) draws the validation error against updates;
``plot_messages`` (``--messages``) draws the paper's Figure 5 from a trained BiCNet.

Why the defaults (``GuessSettings``) are what they are, the sweeps behind them, and the results:
docs/guessing.md.
"""
from __future__ import annotations

import copy
import json
import math
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress
from rich.table import Table
from torch import nn

from bicnet import networks
from bicnet.algorithm import Learner, ZeroOrderExploration
from bicnet.outputs import output_file
from combat.guessing import GuessingEnv

SIGMA = 1.8
ACTION_RANGE = 4.0  # the networks' guesses, in units of the target's std
TABLE_AGENTS = (5, 10, 20)
TABLE_MODELS = ("sl_mlp", "ind", "commnet", "gmezo", "bicnet")
RL_MODELS = ("ind", "commnet", "gmezo", "bicnet")
TEST_STEPS = 10_000
TEST_SEED = 12345  # test rounds: keys 12345 .. 22344
VALIDATION_SEED = 10**7  # validation rounds: keys 10^7 .. 10^7 + validation_rounds
TRAIN_SEED_STRIDE = 10**8  # training seed s plays keys (s + 1) 10^8 onwards: the three sets never meet
PAPER_TABLE2 = {  # mean |action - target| ± std over 10,000 test steps
    5: {"sl_mlp": (2.82, 2.38), "ind": (13.92, 12.0), "commnet": (0.57, 0.41), "gmezo": (5.92, 7.623),
        "bicnet": (0.52, 0.51)},
    10: {"sl_mlp": (4.31, 3.67), "ind": (15.32, 13.90), "commnet": (1.18, 0.90), "gmezo": (9.21, 8.22),
         "bicnet": (0.97, 0.91)},
    20: {"sl_mlp": (6.71, 5.31), "ind": (19.67, 14.61), "commnet": (3.88, 3.03), "gmezo": (13.65, 11.74),
         "bicnet": (3.12, 2.93)},
}


@dataclass(frozen=True)
class GuessSettings:
    """Training hyper-parameters (docs/guessing.md says why these values)."""

    batch: int = 128  # rounds per update
    hidden: int = 32
    rnn: str = "gru"  # BiCNet's and GMEZO's communication layer: "gru" or "lstm"
    actor_lr: float = 1e-3  # up to 5 agents; ``actor_lr_for`` scales it by 5 / N for larger teams
    critic_lr: float = 3e-3
    final_lr: float = 0.1  # both learning rates decay linearly to this fraction of their start
    noise_start: float = 0.7  # exploration std, in units of the target's std; geometric decay ...
    noise_end: float = 0.3  # ... to this at the last update
    zo_scale: float = 0.1  # GMEZO: norm of the perturbation of the critic's last layer
    zo_lr: float = 0.01  # GMEZO: zero-order step size
    gmezo_action_noise: bool = False  # GMEZO: also add the others' action noise (default: as documented, none)
    sl_lr: float = 0.01  # SL-MLP: Adam learning rate of the regression
    validate_every: int = 100  # updates between greedy validation plays (0: keep the last actor)
    validation_rounds: int = 1000  # fixed rounds (their own seed); the best actor on them is returned
    threads: int = 1  # torch threads while training


DEFAULTS = GuessSettings()


def actor_lr_for(n_agents: int, settings: GuessSettings = DEFAULTS) -> float:
    """The actor's learning rate for a team of ``n_agents``: ``actor_lr`` up to 5, times 5 / N beyond.
    The actor ascends the sum of N agents' Q values; at 20 agents the 5-agent rate overshot
    (BiCNet 0.80, CommNet 0.63; at a quarter of it 0.17 and 0.06: docs/guessing.md)."""
    return settings.actor_lr * min(1.0, 5 / n_agents)


@dataclass
class GuessResult:
    model: str
    agents: int
    mean_abs_error: float
    std_abs_error: float
    test_steps: int
    updates: int
    seconds: float
    zero_guess_error: float  # guessing 0, on the same test rounds
    own_number_error: float  # guessing one's own number (the best without communication)
    curve: tuple[tuple[int, float], ...] = ()  # (updates done, mean |action - target| on the validation rounds)

    def first_update_under(self, level: float) -> int | None:
        """The first validation point whose error is at or under ``level`` (None: never)."""
        return next((k for k, error in self.curve if error <= level), None)


def default_updates(n_agents: int) -> int:
    """Training budget: 1,500 updates for 5 agents (well within a minute here), 5,000 for more."""
    return 1500 if n_agents <= 5 else 5000


def target_std(n_agents: int) -> float:
    """The std of the sum of ``n_agents`` numbers (the truncation at 5.6 σ is negligible)."""
    return SIGMA * math.sqrt(n_agents)


def analytic_errors(n_agents: int) -> dict[str, float]:
    """Expected |guess - sum| of guessing 0, one's own number (SL-MLP's and IND's optimum) and of
    the greedy MDP's best (agent i knows agents 0..i), for Gaussian numbers of std ``SIGMA``."""
    c = math.sqrt(2 / math.pi) * SIGMA
    return {"zero_guess": c * math.sqrt(n_agents), "own_number": c * math.sqrt(n_agents - 1),
            "gmezo_bound": sum(c * math.sqrt(n_agents - 1 - i) for i in range(n_agents)) / n_agents}


def _env(n_agents: int, batch: int, seed: int) -> GuessingEnv:
    return GuessingEnv(n_agents, batch, seed=seed, sigma=SIGMA)


class GuessPolicy(nn.Module):
    """A trained actor in the game's own units: raw numbers (B, N, 1) -> raw guesses (B, N, 1)."""

    def __init__(self, actor: nn.Module, n_agents: int):
        super().__init__()
        self.actor = actor
        self.scale = target_std(n_agents)

    def forward(self, obs: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
        return self.actor(obs / SIGMA, alive) * self.scale


class _Validator:
    """Greedy play on fixed validation rounds (disjoint from training and test rounds): remembers
    the actor weights with the best mean reward so far, so a late collapse costs nothing."""

    def __init__(self, actor: nn.Module, n_agents: int, rounds: int):
        self.actor, self.scale = actor, target_std(n_agents)
        self.env = _env(n_agents, rounds, VALIDATION_SEED)
        self.alive = torch.ones(rounds, n_agents, dtype=torch.bool)
        self.best, self.state = -math.inf, None

    def check(self) -> float:
        obs = self.env.reset()  # the same rounds every time
        with torch.no_grad():
            guess = self.actor(torch.as_tensor(obs / SIGMA), self.alive).numpy()
        reward = float(self.env.step(guess * self.scale).reward.mean())
        if reward > self.best:
            self.best, self.state = reward, copy.deepcopy(self.actor.state_dict())
        return reward

    def restore_best(self) -> None:
        self.check()
        self.actor.load_state_dict(self.state)


def _set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    for group in opt.param_groups:
        group["lr"] = lr


def train(model: str, n_agents: int, *, updates: int | None = None, seed: int = 0,
          settings: GuessSettings = DEFAULTS, on_update=None, on_validation=None) -> GuessPolicy:
    """Train ``model`` on the guessing game; returns the greedy policy in raw units.
    ``on_update(k)`` follows update k; ``on_validation(updates_done, error)`` every validation play."""
    threads = torch.get_num_threads()
    torch.set_num_threads(settings.threads)
    try:
        return _train(model, n_agents, updates or default_updates(n_agents), seed, settings, on_update,
                      on_validation)
    finally:
        torch.set_num_threads(threads)


def _train(model, n_agents, updates, seed, st: GuessSettings, on_update, on_validation) -> GuessPolicy:
    torch.manual_seed(seed)
    env = _env(n_agents, st.batch, (seed + 1) * TRAIN_SEED_STRIDE)
    scale = target_std(n_agents)
    low, high = np.array([-ACTION_RANGE], np.float32), np.array([ACTION_RANGE], np.float32)
    actor = networks.make_actor(model, 1, low, high, n_agents=n_agents, hidden=st.hidden, rnn=st.rnn)
    alive = np.ones((st.batch, n_agents), bool)
    validator = _Validator(actor, n_agents, st.validation_rounds) if st.validate_every > 0 else None

    def finish(k: int) -> None:
        if validator is not None and (k + 1) % st.validate_every == 0:
            error = -validator.check()  # the reward is -|action - target|, in raw units
            if on_validation:
                on_validation(k + 1, error)
        if on_update:
            on_update(k)

    obs = env.reset()
    if model == "sl_mlp":
        opt = torch.optim.Adam(actor.parameters(), lr=st.sl_lr)
        for k in range(updates):
            _set_lr(opt, st.sl_lr * (1 - (1 - st.final_lr) * k / updates))
            target = torch.as_tensor(env.targets / scale, dtype=torch.float32)
            guess = actor(torch.as_tensor(obs / SIGMA), torch.as_tensor(alive))[..., 0]
            loss = (guess - target).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            obs = env.step(guess.detach().numpy()[..., None] * scale).obs
            finish(k)
        if validator is not None:
            validator.restore_best()
        return GuessPolicy(actor, n_agents)
    if model not in RL_MODELS:
        raise ValueError(f"unknown guessing-game model {model!r}; known: {', '.join(TABLE_MODELS)}")
    critic = networks.make_critic(model, 1, low, high, n_agents=n_agents, hidden=st.hidden, rnn=st.rnn)
    actor_lr = actor_lr_for(n_agents, st)
    learner = Learner(actor, critic, actor_lr=actor_lr, critic_lr=st.critic_lr, gamma=0.0, tau=0.05)
    # GMEZO: every round is an episode with its own perturbation of the critic's last layer
    gmezo = ZeroOrderExploration(learner.critic, scale=st.zo_scale, lr=st.zo_lr, seed=seed) \
        if model == "gmezo" else None
    rs = np.random.default_rng(seed)
    batch = None
    for k in range(updates):
        frac = k / updates
        learner.scale_lr(1 - (1 - st.final_lr) * frac)
        std = st.noise_start * (st.noise_end / st.noise_start) ** frac
        if gmezo is not None:
            # A new episode under a new perturbation: the actor climbs the perturbed Q on the last rounds
            if batch is not None:
                learner.update(batch)
            if not st.gmezo_action_noise:
                std = 0.0  # parameter-space exploration instead of action noise
        greedy = learner.act(obs / SIGMA, alive)
        action = np.clip(greedy + rs.normal(0, std, greedy.shape), low, high).astype(np.float32)
        step = env.step(action * scale)
        batch = {
            "obs": step.next_obs / SIGMA, "action": action, "reward": step.reward / scale,
            "next_obs": step.next_obs / SIGMA, "done": step.done, "alive": alive, "next_alive": alive,
        }
        if gmezo is not None:
            gmezo.episode_finished(float(step.reward.mean() / scale))  # the zero-order step, a new perturbation
        else:
            learner.update(batch)
        obs = step.obs
        finish(k)
    if validator is not None:
        validator.restore_best()
    return GuessPolicy(actor, n_agents)


def evaluate(policy: nn.Module, n_agents: int, test_steps: int = TEST_STEPS,
             seed: int = TEST_SEED) -> tuple[float, float]:
    """Mean and std of |action - target| over ``test_steps`` rounds, every agent counted."""
    env = _env(n_agents, test_steps, seed)
    obs = env.reset()
    with torch.no_grad():
        guess = policy(torch.as_tensor(obs), torch.ones(obs.shape[:2], dtype=torch.bool))[..., 0]
    err = np.abs(guess.numpy() - env.targets)
    return float(err.mean()), float(err.std())


def reference_errors(n_agents: int, test_steps: int = TEST_STEPS, seed: int = TEST_SEED) -> tuple[float, float]:
    """|guess - sum| of guessing 0 and of guessing one's own number, on the test rounds."""
    env = _env(n_agents, test_steps, seed)
    obs = env.reset()[..., 0]
    return float(np.abs(env.targets).mean()), float(np.abs(obs - env.targets).mean())


def run_one(model: str, n_agents: int, *, updates: int | None = None, seed: int = 0, progress: bool = True,
            label: str | None = None, settings: GuessSettings = DEFAULTS) -> GuessResult:
    """Train one model on one team size and test it (``train_and_test`` without the policy)."""
    return train_and_test(model, n_agents, updates=updates, seed=seed, progress=progress, label=label,
                          settings=settings)[0]


def train_and_test(model: str, n_agents: int, *, updates: int | None = None, seed: int = 0, progress: bool = True,
                   label: str | None = None, settings: GuessSettings = DEFAULTS) -> tuple[GuessResult, GuessPolicy]:
    """Train, then test on the 10,000 test rounds; the result and the trained (best of run) policy."""
    updates = updates or default_updates(n_agents)
    start = time.perf_counter()
    curve = []
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(label or f"{model}, {n_agents} agents", total=updates)
        policy = train(model, n_agents, updates=updates, seed=seed, settings=settings,
                       on_update=lambda k: bar.advance(task), on_validation=lambda k, e: curve.append((k, e)))
    mean, std = evaluate(policy, n_agents)
    seconds = time.perf_counter() - start
    zero, own = reference_errors(n_agents)
    return GuessResult(model, n_agents, mean, std, TEST_STEPS, updates, seconds, zero, own, tuple(curve)), policy


def table_results(*, updates: int | None = None, seed: int = 0, jobs: int = 1, progress: bool = True
                  ) -> list[GuessResult]:
    """Every cell of Table 2, in the table's order (team size, then ``TABLE_MODELS``). With ``jobs`` > 1
    the runs go to that many child processes, the longest (the largest teams) first; each run seeds
    itself and trains on one torch thread, so the results are those of ``jobs=1`` (to float rounding)."""
    cells = [(m, n) for n in TABLE_AGENTS for m in TABLE_MODELS]
    if jobs == 1:
        return [run_one(m, n, updates=updates, seed=seed, progress=progress) for m, n in cells]
    with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool, \
            Progress(disable=not progress, transient=True) as bar:
        futures = {cell: pool.submit(run_one, *cell, updates=updates, seed=seed, progress=False)
                   for cell in reversed(cells)}
        task = bar.add_task(f"Table 2, {jobs} runs at a time", total=len(cells))
        for _ in as_completed(futures.values()):
            bar.advance(task)
        return [futures[cell].result() for cell in cells]


def plot_curves(results: list[GuessResult], path: str | Path) -> None:
    """Validation error against updates, a panel per team size, a line per run in its model's colour
    (log scale; several runs of a model, e.g. seeds, share its label); the paper's Table 2 figure of
    each model as a dotted line of its colour, guessing one's own number (the best without
    communication) dashed grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter

    sizes = sorted({r.agents for r in results})
    fig, axes = plt.subplots(1, len(sizes), figsize=(4.2 * len(sizes) + 0.6, 3.6), squeeze=False)
    for ax, n in zip(axes[0], sizes, strict=True):
        row = [r for r in results if r.agents == n]
        for model in dict.fromkeys(r.model for r in row):  # several runs of a model (seeds): one label
            color = f"C{TABLE_MODELS.index(model)}"
            runs = [r for r in row if r.model == model and r.curve]
            for k, r in enumerate(runs):
                ax.plot(*zip(*r.curve, strict=True), color=color, lw=1.2 if len(runs) == 1 else 0.9,
                        alpha=1.0 if len(runs) == 1 else 0.7, label=None if k else model)
            paper = PAPER_TABLE2.get(n, {}).get(model)
            if paper:
                ax.axhline(paper[0], color=color, ls=":", lw=1)
        ax.axhline(row[0].own_number_error, color="grey", ls="--", lw=1, label="own number")
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(FormatStrFormatter(""))
        ax.set_xlabel("updates")
        ax.set_title(f"{n} agents")
    axes[0][0].set_ylabel("validation |action - target|")
    axes[0][0].legend(loc="upper right", fontsize=7)
    fig.suptitle("Guessing game: greedy play on the validation rounds\n(dotted: the paper's Table 2)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


MESSAGE_DRAWS = 5000  # random rounds on which the forward messages' principal direction is found


@dataclass
class MessageFit:
    """One forward message of a trained BiCNet actor (Figure 5 of the paper), reduced to a number:
    its projection on its first principal component over random rounds (the sign chosen so that it
    grows with agent 1's number), fitted linearly on the numbers of the agents it comes from."""

    senders: int  # the message leaves agent ``senders`` (1-based) and carries agents 1..senders
    variance_share: float  # of the message's variance along the first principal component
    coefficients: tuple[float, ...]  # of agents 1..senders' raw numbers in the linear fit
    r2: float  # of that fit


def _forward_messages(actor: nn.Module, numbers: np.ndarray) -> np.ndarray:
    """The forward messages (B, N, h) for raw numbers (B, N)."""
    obs = torch.as_tensor(numbers[..., None] / SIGMA, dtype=torch.float32)
    with torch.no_grad():
        return actor.messages(obs, torch.ones(numbers.shape, dtype=torch.bool))[..., :actor.hidden].numpy()


def message_fits(policy: GuessPolicy, seed: int = 0
                 ) -> tuple[list[MessageFit], list[tuple[np.ndarray, np.ndarray]]]:
    """The messages agent 1 passes to agent 2 and agents 1-2 pass to agent 3, each as a
    ``MessageFit`` and as (principal direction, mean state), to project a grid of numbers on for the
    picture. The random rounds are drawn like the validation rounds (seed ``VALIDATION_SEED + seed``)."""
    actor = policy.actor
    if not hasattr(actor, "messages") or actor.n_agents < 3:
        raise ValueError("the messages are those of a BiCNet actor of at least 3 agents")
    numbers = _env(actor.n_agents, MESSAGE_DRAWS, VALIDATION_SEED + seed).reset()[..., 0].astype(np.float32)
    states = _forward_messages(actor, numbers)
    fits, directions = [], []
    for senders in (1, 2):
        m = states[:, senders - 1]
        centred = m - m.mean(0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        direction = vt[0] * np.sign(np.corrcoef(centred @ vt[0], numbers[:, 0])[0, 1])
        value = centred @ direction
        x = np.c_[numbers[:, :senders], np.ones(len(value))]
        coef, *_ = np.linalg.lstsq(x, value, rcond=None)
        r2 = 1 - float(((x @ coef - value) ** 2).sum() / ((value - value.mean()) ** 2).sum())
        fits.append(MessageFit(senders, float(sv[0] ** 2 / (sv ** 2).sum()), tuple(map(float, coef[:-1])), r2))
        directions.append((direction, m.mean(0)))
    return fits, directions


def plot_messages(policy: GuessPolicy, path: str | Path, seed: int = 0) -> list[MessageFit]:
    """The paper's Figure 5 for a trained BiCNet actor: the message agent 1 passes to agent 2 against
    agent 1's number (left), and the one agents 1 and 2 pass to agent 3 over both numbers (middle),
    each as its first principal component, one colour scale (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fits, directions = message_fits(policy, seed)
    span = 3 * SIGMA  # 99.7 % of the numbers
    grid = np.linspace(-span, span, 121, dtype=np.float32)
    x1, x2 = np.meshgrid(grid, grid)  # rows: agent 2's number, columns: agent 1's
    rounds = np.zeros((x1.size, policy.actor.n_agents), np.float32)
    rounds[:, 0], rounds[:, 1] = x1.ravel(), x2.ravel()
    states = _forward_messages(policy.actor, rounds)
    (d1, mean1), (d2, mean2) = directions
    left = ((states[:, 0] - mean1) @ d1).reshape(x1.shape)[:1]  # agent 1's message ignores agent 2
    middle = ((states[:, 1] - mean2) @ d2).reshape(x1.shape)
    vmax = float(max(np.abs(left).max(), np.abs(middle).max()))
    colours = {"cmap": "coolwarm", "vmin": -vmax, "vmax": vmax}
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4.4), layout="constrained")
    f1, f2 = fits
    a.scatter(grid, left[0], c=left[0], s=12, **colours)
    a.axhline(0, color="grey", lw=0.5)
    a.set_xlabel("agent 1's number")
    a.set_ylabel("message (first principal component)")
    a.set_title(f"agent 1 -> agent 2: {f1.variance_share:.0%} of it on PC1\n"
                f"PC1 = {f1.coefficients[0]:.2f} x1, R² {f1.r2:.3f}", fontsize=9)
    image = b.imshow(middle, extent=(-span, span, -span, span), aspect="auto", origin="lower", **colours)
    b.contour(x1, x2, middle, levels=9, colors="black", linewidths=0.5, alpha=0.6)
    b.set_xlabel("agent 1's number")
    b.set_ylabel("agent 2's number")
    b.set_title(f"agents 1, 2 -> agent 3: {f2.variance_share:.0%} of it on PC1\n"
                f"PC1 = {f2.coefficients[0]:.2f} x1 + {f2.coefficients[1]:.2f} x2, R² {f2.r2:.3f}", fontsize=9)
    fig.colorbar(image, ax=b, label="message (first principal component)")
    fig.suptitle(f"BiCNet's forward messages, {policy.actor.n_agents} agents (the paper's Figure 5)", fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return fits


def _png_path(arg: str | None, flag: str) -> Path | None:
    """A PNG path given to ``flag``, checked before any training so that a long run cannot end on a bad path."""
    return None if arg is None else output_file(arg, flag, ".png")


def _reached(r: GuessResult) -> str:
    """The update at which validation first reached the paper's figure for this cell: "700",
    "never", or "" where there is no figure or no curve."""
    paper = PAPER_TABLE2.get(r.agents, {}).get(r.model)
    if paper is None or not r.curve:
        return ""
    k = r.first_update_under(paper[0])
    return str(k) if k is not None else "never"


def add_arguments(p) -> None:
    p.add_argument("--agents", type=int, default=5, help="number of agents (default 5)")
    p.add_argument("--model", default="bicnet", choices=TABLE_MODELS, help="network (default bicnet)")
    p.add_argument("--updates", type=int, help="training updates (default: 1500 for 5 agents, 5000 for more)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--table", action="store_true", help="reproduce all of Table 2 (3 team sizes x 5 models)")
    p.add_argument("--jobs", type=int, default=1, help="--table: training runs at once, one process and one torch "
                   "thread each (default 1; the results do not depend on it)")
    p.add_argument("--plot", metavar="PATH", help="write the validation curves (error against updates) to this PNG")
    p.add_argument("--messages", metavar="PATH", help="bicnet, 3 agents or more: draw the messages its agents "
                   "learnt to pass (the paper's Figure 5) to this PNG")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def run(args) -> int:
    if args.agents < 2:
        raise ValueError(f"--agents must be at least 2, got {args.agents}")
    if args.updates is not None and args.updates < 1:
        raise ValueError(f"--updates must be at least 1, got {args.updates}")
    if args.jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {args.jobs}")
    if args.jobs > 1 and not args.table:
        raise ValueError("--jobs runs the cells of --table side by side: one run has nothing to share out")
    plot, messages = _png_path(args.plot, "--plot"), _png_path(args.messages, "--messages")
    if messages and (args.table or args.model != "bicnet" or args.agents < 3):
        raise ValueError("--messages draws what BiCNet's agents pass along their chain: it needs --model bicnet, "
                         "--agents 3 or more, and no --table")
    if args.table:
        _table_command(args, plot)
    else:
        _one_run_command(args, plot, messages)
    return 0


def _one_run_command(args, plot: Path | None, messages: Path | None) -> None:
    r, policy = train_and_test(args.model, args.agents, updates=args.updates, seed=args.seed, progress=not args.json)
    paper = PAPER_TABLE2.get(args.agents, {}).get(args.model)
    if plot:
        plot_curves([r], plot)
    fits = plot_messages(policy, messages) if messages else []
    if args.json:
        print(json.dumps(asdict(r) | {"paper": paper} | ({"messages": [asdict(f) for f in fits]} if fits else {})))
        return
    ref = f" (paper: {paper[0]} ± {paper[1]})" if paper else ""
    reached = _reached(r)
    if reached == "never":
        reached = "; validation never reached the paper's figure"
    elif reached:
        reached = f"; validation first reached the paper's figure at update {reached}"
    print(f"guessing game, {r.agents} agents, {r.model}: |action - target| = {r.mean_abs_error:.2f} "
          f"± {r.std_abs_error:.2f} over {r.test_steps} test steps{ref}; guessing 0: {r.zero_guess_error:.2f}, "
          f"own number: {r.own_number_error:.2f}; trained {r.updates} updates in {r.seconds:.0f} s{reached}")
    if plot:
        print(f"validation curve: {plot}")
    for f in fits:
        senders = "agents 1-2" if f.senders == 2 else "agent 1"
        terms = " + ".join(f"{c:.2f} x{k + 1}" for k, c in enumerate(f.coefficients))
        print(f"message from {senders} to agent {f.senders + 1}: first principal component "
              f"({f.variance_share:.0%} of its variance) = {terms} (R² {f.r2:.3f})")
    if messages:
        print(f"messages: {messages}")


def _table_command(args, plot: Path | None) -> None:
    start = time.perf_counter()
    results = table_results(updates=args.updates, seed=args.seed, jobs=args.jobs, progress=not args.json)
    wall = time.perf_counter() - start
    if plot:
        plot_curves(results, plot)
    if args.json:
        print(json.dumps([asdict(r) | {"paper": PAPER_TABLE2[r.agents][r.model]} for r in results], indent=1))
        return
    table = Table(title="Guessing game: mean |action - target| ± std over 10,000 test steps (ours / paper)")
    reached = Table(title="Validation first at or under the paper's figure (updates, every 100)")
    table.add_column("agents")
    reached.add_column("agents")
    for m in TABLE_MODELS:
        table.add_column(m, justify="right")
        reached.add_column(m, justify="right")
    table.add_column("guess 0 / own number", justify="right")
    for n in TABLE_AGENTS:
        row = [r for r in results if r.agents == n]
        table.add_row(str(n), *[f"{r.mean_abs_error:.2f}±{r.std_abs_error:.2f} / {PAPER_TABLE2[n][r.model][0]}"
                                for r in row], f"{row[0].zero_guess_error:.2f} / {row[0].own_number_error:.2f}")
        reached.add_row(str(n), *[_reached(r) or "-" for r in row])
    console = Console(width=max(Console().width, 140))
    console.print(table)
    console.print(reached)
    if plot:
        console.print(f"validation curves: {plot}")
    console.print(f"total time {wall:.0f} s" + (f" on {args.jobs} processes (the runs' own times add up to "
                                                f"{sum(r.seconds for r in results):.0f} s)" if args.jobs > 1 else ""))
