"""What the exploration noise does to a trained policy's games: its greedy win rate against the same
policy with the training's OU noise on every action entry, and on one entry at a time (issue 18,
docs/training.md hypothesis 12).

    python -m experiments.noise_probe CHECKPOINT [CHECKPOINT ...] [--sigma S] [--episodes N] [--json]

Each row plays the same held-out games (``EVAL_SEED``) as ``bicnet eval``; ``--sigma`` defaults to
the noise the run had reached at its checkpoint (``action_noise_sigma``). Beside the win rates, the
tactic metrics of those games (``combat.tactics``: collisions between own units, hit and run ...).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from bicnet.agent import build_env
from bicnet.checkpoint import load_checkpoint
from bicnet.evaluation import EVAL_SEED, load_policy, play_episodes
from bicnet.exploration import action_noise_sigma, add_noise
from bicnet.noise import OUNoise
from combat.actions import ACTION_NAMES
from combat.tactics import TacticsMeter

SHOWN = ("collision_rate", "hit_and_run", "loads")  # tactic metrics printed beside the win rates


def play_with_noise(policy, cfg, entries: np.ndarray, sigma: float, episodes: int = 100,
                    seed: int = EVAL_SEED) -> tuple[float, dict]:
    """``(win rate, tactic metrics)`` of ``policy`` on the evaluation's games with OU noise of ``sigma``
    (the training's theta, a share of each range) on the action entries where ``entries`` is 1."""
    env = build_env(cfg, min(episodes, 100), seed=seed, stochastic_attack=False)
    space = env.action_space
    noise = OUNoise((env.batch_size, env.n_agents, space.size), theta=cfg.ou_theta, sigma=sigma, seed=seed)
    periodic = space.periodic if cfg.circular_angle else None  # wrapped where the training wraps it
    meter = TacticsMeter.for_env(env)
    last = [env.observe(), env.alive]

    def noisy_step():
        action = add_noise(policy.act(*last), noise.sample() * entries, space.low, space.high, periodic)
        r = env.step(action)
        noise.reset(r.done)
        last[:] = r.obs, r.alive
        return r

    won, _ = play_episodes(env, episodes, noisy_step, meter)
    return float(won.mean()), meter.result()


def probe(checkpoint: str, sigma: float | None = None, episodes: int = 100) -> dict:
    """Per way of playing (greedy, noise on all entries, noise on each entry alone): win rate and tactics."""
    policy, cfg = load_policy(checkpoint)
    if sigma is None:
        sigma = action_noise_sigma(cfg, int(load_checkpoint(checkpoint)["state"]["env_steps"]))
    size = build_env(cfg, 1, seed=0, stochastic_attack=False).action_space.size
    ways = {"greedy": np.zeros(size, np.float32), "noise on all": np.ones(size, np.float32)}
    for i, name in enumerate(ACTION_NAMES[:size]):
        ways[f"noise on {name}"] = np.eye(size, dtype=np.float32)[i]
    rows = {}
    for way, entries in ways.items():
        rate, tactics = play_with_noise(policy, cfg, entries, sigma, episodes)
        rows[way] = {"win_rate": rate, **{k: tactics.get(k) for k in SHOWN}}
    return {"checkpoint": checkpoint, "scenario": cfg.scenario, "sigma": sigma, "episodes": episodes, "ways": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.noise_probe", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="training checkpoints (a run's checkpoint.pt)")
    parser.add_argument("--sigma", type=float, default=None, help="OU sigma (default: the run's at the checkpoint)")
    parser.add_argument("--episodes", type=int, default=100, help="games per way of playing (default 100)")
    parser.add_argument("--json", action="store_true", help="print one JSON object per checkpoint")
    args = parser.parse_args(argv)
    if args.sigma is not None and not 0 <= args.sigma < 1:
        parser.error(f"--sigma must be in [0, 1), got {args.sigma}")
    for checkpoint in args.checkpoints:
        result = probe(checkpoint, args.sigma, args.episodes)
        if args.json:
            print(json.dumps(result))
            continue
        print(f"{checkpoint} ({result['scenario']}, sigma {result['sigma']:.3f}, {args.episodes} games)")
        for way, row in result["ways"].items():
            shown = "  ".join(f"{k} {v:.2f}" for k, v in row.items() if k != "win_rate" and v is not None)
            print(f"  {way:18s} win rate {row['win_rate']:.2f}  {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
