"""Agents that cannot come near any ego node are neither predicted nor costed, and the plan is
the one made with all of them (`tpp.planner.tpp.relevant_agents`)."""

import numpy as np
import pytest

import tpp.planner.tpp as tree_planner
from tpp.config import PlannerConfig
from tpp.data.sources import expand_sources, load_scene
from tpp.data.synthetic import parse_source
from tpp.planner.cost import stage_costs
from tpp.prediction.base import agent_reach, present_agents, select_agents
from tpp.registry import make_predictor
from tpp.sampler.tree import sample_scene_tree
from tpp.types import Scene

NUMPY_PREDICTORS = (
    "kinematic",
    "kinematic-single",
    "kinematic-lanes",
    "reactive",
    "reactive-brake",
)


def _plans(scene, predictor_name: str, monkeypatch):
    """TPP's plan of `scene` with culling and without."""
    config = PlannerConfig()
    planner = tree_planner.TreePlanner(
        "tpp", make_predictor(predictor_name, config.predictor), config
    )
    culled = planner.plan(scene)
    with monkeypatch.context() as patch:
        patch.setattr(tree_planner, "relevant_agents", lambda *args: None)
        whole = planner.plan(scene)
    return culled, whole


def _assert_same_plan(culled, whole) -> None:
    assert culled.stage_nodes == whole.stage_nodes
    np.testing.assert_array_equal(culled.trajectory, whole.trajectory)
    assert culled.value == pytest.approx(whole.value, rel=1e-12, abs=1e-12)
    for name, value in whole.cost_terms.items():
        assert culled.cost_terms[name] == pytest.approx(value, rel=1e-12, abs=1e-12), name


@pytest.fixture(scope="module")
def shared_scenes(shared_data) -> list[Scene]:
    """Every shared recorded scene at the replan `tpp plan` makes (loaded once: about 30 s)."""
    sources = expand_sources(
        [str(shared_data / "nuscenes_mini"), str(shared_data / "commonroad_ngsim")]
    )
    assert len(sources) > 60
    return [load_scene(source) for source in sources]


@pytest.mark.parametrize("predictor_name", ["kinematic", "reactive"])
def test_culling_keeps_the_plan_on_every_shared_scene(shared_scenes, predictor_name, monkeypatch):
    culled_agents = 0
    for scene in shared_scenes:
        culled, whole = _plans(scene, predictor_name, monkeypatch)
        _assert_same_plan(culled, whole)
        assert whole.scenario_tree.num_agents == present_agents(scene).num_agents
        culled_agents += whole.scenario_tree.num_agents - culled.scenario_tree.num_agents
    assert culled_agents > 500  # most scenes have agents far from every ego node


def test_culling_keeps_the_learned_plan_on_shared_scenes(shared_scenes, monkeypatch):
    pytest.importorskip("torch")
    scenes = shared_scenes[::6]
    assert sum(present_agents(scene).num_agents > 24 for scene in scenes) >= 4  # far tiles
    for scene in scenes:
        _assert_same_plan(*_plans(scene, "learned", monkeypatch))


def test_culling_keeps_the_plan_on_a_dense_synthetic_highway(monkeypatch):
    scene = parse_source("synthetic:highway?seed=3&num_agents=40")
    for predictor_name in NUMPY_PREDICTORS:
        culled, whole = _plans(scene, predictor_name, monkeypatch)
        _assert_same_plan(culled, whole)
        assert culled.scenario_tree.num_agents < whole.scenario_tree.num_agents


def _random_mask(num_agents: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random(num_agents) < 0.3


@pytest.mark.parametrize("predictor_name", [*NUMPY_PREDICTORS, "learned"])
def test_a_predictor_asked_for_some_agents_predicts_them_as_among_all(predictor_name):
    """Any subset, not only the reachable one: leaders, yield probabilities and the learned
    model's context still come from every agent."""
    if predictor_name == "learned":
        pytest.importorskip("torch")
    config = PlannerConfig()
    predictor = make_predictor(predictor_name, config.predictor)
    for seed, source in enumerate(
        ["synthetic:highway?seed=5&num_agents=40", "synthetic:intersection?seed=2&num_agents=30"]
    ):
        scene = parse_source(source)
        tree = sample_scene_tree(scene, config.sampler)
        everyone = predictor.predict(scene, tree)
        mask = _random_mask(everyone.num_agents, seed)
        some = predictor.predict(scene, tree, mask)
        expected = select_agents(everyone, mask)
        assert some.agent_ids == expected.agent_ids
        for stage, want in zip(some.stages, expected.stages):
            np.testing.assert_allclose(stage.states, want.states, rtol=0, atol=1e-9)
            np.testing.assert_allclose(stage.prob, want.prob, rtol=0, atol=1e-12)
        costs = stage_costs(scene, tree, some, config.cost)
        assert all(np.isfinite(total).all() for total in costs.total)


def _assert_within_reach(scene, tree, scenario_tree) -> None:
    agents = present_agents(scene)
    rows = [agents.ids.index(name) for name in scenario_tree.agent_ids]
    horizon = sum(stage.num_steps for stage in tree.stages) * tree.dt
    reach = agent_reach(agents, horizon)[rows]
    start = agents.current[rows, :2]
    for stage in scenario_tree.stages:
        moved = np.linalg.norm(stage.states[..., :2] - start[:, None], axis=-1)  # (E, M, A, T)
        assert (moved.max(axis=(0, 1, 3)) <= reach + 1e-9).all()


@pytest.mark.parametrize("predictor_name", [*NUMPY_PREDICTORS, "learned"])
def test_no_predictor_moves_an_agent_beyond_its_reach(shared_scenes, predictor_name):
    """The bound culling rests on (`agent_reach`), on recorded scenes of both datasets."""
    if predictor_name == "learned":
        pytest.importorskip("torch")
    config = PlannerConfig()
    predictor = make_predictor(predictor_name, config.predictor)
    for scene in shared_scenes[::4]:
        tree = sample_scene_tree(scene, config.sampler)
        _assert_within_reach(scene, tree, predictor.predict(scene, tree))
