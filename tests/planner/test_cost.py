"""Stage costs over stages of different lengths: each stage is integrated over its own steps;
the jerk term charges the step from the ego's acceleration into the first stage."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tpp.config import CostWeights
from tpp.dynamics import rollout
from tpp.maps import LaneMap
from tpp.planner.cost import TERM_NAMES, stage_costs, start_jerk
from tpp.prediction.kinematic import ConstantVelocityPredictor
from tpp.types import Agents, EgoStage, EgoState, EgoTree, Scene, State

DT = 0.1  # [s]
LANE_WIDTH = 3.5  # [m]


def straight_scene() -> Scene:
    """The ego at 10 m/s on the middle of three lanes, a slow car 25 m ahead in its lane (close
    to it at the end of 3 s), and a route along the lane."""
    lines = [np.array([[-50.0, y], [400.0, y]]) for y in (-LANE_WIDTH, 0.0, LANE_WIDTH)]
    history = np.zeros((1, 5, 4))
    history[0, :, State.X] = 25.0 - 2.0 * DT * np.arange(4, -1, -1)
    history[0, :, State.V] = 2.0
    agents = Agents(
        states=history, valid=np.ones((1, 5), bool), extent=np.array([[4.5, 2.0]]), kind=np.zeros(1)
    )
    return Scene(
        ego=EgoState(0.0, 0.0, 10.0, 0.0),
        agents=agents,
        lane_map=LaneMap.from_centerlines(lines, LANE_WIDTH),
        route=np.array([[0.0, 0.0], [400.0, 0.0]]),
    )


def path_segments(controls: np.ndarray, root: np.ndarray, num_steps: int) -> np.ndarray:
    """`(n, num_steps + 1, 4)` unicycle states of `n` paths under constant `controls` `(n, 2)`."""
    repeated = np.repeat(controls[:, None], num_steps, axis=1)
    return rollout(np.broadcast_to(root, (len(controls), 4)), repeated, DT)


def tree_of(paths: np.ndarray, accel: np.ndarray, stage_steps: tuple[int, ...]) -> EgoTree:
    """The ego tree whose stage-1 node is the paths' shared first segment (the paths must agree
    over it) and whose later stages are chains, one node per path: `paths` `(n, T + 1, 4)` cut
    into stages of `stage_steps`; `accel` `(n,)` each path's constant acceleration."""
    stages, start = [], 0
    for k, num_steps in enumerate(stage_steps):
        rows = paths[:, start : start + num_steps + 1]
        if k == 0:
            rows, parent = rows[:1], np.zeros(1, dtype=int)
        else:
            parent = np.zeros(len(paths), dtype=int) if k == 1 else np.arange(len(paths))
        values = np.repeat(accel[: len(rows), None], num_steps + 1, axis=1)
        zeros = np.zeros_like(values)
        stages.append(
            EgoStage(
                parent=parent,
                states=np.ascontiguousarray(rows),
                accel=values,
                yaw_rate=zeros,
                curvature=zeros,
                lat_accel=zeros,
                jerk=zeros,
                times=(start + np.arange(num_steps + 1)) * DT,
            )
        )
        start += num_steps
    return EgoTree(root=paths[0, 0].copy(), stages=tuple(stages), dt=DT)


def path_totals(costs, num_paths: int) -> dict[str, np.ndarray]:
    """Every term summed along each path of a `tree_of` tree (one scenario mode): `(n,)`."""
    totals = {}
    for name, per_stage in costs.terms.items():
        total = np.broadcast_to(per_stage[0][0, 0], num_paths).copy()
        for stage in per_stage[1:]:
            total += stage[:, 0]
        totals[name] = total
    return totals


