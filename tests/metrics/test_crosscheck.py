"""Our collision and off-road tests against the CommonRoad drivability checker."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tpp.geometry import boxes_overlap
from tpp.metrics.crosscheck import constant_velocity_rollout, crosscheck
from tpp.types import State

NGSIM_CASES = (  # file, ego speed = gain * initial speed + offset [m/s]
    ("USA_Peach-1_1_T-1.xml.gz", 1.0, 0.0),  # at its initial speed: rear-ends, leaves the road
    ("USA_US101-12_4_T-1.xml.gz", 1.5, 3.0),  # faster than traffic: collides, leaves the road
)


def _ngsim(shared_data: Path, name: str) -> Path:
    pytest.importorskip("commonroad_dc")
    return shared_data / "commonroad_ngsim" / name


def _cv_rollout(path: Path, speed_gain: float = 1.0, speed_offset: float = 0.0):
    from tpp.data.sources import load_log

    log = load_log(path)
    speed = speed_gain * log.states[log.ego_index, 0, State.V] + speed_offset
    return log, constant_velocity_rollout(log, speed=speed)


def test_missing_checker_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "commonroad_dc", None)
    monkeypatch.setitem(sys.modules, "commonroad_dc.pycrcc", None)
    with pytest.raises(ImportError, match=r"pip install 'tpp\[commonroad\]'"):
        crosscheck(None, "unused.xml")  # type: ignore[arg-type]


def test_their_box_test_matches_ours_on_random_boxes() -> None:
    pycrcc = pytest.importorskip("commonroad_dc.pycrcc")
    rng = np.random.default_rng(0)
    num_pairs = 500
    center = rng.uniform(-4.0, 4.0, (num_pairs, 2, 2))
    yaw = rng.uniform(-np.pi, np.pi, (num_pairs, 2))
    extent = rng.uniform(0.5, 5.0, (num_pairs, 2, 2))
    ours = boxes_overlap(
        center[:, 0], yaw[:, 0], extent[:, 0], center[:, 1], yaw[:, 1], extent[:, 1]
    )
    boxes = [
        [pycrcc.RectOBB(*(extent[i, k] / 2), yaw[i, k], *center[i, k]) for k in range(2)]
        for i in range(num_pairs)
    ]
    theirs = np.array([a.collide(b) for a, b in boxes])
    assert 0.2 < ours.mean() < 0.8
    np.testing.assert_array_equal(ours, theirs)


@pytest.mark.data
@pytest.mark.parametrize(("name", "speed_gain", "speed_offset"), NGSIM_CASES)
def test_crosscheck_agrees_on_constant_velocity_ego(
    shared_data: Path, name: str, speed_gain: float, speed_offset: float
) -> None:
    path = _ngsim(shared_data, name)
    _, rollout = _cv_rollout(path, speed_gain, speed_offset)
    result = crosscheck(rollout, str(path))
    assert result["steps"] == rollout.num_steps + 1
    assert result["frame_offset_m"] < 1e-6
    for test in ("collision", "offroad", "road_edge"):
        counts = result[test]
        total = counts["both"] + counts["ours_only"] + counts["theirs_only"] + counts["neither"]
        assert total == result["steps"]
        assert counts["agreement"] == pytest.approx(
            (counts["both"] + counts["neither"]) / result["steps"]
        )
        assert len(counts["ours_only_steps"]) == counts["ours_only"]
        assert len(counts["theirs_only_steps"]) == counts["theirs_only"]
    for test in ("collision", "offroad"):
        assert result[test]["agreement"] >= 0.95
        assert result[test]["both"] > 0  # the perturbed ego does collide and leave the road


@pytest.mark.data
def test_obvious_overlap_and_departure_are_found_by_both(shared_data: Path) -> None:
    path = _ngsim(shared_data, "USA_US101-16_1_T-1.xml.gz")
    _, rollout = _cv_rollout(path)
    ego = rollout.ego.copy()
    agents, valid = rollout.agents.copy(), rollout.agent_valid.copy()
    agents[0, 5] = ego[5] + np.array([1.0, 0.5, 0.0, 0.3])  # an agent on top of the ego
    valid[0, 5] = True
    ego[10, :2] += 500.0  # the ego far from any road
    constructed = replace(rollout, ego=ego, agents=agents, agent_valid=valid)
    result = crosscheck(constructed, str(path))
    assert (
        5 not in result["collision"]["ours_only_steps"] + result["collision"]["theirs_only_steps"]
    )
    assert result["collision"]["both"] >= 1
    assert 10 not in result["offroad"]["ours_only_steps"] + result["offroad"]["theirs_only_steps"]
    assert result["offroad"]["both"] >= 1
    from tpp.metrics.rollout import collision_steps, offroad_steps

    assert collision_steps(constructed)[5] and offroad_steps(constructed)[10]


@pytest.mark.data
def test_load_commonroad_keeps_the_scenario_frame(shared_data: Path) -> None:
    path = _ngsim(shared_data, "USA_US101-16_1_T-1.xml.gz")
    from tpp.data.commonroad import read_scenario
    from tpp.data.sources import load_log

    log = load_log(path)
    scenario, problems = read_scenario(path)
    for obstacle in scenario.dynamic_obstacles[:5]:
        track = log.ids.index(str(obstacle.obstacle_id))
        for state in obstacle.prediction.trajectory.state_list[::10]:
            np.testing.assert_allclose(log.states[track, state.time_step, :2], state.position)
    initial = next(iter(problems.planning_problem_dict.values())).initial_state
    np.testing.assert_allclose(log.states[log.ego_index, 0, :2], initial.position)


def test_constant_velocity_rollout_drives_straight() -> None:
    from tpp.data.sources import log_from_scene
    from tpp.data.synthetic import make_scene

    log = log_from_scene(make_scene("highway", seed=0))
    rollout = constant_velocity_rollout(log, num_steps=50, speed=10.0, yaw_offset=0.1)
    assert rollout.num_steps == 0  # a synthetic scene's log ends at the ego's (only) step
    assert rollout.agents.shape == (log.num_tracks - 1, 1, 4)
    longer = replace(
        log,
        states=np.repeat(log.states[:, -1:], 30, axis=1),
        valid=np.repeat(log.valid[:, -1:], 30, axis=1),
    )
    rollout = constant_velocity_rollout(longer, num_steps=20, speed=10.0, yaw_offset=0.1)
    assert rollout.ego.shape == (21, 4)
    step = np.diff(rollout.ego[:, :2], axis=0)
    np.testing.assert_allclose(np.linalg.norm(step, axis=1), 10.0 * log.dt)
    np.testing.assert_allclose(rollout.ego[:, State.YAW], log.states[log.ego_index, -1, 3] + 0.1)
