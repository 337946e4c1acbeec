"""The learned models on a torch device (`PredictorConfig.device`, `TrainConfig.device`, the
commands' `--device`): the CPU gives the predictions it always gave, every tensor the models
make is made on their device, CUDA asked for where there is none fails at once with one line,
and where CUDA exists it predicts as the CPU does and trains."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
import torch
from test_learned import _tiny_windows, tiny_train_config
from torch.overrides import TorchFunctionMode

from tpp import commands_learning
from tpp.bench import standard_inputs
from tpp.cli import build_parser, main, settings_from_args
from tpp.commands_learning import predict_eval_settings_from_args, train_settings_from_args
from tpp.config import PredictorConfig
from tpp.learning.config import ModelConfig, TrainConfig
from tpp.learning.device import resolve_device
from tpp.learning.learned import (
    LEARNED_PREDICTORS,
    default_predictor,
    load_model,
    save_checkpoint,
    shipped_predictor,
)
from tpp.learning.raster_models import make_model
from tpp.learning.training import WindowBatch, forward_tree, train, training_step, tree_losses

SCENE = "synthetic:highway?seed=0&num_agents=4"
NO_CUDA = "sees no CUDA device; use --device cpu"
HAS_CUDA = torch.cuda.is_available()
FACTORIES = {
    torch.zeros,
    torch.ones,
    torch.full,
    torch.empty,
    torch.arange,
    torch.linspace,
    torch.eye,
    torch.tensor,
    torch.as_tensor,
    torch.randn,
    torch.rand,
    torch.randint,
    torch.randperm,
}


class DevicelessFactories(TorchFunctionMode):
    """Records the torch factory calls that name no device (they make CPU tensors)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and "device" not in kwargs:
            self.calls.append(func.__name__)
        return func(*args, **kwargs)


@pytest.fixture(scope="module")
def standard():
    scene, _, tree, _ = standard_inputs()
    return scene, tree


@pytest.fixture
def no_cuda(monkeypatch):
    """This torch as one without CUDA, wherever the tests run."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def tree_arrays(tree) -> list[np.ndarray]:
    return [array for stage in tree.stages for array in (stage.states, stage.prob)]


@pytest.mark.parametrize("name", sorted(LEARNED_PREDICTORS))
def test_cpu_predicts_bit_for_bit_as_the_predictor_built_without_the_setting(name, standard):
    scene, tree = standard
    plain = LEARNED_PREDICTORS[name]().predict(scene, tree)
    on_cpu = LEARNED_PREDICTORS[name](config=PredictorConfig(device="cpu")).predict(scene, tree)
    for a, b in zip(tree_arrays(plain), tree_arrays(on_cpu), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)


@pytest.mark.parametrize("name", sorted(LEARNED_PREDICTORS))
def test_prediction_makes_every_tensor_on_the_models_device(name, standard):
    scene, tree = standard
    predictor = LEARNED_PREDICTORS[name]()
    with DevicelessFactories() as mode:
        predictor.predict(scene, tree)
    assert mode.calls == []


@pytest.mark.parametrize("architecture", ["behavior", "raster", "predictionnet"])
@pytest.mark.parametrize("latent", ["discrete", "gaussian"])
def test_training_makes_every_tensor_on_the_batchs_device(architecture, latent):
    model = make_model(ModelConfig(architecture=architecture, hidden=32, latent_posterior=True))
    batch = WindowBatch.from_windows(_tiny_windows(1))
    with DevicelessFactories() as mode:
        output = forward_tree(model, batch, latent, torch.Generator())
        tree_losses(output, batch, TrainConfig(), latent)
    assert mode.calls == []


def test_the_vector_model_runs_on_another_device_than_the_cpu():
    """On the meta device (shapes only) any CPU tensor mixed into the model's arithmetic fails."""
    model = make_model(ModelConfig(hidden=32, latent_posterior=True)).to("meta")
    batch = WindowBatch.from_windows(_tiny_windows(1)).to("meta")
    for latent in ("discrete", "gaussian"):
        output = forward_tree(model, batch, latent)
        assert output.states.device.type == "meta"


def test_the_device_setting_is_checked_by_name():
    for good in ("cpu", "cuda", "cuda:1"):
        assert PredictorConfig(device=good).device == good
        assert TrainConfig(device=good).device == good
    with pytest.raises(ValueError, match=r"PredictorConfig\.device must be 'cpu', 'cuda' or"):
        PredictorConfig(device="gpu")
    with pytest.raises(ValueError, match=r"TrainConfig\.device must be 'cpu', 'cuda' or"):
        TrainConfig(device="cuda:x")
    assert resolve_device("cpu") == torch.device("cpu")


def test_cuda_without_cuda_fails_from_the_api(no_cuda):
    message = re.escape(f"--device cuda: this torch ({torch.__version__}) {NO_CUDA}")
    with pytest.raises(ValueError, match=message):
        resolve_device("cuda")
    with pytest.raises(ValueError, match=message):
        default_predictor(PredictorConfig(device="cuda"))
    with pytest.raises(ValueError, match="--device cuda:0: .*" + re.escape(NO_CUDA)):
        shipped_predictor("raster", PredictorConfig(device="cuda:0"))
    with pytest.raises(ValueError, match=message):
        train(_tiny_windows(1), None, ModelConfig(hidden=32), TrainConfig(device="cuda"))


