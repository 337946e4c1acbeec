"""Log readers: the restricted unpickler, ScenarioNet and CommonRoad files, scenes cut from logs."""

from __future__ import annotations

import gzip
import os
import pickle
import time
from pathlib import Path

import numpy as np
import pytest

from tpp.data.logs import ROUTE_AHEAD, candidate_egos, lane_route, scene_at, smooth_tracks
from tpp.data.scenarionet import UnsafePickleError, load_scenarionet, restricted_load
from tpp.data.sources import expand_sources, iter_sources, load_log, load_scene
from tpp.maps.lanes import LaneMap
from tpp.types import AgentType, SceneLog, State

NGSIM_FEW = ("USA_Lanker-2_10_T-1.xml.gz", "USA_Peach-4_3_T-1.xml.gz", "USA_US101-22_4_T-1.xml.gz")


class _RunsCommand:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"echo pwned > {self.marker}",))


def _straight_log(num_steps: int = 30, dt: float = 0.1) -> SceneLog:
    """Two vehicles along +x at 10 m/s, the second starting 20 m ahead and gone after step 9."""
    t = np.arange(num_steps) * dt
    states = np.zeros((2, num_steps, 4))
    states[0, :, State.X] = 10.0 * t
    states[1, :, State.X] = 20.0 + 10.0 * t
    states[:, :, State.V] = 10.0
    valid = np.ones((2, num_steps), dtype=bool)
    valid[1, 10:] = False
    return SceneLog(
        states=states,
        valid=valid,
        extent=np.array([[4.5, 2.0], [4.0, 1.8]]),
        kind=np.array([AgentType.VEHICLE, AgentType.VEHICLE]),
        ids=("a", "b"),
        ego_index=0,
        lane_map=None,
        dt=dt,
        goal=np.array([50.0, 0.0]),
    )


# ---------------------------------------------------------------- restricted unpickler


def test_unpickler_refuses_code_and_runs_nothing(tmp_path: Path) -> None:
    marker = tmp_path / "pwned.txt"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"metadata": _RunsCommand(marker)}))
    with pytest.raises(UnsafePickleError, match=r"(posix|os|nt)\.system"):
        restricted_load(path)
    with pytest.raises(UnsafePickleError):
        load_scenarionet(path)
    assert not marker.exists()


def test_unpickler_accepts_arrays_and_containers(tmp_path: Path) -> None:
    data = {
        "a": np.arange(6.0).reshape(2, 3),
        "b": [np.float32(1.5), (1, "x"), {2, 3}, frozenset({4})],
        "c": np.array([True, False]),
        "d": np.int64(7),
    }
    for protocol in (2, 4, 5):
        path = tmp_path / f"plain{protocol}.pkl"
        path.write_bytes(pickle.dumps(data, protocol=protocol))
        loaded = restricted_load(path)
        np.testing.assert_array_equal(loaded["a"], data["a"])
        assert loaded["b"][1] == (1, "x") and loaded["b"][2] == {2, 3}
        assert loaded["d"] == 7


def test_not_a_scenarionet_dict_names_missing_key(tmp_path: Path) -> None:
    path = tmp_path / "partial.pkl"
    path.write_bytes(pickle.dumps({"metadata": {"sdc_id": "ego"}, "tracks": {}}))
    with pytest.raises(ValueError, match="map_features"):
        load_scenarionet(path)
    path.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(ValueError, match="not a dict"):
        load_scenarionet(path)


