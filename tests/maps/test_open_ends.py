"""Lanes that run off a recorded map's crop go on: `tpp.maps.drivable.open_map_ends`."""

import numpy as np
import pytest

from tpp.maps.drivable import OPEN_END_REACH, open_map_ends
from tpp.maps.lanes import LaneMap


def _drivable_at(lane_map: LaneMap, points) -> np.ndarray:
    return lane_map.is_drivable(np.asarray(points, dtype=float))


def test_a_lane_that_ends_at_the_edge_of_the_map_goes_on_straight():
    lane = np.array([[0.0, 0.0], [50.0, 0.0]])
    opened = open_map_ends(LaneMap.from_centerlines([lane], 3.5, successors=[()]))
    assert _drivable_at(opened, [[60.0, 0.0], [50.0 + OPEN_END_REACH - 5.0, 1.0]]).all()
    # at the lane's width, not wider, and not backwards
    assert not _drivable_at(opened, [[60.0, 3.0], [-10.0, 0.0]]).any()


def test_an_extension_turns_with_the_lane_s_last_heading():
    lane = np.array([[0.0, 0.0], [30.0, 0.0], [40.0, 10.0]])
    opened = open_map_ends(LaneMap.from_centerlines([lane], 3.5, successors=[()]))
    assert _drivable_at(opened, [[60.0, 30.0]]).all()
    assert not _drivable_at(opened, [[60.0, 10.0]]).any()


def test_a_lane_that_merges_into_its_neighbour_is_left_as_it_is():
    merging = np.array([[0.0, 0.0], [50.0, 0.0]])
    through = np.array([[0.0, 3.5], [100.0, 3.5]])
    lane_map = LaneMap.from_centerlines([merging, through], 3.5, successors=[(), ()])
    opened = open_map_ends(lane_map)
    assert not _drivable_at(opened, [[60.0, 0.0]]).any()
    # the through lane runs off the map and goes on
    assert _drivable_at(opened, [[120.0, 3.5]]).all()


def test_a_dead_end_inside_the_map_is_left_as_it_is():
    road = np.array([[-100.0, 0.0], [100.0, 0.0]])
    back = np.array([[100.0, 3.5], [-100.0, 3.5]])
    stub = np.array([[0.0, -1.75], [0.0, -30.0]])  # a side street that ends short of the edge
    cross = np.array([[0.0, -80.0], [0.0, -60.0]])
    lane_map = LaneMap.from_centerlines([road, back, stub, cross], 3.5, successors=[(), (), (), ()])
    opened = open_map_ends(lane_map)
    assert not _drivable_at(opened, [[0.0, -40.0]]).any()


def test_a_map_whose_lanes_all_go_on_is_returned_unchanged():
    first = np.array([[0.0, 0.0], [50.0, 0.0]])
    second = np.array([[50.0, 0.0], [100.0, 0.0]])
    lane_map = LaneMap.from_centerlines([first, second], 3.5, successors=[(1,), (0,)])
    assert open_map_ends(lane_map) is lane_map


def test_the_lankershim_crop_goes_on_where_the_logged_drivers_do(shared_data):
    from tpp.data.sources import load_episode_log

    log = load_episode_log(str(shared_data / "commonroad_ngsim/USA_Lanker-1_10_T-1.xml.gz"), "")
    # 15 m past the end of the lanelet the ego starts on (which has no successor in the file)
    assert _drivable_at(log.lane_map, [[46.0, -43.2]]).all()
    present = log.valid.any(axis=1)
    last = np.array(
        [log.states[i, np.flatnonzero(log.valid[i])[-1], :2] for i in np.flatnonzero(present)]
    )
    # most logged vehicles end their tracks on the drivable area
    assert _drivable_at(log.lane_map, last).mean() > 0.9


@pytest.mark.parametrize("name", ["scene-0061.pkl", "scene-0103.pkl"])
def test_nuscenes_maps_open_only_a_few_lane_ends(shared_data, name):
    from tpp.data.sources import load_episode_log

    lane_map = load_episode_log(str(shared_data / "nuscenes_mini" / name), "").lane_map
    dead_ends = sum(1 for after in lane_map.successors if not len(after))
    assert dead_ends > 0
    # the crop's outline, not every dead end
    opened = [
        lane
        for lane, after in enumerate(lane_map.successors)
        if not len(after)
        and _drivable_at(lane_map, [_ahead(lane_map.centerlines[lane], 20.0)]).all()
    ]
    assert 0 < len(opened) < dead_ends


def _ahead(line: np.ndarray, distance: float) -> np.ndarray:
    direction = line[-1] - line[-2]
    return line[-1] + distance * direction / np.linalg.norm(direction)
