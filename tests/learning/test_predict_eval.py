"""Open-loop prediction metrics: hand-computed examples, layout helpers and `tpp predict-eval`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tpp.cli import main
from tpp.config import PredictorConfig
from tpp.learning.counterfactual import ego_affected_ids
from tpp.learning.frames import FUTURE_STEPS, NUM_HIST
from tpp.learning.predict_eval import (
    counterfactual_comparison,
    evaluate_windows,
    leaf_paths,
    log_ego_tree,
    synthetic_log,
    window_errors,
)
from tpp.registry import make_predictor
from tpp.types import ScenarioStage, ScenarioTree, SceneLog

SYNTHETIC = "synthetic:highway?seed=0&num_agents=8"


def test_window_errors_against_a_hand_computed_example():
    # two agents, two steps, two joint leaves
    truth = np.array([[[1.0, 0.0], [2.0, 0.0]], [[0.0, 1.0], [0.0, 2.0]]])
    leaf0 = truth + np.array([[[0.0, 3.0], [0.0, 4.0]], [[0.0, 0.0], [0.0, 0.0]]])  # agent 0 off
    leaf1 = truth + np.array([[[1.0, 0.0], [1.0, 0.0]], [[1.0, 0.0], [2.0, 0.0]]])
    pred = np.stack([leaf0, leaf1])
    errors = window_errors(pred, np.array([0.75, 0.25]), truth)
    # ADE per leaf and agent: leaf0 (3.5, 0), mean 1.75; leaf1 (1, 1.5), mean 1.25 -> leaf1 best
    np.testing.assert_allclose(errors["minADE"], [1.0, 1.5])
    np.testing.assert_allclose(errors["minFDE"], [1.0, 2.0])
    np.testing.assert_allclose(errors["meanADE"], [0.75 * 3.5 + 0.25 * 1.0, 0.25 * 1.5])
    np.testing.assert_allclose(errors["meanFDE"], [0.75 * 4.0 + 0.25 * 1.0, 0.25 * 2.0])


def test_leaf_paths_follow_the_layout():
    num_agents, steps = 1, 2
    # stage 1: 2 modes, x = mode; stage 2: 2 modes per parent, x = 10 * parent + child
    s1 = np.zeros((1, 2, num_agents, steps, 4))
    s1[..., 0] = np.arange(2)[None, :, None, None]
    s2 = np.zeros((3, 4, num_agents, steps, 4))  # three ego nodes, row 1 is read
    s2[1, ..., 0] = np.array([0, 1, 10, 11])[:, None, None]
    tree = ScenarioTree(
        stages=(
            ScenarioStage(2, s1, np.array([[0.6, 0.4]])),
            ScenarioStage(2, s2, np.tile([[0.5, 0.5, 0.9, 0.1]], (3, 1))),
        ),
        agent_extent=np.ones((1, 2)),
        agent_kind=np.zeros(1, int),
        agent_ids=("a",),
        is_ego_conditioned=True,
    )
    states, prob = leaf_paths(tree, [0, 1])
    assert states.shape == (4, num_agents, 2 * steps, 4)
    np.testing.assert_allclose(states[:, 0, 0, 0], [0, 0, 1, 1])
    np.testing.assert_allclose(states[:, 0, -1, 0], [0, 1, 10, 11])
    np.testing.assert_allclose(prob, [0.3, 0.3, 0.36, 0.04])


def test_log_ego_tree_is_the_logged_future():
    scene_log = synthetic_log(SYNTHETIC)
    step = NUM_HIST - 1
    tree = log_ego_tree(scene_log, 0, step)
    assert [s.num_nodes for s in tree.stages] == [1, 1]
    np.testing.assert_allclose(tree.path_states([0, 0]), scene_log.states[0, step : step + 21])
    np.testing.assert_allclose(tree.stages[1].states[0, 0], tree.stages[0].states[0, -1])
    with pytest.raises(ValueError, match="not recorded"):
        log_ego_tree(scene_log, 0, step + 1)


def test_predict_eval_on_a_synthetic_scene():
    sources = [SYNTHETIC, "synthetic:highway?seed=1&num_agents=8"]
    cv = evaluate_windows(make_predictor("cv"), sources)
    kinematic = evaluate_windows(make_predictor("kinematic"), sources)
    for result in (cv, kinematic):
        assert result["num_samples"] > 0 and result["all"]["num_samples"] >= result["num_samples"]
        for name in ("minADE", "minFDE", "meanADE", "meanFDE"):
            assert np.isfinite(result[name]) and result[name] >= 0
    # cv is one mode: min = mean; kinematic's keep-speed leaf is cv's, so its min is no worse,
    # and on cruising traffic its braking mode makes the probability-weighted mean worse
    assert cv["minADE"] == pytest.approx(cv["meanADE"])
    assert kinematic["minADE"] <= cv["minADE"] + 1e-9
    assert cv["meanADE"] <= kinematic["meanADE"]
    assert cv["meanFDE"] <= kinematic["meanFDE"]
    learned = evaluate_windows(make_predictor("learned"), sources)
    assert np.isfinite(learned["minADE"]) and learned["num_samples"] == cv["num_samples"]


def test_predict_eval_on_a_real_scene(shared_data):
    sources = [str(shared_data / "nuscenes_mini" / f"scene-{n}.pkl") for n in ("1100", "0916")]
    result = evaluate_windows(make_predictor("cv"), sources, stride=10)
    assert result["num_samples"] > 20
    assert 0.2 < result["minADE"] < 2.0 and result["minADE"] < result["minFDE"] < 5.0
    assert result["all"]["minADE"] <= result["minADE"]  # parked cars are easy for cv
    assert set(result["per_dataset"]) == {"nuscenes_mini"}
    logs = result["per_log"]
    assert set(logs) == {"scene-1100.pkl", "scene-0916.pkl"}
    counts = [logs[name]["num_samples"] for name in logs]
    assert sum(counts) == result["num_samples"]
    weighted = sum(logs[name]["minADE"] * n for name, n in zip(logs, counts)) / sum(counts)
    assert weighted == pytest.approx(result["minADE"])


def test_ego_affected_agents_are_those_the_perturbation_moved():
    steps = NUM_HIST + FUTURE_STEPS + 1
    lanes = np.zeros((4, steps, 4))
    lanes[..., 1] = 10.0 * np.arange(4)[:, None]  # each track in its own lane
    twin = SceneLog(
        states=lanes,
        valid=np.ones((4, steps), dtype=bool),
        extent=np.ones((4, 2)),
        kind=np.zeros(4, dtype=int),
        ids=("ego", "moved", "nudged", "before"),
        ego_index=0,
        lane_map=None,
    )
    states = twin.states.copy()
    states[0, :, 0] = 5.0  # the ego itself never counts
    states[1, -1, 0] = 0.6  # beyond EGO_AFFECTED_M at the horizon's last step
    states[2, NUM_HIST + 1 :, 1] += 0.4  # within it throughout
    states[3, NUM_HIST, 0] = 3.0  # moved, but at the window step, before the horizon
    order = [0, 3, 2, 1]  # tracks are matched by id, not by index
    counterfactual = SceneLog(
        **{**vars(twin), "states": states[order], "ids": tuple(twin.ids[i] for i in order)}
    )
    assert ego_affected_ids(counterfactual, twin, [NUM_HIST]) == {"moved"}
    # a track the twin does not record over the horizon is not affected
    hidden = SceneLog(**{**vars(twin), "valid": twin.valid & (np.arange(steps) <= NUM_HIST)})
    assert ego_affected_ids(counterfactual, hidden, [NUM_HIST]) == frozenset()


def test_counterfactual_comparison_runs():
    result = counterfactual_comparison(
        lambda conditioned: make_predictor(
            "reactive", PredictorConfig(is_ego_conditioned=conditioned)
        ),
        [SYNTHETIC],
        per_log=2,
    )
    for name in ("conditioned", "unconditioned"):
        figures = result[name]
        assert figures["num_windows"] >= 1
        assert 0.0 <= figures["ego_collision_rate"] <= 100.0
        assert np.isfinite(figures["minADE"])
        affected = figures["ego_affected"]
        assert affected["num_samples"] <= figures["num_samples"]
        assert set(affected) >= {"minADE", "ego_collision_rate", "true_collision_rate"}
    assert set(result["ego_affected_difference"]) == {"minADE", "minFDE", "meanADE", "meanFDE"}
    # a predictor that ignores the ego scores both variants alike, agent for agent
    blind = counterfactual_comparison(
        lambda conditioned: make_predictor("cv"), [SYNTHETIC], per_log=2
    )
    for delta in blind["ego_affected_difference"].values():
        assert delta["pairs"] >= 1 and delta["difference"] == delta["low"] == delta["high"] == 0.0


def test_predict_eval_counterfactual_command(tmp_path, capsys):
    out = tmp_path / "conditioning.json"
    args = ["predict-eval", "--scenes", SYNTHETIC, "--predictor", "kinematic", "--out", str(out)]
    assert main([*args, "--counterfactual", "--per-log", "2"]) == 0
    data = json.loads(out.read_text())
    assert {"conditioned", "unconditioned", "ego_affected_difference"} <= set(data)
    printed = capsys.readouterr().out
    assert "conditioned, ego-affected |" in printed
    assert "conditioned - unconditioned, ego-affected, minADE:" in printed


def test_predict_eval_command(tmp_path):
    out = tmp_path / "eval.json"
    assert (
        main(["predict-eval", "--scenes", SYNTHETIC, "--predictor", "kinematic", "--out", str(out)])
        == 0
    )
    data = json.loads(out.read_text())
    assert data["predictor"] == "kinematic"
    for key in ("minADE", "minFDE", "meanADE", "meanFDE", "num_samples", "all"):
        assert key in data
    assert (
        main(["predict-eval", "--scenes", SYNTHETIC, "--predictor", "nonsense", "--out", str(out)])
        == 2
    )
