"""``bicnet guess``: the paper's guessing game (Table 2), trained with the library's own learner.

Every agent sees one number; every agent's target is the sum of all of them; the reward is
``-|action - target|``. Each round is a one-step episode, so the critic regresses ``Q_i`` on the
reward itself (``done`` is always true) and the actor ascends ``Σ_i Q_i``: the same ``Learner``
that trains on combats. Rounds are fresh draws, so no replay is needed: each update learns from
a new batch of rounds played with Gaussian exploration noise.

SL-MLP, the paper's supervised baseline, is a per-agent MLP with 10 hidden units trained by
regression on the target; it sees only its own number, so its best guess is that number (plus the
others' mean, zero), and its error is that of ignoring the others.

The numbers are a Gaussian truncated to [-10, 10]. The paper does not give its width; we use
``SIGMA = 1.8``, the width at which SL-MLP's error (the mean absolute sum of the others' numbers,
``0.8 · σ · sqrt(N - 1)``) reproduces the paper's 2.82 / 4.31 / 6.71 for 5 / 10 / 20 agents.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from bicnet import networks
from bicnet.algorithm import Learner
from combat.guessing import GuessingEnv

SIGMA = 1.8
TABLE_AGENTS = (5, 10, 20)
TABLE_MODELS = ("sl_mlp", "ind", "commnet", "gmezo", "bicnet")
PAPER_TABLE2 = {  # mean |action - target| ± std over 10,000 test steps
    5: {"sl_mlp": (2.82, 2.38), "ind": (13.92, 12.0), "commnet": (0.57, 0.41), "gmezo": (5.92, 7.623),
        "bicnet": (0.52, 0.51)},
    10: {"sl_mlp": (4.31, 3.67), "ind": (15.32, 13.90), "commnet": (1.18, 0.90), "gmezo": (9.21, 8.22),
         "bicnet": (0.97, 0.91)},
    20: {"sl_mlp": (6.71, 5.31), "ind": (19.67, 14.61), "commnet": (3.88, 3.03), "gmezo": (13.65, 11.74),
         "bicnet": (3.12, 2.93)},
}


@dataclass
class GuessResult:
    model: str
    agents: int
    mean_abs_error: float
    std_abs_error: float
    test_steps: int
    updates: int
    seconds: float


def default_updates(n_agents: int) -> int:
    """Training budget: enough for 5 agents within a minute on a 2-core machine, more for more agents."""
    return 3000 if n_agents <= 5 else 4000 if n_agents <= 10 else 6000


def _env(n_agents: int, batch: int, seed: int) -> GuessingEnv:
    return GuessingEnv(n_agents, batch, seed=seed, sigma=SIGMA)


def _normalised(obs: np.ndarray) -> np.ndarray:
    return obs / 10.0  # numbers lie in [-10, 10]


def train(model: str, n_agents: int, *, updates: int | None = None, batch: int = 128, seed: int = 0,
          hidden: int = 64, lr: float = 0.002, noise: float = 0.1, on_update=None):
    """Train ``model`` on the guessing game; returns the actor (greedy on normalised numbers)."""
    torch.manual_seed(seed)
    updates = updates or default_updates(n_agents)
    env = _env(n_agents, batch, seed)
    low, high = env.action_space.low, env.action_space.high
    actor = networks.make_actor(model, 1, low, high, n_agents=n_agents, hidden=hidden)
    alive = np.ones((batch, n_agents), bool)
    rs = np.random.default_rng(seed)
    obs = env.reset()
    if model == "sl_mlp":
        opt = torch.optim.Adam(actor.parameters(), lr=lr)
        for k in range(updates):
            target = torch.as_tensor(env.targets, dtype=torch.float32)
            guess = actor(torch.as_tensor(_normalised(obs)), torch.as_tensor(alive))[..., 0]
            loss = (guess - target).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            obs = env.step(guess.detach().numpy()[..., None]).obs
            if on_update:
                on_update(k)
        return actor
    critic = networks.make_critic(model, 1, low, high, n_agents=n_agents, hidden=hidden)
    learner = Learner(actor, critic, actor_lr=lr, critic_lr=lr, gamma=0.0, tau=0.05)
    span = float(high[0] - low[0])
    for k in range(updates):
        greedy = learner.act(_normalised(obs), alive)
        action = np.clip(greedy + rs.normal(0, noise * span / 2, greedy.shape), low, high).astype(np.float32)
        step = env.step(action)
        learner.update({
            "obs": _normalised(step.next_obs), "action": action, "reward": step.reward,
            "next_obs": _normalised(step.next_obs), "done": step.done, "alive": alive, "next_alive": alive,
        })
        obs = step.obs
        if on_update:
            on_update(k)
    return actor


def evaluate(actor, n_agents: int, test_steps: int = 10_000, seed: int = 12345) -> tuple[float, float]:
    """Mean and std of |action - target| over ``test_steps`` rounds, every agent counted."""
    env = _env(n_agents, test_steps, seed)
    obs = env.reset()
    with torch.no_grad():
        guess = actor(torch.as_tensor(_normalised(obs)), torch.ones(obs.shape[:2], dtype=torch.bool))[..., 0]
    err = np.abs(guess.numpy() - env.targets)
    return float(err.mean()), float(err.std())


def run_one(model: str, n_agents: int, *, updates: int | None = None, seed: int = 0, progress: bool = True,
            label: str | None = None) -> GuessResult:
    updates = updates or default_updates(n_agents)
    start = time.perf_counter()
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(label or f"{model}, {n_agents} agents", total=updates)
        actor = train(model, n_agents, updates=updates, seed=seed, on_update=lambda k: bar.advance(task))
    mean, std = evaluate(actor, n_agents)
    return GuessResult(model, n_agents, mean, std, 10_000, updates, time.perf_counter() - start)


def add_arguments(p) -> None:
    p.add_argument("--agents", type=int, default=5, help="number of agents (default 5)")
    p.add_argument("--model", default="bicnet", choices=TABLE_MODELS, help="network (default bicnet)")
    p.add_argument("--updates", type=int, help="training updates (default: a budget by team size)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--table", action="store_true", help="reproduce all of Table 2 (3 team sizes x 5 models)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def run(args) -> int:
    if args.agents < 2:
        raise ValueError(f"--agents must be at least 2, got {args.agents}")
    if not args.table:
        r = run_one(args.model, args.agents, updates=args.updates, seed=args.seed, progress=not args.json)
        paper = PAPER_TABLE2.get(args.agents, {}).get(args.model)
        if args.json:
            print(json.dumps(asdict(r) | {"paper": paper}))
        else:
            ref = f" (paper: {paper[0]} ± {paper[1]})" if paper else ""
            print(f"guessing game, {r.agents} agents, {r.model}: |action - target| = {r.mean_abs_error:.2f} "
                  f"± {r.std_abs_error:.2f} over {r.test_steps} test steps{ref}; trained {r.updates} updates "
                  f"in {r.seconds:.0f} s")
        return 0
    results = [run_one(m, n, seed=args.seed, progress=not args.json) for n in TABLE_AGENTS for m in TABLE_MODELS]
    if args.json:
        print(json.dumps([asdict(r) | {"paper": PAPER_TABLE2[r.agents][r.model]} for r in results], indent=1))
        return 0
    table = Table(title="Guessing game: mean |action - target| ± std over 10,000 test steps (ours / paper)")
    table.add_column("agents")
    for m in TABLE_MODELS:
        table.add_column(m, justify="right")
    for n in TABLE_AGENTS:
        row = [r for r in results if r.agents == n]
        table.add_row(str(n), *[f"{r.mean_abs_error:.2f}±{r.std_abs_error:.2f} / {PAPER_TABLE2[n][r.model][0]}"
                                for r in row])
    console = Console(width=max(Console().width, 120))
    console.print(table)
    console.print(f"total time {sum(r.seconds for r in results):.0f} s")
    return 0
