"""Episodes a minute of `tpp eval` with the episodes of a worker stepped side by side (`--batch`),
against one at a time, on the same episodes, and whether every record is the same but for the
planning times. One worker, after one untimed run of the first scene's first episode (which loads
the model); the batch sizes alternate for `--rounds` rounds and each gets the median and the fastest
of its rounds. Pin it to a core and leave the other idle.

    taskset -c 0 python benchmarks/eval_batch.py "contingency:cut-in?seed=0&count=6" \
        [--predictor learned] [--batches 1,8] [--rounds 3] [--duration 6] \
        [--out ../runs/eval_batch.json]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from tpp.eval.runner import EvalConfig, evaluate, read_records
from tpp.io import write_json
from tpp.sim.closed_loop import SimConfig

PLANNERS = ["tpp", "nce", "ncr", "ncg"]


def without_timings(record: dict) -> dict:
    return {k: v for k, v in record.items() if not k.startswith("plan_ms")}


def same_records(a: list[dict], b: list[dict]) -> bool:
    """Whether two runs' records agree key by key, floats to 1e-9."""
    by_key = {r["key"]: without_timings(r) for r in b}
    for record in map(without_timings, a):
        other = by_key.get(record["key"])
        if other is None or other.keys() != record.keys():
            return False
        for name, value in record.items():
            if isinstance(value, float):
                if not math.isclose(value, other[name], rel_tol=1e-9, abs_tol=1e-9):
                    return False
            elif value != other[name]:
                return False
    return len(a) == len(b)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="+")
    parser.add_argument("--predictor", default="learned")
    parser.add_argument("--batches", default="1,8")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=6.0)
    parser.add_argument("--out", default="../runs/eval_batch.json")
    args = parser.parse_args()
    config = EvalConfig(sim=SimConfig(duration=args.duration))
    with tempfile.TemporaryDirectory() as folder:  # load the model and warm the caches first
        evaluate(args.scenes[:1], PLANNERS[:1], args.predictor, folder, config, batch=1)
    batches = [int(b) for b in args.batches.split(",")]
    walls: dict[int, list[float]] = {batch: [] for batch in batches}
    first, same, count = None, True, 0
    for _ in range(args.rounds):
        for batch in batches:
            with tempfile.TemporaryDirectory() as folder:
                start = time.perf_counter()
                evaluate(args.scenes, PLANNERS, args.predictor, folder, config, batch=batch)
                walls[batch].append(time.perf_counter() - start)
                records = read_records(Path(folder) / "episodes.jsonl")
            first = records if first is None else first
            same &= same_records(first, records)
            count = len(records)
    runs = {
        batch: {
            "wall_s": wall,
            "episodes_per_minute_median": 60.0 * count / float(np.median(wall)),
            "episodes_per_minute_best": 60.0 * count / min(wall),
        }
        for batch, wall in walls.items()
    }
    for batch, run in runs.items():
        print(
            f"batch {batch}: {run['episodes_per_minute_median']:.1f} episodes/min median, "
            f"{run['episodes_per_minute_best']:.1f} best of {args.rounds} ({count} episodes)"
        )
    print("every run's records the same:", same)
    write_json(
        args.out,
        {
            "scenes": args.scenes,
            "predictor": args.predictor,
            "episodes": count,
            "same_records": same,
            "runs": runs,
        },
    )


if __name__ == "__main__":
    main()
