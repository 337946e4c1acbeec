"""The learned behaviour model: layout, causal consistency, determinism, training, checkpoints."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from tpp.cli import main
from tpp.config import PlannerConfig, PredictorConfig, SamplerConfig
from tpp.data.synthetic import make_scene
from tpp.dynamics import rollout
from tpp.eval.runner import EvalConfig, default_batch, evaluate, read_records
from tpp.learning.config import ModelConfig, TrainConfig, WindowConfig
from tpp.learning.counterfactual import counterfactual_case, counterfactual_windows
from tpp.learning.dataset import split_windows
from tpp.learning.frames import NUM_HIST, from_frame, lane_segments, to_frame
from tpp.learning.learned import (
    DEFAULT_CHECKPOINT,
    LearnedPredictor,
    ModelCall,
    batch_chunks,
    default_predictor,
    far_tiles,
    from_checkpoint,
    load_model,
    save_checkpoint,
)
from tpp.learning.model import BehaviorModel, current_yaw_rate, integrate, leader_features
from tpp.learning.predict_eval import synthetic_log
from tpp.learning.splits import is_validation, split_files
from tpp.learning.training import (
    WeightAverage,
    WindowBatch,
    evaluate_loss,
    forward_tree,
    train,
    tree_losses,
)
from tpp.learning.windows import MAX_AGENTS, Windows, stack_windows, window_at
from tpp.registry import make_planner, make_predictor
from tpp.sampler.tree import sample_scene_tree
from tpp.sim.closed_loop import SimConfig
from tpp.types import Agents, EgoTree
from trees import make_stage, random_tree, regrown_after

DT = 0.1
SMALL = ModelConfig(hidden=32, num_modes=3, num_heads=4)


def small_model(seed: int = 0, config: ModelConfig = SMALL) -> BehaviorModel:
    torch.manual_seed(seed)
    return BehaviorModel(config).eval()


@pytest.fixture(scope="module")
def scene():
    return make_scene("highway", seed=1)


def check_layout(tree, ego_tree, num_modes, num_agents, is_conditioned=True):
    num_prev = 1
    for stage, ego_stage in zip(tree.stages, ego_tree.stages):
        num_ego = ego_stage.num_nodes if is_conditioned else 1
        num_scen = num_prev * num_modes
        assert stage.branching == num_modes
        assert stage.states.shape == (num_ego, num_scen, num_agents, ego_stage.num_steps, 4)
        assert stage.prob.shape == (num_ego, num_scen)
        assert np.isfinite(stage.states).all()
        np.testing.assert_allclose(stage.prob.reshape(num_ego, num_prev, -1).sum(-1), 1.0)
        assert (stage.prob >= 0).all()
        assert (stage.states[..., 2] >= 0).all()
        num_prev = num_scen


def test_layout_probabilities_and_determinism(scene):
    predictor = LearnedPredictor(small_model())
    ego_tree = random_tree(np.random.default_rng(0), scene.ego.array, (4, 9))
    tree = predictor.predict(scene, ego_tree)
    check_layout(tree, ego_tree, SMALL.num_modes, scene.agents.num_agents)
    assert tree.agent_ids == scene.agents.ids
    assert tree.is_ego_conditioned
    again = predictor.predict(scene, ego_tree)
    for a, b in zip(tree.stages, again.stages):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.prob, b.prob)
    # stage 1 starts at the agents' current states: the first step is one unicycle step away
    first = tree.stages[0].states[..., 0, :2]
    current = scene.agents.current[:, :2]
    assert np.abs(first - current[None, None]).max() < 3.5  # <= 30 m/s * 0.1 s + slack


def test_leader_features_see_the_road_user_ahead_in_its_strip():
    # [x, y, v, yaw]: a reader at the origin facing +x, a slower car 12 m ahead and 0.5 m aside,
    # a faster one 20 m ahead and 2 m aside, one 5 m behind, and an absent token 3 m ahead
    current = torch.tensor(
        [[[0, 0, 10, 0], [12, 0.5, 6, 0], [20, 2.0, 12, 0], [-5, 0, 10, 0], [3, 0, 0, 0]]],
        dtype=torch.float32,
    )
    valid = torch.tensor([[True, True, True, True, False]])
    features = leader_features(current, valid)[0]
    # narrow strip gap, closing speed; wide strip likewise; gap behind; has-ahead, has-behind
    expected_reader = [12 / 80, -0.4, 12 / 80, -0.4, 5 / 80, 1.0, 1.0]
    np.testing.assert_allclose(features[0], expected_reader, atol=1e-6)
    # the car 12 m ahead sees only the faster one, 8 m ahead and 1.5 m aside: the wide strip
    expected_second = [1.0, 0.0, 8 / 80, 0.6, 12 / 80, 0.0, 1.0]
    np.testing.assert_allclose(features[1], expected_second, atol=1e-6)
    assert (features[4] == 0).all()  # an absent token reads nothing
    # turned around, the reader sees the car behind as its leader
    turned = current.clone()
    turned[0, 0, 3] = np.pi
    np.testing.assert_allclose(leader_features(turned, valid)[0, 0, :2], [5 / 80, 0.0], atol=1e-6)


def test_every_mode_offsets_the_base_motion(scene):
    model = small_model()
    assert model.config.base_head
    with torch.no_grad():  # no offsets: every mode is the base motion
        model.decoder[-1].weight.zero_()
        model.decoder[-1].bias.zero_()
    tree = LearnedPredictor(model).predict(
        scene, random_tree(np.random.default_rng(0), scene.ego.array, (2, 4))
    )
    states = tree.stages[0].states  # (ego nodes, modes, agents, steps, 4)
    np.testing.assert_allclose(states, np.broadcast_to(states[:, :1], states.shape), atol=1e-5)
    assert np.abs(np.diff(states[..., 2], axis=-1)).max() > 1e-3  # the base itself is not cv


def test_current_yaw_rate_reads_the_last_steps_and_wraps():
    times = np.arange(NUM_HIST) * DT
    yaw = np.pi - 0.05 + 0.3 * times  # crosses +pi
    hist = np.zeros((1, 2, NUM_HIST, 4))
    hist[..., 3] = np.arctan2(np.sin(yaw), np.cos(yaw))
    valid = np.ones((1, 2, NUM_HIST), dtype=bool)
    valid[0, 1, -2] = False  # a gap in the last steps: no rate
    rate = current_yaw_rate(torch.tensor(hist), torch.tensor(valid), DT)
    np.testing.assert_allclose(rate.numpy(), [[0.3, 0.0]], atol=1e-9)


@pytest.mark.parametrize("share", [0.0, 1.0])
def test_the_turn_prior_holds_a_share_of_the_yaw_rate_now(share):
    """With the decoders silenced, every mode turns at the share (set by the gate's bias) of
    each agent's yaw rate now, and at constant speed."""
    model = small_model(config=dataclasses.replace(SMALL, turn_prior=True))
    with torch.no_grad():
        for decoder in (model.decoder, model.base_decoder):
            decoder[-1].weight.zero_()
            decoder[-1].bias.zero_()
        model.turn_gate[-1].weight.zero_()
        model.turn_gate[-1].bias.fill_(30.0 if share else -30.0)
    windows = _tiny_windows(2)
    hist = windows.agent_hist.copy()
    hist[..., 3] += 0.2 * (np.arange(NUM_HIST) - (NUM_HIST - 1)) * DT  # turning at 0.2 rad/s
    windows = dataclasses.replace(windows, agent_hist=hist)
    batch = WindowBatch.from_windows(windows)
    with torch.no_grad():
        states = forward_tree(model, batch).states.numpy()  # (N, L, A, 2T, 4)
    moving = windows.agent_valid & windows.agent_hist_valid.all(-1) & (windows.agent_kind == 0)
    assert moving.sum() >= 4
    per_agent = states.transpose(0, 2, 1, 3, 4)[moving]  # (agents, L, 2T, 4)
    turned = per_agent[..., 3] - hist[..., -1, 3][moving][:, None, None]
    expected = share * 0.2 * DT * np.arange(1, per_agent.shape[2] + 1)
    np.testing.assert_allclose(
        turned, np.broadcast_to(expected, turned.shape), rtol=0.03, atol=1e-6
    )
    speed_now = hist[..., -1, 2][moving][:, None, None]
    np.testing.assert_allclose(
        per_agent[..., 2], np.broadcast_to(speed_now, turned.shape), atol=1e-5
    )


def test_checkpoints_from_before_the_base_head_still_load(tmp_path):
    old = dataclasses.replace(SMALL, base_head=False, leader_features=False)
    path = tmp_path / "old.pt"
    save_checkpoint(path, small_model(config=old))
    payload = torch.load(path, weights_only=True)
    for key in ("base_head", "leader_features"):
        del payload["model_config"][key]
    torch.save(payload, path)
    assert load_model(path).config == old


def test_checkpoints_storing_a_removed_option_load_only_at_its_old_default(tmp_path):
    path = tmp_path / "model.pt"
    save_checkpoint(path, small_model())
    payload = torch.load(path, weights_only=True)
    payload["model_config"]["lane_features"] = False  # as the shipped checkpoints store it
    torch.save(payload, path)
    assert load_model(path).config == SMALL
    payload["model_config"]["lane_features"] = True
    torch.save(payload, tmp_path / "lanes.pt")
    with pytest.raises(ValueError, match="removed: lane_features=True"):
        load_model(tmp_path / "lanes.pt")


def test_unconditioned_ablation_broadcasts(scene):
    model = small_model()
    predictor = LearnedPredictor(model, PredictorConfig(is_ego_conditioned=False))
    ego_tree = random_tree(np.random.default_rng(1), scene.ego.array, (3, 7))
    tree = predictor.predict(scene, ego_tree)
    check_layout(tree, ego_tree, SMALL.num_modes, scene.agents.num_agents, is_conditioned=False)
    assert not tree.is_ego_conditioned
    other = random_tree(np.random.default_rng(2), scene.ego.array, (5, 6))
    for a, b in zip(tree.stages, predictor.predict(scene, other).stages):
        np.testing.assert_array_equal(a.states, b.states)  # the ego's future is not read
    conditioned = LearnedPredictor(model).predict(scene, ego_tree)
    assert not np.allclose(conditioned.stages[0].states[0], tree.stages[0].states[0])


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    sizes=st.sampled_from([(1, 2), (2, 5), (3, 6), (4, 8)]),
    latent=st.sampled_from(["discrete", "gaussian"]),
)
def test_causal_consistency(seed, sizes, latent):
    """Ego trees equal in stages 1..k and different afterwards get equal scenarios up to k."""
    rng = np.random.default_rng(seed)
    scene = make_scene("highway", seed=seed % 7)
    model = _shared_model()
    num_stages = len(sizes)
    k = int(rng.integers(1, num_stages))  # stages 1..k shared
    first = random_tree(rng, scene.ego.array, sizes)
    second = regrown_after(rng, first, k)
    a = LearnedPredictor(model, PredictorConfig(seed=3), latent=latent).predict(scene, first)
    b = LearnedPredictor(model, PredictorConfig(seed=3), latent=latent).predict(scene, second)
    for j in range(k):
        np.testing.assert_array_equal(a.stages[j].states, b.stages[j].states)
        np.testing.assert_array_equal(a.stages[j].prob, b.stages[j].prob)


