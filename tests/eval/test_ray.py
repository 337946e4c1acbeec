"""`evaluate(..., ray_address=...)` on a local Ray instance gives the serial run's records."""

from __future__ import annotations

import pytest

from tpp.eval.runner import EvalConfig, evaluate, read_records
from tpp.sim.closed_loop import SimConfig

ray = pytest.importorskip("ray")

SOURCES = ["synthetic:highway?seed=1", "synthetic:merge?seed=1"]
TIMING = {"plan_ms", "plan_ms_p50", "plan_ms_p99"}  # differ from run to run
CONFIG = EvalConfig(sim=SimConfig(duration=0.5, spawn=0))


def _records(out) -> dict[str, dict]:
    records = read_records(out / "episodes.jsonl")
    return {r["key"]: {k: v for k, v in r.items() if k not in TIMING} for r in records}


@pytest.fixture(scope="module")
def serial(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    out = tmp_path_factory.mktemp("serial")
    evaluate(SOURCES, ["tpp"], "cv", out, CONFIG)
    records = _records(out)
    assert len(records) == 2 and not any("error" in r for r in records.values())
    return records


def test_ray_records_equal_serial_and_a_started_instance_is_shut_down(tmp_path, serial) -> None:
    assert not ray.is_initialized()
    summary = evaluate(SOURCES, ["tpp"], "cv", tmp_path, CONFIG, ray_address="local")
    assert _records(tmp_path) == serial
    assert summary["tpp"]["episodes"] == 2
    assert not ray.is_initialized()


def test_ray_uses_and_keeps_the_callers_instance(tmp_path, serial) -> None:
    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        evaluate(SOURCES, ["tpp"], "cv", tmp_path, CONFIG, ray_address="local")
        assert _records(tmp_path) == serial
        assert ray.is_initialized()
    finally:
        ray.shutdown()


def test_ray_address_that_does_not_answer_fails_fast(tmp_path) -> None:
    with pytest.raises(ConnectionError, match=r"no Ray cluster answers at 127\.0\.0\.1:9"):
        evaluate(SOURCES, ["tpp"], "cv", tmp_path, CONFIG, ray_address="127.0.0.1:9")
    assert not ray.is_initialized()
