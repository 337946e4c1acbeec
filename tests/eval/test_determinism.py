"""Same settings, same seeds, same episode records: run again, with two workers instead of one, or
with the episodes stepped side by side, `tpp eval` writes the same `episodes.jsonl` but for the
wall-clock planning times."""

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


def test_same_seed_same_episode_records_with_one_worker_two_or_a_batch(tmp_path):
    runs = {}
    for name, options in (
        ("first", ["--workers", "1"]),
        ("again", ["--workers", "1"]),
        ("two_workers", ["--workers", "2"]),
        ("batched", ["--batch", "2"]),
    ):
        out = tmp_path / name
        assert main([*ARGV, *options, "--out", str(out)]) == 0
        runs[name] = records(out)
    first = runs["first"]
    assert sorted(first) == sorted(f"synthetic:merge?seed=0||tpp|reactive|{s}" for s in (0, 1))
    assert runs["again"] == first
    assert runs["two_workers"] == first
    assert runs["batched"] == first
    by_seed = sorted(first.values(), key=lambda record: record["seed"])
    differing = {k for k in by_seed[0] if by_seed[0][k] != by_seed[1][k]} - {"key", "seed"}
    assert "progress_m" in differing  # the seeds draw different traffic: a mixed-up seed shows
