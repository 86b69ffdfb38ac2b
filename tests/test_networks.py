"""Actor and critic networks: shapes, ranges, cross-agent gradients, dead agents, team layouts, GMEZO noise."""

import copy

import numpy as np
import pytest
import torch

from bicnet.networks import (
    MODELS,
    SL_MLP_HIDDEN,
    Actor,
    Critic,
    GMEZOCritic,
    make_actor,
    make_critic,
)
from combat.actions import ACTION_HIGH, ACTION_LOW

B, N, D = 3, 5, 7
LOW, HIGH = ACTION_LOW, ACTION_HIGH  # act, angle, distance, mode: A = 4
A = len(LOW)
CRITIC_MODELS = tuple(m for m in MODELS if m != "sl_mlp")
SHARED = ("bicnet", "commnet", "ind", "gmezo", "sl_mlp")  # parameters independent of N


def _seed(s=0):
    torch.manual_seed(s)


def _inputs(b=B, n=N, d=D, seed=1, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, n, d, generator=g) * scale
    actions = torch.from_numpy(LOW) + torch.from_numpy(HIGH - LOW) * torch.rand(b, n, A, generator=g)
    return obs, actions, torch.ones(b, n, dtype=torch.bool)


def _actor(model, n=N, **kw):
    _seed()
    return make_actor(model, D, LOW, HIGH, n_agents=n, **kw)


def _critic(model, n=N, **kw):
    _seed()
    return make_critic(model, D, LOW, HIGH, n_agents=n, **kw)


def _count(module):
    return sum(p.numel() for p in module.parameters())


def _dq_da(critic, obs, actions, alive):
    """(N, N) matrix: entry [i, j] = |d sum_b Q_i / d a_j| summed over batch and action entries."""
    actions = actions.clone().requires_grad_(True)
    q = critic(obs, actions, alive)
    rows = []
    for i in range(q.shape[1]):
        (g,) = torch.autograd.grad(q[:, i].sum(), actions, retain_graph=True)
        rows.append(g.abs().sum((0, 2)))
    return torch.stack(rows)


def _da_dobs(actor, obs, alive):
    """(N, N) matrix: entry [i, j] = |d sum_b a_i / d obs_j|."""
    obs = obs.clone().requires_grad_(True)
    a = actor(obs, alive)
    rows = []
    for i in range(a.shape[1]):
        (g,) = torch.autograd.grad(a[:, i].sum(), obs, retain_graph=True)
        rows.append(g.abs().sum((0, 2)))
    return torch.stack(rows)


# ---------------------------------------------------------------------------- shapes and ranges
@pytest.mark.parametrize("model", MODELS)
def test_actor_shape_dtype_and_range(model):
    actor = _actor(model)
    assert isinstance(actor, Actor) and actor.model == model
    for scale in (1.0, 100.0):  # large inputs saturate the squash: still inside [low, high]
        obs, _, alive = _inputs(scale=scale)
        a = actor(obs, alive)
        assert a.shape == (B, N, A) and a.dtype == torch.float32
        assert torch.isfinite(a).all()
        assert (a >= torch.from_numpy(LOW)).all() and (a <= torch.from_numpy(HIGH)).all()
    assert a.std() > 0  # not a constant


@pytest.mark.parametrize("model", CRITIC_MODELS)
def test_critic_shape_and_dtype(model):
    critic = _critic(model)
    assert isinstance(critic, Critic) and critic.model == model
    obs, actions, alive = _inputs()
    q = critic(obs, actions, alive)
    assert q.shape == (B, N) and q.dtype == torch.float32 and torch.isfinite(q).all()
    assert q.std() > 0


def test_bicnet_messages_run_forward_and_backward_along_the_agents():
    """The forward half of agent i's state carries agents 0..i only, the backward half agents i..N-1:
    changing agent 2's observation moves forward states from position 2 on and backward ones up to 2."""
    actor = _actor("bicnet")
    obs, _, alive = _inputs()
    h = actor.hidden
    before = actor.messages(obs, alive)
    obs[:, 2] += 1.0
    changed = (actor.messages(obs, alive) - before).abs().amax(0)  # (N, 2h), over the batch
    forward, backward = changed[:, :h].amax(-1), changed[:, h:].amax(-1)
    assert before.shape == (B, N, 2 * h)
    assert (forward[:2] == 0).all() and (forward[2:] > 1e-6).all()
    assert (backward[3:] == 0).all() and (backward[:3] > 1e-6).all()


