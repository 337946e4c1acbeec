"""Scenario-tree predictors: layout, probabilities, causal consistency and behaviour."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tpp.config import PredictorConfig
from tpp.dynamics import rollout
from tpp.prediction import (
    PREDICTORS,
    ConstantVelocityPredictor,
    KinematicPredictor,
    ReactivePredictor,
)
from tpp.prediction.kinematic import (
    LANE_CHANGE_PROB,
    LANE_CHANGE_SPEED,
    LaneChangePredictor,
    SingleBrakePredictor,
)
from tpp.prediction.reactive import Mode
from tpp.registry import make_predictor
from tpp.types import Agents, AgentType, EgoState, EgoTree, ScenarioTree, Scene, State
from trees import make_stage

DT = 0.1
STEPS = 10


def grow_stage(
    rng: np.random.Generator, parent_end: np.ndarray, parent: np.ndarray, steps: int = STEPS
) -> np.ndarray:
    """Smooth random unicycle segments `(n, steps + 1, 4)` from the parents' end states."""
    num = len(parent)
    accel = rng.uniform(-5.0, 2.0, num)
    yaw_rate = rng.uniform(-0.3, 0.3, num)
    controls = np.broadcast_to(np.stack([accel, yaw_rate], -1)[:, None], (num, steps, 2))
    return rollout(parent_end[parent], controls, DT)


def random_parents(rng: np.random.Generator, num_prev: int, num: int) -> np.ndarray:
    """Every previous node gets at least one child; sorted like the sampler's."""
    extra = rng.integers(0, num_prev, max(num - num_prev, 0))
    return np.sort(np.concatenate([np.arange(num_prev), extra]))


def random_tree(
    seed: int, sizes: tuple[int, ...] = (3, 7), root: np.ndarray | None = None
) -> EgoTree:
    rng = np.random.default_rng(seed)
    root = np.array([0.0, 0.0, 10.0, 0.0]) if root is None else root
    end = root[None]
    stages = []
    num_prev = 1
    for num in sizes:
        parent = random_parents(rng, num_prev, num)
        states = grow_stage(rng, end, parent)
        stages.append(make_stage(parent, states))
        end, num_prev = states[:, -1], num
    return EgoTree(root=root, stages=tuple(stages), dt=DT)


def make_agents(states: np.ndarray, present: np.ndarray | None = None) -> Agents:
    """Agents with a 3-step history ending at `states` `(A, 4)`."""
    states = np.asarray(states, dtype=float).reshape(-1, 4)
    num = len(states)
    hist = np.repeat(states[:, None], 3, axis=1)
    valid = np.ones((num, 3), bool)
    if present is not None:
        valid[:, -1] = present
    return Agents(
        states=hist,
        valid=valid,
        extent=np.tile([4.5, 2.0], (num, 1)),
        kind=np.full(num, AgentType.VEHICLE),
    )


def make_scene_(agent_states: np.ndarray, lane_map: object | None = None, **kw) -> Scene:
    ego = EgoState(x=0.0, y=0.0, speed=10.0, yaw=0.0)
    return Scene(ego=ego, agents=make_agents(agent_states, **kw), lane_map=lane_map)


def traffic_scene(seed: int, num_agents: int = 6) -> Scene:
    rng = np.random.default_rng(seed)
    states = np.stack(
        [
            rng.uniform(-40, 60, num_agents),
            rng.choice([-3.5, 0.0, 3.5], num_agents) + rng.normal(0, 0.3, num_agents),
            rng.uniform(0, 15, num_agents),
            rng.normal(0, 0.05, num_agents),
        ],
        axis=1,
    )
    return make_scene_(states)


def lane_map_or_none():
    try:
        from tpp.maps import LaneMap
    except ImportError:
        return None
    xs = np.linspace(-100.0, 300.0, 81)
    lines = [np.stack([xs, np.full_like(xs, y)], 1) for y in (-3.5, 0.0, 3.5)]
    return LaneMap.from_centerlines(lines, 3.5, speed_limits=15.0)


ALL = [
    "cv",
    "ctr",
    "kinematic",
    "kinematic-single",
    "kinematic-lanes",
    "reactive",
    "reactive-brake",
]


def predictors() -> list:
    return [
        ConstantVelocityPredictor(),
        KinematicPredictor(),
        SingleBrakePredictor(),
        SingleBrakePredictor(PredictorConfig(single_brake_agents=1)),
        LaneChangePredictor(),
        ReactivePredictor(num_modes=1),
        ReactivePredictor(num_modes=2),
        ReactivePredictor(),
        ReactivePredictor(num_modes=4),
        make_predictor("reactive-brake"),
        ReactivePredictor(PredictorConfig(is_ego_conditioned=False)),
    ]


