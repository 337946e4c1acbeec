"""tpp eval on the built-in simulator: appending, resuming, refusing other settings, bad scenes, worker processes."""

import json
import signal
import subprocess
import sys
import time
from dataclasses import replace

import pytest

from tpp.cli import main
from tpp.config import CostWeights, PlannerConfig
from tpp.eval.runner import EvalConfig, evaluate, read_records, summarize
from tpp.eval.simulators import BuiltinSimulator
from tpp.sim.closed_loop import SimConfig


def test_eval_appends_resumes_and_summarizes(tmp_path):
    config = EvalConfig(sim=SimConfig(duration=1.0, spawn=0))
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
    header = (tmp_path / "summary.md").read_text().splitlines()
    assert header[0] == "# tpp eval: builtin simulator, predictor kinematic"
    assert (
        "planners ncg, tpp; seeds 0; 4 episodes on 2 scenes: synthetic:highway?seed=1" in header[2]
    )
    run = data["throughput"]
    assert run["episodes"] == 4 and run["workers"] == 1 and run["wall_s"] > 0
    assert run["episodes_per_minute"] == pytest.approx(4 * 60 / run["wall_s"])
    evaluate(sources, ["tpp", "ncg"], "kinematic", tmp_path, config)  # nothing left to do
    assert len(read_records(tmp_path / "episodes.jsonl")) == 4
    rerun = json.loads((tmp_path / "summary.json").read_text())["throughput"]
    assert rerun["episodes"] == 0 and rerun["episodes_per_minute"] is None


def test_eval_refuses_to_resume_with_other_settings(tmp_path):
    config = EvalConfig(sim=SimConfig(duration=0.5, spawn=0))
    sources = ["synthetic:highway?seed=1"]
    evaluate(sources, ["ncg"], "cv", tmp_path, config)
    recorded = json.loads((tmp_path / "settings.json").read_text())
    assert recorded["sim"]["duration"] == 0.5 and "seed" not in recorded["sim"]
    other = replace(config, planner=PlannerConfig(cost=CostWeights(lane_heading=10.0)))
    with pytest.raises(ValueError, match=r"planner\.cost\.lane_heading 4\.0 -> 10\.0"):
        evaluate(sources, ["ncg"], "cv", tmp_path, other)
    with pytest.raises(ValueError, match=r"sim\.duration 0\.5 -> 1\.0"):
        evaluate(sources, ["ncg"], "cv", tmp_path, EvalConfig(sim=SimConfig(duration=1.0, spawn=0)))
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
    # where the learned models ran is no other setting: a run may resume on another device
    recorded["planner"]["predictor"]["device"] = "cuda"
    (tmp_path / "settings.json").write_text(json.dumps(recorded))
    evaluate(sources, ["ncg"], "cv", tmp_path, replace(config, seeds=(2,)))
    assert len(read_records(tmp_path / "episodes.jsonl")) == 5


def test_eval_reports_a_bad_scene_and_goes_on(tmp_path):
    bad = tmp_path / "broken.pkl"
    bad.write_bytes(b"not a pickle")
    config = EvalConfig(sim=SimConfig(duration=0.5, spawn=0))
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


def test_a_batch_that_fails_is_run_again_one_episode_at_a_time(tmp_path, monkeypatch):
    def broken(self, episodes, planners):
        raise RuntimeError("a batch broke")

    monkeypatch.setattr(BuiltinSimulator, "run_batch", broken)
    config = EvalConfig(sim=SimConfig(duration=1.0, spawn=0))
    sources = ["synthetic:highway?seed=1", "synthetic:merge?seed=1"]
    evaluate(sources, ["tpp", "ncg"], "kinematic", tmp_path, config, batch=3)
    records = read_records(tmp_path / "episodes.jsonl")
    assert len(records) == 4 and not any("error" in r for r in records)
    with pytest.raises(ValueError, match="batch must be at least 1"):
        evaluate(sources, ["tpp"], "kinematic", tmp_path / "zero", config, batch=0)