def test_squash_rule_is_low_plus_range_times_sigmoid():
    actor = _actor("ind")
    obs, _, alive = _inputs()
    x = actor.pre_squash(obs, alive, None)
    expected = torch.from_numpy(LOW) + torch.from_numpy(HIGH - LOW) * torch.sigmoid(x)
    torch.testing.assert_close(actor(obs, alive), expected)


def test_guessing_game_range():
    low, high = np.array([-200.0], np.float32), np.array([200.0], np.float32)  # 20 agents in [-10, 10]
    actor = make_actor("bicnet", 1, low, high, n_agents=20, hidden=8)
    obs = torch.rand(4, 20, 1) * 20 - 10
    a = actor(obs, torch.ones(4, 20, dtype=torch.bool))
    assert a.shape == (4, 20, 1) and (a >= -200).all() and (a <= 200).all()


# ---------------------------------------------------------------------------- factory errors
def test_unknown_model_lists_the_known_ones():
    for make in (make_actor, make_critic):
        with pytest.raises(ValueError, match="bicnet.*commnet.*ind.*fc.*gmezo.*sl_mlp"):
            make("qmix", D, LOW, HIGH, n_agents=N)


def test_sl_mlp_has_no_critic():
    with pytest.raises(ValueError, match="supervised"):
        make_critic("sl_mlp", D, LOW, HIGH, n_agents=N)


def test_bad_arguments():
    with pytest.raises(ValueError, match="rnn"):
        make_actor("bicnet", D, LOW, HIGH, n_agents=N, rnn="transformer")
    with pytest.raises(ValueError, match="action_low < action_high"):
        make_actor("bicnet", D, HIGH, LOW, n_agents=N)
    with pytest.raises(ValueError, match="one length"):
        make_actor("bicnet", D, LOW, HIGH[:3], n_agents=N)
    with pytest.raises(ValueError, match="type_ids has 3 entries"):
        make_actor("bicnet", D, LOW, HIGH, n_agents=N, type_ids=[0, 1, 0])
    with pytest.raises(ValueError, match="action_dims must be in 1..4"):
        make_actor("bicnet", D, LOW, HIGH, n_agents=2, action_dims=[3, 5])
    actor = _actor("bicnet")
    obs, _, alive = _inputs()
    with pytest.raises(ValueError, match="obs must be"):
        actor(obs[..., :-1], alive)
    with pytest.raises(ValueError, match="alive must be"):
        actor(obs, alive[:, :-1])
    with pytest.raises(ValueError, match="actions must be"):
        _critic("bicnet")(obs, torch.zeros(B, N, A - 1), alive)


def test_sl_mlp_is_one_hidden_layer_of_ten_units_on_its_own_observation():
    actor = _actor("sl_mlp", hidden=64)
    assert _count(actor) == D * SL_MLP_HIDDEN + SL_MLP_HIDDEN + SL_MLP_HIDDEN * A + A
    obs, _, alive = _inputs()
    cross = _da_dobs(actor, obs, alive)
    assert (cross.diagonal() > 0).all()
    assert (cross - torch.diag(cross.diagonal()) == 0).all()


# ---------------------------------------------------------------------------- cross-agent gradients
@pytest.mark.parametrize("model", ["bicnet", "commnet", "fc"])
@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_every_q_i_depends_on_every_action_j(model, rnn):
    critic = _critic(model, rnn=rnn)
    obs, actions, alive = _inputs()
    grads = _dq_da(critic, obs, actions, alive)
    assert (grads > 0).all(), grads  # off-diagonal too: Q_i reaches agent j's action for i != j


def test_actor_gradient_of_each_agent_collects_every_q_i():
    """Eq. 7: d sum_i Q_i(s, a_theta(s)) / d theta sums grad_{a_j} Q_i over i and j."""
    actor, critic = _actor("bicnet"), _critic("bicnet")
    obs, _, alive = _inputs()
    actions = actor(obs, alive)
    q = critic(obs, actions, alive)
    for i in range(N):
        (g,) = torch.autograd.grad(q[:, i].sum(), actions, retain_graph=True)
        assert (g.abs().sum((0, 2)) > 0).all()  # every a_j, j != i included, gets a share of Q_i
    critic.zero_grad()
    (-q.sum()).backward()
    for name, p in actor.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    # and the actor itself mixes agents: a_i depends on every obs_j
    assert (_da_dobs(actor, obs, alive) > 0).all()


