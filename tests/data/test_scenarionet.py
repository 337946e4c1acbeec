"""ScenarioNet files of every origin: the lane graph a file states, road edges, object types and
traffic lights, on small files written here in ScenarioNet's layout."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from tpp.data.scenarionet import load_scenarionet
from tpp.errors import SceneError
from tpp.types import AgentType, LightState, SceneLog, TrafficLights

NUM_STEPS = 20


def _track(kind: str | None, y: float = 0.0) -> dict:
    position = np.zeros((NUM_STEPS, 3))
    position[:, 0] = np.arange(NUM_STEPS) * 1.0
    position[:, 1] = y
    track = {
        "state": {
            "position": position,
            "heading": np.zeros(NUM_STEPS),
            "velocity": np.tile([10.0, 0.0], (NUM_STEPS, 1)),
            "valid": np.ones(NUM_STEPS, dtype=bool),
            "length": np.full(NUM_STEPS, 4.5),
            "width": np.full(NUM_STEPS, 2.0),
        }
    }
    if kind is not None:
        track["type"] = kind
    return track


def _lane(x0: float, x1: float, y: float = 0.0, **fields) -> dict:
    xs = np.linspace(x0, x1, 11)
    polyline = np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], axis=1)
    return {"type": "LANE_SURFACE_STREET", "polyline": polyline, **fields}


def _write(tmp_path: Path, map_features: dict, tracks: dict | None = None, **extra) -> Path:
    data = {
        "id": "built",
        "metadata": {"sdc_id": "ego", "ts": np.arange(NUM_STEPS) * 0.1, "dataset": "waymo"},
        "tracks": tracks or {"ego": _track("VEHICLE")},
        "map_features": map_features,
        **extra,
    }
    path = tmp_path / "built.pkl"
    path.write_bytes(pickle.dumps(data))
    return path


def _index(log: SceneLog, x: float, y: float = 0.0) -> int:
    """The lane at `(x, y)`."""
    return int(log.lane_map.project(np.array([[x, y]])).lane[0])


# ---------------------------------------------------------------- lane graph


def test_exit_lanes_link_lanes_whose_ends_do_not_meet(tmp_path: Path) -> None:
    """Waymo's ids are ints in the lists, strings as keys; a 5 m gap is no obstacle to a link."""
    features = {
        "101": _lane(0, 20, exit_lanes=[102], entry_lanes=[]),
        "102": _lane(25, 50, exit_lanes=[], entry_lanes=[101]),
    }
    log = load_scenarionet(_write(tmp_path, features))
    first, second = _index(log, 10), _index(log, 40)
    assert log.lane_map.successors[first] == (second,)
    assert log.lane_map.predecessors[second] == (first,)
    assert log.lane_map.successors[second] == ()


def test_entry_lanes_alone_make_the_link(tmp_path: Path) -> None:
    features = {"a": _lane(0, 20), "b": _lane(30, 50, entry_lanes=["a"])}
    log = load_scenarionet(_write(tmp_path, features))
    # lane a states nothing, but b's entry names it: the file's link stands
    assert log.lane_map.successors[_index(log, 10)] == (_index(log, 40),)


def test_the_file_wins_over_meeting_ends(tmp_path: Path) -> None:
    """Lanes whose ends meet but whose file lists no link are not linked; lanes that state
    nothing still get their successor from the geometry."""
    features = {
        "1": _lane(0, 20, exit_lanes=[], entry_lanes=[]),
        "2": _lane(20, 40, exit_lanes=[], entry_lanes=[]),
        "3": _lane(0, 20, y=30.0),
        "4": _lane(20, 40, y=30.0),
    }
    log = load_scenarionet(_write(tmp_path, features))
    assert log.lane_map.successors[_index(log, 10)] == ()
    assert log.lane_map.predecessors[_index(log, 30)] == ()
    assert log.lane_map.successors[_index(log, 10, 30.0)] == (_index(log, 30, 30.0),)


