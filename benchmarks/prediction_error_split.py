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

from tpp.data.logs import scene_at
from tpp.io import write_json
from tpp.prediction.base import make_predictor, present_agents
from tpp.prediction.evaluation import (
    MOVING_SPEED,
    expand_eval_sources,
    leaf_paths,
    load_eval_log,
    log_ego_tree,
)
from tpp.prediction.windows import FUTURE_STEPS, MAX_AGENTS, NUM_HIST, STAGE_STEPS, eval_ego
from tpp.types import AgentType, State

COLUMNS = ("joint_min", "marginal_min", "mean", "cv", "along", "across")


def constant_velocity(current: np.ndarray, num_steps: int, dt: float = 0.1) -> np.ndarray:
    """`(A, num_steps, 2)` positions from each agent's state now `(A, 4)`."""
    time = np.arange(1, num_steps + 1) * dt
    heading = np.stack([np.cos(current[:, State.YAW]), np.sin(current[:, State.YAW])], -1)
    travelled = current[:, State.V, None, None] * time[None, :, None]
    return current[:, None, :2] + travelled * heading[:, None]


def window_rows(predictor, scene_log, step: int) -> np.ndarray | None:
    """`(moving agents, 1 + len(COLUMNS))`: is-near, then `COLUMNS`, of one window."""
    ego = eval_ego(scene_log, step)
    if ego is None:
        return None
    scene = scene_at(scene_log, step, ego_index=ego, num_hist=NUM_HIST)
    agents = present_agents(scene)
    if not agents.num_agents:
        return None
    track_of = {name: i for i, name in enumerate(scene_log.ids)}
    tracks = np.array([track_of[name] for name in agents.ids])
    window = slice(step + 1, step + 1 + FUTURE_STEPS)
    current = agents.current
    moving = (
        (agents.kind == AgentType.VEHICLE)
        & scene_log.valid[tracks, window].all(1)
        & (current[:, State.V] >= MOVING_SPEED)
    )
    if not moving.any():
        return None
    distance = np.linalg.norm(current[:, :2] - scene.ego.array[:2], axis=1)
    near = np.zeros(len(distance), dtype=bool)
    near[np.argsort(distance, kind="stable")[:MAX_AGENTS]] = True
    tree = predictor.predict(scene, log_ego_tree(scene_log, ego, step, stage_steps=STAGE_STEPS))
    pred, prob = leaf_paths(tree, [0] * tree.num_stages)  # (L, A, T, 4), (L,)
    truth = scene_log.states[tracks, window, :2]
    error = np.linalg.norm(pred[..., :2] - truth[None], axis=-1).mean(-1)  # (L, A)
    best = error[:, moving].mean(1).argmin()
    cv = np.linalg.norm(constant_velocity(current, FUTURE_STEPS) - truth, axis=-1).mean(-1)
    delta = pred[best, :, :, :2] - truth  # (A, T, 2)
    cos, sin = np.cos(current[:, State.YAW, None]), np.sin(current[:, State.YAW, None])
    along = np.abs(delta[..., 0] * cos + delta[..., 1] * sin).mean(-1)
    across = np.abs(-delta[..., 0] * sin + delta[..., 1] * cos).mean(-1)
    columns = [near, error[best], error.min(0), prob @ error, cv, along, across]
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
        for step in range(NUM_HIST - 1, scene_log.num_steps - FUTURE_STEPS, args.stride):
            part = window_rows(predictor, scene_log, step)
            if part is not None:
                rows.append(part)
    result = summary(np.concatenate(rows))
    print(json.dumps(result, indent=1))
    if args.out:
        write_json(args.out, result)


if __name__ == "__main__":
    main()
