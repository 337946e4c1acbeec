"""Traffic lights in closed loop: reactive agents stop before a red one on their path, go on
green, stop for yellow only where they can do so gently, and ignore a light of another lane; the
episode record counts the red lights the ego drove through, and the ego's planner stops at one."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from simulations import CAR_LENGTH, lane_log, lone_ego_rollout
from tpp.config import CostWeights, PlannerConfig
from tpp.maps.lanes import LaneMap
from tpp.metrics.rollout import episode_metrics, red_light_violations
from tpp.registry import make_planner
from tpp.sim.closed_loop import SimConfig, Simulation, rollout
from tpp.types import LightState, Rollout, SceneLog, State, TrafficLights

DT = 0.1
NUM_STEPS = 150
STOP_X = 40.0  # [m] the stop point, on the lane along +x


def _log(lights: TrafficLights, starts: list[tuple[float, float]]) -> SceneLog:
    """A straight lane along +x (lane 0) with a left turn starting at the stop point (lane 1),
    the ego standing 60 m off to the side, and one car per `(x, speed)` driving along the lane
    in the log at its speed."""
    arc = np.linspace(0, np.pi / 2, 20)
    lane_map = LaneMap.from_centerlines(
        [
            np.array([[-50.0, 0.0], [300.0, 0.0]]),
            np.stack([STOP_X + 15 * np.sin(arc), 15 - 15 * np.cos(arc)], axis=1),
        ],
        3.5,
    )
    ego = np.zeros((NUM_STEPS, 4))
    ego[:, State.Y] = 60.0
    return lane_log(ego, starts, lane_map, NUM_STEPS, DT, traffic_lights=lights)


def _lights(states: list[LightState], lane: int = 0) -> TrafficLights:
    row = np.array([int(s) for s in states], dtype=int)[None]
    return TrafficLights(np.array([[STOP_X, 0.0]]), np.array([lane]), row)


def _front_x(log: SceneLog) -> np.ndarray:
    """`(agents, steps)` each car's front [m] along +x over a reactive run (the ego standing)."""
    simulation = Simulation.create(
        log, SimConfig(duration=(NUM_STEPS - 1) * DT, spawn=0, start_step=0)
    )
    state = simulation.reset()
    fronts = [state.agents[:, State.X] + CAR_LENGTH / 2]
    for _ in range(simulation.num_steps):
        state = simulation.step(state, control=np.zeros(2))
        fronts.append(state.agents[:, State.X] + CAR_LENGTH / 2)
    return np.array(fronts).T


def test_an_agent_stops_before_a_red_light_and_goes_on_green() -> None:
    green_at = 80
    light = [LightState.RED] * green_at + [LightState.GREEN] * (NUM_STEPS - green_at)
    front = _front_x(_log(_lights(light), [(0.0, 10.0)]))[0]
    assert front[:green_at].max() <= STOP_X + 0.05  # never past the line while red
    assert front[green_at - 1] > STOP_X - 1.0  # waiting at it
    assert front[-1] > STOP_X + 20.0  # and gone once green


def test_the_same_agent_without_the_light_drives_through() -> None:
    """The light alone made it stop (and an unknown state stops no one)."""
    front = _front_x(_log(_lights([LightState.UNKNOWN] * NUM_STEPS), [(0.0, 10.0)]))[0]
    assert front[60] > STOP_X + 10.0


def test_yellow_stops_only_those_that_can_stop_gently() -> None:
    """Far back at 10 m/s (38 m to the line, 17 m to stop at 3 m/s^2): stops. Close at 15 m/s
    (8 m to the line, 38 m needed): goes through."""
    cars = [(0.0, 10.0), (30.0, 15.0)]
    front = _front_x(_log(_lights([LightState.YELLOW] * NUM_STEPS), cars))
    assert front[0].max() <= STOP_X + 0.05
    assert front[1, 30] > STOP_X + 20.0


def test_a_red_light_of_another_lane_stops_no_one_going_straight() -> None:
    """The red is the left turn's (lane 1), whose stop point the straight car passes over."""
    front = _front_x(_log(_lights([LightState.RED] * NUM_STEPS, lane=1), [(0.0, 10.0)]))[0]
    assert front[60] > STOP_X + 10.0


