"""The discrete CVAE of the joint modes (`ModelConfig.latent_posterior`): the recognition head
reads the future, the enumerated ELBO, training, checkpoints, and a prediction path that never
sees the future."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import torch
from test_learned import _tiny_windows, tiny_train_config

from tpp.cli import main
from tpp.data.synthetic import make_scene
from tpp.learning import training
from tpp.learning.config import ModelConfig
from tpp.learning.learned import (
    DEFAULT_CHECKPOINT,
    SHIPPED,
    LearnedPredictor,
    load_model,
    save_checkpoint,
)
from tpp.learning.raster_models import make_model
from tpp.learning.training import (
    TreeOutput,
    WindowBatch,
    discrete_kl,
    elbo_terms,
    evaluate_loss,
    forward_tree,
    train,
    tree_losses,
)
from trees import random_tree

ARCHITECTURES = ("behavior", "raster", "predictionnet")


def cvae(architecture: str) -> ModelConfig:
    return ModelConfig(
        hidden=32, num_modes=3, num_heads=4, architecture=architecture, latent_posterior=True
    )


def fresh(architecture: str, seed: int = 1):
    torch.manual_seed(seed)
    return make_model(cvae(architecture)).eval()


@pytest.mark.parametrize("architecture", ARCHITECTURES)
def test_the_posterior_reads_the_future_and_the_prior_does_not(architecture):
    model = fresh(architecture)
    windows = _tiny_windows()
    batch = WindowBatch.from_windows(windows)
    moved = dataclasses.replace(
        batch, agent_future=batch.agent_future + torch.tensor([3.0, -2.0, 1.0, 0.3])
    )
    with torch.no_grad():
        a, b = forward_tree(model, batch), forward_tree(model, moved)
    assert a.log_post1 is not None and a.log_post2.shape == a.log_prob2.shape
    has_target = (batch.agent_valid & (batch.agent_kind == 0) & batch.future_valid.any(-1)).any(1)
    assert has_target.any()
    assert not torch.allclose(a.log_post1[has_target], b.log_post1[has_target])
    assert not torch.allclose(a.log_post2[has_target], b.log_post2[has_target])
    # the prior and the predicted leaves are functions of the past (and the ego) only
    torch.testing.assert_close(a.log_prob1, b.log_prob1, rtol=0, atol=0)
    torch.testing.assert_close(a.log_prob2, b.log_prob2, rtol=0, atol=0)
    torch.testing.assert_close(a.states, b.states, rtol=0, atol=0)
    # q sums to one over the leaves
    q_leaf = (a.log_post1.unsqueeze(-1) + a.log_post2).exp().flatten(1)
    torch.testing.assert_close(q_leaf.sum(1), torch.ones(len(q_leaf)))


def _tree(log_prob1, log_prob2, log_post1, log_post2) -> TreeOutput:
    n, b = log_prob1.shape
    return TreeOutput(torch.zeros(n, b * b, 1, 2, 4), log_prob1, log_prob2, log_post1, log_post2)


def test_kl_is_zero_when_posterior_equals_prior_and_positive_otherwise():
    generator = torch.Generator().manual_seed(0)
    n, b = 5, 3
    log_p1 = torch.log_softmax(torch.randn(n, b, generator=generator), -1)
    log_p2 = torch.log_softmax(torch.randn(n, b, b, generator=generator), -1)
    log_q1 = torch.log_softmax(torch.randn(n, b, generator=generator), -1)
    log_q2 = torch.log_softmax(torch.randn(n, b, b, generator=generator), -1)
    per_leaf = torch.rand(n, b * b, generator=generator)
    _, kl = elbo_terms(_tree(log_p1, log_p2, log_p1, log_p2), per_leaf)
    torch.testing.assert_close(kl, torch.zeros(n))
    assert (discrete_kl(log_q1, log_p1) > 0).all()
    expected, kl = elbo_terms(_tree(log_p1, log_p2, log_q1, log_q2), per_leaf)
    assert (kl > 0).all()
    # oracle: brute force over the leaves (b1, b2) of the KL of the joint q(b1, b2) to p(b1, b2)
    for w in range(n):
        joint_kl = joint_fit = 0.0
        for b1, b2 in itertools.product(range(b), range(b)):
            log_q = float(log_q1[w, b1] + log_q2[w, b1, b2])
            log_p = float(log_p1[w, b1] + log_p2[w, b1, b2])
            joint_kl += np.exp(log_q) * (log_q - log_p)
            joint_fit += np.exp(log_q) * float(per_leaf[w, b1 * b + b2])
        assert abs(float(kl[w]) - joint_kl) < 1e-5
        assert abs(float(expected[w]) - joint_fit) < 1e-5


def test_a_posterior_that_picks_the_winning_leaf_pays_its_displacement():
    b = 2
    per_leaf = torch.tensor([[3.0, 1.0, 2.0, 4.0]])
    sure = torch.log(torch.tensor([[1.0, 1e-12]]))
    log_q2 = torch.log(torch.tensor([[[1e-12, 1.0], [0.5, 0.5]]]))
    uniform1 = torch.full((1, b), 0.5).log()
    uniform2 = torch.full((1, b, b), 0.5).log()
    expected, kl = elbo_terms(_tree(uniform1, uniform2, sure, log_q2), per_leaf)
    torch.testing.assert_close(expected, torch.tensor([1.0]))
    torch.testing.assert_close(kl, torch.tensor([2 * float(np.log(2.0))]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("architecture", ("raster", "predictionnet"))
def test_short_cvae_training_lowers_the_loss_and_checkpoints_keep_the_flag(architecture, tmp_path):
    windows = _tiny_windows()
    batch = WindowBatch.from_windows(windows)
    config = tiny_train_config(25)
    torch.manual_seed(0)

    def elbo(model) -> float:  # the negative ELBO and the winner's displacement
        with torch.no_grad():
            terms = tree_losses(forward_tree(model.eval(), batch), batch, config)
        return float(terms["expected_regression"] + terms["kl"]), float(terms["regression"])

    before = elbo(make_model(cvae(architecture)))
    result = train(windows, windows, cvae(architecture), config)
    after = elbo(result.model)
    assert after[0] < 0.9 * before[0] and after[1] < 0.95 * before[1]
    assert np.isfinite(evaluate_loss(result.model, windows, config))
    path = tmp_path / f"{architecture}.pt"
    save_checkpoint(path, result.model)
    loaded = load_model(path, latent_posterior=True)
    assert loaded.config == cvae(architecture) and loaded.config.latent_posterior
    assert any(name.startswith("posterior_head.") for name in loaded.state_dict())
    scene = make_scene("highway", seed=0)
    ego_tree = random_tree(np.random.default_rng(0), scene.ego.array, (3, 5))
    a = LearnedPredictor(result.model).predict(scene, ego_tree)
    for x, y in zip(a.stages, LearnedPredictor(loaded).predict(scene, ego_tree).stages):
        np.testing.assert_array_equal(x.states, y.states)
        np.testing.assert_array_equal(x.prob, y.prob)


@pytest.mark.parametrize("architecture", ARCHITECTURES)
def test_prediction_is_deterministic_and_never_reads_the_posterior(architecture):
    scene = make_scene("highway", seed=3)
    ego_tree = random_tree(np.random.default_rng(3), scene.ego.array, (3, 6))
    model = fresh(architecture)
    tree = LearnedPredictor(model).predict(scene, ego_tree)
    again = LearnedPredictor(model).predict(scene, ego_tree)
    scrambled = fresh(architecture)
    with torch.no_grad():
        for name in ("future_encoder", "posterior_head"):
            for parameter in getattr(scrambled, name).parameters():
                parameter.normal_()
    other = LearnedPredictor(scrambled).predict(scene, ego_tree)
    for a, b, c in zip(tree.stages, again.stages, other.stages):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.prob, b.prob)
        np.testing.assert_array_equal(a.states, c.states)
        np.testing.assert_array_equal(a.prob, c.prob)
    # without the flag the same weights (less the posterior) give the same predictions
    plain = make_model(dataclasses.replace(cvae(architecture), latent_posterior=False)).eval()
    state = {k: v for k, v in model.state_dict().items() if k in plain.state_dict()}
    plain.load_state_dict(state)
    for a, b in zip(tree.stages, LearnedPredictor(plain).predict(scene, ego_tree).stages):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.prob, b.prob)


def test_models_without_the_flag_have_no_posterior():
    model = make_model(dataclasses.replace(cvae("raster"), latent_posterior=False))
    assert not any(name.startswith("posterior_head.") for name in model.state_dict())
    with pytest.raises(ValueError, match="latent_posterior"):
        model.posterior(None, None, None, None, None)
    windows = _tiny_windows()
    batch = WindowBatch.from_windows(windows)
    with torch.no_grad():
        output = forward_tree(model, batch)
        terms = tree_losses(output, batch, tiny_train_config(1))
    assert output.log_post1 is None and "kl" not in terms
    # the Gaussian latent of a CVAE model trains best-of-samples, without the posterior
    with torch.no_grad():
        gaussian = forward_tree(fresh("raster"), batch, "gaussian", torch.Generator())
    assert gaussian.log_post1 is None


def test_the_behaviour_checkpoint_loads_without_the_flag_and_the_raster_ones_with_it():
    assert load_model(DEFAULT_CHECKPOINT).config.latent_posterior is False
    for name in ("raster", "predictionnet"):
        path, architecture = SHIPPED[name]
        assert load_model(path, architecture=architecture).config.latent_posterior is True


def test_train_command_turns_the_posterior_on_for_the_raster_models(tmp_path, monkeypatch):
    seen = []

    def fake_train_and_save(out, train_windows, val_windows, model_config, config, **kw):
        seen.append((model_config, config))
        raise SystemExit(0)

    windows = _tiny_windows()
    monkeypatch.setattr(training, "train_and_save", fake_train_and_save)
    monkeypatch.setattr("tpp.learning.dataset.data_files", lambda data: ["a", "b"])
    monkeypatch.setattr("tpp.learning.dataset.split_files", lambda files, split: files)
    monkeypatch.setattr("tpp.learning.dataset.cached_windows", lambda *args, **kwargs: windows)

    for model, extra, expected in [
        ("raster", [], True),
        ("predictionnet", [], True),
        ("behavior", [], False),
        ("raster", ["--no-latent-posterior"], False),
        ("behavior", ["--latent-posterior", "--wta-weight", "0.5"], True),
    ]:
        with pytest.raises(SystemExit):
            main(["train", "--model", model, "--out", str(tmp_path / "m.pt"), *extra])
        assert seen[-1][0].latent_posterior is expected
    assert seen[-1][1].wta_weight == 0.5
    # the turn prior and dropout: the behaviour model's defaults, off for the raster models
    for model, extra, expected in [
        ("behavior", [], (True, 0.2)),
        ("raster", [], (False, 0.0)),
        ("behavior", ["--no-turn-prior", "--dropout", "0"], (False, 0.0)),
        ("raster", ["--turn-prior", "--dropout", "0.1"], (True, 0.1)),
    ]:
        with pytest.raises(SystemExit):
            main(["train", "--model", model, "--out", str(tmp_path / "m.pt"), *extra])
        assert (seen[-1][0].turn_prior, seen[-1][0].dropout) == expected
