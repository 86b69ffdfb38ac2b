"""docs/paper.md: the paper's results beside ours, rendered from the committed results of its grids.

``bicnet reproduce --report`` (no grid named) renders each grid of ``PAPER_GRIDS`` into its own report,
then this page from the same result files: Table 1 with our simulator's rule-based columns
(docs/calibration-rule.json), train small / test large, Figure 3 (from Table 1's 10m_vs_13z runs),
Figure 2, Figure 4 (docs/fig4-*.json) and the tactics of Figures 6-10. Nothing here is typed in by
hand: a number on the page is a committed result, or the paper's, said so.
"""

from __future__ import annotations

import json
import os
import statistics
from pathlib import Path

from experiments import reproduce, runs_table

ROOT = Path(__file__).resolve().parents[1]
GRIDS = ROOT / "experiments" / "grids"
PAPER_GRIDS = {"table1": GRIDS / "table1.toml", "fig2": GRIDS / "fig2.toml", "tactics": GRIDS / "tactics.toml"}
REPORT = ROOT / "docs" / "paper.md"
RULES = ROOT / "docs" / "calibration-rule.json"  # `bicnet eval --table rule --json`: docs/calibration.md
FIG4 = ROOT / "docs" / "fig4-3m_vs_1sz.json"  # `python -m experiments.critic_embedding ... --json`
PAPER_ORDER = ("ind", "fc", "gmezo", "commnet", "bicnet")  # Table 1's columns
MODEL_NAMES = {"ind": "IND", "fc": "FC", "gmezo": "GMEZO", "commnet": "CommNet", "bicnet": "BiCNet"}
RULE_POLICIES = {"builtin": "Built-in", "weakest": "Weakest", "closest": "Closest"}
FIG3_COMBAT, FIG3_MODELS = "10m_vs_13z", ("bicnet", "commnet", "gmezo")
TACTIC_FIGURES = {  # combat -> the paper's figure and what its metrics show
    "3m_vs_1sz": ("Figure 6", "collisions between own units (should fall with training)"),
    "3m_vs_1zl": ("Figure 7", "hit and run: the share of steps a Marine whose weapon cools moves away"),
    "4d_vs_1u": ("Figure 8", "cover attack: the damage spread over the Dragoons, the enemy switching targets "
                 "(the Dragoons win this combat whatever they do: the metric, not the win rate, is the result)"),
    "15m_vs_16m": ("Figure 9", "focus fire: distinct targets per step, overkill"),
    "2ds_2t_vs_1u": ("Figure 10", "Dropships and Tanks: loads, unloads, the Tank under attack carried away"),
}


def render(runs_root: Path, out: Path = REPORT, grids: dict[str, Path] | None = None,
           rules: Path = RULES, fig4: Path = FIG4) -> list[Path]:
    """Every paper grid's report, then ``out``; the files written."""
    loaded = {key: reproduce.load_grid(path) for key, path in (grids or PAPER_GRIDS).items()}
    written: list[Path] = []
    found = {}
    for key, grid in loaded.items():
        grid.report.parent.mkdir(parents=True, exist_ok=True)
        runs, results = reproduce.grid_results(grid, runs_root)
        written += reproduce.report(grid, runs_root, (runs, results))
        found[key] = (grid, runs, results)
    lines = _head(found, out)
    if "table1" in found:
        lines += _table1(*found["table1"], out=out, rules=rules)
        lines += _fig3(*found["table1"], out=out)
        written.append(out.with_name(f"{out.stem}-fig3.png"))
    if "fig2" in found:
        lines += _grid_section("Figure 2: the batch size on 2m_vs_1sz", *found["fig2"], out=out)
    lines += _fig4(fig4, out)
    if "tactics" in found:
        lines += _tactics(*found["tactics"], out=out)
    out.write_text("\n".join(lines).rstrip() + "\n")
    return [*written, out]