# ---------------------------------------------------------------- the red-light metric


def _rollout(lights: TrafficLights, y: float = 0.0, yaw: float = 0.0) -> Rollout:
    """The ego driving at 10 m/s along +x (or the way `yaw` says) from x = 20 for 3 s, its front
    reaching the stop point at step 18."""
    steps = 31
    ego = np.zeros((steps, 4))
    ego[:, State.X] = 20.0 + np.cos(yaw) * 10.0 * DT * np.arange(steps)
    ego[:, State.Y] = y
    ego[:, State.V] = 10.0
    ego[:, State.YAW] = yaw
    lane_map = _log(_lights([LightState.RED] * NUM_STEPS), []).lane_map
    seen = TrafficLights(lights.stop_point, lights.lane, lights.state[:, :steps])
    return lone_ego_rollout(ego, lane_map, DT, seen)


def test_red_light_violations_count_the_reds_driven_through() -> None:
    red, green = [LightState.RED] * NUM_STEPS, [LightState.GREEN] * NUM_STEPS
    turned_red = [LightState.GREEN] * 18 + [LightState.RED] * (NUM_STEPS - 18)
    assert episode_metrics(_rollout(_lights(red)))["red_light_violations"] == 1
    assert episode_metrics(_rollout(_lights(green)))["red_light_violations"] == 0
    assert red_light_violations(_rollout(_lights(turned_red))) == 1  # red as it crossed
    assert red_light_violations(_rollout(_lights(red, lane=-1))) == 1  # lane unknown
    assert red_light_violations(_rollout(_lights(red), y=4.0)) == 0  # the lane beside it
    assert red_light_violations(_rollout(_lights(red), yaw=np.pi)) == 0  # driving away from it
    two = TrafficLights(
        np.array([[STOP_X, 0.0], [STOP_X, 0.0]]),
        np.array([0, 1]),
        np.array([[int(LightState.RED)] * NUM_STEPS, [int(LightState.GREEN)] * NUM_STEPS]),
    )
    assert red_light_violations(_rollout(two)) == 1
    no_lights = replace(_rollout(_lights(red)), traffic_lights=None)
    assert episode_metrics(no_lights)["red_light_violations"] == 0


# ---------------------------------------------------------------- the ego's planner


def _ego_run(lights: TrafficLights, red_light_weight: float) -> Rollout:
    """The TPP planner driving the ego from x = 0 at 10 m/s along the lane for 6 s."""
    log = _log(lights, [])
    states = log.states.copy()
    states[0, :, State.X] = 10.0 * DT * np.arange(NUM_STEPS)
    states[0, :, State.Y] = 0.0
    states[0, :, State.V] = 10.0
    config = PlannerConfig(cost=replace(CostWeights(), red_light=red_light_weight))
    simulation = Simulation.create(
        replace(log, states=states), SimConfig(duration=6.0, spawn=0, start_step=0)
    )
    return rollout(simulation, make_planner("tpp", "kinematic", config))


def test_the_ego_stops_at_a_red_light_on_its_route() -> None:
    red = _lights([LightState.RED] * NUM_STEPS)
    stopped = _ego_run(red, CostWeights().red_light)
    front = stopped.ego[:, State.X] + stopped.ego_extent[0] / 2
    assert red_light_violations(stopped) == 0
    assert front.max() <= STOP_X + 0.5 and stopped.ego[-1, State.V] < 1.0
    assert red_light_violations(_ego_run(red, 0.0)) == 1  # the cost alone made it stop


def test_the_planning_scene_of_a_log_holds_its_lights_at_that_step() -> None:
    """`tpp plan` plans on `scene_at`: the lights as they are at the step it plans from."""
    from tpp.data.logs import scene_at

    lights = _lights([LightState.GREEN] * 30 + [LightState.RED] * (NUM_STEPS - 30))
    log = _log(lights, [(0.0, 8.0)])
    for step, state in ((10, LightState.GREEN), (40, LightState.RED)):
        scene = scene_at(log, step)
        assert scene.traffic_lights.state.tolist() == [[int(state)]]
    assert scene_at(replace(log, traffic_lights=None), 40).traffic_lights is None