def test_synthetic_scenarionet_file(tmp_path: Path) -> None:
    """A hand-made file: size fallback, swapped ego size, a degenerate lane skipped, dt from ts."""
    num_steps = 20
    position = np.zeros((num_steps, 3))
    position[:, 0] = np.arange(num_steps) * 1.0

    def track(kind: str, length: float, width: float) -> dict:
        return {
            "type": kind,
            "state": {
                "position": position.copy(),
                "heading": np.zeros(num_steps),
                "velocity": np.tile([10.0, 0.0], (num_steps, 1)),
                "valid": np.ones(num_steps),
                "length": np.full((num_steps, 1), length),
                "width": np.full((num_steps, 1), width),
            },
        }

    lane = [(x, 0.0, 0.0) for x in np.linspace(-10, 60, 30)]
    data = {
        "metadata": {"sdc_id": "ego", "ts": np.arange(num_steps) * 0.1, "scenario_id": "toy"},
        "tracks": {"ego": track("VEHICLE", 1.7, 4.1), "cone": track("TRAFFIC_CONE", 0.0, np.nan)},
        "map_features": {
            "1": {"type": "LANE_SURFACE_STREET", "polyline": lane},
            "2": {"type": "LANE_SURFACE_STREET", "polyline": [(5.0, 5.0, 0.0)] * 3},
            "3": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": lane},
        },
    }
    path = tmp_path / "toy.pkl"
    path.write_bytes(pickle.dumps(data))
    log = load_log(path)
    assert log.name == "toy" and log.dt == pytest.approx(0.1)
    assert log.lane_map.num_lanes == 1
    np.testing.assert_allclose(log.extent[log.ego_index], [4.1, 1.7])
    assert (log.extent[1] > 0).all() and log.kind[1] == AgentType.STATIC
    np.testing.assert_allclose(log.goal, [19.0, 0.0])
    assert log.lane_map.is_drivable(np.array([[0.0, 1.7], [0.0, 1.8]])).tolist() == [True, False]


# ---------------------------------------------------------------- logs, scenes, sources


def test_scene_at_history_and_route() -> None:
    log = _straight_log()
    scene = scene_at(log, 14, num_hist=5)
    assert scene.ego.x == pytest.approx(14.0) and scene.ego.speed == pytest.approx(10.0)
    assert scene.agents.num_agents == 0  # track b is invalid over all of steps 10..14
    assert scene_at(log, 13, num_hist=5).agents.num_agents == 1  # valid at step 9
    scene = scene_at(log, 5, num_hist=10)
    assert scene.agents.num_agents == 1
    assert scene.agents.valid[0].tolist() == [False] * 4 + [True] * 6
    np.testing.assert_allclose(scene.route[0], [5.0, 0.0])
    np.testing.assert_allclose(scene.route[-2], [29.0, 0.0])  # the logged end,
    np.testing.assert_allclose(scene.route[-1], [29.0 + ROUTE_AHEAD, 0.0])  # then straight on
    np.testing.assert_allclose(scene.goal, [50.0, 0.0])
    # the last step: no future, so a straight route toward the goal
    scene = scene_at(log, 29)
    np.testing.assert_allclose(scene.route[1], [29.0 + ROUTE_AHEAD, 0.0])
    with pytest.raises(ValueError, match="not valid at step 20"):
        scene_at(log, 20, ego_index=1)


def test_candidate_egos() -> None:
    log = _straight_log()
    assert candidate_egos(log, min_length_s=2.0) == [0]
    assert candidate_egos(log, min_length_s=0.5) == [0, 1]
    assert candidate_egos(log, min_length_s=0.5, min_speed=11.0) == []


def test_smooth_tracks_removes_jitter() -> None:
    rng = np.random.default_rng(0)
    num_steps = 60
    states = np.zeros((1, num_steps, 4))
    states[0, :, State.X] = np.arange(num_steps) * 1.0
    states[0, :, State.Y] = 0.3 * rng.standard_normal(num_steps)
    states[0, :, State.V] = 10.0
    valid = np.ones((1, num_steps), dtype=bool)
    valid[0, 30] = False
    out = smooth_tracks(states, valid, window=15)

    def rms(values: np.ndarray) -> float:
        return float(np.sqrt(np.mean(values**2)))

    assert rms(out[0, valid[0], State.Y]) < 0.6 * rms(states[0, valid[0], State.Y])
    assert np.abs(out[0, valid[0], State.YAW]).max() < 0.2
    np.testing.assert_allclose(out[0, valid[0], State.V], 10.0)
    assert out[0, 30].tolist() == states[0, 30].tolist()