_MODEL_CACHE: dict[str, BehaviorModel] = {}


def _shared_model() -> BehaviorModel:
    if "model" not in _MODEL_CACHE:
        _MODEL_CACHE["model"] = small_model(5)
    return _MODEL_CACHE["model"]


def test_gaussian_latent_samples_at_every_call(scene):
    predictor = LearnedPredictor(small_model(), latent="gaussian")
    ego_tree = random_tree(np.random.default_rng(3), scene.ego.array, (2, 4))
    a = predictor.predict(scene, ego_tree)
    b = predictor.predict(scene, ego_tree)
    check_layout(a, ego_tree, SMALL.num_modes, scene.agents.num_agents)
    np.testing.assert_allclose(a.stages[0].prob, 1.0 / SMALL.num_modes)
    assert not np.array_equal(a.stages[0].states, b.stages[0].states)
    # the same seed gives the same sequence of samples
    c = LearnedPredictor(predictor.model, latent="gaussian").predict(scene, ego_tree)
    np.testing.assert_array_equal(a.stages[0].states, c.stages[0].states)


def test_no_agents_and_no_map(scene):
    empty = dataclasses.replace(
        scene, agents=scene.agents.select(np.zeros(scene.agents.num_agents, bool)), lane_map=None
    )
    ego_tree = random_tree(np.random.default_rng(4), scene.ego.array, (2, 3))
    tree = LearnedPredictor(small_model()).predict(empty, ego_tree)
    check_layout(tree, ego_tree, SMALL.num_modes, 0)
    tree = LearnedPredictor(small_model()).predict(
        dataclasses.replace(scene, lane_map=None), ego_tree
    )
    check_layout(tree, ego_tree, SMALL.num_modes, scene.agents.num_agents)


