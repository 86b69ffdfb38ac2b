"""How good a policy is: greedy games against the built-in AI, scripted policies on the same games,
the best policy a run keeps, and the held-out test that judges it and the final one.

Episode ``e`` of an evaluation seeded ``s`` is the combat keyed ``s + e`` whatever the batch size,
so a win rate is reproducible and the same with a batch of 1 or of 100. Evaluations play the
combats keyed from ``EVAL_SEED`` (they choose the best policy), held-out tests those from
``TEST_SEED`` (they judge it): choosing a policy on some games and reporting it on the same ones
would flatter it. ``evaluate_with_tactics`` and ``play_with_tactics`` also measure the tactics of
the paper's Figures 6-10 on the same games (``combat.tactics``, docs/tactics.md).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from bicnet import config as cfgmod
from bicnet.agent import build_env, build_policy
from bicnet.checkpoint import load_checkpoint, save_checkpoint
from bicnet.policy import Policy
from combat.env import CombatEnv
from combat.policies import POLICIES
from combat.tactics import TacticsMeter

EVAL_SEED = 1_000_000  # the evaluations' combats (keys 1,000,000 on, far above any actor's): they pick the best
TEST_SEED = 2_000_000  # held-out test combats: they judge the best and the final policy
BEST_POLICY = "best_policy.pt"  # the file of a run's best evaluated policy
TEST_RESULT = "test.json"  # the file of a run's held-out test

RULES = ("builtin", "weakest", "closest")  # the paper's rule-based scripts
#: Env steps between two decisions of a rule script: 4 steps of 2 frames = 8 frames, TorchCraft's
#: usual frame skip (7 to 9), which the paper's rule baselines ran under (see docs/calibration.md).
SCRIPT_INTERVAL = 4


@dataclass
class WinRate:
    scenario: str
    policy: str
    episodes: int
    wins: int
    win_rate: float
    ci_low: float
    ci_high: float
    mean_length: float

    def line(self) -> str:
        return (f"{self.scenario}, policy {self.policy}: win rate {self.win_rate:.3f} "
                f"(95% CI {self.ci_low:.3f}-{self.ci_high:.3f}) over {self.episodes} episodes, "
                f"mean length {self.mean_length:.0f} steps")


def wilson_interval(wins: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval for a binomial proportion (better than p ± z·se near 0 and 1)."""
    if n == 0:
        return 0.0, 1.0
    p = wins / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def play(scenario: str, policy: str, episodes: int = 100, *, seed: int = 0, batch: int = 100,
         interval: int | None = None, on_episode=None, **env_kwargs) -> WinRate:
    """Play ``episodes`` combats with our side scripted by ``policy``; the enemy plays its own policy.

    ``interval``: env steps between the script's decisions; by default ``SCRIPT_INTERVAL`` for the
    paper's rule scripts and 1 (every step) for the others, such as the hit-and-run script.
    """
    return _play_script(scenario, policy, episodes, seed=seed, batch=batch, interval=interval, on_episode=on_episode,
                        tactics=False, env_kwargs=env_kwargs)[0]


def play_with_tactics(scenario: str, policy: str, episodes: int = 100, *, seed: int = 0, batch: int = 100,
                      interval: int | None = None, **env_kwargs) -> tuple[WinRate, dict[str, float | None]]:
    """``play`` with the tactic metrics of its games (``combat.tactics.METRICS``)."""
    return _play_script(scenario, policy, episodes, seed=seed, batch=batch, interval=interval, on_episode=None,
                        tactics=True, env_kwargs=env_kwargs)


def _play_script(scenario: str, policy: str, episodes: int, *, seed: int, batch: int, interval: int | None,
                 on_episode, tactics: bool, env_kwargs: dict) -> tuple[WinRate, dict[str, float | None] | None]:
    """``play``'s games, with their tactic metrics if ``tactics`` (else None)."""
    if interval is None:
        interval = SCRIPT_INTERVAL if policy in RULES else 1
    if policy not in POLICIES:
        raise KeyError(f"unknown policy {policy!r}; known policies: {', '.join(POLICIES)}")
    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    env = CombatEnv(scenario, min(batch, episodes), seed=seed, **env_kwargs)
    meter = TacticsMeter.for_env(env) if tactics else None
    won, length = play_episodes(env, episodes, lambda: env.step_policy(policy, interval), meter, on_episode)
    wins = int(won.sum())
    low, high = wilson_interval(wins, episodes)
    result = WinRate(env.scenario.name, policy, episodes, wins, wins / episodes, low, high, float(length.mean()))
    return result, None if meter is None else meter.result()


