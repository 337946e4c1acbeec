"""`tpp view`: the episodes of an evaluation directory (or fresh ones) as a viewer page
(`tpp.viz.viewer`).

Episodes do not store their rollouts, but they are deterministic, so the viewer re-simulates the
ones it replays (built-in simulator only) with every replan's plan kept, and checks that each
replay gives the record stored for it (a difference is noted on the page). Every episode is in
the page's table; by default at most `DEFAULT_REPLAYS` are replayed, whole comparison groups
(every planner and predictor of one scene, ego and seed) with a collision first, then those of
the lowest score; `named` keys (and their groups) may be asked for instead.
"""

from __future__ import annotations

import json
import logging
import math
import shlex
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from tpp.data.sources import expand_sources
from tpp.eval.pool import process_map
from tpp.eval.resume import (
    EPISODES_FILE,
    SETTINGS_FILE,
    WHERE_IT_RUNS,
    latest_records,
    read_records,
)
from tpp.eval.runner import plan_episodes
from tpp.eval.simulators import EvalConfig, make_episode_planner, open_simulator
from tpp.settings import apply, check_value, leaf_fields
from tpp.sim.protocol import RECORD_FIELDS, Episode, episode_record
from tpp.viz.viewer import (
    INLINE_BYTES,
    ViewerEpisode,
    ViewerPage,
    drive_bounds,
    episode_data,
    map_data,
    write_viewer,
)

DEFAULT_REPLAYS = 16  # episodes replayed by default
REPLAYABLE_SIMULATORS = ("builtin",)
# record fields a replay need not reproduce: the planning time, and what is not a result
NOT_COMPARED = ("plan_ms", "plan_ms_p50", "plan_ms_p99", "error", *RECORD_FIELDS)
RELATIVE_TOLERANCE = 1e-6  # replayed numbers this near the stored ones agree

log = logging.getLogger(__name__)


def config_from_settings(settings: dict) -> tuple[EvalConfig, tuple[str, ...]]:
    """The `EvalConfig` of an evaluation's `settings.json` (`tpp.eval.resume.episode_settings`):
    its settings by dotted name over the defaults (one it lacks keeps its default), and the
    names of those this version of the package no longer has (left out: replays may differ)."""
    known = leaf_fields(EvalConfig)
    values, unknown = {}, []
    for name, value in _flatten(settings):
        if name not in known:
            unknown.append(name)
            continue
        values[name] = None if value is None else check_value(value, known[name][0], name)
    return apply(EvalConfig(), values), tuple(unknown)


