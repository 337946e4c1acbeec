import itertools
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tpp.cli import main
from tpp.config import CostWeights, DynamicLimits, PlannerConfig, SamplerConfig
from tpp.data.synthetic import make_scene
from tpp.planner.cost import (
    TERM_NAMES,
    collision_penalty,
    headway_penalty,
    stage_costs,
)
from tpp.planner.tpp import PLANNER_NAMES, expected_cost, fixed_path_choice, plan_batch
from tpp.registry import make_planner, make_predictor
from tpp.sampler.tree import sample_scene_tree
from tpp.settings import apply, parse_assignments, read_toml
from tpp.types import Agents, EgoState, Scene, State


def _assert_feasible(plan, limits: DynamicLimits) -> None:
    trajectory = plan.trajectory
    assert np.isfinite(trajectory).all()
    assert len(trajectory) == 1 + sum(stage.num_steps for stage in plan.ego_tree.stages)
    assert (trajectory[:, State.V] >= -1e-9).all()
    assert (trajectory[:, State.V] <= limits.max_speed + 1e-6).all()
    for stage, node in zip(plan.ego_tree.stages, plan.stage_nodes):
        assert (stage.accel[node] <= limits.max_accel + 1e-6).all()
        assert (stage.accel[node] >= -limits.max_decel - 1e-6).all()
        assert (np.abs(stage.lat_accel[node]) <= limits.max_lat_accel + 1e-6).all()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(["highway", "merge", "intersection"]),
    seed=st.integers(0, 10_000),
    planner=st.sampled_from(PLANNER_NAMES),
    predictor=st.sampled_from(["cv", "kinematic", "reactive"]),
)
def test_random_synthetic_scenes_give_feasible_plans(name, seed, planner, predictor):
    scene = make_scene(name, seed=seed)
    config = PlannerConfig()
    plan = make_planner(planner, predictor, config).plan(scene)
    _assert_feasible(plan, config.sampler.limits)
    assert set(plan.cost_terms) == set(TERM_NAMES)
    assert np.isfinite(plan.value)
    assert set(plan.timing_ms) == {"sample", "predict", "cost", "solve", "total"}


def test_cost_terms_add_up_to_the_value():
    scene = make_scene("highway", seed=3)
    config = PlannerConfig()
    for name in PLANNER_NAMES:
        plan = make_planner(name, "kinematic", config).plan(scene)
        weighted = sum(
            getattr(config.cost, term) * value for term, value in plan.cost_terms.items()
        )
        if name in ("tpp", "nce"):  # both objectives are the expected cost
            assert weighted == pytest.approx(plan.value, rel=1e-9, abs=1e-6)


def test_tpp_expected_cost_is_no_worse_than_open_loop():
    scene = make_scene("merge", seed=1)
    config = PlannerConfig()
    predictor = make_predictor("reactive", config.predictor)
    tree = sample_scene_tree(scene, config.sampler)
    scenarios = predictor.predict(scene, tree)
    costs = stage_costs(scene, tree, scenarios, config.cost)
    prob = scenarios.prob_table([s.num_nodes for s in tree.stages])
    tpp = make_planner("tpp", predictor, config).plan(scene)
    for name in ("nce", "ncr", "ncg"):
        plan = make_planner(name, predictor, config).plan(scene)
        open_loop = expected_cost(
            prob, list(costs.total), plan.stage_nodes[0], fixed_path_choice(prob, plan.stage_nodes)
        )
        assert tpp.value <= open_loop + 1e-6


def test_collision_penalty_is_zero_far_and_grows_with_overlap():
    ego = np.zeros((1, 3, 4))
    ego[..., State.V] = 10.0
    extent = np.array([[4.5, 2.0]])
    distances = np.array([20.0, 6.0, 3.0, 0.0])
    agents = np.zeros((1, len(distances), 1, 3, 4))
    agents[:, :, 0, :, State.X] = distances[:, None]
    penalty = collision_penalty(ego, np.array([4.5, 2.0]), agents, extent, margin=1.0)[0, :, 0]
    assert penalty[0] == 0
    assert np.all(np.diff(penalty) > 0)


