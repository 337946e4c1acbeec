"""Fuzzing the planner: `--count` random scenes (`tpp.data.fuzz.random_scene`, careless inputs among
them), each planned by TPP with every predictor of `--predictors`; counts what came out.

    nice -n 10 python benchmarks/fuzz_plan.py [--count 10000] [--seed 0] \
        [--predictors kinematic,reactive] [--out ../runs/fuzz.json]

A scene is refused (`tpp.types.SceneError`) when it is made or when it is planned, counted per
message kind (numbers replaced by N); every other exception is a fault, counted by type, message and
the innermost traceback line. A plan is empty or infeasible by `tpp.data.fuzz.plan_violations`.
Scene `i` is `random_scene(np.random.default_rng([seed, i]))`, so every case listed can be rerun.
Goal: 0 faults, 0 empty plans, 0 infeasible plans.
"""

from __future__ import annotations

import argparse
import collections
import re
import subprocess
import sys
import time
import traceback

import numpy as np
from tqdm import tqdm

from tpp.config import PlannerConfig
from tpp.data.fuzz import plan_violations, random_scene
from tpp.io import write_json
from tpp.planner.tpp import TreePlanner
from tpp.registry import make_predictor
from tpp.types import SceneError

MAX_CASES = 20  # scene indices kept per kind of fault


def message_kind(error: Exception) -> str:
    """The error's message with its numbers replaced by N: one kind per rule broken."""
    return re.sub(r"-?\b\d+(\.\d+)?(e[-+]?\d+)?\b|-?\b(nan|inf)\b", "N", str(error))


def fault_kind(error: Exception) -> str:
    """Type, message and the innermost frame of an unexpected exception."""
    frame = traceback.extract_tb(error.__traceback__)[-1]
    return f"{type(error).__name__}: {error} [{frame.filename}:{frame.lineno} in {frame.name}]"


def commit() -> str:
    result = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    return result.stdout.strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=10_000, help="random scenes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--predictors", default="kinematic,reactive")
    parser.add_argument("--out", default="../runs/fuzz.json")
    args = parser.parse_args()
    if args.count < 1:
        parser.error(f"--count must be >= 1, got {args.count}")
    config = PlannerConfig()
    planners = {
        name: TreePlanner("tpp", make_predictor(name, config.predictor), config)
        for name in args.predictors.split(",")
    }
    refused_at_build: collections.Counter[str] = collections.Counter()
    faults_at_build: collections.Counter[str] = collections.Counter()
    counts = {
        name: {
            "plans": 0,
            "refused": collections.Counter(),
            "faults": collections.Counter(),
            "empty": 0,
            "infeasible": collections.Counter(),
        }
        for name in planners
    }
    cases: dict[str, list[int]] = collections.defaultdict(list)
    start = time.perf_counter()
    for index in tqdm(range(args.count), desc="fuzz", unit="scene"):
        try:
            scene = random_scene(np.random.default_rng([args.seed, index]))
        except SceneError as error:
            refused_at_build[message_kind(error)] += 1
            continue
        except Exception as error:  # a fault of the scene constructors
            kind = fault_kind(error)
            faults_at_build[kind] += 1
            cases[f"building: {kind}"].append(index)
            continue
        for name, planner in planners.items():
            tally = counts[name]
            try:
                plan = planner.plan(scene)
            except SceneError as error:
                tally["refused"][message_kind(error)] += 1
                continue
            except Exception as error:
                kind = fault_kind(error)
                tally["faults"][kind] += 1
                cases[f"{name}: {kind}"].append(index)
                continue
            violations = plan_violations(plan, scene, config.sampler.limits)
            if violations == ["empty"]:
                tally["empty"] += 1
            elif violations:
                tally["infeasible"].update(violations)
            else:
                tally["plans"] += 1
            for violation in violations:
                cases[f"{name}: {violation}"].append(index)
    seconds = time.perf_counter() - start
    report = {
        "command": " ".join(["python", *sys.argv]),
        "commit": commit(),
        "count": args.count,
        "seed": args.seed,
        "seconds": round(seconds, 1),
        "refused_at_build": dict(refused_at_build.most_common()),
        "faults_at_build": dict(faults_at_build.most_common()),
        "predictors": {
            name: {
                "plans": tally["plans"],
                "refused": dict(tally["refused"].most_common()),
                "faults": dict(tally["faults"].most_common()),
                "empty": tally["empty"],
                "infeasible": dict(tally["infeasible"].most_common()),
            }
            for name, tally in counts.items()
        },
        "cases": {kind: indices[:MAX_CASES] for kind, indices in cases.items()},
    }
    write_json(args.out, report)
    print(
        f"{args.count} scenes in {seconds:.0f} s: {sum(refused_at_build.values())} refused and "
        f"{sum(faults_at_build.values())} faults when made"
    )
    for name, tally in report["predictors"].items():
        print(
            f"{name}: {tally['plans']} feasible plans, {sum(tally['refused'].values())} refused, "
            f"{sum(tally['faults'].values())} faults, {tally['empty']} empty, "
            f"{sum(tally['infeasible'].values())} infeasible"
        )
    for kind, indices in report["cases"].items():
        print(f"  {kind}: scenes {indices}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
