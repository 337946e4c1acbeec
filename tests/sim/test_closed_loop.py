"""The built-in closed-loop simulator: stateless steps, IDM-reactive agents, the policy at stage boundaries, braking events and inattention."""

from dataclasses import replace

import numpy as np
import pytest

from simulations import short_sim
from tpp.config import CostWeights, PlannerConfig, SamplerConfig
from tpp.data.sources import log_from_scene
from tpp.data.synthetic import make_scene
from tpp.dynamics import IDMParams, idm_accel
from tpp.registry import make_planner
from tpp.sim.closed_loop import SimConfig, Simulation, braking_events, logged_accel, rollout
from tpp.types import State


def test_rollout_shapes_and_ego_follows_its_dynamics():
    simulation = short_sim()
    result = rollout(simulation, make_planner("tpp", "kinematic"))
    assert result.ego.shape == (21, 4)
    assert result.agents.shape[:2] == (len(simulation.tracks), 21)  # agents before time
    assert len(result.plan_ms) == 10  # replans every 0.2 s over 2 s
    speed = result.ego[:, State.V]
    np.testing.assert_allclose(np.diff(speed) / result.dt, result.ego_accel, atol=1e-9)
    assert (speed >= 0).all()


def test_the_planner_sees_the_acceleration_the_ego_drove_at():
    simulation = short_sim()
    state = simulation.reset()
    plan = make_planner("tpp", "kinematic").plan(simulation.observe(state))
    after = simulation.step(simulation.with_plan(state, plan))
    driven = (after.ego[State.V] - state.ego[State.V]) / simulation.log.dt
    assert after.accel == pytest.approx(driven)
    assert simulation.observe(after).ego.accel == pytest.approx(driven)


def test_the_start_acceleration_is_the_logs():
    log = log_from_scene(make_scene("highway", seed=0))
    ego = log.ego_index
    assert logged_accel(log, log.num_steps - 1) == 0.0  # a synthetic ego has no history
    states, valid = log.states.copy(), log.valid.copy()
    states[ego, :, State.V] = 10.0 + 0.5 * np.arange(log.num_steps)  # speeding up at 5 m/s^2
    valid[ego] = True
    speeding = replace(log, states=states, valid=valid)
    simulation = Simulation.create(speeding, SimConfig(duration=1.0))
    assert logged_accel(speeding, simulation.start) == pytest.approx(5.0)
    assert simulation.reset().accel == pytest.approx(5.0)
    assert simulation.observe(simulation.reset()).ego.accel == pytest.approx(5.0)
    assert logged_accel(speeding, 0) == 0.0  # nothing logged before the first step


@pytest.mark.parametrize(("jerk_weight", "is_smooth"), [(0.0, False), (1.0, True)])
def test_a_replan_charged_for_its_jerk_keeps_the_acceleration_continuous(jerk_weight, is_smooth):
    """Closing in on a slower car (the merge scene), an ego that is not charged for the step from
    the acceleration it drives at to a new plan's alternates between braking hard and not at
    all; charged for it (`tpp.planner.cost.start_jerk`), it brakes steadily. (The tree's route
    children, which start at the ego's acceleration by construction, are left out: this is the
    charge on the other children, with no headway term pulling toward harder braking.)"""
    simulation = short_sim("merge")
    config = PlannerConfig(
        sampler=SamplerConfig(route_accels=()),
        cost=replace(CostWeights(), jerk=jerk_weight, headway=0.0),
    )
    result = rollout(simulation, make_planner("tpp", "kinematic", config))
    largest_step = np.abs(np.diff(result.ego_accel)).max()  # [m/s^2] within one 0.1 s step
    assert (largest_step <= 0.5) == is_smooth
    assert (largest_step >= 4.0) != is_smooth


