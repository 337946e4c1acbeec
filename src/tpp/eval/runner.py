"""Closed-loop evaluation: planners x scenes x egos, appended as they finish, resumable.

Every finished episode is one line of `episodes.jsonl` (written and flushed at once); a rerun
skips the episodes already there and retries those that failed. `summary.json` aggregates per
planner: collision and off-road rates in percent of simulated steps, mean coverage and progress,
planning time percentiles.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from tpp.config import PlannerConfig
from tpp.data.sources import expand_sources, is_synthetic, load_episode_log
from tpp.sim.closed_loop import SimConfig

log = logging.getLogger(__name__)

SUMMARY_KEYS = (
    "collision_rate",
    "offroad_rate",
    "coverage",
    "progress_m",
    "episodes",
    "plan_ms_p50",
    "plan_ms_p99",
)
SIMULATORS = ("builtin", "sumo")  # tpp.sim.closed_loop, or commonroad-sumo (CommonRoad scenes)
# figures only some simulators give (the drivability checker's judgement of SUMO episodes)
OPTIONAL_RATES = {"dc_collision_rate": "dc collision %", "dc_offroad_rate": "dc off-road %"}


@dataclass(frozen=True)
class Episode:
    """One episode to run: a scene source, which track is the ego ("" = the logged ego), a planner,
    a predictor, and the seed of the agents spawned around the ego."""

    source: str
    ego: str
    planner: str
    predictor: str
    seed: int = 0
    sim: str = "builtin"

    @property
    def key(self) -> str:
        key = f"{self.source}|{self.ego}|{self.planner}|{self.predictor}|{self.seed}"
        return key if self.sim == "builtin" else f"{key}|{self.sim}"


@dataclass(frozen=True)
class EvalConfig:
    sim: SimConfig = field(default_factory=SimConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    all_egos: bool = False  # also run every other long, moving vehicle track as the ego
    seeds: tuple[int, ...] = (0,)  # one episode per spawning seed (each ego, each planner)
    simulator: str = "builtin"  # one of SIMULATORS

    def __post_init__(self) -> None:
        if self.simulator not in SIMULATORS:
            raise ValueError(
                f"EvalConfig.simulator must be one of {SIMULATORS}, got {self.simulator!r}"
            )


def plan_episodes(
    sources: list[str],
    planners: list[str],
    predictor: str,
    all_egos: bool,
    seeds: tuple[int, ...] = (0,),
    sim: str = "builtin",
) -> list[Episode]:
    episodes = []
    for source in sources:
        egos = [""]
        if all_egos and not is_synthetic(source):
            from tpp.data.logs import candidate_egos

            scene_log = load_episode_log(source)
            egos += [
                scene_log.ids[i] for i in candidate_egos(scene_log) if i != scene_log.ego_index
            ]
        episodes += [
            Episode(source, ego, planner, predictor, seed, sim)
            for ego in egos
            for seed in seeds
            for planner in planners
        ]
    return episodes


def run_episode(episode: Episode, config: EvalConfig) -> dict:
    """Simulate one episode; returns its JSON record (metrics, or the error that stopped it)."""
    from tpp.metrics.rollout import episode_metrics
    from tpp.registry import make_planner
    from tpp.sim.closed_loop import Simulation, rollout

    record = {"key": episode.key, **asdict(episode)}
    if episode.sim == "sumo":
        return _run_sumo_episode(episode, config, record)
    try:
        scene_log = load_episode_log(episode.source, episode.ego)
        simulation = Simulation.create(scene_log, replace(config.sim, seed=episode.seed))
        planner = make_planner(episode.planner, episode.predictor, config.planner)
        result = rollout(simulation, planner)
        record.update(episode_metrics(result))
        record["plan_ms"] = np.round(result.plan_ms, 3).tolist()
    except Exception as error:  # one bad scene must not stop the evaluation
        log.warning("episode %s failed: %s", episode.key, error)
        record["error"] = f"{type(error).__name__}: {error}"
    return record


def _run_sumo_episode(episode: Episode, config: EvalConfig, record: dict) -> dict:
    """`run_episode` in commonroad-sumo: the same metrics, plus the drivability checker's
    judgement and how many recorded vehicles SUMO took in."""
    from tpp.metrics.rollout import episode_metrics
    from tpp.registry import make_planner

    try:
        from tpp.integrations.commonroad_sumo import (
            drivability_judgement,
            episode_config,
            run_sumo_episode,
        )

        if episode.ego:
            raise ValueError("--sim sumo drives the planning problem's ego only (no --ego)")
        sumo_config = episode_config(replace(config.sim, seed=episode.seed))
        planner = make_planner(episode.planner, episode.predictor, config.planner)
        result = run_sumo_episode(episode.source, planner, sumo_config)
        record.update(episode_metrics(result.rollout))
        record.update(drivability_judgement(result.rollout, episode.source))
        record["recorded_agents"] = result.recorded_agents
        record["simulated_agents"] = result.simulated_agents
        record["has_traffic_lights"] = result.has_traffic_lights
        record["plan_ms"] = np.round(result.rollout.plan_ms, 3).tolist()
    except Exception as error:  # a bad scene or a dead SUMO must not stop the evaluation
        log.warning("episode %s failed: %s", episode.key, error)
        record["error"] = f"{type(error).__name__}: {error}"
    return record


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


def summarize(records: list[dict]) -> dict[str, dict]:
    """Per planner: the summary keys of DESIGN section 4, over the episodes without errors."""
    by_planner: dict[str, list[dict]] = {}
    for record in records:
        if "error" not in record:
            by_planner.setdefault(record["planner"], []).append(record)
    summary = {}
    for planner, rows in by_planner.items():
        steps = np.array([r["steps"] for r in rows], dtype=float)
        plan_ms = np.concatenate(
            [np.asarray(r["plan_ms"], dtype=float) for r in rows] or [np.zeros(1)]
        )
        summary[planner] = {
            "collision_rate": float(np.average([r["collision_rate"] for r in rows], weights=steps)),
            "offroad_rate": float(np.average([r["offroad_rate"] for r in rows], weights=steps)),
            "coverage": float(np.mean([r["coverage"] for r in rows])),
            "progress_m": float(np.mean([r["progress_m"] for r in rows])),
            "episodes": len(rows),
            "episodes_with_collision": int(sum(r["has_collision"] for r in rows)),
            "episodes_with_offroad": int(sum(r["has_offroad"] for r in rows)),
            "mean_speed": float(np.mean([r["mean_speed"] for r in rows])),
            "jerk_rms": float(np.mean([r["jerk_rms"] for r in rows])),
            "lat_accel_rms": float(np.mean([r["lat_accel_rms"] for r in rows])),
            "plan_ms_p50": float(np.percentile(plan_ms, 50)),
            "plan_ms_p99": float(np.percentile(plan_ms, 99)),
        }
        for key in (*OPTIONAL_RATES, "close_rate"):
            if all(key in r for r in rows):
                summary[planner][key] = float(np.average([r[key] for r in rows], weights=steps))
        if all("min_clearance_m" in r for r in rows):  # episodes measured before it lack it
            summary[planner]["min_clearance_m"] = float(
                np.mean([r["min_clearance_m"] for r in rows])
            )
    return summary


def markdown_table(summary: dict[str, dict]) -> str:
    """The summary as a Markdown table; the drivability checker's rates as two more columns when
    every planner has them (SUMO episodes)."""
    extra = [k for k in OPTIONAL_RATES if summary and all(k in row for row in summary.values())]
    columns = (*SUMMARY_KEYS, *extra)
    lines = [
        "| planner | collision % | off-road % | coverage | progress [m] | episodes | plan p50 [ms] | plan p99 [ms] |"
        + "".join(f" {OPTIONAL_RATES[k]} |" for k in extra),
        "|---|---|---|---|---|---|---|---|" + "---|" * len(extra),
    ]
    for planner, row in summary.items():
        cells = [f"{row[c]:.0f}" if c == "episodes" else f"{row[c]:.2f}" for c in columns]
        lines.append(f"| {planner} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _results(
    todo: list[Episode], config: EvalConfig, workers: int, ray_address: str | None
) -> Iterator[dict]:
    if ray_address:
        yield from _ray_results(todo, config, ray_address)
    elif workers > 1:
        import multiprocessing

        context = multiprocessing.get_context("spawn")
        with context.Pool(workers) as pool:
            yield from pool.imap_unordered(_run_packed, [(e, config) for e in todo])
    else:
        for episode in todo:
            yield run_episode(episode, config)


def _run_packed(args: tuple[Episode, EvalConfig]) -> dict:
    return run_episode(*args)


def _ray_results(todo: list[Episode], config: EvalConfig, address: str) -> Iterator[dict]:
    """Run the episodes as Ray tasks (one CPU each), yielding records as they finish.

    `address` as `ray.init` takes it: "local" starts a new instance on this machine (even when
    `RAY_ADDRESS` is set or a `ray start` cluster runs here), "auto" joins the cluster `RAY_ADDRESS`
    or `ray start` names (ConnectionError when there is none), "HOST:PORT" or "ray://HOST:PORT" a
    given one (a plain HOST:PORT that does not accept a connection within 10 s raises
    ConnectionError instead of Ray's minutes of retries). A Ray already initialised in this process
    is used as it is and left running; one started here is shut down at the end. The cluster's
    workers must import `tpp` and read scene files at the same paths. A task lost with its worker
    (crash, out of memory) becomes an error record, so a rerun retries it.
    """
    try:
        import ray
    except ImportError as error:
        raise ImportError("--ray needs Ray: pip install 'tpp[ray]'") from error
    is_started_here = not ray.is_initialized()
    if is_started_here:
        host, _, port = address.rpartition(":")
        if host and port.isdigit() and "://" not in address:
            import socket

            try:
                socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()
            except OSError as error:
                raise ConnectionError(
                    f"no Ray cluster answers at {address} ({error}); start one with "
                    "`ray start --head` or use --ray local"
                ) from error
        ray.init(address=address, log_to_driver=False)
    pending: list = []
    try:
        remote = ray.remote(run_episode)
        shared_config = ray.put(config)
        episode_of = {remote.remote(episode, shared_config): episode for episode in todo}
        pending = list(episode_of)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                record = ray.get(done[0])
            except ray.exceptions.RayError as error:
                episode = episode_of[done[0]]
                log.warning("episode %s lost on Ray: %s", episode.key, error)
                message = str(error).strip().splitlines()
                record = {
                    "key": episode.key,
                    **asdict(episode),
                    "error": f"{type(error).__name__}: {message[0] if message else ''}",
                }
            yield record
    finally:
        for ref in pending:  # left when the caller stops early
            ray.cancel(ref)
        if is_started_here:
            ray.shutdown()


def evaluate(
    sources: list[str],
    planners: list[str],
    predictor: str,
    out_dir: str | os.PathLike,
    config: EvalConfig | None = None,
    workers: int = 1,
    ray_address: str | None = None,
    on_result: Callable[[dict], None] | None = None,
) -> dict[str, dict]:
    """Run every episode not yet in `out_dir/episodes.jsonl`, append each as it finishes, then
    write `summary.json`, `summary.md` and a bar chart per metric. Returns the summary."""
    from tpp.io import write_json

    config = config or EvalConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    episodes_path = out / "episodes.jsonl"
    check_settings(out, config)
    done = {r["key"] for r in read_records(episodes_path) if "error" not in r}
    episodes = plan_episodes(
        expand_sources(sources),
        planners,
        predictor,
        config.all_egos,
        config.seeds,
        config.simulator,
    )
    todo = [e for e in episodes if e.key not in done]
    log.info("%d episodes, %d already done", len(episodes), len(episodes) - len(todo))
    with open(episodes_path, "a") as handle:
        for record in _results(todo, config, workers, ray_address):
            handle.write(json.dumps(record) + "\n")
            handle.flush()
            os.fsync(handle.fileno())
            if on_result is not None:
                on_result(record)
    wanted = {e.key for e in episodes}
    records = [r for r in latest_records(read_records(episodes_path)) if r["key"] in wanted]
    summary = summarize(records)
    failures = [{"key": r["key"], "error": r["error"]} for r in records if "error" in r]
    write_json(
        out / "summary.json",
        {
            "planners": summary,
            "predictor": predictor,
            "simulator": config.simulator,
            "failures": failures,
        },
    )
    from tpp.io import atomic_path

    with atomic_path(out / "summary.md") as tmp:
        Path(tmp).write_text(markdown_table(summary))
    if summary:
        save_bar_charts(summary, out)
    return summary


SETTINGS_FILE = "settings.json"


def episode_settings(config: EvalConfig) -> dict:
    """What an episode's result depends on beyond its key (source, ego, planner, predictor, seed,
    simulator): the simulation and planner settings, as JSON values."""
    sim = asdict(config.sim)
    for name in ("seed", "keep_plans"):  # the seed is each episode's; plans are not recorded
        sim.pop(name)
    return json.loads(json.dumps({"sim": sim, "planner": asdict(config.planner)}))


def check_settings(out: Path, config: EvalConfig) -> None:
    """Refuse to resume `out` with other settings than its episodes were run with (their keys
    would match and the results mix); record the settings on the first run. More seeds, planners
    or egos may be added to a directory: each is a key of its own."""
    from tpp.io import write_json

    path = out / SETTINGS_FILE
    settings = episode_settings(config)
    if not path.exists():
        if (out / "episodes.jsonl").exists():
            log.warning("%s: no %s; its episodes' settings cannot be checked", out, SETTINGS_FILE)
        write_json(path, settings)
        return
    recorded = json.loads(path.read_text())
    changed = [
        f"{name} {before!r} -> {after!r}"
        for name, before, after in _differences(recorded, settings, episode_settings(EvalConfig()))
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


def latest_records(records: list[dict]) -> list[dict]:
    """One record per episode: a success beats an error, a later line beats an earlier one."""
    best: dict[str, dict] = {}
    for record in records:
        previous = best.get(record["key"])
        if previous is None or "error" in previous or "error" not in record:
            best[record["key"]] = record
    return list(best.values())


BAR_CHART_METRICS = ("collision_rate", "offroad_rate", "coverage", "progress_m", "plan_ms_p50")


def save_bar_charts(summary: dict[str, dict], out: Path) -> None:
    """One bar chart per metric (`bar_<metric>.png`, planners side by side) and all of them in
    one figure (`metrics.png`)."""
    from tpp.io import atomic_path
    from tpp.viz.plot import pyplot

    plt = pyplot()
    planners = list(summary)
    colors = ["tab:red", "tab:blue", "tab:green", "tab:orange"] * len(planners)

    def bars(ax, metric: str) -> None:
        ax.bar(planners, [summary[p][metric] for p in planners], color=colors[: len(planners)])
        ax.set_title(metric)

    figures = {"metrics.png": plt.subplots(1, len(BAR_CHART_METRICS), figsize=(16, 3), dpi=100)}
    for ax, metric in zip(figures["metrics.png"][1], BAR_CHART_METRICS):
        bars(ax, metric)
    for metric in BAR_CHART_METRICS:
        figures[f"bar_{metric}.png"] = plt.subplots(figsize=(4, 3), dpi=100)
        bars(figures[f"bar_{metric}.png"][1], metric)
    for name, (fig, _) in figures.items():
        fig.tight_layout()
        with atomic_path(out / name) as tmp:
            fig.savefig(tmp, format="png")
        plt.close(fig)