@pytest.mark.parametrize(
    "argv",
    [
        ["plan", "--scene", SCENE, "--predictor", "learned"],
        ["sim", "--scene", SCENE, "--predictor", "learned", "--duration", "1"],
        ["eval", "--scenes", SCENE, "--predictor", "learned", "--out", "OUT"],
        ["bench"],
        ["demo", "--scene", SCENE, "--out", "OUT"],
        ["predict-eval", "--scenes", SCENE, "--predictor", "learned", "--out", "OUT/x.json"],
        ["train", "--out", "OUT/x.pt", "--data", "OUT"],
    ],
    ids=lambda argv: argv[0],
)
def test_cuda_without_cuda_fails_from_the_cli_at_once_in_one_line(
    argv, no_cuda, tmp_path, capsys, monkeypatch
):
    def no_work(*args, **kwargs):
        pytest.fail("work started before the device was checked")

    monkeypatch.setattr(commands_learning, "split_windows", no_work)
    monkeypatch.setattr(commands_learning, "evaluate_windows", no_work)
    monkeypatch.setattr("tpp.cli.rollout", no_work)
    monkeypatch.setattr("tpp.cli.run_benchmarks", no_work)
    argv = [str(tmp_path) if part == "OUT" else part.replace("OUT", str(tmp_path)) for part in argv]
    assert main([*argv, "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"error: --device cuda: this torch ({torch.__version__}) {NO_CUDA}" in err


def test_the_device_round_trips_through_flags_set_and_config(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    path = tmp_path / "settings.toml"
    path.write_text('[planner.predictor]\ndevice = "cuda:1"\n')

    def device(*argv: str) -> str:
        args = build_parser().parse_args(["plan", "--scene", SCENE, *argv])
        return settings_from_args(args).planner.predictor.device

    assert device() == "cpu"
    assert device("--set", "planner.predictor.device=cuda") == "cuda"
    assert device("--config", str(path)) == "cuda:1"
    assert device("--config", str(path), "--device", "cpu") == "cpu"  # flags over the file
    assert device("--device", "cuda:1", "--set", "planner.predictor.device=cuda") == "cuda"
    assert main(["config", "show", "--config", str(path)]) == 0
    assert 'device = "cuda:1"' in capsys.readouterr().out

    train = build_parser().parse_args(["train", "--device", "cuda"])
    assert train_settings_from_args(train).train.device == "cuda"
    train = build_parser().parse_args(["train", "--set", "train.device=cuda:1"])
    assert train_settings_from_args(train).train.device == "cuda:1"
    evaluate = build_parser().parse_args(
        ["predict-eval", "--scenes", SCENE, "--out", "x.json", "--device", "cuda"]
    )
    assert predict_eval_settings_from_args(evaluate).predictor.device == "cuda"


def test_a_checkpoint_holds_cpu_tensors_and_loads_on_the_cpu(tmp_path):
    model = make_model(ModelConfig(hidden=32))
    save_checkpoint(tmp_path / "model.pt", model)
    stored = torch.load(tmp_path / "model.pt", weights_only=True)
    assert {tensor.device.type for tensor in stored["state_dict"].values()} == {"cpu"}
    loaded = load_model(tmp_path / "model.pt")
    assert {p.device.type for p in loaded.parameters()} == {"cpu"}


@pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("name", ["learned", "raster", "predictionnet"])
def test_cuda_predicts_as_the_cpu_within_a_tenth_of_a_millimetre(name, standard):
    scene, tree = standard
    on_cpu = shipped_predictor(name, PredictorConfig(device="cpu")).predict(scene, tree)
    on_cuda = shipped_predictor(name, PredictorConfig(device="cuda")).predict(scene, tree)
    for cpu_stage, cuda_stage in zip(on_cpu.stages, on_cuda.stages, strict=True):
        gap = np.abs(cpu_stage.states[..., :2] - cuda_stage.states[..., :2])
        assert gap.max() <= 1e-4  # [m]
        assert np.allclose(cpu_stage.prob, cuda_stage.prob, atol=1e-4)


@pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA device")
def test_a_training_step_and_a_short_training_on_cuda(tmp_path):
    device = torch.device("cuda")
    torch.manual_seed(0)
    model = make_model(ModelConfig(hidden=32)).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    batch = WindowBatch.from_windows(_tiny_windows(1)).to(device)
    before = [p.detach().clone() for p in model.parameters()]
    terms = training_step(
        model, optimizer, batch, TrainConfig(), "gaussian", torch.Generator(device)
    )
    assert terms["total"].device.type == "cuda" and torch.isfinite(terms["total"])
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))
    config = dataclasses.replace(tiny_train_config(3), device="cuda")
    result = train(_tiny_windows(2), _tiny_windows(1), ModelConfig(hidden=32), config)
    assert {p.device.type for p in result.model.parameters()} == {"cpu"}
    assert np.isfinite(result.val_curve[-1][1])
    save_checkpoint(tmp_path / "cuda.pt", model)  # the model still on cuda
    stored = torch.load(tmp_path / "cuda.pt", weights_only=True)
    assert {tensor.device.type for tensor in stored["state_dict"].values()} == {"cpu"}