def check_layout(tree: ScenarioTree, ego_tree: EgoTree, num_agents: int) -> None:
    assert tree.num_stages == ego_tree.num_stages
    assert tree.num_agents == num_agents
    num_prev = 1
    for scen, ego in zip(tree.stages, ego_tree.stages):
        num_ego = ego.num_nodes if tree.is_ego_conditioned else 1
        num_modes = num_prev * scen.branching
        assert scen.states.shape == (num_ego, num_modes, num_agents, ego.num_steps, 4)
        assert scen.prob.shape == (num_ego, num_modes)
        assert np.isfinite(scen.states).all()
        assert (scen.states[..., State.V] >= 0).all()
        assert (scen.prob > 0).all()
        groups = scen.prob.reshape(num_ego, num_prev, scen.branching).sum(-1)
        np.testing.assert_allclose(groups, 1.0, atol=1e-12)
        num_prev = num_modes


@pytest.mark.parametrize("predictor", predictors(), ids=lambda p: p.name)
@pytest.mark.parametrize("with_map", [False, True])
def test_layout_and_probabilities(predictor, with_map):
    lane_map = lane_map_or_none() if with_map else None
    if with_map and lane_map is None:
        pytest.skip("tpp.maps not available")
    scene = dataclasses.replace(traffic_scene(0), lane_map=lane_map)
    ego_tree = random_tree(1, (4, 9))
    tree = predictor.predict(scene, ego_tree)
    check_layout(tree, ego_tree, 6)
    assert tree.agent_ids == scene.agents.ids
    again = predictor.predict(scene, ego_tree)
    for a, b in zip(tree.stages, again.stages):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.prob, b.prob)


def test_registry_and_errors(tmp_path):
    assert set(ALL) <= set(PREDICTORS)
    for name in ALL:
        assert make_predictor(name).name == name
    config = PredictorConfig(keep_prob=0.7)
    assert make_predictor("kinematic", config).mode_prob[0] == 0.7
    with pytest.raises(ValueError, match="cv"):
        make_predictor("nonsense")
    checkpoint = tmp_path / "model.pt"
    checkpoint.write_bytes(b"")
    try:
        import tpp.learning.learned  # noqa: F401
    except ImportError:
        with pytest.raises(ValueError, match="checkpoint"):
            make_predictor(str(checkpoint))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    sizes=st.sampled_from([(1, 2), (2, 5), (3, 3, 6), (4, 8)]),
    predictor_index=st.integers(0, len(predictors()) - 1),
)
def test_causal_consistency(seed, sizes, predictor_index):
    """Two ego trees equal in stages 1..k and different afterwards get equal scenarios up to k."""
    predictor = predictors()[predictor_index]
    rng = np.random.default_rng(seed)
    scene = traffic_scene(seed, num_agents=int(rng.integers(1, 7)))
    scene = dataclasses.replace(
        scene,
        ego=EgoState(x=0.0, y=float(rng.choice([-3.5, 0.0])), speed=10.0, yaw=0.0),
    )
    tree_a = random_tree(seed, sizes, root=scene.ego.array)
    k = int(rng.integers(1, len(sizes)))  # stages 1..k shared
    other = random_tree(seed + 1, sizes, root=scene.ego.array)
    stages = list(tree_a.stages[:k])
    end = stages[-1].states[:, -1]
    for stage in other.stages[k:]:
        parent = random_parents(rng, len(end), stage.num_nodes)
        states = grow_stage(rng, end, parent)
        stages.append(make_stage(parent, states))
        end = states[:, -1]
    tree_b = EgoTree(root=tree_a.root, stages=tuple(stages), dt=DT)
    pred_a = predictor.predict(scene, tree_a)
    pred_b = predictor.predict(scene, tree_b)
    for j in range(k):
        np.testing.assert_array_equal(pred_a.stages[j].states, pred_b.stages[j].states)
        np.testing.assert_array_equal(pred_a.stages[j].prob, pred_b.stages[j].prob)


def test_ancestry_only_stage_two_depends_on_own_segment():
    """Changing one stage-2 node changes only that node's stage-2 predictions."""
    scene = dataclasses.replace(
        make_scene_(np.array([[-15.0, 0.0, 12.0, 0.0], [-20.0, 3.5, 12.0, 0.0]])),
    )
    tree = random_tree(3, (2, 4))
    states = tree.stages[1].states.copy()
    states[2, 1:, State.V] *= 0.5
    changed = EgoTree(
        root=tree.root,
        stages=(tree.stages[0], dataclasses.replace(tree.stages[1], states=states)),
        dt=DT,
    )
    pred = ReactivePredictor().predict(scene, tree)
    pred_c = ReactivePredictor().predict(scene, changed)
    keep = np.arange(4) != 2
    np.testing.assert_array_equal(pred.stages[0].states, pred_c.stages[0].states)
    np.testing.assert_array_equal(pred.stages[1].states[keep], pred_c.stages[1].states[keep])
    np.testing.assert_array_equal(pred.stages[1].prob[keep], pred_c.stages[1].prob[keep])


def test_cv_is_straight_constant_speed():
    agent = np.array([[5.0, 2.0, 8.0, 0.3]])
    tree = ConstantVelocityPredictor().predict(make_scene_(agent), random_tree(0, (2, 3)))
    path = np.concatenate([s.states[0, 0, 0] for s in tree.stages])  # (20, 4)
    t = np.arange(1, 21) * DT
    np.testing.assert_allclose(path[:, State.X], 5.0 + 8.0 * t * np.cos(0.3), atol=1e-9)
    np.testing.assert_allclose(path[:, State.Y], 2.0 + 8.0 * t * np.sin(0.3), atol=1e-9)
    np.testing.assert_allclose(path[:, State.V], 8.0)
    np.testing.assert_allclose(path[:, State.YAW], 0.3)


