"""``bicnet up``: the main job. For now a scripted demo: one combat, its result and a GIF of it.

Three Marines kite a Zealot (``3m_vs_1zl`` with the ``hit_and_run`` script) against the built-in
AI: the combat the paper shows BiCNet learning, played here by the hand-written script. The
episode is played and recorded by ``bicnet.record.play_and_record``, as ``bicnet record`` does.
"""

from __future__ import annotations

import argparse

from bicnet import record


def add_arguments(parser: argparse.ArgumentParser) -> None:
    record.add_episode_arguments(parser, policy="hit_and_run", out="runs/demo/demo.gif")
    parser.set_defaults(scenario="3m_vs_1zl")


def run(args: argparse.Namespace) -> int:
    result = record.play_and_record(args.scenario, args.policy, args.seed, args.out)
    print(result.summary())
    print(f"GIF: {result.gif.resolve()}")
    return 0
