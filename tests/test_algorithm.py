"""The learner of Algorithm 1: soft updates, critic targets (Eq. 8), actor gradients (Eq. 7), dead agents.

Everything runs on tiny real networks (no stubs) and hand-made minibatches in the replay's format.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from tolerances import FLOAT32_ATOL, assert_float32_close
from torch import nn

from bicnet.algorithm import Learner, anchor_distance, saturation_penalty, soft_update
from bicnet.networks import make_actor, make_critic
from combat.actions import ACTION_HIGH, ACTION_LOW

pytestmark = pytest.mark.usefixtures("one_torch_thread")

M, N, D, H = 6, 3, 5, 8  # minibatch, agents, observation features, hidden units
LOW, HIGH = ACTION_LOW, ACTION_HIGH
A = len(LOW)
GAMMA, TAU = 0.9, 0.1




def make_learner(model: str = "bicnet", seed: int = 0, twin: bool = False, **kw) -> Learner:
    """``twin``: with TD3's second critic (built after the first, so initialised apart)."""
    torch.manual_seed(seed)
    actor = make_actor(model, D, LOW, HIGH, n_agents=N, hidden=H)
    critic = make_critic(model, D, LOW, HIGH, n_agents=N, hidden=H)
    critic2 = make_critic(model, D, LOW, HIGH, n_agents=N, hidden=H) if twin else None
    return Learner(actor, critic, gamma=GAMMA, tau=TAU, critic2=critic2, **kw)


def make_batch(seed: int = 1) -> dict[str, np.ndarray]:
    """A minibatch in the replay's format with dead, dying and terminal cases.

    row 0: everyone alive, not done; row 1: agent 2 dead in s and s'; row 2: agent 0 dies this step;
    row 3: done (won: everyone alive in s'); row 4: done, agents 1 and 2 dead in s and s';
    row 5: all alive, not done.
    """
    rng = np.random.default_rng(seed)
    alive = np.ones((M, N), bool)
    alive[1, 2] = False
    alive[4, 1:] = False
    next_alive = alive.copy()
    next_alive[2, 0] = False
    done = np.array([False, False, False, True, True, False])
    return {
        "obs": rng.standard_normal((M, N, D)).astype(np.float32),
        "action": (LOW + (HIGH - LOW) * rng.random((M, N, A))).astype(np.float32),
        "reward": rng.standard_normal((M, N)).astype(np.float32),
        "next_obs": rng.standard_normal((M, N, D)).astype(np.float32),
        "done": done,
        "alive": alive,
        "next_alive": next_alive,
    }


def as_tensors(batch):
    return {k: torch.as_tensor(v) for k, v in batch.items()}


