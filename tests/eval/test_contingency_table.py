"""benchmarks/contingency.py: the table's figures are the episodes' own, per episode."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "contingency.py"


@pytest.fixture(scope="module")
def table_script():
    spec = importlib.util.spec_from_file_location("contingency_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def record(planner: str, seed: int, collided: bool, progress: float) -> dict:
    return {
        "source": f"contingency:lead-brake?seed={seed}",
        "ego": "",
        "seed": 0,
        "planner": planner,
        "steps": 61,
        "has_collision": collided,
        "collision_rate": 100.0 / 61 * collided,
        "offroad_rate": 0.0,
        "progress_m": progress,
        "score": 50.0,
    }


def test_collision_episodes_are_a_share_of_episodes(table_script) -> None:
    records = [
        record(p, s, p == "ncg" and s < 2, 90.0 + s)
        for p in ("tpp", "nce", "ncr", "ncg")
        for s in range(4)
    ]
    result = table_script.compare(records)
    assert result["planners"]["ncg"]["collision_episodes"] == pytest.approx(50.0)
    assert result["planners"]["tpp"]["collision_episodes"] == 0.0
    assert result["best_baseline"] in ("nce", "ncr")
    paired = table_script.compare([*records, record("tpp", 9, True, 1.0)])["tpp_minus_best"]
    assert paired["collision_episodes"]["pairs"] == 4  # the unpaired episode is left out


def test_the_script_runs_a_small_table(table_script, tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "table"
    argv = [
        "contingency.py",
        "--count",
        "2",
        "--cells",
        "cv:short",
        "--sweep-count",
        "2",
        "--weights",
        "250,500",
        "--families",
        "lead-brake",
        "--duration",
        "1",
        "--workers",
        "1",
        "--out",
        str(out),
    ]
    monkeypatch.setattr(sys, "argv", argv)
    table_script.main()
    data = json.loads((out / "contingency.json").read_text())
    rows = data["table"]["lead-brake"]["cv:short"]["planners"]
    assert {p: r["episodes"] for p, r in rows.items()} == {"tpp": 2, "nce": 2, "ncr": 2, "ncg": 2}
    assert set(data["at_equal_progress"]["lead-brake"]) == {"250.0", "500.0"}
    assert (out / "contingency_frontier.png").stat().st_size > 0
    assert "| lead-brake | cv:short | tpp | 2 |" in (out / "contingency.md").read_text()


def test_a_cell_may_carry_its_own_count_and_a_bad_one_is_named(table_script) -> None:
    assert table_script.parse_cell("kinematic:long", 300) == ("kinematic", "long", 300)
    assert table_script.parse_cell("reactive:short:100", 300) == ("reactive", "short", 100)
    for bad in (
        "kinematic",
        "kinematic:medium",
        "kinematic:long:0",
        "kinematic:long:x",
        "a:long:1:2",
    ):
        with pytest.raises(SystemExit, match=bad):
            table_script.parse_cell(bad, 300)


def test_the_verdict_reads_equal_progress_first_and_the_default_weight_else(table_script) -> None:
    def d(difference, low, high):
        return {"difference": difference, "low": low, "high": high}

    farther = {"collision_episodes": d(1.0, -1.0, 3.0), "progress_m": d(5.0, 4.0, 6.0)}
    outside = d(float("nan"), -4.0, -1.0)  # the resamples inside do not count
    assert table_script.verdict(farther, [outside]) == "collisions not told apart, farther"
    assert table_script.verdict(farther, [outside, d(-2.0, -3.0, -0.5)]) == (
        "fewer collisions at equal progress"
    )
    assert table_script.verdict(farther, [d(2.0, 0.5, 3.0)]) == "more collisions at equal progress"
    same = {"collision_episodes": d(0.0, 0.0, 0.0), "progress_m": d(-0.4, -0.6, -0.3)}
    assert table_script.verdict(same, []) == "the same collision episodes, shorter"
    trades = {"collision_episodes": d(7.0, 4.3, 10.0), "progress_m": d(21.0, 19.0, 23.0)}
    assert table_script.verdict(trades, []) == "more collisions, farther"