def play_episodes(env: CombatEnv, episodes: int, step, meter: TacticsMeter | None = None,
              on_episode=None) -> tuple[np.ndarray, np.ndarray]:
    """The one episode loop of every evaluation: ``step()`` steps ``env`` until its episodes
    ``0 .. episodes - 1`` have ended (later ones, begun in freed slots, are left unfinished);
    ``(won, length)`` of each. ``meter`` watches every step, counting those episodes."""
    won = np.full(episodes, -1, np.int8)
    length = np.zeros(episodes, np.int64)
    while (won < 0).any():
        episode = env.episode.copy()
        if meter is not None:
            meter.before_step()
        r = step()
        counted = r.done & (episode < episodes)
        if meter is not None:
            meter.after_step(r.done, counted)
        for slot in np.flatnonzero(counted):
            won[episode[slot]], length[episode[slot]] = r.won[slot], r.length[slot]
            if on_episode:
                on_episode()
    return won, length


def evaluate_policy(policy: Policy, cfg, episodes: int, seed: int = EVAL_SEED, scenario: str | None = None) -> float:
    """Greedy win rate of ``policy`` (anything with ``act(obs, alive)``, e.g. ``Learner.delivered``)
    against the built-in AI over ``episodes`` combats (attack when p > 0.5)."""
    return _evaluate(policy, cfg, episodes, seed, scenario, tactics=False)[0]


def evaluate_with_tactics(policy: Policy, cfg, episodes: int, seed: int = EVAL_SEED,
                          scenario: str | None = None) -> tuple[float, dict[str, float | None]]:
    """``(win_rate, tactics)``: ``evaluate_policy``'s win rate (the same games, the same number) and
    the tactic metrics of those games (``combat.tactics.METRICS``)."""
    return _evaluate(policy, cfg, episodes, seed, scenario, tactics=True)


def _evaluate(policy: Policy, cfg, episodes: int, seed: int, scenario: str | None,
              tactics: bool) -> tuple[float, dict[str, float | None] | None]:
    """``evaluate_policy``'s games, with their tactic metrics if ``tactics`` (else None)."""
    env = build_env(cfg if scenario is None else replace(cfg, scenario=scenario), min(episodes, 100), seed=seed,
                    stochastic_attack=False)
    meter = TacticsMeter.for_env(env) if tactics else None
    last = [env.observe(), env.alive]  # what the next action is chosen on

    def greedy_step():
        r = env.step(policy.act(*last))
        last[:] = r.obs, r.alive
        return r

    won, _ = play_episodes(env, episodes, greedy_step, meter)
    return float(won.mean()), None if meter is None else meter.result()


def actor_beside_average(actor: Policy, cfg, average_win: float, episodes: int,
                         best_win: float | None = None, restarts: bool = True) -> tuple[dict, dict]:
    """The actor plays the evaluation's games beside the average (the serial trainer's evaluations and the
    evaluator's alike), for three options: ``average_restart``, the average restarts from the actor where it
    wins by at least that margin (the average lags a take-off, or mixes weights from before and after one);
    ``actor_rollback``, the other way round: the actor restarts from the average where the average wins by
    that margin (the actor has wandered off what won), or with ``rollback_to`` "best" from the better of the
    average and the best policy kept so far (its evaluation won ``best_win``) where that one wins by the margin;
    ``policy_choice`` "better", the actor is delivered where it won more. Without ``restarts`` neither restart
    is made (the actor is still delivered where it won by the restart's margin). ``(average_win_rate,
    actor_win_rate, average_restarted, actor_rolled_back, delivered: "actor" or "average", and where the actor
    is rolled back rolled_back_to: "average" or "best"; the actor's tactic metrics)``."""
    actor_win, tactics = evaluate_with_tactics(actor, cfg, episodes)
    actor_by_margin = bool(cfg.average_restart) and actor_win - average_win >= cfg.average_restart
    restarted = restarts and actor_by_margin
    to_best = cfg.rollback_to == "best" and best_win is not None and best_win > average_win
    target_win = best_win if to_best else average_win
    rolled_back = restarts and bool(cfg.actor_rollback) and target_win - actor_win >= cfg.actor_rollback
    chosen = cfg.policy_choice == "better" and actor_win > average_win
    record = {"average_win_rate": average_win, "actor_win_rate": actor_win, "average_restarted": restarted,
              "actor_rolled_back": rolled_back, "delivered": "actor" if actor_by_margin or chosen else "average"}
    if rolled_back:
        record["rolled_back_to"] = "best" if to_best else "average"
    return record, tactics


