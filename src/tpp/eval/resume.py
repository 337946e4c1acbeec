"""Resuming an evaluation directory: its `episodes.jsonl` (one line per finished episode, appended
and flushed at once) and the settings its episodes were run with (`settings.json`)."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from tpp.eval.simulators import EvalConfig, simulator_settings
from tpp.io import write_json

log = logging.getLogger(__name__)

SETTINGS_FILE = "settings.json"
EPISODES_FILE = "episodes.jsonl"


def read_records(path: Path) -> list[dict]:
    """The finished episodes in a `episodes.jsonl`, skipping a torn last line after a crash."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            log.warning("skipping an unreadable line in %s", path)
    return records


def finished_keys(path: Path) -> set[str]:
    """The keys of the episodes in `path` that ran without an error (a rerun skips them)."""
    return {record["key"] for record in read_records(path) if "error" not in record}


def append_records(path: Path, records: Iterable[dict]) -> Iterator[dict]:
    """Append each record to `path` as it comes (flushed to disk), and pass it on."""
    with open(path, "a") as handle:
        for record in records:
            handle.write(json.dumps(record) + "\n")
            handle.flush()
            os.fsync(handle.fileno())
            yield record


def latest_records(records: list[dict]) -> list[dict]:
    """One record per episode: a success beats an error, a later line beats an earlier one."""
    best: dict[str, dict] = {}
    for record in records:
        previous = best.get(record["key"])
        if previous is None or "error" in previous or "error" not in record:
            best[record["key"]] = record
    return list(best.values())


WHERE_IT_RUNS = ("planner.predictor.device",)
"""Settings that choose where an episode is computed, not what it computes: a run may resume on
another device."""


def episode_settings(config: EvalConfig) -> dict:
    """`tpp.eval.simulators.simulator_settings` as JSON values."""
    return json.loads(json.dumps(simulator_settings(config)))


def check_settings(out: Path, config: EvalConfig) -> None:
    """Refuse to resume `out` with other settings than its episodes were run with (their keys
    would match and the results mix); record the settings on the first run. More seeds, planners
    or egos may be added to a directory: each is a key of its own."""
    path = out / SETTINGS_FILE
    settings = episode_settings(config)
    if not path.exists():
        if (out / EPISODES_FILE).exists():
            log.warning("%s: no %s; its episodes' settings cannot be checked", out, SETTINGS_FILE)
        write_json(path, settings)
        return
    recorded = json.loads(path.read_text())
    changed = [
        f"{name} {before!r} -> {after!r}"
        for name, before, after in _differences(recorded, settings, episode_settings(EvalConfig()))
        if name not in WHERE_IT_RUNS
    ]
    if changed:
        raise ValueError(
            f"{out} holds episodes run with other settings ({'; '.join(changed)}); "
            f"write to another directory, or rerun with the settings in {path}"
        )


def _differences(before, after, default, prefix: str = "") -> Iterator[tuple[str, object, object]]:
    """The settings that differ, by dotted name. One missing from `before` (added since it was
    written) counts as its `default` then, the value that keeps the earlier behaviour."""
    if isinstance(after, dict):
        before = before if isinstance(before, dict) else {}
        default = default if isinstance(default, dict) else {}
        for name in sorted(after):
            was = before.get(name, default.get(name))
            yield from _differences(was, after[name], default.get(name), f"{prefix}{name}.")
    elif before != after:
        yield prefix.rstrip("."), before, after
