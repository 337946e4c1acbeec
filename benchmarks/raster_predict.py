"""Prediction and planning time of the shipped learned predictors at the standard size.

`taskset -c 1 python benchmarks/raster_predict.py --out results/raster/predict_ms.json`: per
predictor (`learned`, `raster`, `predictionnet` by default) the median time to predict the whole
standard ego tree (`tpp.bench.standard_inputs`: 10 + 100 ego nodes, 4 + 16 scenario nodes, 12
agents) and of a whole TPP planning call with it, one torch thread. All predictors are timed in
the same run so that their figures are comparable on a shared machine.
"""

from __future__ import annotations

import argparse

from tpp.bench import median_ms, standard_inputs
from tpp.io import write_json
from tpp.planner.tpp import TreePlanner
from tpp.registry import make_predictor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--predictors", default="learned,raster,predictionnet")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()

    scene, config, tree, _ = standard_inputs()
    results = {}
    for name in args.predictors.split(","):
        predictor = make_predictor(name, config.predictor)
        planner = TreePlanner("tpp", predictor, config)
        results[name] = {
            "predict_ms": median_ms(lambda p=predictor: p.predict(scene, tree), args.repeats),
            "plan_ms": median_ms(lambda p=planner: p.plan(scene), args.repeats),
        }
        print(name, results[name])
    results["ego_nodes"] = int(sum(stage.num_nodes for stage in tree.stages))
    results["agents"] = int(scene.agents.num_agents)
    write_json(args.out, results)


if __name__ == "__main__":
    main()
