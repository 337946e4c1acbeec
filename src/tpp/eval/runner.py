"""Closed-loop evaluation: planners x scenes x egos x seeds on one simulator, appended as they
finish, resumable.

Every simulator (`SIMULATORS`: the built-in one, SUMO, highway-env) goes the same way: the
episodes are planned (`plan_episodes`), those already finished in `episodes.jsonl` are skipped
(after `settings.json` is checked), the others run in one pool (`tpp.eval.pool`) and each record
is appended as it finishes; a rerun retries those that failed. `summary.json`, `summary.md` and
the charts summarize per planner (`tpp.eval.report`).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

from tpp.data.logs import candidate_egos
from tpp.data.sources import expand_sources, is_synthetic, load_episode_log
from tpp.eval.pool import episode_results, run_episode
from tpp.eval.report import (
    BAR_CHART_METRICS,
    OPTIONAL_RATES,
    SUMMARY_KEYS,
    markdown_table,
    save_bar_charts,
    summarize,
    write_report,
)
from tpp.eval.resume import (
    EPISODES_FILE,
    SETTINGS_FILE,
    append_records,
    check_settings,
    episode_settings,
    finished_keys,
    latest_records,
    read_records,
)
from tpp.eval.simulators import OWN_DRIVERS, SIMULATORS, EvalConfig, close_simulators
from tpp.registry import LEARNED_NAMES, PREDICTOR_NAMES
from tpp.sim.protocol import Episode

__all__ = [
    "BAR_CHART_METRICS",
    "OPTIONAL_RATES",
    "SETTINGS_FILE",
    "SIMULATORS",
    "SUMMARY_KEYS",
    "Episode",
    "EvalConfig",
    "check_settings",
    "episode_settings",
    "evaluate",
    "latest_records",
    "markdown_table",
    "plan_episodes",
    "read_records",
    "run_episode",
    "save_bar_charts",
    "summarize",
]

log = logging.getLogger(__name__)


def plan_episodes(
    sources: list[str],
    planners: list[str],
    predictor: str,
    all_egos: bool,
    seeds: tuple[int, ...] = (0,),
    sim: str = "builtin",
) -> list[Episode]:
    """Every episode of an evaluation: per source, each ego (the logged one, and with `all_egos`
    every other candidate track), seed and planner. A simulator's own driver takes no predictor."""
    episodes = []
    for source in sources:
        egos = [""]
        if all_egos and not is_synthetic(source) and sim != "highway":
            scene_log = load_episode_log(source)
            egos += [
                scene_log.ids[i] for i in candidate_egos(scene_log) if i != scene_log.ego_index
            ]
        episodes += [
            Episode(source, ego, planner, _predictor_of(planner, predictor, sim), seed, sim)
            for ego in egos
            for seed in seeds
            for planner in planners
        ]
    return episodes


BATCH = 8  # episodes stepped side by side by default where the predictor batches


def default_batch(predictor: str) -> int:
    """`BATCH` for a deterministic learned predictor (a shipped one, or a checkpoint), whose
    predictions batch over episodes at no change to any episode (on one CPU core 32 learned
    contingency episodes ran in 53 s at 4 a batch, 42 s at 8, 44 s at 16; `docs/speed.md`); else
    1. The Gaussian one would draw its samples from one generator in the batch's order, so its
    episodes run one at a time, each with its own."""
    is_learned = predictor in LEARNED_NAMES or (
        predictor not in PREDICTOR_NAMES and Path(predictor).is_file()
    )
    return BATCH if is_learned and predictor != "learned-gaussian" else 1


def _predictor_of(planner: str, predictor: str, sim: str) -> str:
    return "" if planner in OWN_DRIVERS.get(sim, ()) else predictor


def evaluate(
    sources: list[str],
    planners: list[str],
    predictor: str,
    out_dir: str | os.PathLike,
    config: EvalConfig | None = None,
    workers: int = 1,
    ray_address: str | None = None,
    on_result: Callable[[dict], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
    batch: int | None = None,
) -> dict[str, dict]:
    """Run every episode not yet in `out_dir/episodes.jsonl`, append each as it finishes, then
    write `summary.json`, `summary.md` and a bar chart per metric. Returns the summary.

    `sources`: scene sources, or highway-env ids for `config.simulator == "highway"`; `on_start`
    is called with the number of episodes to run and of those already done, `on_result` with every
    record as it is appended. `batch`: episodes each worker steps side by side
    (`tpp.eval.pool.run_episode_batch`; a learned predictor predicts for them in one batch);
    None: `default_batch(predictor)`."""
    config = config or EvalConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    episodes_path = out / EPISODES_FILE
    check_settings(out, config)
    done = finished_keys(episodes_path)
    if config.simulator != "highway":
        sources = expand_sources(sources)
    episodes = plan_episodes(
        sources, planners, predictor, config.all_egos, config.seeds, config.simulator
    )
    todo = [e for e in episodes if e.key not in done]
    log.info("%d episodes, %d already done", len(episodes), len(episodes) - len(todo))
    if on_start is not None:
        on_start(len(todo), len(episodes) - len(todo))
    batch = default_batch(predictor) if batch is None else batch
    start, ran = time.perf_counter(), 0
    try:
        for record in append_records(
            episodes_path,
            episode_results(todo, config, workers, ray_address, batch),
        ):
            ran += 1
            if on_result is not None:
                on_result(record)
    finally:
        close_simulators()
    wanted = {e.key for e in episodes}
    records = [r for r in latest_records(read_records(episodes_path)) if r["key"] in wanted]
    summary = summarize(records)
    run = throughput(ran, time.perf_counter() - start, workers, batch)
    write_report(out, summary, records, predictor, config.simulator, run)
    return summary


def throughput(episodes: int, wall_s: float, workers: int, batch: int = 1) -> dict:
    """This run's pace: `{"episodes", "wall_s", "workers", "batch", "episodes_per_minute"}`
    (None when no episode ran)."""
    rate = 60.0 * episodes / wall_s if episodes and wall_s > 0 else None
    return {
        "episodes": episodes,
        "wall_s": wall_s,
        "workers": workers,
        "batch": batch,
        "episodes_per_minute": rate,
    }
