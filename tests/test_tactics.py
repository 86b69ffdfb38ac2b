"""combat.tactics: the tactic metrics of Figures 6-10 on the real simulator, where the answer is known
(scripted policies, units placed by hand), and their place in the evaluations (the same win rate as
evaluate_policy's, MLflow's tactics/, the serial trainer's evaluations)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bicnet import config as cfgmod
from bicnet.agent import build_env, build_policy
from bicnet.evaluation import evaluate_policy, evaluate_with_tactics, play_with_tactics
from combat import policies
from combat import scenarios as sc
from combat.engine import LOAD, MOVE, NOOP, UNLOAD, Commands
from combat.env import CombatEnv
from combat.tactics import COLLISION_PX, METRICS, UNDER_ATTACK_FRAMES, TacticsMeter

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def scenario(ours, enemy, width=640, height=640) -> sc.Scenario:
    """A combat of single units placed at (x, y) without jitter."""
    lines = ['name = "t"', "[map]", f"width = {width}", f"height = {height}"]
    for side, units in (("ours", ours), ("enemy", enemy)):
        for kind, x, y in units:
            lines += [f"[[{side}.groups]]", f'unit = "{kind}"', "count = 1", f"x = {x}", f"y = {y}", "jitter = 0"]
    return sc.parse("\n".join(lines))


# ---------------------------------------------------------------------- Fig. 6: collisions
@pytest.mark.parametrize("overlap, expected", [(COLLISION_PX + 4, 1.0), (COLLISION_PX / 2, 0.0), (-3.0, 0.0)])
def test_two_marines_placed_overlapping_are_one_collision(overlap, expected):
    env = CombatEnv(scenario([("marine", 100, 300), ("marine", 100, 400)], [("marine", 600, 600)]), 1)
    c = env.combat
    touch = 2 * c.table.radius[0]  # the engine pushes two Marines apart under this centre distance
    c.pos[0, 1] = c.pos[0, 0] + [0, touch - overlap]
    meter = TacticsMeter(c)
    meter.before_step()
    c.advance(0)  # no frame: the meter sees the units where they were placed
    meter.after_step(np.array([True]))
    assert meter.result()["collisions"] == expected == meter.result()["collision_rate"]


def test_marines_walking_into_each_other_collide_and_marines_walking_apart_do_not():
    def collisions(targets) -> float:
        env = CombatEnv(scenario([("marine", 100, 280), ("marine", 100, 360)], [("marine", 600, 600)]), 1,
                        max_steps=12, enemy_policy="hold")
        meter = TacticsMeter.for_env(env)
        for _ in range(12):
            cmd = Commands.noop(1, 3)
            cmd.order[0, :2] = MOVE
            cmd.point[0, :2] = targets
            meter.before_step()
            meter.after_step(env.step_commands(cmd).done)
        return meter.result()["collisions"]

    assert collisions([(100, 320), (100, 320)]) >= 3  # the same point: they press into each other
    assert collisions([(100, 200), (100, 440)]) == 0
    assert play_with_tactics("3w_vs_3mu", "closest", 2)[1]["collisions"] is None  # Wraiths fly: no ground pairs


# ---------------------------------------------------------------------- Fig. 7: hit and run
def test_hit_and_run_moves_away_while_cooling_and_closest_does_not():
    kiting = play_with_tactics("3m_vs_1zl", "hit_and_run", 6)[1]
    standing = play_with_tactics("3m_vs_1zl", "closest", 6)[1]
    assert kiting["hit_and_run"] > 0.9
    assert standing["hit_and_run"] < 0.05
    assert kiting["loads"] is None and kiting["rescue_share"] is None  # no transports: not 0


# ---------------------------------------------------------------------- Fig. 9: focus fire, overkill
def test_weakest_focuses_its_volleys_on_fewer_enemies_than_closest():
    focused = play_with_tactics("15m_vs_16m", "weakest", 4)[1]["focus_targets"]
    spread = play_with_tactics("15m_vs_16m", "closest", 4)[1]["focus_targets"]
    assert 1.0 <= focused < 2.0 < spread


@pytest.mark.parametrize("auto_reset", [True, False])
def test_three_shots_at_a_marine_with_one_hit_point_overkill_17_of_18(auto_reset):
    # Three Marines (6 damage a shot) in range of an enemy Marine left at 1 hp, all ready: the three shots
    # land in one frame and 17 of their 18 damage is wasted. With auto_reset the env resets the combat
    # inside the step that ends it: the meter must still see how it ended.
    env = CombatEnv(scenario([("marine", 100, 300), ("marine", 100, 320), ("marine", 100, 340)],
                             [("marine", 200, 320)]), 1, auto_reset=auto_reset)
    env.combat.hp[0, 3] = 1.0
    meter = TacticsMeter.for_env(env)
    meter.before_step()
    step = env.step_policy("closest")
    meter.after_step(step.done)
    assert step.won[0] and meter.episodes == 1
    result = meter.result()
    assert result["overkill"] == pytest.approx(17 / 18)
    assert result["focus_targets"] == 1.0


# ---------------------------------------------------------------------- Fig. 10: transports
def play_transports(dropship_orders, tanks: str = "closest", steps: int = 400) -> dict:
    """2ds_2t_vs_1u: the Tanks play the script ``tanks``, each Dropship (units 0, 1) does what
    ``dropship_orders(combat, ship, tank)`` says for its Tank (units 2, 3) (NOOP: keeps its order); the metrics."""
    env = CombatEnv("2ds_2t_vs_1u", 2, seed=3, max_steps=steps, auto_reset=False)
    c = env.combat
    meter = TacticsMeter.for_env(env)
    for _ in range(steps):
        cmd = policies.get(tanks)(c, 0)
        for ship, tank in ((0, 2), (1, 3)):
            cmd.order[:, ship], cmd.target[:, ship] = dropship_orders(c, ship, tank), tank
        meter.before_step()
        step = env.step_commands(cmd)
        meter.after_step(step.done)
        if env.finished.all():
            break
    assert meter.episodes == 2
    return meter.result()


def test_a_dropship_that_carries_its_tank_away_when_it_is_hit_counts_loads_rescues_and_unloads():
    def rescue(c, ship, tank):
        hit = c.on_map[:, tank] & (c.since_hit[:, tank] < UNDER_ATTACK_FRAMES // 2) & (c.order[:, ship] != LOAD)
        carried_long = (c.carrier[:, tank] == ship) & (c.since_hit[:, tank] > 120)
        return np.where(hit, LOAD, np.where(carried_long, UNLOAD, NOOP))

    result = play_transports(rescue)
    assert result["loads"] >= 1 and result["unloads"] >= 1
    assert result["rescue_share"] == 1.0  # it only ever loads a Tank that is being hit


def test_a_dropship_that_loads_its_tank_at_once_loads_it_once_and_rescues_nothing():
    result = play_transports(lambda c, ship, tank: np.where(c.carrier[:, tank] < 0, LOAD, NOOP), "hold", steps=60)
    assert result["loads"] == 2.0 and result["unloads"] == 0.0  # both Tanks, in both combats
    assert result["rescue_share"] == 0.0


# ---------------------------------------------------------------------- the evaluations
class Attacking:
    """A BiCNet actor (its cost), then attack the enemy nearest to a point 320 px east: it wins some games."""

    def __init__(self, cfg):
        torch.manual_seed(0)
        self.policy = build_policy(cfg, build_env(cfg, 1, seed=0, stochastic_attack=False))

    def act(self, obs, alive):
        actions = self.policy.act(obs, alive)
        actions[..., 0], actions[..., 1], actions[..., 2] = 1.0, 0.0, 1.0
        return actions


def test_evaluate_with_tactics_has_the_win_rate_of_evaluate_policy():
    cfg = cfgmod.TrainConfig(scenario="5m_vs_5m", hidden=16)
    policy = Attacking(cfg)
    episodes = 104  # more than a batch of 100: slots that finish play the last 4
    win, tactics = evaluate_with_tactics(policy, cfg, episodes, seed=7)
    # exact: one episode loop (_evaluate) plays both, the meter only reads: the same computation twice
    assert win == evaluate_policy(policy, cfg, episodes, seed=7)
    assert 0 < win < 1  # a win rate that could differ
    assert set(tactics) == set(METRICS) and tactics["overkill"] is not None and tactics["loads"] is None


@pytest.mark.slow(5)
def test_the_evaluator_logs_the_tactics_to_mlflow(tmp_path, redis_server, mlflow_uri):
    from mlflow.tracking import MlflowClient

    from control import coordination as co
    from learner.evaluator import Evaluator
    from learner.tracking import Tracker

    cfg = cfgmod.from_dict({"scenario": "3m_vs_1zl", "hidden": 16, "eval_episodes": 3, "max_steps": 60,
                            "run_dir": str(tmp_path / "run")})
    tracker = Tracker(mlflow_uri)
    run_id = tracker.start(params={}, name="tactics")
    evaluator = Evaluator(cfg, co.Coordinator(redis_server.url), tmp_path / "eval", gif=False, tracker=tracker)
    weights = co.weights_message(evaluator.policy.network, version=0, model=cfg.model)
    result = evaluator.evaluate(weights, env_steps=640)
    assert result["win_rate"] == evaluate_policy(evaluator.policy, evaluator.cfg, 3)  # the same games, same loop
    logged = MlflowClient(mlflow_uri).get_run(run_id).data.metrics
    tactics = {k.removeprefix("tactics/"): v for k, v in logged.items() if k.startswith("tactics/")}
    assert tactics == {k: v for k, v in result["tactics"].items() if v is not None}
    assert "collisions" in tactics and "loads" not in tactics  # no transports: nothing logged


def test_the_serial_trainers_evaluations_hold_the_tactics(tmp_path):
    from experiments.train import SerialTrainer, _evaluate

    cfg = cfgmod.from_dict({"scenario": "3m_vs_1sz", "num_envs": 2, "hidden": 16, "max_steps": 30,
                            "eval_episodes": 3, "run_dir": str(tmp_path)})
    trainer = SerialTrainer(cfg)
    entry = _evaluate(trainer, tmp_path)
    assert entry["win_rate"] == evaluate_policy(trainer.learner.delivered, cfg, 3)  # the same policy, games, loop
    assert set(entry["tactics"]) == set(METRICS) and entry["tactics"]["hit_and_run"] is not None