def test_reset_and_step_are_stateless():
    simulation = short_sim()
    state = simulation.reset()
    plan = make_planner("tpp", "kinematic").plan(simulation.observe(state))
    planned = simulation.with_plan(state, plan)
    first = simulation.step(planned)
    second = simulation.step(planned)
    np.testing.assert_array_equal(first.ego, second.ego)
    np.testing.assert_array_equal(first.agents, second.agents)
    assert state.plan is None


def test_idm_agent_stops_behind_a_stopped_leader():
    params = IDMParams()
    speed, gap = 15.0, 60.0
    for _ in range(300):
        accel = idm_accel(np.array(speed), np.array(15.0), np.array(gap), np.array(speed), params)
        new_speed = max(speed + float(accel) * 0.1, 0.0)
        gap -= (speed + new_speed) / 2 * 0.1
        speed = new_speed
    assert speed < 0.1
    assert 0 < gap < 10


def test_reactive_agents_brake_for_the_ego():
    scene = make_scene("highway", seed=0)
    simulation = Simulation.create(log_from_scene(scene), SimConfig(duration=4.0, spawn=0))
    behind = simulation.paths.points[:, 0]
    ego_xy = np.array([scene.ego.x, scene.ego.y])
    # the agent right behind the ego in its lane
    in_lane = np.abs(behind[:, 1] - ego_xy[1]) < 1.0
    gaps = np.where(in_lane & (behind[:, 0] < ego_xy[0]), ego_xy[0] - behind[:, 0], np.inf)
    follower = int(np.argmin(gaps))
    assert np.isfinite(gaps[follower])

    class Stop:
        name = "stop"

        def plan(self, scene):
            return make_planner("tpp", "cv").plan(replace(scene, speed_limit=0.0))

    braking = rollout(simulation, Stop())
    cruising = rollout(simulation, make_planner("tpp", "cv"))
    assert braking.agents[follower, -1, State.V] < cruising.agents[follower, -1, State.V] - 1.0


def test_policy_picks_the_branch_that_was_observed():
    simulation = short_sim("merge", seed=2, replan_interval=2.0)
    result = rollout(simulation, make_planner("tpp", "kinematic"))
    assert len(result.plan_ms) == 1 and result.num_steps == 20
    assert np.isfinite(result.ego).all()


def test_reactive_agents_move_as_fast_as_their_speed_says_even_past_the_map():
    scene = make_scene("intersection", seed=4)
    simulation = Simulation.create(log_from_scene(scene), SimConfig(duration=12.0, spawn=4, seed=2))
    result = rollout(simulation, make_planner("tpp", "cv"))
    valid = result.agent_valid[:, 1:] & result.agent_valid[:, :-1]
    moved = np.linalg.norm(np.diff(result.agents[..., :2], axis=1), axis=-1)[valid]
    mean_speed = (result.agents[:, 1:, State.V] + result.agents[:, :-1, State.V])[valid] / 2
    np.testing.assert_allclose(moved, mean_speed * result.dt, atol=0.05)


def test_a_car_standing_across_the_path_blocks_it_with_its_length():
    from tpp.maps.paths import AgentPaths
    from tpp.sim.agents import LOOK_AHEAD, PATH_SPACING, leaders

    straight = np.stack([np.arange(0.0, 120.0, PATH_SPACING), np.zeros(120)], axis=1)
    paths = AgentPaths.padded([straight], PATH_SPACING, LOOK_AHEAD)
    # its centre 2.5 m beside the path: across it, its nose reaches in; along it, it is clear
    half_extent = np.array([[2.25, 1.0]])
    rest = (half_extent, np.array([0.9]), np.zeros((1, 1), bool), np.ones(1, bool))
    start = np.array([0.0])
    gap, leader = leaders(paths, start, np.array([[20.0, 2.5, np.pi / 2]]), *rest)
    assert gap[0] == pytest.approx(20.0 - 1.0)  # to the near edge of its box: its half width
    assert leader[0] == 0
    gap, _ = leaders(paths, start, np.array([[20.0, 2.5, 0.0]]), *rest)
    assert np.isinf(gap[0])


