"""What the learned model's leader features, base head and lane features each buy: short
training runs of the variants on the cached windows of `tpp train`, then displacement errors on
the validation windows (log windows only; vehicles moving >= 1 m/s with a full history and
future), per dataset:
the best joint leaf (`joint_min`), the most likely leaf (`top`), every agent's best leaf
(`marginal_min`) and constant velocity (`cv`), mean ADE [m] over agent-windows. The windows
differ from `tpp predict-eval`'s (every 2 steps, two conditioning egos each), so the figures
compare variants, not with the README's table. Each variant's result is appended to `--out` as it
finishes; a rerun skips the variants already there.

    taskset -c 1 python benchmarks/learned_ablation.py --data ../shared/data --minutes 8 \
        --out results/learned_ablation.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from tpp.dynamics import MOVING_SPEED
from tpp.io import DEFAULT_DATA_DIR, write_json
from tpp.learning.config import ModelConfig, TrainConfig, WindowConfig
from tpp.learning.dataset import split_windows
from tpp.learning.model import StageModel
from tpp.learning.training import WindowBatch, forward_tree, train
from tpp.learning.windows import Windows

VARIANTS = {  # name -> the ModelConfig options it sets
    "neither": {"leader_features": False, "base_head": False},
    "base head": {"leader_features": False, "base_head": True},
    "leader features": {"leader_features": True, "base_head": False},
    "both": {"leader_features": True, "base_head": True},
}


def scored_agents(windows: Windows) -> np.ndarray:
    """`(N, A)` the moving target vehicles with a full history and future."""
    hist = windows.agent_hist
    return (
        windows.is_target
        & windows.future_valid.all(-1)
        & windows.agent_hist_valid.all(-1)
        & (hist[:, :, -1, 2] >= MOVING_SPEED)
    )


def constant_velocity_ade(windows: Windows) -> np.ndarray:
    """`(N, A)` constant velocity's ADE [m] from each agent's pose and speed now."""
    now = windows.agent_hist[:, :, -1]
    time = np.arange(1, windows.agent_future.shape[2] + 1) * 0.1
    travelled = now[..., 2, None] * time
    x = now[..., 0, None] + np.cos(now[..., 3])[..., None] * travelled
    y = now[..., 1, None] + np.sin(now[..., 3])[..., None] * travelled
    future = windows.agent_future
    return np.hypot(x - future[..., 0], y - future[..., 1]).mean(-1)


def model_ades(model: StageModel, windows: Windows, batch_size: int = 64) -> dict[str, np.ndarray]:
    """`(N, A)` ADE [m] of the best joint leaf, the most likely leaf and each agent's best leaf."""
    scored = scored_agents(windows)
    out: dict[str, list[np.ndarray]] = {"joint_min": [], "top": [], "marginal_min": []}
    model.eval()
    for first in range(0, len(windows), batch_size):
        rows = np.arange(first, min(first + batch_size, len(windows)))
        part = windows.take(rows)
        with torch.no_grad():
            tree = forward_tree(model, WindowBatch.from_windows(part))
        leaves = tree.states[..., :2].numpy()  # (n, L, A, T, 2)
        prob = (tree.log_prob1.exp()[:, :, None] * tree.log_prob2.exp()).flatten(1).numpy()
        error = np.linalg.norm(leaves - part.agent_future[:, None, ..., :2], axis=-1).mean(-1)
        mask = scored[rows]
        per_leaf = (error * mask[:, None]).sum(-1) / np.maximum(mask.sum(-1), 1)[:, None]
        index = np.arange(len(rows))
        out["joint_min"].append(error[index, per_leaf.argmin(1)])
        out["top"].append(error[index, prob.argmax(1)])
        out["marginal_min"].append(error.min(1))
    return {name: np.concatenate(parts) for name, parts in out.items()}


def summarise(ades: dict[str, np.ndarray], windows: Windows) -> dict:
    scored = scored_agents(windows)
    is_ngsim = np.array(["commonroad" in windows.sources[s] for s in windows.source])
    summary = {}
    for dataset, is_dataset in (("nuscenes", ~is_ngsim), ("ngsim", is_ngsim)):
        mask = scored & is_dataset[:, None]
        summary[dataset] = {name: float(value[mask].mean()) for name, value in ades.items()}
        summary[dataset]["agent_windows"] = int(mask.sum())
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=DEFAULT_DATA_DIR)
    parser.add_argument("--minutes", type=float, default=8.0, help="training budget per variant")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learning-rate", type=float, default=TrainConfig.learning_rate)
    parser.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    parser.add_argument("--out", default="../runs/learned_ablation.json")
    args = parser.parse_args()
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    train_windows, val_windows = split_windows(
        args.data, WindowConfig(seed=args.seed), progress=True
    )
    val_windows = val_windows.take(np.flatnonzero(~val_windows.is_counterfactual))
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.is_file() else {}
    if "constant velocity" not in results:
        cv = constant_velocity_ade(val_windows)
        results["constant velocity"] = summarise({"cv": cv}, val_windows)
        write_json(out, results)
    settings = ""
    if args.learning_rate != TrainConfig.learning_rate:
        settings += f", learning rate {args.learning_rate:g}"
    if args.batch_size != TrainConfig.batch_size:
        settings += f", batch {args.batch_size}"
    for variant in names:
        name = variant + (f" ({settings[2:]})" if settings else "")
        if name in results:
            print(f"{name}: done before")
            continue
        model_config = ModelConfig(**VARIANTS[variant])
        train_config = TrainConfig(
            minutes=args.minutes,
            seed=args.seed,
            num_threads=1,
            learning_rate=args.learning_rate,
            batch_size=args.batch_size,
        )
        result = train(train_windows, None, model_config, train_config, progress=True)
        results = json.loads(out.read_text())  # again: another run may have added to it
        results[name] = {
            "steps": result.steps,
            "minutes": args.minutes,
            **summarise(model_ades(result.model, val_windows), val_windows),
        }
        write_json(out, results)  # after every variant: a crash loses at most the one running
        print(name, json.dumps(results[name]))


if __name__ == "__main__":
    main()