def test_wrong_stage_length_is_refused(scene):
    states = rollout(scene.ego.array[None], np.zeros((1, 5, 2)), DT)
    tree = EgoTree(root=scene.ego.array, stages=(make_stage(np.zeros(1), states, 0),), dt=DT)
    with pytest.raises(ValueError, match="10 steps"):
        LearnedPredictor(small_model()).predict(scene, tree)


@pytest.mark.parametrize(
    "durations", [(1.0, 1.0, 2.0), (1.0, 1.0, 1.0), (1.0,), (1.0, 2.0)], ids=lambda d: str(d)
)
def test_a_stage_layout_other_than_the_trained_one_is_refused(scene, durations):
    sampler = SamplerConfig(stage_durations=durations)
    ego_tree = sample_scene_tree(scene, sampler)
    predictor = LearnedPredictor(small_model())
    assert predictor.stage_steps == (10, 10)
    with pytest.raises(ValueError) as refused:
        predictor.predict(scene, ego_tree)
    message = str(refused.value)
    assert "trained for 2 stages of 10 steps" in message
    assert f"the ego tree has {len(durations)} stages of {sampler.stage_steps} steps" in message
    assert "'kinematic' and 'reactive' take any stages" in message
    planner = make_planner("tpp", predictor, PlannerConfig(sampler=sampler))
    with pytest.raises(ValueError, match="trained for 2 stages"):
        planner.plan(scene)


