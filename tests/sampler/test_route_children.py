"""The route children of the ego tree: drives along the route's centreline whose acceleration
moves from the parent's to a target at a bounded jerk."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tpp.config import SamplerConfig
from tpp.sampler.tree import ROUTE_JERK, sample_tree
from tpp.types import State

DT = 0.1  # [s]


def straight_route() -> np.ndarray:
    return np.array([[-50.0, 0.0], [500.0, 0.0]])


def children(root, route, config, stage=0):
    """The route children among the root's first-stage children: the last ones, in the order
    of `config.route_accels`."""
    tree = sample_tree(np.asarray(root, dtype=float), config, None, route)
    stage_nodes = tree.stages[stage]
    count = len(config.route_accels)
    return tree, stage_nodes, np.arange(stage_nodes.num_nodes)[-count:]


def test_speeds_follow_the_targets_at_a_bounded_jerk():
    config = SamplerConfig(stage_durations=(2.0,), max_children=(12,))
    _, stage, rows = children([0.0, 0.0, 10.0, 0.0], straight_route(), config)
    accel = stage.accel[rows]
    for target, series in zip(config.route_accels, accel):
        assert abs(series[0]) <= ROUTE_JERK * DT + 1e-9  # starts at the root's (0) acceleration
        assert np.isclose(series[-1], target)
        assert (np.abs(np.diff(series)) <= ROUTE_JERK * DT + 1e-9).all()
    # the speed each reaches: the integral of an acceleration ramping to its target
    for target, speed in zip(config.route_accels, stage.states[rows, -1, State.V]):
        ramp = np.clip(ROUTE_JERK * DT * np.arange(1, 21), 0.0, abs(target)) * np.sign(target)
        assert speed == pytest.approx(10.0 + ramp.sum() * DT, abs=1e-9)
    # on the route, heading along it
    np.testing.assert_allclose(stage.states[rows][..., State.Y], 0.0, atol=1e-9)
    np.testing.assert_allclose(stage.states[rows][..., State.YAW], 0.0, atol=1e-9)


def test_a_parent_beside_the_route_returns_to_it_smoothly():
    config = SamplerConfig(stage_durations=(1.0, 1.0, 1.0), max_children=(8,))
    root = [0.0, 1.2, 12.0, 0.0]
    tree = sample_tree(np.array(root), config, None, straight_route())
    # follow the constant-acceleration route child of each stage from the root
    node, offsets, headings = 0, [1.2], []
    keep = config.route_accels.index(0.0) - len(config.route_accels)
    for stage in tree.stages:
        mine = np.flatnonzero(stage.parent == node)
        node = mine[keep]
        offsets.append(stage.states[node, -1, State.Y])
        headings.append(stage.states[node, :, State.YAW])
    assert all(later < earlier for earlier, later in itertools.pairwise(offsets))
    # each stage restarts the return from where it stands, so after ROUTE_RETURN_TIME most of the
    # offset is gone, not all
    assert offsets[-1] < 0.15 * offsets[0]
    heading = np.concatenate(headings)
    assert heading[0] == 0.0  # it starts at the parent's heading
    assert (np.abs(np.diff(heading)) < 0.02).all()  # and turns smoothly


def test_on_a_curve_the_children_keep_to_it():
    radius = 60.0  # [m]
    angle = np.linspace(-0.2, 1.5, 400)
    route = radius * np.stack([np.sin(angle), 1.0 - np.cos(angle)], axis=1)
    start = angle.searchsorted(0.0)
    root = [*route[start], 10.0, 0.0]
    config = SamplerConfig(stage_durations=(2.0,), max_children=(12,))
    _, stage, rows = children(root, route, config)
    gap = np.abs(np.hypot(*(stage.states[rows][..., :2] - [0.0, radius]).T) - radius)
    assert gap.max() < 0.15
    turning = stage.states[rows][..., State.V] / radius  # [rad/s] the arc's at each speed
    np.testing.assert_allclose(stage.yaw_rate[rows][:, 2:-2], turning[:, 2:-2], atol=0.01)


def test_no_route_or_far_from_it_no_route_children():
    config = SamplerConfig(stage_durations=(1.0,), max_children=(30,))
    without = SamplerConfig(stage_durations=(1.0,), max_children=(30,), route_accels=())
    root = np.array([0.0, 0.0, 10.0, 0.0])
    plain = sample_tree(root, without, None, None)
    for route in (
        None,
        straight_route() + np.array([0.0, 50.0]),
        straight_route()[::-1],
    ):  # far, reversed
        tree = sample_tree(root, config, None, route)
        np.testing.assert_array_equal(tree.stages[0].states, plain.stages[0].states)


def test_route_children_are_kept_before_random_ones():
    config = SamplerConfig(stage_durations=(1.0,), max_children=(5,))
    tree = sample_tree(np.array([0.0, 0.0, 10.0, 0.0]), config, None, straight_route())
    end = tree.stages[0].states[:, -1]
    # two straight children and the three route children, nothing drawn at random
    assert tree.stages[0].num_nodes == 5
    np.testing.assert_allclose(end[2:, State.Y], 0.0, atol=1e-9)
