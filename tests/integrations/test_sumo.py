"""TPP driving among SUMO vehicles (commonroad-sumo) on an NGSIM scene, and what goes wrong."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from tpp.types import State

SCENE = "USA_US101-16_1_T-1.xml.gz"  # freeway, 28 recorded vehicles
OTHER_SCENE = "USA_Peach-1_1_T-1.xml.gz"  # urban arterial, 3 recorded vehicles
SIGNALLED_SCENE = "USA_Lanker-1_4_T-1.xml.gz"  # traffic lights commonroad-sumo cannot convert
DURATION = 2.0  # [s] short episodes


def _scene(shared_data: Path, name: str = SCENE) -> Path:
    pytest.importorskip("commonroad_sumo")
    return shared_data / "commonroad_ngsim" / name


def _sumo_children() -> list[int]:
    """Process ids of the `sumo` processes this test process started."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        parent = int(stat[stat.rindex(")") + 2 :].split()[1])
        if name == "sumo" and parent == os.getpid():
            pids.append(int(entry.name))
    return pids


class KillsSumo:
    """A planner that kills its episode's SUMO process at its third call."""

    name = "tpp"

    def __init__(self, planner: object) -> None:
        self.planner = planner
        self.calls = 0

    def plan(self, scene):
        self.calls += 1
        if self.calls == 3:
            pids = _sumo_children()
            assert pids, "no SUMO process to kill"
            for pid in pids:
                os.kill(pid, signal.SIGKILL)
        return self.planner.plan(scene)


