"""``bicnet eval``: win rates against the built-in AI (``bicnet.evaluation``), the paper's
rule-based Table 1, and the tactic metrics of the games (``--tactics``, ``--table tactics``:
``combat.tactics``, docs/tactics.md)."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from bicnet import evaluation as ev
from bicnet.evaluation import RULES, WinRate, builtin_win_rate, evaluate_policy, load_policy, play, wilson_interval
from bicnet.outputs import output_file
from combat.policies import POLICIES
from combat.tactics import METRICS

# Table 1 of the paper: win rates of the rule-based scripts against the built-in AI.
PAPER_RULES = {
    "20m_vs_30z": {"builtin": 1.00, "weakest": 0.000, "closest": 0.870},
    "5m_vs_5m": {"builtin": 0.720, "weakest": 0.900, "closest": 0.700},
    "15m_vs_16m": {"builtin": 0.610, "weakest": 0.000, "closest": 0.670},
    "10m_vs_13z": {"builtin": 0.550, "weakest": 0.230, "closest": 0.410},
    "15w_vs_17w": {"builtin": 0.440, "weakest": 0.000, "closest": 0.300},
}
EASY = ("2m_vs_1sz", "3m_vs_1sz", "3m_vs_1zl", "4d_vs_1u")
EASY_POLICIES = ("builtin", "weakest", "closest", "hit_and_run")
# The combats of the paper's tactics figures (6 to 10), which ``--table tactics`` plays.
TACTICS_COMBATS = {"3m_vs_1sz": "Fig. 6", "3m_vs_1zl": "Fig. 7", "4d_vs_1u": "Fig. 8", "15m_vs_16m": "Fig. 9",
                   "2ds_2t_vs_1u": "Fig. 10"}








def rule_table(episodes: int = 100, seed: int = 0, scenarios=tuple(PAPER_RULES), policies=RULES,
               progress: bool = True) -> list[WinRate]:
    results = []
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task("playing", total=len(scenarios) * len(policies) * episodes)
        for name in scenarios:
            for policy in policies:
                bar.update(task, description=f"{name} {policy}")
                results.append(play(name, policy, episodes, seed=seed, on_episode=lambda: bar.advance(task)))
    return results


def mean_abs_difference(results: list[WinRate]) -> float:
    diffs = [abs(r.win_rate - PAPER_RULES[r.scenario][r.policy]) for r in results if r.scenario in PAPER_RULES]
    return float(np.mean(diffs))


def add_arguments(p) -> None:
    p.add_argument("--scenario", help="scenario name or path of a .toml scenario file (default: 5m_vs_5m, or the "
                   "checkpoint's own)")
    p.add_argument("--policy", default="builtin", help=f"scripted policy: {', '.join(POLICIES)}")
    p.add_argument("--checkpoint", help="evaluate the greedy policy of a training checkpoint instead of a script")
    p.add_argument("--episodes", type=int, default=100, help="games to play (default 100, as the paper)")
    p.add_argument("--seed", type=int, default=0, help="episode e plays the combat keyed seed + e")
    p.add_argument("--batch", type=int, default=100, help="combats simulated at once (does not change results)")
    p.add_argument("--table", choices=("rule", "easy", "tactics"),
                   help="rule: the paper's Table 1 rule grid beside its numbers; easy: plain scripts vs hit-and-run; "
                   "tactics: the tactic metrics of the scripts on the combats of the paper's Figures 6-10")
    p.add_argument("--tactics", action="store_true", help="also measure the tactic metrics of the games "
                   "(combat.tactics, docs/tactics.md)")
    p.add_argument("--png", help="with --table: also draw the grid as a bar chart into this PNG file")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def run(args) -> int:
    if args.table == "tactics":
        return _run_tactics_table(args)
    if args.table:
        return _run_table(args)
    if args.checkpoint:
        return _run_checkpoint(args)
    scenario = args.scenario or "5m_vs_5m"
    if args.tactics:
        result, tactics = ev.play_with_tactics(scenario, args.policy, args.episodes, seed=args.seed, batch=args.batch)
        print(json.dumps(asdict(result) | {"tactics": tactics}) if args.json else
              "\n".join([result.line(), *tactics_lines(tactics)]))
        return 0
    result = play(scenario, args.policy, args.episodes, seed=args.seed, batch=args.batch)
    print(json.dumps(asdict(result)) if args.json else result.line())
    return 0


def tactics_lines(tactics: dict[str, float | None]) -> list[str]:
    """One line per tactic metric: its value ("-" where it does not apply) and what it counts."""
    return [f"  {name:<17} {'-' if value is None else f'{value:.3f}':>8}  {METRICS[name]}"
            for name, value in tactics.items()]




def _run_checkpoint(args) -> int:
    """A trained policy's greedy win rate, on its own scenario or another, beside the built-in AI's
    own on the same games (a set of games is a sample: compare on the same one)."""
    policy, cfg = load_policy(args.checkpoint, args.scenario)
    tactics = None
    if args.tactics:
        win, tactics = ev.evaluate_with_tactics(policy, cfg, args.episodes, seed=args.seed)
    else:
        win = evaluate_policy(policy, cfg, args.episodes, seed=args.seed)
    wins = round(win * args.episodes)
    low, high = wilson_interval(wins, args.episodes)
    builtin = builtin_win_rate(cfg, args.episodes, args.seed)
    result = {"scenario": cfg.scenario, "checkpoint": args.checkpoint, "model": cfg.model, "episodes": args.episodes,
              "wins": wins, "win_rate": win, "ci_low": low, "ci_high": high, "builtin_win_rate": builtin}
    if tactics is not None:
        result["tactics"] = tactics
    print(json.dumps(result) if args.json else
          f"{cfg.scenario}, {cfg.model} from {args.checkpoint}: win rate {win:.3f} (95% CI {low:.3f}-{high:.3f}) "
          f"over {args.episodes} episodes; the built-in AI wins {builtin:.3f} of the same games"
          + "".join(f"\n{line}" for line in tactics_lines(tactics or {})))
    return 0


def _run_tactics_table(args) -> int:
    """The tactic metrics of every script on each combat of the paper's tactics figures."""
    rows = []
    with Progress(disable=args.json, transient=True) as bar:
        task = bar.add_task("playing", total=len(TACTICS_COMBATS) * len(EASY_POLICIES))
        for name in TACTICS_COMBATS:
            for policy in EASY_POLICIES:
                bar.update(task, description=f"{name} {policy}")
                result, tactics = ev.play_with_tactics(name, policy, args.episodes, seed=args.seed, batch=args.batch)
                rows.append(asdict(result) | {"tactics": tactics})
                bar.advance(task)
    if args.json:
        print(json.dumps({"table": "tactics", "episodes": args.episodes, "seed": args.seed, "results": rows}, indent=1))
        return 0
    table = Table(title=f"Tactic metrics of the scripts, {args.episodes} games each (docs/tactics.md)")
    for column in ("combat", "policy", "win", *METRICS):
        table.add_column(column.replace("_", " "), justify="left" if column in ("combat", "policy") else "right")
    for row in rows:
        cells = ["-" if v is None else f"{v:.2f}" for v in row["tactics"].values()]
        table.add_row(f"{row['scenario']} ({TACTICS_COMBATS[row['scenario']]})", row["policy"],
                      f"{row['win_rate']:.2f}", *cells)
    Console(width=max(Console().width, 200)).print(table)
    return 0


