"""The learned model's `tpp predict-eval` figures over its training: one training run of `tpp
train`'s default model on the cached windows, a checkpoint every `--every` steps (the weight
average where `--ema-decay` is set), then each checkpoint's minADE / minFDE [m] on the
validation logs of both datasets (predict-eval's windows: every 5 steps, vehicles moving
>= 1 m/s), with constant velocity's beside them. A run's figures go to `--out` under `--name`
as each checkpoint is scored; a rerun scores only the checkpoints not yet there.

    taskset -c 0 python benchmarks/training_curve.py --minutes 24 --ema-decay 0.999 \
        --name ema --out results/training_curve.json
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from tpp.io import DEFAULT_DATA_DIR, write_json
from tpp.learning.config import TrainConfig, WindowConfig
from tpp.learning.dataset import split_windows
from tpp.learning.learned import save_checkpoint
from tpp.learning.predict_eval import evaluate_windows, expand_eval_sources
from tpp.learning.training import train
from tpp.registry import make_predictor

DATASETS = ("nuscenes_mini", "commonroad_ngsim")


def scores(predictor, data: str) -> dict:
    """minADE / minFDE per dataset on the validation logs."""

    out = {}
    for dataset in DATASETS:
        sources = expand_eval_sources([str(Path(data) / dataset)], "val")
        result = evaluate_windows(predictor, sources)
        out[dataset] = {k: round(result[k], 4) for k in ("minADE", "minFDE", "num_samples")}
    return out


def train_run(args: argparse.Namespace, snapshots: Path) -> dict:
    windows, _ = split_windows(args.data, WindowConfig(seed=args.seed), progress=True)
    config = TrainConfig(
        minutes=args.minutes,
        batch_size=args.batch_size,
        seed=args.seed,
        num_threads=args.threads,
        ema_decay=args.ema_decay,
        other_leaves_weight=args.other_leaves_weight,
        weight_decay=args.weight_decay,
        val_every=args.every,
    )
    snapshots.mkdir(parents=True, exist_ok=True)

    def snapshot(step: int, model) -> None:
        save_checkpoint(snapshots / f"step{step:06d}.pt", model, {"step": step})

    result = train(windows, None, None, config, progress=True, on_validation=snapshot)
    return {"train_config": asdict(config), "steps": result.steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=DEFAULT_DATA_DIR)
    parser.add_argument("--name", required=True, help="the run's key in --out")
    parser.add_argument("--minutes", type=float, default=24.0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    parser.add_argument("--ema-decay", type=float, default=TrainConfig.ema_decay)
    parser.add_argument(
        "--other-leaves-weight", type=float, default=TrainConfig.other_leaves_weight
    )
    parser.add_argument("--weight-decay", type=float, default=TrainConfig.weight_decay)
    parser.add_argument("--every", type=int, default=1000, help="steps between checkpoints")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--snapshots", default="../runs/training_curve_checkpoints")
    parser.add_argument("--out", default="../runs/training_curve.json")
    args = parser.parse_args()

    out = Path(args.out)
    snapshots = Path(args.snapshots) / args.name
    results = json.loads(out.read_text()) if out.is_file() else {}
    if "constant velocity" not in results:
        results["constant velocity"] = scores(make_predictor("cv"), args.data)
        write_json(out, results)
    if "steps" not in results.get(args.name, {}):
        run = train_run(args, snapshots)
        results = json.loads(out.read_text())  # again: another run may have written
        results[args.name] = {**run, "checkpoints": {}}
        write_json(out, results)
    for path in sorted(snapshots.glob("step*.pt")):
        step = str(int(path.stem[4:]))
        if step in results[args.name]["checkpoints"]:
            continue
        figures = scores(make_predictor(str(path)), args.data)
        results = json.loads(out.read_text())
        results[args.name]["checkpoints"][step] = figures
        write_json(out, results)  # after every checkpoint: a crash loses at most one
        print(args.name, step, json.dumps(figures))


if __name__ == "__main__":
    main()