def test_ctr_keeps_speed_and_the_yaw_rate_now():
    rate = 0.2  # [rad/s]
    yaw = 3.1 + rate * DT * np.arange(-4, 1)  # crosses +pi at the last step
    hist = np.zeros((2, 5, 4))
    hist[:, :, State.V] = 8.0
    hist[:, :, State.YAW] = np.arctan2(np.sin(yaw), np.cos(yaw))
    valid = np.ones((2, 5), bool)
    valid[1, -3] = False  # too short a record: no turn
    agents = Agents(
        states=hist, valid=valid, extent=np.tile([4.5, 2.0], (2, 1)), kind=np.zeros(2, int)
    )
    scene = Scene(ego=EgoState(x=0.0, y=0.0, speed=10.0, yaw=0.0), agents=agents)
    tree = make_predictor("ctr").predict(scene, random_tree(0, (2, 3)))
    path = np.concatenate([s.states[0, 0] for s in tree.stages], axis=1)  # (2, 20, 4)
    turned = np.unwrap(np.concatenate([hist[:, -1:, State.YAW], path[..., State.YAW]], 1), axis=1)
    np.testing.assert_allclose(np.diff(turned, axis=1), [[rate * DT] * 20, [0.0] * 20], atol=1e-9)
    np.testing.assert_allclose(path[..., State.V], 8.0)


def test_kinematic_braking_stops_and_never_reverses():
    agent = np.array([[0.0, 0.0, 2.0, 0.0]])
    tree = KinematicPredictor().predict(make_scene_(agent), random_tree(0, (2, 3, 3)))
    assert [s.branching for s in tree.stages] == [2, 2, 2]
    brake = np.concatenate([s.states[0, m, 0] for s, m in zip(tree.stages, (1, 3, 7))])
    keep = np.concatenate([s.states[0, 0, 0] for s in tree.stages])
    assert brake[-1, State.V] == 0.0
    assert (np.diff(brake[:, State.X]) >= 0).all()
    assert (np.diff(brake[:, State.V]) <= 0).all()
    np.testing.assert_allclose(keep[:, State.V], 2.0)
    np.testing.assert_allclose(tree.stages[0].prob, [[0.6, 0.4]])
    np.testing.assert_allclose(tree.stages[1].prob, [[0.6, 0.4, 0.6, 0.4]])


def test_single_brake_modes_brake_one_agent_ahead_each():
    # ahead of the ego at 30, 10 and 50 m (moving), 5 m ahead but parked, 8 m behind (moving)
    agents = np.array(
        [
            [30.0, 0.0, 8.0, 0.0],
            [10.0, 3.5, 8.0, 0.0],
            [50.0, 0.0, 8.0, 0.0],
            [5.0, -3.5, 0.0, 0.0],
            [-8.0, 0.0, 12.0, 0.0],
        ]
    )
    config = PredictorConfig(single_brake_agents=2, keep_prob=0.5, brake_decel=3.0)
    tree = SingleBrakePredictor(config).predict(make_scene_(agents), random_tree(0, (2, 3)))
    assert [s.branching for s in tree.stages] == [3, 3]
    np.testing.assert_allclose(tree.stages[0].prob, [[0.5, 0.25, 0.25]])
    speed_end = tree.stages[0].states[0, :, :, -1, State.V]  # (modes, agents) after 1 s
    expected = np.tile(agents[:, State.V], (3, 1))
    expected[1, 1] = 8.0 - 3.0  # mode 1: the nearest moving agent ahead brakes alone
    expected[2, 0] = 8.0 - 3.0  # mode 2: the next one
    np.testing.assert_allclose(speed_end, expected, atol=1e-9)
    # stage 2 continues each parent: leaf (1, 1) has agent 1 brake on, (1, 0) keeps its speed
    second = tree.stages[1].states[0, :, :, -1, State.V]
    np.testing.assert_allclose(second[4, 1], 8.0 - 6.0, atol=1e-9)
    np.testing.assert_allclose(second[3, 1], 8.0 - 3.0, atol=1e-9)
    np.testing.assert_allclose(second[0], agents[:, State.V], atol=1e-9)


def test_single_brake_without_agents_ahead_is_constant_velocity():
    behind = np.array([[-10.0, 0.0, 9.0, 0.0], [-30.0, 3.5, 12.0, 0.1]])
    scene, ego_tree = make_scene_(behind), random_tree(0, (2, 3))
    tree = SingleBrakePredictor().predict(scene, ego_tree)
    assert [s.branching for s in tree.stages] == [1, 1]
    for a, b in zip(tree.stages, ConstantVelocityPredictor().predict(scene, ego_tree).stages):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.prob, b.prob)
    with pytest.raises(ValueError, match="single_brake_agents"):
        PredictorConfig(single_brake_agents=0)


