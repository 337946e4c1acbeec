"""`tpp experiment paper`: the paper's experiments on the data at hand, as one Markdown report.

- Table II: open-loop prediction (minADE, minFDE, meanADE, meanFDE over 2 s) of every predictor on
  the validation scenes of each dataset (`tpp.learning.predict_eval.evaluate_windows`).
- Table III: closed loop, TPP / NCR / NCG / NCE x every closed-loop predictor, per dataset
  (`tpp.eval.runner.evaluate`: reactive agents with spawning, replanning every 0.2 s).
- Table IV: ego-conditioning on and off: the learned model on counterfactual windows (open loop)
  and TPP driving with it in closed loop.
- Table V: runtime of each component at the standard size (`tpp.bench`), ours next to the paper's.

Every piece is resumable: a prediction table that exists is read back, the closed-loop runs append
to their `episodes.jsonl` and skip what is done, so a rerun after a crash (or with more predictors)
only computes what is missing. `quick=True` runs a small version on a synthetic scene (seconds),
which the tests use.
"""

from __future__ import annotations

import json
import logging
import shlex
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tpp.bench import predictor_ms, run_benchmarks
from tpp.config import PlannerConfig, PredictorConfig
from tpp.data.sources import expand_sources
from tpp.eval.report import current_commit, version_line
from tpp.eval.runner import (
    SUMMARY_KEYS,
    EvalConfig,
    evaluate,
    latest_records,
    plan_episodes,
    read_records,
)
from tpp.io import DEFAULT_DATA_DIR, atomic_path, write_json
from tpp.metrics.stats import paired_difference
from tpp.registry import make_predictor
from tpp.sim.closed_loop import SimConfig
from tpp.viz.plot import pyplot

log = logging.getLogger(__name__)

# dataset label -> (folder under the data directory, every qualifying vehicle as an ego, seconds)
DATASETS = {
    "nuScenes-mini": ("nuscenes_mini", True, 15.0),
    "NGSIM": ("commonroad_ngsim", False, 8.0),
}
PLANNERS = ("tpp", "ncr", "ncg", "nce")
# TPP minus each baseline (the last two only where the episodes have them)
PAIRED_METRICS = ("collision_rate", "offroad_rate", "progress_m", "close_rate", "min_clearance_m")
PREDICTION_METRICS = ("minADE", "minFDE", "meanADE", "meanFDE")
# The paper's figures that DESIGN sections 6 and 7 quote (BITS on 100 nuScenes scenes; RTX 3090).
PAPER_CLOSED_LOOP = {
    "tpp": "crash 0.46–1.02 %, off-road 0.10–0.64 %, coverage 164–174",
    "ncr": "crash 0.80–1.34 %",
    "ncg": "crash 1.23–2.52 %",
}
PAPER_RUNTIME_MS = {
    "sample_ms": "30",
    "solve_ms": "11",
    "predict_ms": "150–5000 (ego-conditioned prediction)",
}


@dataclass(frozen=True)
class ExperimentConfig:
    """What to run. `ngsim_scenes`: how many NGSIM files the closed loop drives (spread evenly
    over the sorted files; 0: all). `quick`: a small synthetic version (see the module docstring)."""

    data: str = DEFAULT_DATA_DIR
    prediction_predictors: tuple[str, ...] = (
        "cv",
        "kinematic",
        "reactive",
        "learned",
        "learned-gaussian",
        "raster",
        "predictionnet",
    )
    # the paper's kinds of predictor: its kinematic model and learned ones (add `reactive` by name)
    closed_loop_predictors: tuple[str, ...] = (
        "kinematic",
        "learned",
        "learned-gaussian",
        "raster",
        "predictionnet",
    )
    conditioning_predictor: str = "learned"
    planners: tuple[str, ...] = PLANNERS
    ngsim_scenes: int = 12
    all_egos: bool = (
        False  # nuScenes: also drive every other qualifying vehicle (many more episodes)
    )
    seeds: tuple[int, ...] = (0,)
    spawn: int = 4  # extra reactive agents spawned around the ego (as `tpp eval`)
    replan_interval: float = 0.2  # [s], the paper's
    counterfactual_per_log: int = 10
    bench_repeats: int = 20
    workers: int = 1
    quick: bool = False
    datasets: dict = field(default_factory=lambda: dict(DATASETS))


