"""Where a predictor's joint minADE error lies on the validation windows of `tpp predict-eval`
(same windows, moving vehicles): for the agents the model reads directly (the `MAX_AGENTS`
nearest to the ego) and for those beyond (far tiles), the ADE [m] under the best joint leaf,
each agent's own best leaf (`marginal_min`), the probability-weighted mean over leaves,
constant velocity's, and the best joint leaf's error along and across the agent's heading now.

    python benchmarks/prediction_error_split.py --scenes ../shared/data/commonroad_ngsim \
        [--predictor learned] [--out results/predict/error_split_ngsim.json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from tpp.io import write_json
from tpp.learning.frames import FUTURE_STEPS, NUM_HIST
from tpp.learning.predict_eval import (
    ScoredWindow,
    expand_eval_sources,
    load_eval_log,
    scored_windows,
)
from tpp.learning.windows import MAX_AGENTS
from tpp.registry import make_predictor
from tpp.types import State

COLUMNS = ("joint_min", "marginal_min", "mean", "cv", "along", "across")


def constant_velocity(current: np.ndarray, num_steps: int, dt: float = 0.1) -> np.ndarray:
    """`(A, num_steps, 2)` positions from each agent's state now `(A, 4)`."""
    time = np.arange(1, num_steps + 1) * dt
    heading = np.stack([np.cos(current[:, State.YAW]), np.sin(current[:, State.YAW])], -1)
    travelled = current[:, State.V, None, None] * time[None, :, None]
    return current[:, None, :2] + travelled * heading[:, None]


def window_rows(window: ScoredWindow) -> np.ndarray:
    """`(moving agents, 1 + len(COLUMNS))`: is-near, then `COLUMNS`, of one window with a moving
    vehicle."""
    current = window.agents.current
    distance = np.linalg.norm(current[:, :2] - window.scene.ego.array[:2], axis=1)
    near = np.zeros(len(distance), dtype=bool)
    near[np.argsort(distance, kind="stable")[:MAX_AGENTS]] = True
    pred, truth, moving = window.pred[..., :2], window.truth, window.is_moving
    error = np.linalg.norm(pred - truth[None], axis=-1).mean(-1)  # (L, A)
    best = error[:, moving].mean(1).argmin()
    cv = np.linalg.norm(constant_velocity(current, truth.shape[1]) - truth, axis=-1).mean(-1)
    delta = pred[best] - truth  # (A, T, 2)
    cos, sin = np.cos(current[:, State.YAW, None]), np.sin(current[:, State.YAW, None])
    along = np.abs(delta[..., 0] * cos + delta[..., 1] * sin).mean(-1)
    across = np.abs(-delta[..., 0] * sin + delta[..., 1] * cos).mean(-1)
    columns = [near, error[best], error.min(0), window.prob @ error, cv, along, across]
    return np.stack(columns, -1)[moving].astype(float)


def summary(rows: np.ndarray) -> dict:
    out = {}
    for name, mask in (
        ("all", rows[:, 0] >= 0),
        ("near", rows[:, 0] == 1),
        ("far", rows[:, 0] == 0),
    ):
        part = rows[mask, 1:]
        out[name] = {"agent_windows": int(mask.sum())}
        out[name].update(
            {c: float(part[:, i].mean()) if len(part) else None for i, c in enumerate(COLUMNS)}
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", required=True)
    parser.add_argument("--predictor", default="learned")
    parser.add_argument("--split", default="val")
    parser.add_argument("--stride", type=int, default=5)
    parser.add_argument("--out")
    args = parser.parse_args()
    predictor = make_predictor(args.predictor)
    rows = []
    for source in expand_eval_sources(args.scenes, args.split):
        scene_log = load_eval_log(source)
        steps = range(NUM_HIST - 1, scene_log.num_steps - FUTURE_STEPS, args.stride)
        windows = scored_windows(predictor, scene_log, steps)
        rows += [window_rows(w) for w in windows if w.is_moving.any()]
    result = summary(np.concatenate(rows))
    print(json.dumps(result, indent=1))
    if args.out:
        write_json(args.out, result)


if __name__ == "__main__":
    main()