def braking_agent_scene() -> Scene:
    """An agent that braked at 6 m/s^2 over its last 0.4 s (10 m/s now), the ego beside it."""
    speed = 12.0 - 0.6 * np.arange(5)
    x = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * DT)]) - 20.0
    history = np.stack([x, np.zeros(5), speed, np.zeros(5)], axis=-1)[None]
    agents = Agents(
        states=history,
        valid=np.ones((1, 5), bool),
        extent=np.array([[4.5, 2.0]]),
        kind=np.array([AgentType.VEHICLE]),
    )
    return Scene(ego=EgoState(x=0.0, y=20.0, speed=10.0, yaw=0.0), agents=agents)


def braking_ego_tree(start_x: float, speed: float, accels: list[float]) -> EgoTree:
    root = np.array([start_x, 0.0, speed, 0.0])
    num = len(accels)
    controls = np.zeros((num, STEPS, 2))
    controls[..., 0] = np.asarray(accels)[:, None]
    s1 = rollout(np.tile(root, (num, 1)), controls, DT)
    s2 = rollout(s1[:, -1], controls, DT)
    return EgoTree(
        root=root,
        stages=(make_stage(np.zeros(num), s1), make_stage(np.arange(num), s2)),
        dt=DT,
    )


@pytest.mark.parametrize("with_map", [False, True])
def test_reactive_agent_behind_yields_to_braking_ego(with_map):
    lane_map = lane_map_or_none() if with_map else None
    if with_map and lane_map is None:
        pytest.skip("tpp.maps not available")
    agent = np.array([[-20.0, 0.2, 12.0, 0.0]])  # 20 m behind the ego, same lane
    scene = make_scene_(agent, lane_map=lane_map)
    ego_tree = braking_ego_tree(0.0, 12.0, [-6.0, 0.0])  # node 0 brakes hard, node 1 cruises
    tree = ReactivePredictor().predict(scene, ego_tree)
    for stage in tree.stages:
        v = stage.states[..., 0, :, State.V]  # (E, M, T)
        yield_, no_yield = v[0, Mode.YIELD], v[0, Mode.NO_YIELD]
        assert (yield_ <= no_yield + 1e-9).all()
    v2 = tree.stages[1].states[0, :, 0, -1, State.V]
    assert v2[0] < v2[4] - 1.0  # yield then yield vs. no-yield then no-yield
    # the agent is not rear-ending the braking ego in the yield branch
    ego_x = ego_tree.stages[1].states[0, 1:, State.X]
    agent_x = tree.stages[1].states[0, 0, 0, :, State.X]
    assert (ego_x - agent_x > 4.5).all()
    # the probability of yielding is higher when the ego is close and slow ahead
    assert tree.stages[1].prob[0, 0] > tree.stages[1].prob[1, 0]


def test_reactive_yields_to_ego_merging_in():
    agent = np.array([[-12.0, 0.0, 12.0, 0.0]])
    scene = make_scene_(agent)
    root = np.array([0.0, 3.5, 8.0, 0.0])
    rows = np.arange(STEPS + 1) * DT
    merging = np.stack(
        [8.0 * rows, 3.5 - 3.0 * rows, np.full_like(rows, 8.0), np.full_like(rows, -0.3)], -1
    )
    staying = np.stack([8.0 * rows, np.full_like(rows, 3.5), np.full_like(rows, 8.0), 0 * rows], -1)
    stage1 = make_stage(np.zeros(2), np.stack([merging, staying]))
    tree = ReactivePredictor(num_modes=2).predict(
        scene, EgoTree(root=root, stages=(stage1,), dt=DT)
    )
    v = tree.stages[0].states[:, :, 0, -1, State.V]
    assert v[0, 0] < v[0, 1]  # merging ego: the yielding agent is slower
    assert v[1, 0] == v[1, 1]  # ego keeps its lane: no difference
    assert tree.stages[0].prob[0, 0] > tree.stages[0].prob[1, 0] == 0.5


def test_reactive_carries_on_braking_under_way():
    scene = braking_agent_scene()
    agents, speed = scene.agents, scene.agents.states[0, :, State.V]
    tree = ReactivePredictor().predict(scene, random_tree(0, (3, 6)))
    first = tree.stages[0].states[:, Mode.YIELD, 0, -1, State.V]
    assert (first < speed[-1] - 5.0).all()  # the yield mode keeps braking for a second
    constant = np.repeat(agents.states[:, -1:], 5, axis=1)
    steady = dataclasses.replace(scene, agents=dataclasses.replace(agents, states=constant))
    cruising = ReactivePredictor().predict(steady, random_tree(0, (3, 6)))
    no_yield = cruising.stages[0].states[:, Mode.NO_YIELD, 0, -1, State.V]
    assert (no_yield > speed[-1]).all()  # the same agent at a steady speed: IDM speeds it up


