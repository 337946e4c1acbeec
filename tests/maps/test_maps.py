import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tpp.geometry import wrap_angle
from tpp.maps import LaneMap, arc_length, interpolate, project, resample
from tpp.maps.polyline import segment_projection

WIDTH = 3.7


def straight_map(num_lanes: int = 3, length: float = 100.0) -> LaneMap:
    xs = np.linspace(0.0, length, 5)
    lines = [np.stack([xs, np.full_like(xs, i * WIDTH)], axis=1) for i in range(num_lanes)]
    return LaneMap.from_centerlines(lines, WIDTH, speed_limits=20.0)


def curvy_map() -> LaneMap:
    """A curved two-lane road, a chained lane after it, and an opposite-direction lane."""
    angle = np.linspace(0.0, 1.2, 40)
    arc = np.stack([40 * np.sin(angle), 40 * (1 - np.cos(angle))], axis=1)
    inner = arc * (40 - WIDTH) / 40 + np.array([0.0, WIDTH])
    tail = arc[-1] + np.outer(np.linspace(0, 30, 4), [np.cos(1.2), np.sin(1.2)])
    back = np.stack([np.linspace(30, -10, 9), np.full(9, -8.0)], axis=1)
    return LaneMap.from_centerlines([arc, inner, tail, back], [WIDTH, WIDTH, 3.0, 3.5])


def brute_force(lane_map: LaneMap, points: np.ndarray, headings=None):
    _, distance, _ = segment_projection(
        points[:, None, :], lane_map.seg_start[None], lane_map.seg_end[None]
    )
    cost = distance
    if headings is not None:
        cost = distance + 2.0 * np.abs(wrap_angle(headings[:, None] - lane_map.seg_heading[None]))
    return cost.min(axis=1)


# ---------------------------------------------------------------------- polyline


def test_arc_length_and_resample_keep_endpoints():
    poly = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]])
    np.testing.assert_allclose(arc_length(poly), [0, 5, 11])
    out = resample(poly, 1.0)
    np.testing.assert_allclose(out[0], poly[0])
    np.testing.assert_allclose(out[-1], poly[-1])
    step = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert step.max() <= 1.0 + 1e-9
    np.testing.assert_allclose(arc_length(out)[-1], 11.0, atol=0.05)


def test_interpolate_inside_and_extrapolated():
    poly = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    xy, heading = interpolate(poly, arc_length(poly), np.array([5.0, 15.0, 25.0, -2.0]))
    np.testing.assert_allclose(xy, [[5, 0], [10, 5], [10, 15], [-2, 0]])
    np.testing.assert_allclose(heading, [0, np.pi / 2, np.pi / 2, 0])


def test_polyline_project_signed_offset():
    poly = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s, offset, heading = project(np.array([[4.0, 1.0], [4.0, -2.0], [12.0, 6.0]]), poly)
    np.testing.assert_allclose(s, [4, 4, 16])
    np.testing.assert_allclose(offset, [1, -2, -2])
    np.testing.assert_allclose(heading, [0, 0, np.pi / 2])


# ---------------------------------------------------------------------- lane map


def test_neighbours_and_successors_on_straight_map():
    lane_map = straight_map()
    np.testing.assert_array_equal(lane_map.left, [1, 2, -1])
    np.testing.assert_array_equal(lane_map.right, [-1, 0, 1])
    assert lane_map.successors == ((), (), ())
    xs = np.linspace(0.0, 50.0, 3)
    chain = [np.stack([xs + 50 * i, np.zeros(3)], axis=1) for i in range(3)]
    chained = LaneMap.from_centerlines([chain[2], chain[0], chain[1]], WIDTH)
    assert chained.successors == ((), (2,), (0,))
    assert chained.predecessors == ((2,), (), (1,))
    np.testing.assert_array_equal(chained.left, [-1, -1, -1])
    np.testing.assert_allclose(chained.lengths, [50, 50, 50])
    assert np.isnan(chained.speed_limit_at(np.array([0, 1]))).all()
    np.testing.assert_allclose(lane_map.speed_limit_at(np.array([2])), [20.0])


def test_successor_needs_agreeing_heading():
    a = np.array([[0.0, 0.0], [10.0, 0.0]])
    b = np.array([[10.0, 0.0], [10.0, 10.0]])  # 90 degree turn: not a successor
    c = np.array([[10.0, 0.0], [20.0, 1.0]])
    lane_map = LaneMap.from_centerlines([a, b, c], 3.0)
    assert lane_map.successors[0] == (2,)


