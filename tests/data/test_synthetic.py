import numpy as np
import pytest
import shapely

from tpp.data import SCENE_NAMES, make_scene, parse_source
from tpp.maps import LaneMap
from tpp.types import AgentType, State

SEEDS = range(6)


def box(x, y, yaw, length, width):
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * 0.5 * np.array([length, width])
    c, s = np.cos(yaw), np.sin(yaw)
    return shapely.Polygon(corners @ np.array([[c, s], [-s, c]]) + np.array([x, y]))


@pytest.fixture(scope="module")
def scenes():
    return {(name, seed): make_scene(name, seed) for name in SCENE_NAMES for seed in SEEDS}


def test_scene_names():
    assert SCENE_NAMES == ("highway", "merge", "intersection")


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_is_sane(scenes, name):
    for seed in SEEDS:
        scene = scenes[name, seed]
        lane_map = scene.lane_map
        assert isinstance(lane_map, LaneMap)
        agents = scene.agents
        assert agents.num_agents >= 4
        assert agents.num_hist == 10 and agents.valid.all()
        assert (agents.kind == AgentType.VEHICLE).all()
        assert ((agents.extent[:, 0] >= 4.5) & (agents.extent[:, 0] <= 5.0)).all()
        assert ((agents.extent[:, 1] >= 1.8) & (agents.extent[:, 1] <= 2.0)).all()
        assert scene.dt == pytest.approx(0.1)
        assert scene.goal is None and scene.route is not None
        ego = scene.ego
        assert lane_map.is_drivable(np.array([[ego.x, ego.y]])).all()
        assert lane_map.is_drivable(agents.current[:, :2]).all()
        ego_box = box(ego.x, ego.y, ego.yaw, ego.length, ego.width)
        boxes = [
            box(*a[[State.X, State.Y, State.YAW]], *e)
            for a, e in zip(agents.current, agents.extent)
        ]
        assert not any(ego_box.intersects(b) for b in boxes)
        for i in range(len(boxes)):
            assert not any(boxes[i].intersects(b) for b in boxes[i + 1 :])
        # the ego starts on its route, heading along it
        proj_route = shapely.LineString(scene.route).distance(shapely.Point(ego.x, ego.y))
        assert proj_route < 0.1
        proj = lane_map.project(np.array([[ego.x, ego.y]]), np.array([ego.yaw]))
        assert abs(proj.heading_error[0]) < 1e-6 and proj.distance[0] < 0.1
        assert 0 < scene.speed_limit <= 35


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_history_is_consistent_with_motion(scenes, name):
    agents = scenes[name, 0].agents
    step = np.diff(agents.states[:, :, :2], axis=1)
    speed = agents.states[:, 1:, State.V]
    np.testing.assert_allclose(np.linalg.norm(step, axis=2), speed * 0.1, rtol=0.05, atol=0.02)
    assert (agents.states[:, :, State.V] > 0).all()


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_deterministic_and_seeds_differ(scenes, name):
    again = make_scene(name, 0)
    np.testing.assert_array_equal(again.agents.states, scenes[name, 0].agents.states)
    assert again.ego == scenes[name, 0].ego
    other = scenes[name, 1]
    assert other.ego != again.ego or not np.array_equal(other.agents.states, again.agents.states)


def test_highway_traffic_everywhere(scenes):
    for seed in SEEDS:
        scene = scenes["highway", seed]
        lane_map = scene.lane_map
        assert lane_map.num_lanes >= 3
        proj = lane_map.project(scene.agents.current[:, :2])
        assert set(proj.lane.tolist()) == set(range(lane_map.num_lanes))
        ego_lane = lane_map.project(np.array([[scene.ego.x, scene.ego.y]])).lane[0]
        assert 0 < ego_lane < lane_map.num_lanes - 1
        ahead = (proj.lane == ego_lane) & (scene.agents.current[:, State.X] > scene.ego.x)
        assert ahead.any()
        assert scene.agents.num_agents == 12
    assert make_scene("highway", 0, num_agents=5).agents.num_agents == 5


def test_merge_ramp_joins_right_lane(scenes):
    scene = scenes["merge", 0]
    lane_map = scene.lane_map
    assert lane_map.successors[4] == (1,)
    assert scene.metadata["ego_lane"] == 4
    main = make_scene("merge", 0, ego_on_ramp=0)
    assert main.metadata["ego_lane"] == 0


def test_intersection_turns(scenes):
    turns = {scenes["intersection", seed].metadata["ego_turn"] for seed in SEEDS}
    assert len(turns) >= 2
    for turn_index, heading in ((0, np.pi / 2), (1, np.pi), (2, 0.0)):
        scene = make_scene("intersection", 3, ego_turn=turn_index)
        end = scene.route[-1] - scene.route[-2]
        assert abs(np.angle(np.exp(1j * (np.arctan2(end[1], end[0]) - heading)))) < 1e-6
    lane_map = scenes["intersection", 0].lane_map
    assert lane_map.is_drivable(np.array([[0.0, 0.0], [8.0, 8.0]])).all()
    assert len(lane_map.successors[0]) == 3


def test_parse_source():
    scene = parse_source("synthetic:highway?seed=3&num_agents=6")
    assert scene.agents.num_agents == 6
    assert scene.metadata["seed"] == 3
    np.testing.assert_array_equal(
        parse_source("synthetic:merge").agents.states, make_scene("merge", 0).agents.states
    )
    assert parse_source("synthetic:highway?curvature=0.001").lane_map.num_lanes == 3


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("highway", "must start with"),
        ("synthetic:", "names no scene"),
        ("synthetic:roundabout", "valid names"),
        ("synthetic:highway?seed", "malformed"),
        ("synthetic:highway?seed=x", "not a number"),
        ("synthetic:highway?seed=1.5", "integer"),
        ("synthetic:highway?bogus=1", "unknown parameter"),
        ("synthetic:highway?seed=1&seed=2", "twice"),
    ],
)
def test_parse_source_rejects(spec, match):
    with pytest.raises(ValueError, match=match):
        parse_source(spec)


def test_make_scene_unknown_name():
    with pytest.raises(ValueError, match="highway, merge, intersection"):
        make_scene("nope")
