"""A run's pictures: its win-rate curve, the curves of several runs side by side, and the mean and
range over seeds of several groups of runs (``bicnet reproduce --report``)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from bicnet import config as cfgmod
from bicnet.evaluation import builtin_win_rate
from bicnet.exploration import TRAIN_WINDOW


def plot_curve(run, path: Path) -> None:
    """The evaluation win rate (and the training episodes' running win rate) against env steps, of a
    ``run`` with ``cfg``, ``episodes`` and ``evaluations`` (the serial trainer, the learner service)."""
    fig, ax = _figure()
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
    _save(fig, ax, path, f"{run.cfg.model} on {run.cfg.scenario}", ylabel="win rate vs built-in AI",
          legend="lower right")


def plot_runs(run_dirs: list[str], path: str | Path, title: str, baseline: float | None = None,
              labels: list[str] | None = None) -> None:
    """The greedy win-rate curves (``evaluations.json``) of several runs in one PNG, labelled by model
    (or ``labels``), with an optional horizontal line (the built-in AI's own win rate on the combat)."""
    fig, ax = _figure()
    for k, run in enumerate(map(Path, run_dirs)):
        evals = json.loads((run / "evaluations.json").read_text())
        label = labels[k] if labels else cfgmod.load_toml(run / "config.toml").model
        ax.plot([e["env_steps"] for e in evals], [e["win_rate"] for e in evals], "o-", ms=3, label=label)
    if baseline is not None:
        ax.axhline(baseline, color="grey", ls="--", lw=1, label="built-in AI vs built-in AI")
    _save(fig, ax, path, title)


def plot_bands(curves: Mapping[str, tuple[Sequence[int], Sequence[Sequence[float]]]], path: str | Path, title: str,
               baseline: float | None = None, baseline_label: str = "built-in AI", ylabel: str | None = None) -> None:
    """Curves over seeds in one PNG: for each label, ``(env_steps, win_rates)`` with one row of
    win rates per seed (one per step); the mean as a line and the seeds' range (lowest to highest)
    as a band, with an optional horizontal line. With ``ylabel`` the values are another quantity
    than a win rate, on an axis of their own range."""
    fig, ax = _figure()
    for label, (steps, rates) in curves.items():
        rates = np.asarray(rates, float).reshape(-1, len(steps))
        seeds = f"{len(rates)} seed{'s' if len(rates) > 1 else ''}"
        (line,) = ax.plot(steps, rates.mean(axis=0), "o-", ms=3, label=f"{label} ({seeds})")
        ax.fill_between(steps, rates.min(axis=0), rates.max(axis=0), color=line.get_color(), alpha=0.2, lw=0)
    if baseline is not None:
        ax.axhline(baseline, color="grey", ls="--", lw=1, label=baseline_label)
    if ylabel is None:
        _save(fig, ax, path, title)
    else:
        _save(fig, ax, path, title, ylabel=ylabel, ylim=None)


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(6, 3.5))


def _save(fig, ax, path: str | Path, title: str, ylabel: str = "greedy win rate vs built-in AI",
          legend: str = "best", ylim: tuple[float, float] | None = (-0.02, 1.02)) -> None:
    """The axes of every win-rate figure (or with ``ylim`` None another quantity's), then the PNG."""
    import matplotlib.pyplot as plt

    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(loc=legend, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
