"""Prediction time of the reactive predictors on logged scenes: the median and the fastest
[ms] of `repeats` calls for the ego tree the planner samples, at one step of each log (the logged ego, or the
recorded vehicle `tpp predict-eval` conditions on where the log has none).

    taskset -c 0 python benchmarks/reactive_speed.py [--data ../shared/data] [--repeats 10] \
        [--out results/reactive_speed.json]
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import numpy as np

from tpp.bench import call_times_ms
from tpp.config import PlannerConfig
from tpp.data.logs import scene_at
from tpp.io import write_json
from tpp.learning.frames import NUM_HIST
from tpp.learning.windows import eval_ego, load_training_log
from tpp.registry import make_predictor
from tpp.sampler.tree import sample_scene_tree

CASES = (  # (log under the data directory, step)
    ("nuscenes_mini/scene-0061.pkl", 20),
    ("nuscenes_mini/scene-0553.pkl", 30),
    ("nuscenes_mini/scene-1100.pkl", 30),
    ("commonroad_ngsim/USA_Lanker-2_10_T-1.xml.gz", 29),
    ("commonroad_ngsim/USA_US101-22_4_T-1.xml.gz", 49),
    ("commonroad_ngsim/USA_Peach-4_3_T-1.xml.gz", 29),
)
PREDICTORS = ("reactive", "reactive-brake")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="../shared/data")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out")
    args = parser.parse_args()
    config = PlannerConfig()
    rows = []
    for name, step in CASES:
        scene_log = load_training_log(Path(args.data) / name)
        ego = eval_ego(scene_log, step)
        scene = scene_at(scene_log, step, ego_index=ego, num_hist=NUM_HIST)
        tree = sample_scene_tree(scene, config.sampler)
        row = {"log": name, "step": step, "agents": scene.agents.num_agents}
        row["ego_nodes"] = [stage.num_nodes for stage in tree.stages]
        for predictor_name in PREDICTORS:
            predictor = make_predictor(predictor_name, config.predictor)
            predict = functools.partial(predictor.predict, scene, tree)
            times = call_times_ms(predict, args.repeats)
            row[f"{predictor_name}_ms"] = float(np.median(times))
            row[f"{predictor_name}_min_ms"] = float(times.min())
        rows.append(row)
        print(
            " ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items())
        )
    if args.out:
        write_json(args.out, {"cases": rows})


if __name__ == "__main__":
    main()