def _run_table(args) -> int:
    if args.png:
        output_file(args.png, "--png", ".png")  # before the games, not after them
    if args.table == "rule":
        results = rule_table(args.episodes, args.seed, progress=not args.json)
        mad = mean_abs_difference(results)
    else:
        results = rule_table(args.episodes, args.seed, EASY, EASY_POLICIES, progress=not args.json)
        mad = None
    if args.png:
        plot_table(results, args.png, f"{args.table} table, {args.episodes} games per cell")
    if args.json:
        rows = [asdict(r) | {"paper": PAPER_RULES.get(r.scenario, {}).get(r.policy)} for r in results]
        print(json.dumps({"table": args.table, "results": rows, "mean_abs_difference": mad}, indent=1))
        return 0
    policies = RULES if args.table == "rule" else EASY_POLICIES
    table = Table(title=f"Win rate against the built-in AI, {args.episodes} games each"
                  + (" (ours / paper)" if args.table == "rule" else ""))
    table.add_column("combat")
    for p in policies:
        table.add_column(p, justify="right")
    by_cell = {(r.scenario, r.policy): r for r in results}
    for name in dict.fromkeys(r.scenario for r in results):
        cells = []
        for p in policies:
            r = by_cell[(name, p)]
            paper = PAPER_RULES.get(name, {}).get(p)
            cells.append(f"{r.win_rate:.2f}" + (f" / {paper:.2f}" if paper is not None else ""))
        table.add_row(name, *cells)
    console = Console(width=max(Console().width, 120))  # wide enough for every column
    console.print(table)
    if mad is not None:
        console.print(f"mean absolute difference from the paper over {len(results)} cells: {mad:.3f}")
    return 0


def plot_table(results: list[WinRate], path: str, title: str) -> None:
    """Grouped bars of our win rates (95 % intervals as error bars), the paper's as black ticks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r.scenario for r in results))
    policies = list(dict.fromkeys(r.policy for r in results))
    width = 0.8 / len(policies)
    fig, ax = plt.subplots(figsize=(1.8 * len(names) + 2, 4))
    for k, policy in enumerate(policies):
        cells = [next(r for r in results if r.scenario == n and r.policy == policy) for n in names]
        x = np.arange(len(names)) + (k - (len(policies) - 1) / 2) * width
        err = [[c.win_rate - c.ci_low for c in cells], [c.ci_high - c.win_rate for c in cells]]
        ax.bar(x, [c.win_rate for c in cells], width, yerr=err, capsize=2, label=policy)
        paper = [PAPER_RULES.get(n, {}).get(policy) for n in names]
        for xi, p in zip(x, paper, strict=True):
            if p is not None:
                ax.hlines(p, xi - width / 2, xi + width / 2, colors="black", linewidth=2.5)
    ax.set_xticks(np.arange(len(names)), names)
    ax.set_ylim(-0.03, 1.05)
    ax.set_ylabel("win rate vs built-in AI")
    ax.set_title(title + (" (black: the paper's Table 1)" if any(n in PAPER_RULES for n in names) else ""))
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
