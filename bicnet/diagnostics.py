"""What a run measures of itself at every evaluation, to tell why a policy that won stops winning.

- ``q_bias``: the critic's Q_i(s, a(s)) against the discounted return that actually followed, over
  the states of a few greedy games of the actor (over-estimation shows as a positive bias);
- ``policy_stats``: of the delivered policy on a fixed set of states, the share of attack
  decisions near the greedy threshold (|p - 0.5| < 0.1: a small change of weights flips them), the
  share of saturated entries (|pre-sigmoid| > 4: no gradient reaches them), the attack share;
- ``flip_share``: the share of (state, agent) attack decisions that changed since the last
  evaluation, on the same states; ``aim_shift``: how far the agents' aimed points moved since then
  (for an attack the point picks the target, for a move it is where to), the mean in aim radii;
- ``best_q_gain``, ``best_preferred`` (serial trainer, once a best policy is kept): on the replay's states,
  what the critic says the best kept policy's actions are worth against the actor's, the mean
  Q_i(s, a_best(s)) - Q_i(s, a_actor(s)) over living agents and the share of states where the sum over
  agents is higher for the best: whether the critic the actor climbs ranks a policy that won above it;
- ``replay_won_share``: the share of the replay's transitions that come from won episodes;
- ``train_win_rate``: the share of the training (exploring) episodes won since the last evaluation:
  the behaviour policy's win rate, beside the greedy one's;
- the exploration noise against the action's scale: the OU noise's stationary std as a share of
  each entry's range (``OUNoise.stationary_std``), and the share of agent-steps whose attack decision the noise flipped
  (``Explorer.noise_flip_share``).

docs/training.md says what they showed.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

# what counts since the previous evaluation (an extra evaluation, as at a Ctrl-C, changes the next one's)
SINCE_LAST_EVALUATION = ("flip_share", "aim_shift", "noise_flip_share", "train_win_rate")
# of the best policy kept so far, which an extra evaluation may have become (it changes every later one's)
OF_THE_BEST_KEPT = ("best_q_gain", "best_preferred")
SATURATED = 4.0  # |pre-sigmoid| beyond which the sigmoid's slope is under 2 % of its peak
NEAR = 0.1  # |p - 0.5| under which an attack decision is "near the threshold"


def logits(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The pre-sigmoid values behind actions in [low, high] (the inverse of the actor's squash)."""
    unit = np.clip((actions - low) / (high - low), 1e-6, 1 - 1e-6)
    return np.log(unit) - np.log1p(-unit)


def policy_stats(policy, obs: np.ndarray, alive: np.ndarray, low, high, periodic=None) -> dict:
    """Attack share, share near the threshold, share of saturated entries, of ``policy`` on the states."""
    actions = policy.act(obs, alive)
    p = actions[..., 0][alive]
    z = logits(actions, low, high)[alive]
    if periodic is not None and np.any(periodic):
        z = z[:, ~np.asarray(periodic)]  # a circular entry wraps around: it has no saturated end
    return {"attack_share": float((p > 0.5).mean()), "near_threshold": float((np.abs(p - 0.5) < NEAR).mean()),
            "saturated": float((np.abs(z) > SATURATED).mean()), "mean_abs_logit": float(np.abs(z).mean())}


def aimed_points(actions: np.ndarray) -> np.ndarray:
    """(..., 2): the point each combat action aims at, in aim radii from the agent (combat.actions:
    ``angle`` times pi radians, ``distance`` times the aim radius)."""
    angle, distance = np.pi * actions[..., 1], actions[..., 2]
    return np.stack([distance * np.cos(angle), distance * np.sin(angle)], axis=-1)