def test_integrate_matches_numpy_unicycle():
    rng = np.random.default_rng(0)
    start = np.column_stack([rng.normal(size=(6, 2)), rng.uniform(0, 5, 6), rng.normal(size=6)])
    controls = np.stack([rng.uniform(-8, 4, (6, 10)), rng.uniform(-1, 1, (6, 10))], -1)
    expected = rollout(start, controls, DT)[:, 1:]
    got = integrate(torch.as_tensor(start), torch.as_tensor(controls), DT).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_frames_round_trip_and_lane_segments(scene):
    rng = np.random.default_rng(0)
    states = np.column_stack(
        [rng.normal(size=(5, 2)) * 30, rng.uniform(0, 9, 5), rng.normal(size=5)]
    )
    origin = np.array([3.0, -2.0, 0.7])
    np.testing.assert_allclose(from_frame(to_frame(states, origin), origin), states, atol=1e-9)
    segments = lane_segments(scene.lane_map)
    assert segments.ndim == 3 and segments.shape[1:] == (8, 2)
    assert lane_segments(scene.lane_map) is segments  # cached


def _tiny_windows(num_logs: int = 3) -> Windows:
    samples = []
    for seed in range(num_logs):
        scene_log = synthetic_log(f"synthetic:highway?seed={seed}&num_agents=6")
        samples.append(window_at(scene_log, NUM_HIST - 1, 0, max_agents=8))
        rng = np.random.default_rng(seed)
        counterfactual, affected_ids = counterfactual_case(scene_log, 0, NUM_HIST - 1, rng)
        samples.append(
            window_at(
                counterfactual,
                NUM_HIST,
                0,
                max_agents=8,
                is_counterfactual=True,
                affected_ids=affected_ids,
            )
        )
    windows = stack_windows(samples, ("synthetic",))
    assert windows.agent_hist.shape[1:] == (8, NUM_HIST, 4)
    assert windows.is_target.any()
    return windows


def test_counterfactual_windows_mark_the_agents_the_ego_moved():
    scene_log = synthetic_log("synthetic:highway?seed=0&num_agents=6")
    marked = 0
    for window in counterfactual_windows(scene_log, 4, seed=0):
        affected = window["agent_affected"]
        assert not (affected & ~window["agent_valid"]).any()
        marked += int(affected.sum())
    assert marked >= 1  # the followers of the perturbed ego
    # the same draw as `counterfactual_case` makes: a window marks the ids it returns
    rng = np.random.default_rng(0)
    counterfactual, affected_ids = counterfactual_case(scene_log, 0, NUM_HIST - 1, rng)
    assert affected_ids
    window = window_at(counterfactual, NUM_HIST, 0, affected_ids=affected_ids)
    assert int(window["agent_affected"].sum()) == len(affected_ids)
    assert not window_at(scene_log, NUM_HIST - 1, 0)["agent_affected"].any()


def test_affected_weight_reweighs_conditioned_windows_only():
    windows = _tiny_windows()
    assert windows.agent_affected.any()
    torch.manual_seed(0)
    model = BehaviorModel(SMALL).eval()
    heavy = dataclasses.replace(TrainConfig(), affected_weight=10.0)

    def regression(config: TrainConfig, conditioned: float) -> float:
        batch = WindowBatch.from_windows(windows, np.full(len(windows), conditioned))
        with torch.no_grad():
            return float(tree_losses(forward_tree(model, batch), batch, config)["base_regression"])

    assert regression(heavy, 1.0) != pytest.approx(regression(TrainConfig(), 1.0))
    assert regression(heavy, 0.0) == pytest.approx(regression(TrainConfig(), 0.0))
    with pytest.raises(ValueError, match="affected_weight"):
        TrainConfig(affected_weight=0.0)


