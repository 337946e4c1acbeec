"""`tpp train`'s chart names the model and settings, labels its axes and picks its y scale; the
training bar knows its total (steps, or the time budget) and so shows the time left."""

from __future__ import annotations

from tpp.learning.config import ModelConfig, TrainConfig
from tpp.learning.frames import NUM_HIST
from tpp.learning.predict_eval import synthetic_log
from tpp.learning.training import LOSS_LABEL, TrainResult, curves_figure, train
from tpp.learning.windows import stack_windows, window_at
from tpp.viz.plot import pyplot


def result(train_curve, val_curve) -> TrainResult:
    return TrainResult(None, 500, 90.0, train_curve, val_curve)


def texts(figure) -> str:
    return "\n".join(t.get_text() for t in figure.texts)


def test_the_chart_names_the_model_the_settings_and_the_units():
    config = TrainConfig(max_steps=500, batch_size=16, learning_rate=1e-3, seed=3)
    model = ModelConfig(architecture="behavior", hidden=32, num_modes=3)
    curves = result([(10, 4.0), (250, 1.5), (500, 1.0)], [(0, 4.2), (250, 1.6), (500, 1.1)])
    figure = curves_figure(curves, config, model, data="12 training windows from 3 logs in x")
    (axis,) = figure.axes
    assert "behavior" in axis.get_title() and "hidden 32" in axis.get_title()
    assert "3 modes" in axis.get_title()
    assert axis.get_xlabel() == "optimisation step"
    assert axis.get_ylabel() == LOSS_LABEL and "[m]" in LOSS_LABEL
    caption = texts(figure)
    for part in ("500 steps", "batch 16", "learning rate 0.001", "seed 3", "12 training windows"):
        assert part in caption
    labels = [t.get_text() for t in axis.get_legend().get_texts()]
    assert labels[0] == "train (running mean)" and labels[1].startswith("validation")
    assert axis.get_yscale() == "linear"  # 1.0 .. 4.2: less than a decade
    pyplot().close(figure)


def test_losses_over_decades_get_a_log_axis_and_negative_ones_a_linear_one():
    config = TrainConfig(max_steps=500)
    figure = curves_figure(result([(10, 50.0), (500, 0.5)], []), config)
    assert figure.axes[0].get_yscale() == "log"
    assert "0.3 min budget" not in texts(figure) and "500 steps at most" in texts(figure)
    pyplot().close(figure)
    figure = curves_figure(result([(10, 50.0), (500, -0.5)], []), config)
    assert figure.axes[0].get_yscale() == "linear"
    pyplot().close(figure)


def test_a_time_budgeted_training_bar_counts_down_the_budget(capsys):
    logs = [synthetic_log(f"synthetic:highway?seed={seed}&num_agents=4") for seed in range(3)]
    windows = stack_windows(
        [window_at(scene_log, NUM_HIST - 1, 0, max_agents=6) for scene_log in logs],
        ("synthetic",),
    )
    config = TrainConfig(minutes=0.01, batch_size=2, val_every=10_000, num_threads=1)
    small = ModelConfig(hidden=16, num_heads=2, num_modes=2)
    trained = train(windows, None, small, config, progress=True)
    assert trained.steps >= 1
    bar = capsys.readouterr().err
    assert "train" in bar and "<" in bar and "step=" in bar
    last = bar.replace("\r", "\n").strip().splitlines()[-1]
    assert "100%" in last and "<00:00" in last  # the budget is the total: time left is known