QUICK = dict(
    prediction_predictors=("cv", "kinematic"),
    closed_loop_predictors=("kinematic",),
    conditioning_predictor="reactive",
    planners=("tpp", "ncr"),
    counterfactual_per_log=2,
    bench_repeats=2,
)
QUICK_SCENE = "synthetic:merge?seed=0"
QUICK_DURATION = 2.0


def quick_config(**overrides) -> ExperimentConfig:
    return ExperimentConfig(**{**QUICK, **overrides, "quick": True})


# ---------------------------------------------------------------------------------------------
# Sources


def prediction_sources(config: ExperimentConfig, folder: str) -> list[str]:
    """The validation logs of one dataset (the quick run: the synthetic scene)."""
    from tpp.learning.predict_eval import expand_eval_sources

    if config.quick:
        return [QUICK_SCENE]
    return expand_eval_sources([str(Path(config.data) / folder)], "val")


def closed_loop_sources(config: ExperimentConfig, folder: str) -> list[str]:
    """The scenes one dataset drives: all of it, or `ngsim_scenes` NGSIM files spread evenly."""

    if config.quick:
        return [QUICK_SCENE]
    sources = sorted(expand_sources([str(Path(config.data) / folder)]))
    if not sources:
        raise ValueError(f"no scenes under {Path(config.data) / folder}")
    if folder == "commonroad_ngsim" and 0 < config.ngsim_scenes < len(sources):
        step = len(sources) / config.ngsim_scenes
        sources = [sources[int(i * step)] for i in range(config.ngsim_scenes)]
    return sources


def closed_loop_scenes(config: ExperimentConfig) -> dict[str, list[str]]:
    """`{dataset: the scenes its closed loop drives}` (`closed_loop_sources`)."""
    return {
        dataset: closed_loop_sources(config, folder)
        for dataset, (folder, _, _) in _datasets(config).items()
    }


def _datasets(config: ExperimentConfig) -> dict[str, tuple[str, bool, float]]:
    if config.quick:
        return {"synthetic": ("synthetic", False, QUICK_DURATION)}
    return config.datasets


# ---------------------------------------------------------------------------------------------
# The experiments (each writes its results under `out` and reads them back on a rerun)


def _cached_json(path: Path, compute: Callable[[], dict]) -> dict:
    if path.is_file():
        return json.loads(path.read_text())
    result = compute()
    write_json(path, result)
    return result


def prediction_table(config: ExperimentConfig, out: Path) -> dict[str, dict[str, dict]]:
    """Table II: `{dataset: {predictor: metrics}}` on the validation scenes."""
    from tpp.learning.predict_eval import evaluate_windows

    table: dict[str, dict[str, dict]] = {}
    for dataset, (folder, _, _) in _datasets(config).items():
        sources = prediction_sources(config, folder)
        for name in config.prediction_predictors:

            def compute(name=name, sources=sources) -> dict:
                predictor = make_predictor(name, PredictorConfig())
                return evaluate_windows(predictor, sources, progress=True)

            path = out / "prediction" / f"{folder}_{_slug(name)}.json"
            table.setdefault(dataset, {})[name] = _cached_json(path, compute)
    return table


