"""`tpp train` and `tpp predict-eval` read their settings through `tpp.settings`: short flags,
`--set` and `--config` land on the configs the training and the predictor get."""

from __future__ import annotations

import pytest
from test_learned import _tiny_windows

from tpp.cli import build_parser, main
from tpp.commands_learning import predict_eval_settings_from_args, train_settings_from_args
from tpp.config import PredictorConfig
from tpp.learning import training
from tpp.learning.config import ModelConfig, TrainConfig, TrainSettings, WindowConfig

README_COMMANDS = {  # src/tpp/models/README.md, after `tpp train`
    "behavior": "--data ../shared/data --out src/tpp/models/learned.pt --minutes 24 --seed 0 "
    "--threads 1 --turn-prior --dropout 0.2",
    "raster": "--model raster --data ../shared/data --out src/tpp/models/raster.pt --minutes 24 "
    "--seed 0 --threads 1",
    "predictionnet": "--model predictionnet --data ../shared/data "
    "--out src/tpp/models/predictionnet.pt --minutes 24 --seed 0 --threads 1",
}
# what the hand-written flags of commit 80b1855 built for them
README_TRAIN = TrainConfig(minutes=24.0, seed=0, num_threads=1)
RASTER_MODEL = dict(
    latent_posterior=True, base_head=False, leader_features=False, turn_prior=False, dropout=0.0
)
README_MODELS = {
    "behavior": ModelConfig(turn_prior=True, dropout=0.2),
    "raster": ModelConfig(architecture="raster", **RASTER_MODEL),
    "predictionnet": ModelConfig(architecture="predictionnet", **RASTER_MODEL),
}


def train_settings(argv: list[str]) -> TrainSettings:
    return train_settings_from_args(build_parser().parse_args(["train", *argv]))


@pytest.mark.parametrize("architecture", sorted(README_COMMANDS))
def test_the_readme_training_commands_build_the_configs_they_always_did(architecture):
    settings = train_settings(README_COMMANDS[architecture].split())
    assert settings.train == README_TRAIN
    assert settings.model == README_MODELS[architecture]
    assert settings.windows == WindowConfig()


def test_the_flags_set_the_fields_they_name():
    settings = train_settings(
        "--seed 3 --max-steps 5 --batch-size 8 --ema-decay 0.9 --hidden 32 --num-modes 2 "
        "--stride 4 --egos-per-step 1 --counterfactual-per-log 0 --no-latent-posterior "
        "--wta-weight 0.5 --kl-weight 0.25 --affected-weight 2 --model raster".split()
    )
    assert settings.train == TrainConfig(
        seed=3,
        max_steps=5,
        batch_size=8,
        ema_decay=0.9,
        wta_weight=0.5,
        kl_weight=0.25,
        affected_weight=2.0,
    )
    assert settings.model == ModelConfig(
        architecture="raster",
        hidden=32,
        num_modes=2,
        **(RASTER_MODEL | {"latent_posterior": False}),
    )
    assert settings.windows == WindowConfig(
        stride=4, egos_per_step=1, counterfactual_per_log=0, seed=3
    )


def test_set_and_config_reach_the_configs_the_training_gets(tmp_path, monkeypatch):
    seen = {}

    def fake_cached_windows(files, config, cache_dir, progress=False):
        seen["windows"] = config
        return _tiny_windows()

    def fake_train_and_save(out, train_windows, val_windows, model_config, config, **kw):
        seen["model"], seen["train"] = model_config, config
        raise SystemExit(0)

    monkeypatch.setattr(training, "train_and_save", fake_train_and_save)
    monkeypatch.setattr("tpp.learning.dataset.data_files", lambda data: ["a", "b"])
    monkeypatch.setattr("tpp.learning.dataset.split_files", lambda files, split: files)
    monkeypatch.setattr("tpp.learning.dataset.cached_windows", fake_cached_windows)
    config = tmp_path / "train.toml"
    config.write_text(
        '[train]\nlearning_rate = 0.001\nminutes = 2\n\n[model]\narchitecture = "raster"\n'
        "hidden = 32\n\n[windows]\nstride = 5\n"
    )
    out = ["--out", str(tmp_path / "m.pt")]
    with pytest.raises(SystemExit):
        main(["train", *out, "--config", str(config), "--minutes", "3", "--set", "model.hidden=16"])
    assert seen["train"] == TrainConfig(learning_rate=1e-3, minutes=3.0)  # the flag beats the file
    assert seen["model"] == ModelConfig(architecture="raster", hidden=16, **RASTER_MODEL)
    assert seen["windows"] == WindowConfig(stride=5)
    with pytest.raises(SystemExit):
        main(["train", *out, "--set", "train.learning_rate=1e-3", "--set", "model.dropout=0.1"])
    assert seen["train"] == TrainConfig(learning_rate=1e-3)
    assert seen["model"] == ModelConfig(dropout=0.1)


def test_a_misspelt_setting_is_refused_by_name(tmp_path, capsys):
    out = ["--out", str(tmp_path / "m.pt")]
    assert main(["train", *out, "--set", "train.learnig_rate=1e-3"]) == 2
    error = capsys.readouterr().err
    assert "unknown setting 'train.learnig_rate'" in error and "train.learning_rate" in error
    config = tmp_path / "typo.toml"
    config.write_text("[model]\nhiden = 32\n")
    assert main(["train", *out, "--config", str(config)]) == 2
    error = capsys.readouterr().err
    assert "unknown setting 'model.hiden'" in error and "model.hidden" in error
    assert main(["train", *out, "--set", "model.hidden=wide"]) == 2
    assert "model.hidden: cannot read 'wide' as int" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", *out, "--hidden", "wide"])
    assert "model.hidden" in capsys.readouterr().err


def test_predict_eval_reads_the_predictor_settings(tmp_path):
    def settings(argv: list[str]) -> PredictorConfig:
        args = build_parser().parse_args(["predict-eval", "--scenes", "x", "--out", "y", *argv])
        return predict_eval_settings_from_args(args).predictor

    assert settings([]) == PredictorConfig()
    assert settings(["--seed", "4"]) == PredictorConfig(seed=4)
    config = tmp_path / "predictor.toml"
    config.write_text("[predictor]\nkeep_prob = 0.7\n")
    assert settings(["--config", str(config), "--set", "predictor.brake_decel=2"]) == (
        PredictorConfig(keep_prob=0.7, brake_decel=2.0)
    )
    with pytest.raises(ValueError, match=r"predictor\.keep_prop"):
        settings(["--set", "predictor.keep_prop=0.7"])
