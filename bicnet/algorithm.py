"""The multiagent deterministic actor-critic of the paper (Eq. 7, Eq. 8, Algorithm 1), in one place.

For a minibatch of transitions ``(s, a, r, s', done)`` with per-agent rewards ``r_i`` and alive masks:

- critic (Eq. 8): regress every ``Q_i(s, a)`` on ``y_i = r_i + λ (1 - done) alive'_i Q'_i(s', a'(s'))``,
  where ``Q'`` and ``a'`` are the target networks; agents dead in ``s`` are left out of the loss,
  and an agent dead in ``s'`` has no future (its bootstrap term is zero);
- actor (Eq. 7): ascend ``Σ_i Q_i(s, a_θ(s))`` over the living agents. The gradient of every ``Q_i``
  reaches every agent's action ``a_j`` through the critic's communication layer, and from there
  every agent's parameters through the actor's;
- targets: soft updates ``θ' ← τ θ + (1 - τ) θ'``; Adam for both networks.

Three stabilisers of TD3 (Fujimoto et al. 2018, "Addressing Function Approximation Error in
Actor-Critic Methods"), each off by default (the paper's algorithm): a twin critic whose minimum
forms the target (``critic2``), clipped Gaussian noise on the target policy's actions
(``target_noise``), and actor and target updates only every ``policy_delay`` critic updates.
And one for the policy a run delivers (``policy_average``): a slow exponential moving average of
the actor's weights (Polyak averaging; Nikishin et al. 2018, "Improving Stability in Deep
Reinforcement Learning with Weight Averaging"). Exploration still uses the actor itself.

``Learner`` is what the serial trainer and the distributed learner both run; it knows nothing of
environments, replay or processes. With ``compile`` its update calls the networks through
``torch.compile`` (``compiled``): the same parameters and the same arithmetic in fewer, fused kernels.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import shutil
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from bicnet.policy import Policy


@dataclass
class UpdateMetrics:
    critic_loss: float
    actor_loss: float
    mean_q: float
    critic_grad_norm: float = 0.0  # before clipping
    actor_grad_norm: float = 0.0  # before clipping
    skipped: bool = False  # a loss or a gradient was not finite: this update left the networks as they were


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``target ← tau · source + (1 - tau) · target``, parameter by parameter (buffers copied)."""
    targets, sources = list(target.parameters()), list(source.parameters())
    if len(targets) != len(sources):
        raise ValueError(f"soft_update: target has {len(targets)} parameters, source {len(sources)}")
    with torch.no_grad():  # one fused call over all parameters: a small net's update is mostly per-op overhead
        torch._foreach_mul_(targets, 1.0 - tau)
        torch._foreach_add_(targets, sources, alpha=tau)
        for t, s in zip(target.buffers(), source.buffers(), strict=True):
            t.copy_(s)


# torch.compile's backend: "inductor" generates and builds C++ kernels (the speed); "aot_eager" traces the
# same graphs, forward and backward, and runs them with torch's own kernels (fast to build: tests, debugging)
COMPILE_BACKEND = os.environ.get("BICNET_COMPILE_BACKEND", "inductor")


def compiled(module: nn.Module) -> nn.Module:
    """``module`` under ``torch.compile``, sharing its parameters and buffers (its state dict is
    untouched). Shapes are static: an update's minibatch always has the same size. torch caches the
    kernels it builds on disk (TORCHINDUCTOR_CACHE_DIR, by default /tmp/torchinductor_USER), so a run
    of an architecture compiled before starts in seconds rather than minutes."""
    import torch._dynamo

    if COMPILE_BACKEND == "inductor" and shutil.which("g++") is None and shutil.which("c++") is None:
        raise RuntimeError("compile needs a C++ compiler (g++ or c++ on PATH) to build its kernels; install one "
                           "or train without --compile")
    torch._dynamo.config.allow_rnn = True  # nn.GRU / nn.LSTM traced into the graph, not run eagerly between pieces
    return torch.compile(module, backend=COMPILE_BACKEND, dynamic=False)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def _step(opt: torch.optim.Optimizer, loss: torch.Tensor, params, clip: float | None) -> float | None:
    """Backward, clip the gradient norm (if ``clip``), step; returns the norm before clipping.

    A loss or a gradient that is not finite takes no step and returns None: one NaN would make the
    network's weights and the optimiser's moments NaN for good, so they stay as they were."""
    opt.zero_grad(set_to_none=True)
    if not torch.isfinite(loss):
        return None
    loss.backward()
    params = list(params)
    norm = torch.nn.utils.clip_grad_norm_(params, clip if clip else float("inf"))
    if not torch.isfinite(norm):
        opt.zero_grad(set_to_none=True)
        return None
    opt.step()
    return float(norm)