def closed_loop_table(
    config: ExperimentConfig,
    out: Path,
    predictors: tuple[str, ...],
    planners: tuple[str, ...],
    is_ego_conditioned: bool = True,
) -> dict[str, dict[str, dict]]:
    """Table III (and the closed-loop half of IV): `{dataset: {predictor: {planner: summary}}}`."""

    planner_config = PlannerConfig(predictor=PredictorConfig(is_ego_conditioned=is_ego_conditioned))
    suffix = "" if is_ego_conditioned else "_unconditioned"
    table: dict[str, dict[str, dict]] = {}
    for dataset, (folder, all_egos, duration) in _datasets(config).items():
        sources = closed_loop_sources(config, folder)
        eval_config = EvalConfig(
            sim=SimConfig(
                duration=duration, replan_interval=config.replan_interval, spawn=config.spawn
            ),
            planner=planner_config,
            all_egos=all_egos and config.all_egos,
            seeds=config.seeds,
        )
        for name in predictors:
            run_dir = _run_dir(out, folder, name, suffix)
            with tqdm(desc=f"{dataset} {name}{suffix}", unit="ep", leave=False) as bar:

                def start(todo: int, done: int, bar=bar) -> None:
                    bar.total = todo
                    bar.refresh()

                summary = evaluate(
                    sources,
                    list(planners),
                    name,
                    run_dir,
                    eval_config,
                    workers=config.workers,
                    on_result=lambda record, bar=bar: bar.update(1),
                    on_start=start,
                )
            table.setdefault(dataset, {})[name] = summary
    return table


def _run_dir(out: Path, folder: str, predictor: str, suffix: str = "") -> Path:
    return out / "closed_loop" / f"{folder}_{_slug(predictor)}{suffix}"


def paired_table(config: ExperimentConfig, out: Path) -> dict[str, dict[str, dict]]:
    """TPP minus each baseline, per (dataset, predictor) of Table III, over the same episodes:
    `{dataset: {predictor: {baseline: {metric: tpp.eval.runner.paired_difference}}}}`."""

    table: dict[str, dict[str, dict]] = {}
    for dataset, (folder, all_egos, _) in _datasets(config).items():
        sources = closed_loop_sources(config, folder)
        for name in config.closed_loop_predictors:
            episodes = plan_episodes(
                sources, list(config.planners), name, all_egos and config.all_egos, config.seeds
            )
            wanted = {episode.key for episode in episodes}  # the run dir may hold more
            records = latest_records(read_records(_run_dir(out, folder, name) / "episodes.jsonl"))
            records = [record for record in records if record["key"] in wanted]
            table.setdefault(dataset, {})[name] = tpp_against_baselines(records, config.planners)
    return table


def tpp_against_baselines(records: list[dict], planners) -> dict[str, dict[str, dict]]:
    """`{baseline: {metric: tpp.eval.runner.paired_difference}}`: TPP minus every other planner
    of `planners` in collision and off-road rate and in progress, over the episodes of
    `records`."""

    done = [r for r in records if "error" not in r]
    metrics = [m for m in PAIRED_METRICS if all(m in r for r in done)]
    return {
        baseline: {
            metric: paired_difference(records, "tpp", baseline, metric) for metric in metrics
        }
        for baseline in planners
        if baseline != "tpp"
    }


def conditioning_table(config: ExperimentConfig, out: Path) -> dict:
    """Table IV: open loop on counterfactual windows and TPP in closed loop, with and without
    ego-conditioning, for `config.conditioning_predictor`."""
    from tpp.learning.predict_eval import counterfactual_comparison

    name = config.conditioning_predictor
    sources = [
        source
        for folder, _, _ in _datasets(config).values()
        for source in prediction_sources(config, folder)
    ]

    def make(is_conditioned: bool):
        return make_predictor(name, PredictorConfig(is_ego_conditioned=is_conditioned))

    def compute() -> dict:
        return counterfactual_comparison(
            make, sources, per_log=config.counterfactual_per_log, progress=True
        )

    open_loop = _cached_json(out / "prediction" / f"counterfactual_{_slug(name)}.json", compute)
    closed = {
        "conditioned": closed_loop_table(config, out, (name,), ("tpp",)),
        "unconditioned": closed_loop_table(config, out, (name,), ("tpp",), False),
    }
    return {"predictor": name, "open_loop": open_loop, "closed_loop": closed}