def test_collision_penalty_depends_on_the_closest_approach_only():
    ego = np.zeros((1, 1, 4))
    extent = np.array([4.5, 2.0])  # covered by circles of radius 1.25 at -1.5, 0 and 1.5 m
    gap = 0.3  # [m] between the closest circles
    agents = np.zeros((1, 2, 1, 1, 4))
    agents[0, 0, 0, 0, State.X] = 3.0 + 2.5 + gap  # ahead: one circle pair that close
    agents[0, 1, 0, 0, State.Y] = 2.5 + gap  # alongside: three pairs that close
    ahead, alongside = collision_penalty(ego, extent, agents, extent[None], margin=1.0)[0, :, 0]
    assert ahead == pytest.approx((1 - gap) ** 2) and alongside == pytest.approx(ahead)


def test_planner_avoids_a_stopped_car_ahead():
    scene = make_scene("highway", seed=0)
    ego = scene.ego
    states = np.zeros((1, 10, 4))
    ahead = np.array([ego.x + 45 * np.cos(ego.yaw), ego.y + 45 * np.sin(ego.yaw)])
    states[0, :, :2] = ahead
    states[0, :, State.YAW] = ego.yaw
    blocker = Agents(
        states=states, valid=np.ones((1, 10), bool), extent=np.array([[4.5, 2.0]]), kind=np.zeros(1)
    )
    blocked = Scene(
        ego=ego,
        agents=blocker,
        lane_map=scene.lane_map,
        route=scene.route,
        speed_limit=scene.speed_limit,
    )
    plan = make_planner("tpp", "cv").plan(blocked)
    assert plan.cost_terms["collision"] < 0.5
    end = plan.trajectory[-1]
    lateral = np.hypot(*(end[:2] - ahead))
    assert end[State.V] < ego.speed - 3 or lateral > 2.5


@pytest.mark.parametrize(
    "scene",
    [
        pytest.param(
            lambda s: Scene(ego=EgoState(0, 0, 0.0, 0), agents=Agents.empty(), lane_map=None),
            id="standstill-no-map-no-agents",
        ),
        pytest.param(
            lambda s: Scene(
                ego=EgoState(s.ego.x, s.ego.y + 80, 10.0, 0.3),
                agents=s.agents,
                lane_map=s.lane_map,
                route=s.route,
            ),
            id="ego-off-the-map",
        ),
        pytest.param(
            lambda s: Scene(
                ego=EgoState(*s.agents.current[0][:2], 12.0, s.agents.current[0][3]),
                agents=s.agents,
                lane_map=s.lane_map,
                route=s.route,
            ),
            id="agent-overlapping-ego",
        ),
    ],
)
def test_legitimate_odd_situations_still_give_a_valid_plan(scene):
    base = make_scene("highway", seed=2)
    plan = make_planner("tpp", "reactive").plan(scene(base))
    _assert_feasible(plan, DynamicLimits())