def test_lane_route_changes_lanes() -> None:
    x = np.linspace(0.0, 100.0, 51)
    lanes = [np.stack([x, np.zeros_like(x)], 1), np.stack([x, np.full_like(x, 3.5)], 1)]
    lane_map = LaneMap.from_centerlines(lanes, 3.5)
    route = lane_route(lane_map, np.array([1.0, 0.0]), 0.0, np.array([80.0, 3.5]), extra=10.0)
    np.testing.assert_allclose(route[0], [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(route[-1], [90.0, 3.5], atol=1e-6)
    assert lane_route(lane_map, np.array([50.0, 0.0]), 0.0, np.array([10.0, 0.0])) is None


def test_bad_paths(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does-not-exist"):
        iter_sources(str(tmp_path / "does-not-exist"))
    with pytest.raises(ValueError, match="no such log file"):
        load_log(tmp_path / "missing.pkl")
    other = tmp_path / "scene.json"
    other.write_text("{}")
    with pytest.raises(ValueError, match=r"\.pkl"):
        load_log(other)
    (tmp_path / "b.pkl").write_bytes(b"")
    (tmp_path / "a.xml.gz").write_bytes(gzip.compress(b"<x/>"))
    assert [Path(p).name for p in iter_sources(str(tmp_path))] == ["a.xml.gz", "b.pkl"]
    assert iter_sources(str(other)) == [str(other)]


def test_not_commonroad_xml(tmp_path: Path) -> None:
    pytest.importorskip("commonroad")
    path = tmp_path / "junk.xml.gz"
    path.write_bytes(gzip.compress(b"<notcommonroad/>"))
    with pytest.raises(ValueError, match="junk"):
        load_log(path)


# ---------------------------------------------------------------- real data


@pytest.mark.data
def test_nuscenes_mini_all_files(shared_data: Path) -> None:
    files = iter_sources(str(shared_data / "nuscenes_mini"))
    assert len(files) == 8
    for path in files:
        start = time.perf_counter()
        log = load_log(path)
        seconds = time.perf_counter() - start
        lane_map = log.lane_map
        assert log.ids[log.ego_index] == "ego"
        assert log.states.shape == (log.num_tracks, log.num_steps, 4) and log.num_steps >= 190
        assert log.dt == pytest.approx(0.1)
        assert lane_map.num_lanes > 50
        ego = log.states[log.ego_index]
        first = np.flatnonzero(log.valid[log.ego_index])[0]
        assert lane_map.is_drivable(ego[first : first + 1, :2])[0]
        length, width = log.extent[log.ego_index]
        assert length > width > 1.0
        with_successor = np.mean([len(s) > 0 for s in lane_map.successors])
        assert with_successor > 0.8, f"{path}: only {with_successor:.0%} of lanes have successors"
        assert set(np.unique(log.kind)) <= {int(k) for k in AgentType}
        assert seconds < 5.0


@pytest.mark.data
def test_nuscenes_scene_at_several_steps(shared_data: Path) -> None:
    log = load_log(shared_data / "nuscenes_mini" / "scene-0061.pkl")
    for step in (0, 9, 50, 120, log.num_steps - 1):
        scene = scene_at(log, step)
        assert scene.ego.x == pytest.approx(log.states[log.ego_index, step, State.X])
        assert scene.agents.num_hist == 10 and scene.agents.num_agents > 0
        assert "ego" not in scene.agents.ids
        assert scene.route.shape[1] == 2 and len(scene.route) >= 2
        assert scene.lane_map is log.lane_map and scene.dt == log.dt
    candidates = candidate_egos(log)
    assert candidates[0] == log.ego_index and len(candidates) > 1
    scene = scene_at(log, 0, ego_index=candidates[1])
    assert scene.agents.num_agents == log.valid[:, :1].any(axis=1).sum() - 1


@pytest.mark.data
@pytest.mark.parametrize("name", NGSIM_FEW)
def test_ngsim_few_files(shared_data: Path, name: str) -> None:
    pytest.importorskip("commonroad")
    _check_ngsim(shared_data / "commonroad_ngsim" / name)


@pytest.mark.data
@pytest.mark.skipif(os.environ.get("TPP_ALL_DATA") != "1", reason="set TPP_ALL_DATA=1 for all 61")
def test_ngsim_all_files(shared_data: Path) -> None:
    pytest.importorskip("commonroad")
    files = iter_sources(str(shared_data / "commonroad_ngsim"))
    assert len(files) == 61
    for path in files:
        _check_ngsim(Path(path))


def _check_ngsim(path: Path) -> None:
    log = load_log(path)
    assert log.dt == pytest.approx(0.1)
    assert log.ids[log.ego_index] == "ego"
    assert log.valid[log.ego_index].tolist() == [True] + [False] * (log.num_steps - 1)
    assert (log.kind == AgentType.VEHICLE).all()
    assert log.goal is not None
    assert log.lane_map.is_drivable(log.states[log.ego_index, :1, :2])[0]
    scene = scene_at(log, 0)
    assert scene.agents.num_agents == log.num_tracks - 1
    assert len(scene.route) >= 2
    smoothed = load_log(path, smooth=True)
    assert smoothed.states.shape == log.states.shape
    for index in candidate_egos(log, min_length_s=3.0)[:3]:
        assert index != log.ego_index
        scene = scene_at(log, 10, ego_index=index)
        assert np.linalg.norm(scene.route[-1] - scene.route[0]) > 5.0


def test_episodes_of_one_scene_read_it_once_and_cannot_change_it(shared_data: Path) -> None:
    from tpp.data.sources import load_episode_log

    source = str(shared_data / "nuscenes_mini" / "scene-0061.pkl")
    first, second = load_episode_log(source), load_episode_log(source)
    assert first.states is second.states  # read once per process
    other = next(name for name in first.ids if name != first.ids[first.ego_index])
    as_other = load_episode_log(source, other)
    assert as_other.ids[as_other.ego_index] == other and as_other.states is first.states
    with pytest.raises(ValueError, match="read-only"):
        first.states[0, 0, State.X] += 1.0


# ---------------------------------------------------------------- CommonRoad planning problems


def _two_problems(folder: Path) -> tuple[Path, tuple[float, ...]]:
    """A CommonRoad file of planning problems 5 (the first) and 9 (starting at the second state
    returned), written with commonroad-io's writer."""
    pytest.importorskip("commonroad")
    from test_commonroad import _problem, _write

    second_start = (60.0, 0.0, 5.0, 0.0)
    problems = [_problem(9, second_start, goal_at=(250.0, 0.0)), _problem(5, goal_at=(150.0, 0.0))]
    return _write(folder / "two_problems.xml", 0.1, problems=problems), second_start


def test_a_file_source_names_its_planning_problem(tmp_path: Path) -> None:
    path, second_start = _two_problems(tmp_path)
    assert iter_sources(f"{path}?problem=9") == [f"{path}?problem=9"]
    assert iter_sources(tmp_path) == [str(path)]  # a folder: each file's first problem
    assert expand_sources([f"{path}?problem=9", str(tmp_path)]) == [f"{path}?problem=9", str(path)]
    assert load_log(path).metadata["planning_problem"] == 5
    for which in ("9", "1"):  # the id, the index in id order
        log = load_log(f"{path}?problem={which}")
        assert log.metadata["planning_problem"] == 9
        np.testing.assert_allclose(log.states[log.ego_index, 0], second_start)
    scene = load_scene(f"{path}?problem=9", step=0)
    assert (scene.ego.x, scene.ego.speed) == pytest.approx(second_start[::2])
    with pytest.raises(ValueError, match="the ids present are 5, 9"):
        load_log(f"{path}?problem=7")


@pytest.mark.parametrize(
    ("source", "message"),
    [
        ("two_problems.xml?problm=9", r"unknown key 'problm' \(a file takes problem=\)"),
        ("two_problems.xml?problem=", "problem= needs a value"),
        ("two_problems.xml?problem=5&problem=9", "problem= is given twice"),
        ("scene.pkl?problem=1", r"only a CommonRoad file \(.xml, .xml.gz\) takes a query"),
        ("?problem=1", "only a CommonRoad file"),  # the folder itself
        ("missing.xml.gz?problem=1", "no such file"),
    ],
)
def test_a_bad_file_query_is_refused_by_name(tmp_path: Path, source: str, message: str) -> None:
    _two_problems(tmp_path)
    with pytest.raises(ValueError, match=message):
        iter_sources(f"{tmp_path}/{source}")


def test_the_episode_record_carries_the_planning_problem(tmp_path: Path) -> None:
    from tpp.eval.runner import EvalConfig, evaluate, read_records
    from tpp.sim.closed_loop import SimConfig

    path, _ = _two_problems(tmp_path)
    sources = [f"{path}?problem=5", f"{path}?problem=9"]
    evaluate(
        sources, ["tpp"], "cv", tmp_path / "out", EvalConfig(sim=SimConfig(duration=0.3, spawn=0))
    )
    records = read_records(tmp_path / "out" / "episodes.jsonl")
    assert sorted(record["source"] for record in records) == sources
    assert len({record["key"] for record in records}) == 2  # resumed per problem
    assert all("error" not in record for record in records), records