def test_train_refuses_a_bad_setting_before_building_windows(tmp_path, capsys):
    # the data directory does not exist: the setting is what is reported, at once
    args = ["train", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "m.pt")]
    assert main([*args, "--affected-weight", "0"]) == 2
    assert "affected_weight must be > 0" in capsys.readouterr().err


def tiny_train_config(max_steps: int) -> TrainConfig:
    """A few plain steps (no augmentation, no warm-up) on the tiny windows."""
    return TrainConfig(
        max_steps=max_steps,
        batch_size=6,
        learning_rate=3e-3,
        val_every=1000,
        mirror_fraction=0.0,
        uncond_fraction=0.0,
        gaussian_fraction=0.0,
        warmup_fraction=0.0,
        num_threads=1,
    )


def test_short_training_lowers_the_loss(tmp_path):
    windows = _tiny_windows()
    config = tiny_train_config(60)
    torch.manual_seed(0)
    before = evaluate_loss(BehaviorModel(SMALL), windows, config)
    result = train(windows, windows, SMALL, config)
    after = evaluate_loss(result.model, windows, config)
    assert result.steps == 60
    assert after < 0.8 * before
    # checkpoint round trip: the same predictions
    path = tmp_path / "model.pt"
    save_checkpoint(path, result.model, {"note": "test"})
    loaded = load_model(path)
    scene = make_scene("highway", seed=0)
    ego_tree = random_tree(np.random.default_rng(0), scene.ego.array, (3, 5))
    a = LearnedPredictor(result.model).predict(scene, ego_tree)
    b = make_predictor(str(path)).predict(scene, ego_tree)
    for x, y in zip(a.stages, b.stages):
        np.testing.assert_array_equal(x.states, y.states)
        np.testing.assert_array_equal(x.prob, y.prob)
    assert loaded.config == SMALL


def test_weight_average_follows_the_weights_and_is_what_training_returns():
    model = small_model()
    average = WeightAverage(model, decay=0.5)
    start = [p.detach().clone() for p in model.parameters()]
    with torch.no_grad():
        for param in model.parameters():
            param.add_(1.0)
    for _ in range(30):  # the warm-up lets the first updates move further than `decay`
        average.update(model)
    for first, param, mean in zip(start, model.parameters(), average.model.parameters()):
        np.testing.assert_allclose(mean.numpy(), param.detach().numpy(), atol=1e-6)
        assert not torch.equal(mean, first)
    windows = _tiny_windows(2)
    seen = []
    config = dataclasses.replace(tiny_train_config(12), ema_decay=0.9, val_every=5)
    result = train(windows, None, SMALL, config, on_validation=lambda s, m: seen.append((s, m)))
    assert [step for step, _ in seen] == [0, 5, 10, 12]
    assert all(m is result.model and not m.training for _, m in seen)
    last = train(windows, None, SMALL, tiny_train_config(12)).model  # the same run, no average
    pairs = zip(result.model.parameters(), last.parameters())
    assert any(not torch.equal(mean, weights) for mean, weights in pairs)
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)


def test_mismatched_checkpoints_are_refused(tmp_path):
    path = tmp_path / "model.pt"
    save_checkpoint(path, small_model())
    with pytest.raises(ValueError, match="hidden=32"):
        from_checkpoint(path, hidden=64)
    with pytest.raises(ValueError, match="num_modes"):
        from_checkpoint(path, num_modes=4)
    payload = torch.load(path, weights_only=True)
    payload["version"] = 99
    torch.save(payload, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="version"):
        from_checkpoint(tmp_path / "old.pt")
    payload = torch.load(path, weights_only=True)
    payload["model_config"]["hidden"] = 48
    payload["model_config"]["num_heads"] = 4
    torch.save(payload, tmp_path / "shape.pt")
    with pytest.raises(ValueError, match="does not fit"):
        from_checkpoint(tmp_path / "shape.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint"):
        make_predictor(str(tmp_path / "junk.pt"))