def test_an_agent_ahead_does_not_brake_for_the_ego_behind_it():
    from tpp.types import Agents, Scene

    scene = make_scene("highway", seed=0)
    ego = scene.ego
    ahead = np.zeros((1, 10, 4))
    ahead[0, :, State.X] = ego.x + 25.0 + np.arange(-9, 1) * 0.1 * 20.0
    ahead[0, :, State.Y] = ego.y
    ahead[0, :, State.V] = 20.0
    agents = Agents(
        states=ahead, valid=np.ones((1, 10), bool), extent=np.array([[4.5, 1.9]]), kind=np.zeros(1)
    )
    lonely = Scene(
        ego=ego, agents=agents, lane_map=scene.lane_map, route=scene.route, speed_limit=25.0
    )
    simulation = Simulation.create(log_from_scene(lonely), SimConfig(duration=1.5, spawn=0))
    result = rollout(simulation, make_planner("tpp", "cv"))
    assert result.ego[:, State.V].min() > 20.0  # the ego closes in at speed
    assert np.diff(result.agents[0, :, State.V]).min() > -0.05  # and the agent ahead does not brake


def contingent_merge():
    """The first merge scene (by seed) on which the policy's second stage differs between the
    two branches of the first: its simulation, first state and first plan."""
    for seed in range(40):
        simulation = short_sim("merge", seed=seed, replan_interval=2.0)
        state = simulation.reset()
        plan = make_planner("tpp", "kinematic").plan(simulation.observe(state))
        keep, brake = plan.policy.choice[0][plan.stage_nodes[0], :2]
        if keep != brake:
            return simulation, state, plan
    raise AssertionError("no merge scene of seeds 0-39 has a contingent policy")


@pytest.mark.parametrize("mode", [0, 1])
def test_at_the_stage_boundary_the_policy_follows_the_observed_branch(mode):
    simulation, state, plan = contingent_merge()
    state = simulation.with_plan(state, plan)
    for _ in range(plan.ego_tree.stages[0].num_steps):  # to the end of stage 1
        state = simulation.step(state)
    # the agents end stage 1 exactly where scenario node `mode` (keep speed / brake) said
    names = [simulation.log.ids[t] for t in simulation.tracks]
    rows = [names.index(name) for name in plan.scenario_tree.agent_ids]
    agents = state.agents.copy()
    agents[rows] = plan.scenario_tree.stages[0].states[0, mode, :, -1]
    state = replace(state, agents=agents)
    assert simulation._observed_scenario(state, 1) == mode
    extended = simulation._extend_reference(state)
    chosen = int(plan.policy.choice[0][plan.stage_nodes[0], mode])
    assert chosen != int(plan.policy.choice[0][plan.stage_nodes[0], 1 - mode])
    assert extended.stage_nodes == (plan.stage_nodes[0], chosen)
    np.testing.assert_array_equal(
        extended.reference[-10:], plan.ego_tree.stages[1].states[chosen, 1:]
    )


def test_braking_events_are_seeded_and_last_as_configured():
    config = SimConfig(duration=20.0, brake_rate=0.2, brake_seconds=(1.0, 1.0), seed=3, spawn=0)
    events = braking_events(50, 200, 0.1, config)
    np.testing.assert_array_equal(events, braking_events(50, 200, 0.1, config))
    assert not np.array_equal(events, braking_events(50, 200, 0.1, replace(config, seed=4)))
    starts = (events[:, 1:] & ~events[:, :-1]).sum() + events[:, 0].sum()
    # 0.2 events a second over 20 s for 50 agents: about 200 (overlaps merge a few)
    assert 140 < starts < 230
    assert not braking_events(50, 200, 0.1, replace(config, brake_rate=0.0)).any()


