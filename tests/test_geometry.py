import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from tpp.dynamics import controls_from_states, rollout
from tpp.geometry import box_corners, box_gap, boxes_overlap, circle_gap, wrap_angle

coordinate = st.floats(-8, 8)
angle = st.floats(-4, 4)
size = st.floats(0.5, 6)


def _polygon(center, yaw, extent):
    return shapely.Polygon(box_corners(np.array(center), np.array(yaw), np.array(extent)))


@settings(max_examples=300, deadline=None)
@given(coordinate, coordinate, angle, size, size, coordinate, coordinate, angle, size, size)
def test_overlap_matches_shapely_and_clearance_is_conservative(
    ax, ay, ayaw, al, aw, bx, by, byaw, bl, bw
):
    a = ((ax, ay), ayaw, (al, aw))
    b = ((bx, by), byaw, (bl, bw))
    args = [np.array(v, float) for v in (*a, *b)]
    overlap = bool(boxes_overlap(*args))
    reverse = bool(boxes_overlap(*args[3:], *args[:3]))
    true_distance = _polygon(*a).distance(_polygon(*b))
    assert overlap == reverse
    if true_distance > 1e-9:
        assert not overlap
    elif _polygon(*a).intersection(_polygon(*b)).area > 1e-6:
        assert overlap
    clearance = float(circle_gap(*args))  # the covering circles' smallest gap
    assert clearance <= true_distance + 1e-9
    if clearance > 0:
        assert not overlap


@settings(max_examples=300, deadline=None)
@given(coordinate, coordinate, angle, size, size, coordinate, coordinate, angle, size, size)
def test_box_gap_is_the_distance_between_the_boxes(ax, ay, ayaw, al, aw, bx, by, byaw, bl, bw):
    a = ((ax, ay), ayaw, (al, aw))
    b = ((bx, by), byaw, (bl, bw))
    args = [np.array(v, float) for v in (*a, *b)]
    true_distance = _polygon(*a).distance(_polygon(*b))
    assert float(box_gap(*args)) == pytest.approx(true_distance, abs=1e-9)
    assert float(box_gap(*args[3:], *args[:3])) == pytest.approx(true_distance, abs=1e-9)


def test_box_gap_broadcasts_over_steps_and_agents():
    ego = np.array([[0.0, 0.0]]), np.array([0.0]), np.array([4.0, 2.0])
    # beside (gap 1 m), ahead end to end (gap 3 m), overlapping
    centers = np.array([[[0.0, 3.0], [7.0, 0.0], [1.0, 0.5]]])
    gap = box_gap(ego[0][:, None], ego[1][:, None], ego[2], centers, np.zeros((1, 3)), ego[2])
    np.testing.assert_allclose(gap, [[1.0, 3.0, 0.0]], atol=1e-12)


def test_box_corners_of_axis_aligned_box():
    corners = box_corners(np.array([1.0, 2.0]), np.array(0.0), np.array([4.0, 2.0]))
    np.testing.assert_allclose(corners, [[3, 3], [-1, 3], [-1, 1], [3, 1]])


def test_wrap_angle_range():
    angles = wrap_angle(np.linspace(-20, 20, 1001))
    assert (angles >= -np.pi).all() and (angles < np.pi).all()


def test_rollout_straight_and_no_reversing():
    states = rollout(np.array([0.0, 0.0, 2.0, 0.0]), np.tile([-4.0, 0.0], (10, 1)), 0.1)
    assert states.shape == (11, 4)
    assert (states[:, 2] >= 0).all() and states[-1, 2] == 0
    assert np.all(np.diff(states[:, 0]) >= 0)
    controls = controls_from_states(
        rollout(np.array([0, 0, 5.0, 0]), np.tile([1.0, 0.2], (5, 1)), 0.1), 0.1
    )
    np.testing.assert_allclose(controls, np.tile([1.0, 0.2], (5, 1)), atol=1e-9)


def test_fastest_drive_on_a_straight_and_around_a_circle():
    from tpp.dynamics import fastest_drive

    line = np.stack([np.linspace(0.0, 100.0, 11), np.zeros(11)], 1)
    # 10 -> 20 m/s at 4 m/s^2 in 2.5 s (37.5 m), then 2.5 s at 20 m/s; past the end it goes on
    assert fastest_drive(line, 10.0, 20.0, 5.0, 4.0, 6.0) == pytest.approx(87.5)
    assert fastest_drive(line, 10.0, 20.0, 10.0, 4.0, 6.0) == pytest.approx(187.5)
    angle = np.linspace(0.0, np.pi, 400)
    circle = 20.0 * np.stack([np.cos(angle), np.sin(angle)], 1)  # 20 m radius, 62.8 m long
    cap = np.sqrt(6.0 * 20.0)  # lateral acceleration 6 m/s^2
    expected = (cap**2 - 25.0) / 8.0 + (5.0 - (cap - 5.0) / 4.0) * cap
    assert fastest_drive(circle, 5.0, 20.0, 5.0, 4.0, 6.0) == pytest.approx(expected, rel=0.01)
    # a yaw-rate limit of 0.4 rad/s caps the speed at 8 m/s on the circle
    expected = (8.0**2 - 25.0) / 8.0 + (5.0 - 3.0 / 4.0) * 8.0
    assert fastest_drive(circle, 5.0, 20.0, 5.0, 4.0, 6.0, 0.4) == pytest.approx(expected, rel=0.01)
