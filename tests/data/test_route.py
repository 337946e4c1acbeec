"""The ego's route from a log runs on past the end of the logged track, along the lanes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tpp.data.logs import ROUTE_AHEAD, ROUTE_JOIN, ego_route, extend_route, scene_at
from tpp.maps.lanes import LaneMap
from tpp.maps.polyline import arc_length, interpolate
from tpp.metrics.rollout import progress_along
from tpp.types import AgentType, SceneLog, State

RADIUS = 30.0  # [m] of the bend that follows the straight lane


def _bend_map() -> LaneMap:
    """A straight lane along +x from 0 to 20 m, then a quarter circle to the left (radius
    `RADIUS`), then 400 m straight on along +y: three lanes, each the successor of the one before."""
    straight = np.stack([np.linspace(0.0, 20.0, 21), np.zeros(21)], axis=1)
    angle = np.linspace(-np.pi / 2, 0.0, 40)
    bend = np.stack([20.0 + RADIUS * np.cos(angle), RADIUS + RADIUS * np.sin(angle)], axis=1)
    after = np.stack([np.full(81, 20.0 + RADIUS), np.linspace(RADIUS, RADIUS + 400.0, 81)], axis=1)
    return LaneMap.from_centerlines([straight, bend, after], 3.5, successors=[[1], [2], []])


def _log(lane_map: LaneMap | None, track_m: float, y: float = 0.0, speed: float = 10.0) -> SceneLog:
    """One ego track along +x at `y` [m], at `speed` [m/s] for `track_m` [m], then gone."""
    num_steps = 60
    steps = round(track_m / (speed * 0.1)) + 1
    states = np.zeros((1, num_steps, 4))
    states[0, :, State.X] = np.minimum(np.arange(num_steps), steps - 1) * speed * 0.1
    states[0, :, State.Y] = y
    states[0, :, State.V] = speed
    valid = np.zeros((1, num_steps), dtype=bool)
    valid[0, :steps] = True
    return SceneLog(
        states=states,
        valid=valid,
        extent=np.array([[4.5, 2.0]]),
        kind=np.array([AgentType.VEHICLE]),
        ids=("ego",),
        ego_index=0,
        lane_map=lane_map,
        goal=states[0, steps - 1, :2].copy(),
    )


def _along_lanes(lane_map: LaneMap, distance: float) -> np.ndarray:
    """`(num_points, 2)` positions driven `distance` [m] along the lanes from the map's start."""
    path = lane_map.path_from(0, 0.0, distance + 1.0)
    return interpolate(path, arc_length(path), np.linspace(0.0, distance, 81))[0]


def test_a_drive_past_the_logged_track_is_measured_whole() -> None:
    lane_map = _bend_map()
    route = ego_route(_log(lane_map, track_m=10.0), 0, 0)
    drive = _along_lanes(lane_map, 40.0)  # 10 m of straight, then 30 m into the bend
    assert progress_along(drive, route) == pytest.approx(40.0, abs=0.5)
    assert arc_length(route)[-1] >= 10.0 + ROUTE_AHEAD


def test_the_route_follows_the_bend_not_the_last_heading() -> None:
    lane_map = _bend_map()
    route = ego_route(_log(lane_map, track_m=10.0), 0, 0)
    on = lane_map.project(route[arc_length(route) > 10.0 + ROUTE_JOIN])
    assert on.distance.max() < 0.05  # on the centrelines past the join
    np.testing.assert_allclose(route[-1, 0], 20.0 + RADIUS, atol=1e-6)  # heading +y at the end


def test_without_a_map_the_route_goes_straight_on() -> None:
    route = ego_route(_log(None, track_m=10.0), 0, 0)
    np.testing.assert_allclose(route[-1], [10.0 + ROUTE_AHEAD, 0.0], atol=1e-6)
    drive = np.stack([np.linspace(0.0, 40.0, 41), np.zeros(41)], axis=1)
    assert progress_along(drive, route) == pytest.approx(40.0)


def test_the_route_is_continuous_where_the_log_ends() -> None:
    lane_map = _bend_map()
    route = ego_route(_log(lane_map, track_m=10.0, y=1.5), 0, 0)  # 1.5 m left of the centreline
    steps = np.linalg.norm(np.diff(route, axis=0), axis=1)
    assert steps.max() <= np.hypot(ROUTE_JOIN, 1.5) + 1e-6  # no jump: the join is the longest step
    heading = np.unwrap(np.arctan2(*np.diff(route, axis=0).T[::-1]))
    assert np.abs(np.diff(heading)).max() < 0.2  # [rad] and no sharp corner
    end = np.flatnonzero((route == [10.0, 1.5]).all(axis=1))
    assert len(end) == 1  # the logged end itself is on the route
    np.testing.assert_allclose(route[end[0] + 1], [10.0 + ROUTE_JOIN, 0.0], atol=1e-6)


def test_a_dead_end_goes_straight_on_for_the_rest() -> None:
    lane = np.stack([np.linspace(0.0, 50.0, 51), np.zeros(51)], axis=1)
    lane_map = LaneMap.from_centerlines([lane], 3.5)
    route = ego_route(_log(lane_map, track_m=10.0), 0, 0)
    np.testing.assert_allclose(route[-1], [10.0 + ROUTE_AHEAD, 0.0], atol=1e-6)


def test_the_straightest_successor_is_taken_at_a_fork() -> None:
    lane_map = _bend_map()
    straight = np.stack([np.linspace(20.0, 220.0, 41), np.zeros(41)], axis=1)
    centerlines = [*lane_map.centerlines, straight]
    forked = LaneMap.from_centerlines(centerlines, 3.5, successors=[[1, 3], [2], [], []])
    route = ego_route(_log(forked, track_m=10.0), 0, 0)
    assert np.abs(route[:, 1]).max() < 1e-6  # along +x, not into the bend


def test_a_stationary_ego_gets_a_route_along_the_lanes() -> None:
    """An ego with no logged future (its goal is where it stands) still gets a route
    that runs `ROUTE_AHEAD` on, so that what it drives in closed loop is measured."""
    lane_map = _bend_map()
    log = _log(lane_map, track_m=0.0)
    route = ego_route(log, 0, 0, log.goal)
    assert arc_length(route)[-1] >= ROUTE_AHEAD
    assert progress_along(_along_lanes(lane_map, 40.0), route) == pytest.approx(40.0, abs=0.5)


def test_a_stated_route_is_followed_then_runs_on_and_the_goal_stays() -> None:
    lane_map = _bend_map()
    stated = np.array([[0.0, 0.0], [5.0, 0.0], [15.0, 0.0]])  # a goal region's route, say
    log = replace(_log(lane_map, track_m=10.0), route=stated, goal=np.array([15.0, 0.0]))
    route = ego_route(log, 0, 0)
    np.testing.assert_array_equal(route[:3], stated)
    assert arc_length(route)[-1] >= 15.0 + ROUTE_AHEAD
    assert progress_along(_along_lanes(lane_map, 40.0), route) == pytest.approx(40.0, abs=0.5)
    np.testing.assert_array_equal(scene_at(log, 0).goal, [15.0, 0.0])


def test_extend_route_leaves_a_long_enough_path_alone() -> None:
    path = np.array([[0.0, 0.0], [5.0, 0.0]])
    np.testing.assert_array_equal(extend_route(path, None, length=0.0), path)
