"""The `tpp train` and `tpp predict-eval` commands. Torch is imported inside `tpp train` only.

`tpp train` reads a `TrainSettings` (`[train]`, `[model]`, `[windows]`) and `tpp predict-eval` a
`PredictEvalSettings` (`[predictor]`), both through `tpp.settings`: `--set NAME=VALUE`,
`--config FILE.toml`, and the short flags in `TRAIN_SHORTHANDS` / `PREDICT_EVAL_SHORTHANDS`.
Precedence, lowest first: the dataclass defaults, the scene encoder's (`ARCHITECTURE_SETTINGS`),
the file, the short flags, `--set`.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

from tpp.io import DEFAULT_DATA_DIR, write_json
from tpp.learning.config import (
    ARCHITECTURE_SETTINGS,
    ARCHITECTURES,
    ModelConfig,
    PredictEvalSettings,
    TrainSettings,
)
from tpp.learning.dataset import DEFAULT_CACHE_DIR, split_windows
from tpp.learning.predict_eval import (
    METRICS,
    counterfactual_comparison,
    evaluate_windows,
    expand_eval_sources,
)
from tpp.prediction.base import Predictor
from tpp.registry import make_predictor
from tpp.settings import Shorthand, add_settings_arguments, apply_layers, settings_layers

DEVICE_HELP = "torch device of the learned models: cpu, cuda or cuda:N"
SETTINGS_HELP = (
    "Any setting: --set NAME=VALUE (repeatable) or --config FILE.toml with tables {tables}. "
    "Precedence: defaults < --config < the flags above < --set."
)
TRAIN_SHORTHANDS = (
    Shorthand(
        "--model",
        "model.architecture",
        "scene encoder: behavior (vectors), raster, predictionnet",
        choices=ARCHITECTURES,
    ),
    Shorthand("--minutes", "train.minutes", "training wall time [min]"),
    Shorthand(
        "--seed", "train.seed", "seed of the training and the windows", also=("windows.seed",)
    ),
    Shorthand("--max-steps", "train.max_steps", "stop after this many steps"),
    Shorthand("--batch-size", "train.batch_size", "windows per step"),
    Shorthand(
        "--turn-prior",
        "model.turn_prior",
        "yaw rates hold a learnt share of each agent's yaw rate now",
    ),
    Shorthand(
        "--dropout",
        "model.dropout",
        "dropout on the attention layers and agent tokens in training",
    ),
    Shorthand(
        "--ema-decay",
        "train.ema_decay",
        "keep a moving average of the weights with this decay per step and save it (0: off)",
    ),
    Shorthand("--hidden", "model.hidden", "width of the model"),
    Shorthand("--num-modes", "model.num_modes", "joint modes per stage"),
    Shorthand("--stride", "windows.stride", "log steps between windows"),
    Shorthand("--egos-per-step", "windows.egos_per_step", "conditioning egos per window step"),
    Shorthand(
        "--counterfactual-per-log",
        "windows.counterfactual_per_log",
        "counterfactual windows per log",
    ),
    Shorthand("--threads", "train.num_threads", "torch threads (None: torch's default)"),
    Shorthand("--device", "train.device", DEVICE_HELP),
    Shorthand(
        "--latent-posterior",
        "model.latent_posterior",
        "train the joint modes as a discrete CVAE with a recognition head",
    ),
    Shorthand("--wta-weight", "train.wta_weight", "CVAE: winner-takes-all term weight"),
    Shorthand("--kl-weight", "train.kl_weight", "CVAE: KL term weight"),
    Shorthand(
        "--affected-weight",
        "train.affected_weight",
        "regression weight of the agents a counterfactual ego moved",
    ),
)
PREDICT_EVAL_SHORTHANDS = (
    Shorthand(
        "--seed", "predictor.seed", "seed of the predictor and of the counterfactual windows"
    ),
    Shorthand("--device", "predictor.device", DEVICE_HELP),
)


def check_device(name: str) -> None:
    """Refuse now, before any work, a device setting this machine cannot run
    (`tpp.learning.device.resolve_device`); "cpu" is taken without importing torch."""
    if name != "cpu":
        from tpp.learning.device import resolve_device

        resolve_device(name)


def train_settings_from_args(args: argparse.Namespace) -> TrainSettings:
    """The settings of `args`: defaults, then the scene encoder's, the file, flags and `--set`."""
    layers = settings_layers(args, TrainSettings)
    architecture = ModelConfig().architecture
    for layer in layers:
        architecture = layer.get("model.architecture", architecture)
    return apply_layers(TrainSettings(), [ARCHITECTURE_SETTINGS.get(architecture, {}), *layers])


def predict_eval_settings_from_args(args: argparse.Namespace) -> PredictEvalSettings:
    """The settings of `args`: defaults, then the file, flags and `--set`."""
    return apply_layers(PredictEvalSettings(), settings_layers(args, PredictEvalSettings))