def test_reactive_brake_mode_brakes_every_agent_to_a_stop():
    scene = traffic_scene(2)
    ego_tree = random_tree(0, (3, 6))
    braking = make_predictor("reactive-brake", PredictorConfig(brake_decel=3.0))
    tree = braking.predict(scene, ego_tree)
    plain = ReactivePredictor(num_modes=4).predict(scene, ego_tree)
    speed = scene.agents.current[:, State.V]
    for k, (stage, plain_stage) in enumerate(zip(tree.stages, plain.stages)):
        # paths of the other modes are reactive's; the fourth brakes instead of hurrying
        path = np.arange(stage.num_modes)[:, None] // 4 ** np.arange(k + 1) % 4
        other = (path != 3).all(axis=1)
        np.testing.assert_allclose(stage.states[:, other], plain_stage.states[:, other])
        groups = stage.prob.reshape(stage.prob.shape[0], -1, 4)
        np.testing.assert_allclose(groups[..., 3], 0.2)
    first = tree.stages[0].states[:, 3, :, -1, State.V]  # (ego nodes, agents) after 1 s
    assert (first <= np.maximum(speed - 3.0, 0.0) + 1e-9).all()
    brake_brake = tree.stages[1].states[:, 3 * 4 + 3, :, -1, State.V]
    assert (brake_brake <= np.maximum(speed - 6.0, 0.0) + 1e-9).all()
    assert (brake_brake >= 0.0).all()


def test_reactive_unconditioned_ignores_ego():
    scene = traffic_scene(4)
    predictor = ReactivePredictor(PredictorConfig(is_ego_conditioned=False))
    a = predictor.predict(scene, random_tree(0, (3, 6)))
    b = predictor.predict(scene, random_tree(99, (5, 12)))
    assert not a.is_ego_conditioned
    for sa, sb in zip(a.stages, b.stages):
        assert sa.states.shape[0] == 1
        np.testing.assert_array_equal(sa.states, sb.states)
        np.testing.assert_array_equal(sa.prob, sb.prob)


def test_reactive_follows_lane_and_leader():
    lane_map = lane_map_or_none()
    if lane_map is None:
        pytest.skip("tpp.maps not available")
    # a follower 15 m behind a stopped car, 1 m off its lane centre
    agents = np.array([[40.0, 1.0, 10.0, 0.0], [60.0, 0.0, 0.0, 0.0]])
    scene = make_scene_(agents, lane_map=lane_map)
    ego_tree = braking_ego_tree(0.0, 10.0, [0.0])
    tree = ReactivePredictor(num_modes=2).predict(scene, ego_tree)
    follower = np.concatenate([s.states[0, 0, 0] for s in tree.stages])
    assert follower[-1, State.V] < 10.0 - 2.0  # brakes for the stopped leader
    assert abs(follower[-1, State.Y]) < 1.0  # drifts toward the lane centre
    assert follower[-1, State.X] < 60.0 - 4.5


def test_lane_change_mode_heads_for_the_neighbour_lane_at_its_sideways_speed():
    """Three lanes at y = -3.5, 0, 3.5: the car on the left lane can only change right, the one in
    the middle goes left (no sideways motion), a parked car and one off the lanes keep still or
    straight; the other modes are "kinematic"'s."""
    lane_map = lane_map_or_none()
    if lane_map is None:
        pytest.skip("tpp.maps not available")
    agents = np.array(
        [
            [-20.0, 3.5, 12.0, 0.0],
            [10.0, 0.0, 8.0, 0.0],
            [30.0, -3.5, 0.0, 0.0],
            [0.0, 20.0, 9.0, 0.0],
        ]
    )
    scene = make_scene_(agents, lane_map)
    ego_tree = random_tree(0, (2, 4))
    tree = LaneChangePredictor().predict(scene, ego_tree)
    keep = 0.6
    np.testing.assert_allclose(
        tree.stages[0].prob[0],
        [keep * (1 - LANE_CHANGE_PROB), (1 - keep) * (1 - LANE_CHANGE_PROB), LANE_CHANGE_PROB],
    )
    first = tree.stages[0].states[0]  # (3 modes, A, T, 4)
    plain = KinematicPredictor().predict(scene, ego_tree).stages[0].states[0]
    np.testing.assert_array_equal(first[:2], plain)
    sideways = first[2, :, -1, State.Y] - agents[:, State.Y]
    # turned over 0.3 s, then LANE_CHANGE_SPEED sideways: about 0.85 m after 1 s
    assert sideways[0] == pytest.approx(-LANE_CHANGE_SPEED * 0.85, abs=0.1)
    assert sideways[1] == pytest.approx(LANE_CHANGE_SPEED * 0.85, abs=0.1)
    assert sideways[2] == 0.0 and sideways[3] == 0.0  # parked; off every lane
    speed = np.hypot(*np.diff(first[2, 0, :, :2], axis=0).T) / DT
    np.testing.assert_allclose(speed, 12.0, rtol=1e-9)  # at constant speed
    # changing on in the next stage keeps the heading it turned onto
    change_change = tree.stages[1].states[0, 8, 0, :, State.YAW]
    np.testing.assert_allclose(change_change, first[2, 0, -1, State.YAW], atol=1e-9)


