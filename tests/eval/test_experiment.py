"""`tpp experiment paper`: the quick run writes all four tables, and a rerun resumes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tpp.cli import main
from tpp.eval import experiment
from tpp.eval.experiment import ExperimentConfig, closed_loop_sources, quick_config, run_paper


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    return out, run_paper(quick_config(), out)


def test_quick_run_writes_every_table(quick_report):
    out, report = quick_report
    text = report.read_text()
    for heading in ("Table II", "Table III", "Table IV", "Table V"):
        assert f"## {heading}" in text
    assert "| synthetic | cv |" in text and "| synthetic | kinematic | tpp |" in text
    assert "| synthetic | unconditioned |" in text
    assert "tree sampling" in text and "dynamic programming" in text
    assert "| synthetic | kinematic | NCR |" in text  # TPP minus NCR over the paired episodes
    assert (out / "table3_collision.png").stat().st_size > 0
    episodes = (out / "closed_loop" / "synthetic_kinematic" / "episodes.jsonl").read_text()
    assert len(episodes.splitlines()) == 2  # tpp and ncr, one scene, one seed


def test_rerun_resumes_without_recomputing(quick_report, monkeypatch):
    out, _ = quick_report
    before = {p: p.read_text() for p in out.rglob("*.json*")}

    def fail(*args, **kwargs):
        raise AssertionError("recomputed a finished piece")

    monkeypatch.setattr("tpp.learning.predict_eval.evaluate_windows", fail)
    monkeypatch.setattr("tpp.learning.predict_eval.counterfactual_comparison", fail)
    monkeypatch.setattr("tpp.bench.run_benchmarks", fail)
    monkeypatch.setattr("tpp.eval.runner.run_episode", fail)
    run_paper(quick_config(), out)
    for path, text in before.items():
        if path.name != "summary.json":
            assert path.read_text() == text, path


def test_more_predictors_add_only_their_runs(tmp_path):
    config = quick_config(prediction_predictors=("cv",), closed_loop_predictors=("cv",))
    run_paper(config, tmp_path)
    first = json.loads((tmp_path / "prediction" / "synthetic_cv.json").read_text())
    run_paper(
        quick_config(prediction_predictors=("cv", "kinematic"), closed_loop_predictors=("cv",)),
        tmp_path,
    )
    assert json.loads((tmp_path / "prediction" / "synthetic_cv.json").read_text()) == first
    assert (tmp_path / "prediction" / "synthetic_kinematic.json").is_file()


def test_ngsim_subset_is_spread_over_the_files(shared_data):
    config = ExperimentConfig(data=str(shared_data), ngsim_scenes=6)
    subset = closed_loop_sources(config, "commonroad_ngsim")
    every = closed_loop_sources(
        ExperimentConfig(data=str(shared_data), ngsim_scenes=0), "commonroad_ngsim"
    )
    assert len(subset) == 6 and len(set(subset)) == 6 and set(subset) <= set(every)
    locations = {name.split("/")[-1].split("_")[1].split("-")[0] for name in subset}
    assert len(locations) >= 2  # not all from one recording site
    assert len(closed_loop_sources(config, "nuscenes_mini")) == 8


def test_missing_data_directory_is_a_clear_error(tmp_path, capsys):
    code = main(
        ["experiment", "paper", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path)]
    )
    assert code != 0
    assert "nothing" in capsys.readouterr().err


def _record(planner: str, seed: int, collision_rate: float, steps: int = 100) -> dict:
    return {
        "source": "s",
        "ego": "",
        "seed": seed,
        "planner": planner,
        "steps": steps,
        "collision_rate": collision_rate,
    }


def test_paired_difference_and_its_interval():
    from tpp.metrics.stats import paired_difference

    # TPP collides in none of 20 episodes, the baseline in 10 % of the steps of every one
    records = [_record("tpp", i, 0.0) for i in range(20)]
    records += [_record("ncr", i, 10.0) for i in range(20)]
    records.append(_record("ncr", 99, 50.0))  # unpaired: ignored
    result = paired_difference(records, "tpp", "ncr")
    assert result["pairs"] == 20
    assert result["difference"] == pytest.approx(-10.0)
    assert result["low"] == pytest.approx(-10.0) and result["high"] == pytest.approx(-10.0)
    # one bad episode out of 20: the mean moves, the interval reaches zero
    records = [_record("tpp", i, 40.0 if i == 0 else 0.0) for i in range(20)]
    records += [_record("ncr", i, 0.0) for i in range(20)]
    result = paired_difference(records, "tpp", "ncr")
    assert result["difference"] == pytest.approx(2.0)
    assert result["low"] == pytest.approx(0.0) and result["high"] > 2.0
    assert paired_difference(records, "tpp", "ncg")["pairs"] == 0


def test_bootstrap_difference_weights_the_pairs():
    from tpp.metrics.stats import bootstrap_difference

    # windows of 1 and 3 agents, summed differences -1 and -3 m: -1 m an agent in every resample
    result = bootstrap_difference(np.array([-1.0, -3.0]), np.array([1.0, 3.0]))
    assert result == {"difference": -1.0, "low": -1.0, "high": -1.0, "pairs": 2}
    # -2 m over the lone agent: the mean is -5/4, resamples range from -2 to -1
    result = bootstrap_difference(np.array([-2.0, -3.0]), np.array([1.0, 3.0]))
    assert result["difference"] == pytest.approx(-1.25)
    assert result["low"] == pytest.approx(-2.0) and result["high"] == pytest.approx(-1.0)
    assert bootstrap_difference(np.zeros(0), np.zeros(0))["pairs"] == 0


def test_paired_progress_is_the_mean_of_the_episodes_differences():
    from tpp.metrics.stats import paired_difference

    # a long and a short episode: progress is not weighted by steps, as rates are
    records = [
        {**_record("tpp", 0, 0.0, steps=300), "progress_m": 90.0},
        {**_record("ncr", 0, 0.0, steps=300), "progress_m": 80.0},
        {**_record("tpp", 1, 0.0, steps=50), "progress_m": 20.0},
        {**_record("ncr", 1, 0.0, steps=50), "progress_m": 20.0},
    ]
    result = paired_difference(records, "tpp", "ncr", "progress_m")
    assert result["difference"] == pytest.approx(5.0)
    assert result["low"] == pytest.approx(0.0) and result["high"] == pytest.approx(10.0)


def test_at_equal_progress_reads_the_baseline_curve_at_tpps_progress():
    from tpp.metrics.stats import at_equal_progress

    def run(tpp_rate, tpp_progress, ncr_rate, ncr_progress):
        records = []
        for i in range(10):
            records.append({**_record("tpp", i, tpp_rate), "progress_m": tpp_progress})
            records.append({**_record("ncr", i, ncr_rate), "progress_m": ncr_progress})
        return records

    # the baseline trades collisions for progress: 1 % at 50 m, 3 % at 70 m; TPP 1 % at 60 m,
    # where the baseline's line gives 2 %
    runs = {500.0: run(1.0, 60.0, 3.0, 70.0), 1000.0: run(0.5, 55.0, 1.0, 50.0)}
    result = at_equal_progress(runs, "tpp", "ncr", 500.0)
    assert result["episodes"] == 10
    assert result["progress_m"] == pytest.approx(60.0)
    assert result["difference"] == pytest.approx(-1.0)
    assert result["low"] == pytest.approx(-1.0) and result["high"] == pytest.approx(-1.0)
    # TPP faster than the baseline ever gets: no figure, not an extrapolation
    runs[500.0] = run(1.0, 80.0, 3.0, 70.0)
    assert np.isnan(at_equal_progress(runs, "tpp", "ncr", 500.0)["difference"])
    with pytest.raises(ValueError, match="no run at setting 250"):
        at_equal_progress(runs, "tpp", "ncr", 250.0)


def test_verdicts_mark_intervals_that_exclude_zero():
    clear = {"difference": -1.0, "low": -1.5, "high": -0.5, "pairs": 30}
    unclear = {"difference": -1.0, "low": -2.0, "high": 0.5, "pairs": 30}
    paired = {"d": {"p": {"ncr": {"collision_rate": clear, "offroad_rate": unclear}}}}
    text = experiment.closed_loop_verdicts(paired)
    assert "**-1.00 [-1.50, -0.50]**" in text
    assert "| -1.00 [-2.00, +0.50] |" in text
    assert "progress" not in text  # results paired before progress was: no column
    paired["d"]["p"]["ncr"]["progress_m"] = {
        "difference": 2.0,
        "low": 1.0,
        "high": 3.0,
        "pairs": 30,
    }
    text = experiment.closed_loop_verdicts(paired)
    assert "Δ progress [m] [95 % CI]" in text and "**+2.00 [+1.00, +3.00]**" in text


def test_paired_table_counts_only_this_configurations_episodes(quick_report):
    out, _ = quick_report
    log = out / "closed_loop" / "synthetic_kinematic" / "episodes.jsonl"
    lines = log.read_text().splitlines()
    try:  # an episode of another configuration (seed 7) in the same run directory
        extra = [
            json.dumps({**json.loads(line), "seed": 7, "key": json.loads(line)["key"] + "7"})
            for line in lines
        ]
        log.write_text("\n".join(lines + extra) + "\n")
        paired = experiment.paired_table(quick_config(), out)
        assert paired["synthetic"]["kinematic"]["ncr"]["collision_rate"]["pairs"] == 1
    finally:
        log.write_text("\n".join(lines) + "\n")