def test_shipped_checkpoint_predicts_and_plans():
    assert DEFAULT_CHECKPOINT.is_file(), "the shipped model src/tpp/models/learned.pt is missing"
    scene = make_scene("highway")
    predictor = make_predictor("learned")
    assert predictor.model.config == ModelConfig()
    ego_tree = random_tree(np.random.default_rng(0), scene.ego.array, (4, 12))
    tree = predictor.predict(scene, ego_tree)
    check_layout(tree, ego_tree, predictor.model.config.num_modes, scene.agents.num_agents)
    plan = make_planner("tpp", "learned").plan(scene)
    assert np.isfinite(plan.value)
    assert plan.scenario_tree.stages[-1].num_modes == 16
    assert plan.trajectory.shape[1] == 4


def test_far_tiles_cover_every_far_agent_once():
    # 80 cars on 4 lanes, 15 m apart, 10 steps of history at 20 m/s
    lane, slot = np.divmod(np.arange(80), 20)
    x = (slot - 10) * 15.0 + 2.0 * lane
    time = np.arange(-9, 1) * 0.1
    states = np.zeros((80, 10, 4))
    states[..., 0] = x[:, None] + 20.0 * time
    states[..., 1] = 3.7 * lane[:, None]
    states[..., 2] = 20.0
    agents = Agents(
        states, np.ones((80, 10), dtype=bool), np.tile([4.5, 2.0], (80, 1)), np.zeros(80)
    )
    scene = dataclasses.replace(make_scene("highway", seed=0), agents=agents)
    distance = np.linalg.norm(agents.current[:, :2] - scene.ego.array[:2], axis=1)
    is_far = np.zeros(agents.num_agents, dtype=bool)
    is_far[np.argsort(distance, kind="stable")[MAX_AGENTS:]] = True
    covered = np.zeros(agents.num_agents, dtype=int)
    tiles = list(far_tiles(scene, agents, is_far, distance))
    assert len(tiles) >= 2
    for tile_scene, members, adopt in tiles:
        assert members.sum() <= MAX_AGENTS and tile_scene.agents.num_agents == members.sum()
        assert list(tile_scene.agents.ids) == [i for i, m in zip(agents.ids, members) if m]
        frame = tile_scene.ego.array[:2]
        assert not any(np.allclose(frame, p) for p in agents.current[members, :2])
        assert is_far[np.flatnonzero(members)[adopt]].all()
        covered[np.flatnonzero(members)[adopt]] += 1
    np.testing.assert_array_equal(covered, is_far.astype(int))


def test_split_is_by_scene_and_deterministic():
    assert is_validation("/x/nuscenes_mini/scene-0916.pkl")
    assert is_validation("scene-1100.pkl")
    assert not is_validation("scene-0061.pkl")
    names = [f"USA_US101-{i}_1_T-1.xml.gz" for i in range(1, 40)]
    val = split_files(names, "val")
    train_files = split_files(names, "train")
    assert set(val).isdisjoint(train_files) and len(val) + len(train_files) == len(names)
    assert 0.05 < len(val) / len(names) < 0.4
    assert val == split_files(list(reversed(names)), "val")[::-1]


def test_train_command_end_to_end(tmp_path, shared_data):
    data = tmp_path / "data"
    data.mkdir()
    source = shared_data / "commonroad_ngsim" / "USA_US101-1_1_T-1.xml.gz"
    assert not is_validation(source)
    shutil.copy(source, data / source.name)
    out = tmp_path / "model" / "learned.pt"
    args = [
        "train",
        "--data",
        str(data),
        "--out",
        str(out),
        "--max-steps",
        "3",
        "--counterfactual-per-log",
        "2",
        "--cache",
        str(tmp_path / "cache"),
        "--hidden",
        "32",
        "--threads",
        "1",
    ]
    assert main(args) == 0
    assert out.is_file() and out.with_suffix(".png").is_file()
    assert list((tmp_path / "cache").glob("windows-*.npz"))
    model = load_model(out, hidden=32)
    assert model.config.hidden == 32
    assert main(args) == 0  # a rerun reads the cached windows
    json.dumps(torch.load(out, weights_only=True)["metadata"])


