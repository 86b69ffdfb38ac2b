"""``bicnet record``: play one episode of a scenario, with a scripted policy or a trained checkpoint's
greedy policy (``--checkpoint``), and record it as a GIF (``bicnet.recording.play_and_record``)."""

from __future__ import annotations

import argparse

from bicnet.outputs import output_file
from bicnet.recording import play_and_record
from combat import policies


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=None,
                        help="scenario name or .toml path (default: 5m_vs_5m, or the checkpoint's own)")
    parser.add_argument("--policy", default="builtin",
                        help=f"our side's scripted policy: {', '.join(policies.POLICIES)} (default: %(default)s)")
    parser.add_argument("--checkpoint", help="play the greedy policy of this training checkpoint instead of a script")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default: %(default)s)")
    parser.add_argument("--out", default="replay.gif", help="GIF to write (default: %(default)s)")
    parser.add_argument("--png", action="store_true",
                        help="also write the last frame as a PNG beside the GIF")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="end the episode after this many steps (default: the scenario's limit)")


def run(args: argparse.Namespace) -> int:
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps must be at least 1, got {args.max_steps}")
    output_file(args.out, "--out", ".gif")  # before a checkpoint is loaded or an episode played
    if args.checkpoint:
        from bicnet.evaluation import load_policy

        policy, cfg = load_policy(args.checkpoint, args.scenario)
        result = play_and_record(cfg.scenario, f"{cfg.model} from {args.checkpoint}", args.seed, args.out,
                                 max_steps=args.max_steps or cfg.max_steps, frame_skip=cfg.frame_skip, png=args.png,
                                 act=policy.act)
    else:
        result = play_and_record(args.scenario or "5m_vs_5m", args.policy, args.seed, args.out,
                                 max_steps=args.max_steps, png=args.png)
    print(result.summary())
    if result.png is not None:
        print(f"last frame -> {result.png}")
    return 0