def _flatten(settings: dict, prefix: str = ""):
    for name, value in settings.items():
        if isinstance(value, dict):
            yield from _flatten(value, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", value


def read_eval(directory: str | Path) -> tuple[EvalConfig, list[dict], tuple[str, ...]]:
    """The settings and the latest record of every episode of an evaluation directory, and the
    settings it names that this version lacks (`config_from_settings`)."""
    directory = Path(directory)
    episodes_path = directory / EPISODES_FILE
    if not episodes_path.exists():
        raise ValueError(f"{directory}: no {EPISODES_FILE} (write one with tpp eval --out)")
    settings_path = directory / SETTINGS_FILE
    if not settings_path.exists():
        raise ValueError(f"{directory}: no {SETTINGS_FILE}; its episodes cannot be replayed")
    records = latest_records(read_records(episodes_path))
    if not records:
        raise ValueError(f"{episodes_path}: no episode")
    config, unknown = config_from_settings(json.loads(settings_path.read_text()))
    return config, records, unknown


def episode_of(record: dict) -> Episode:
    """The episode a record was made by."""
    return Episode(
        record["source"],
        record["ego"],
        record["planner"],
        record["predictor"],
        int(record["seed"]),
        record.get("sim", "builtin"),
    )


def group_of(record: dict) -> str:
    """The comparison group of a record: its scene, ego, seed and simulator."""
    return f"{record['source']}|{record['ego']}|{record['seed']}|{record.get('sim', 'builtin')}"


def why_not_replayable(record: dict) -> str:
    """Why `record` cannot be replayed ("" when it can)."""
    if "error" in record:
        return "the episode failed: " + str(record["error"]).strip().splitlines()[-1][:200]
    if record.get("sim", "builtin") not in REPLAYABLE_SIMULATORS:
        return f"replay is supported on the builtin simulator only, not {record['sim']}"
    return ""


def badness(record: dict) -> tuple:
    """Sort key: collisions first, then the lowest score (records without one after), the key."""
    score = record.get("score")
    has_score = isinstance(score, int | float) and math.isfinite(score)
    collided = bool(record.get("has_collision", False))
    return (not collided, not has_score, score if has_score else 0.0, record["key"])


def choose_replays(
    records: list[dict], limit: int = DEFAULT_REPLAYS, named: tuple[str, ...] = ()
) -> list[dict]:
    """The records to replay: those `named` (by key) and the rest of their groups; else all
    replayable ones when at most `limit`, else whole groups, worst first (`badness` of a group's
    worst episode), while they fit in `limit` (at least one group)."""
    replayable = [r for r in records if not why_not_replayable(r)]
    by_key = {r["key"]: r for r in records}
    unknown = [key for key in named if key not in by_key]
    if unknown:
        raise ValueError(f"no episode {', '.join(map(repr, unknown))} in this evaluation")
    refused = [
        f"{key}: {why_not_replayable(by_key[key])}"
        for key in named
        if why_not_replayable(by_key[key])
    ]
    if refused:
        raise ValueError("cannot replay " + "; ".join(refused))
    groups: dict[str, list[dict]] = {}
    for record in sorted(replayable, key=badness):
        groups.setdefault(group_of(record), []).append(record)
    if named:
        wanted = {group_of(by_key[key]) for key in named}
        return [r for group, rows in groups.items() if group in wanted for r in rows]
    if len(replayable) <= limit:
        return sorted(replayable, key=badness)
    chosen: list[dict] = []
    for rows in groups.values():  # worst group first (sorted records, insertion order)
        if chosen and len(chosen) + len(rows) > limit:
            continue
        chosen += rows
    return chosen


def record_differences(stored: dict, replayed: dict) -> tuple[str, ...]:
    """The result fields of `stored` that `replayed` does not reproduce, as `name stored ->
    replayed` (numbers within `RELATIVE_TOLERANCE` agree; timings are not compared)."""
    differences = []
    for name, before in stored.items():
        if name in NOT_COMPARED:
            continue
        after = replayed.get(name)
        if _agree(before, after):
            continue
        differences.append(f"{name} {_shown(before)} -> {_shown(after)}")
    return tuple(differences)


def _shown(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else repr(value)


def _agree(before, after) -> bool:
    numbers = (int, float)
    if isinstance(before, numbers) and isinstance(after, numbers) and not isinstance(before, bool):
        return math.isclose(before, after, rel_tol=RELATIVE_TOLERANCE, abs_tol=1e-9) or (
            math.isnan(before) and math.isnan(after)
        )
    return before == after


def replay_episode(args: tuple[Episode, EvalConfig]) -> tuple[dict, dict | None, dict | None]:
    """Simulate one episode with its plans kept: its record, its viewer data and its map (None
    for both when it failed)."""
    episode, config = args
    try:
        simulator = open_simulator(config)
        planner = make_episode_planner(episode, simulator)
        result, metrics = simulator.simulate(episode, planner, keep_plans=True)
    except Exception as error:  # one bad scene must not stop the page
        return episode_record(episode, error=error), None, None
    data = episode_data(result)
    return (
        episode_record(episode, metrics),
        data,
        map_data(result.lane_map, drive_bounds(result)),
    )


def scene_name(source: str) -> str:
    """A short name of a scene source: a file's name, else the source itself."""
    return source if ":" in source.split("?")[0] else Path(source.split("?")[0]).name


def planner_label(record: dict) -> str:
    """`planner (predictor)`, or the planner alone for a simulator's own driver."""
    predictor = record.get("predictor", "")
    return f"{record['planner']} ({predictor})" if predictor else record["planner"]


def build_page(
    title: str,
    records: list[dict],
    replays: list[tuple[dict, dict | None, dict | None]],
    replay_hint: str,
    not_chosen_note: str,
) -> ViewerPage:
    """The page of `records` (every episode's latest stored record, or the fresh ones), with the
    `replays` made for some of them (`replay_episode`'s results, stored records compared)."""
    stored = {r["key"]: r for r in records}
    episodes, maps, notes, failed = [], {}, [], {}
    map_of_group: dict[str, str] = {}
    for index, (record, data, map_item) in enumerate(replays):
        if data is None:
            failed[record["key"]] = why_not_replayable(record)
            continue
        group = group_of(record)
        if group not in map_of_group:
            map_of_group[group] = f"map{len(map_of_group)}"
            maps[map_of_group[group]] = map_item
        mismatch = record_differences(stored.get(record["key"], record), record)
        episodes.append(
            ViewerEpisode(
                id=f"ep{index}",
                key=record["key"],
                planner=planner_label(record),
                group=group,
                map_id=map_of_group[group],
                data=data,
                mismatch=mismatch,
            )
        )
    mismatched = [e for e in episodes if e.mismatch]
    if mismatched:
        notes.append(
            f"{len(mismatched)} of {len(episodes)} replays differ from their stored records "
            "(has the code changed since the evaluation?); each one's differences show when "
            "it is picked."
        )
    replayed = {e.key: e.id for e in episodes}
    rows = []
    for record in sorted(records, key=badness):
        key = record["key"]
        note = (
            why_not_replayable(record)
            or (f"its replay failed: {failed[key]}" if key in failed else "")
            or ("" if key in replayed else not_chosen_note)
        )
        rows.append({
            **{name: value for name, value in record.items() if not isinstance(value, list | dict)},
            "scene": scene_name(record["source"]),
            "replay": "replayed" if key in replayed else "not replayed",
            "ep": replayed.get(key, ""),
            "note": note,
        })  # fmt: skip
    return ViewerPage(title, rows, episodes, maps, notes, replay_hint)


def view_eval(
    directory: str | Path,
    out: str | Path,
    limit: int = DEFAULT_REPLAYS,
    named: tuple[str, ...] = (),
    where: dict | None = None,
    workers: int = 1,
    inline_bytes: int = INLINE_BYTES,
    on_start: Callable[[int], None] | None = None,
    on_result: Callable[[dict], None] | None = None,
) -> dict:
    """Write the viewer page of an evaluation directory at `out`, replaying `choose_replays`'s
    episodes with its settings and `where` (dotted names of `WHERE_IT_RUNS` only, such as
    another device); `on_start` gets the number to replay, `on_result` each replayed record.
    Returns `write_viewer`'s sizes and `replayed`, `episodes`, `mismatched` counts."""
    where = where or {}
    outside = [name for name in where if name not in WHERE_IT_RUNS]
    if outside:
        raise ValueError(f"a replay takes the evaluation's settings, not {', '.join(outside)}")
    config, records, unknown = read_eval(directory)
    config = apply(config, where)
    if unknown:
        log.warning("%s names settings this version lacks: %s", SETTINGS_FILE, ", ".join(unknown))
    chosen = choose_replays(records, limit, named)
    episodes = [episode_of(r) for r in chosen]
    replays = _replay_all(episodes, config, workers, on_start, on_result)
    hint = (
        f"tpp view {shlex.quote(str(directory))} --out {shlex.quote(str(out))} --episode '{{key}}'"
    )
    page = build_page(
        f"tpp view: {directory}",
        records,
        replays,
        hint,
        f"not among the {len(chosen)} replayed (--replay N raises the count)",
    )
    if unknown:
        note = (
            f"{SETTINGS_FILE} names settings this version of tpp lacks ({', '.join(unknown)}): "
            "the episodes were replayed without them and may differ from their records."
        )
        page = replace(page, notes=[note, *page.notes])
    return _write(page, out, inline_bytes)


def view_scenes(
    sources: list[str],
    planners: list[str],
    predictor: str,
    out: str | Path,
    config: EvalConfig | None = None,
    workers: int = 1,
    inline_bytes: int = INLINE_BYTES,
    on_start: Callable[[int], None] | None = None,
    on_result: Callable[[dict], None] | None = None,
) -> dict:
    """Write the viewer page of fresh episodes: every source, planner and seed of `config`
    (builtin simulator), each simulated with its plans kept. Returns as `view_eval` does."""
    config = config or EvalConfig()
    if config.simulator not in REPLAYABLE_SIMULATORS:
        raise ValueError(f"tpp view runs the builtin simulator only, not {config.simulator}")
    episodes = plan_episodes(expand_sources(sources), planners, predictor, False, config.seeds)
    replays = _replay_all(episodes, config, workers, on_start, on_result)
    records = [record for record, _, _ in replays]
    page = build_page(f"tpp view: {', '.join(sources)}", records, replays, "", "")
    return _write(page, out, inline_bytes)


def _replay_all(
    episodes: list,
    config: EvalConfig,
    workers: int,
    on_start: Callable[[int], None] | None,
    on_result: Callable[[dict], None] | None,
) -> list:
    """`replay_episode` of each of `episodes` with `config`, in order, on `workers` processes;
    `on_start` gets their number, `on_result` each replayed record as it comes."""
    if on_start is not None:
        on_start(len(episodes))
    replays = []
    for result in process_map(
        replay_episode, [(e, config) for e in episodes], workers, is_ordered=True
    ):
        replays.append(result)
        if on_result is not None:
            on_result(result[0])
    return replays


def _write(page: ViewerPage, out: str | Path, inline_bytes: int) -> dict:
    sizes = write_viewer(page, out, inline_bytes)
    return {
        **sizes,
        "episodes": len(page.rows),
        "replayed": len(page.episodes),
        "mismatched": sum(1 for e in page.episodes if e.mismatch),
    }