def test_missing_sumo_says_how_to_install(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from tpp.integrations.commonroad_sumo import find_sumo

    monkeypatch.setitem(sys.modules, "sumo", None)
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("SUMO_HOME", raising=False)
    monkeypatch.setattr(sys, "prefix", str(tmp_path))
    with pytest.raises(ImportError, match=r"pip install 'tpp\[commonroad\]'"):
        find_sumo()


def test_sumo_is_found_without_path_or_sumo_home(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    pytest.importorskip("sumo")
    from tpp.integrations.commonroad_sumo import find_sumo

    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("SUMO_HOME", raising=False)
    binary = find_sumo()
    assert binary.is_file() and os.access(binary, os.X_OK)
    assert str(binary.parent) in os.environ["PATH"].split(os.pathsep)
    assert (Path(os.environ["SUMO_HOME"]) / "bin" / "netconvert").is_file()


def test_follow_plan_tracks_a_reference_through_the_unicycle() -> None:
    from tpp.integrations.commonroad_sumo import follow_plan

    dt = 0.1
    times = np.arange(11) * dt
    speed = 10.0 + 2.0 * times  # accelerating at 2 m/s^2 on a gentle left curve
    yaw = 0.1 * times
    reference = np.zeros((11, 4))
    reference[:, State.V], reference[:, State.YAW] = speed, yaw
    for k in range(1, 11):
        heading = np.array([np.cos(yaw[k - 1]), np.sin(yaw[k - 1])])
        reference[k, :2] = reference[k - 1, :2] + dt * speed[k - 1] * heading
    states = follow_plan(reference[0], reference, 4, dt)
    assert states.shape == (4, 4)
    np.testing.assert_allclose(states[:, State.V], speed[1:5], atol=1e-9)
    np.testing.assert_allclose(states[:, State.YAW], yaw[1:5], atol=1e-9)
    assert np.linalg.norm(states[:, :2] - reference[1:5, :2], axis=1).max() < 0.05
    held = follow_plan(reference[0], reference[:3], 5, dt)  # past its end: constant speed
    np.testing.assert_allclose(held[2:, State.V], held[1, State.V])


@pytest.mark.data
def test_sumo_episode_gives_the_built_in_summary_and_the_checkers(
    shared_data: Path, tmp_path: Path
) -> None:
    from tpp.eval.runner import SUMMARY_KEYS, EvalConfig, evaluate
    from tpp.sim.closed_loop import SimConfig

    path = _scene(shared_data)
    sim = SimConfig(duration=DURATION, spawn=0)
    summaries = {
        name: evaluate(
            [str(path)],
            ["tpp"],
            "kinematic",
            tmp_path / name,
            EvalConfig(sim=sim, simulator=name),
        )
        for name in ("builtin", "sumo")
    }
    builtin, sumo = summaries["builtin"]["tpp"], summaries["sumo"]["tpp"]
    assert set(SUMMARY_KEYS) <= set(builtin)
    assert set(sumo) == set(builtin) | {"dc_collision_rate", "dc_offroad_rate"}
    assert sumo["episodes"] == 1 and sumo["plan_ms_p50"] > 0
    (record,) = [json.loads(line) for line in (tmp_path / "sumo/episodes.jsonl").open()]
    assert record["sim"] == "sumo" and record["key"].endswith("|sumo")
    assert record["steps"] == round(DURATION / 0.1) + 1
    assert len(record["plan_ms"]) == round(DURATION / 0.2)  # replanned every 0.2 s
    assert 0 < record["simulated_agents"] <= record["recorded_agents"] == 28
    assert record["progress_m"] > 0.5 * DURATION * 15.0  # freeway traffic: the ego drives on
    # the checker judges the same rollout: it agrees with our collision and off-road tests
    assert record["dc_collision_agreement"] >= 95.0 and record["dc_offroad_agreement"] >= 95.0
    written = json.loads((tmp_path / "sumo/summary.json").read_text())
    assert written["simulator"] == "sumo" and written["failures"] == []
    assert record["has_traffic_lights"] is True
    table = (tmp_path / "sumo/summary.md").read_text()
    assert "dc collision %" in table and "dc off-road %" in table
    assert "dc collision" not in (tmp_path / "builtin/summary.md").read_text()


@pytest.mark.data
def test_sumo_rollout_moves_ego_and_traffic(shared_data: Path) -> None:
    from tpp.data.sources import load_log
    from tpp.integrations.commonroad_sumo import SumoEpisodeConfig, run_sumo_episode
    from tpp.registry import make_planner

    path = _scene(shared_data)
    episode = run_sumo_episode(
        path, make_planner("ncr", "kinematic"), SumoEpisodeConfig(duration=DURATION)
    )
    rollout, log = episode.rollout, load_log(path)
    np.testing.assert_allclose(rollout.ego[0], log.states[log.ego_index, 0])
    step = np.linalg.norm(np.diff(rollout.ego[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(step, rollout.ego[:-1, State.V] * rollout.dt, rtol=0.05, atol=0.02)
    always = rollout.agent_valid.all(axis=1)
    assert always.sum() >= 5
    moved = np.linalg.norm(rollout.agents[always, -1, :2] - rollout.agents[always, 0, :2], axis=1)
    assert (moved > 10.0).mean() > 0.5  # SUMO drives the recorded vehicles on


@pytest.mark.data
@pytest.mark.parametrize("name", ["pdm", "idm"])
def test_the_rule_based_peers_drive_among_sumo_vehicles(shared_data: Path, name: str) -> None:
    from tpp.integrations.commonroad_sumo import SumoEpisodeConfig, run_sumo_episode
    from tpp.registry import make_planner

    path = _scene(shared_data)
    episode = run_sumo_episode(
        path, make_planner(name, "kinematic"), SumoEpisodeConfig(duration=DURATION)
    )
    rollout = episode.rollout
    assert rollout.planner == name and len(rollout.plan_ms) == round(DURATION / 0.2)
    assert rollout.ego[-1, State.X] != rollout.ego[0, State.X]  # it drove on


@pytest.mark.data
def test_unreadable_scenario_is_reported_and_the_rest_go_on(
    shared_data: Path, tmp_path: Path
) -> None:
    from tpp.eval.runner import EvalConfig, evaluate
    from tpp.sim.closed_loop import SimConfig

    good = _scene(shared_data, OTHER_SCENE)
    bad = tmp_path / "broken.xml"
    bad.write_text("<commonRoad><lanelet id='1'>")
    config = EvalConfig(sim=SimConfig(duration=1.0, spawn=0), simulator="sumo")
    summary = evaluate([str(bad), str(good)], ["tpp"], "kinematic", tmp_path / "out", config)
    assert summary["tpp"]["episodes"] == 1
    (failure,) = json.loads((tmp_path / "out/summary.json").read_text())["failures"]
    assert (
        "broken.xml" in failure["error"]
        and "not a readable CommonRoad scenario" in (failure["error"])
    )


@pytest.mark.data
def test_dead_sumo_is_reported_for_its_scene_and_the_rest_go_on(
    shared_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tpp.eval.simulators as planners
    from tpp.eval.runner import EvalConfig, evaluate
    from tpp.sim.closed_loop import SimConfig

    make_planner = planners.make_planner
    made: list[KillsSumo] = []

    def first_planner_kills_sumo(*args, **kwargs):
        planner = make_planner(*args, **kwargs)
        if not made:
            made.append(KillsSumo(planner))
            return made[0]
        return planner

    monkeypatch.setattr(planners, "make_planner", first_planner_kills_sumo)
    scenes = [str(_scene(shared_data)), str(_scene(shared_data, SIGNALLED_SCENE))]
    config = EvalConfig(sim=SimConfig(duration=DURATION, spawn=0), simulator="sumo")
    summary = evaluate(scenes, ["tpp"], "kinematic", tmp_path, config)
    assert made and made[0].calls == 3  # the episode ended when SUMO died
    (failure,) = json.loads((tmp_path / "summary.json").read_text())["failures"]
    assert SCENE in failure["key"]
    assert "SumoDiedError" in failure["error"] and "exited with code" in failure["error"]
    assert summary["tpp"]["episodes"] == 1  # the next scene ran in a fresh SUMO
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").open()]
    (finished,) = [r for r in records if "error" not in r]
    assert SIGNALLED_SCENE in finished["key"] and finished["has_traffic_lights"] is False
    assert not _sumo_children()  # and no SUMO is left running


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--spawn", "4"], "--spawn 0"),
        (["--agents", "log"], "no --agents log"),
        (["--brake-rate", "0.1"], "no --brake-rate"),
        (["--inattentive", "0.5"], "no --inattentive"),
    ],
)
def test_eval_refuses_settings_sumo_cannot_honour(
    flags: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from tpp.cli import main

    argv = ["eval", "--sim", "sumo", "--scenes", "unused.xml", "--out", str(tmp_path), *flags]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "episodes.jsonl").exists()


def _two_problems(shared_data: Path, tmp_path: Path) -> tuple[Path, int, np.ndarray]:
    """`SCENE` written again with a second planning problem (id 1 above the first's) whose ego
    starts as a recorded car does, that car left out: the path, that id and the start."""
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
    from commonroad.scenario.scenario import Tag

    from tpp.data.commonroad import read_scenario

    scenario, problems = read_scenario(_scene(shared_data))
    (first,) = problems.planning_problem_dict.values()
    other = scenario.dynamic_obstacles[0]
    start = other.initial_state
    initial = type(first.initial_state)(
        time_step=0,
        position=np.asarray(start.position, dtype=float),
        orientation=float(start.orientation),
        velocity=float(start.velocity),
        yaw_rate=0.0,
        slip_angle=0.0,
        acceleration=0.0,
    )
    second_id = int(first.planning_problem_id) + 1
    second = PlanningProblem(second_id, initial, first.goal)
    scenario.remove_obstacle(other)
    path = tmp_path / "two_problems.xml"
    writer = CommonRoadFileWriter(
        scenario, PlanningProblemSet([first, second]), "tpp", "tpp", "built", {Tag.SIMULATED}
    )
    writer.write_to_file(str(path), OverwriteExistingFile.ALWAYS)
    packed = np.array([*initial.position, initial.velocity, initial.orientation])
    return path, second_id, packed


@pytest.mark.data
def test_sumo_drives_the_planning_problem_a_query_names(shared_data: Path, tmp_path: Path) -> None:
    from tpp.data.sources import load_log
    from tpp.integrations.commonroad_sumo import SumoEpisodeConfig, run_sumo_episode
    from tpp.registry import make_planner

    path, second_id, start = _two_problems(shared_data, tmp_path)
    source = f"{path}?problem={second_id}"
    episode = run_sumo_episode(
        source, make_planner("ncr", "kinematic"), SumoEpisodeConfig(duration=1.0)
    )
    ego = episode.rollout.ego
    np.testing.assert_allclose(ego[0], start, atol=1e-3)  # the file keeps 4 decimals
    log = load_log(source)
    np.testing.assert_allclose(ego[0], log.states[log.ego_index, 0], atol=1e-9)
    assert episode.rollout.num_steps == 10
    # SUMO drove that problem's ego on from its start (the first problem's starts elsewhere)
    first = load_log(f"{path}?problem={second_id - 1}")
    first_start = first.states[first.ego_index, 0]
    assert np.linalg.norm(first_start[:2] - start[:2]) > 10.0
    assert np.linalg.norm(np.diff(ego[:, :2], axis=0), axis=1).max() < 3.0


def test_sumo_names_a_problem_the_file_lacks_before_it_starts(
    shared_data: Path, tmp_path: Path
) -> None:
    from tpp.integrations.commonroad_sumo import run_sumo_episode

    path = _scene(shared_data)
    with pytest.raises(ValueError, match="no planning problem '999'; the ids present are"):
        run_sumo_episode(f"{path}?problem=999", planner=None)
    with pytest.raises(ValueError, match="unknown key 'ego'"):
        run_sumo_episode(f"{path}?ego=1", planner=None)
    with pytest.raises(ValueError, match="no such log file"):
        run_sumo_episode(str(tmp_path / "missing.xml?problem=1"), planner=None)
