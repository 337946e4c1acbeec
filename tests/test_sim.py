import json
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from tpp.cli import main
from tpp.config import CostWeights, PlannerConfig
from tpp.data.sources import log_from_scene
from tpp.data.synthetic import make_scene
from tpp.dynamics import IDMParams, idm_accel
from tpp.eval.runner import EvalConfig, evaluate, read_records, summarize
from tpp.metrics.rollout import collision_steps, coverage, episode_metrics, offroad_steps
from tpp.registry import make_planner
from tpp.sim.closed_loop import SimConfig, Simulation, braking_events, rollout
from tpp.types import Rollout, State


def _short_sim(name="highway", seed=0, **config):
    scene = make_scene(name, seed=seed)
    return Simulation.create(log_from_scene(scene), SimConfig(duration=2.0, **config))


def test_rollout_shapes_and_ego_follows_its_dynamics():
    simulation = _short_sim()
    result = rollout(simulation, make_planner("tpp", "kinematic"))
    assert result.ego.shape == (21, 4)
    assert result.agents.shape[:2] == (len(simulation.tracks), 21)  # agents before time
    assert len(result.plan_ms) == 10  # replans every 0.2 s over 2 s
    speed = result.ego[:, State.V]
    np.testing.assert_allclose(np.diff(speed) / result.dt, result.ego_accel, atol=1e-9)
    assert (speed >= 0).all()


def test_reset_and_step_are_stateless():
    simulation = _short_sim()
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
    simulation = Simulation.create(log_from_scene(scene), SimConfig(duration=4.0))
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
    simulation = _short_sim("merge", seed=2, replan_interval=2.0)
    result = rollout(simulation, make_planner("tpp", "kinematic"))
    assert len(result.plan_ms) == 1 and result.num_steps == 20
    assert np.isfinite(result.ego).all()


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


def test_eval_appends_resumes_and_summarizes(tmp_path):
    config = EvalConfig(sim=SimConfig(duration=1.0))
    sources = ["synthetic:highway?seed=1", "synthetic:merge?seed=1"]
    summary = evaluate(sources, ["tpp", "ncg"], "kinematic", tmp_path, config)
    records = read_records(tmp_path / "episodes.jsonl")
    assert len(records) == 4 and set(summary) == {"tpp", "ncg"}
    data = json.loads((tmp_path / "summary.json").read_text())
    for key in (
        "collision_rate",
        "offroad_rate",
        "coverage",
        "progress_m",
        "episodes",
        "plan_ms_p50",
        "plan_ms_p99",
    ):
        assert key in data["planners"]["tpp"]
    assert (tmp_path / "metrics.png").exists() and (tmp_path / "summary.md").exists()
    assert (tmp_path / "bar_collision_rate.png").exists()
    evaluate(sources, ["tpp", "ncg"], "kinematic", tmp_path, config)  # nothing left to do
    assert len(read_records(tmp_path / "episodes.jsonl")) == 4


def test_eval_refuses_to_resume_with_other_settings(tmp_path):
    config = EvalConfig(sim=SimConfig(duration=0.5))
    sources = ["synthetic:highway?seed=1"]
    evaluate(sources, ["ncg"], "cv", tmp_path, config)
    recorded = json.loads((tmp_path / "settings.json").read_text())
    assert recorded["sim"]["duration"] == 0.5 and "seed" not in recorded["sim"]
    other = replace(config, planner=PlannerConfig(cost=CostWeights(lane_heading=10.0)))
    with pytest.raises(ValueError, match=r"planner\.cost\.lane_heading 4\.0 -> 10\.0"):
        evaluate(sources, ["ncg"], "cv", tmp_path, other)
    with pytest.raises(ValueError, match=r"sim\.duration 0\.5 -> 1\.0"):
        evaluate(sources, ["ncg"], "cv", tmp_path, EvalConfig(sim=SimConfig(duration=1.0)))
    assert len(read_records(tmp_path / "episodes.jsonl")) == 1  # nothing lost or mixed in
    # more seeds (and planners) with the same settings resume
    evaluate(sources, ["ncg", "tpp"], "cv", tmp_path, replace(config, seeds=(0, 1)))
    assert len(read_records(tmp_path / "episodes.jsonl")) == 4
    # a setting added since the record was written counts as its default
    del recorded["planner"]["cost"]["lane_heading"]
    (tmp_path / "settings.json").write_text(json.dumps(recorded))
    evaluate(sources, ["ncg"], "cv", tmp_path, config)
    with pytest.raises(ValueError, match="lane_heading"):
        evaluate(sources, ["ncg"], "cv", tmp_path, other)