def test_lane_change_needs_a_map():
    agent = np.array([[-20.0, 3.5, 12.0, 0.0]])
    tree = LaneChangePredictor().predict(make_scene_(agent), random_tree(0, (2, 4)))
    states = tree.stages[0].states[0, :, 0]
    np.testing.assert_array_equal(states[2], states[0])  # the change mode keeps its lane


def test_reactive_deviate_mode_changes_lane():
    agent = np.array([[-30.0, 0.0, 12.0, 0.0]])
    tree = ReactivePredictor(num_modes=3).predict(make_scene_(agent), random_tree(0, (2, 4)))
    y = tree.stages[1].states[0, :, 0, -1, State.Y]
    assert y[8] > 0.5  # deviate, deviate: drifts left
    assert abs(y[4]) < 1e-9  # no-yield, no-yield: stays


def test_reactive_completes_a_lane_change_under_way():
    lane_map = lane_map_or_none()
    if lane_map is None:
        pytest.skip("tpp.maps not available")
    # 0.8 m left of the middle lane's centre, heading 0.1 rad left at 15 m/s (1.5 m/s sideways);
    # a second car 0.3 m right of centre creeping right (0.4 m/s sideways), a third straight
    agents = np.array(
        [[-30.0, 0.8, 15.0, 0.1], [-60.0, -0.3, 15.0, -0.027], [-90.0, 0.0, 15.0, 0.0]]
    )
    tree = ReactivePredictor(num_modes=3).predict(
        make_scene_(agents, lane_map=lane_map), random_tree(0, (2, 4))
    )
    y = tree.stages[1].states[0, :, :, -1, State.Y]  # (M, A) at the horizon
    keep, deviate = y[Mode.NO_YIELD * 3 + Mode.NO_YIELD], y[Mode.DEVIATE * 3 + Mode.DEVIATE]
    assert keep[0] > 2.5  # goes on into the left lane (centre 3.5 m) without deviating
    assert deviate[0] < keep[0] - 1.0  # its deviation turns back
    assert abs(keep[1]) < 0.5  # a small drift is no lane change ...
    assert deviate[1] < -0.5  # ... but its deviation goes the way it drifts
    assert abs(keep[2]) < 1e-6 and deviate[2] > 0.5  # straight: deviates left


def fork_map():
    from tpp.maps import LaneMap

    angle = np.linspace(0.0, np.pi / 2, 30)
    turn = np.stack([50.0 + 20.0 * np.sin(angle), 20.0 - 20.0 * np.cos(angle)], 1)
    approach = np.stack([np.linspace(0.0, 50.0, 11), np.zeros(11)], 1)
    straight = np.stack([np.linspace(50.0, 150.0, 21), np.zeros(21)], 1)
    # the turn first: the lane graph lists it as the first successor
    return LaneMap.from_centerlines([approach, turn, straight], 3.5, speed_limits=10.0)


def test_reactive_deviate_takes_the_other_branch_of_a_fork():
    pytest.importorskip("tpp.maps")
    lane_map = fork_map()
    assert lane_map.successors_by_turn[0] == (2, 1)  # straight on first
    agents = np.array([[35.0, 0.0, 10.0, 0.0], [70.0, 0.0, 10.0, 0.0]])  # before, past the fork
    tree = ReactivePredictor(num_modes=3).predict(
        make_scene_(agents, lane_map=lane_map), random_tree(0, (2, 4))
    )
    end = tree.stages[1].states[0, :, :, -1]  # (M, A, 4) at the horizon
    keep, deviate = end[Mode.NO_YIELD * 3 + Mode.NO_YIELD], end[Mode.DEVIATE * 3 + Mode.DEVIATE]
    assert abs(keep[0, State.Y]) < 1e-6  # straight on
    assert deviate[0, State.Y] > 0.3 and deviate[0, State.YAW] > 0.15  # turns left
    # on the turn from stage 2 on: the same as a turn from stage 1 until stage 1 ends
    late = tree.stages[1].states[0, Mode.NO_YIELD * 3 + Mode.DEVIATE, 0, -1]
    assert 0.0 < late[State.Y] <= deviate[0, State.Y] + 1e-9
    np.testing.assert_allclose(deviate[1], keep[1])  # past the fork: nothing to take


@pytest.mark.parametrize("name", ALL)
def test_zero_agents(name):
    scene = Scene(ego=EgoState(x=0.0, y=0.0, speed=10.0, yaw=0.0), agents=Agents.empty(3))
    ego_tree = random_tree(0, (3, 5))
    tree = make_predictor(name).predict(scene, ego_tree)
    check_layout(tree, ego_tree, 0)


