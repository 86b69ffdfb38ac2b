"""What a run's config builds: its combats, its learner, a policy to act with, and the check that a
checkpoint belongs to the run. The serial trainer and every service build them here, one way.
"""

from __future__ import annotations

from bicnet import config as cfgmod
from bicnet import networks
from bicnet.algorithm import Learner, ZeroOrderExploration
from bicnet.policy import Policy
from combat.env import CombatEnv

# What a checkpoint's networks are tied to: another value of one of these cannot load into this run.
RUN_KEYS = ("scenario", "model", "hidden", "rnn", "circular_angle", "critic_norm")
# ... and, for the serial trainer's checkpoint, its buffers (the combats stepped, the replay, the n-step window)
SERIAL_KEYS = (*RUN_KEYS, "num_envs", "replay_size", "n_step")


def build_env(cfg, batch: int, *, seed: int, stochastic_attack: bool) -> CombatEnv:
    return CombatEnv(cfg.scenario, batch, seed=seed, frame_skip=cfg.frame_skip, max_steps=cfg.max_steps,
                     reward=cfg.reward, reward_k=cfg.reward_k, stochastic_attack=stochastic_attack)


def build_learner(cfg, env: CombatEnv) -> Learner:
    space, common = env.action_space, _layout(cfg, env)
    actor = networks.make_actor(cfg.model, env.obs_dim, space.low, space.high, **common)
    critic = networks.make_critic(cfg.model, env.obs_dim, space.low, space.high, layer_norm=cfg.critic_norm, **common)
    critic2 = (networks.make_critic(cfg.model, env.obs_dim, space.low, space.high, layer_norm=cfg.critic_norm, **common)
               if cfg.twin_critic else None)
    # n-step replay entries already hold n discounted rewards: bootstrap n steps ahead
    return Learner(actor, critic, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, gamma=cfg.gamma ** cfg.n_step,
                   tau=cfg.tau, device=cfgmod.resolve_device(cfg.device), reward_scale=cfg.reward_scale,
                   grad_clip=cfg.grad_clip or None, action_reg=cfg.action_reg, critic2=critic2,
                   target_noise=cfg.target_noise,
                   target_noise_clip=cfg.target_noise_clip, policy_delay=cfg.policy_delay,
                   policy_average=cfg.policy_average, average_anchor=cfg.average_anchor,
                   compile=cfg.compile,
                   decisions=space.decisions if cfg.executed_decisions and not cfg.stochastic_attack else None)


def load_learner(checkpoint: str) -> tuple[Learner, object, dict]:
    """``(learner, cfg, state)`` of a training checkpoint (``bicnet train --serial``'s checkpoint.pt):
    its actor, critic and their targets as trained, the run's config, and the rest of its state."""
    from bicnet.checkpoint import load_checkpoint

    payload = load_checkpoint(checkpoint)
    cfg = cfgmod.apply_overrides(cfgmod.TrainConfig(), payload["config"])
    learner = build_learner(cfg, build_env(cfg, 1, seed=0, stochastic_attack=False))
    learner.load_state_dict(payload["state"]["learner"])
    return learner, cfg, payload["state"]


def build_policy(cfg, env: CombatEnv) -> Policy:
    """The actor network of ``cfg`` for ``env``'s team, alone (no critic, no optimiser): what actors
    and evaluators load published weights into."""
    space = env.action_space
    network = networks.make_actor(cfg.model, env.obs_dim, space.low, space.high, **_layout(cfg, env))
    return Policy(network.to(cfgmod.resolve_device(cfg.device)), cfgmod.resolve_device(cfg.device))


def _layout(cfg, env: CombatEnv) -> dict:
    """The networks' team layout for ``env``: one type id per unit kind, action sizes, circular angle."""
    space = env.action_space
    kinds = env.scenario.ours.unit_names
    type_ids = [sorted(set(kinds)).index(k) for k in kinds] if len(set(kinds)) > 1 else None
    return dict(n_agents=env.n_agents, hidden=cfg.hidden, rnn=cfg.rnn, type_ids=type_ids,
                action_dims=space.dims, periodic=space.periodic if cfg.circular_angle else None)


def zero_order_exploration(cfg, learner: Learner) -> ZeroOrderExploration | None:
    """GMEZO explores in parameter space: episodic noise on its critic's last layer, in rounds of
    ``num_envs`` finished episodes (the serial trainer's and the distributed learner's alike)."""
    if cfg.model != "gmezo":
        return None
    return ZeroOrderExploration(learner.critic, scale=cfg.zo_scale, lr=cfg.zo_lr, episodes_per_round=cfg.num_envs,
                                seed=cfg.seed)


def check_same_run(payload: dict, cfg, path) -> None:
    """CheckpointError unless the checkpoint ``payload`` (at ``path``) holds networks of ``cfg``'s shape."""
    from bicnet.checkpoint import CheckpointError

    saved = payload.get("config") or {}
    differ = [f"{k} {saved[k]!r} (this run: {getattr(cfg, k)!r})" for k in RUN_KEYS
              if k in saved and saved[k] != getattr(cfg, k)]
    if differ:
        raise CheckpointError(f"checkpoint {str(path)!r} belongs to another run: it was saved with "
                              f"{', '.join(differ)}; use another --run-dir")