def test_eval_reports_a_bad_scene_and_goes_on(tmp_path):
    bad = tmp_path / "broken.pkl"
    bad.write_bytes(b"not a pickle")
    config = EvalConfig(sim=SimConfig(duration=0.5))
    summary = evaluate(
        [str(bad), "synthetic:highway?seed=2"], ["tpp"], "cv", tmp_path / "out", config
    )
    assert summary["tpp"]["episodes"] == 1
    failures = json.loads((tmp_path / "out" / "summary.json").read_text())["failures"]
    assert len(failures) == 1 and "broken.pkl" in failures[0]["key"]


def test_eval_killed_midway_resumes_without_losing_or_repeating(tmp_path):
    out = tmp_path / "out"
    scenes = [f"synthetic:highway?seed={s}" for s in range(10)]
    command = [
        sys.executable,
        "-m",
        "tpp.cli",
        "eval",
        "--scenes",
        *scenes,
        "--planners",
        "tpp",
        "--predictor",
        "cv",
        "--duration",
        "2.0",
        "--out",
        str(out),
    ]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    episodes = out / "episodes.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and (not episodes.exists() or len(read_records(episodes)) < 2):
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    done_before = len(read_records(episodes))
    assert 2 <= done_before < 10  # killed in the middle
    assert main(command[3:]) == 0
    keys = [r["key"] for r in read_records(episodes)]
    assert len(keys) == len(set(keys)) == 10
    assert summarize(read_records(episodes))["tpp"]["episodes"] == 10


def test_cli_sim_writes_a_gif(tmp_path):
    gif = tmp_path / "episode.gif"
    code = main(
        [
            "sim",
            "--scene",
            "synthetic:intersection?seed=1",
            "--planner",
            "tpp",
            "--predictor",
            "kinematic",
            "--duration",
            "1.0",
            "--gif",
            str(gif),
        ]
    )
    assert code == 0 and gif.stat().st_size > 10_000


def test_cli_demo(tmp_path):
    assert main(["demo", "--out", str(tmp_path), "--duration", "1.0"]) == 0
    assert (tmp_path / "demo.gif").exists()
    assert "tpp" in (tmp_path / "demo.md").read_text()


def test_spawned_agents_stand_on_lanes_near_the_ego_without_overlap():
    from tpp.geometry import boxes_overlap
    from tpp.sim.spawn import spawn_agents

    log = log_from_scene(make_scene("intersection", seed=3))
    step = log.num_steps - 1
    spawned = spawn_agents(log, step, count=4, seed=1)
    extra = spawned.num_tracks - log.num_tracks
    assert 1 <= extra <= 4
    assert spawn_agents(log, step, count=4, seed=1).states.tobytes() == spawned.states.tobytes()
    new = spawned.states[log.num_tracks :, step]
    assert spawned.lane_map.is_drivable(new[:, :2]).all()
    ego = spawned.states[spawned.ego_index, step]
    distance = np.linalg.norm(new[:, :2] - ego[:2], axis=1)
    assert (distance > 8).all() and (distance < 35).all()
    present = spawned.valid[:, step]
    others = spawned.states[present, step]
    extents = spawned.extent[present]
    overlap = boxes_overlap(
        new[:, None, :2],
        new[:, None, 3],
        spawned.extent[log.num_tracks :, None],
        others[None, :, :2],
        others[None, :, 3],
        extents[None],
    )
    assert overlap.sum() == extra  # each overlaps only itself
    simulation = Simulation.create(log, SimConfig(duration=1.0, spawn=4, seed=1))
    assert len(simulation.tracks) == spawned.num_tracks - 1


def test_no_car_is_spawned_in_the_ego_way_too_slow_for_it_to_stop_behind():
    from tpp.sim.spawn import COMFORT_DECEL, EGO_WAY_HALF_WIDTH, MIN_SPACING, spawn_agents

    log = log_from_scene(make_scene("highway", seed=0, num_agents=2))
    step = log.num_steps - 1
    ego = log.states[log.ego_index, step]
    forward = np.array([np.cos(ego[State.YAW]), np.sin(ego[State.YAW])])
    in_the_way = 0
    for seed in range(20):
        spawned = spawn_agents(log, step, count=8, seed=seed)
        new = spawned.states[log.num_tracks :, step]
        offset = new[:, :2] - ego[:2]
        along = offset @ forward
        across = offset @ np.array([-forward[1], forward[0]])
        ahead = (along > 0) & (np.abs(across) < EGO_WAY_HALF_WIDTH)
        in_the_way += ahead.sum()
        closing = np.maximum(ego[State.V] - new[ahead, State.V], 0.0)
        room = 2 * COMFORT_DECEL * (along[ahead] - MIN_SPACING / 2)
        assert (closing**2 <= room + 1e-9).all()
    assert in_the_way > 0


