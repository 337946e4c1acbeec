"""One evaluation path for every simulator: the same record schema, the same resume, the same pool."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import pytest

from tpp.config import CostWeights, PlannerConfig
from tpp.eval.runner import (
    SIMULATORS,
    EvalConfig,
    episode_settings,
    evaluate,
    plan_episodes,
    read_records,
)
from tpp.eval.simulators import BuiltinSimulator, open_simulator
from tpp.integrations.highway_env import HighwayConfig
from tpp.sim.closed_loop import SimConfig
from tpp.sim.protocol import RECORD_FIELDS, Episode, Simulator, episode_record

BUILTIN = EvalConfig(sim=SimConfig(duration=0.5, spawn=0))
HIGHWAY = EvalConfig(simulator="highway", highway=HighwayConfig(duration=0.4))  # 2 policy steps
TIMING = {"plan_ms", "plan_ms_p50", "plan_ms_p99"}  # differ from run to run


def _needs_highway_env() -> None:
    pytest.importorskip(
        "highway_env", reason='highway-env is not installed: pip install "tpp[highway]"'
    )


def _records(out: Path) -> dict[str, dict]:
    records = read_records(out / "episodes.jsonl")
    return {r["key"]: {k: v for k, v in r.items() if k not in TIMING} for r in records}


def test_every_simulator_is_registered_and_implements_the_protocol() -> None:
    assert set(SIMULATORS) == {"builtin", "sumo", "highway"}
    for name, make in SIMULATORS.items():
        simulator = make(EvalConfig(simulator=name))
        assert isinstance(simulator.planner_config, type(BUILTIN.planner))
        assert callable(simulator.run) and callable(simulator.close)
    with pytest.raises(ValueError, match=r"EvalConfig\.simulator must be one of"):
        EvalConfig(simulator="carla")


def test_a_record_is_the_key_the_episode_then_metrics_or_error() -> None:
    episode = Episode("synthetic:merge?seed=0", "", "tpp", "cv", 3, "builtin")
    record = episode_record(episode, {"steps": 5, "plan_ms": [1.0]})
    assert list(record)[: len(RECORD_FIELDS)] == list(RECORD_FIELDS)
    assert record["key"] == episode.key and record["seed"] == 3 and record["steps"] == 5
    failed = episode_record(episode, error=ValueError("no such scene"))
    assert failed["error"] == "ValueError: no such scene" and "steps" not in failed


def test_builtin_and_highway_records_share_the_schema(tmp_path: Path) -> None:
    _needs_highway_env()
    evaluate(["synthetic:merge?seed=0"], ["tpp"], "cv", tmp_path / "builtin", BUILTIN)
    evaluate(["highway-v0"], ["tpp"], "cv", tmp_path / "highway", HIGHWAY)
    (builtin,) = read_records(tmp_path / "builtin/episodes.jsonl")
    (highway,) = read_records(tmp_path / "highway/episodes.jsonl")
    for record in (builtin, highway):
        assert "error" not in record, record.get("error")
        assert list(record)[: len(RECORD_FIELDS)] == list(RECORD_FIELDS)
        assert record["steps"] > 0 and len(record["plan_ms"]) > 0
    assert highway["source"] == "highway-v0" and highway["key"].endswith("|highway")
    assert highway["steps"] == 2 and highway["distance_m"] > 0
    assert isinstance(highway["has_crash"], bool)


def test_highway_through_evaluate_with_its_own_driver(tmp_path: Path) -> None:
    _needs_highway_env()
    seen: list[dict] = []
    summary = evaluate(
        ["highway-v0"], ["tpp", "idm"], "cv", tmp_path, HIGHWAY, on_result=seen.append
    )
    assert len(seen) == 2 and not any("error" in r for r in seen)
    assert [r["predictor"] for r in seen] == ["cv", ""]  # highway-env's IDM predicts nothing
    for planner in ("tpp", "idm"):
        row = summary[planner]
        assert row["episodes"] == 1 and 0 <= row["crash_rate"] <= 100
        assert row["mean_speed"] > 0 and row["distance_m"] > 0
    assert summary["idm"]["plan_ms_p50"] == 0.0 and summary["tpp"]["plan_ms_p50"] > 0
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["simulator"] == "highway" and written["failures"] == []
    assert "crash rate %" in (tmp_path / "summary.md").read_text()
    assert (tmp_path / "bar_crash_rate.png").exists()


@pytest.mark.parametrize("config", [BUILTIN, HIGHWAY], ids=["builtin", "highway"])
def test_a_rerun_skips_the_finished_episodes(config: EvalConfig, tmp_path: Path) -> None:
    if config.simulator == "highway":
        _needs_highway_env()
    source = "highway-v0" if config.simulator == "highway" else "synthetic:merge?seed=0"
    first: list[dict] = []
    evaluate([source], ["ncr"], "cv", tmp_path, config, on_result=first.append)
    again: list[dict] = []
    summary = evaluate([source], ["ncr"], "cv", tmp_path, config, on_result=again.append)
    assert len(first) == 1 and again == [] and summary["ncr"]["episodes"] == 1
    more = replace_seeds(config, (0, 1))
    added: list[dict] = []
    evaluate([source], ["ncr"], "cv", tmp_path, more, on_result=added.append)
    assert [r["seed"] for r in added] == [1]  # only the new seed runs
    assert len(read_records(tmp_path / "episodes.jsonl")) == 2


def replace_seeds(config: EvalConfig, seeds: tuple[int, ...]) -> EvalConfig:
    return replace(config, seeds=seeds)


def test_a_failed_episode_is_retried_on_the_rerun(tmp_path: Path) -> None:
    evaluate(["synthetic:merge?seed=0"], ["tpp"], "no-such-predictor", tmp_path, BUILTIN)
    (failed,) = read_records(tmp_path / "episodes.jsonl")
    assert "error" in failed
    retried: list[dict] = []
    evaluate(
        ["synthetic:merge?seed=0"],
        ["tpp"],
        "no-such-predictor",
        tmp_path,
        BUILTIN,
        on_result=retried.append,
    )
    assert len(retried) == 1 and retried[0]["key"] == failed["key"]


def test_highway_settings_are_checked_on_resume(tmp_path: Path) -> None:
    _needs_highway_env()
    evaluate(["highway-v0"], ["idm"], "cv", tmp_path, HIGHWAY)
    longer = EvalConfig(simulator="highway", highway=HighwayConfig(duration=0.6))
    with pytest.raises(ValueError, match=r"highway\.duration 0\.4 -> 0\.6"):
        evaluate(["highway-v0"], ["idm"], "cv", tmp_path, longer)


def test_the_pool_gives_the_same_records_with_one_and_two_workers(tmp_path: Path) -> None:
    sources = ["synthetic:merge?seed=0", "synthetic:highway?seed=1"]
    config = replace_seeds(BUILTIN, (0, 1))
    evaluate(sources, ["tpp"], "cv", tmp_path / "one", config, workers=1)
    evaluate(sources, ["tpp"], "cv", tmp_path / "two", config, workers=2)
    one, two = _records(tmp_path / "one"), _records(tmp_path / "two")
    assert len(one) == 4 and one == two
    assert not any("error" in r for r in one.values())


def test_a_simulator_stays_open_while_the_settings_do() -> None:
    simulator: Simulator = open_simulator(BUILTIN)
    assert isinstance(simulator, BuiltinSimulator)
    assert open_simulator(BUILTIN) is simulator
    assert open_simulator(replace_seeds(BUILTIN, (0,))) is simulator  # equal settings
    assert open_simulator(EvalConfig(sim=SimConfig(duration=0.7, spawn=0))) is not simulator


def test_highway_episodes_take_the_environment_ids_as_sources() -> None:
    episodes = plan_episodes(["merge-v0"], ["tpp", "idm"], "cv", True, (0, 1), "highway")
    assert [(e.source, e.planner, e.predictor, e.seed) for e in episodes] == [
        ("merge-v0", "tpp", "cv", 0),
        ("merge-v0", "idm", "", 0),
        ("merge-v0", "tpp", "cv", 1),
        ("merge-v0", "idm", "", 1),
    ]


def test_highway_records_only_its_own_settings_and_refuses_the_built_in_planners() -> None:
    settings = episode_settings(HIGHWAY)
    assert list(settings) == ["highway"] and settings["highway"]["duration"] == 0.4
    derived = episode_settings(
        EvalConfig(simulator="highway", sim=SimConfig(duration=3.0, spawn=0))
    )
    assert derived["highway"]["duration"] == 3.0  # without highway settings: sim's duration
    assert derived["highway"]["planner_config"] == json.loads(
        json.dumps(asdict(HighwayConfig().planner_config))
    )
    with pytest.raises(ValueError, match="highway-env episodes plan with"):
        EvalConfig(simulator="highway", planner=PlannerConfig(cost=CostWeights(collision=1.0)))


@pytest.mark.data
def test_a_sumo_record_shares_the_schema_and_a_rerun_skips_it(
    shared_data: Path, tmp_path: Path
) -> None:
    pytest.importorskip("commonroad_sumo", reason="pip install 'tpp[commonroad]'")
    scene = str(shared_data / "commonroad_ngsim" / "USA_Peach-1_1_T-1.xml.gz")
    config = EvalConfig(sim=SimConfig(duration=1.0, spawn=0), simulator="sumo")
    first: list[dict] = []
    evaluate([scene], ["ncr"], "cv", tmp_path, config, on_result=first.append)
    (record,) = first
    assert "error" not in record, record.get("error")
    assert list(record)[: len(RECORD_FIELDS)] == list(RECORD_FIELDS)
    assert record["sim"] == "sumo" and record["steps"] > 0 and len(record["plan_ms"]) > 0
    again: list[dict] = []
    evaluate([scene], ["ncr"], "cv", tmp_path, config, on_result=again.append)
    assert again == []
