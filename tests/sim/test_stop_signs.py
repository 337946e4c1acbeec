"""Stop signs in closed loop: reactive agents stand at one on their path for `STOP_SIGN_WAIT`, then
go on; the ego's planner stops at one and then goes on; the episode record counts the signs the
ego drove through without stopping."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from simulations import CAR_LENGTH, lane_log, lone_ego_rollout
from tpp.config import CostWeights, PlannerConfig
from tpp.eval.report import summarize
from tpp.maps.lanes import LaneMap
from tpp.metrics.rollout import episode_metrics, stop_sign_violations
from tpp.registry import make_planner
from tpp.sim.closed_loop import STOP_SIGN_WAIT, SimConfig, Simulation, rollout
from tpp.types import (
    STOP_SIGN_SPEED,
    LightState,
    Rollout,
    SceneLog,
    State,
    TrafficLights,
)

DT = 0.1
NUM_STEPS = 150
STOP_X = 40.0  # [m] the sign's stop point, on the lane along +x


def _lane_map() -> LaneMap:
    return LaneMap.from_centerlines([np.array([[-50.0, 0.0], [300.0, 0.0]])], 3.5)


def _sign(lane: int = 0, y: float = 0.0) -> TrafficLights:
    return TrafficLights(
        np.array([[STOP_X, y]]), np.array([lane]), np.full((1, NUM_STEPS), int(LightState.STOP))
    )


def _log(lights: TrafficLights | None, cars: list[tuple[float, float]], ego_y=60.0) -> SceneLog:
    """The ego standing `ego_y` off the lane (or driving it at 10 m/s from x = 0 when 0), one car
    per `(x, speed)` along the lane."""
    ego = np.zeros((NUM_STEPS, 4))
    ego[:, State.Y] = ego_y
    if ego_y == 0.0:
        ego[:, State.X] = 10.0 * np.arange(NUM_STEPS) * DT
        ego[:, State.V] = 10.0
    return lane_log(ego, cars, _lane_map(), NUM_STEPS, DT, traffic_lights=lights)


def _agent_run(log: SceneLog) -> tuple[np.ndarray, np.ndarray]:
    """`(agents, steps)` each car's front [m] along +x and speed over a reactive run."""
    simulation = Simulation.create(
        log, SimConfig(duration=(NUM_STEPS - 1) * DT, spawn=0, start_step=0)
    )
    state = simulation.reset()
    fronts, speeds = [state.agents[:, State.X] + CAR_LENGTH / 2], [state.agents[:, State.V]]
    for _ in range(simulation.num_steps):
        state = simulation.step(state, control=np.zeros(2))
        fronts.append(state.agents[:, State.X] + CAR_LENGTH / 2)
        speeds.append(state.agents[:, State.V])
    return np.array(fronts).T, np.array(speeds).T


def test_an_agent_stands_at_a_stop_sign_then_goes_on() -> None:
    front, speed = _agent_run(_log(_sign(), [(0.0, 10.0)]))
    front, speed = front[0], speed[0]
    past = int(np.argmax(front > STOP_X + 0.05))
    assert past > 0 and front[-1] > STOP_X + 20.0  # it does go on
    standing = (speed[:past] < STOP_SIGN_SPEED) & (front[:past] > STOP_X - 3.0)
    assert standing.sum() * DT >= STOP_SIGN_WAIT - 1e-9  # stood at the line for the wait first
    assert speed[:past].min() < STOP_SIGN_SPEED / 2


def test_a_stop_sign_of_the_lane_beside_stops_no_one() -> None:
    front, _ = _agent_run(_log(_sign(lane=-1, y=4.0), [(0.0, 10.0)]))
    assert front[0, 60] > STOP_X + 10.0


def test_the_agents_wait_once_each_at_the_sign() -> None:
    """Two cars queued: the second stands behind the first, then stands at the line itself."""
    front, speed = _agent_run(_log(_sign(), [(10.0, 8.0), (0.0, 8.0)]))
    for car in (0, 1):
        past = int(np.argmax(front[car] > STOP_X + 0.05))
        assert past > 0
        stood = (speed[car, :past] < STOP_SIGN_SPEED) & (front[car, :past] > STOP_X - 3.0)
        assert stood.sum() * DT >= STOP_SIGN_WAIT - 1e-9


