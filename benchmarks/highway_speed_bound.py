"""The highest mean speed a driver within our dynamic limits could reach on an empty road in each
highway-env environment, against the speeds the drivers reached (`benchmarks/highway.py`'s output).

For seeds `0..N-1`: reset the environment, take the ego's route from its start on, and drive it
as fast as `DynamicLimits` allow (forward acceleration, lateral acceleration and yaw rate in
curves, the lane speed limit; braking unlimited) for the episode's duration, with no traffic
(`tpp.integrations.highway_env.free_road_bound`). Writes `OUT/speed_bound.json` and prints a table.

    python benchmarks/highway_speed_bound.py --episodes 50 --results ../runs/highway
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from tpp.config import DynamicLimits
from tpp.integrations.highway_env import (
    ENV_IDS,
    HighwayConfig,
    episode_duration,
    free_road_bound,
    make_env,
)
from tpp.io import write_json


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--results", default="../runs/highway")
    parser.add_argument("--envs", default=",".join(ENV_IDS))
    args = parser.parse_args()
    limits = DynamicLimits()
    summary = json.loads((Path(args.results) / "summary.json").read_text())
    rows = {}
    for env_id in args.envs.split(","):
        config = HighwayConfig(env_id=env_id, planner="idm")
        env = make_env(config)
        bounds, maps = [], {}
        for seed in range(args.episodes):
            env.reset(seed=seed)
            duration = episode_duration(env, config)
            bounds.append(free_road_bound(env, env_id, duration, limits, maps))
        idm = summary.get(env_id, {}).get("idm", {}).get("mean_speed", float("nan"))
        rows[env_id] = {"free_road_bound": float(np.mean(bounds)), "idm_mean_speed": idm}
    write_json(Path(args.results) / "speed_bound.json", rows)
    print("| environment | free-road bound [m/s] | IDM/MOBIL [m/s] | 0.9x IDM/MOBIL |")
    print("|---|---|---|---|")
    for env_id, row in rows.items():
        bound, idm = row["free_road_bound"], row["idm_mean_speed"]
        print(f"| {env_id} | {bound:.2f} | {idm:.2f} | {0.9 * idm:.2f} |")


if __name__ == "__main__":
    main()