def test_bad_input_names_the_field():
    with pytest.raises(ValueError, match="speed"):
        EgoState(0, 0, -1.0, 0)
    with pytest.raises(ValueError, match="x"):
        EgoState(float("nan"), 0, 1.0, 0)
    states = np.zeros((1, 2, 4))
    states[0, 1, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        Agents(states=states, valid=np.ones((1, 2), bool), extent=np.ones((1, 2)), kind=np.zeros(1))
    with pytest.raises(ValueError, match=r"stage_durations\[0\]=1.05"):
        SamplerConfig(stage_durations=(1.05,), dt=0.1)
    with pytest.raises(ValueError, match="max_decel"):
        DynamicLimits(max_decel=-1.0)
    with pytest.raises(ValueError, match="planner"):
        make_planner("nope")


def test_cli_plan_writes_json_and_png(tmp_path):
    out_json, out_png = tmp_path / "plan.json", tmp_path / "plan.png"
    code = main(
        [
            "plan",
            "--scene",
            "synthetic:intersection?seed=4",
            "--json",
            str(out_json),
            "--png",
            str(out_png),
        ]
    )
    assert code == 0
    data = json.loads(out_json.read_text())
    stages = data["ego_tree"]["stages"]
    assert len(stages) == 2
    first = np.array(stages[0]["states"])
    second = np.array(stages[1]["states"])
    parent = np.array(stages[1]["parent"])
    np.testing.assert_allclose(second[:, 0], first[parent, -1], atol=1e-3)
    trajectory = np.array(data["plan"]["trajectory"])
    assert trajectory.shape == (21, 4)
    assert set(data["timing_ms"]) == {"sample", "predict", "cost", "solve", "total"}
    assert set(data["plan"]["cost_terms"]) == set(TERM_NAMES)
    assert len(data["scenario_tree"]["stages"]) == 2
    assert out_png.stat().st_size > 10_000


def test_cli_reports_a_bad_source(capsys):
    assert main(["plan", "--scene", "nowhere.txt"]) == 2
    assert "nowhere.txt" in capsys.readouterr().err


def test_cli_bench_writes_the_standard_keys(tmp_path, monkeypatch):
    import tpp.bench

    monkeypatch.setattr(tpp.bench, "sim_realtime_factor", lambda duration=8.0: 1.0)
    out = tmp_path / "bench.json"
    assert main(["bench", "--out", str(out), "--repeats", "2"]) == 0
    data = json.loads(out.read_text())
    keys = ("sample_ms", "cost_ms", "solve_ms", "plan_kinematic_ms", "sim_realtime_factor")
    for key in (*keys, "train_step_ms"):
        assert data[key] > 0
    assert data["ego_nodes"] <= 110 and data["scenario_leaves"] == 16 and data["agents"] == 12


def test_offroad_cost_sees_a_notch_between_the_footprints_corners():
    import shapely

    from tpp.geometry import box_corners
    from tpp.maps.lanes import LaneMap
    from tpp.planner.cost import _map_terms

    road = shapely.box(-50.0, -3.0, 50.0, 2.5)
    notch = shapely.box(0.95, 0.75, 1.35, 3.0)  # cut 1.75 m into the road's left edge
    lane_map = LaneMap.from_centerlines(
        [np.array([[-50.0, -0.25], [50.0, -0.25]])], 5.5, drivable=road.difference(notch)
    )
    extent = np.array([4.5, 1.9])
    weights = PlannerConfig().cost
    scene = make_scene("highway", seed=0, num_agents=0)
    scene = Scene(
        ego=EgoState(0.0, 0.0, 5.0, 0.0, length=extent[0], width=extent[1]),
        agents=scene.agents,
        lane_map=lane_map,
        name="notch",
    )
    for left_edge, is_covered in ((1.25, False), (-0.3, True)):  # the box's left side [m]
        states = np.array([[[0.0, left_edge - extent[1] / 2, 5.0, 0.0]] * 3])
        terms = _map_terms(scene, states, 0.1, weights.offroad_margin)
        corners = box_corners(states[0, :1, :2], states[0, :1, 3], extent)
        assert bool(lane_map.covers_footprints(corners)[0]) == is_covered
        assert (terms["offroad"][0] > 0) == (not is_covered), left_edge


@pytest.mark.parametrize("yaw", [0.0, 2.0])
def test_headway_penalty_counts_only_agents_close_ahead_in_the_ego_path(yaw):
    ego = np.zeros((1, 1, 4))
    ego[..., State.V], ego[..., State.YAW] = 20.0, yaw  # desired gap 20 m at 1 s
    extent = np.array([4.5, 2.0])
    # (ahead, left) in the ego's frame [m]: 15 ahead, 40 ahead, 15 ahead one lane over, behind,
    # overlapping
    places = np.array([[15.0, 0.0], [40.0, 0.0], [15.0, 3.5], [-15.0, 0.0], [3.0, 0.5]])
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    agents = np.zeros((1, len(places), 1, 1, 4))
    agents[:, :, 0, 0, :2] = places @ rotation.T
    agents[..., State.YAW] = yaw
    penalty = headway_penalty(ego, extent, agents, extent[None], time_gap=1.0)[0, :, 0]
    gap = 15.0 - 4.5
    np.testing.assert_allclose(penalty, [(1 - gap / 20.0) ** 2, 0.0, 0.0, 0.0, 1.0])


def test_headway_term_slows_a_close_follower_and_weight_0_turns_it_off():
    scene = make_scene("highway", seed=0)
    ego = scene.ego
    states = np.zeros((1, 10, 4))
    states[0, :, :2] = [ego.x + 12 * np.cos(ego.yaw), ego.y + 12 * np.sin(ego.yaw)]
    states[0, :, State.V], states[0, :, State.YAW] = ego.speed, ego.yaw
    leader = Agents(
        states=states, valid=np.ones((1, 10), bool), extent=np.array([[4.5, 2.0]]), kind=np.zeros(1)
    )
    close = Scene(ego=ego, agents=leader, lane_map=scene.lane_map, speed_limit=ego.speed + 5.0)
    plain = make_planner("tpp", "cv", PlannerConfig(cost=CostWeights(headway=0.0))).plan(close)
    assert plain.cost_terms["headway"] == 0.0
    careful = make_planner("tpp", "cv").plan(close)
    assert careful.cost_terms["headway"] > 0.0
    assert careful.trajectory[-1, State.V] < plain.trajectory[-1, State.V]


def test_stage_layout_settings_parse_from_the_command_line_and_toml(tmp_path):
    layered = parse_assignments(
        ["sampler.stage_durations=1,1,2", "sampler.max_children=10,4,2"], PlannerConfig
    )
    sampler = apply(PlannerConfig(), layered).sampler
    assert sampler.stage_steps == (10, 10, 20)
    assert sampler.stage_max_children == (10, 4, 2)
    single = apply(PlannerConfig(), parse_assignments(["sampler.max_children=6"], PlannerConfig))
    assert single.sampler.max_children == (6,)
    assert single.sampler.stage_max_children == (6, 6)
    toml = tmp_path / "layout.toml"
    toml.write_text("[sampler]\nstage_durations = [1.0, 1, 2]\nmax_children = 6\n")
    from_file = apply(PlannerConfig(), read_toml(toml, PlannerConfig)).sampler
    assert from_file.stage_durations == (1.0, 1.0, 2.0)
    assert from_file.max_children == (6,)
    with pytest.raises(ValueError, match=r"sampler.max_children=.*one per stage \(2\)"):
        apply(PlannerConfig(), parse_assignments(["sampler.max_children=10,4,2"], PlannerConfig))


def test_cli_plan_with_three_stages_of_different_lengths(tmp_path):
    out_json, out_png = tmp_path / "plan.json", tmp_path / "plan.png"
    argv = ["plan", "--scene", "synthetic:intersection?seed=4", "--predictor", "kinematic"]
    argv += ["--json", str(out_json), "--png", str(out_png)]
    argv += ["--set", "planner.sampler.stage_durations=1,1,2"]
    argv += ["--set", "planner.sampler.max_children=10,4,2"]
    assert main(argv) == 0
    data = json.loads(out_json.read_text())
    stages = data["ego_tree"]["stages"]
    assert len(stages) == 3
    assert [len(stage["states"][0]) for stage in stages] == [11, 11, 21]  # T_k + 1 rows
    for previous, stage in itertools.pairwise(stages):
        parent = np.array(stage["parent"])
        np.testing.assert_allclose(
            np.array(stage["states"])[:, 0], np.array(previous["states"])[parent, -1], atol=1e-3
        )
    assert np.array(data["plan"]["trajectory"]).shape == (41, 4)
    assert len(data["plan"]["stage_nodes"]) == 3
    assert len(data["scenario_tree"]["stages"]) == 3
    assert out_png.stat().st_size > 10_000


class CountingPredictor:
    """The kinematic predictor behind a `predict_batch` that counts its calls."""

    name = "counting"

    def __init__(self) -> None:
        self.inner = make_predictor("kinematic")
        self.batches: list[int] = []

    def predict(self, scene, ego_tree, relevant=None):
        return self.inner.predict(scene, ego_tree, relevant)

    def predict_batch(self, scenes, ego_trees, relevant):
        self.batches.append(len(scenes))
        return [self.inner.predict(*args) for args in zip(scenes, ego_trees, relevant)]


def test_planners_sharing_a_batching_predictor_predict_once_and_plan_as_alone():
    shared = CountingPredictor()
    scenes = [make_scene(name, seed=2) for name in ("highway", "merge", "intersection")]
    planners = [make_planner(name, shared) for name in ("tpp", "nce", "ncr")]
    planners.append(make_planner("pdm", shared))  # not a tree planner: plans alone
    planners.append(make_planner("ncg", "kinematic"))  # a predictor that does not batch
    scenes += [make_scene("highway", seed=3), make_scene("merge", seed=4)]
    plans = plan_batch(planners, scenes)
    assert shared.batches == [3]
    for planner, scene, plan in zip(planners, scenes, plans):
        alone = planner.plan(scene)
        assert plan.planner == planner.name
        np.testing.assert_array_equal(plan.trajectory, alone.trajectory)
        assert plan.value == pytest.approx(alone.value)
        assert plan.timing_ms["total"] == pytest.approx(
            sum(v for k, v in plan.timing_ms.items() if k != "total")
        )
    with pytest.raises(ValueError, match="2 planners for 1 scenes"):
        plan_batch(planners[:2], scenes[:1])
