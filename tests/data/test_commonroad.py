"""The CommonRoad reader on scenarios written here with commonroad-io's own writer: time steps
other than 0.1 s, the ego listed among the obstacles, static obstacles and road users of every
kind, several planning problems, goal regions as the route's end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tpp.data.commonroad import LOG_DT, load_commonroad, resample_tracks
from tpp.data.sources import load_log
from tpp.eval.runner import EvalConfig, evaluate, read_records
from tpp.sim.closed_loop import SimConfig
from tpp.types import AgentType, LightState, State

pytest.importorskip("commonroad")

from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
from commonroad.common.util import Interval
from commonroad.geometry.shape import Circle, Rectangle
from commonroad.planning.goal import GoalRegion
from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
from commonroad.prediction.prediction import TrajectoryPrediction
from commonroad.scenario.lanelet import Lanelet, LaneletNetwork
from commonroad.scenario.obstacle import (
    DynamicObstacle,
    ObstacleType,
    StaticObstacle,
)
from commonroad.scenario.scenario import Scenario, ScenarioID, Tag
from commonroad.scenario.state import CustomState, InitialState
from commonroad.scenario.trajectory import Trajectory

LANE_WIDTH = 3.5  # [m]
EGO_START = (20.0, 0.0, 8.0, 0.0)  # x [m], y [m], speed [m/s], heading [rad]


def _initial(state, time_step: int = 0) -> InitialState:
    x, y, v, yaw = (float(value) for value in state)
    return InitialState(
        time_step=time_step,
        position=np.array([x, y]),
        orientation=yaw,
        velocity=v,
        yaw_rate=0.0,
        slip_angle=0.0,
        acceleration=0.0,
    )


def _lanelet(lanelet_id: int, x_from: float, x_to: float, successor=()) -> Lanelet:
    xs = np.linspace(x_from, x_to, 11)
    centre = np.stack([xs, np.zeros_like(xs)], axis=1)
    offset = np.array([0.0, LANE_WIDTH / 2])
    return Lanelet(centre + offset, centre, centre - offset, lanelet_id, successor=list(successor))


def _dynamic(obstacle_id: int, states: np.ndarray, first_step: int = 0, kind=ObstacleType.CAR):
    """A dynamic obstacle recorded at `states (T, 4)` from time step `first_step` on."""
    shape = Circle(0.4) if kind == ObstacleType.PEDESTRIAN else Rectangle(4.2, 1.9)
    later = [
        CustomState(
            time_step=first_step + k,
            position=np.array(state[:2], dtype=float),
            orientation=float(state[3]),
            velocity=float(state[2]),
        )
        for k, state in enumerate(states[1:], start=1)
    ]
    prediction = TrajectoryPrediction(Trajectory(first_step + 1, later), shape) if later else None
    return DynamicObstacle(obstacle_id, kind, shape, _initial(states[0], first_step), prediction)


def _problem(problem_id: int, start=EGO_START, *, goal_at=None, goal_lanelets=None):
    """A planning problem starting at `start`; its goal a 10 m box centred at `goal_at`, the
    lanelets `goal_lanelets`, or (neither) a time interval only."""
    if goal_lanelets is not None:
        goal = GoalRegion(
            [CustomState(time_step=Interval(0, 50), position=Rectangle(1.0, 1.0))],
            {0: list(goal_lanelets)},
        )
    elif goal_at is not None:
        box = Rectangle(10.0, LANE_WIDTH, center=np.asarray(goal_at, dtype=float))
        goal = GoalRegion([CustomState(time_step=Interval(0, 50), position=box)])
    else:
        goal = GoalRegion([CustomState(time_step=Interval(0, 50))])
    return PlanningProblem(problem_id, _initial(start), goal)


def _write(path: Path, dt: float, obstacles=(), problems=None, lanelets=None) -> Path:
    """A CommonRoad 2020a file at `path`: a straight road of lanelets 1 -> 2 -> 3 (x 0..300 m),
    or `lanelets` (a list, or a whole `LaneletNetwork` with its traffic lights)."""
    scenario = Scenario(dt, ScenarioID(country_id="ZAM", map_name="Built", map_id=1))
    lanelets = lanelets or [
        _lanelet(1, 0.0, 100.0, [2]),
        _lanelet(2, 100.0, 200.0, [3]),
        _lanelet(3, 200.0, 300.0),
    ]
    if not isinstance(lanelets, LaneletNetwork):
        lanelets = LaneletNetwork.create_from_lanelet_list(lanelets)
    scenario.add_objects(lanelets)
    for obstacle in obstacles:
        scenario.add_objects(obstacle)
    problems = [_problem(100, goal_at=(150.0, 0.0))] if problems is None else problems
    writer = CommonRoadFileWriter(
        scenario, PlanningProblemSet(list(problems)), "tpp", "tpp", "built", {Tag.SIMULATED}
    )
    with pytest.warns(UserWarning):  # "Lanelet 1 has no lanelet type": the default serves
        writer.write_to_file(str(path), OverwriteExistingFile.ALWAYS)
    return path


def _truth(times: np.ndarray, heading0: float) -> np.ndarray:
    """`(T, 4)` a car accelerating through a left curve from (10, -1), heading `heading0` [rad]."""
    speed = 10.0 + 1.0 * times
    heading = heading0 + 0.1 * times
    # the position integrated in closed form is messy: sample it finely and integrate numerically
    fine = np.linspace(0.0, times[-1], 40001)
    fine_speed, fine_heading = 10.0 + fine, heading0 + 0.1 * fine
    step = np.diff(fine, prepend=0.0)
    x = 10.0 + np.cumsum(fine_speed * np.cos(fine_heading) * step)
    y = -1.0 + np.cumsum(fine_speed * np.sin(fine_heading) * step)
    return np.stack([np.interp(times, fine, x), np.interp(times, fine, y), speed, heading], axis=1)


# ---------------------------------------------------------------- time steps


@pytest.mark.parametrize("dt", [0.04, 0.2])
def test_tracks_at_another_step_are_resampled_to_the_log_step(tmp_path: Path, dt: float) -> None:
    duration = 4.0  # [s]
    recorded = np.arange(round(duration / dt) + 1) * dt
    late = 3  # the second car appears at recorded step 3
    path = _write(
        tmp_path / "resampled.xml",
        dt,
        [
            _dynamic(10, _truth(recorded, 0.0)),
            _dynamic(11, _truth(recorded[late:], np.pi - 0.2), first_step=late),  # heading wraps
        ],
    )
    log = load_commonroad(path)
    assert log.dt == pytest.approx(LOG_DT)
    assert log.metadata["scenario_dt"] == pytest.approx(dt)
    assert log.num_steps == round(duration / LOG_DT) + 1
    times = np.arange(log.num_steps) * LOG_DT

    first = log.ids.index("10")
    assert log.valid[first].all()
    truth = _truth(times, 0.0)
    np.testing.assert_allclose(log.states[first, :, :2], truth[:, :2], atol=0.02)
    np.testing.assert_allclose(log.states[first, :, State.V], truth[:, State.V], atol=1e-3)
    np.testing.assert_allclose(log.states[first, :, State.YAW], truth[:, State.YAW], atol=1e-3)

    second = log.ids.index("11")
    appears = late * dt  # [s]; a new step is valid only where both recorded neighbours are
    np.testing.assert_array_equal(log.valid[second], times >= appears - 1e-9)
    seen = log.valid[second]
    truth = _truth(times[seen], np.pi - 0.2)
    np.testing.assert_allclose(log.states[second, seen, :2], truth[:, :2], atol=0.02)
    turned = np.angle(np.exp(1j * (log.states[second, seen, State.YAW] - truth[:, State.YAW])))
    np.testing.assert_allclose(turned, 0.0, atol=1e-3)

    ego = log.ego_index
    assert log.valid[ego].tolist() == [True] + [False] * (log.num_steps - 1)
    np.testing.assert_allclose(log.states[ego, 0], EGO_START)


def test_a_log_at_the_log_step_is_kept_as_recorded(tmp_path: Path) -> None:
    recorded = np.arange(31) * LOG_DT
    truth = _truth(recorded, 0.3)
    log = load_commonroad(_write(tmp_path / "same.xml", LOG_DT, [_dynamic(10, truth)]))
    np.testing.assert_allclose(log.states[log.ids.index("10")], truth, atol=1e-4)


def test_resampling_keeps_a_step_only_where_both_neighbours_are_valid() -> None:
    states = np.zeros((1, 5, 4))
    states[0, :, State.X] = [0.0, 1.0, 2.0, 3.0, 4.0]
    states[0, :, State.YAW] = [3.0, -3.0, -3.0, -3.0, -3.0]  # a turn across +-pi
    valid = np.array([[True, True, False, True, True]])
    out, ok = resample_tracks(states, valid, dt_from=0.2, dt_to=0.1)
    assert ok[0].tolist() == [True, True, True, False, False, False, True, True, True]
    np.testing.assert_allclose(out[0, ok[0], State.X], [0.0, 0.5, 1.0, 3.0, 3.5, 4.0])
    turn = 2 * np.pi - 6.0  # from 3 rad to -3 rad the short way, through pi
    assert out[0, 1, State.YAW] == pytest.approx(3.0 + turn / 2)
    assert not out[0, ~ok[0]].any()
    same, same_ok = resample_tracks(states, valid, 0.1, 0.1)
    assert same is states and same_ok is valid
    with pytest.raises(ValueError, match="positive"):
        resample_tracks(states, valid, 0.0, 0.1)


# ---------------------------------------------------------------- the ego among the obstacles


def test_the_obstacle_where_the_ego_starts_is_the_ego_and_is_dropped(tmp_path: Path) -> None:
    x, y, v, yaw = EGO_START
    drive = np.array([[x + 0.3 + v * t, y + 0.1, v, yaw + 0.1] for t in np.arange(20) * 0.1])
    wrong_heading = drive.copy()
    wrong_heading[:, State.YAW] = yaw + 0.5
    beside = drive + np.array([0.0, 0.8, 0.0, 0.0])
    path = _write(
        tmp_path / "ego_listed.xml",
        LOG_DT,
        [_dynamic(42, drive), _dynamic(43, wrong_heading), _dynamic(44, beside)],
    )
    log = load_commonroad(path)
    assert log.metadata["ego_obstacle_dropped"] == "42"
    assert "42" not in log.ids and {"43", "44"} <= set(log.ids)
    assert log.ids[log.ego_index] == "ego"
    np.testing.assert_allclose(log.extent[log.ego_index], (4.2, 1.9))  # the dropped one's shape
    plain = load_commonroad(_write(tmp_path / "plain.xml", LOG_DT, [_dynamic(43, wrong_heading)]))
    assert "ego_obstacle_dropped" not in plain.metadata
    np.testing.assert_allclose(plain.extent[plain.ego_index], (4.5, 2.0))


def test_the_episode_record_names_the_obstacle_dropped_as_the_ego(tmp_path: Path) -> None:
    x, y, v, yaw = EGO_START
    drive = np.array([[x + v * t, y, v, yaw] for t in np.arange(20) * 0.1])
    path = _write(tmp_path / "ego_listed.xml", LOG_DT, [_dynamic(42, drive)])
    config = EvalConfig(sim=SimConfig(duration=0.3, spawn=0))
    evaluate([str(path)], ["tpp"], "cv", tmp_path / "out", config)
    (record,) = read_records(tmp_path / "out" / "episodes.jsonl")
    assert "error" not in record, record.get("error")
    assert record["ego_obstacle_dropped"] == "42"


def test_sumo_refuses_a_scenario_at_another_step_before_it_starts(tmp_path: Path) -> None:
    from tpp.integrations.commonroad_sumo import run_sumo_episode

    path = _write(tmp_path / "fine_steps.xml", 0.04, [_dynamic(10, _truth(np.arange(5) * 0.04, 0))])
    with pytest.raises(ValueError, match=r"SUMO runs scenarios at 0\.1 s steps, not 0\.04 s"):
        run_sumo_episode(path, planner=None)


# ---------------------------------------------------------------- obstacle kinds


def test_static_obstacles_and_road_users_of_every_kind(tmp_path: Path) -> None:
    walk = np.array([[60.0, 5.0 - 1.2 * t, 1.2, -np.pi / 2] for t in np.arange(30) * 0.1])
    ride = np.array([[40.0 + 5.0 * t, 2.0, 5.0, 0.0] for t in np.arange(30) * 0.1])
    obstacles = [
        _dynamic(21, np.array([[80.0, 0.0, 10.0, 0.0]] * 30)),
        _dynamic(22, walk, kind=ObstacleType.PEDESTRIAN),
        _dynamic(23, ride, kind=ObstacleType.BICYCLE),
        StaticObstacle(
            24, ObstacleType.PARKED_VEHICLE, Rectangle(4.0, 1.8), _initial((50, 3, 2, 0))
        ),
        StaticObstacle(25, ObstacleType.CAR, Rectangle(4.4, 1.9), _initial((70, 3, 0, 0.1))),
        StaticObstacle(
            26, ObstacleType.ROAD_BOUNDARY, Rectangle(100.0, 0.5), _initial((50, 5, 0, 0))
        ),
    ]
    log = load_commonroad(_write(tmp_path / "kinds.xml", LOG_DT, obstacles))
    kinds = {name: AgentType(kind) for name, kind in zip(log.ids, log.kind)}
    assert kinds == {
        "21": AgentType.VEHICLE,
        "22": AgentType.PEDESTRIAN,
        "23": AgentType.CYCLIST,
        "24": AgentType.STATIC,
        "25": AgentType.STATIC,
        "ego": AgentType.VEHICLE,
    }  # the road boundary is the lane map's drivable area's edge, not an agent
    for name, place, extent in (
        ("24", (50.0, 3.0, 0.0, 0.0), (4.0, 1.8)),
        ("25", (70, 3, 0, 0.1), (4.4, 1.9)),
    ):
        track = log.ids.index(name)
        assert log.valid[track].all()
        np.testing.assert_allclose(log.states[track], np.broadcast_to(place, (log.num_steps, 4)))
        np.testing.assert_allclose(log.extent[track], extent)
    pedestrian = log.ids.index("22")
    np.testing.assert_allclose(log.extent[pedestrian], (0.8, 0.8))
    np.testing.assert_allclose(log.states[pedestrian, :, :2], walk[:, :2], atol=1e-4)


def test_a_scenario_without_a_problem_takes_the_longest_dynamic_track_as_the_ego(
    tmp_path: Path,
) -> None:
    obstacles = [
        StaticObstacle(
            4, ObstacleType.PARKED_VEHICLE, Rectangle(4.0, 1.8), _initial((50, 3, 0, 0))
        ),
        _dynamic(7, np.array([[30.0 + t, 0.0, 10.0, 0.0] for t in range(10)])),
        _dynamic(8, np.array([[30.0 + t, 0.0, 10.0, 0.0] for t in range(20)])),
    ]
    log = load_commonroad(_write(tmp_path / "no_problem.xml", LOG_DT, obstacles, problems=[]))
    assert log.ids[log.ego_index] == "8"
    only_static = _write(tmp_path / "static.xml", LOG_DT, obstacles[:1], problems=[])
    with pytest.raises(ValueError, match="no planning problem and no dynamic obstacle"):
        load_commonroad(only_static)


# ---------------------------------------------------------------- planning problems


def test_a_planning_problem_is_chosen_by_id_or_index(tmp_path: Path) -> None:
    second_start = (60.0, 0.0, 5.0, 0.0)
    path = _write(
        tmp_path / "two_problems.xml",
        LOG_DT,
        [_dynamic(10, np.array([[120.0, 0.0, 0.0, 0.0]] * 5))],
        [_problem(9, second_start, goal_at=(250.0, 0.0)), _problem(5, goal_at=(150.0, 0.0))],
    )

    def start_of(log) -> np.ndarray:
        return log.states[log.ego_index, 0]

    default = load_commonroad(path)
    assert default.metadata["planning_problem"] == 5
    np.testing.assert_allclose(start_of(default), EGO_START)
    np.testing.assert_allclose(default.goal, (150.0, 0.0))
    for which in (9, "9", 1):  # the id, as text, the index in id order
        log = load_commonroad(path, problem=which)
        assert log.metadata["planning_problem"] == 9
        np.testing.assert_allclose(start_of(log), second_start)
        np.testing.assert_allclose(log.goal, (250.0, 0.0))
    np.testing.assert_allclose(start_of(load_log(path, problem=9)), second_start)
    for unknown in (7, "seven", -1):
        with pytest.raises(ValueError, match=r"no planning problem .*the ids present are 5, 9"):
            load_commonroad(path, problem=unknown)


# ---------------------------------------------------------------- goal regions


def _route_length(route: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())


def test_goal_lanelets_end_the_route_at_the_far_end_of_the_region(tmp_path: Path) -> None:
    log = load_commonroad(
        _write(tmp_path / "goal_lanes.xml", LOG_DT, problems=[_problem(100, goal_lanelets=[2, 3])])
    )
    np.testing.assert_allclose(log.goal, (200.0, 0.0), atol=0.5)  # the region's centre
    np.testing.assert_allclose(log.route[0], EGO_START[:2], atol=1e-6)
    np.testing.assert_allclose(log.route[-1], (300.0, 0.0), atol=1e-6)
    near = load_commonroad(
        _write(tmp_path / "goal_lane.xml", LOG_DT, problems=[_problem(100, goal_lanelets=[2])])
    )
    np.testing.assert_allclose(near.route[-1], (200.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(near.goal, (150.0, 0.0), atol=0.5)


def test_a_goal_shape_sets_the_goal_and_the_route_reaches_past_it(tmp_path: Path) -> None:
    log = load_commonroad(_write(tmp_path / "goal_box.xml", LOG_DT))
    np.testing.assert_allclose(log.goal, (150.0, 0.0), atol=1e-6)
    assert np.abs(log.route[:, 1]).max() < 1e-6
    assert 150.0 < log.route[-1, 0] <= 200.0


def test_a_goal_without_a_position_follows_the_lanes_ahead(tmp_path: Path) -> None:
    log = load_commonroad(_write(tmp_path / "goal_time.xml", LOG_DT, problems=[_problem(100)]))
    np.testing.assert_allclose(log.route[0], EGO_START[:2], atol=1e-6)
    assert _route_length(log.route) >= 200.0
    np.testing.assert_allclose(log.goal, log.route[-1])


# ---------------------------------------------------------------- traffic lights

STOP_X = 40.0  # [m] the stop line of lanelet 1's light


def _signalled(path: Path, dt: float, red_seconds: float = 3.0) -> Path:
    """The straight road with a light on lanelet 1 (stop line across it at x = 40), red for
    `red_seconds` from the start and then green (for 100 s), and an inactive light on lanelet 2
    (no stop line: its end); a car recorded from x = 20 at 10 m/s, the ego standing at x = 250."""
    from commonroad.common.common_lanelet import LineMarking, StopLine
    from commonroad.scenario.traffic_light import (
        TrafficLight,
        TrafficLightCycle,
        TrafficLightCycleElement,
        TrafficLightState,
    )

    lanelets = [
        _lanelet(1, 0.0, 100.0, [2]),
        _lanelet(2, 100.0, 200.0, [3]),
        _lanelet(3, 200.0, 300.0),
    ]
    half = LANE_WIDTH / 2
    lanelets[0].stop_line = StopLine(
        np.array([STOP_X, half]), np.array([STOP_X, -half]), LineMarking.SOLID
    )
    network = LaneletNetwork.create_from_lanelet_list(lanelets)
    cycle = TrafficLightCycle(
        [
            TrafficLightCycleElement(TrafficLightState.RED, round(red_seconds / dt)),
            TrafficLightCycleElement(TrafficLightState.GREEN, round(100.0 / dt)),
        ]
    )
    network.add_traffic_light(TrafficLight(7, np.array([STOP_X, -3.0]), cycle), {1})
    inactive = TrafficLightCycle([TrafficLightCycleElement(TrafficLightState.RED, 10)])
    network.add_traffic_light(TrafficLight(8, np.array([200.0, -3.0]), inactive, active=False), {2})
    times = np.arange(round(8.0 / dt) + 1) * dt
    car = np.stack([20.0 + 10.0 * times, 0 * times, 10.0 + 0 * times, 0 * times], axis=1)
    return _write(
        path,
        dt,
        obstacles=[_dynamic(5, car)],
        problems=[_problem(100, start=(250.0, 0.0, 0.0, 0.0), goal_at=(280.0, 0.0))],
        lanelets=network,
    )


@pytest.mark.parametrize("dt", [0.1, 0.2])
def test_traffic_lights_are_read_per_log_step(tmp_path: Path, dt: float) -> None:
    log = load_commonroad(_signalled(tmp_path / "lights.xml", dt))
    lights = log.traffic_lights
    assert lights is not None and lights.num_lights == 2
    np.testing.assert_allclose(lights.stop_point, [[STOP_X, 0.0], [200.0, 0.0]], atol=1e-9)
    on = log.lane_map.project(np.array([[50.0, 0.0], [150.0, 0.0]])).lane
    assert lights.lane.tolist() == on.tolist()
    red, green, unknown = int(LightState.RED), int(LightState.GREEN), int(LightState.UNKNOWN)
    assert lights.state.shape == (2, log.num_steps) and log.num_steps == 81
    assert lights.state[0].tolist() == [red] * 30 + [green] * 51  # 3 s red at the log's 0.1 s
    assert lights.state[1].tolist() == [unknown] * 81


def test_a_reactive_agent_waits_at_a_commonroad_red_light_and_the_ego_cost_sees_it(
    tmp_path: Path,
) -> None:
    from dataclasses import replace

    from tpp.data.logs import scene_at
    from tpp.planner.cost import red_light_penalty
    from tpp.sim.closed_loop import Simulation

    log = load_commonroad(_signalled(tmp_path / "lights.xml", 0.1))
    car = log.ids.index("5")
    simulation = Simulation.create(log, SimConfig(duration=8.0, spawn=0, start_step=0))
    state = simulation.reset()
    row = int(np.flatnonzero(simulation.tracks == car)[0])
    front = [state.agents[row, State.X] + log.extent[car, 0] / 2]
    for _ in range(simulation.num_steps):
        state = simulation.step(state, control=np.zeros(2))
        front.append(state.agents[row, State.X] + log.extent[car, 0] / 2)
    front = np.array(front)
    assert front[:30].max() <= STOP_X + 0.05 and front[29] > STOP_X - 3.0  # waits at the line
    assert front[-1] > STOP_X + 20.0  # and goes on green
    # the car as the ego at step 0: driving on at 10 m/s for 2 s crosses the red light's line
    scene = scene_at(log, 0, ego_index=car)
    t = np.arange(1, 21) * 0.1
    drive = np.zeros((1, 20, 4))
    drive[0, :, State.X] = scene.ego.x + 10.0 * t
    drive[0, :, State.V] = 10.0
    assert red_light_penalty(scene, drive)[0] > 1.0  # 3.1 steps at or past the line
    turned = replace(scene, traffic_lights=log.traffic_lights.steps(30, 1))
    assert red_light_penalty(turned, drive)[0] == 0.0