def test_agents_beyond_the_nearest_max_agents_are_predicted_by_the_model_in_tiles():
    scene = make_scene("highway", seed=1, num_agents=40, num_lanes=4, length=900.0)
    assert scene.agents.num_agents > MAX_AGENTS
    tree = sample_scene_tree(scene, PlannerConfig().sampler)
    predictor = default_predictor()
    scenarios = predictor.predict(scene, tree)
    assert scenarios.num_agents == scene.agents.num_agents
    assert list(scenarios.agent_ids) == list(scene.agents.ids)  # the scene's order
    np.testing.assert_array_equal(scenarios.agent_extent, scene.agents.extent)
    distance = np.linalg.norm(scene.agents.current[:, :2] - scene.ego.array[:2], axis=1)
    far = np.argsort(distance, kind="stable")[MAX_AGENTS:]
    near = np.argsort(distance, kind="stable")[:MAX_AGENTS]
    states = scenarios.stages[1].states  # (ego nodes, 16 leaves, agents, steps, 4)
    # the far agents are the model's (its modes differ), not constant velocity's (one path)
    spread = np.ptp(states[0, :, far, -1, :2], axis=0).max(-1)  # (far,)
    assert (spread > 0.05).mean() > 0.5
    # unconditioned: the same for every ego node, where the near agents are conditioned
    np.testing.assert_array_equal(
        states[:, :, far], np.broadcast_to(states[:1, :, far], states[:, :, far].shape)
    )
    assert not np.allclose(states[:, :, near], states[:1, :, near])
    # every agent's first predicted step starts next to where it is now
    first = scenarios.stages[0].states[0, :, :, 0, :2]
    assert np.abs(first - scene.agents.current[None, :, :2]).max() < 5.0


@pytest.mark.parametrize("num_agents", [12, 40])
def test_a_tree_of_some_agents_is_theirs_in_the_tree_of_all(num_agents):
    """The agents a plan reads (`relevant`), near the ego or in far tiles, get the motion they
    get among all, though only their last stage is decoded."""
    scene = make_scene("highway", seed=1, num_agents=num_agents, num_lanes=4, length=900.0)
    tree = sample_scene_tree(scene, PlannerConfig().sampler)
    predictor = default_predictor()
    relevant = np.random.default_rng(0).random(scene.agents.num_agents) < 0.4
    some, whole = predictor.predict(scene, tree, relevant), predictor.predict(scene, tree)
    assert list(some.agent_ids) == [whole.agent_ids[i] for i in np.flatnonzero(relevant)]
    for got, want in zip(some.stages, whole.stages):
        np.testing.assert_allclose(got.states, want.states[:, :, relevant], atol=1e-4)
        np.testing.assert_array_equal(got.prob, want.prob)


def test_far_tiles_run_in_one_batch():
    crowded = make_scene("highway", seed=1, num_agents=24, num_lanes=4, length=900.0)
    tree = random_tree(np.random.default_rng(0), crowded.ego.array, (10, 100))
    near, tiles = ModelCall(crowded, tree), [ModelCall(crowded, tree, is_conditioned=False)] * 3
    assert [len(chunk) for chunk in batch_chunks([near, *tiles])] == [1, 3]
    # unconditioned by the predictor's setting, the near call reads one ego node too
    assert [len(chunk) for chunk in batch_chunks([near, *tiles], False)] == [4]


def test_integrate_gradients_match_the_step_by_step_unicycle():
    def step_by_step(start, controls):
        x, y, v, yaw = start.unbind(-1)
        out = []
        for t in range(controls.shape[-2]):
            x = x + v * torch.cos(yaw) * DT
            y = y + v * torch.sin(yaw) * DT
            v = torch.clamp(v + controls[..., t, 0] * DT, min=0.0)
            yaw = yaw + controls[..., t, 1] * DT
            out.append(torch.stack([x, y, v, yaw], -1))
        return torch.stack(out, -2)

    rng = np.random.default_rng(1)
    start = np.column_stack([rng.normal(size=(8, 2)), rng.uniform(0, 3, 8), rng.normal(size=8)])
    controls = np.stack([rng.uniform(-9, 5, (8, 10)), rng.uniform(-1, 1, (8, 10))], -1)
    weights = torch.as_tensor(rng.normal(size=(8, 10, 4)))
    grads = []
    for function in (integrate, step_by_step):
        s = torch.tensor(start, requires_grad=True)
        c = torch.tensor(controls, requires_grad=True)
        states = integrate(s, c, DT) if function is integrate else function(s, c)
        assert (states[..., 2] == 0).any() and (states[..., 2] > 0).any()  # the clip is exercised
        (states * weights).sum().backward()
        grads.append((s.grad.numpy(), c.grad.numpy()))
    np.testing.assert_allclose(grads[0][0], grads[1][0], atol=1e-9)
    np.testing.assert_allclose(grads[0][1], grads[1][1], atol=1e-9)


def test_split_windows_needs_a_training_log(tmp_path, shared_data):
    held_out = next(
        p for p in sorted((shared_data / "commonroad_ngsim").glob("*.xml.gz")) if is_validation(p)
    )
    shutil.copy(held_out, tmp_path / held_out.name)
    with pytest.raises(ValueError, match="no training logs under"):
        split_windows(tmp_path, WindowConfig(), cache_dir=None)