def test_a_long_stage_costs_what_the_stages_it_spans_cost():
    """(1, 2) s and (1, 1, 1) s over the same paths give the same cost along each path, term by
    term: every stage is summed over its own steps, none over a fixed length."""
    scene = straight_scene()
    root = scene.ego.array
    # the paths share the first second (keep speed), then keep speed or brake gently
    first = path_segments(np.zeros((1, 2)), root, 10)
    after = path_segments(np.array([[0.0, 0.0], [-1.5, 0.0]]), first[0, -1], 20)
    paths = np.concatenate([np.repeat(first, 2, axis=0), after[:, 1:]], axis=1)  # (2, 31, 4)
    accel = np.array([0.0, -1.5])
    weights = CostWeights()
    predictor = ConstantVelocityPredictor()
    totals = {}
    for layout in ((10, 20), (10, 10, 10)):
        tree = tree_of(paths, accel, layout)
        costs = stage_costs(scene, tree, predictor.predict(scene, tree), weights)
        assert [c.shape for c in costs.total] == [(1, 1)] + [(2, 1)] * (len(layout) - 1)
        totals[layout] = path_totals(costs, 2)
    uneven, even = totals[(10, 20)], totals[(10, 10, 10)]
    assert uneven["collision"].max() > 0.0, "the scene must exercise the collision term"
    assert uneven["accel"][1] > 0.0 and uneven["progress"].min() < 0.0
    for name in TERM_NAMES:
        np.testing.assert_allclose(uneven[name], even[name], rtol=1e-9, atol=1e-9, err_msg=name)


def test_each_stage_is_summed_over_its_own_length():
    """Constant speed and acceleration: the speed and acceleration terms of a stage are its
    steps x dt x the squared value, for stages of 1, 2 and 0.5 s."""
    scene = Scene(ego=EgoState(0.0, 0.0, 12.0, 0.0), agents=Agents.empty(), speed_limit=15.0)
    paths = path_segments(np.zeros((1, 2)), scene.ego.array, 35)
    layout = (10, 20, 5)
    tree = tree_of(paths, np.array([0.5]), layout)
    costs = stage_costs(
        scene, tree, ConstantVelocityPredictor().predict(scene, tree), CostWeights()
    )
    for k, num_steps in enumerate(layout):
        assert costs.terms["speed"][k][0, 0] == pytest.approx(num_steps * DT * 3.0**2)
        assert costs.terms["accel"][k][0, 0] == pytest.approx(num_steps * DT * 0.5**2)
        # progress without route or goal is the distance travelled over the stage
        assert costs.terms["progress"][k][0, 0] == pytest.approx(-12.0 * num_steps * DT)


@pytest.mark.parametrize("speed, over", [(12.0, 0.0), (15.0, 0.0), (17.0, 2.0)])
def test_the_overspeed_term_charges_only_the_speed_above_the_limit(speed, over):
    """Constant speed: the overspeed term is steps x dt x the squared excess over the limit, 0 at
    or under it, while the speed term is symmetric."""
    scene = Scene(ego=EgoState(0.0, 0.0, speed, 0.0), agents=Agents.empty(), speed_limit=15.0)
    paths = path_segments(np.zeros((1, 2)), scene.ego.array, 20)
    tree = tree_of(paths, np.array([0.0]), (10, 10))
    costs = stage_costs(
        scene, tree, ConstantVelocityPredictor().predict(scene, tree), CostWeights()
    )
    for k in range(2):
        assert costs.terms["overspeed"][k][0, 0] == pytest.approx(10 * DT * over**2)
        assert costs.terms["speed"][k][0, 0] == pytest.approx(10 * DT * (speed - 15.0) ** 2)


@pytest.mark.parametrize("ego_accel", [0.0, 1.5, -3.0])
def test_the_jerk_term_charges_the_step_from_the_egos_acceleration(ego_accel):
    """A first-stage node that starts at another acceleration than the ego drives at pays the
    jerk of that step (`start_jerk`) on top of the jerk within its stage; later stages do not."""
    scene = straight_scene()
    root = scene.ego.array
    controls = np.array([[0.0, 0.0], [-2.0, 0.0]])
    paths = path_segments(controls, root, 20)
    tree = tree_of(paths, np.zeros(2), (10, 10))
    scenarios = ConstantVelocityPredictor().predict(scene, tree)
    steady = stage_costs(scene, tree, scenarios, CostWeights())
    moving = replace(scene, ego=replace(scene.ego, accel=ego_accel))
    costs = stage_costs(moving, tree, scenarios, CostWeights())
    np.testing.assert_allclose(start_jerk(moving, tree), [-ego_accel / DT])
    np.testing.assert_allclose(
        costs.terms["jerk"][0], steady.terms["jerk"][0] + (ego_accel / DT) ** 2 * DT
    )
    np.testing.assert_allclose(costs.terms["jerk"][1], steady.terms["jerk"][1])
    for name in TERM_NAMES:
        if name != "jerk":
            np.testing.assert_allclose(costs.terms[name][0], steady.terms[name][0])
