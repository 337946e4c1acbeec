"""The `tpp train` and `tpp predict-eval` commands. Torch is imported inside `tpp train` only."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tpp.config import PredictorConfig
from tpp.io import DEFAULT_DATA_DIR, write_json
from tpp.learning.config import WindowConfig
from tpp.learning.dataset import DEFAULT_CACHE_DIR, split_windows
from tpp.learning.predict_eval import (
    METRICS,
    counterfactual_comparison,
    evaluate_windows,
    expand_eval_sources,
)
from tpp.prediction.base import Predictor
from tpp.registry import make_predictor

MODEL_CHOICES = ("behavior", "raster", "predictionnet")  # tpp.learning.model.ARCHITECTURES
TRAIN_OPTIONS = ("minutes", "max_steps", "batch_size", "ema_decay", "seed")
LOSS_WEIGHTS = ("wta_weight", "kl_weight", "affected_weight")  # left at TrainConfig's when unset


def _train(args: argparse.Namespace) -> int:
    from tpp.learning.config import ModelConfig, TrainConfig
    from tpp.learning.training import train_and_save

    options = {name: getattr(args, name) for name in TRAIN_OPTIONS}
    options |= {
        name: getattr(args, name) for name in LOSS_WEIGHTS if getattr(args, name) is not None
    }
    config = TrainConfig(
        num_threads=args.threads, **options
    )  # checked before the windows are built
    started = time.perf_counter()
    window_config = WindowConfig(
        stride=args.stride,
        egos_per_step=args.egos_per_step,
        counterfactual_per_log=args.counterfactual_per_log,
        seed=args.seed,
    )
    cache = None if args.cache == "none" else (args.cache or DEFAULT_CACHE_DIR)
    train_windows, val_windows = split_windows(
        args.data, window_config, cache, progress=True, limit_files=args.limit_files or None
    )
    print(
        f"{len(train_windows)} training windows from {len(train_windows.sources)} logs, "
        f"{0 if val_windows is None else len(val_windows)} validation windows from "
        f"{0 if val_windows is None else len(val_windows.sources)} logs "
        f"({time.perf_counter() - started:.0f} s)"
    )
    is_posterior = (
        args.model != "behavior" if args.latent_posterior is None else args.latent_posterior
    )
    is_vector = args.model == "behavior"  # the raster models train as they were shipped
    model_config = ModelConfig(
        hidden=args.hidden,
        num_modes=args.num_modes,
        architecture=args.model,
        latent_posterior=is_posterior,
        base_head=is_vector,
        leader_features=is_vector,
        turn_prior=is_vector if args.turn_prior is None else args.turn_prior,
        dropout=(ModelConfig.dropout if is_vector else 0.0)
        if args.dropout is None
        else args.dropout,
    )
    command = "tpp " + " ".join(sys.argv[1:])
    logs = train_windows.sources + (() if val_windows is None else val_windows.sources)
    result = train_and_save(
        args.out,
        train_windows,
        val_windows,
        model_config,
        config,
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
    options = {"latent": args.latent} if args.latent else {}

    def make(is_conditioned: bool) -> Predictor:
        config = PredictorConfig(is_ego_conditioned=is_conditioned, seed=args.seed)
        return make_predictor(args.predictor, config, **options)

    if args.counterfactual:
        result = counterfactual_comparison(
            make, sources, per_log=args.per_log, seed=args.seed, progress=True
        )
        rows = [(name, result[name]) for name in ("conditioned", "unconditioned")]
        rows += [(f"{name}, ego-affected", figures["ego_affected"]) for name, figures in rows]
    else:
        result = evaluate_windows(make(True), sources, stride=args.stride, progress=True)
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


def add_learning_commands(commands) -> None:
    """Add `train` and `predict-eval` to the CLI's subparsers."""
    train = commands.add_parser("train", help="train a learned behaviour model")
    train.add_argument("--out", default="out/learned.pt", help="checkpoint path (a .png beside it)")
    train.add_argument(
        "--model",
        default="behavior",
        choices=MODEL_CHOICES,
        help="scene encoder: behavior (vectors, the default), raster, predictionnet",
    )
    train.add_argument("--minutes", type=float, default=18.0, help="training wall time")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--data", default=DEFAULT_DATA_DIR, help="data directory (nuscenes_mini/, ...)"
    )
    train.add_argument(
        "--cache", default="", help="window cache directory (default ~/.cache/tpp; 'none': off)"
    )
    train.add_argument("--max-steps", type=int, help="stop after this many steps")
    train.add_argument("--batch-size", type=int, default=32)
    train.add_argument(
        "--turn-prior",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="yaw rates hold a learnt share of each agent's yaw rate now (ModelConfig.turn_prior;"
        " default: on for the behaviour model, off for the raster models)",
    )
    train.add_argument(
        "--dropout",
        type=float,
        help="dropout on the attention layers and agent tokens in training (ModelConfig.dropout;"
        " default: the behaviour model's 0.2, 0 for the raster models)",
    )
    train.add_argument(
        "--ema-decay",
        type=float,
        default=0.0,
        help="keep a moving average of the weights with this decay per step and save it (0: off)",
    )
    train.add_argument("--hidden", type=int, default=64)
    train.add_argument("--num-modes", type=int, default=4)
    train.add_argument("--stride", type=int, default=2, help="log steps between windows")
    train.add_argument("--egos-per-step", type=int, default=2)
    train.add_argument("--counterfactual-per-log", type=int, default=40)
    train.add_argument("--limit-files", type=int, default=0, help="use the first N logs only")
    train.add_argument("--threads", type=int, help="torch threads")
    train.add_argument(
        "--latent-posterior",
        action=argparse.BooleanOptionalAction,
        help="train the joint modes as a discrete CVAE with a recognition head "
        "(default: on for raster and predictionnet, off for behavior)",
    )
    train.add_argument("--wta-weight", type=float, help="CVAE: winner-takes-all term weight")
    train.add_argument("--kl-weight", type=float, help="CVAE: KL term weight")
    train.add_argument(
        "--affected-weight",
        type=float,
        help="regression weight of the agents a counterfactual ego moved (default 1)",
    )
    train.set_defaults(run=_train)

    evaluate = commands.add_parser("predict-eval", help="open-loop prediction metrics")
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
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.set_defaults(run=_predict_eval)
