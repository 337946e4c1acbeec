"""Random scenes, careless ones among them: planning gives a feasible plan or refuses the scene with
`SceneError`, never anything else (`benchmarks/fuzz_plan.py` runs the same at scale)."""

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tpp.config import PlannerConfig
from tpp.data.fuzz import plan_violations, random_scene
from tpp.data.sources import naming_the_source
from tpp.data.synthetic import make_scene
from tpp.maps import drivable
from tpp.maps.lanes import LaneMap
from tpp.planner.tpp import TreePlanner
from tpp.prediction.kinematic import KinematicPredictor
from tpp.prediction.reactive import ReactivePredictor
from tpp.types import Agents, EgoState, Scene, SceneError, State

CONFIG = PlannerConfig()
LIMITS = CONFIG.sampler.limits
SEEDS = st.integers(0, 2**32 - 1)


def plan_or_refuse(planner: TreePlanner, seed: int) -> None:
    """Plan a random scene; a refusal must be a `SceneError` with a message."""
    try:
        scene = random_scene(np.random.default_rng(seed))
        plan = planner.plan(scene)
    except SceneError as error:
        assert str(error)
        return
    assert plan_violations(plan, scene, LIMITS) == []


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=SEEDS)
def test_random_scenes_plan_feasibly_or_are_refused_kinematic(seed):
    plan_or_refuse(TreePlanner("tpp", KinematicPredictor(), CONFIG), seed)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=SEEDS)
def test_random_scenes_plan_feasibly_or_are_refused_reactive(seed):
    plan_or_refuse(TreePlanner("tpp", ReactivePredictor(), CONFIG), seed)


@pytest.mark.parametrize("index", [4942, 9616])
def test_route_children_of_slow_nodes_keep_the_heading_step(index):
    """Scenes of the 10 000-scene run (seed 0) whose route children, from a node braking to a
    stop or from a standing ego, once turned faster in one step than the yaw-rate limit allows."""
    scene = random_scene(np.random.default_rng([0, index]))
    for predictor in (KinematicPredictor(), ReactivePredictor()):
        plan = TreePlanner("tpp", predictor, CONFIG).plan(scene)
        assert plan_violations(plan, scene, LIMITS) == []


def test_the_generator_is_seeded_and_mostly_gives_scenes():
    def draw(seed):
        try:
            return random_scene(np.random.default_rng(seed))
        except SceneError:
            return None

    scenes = [draw(seed) for seed in range(60)]
    made = [scene for scene in scenes if scene is not None]
    assert 0.5 * len(scenes) < len(made) < len(scenes)  # broken inputs are drawn, but not mostly
    again = draw(next(seed for seed, scene in enumerate(scenes) if scene is not None))
    assert np.array_equal(again.agents.states, made[0].agents.states)
    assert again.ego == made[0].ego


def test_agents_absent_now_may_carry_nan_and_are_planned_around():
    scene = make_scene("highway", seed=1)
    agents = scene.agents
    states = agents.states.copy()
    valid = agents.valid.copy()
    states[0] = np.nan  # never observed: history padding
    valid[0] = False
    states[1, :-1] = np.nan  # observed only now
    valid[1, :-1] = False
    padded = dataclasses.replace(agents, states=states, valid=valid)
    scene = dataclasses.replace(scene, agents=padded)
    plan = TreePlanner("tpp", KinematicPredictor(), CONFIG).plan(scene)
    assert plan_violations(plan, scene, LIMITS) == []
    assert "agent_0" not in plan.scenario_tree.agent_ids