def test_ind_has_no_cross_agent_gradient():
    critic, actor = _critic("ind"), _actor("ind")
    obs, actions, alive = _inputs()
    for grads in (_dq_da(critic, obs, actions, alive), _da_dobs(actor, obs, alive)):
        assert (grads.diagonal() > 0).all()
        assert (grads - torch.diag(grads.diagonal()) == 0).all()


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_gmezo_is_greedy_in_agent_order(rnn):
    actor, critic = _actor("gmezo", rnn=rnn), _critic("gmezo", rnn=rnn)
    obs, actions, alive = _inputs()
    upper = torch.triu(torch.ones(N, N, dtype=torch.bool), 1)  # [i, j] with j > i: later agents
    for grads in (_da_dobs(actor, obs, alive), _dq_da(critic, obs, actions, alive)):
        assert (grads[~upper] > 0).all()  # agent i sees agents 0..i
        assert (grads[upper] == 0).all()  # and never a later one


def test_gmezo_actor_sees_previous_action():
    """Agent i's recurrence input is concat(encoder(obs_i), normalize(a_{i-1})), with a_{-1} = 0."""
    actor = _actor("gmezo")
    obs, _, alive = _inputs()
    alive[0, 2] = False  # a dead agent passes on a zero action
    inputs = []
    hook = actor.cell.register_forward_pre_hook(lambda module, args: inputs.append(args[0].detach()))
    a = actor(obs, alive)
    hook.remove()
    assert len(inputs) == N
    passed = torch.stack([x[:, -A:] for x in inputs], 1)  # (B, N, A)
    assert (passed[:, 0] == 0).all()
    expected = actor.normalize(a[:, :-1]) * alive[:, :-1, None]
    torch.testing.assert_close(passed[:, 1:], expected)
    assert (passed[0, 3] == 0).all()


def test_commnet_communication_is_the_mean_of_the_other_living_agents():
    comm = _actor("commnet").comm
    _, _, alive = _inputs()
    alive[0, 1] = alive[0, 4] = False
    alive[2, :] = False
    alive[2, 3] = True  # alone: nobody to listen to, c = 0
    h0 = torch.randn(B, N, 64)
    ref = torch.where(alive[..., None], h0, 0.0)
    for H, C in zip(comm.H, comm.C, strict=True):
        c = torch.zeros_like(ref)
        for b in range(B):
            for i in range(N):
                others = [j for j in range(N) if j != i and alive[b, j]]
                if others:
                    c[b, i] = ref[b, others].mean(0)
        ref = torch.where(alive[..., None], torch.tanh(H(ref) + C(c)), 0.0)
    torch.testing.assert_close(comm(h0, alive), ref)


def test_commnet_is_permutation_equivariant_and_bicnet_is_ordered():
    obs, _, alive = _inputs()
    perm = torch.tensor([4, 2, 0, 1, 3])
    commnet, bicnet = _actor("commnet"), _actor("bicnet")
    torch.testing.assert_close(commnet(obs[:, perm], alive), commnet(obs, alive)[:, perm])
    assert not torch.allclose(bicnet(obs[:, perm], alive), bicnet(obs, alive)[:, perm])


# ---------------------------------------------------------------------------- team size
@pytest.mark.parametrize("model", SHARED)
def test_same_parameters_run_3_and_30_agents(model):
    actor = _actor(model)
    before = _count(actor)
    for n in (3, 30):
        obs, _, alive = _inputs(n=n)
        assert actor(obs, alive).shape == (B, n, A)
    assert _count(actor) == before
    assert _count(_actor(model, n=30)) == before  # n_agents does not size the network
    if model != "sl_mlp":
        critic = _critic(model)
        for n in (3, 30):
            obs, actions, alive = _inputs(n=n)
            assert critic(obs, actions, alive).shape == (B, n)
        assert _count(critic) == _count(_critic(model, n=30))


def test_fc_refuses_another_team_size():
    actor, critic = _actor("fc"), _critic("fc")
    assert _count(_actor("fc", n=6)) > _count(actor)
    obs, actions, alive = _inputs(n=N + 1)
    with pytest.raises(ValueError, match="exactly 5 agents"):
        actor(obs, alive)
    with pytest.raises(ValueError, match="exactly 5 agents"):
        critic(obs, actions, alive)


