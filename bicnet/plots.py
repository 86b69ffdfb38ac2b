"""A run's pictures: its win-rate curve, and the curves of several runs side by side."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bicnet import config as cfgmod
from bicnet.evaluation import builtin_win_rate
from bicnet.exploration import TRAIN_WINDOW


def plot_curve(run, path: Path) -> None:
    """The evaluation win rate (and the training episodes' running win rate) against env steps, of a
    ``run`` with ``cfg``, ``episodes`` and ``evaluations`` (the serial trainer, the learner service)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    if run.episodes:
        won = np.array([e["won"] for e in run.episodes], float)
        at = np.array([e["env_steps"] for e in run.episodes])
        k = min(TRAIN_WINDOW, len(won))
        ax.plot(at[k - 1:], np.convolve(won, np.ones(k) / k, "valid"), alpha=0.5, label=f"training (last {k})")
    if run.evaluations:
        ax.plot([e["env_steps"] for e in run.evaluations], [e["win_rate"] for e in run.evaluations], "o-",
                label=f"greedy, {run.cfg.eval_episodes} games")
        ax.axhline(builtin_win_rate(run.cfg, run.cfg.eval_episodes), color="grey", ls="--", lw=1,
                   label="built-in AI on these games")
        if run.cfg.keep_best:  # the kept one: the best, the latest of ties
            best = max(reversed(run.evaluations), key=lambda e: e["win_rate"])
            ax.plot([best["env_steps"]], [best["win_rate"]], "*", ms=12, color="gold", mec="black", label="best kept")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("env steps")
    ax.set_ylabel("win rate vs built-in AI")
    ax.set_title(f"{run.cfg.model} on {run.cfg.scenario}")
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