def runtime_table(config: ExperimentConfig, out: Path) -> dict[str, float]:
    """Table V: `tpp bench` figures plus the prediction time of each closed-loop predictor."""

    def compute() -> dict:
        results = run_benchmarks(repeats=config.bench_repeats)
        for name, ms in predictor_ms(config.closed_loop_predictors, config.bench_repeats).items():
            results[f"predict_{_slug(name)}_ms"] = ms
        return results

    return _cached_json(out / "bench.json", compute)


def run_paper(config: ExperimentConfig, out: str | Path) -> Path:
    """All four tables, then `out/report.md` with plots. Returns the report's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    steps = ["Table II", "Table III", "Table IV", "Table V"]
    results: dict = {}
    with tqdm(steps, desc="experiment paper", unit="table") as bar:
        for step in bar:
            bar.set_postfix_str(step)
            if step == "Table II":
                results["prediction"] = prediction_table(config, out)
            elif step == "Table III":
                results["closed_loop"] = closed_loop_table(
                    config, out, config.closed_loop_predictors, config.planners
                )
                results["paired"] = paired_table(config, out)
            elif step == "Table IV":
                results["conditioning"] = conditioning_table(config, out)
            else:
                results["runtime"] = runtime_table(config, out)

    scenes = closed_loop_scenes(config)
    save_closed_loop_chart(results["closed_loop"], out / "table3_collision.png", config, scenes)
    report = out / "report.md"
    with atomic_path(report) as tmp:
        Path(tmp).write_text(render_report(results, config, scenes))
    return report


# ---------------------------------------------------------------------------------------------
# The report


def _slug(name: str) -> str:
    return Path(name).stem if Path(name).suffix else name.replace("/", "_")


def _cells(values: list[str]) -> str:
    return "| " + " | ".join(values) + " |"


def prediction_markdown(table: dict[str, dict[str, dict]]) -> str:
    lines = [
        _cells(
            ["data", "predictor", *PREDICTION_METRICS, "ratio to cv (minADE / minFDE)", "samples"]
        ),
        _cells(["---"] * (len(PREDICTION_METRICS) + 4)),
    ]
    for dataset, rows in table.items():
        cv = rows.get("cv")
        for name, result in rows.items():
            ratio = "–"
            if cv is not None and cv["minADE"] > 0 and cv["minFDE"] > 0:
                ratio = (
                    f"{result['minADE'] / cv['minADE']:.2f} / {result['minFDE'] / cv['minFDE']:.2f}"
                )
            metrics = [f"{result[m]:.3f}" for m in PREDICTION_METRICS]
            lines.append(_cells([dataset, name, *metrics, ratio, str(result["num_samples"])]))
    return "\n".join(lines)


def _summary_cells(row: dict, with_plan_time: bool) -> list[str]:
    """A `tpp eval` summary row's figures (`tpp.eval.runner.SUMMARY_KEYS` up to the plan time)."""

    last = "plan_ms_p50" if with_plan_time else "episodes"
    columns = SUMMARY_KEYS[: SUMMARY_KEYS.index(last) + 1]
    return [f"{row[c]:.0f}" if c == "episodes" else f"{row[c]:.2f}" for c in columns]


def closed_loop_markdown(table: dict[str, dict[str, dict]]) -> str:
    header = ["collision %", "off-road %", "coverage", "progress [m]", "episodes", "plan p50 [ms]"]
    lines = [
        _cells(["data", "predictor", "planner", *header]),
        _cells(["---"] * (len(header) + 3)),
    ]
    for dataset, by_predictor in table.items():
        for predictor, summary in by_predictor.items():
            for planner, row in summary.items():
                cells = _summary_cells(row, with_plan_time=True)
                lines.append(_cells([dataset, predictor, planner, *cells]))
    return "\n".join(lines)