# ---------------------------------------------------------------------------- dead agents
@pytest.mark.parametrize("model", MODELS)
def test_dead_agents_do_not_change_living_actions(model):
    actor = _actor(model)
    obs, _, alive = _inputs()
    alive[0, 1] = alive[1, 3] = alive[2, 0] = False
    base = actor(obs, alive)
    other = obs.clone()
    other[~alive] = torch.randn(int((~alive).sum()), D) * 50
    moved = actor(other, alive)
    assert torch.equal(base[alive], moved[alive])
    low = torch.from_numpy(LOW).expand(int((~alive).sum()), A)
    assert torch.equal(base[~alive], low) and torch.equal(moved[~alive], low)  # dead: low, ignored
    if model not in ("ind", "sl_mlp"):  # the alive mask itself is information for the others
        assert not torch.equal(actor(obs, torch.ones_like(alive))[alive], base[alive])


@pytest.mark.parametrize("layer_norm", [False, True])
@pytest.mark.parametrize("model", CRITIC_MODELS)
def test_dead_agents_do_not_change_living_q(model, layer_norm):
    critic = _critic(model, layer_norm=layer_norm)
    obs, actions, alive = _inputs()
    alive[0, 1] = alive[1, 3] = alive[2, 0] = False
    base = critic(obs, actions, alive)
    obs2, actions2 = obs.clone(), actions.clone()
    obs2[~alive] = torch.randn(int((~alive).sum()), D) * 50
    actions2[~alive] = torch.from_numpy(HIGH)
    moved = critic(obs2, actions2, alive)
    assert torch.equal(base[alive], moved[alive])
    assert (base[~alive] == 0).all() and (moved[~alive] == 0).all()
    # and no gradient reaches a dead agent's action
    actions = actions.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(critic(obs, actions, alive).sum(), actions)
    assert (g[~alive] == 0).all() and (g[alive].abs().sum() > 0)


def _last_linear_bound(critic) -> float:
    """What |Q_i| cannot exceed when the critic's last linear layer reads a ReLU of a LayerNorm of h
    units: each normalised entry is at most sqrt(h) in size, so each input at most
    max|gain| sqrt(h) + max|bias|, and |Q| at most the sum of |weights| times that plus |bias|."""
    norm = [m for m in critic.modules() if isinstance(m, torch.nn.LayerNorm)][-1]
    last = [m for m in critic.modules() if isinstance(m, torch.nn.Linear)][-1]
    entry = norm.weight.abs().max() * norm.normalized_shape[0] ** 0.5 + norm.bias.abs().max()
    return float((last.weight.abs().sum(1).max() * entry + last.bias.abs().max()).detach())


@pytest.mark.parametrize("model", ["bicnet", "ind", "fc", "gmezo"])
def test_a_layer_normed_critic_bounds_q_whatever_the_input(model):
    normed, plain = _critic(model, layer_norm=True), _critic(model)
    assert any(isinstance(m, torch.nn.LayerNorm) for m in normed.modules())
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in plain.modules())
    with torch.no_grad():  # the gains and biases away from their initial 1 and 0, as after training
        for m in normed.modules():
            if isinstance(m, torch.nn.LayerNorm):
                m.weight.uniform_(0.5, 2.0), m.bias.uniform_(-1.0, 1.0)
    obs, actions, alive = _inputs(scale=1e6)  # far outside anything a replay holds
    bound = _last_linear_bound(normed)
    assert normed(obs, actions, alive).abs().max() <= bound
    if model == "fc":  # no recurrence's tanh in between: without the norm Q grows with the input
        assert plain(obs, actions, alive).abs().max() > 100 * bound


@pytest.mark.parametrize("model", CRITIC_MODELS)
def test_all_dead_rows_stay_finite(model):
    actor, critic = _actor(model), _critic(model)
    obs, actions, alive = _inputs()
    alive[1] = False
    a = actor(obs, alive)
    q = critic(obs, a, alive)
    assert torch.isfinite(a).all() and torch.isfinite(q).all()
    assert (q[1] == 0).all() and torch.equal(a[1], torch.from_numpy(LOW).expand(N, A))