def test_eval_with_worker_processes_matches_serial(tmp_path):
    config = EvalConfig(sim=SimConfig(duration=0.5))
    sources = ["synthetic:highway?seed=5", "synthetic:intersection?seed=5"]
    serial = evaluate(sources, ["tpp"], "cv", tmp_path / "serial", config)
    parallel = evaluate(sources, ["tpp"], "cv", tmp_path / "parallel", config, workers=2)
    for key in ("collision_rate", "offroad_rate", "coverage", "progress_m", "episodes"):
        assert serial["tpp"][key] == pytest.approx(parallel["tpp"][key])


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
    simulation = Simulation.create(log_from_scene(lonely), SimConfig(duration=1.5))
    result = rollout(simulation, make_planner("tpp", "cv"))
    assert result.ego[:, State.V].min() > 20.0  # the ego closes in at speed
    assert np.diff(result.agents[0, :, State.V]).min() > -0.05  # and the agent ahead does not brake


@pytest.mark.parametrize("mode", [0, 1])
def test_at_the_stage_boundary_the_policy_follows_the_observed_branch(mode):
    # on this scene the policy takes a different second stage in the two branches
    simulation = _short_sim("merge", seed=5, replan_interval=2.0)
    state = simulation.reset()
    plan = make_planner("tpp", "kinematic").plan(simulation.observe(state))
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
    config = SimConfig(duration=20.0, brake_rate=0.2, brake_seconds=(1.0, 1.0), seed=3)
    events = braking_events(50, 200, 0.1, config)
    np.testing.assert_array_equal(events, braking_events(50, 200, 0.1, config))
    assert not np.array_equal(events, braking_events(50, 200, 0.1, replace(config, seed=4)))
    starts = (events[:, 1:] & ~events[:, :-1]).sum() + events[:, 0].sum()
    # 0.2 events a second over 20 s for 50 agents: about 200 (overlaps merge a few)
    assert 140 < starts < 230
    assert not braking_events(50, 200, 0.1, replace(config, brake_rate=0.0)).any()


def test_an_agent_in_a_braking_event_brakes_and_then_resumes():
    calm = Simulation.create(log_from_scene(make_scene("highway")), SimConfig(duration=4.0))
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
        simulation = Simulation.create(log, SimConfig(duration=3.0, inattentive=share))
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

    config = SimConfig(inattentive=0.3, seed=5)
    drawn = inattentive_agents(2000, config)
    np.testing.assert_array_equal(drawn, inattentive_agents(2000, config))
    assert not np.array_equal(drawn, inattentive_agents(2000, replace(config, seed=6)))
    assert 0.26 < drawn.mean() < 0.34
    with pytest.raises(ValueError, match="inattentive must be in"):
        SimConfig(inattentive=1.5)
    with pytest.raises(ValueError, match="inattentive needs reactive agents"):
        SimConfig(agents="log", inattentive=0.5)


def test_braking_events_need_reactive_agents():
    with pytest.raises(ValueError, match="brake_rate needs reactive agents"):
        SimConfig(agents="log", brake_rate=0.1)
    with pytest.raises(ValueError, match="brake_seconds"):
        SimConfig(brake_seconds=(2.0, 1.0))


def test_cli_sim_refuses_a_negative_brake_rate(capsys):
    code = main(["sim", "--scene", "synthetic:highway?seed=0", "--brake-rate", "-1"])
    assert code == 2
    assert "brake_rate must be >= 0" in capsys.readouterr().err


def test_cli_passes_the_inattentive_share(capsys):
    from tpp.cli import build_parser, settings_from_args

    args = build_parser().parse_args(["eval", "--scenes", "x", "--out", "y"])
    assert settings_from_args(args).sim.inattentive == 0.0
    args = build_parser().parse_args(["sim", "--inattentive", "0.25"])
    assert settings_from_args(args).sim.inattentive == 0.25
    code = main(["sim", "--scene", "synthetic:highway?seed=0", "--inattentive", "2"])
    assert code == 2
    assert "inattentive must be in [0, 1]" in capsys.readouterr().err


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