def test_dropout_acts_in_training_only():
    with pytest.raises(ValueError, match="dropout"):
        ModelConfig(dropout=1.0)
    windows = _tiny_windows()
    batch = WindowBatch.from_windows(windows)
    model = small_model(config=dataclasses.replace(SMALL, dropout=0.3))
    with torch.no_grad():
        first, again = (forward_tree(model, batch).states for _ in range(2))
        torch.testing.assert_close(first, again)  # eval mode: deterministic
        model.train()
        noisy = forward_tree(model, batch).states
    assert not torch.allclose(noisy, first)
    plain = small_model(config=dataclasses.replace(SMALL, dropout=0.0))  # same seed, weights
    with torch.no_grad():
        torch.testing.assert_close(forward_tree(plain, batch).states, first)


@pytest.mark.parametrize("latent", ["discrete", "gaussian"])
def test_a_batch_of_scenes_predicts_what_each_scene_does_alone(latent):
    """Scenes of different sizes (one beyond `MAX_AGENTS`, one with no agents and no map), each
    with its own ego tree and relevant agents: the batch gives every scene its own tree."""
    crowded = make_scene("highway", seed=1, num_agents=30, num_lanes=4, length=900.0)
    small = make_scene("highway", seed=2, num_agents=3)
    empty = dataclasses.replace(small, agents=small.agents.select(np.zeros(3, bool)), lane_map=None)
    scenes = [small, crowded, empty, make_scene("intersection", seed=3)]
    rng = np.random.default_rng(8)
    trees = [random_tree(rng, s.ego.array, (3, 7)) for s in scenes]
    relevant = [None, rng.random(crowded.agents.num_agents) < 0.7, None, None]
    model = small_model(2)
    batched = LearnedPredictor(model, latent=latent).predict_batch(scenes, trees, relevant)
    alone = LearnedPredictor(model, latent=latent)  # the same draws, one scene at a time
    for scene, ego_tree, mask, tree in zip(scenes, trees, relevant, batched):
        expected = alone.predict(scene, ego_tree, mask)
        assert tree.agent_ids == expected.agent_ids
        for got, want in zip(tree.stages, expected.stages):
            np.testing.assert_allclose(got.states, want.states, atol=1e-4)
            np.testing.assert_allclose(got.prob, want.prob, atol=1e-6)
    with pytest.raises(ValueError, match="2 scenes, 1 ego trees"):
        alone.predict_batch(scenes[:2], trees[:1])


def test_batches_are_cut_where_padding_would_cost_more_than_the_batch_saves():
    one_car = make_scene("highway", seed=2, num_agents=1)
    crowded = make_scene("highway", seed=1, num_agents=24, num_lanes=4, length=900.0)
    tree = random_tree(np.random.default_rng(0), one_car.ego.array, (10, 100))
    calls = [ModelCall(one_car, tree)] * 8 + [ModelCall(crowded, tree), ModelCall(one_car, tree)]
    chunks = batch_chunks(calls)
    assert [len(chunk) for chunk in chunks] == [8, 1, 1]  # 8 x 1 agent x 100 nodes fit together
    assert [call for chunk in chunks for call in chunk] == calls  # in order


def test_learned_episodes_stepped_in_a_batch_are_the_episodes_run_alone(tmp_path):
    config = EvalConfig(sim=SimConfig(duration=1.0, spawn=2))
    sources = ["synthetic:highway?seed=1", "synthetic:merge?seed=2"]
    runs = {}
    for batch in (1, 4):
        out = tmp_path / f"batch{batch}"
        evaluate(sources, ["tpp", "nce"], "learned", out, config, batch=batch)
        records = sorted(read_records(out / "episodes.jsonl"), key=lambda r: r["key"])
        assert len(records) == 4 and not any("error" in r for r in records)
        runs[batch] = records
    for alone, batched in zip(runs[1], runs[4]):
        for key, value in alone.items():
            if key.startswith("plan_ms"):
                continue
            expected = (
                pytest.approx(value, rel=1e-9, abs=1e-9) if isinstance(value, float) else value
            )
            assert batched[key] == expected, key
    summary = json.loads((tmp_path / "batch4" / "summary.json").read_text())
    assert summary["throughput"]["batch"] == 4
    assert default_batch("learned") == 8
    assert default_batch("kinematic") == default_batch("learned-gaussian") == 1