def test_an_agent_in_a_braking_event_brakes_and_then_resumes():
    calm = Simulation.create(
        log_from_scene(make_scene("highway")), SimConfig(duration=4.0, spawn=0)
    )
    state = calm.reset()
    moving = int(np.argmax(state.agents[:, State.V]))
    braking = np.zeros((len(calm.tracks), calm.num_steps), bool)
    braking[moving, :10] = True  # the first second
    surprised = replace(calm, braking=braking)
    calm_state, surprised_state = state, state
    for _ in range(20):
        calm_state = calm.step(calm_state, np.zeros(2))
        surprised_state = surprised.step(surprised_state, np.zeros(2))
        if surprised_state.step - surprised.start == 10:
            speed_after_event = surprised_state.agents[moving, State.V]
    start_speed = state.agents[moving, State.V]
    assert speed_after_event <= max(start_speed - 4.0 * 1.0, 0.0) + 1e-9
    assert surprised_state.agents[moving, State.V] > speed_after_event  # IDM speeds it up again
    assert calm_state.agents[moving, State.V] > surprised_state.agents[moving, State.V]


def _crossing_scene():
    """An agent driving east along the highway's lane and the ego heading north toward the same
    point, both at 8 m/s and 24 m from it: on a collision course in 3 s."""
    from tpp.types import Agents, EgoState, Scene

    scene = make_scene("highway", seed=0)
    cx, cy = scene.ego.x + 40.0, scene.ego.y
    history = np.zeros((1, 10, 4))
    history[0, :, State.X] = cx - 24.0 + np.arange(-9, 1) * 0.1 * 8.0
    history[0, :, State.Y] = cy
    history[0, :, State.V] = 8.0
    agents = Agents(
        states=history,
        valid=np.ones((1, 10), bool),
        extent=np.array([[4.5, 1.9]]),
        kind=np.zeros(1),
    )
    ego = EgoState(x=cx, y=cy - 24.0, speed=8.0, yaw=np.pi / 2)
    return Scene(ego=ego, agents=agents, lane_map=scene.lane_map, route=None, speed_limit=25.0)


def test_an_inattentive_agent_does_not_yield_to_the_ego_cutting_in():
    log = log_from_scene(_crossing_scene())
    speeds = {}
    for share in (0.0, 1.0):
        simulation = Simulation.create(log, SimConfig(duration=3.0, inattentive=share, spawn=0))
        state = simulation.reset()
        for _ in range(22):  # the ego keeps its speed and heading
            state = simulation.step(state, np.zeros(2))
        speeds[share] = state.agents[0, State.V]
    # the attentive agent brakes once the ego 1 s ahead enters its path (~1.8 s); the inattentive
    # one only for the ego's own box, which is not on its path yet at 2.2 s
    assert speeds[0.0] < 6.5
    assert speeds[1.0] > 7.9


def test_inattentive_agents_are_seeded_and_drawn_at_the_share():
    from tpp.sim.closed_loop import inattentive_agents

    config = SimConfig(inattentive=0.3, seed=5, spawn=0)
    drawn = inattentive_agents(2000, config)
    np.testing.assert_array_equal(drawn, inattentive_agents(2000, config))
    assert not np.array_equal(drawn, inattentive_agents(2000, replace(config, seed=6)))
    assert 0.26 < drawn.mean() < 0.34
    with pytest.raises(ValueError, match="inattentive must be in"):
        SimConfig(inattentive=1.5, spawn=0)
    with pytest.raises(ValueError, match="inattentive needs reactive agents"):
        SimConfig(agents="log", inattentive=0.5, spawn=0)


def test_braking_events_need_reactive_agents():
    with pytest.raises(ValueError, match="brake_rate needs reactive agents"):
        SimConfig(agents="log", brake_rate=0.1, spawn=0)
    with pytest.raises(ValueError, match="brake_seconds"):
        SimConfig(brake_seconds=(2.0, 1.0), spawn=0)


