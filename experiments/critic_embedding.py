"""What the critic sees (the paper's Figure 4): its last hidden layer over greedy play, in 2-D.

    python -m experiments.critic_embedding CHECKPOINT [--steps 10000] [--out fig4.png] [--json F]

The delivered policy of a training checkpoint plays greedy games of its combat for ``steps`` env
steps. At every step of every combat the critic's last hidden layer (the input of its final linear
layer, the mean over the living agents) is kept with its Q (the mean of the living agents' Q_i of
the policy's own action). t-SNE (scikit-learn) embeds the hidden vectors in 2-D; the PNG shows each
state coloured by its Q, beside the frames of the highest- and the lowest-Q state.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch
from torch import nn

from bicnet.agent import build_env, load_learner
from bicnet.evaluation import EVAL_SEED
from bicnet.outputs import output_file
from combat.render import render_frame

COMBATS = 10  # played side by side
MIN_DISTINCT = 4  # the fewest distinct hidden vectors that embed() places


def final_layer(critic: nn.Module) -> nn.Linear:
    """The critic's one output layer (a linear layer to a single Q per agent); ValueError when there
    are several (a team of several unit types has one head per type)."""
    outputs = [m for m in critic.modules() if isinstance(m, nn.Linear) and m.out_features == 1]
    if len(outputs) != 1:
        raise ValueError(f"the critic has {len(outputs)} output layers (one per unit type): the embedding needs a "
                         "team of one unit type")
    return outputs[0]


def collect(learner, cfg, steps: int, seed: int = EVAL_SEED) -> dict:
    """Greedy play for ``steps`` env steps: per state (a combat at a step) the hidden vector, its Q,
    and the frames of the highest- and the lowest-Q state seen."""
    env = build_env(cfg, COMBATS, seed=seed, stochastic_attack=False)
    captured = {}
    hook = final_layer(learner.critic).register_forward_hook(lambda m, inputs, out: captured.update(h=inputs[0]))
    hidden, q, frames = [], [], {}
    obs, alive = env.reset(), env.alive
    try:
        for _ in range(steps // COMBATS):
            actions = learner.act(obs, alive, policy=True)
            with torch.no_grad():
                q_i = learner.critic(torch.as_tensor(obs), torch.as_tensor(actions), torch.as_tensor(alive)).numpy()
            mask = alive.astype(np.float32)
            living = np.maximum(mask.sum(1), 1.0)
            state_q = (q_i * mask).sum(1) / living
            state_h = (captured["h"].numpy() * mask[..., None]).sum(1) / living[:, None]
            some = alive.any(1)
            for kind, pick in (("high", np.argmax), ("low", np.argmin)):
                candidates = np.where(some, state_q, -np.inf if kind == "high" else np.inf)
                b = int(pick(candidates))
                best = frames.get(kind)
                if some[b] and (best is None or (state_q[b] > best[0] if kind == "high" else state_q[b] < best[0])):
                    frames[kind] = (float(state_q[b]), _close_up(env.combat, b, int(env.steps[b])))
            hidden.append(state_h[some])
            q.append(state_q[some])
            r = env.step(actions)
            obs, alive = r.obs, r.alive
    finally:
        hook.remove()
    return {"hidden": np.concatenate(hidden), "q": np.concatenate(q), "frames": frames}


def _close_up(combat, index: int, step: int, margin: float = 96.0):
    """The frame of combat ``index``, cut to a square around its units on the map."""
    image = render_frame(combat, index, step=step, legend=False)
    pos = combat.pos[index][combat.on_map[index]]
    (x0, y0), (x1, y1) = pos.min(0) - margin, pos.max(0) + margin
    side = max(x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    box = [max(0, int(cx - side / 2)), max(0, int(cy - side / 2)), min(image.width, int(cx + side / 2)),
           min(image.height, int(cy + side / 2))]
    return image.crop(box)


def embed(hidden: np.ndarray, seed: int = 0) -> np.ndarray:
    """t-SNE of the hidden vectors (perplexity 30, PCA start), (n, 2)."""
    from sklearn.manifold import TSNE

    distinct = len(np.unique(hidden, axis=0))
    if distinct < MIN_DISTINCT:  # sklearn's Barnes-Hut t-SNE crashes the process on identical points
        raise ValueError(f"the critic's last hidden layer takes {distinct} distinct value(s) over {len(hidden):,} "
                         f"states (at least {MIN_DISTINCT} needed to embed): its ReLUs are dead on them")

    return TSNE(n_components=2, perplexity=min(30.0, len(hidden) - 1.0), init="pca", random_state=seed).fit_transform(
        hidden.astype(np.float64))


def draw(points: np.ndarray, q: np.ndarray, frames: dict, out, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 4.2))
    grid = fig.add_gridspec(2, 3, width_ratios=[2.2, 1, 1], height_ratios=[1, 0.08])
    ax = fig.add_subplot(grid[0, 0])
    dots = ax.scatter(points[:, 0], points[:, 1], c=q, s=3, cmap="viridis")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    fig.colorbar(dots, ax=ax, label="Q (mean over living agents)")
    for column, kind in ((1, "high"), (2, "low")):
        value, image = frames[kind]
        frame = fig.add_subplot(grid[0, column])
        frame.imshow(np.asarray(image))
        frame.set_axis_off()
        frame.set_title(f"{kind}est Q: {value:+.2f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.critic_embedding", description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", help="a checkpoint.pt of bicnet train --serial")
    parser.add_argument("--steps", type=int, default=10_000, help="env steps of greedy play (default 10,000)")
    parser.add_argument("--out", default="critic-embedding.png", help="the PNG (default critic-embedding.png)")
    parser.add_argument("--json", help="also write the Q values' summary here")
    args = parser.parse_args(argv)
    try:
        if args.steps < COMBATS:
            raise ValueError(f"--steps must be at least {COMBATS} (a step of the {COMBATS} combats), got {args.steps}")
        out = output_file(args.out, "--out", ".png")
        summary_path = output_file(args.json, "--json", ".json") if args.json else None
        torch.set_num_threads(1)
        learner, cfg, state = load_learner(args.checkpoint)
        data = collect(learner, cfg, args.steps)
        points = embed(data["hidden"])
    except ValueError as err:
        print(f"python -m experiments.critic_embedding: error: {err}", file=sys.stderr)
        return 2
    title = (f"{cfg.model} on {cfg.scenario}, {int(state['env_steps']):,} env steps: the critic's last hidden "
             f"layer over {len(points):,} states (t-SNE)")
    draw(points, data["q"], data["frames"], out, title)
    summary = {"checkpoint": args.checkpoint, "states": len(points), "q_mean": float(data["q"].mean()),
               "q_high": data["frames"]["high"][0], "q_low": data["frames"]["low"][0]}
    if summary_path is not None:
        summary_path.write_text(json.dumps(summary, indent=1))
    print(f"{out}: {summary['states']:,} states, Q from {summary['q_low']:+.2f} to {summary['q_high']:+.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
