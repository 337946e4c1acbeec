"""The rule-based peers `idm` and `pdm`: IDM along the route, proposals scored against the
forecast, the plan they hand the simulator, and their names in the registry and the CLI."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import shapely

from tpp.cli import build_parser, main
from tpp.config import PlannerConfig
from tpp.data.sources import load_episode_log, log_from_scene
from tpp.data.synthetic import make_scene
from tpp.maps.lanes import LaneMap
from tpp.maps.polyline import arc_length, resample
from tpp.metrics.rollout import collision_steps
from tpp.metrics.score import forecast_scores
from tpp.planner.rule_based import (
    CURVE_LAT_ACCEL,
    Centreline,
    RuleBasedPlanner,
    drive_proposals,
    ego_speed_limit,
    most_likely_future,
    on_the_road,
    proposal_tree,
    route_centreline,
)
from tpp.prediction.kinematic import ConstantVelocityPredictor
from tpp.registry import PLANNER_NAMES, make_planner
from tpp.sim.closed_loop import SimConfig, Simulation, rollout
from tpp.types import Agents, AgentType, EgoState, Scene, State

LANE_WIDTH = 3.5  # [m]
SPEED_LIMIT = 12.0  # [m/s]
CAR = np.array([4.5, 1.9])  # [m] length, width


def _road() -> LaneMap:
    """Three lanes along +x (centres y = -3.5, 0, 3.5), the drivable area exactly the lanes."""
    lines = [np.array([[-50.0, y], [500.0, y]]) for y in (-LANE_WIDTH, 0.0, LANE_WIDTH)]
    half = 1.5 * LANE_WIDTH
    return LaneMap.from_centerlines(
        lines, LANE_WIDTH, speed_limits=SPEED_LIMIT, drivable=shapely.box(-50, -half, 500, half)
    )


def _scene(speed: float, cars: list[tuple[float, float, float]] = ()) -> Scene:
    """The ego at the origin along +x on the middle lane, its route that lane; `cars` as
    `(x, y, speed)` heading +x, with a second of constant-speed history."""
    num_hist = 10
    t = 0.1 * np.arange(1 - num_hist, 1)
    states = np.array(
        [
            np.stack([x + v * t, np.full_like(t, y), np.full_like(t, v), 0 * t], -1)
            for x, y, v in cars
        ]
    ).reshape(len(cars), num_hist, 4)
    agents = Agents(
        states=states,
        valid=np.ones((len(cars), num_hist), bool),
        extent=np.tile(CAR, (len(cars), 1)),
        kind=np.full(len(cars), AgentType.VEHICLE),
    )
    return Scene(
        ego=EgoState(0.0, 0.0, speed, 0.0),
        agents=agents,
        lane_map=_road(),
        route=np.array([[-50.0, 0.0], [500.0, 0.0]]),
        speed_limit=SPEED_LIMIT,
    )


def _drive(scene: Scene, name: str, seconds: float, predictor: str = "cv"):
    simulation = Simulation.create(
        log_from_scene(scene), SimConfig(duration=seconds, spawn=0, agents="reactive")
    )
    return rollout(simulation, make_planner(name, predictor))


def test_idm_stops_behind_a_standing_car_on_the_route() -> None:
    result = _drive(_scene(10.0, [(45.0, 0.0, 0.0)]), "idm", 12.0)
    assert not collision_steps(result).any()
    ego = result.ego[-1]
    assert ego[State.V] < 0.3
    gap = result.agents[0, -1, State.X] - CAR[0] / 2 - (ego[State.X] + 4.5 / 2)
    assert 0.0 < gap < 4.0  # about IDM's minimum gap (1 m) behind it
    assert abs(result.ego[:, State.Y]).max() < 0.05  # on the centreline all along


def test_idm_keeps_the_speed_limit_on_a_free_road() -> None:
    at_limit = _drive(_scene(SPEED_LIMIT), "idm", 4.0)
    np.testing.assert_allclose(at_limit.ego[:, State.V], SPEED_LIMIT, atol=1e-6)
    slower = _drive(_scene(6.0), "idm", 15.0)
    speed = slower.ego[:, State.V]
    assert (np.diff(speed) > 0).all() and speed.max() <= SPEED_LIMIT
    assert speed[-1] > 0.9 * SPEED_LIMIT


def test_pdm_picks_the_lateral_offset_that_avoids_a_car_half_in_the_lane() -> None:
    # a standing car half in the ego's lane: its centre on the lane's left edge
    scene = _scene(8.0, [(30.0, LANE_WIDTH / 2, 0.0)])
    plan = make_planner("pdm", "cv").plan(scene)
    assert plan.trajectory[-1, State.Y] < -0.8  # to the right, away from it
    assert plan.trajectory[-1, State.V] > scene.ego.speed  # and on without braking
    assert plan.cost_terms["no_at_fault"] == 1.0 and plan.cost_terms["score"] == 1.0
    idm = make_planner("idm", "cv").plan(scene)  # the centreline alone: braking for it
    assert idm.trajectory[-1, State.Y] == pytest.approx(0.0, abs=1e-6)
    assert idm.trajectory[-1, State.V] < scene.ego.speed


def test_pdm_follows_the_best_scored_of_its_proposals() -> None:
    scene = _scene(8.0, [(30.0, LANE_WIDTH / 2, 0.0), (20.0, -LANE_WIDTH, 9.0)])
    planner = make_planner("pdm", "cv")
    plan = planner.plan(scene)
    # the proposals and their scores, rebuilt step by step from the module's parts
    sampler = planner.config.sampler
    fractions, offsets = planner.proposal_grid()
    centreline = route_centreline(scene, sampler)
    drive = dict(
        scene=scene,
        centreline=centreline,
        offsets=offsets,
        desired_speed=fractions * ego_speed_limit(scene),
        num_steps=sum(sampler.stage_steps),
        dt=sampler.dt,
        idm=planner.idm,
        limits=sampler.limits,
    )
    free = drive_proposals(**drive, agents=None, agent_extent=None)
    scenario = planner.predictor.predict(scene, proposal_tree(free, sampler))
    forecast = most_likely_future(scenario, scene)
    states = drive_proposals(**drive, agents=forecast.states, agent_extent=scenario.agent_extent)
    progress = states[:, -1, State.X] - states[:, 0, State.X]
    scores = forecast_scores(
        states,
        scene.ego.extent,
        forecast.states,
        scenario.agent_extent,
        scenario.agent_kind,
        progress,
        sampler.dt,
        scene.lane_map,
        scene.speed_limit,
    )["score"]
    assert len(scores) == 15 and scores.min() < scores.max()  # the scores tell them apart
    chosen = int(np.flatnonzero(np.all(np.isclose(states, plan.trajectory), axis=(1, 2)))[0])
    assert scores[chosen] == pytest.approx(scores.max(), abs=5e-3)
    assert plan.cost_terms["score"] == pytest.approx(scores[chosen])


def test_the_plan_is_one_node_per_stage_with_its_scenario_tree() -> None:
    scene = make_scene("highway", seed=0)
    for name in ("idm", "pdm"):
        plan = make_planner(name, "reactive").plan(scene)  # ego-conditioned
        tree = plan.ego_tree
        assert [stage.num_nodes for stage in tree.stages] == [1, 1]
        assert plan.policy is None and plan.stage_nodes == [0, 0]
        np.testing.assert_allclose(tree.path_states(plan.stage_nodes), plan.trajectory)
        assert len(plan.trajectory) == 21 and plan.trajectory[0] == pytest.approx(scene.ego.array)
        assert [s.states.shape[0] for s in plan.scenario_tree.stages] == [1, 1]
        assert set(plan.timing_ms) >= {"sample", "predict", "solve", "total"}
    assert not make_planner("idm", "cv").plan(scene).cost_terms  # idm scores nothing


def test_the_stage_layout_is_the_samplers() -> None:
    config = replace(
        PlannerConfig(),
        sampler=replace(PlannerConfig().sampler, stage_durations=(1.0, 1.0, 2.0)),
    )
    plan = make_planner("pdm", "kinematic", config).plan(make_scene("merge", seed=0))
    assert [stage.num_steps for stage in plan.ego_tree.stages] == [10, 10, 20]
    assert len(plan.trajectory) == 41


@pytest.mark.parametrize("name", ["idm", "pdm"])
@pytest.mark.parametrize(
    "source", ["synthetic:intersection?seed=0", "contingency:lead-brake?seed=0"]
)
def test_a_short_closed_loop_episode(name: str, source: str) -> None:
    simulation = Simulation.create(load_episode_log(source), SimConfig(duration=2.0))
    result = rollout(simulation, make_planner(name, "kinematic"))
    assert result.planner == name and result.num_steps == 20
    assert len(result.plan_ms) == 10 and np.isfinite(result.ego).all()
    assert result.ego[-1, State.V] >= 0


def test_registry_and_cli_know_the_peers(tmp_path) -> None:
    assert {"pdm", "idm"} <= set(PLANNER_NAMES)
    for name in ("pdm", "idm"):
        planner = make_planner(name, "cv")
        assert isinstance(planner, RuleBasedPlanner) and planner.name == name
        assert isinstance(planner.predictor, ConstantVelocityPredictor)
        assert build_parser().parse_args(["sim", "--planner", name]).planner == name
    with pytest.raises(ValueError, match="unknown planner 'mpc'"):
        make_planner("mpc")
    with pytest.raises(ValueError, match="unknown rule-based planner"):
        RuleBasedPlanner("tpp", ConstantVelocityPredictor())
    out = tmp_path / "plan.json"
    scene = "synthetic:highway?seed=0"
    argv = ["plan", "--scene", scene, "--planner", "pdm", "--predictor", "cv", "--json", str(out)]
    assert main(argv) == 0
    data = json.loads(out.read_text())
    assert data["planner"] == "pdm" and 0 <= data["plan"]["cost_terms"]["score"] <= 1


def test_the_desired_speed_slows_for_the_curves_ahead() -> None:
    radius = 10.0  # [m] a quarter turn after 60 m of straight road
    angle = np.linspace(0.0, np.pi / 2, 40)
    bend = np.stack([60 + radius * np.sin(angle), radius - radius * np.cos(angle)], axis=1)
    points = resample(np.vstack([[[0.0, 0.0]], bend, [[60 + radius, 40.0]]]), 1.0)
    speed = Centreline(points, arc_length(points), is_route_end=False).curve_speed()
    s = arc_length(points)
    in_turn = (s > 62) & (s < 72)
    assert speed[in_turn].min() == pytest.approx(np.sqrt(CURVE_LAT_ACCEL * radius), rel=0.1)
    assert speed[s < 5].min() > 2 * speed[in_turn].min()  # far before it: hardly slowed
    assert np.isinf(speed[-5:]).all()  # past it: a straight


def test_a_route_that_runs_off_the_map_goes_on_along_the_lanes() -> None:
    # a route that turns off the road at x = 100 m (a logged path's straight extension)
    route = np.array([[0.0, 0.0], [100.0, 0.0], [150.0, 50.0]])
    kept = on_the_road(route, 0.0, _road(), 200.0)
    assert np.abs(kept[:, 1]).max() < 1e-6 and kept[-1, 0] >= 299.0
    np.testing.assert_allclose(on_the_road(route[:2], 0.0, _road(), 200.0), route[:2])


def test_the_peers_settings_reach_their_proposals_and_bad_ones_are_named() -> None:
    from tpp.settings import apply, parse_assignments

    assignments = [
        "peers.speed_fractions=1,0.5",
        "peers.lateral_offsets=0,1.5",
        "peers.time_headway=2.5",
    ]
    config = apply(PlannerConfig(), parse_assignments(assignments, PlannerConfig))
    pdm = make_planner("pdm", "cv", config)
    fractions, offsets = pdm.proposal_grid()
    np.testing.assert_array_equal(fractions, [1.0, 1.0, 0.5, 0.5])
    np.testing.assert_array_equal(offsets, [0.0, 1.5, 0.0, 1.5])
    assert pdm.idm.time_headway == 2.5
    idm = make_planner("idm", "cv", config)
    assert [a.tolist() for a in idm.proposal_grid()] == [[1.0], [0.0]]
    scene = _scene(8.0, [(30.0, 0.0, 0.0)])
    # a longer headway keeps further back from the same leader
    default_gap = make_planner("idm", "cv").plan(scene).trajectory[-1, State.X]
    assert idm.plan(scene).trajectory[-1, State.X] < default_gap
    with pytest.raises(ValueError, match=r"PeerConfig\.speed_fractions must be > 0"):
        apply(PlannerConfig(), parse_assignments(["peers.speed_fractions=1,0"], PlannerConfig))
    with pytest.raises(ValueError, match=r"PeerConfig\.min_gap must be > 0"):
        apply(PlannerConfig(), parse_assignments(["peers.min_gap=-1"], PlannerConfig))
