"""Crosswalks: the ego's cost makes a crosswalk a pedestrian is on or about to step onto a stop
line, and the ego's planner stops before one in closed loop."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from tpp.config import CostWeights, PlannerConfig
from tpp.maps.lanes import LaneMap
from tpp.planner.cost import crosswalk_penalty
from tpp.registry import make_planner
from tpp.sim.closed_loop import SimConfig, Simulation, rollout
from tpp.types import Agents, AgentType, EgoState, Rollout, Scene, SceneLog, State

DT = 0.1
NUM_STEPS = 100
CROSSWALK_X = 40.0  # [m] where the crosswalk starts along the lane (it is 3 m wide)
CROSSWALK = np.array(
    [[CROSSWALK_X, -5.0], [CROSSWALK_X + 3.0, -5.0], [CROSSWALK_X + 3.0, 5.0], [CROSSWALK_X, 5.0]]
)
WALKER = (41.5, -3.5)  # on the crosswalk's end, on the pavement beside the lane


def _lane_map() -> LaneMap:
    return LaneMap.from_centerlines(
        [np.array([[-50.0, 0.0], [300.0, 0.0]])], 3.5, crosswalks=[CROSSWALK]
    )


def _walkers(*positions: tuple[float, float]) -> Agents:
    states = np.zeros((len(positions), 1, 4))
    states[:, 0, :2] = positions if positions else np.zeros((0, 2))
    return Agents(
        states=states,
        valid=np.ones((len(positions), 1), bool),
        extent=np.full((len(positions), 2), 0.7),
        kind=np.full(len(positions), int(AgentType.PEDESTRIAN)),
    )


def _scene(agents: Agents, x: float = 20.0) -> Scene:
    return Scene(ego=EgoState(x, 0.0, 10.0, 0.0), agents=agents, lane_map=_lane_map())


def _drives() -> np.ndarray:
    """Two nodes' states `(2, 30, 4)` from x = 20: at 10 m/s on (its front on the crosswalk
    after 1.8 s), and braking to stand at x = 30."""
    t = np.arange(1, 31) * DT
    states = np.zeros((2, 30, 4))
    states[0, :, State.X] = 20.0 + 10.0 * t
    states[0, :, State.V] = 10.0
    brake = np.minimum(t, 2.0)
    states[1, :, State.X] = 20.0 + 10.0 * brake - 2.5 * brake**2
    states[1, :, State.V] = 10.0 - 5.0 * brake
    return states


def test_a_crosswalk_with_a_pedestrian_at_it_is_a_stop_line() -> None:
    penalty = crosswalk_penalty(_scene(_walkers(WALKER)), _drives())
    assert penalty.tolist() == [13.25, 0.0]  # 1 a step from its edge on (0.25 on the ramp)
    assert crosswalk_penalty(_scene(_walkers((41.5, -7.0))), _drives()).tolist() == [0, 0]
    assert crosswalk_penalty(_scene(_walkers()), _drives()).tolist() == [0, 0]
    cars = replace(_walkers(WALKER), kind=np.array([int(AgentType.VEHICLE)]))
    assert crosswalk_penalty(_scene(cars), _drives()).tolist() == [0, 0]
    away = replace(_scene(_walkers(WALKER)), ego=EgoState(20.0, 0.0, 10.0, np.pi / 2))
    assert crosswalk_penalty(away, _drives()).tolist() == [0, 0]  # its path does not cross it
    on_it = _scene(_walkers(WALKER), x=CROSSWALK_X - 1.0)  # the ego's front on it now
    assert crosswalk_penalty(on_it, _drives() + np.array([21.0, 0, 0, 0])).tolist() == [0, 0]


def _ego_run(weight: float) -> Rollout:
    """The TPP planner driving the ego from x = 0 at 10 m/s along the lane for 6 s, a pedestrian
    standing at the crosswalk's end."""
    t = np.arange(NUM_STEPS) * DT
    states = np.zeros((2, NUM_STEPS, 4))
    states[0, :, State.X] = 10.0 * t
    states[0, :, State.V] = 10.0
    states[1, :, :2] = WALKER
    log = SceneLog(
        states=states,
        valid=np.ones((2, NUM_STEPS), bool),
        extent=np.array([[4.5, 2.0], [0.7, 0.7]]),
        kind=np.array([int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN)]),
        ids=("ego", "walker"),
        ego_index=0,
        lane_map=_lane_map(),
        dt=DT,
    )
    config = PlannerConfig(cost=replace(CostWeights(), crosswalk=weight))
    simulation = Simulation.create(log, SimConfig(duration=6.0, spawn=0, start_step=0))
    return rollout(simulation, make_planner("tpp", "kinematic", config))


def test_the_ego_stops_before_a_crosswalk_a_pedestrian_is_at() -> None:
    stopped = _ego_run(CostWeights().crosswalk)
    front = stopped.ego[:, State.X] + stopped.ego_extent[0] / 2
    assert front.max() <= CROSSWALK_X + 0.5 and stopped.ego[-1, State.V] < 1.0
    driven = _ego_run(0.0)  # the cost alone made it stop: the pedestrian is off its lane
    assert (driven.ego[:, State.X] + driven.ego_extent[0] / 2).max() > CROSSWALK_X + 10.0