def test_centerlines_densified():
    lane_map = straight_map()
    for line in lane_map.centerlines:
        assert np.linalg.norm(np.diff(line, axis=0), axis=1).max() <= 2.0 + 1e-9


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_project_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    lane_map = curvy_map()
    points = rng.uniform([-20, -20], [60, 60], size=(200, 2))
    proj = lane_map.project(points)
    np.testing.assert_allclose(proj.distance, brute_force(lane_map, points), atol=1e-9)
    headings = rng.uniform(-np.pi, np.pi, 200)
    proj_h = lane_map.project(points, headings)
    cost = proj_h.distance + 2.0 * np.abs(proj_h.heading_error)
    np.testing.assert_allclose(cost, brute_force(lane_map, points, headings), atol=1e-9)
    # the reported lane and arc length give the closest point
    centre, _ = lane_map.pose_at(proj.lane, proj.s)
    np.testing.assert_allclose(np.linalg.norm(points - centre, axis=1), proj.distance, atol=1e-6)
    assert (np.abs(proj.offset) <= proj.distance + 1e-9).all()


def test_project_heading_picks_own_direction():
    forward = np.array([[0.0, 0.0], [50.0, 0.0]])
    backward = np.array([[50.0, 3.0], [0.0, 3.0]])
    lane_map = LaneMap.from_centerlines([forward, backward], 3.0)
    points = np.array([[10.0, 2.0], [10.0, 2.0]])  # closer to the backward lane
    assert lane_map.project(points).lane.tolist() == [1, 1]
    proj = lane_map.project(points, np.array([0.0, np.pi]))
    assert proj.lane.tolist() == [0, 1]
    np.testing.assert_allclose(proj.offset, [2.0, 1.0])
    np.testing.assert_allclose(proj.heading_error, [0.0, 0.0], atol=1e-12)


def test_pose_at_project_round_trip():
    rng = np.random.default_rng(1)
    lane_map = curvy_map()
    lanes = rng.integers(0, lane_map.num_lanes, 300)
    s = rng.uniform(0.5, 1, 300) * lane_map.lengths[lanes] - 0.25
    offset = rng.uniform(-0.4, 0.4, 300) * lane_map.widths[lanes]
    xy, heading = lane_map.pose_at(lanes, s, offset)
    proj = lane_map.project(xy, heading)
    assert (proj.lane == lanes).mean() > 0.97  # curves: a point near a lane's joint may switch
    same = proj.lane == lanes
    np.testing.assert_allclose(proj.s[same], s[same], atol=0.05)
    np.testing.assert_allclose(proj.offset[same], offset[same], atol=0.05)
    straight = straight_map()
    lanes = rng.integers(0, 3, 100)
    s = rng.uniform(0, 100, 100)
    offset = rng.uniform(-1.8, 1.8, 100)
    proj = straight.project(straight.pose_at(lanes, s, offset)[0], np.zeros(100))
    np.testing.assert_array_equal(proj.lane, lanes)
    np.testing.assert_allclose(proj.s, s, atol=1e-9)
    np.testing.assert_allclose(proj.offset, offset, atol=1e-9)


def test_pose_at_extrapolates_past_the_end():
    lane_map = straight_map()
    xy, heading = lane_map.pose_at(np.array([0, 0]), np.array([110.0, -5.0]), np.array([1.0, 0.0]))
    np.testing.assert_allclose(xy, [[110.0, 1.0], [-5.0, 0.0]])
    np.testing.assert_allclose(heading, [0.0, 0.0])


def test_is_drivable():
    lane_map = straight_map()
    inside = np.array([[50.0, 0.0], [50.0, -1.8], [50.0, 3.7 * 2 + 1.8], [0.5, 5.0]])
    outside = np.array([[50.0, -2.0], [50.0, 9.5], [-1.0, 0.0], [101.0, 3.7]])
    assert lane_map.is_drivable(inside).all()
    assert not lane_map.is_drivable(outside).any()
    # no slivers between adjacent lanes
    ys = np.linspace(-1.8, 9.2, 200)
    assert lane_map.is_drivable(np.stack([np.full(200, 33.3), ys], axis=1)).all()


def test_drivable_has_no_gap_at_a_bend():
    a = np.array([[0.0, 0.0], [10.0, 0.0]])
    b = np.array([[10.0, 0.0], [10 + 10 * np.cos(0.4), 10 * np.sin(0.4)]])
    lane_map = LaneMap.from_centerlines([a, b], 3.0)
    assert lane_map.successors == ((1,), ())
    angles = np.linspace(-0.3, 0.7, 50)
    ring = np.array([10.0, 0.0]) + 1.4 * np.stack([-np.sin(angles), np.cos(angles)], axis=1)
    assert lane_map.is_drivable(ring).all()


