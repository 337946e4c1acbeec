"""The wrong-way cost: speed against the lane the ego is in, counted as the score counts it."""

from __future__ import annotations

import numpy as np

from tpp.maps import LaneMap
from tpp.metrics.score import wrong_way_distances
from tpp.planner.cost import against_lane_speed

WIDTH = 3.5  # [m]


def two_way_road() -> LaneMap:
    """An eastbound lane at y = 0 and a westbound one at y = WIDTH."""
    east = np.array([[0.0, 0.0], [200.0, 0.0]])
    west = np.array([[200.0, WIDTH], [0.0, WIDTH]])
    return LaneMap.from_centerlines([east, west], WIDTH)


def speeds_against(lane_map: LaneMap, states: np.ndarray) -> np.ndarray:
    own = lane_map.project(states[:, :2], states[:, 3])
    return against_lane_speed(lane_map, states, own)


def test_speed_against_the_lane_one_is_in():
    lane_map = two_way_road()
    states = np.array(
        [
            [50.0, 0.0, 10.0, 0.0],  # east in the eastbound lane
            [50.0, WIDTH, 10.0, 0.0],  # east in the westbound lane: against it at 10 m/s
            [50.0, WIDTH, 10.0, np.pi],  # west in the westbound lane
            [50.0, 0.0, 6.0, np.pi],  # west in the eastbound lane
            [50.0, WIDTH, 8.0, np.radians(60.0)],  # 120 degrees off: half its speed against
            [50.0, WIDTH, 8.0, np.radians(120.0)],  # 60 degrees off: not against it
            [50.0, 20.0, 10.0, 0.0],  # off every lane
            [50.0, 0.4 * WIDTH, 10.0, 0.0],  # still within its own lane
        ]
    )
    expected = [0.0, 10.0, 0.0, 6.0, 4.0, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(speeds_against(lane_map, states), expected, atol=1e-9)


def test_summed_over_a_drive_it_is_the_scores_wrong_way_distance():
    lane_map = two_way_road()
    dt, speed = 0.1, 5.0  # [s], [m/s]: 0.5 s in the westbound lane heading east
    x = 50.0 + speed * dt * np.arange(6)
    drive = np.stack([x, np.full(6, WIDTH), np.full(6, speed), np.zeros(6)], axis=1)
    against = speeds_against(lane_map, drive)
    driven = against[1:].sum() * dt  # each step's speed over the step after it
    assert np.isclose(driven, 2.5)
    assert np.isclose(wrong_way_distances(lane_map, drive[None], dt)[0], driven)