def params(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def all_params(learner: Learner) -> dict[str, list[torch.Tensor]]:
    return {name: params(getattr(learner, name)) for name in ("actor", "critic", "actor_target", "critic_target")}


def perturb(module: nn.Module, seed: int, scale: float = 0.3) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


# ---------------------------------------------------------------------------- soft updates
def _tiny_pair():
    """Two Linear(2, 1) + BatchNorm1d(1) modules with hand-set parameters and buffers."""
    src, tgt = (nn.Sequential(nn.Linear(2, 1), nn.BatchNorm1d(1)) for _ in range(2))
    with torch.no_grad():
        src[0].weight.copy_(torch.tensor([[1.0, 2.0]]))
        src[0].bias.fill_(3.0)
        src[1].weight.fill_(-1.0)
        src[1].bias.fill_(0.5)
        src[1].running_mean.fill_(7.0)
        tgt[0].weight.copy_(torch.tensor([[5.0, -2.0]]))
        tgt[0].bias.fill_(0.0)
        tgt[1].weight.fill_(3.0)
        tgt[1].bias.fill_(-0.5)
        tgt[1].running_mean.fill_(1.0)
    return src, tgt


def test_soft_update_by_hand():
    src, tgt = _tiny_pair()
    before = params(src)
    soft_update(tgt, src, 0.25)  # 0.25 * src + 0.75 * tgt, exact in binary
    assert torch.equal(tgt[0].weight, torch.tensor([[0.25 * 1 + 0.75 * 5, 0.25 * 2 + 0.75 * -2]]))  # [[4, -1]]
    assert torch.equal(tgt[0].weight, torch.tensor([[4.0, -1.0]]))
    assert torch.equal(tgt[0].bias, torch.tensor([0.75]))
    assert torch.equal(tgt[1].weight, torch.tensor([2.0]))  # 0.25 * -1 + 0.75 * 3
    assert torch.equal(tgt[1].bias, torch.tensor([-0.25]))  # 0.25 * 0.5 + 0.75 * -0.5
    assert torch.equal(tgt[1].running_mean, torch.tensor([7.0]))  # buffers are copied
    for p, q in zip(src.parameters(), before, strict=True):  # the source is untouched
        assert torch.equal(p, q)


def test_soft_update_tau_one_copies_and_tau_zero_keeps():
    src, tgt = _tiny_pair()
    soft_update(tgt, src, 1.0)
    for t, s in zip(tgt.parameters(), src.parameters(), strict=True):
        assert torch.equal(t, s)

    src, tgt = _tiny_pair()
    kept = params(tgt)
    soft_update(tgt, src, 0.0)
    for t, k in zip(tgt.parameters(), kept, strict=True):
        assert torch.equal(t, k)


def test_update_soft_updates_targets_towards_the_new_networks():
    learner = make_learner()
    perturb(learner.actor_target, 5)  # targets != online networks, so the mixture is visible
    perturb(learner.critic_target, 6)
    old = {"actor": params(learner.actor_target), "critic": params(learner.critic_target)}
    learner.update(make_batch())
    assert learner.updates == 1
    for name in ("actor", "critic"):
        online = params(getattr(learner, name))
        target = params(getattr(learner, f"{name}_target"))
        for t, o, s in zip(target, old[name], online, strict=True):
            torch.testing.assert_close(t, TAU * s + (1 - TAU) * o, rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------------------- critic targets (Eq. 8)
def test_critic_target_by_hand_with_a_constant_target_critic():
    """Target critic set to Q'_i = c for every living agent: y_i = r_i + gamma (1 - done) alive'_i c."""
    learner = make_learner()
    c = 2.5
    with torch.no_grad():
        for p in learner.critic_target.parameters():
            p.zero_()
        learner.critic_target.head.copies[0][-1].bias.fill_(c)
        learner.critic.head.copies[0][-1].bias.fill_(-100.0)  # the online critic must not be used
    batch = make_batch()
    y = learner.critic_targets(as_tensors(batch)).numpy()
    for m in range(M):
        for i in range(N):
            future = 0.0 if batch["done"][m] or not batch["next_alive"][m, i] else c
            assert y[m, i] == pytest.approx(batch["reward"][m, i] + GAMMA * future, abs=1e-6)
    # the cases the batch was built for: no bootstrap past a terminal step or for an agent dead in s'
    np.testing.assert_allclose(y[3], batch["reward"][3], atol=1e-6)
    assert y[2, 0] == pytest.approx(batch["reward"][2, 0])
    assert y[0, 0] == pytest.approx(batch["reward"][0, 0] + GAMMA * c)


def test_critic_target_uses_the_target_networks():
    learner = make_learner()
    perturb(learner.actor, 7)  # online networks drift away from the targets
    perturb(learner.critic, 8)
    batch = make_batch()
    b = as_tensors(batch)
    y = learner.critic_targets(b)

    with torch.no_grad():
        a_next = learner.actor_target(b["next_obs"], b["next_alive"])
        q_next = learner.critic_target(b["next_obs"], a_next, b["next_alive"])
        q_online = learner.critic(b["next_obs"], learner.actor(b["next_obs"], b["next_alive"]), b["next_alive"])
    expected = torch.empty(M, N)
    wrong = torch.empty(M, N)
    for m in range(M):
        for i in range(N):
            keep = (not batch["done"][m]) and bool(batch["next_alive"][m, i])
            expected[m, i] = batch["reward"][m, i] + GAMMA * keep * q_next[m, i]
            wrong[m, i] = batch["reward"][m, i] + GAMMA * keep * q_online[m, i]
    torch.testing.assert_close(y, expected, rtol=1e-6, atol=1e-6)
    assert not torch.allclose(y, wrong, atol=1e-3)  # and would fail if the online networks were used


def _td_inputs():
    """A learner with a perturbed target critic, a batch, and its Q and critic targets before any update."""
    learner = make_learner()
    perturb(learner.critic_target, 9)
    batch = make_batch()
    b = as_tensors(batch)
    with torch.no_grad():
        y = learner.critic_targets(b)
        q = learner.critic(b["obs"], b["action"], b["alive"])
    return learner, batch, q, y


def test_critic_loss_is_the_masked_td_error_over_living_agents():
    learner, batch, q, y = _td_inputs()
    errors = [(q[m, i] - y[m, i]).item() ** 2 for m in range(M) for i in range(N) if batch["alive"][m, i]]
    metrics = learner.update(batch)
    assert metrics.critic_loss == pytest.approx(np.mean(errors), rel=1e-5)
    assert metrics.mean_q == pytest.approx(np.mean([q[m, i].item() for m in range(M) for i in range(N)
                                                    if batch["alive"][m, i]]), rel=1e-5, abs=1e-6)


def test_importance_weights_scale_each_transitions_share_of_the_critic_loss():
    learner, batch, q, y = _td_inputs()
    weights = np.linspace(0.1, 1.0, M).astype(np.float32)
    errors = [weights[m] * (q[m, i] - y[m, i]).item() ** 2 for m in range(M) for i in range(N)
              if batch["alive"][m, i]]
    metrics = learner.update(batch, weights)
    assert metrics.critic_loss == pytest.approx(np.mean(errors), rel=1e-5)
    unweighted, batch, _, _ = _td_inputs()
    assert unweighted.update(batch).critic_loss != pytest.approx(metrics.critic_loss, rel=1e-3)


# ---------------------------------------------------------------------------- actor gradient (Eq. 7)
def actor_step_inputs(learner: Learner, batch):
    """Run ``learner.update`` and capture, at the actor's optimiser step, the actor's gradients and
    copies of the actor and (already updated) critic the gradient was computed with."""
    seen = {}
    step = learner.actor_opt.step

    def spy(*args, **kwargs):
        seen["grads"] = [None if p.grad is None else p.grad.clone() for p in learner.actor.parameters()]
        seen["actor"] = copy.deepcopy(learner.actor)
        seen["critic"] = copy.deepcopy(learner.critic)
        return step(*args, **kwargs)

    learner.actor_opt.step = spy
    metrics = learner.update(batch)
    learner.actor_opt.step = step
    return metrics, seen


def eq7_gradient(actor, critic, batch, *, cross_terms: bool = True):
    """-(1/M) sum_m sum_i sum_j grad_theta a_j . grad_{a_j} Q_i over living agents i, term by term
    (``cross_terms=False``: only the j = i terms)."""
    b = as_tensors(batch)
    alive = b["alive"].float()
    actions = actor(b["obs"], b["alive"])
    a = actions.detach().requires_grad_(True)
    q = critic(b["obs"], a, b["alive"])
    dq_da = torch.zeros_like(a)  # (M, N, A): entry [m, j] = sum_i alive_i dQ_i/da_j
    for i in range(N):
        (g,) = torch.autograd.grad((q[:, i] * alive[:, i]).sum(), a, retain_graph=True)
        if not cross_terms:
            g = g * torch.eye(N)[i][None, :, None]
        dq_da += g
    objective = -(q * alive).sum(1).mean()
    grads = torch.autograd.grad(actions, list(actor.parameters()), grad_outputs=-dq_da / len(alive),
                                allow_unused=True)
    return objective.item(), [torch.zeros_like(p) if g is None else g for g, p in zip(grads, actor.parameters(),
                                                                                        strict=True)]


@pytest.mark.parametrize("model", ["bicnet", "ind"])
def test_cross_agent_action_gradients_through_the_learner(model):
    """dQ_i(s, a_theta(s))/da_j != 0 for every i != j with BiCNet's critic; exactly 0 for ind's."""
    learner = make_learner(model)
    b = as_tensors(make_batch())
    alive = torch.ones(M, N, dtype=torch.bool)
    a = learner.actor(b["obs"], alive)
    q = learner.critic(b["obs"], a, alive)
    for i in range(N):
        (g,) = torch.autograd.grad(q[:, i].sum(), a, retain_graph=True)
        per_agent = g.abs().sum((0, 2))  # (N,): how much a_j moves Q_i
        assert per_agent[i] > 0
        for j in range(N):
            if j != i:
                if model == "bicnet":
                    assert per_agent[j] > 0, (i, j)
                else:
                    assert per_agent[j] == 0, (i, j)


@pytest.mark.parametrize("model", ["bicnet", "ind"])
def test_actor_step_follows_eq7_with_every_q_i(model):
    learner = make_learner(model)
    perturb(learner.critic, 3)
    batch = make_batch()
    metrics, seen = actor_step_inputs(learner, batch)
    objective, full = eq7_gradient(seen["actor"], seen["critic"], batch)
    _, own_only = eq7_gradient(seen["actor"], seen["critic"], batch, cross_terms=False)
    assert metrics.actor_loss == pytest.approx(objective, rel=1e-5)
    assert any(g.abs().sum() > 0 for g in seen["grads"])
    for got, want in zip(seen["grads"], full, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    differs = any(not torch.allclose(f, o, rtol=1e-4, atol=1e-6) for f, o in zip(full, own_only, strict=True))
    if model == "bicnet":
        assert differs  # the Q_i of other agents contribute to agent j's update
    else:
        assert not differs  # independent critics: nothing crosses between agents


# ---------------------------------------------------------------------------- dead agents
def scramble_dead(batch, seed: int = 99):
    """The batch with everything of the dead agents (and the next observation of the dying one) replaced."""
    rng = np.random.default_rng(seed)
    out = {k: v.copy() for k, v in batch.items()}
    dead = ~batch["alive"]
    gone = ~batch["next_alive"]
    out["obs"][dead] = 10 * rng.standard_normal(out["obs"][dead].shape)
    out["action"][dead] = LOW + (HIGH - LOW) * rng.random(out["action"][dead].shape)
    out["reward"][dead] = 100 * rng.standard_normal(out["reward"][dead].shape)
    out["next_obs"][gone] = 10 * rng.standard_normal(out["next_obs"][gone].shape)
    return out


@pytest.mark.parametrize("model, options", [("bicnet", {}), ("commnet", {}), ("ind", {}), ("fc", {}),
                                            ("bicnet", {"reward_scale": 10.0, "action_reg": 0.5, "grad_clip": 0.1}),
                                            ("bicnet", {"twin": True, "target_noise": 0.2, "policy_delay": 2})])
def test_dead_agents_do_not_move_any_loss_or_update(model, options):
    batch = make_batch()
    assert (~batch["alive"]).sum() == 3 and (batch["alive"] & ~batch["next_alive"]).sum() == 1
    other = scramble_dead(batch)
    assert not np.array_equal(other["obs"], batch["obs"]) and not np.array_equal(other["reward"], batch["reward"])
    first, second = make_learner(model, **options), make_learner(model, **options)
    for _ in range(2):  # two updates: the second also runs through Adam's moments and the moved targets
        torch.manual_seed(7)  # the same target-noise draws for both (TD3's smoothing)
        m1 = first.update(batch)
        torch.manual_seed(7)
        m2 = second.update(other)
        assert m1 == m2
    for name, ps in all_params(first).items():
        for p, q in zip(ps, all_params(second)[name], strict=True):
            assert torch.equal(p, q), name


def test_a_living_agents_data_does_move_the_update():
    """The control for the test above: the same comparison notices a change to a living agent."""
    batch = make_batch()
    other = {k: v.copy() for k, v in batch.items()}
    other["reward"][0, 1] += 1.0
    first, second = make_learner(), make_learner()
    m1, m2 = first.update(batch), second.update(other)
    assert m1.critic_loss != m2.critic_loss
    assert any(not torch.equal(p, q) for p, q in zip(params(first.critic), params(second.critic), strict=True))


# ---------------------------------------------------------------------------- options: scale, clip, penalty
def test_reward_scale_multiplies_the_rewards_in_the_critic_target():
    batch = make_batch()
    scaled, plain = make_learner(reward_scale=10.0), make_learner()
    perturb(scaled.critic_target, 9)
    plain.critic_target.load_state_dict(scaled.critic_target.state_dict())
    times_ten = {**batch, "reward": 10.0 * batch["reward"]}
    y_scaled = scaled.critic_targets(as_tensors(batch))
    torch.testing.assert_close(y_scaled, plain.critic_targets(as_tensors(times_ten)), rtol=1e-6, atol=1e-5)
    assert not torch.allclose(y_scaled, plain.critic_targets(as_tensors(batch)), atol=1e-2)


def test_grad_clip_caps_each_networks_gradient_norm_and_reports_the_raw_norm():
    batch = {**make_batch(), "reward": 50.0 * make_batch()["reward"]}  # large TD errors: large gradients
    clip = 1e-3
    learner = make_learner(grad_clip=clip)
    metrics = learner.update(batch)
    assert metrics.critic_grad_norm > 100 * clip and metrics.actor_grad_norm > clip
    for net in (learner.critic, learner.actor):  # the gradients the optimisers stepped with are still there
        norm = torch.sqrt(sum((p.grad**2).sum() for p in net.parameters() if p.grad is not None))
        assert norm <= clip * (1 + 1e-4)
    raw = make_learner().update(batch)  # same networks and data without clipping: the same raw norms
    assert raw.critic_grad_norm == pytest.approx(metrics.critic_grad_norm, rel=1e-5)


def test_saturation_penalty_is_the_mean_squared_logit_of_living_agents():
    learner = make_learner()
    logits = torch.tensor([[[0.5, -2.0, 1.0, 3.0], [4.0, 4.0, 4.0, 4.0], [-1.0, 0.0, 2.0, 0.0]]])
    actions = learner.actor.squash(logits)
    alive = torch.tensor([[True, False, True]])  # agent 1's logits do not count
    expected = ((logits[0, [0, 2]] ** 2).mean(-1)).mean()
    torch.testing.assert_close(saturation_penalty(learner.actor, actions, alive), expected, rtol=1e-4, atol=1e-5)


def test_action_reg_pulls_a_saturated_policy_back_from_its_bounds():
    obs = torch.as_tensor(make_batch()["obs"])
    alive = torch.ones(M, N, dtype=torch.bool)
    penalty = {}
    for reg in (0.0, 100.0):  # without the penalty (the control) and with one that outweighs the critic's pull
        learner = make_learner(action_reg=reg, actor_lr=0.05)
        with torch.no_grad():
            learner.actor.head.copies[0][-1].bias.fill_(6.0)  # every action near its upper bound
        before = saturation_penalty(learner.actor, learner.actor(obs, alive), alive).item()
        for _ in range(30):
            learner.update(make_batch())
        penalty[reg] = saturation_penalty(learner.actor, learner.actor(obs, alive), alive).item() / before
    assert penalty[100.0] < 0.2 and penalty[0.0] > 0.5, penalty


# ---------------------------------------------------------------------------- TD3's stabilisers
def constant_critic(critic: nn.Module, value: float) -> None:
    with torch.no_grad():
        for p in critic.parameters():
            p.zero_()
        critic.head.copies[0][-1].bias.fill_(value)


@pytest.mark.parametrize("first, second", [(2.5, 1.0), (1.0, 2.5)])
def test_a_twin_critics_target_bootstraps_from_the_smaller_target_q(first, second):
    learner = make_learner(twin=True)
    constant_critic(learner.critic_target, first)
    constant_critic(learner.critic2_target, second)
    batch = make_batch()
    y = learner.critic_targets(as_tensors(batch)).numpy()
    assert y[0, 0] == pytest.approx(batch["reward"][0, 0] + GAMMA * min(first, second), abs=1e-6)
    np.testing.assert_allclose(y[3], batch["reward"][3], atol=1e-6)  # still no bootstrap past a terminal step


def test_a_twin_critic_is_regressed_but_the_actor_climbs_the_first_critic_only():
    batch = make_batch()
    first, second = make_learner(twin=True), make_learner(twin=True)
    constant_critic(second.critic2, -50.0)  # the online twin only: targets and critic 1 stay as in `first`
    before = params(first.critic2)
    first.update(batch)
    second.update(batch)
    assert any(not torch.equal(p, q) for p, q in zip(before, params(first.critic2), strict=True))
    for name in ("actor", "critic", "actor_target", "critic_target"):
        for p, q in zip(params(getattr(first, name)), params(getattr(second, name)), strict=True):
            assert torch.equal(p, q), name
    # the control: the twin's target does move critic 1 (through the minimum in its regression target)
    third = make_learner(twin=True)
    constant_critic(third.critic2_target, -50.0)
    third.update(batch)
    assert any(not torch.equal(p, q) for p, q in zip(params(first.critic), params(third.critic), strict=True))


def test_target_noise_is_clipped_kept_in_range_and_spares_dead_agents():
    learner = make_learner(target_noise=0.3, target_noise_clip=0.25)
    span = torch.as_tensor(HIGH - LOW)
    action = torch.as_tensor(LOW + (HIGH - LOW) * np.random.default_rng(0).random((4000, N, A)), dtype=torch.float32)
    alive = torch.ones(4000, N, dtype=torch.bool)
    alive[:, 2] = False
    noisy = learner._smoothed(action, alive)
    moved = (noisy - action) / span
    assert torch.equal(noisy[:, 2], action[:, 2])  # the dead agent's action is left as it is
    assert moved.abs().max() <= 0.25 + 1e-6  # clipped
    assert (noisy >= torch.as_tensor(LOW)).all() and (noisy <= torch.as_tensor(HIGH)).all()
    # mid-range entries are not cut by the bounds: their noise is the clipped Gaussian, std 0.3 -> ~0.19
    middle = ((action - torch.as_tensor(LOW)) / span - 0.5).abs() < 0.2
    middle[:, 2] = False
    assert 0.17 < float(moved[middle].std()) < 0.21


def test_target_noise_changes_the_critic_targets_and_zero_noise_does_not():
    batch = as_tensors(make_batch())
    plain = make_learner().critic_targets(batch)
    assert torch.equal(make_learner(target_noise=0.0).critic_targets(batch), plain)
    assert not torch.equal(make_learner(target_noise=0.2).critic_targets(batch), plain)


def test_policy_delay_steps_the_actor_and_the_targets_every_other_update():
    batch = make_batch()
    learner = make_learner(policy_delay=2, twin=True)
    names = ("actor", "critic", "critic2", "actor_target", "critic_target", "critic2_target")
    seen = [{name: params(getattr(learner, name)) for name in names}]
    for _ in range(3):
        learner.update(batch)
        seen.append({name: params(getattr(learner, name)) for name in names})

    def moved(k: int, name: str) -> bool:
        return any(not torch.equal(p, q) for p, q in zip(seen[k][name], seen[k + 1][name], strict=True))
    for k, actor_steps in enumerate((True, False, True)):  # updates 0 and 2 step the actor
        assert moved(k, "critic") and moved(k, "critic2")  # the critics learn at every update
        for name in ("actor", "actor_target", "critic_target", "critic2_target"):
            assert moved(k, name) == actor_steps, (k, name)


@pytest.mark.parametrize("option, what", [({"twin": True}, "twin critic"), ({"policy_average": 0.1}, "policy average")])
def test_a_state_with_an_optional_part_is_refused_by_a_learner_without_it(option, what):
    with pytest.raises(ValueError, match=what):
        make_learner().load_state_dict(make_learner(**option).state_dict())
    with pytest.raises(ValueError, match=what):
        make_learner(**option).load_state_dict(make_learner().state_dict())


# ---------------------------------------------------------------------------- the policy average
def test_the_policy_average_is_the_mean_of_the_actors_then_a_moving_average():
    batch = make_batch()
    learner = make_learner(policy_average=0.25)
    assert learner.policy is learner.actor_average
    snapshots, expected = [], None
    for k in range(1, 7):
        learner.update(batch)
        snapshots.append(params(learner.actor))
        if k <= 4:  # 1 / k >= 0.25: the plain mean of the actors so far
            expected = [torch.stack(ps).mean(0) for ps in zip(*snapshots, strict=True)]
        else:  # then the exponential moving average at 0.25
            expected = [0.75 * e + 0.25 * a for e, a in zip(expected, snapshots[-1], strict=True)]
        for got, want in zip(params(learner.actor_average), expected, strict=True):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert learner.averaged == 6
    obs, alive = make_batch()["obs"], make_batch()["alive"]
    assert not np.array_equal(learner.act(obs, alive), learner.act(obs, alive, policy=True))
    with torch.no_grad():  # act (inference mode) and a direct call (no_grad): another path, float32 rounding
        assert_float32_close(learner.act(obs, alive, policy=True),
                             learner.actor_average(torch.as_tensor(obs), torch.as_tensor(alive)).numpy())


def test_the_policy_average_leaves_training_as_it_was():
    batch = make_batch()
    plain, averaging = make_learner(), make_learner(policy_average=0.01, policy_delay=2)
    plain.policy_delay = 2
    for _ in range(4):
        assert plain.update(batch) == averaging.update(batch)
    assert averaging.averaged == 2  # one average step per actor step
    for name, ps in all_params(plain).items():
        for p, q in zip(ps, all_params(averaging)[name], strict=True):
            assert torch.equal(p, q), name
    assert plain.policy is plain.actor


def test_the_anchor_distance_is_the_mean_squared_difference_in_ranges_over_living_agents():
    torch.manual_seed(0)
    actor = make_actor("bicnet", D, LOW, HIGH, n_agents=N, hidden=H, periodic=ANGLE)
    span = torch.as_tensor(HIGH - LOW, dtype=torch.float32)
    anchor = torch.as_tensor(LOW, dtype=torch.float32) + 0.5 * span * torch.ones(2, N, A)
    alive = torch.ones(2, N, dtype=torch.bool)
    alive[1, 2] = False
    moved = anchor.clone()
    moved[..., 0] += 0.25 * span[0]  # a plain entry a quarter of its range off: 0.0625 / A of the mean
    moved[1, 2] = anchor[1, 2] + 0.4 * span  # a dead agent's difference counts for nothing
    assert float(anchor_distance(actor, moved, anchor, alive)) == pytest.approx(0.0625 / A)
    round_the_circle = anchor.clone()  # the angle 0.45 of its range on: nine tenths of a turn, a tenth back
    round_the_circle[..., 1] += 0.45 * span[1]
    assert float(anchor_distance(actor, round_the_circle, anchor, alive)) == pytest.approx(0.05 ** 2 / A)


def test_the_average_anchor_changes_nothing_where_the_actor_is_its_average_and_pulls_it_back_where_it_is_not():
    batch = make_batch()
    plain, anchored = make_learner(policy_average=0.01), make_learner(policy_average=0.01, average_anchor=5.0)
    plain.update(batch)  # the first step: the average is the actor, so no pull (the average's forward runs
    anchored.update(batch)  # without autograd, another kernel path: equal to float32 rounding)
    for p, q in zip(params(plain.actor), params(anchored.actor), strict=True):
        assert_float32_close(q, p)
    obs, alive = (torch.as_tensor(batch[k]) for k in ("obs", "alive"))
    for learner in (plain, anchored):  # the actor carried away from its average, the same way in both
        perturb(learner.actor, seed=7)
    with torch.no_grad():
        away = {id(m): float(anchor_distance(m.actor, m.actor(obs, alive), m.actor_average(obs, alive), alive))
                for m in (plain, anchored)}
    for _ in range(20):
        plain.update(batch)
        anchored.update(batch)
    with torch.no_grad():
        after = {id(m): float(anchor_distance(m.actor, m.actor(obs, alive), m.actor_average(obs, alive), alive))
                 for m in (plain, anchored)}
    assert away[id(plain)] == away[id(anchored)] > 0
    assert after[id(anchored)] < 0.5 * away[id(anchored)], (away, after)  # pulled most of the way back
    assert after[id(anchored)] < 0.5 * after[id(plain)], (away, after)  # where the plain actor stays away


def test_td3_options_are_checked():
    with pytest.raises(ValueError, match="policy_delay"):
        make_learner(policy_delay=0)
    with pytest.raises(ValueError, match="target_noise"):
        make_learner(target_noise=-0.1)
    with pytest.raises(ValueError, match="policy_average"):
        make_learner(policy_average=1.0)
    with pytest.raises(ValueError, match="average_anchor"):
        make_learner(average_anchor=1.0)  # an anchor needs an average to pull toward
    with pytest.raises(ValueError, match="average_anchor"):
        make_learner(policy_average=0.01, average_anchor=-1.0)


# ---------------------------------------------------------------------------- save / restore
def test_learner_state_round_trip_continues_identically():
    batch = make_batch()
    first = make_learner()
    first.update(batch)
    second = make_learner(seed=123)  # other initial weights, fresh optimisers
    second.load_state_dict(copy.deepcopy(first.state_dict()))
    assert second.updates == 1
    for _ in range(2):
        assert first.update(batch) == second.update(batch)
    for name, ps in all_params(first).items():
        for p, q in zip(ps, all_params(second)[name], strict=True):
            assert torch.equal(p, q), name


# ---------------------------------------------------------------------------- circular angle
ANGLE = np.array([False, True, False, False])


def test_the_saturation_penalty_leaves_a_circular_angle_out():
    torch.manual_seed(0)
    actor = make_actor("bicnet", D, LOW, HIGH, n_agents=N, hidden=H, periodic=ANGLE)
    alive = torch.ones(2, N, dtype=torch.bool)
    actions = torch.full((2, N, A), 0.5) * torch.as_tensor(HIGH - LOW) + torch.as_tensor(LOW)
    at_west = actions.clone()
    at_west[..., 1] = 1.0  # an end of the range, where a plain sigmoid would be saturated
    assert float(saturation_penalty(actor, at_west, alive)) == pytest.approx(float(saturation_penalty(actor, actions,
                                                                                                      alive)))
    actions[..., 0] = 0.99  # the others still count
    assert float(saturation_penalty(actor, actions, alive)) > 1.0


def test_target_noise_wraps_a_circular_angle_around():
    torch.manual_seed(0)
    actor = make_actor("bicnet", D, LOW, HIGH, n_agents=N, hidden=H, periodic=ANGLE)
    critic = make_critic("bicnet", D, LOW, HIGH, n_agents=N, hidden=H, periodic=ANGLE)
    learner = Learner(actor, critic, target_noise=0.2, target_noise_clip=0.25)
    action = torch.as_tensor(np.broadcast_to(0.5 * (LOW + HIGH), (4000, N, A)).copy(), dtype=torch.float32)
    action[..., 1] = 0.95  # near west: noise beyond +0.05 must come back in at the other end
    noisy = learner._smoothed(action, torch.ones(4000, N, dtype=torch.bool))
    angle = noisy[..., 1]
    assert (angle < -0.5).float().mean() > 0.2  # wrapped, not clipped at +1
    assert (angle == 1.0).float().mean() < 0.01
    turned = torch.remainder(angle - 0.95 + 1.0, 2.0) - 1.0  # the signed change on the circle
    assert turned.abs().max() <= 0.25 * 2 + 1e-5


# ---------------------------------------------------------------------------- non-finite minibatches
def untouched(before: list[torch.Tensor], after: list[torch.Tensor]) -> bool:
    """The same bits: a skipped update takes no step, so no arithmetic touched these tensors at all,
    and exactness holds on any CPU (this is not a comparison of two computations)."""
    return all(torch.equal(a, b) for a, b in zip(before, after, strict=True))


@pytest.mark.parametrize("field, twin", [("reward", False), ("next_obs", False), ("obs", True)])
def test_a_minibatch_with_one_nan_leaves_the_networks_and_optimisers_as_they_were(field, twin):
    """One NaN anywhere in a minibatch would make every weight NaN for good (issue 20): the update
    takes no step, says so, and the next clean minibatch trains on as if it had not come."""
    learner = make_learner(twin=twin)
    learner.update(make_batch(1))
    before = all_params(learner)
    moments = copy.deepcopy(learner.critic_opt.state_dict()), copy.deepcopy(learner.actor_opt.state_dict())
    poisoned = make_batch(2)
    poisoned[field].reshape(-1)[3] = np.nan
    metrics = learner.update(poisoned)
    assert metrics.skipped and learner.skipped == 1 and learner.updates == 2
    after = all_params(learner)
    for name, values in before.items():
        assert untouched(values, after[name]), name
    for saved, opt in zip(moments, (learner.critic_opt, learner.actor_opt), strict=True):
        for state, kept in zip(opt.state_dict()["state"].values(), saved["state"].values(), strict=True):
            assert untouched([state[k] for k in ("exp_avg", "exp_avg_sq", "step")],
                             [kept[k] for k in ("exp_avg", "exp_avg_sq", "step")]), opt

    clean = learner.update(make_batch(3))
    assert not clean.skipped and learner.skipped == 1 and np.isfinite(clean.critic_loss)
    changed = all_params(learner)
    assert all(torch.isfinite(p).all() for values in changed.values() for p in values)
    moved = [(a - b).abs().max().item() for a, b in zip(after["actor"], changed["actor"], strict=True)]
    assert max(moved) > 100 * FLOAT32_ATOL, moved  # a real step (Adam's is about the learning rate), not rounding


def test_a_finite_loss_with_a_non_finite_gradient_is_not_stepped_either():
    """Caught at the gradient's norm: a critic whose output has a kink at its parameter (sqrt at 0:
    value 0, derivative inf, so 0 * inf = NaN in the gradient) while every loss stays finite."""
    learner = make_learner()
    learner.critic.kink = nn.Parameter(torch.zeros(()))
    learner.critic.register_forward_hook(lambda module, inputs, q: q + 0.0 * torch.sqrt(module.kink))
    before = all_params(learner)
    metrics = learner.update(make_batch(1))
    assert metrics.skipped and np.isfinite(metrics.critic_loss), metrics
    assert untouched(before["critic"], params(learner.critic))


def test_the_skip_count_is_saved_and_restored():
    learner = make_learner()
    poisoned = make_batch(1)
    poisoned["reward"][0, 0] = np.inf
    learner.update(poisoned)
    other = make_learner(seed=1)
    other.load_state_dict(learner.state_dict())
    assert other.skipped == 1