def test_unknown_ids_are_ignored(tmp_path: Path) -> None:
    features = {
        "1": _lane(0, 20, exit_lanes=[2, 999], entry_lanes=["nowhere"]),
        "2": _lane(20, 40, exit_lanes=[], entry_lanes=[1]),
    }
    log = load_scenarionet(_write(tmp_path, features))
    assert log.lane_map.successors[_index(log, 10)] == (_index(log, 30),)


def test_stated_neighbours(tmp_path: Path) -> None:
    """Waymo's neighbours are dicts with a `feature_id`; a lane that lists none has none, even
    with a lane beside it; one that states nothing gets the one the geometry shows."""
    features = {
        "1": _lane(0, 40, left_neighbor=[{"feature_id": "2"}], right_neighbor=[]),
        "2": _lane(0, 40, y=3.5, left_neighbor=[], right_neighbor=[]),
        "3": _lane(0, 40, y=7.0),
    }
    log = load_scenarionet(_write(tmp_path, features))
    lane_map = log.lane_map
    one, two, three = _index(log, 20, 0.0), _index(log, 20, 3.5), _index(log, 20, 7.0)
    assert lane_map.left[one] == two and lane_map.right[one] == -1
    assert lane_map.left[two] == -1 and lane_map.right[two] == -1
    assert lane_map.right[three] == two  # inferred


# ---------------------------------------------------------------- drivable area


def test_waymo_style_lanes_buffered_by_their_width_inside_road_edges(tmp_path: Path) -> None:
    """No polygons: the centreline buffered by its half widths (2 m each side), cut at the kerb
    1.5 m to its right; the other side has no edge."""
    half_widths = np.full((11, 2), 2.0)
    edge = np.array([[-10.0, -1.5, 0.0], [50.0, -1.5, 0.0]])
    features = {
        "1": _lane(0, 40, width=half_widths),
        "9": {"type": "ROAD_EDGE_BOUNDARY", "polyline": edge},
    }
    log = load_scenarionet(_write(tmp_path, features))
    points = np.array([[20.0, 1.9], [20.0, 2.1], [20.0, -1.3], [20.0, -1.7], [20.0, 0.0]])
    assert log.lane_map.is_drivable(points).tolist() == [True, False, True, False, True]
    assert log.lane_map.widths[0] == pytest.approx(4.0)

    without_edges = load_scenarionet(_write(tmp_path, {"1": _lane(0, 40, width=half_widths)}))
    assert without_edges.lane_map.is_drivable(np.array([[20.0, -1.7]])).tolist() == [True]


def test_an_edge_between_two_lanes_leaves_both_drivable(tmp_path: Path) -> None:
    """A median drawn as a road edge between two lanes: both sides hold a centreline and stay."""
    edge = np.array([[-10.0, 2.0, 0.0], [50.0, 2.0, 0.0]])
    features = {
        "1": _lane(0, 40),
        "2": _lane(40, 0, y=4.0),
        "9": {"type": "ROAD_EDGE_MEDIAN", "polyline": edge},
    }
    log = load_scenarionet(_write(tmp_path, features))
    points = np.array([[20.0, 0.0], [20.0, 4.0], [20.0, 1.0], [20.0, 3.0]])
    assert log.lane_map.is_drivable(points).all()


# ---------------------------------------------------------------- objects


def test_every_object_type_is_kept(tmp_path: Path) -> None:
    tracks = {
        "ego": _track("VEHICLE"),
        "cone": _track("TRAFFIC_CONE", 10.0),
        "unset": _track("UNSET", 20.0),
        "other": _track("OTHER", 30.0),
        "untyped": _track(None, 40.0),
        "bike": _track("BICYCLE", 50.0),
        "walker": _track("PEDESTRIAN", 60.0),
        "bus": _track("BUS", 70.0),
    }
    log = load_scenarionet(_write(tmp_path, {"1": _lane(0, 40)}, tracks))
    kind = dict(zip(log.ids, log.kind.tolist()))
    assert set(kind) == set(tracks)
    assert kind["cone"] == kind["unset"] == kind["other"] == kind["untyped"] == AgentType.STATIC
    assert kind["bike"] == AgentType.CYCLIST and kind["walker"] == AgentType.PEDESTRIAN
    assert kind["bus"] == kind["ego"] == AgentType.VEHICLE