def closed_loop_verdicts(paired: dict[str, dict[str, dict]]) -> str:
    """TPP minus each baseline with its 95 % bootstrap interval over the paired episodes, as a
    table; a bold entry is one whose interval excludes zero. The progress column shows where
    every entry has it (results paired before it was measured have not)."""
    entries = [
        metrics
        for by_predictor in paired.values()
        for by_baseline in by_predictor.values()
        for metrics in by_baseline.values()
    ]
    names = [m for m in PAIRED_METRICS if all(m in e for e in entries)]
    headers = {
        "collision_rate": "Δ collision % [95 % CI]",
        "offroad_rate": "Δ off-road % [95 % CI]",
        "progress_m": "Δ progress [m] [95 % CI]",
        "close_rate": "Δ close calls % [95 % CI]",
        "min_clearance_m": "Δ least gap [m] [95 % CI]",
    }
    lines = [
        _cells(["data", "predictor", "baseline", *(headers[m] for m in names), "pairs"]),
        _cells(["---"] * (len(names) + 4)),
    ]
    for dataset, by_predictor in paired.items():
        for predictor, by_baseline in by_predictor.items():
            for baseline, metrics in by_baseline.items():
                cells = [_interval(metrics[m]) for m in names]
                pairs = str(metrics["collision_rate"]["pairs"])
                lines.append(_cells([dataset, predictor, baseline.upper(), *cells, pairs]))
    return "\n".join(lines)


def _interval(result: dict[str, float]) -> str:
    text = f"{result['difference']:+.2f} [{result['low']:+.2f}, {result['high']:+.2f}]"
    is_clear = result["pairs"] and (result["low"] > 0 or result["high"] < 0)
    return f"**{text}**" if is_clear else text


def conditioning_markdown(result: dict) -> str:
    open_loop = result["open_loop"]
    lines = [
        f"Open loop, `{result['predictor']}` on counterfactual windows (moving vehicles):\n",
        _cells(["variant", *PREDICTION_METRICS, "ego collisions [% agent-windows]", "samples"]),
        _cells(["---"] * (len(PREDICTION_METRICS) + 3)),
    ]
    rows = [(variant, open_loop[variant]) for variant in ("conditioned", "unconditioned")]
    rows += [
        (f"{variant}, ego-affected", row["ego_affected"])
        for variant, row in list(rows)
        if "ego_affected" in row  # tables computed before it lack it
    ]
    for variant, row in rows:
        metrics = [f"{row[m]:.3f}" for m in PREDICTION_METRICS]
        collisions = f"{row.get('ego_collision_rate', float('nan')):.2f}"
        lines.append(_cells([variant, *metrics, collisions, str(row["num_samples"])]))
    difference = open_loop.get("ego_affected_difference")
    if difference:
        cells = ", ".join(f"{m} {_interval(difference[m])}" for m in PREDICTION_METRICS)
        lines += ["", f"Conditioned minus unconditioned, ego-affected agents [m]: {cells}."]
    lines += ["", "Closed loop, TPP:\n"]
    header = ["collision %", "off-road %", "coverage", "progress [m]", "episodes"]
    lines += [_cells(["data", "variant", *header]), _cells(["---"] * (len(header) + 2))]
    for variant, table in result["closed_loop"].items():
        for dataset, by_predictor in table.items():
            for summary in by_predictor.values():
                row = summary.get("tpp")
                if row is None:
                    continue
                cells = _summary_cells(row, with_plan_time=False)
                lines.append(_cells([dataset, variant, *cells]))
    return "\n".join(lines)


def runtime_markdown(runtime: dict[str, float]) -> str:
    rows = [
        ("tree sampling", "sample_ms", PAPER_RUNTIME_MS["sample_ms"]),
        ("stage costs", "cost_ms", "–"),
        ("dynamic programming", "solve_ms", PAPER_RUNTIME_MS["solve_ms"]),
    ]
    rows += [
        (f"prediction, {key[len('predict_') : -len('_ms')]}", key, PAPER_RUNTIME_MS["predict_ms"])
        for key in sorted(runtime)
        if key.startswith("predict_") and key.endswith("_ms")
    ]
    rows += [
        ("whole plan, kinematic", "plan_kinematic_ms", "–"),
        ("whole plan, learned", "plan_learned_ms", "–"),
    ]
    lines = [
        _cells(["component", "ours [ms], one CPU core", "paper [ms], RTX 3090"]),
        _cells(["---"] * 3),
    ]
    for label, key, paper in rows:
        if key in runtime:
            lines.append(_cells([label, f"{runtime[key]:.2f}", paper]))
    if "sim_realtime_factor" in runtime:
        lines.append(
            _cells(
                ["closed loop (kinematic)", f"{runtime['sim_realtime_factor']:.1f}× real time", "–"]
            )
        )
    return "\n".join(lines)


