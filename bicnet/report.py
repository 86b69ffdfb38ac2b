"""What a training run tells its user at the end (``bicnet up`` and ``bicnet train --serial`` alike).

In this order: how far it got and how long it took, the best policy's held-out win rate and where
that policy is, the final policy's and the built-in AI's on the same games, and how to look at the
run again. A run stopped early (Ctrl-C) says how far it got and that the same command resumes it.
"""

from __future__ import annotations

from pathlib import Path


def duration(seconds: float) -> str:
    """``1 h 02 min``, ``6 min 10 s``, ``42 s``."""
    seconds = max(0, round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours} h {minutes:02d} min"
    return f"{minutes} min {secs:02d} s" if minutes else f"{secs} s"


def summary_lines(*, model: str, scenario: str, env_steps: int, total_steps: int, updates: int, seconds: float,
                  test: dict | None, best_path: str | Path, again: str | None = None,
                  resume: str = "run the same command again") -> list[str]:
    """The end-of-run summary; ``test`` is a run's ``test.json`` (None: nothing was evaluated yet),
    ``again`` what shows the run again (its dashboard), ``resume`` how a stopped run goes on."""
    done = env_steps >= total_steps
    head = f"{model} on {scenario}: {env_steps:,} env steps"
    if not done:
        share = env_steps / max(total_steps, 1)
        head = f"{model} on {scenario}: stopped at {env_steps:,} of {total_steps:,} env steps ({share:.0%})"
    lines = [f"{head}, {updates:,} updates in {duration(seconds)}"]
    if test is None:
        lines.append("no policy evaluated yet: nothing to test")
    else:
        best, final, n = test["best"], test["final"], test["episodes"]
        lines += [
            f"best policy:  win rate {best['test_win_rate']:.2f} on {n} held-out games (it scored "
            f"{best['evaluation_win_rate']:.2f} in its evaluation at {best['env_steps']:,} env steps) -> {best_path}",
            f"final policy: win rate {final['test_win_rate']:.2f} on the same games ({final['env_steps']:,} env steps)",
            f"built-in AI:  win rate {test['builtin_win_rate']:.2f} on the same games",
        ]
    if not done:
        lines.append(f"{resume} to resume from the last checkpoint")
    if again:
        lines.append(f"look at the run again: {again}")
    return lines


_ROLLED_BACK_TO = {"average": "average", "best": "best policy kept"}  # what an actor_rollback restarted from


def evaluation_line(entry: dict) -> str:
    """One evaluation and its diagnostics (``bicnet.diagnostics``) in one line of a run's output."""
    d = entry.get("diagnostics") or {}

    def pct(key: str) -> str:
        value = d.get(key)
        return "-" if value is None else f"{100 * value:.0f}%"

    def num_plain(key: str) -> str:
        value = d.get(key)
        return "-" if value is None else f"{value:.2f}"

    def num(key: str) -> str:
        value = d.get(key)
        return "-" if value is None or value != value else f"{value:+.2f}"

    actor = ("" if "actor_win_rate" not in entry else f", actor {entry['actor_win_rate']:.2f}"
             + (": the average restarts from it" if entry.get("average_restarted") else "")
             + (f": it restarts from the {_ROLLED_BACK_TO[entry.get('rolled_back_to', 'average')]}"
                if entry.get("actor_rolled_back") else ""))
    return (f"evaluation at {entry['env_steps']:,} env steps: win rate {entry['win_rate']:.2f} (exploring "
            f"{num_plain('train_win_rate')}{actor}) | Q {num('mean_q')} "
            f"vs return {num('mean_return')} (bias {num('q_bias')}) | attack {pct('attack_share')}, near 0.5 "
            f"{pct('near_threshold')}, flipped since last {pct('flip_share')}, aim moved {num_plain('aim_shift')}, "
            f"saturated {pct('saturated')} | "
            f"replay from won games {pct('replay_won_share')} | noise flips {pct('noise_flip_share')} of "
            f"decisions (std {pct('noise_std')} of the range)"
            + (f" | weight noise {pct('param_noise_distance')} of the range, changes {pct('param_noise_changed')} "
               f"of the attack decisions" if "param_noise_distance" in d else "")
            + (f" | decision noise changes {pct('decision_noise_changed')}" if "decision_noise_changed" in d else ""))
