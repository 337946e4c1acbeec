import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from tpp.dynamics import controls_from_states, rollout
from tpp.geometry import box_clearance, box_corners, boxes_overlap, wrap_angle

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
    clearance = float(box_clearance(*args))
    assert clearance <= true_distance + 1e-9
    if clearance > 0:
        assert not overlap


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