# ---------------------------------------------------------------- traffic lights


def test_traffic_lights_read_per_step(tmp_path: Path) -> None:
    states = ["LANE_STATE_STOP"] * 5 + ["LANE_STATE_CAUTION"] * 5 + ["LANE_STATE_ARROW_GO"] * 5
    lights = {
        "101": {
            "type": "TRAFFIC_LIGHT",
            "state": {"object_state": states + [None] * 5},
            "lane": 101,
            "stop_point": np.array([20.0, 0.5, 0.0], dtype=np.float32),
        },
        # nuPlan-style names, no stop point: the start of its lane; states cut short
        "b": {
            "type": "TRAFFIC_LIGHT",
            "state": {"object_state": ["TRAFFIC_LIGHT_GREEN"] * 3},
            "lane": "102",
        },
        # a lane id that names no lane: kept, lane -1
        "c": {
            "state": {"object_state": ["TRAFFIC_LIGHT_RED"] * NUM_STEPS},
            "lane": 7,
            "stop_point": [5.0, 5.0],
        },
        "d": {"state": {"object_state": ["TRAFFIC_LIGHT_RED"] * NUM_STEPS}, "lane": 7},
    }
    features = {"101": _lane(0, 20), "102": _lane(20, 40)}
    log = load_scenarionet(_write(tmp_path, features, dynamic_map_states=lights))
    got = log.traffic_lights
    assert got is not None and got.num_lights == 3  # "d" has neither a point nor a lane
    assert got.state.shape == (3, NUM_STEPS)
    red, yellow, green, unknown = (
        int(s) for s in (LightState.RED, LightState.YELLOW, LightState.GREEN, LightState.UNKNOWN)
    )
    assert got.state[0].tolist() == [red] * 5 + [yellow] * 5 + [green] * 5 + [unknown] * 5
    assert got.state[1].tolist() == [green] * 3 + [unknown] * (NUM_STEPS - 3)
    assert got.state[2].tolist() == [red] * NUM_STEPS
    np.testing.assert_allclose(got.stop_point, [[20.0, 0.5], [20.0, 0.0], [5.0, 5.0]])
    assert got.lane.tolist() == [_index(log, 10), _index(log, 30), -1]


def test_no_lights_reads_as_none(tmp_path: Path) -> None:
    log = load_scenarionet(_write(tmp_path, {"1": _lane(0, 40)}, dynamic_map_states={}))
    assert log.traffic_lights is None


def test_lights_must_cover_the_log() -> None:
    lights = TrafficLights(np.zeros((1, 2)), np.array([-1]), np.zeros((1, 5), dtype=int))
    with pytest.raises(SceneError, match="traffic_lights"):
        SceneLog(
            states=np.zeros((1, 6, 4)),
            valid=np.ones((1, 6), bool),
            extent=np.array([[4.5, 2.0]]),
            kind=np.array([0]),
            ids=("ego",),
            ego_index=0,
            lane_map=None,
            traffic_lights=lights,
        )
    with pytest.raises(SceneError, match="state"):
        TrafficLights(np.zeros((1, 2)), np.array([-1]), np.full((1, 5), 9))


# ---------------------------------------------------------------- stop signs