def _head(found: dict, out: Path) -> list[str]:
    counts = ", ".join(f"[{grid.name}]({_rel(grid.report, out)}) {len(results)} of {len(runs) * len(grid.budgets)}"
                       for grid, runs, results in found.values())
    return ["# The paper's results, reproduced", "",
            "Peng et al. (2017), *Multiagent Bidirectionally-Coordinated Nets*, against this repository's simulator "
            "and learner. Rendered by `bicnet reproduce --report` from the committed result files of the grids "
            f"(runs finished: {counts}); each grid's own report has every run. Our win rates are greedy, on held-out "
            "games of our simulator against its built-in AI; the paper's are 100 games in StarCraft. Where ours fall "
            "short of the paper's, [training.md](training.md) has what was measured about why.", ""]


def _table1(grid, runs, results, *, out: Path, rules: Path) -> list[str]:
    budget = grid.budgets[-1]
    models = [m for m in PAPER_ORDER if m in grid.models]
    rule_rates = _rule_rates(rules)
    header = ["combat", *RULE_POLICIES.values(), *(MODEL_NAMES[m] for m in models)]
    lines = [f"## Table 1: win rates after {budget:,} env steps", "",
             f"Ours / the paper's. Rule-based columns: [{rules.name}]({_rel(rules, out)}) (100 games each, "
             f"docs/calibration.md). Learned columns: the final policy on {grid.config['test_episodes']} held-out "
             f"games, the mean over the finished seeds (how many, of {len(grid.seeds)}, in parentheses) with its "
             "95 % t-interval where there are two or more.",
             "", "| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    means: dict[tuple[str, str], float] = {}
    for combat in (reproduce.combat_name(c) for c in grid.combats):
        row = [combat]
        for policy in RULE_POLICIES:
            ours, paper = rule_rates.get((combat, policy), (None, None))
            paper_text = "-" if paper is None else reproduce.rate_text(paper)
            row.append("-" if ours is None else f"{ours:.2f} / {paper_text}")
        for model in models:
            finals = [reproduce.final_rate(r) for r in _finished(runs, results, budget, combat, model)]
            paper = grid.paper.get(combat, {}).get(model)
            paper_text = "-" if paper is None else reproduce.rate_text(paper)
            if not finals:
                row.append(f"- / {paper_text}")
                continue
            means[combat, model] = statistics.fmean(finals)
            ours = reproduce.with_interval(finals).replace(" (one seed)", "")
            row.append(f"{ours} ({len(finals)}) / {paper_text}")
        lines.append("| " + " | ".join(row) + " |")
    return (lines + [""] + _goals(grid, means, models) + _steadiness(grid, runs, results, models)
            + reproduce.transfer_lines(grid, runs, results))


def _steadiness(grid, runs, results, models: list[str]) -> list[str]:
    """How much a final figure is a draw: per combat and model, the lowest and highest greedy
    evaluation over the last half of training (each a mean over the seeds), and the best kept
    policy's held-out rate beside the final one's."""
    budget = grid.budgets[-1]
    lines = [f"How steady the learned policies are: the lowest - highest greedy evaluation over the last half of "
             f"training (from {budget // 2:,} env steps on), then the held-out rate of the final / the best kept "
             "policy; means over the finished seeds. Where the range is wide, the final figure above is a draw "
             "from an oscillation, and the best kept policy shows what the run reached.", "",
             "| combat | " + " | ".join(MODEL_NAMES[m] for m in models) + " |", "|---" * (len(models) + 1) + "|"]
    for combat in (reproduce.combat_name(c) for c in grid.combats):
        row = []
        for model in models:
            finished = _finished(runs, results, budget, combat, model)
            if not finished:
                row.append("-")
                continue
            late = [[e["win_rate"] for e in _evaluations(r) if e["env_steps"] > budget // 2] for r in finished]
            low, high = statistics.fmean(min(v) for v in late), statistics.fmean(max(v) for v in late)
            final = statistics.fmean(reproduce.final_rate(r) for r in finished)
            best = statistics.fmean(r["test"]["best"]["test_win_rate"] for r in finished)
            row.append(f"{low:.2f} - {high:.2f}; {final:.2f} / {best:.2f}")
        lines.append(f"| {combat} | " + " | ".join(row) + " |")
    return lines + [""]


def _goals(grid, means: dict, models: list[str]) -> list[str]:
    """Issue 19's goals, counted on what has finished: BiCNet at or above the paper's BiCNet, and
    best of the five models (where every model has a result)."""
    combats = [reproduce.combat_name(c) for c in grid.combats]
    measured = [c for c in combats if (c, "bicnet") in means and "bicnet" in grid.paper.get(c, {})]
    at_paper = [c for c in measured if means[c, "bicnet"] >= grid.paper[c]["bicnet"]]
    complete = [c for c in combats if all((c, m) in means for m in models)]
    best = [c for c in complete if means[c, "bicnet"] >= max(means[c, m] for m in models)]
    lines = [f"BiCNet at or above the paper's BiCNet: **{len(at_paper)} of {len(measured)}** combats measured "
             f"({', '.join(at_paper) or 'none'}). "]
    if complete:
        lines[0] += (f"BiCNet best of the {len(models)} models: **{len(best)} of {len(complete)}** combats with every "
                     f"model measured ({', '.join(best) or 'none'}); the paper: 4 of 5.")
    else:
        lines[0] += f"Best of the {len(models)} models: no combat has every model measured yet (the paper: 4 of 5)."
    return lines + [""]


def _fig3(grid, runs, results, *, out: Path) -> list[str]:
    """The paper's Figure 3 from the Table 1 grid's runs on its combat: the curves of three models and
    when each seed first reaches the built-in AI's held-out rate."""
    from bicnet.plots import plot_bands

    chosen = [r for r in runs if r.combat == FIG3_COMBAT and r.model in FIG3_MODELS]
    cells = reproduce.cell_results(grid, chosen, results)
    curves = reproduce.curves_of(cells)
    builtin = reproduce.builtin_rate(cells)
    png = out.with_name(f"{out.stem}-fig3.png")
    lines = [f"## Figure 3: learning curves on {FIG3_COMBAT}", "",
             f"The Table 1 grid's {FIG3_COMBAT} runs, greedy evaluations of {runs[0].cfg.eval_episodes} games every "
             f"{grid.config['eval_every']:,} env steps (the paper draws episodes). Its claim: BiCNet converges much "
             "sooner than CommNet and GMEZO.", ""]
    if not curves:
        return lines + ["No run has finished yet.", ""]
    plot_bands(curves, png, f"{FIG3_COMBAT}: mean and range over seeds", baseline=builtin,
               baseline_label="built-in AI (held-out games)")
    lines += [f"![Figure 3]({png.name})", "",
              f"| model | seeds | first evaluation at or above the built-in AI's {builtin:.2f}, each seed | final |",
              "|---|---|---|---|"]
    for (label, _, _), finished in cells.items():
        if not finished:
            continue
        firsts = [_first_at_or_above(r, builtin) for r in finished]
        text = ", ".join("never" if step is None else f"{step:,}" for step in firsts)
        lines.append(f"| {label} | {len(finished)} | {text} | "
                     f"{reproduce.with_interval([reproduce.final_rate(r) for r in finished])} |")
    return lines + [""]


def _first_at_or_above(result: dict, level: float) -> int | None:
    return next((e["env_steps"] for e in _evaluations(result) if e["win_rate"] >= level), None)


def _grid_section(title: str, grid, runs, results, *, out: Path) -> list[str]:
    """A one-combat grid: its summary rows and figures, from its report."""
    lines = [f"## {title}", "", grid.description, ""]
    total = len(runs) * len(grid.budgets)
    if not results:
        return lines + [f"Not run yet (0 of {total} runs): `bicnet reproduce {os.path.relpath(grid.path, ROOT)}`.", ""]
    lines += [f"{len(results)} of {total} runs finished; every run: [{grid.name}]({_rel(grid.report, out)}).", ""]
    for combat in dict.fromkeys(r.combat for r in runs):
        cells = reproduce.cell_results(grid, [r for r in runs if r.combat == combat], results)
        lines += reproduce.combat_table(grid, combat, cells)
        lines += [f"![{combat}: {name}]({_rel(png, out)})" for name, png in _figures(grid, combat) if png.exists()]
        lines.append("")
    return lines


def _figures(grid, combat: str) -> list[tuple[str, Path]]:
    """The PNGs ``reproduce.report`` draws for a combat: the win rate, then each of its curves."""
    return [("win rate", reproduce.figure_path(grid, combat)),
            *((q, reproduce.figure_path(grid, combat, q)) for q in grid.curves.get(combat, ()))]


def _fig4(path: Path, out: Path) -> list[str]:
    lines = ["## Figure 4: what the critic's last hidden layer sees (3m_vs_1sz)", ""]
    if not path.exists():
        return lines + ["Not measured: `python -m experiments.critic_embedding CHECKPOINT --json ...`.", ""]
    fig4 = json.loads(path.read_text())
    return lines + [f"{fig4['states']:,} states of a trained policy (`{fig4['checkpoint']}`), embedded in 2-D with "
                    f"t-SNE and coloured by the critic's Q (mean {fig4['q_mean']:.2f}, from {fig4['q_low']:.2f} to "
                    f"{fig4['q_high']:.2f}); docs/training.md says what the extreme frames show.", "",
                    f"![Figure 4]({_rel(path.with_suffix('.png'), out)})", ""]


def _tactics(grid, runs, results, *, out: Path) -> list[str]:
    """Figures 6-10: each tactic metric at the first and the last evaluation, mean over seeds, with
    the grid report's curve and the GIF of a trained policy where docs/ has one."""
    lines = ["## Figures 6-10: the tactics over training", "",
             f"Each metric over the {runs[0].cfg.eval_episodes} greedy games of an evaluation (combat/tactics.py), "
             "mean over the finished "
             f"seeds; every curve: [{grid.name}]({_rel(grid.report, out)}).", "",
             "| figure | combat | seeds | final win rate | metric | first evaluation | last evaluation |",
             "|---|---|---|---|---|---|---|"]
    pictures = []
    for combat in dict.fromkeys(r.combat for r in runs):
        figure, _ = TACTIC_FIGURES.get(combat, ("-", ""))
        budget = grid.budgets[-1]
        finished = _finished(runs, results, budget, combat)
        if not finished:
            lines.append(f"| {figure} | {combat} | 0 of {len(grid.seeds)} | - | - | - | - |")
            continue
        final = reproduce.with_interval([reproduce.final_rate(r) for r in finished])
        for name in grid.curves.get(combat, ()):
            values = [[reproduce.evaluation_value(e, name) for e in _evaluations(r)] for r in finished]
            first, last = (_mean_defined(v[i] for v in values) for i in (0, -1))
            lines.append(f"| {figure} | {combat} | {len(finished)} of {len(grid.seeds)} | {final} | {name} | "
                         f"{_number(first)} | {_number(last)} |")
        gif = out.with_name(f"bicnet-{combat}.gif")
        pictures += [f"**{figure}, {combat}**: {TACTIC_FIGURES.get(combat, ('', ''))[1]}", ""]
        pictures += [f"![{combat}: {name}]({_rel(png, out)})" for name, png in _figures(grid, combat)[1:]
                     if png.exists()]
        pictures += ["", *([f"![a trained policy on {combat}]({gif.name})", ""] if gif.exists() else [])]
    return lines + [""] + pictures


def _evaluations(result: dict) -> list[dict]:
    """A result's scheduled evaluations (not the extra one of a run stopped and resumed)."""
    return runs_table.scheduled(result["evaluations"], result["config"])


def _finished(runs, results, budget: int, combat: str, label: str | None = None) -> list[dict]:
    """The finished results at ``budget`` of a combat's runs (of one label: a model without variant)."""
    return [results[r, budget] for r in runs
            if r.combat == combat and label in (None, r.label) and (r, budget) in results]


def _rule_rates(path: Path) -> dict[tuple[str, str], tuple[float, float | None]]:
    if not path.exists():
        return {}
    return {(r["scenario"], r["policy"]): (r["win_rate"], r.get("paper"))
            for r in json.loads(path.read_text())["results"]}


def _mean_defined(values) -> float | None:
    defined = [v for v in values if v is not None]
    return statistics.fmean(defined) if defined else None


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _rel(path: Path, out: Path) -> str:
    return os.path.relpath(path, out.parent)