@pytest.mark.parametrize("name", ALL)
def test_absent_agents_are_dropped(name):
    states = np.array([[10.0, 0.0, 5.0, 0.0], [20.0, 3.5, 5.0, 0.0], [30.0, 0.0, 5.0, 0.0]])
    scene = make_scene_(states, present=np.array([True, False, True]))
    tree = make_predictor(name).predict(scene, random_tree(0, (2, 3)))
    assert tree.agent_ids == ("0", "2")
    assert tree.stages[0].states.shape[2] == 2
    np.testing.assert_allclose(tree.stages[0].states[0, 0, :, 0, State.Y], [0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("scene_name", ["highway", "merge", "intersection"])
@pytest.mark.parametrize("name", ALL)
def test_synthetic_scenes_with_sampled_trees(scene_name, name):
    synthetic = pytest.importorskip("tpp.data.synthetic")
    tree_module = pytest.importorskip("tpp.sampler.tree")
    from tpp.config import SamplerConfig

    scene = synthetic.make_scene(scene_name, 0)
    ego_tree = tree_module.sample_tree(scene, SamplerConfig())
    predictor = make_predictor(name, num_modes=4) if name == "reactive" else make_predictor(name)
    tree = predictor.predict(scene, ego_tree)
    check_layout(tree, ego_tree, int(scene.agents.is_present.sum()))
    if name == "reactive":
        # yield / no-yield branches follow the lanes: positions stay on the lane centres
        st_ = tree.stages[-1].states[:, [0, 1]]
        dist = scene.lane_map.project(st_[..., :2].reshape(-1, 2)).distance
        assert dist.max() < 0.5


@pytest.mark.parametrize("name", ["reactive", "reactive-brake"])
@pytest.mark.parametrize("source", ["intersection?seed=0", "merge?seed=0"])
def test_reactive_agents_the_ego_cannot_affect_solved_apart_give_the_same_tree(
    monkeypatch, name, source
):
    from tpp.config import PlannerConfig
    from tpp.data.synthetic import parse_source
    from tpp.prediction import reactive
    from tpp.sampler.tree import sample_scene_tree

    scene = parse_source(f"synthetic:{source}")
    ego_tree = sample_scene_tree(scene, PlannerConfig().sampler)
    solved_agents = []
    integrate = reactive.ReactivePredictor._integrate

    def recording(self, ctx, start, *args):
        solved_agents.append(start.shape[1])
        return integrate(self, ctx, start, *args)

    monkeypatch.setattr(reactive.ReactivePredictor, "_integrate", recording)
    monkeypatch.setattr(reactive, "SPLIT_MIN_SAVED", 1)  # split wherever an agent is saved
    split = make_predictor(name).predict(scene, ego_tree)
    assert min(solved_agents) < scene.agents.num_agents
    monkeypatch.setattr(reactive, "SPLIT_MIN_SAVED", 10**6)  # never
    solved_agents.clear()
    whole = make_predictor(name).predict(scene, ego_tree)
    assert set(solved_agents) == {scene.agents.num_agents}
    for a, b in zip(split.stages, whole.stages):
        np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(a.prob, b.prob)


@pytest.mark.parametrize("name", ["reactive", "reactive-brake"])
def test_reactive_tree_of_some_agents_is_theirs_in_the_tree_of_all(name):
    from tpp.config import PlannerConfig
    from tpp.data.synthetic import parse_source
    from tpp.sampler.tree import sample_scene_tree

    scene = parse_source("synthetic:highway?seed=3&num_agents=40")
    ego_tree = sample_scene_tree(scene, PlannerConfig().sampler)
    relevant = np.zeros(scene.agents.num_agents, dtype=bool)
    relevant[::3] = True  # their leaders are integrated too, but not drawn
    predictor = make_predictor(name)
    some, whole = predictor.predict(scene, ego_tree, relevant), predictor.predict(scene, ego_tree)
    assert list(some.agent_ids) == [whole.agent_ids[i] for i in np.flatnonzero(relevant)]
    for a, b in zip(some.stages, whole.stages):
        np.testing.assert_array_equal(a.states, b.states[:, :, relevant])
        np.testing.assert_array_equal(a.prob, b.prob)


def test_unique_rows_groups_equal_rows_even_where_distinct_rows_project_alike(monkeypatch):
    from tpp.prediction import reactive

    rng = np.random.default_rng(1)
    distinct = rng.normal(size=(5, 7))
    key = distinct[[3, 0, 3, 1, 4, 4, 2, 0]]
    for projection in (reactive._projection, lambda width: np.zeros(width)):
        monkeypatch.setattr(reactive, "_projection", projection)  # zeros: every row alike
        first, inverse = reactive._unique_rows(key)
        assert len(first) == 5
        np.testing.assert_array_equal(key[first][inverse], key)


def test_reactive_ego_dependence_spreads_to_followers_and_solving_needs_their_leaders():
    from types import SimpleNamespace

    from tpp.prediction.reactive import _ego_dependent, _with_leaders

    leader = np.array([-1, 0, 1, -1, 3, -1])  # chains 0 <- 1 <- 2 and 3 <- 4; 5 alone
    entering = np.zeros((2, 6, 3), dtype=bool)
    entering[1, 1, 2] = True  # one ego node enters agent 1's path
    dependent = _ego_dependent(leader, SimpleNamespace(is_entering=entering))
    assert dependent.tolist() == [False, True, True, False, False, False]
    assert _with_leaders(leader, dependent).tolist() == [True, True, True, False, False, False]
    assert not _ego_dependent(leader, None).any()
    assert _with_leaders(leader, np.eye(6, dtype=bool)[4]).tolist() == [0, 0, 0, 1, 1, 0]


def test_reactive_integrates_per_stage_the_relevant_agents_their_leaders_and_later_yielders():
    from types import SimpleNamespace

    from tpp.prediction.reactive import _integrated_agents

    leader = np.array([-1, 0, -1, 2, -1, -1])  # chains 0 <- 1 and 2 <- 3
    ctx = SimpleNamespace(leader=leader, max_accel=np.array([1.0, 1, 1, 1, 1, 0]))
    on_path = np.zeros((2, 6, 3), dtype=bool)
    on_path[0, [3, 5], 1] = True  # stage 2's ego meets agents 3 and 5 (which does not move)
    egos = [None, SimpleNamespace(is_on_path=on_path)]
    relevant = np.array([False, True, False, False, True, False])
    first, second = _integrated_agents(ctx, egos, relevant, 6)
    assert second.tolist() == [0, 1, 4]  # the relevant and their leaders
    assert first.tolist() == [0, 1, 2, 3, 4]  # and whom stage 2's yield reads, with its leader
    assert [a.tolist() for a in _integrated_agents(ctx, egos, None, 6)] == [list(range(6))] * 2


def junction_map():
    """An approach lane east to x = 0, then straight on, a left turn (a quarter circle of 12 m to
    the north) and a right turn (to the south)."""
    from tpp.maps import LaneMap

    approach = np.stack([np.linspace(-80.0, 0.0, 41), np.zeros(41)], 1)
    straight = np.stack([np.linspace(0.0, 60.0, 31), np.zeros(31)], 1)
    angle = np.linspace(0.0, np.pi / 2, 13)
    left = np.stack([12.0 * np.sin(angle), 12.0 * (1 - np.cos(angle))], 1)
    right = left * [1.0, -1.0]
    north = np.stack([np.full(21, 12.0), np.linspace(12.0, 60.0, 21)], 1)
    south = north * [1.0, -1.0]
    lines = [approach, straight, left, right, north, south]
    return LaneMap.from_centerlines(lines, 3.5, successors=[[1, 2, 3], [], [4], [5], [], []])


def test_at_a_fork_the_third_mode_takes_the_turn_nearest_the_ego_and_follows_it():
    """A car 10 m before the fork at 10 m/s: in the third mode (3 s) it turns left, toward the ego
    waiting north of the junction, along the turning lane; a car in the left turn follows it in
    every mode; one far before the fork and a parked one change no heading; but for the car in
    the turn the other modes are kinematic's."""
    agents = np.array(
        [
            [-10.0, 0.0, 10.0, 0.0],  # before the fork
            [12.0 * np.sin(0.3), 12.0 * (1 - np.cos(0.3)), 8.0, 0.3],  # on the left turn
            [-75.0, 0.0, 5.0, 0.0],  # far before it: the fork is beyond its 20 m reach
            [-40.0, 0.0, 0.0, 0.0],  # parked
        ]
    )
    scene = Scene(
        ego=EgoState(x=15.5, y=40.0, speed=5.0, yaw=-np.pi / 2),
        agents=make_agents(agents),
        lane_map=junction_map(),
    )
    ego_tree = random_tree(0, (2, 4, 4), root=np.array([15.5, 40.0, 5.0, -np.pi / 2]))  # 3 s
    tree = LaneChangePredictor().predict(scene, ego_tree)
    path = np.concatenate([stage.states[0, -1] for stage in tree.stages], axis=1)  # (A, T, 4)
    plain = KinematicPredictor().predict(scene, ego_tree).stages[0].states[0]
    others = [0, 2, 3]
    np.testing.assert_array_equal(tree.stages[0].states[0, :2][:, others], plain[:, others])
    in_turn = np.concatenate([stage.states[0, 0, 1] for stage in tree.stages])  # keeping speed
    assert in_turn[-1, State.X] == pytest.approx(12.0, abs=0.6)
    braking = np.concatenate([tree.stages[0].states[0, 1, 1], tree.stages[1].states[0, 4, 1]])
    assert (
        braking[-1, State.YAW] > 1.0 and junction_map().project(braking[:, :2]).distance.max() < 0.5
    )
    # the turners end on the north lane (x = 12), heading north, at their own speed
    for a, speed in ((0, 10.0), (1, 8.0)):
        x, y, v, yaw = path[a, -1]
        assert x == pytest.approx(12.0, abs=0.6) and y > 12.0
        assert yaw == pytest.approx(np.pi / 2, abs=0.1) and v == speed
    # along the turning lane: never more than half a metre off the quarter circle or the lanes
    turn = junction_map().project(path[0, :, :2])
    assert turn.distance.max() < 0.5
    for a in (2, 3):  # no turn: straight along the heading
        np.testing.assert_allclose(path[a, :, State.YAW], 0.0, atol=1e-12)
    # with the ego south of the junction the turn it takes is the right one
    south = dataclasses.replace(scene, ego=EgoState(x=15.5, y=-40.0, speed=5.0, yaw=np.pi / 2))
    end = LaneChangePredictor().predict(south, ego_tree).stages[-1].states[0, -1, 0, -1]
    assert end[State.YAW] == pytest.approx(-np.pi / 2, abs=0.1)  # it turned right, south