class DecisionProbe:
    """A fixed set of states on which the actions of successive policies are compared."""

    def __init__(self, obs: np.ndarray, alive: np.ndarray):
        self.obs, self.alive = obs, alive
        self.last: np.ndarray | None = None  # the previous call's attack decisions
        self.last_points: np.ndarray | None = None  # and aimed points

    def changes(self, policy) -> dict[str, float | None]:
        """Since the previous call (None at the first): ``flip_share``, the share of living agents'
        attack decisions that differ; ``aim_shift``, the mean distance between their aimed points."""
        actions = policy.act(self.obs, self.alive)
        attack, points = actions[..., 0] > 0.5, aimed_points(actions)
        flips = None if self.last is None else float((attack != self.last)[self.alive].mean())
        shift = (None if self.last_points is None
                 else float(np.linalg.norm(points - self.last_points, axis=-1)[self.alive].mean()))
        self.last, self.last_points = attack, points
        return {"flip_share": flips, "aim_shift": shift}

    @classmethod
    def of_scripted_games(cls, env, policy: str = "builtin", every: int = 4) -> DecisionProbe:
        """The states of ``env``'s combats (one game each, no auto-reset) played by a scripted
        ``policy``, every ``every`` steps: states a combat passes through, whatever is being trained."""
        obs, alive, done, t = [], [], np.zeros(env.batch_size, bool), 0
        while not done.all():
            if t % every == 0:
                obs.append(env.observe()[~done])
                alive.append(env.alive[~done])
            done |= env.step_policy(policy).done
            t += 1
        return cls(np.concatenate(obs), np.concatenate(alive))


def q_bias(learner, env, gamma: float, episodes: int) -> dict:
    """Mean Q_i(s, a(s)) of the learner's critic and mean discounted return (rewards times the
    learner's ``reward_scale``) from the same (state, agent), over ``episodes`` greedy games of the
    actor on ``env`` (a fresh env of ``episodes`` combats, not auto-resetting). Returns that a step
    limit cut short lack their tail: the bias is measured on finished episodes only."""
    obs, alive = env.observe(), env.alive
    qs, rewards, masks = [], [], []
    done = np.zeros(env.batch_size, bool)
    finished = np.zeros(env.batch_size, bool)
    while not done.all():
        action = learner.act(obs, alive)
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32, device=learner.device)
            m = torch.as_tensor(alive, dtype=torch.bool, device=learner.device)
            a = torch.as_tensor(action, dtype=torch.float32, device=learner.device)
            qs.append(learner.critic(o, a, m).cpu().numpy())
        step = env.step(action)
        masks.append(alive & ~done[:, None])
        rewards.append(learner.reward_scale * step.reward * ~done[:, None])
        finished |= step.done & ~step.truncated & ~done
        done |= step.done
        obs, alive = step.obs, step.alive
    q, r, m = np.stack(qs), np.stack(rewards), np.stack(masks)  # (T, B, N)
    returns = np.zeros_like(r)
    running = np.zeros(r.shape[1:], r.dtype)
    for t in range(len(r) - 1, -1, -1):
        running = r[t] + gamma * running
        returns[t] = running
    keep = m & finished[None, :, None]
    if not keep.any():
        return {"mean_q": None, "mean_return": None, "q_bias": None}  # JSON has no NaN
    return {"mean_q": float(q[keep].mean()), "mean_return": float(returns[keep].mean()),
            "q_bias": float((q[keep] - returns[keep]).mean())}


def critic_preference(learner, best_weights: dict, batch: dict) -> dict:
    """``best_q_gain`` and ``best_preferred`` (the module docstring) of ``learner``'s first critic on the
    states of ``batch`` (obs, alive), the best kept policy given by its actor state dict."""
    best = copy.deepcopy(learner.actor)
    best.load_state_dict(best_weights)
    with torch.no_grad():
        obs = torch.as_tensor(batch["obs"], dtype=torch.float32, device=learner.device)
        alive = torch.as_tensor(batch["alive"], dtype=torch.bool, device=learner.device)
        gain = learner.critic(obs, best(obs, alive), alive) - learner.critic(obs, learner.actor(obs, alive), alive)
    living = alive.float()
    if not living.any():
        return {"best_q_gain": None, "best_preferred": None}
    return {"best_q_gain": float((gain * living).sum() / living.sum()),
            "best_preferred": float(((gain * living).sum(1) > 0).float().mean())}


def train_win_rate(episodes: list[dict], since: int) -> float | None:
    """The share of won episodes among the run's finished ones (``won``, ``env_steps`` at their end)
    that ended after ``since`` env steps; None if none did."""
    recent = [e["won"] for e in episodes if e["env_steps"] > since]
    return sum(recent) / len(recent) if recent else None


def won_share(episodes: list[dict], capacity: int) -> float | None:
    """The share of the newest ``capacity`` transitions that come from won episodes, from the run's
    finished episodes (``won``, ``length``), newest last: a FIFO replay holds about those."""
    total, won = 0, 0
    for e in reversed(episodes):
        take = min(e["length"], capacity - total)
        total += take
        won += take if e["won"] else 0
        if total >= capacity:
            break
    return won / total if total else None