def scene_list(sources: list[str], shown: int = 6) -> str:
    """`sources` by file name, the first `shown` of them: "3 scenes: a.json, b.json, c.json"."""
    names = [Path(source).name if Path(source).suffix else source for source in sources]
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return f"{len(names)} scene{'s' if len(names) != 1 else ''}: {', '.join(names[:shown])}{more}"


def experiment_header(config: ExperimentConfig, scenes: dict[str, list[str]]) -> str:
    """What `tpp experiment paper` ran, for the top of `report.md`: the package version and
    commit, the closed loop's scenes per dataset, planners, predictors, seeds and settings."""
    data = "a synthetic scene (quick run)" if config.quick else f"the data under `{config.data}`"
    egos = "every qualifying vehicle as the ego" if config.all_egos else "the logged ego"
    lines = [
        "# The paper's experiments on the data at hand",
        "",
        f"Made by `tpp experiment paper` with {version_line()} on {data}.",
        "",
        "- closed-loop scenes: "
        + "; ".join(f"{dataset} {scene_list(found)}" for dataset, found in scenes.items()),
        "- planners: " + ", ".join(p.upper() for p in config.planners),
        "- predictors: closed loop (Table III) "
        + ", ".join(config.closed_loop_predictors)
        + "; open loop (Table II) "
        + ", ".join(config.prediction_predictors)
        + f"; ego-conditioning (Table IV) {config.conditioning_predictor}",
        "- seeds: " + ", ".join(str(seed) for seed in config.seeds),
        f"- closed loop: reactive agents, {config.spawn} spawned, replanning every "
        f"{config.replan_interval} s"
        + (
            ""
            if config.quick
            else f"; nuScenes: {egos}; NGSIM: {config.ngsim_scenes or 'all'} scenes"
        ),
        "",
    ]
    return "\n".join(lines)


def render_report(
    results: dict, config: ExperimentConfig, scenes: dict[str, list[str]] | None = None
) -> str:
    """The report's Markdown: what was run (`experiment_header`; `scenes` per dataset, by
    default the closed loop's), then Tables II to V."""
    scenes = closed_loop_scenes(config) if scenes is None else scenes
    sections = [
        experiment_header(config, scenes),
        "## Table II: open-loop prediction [m], validation scenes, moving vehicles, 2 s\n",
        prediction_markdown(results["prediction"]),
        "## Table III: closed loop\n",
        closed_loop_markdown(results["closed_loop"]),
        "![collision rate](table3_collision.png)\n",
        "TPP minus each baseline over the same episodes (negative: TPP better; bold: the "
        "interval excludes zero):\n",
        closed_loop_verdicts(results["paired"]),
        "The paper (BITS, 100 nuScenes scenes): "
        + "; ".join(f"{k.upper()} {v}" for k, v in PAPER_CLOSED_LOOP.items())
        + ".\n",
        "## Table IV: ego-conditioning\n",
        conditioning_markdown(results["conditioning"]),
        "## Table V: runtime (medians at the standard size)\n",
        runtime_markdown(results["runtime"]),
    ]
    return "\n".join(sections)