def saturation_penalty(actor: nn.Module, actions: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Mean square of the living agents' pre-squash values, recovered from actions in [low, high].

    The actor's sigmoid flattens out far from 0, where its gradient vanishes and an action pinned
    at a bound can no longer move; a small penalty on these logits keeps the policy where the
    critic's gradient still reaches it (docs/training.md: what was tried instead). Entries pinned at ``low`` on purpose
    (dead agents, entries beyond a type's action size) sit at the clamp and get no gradient.
    Circular entries (``actor.periodic``) wrap around and have no saturated end: they are left out.
    """
    unit = (actions - actor.low) / (actor.high - actor.low)
    if actor.periodic is not None:
        unit = unit[..., ~actor.periodic_mask]
    return _masked_mean(torch.logit(unit, eps=1e-6).pow(2).mean(-1), alive)


def anchor_distance(actor: nn.Module, actions: torch.Tensor, anchor: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Mean square of ``actions - anchor`` over the living agents, each entry in units of its range.

    A circular entry (``actor.periodic``) spans two turns, so its difference is taken the short way
    round one turn (half its range): at most a quarter of the range, half a turn."""
    unit = (actions - anchor) / (actor.high - actor.low)
    if actor.periodic is not None:
        short = (torch.remainder(2.0 * unit + 0.5, 1.0) - 0.5) / 2.0  # in turns, wrapped; then back in ranges
        unit = torch.where(actor.periodic_mask, short, unit)
    return _masked_mean(unit.pow(2).mean(-1), alive)


class Learner:
    """Actor, critic, their targets and optimisers, and the update of Algorithm 1."""

    def __init__(self, actor: nn.Module, critic: nn.Module, *, actor_lr: float = 0.002, critic_lr: float = 0.002,
                 gamma: float = 0.99, tau: float = 0.01, device: str | torch.device = "cpu",
                 reward_scale: float = 1.0, grad_clip: float | None = None, action_reg: float = 0.0,
                 critic2: nn.Module | None = None, target_noise: float = 0.0, target_noise_clip: float = 0.25,
                 policy_delay: int = 1, policy_average: float = 0.0, average_anchor: float = 0.0, decisions=None,
                 compile: bool = False):
        """``reward_scale`` multiplies every reward before the critic sees it (Eq. 1 rewards are
        hundredths per step); ``grad_clip`` caps each network's gradient norm; ``action_reg``
        weighs ``saturation_penalty`` in the actor's loss. TD3's stabilisers: ``critic2``, a second
        critic of the same kind (initialised apart), makes the target ``min(Q'_1, Q'_2)`` and is
        regressed alongside (the actor climbs the first); ``target_noise`` is the std of the noise
        on ``a'(s')`` as a fraction of each entry's range, clipped at ``± target_noise_clip`` of it;
        ``policy_delay``: critic updates per actor update (and per soft update of the targets).
        ``policy_average``: the rate of the weight average that ``policy`` returns (0: the actor).
        ``average_anchor``: weight of ``anchor_distance`` from the actor's actions to its average's in
        the actor's loss, in units of the batch's mean |Σ_i Q_i| (TD3+BC's scaling, Fujimoto & Gu 2021,
        with the average in place of the data's actions), so that it means the same on every combat.
        ``decisions`` (A bools, or None): entries that the replay holds as the executed 0 or 1 (the
        attack decision); the target action's are snapped the same way, so that Q' values the
        choice the target policy would execute. ``compile``: the update runs the networks compiled
        (``compiled``); acting, evaluations and checkpoints use the modules themselves.
        The defaults change nothing."""
        if not 0.0 <= policy_average < 1.0:
            raise ValueError(f"policy_average must be in [0, 1), got {policy_average}")
        if not (average_anchor >= 0 and math.isfinite(average_anchor)) or (average_anchor and not policy_average):
            raise ValueError(f"average_anchor must be a number >= 0, and needs a policy average; got {average_anchor}"
                             f" with policy_average {policy_average}")
        if policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {policy_delay}")
        if not (target_noise >= 0 and target_noise_clip >= 0):
            raise ValueError(f"target_noise and target_noise_clip must be >= 0, got {target_noise}, "
                             f"{target_noise_clip}")
        self.device = torch.device(device)
        self.actor = actor.to(self.device)
        self.critic = critic.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.compile = bool(compile)
        self.actor_opt = self._adam(self.actor, actor_lr)
        self.critic_opt = self._adam(self.critic, critic_lr)
        self.critic2 = self.critic2_target = self.critic2_opt = None
        if critic2 is not None:
            self.critic2 = critic2.to(self.device)
            self.critic2_target = copy.deepcopy(self.critic2).requires_grad_(False)
            self.critic2_opt = self._adam(self.critic2, critic_lr)
        self.target_noise, self.target_noise_clip = float(target_noise), float(target_noise_clip)
        self.policy_delay = int(policy_delay)
        self.policy_average = float(policy_average)
        self.actor_average = copy.deepcopy(self.actor).requires_grad_(False) if policy_average else None
        self.average_anchor = float(average_anchor)
        self.averaged = 0  # actor steps in the average
        self.deliver_actor = False  # the actor rather than its average (policy_choice "better", at an evaluation)
        self.gamma, self.tau = gamma, tau
        self.reward_scale, self.grad_clip, self.action_reg = float(reward_scale), grad_clip, float(action_reg)
        self.base_lr = {self.actor_opt: float(actor_lr), self.critic_opt: float(critic_lr)}
        if self.critic2_opt is not None:
            self.base_lr[self.critic2_opt] = float(critic_lr)
        self.decision_mask = (None if decisions is None or not np.any(decisions) else
                              torch.as_tensor(np.asarray(decisions, bool), device=self.device))
        # what the update calls each network through: the module itself, or its compiled twin
        self._forward = {id(net): compiled(net) if compile else net for net in
                         (self.actor, self.critic, self.actor_target, self.critic_target, self.critic2,
                          self.critic2_target) if net is not None}
        self.updates = 0
        self.skipped = 0  # updates that took no step: a loss or a gradient was not finite
        self._last_actor = (0.0, 0.0)  # (loss, grad norm) of the latest actor step, reported between them

    def _adam(self, net: nn.Module, lr: float) -> torch.optim.Adam:
        """Adam for ``net``: the multi-tensor one (PyTorch's default on CUDA only), 2x cheaper for small
        nets on CPU too; with ``compile`` the fused one, another 1.08x (its sums round otherwise)."""
        return torch.optim.Adam(net.parameters(), lr=lr, **self._adam_kind())

    def _adam_kind(self) -> dict:
        return {"foreach": None, "fused": True} if self.compile else {"foreach": True, "fused": None}

    def scale_lr(self, fraction: float) -> None:
        """Both learning rates at ``fraction`` of their start (a decay schedule's current point)."""
        for opt, lr in self.base_lr.items():
            for group in opt.param_groups:
                group["lr"] = lr * fraction

    # ------------------------------------------------------------------ acting
    @property
    def policy(self) -> nn.Module:
        """The greedy policy the run delivers (evaluated, recorded): the actor's weight average when
        ``policy_average`` is on, else the actor; the actor too where ``deliver_actor`` says so (config
        ``policy_choice``: it won more of the last evaluation's games)."""
        return self.actor if self.actor_average is None or self.deliver_actor else self.actor_average

    def act(self, obs: np.ndarray, alive: np.ndarray, *, policy: bool = False) -> np.ndarray:
        """Greedy actions (B, N, A) for observations (B, N, D), as numpy: the actor's, which
        exploration adds noise to, or with ``policy`` those of the delivered ``policy``."""
        return (self.delivered if policy else self.exploring).act(obs, alive)

    @property
    def exploring(self) -> Policy:
        """The actor as a ``Policy``: what exploration acts with (and adds noise to)."""
        return Policy(self.actor, self.device)

    @property
    def delivered(self) -> Policy:
        """The delivered ``policy`` as a ``Policy``: what evaluations play."""
        return Policy(self.policy, self.device)

    # ------------------------------------------------------------------ learning
    def _tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        out = {}
        for key, value in batch.items():
            dtype = torch.bool if value.dtype == np.bool_ else torch.float32
            out[key] = torch.as_tensor(value, dtype=dtype, device=self.device)
        return out

    def _run(self, net: nn.Module) -> nn.Module:
        """What the update calls ``net`` through: ``net``, or with ``compile`` its compiled twin."""
        return self._forward[id(net)]

    def _critics(self):
        """``(critic, target, optimiser)`` for the critic and, with TD3's twin, the second one."""
        yield self.critic, self.critic_target, self.critic_opt
        if self.critic2 is not None:
            yield self.critic2, self.critic2_target, self.critic2_opt

    def _smoothed(self, action: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
        """TD3's target smoothing: clipped Gaussian noise on the living agents' target actions.
        Drawn from torch's CPU generator, which checkpoints hold, so a resumed run draws the same."""
        net = self.actor_target
        span = net.high - net.low
        noise = torch.randn(action.shape).to(action.device) * self.target_noise
        noisy = action + noise.clamp(-self.target_noise_clip, self.target_noise_clip) * span
        if net.periodic is not None:  # a circular entry wraps around instead of being clipped
            noisy = torch.where(net.periodic_mask, net.low + torch.remainder(noisy - net.low, span), noisy)
        return torch.where(alive[..., None], torch.clamp(noisy, net.low, net.high), action)

    def critic_targets(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        """``y_i = r_i + λ (1 - done) alive'_i Q'_i(s', a'(s'))`` (B, N); with a twin critic
        ``min(Q'_1, Q'_2)`` takes the place of ``Q'_i``."""
        run = self._run
        with torch.no_grad():
            next_action = run(self.actor_target)(b["next_obs"], b["next_alive"])
            if self.target_noise:
                next_action = self._smoothed(next_action, b["next_alive"])
            if self.decision_mask is not None:  # as exploration executed and stored them
                next_action = torch.where(self.decision_mask, (next_action > 0.5).float(), next_action)
            next_q = run(self.critic_target)(b["next_obs"], next_action, b["next_alive"])
            if self.critic2_target is not None:
                next_q = torch.minimum(next_q, run(self.critic2_target)(b["next_obs"], next_action, b["next_alive"]))
            keep = (~b["done"]).float()[:, None] * b["next_alive"].float()
            return self.reward_scale * b["reward"] + self.gamma * keep * next_q

    def update(self, batch: dict[str, np.ndarray], weights: np.ndarray | None = None) -> UpdateMetrics:
        """One step of each critic, and every ``policy_delay``-th update (each, by default) one actor
        step and the soft target updates, on a minibatch.

        ``weights`` (B,): importance-sampling weights of a prioritised replay (Schaul et al. 2016),
        which scale each transition's share of the critic's loss; None for uniform sampling."""
        b = self._tensors(batch)
        alive = b["alive"].float()

        y, skipped = self.critic_targets(b), False
        for index, (critic, _, opt) in enumerate(self._critics()):
            with self._critic_noise(False):  # GMEZO: the regression fits the clean Q
                q_i = self._run(critic)(b["obs"], b["action"], b["alive"])
            squared = (q_i - y) ** 2
            if weights is not None:
                squared = squared * torch.as_tensor(weights, dtype=torch.float32, device=self.device)[:, None]
            loss = _masked_mean(squared, alive)
            norm = _step(opt, loss, critic.parameters(), self.grad_clip)
            skipped = skipped or norm is None
            if index == 0:  # the first critic's figures are reported (PER's priorities use it too)
                q, critic_loss, critic_norm = q_i, loss, norm

        if self.updates % self.policy_delay == 0 and not skipped:
            actor = self._actor_step(b, alive)
            skipped = actor is None
            if not skipped:
                self._last_actor = actor
                self._average_policy()
                soft_update(self.actor_target, self.actor, self.tau)
                for critic, target, _ in self._critics():
                    soft_update(target, critic, self.tau)
        self.updates += 1
        if skipped:
            self.skipped += 1
        actor_loss, actor_norm = self._last_actor
        return UpdateMetrics(critic_loss.item(), actor_loss, _masked_mean(q.detach(), alive).item(),
                             critic_norm or 0.0, actor_norm, skipped)

    def _actor_step(self, b: dict[str, torch.Tensor], alive: torch.Tensor) -> tuple[float, float] | None:
        """Ascend Σ_i Q_i(s, a_θ(s)) (the first critic's) over living agents; ``(loss, grad norm)``, or
        None if the loss or the gradient was not finite (no step taken).

        Averaged over the batch, every Q_i reaches every a_j. The critic's weights are frozen for
        this pass: the gradient goes through it to the actions only, and the critic's own gradient
        (kept for inspection) is not overwritten or computed twice."""
        pi = self._run(self.actor)(b["obs"], b["alive"])
        self.critic.requires_grad_(False)
        try:
            with self._critic_noise(True):  # GMEZO: the actor climbs the episode's perturbed Q
                q_pi = self._run(self.critic)(b["obs"], pi, b["alive"])
            team_q = (q_pi * alive).sum(1)
            actor_loss = -team_q.mean()
            if self.action_reg:
                actor_loss = actor_loss + self.action_reg * saturation_penalty(self.actor, pi, alive)
            if self.average_anchor:  # a pull back toward the slow average: the actor cannot run far off it
                with torch.no_grad():
                    anchor = self.actor_average(b["obs"], b["alive"])
                    scale = team_q.abs().mean()
                actor_loss = actor_loss + self.average_anchor * scale * anchor_distance(self.actor, pi, anchor, alive)
            actor_norm = _step(self.actor_opt, actor_loss, self.actor.parameters(), self.grad_clip)
        finally:
            self.critic.requires_grad_(True)
        return None if actor_norm is None else (actor_loss.item(), actor_norm)

    def _average_policy(self) -> None:
        """Fold the new actor into the average at ``max(policy_average, 1 / k)`` for its k-th step:
        the plain mean of the steps so far until there are ``1 / policy_average`` of them (so the
        untrained start does not linger), an exponential moving average after."""
        if self.actor_average is None:
            return
        self.averaged += 1
        soft_update(self.actor_average, self.actor, max(self.policy_average, 1.0 / self.averaged))

    def restart_average(self) -> None:
        """The average becomes the actor as it is now, and goes on averaging from there."""
        self.actor_average.load_state_dict(self.actor.state_dict())

    def rollback_actor(self, weights: dict | None = None) -> None:
        """The actor becomes ``weights`` (an actor's state dict: a run's best kept policy) or else its average
        as it is now, and learns on from there (its optimiser's moments and its target network as they were:
        the target follows at ``tau``)."""
        self.actor.load_state_dict(self.actor_average.state_dict() if weights is None else weights)

    def _critic_noise(self, on: bool):
        """GMEZO's critic carries episodic noise (``networks.GMEZOCritic.perturbation``); others do not."""
        perturbation = getattr(self.critic, "perturbation", None)
        return perturbation(on) if perturbation is not None else contextlib.nullcontext()

    # ------------------------------------------------------------------ save / restore
    # optional parts: (the first of their state keys, what it is, the config field that turns it on)
    _OPTIONAL = ((("critic2", "critic2_target", "critic2_opt"), "a twin critic", "twin_critic"),
                 (("actor_average",), "a policy average", "policy_average"))

    def _parts(self) -> tuple[str, ...]:
        parts = ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt")
        for names, _, _ in self._OPTIONAL:
            if getattr(self, names[0]) is not None:
                parts += names
        return parts

    def state_dict(self) -> dict:
        state = {name: getattr(self, name).state_dict() for name in self._parts()}
        state["updates"], state["averaged"], state["skipped"] = self.updates, self.averaged, self.skipped
        state["last_actor"] = list(self._last_actor)
        state["deliver_actor"] = self.deliver_actor
        return state

    def load_state_dict(self, state: dict) -> None:
        for names, what, field in self._OPTIONAL:
            saved, built = names[0] in state, getattr(self, names[0]) is not None
            if saved != built:
                raise ValueError(f"this state was saved {'with' if saved else 'without'} {what} and this learner "
                                 f"is built {'without' if saved else 'with'} one (config {field})")
        for name in self._parts():
            getattr(self, name).load_state_dict(state[name])
        for opt in self.base_lr:  # a saved optimiser's groups carry its kind: this learner's own kind goes on
            for group in opt.param_groups:
                group.update(self._adam_kind())
        self.updates, self.averaged = int(state["updates"]), int(state.get("averaged", 0))
        self.skipped = int(state.get("skipped", 0))
        self.deliver_actor = bool(state.get("deliver_actor", False))
        self._last_actor = tuple(float(x) for x in state.get("last_actor", (0.0, 0.0)))


class ZeroOrderExploration:
    """GMEZO's episodic zero-order exploration (Usunier et al. 2016) over rounds of episodes.

    The critic's last layer carries a noise ``scale · u`` (u uniform on the unit sphere) for a whole
    round of ``episodes_per_round`` episodes; the actor climbs that perturbed Q (``Learner.update``
    applies it in the actor's objective only) and plays without action noise: the exploration is in
    parameter space. When the round is over its mean return R moves a running baseline
    ``b ← 0.9 b + 0.1 R`` (``b = R`` at first) and the last layer takes the zero-order step
    ``w ← w + lr · (R - b) · u``; a new u is drawn. The guessing game runs rounds of one episode,
    the serial combat trainer rounds of ``num_envs`` episodes (one per parallel combat, on average).
    """

    def __init__(self, critic, *, scale: float, lr: float, episodes_per_round: int = 1, seed: int = 0):
        if not hasattr(critic, "perturb"):
            raise ValueError(f"zero-order exploration needs GMEZO's critic, got {type(critic).__name__}")
        self.critic, self.scale, self.lr, self.episodes_per_round = critic, scale, lr, episodes_per_round
        self.generator = torch.Generator().manual_seed(seed)
        self.baseline: float | None = None
        self.returns: list[float] = []  # of the episodes of the current round
        self.directions = critic.perturb(scale, self.generator)

    def episode_finished(self, episode_return: float) -> None:
        self.returns.append(float(episode_return))
        if len(self.returns) >= self.episodes_per_round:
            self._step(float(np.mean(self.returns)))

    def _step(self, ret: float) -> None:
        self.baseline = ret if self.baseline is None else 0.9 * self.baseline + 0.1 * ret
        with torch.no_grad():
            for w, u in zip(self.critic.last_layer_weights(), self.directions, strict=True):
                w.add_(u, alpha=self.lr * (ret - self.baseline))
        self.returns = []
        self.directions = self.critic.perturb(self.scale, self.generator)

    def state_dict(self) -> dict:
        return {"directions": [u.clone() for u in self.directions], "returns": list(self.returns),
                "baseline": self.baseline, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        self.baseline, self.returns = state["baseline"], list(state["returns"])
        self.directions = [u.clone() for u in state["directions"]]
        with torch.no_grad():
            for layer, u in zip(self.critic.noisy_layers(), self.directions, strict=True):
                layer.noise.copy_(self.scale * u)
                layer.perturbed = True
