"""What kind of collision each collision episode of a closed-loop run begins with.

    python benchmarks/collision_kinds.py RUN_DIR [RUN_DIR ...] [--out FILE.json] [--workers 2]

`RUN_DIR` is one `tpp eval` output (`episodes.jsonl` and `settings.json`, as
`benchmarks/closed_loop.py` writes them per dataset and predictor). Every episode with a
collision is simulated again with the recorded settings (results are deterministic), and its
first contact is classed by where the other road user is in the ego's frame at that step:

- `appeared`: the other had been in the scene for less than `APPEARED_S` (a recorded track that
  starts next to the ego, which no planner can see coming);
- `rear-ended`: it touches the ego's back half, coming from behind faster than the ego;
- `front`: it touches the ego's front half (the ego drives into it, or it cuts in ahead);
- `side`: the rest (beside the ego, neither faster from behind nor ahead).

An episode that no longer collides when simulated again (the code changed since the run) is
`not reproduced`. Prints a table of counts per planner and writes the episodes' classes to `--out`.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

APPEARED_S = 1.0  # [s] in the scene for less than this at first contact: "appeared"
KINDS = ("appeared", "rear-ended", "front", "side", "not reproduced")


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


def first_contact(rollout) -> dict:
    """The class (`KINDS`) of the first step at which the ego touches another road user."""
    from tpp.geometry import boxes_overlap
    from tpp.metrics.rollout import collision_steps
    from tpp.types import State

    steps = np.flatnonzero(collision_steps(rollout))
    if not len(steps):  # the code has changed since the run
        return {"kind": "not reproduced"}
    step = int(steps[0])
    ego = rollout.ego[step]
    overlap = (
        boxes_overlap(
            ego[None, None, :2],
            ego[None, None, State.YAW],
            rollout.ego_extent,
            rollout.agents[step][None, :, :2],
            rollout.agents[step][None, :, State.YAW],
            rollout.agent_extent[None],
        )[0]
        & rollout.agent_valid[step]
    )
    other = int(np.flatnonzero(overlap)[0])
    heading = np.array([np.cos(ego[State.YAW]), np.sin(ego[State.YAW])])
    offset = rollout.agents[step, other, :2] - ego[:2]
    ahead = float(offset @ heading)
    beside = float(offset @ np.array([-heading[1], heading[0]]))
    present = rollout.agent_valid[: step + 1, other]
    since = step - int(np.flatnonzero(~present)[-1]) - 1 if (~present).any() else step
    other_speed_along = rollout.agents[step, other, State.V] * np.cos(
        rollout.agents[step, other, State.YAW] - ego[State.YAW]
    )
    is_entering = since * rollout.dt < APPEARED_S and (~present).any()
    if is_entering:
        kind = "appeared"
    elif ahead < 0 and abs(ahead) >= abs(beside) and other_speed_along > ego[State.V]:
        kind = "rear-ended"
    elif ahead > 0 and abs(ahead) >= abs(beside):
        kind = "front"
    else:
        kind = "side"
    return {
        "kind": kind,
        "step": step,
        "ahead_m": round(ahead, 2),
        "beside_m": round(beside, 2),
        "ego_speed": round(float(ego[State.V]), 2),
        "other_speed": round(float(rollout.agents[step, other, State.V]), 2),
        "other_present_s": round(since * rollout.dt, 1),
    }


def classify(job: tuple[dict, dict]) -> dict:
    record, settings = job
    from tpp.evaluation import load_episode_log
    from tpp.planner.tpp import make_planner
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
    from tpp.evaluation import _latest, read_records

    parser = argparse.ArgumentParser()
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--out")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    jobs = []
    for run in args.runs:
        settings = json.loads((Path(run) / "settings.json").read_text())
        records = _latest(read_records(Path(run) / "episodes.jsonl"))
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