# ---------------------------------------------------------------------------- heterogeneous teams
TYPES, DIMS = [0, 1, 0, 1], [3, 4, 3, 4]


@pytest.mark.parametrize("model", ["bicnet", "commnet", "ind", "gmezo"])
def test_heterogeneous_types_use_their_own_encoder_and_head(model):
    actor = _actor(model, n=4, type_ids=TYPES, action_dims=DIMS)
    assert len(actor.encoder.copies) == 2 and len(actor.head.copies) == 2
    obs, _, alive = _inputs(n=4)
    a = actor(obs, alive)
    assert (a[:, [0, 2], 3] == LOW[3]).all()  # beyond action_dims: low
    assert (a[:, [1, 3], 3] != LOW[3]).all()
    obs3, _, alive3 = _inputs(n=3)
    zeros = actor(obs3, alive3, type_ids=[0, 0, 0], action_dims=[4, 4, 4])  # a type-0-only team
    with torch.no_grad():
        for p in actor.encoder.copies[1].parameters():
            p.add_(torch.randn_like(p))
    assert torch.equal(actor(obs3, alive3, type_ids=[0, 0, 0], action_dims=[4, 4, 4]), zeros)
    changed = actor(obs, alive)
    assert not torch.equal(changed[:, [1, 3]], a[:, [1, 3]])  # the type-1 agents do use it
    # a change to the type-1 head reaches nobody else
    before = actor(obs, alive)
    with torch.no_grad():
        for p in actor.head.copies[1].parameters():
            p.add_(torch.randn_like(p))
    after = actor(obs, alive)
    if model == "gmezo":  # type-1 agents' actions feed the later agents' recurrence
        assert torch.equal(after[:, 0], before[:, 0]) and not torch.equal(after[:, 2], before[:, 2])
    else:
        assert torch.equal(after[:, [0, 2]], before[:, [0, 2]])
    assert not torch.equal(after[:, [1, 3]], before[:, [1, 3]])


@pytest.mark.parametrize("model", ["bicnet", "commnet", "ind", "gmezo"])
def test_heterogeneous_critic(model):
    critic = _critic(model, n=4, type_ids=TYPES, action_dims=DIMS)
    assert len(critic.encoder.copies) == 2 and len(critic.head.copies) == 2
    obs, actions, alive = _inputs(n=4)
    q = critic(obs, actions, alive)
    other = actions.clone()
    other[:, [0, 2], 3] = torch.from_numpy(HIGH)[3]  # an ignored entry of the type-0 agents
    assert torch.equal(critic(obs, other, alive), q)
    obs3, actions3, alive3 = _inputs(n=3)
    zeros = critic(obs3, actions3, alive3, type_ids=[0, 0, 0], action_dims=[4, 4, 4])  # a type-0-only team
    with torch.no_grad():
        for p in critic.encoder.copies[1].parameters():
            p.add_(torch.randn_like(p))
    assert torch.equal(critic(obs3, actions3, alive3, type_ids=[0, 0, 0], action_dims=[4, 4, 4]), zeros)
    assert not torch.equal(critic(obs, actions, alive)[:, [1, 3]], q[:, [1, 3]])


def test_team_layout_is_tied_to_its_size_unless_overridden():
    actor = _actor("bicnet", n=4, type_ids=TYPES)
    obs, _, alive = _inputs(n=3)
    with pytest.raises(ValueError, match="team of 4 agents"):
        actor(obs, alive)
    with pytest.raises(ValueError, match="type_ids must be 0..1"):
        actor(obs, alive, type_ids=[0, 2, 1])
    assert actor(obs, alive, type_ids=[1, 0, 1]).shape == (B, 3, A)


def test_trained_heterogeneous_weights_load_into_another_team():
    small = _actor("bicnet", n=4, type_ids=TYPES, action_dims=DIMS)
    big = make_actor("bicnet", D, LOW, HIGH, n_agents=8, type_ids=TYPES * 2, action_dims=DIMS * 2)
    big.load_state_dict(small.state_dict())
    obs, _, alive = _inputs(n=8)
    torch.testing.assert_close(big(obs, alive), small(obs, alive, type_ids=TYPES * 2, action_dims=DIMS * 2))