def closed_loop_chart(
    table: dict[str, dict[str, dict]],
    config: ExperimentConfig,
    scenes: dict[str, list[str]] | None = None,
):
    """Table III's collision rate per planner, grouped by (dataset, predictor), as a matplotlib
    figure titled and captioned with the settings it came from (scenes, seeds, predictors)."""
    plt = pyplot()
    scenes = {} if scenes is None else scenes
    groups = [(d, p, s) for d, by_predictor in table.items() for p, s in by_predictor.items()]
    planners = sorted({planner for _, _, s in groups for planner in s}, key=planner_order)
    width = 0.8 / max(len(planners), 1)
    figure, axes = plt.subplots(figsize=(max(6.0, 1.4 * len(groups) + 2), 4.0), dpi=120)
    x = np.arange(len(groups))
    values_seen = []
    for i, planner in enumerate(planners):
        values = [s.get(planner, {}).get("collision_rate", np.nan) for _, _, s in groups]
        values_seen += values
        bars = axes.bar(
            x + (i - (len(planners) - 1) / 2) * width, values, width, label=planner.upper()
        )
        axes.bar_label(bars, fmt="%.2f", fontsize=6)
    axes.set_xticks(x, [f"{d}\n{p}" for d, p, _ in groups], fontsize=7)
    axes.set_xlabel("dataset / predictor")
    axes.set_ylabel("collision [% of simulated steps]")
    finite = [v for v in values_seen if np.isfinite(v)]
    axes.set_ylim(0.0, max(finite) * 1.2 if finite and max(finite) > 0 else 1.0)
    axes.set_title("Table III: collision rate in closed loop", fontsize=10)
    if planners:
        axes.legend(fontsize=7, title="planner", title_fontsize=7)
    counts = ", ".join(
        f"{dataset} {len(found)} scene{'s' if len(found) != 1 else ''}"
        for dataset, found in scenes.items()
    )
    caption = (
        (f"{counts}; " if counts else "")
        + f"seeds {', '.join(str(seed) for seed in config.seeds)}; predictors "
        + f"{', '.join(config.closed_loop_predictors)}; reactive agents, {config.spawn} spawned, "
        + f"replanning every {config.replan_interval} s; {version_line()}"
    )
    figure.text(0.5, 0.01, caption, ha="center", va="bottom", fontsize=7, wrap=True)
    figure.tight_layout(rect=(0, 0.05, 1, 1))
    return figure


def save_closed_loop_chart(
    table: dict[str, dict[str, dict]],
    path: Path,
    config: ExperimentConfig,
    scenes: dict[str, list[str]] | None = None,
) -> None:
    """`closed_loop_chart` as a PNG (written atomically)."""
    figure = closed_loop_chart(table, config, scenes)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")
    pyplot().close(figure)


def planner_order(name: str) -> int:
    return PLANNERS.index(name) if name in PLANNERS else len(PLANNERS)


def config_from_args(args) -> ExperimentConfig:
    """The `tpp experiment paper` options as a config."""

    def names(text: str) -> tuple[str, ...]:
        return tuple(part.strip() for part in text.split(",") if part.strip())

    base = quick_config() if args.quick else ExperimentConfig()
    changes = {"workers": args.workers}
    if args.data:
        changes["data"] = args.data
    if args.predictors:
        changes["prediction_predictors"] = names(args.predictors)
    if args.closed_loop_predictors:
        changes["closed_loop_predictors"] = names(args.closed_loop_predictors)
    if args.planners:
        changes["planners"] = names(args.planners)
    if args.seeds:
        changes["seeds"] = tuple(int(s) for s in names(args.seeds))
    if args.ngsim_scenes is not None:
        changes["ngsim_scenes"] = args.ngsim_scenes
    if args.all_egos:
        changes["all_egos"] = True
    config = replace(base, **changes)
    if not config.quick and not Path(config.data).is_dir():
        raise ValueError(f"data directory {config.data} does not exist (or use --quick)")
    return config


def _experiment(args) -> int:
    config = config_from_args(args)
    report = run_paper(config, args.out)
    print(report.read_text(), end="")
    print(f"wrote {report} (and the runs it reads under {args.out})")
    return 0