def test_stop_signs_read_as_stop_entries_on_the_lanes_they_control(tmp_path: Path) -> None:
    """Waymo's layout: `lane` a list of int ids, `position` (x, y, z) beside the road. One entry
    per known lane, its stop point the lane's point nearest the sign; after the lights."""
    features = {
        "101": _lane(0, 20),
        "102": _lane(0, 20, y=4.0),
        "103": _lane(20, 40),
        "s1": {
            "type": "STOP_SIGN",
            "lane": [101, 102, 999],  # 999 names no lane
            "position": np.array([18.0, -3.0, 0.5], dtype=np.float32),
        },
        "s2": {"type": "STOP_SIGN", "lane": [103]},  # no position: the lane's end
        "s3": {"type": "STOP_SIGN", "lane": [999], "position": [1.0, 1.0, 0.0]},  # left out
    }
    lights = {
        "l": {"state": {"object_state": ["TRAFFIC_LIGHT_RED"] * NUM_STEPS}, "stop_point": [5, 0]}
    }
    log = load_scenarionet(_write(tmp_path, features, dynamic_map_states=lights))
    got = log.traffic_lights
    assert got.num_lights == 4
    stop = int(LightState.STOP)
    assert got.state[0].tolist() == [int(LightState.RED)] * NUM_STEPS
    assert (got.state[1:] == stop).all() and got.state.shape == (4, NUM_STEPS)
    assert got.is_stop_sign.tolist() == [False, True, True, True]
    np.testing.assert_allclose(got.stop_point[1:], [[18.0, 0.0], [18.0, 4.0], [40.0, 0.0]])
    assert got.lane[1:].tolist() == [_index(log, 10), _index(log, 10, 4.0), _index(log, 30)]


def test_a_file_with_only_stop_signs_has_them_as_its_lights(tmp_path: Path) -> None:
    features = {"1": _lane(0, 40), "s": {"type": "STOP_SIGN", "lane": ["1"], "position": [30, 2]}}
    got = load_scenarionet(_write(tmp_path, features)).traffic_lights
    assert got.num_lights == 1 and got.is_stop_sign.all()
    np.testing.assert_allclose(got.stop_point, [[30.0, 0.0]])
    signless = {"1": _lane(0, 40), "s": {"type": "STOP_SIGN", "lane": [5]}}
    assert load_scenarionet(_write(tmp_path, signless)).traffic_lights is None


def test_stop_sign_entries_are_checked_like_lights() -> None:
    with pytest.raises(SceneError, match="non-finite"):
        TrafficLights(np.array([[np.nan, 0.0]]), np.array([0]), np.full((1, 5), 4))
    with pytest.raises(SceneError, match="lane"):
        TrafficLights(np.zeros((2, 2)), np.array([0]), np.full((2, 5), 4))


# ---------------------------------------------------------------- crosswalks


def test_crosswalks_read_into_the_map_and_its_drivable_area(tmp_path: Path) -> None:
    """Two lanes 5 m apart; a crosswalk across both (with z) fills the gap between them, its ends
    on the pavement stay off the road; one without a usable polygon is left out."""
    outline = np.array([[10, -4, 0], [13, -4, 0], [13, 9, 0], [10, 9, 0]], dtype=np.float32)
    features = {
        "1": _lane(0, 40),
        "2": _lane(40, 0, y=5.0),
        "c": {"type": "CROSSWALK", "polygon": outline},
        "bad": {"type": "CROSSWALK", "polygon": [[0, 0], [1, 1]]},
    }
    lane_map = load_scenarionet(_write(tmp_path, features)).lane_map
    assert len(lane_map.crosswalks) == 1
    np.testing.assert_allclose(np.sort(lane_map.crosswalks[0], axis=0), np.sort(outline[:, :2], 0))
    gap, pavement, beside = [11.5, 2.5], [11.5, -3.5], [20.0, 2.5]
    assert lane_map.is_drivable(np.array([gap, pavement, beside])).tolist() == [True, False, False]
    plain = load_scenarionet(_write(tmp_path, {"1": _lane(0, 40), "2": _lane(40, 0, y=5.0)}))
    assert plain.lane_map.crosswalks == () and not plain.lane_map.is_drivable(np.array([gap]))[0]
