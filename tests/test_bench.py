"""`tpp bench --scenes`: the planner's time at a replan of recorded scenes."""

import json

import numpy as np
import pytest

import tpp.cli
from tpp.bench import PLAN_STEPS, recorded_sources, scene_benchmark
from tpp.cli import main
from tpp.data.sources import load_scene

NUSCENES_SCENE = "nuscenes_mini/scene-0103.pkl"


@pytest.mark.data
def test_scene_benchmark_times_every_step_of_each_predictor(shared_data):
    source = str(shared_data / NUSCENES_SCENE)
    done = []
    row = scene_benchmark(source, ("cv", "kinematic"), repeats=3, on_done=done.append)
    assert done == ["cv", "kinematic"]
    assert row["source"] == source
    assert row["agents"] == load_scene(source).agents.num_agents > 12
    assert 0 < row["agents_kept"] < row["agents"]  # the scene's far agents are culled
    assert 0 < row["ego_nodes"] <= 110
    for name in ("cv", "kinematic"):
        p50, p99 = row["steps_ms_p50"][name], row["steps_ms_p99"][name]
        assert set(p50) == set(PLAN_STEPS)
        assert all(0 < p50[step] <= p99[step] for step in PLAN_STEPS)
        assert row["plan_ms_p50"][name] == p50["total"] and row["plan_ms_p99"][name] == p99["total"]
        parts = sum(p50[step] for step in PLAN_STEPS if step != "total")
        assert np.isclose(parts, p50["total"], rtol=0.5)  # medians of parts, not a sum of calls


def test_bench_scenes_are_recorded_files(tmp_path):
    with pytest.raises(ValueError, match="synthetic:highway"):
        recorded_sources(["synthetic:highway?seed=0"])
    with pytest.raises(ValueError, match="does not exist"):
        recorded_sources([str(tmp_path / "missing.pkl")])


@pytest.mark.data
def test_cli_bench_adds_the_scene_rows(shared_data, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(tpp.cli, "run_benchmarks", lambda repeats: {"sample_ms": 1.0})
    out = tmp_path / "bench.json"
    scene = str(shared_data / NUSCENES_SCENE)
    argv = ["bench", "--scenes", scene, "--predictors", "cv", "--scene-repeats", "2"]
    assert main([*argv, "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["sample_ms"] == 1.0
    (row,) = data["scenes"]
    assert row["source"] == scene and set(row["plan_ms_p50"]) == {"cv"}
    assert "| scene-0103.pkl |" in capsys.readouterr().out


def test_cli_bench_refuses_an_unknown_predictor_before_timing(monkeypatch, capsys):
    monkeypatch.setattr(tpp.cli, "run_benchmarks", lambda repeats: pytest.fail("timed anyway"))
    assert main(["bench", "--scenes", "some.pkl", "--predictors", "kinematic,nonsense"]) == 2
    assert "unknown predictor(s) nonsense" in capsys.readouterr().err


@pytest.mark.data
def test_cli_bench_times_the_scenes_with_the_planner_settings(shared_data, tmp_path, monkeypatch):
    monkeypatch.setattr(tpp.cli, "run_benchmarks", lambda repeats: {"sample_ms": 1.0})
    out = tmp_path / "bench.json"
    layout = [
        "--set",
        "planner.sampler.stage_durations=1,1,2",
        "--set",
        "planner.sampler.max_children=10,4,2",
    ]
    argv = ["bench", "--scenes", str(shared_data / NUSCENES_SCENE), "--predictors", "cv"]
    assert main([*argv, "--scene-repeats", "2", *layout, "--out", str(out)]) == 0
    three_stages = json.loads(out.read_text())["scenes"][0]["ego_nodes"]
    assert main([*argv, "--scene-repeats", "2", "--out", str(out)]) == 0
    two_stages = json.loads(out.read_text())["scenes"][0]["ego_nodes"]
    assert three_stages > two_stages


def test_cli_bench_refuses_planner_settings_without_scenes(monkeypatch, capsys):
    monkeypatch.setattr(tpp.cli, "run_benchmarks", lambda repeats: pytest.fail("timed anyway"))
    assert main(["bench", "--set", "planner.cost.collision=800"]) == 2
    assert "give --scenes" in capsys.readouterr().err