def _agents(**changes) -> Agents:
    fields = {
        "states": np.array([[[0.0, 0.0, 5.0, 0.0]]]),
        "valid": np.ones((1, 1), bool),
        "extent": np.array([[4.5, 2.0]]),
        "kind": np.zeros(1, int),
    }
    return Agents(**{**fields, **changes})


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: _agents(extent=np.array([[0.0, 2.0]])), "Agents.extent"),
        (lambda: _agents(extent=np.array([[4.5, -1.0]])), "Agents.extent"),
        (lambda: _agents(states=np.array([[[0.0, np.nan, 5.0, 0.0]]])), "non-finite"),
        (lambda: _agents(states=np.array([[[0.0, 0.0, -3.0, 0.0]]])), "speed"),
        (lambda: EgoState(x=np.inf, y=0.0, speed=1.0, yaw=0.0), "EgoState.x"),
        (lambda: EgoState(x=0.0, y=0.0, speed=1.0, yaw=0.0, width=0.0), "width"),
        (lambda: LaneMap.from_centerlines([], 3.5), "at least one lane"),
        (lambda: LaneMap.from_centerlines([np.zeros((4, 2))], 3.5), "lane 0"),
        (
            lambda: LaneMap.from_centerlines([[[0, 0], [10, 0]], [[0, 4], [0, 4]]], 3.5),
            "lane 1",
        ),
        (lambda: LaneMap.from_centerlines([[[0, 0], [np.nan, 0]]], 3.5), "non-finite"),
        (lambda: LaneMap.from_centerlines([[[0, 0], [10, 0]]], 0.0), "width"),
        (
            lambda: LaneMap.from_centerlines([[[0, 0], [10, 0]]], 3.5, speed_limits=-1.0),
            "speed limit",
        ),
        (
            lambda: Scene(
                ego=EgoState(x=0.0, y=0.0, speed=1.0, yaw=0.0),
                agents=Agents.empty(),
                speed_limit=np.nan,
            ),
            "Scene.speed_limit",
        ),
    ],
)
def test_broken_inputs_are_refused_by_name(make, message):
    with pytest.raises(SceneError, match=message):
        make()


def test_plan_violations_finds_what_is_broken():
    scene = make_scene("highway", seed=2)
    plan = TreePlanner("tpp", KinematicPredictor(), CONFIG).plan(scene)
    assert plan_violations(plan, scene, LIMITS) == []
    trajectory = plan.trajectory.copy()
    trajectory[3, State.V] = -1.0
    trajectory[5, State.YAW] += 0.5
    assert plan_violations(dataclasses.replace(plan, trajectory=trajectory), scene, LIMITS) == [
        "reversing",
        "heading_step",
    ]
    trajectory[4, State.X] = np.nan
    broken = dataclasses.replace(plan, trajectory=trajectory)
    assert plan_violations(broken, scene, LIMITS) == ["non_finite"]
    assert plan_violations(dataclasses.replace(plan, trajectory=trajectory[:0]), scene, LIMITS) == [
        "empty"
    ]
    stage = plan.ego_tree.stages[0]
    accel = stage.accel.copy()
    accel[plan.stage_nodes[0], 2] = LIMITS.max_accel + 1.0
    stages = (dataclasses.replace(stage, accel=accel), *plan.ego_tree.stages[1:])
    tree = dataclasses.replace(plan.ego_tree, stages=stages)
    assert plan_violations(dataclasses.replace(plan, ego_tree=tree), scene, LIMITS) == ["accel"]


def test_a_map_too_large_for_the_off_road_grid_gets_coarser_cells(monkeypatch):
    monkeypatch.setattr(drivable, "MAX_CELLS", 20_000)
    strip = LaneMap.from_centerlines([[[0.0, 0.0], [2_000.0, 0.0]]], 3.5).drivable
    field = drivable.DrivableField.from_geometry(strip)
    assert field.resolution > drivable.RESOLUTION
    assert field.signed.size <= 1.1 * 20_000
    on_lane, beside = field.signed_distance(np.array([[1_000.0, 0.0], [1_000.0, 30.0]]))
    assert on_lane > 0 > beside


def test_a_refused_scene_names_the_file_it_came_from():
    with pytest.raises(SceneError, match=r"^scenes/a\.xml: lane 0: width"):
        with naming_the_source("scenes/a.xml"):
            LaneMap.from_centerlines([[[0, 0], [10, 0]]], 0.0)
    with pytest.raises(SceneError, match=r"^scenes/a\.xml: bad$"):  # named once, not twice
        with naming_the_source("scenes/a.xml"):
            raise SceneError("scenes/a.xml: bad")
