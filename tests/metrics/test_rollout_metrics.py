"""Per-episode metrics of a rollout: collisions, off-road, coverage, contacts and clearance."""

import numpy as np
import pytest

from tpp.data.synthetic import make_scene
from tpp.metrics.rollout import collision_steps, coverage, episode_metrics, offroad_steps
from tpp.types import Rollout, State


def test_metrics_detect_a_collision_and_offroad():
    ego = np.zeros((3, 4))
    ego[:, State.X] = [50.0, 55.0, 60.0]
    ego[:, State.Y] = [0.0, -20.0, 0.0]  # the middle step is far off the road
    agents = np.zeros((1, 3, 4))
    agents[0, :, State.X] = [80.0, 70.0, 61.0]
    rollout_ = Rollout(
        ego=ego,
        ego_extent=np.array([4.5, 2.0]),
        ego_accel=np.zeros(2),
        ego_yaw_rate=np.zeros(2),
        agents=agents,
        agent_valid=np.ones((1, 3), bool),
        agent_extent=np.array([[4.5, 2.0]]),
        agent_kind=np.zeros(1, int),
        dt=0.1,
        lane_map=make_scene("highway").lane_map,
        route=None,
        plan_ms=np.array([1.0]),
    )
    np.testing.assert_array_equal(collision_steps(rollout_), [False, False, True])
    np.testing.assert_array_equal(offroad_steps(rollout_), [False, True, False])
    metrics = episode_metrics(rollout_)
    assert metrics["collision_rate"] == pytest.approx(100 / 3)


def test_coverage_grows_with_the_area_visited():
    still = np.zeros((50, 2))
    line = np.stack([np.linspace(0, 100, 50), np.zeros(50)], axis=1)
    assert coverage(still) < coverage(line)


def _contact_rollout(agent_track: np.ndarray, agent_valid: np.ndarray, ego_speed: float = 5.0):
    """The ego drives along +x at `ego_speed` for 10 steps beside one other road user."""
    steps = len(agent_track)
    times = np.arange(steps) * 0.1
    ego = np.stack(
        [ego_speed * times, np.zeros(steps), np.full(steps, ego_speed), np.zeros(steps)], 1
    )
    return Rollout(
        ego=ego,
        ego_extent=np.array([4.5, 2.0]),
        ego_accel=np.zeros(steps - 1),
        ego_yaw_rate=np.zeros(steps - 1),
        agents=agent_track[None],
        agent_valid=agent_valid[None],
        agent_extent=np.array([[4.5, 2.0]]),
        agent_kind=np.zeros(1, dtype=int),
        dt=0.1,
        lane_map=None,
        route=None,
        plan_ms=np.zeros(1),
    )


def test_first_contact_tells_where_the_other_road_user_touched():
    from tpp.metrics.rollout import first_contact

    steps = 11
    times = np.arange(steps) * 0.1
    present = np.ones(steps, dtype=bool)
    # a faster car from behind: 8 m back at 10 m/s against the ego's 5 m/s
    behind = np.stack(
        [-8.0 + 10.0 * times, np.zeros(steps), np.full(steps, 10.0), np.zeros(steps)], 1
    )
    # a car standing 8 m ahead
    ahead = np.tile([8.0, 0.0, 0.0, 0.0], (steps, 1))
    # a car drifting in from the left, level with the ego
    beside = np.stack([5.0 * times, 4.0 - 3.0 * times, np.full(steps, 5.0), np.zeros(steps)], 1)
    late = present.copy()
    late[:8] = False  # appears at step 8, standing where the ego gets to by then
    cases = [
        (behind, present, "rear-ended"),
        (ahead, present, "front"),
        (beside, present, "side"),
        (np.tile([4.0, 0.0, 0.0, 0.0], (steps, 1)), late, "appeared"),
    ]
    for track, valid, kind in cases:
        contact = first_contact(_contact_rollout(track, valid))
        assert contact["kind"] == kind, (kind, contact)
        assert collision_steps(_contact_rollout(track, valid))[contact["step"]]
    far = np.tile([50.0, 20.0, 0.0, 0.0], (steps, 1))
    assert first_contact(_contact_rollout(far, present)) == {"kind": "none"}


def test_clearance_and_close_calls_of_an_episode():
    from tpp.metrics.rollout import CLOSE_GAP, GAP_CAP, clearance, episode_metrics

    steps = 11
    times = np.arange(steps) * 0.1
    # a car alongside in the next lane, drifting from 2.0 m to 0.0 m between the boxes
    drifting = np.stack(
        [5.0 * times, 4.0 - 2.0 * times / times[-1], np.full(steps, 5.0), 0 * times], 1
    )
    rollout_ = _contact_rollout(drifting, np.ones(steps, dtype=bool))
    gap = clearance(rollout_)
    np.testing.assert_allclose(gap, 2.0 - 2.0 * times / times[-1], atol=1e-9)
    metrics = episode_metrics(rollout_)
    assert metrics["min_clearance_m"] == pytest.approx(0.0, abs=1e-9)
    assert metrics["close_rate"] == pytest.approx(100.0 * (gap < CLOSE_GAP).mean())
    assert metrics["close_rate"] == pytest.approx(100.0 * 3 / 11)  # 0.4, 0.2 and 0 m
    # far away, then absent from the log: the cap
    far = np.tile([50.0, 20.0, 0.0, 0.0], (steps, 1))
    valid = np.arange(steps) < 5
    assert (clearance(_contact_rollout(far, valid)) == GAP_CAP).all()