def _train(args: argparse.Namespace) -> int:
    from tpp.learning.training import train_and_save

    settings = train_settings_from_args(args)  # checked before the windows are built
    check_device(settings.train.device)
    started = time.perf_counter()
    cache = None if args.cache == "none" else (args.cache or DEFAULT_CACHE_DIR)
    train_windows, val_windows = split_windows(
        args.data, settings.windows, cache, progress=True, limit_files=args.limit_files or None
    )
    print(
        f"{len(train_windows)} training windows from {len(train_windows.sources)} logs, "
        f"{0 if val_windows is None else len(val_windows)} validation windows from "
        f"{0 if val_windows is None else len(val_windows.sources)} logs "
        f"({time.perf_counter() - started:.0f} s)"
    )
    command = "tpp " + " ".join(sys.argv[1:])
    logs = train_windows.sources + (() if val_windows is None else val_windows.sources)
    result = train_and_save(
        args.out,
        train_windows,
        val_windows,
        settings.model,
        settings.train,
        progress=True,
        metadata={"command": command, "data_files": sorted(Path(f).name for f in logs)},
    )
    print(
        f"trained {result.steps} steps in {result.seconds / 60:.1f} min; "
        f"final validation loss {result.val_curve[-1][1] if result.val_curve else float('nan'):.3f}"
    )
    print(f"wrote {args.out} and {Path(args.out).with_suffix('.png')}")
    return 0


def _predict_eval(args: argparse.Namespace) -> int:
    sources = expand_eval_sources(args.scenes, args.split)
    if not sources:
        raise ValueError(f"no scenes in {args.scenes} for split {args.split!r}")
    settings = predict_eval_settings_from_args(args).predictor
    check_device(settings.device)
    options = {"latent": args.latent} if args.latent else {}

    def make(is_conditioned: bool) -> Predictor:
        config = replace(settings, is_ego_conditioned=is_conditioned)
        return make_predictor(args.predictor, config, **options)

    if args.counterfactual:
        if not settings.is_ego_conditioned:
            raise ValueError(
                "--counterfactual compares the conditioned and unconditioned predictor"
            )
        result = counterfactual_comparison(
            make, sources, per_log=args.per_log, seed=settings.seed, progress=True
        )
        rows = [(name, result[name]) for name in ("conditioned", "unconditioned")]
        rows += [(f"{name}, ego-affected", figures["ego_affected"]) for name, figures in rows]
    else:
        predictor = make(settings.is_ego_conditioned)
        result = evaluate_windows(predictor, sources, stride=args.stride, progress=True)
        rows = [("moving", result), ("all", result["all"])]
    result = {"predictor": args.predictor, "split": args.split, "scenes": args.scenes, **result}
    write_json(args.out, result)
    header = ["", *METRICS, "num_samples"]
    extra = ["ego_collision_rate"] if args.counterfactual else []
    print(" | ".join(header + extra))
    for name, figures in rows:
        cells = [f"{figures[m]:.3f}" for m in METRICS] + [str(figures["num_samples"])]
        cells += [f"{figures[m]:.2f}" for m in extra]
        print(" | ".join([name, *cells]))
    for name, delta in result.get("ego_affected_difference", {}).items():
        print(
            f"conditioned - unconditioned, ego-affected, {name}: {delta['difference']:+.3f} "
            f"[{delta['low']:+.3f}, {delta['high']:+.3f}] ({delta['pairs']} windows)"
        )
    print(f"wrote {args.out}")
    return 0


def _settings_help(root: type) -> str:
    tables = ", ".join(f"[{field.name}]" for field in fields(root))
    return SETTINGS_HELP.format(tables=tables)


def add_learning_commands(commands) -> None:
    """Add `train` and `predict-eval` to the CLI's subparsers."""
    train = commands.add_parser(
        "train",
        help="train a learned behaviour model",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        allow_abbrev=False,
    )
    train.add_argument("--out", default="out/learned.pt", help="checkpoint path (a .png beside it)")
    train.add_argument(
        "--data", default=DEFAULT_DATA_DIR, help="data directory (nuscenes_mini/, ...)"
    )
    train.add_argument(
        "--cache", default="", help="window cache directory ('': ~/.cache/tpp; 'none': off)"
    )
    train.add_argument("--limit-files", type=int, default=0, help="use the first N logs only")
    add_settings_arguments(
        train,
        TrainSettings,
        TRAIN_SHORTHANDS,
        _settings_help(TrainSettings),
        "train.learning_rate=1e-3",
        ARCHITECTURE_SETTINGS,
    )
    train.set_defaults(run=_train)

    evaluate = commands.add_parser(
        "predict-eval",
        help="open-loop prediction metrics",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        allow_abbrev=False,
    )
    evaluate.add_argument("--scenes", nargs="+", required=True, help="scene sources (SRC...)")
    evaluate.add_argument(
        "--predictor",
        default="cv",
        help="cv, ctr, kinematic, reactive, learned, raster, predictionnet, PATH",
    )
    evaluate.add_argument("--out", required=True, help="JSON output")
    evaluate.add_argument("--split", default="all", choices=["all", "train", "val"])
    evaluate.add_argument("--stride", type=int, default=5, help="log steps between windows")
    evaluate.add_argument(
        "--counterfactual",
        action="store_true",
        help="compare the ego-conditioned and unconditioned predictor on counterfactual windows",
    )
    evaluate.add_argument("--per-log", type=int, default=20, help="counterfactual windows per log")
    evaluate.add_argument("--latent", choices=["discrete", "gaussian"], help="learned model latent")
    add_settings_arguments(
        evaluate,
        PredictEvalSettings,
        PREDICT_EVAL_SHORTHANDS,
        _settings_help(PredictEvalSettings),
        "predictor.keep_prob=0.7",
    )
    evaluate.set_defaults(run=_predict_eval)