@dataclass(frozen=True)
class Manifest:
    """A published run (docs/runs/*.json): the command that made it (an argv), the commit it was
    made at, its seeds and settings, and where its outputs went."""

    name: str
    command: tuple[str, ...]
    commit: str = ""
    seeds: tuple[int, ...] = ()
    settings: dict = field(default_factory=dict)
    out: str = ""

    @staticmethod
    def read(path: str | Path) -> Manifest:
        data = json.loads(Path(path).read_text())
        missing = [key for key in ("name", "command") if key not in data]
        if missing or not data.get("command"):
            raise ValueError(f"{path}: a manifest needs 'name' and a non-empty 'command'")
        unknown = sorted(set(data) - {f.name for f in fields(Manifest)})
        if unknown:
            raise ValueError(f"{path}: unknown manifest key(s) {', '.join(unknown)}")
        return Manifest(
            name=data["name"],
            command=tuple(str(part) for part in data["command"]),
            commit=data.get("commit", ""),
            seeds=tuple(data.get("seeds", ())),
            settings=data.get("settings", {}),
            out=data.get("out", ""),
        )


def commit_warning(manifest: Manifest, head: str) -> str:
    """ "" when `head` is the manifest's commit (either may be abbreviated), else why not."""
    if not manifest.commit:
        return f"{manifest.name}: the manifest names no commit"
    if not head:
        return f"{manifest.name}: cannot tell this checkout's commit (made at {manifest.commit})"
    if head.startswith(manifest.commit) or manifest.commit.startswith(head):
        return ""
    return (
        f"{manifest.name}: made at commit {manifest.commit}, this checkout is at {head[:12]}: "
        "the numbers may differ"
    )


def rerun(manifest: Manifest, run_tpp: Callable[[list[str]], int]) -> int:
    """Run the manifest's command: a `tpp ...` argv in this process through `run_tpp` (the CLI's
    `main`), anything else (`python benchmarks/...`, `taskset ...`) as a subprocess, with
    `python` meaning this interpreter. Returns the exit status."""
    argv = list(manifest.command)
    if argv[0] == "tpp":
        return run_tpp(argv[1:])
    argv = [sys.executable if part == "python" else part for part in argv]
    return subprocess.run(argv).returncode


def _rerun(args, run_tpp: Callable[[list[str]], int]) -> int:
    manifest = Manifest.read(args.manifest)
    warning = commit_warning(manifest, current_commit())
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    print(shlex.join(manifest.command))
    if args.dry_run:
        return 0
    return rerun(manifest, run_tpp)


def add_experiment_command(commands, run_tpp: Callable[[list[str]], int]) -> None:
    """`tpp experiment paper` and `tpp experiment rerun MANIFEST` on the CLI's subparsers;
    `run_tpp` runs a `tpp` argv in this process (the CLI's `main`)."""
    parent = commands.add_parser("experiment", help="reproduce the paper's experiments, or a run")
    experiments = parent.add_subparsers(dest="name", required=True)
    experiment = experiments.add_parser("paper", help="the paper's tables on the data at hand")
    experiment.add_argument("--out", default="out/paper", help="output directory (resumable)")
    experiment.add_argument("--data", default="", help="data directory (default ../shared/data)")
    experiment.add_argument("--quick", action="store_true", help="a small synthetic run (seconds)")
    experiment.add_argument("--predictors", default="", help="Table II predictors, comma-separated")
    experiment.add_argument(
        "--closed-loop-predictors", default="", help="Table III predictors, comma-separated"
    )
    experiment.add_argument("--planners", default="", help="default tpp,ncr,ncg,nce")
    experiment.add_argument("--seeds", default="", help="spawning seeds (default 0)")
    experiment.add_argument(
        "--ngsim-scenes", type=int, help="NGSIM scenes driven in closed loop (default 12; 0: all)"
    )
    experiment.add_argument(
        "--all-egos",
        action="store_true",
        help="nuScenes: also drive every other qualifying vehicle as the ego",
    )
    experiment.add_argument("--workers", type=int, default=1, help="parallel episodes")
    experiment.set_defaults(run=_experiment)

    again = experiments.add_parser(
        "rerun", help="rerun a published run from its manifest (docs/runs/*.json)"
    )
    again.add_argument("manifest", help="the manifest JSON")
    again.add_argument("--dry-run", action="store_true", help="print the command only")
    again.set_defaults(run=lambda args: _rerun(args, run_tpp))