def _leaders_full_search(paths, s, others_pose, others_half_extent, half_width, is_self, searching):
    """`tpp.sim.agents.leaders` as it reads in words: every pair, every one of the `LOOK_AHEAD`
    path points ahead searched."""
    from tpp.sim.agents import LOOK_AHEAD, PATH_SPACING

    gap = np.full(len(s), np.inf)
    leader = np.zeros(len(s), dtype=int)
    here, heading = paths.segment_pose(s)
    for a in np.flatnonzero(searching):
        start = int(s[a] / PATH_SPACING)
        window = np.minimum(start + np.arange(LOOK_AHEAD), paths.points.shape[1] - 1)
        for o in range(len(others_pose)):
            offset = others_pose[o, :2] - here[a]
            along = offset @ np.array([np.cos(heading[a]), np.sin(heading[a])])
            if is_self[a, o] or np.hypot(*offset) >= LOOK_AHEAD * PATH_SPACING + 5 or along <= -5:
                continue
            squared = ((paths.points[a, window] - others_pose[o, :2]) ** 2).sum(-1)
            nearest = int(squared.argmin())
            relative = others_pose[o, 2] - paths.heading[a, window[nearest]]
            length, width = others_half_extent[o]
            across = length * abs(np.sin(relative)) + width * abs(np.cos(relative))
            lengthwise = length * abs(np.cos(relative)) + width * abs(np.sin(relative))
            ahead = nearest * PATH_SPACING - (s[a] - start * PATH_SPACING)
            is_on = np.sqrt(squared[nearest]) < half_width[a] + across + 0.3
            if is_on and ahead > 0 and nearest < LOOK_AHEAD - 1 and ahead - lengthwise < gap[a]:
                gap[a], leader[a] = ahead - lengthwise, o
    return gap, leader


@pytest.mark.parametrize("seed", range(6))
def test_leaders_are_those_a_search_of_every_path_point_finds(seed):
    """Bodies on curving paths, near and far, across and along: the narrowed search
    (`tpp.sim.agents._nearest_points`) finds the same leader at the same gap."""
    from tpp.maps.paths import AgentPaths
    from tpp.sim.agents import LOOK_AHEAD, PATH_SPACING, leaders

    rng = np.random.default_rng(seed)
    num_agents, num_points = 30, 160
    curvature = rng.uniform(-0.06, 0.06, num_agents)  # [1/m], down to 17 m radius
    heading = rng.uniform(-np.pi, np.pi, num_agents)[:, None] + curvature[:, None] * np.arange(
        num_points
    )
    steps = np.stack([np.cos(heading), np.sin(heading)], -1) * PATH_SPACING
    origin = rng.uniform(-40, 40, (num_agents, 1, 2))
    vertices = origin + np.cumsum(steps, axis=1)
    paths = AgentPaths.padded(list(vertices), PATH_SPACING, LOOK_AHEAD)
    s = rng.uniform(0, 100, num_agents)
    # the other bodies: some on the paths ahead (at a point, pushed aside a little), some anywhere
    on_path = rng.integers(0, num_agents, 40)
    index = np.minimum((s[on_path] / PATH_SPACING).astype(int) + rng.integers(0, 70, 40), 159)
    placed = vertices[on_path, index] + rng.normal(0, 1.2, (40, 2))
    anywhere = rng.uniform(-80, 80, (40, 2))
    xy = np.concatenate([placed, anywhere])
    others_pose = np.column_stack([xy, rng.uniform(-np.pi, np.pi, len(xy))])
    others_half_extent = rng.uniform([0.3, 0.3], [3.0, 1.3], (len(xy), 2))
    half_width = rng.uniform(0.4, 1.1, num_agents)
    is_self = rng.random((num_agents, len(xy))) < 0.05
    searching = rng.random(num_agents) < 0.9
    args = (paths, s, others_pose, others_half_extent, half_width, is_self, searching)
    gap, leader = leaders(*args)
    want_gap, want_leader = _leaders_full_search(*args)
    assert np.isfinite(want_gap).sum() >= 8  # leaders found: the test sees on-path bodies
    np.testing.assert_allclose(gap, want_gap, rtol=0, atol=1e-9)
    found = np.isfinite(want_gap)
    np.testing.assert_array_equal(leader[found], want_leader[found])