# ---------------------------------------------------------------- the metric


def _rollout(lights: TrafficLights | None, speed: np.ndarray, y: float = 0.0) -> Rollout:
    """The ego along +x at the given speed per step, its front starting at x = 30."""
    steps = len(speed)
    ego = np.zeros((steps, 4))
    ego[:, State.X] = 28.0 + np.concatenate([[0.0], np.cumsum(speed[:-1] * DT)])
    ego[:, State.Y] = y
    ego[:, State.V] = speed
    lights = None if lights is None else lights.steps(0, steps)
    return lone_ego_rollout(ego, _lane_map(), DT, lights)


def test_stop_sign_violations_count_the_signs_run_without_stopping() -> None:
    through = np.full(31, 10.0)  # front at the line at step 10, never slower than 10 m/s
    assert episode_metrics(_rollout(_sign(), through))["stop_sign_violations"] == 1
    # 5 m/s to the line (front 30 -> 38.5 m in 17 steps), 0.3 m/s for 10 steps, then on
    stopped = np.concatenate([np.full(17, 5.0), np.full(10, 0.3), np.full(20, 5.0)])
    record = _rollout(_sign(), stopped)
    assert stop_sign_violations(record) == 0
    assert (record.ego[:, State.X] + 2.0).max() > STOP_X + 5.0  # it did cross the line
    slowed_far = np.concatenate([np.full(3, 5.0), np.full(10, 0.3), np.full(30, 5.0)])
    assert stop_sign_violations(_rollout(_sign(), slowed_far)) == 1  # 8 m before: too far
    assert stop_sign_violations(_rollout(_sign(lane=-1, y=4.0), through, y=0.0)) == 0
    assert stop_sign_violations(_rollout(None, through)) == 0
    red = TrafficLights(np.array([[STOP_X, 0.0]]), np.array([0]), np.ones((1, NUM_STEPS)))
    assert stop_sign_violations(_rollout(red, through)) == 0  # a red light is not a sign
    assert episode_metrics(_rollout(red, through))["red_light_violations"] == 1


def test_the_eval_summary_sums_stop_sign_violations() -> None:
    base = episode_metrics(_rollout(_sign(), np.full(31, 10.0)))
    rows = [
        {**base, "planner": "tpp", "plan_ms": [1.0]},
        {**base, "planner": "tpp", "plan_ms": [1.0]},
        {**{k: v for k, v in base.items() if k != "stop_sign_violations"}, "planner": "tpp"},
    ]
    rows[2]["plan_ms"] = [1.0]
    assert summarize(rows)["tpp"]["stop_sign_violations"] == 2


# ---------------------------------------------------------------- the ego's planner


def _ego_run(weight: float, duration: float = 10.0) -> Rollout:
    config = PlannerConfig(cost=replace(CostWeights(), stop_sign=weight))
    simulation = Simulation.create(
        _log(_sign(), [], ego_y=0.0), SimConfig(duration=duration, spawn=0, start_step=0)
    )
    return rollout(simulation, make_planner("tpp", "kinematic", config))


def test_the_ego_stops_at_a_stop_sign_then_goes_on() -> None:
    run = _ego_run(CostWeights().stop_sign)
    front = run.ego[:, State.X] + run.ego_extent[0] / 2
    assert stop_sign_violations(run) == 0
    assert front[-1] > STOP_X + 5.0  # and went on
    assert stop_sign_violations(_ego_run(0.0, 6.0)) == 1  # the cost alone made it stop


def test_the_planner_sees_a_sign_the_ego_stopped_at_as_green() -> None:
    simulation = Simulation.create(
        _log(_sign(), [], ego_y=0.0), SimConfig(duration=5.0, spawn=0, start_step=0)
    )
    state = simulation.reset()
    assert simulation.observe(state).traffic_lights.state.tolist() == [[int(LightState.STOP)]]
    ego = np.array([STOP_X - 2.25 - 1.0, 0.0, 0.2, 0.0])  # front 1 m before the line, 0.2 m/s
    state = simulation.step(replace(state, ego=ego), control=np.zeros(2))
    assert state.ego_stopped.tolist() == [True]
    assert simulation.observe(state).traffic_lights.state.tolist() == [[int(LightState.GREEN)]]
