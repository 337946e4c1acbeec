"""Crosswalks in the lane map: the part on the road joins the drivable area, distances to them,
and they are drawn."""

from __future__ import annotations

import numpy as np
import pytest

from tpp.errors import SceneError
from tpp.maps.lanes import LaneMap

# two lanes 5 m apart (a 1.5 m gap between their edges) and a crosswalk across both that runs
# 2 m onto the pavement either side
LANES = [np.array([[0.0, 0.0], [40.0, 0.0]]), np.array([[40.0, 5.0], [0.0, 5.0]])]
CROSSWALK = np.array([[10.0, -4.0], [13.0, -4.0], [13.0, 9.0], [10.0, 9.0]])


def test_the_part_of_a_crosswalk_on_the_road_is_drivable() -> None:
    plain = LaneMap.from_centerlines(LANES, 3.5)
    walked = LaneMap.from_centerlines(LANES, 3.5, crosswalks=[CROSSWALK])
    gap, pavement, beside = [11.5, 2.5], [11.5, -3.5], [20.0, 2.5]
    points = np.array([gap, pavement, beside])
    assert plain.is_drivable(points).tolist() == [False, False, False]
    assert walked.is_drivable(points).tolist() == [True, False, False]
    assert walked.drivable.area == pytest.approx(
        plain.drivable.area + 3.0 * 1.4, abs=0.01
    )  # lanes grown 5 cm
    assert len(walked.crosswalks) == 1 and plain.crosswalks == ()


def test_a_crosswalk_off_the_road_adds_nothing() -> None:
    away = CROSSWALK + np.array([0.0, 40.0])
    plain = LaneMap.from_centerlines(LANES, 3.5)
    walked = LaneMap.from_centerlines(LANES, 3.5, crosswalks=[away])
    assert walked.drivable.area == pytest.approx(plain.drivable.area)


def test_distances_to_crosswalks() -> None:
    walked = LaneMap.from_centerlines(
        LANES, 3.5, crosswalks=[CROSSWALK, CROSSWALK + np.array([20.0, 0.0])]
    )
    got = walked.crosswalk_distance(np.array([[11.0, 0.0], [5.0, 0.0], [31.0, 10.0]]))
    np.testing.assert_allclose(got, [[0.0, 19.0], [5.0, 25.0], [np.hypot(18, 1), 1.0]])
    np.testing.assert_allclose(walked.crosswalk_distance(np.array([[5.0, 0.0]]), [1]), [[25.0]])
    assert LaneMap.from_centerlines(LANES, 3.5).crosswalk_distance(np.zeros((2, 2))).shape == (2, 0)


def test_a_crosswalk_needs_three_finite_points() -> None:
    with pytest.raises(SceneError, match="crosswalk 0"):
        LaneMap.from_centerlines(LANES, 3.5, crosswalks=[CROSSWALK[:2]])
    with pytest.raises(SceneError, match="crosswalk 0"):
        LaneMap.from_centerlines(LANES, 3.5, crosswalks=[np.where(CROSSWALK > 12, np.nan, 1.0)])


def test_draw_map_draws_the_crosswalks() -> None:
    from tpp.viz.plot import draw_map, pyplot

    plt = pyplot()
    figure, ax = plt.subplots()
    draw_map(ax, LaneMap.from_centerlines(LANES, 3.5, crosswalks=[CROSSWALK]))
    hatched = [c for c in ax.collections if c.get_hatch()]
    assert len(hatched) == 1 and len(hatched[0].get_paths()) == 1
    plt.close(figure)
