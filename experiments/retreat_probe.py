"""Does retreating pay for a trained actor, and do its critic and its exploration know it? (issue 18)

    python -m experiments.retreat_probe CHECKPOINT [--games 100]

Three measurements on the checkpoint's own combat (docs/training.md, "Why the kiting combats are
not learned"):

1. **the retreat rule on top of the actor**: greedy games of the actor alone, and with
   ``hit_and_run``'s retreat (an agent whose weapon cools down within an enemy's reach moves away)
   replacing the actor's action at every step the rule applies, or at a random share of them;
2. **the critic's preference** in those states: ``Q_i(s, a)`` with the retreating agent's action
   replaced by the move away, against the actor's own action;
3. **where exploration moves**: over exploring play (the run's noise at its last step), the share of
   the agents' moves that head away from their nearest enemy, and of those while the weapon cools.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from bicnet.agent import build_env, load_learner
from bicnet.decision_noise import decision_noise
from bicnet.exploration import action_noise_sigma, explore
from bicnet.noise import OUNoise
from bicnet.param_noise import parameter_noise
from combat.engine import MOVE
from combat.policies import hit_and_run

SHARES = (1.0, 0.5, 0.3, 0.1)  # of the steps where the rule applies, at random


def retreat_actions(env, actions: np.ndarray, alive: np.ndarray, apply: np.ndarray | None = None):
    """``(actions, retreating)``: the actions with ``hit_and_run``'s retreat (attack off, aimed at its
    flee point at full distance) for the living agents it orders to move, where ``apply`` (B, N) allows."""
    n = env.n_agents
    cmd = hit_and_run(env.combat, 0)
    retreating = (cmd.order[:, :n] == MOVE) & alive
    if apply is not None:
        retreating &= apply
    away = cmd.point[:, :n] - env.combat.pos[:, :n]
    out = actions.copy()
    out[..., 0] = np.where(retreating, 0.0, out[..., 0])
    out[..., 1] = np.where(retreating, np.arctan2(away[..., 1], away[..., 0]) / np.pi, out[..., 1])
    out[..., 2] = np.where(retreating, 1.0, out[..., 2])
    return out.astype(np.float32), retreating


def win_rate(learner, cfg, games: int, share: float | None, seed: int = 777) -> float:
    """Greedy games of the actor, with the retreat rule at ``share`` of its steps (None: the actor alone)."""
    env = build_env(cfg, games, seed=seed, stochastic_attack=False)
    env.auto_reset = False
    rng = np.random.default_rng(seed)
    obs, alive = env.reset(), env.alive
    done, won = np.zeros(games, bool), np.zeros(games, bool)
    for _ in range(cfg.max_steps):
        actions = learner.act(obs, alive)
        if share is not None:
            actions, _ = retreat_actions(env, actions, alive, rng.random(alive.shape) < share)
        r = env.step(actions)
        won |= r.done & ~done & r.won
        done |= r.done
        if done.all():
            break
        obs, alive = r.obs, r.alive
    return float(won.mean())


def critic_preference(learner, cfg, games: int, seed: int = 777) -> dict:
    """Over the states of games played with the retreat rule: Q_i(s, retreat) - Q_i(s, actor's action)
    of each retreating agent (the median, and the share above 0)."""
    env = build_env(cfg, games, seed=seed, stochastic_attack=False)
    env.auto_reset = False
    obs, alive = env.reset(), env.alive
    gaps = []
    for _ in range(cfg.max_steps):
        own = learner.act(obs, alive)
        retreat, retreating = retreat_actions(env, own, alive)
        if cfg.executed_decisions:  # the critic was trained on the executed 0 or 1
            own[..., 0], retreat[..., 0] = own[..., 0] > 0.5, retreat[..., 0] > 0.5
        if retreating.any():
            with torch.no_grad():
                o, m = torch.as_tensor(obs), torch.as_tensor(alive)
                q_own = learner.critic(o, torch.as_tensor(own, dtype=torch.float32), m).numpy()
                q_retreat = learner.critic(o, torch.as_tensor(retreat, dtype=torch.float32), m).numpy()
            gaps.append((q_retreat - q_own)[retreating])
        r = env.step(retreat)
        if r.done.all():
            break
        obs, alive = r.obs, r.alive
    gaps = np.concatenate(gaps) if gaps else np.zeros(0)
    return {"agent_steps": int(gaps.size), "median_gap": float(np.median(gaps)) if gaps.size else None,
            "prefers_retreat": float(np.mean(gaps > 0)) if gaps.size else None}


def exploring_moves(learner, cfg, env_steps: int, weight_noise: dict | None = None, combats: int = 16,
                    steps: int = 300, seed: int = 123) -> dict:
    """Exploring play (the run's OU noise, decisions and flips at ``env_steps``, its weight noise from the
    saved ``weight_noise`` state): the share of agent-steps that move, of moves heading away from the
    nearest living enemy, and of moves away while cooling."""
    env = build_env(cfg, combats, seed=seed, stochastic_attack=cfg.stochastic_attack)
    space = env.action_space
    noise = OUNoise((combats, env.n_agents, space.size), theta=cfg.ou_theta, sigma=action_noise_sigma(cfg, env_steps),
                    seed=seed)
    perturbed = parameter_noise(cfg, learner.actor, seed)
    if perturbed is not None and weight_noise is not None:
        perturbed.load_state_dict(weight_noise)
    pushed = decision_noise(cfg, env, seed)  # its scale adapts within the first hundred steps
    obs, alive = env.reset(), env.alive
    n, moves, acted, away, cooling_away = env.n_agents, 0, 0, 0, 0
    for _ in range(steps):
        c = env.combat
        pos, on_map, cooling = c.pos.copy(), c.on_map.copy(), c.cooldown[:, :n] > cfg.frame_skip
        enemies = (c.table.team != 0)[None, :] & on_map
        act = learner.act
        if perturbed is not None:
            perturbed.step(learner.actor, obs, alive, space.low, space.high)
            act = perturbed.act
        if pushed is not None:
            act = _pushed_by(pushed, act)
        r, batch, _ = explore(env, act, noise, obs, alive, learner.actor.periodic, cfg.executed_decisions,
                              cfg.decision_flip)
        move = alive & (batch["action"][..., 0] <= 0.5)
        acted += int(alive.sum())
        for b, i in zip(*np.nonzero(move), strict=True):
            if not enemies[b].any():
                continue
            to_enemies = pos[b, enemies[b]] - pos[b, i]
            nearest = to_enemies[np.argmin((to_enemies ** 2).sum(-1))]
            angle = batch["action"][b, i, 1] * np.pi
            heading_away = np.cos(angle) * nearest[0] + np.sin(angle) * nearest[1] < 0
            moves += 1
            away += int(heading_away)
            cooling_away += int(heading_away and cooling[b, i])
        if pushed is not None:
            pushed.reset(r.done)
        obs, alive = r.obs, r.alive
    return {"move_share": moves / max(acted, 1), "away_share": away / max(moves, 1),
            "away_while_cooling_share": cooling_away / max(moves, 1)}


def _pushed_by(noise, act):
    def pushed(obs, alive):
        return noise.apply(act(obs, alive), obs, alive)
    return pushed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.retreat_probe", description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", help="a checkpoint.pt of bicnet train --serial")
    parser.add_argument("--games", type=int, default=100, help="greedy games per measurement")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    learner, cfg, state = load_learner(args.checkpoint)
    env_steps, weight_noise = int(state["env_steps"]), state.get("param_noise")
    print(f"{args.checkpoint}: {cfg.model} on {cfg.scenario}, {env_steps:,} env steps")
    print(f"  the actor alone: win rate {win_rate(learner, cfg, args.games, None):.2f}")
    for share in SHARES:
        print(f"  with the retreat rule at {share:.0%} of its steps: {win_rate(learner, cfg, args.games, share):.2f}")
    pref = critic_preference(learner, cfg, args.games)
    print(f"  critic, over {pref['agent_steps']:,} retreating agent-steps: Q(retreat) - Q(actor's) median "
          f"{pref['median_gap']:+.3f}, prefers the retreat in {pref['prefers_retreat']:.0%}")
    moves = exploring_moves(learner, cfg, env_steps, weight_noise)
    print(f"  exploring: {moves['move_share']:.1%} of agent-steps move; of the moves {moves['away_share']:.0%} head "
          f"away from the nearest enemy, {moves['away_while_cooling_share']:.0%} away while the weapon cools")
    return 0


if __name__ == "__main__":
    sys.exit(main())