# ---------------------------------------------------------------------------- GMEZO noise
def test_gmezo_perturbation_changes_q_and_clear_restores_it():
    critic = _critic("gmezo")
    assert isinstance(critic, GMEZOCritic)
    obs, actions, alive = _inputs()
    q0 = critic(obs, actions, alive)
    u = critic.perturb(0.5, torch.Generator().manual_seed(3))
    assert len(u) == len(critic.last_layer_weights()) == 1
    torch.testing.assert_close(torch.sqrt(sum((d**2).sum() for d in u)), torch.tensor(1.0))
    q1 = critic(obs, actions, alive)
    assert not torch.allclose(q1, q0)
    assert torch.equal(critic(obs, actions, alive), q1)  # kept until the next call
    critic.perturb(0.5, torch.Generator().manual_seed(4))
    q2 = critic(obs, actions, alive)
    assert not torch.allclose(q2, q1)
    critic.perturb(0.5, torch.Generator().manual_seed(3))
    assert torch.equal(critic(obs, actions, alive), q1)  # the generator decides the direction
    critic.clear_perturbation()
    assert torch.equal(critic(obs, actions, alive), q0)
    # the noise is not a parameter and not in the state_dict
    assert not any("noise" in k for k in critic.state_dict())
    assert _count(critic) == _count(_critic("gmezo"))


def test_gmezo_perturbation_scale_and_zero_order_step():
    critic = _critic("gmezo", n=4, type_ids=TYPES)
    weights = [w.detach().clone() for w in critic.last_layer_weights()]
    u = critic.perturb(0.25)
    assert len(u) == 2
    for layer, w, d in zip(critic.noisy_layers(), weights, u, strict=True):
        torch.testing.assert_close(layer.noise, 0.25 * d)
        assert torch.equal(layer.weight, w)  # the parameters themselves are untouched
    obs, actions, alive = _inputs(n=4)
    copy_ = copy.deepcopy(critic)
    critic.clear_perturbation()
    with torch.no_grad():  # the documented zero-order step w += lr * advantage * u
        for w, d in zip(critic.last_layer_weights(), u, strict=True):
            w += 0.25 * d
    torch.testing.assert_close(critic(obs, actions, alive), copy_(obs, actions, alive))


# ---------------------------------------------------------------------------- RNN kinds, devices
@pytest.mark.parametrize("model", ["bicnet", "gmezo"])
def test_lstm_and_gru(model):
    gru, lstm = _actor(model, rnn="gru"), _actor(model, rnn="lstm")
    assert isinstance(gru.comm if model == "bicnet" else gru.cell, torch.nn.GRU | torch.nn.GRUCell)
    assert isinstance(lstm.comm if model == "bicnet" else lstm.cell, torch.nn.LSTM | torch.nn.LSTMCell)
    obs, actions, alive = _inputs()
    for rnn in ("gru", "lstm"):
        a = _actor(model, rnn=rnn)(obs, alive)
        q = _critic(model, rnn=rnn)(obs, a, alive)
        assert a.shape == (B, N, A) and q.shape == (B, N) and torch.isfinite(q).all()
    assert _count(lstm) > _count(gru)


@pytest.mark.parametrize("model", CRITIC_MODELS)
def test_to_cpu_keeps_outputs(model):
    actor, critic = _actor(model), _critic(model)
    obs, _, alive = _inputs()
    a = actor(obs, alive)
    q = critic(obs, a, alive)
    actor2, critic2 = actor.to("cpu"), critic.to(torch.device("cpu"))
    assert actor2.low.device.type == "cpu"
    assert torch.equal(actor2(obs, alive), a) and torch.equal(critic2(obs, a, alive), q)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("model", MODELS)
