"""Progress bars know their totals (so tqdm shows the time left), and `tpp experiment paper`'s
chart and report say what was run."""

from __future__ import annotations

from tpp.cli import main
from tpp.eval.experiment import closed_loop_chart, experiment_header, quick_config
from tpp.eval.report import (
    BAR_CHART_METRICS,
    current_commit,
    run_caption,
    run_header,
    save_bar_charts,
    version_line,
)
from tpp.viz.plot import pyplot


def last_bar_line(err: str, desc: str) -> str:
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.startswith(desc)]
    return lines[-1]


def test_highway_shows_a_bar_over_its_episodes(capsys):
    args = ["highway", "--env", "intersection-v1", "--episodes", "2", "--duration", "0.5"]
    assert main([*args, "--planner", "idm"]) == 0
    err = capsys.readouterr().err
    assert last_bar_line(err, "episodes").startswith("episodes: 100%")
    assert "2/2" in last_bar_line(err, "episodes") and "crashed" in err
    first = [line for line in err.replace("\r", "\n").splitlines() if "0/2" in line]
    assert first  # drawn before the first episode ends: a total from the start


def test_the_closed_loop_chart_names_its_units_and_settings():
    config = quick_config(seeds=(0, 1))
    table = {"synthetic": {"kinematic": {"tpp": {"collision_rate": 0.0}, "ncr": {}}}}
    scenes = {"synthetic": ["synthetic:merge?seed=0"]}
    figure = closed_loop_chart(table, config, scenes)
    (axis,) = figure.axes
    assert "collision" in axis.get_title()
    assert axis.get_ylabel() == "collision [% of simulated steps]"
    assert axis.get_xlabel() == "dataset / predictor"
    assert axis.get_ylim() == (0.0, 1.0)  # all zero: an axis from 0
    caption = "\n".join(t.get_text() for t in figure.texts)
    for part in ("synthetic 1 scene;", "seeds 0, 1", "predictors kinematic", "0.2 s", "tpp "):
        assert part in caption
    assert [t.get_text() for t in axis.get_legend().get_texts()] == ["TPP", "NCR"]
    pyplot().close(figure)


def test_the_report_and_summary_start_with_what_was_run():
    config = quick_config(seeds=(3,))
    header = experiment_header(config, {"synthetic": ["synthetic:merge?seed=0"]})
    assert header.startswith("# The paper's experiments")
    for part in ("synthetic 1 scene: synthetic:merge?seed=0", "planners: TPP, NCR", "seeds: 3"):
        assert part in header
    assert "closed loop (Table III) kinematic" in header
    assert version_line() in header
    records = [{"source": "a/b.json", "planner": "tpp", "seed": 0}]
    summary_header = run_header(records, "reactive", "builtin")
    commit = current_commit()  # "" outside a git checkout
    if commit:
        assert f"(commit {commit[:12]})" in version_line() and commit[:12] in summary_header
    else:
        assert "commit" not in version_line()
    assert version_line() in summary_header


def test_the_eval_bar_charts_carry_the_run_settings(tmp_path, monkeypatch):
    plt = pyplot()
    closed = []
    monkeypatch.setattr(plt, "close", closed.append)
    records = [{"source": "x/a.json", "planner": "tpp", "seed": 2}]
    summary = {"tpp": {metric: 0.0 for metric in BAR_CHART_METRICS}}
    save_bar_charts(summary, tmp_path, BAR_CHART_METRICS, run_caption(records, "cv", "builtin"))
    assert len(closed) == 1 + len(BAR_CHART_METRICS)
    for figure in closed:
        caption = "\n".join(t.get_text() for t in figure.texts)
        assert "builtin simulator, predictor cv, 1 episodes on 1 scenes, seeds 2" in caption
        assert "% of simulated steps" in caption and version_line() in caption
        assert all(axis.get_title() and axis.get_xlabel() == "planner" for axis in figure.axes)
        figure.clear()
    assert (tmp_path / "metrics.png").stat().st_size > 0
