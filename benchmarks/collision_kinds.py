"""What kind of collision each collision episode of a closed-loop run begins with.

    python benchmarks/collision_kinds.py RUN_DIR [RUN_DIR ...] [--out FILE.json] [--workers 2]

`RUN_DIR` is one `tpp eval` output (`episodes.jsonl` and `settings.json`, as
`benchmarks/closed_loop.py` writes them per dataset and predictor). Every episode with a
collision is simulated again with the recorded settings (results are deterministic), and its
first contact is classed as `appeared`, `rear-ended`, `front` or `side` by where the other road
user is in the ego's frame at that step (`tpp.metrics.rollout.first_contact`). An episode that
no longer collides when simulated again (the code changed since the run) is `none`. Prints a table of counts per planner and writes the episodes' classes to `--out`.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

KINDS = ("appeared", "rear-ended", "front", "side", "none")


def configs_from_settings(settings: dict):
    """The `SimConfig` and `PlannerConfig` of a run's `settings.json`."""
    from tpp.config import CostWeights, DynamicLimits, PlannerConfig, PredictorConfig, SamplerConfig
    from tpp.dynamics import IDMParams
    from tpp.sim.closed_loop import SimConfig

    sim = dict(settings["sim"])
    sim["idm"] = IDMParams(**sim["idm"])
    sim["brake_seconds"] = tuple(sim["brake_seconds"])
    planner = settings["planner"]
    sampler = dict(planner["sampler"])
    sampler["limits"] = DynamicLimits(**sampler["limits"])
    for name, value in sampler.items():
        if isinstance(value, list):
            sampler[name] = tuple(value)
    return SimConfig(**sim), PlannerConfig(
        sampler=SamplerConfig(**sampler),
        cost=CostWeights(**planner["cost"]),
        predictor=PredictorConfig(**planner["predictor"]),
    )


def classify(job: tuple[dict, dict]) -> dict:
    record, settings = job
    from tpp.data.sources import load_episode_log
    from tpp.metrics.rollout import first_contact
    from tpp.registry import make_planner
    from tpp.sim.closed_loop import Simulation, rollout

    sim_config, planner_config = configs_from_settings(settings)
    simulation = Simulation.create(
        load_episode_log(record["source"], record["ego"]), replace(sim_config, seed=record["seed"])
    )
    planner = make_planner(record["planner"], record["predictor"], planner_config)
    return {
        "key": record["key"],
        "planner": record["planner"],
        **first_contact(rollout(simulation, planner)),
    }


def main() -> None:
    from tpp.eval.runner import latest_records, read_records

    parser = argparse.ArgumentParser()
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--out")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    jobs = []
    for run in args.runs:
        settings = json.loads((Path(run) / "settings.json").read_text())
        records = latest_records(read_records(Path(run) / "episodes.jsonl"))
        jobs += [(r, settings) for r in records if r.get("has_collision")]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(classify, jobs))
    counts: dict[str, Counter] = {}
    for result in results:
        counts.setdefault(result["planner"], Counter())[result["kind"]] += 1
    print("| planner | " + " | ".join(KINDS) + " |")
    print("| --- |" + " --- |" * len(KINDS))
    for planner, count in sorted(counts.items()):
        print(f"| {planner} | " + " | ".join(str(count[k]) for k in KINDS) + " |")
    if args.out:
        from tpp.io import write_json

        write_json(args.out, {"runs": args.runs, "episodes": results})


if __name__ == "__main__":
    main()
