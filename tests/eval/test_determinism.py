"""Same settings, same seeds, same episode records: run again, or with two workers instead of one,
`tpp eval` writes the same `episodes.jsonl` but for the wall-clock planning times."""

import json
import re

from tpp.cli import main

ARGV = [
    "eval",
    "--scenes", "synthetic:merge?seed=0",
    "--planners", "tpp",
    "--predictor", "reactive",
    "--seeds", "0-1",
    "--duration", "3",
    "--spawn", "6",
    "--brake-rate", "0.3",
    "--inattentive", "0.3",
]  # fmt: skip
TIMING_FIELDS = {"plan_ms", "plan_ms_p50", "plan_ms_p99"}  # [ms] wall-clock, differ run to run
TIMING_NAME = re.compile(r"_ms(_|$)|wall|clock|time|stamp|date")


def records(out) -> dict[str, dict]:
    """The episode records of an eval folder by key, without the wall-clock timings."""
    lines = (out / "episodes.jsonl").read_text().splitlines()
    found = {}
    for line in lines:
        record = json.loads(line)
        assert record["key"] not in found, f"episode {record['key']} written twice"
        assert {k for k in record if TIMING_NAME.search(k)} == TIMING_FIELDS  # none else left out
        found[record["key"]] = {k: v for k, v in record.items() if k not in TIMING_FIELDS}
    return found


def test_same_seed_same_episode_records_with_one_worker_and_with_two(tmp_path):
    runs = {}
    for name, workers in (("first", 1), ("again", 1), ("two_workers", 2)):
        out = tmp_path / name
        assert main([*ARGV, "--workers", str(workers), "--out", str(out)]) == 0
        runs[name] = records(out)
    first = runs["first"]
    assert sorted(first) == sorted(f"synthetic:merge?seed=0||tpp|reactive|{s}" for s in (0, 1))
    assert runs["again"] == first
    assert runs["two_workers"] == first
    by_seed = sorted(first.values(), key=lambda record: record["seed"])
    differing = {k for k in by_seed[0] if by_seed[0][k] != by_seed[1][k]} - {"key", "seed"}
    assert "progress_m" in differing  # the seeds draw different traffic: a mixed-up seed shows