def test_path_from_follows_successors():
    xs = np.linspace(0.0, 50.0, 3)
    first = np.stack([xs, np.zeros(3)], axis=1)
    straight = np.stack([xs + 50, np.zeros(3)], axis=1)
    bend = np.array([[50.0, 0.0], [60.0, 1.0], [70.0, 3.0]])
    lane_map = LaneMap.from_centerlines([first, straight, bend], 3.5)
    assert lane_map.successors[0] == (1, 2)
    path = lane_map.path_from(0, 20.0, 60.0)
    np.testing.assert_allclose(path[0], [20.0, 0.0])
    np.testing.assert_allclose(path[-1], [100.0, 0.0])
    assert arc_length(path)[-1] >= 60.0
    assert (np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-9).all()
    np.testing.assert_allclose(lane_map.path_from(0, 20.0, 60.0, choose=1)[-1], [70.0, 3.0])
    short = lane_map.path_from(1, 10.0, 500.0)  # dead end: stops at the end of the lane
    np.testing.assert_allclose(short[-1], [100.0, 0.0])
    assert len(lane_map.path_from(1, 50.0, 10.0)) >= 2


def test_validation_errors():
    good = np.array([[0.0, 0.0], [10.0, 0.0]])
    with pytest.raises(ValueError, match="at least one lane"):
        LaneMap.from_centerlines([], 3.0)
    with pytest.raises(ValueError, match="lane 1"):
        LaneMap.from_centerlines([good, np.array([[0.0, 0.0], [np.nan, 1.0]])], 3.0)
    with pytest.raises(ValueError, match="lane 1"):
        LaneMap.from_centerlines([good, np.array([[1.0, 1.0], [1.0, 1.0]])], 3.0)
    with pytest.raises(ValueError, match="lane 0"):
        LaneMap.from_centerlines([good], 0.0)
    with pytest.raises(ValueError, match="lane 1"):
        LaneMap.from_centerlines([good, good], [3.0, -1.0])


def test_empty_projection_and_given_geometry():
    import shapely

    lane_map = LaneMap.from_centerlines(
        [np.array([[0.0, 0.0], [10.0, 0.0]])], 3.0, lane_polygons=[shapely.box(0, -1, 10, 1)]
    )
    assert lane_map.project(np.zeros((0, 2))).lane.shape == (0,)
    assert lane_map.is_drivable(np.array([[5.0, 0.9]])).all()
    assert not lane_map.is_drivable(np.array([[5.0, 1.2]])).any()


def test_drivable_field_puts_the_edge_where_the_polygons_do():
    """Within the exact band the field is the distance to the boundary (to a few cm; the
    bilinear lookup blurs only across corners), not to the nearest raster cell boundary."""
    import shapely

    from tpp.maps.drivable import OUTSIDE, DrivableField, boundary_distance

    area = shapely.affinity.rotate(shapely.box(0.13, 0.07, 40.37, 7.41), 17.0, origin=(0, 0))
    field = DrivableField.from_geometry(area)
    rng = np.random.default_rng(0)
    points = rng.uniform([-5.0, -5.0], [45.0, 25.0], (5000, 2))
    inside = shapely.contains_xy(area, points[:, 0], points[:, 1])
    exact = np.where(inside, 1.0, -1.0) * boundary_distance(area, points)
    near_edge = np.abs(exact) < 1.0
    error = np.abs(field.signed_distance(points) - exact)[near_edge]
    assert near_edge.sum() > 500
    assert np.quantile(error, 0.99) < 0.05 and error.max() < 0.2
    assert field.signed_distance(np.array([[500.0, 500.0]]))[0] == OUTSIDE


def test_drivable_field_is_of_the_area_footprints_are_tested_against():
    """A 0.2 m sliver between two lanes' polygons is closed for the off-road metric, so the
    cost's field sees road there too."""
    import shapely

    road = shapely.box(0.0, -2.0, 60.0, 1.9).union(shapely.box(0.0, 2.1, 60.0, 6.0))
    lines = [np.array([[0.0, 0.0], [60.0, 0.0]]), np.array([[0.0, 4.0], [60.0, 4.0]])]
    lane_map = LaneMap.from_centerlines(lines, 4.0, drivable=road)
    assert not lane_map.is_drivable(np.array([[30.0, 2.0]]))[0]
    assert lane_map.drivable_field.signed_distance(np.array([[30.0, 2.0]]))[0] > 1.0


def test_a_point_projected_on_its_own_path_is_where_every_path_projection_puts_it():
    from tpp.maps.paths import AgentPaths

    rng = np.random.default_rng(3)
    angle = np.linspace(0.0, 1.5, 30)
    lines = [
        np.stack([radius * np.sin(angle), radius * (1 - np.cos(angle))], axis=1) + shift
        for radius, shift in zip([20.0, 35.0, 50.0], rng.uniform(-10, 10, (3, 2)))
    ]
    paths = AgentPaths.padded(lines, 1.0, 10)
    points = rng.uniform(-10, 40, (4, 3, 2))  # (batch, path, xy)
    own = paths.project_own(points)
    every = paths.project(points.reshape(-1, 2))  # (batch * path, path)
    rows = np.arange(12)
    for field in ("s", "lateral", "along", "tx", "ty"):
        expected = getattr(every, field)[rows, rows % 3].reshape(4, 3)
        np.testing.assert_array_equal(getattr(own, field), expected)