def test_cuda_matches_cpu(model, monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # compare float32 with float32
    actor = _actor(model, n=4, type_ids=TYPES, action_dims=DIMS)
    obs, _, alive = _inputs(n=4)
    alive[0, 1] = False
    a = actor(obs, alive)
    actor_gpu = copy.deepcopy(actor).to("cuda")
    assert actor_gpu.low.device.type == "cuda" and actor_gpu.meaningful.device.type == "cuda"
    a_gpu = actor_gpu(obs.cuda(), alive.cuda())
    assert a_gpu.device.type == "cuda"
    torch.testing.assert_close(a_gpu.cpu(), a, atol=1e-3, rtol=1e-3)
    if model != "fc":  # a per-call layout for another team, built on the device
        obs3, _, alive3 = _inputs(n=3)
        a3 = actor_gpu(obs3.cuda(), alive3.cuda(), type_ids=[0, 0, 1], action_dims=[3, 3, 4])
        assert a3.device.type == "cuda" and (a3[:, :2, 3] == LOW[3]).all()
    if model != "sl_mlp":
        critic = _critic(model, n=4, type_ids=TYPES, action_dims=DIMS)
        q = critic(obs, a, alive)
        critic_gpu = copy.deepcopy(critic).to("cuda")
        torch.testing.assert_close(critic_gpu(obs.cuda(), a.cuda(), alive.cuda()).cpu(), q, atol=1e-3, rtol=1e-3)
        if model == "gmezo":
            critic_gpu.perturb(0.1, torch.Generator(device="cuda").manual_seed(0))
            critic_gpu.perturb(0.1, torch.Generator().manual_seed(0))  # a CPU generator works too
            critic_gpu.clear_perturbation()


# ---------------------------------------------------------------------------- circular angle
ANGLE = np.array([False, True, False, False])  # the combat action's periodic entry


def test_a_periodic_entry_spans_two_turns_and_wraps_so_west_is_not_at_a_saturated_end():
    actor = _actor("bicnet", periodic=ANGLE)
    x = torch.zeros(1, 1, A)
    for pre, angle in ((0.0, 0.0), (np.log(3.0), 1.0), (-np.log(3.0), -1.0), (np.log(5 / 3), 0.5)):
        x[..., 1] = pre  # sigmoid 0.5 -> east (0); 0.75 / 0.25 -> west (the range's ends); 5/8 -> south (0.5)
        got = float(actor.squash(x)[0, 0, 1])
        assert min(abs(got - angle), 2 - abs(got - angle)) < 1e-5, (pre, got)  # +1 and -1 are one direction
    x = torch.linspace(-30, 30, 2001)[:, None, None].expand(-1, 1, A).contiguous()
    out = actor.squash(x)
    assert (out >= torch.from_numpy(LOW)).all() and (out <= torch.from_numpy(HIGH)).all()
    torch.testing.assert_close(out[..., [0, 2, 3]], torch.sigmoid(x[..., [0, 2, 3]]))  # the others: unchanged
    # the gradient at west is that of the sigmoid's steep middle, not of its flat tail
    west = torch.full((1, 1, A), float(np.log(3.0)), requires_grad=True)
    (g,) = torch.autograd.grad(actor.squash(west)[0, 0, 1], west)
    assert float(g[0, 0, 1]) > 0.7  # 2 (high - low) sigmoid'(x) = 4 * 3/16; a plain sigmoid at ±0.999: 0.002


@pytest.mark.parametrize("model", CRITIC_MODELS)
def test_critics_see_a_periodic_entry_as_cos_and_sin_so_both_ends_are_one_input(model):
    critic = _critic(model, periodic=ANGLE)
    assert critic.action_features == A + 1
    obs, actions, alive = _inputs()
    ends = actions.clone()
    ends[..., 1] = 1.0
    other = ends.clone()
    other[..., 1] = -1.0
    torch.testing.assert_close(critic(obs, ends, alive), critic(obs, other, alive), rtol=1e-5, atol=1e-5)
    features = critic.features(actions)
    torch.testing.assert_close(features[..., 1], torch.cos(torch.pi * actions[..., 1]))
    torch.testing.assert_close(features[..., A], torch.sin(torch.pi * actions[..., 1]))
    meaningful = torch.tensor([True, False, True, True])  # the angle means nothing: both its inputs are zero
    masked = critic.features(actions, meaningful.expand(B, N, A))
    assert (masked[..., 1] == 0).all() and (masked[..., A] == 0).all()


def test_gmezo_passes_on_the_previous_agents_angle_as_cos_and_sin():
    actor = _actor("gmezo", periodic=ANGLE)
    obs, _, alive = _inputs()
    out = actor(obs, alive)
    assert out.shape == (B, N, A) and actor.cell.input_size == actor.hidden + A + 1


def test_periodic_must_be_one_bool_per_action_entry():
    with pytest.raises(ValueError, match="periodic must be 4 bools"):
        _actor("bicnet", periodic=[True])
    assert _actor("bicnet", periodic=np.zeros(A, bool)).periodic is None  # no circular entry: the plain net