def plays_the_actor_beside_the_average(cfg) -> bool:
    """Whether an evaluation of ``cfg``'s runs plays the actor too (``actor_beside_average``)."""
    return bool(cfg.policy_average) and (bool(cfg.average_restart) or bool(cfg.actor_rollback)
                                         or cfg.policy_choice == "better")


@functools.lru_cache(maxsize=16)
def _builtin_win_rate(scenario: str, frame_skip: int, max_steps: int, episodes: int, seed: int) -> float:
    return play(scenario, "builtin", episodes, seed=seed, frame_skip=frame_skip, max_steps=max_steps).win_rate


def builtin_win_rate(cfg, episodes: int, seed: int = EVAL_SEED) -> float:
    """The built-in AI's own win rate on exactly the games ``evaluate_policy`` plays with these
    arguments: the fair bar for a policy on them (100 games vary by +-0.08 around the combat's rate)."""
    return _builtin_win_rate(cfg.scenario, cfg.frame_skip, cfg.max_steps, episodes, seed)


class BestPolicy:
    """The delivered policy of a run's best evaluation so far (ties go to the later, longer-trained
    policy): in memory, in checkpoints, and as the file ``path``, which ``bicnet eval --checkpoint``
    plays but which cannot resume a run. The serial trainer and the distributed evaluator both keep
    theirs this way."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.record: dict | None = None  # env_steps, win_rate (and whatever else the keeper noted)
        self.weights: dict | None = None  # the policy's state_dict

    @property
    def win_rate(self) -> float | None:
        """The kept policy's evaluation win rate (None before one is kept)."""
        return None if self.record is None else self.record["win_rate"]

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


def held_out_test(cfg, final_policy: Policy, final: dict, best: BestPolicy, out_dir: Path,
                  episodes: int | None = None) -> dict:
    """The final policy (``final_policy``, evaluated as ``final``) and the kept ``best`` one on
    ``episodes`` (default ``test_episodes``) held-out test games: the result, also written to
    ``out_dir/test.json``."""
    episodes = episodes or cfg.test_episodes
    final_test = evaluate_policy(final_policy, cfg, episodes, seed=TEST_SEED)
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


def load_policy(checkpoint: str, scenario: str | None = None) -> tuple[Policy, object]:
    """``(policy, cfg)``: the greedy policy of a training checkpoint (or of a run's ``best_policy.pt``),
    on its own scenario or on ``scenario`` (parameter sharing lets a BiCNet trained on 5 Marines
    command 15); ValueError naming the checkpoint when it cannot."""
    payload = load_checkpoint(checkpoint)
    saved_config = dict(payload["config"])
    if "policy_average" in saved_config and not saved_config["policy_average"]:  # the service's evaluators before
        saved_config.update(average_restart=0.0, actor_rollback=0.0)  # session 25 wrote a plain actor's config
    cfg = cfgmod.apply_overrides(cfgmod.TrainConfig(), saved_config)
    if cfg.model != payload["model"]:
        raise ValueError(f"checkpoint {checkpoint}: its config says model {cfg.model!r} but it holds "
                         f"{payload['model']!r}")
    trained_on = cfg.scenario
    # the delivered policy (the weight average where the run kept one)
    saved = payload["state"]["learner"]
    delivered = saved["actor"] if saved.get("deliver_actor") else saved.get("actor_average", saved["actor"])
    cfg = replace(cfg, scenario=scenario or cfg.scenario, device="cpu")
    policy = build_policy(cfg, build_env(cfg, 1, seed=0, stochastic_attack=False))
    try:
        policy.network.load_state_dict(delivered)
    except RuntimeError as err:  # e.g. fc, whose size is tied to the team it was trained on
        raise ValueError(f"checkpoint {checkpoint} ({cfg.model}, trained on {trained_on}) cannot command "
                         f"{cfg.scenario}: {str(err).splitlines()[0]}") from None
    return policy, cfg
