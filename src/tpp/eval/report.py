"""The summary of an evaluation's episodes, per planner, and its report: `summary.json`,
`summary.md` and bar charts. One summary for every simulator: the built-in simulator's figures
where the records have them (SUMO's too, with the drivability checker's rates), highway-env's
where they have its (`crash_rate`, `mean_speed`, `distance_m`), the nuPlan-style score where the
records have it (`tpp.metrics.score`), and the planning time."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np

from tpp import __version__
from tpp.io import atomic_path, write_json
from tpp.metrics.score import SCORE_PARTS
from tpp.viz.plot import pyplot

SUMMARY_KEYS = (
    "collision_rate",
    "offroad_rate",
    "coverage",
    "progress_m",
    "episodes",
    "plan_ms_p50",
    "plan_ms_p99",
)
# the nuPlan-style score's figures (`tpp.metrics.score`): the score 0-100, its parts' means 0-1,
# percent of episodes with an at-fault collision and of comfortable episodes
SCORE_SUMMARY_KEYS = ("score", *SCORE_PARTS, "at_fault_collision_rate", "comfort_rate")
HIGHWAY_SUMMARY_KEYS = ("crash_rate", "mean_speed", "distance_m", "episodes", "plan_ms_p50")
# figures only some simulators give (the drivability checker's judgement of SUMO episodes)
OPTIONAL_RATES = {"dc_collision_rate": "dc collision %", "dc_offroad_rate": "dc off-road %"}
HEADERS = {
    "score": "score",
    "collision_rate": "collision %",
    "offroad_rate": "off-road %",
    "coverage": "coverage",
    "progress_m": "progress [m]",
    "episodes": "episodes",
    "plan_ms_p50": "plan p50 [ms]",
    "plan_ms_p99": "plan p99 [ms]",
    "crash_rate": "crash rate %",
    "mean_speed": "mean speed [m/s]",
    "distance_m": "distance [m]",
    **OPTIONAL_RATES,
}
BAR_CHART_METRICS = ("collision_rate", "offroad_rate", "coverage", "progress_m", "plan_ms_p50")
HIGHWAY_BAR_CHART_METRICS = ("crash_rate", "mean_speed", "distance_m", "plan_ms_p50")


def summarize(records: list[dict]) -> dict[str, dict]:
    """Per planner, over the episodes without errors: the summary keys of DESIGN section 4 for
    the built-in simulator and SUMO (with `score_figures`), `HIGHWAY_SUMMARY_KEYS` for highway-env
    (`crash_rate` in percent of episodes, means over episodes), and the planning time percentiles
    over all replans."""
    by_planner: dict[str, list[dict]] = {}
    for record in records:
        if "error" not in record:
            by_planner.setdefault(record["planner"], []).append(record)
    summary = {}
    for planner, rows in by_planner.items():
        if all("has_crash" in r for r in rows):
            summary[planner] = highway_figures(rows)
        else:
            summary[planner] = {**rollout_figures(rows), **score_figures(rows)}
        plan_ms = np.concatenate(
            [np.asarray(r["plan_ms"], dtype=float) for r in rows] or [np.zeros(1)]
        )
        if not len(plan_ms):  # only drivers of the simulator's own: nothing planned
            plan_ms = np.zeros(1)
        summary[planner]["plan_ms_p50"] = float(np.percentile(plan_ms, 50))
        summary[planner]["plan_ms_p99"] = float(np.percentile(plan_ms, 99))
        steps = np.array([r["steps"] for r in rows], dtype=float)
        for key in (*OPTIONAL_RATES, "close_rate", "jerk_ok_rate"):
            if all(key in r for r in rows):
                summary[planner][key] = float(np.average([r[key] for r in rows], weights=steps))
        if all("min_clearance_m" in r for r in rows):  # episodes measured before it lack it
            summary[planner]["min_clearance_m"] = float(
                np.mean([r["min_clearance_m"] for r in rows])
            )
    return summary


def rollout_figures(rows: list[dict]) -> dict:
    """Rates in percent of simulated steps, means over episodes, episode counts."""
    steps = np.array([r["steps"] for r in rows], dtype=float)
    return {
        "collision_rate": float(np.average([r["collision_rate"] for r in rows], weights=steps)),
        "offroad_rate": float(np.average([r["offroad_rate"] for r in rows], weights=steps)),
        "coverage": float(np.mean([r["coverage"] for r in rows])),
        "progress_m": float(np.mean([r["progress_m"] for r in rows])),
        "episodes": len(rows),
        "episodes_with_collision": int(sum(r["has_collision"] for r in rows)),
        "episodes_with_offroad": int(sum(r["has_offroad"] for r in rows)),
        "red_light_violations": int(sum(r.get("red_light_violations", 0) for r in rows)),
        "stop_sign_violations": int(sum(r.get("stop_sign_violations", 0) for r in rows)),
        "mean_speed": float(np.mean([r["mean_speed"] for r in rows])),
        "jerk_rms": float(np.mean([r["jerk_rms"] for r in rows])),
        "lat_accel_rms": float(np.mean([r["lat_accel_rms"] for r in rows])),
    }


def score_figures(rows: list[dict]) -> dict:
    """`SCORE_SUMMARY_KEYS` over the episodes whose records have the score (None for each when
    none has), and `score_episodes` / `score_missing_episodes`: how many have it and lack it
    (records made before the score was, or by a simulator that does not score)."""
    scored = [r for r in rows if "score" in r]
    counts = {"score_episodes": len(scored), "score_missing_episodes": len(rows) - len(scored)}
    if not scored:
        return {**dict.fromkeys(SCORE_SUMMARY_KEYS), **counts}
    return {
        "score": float(np.mean([r["score"] for r in scored])),
        **{part: float(np.mean([r[part] for r in scored])) for part in SCORE_PARTS},
        "at_fault_collision_rate": 100.0
        * float(np.mean([r["at_fault_collision"] for r in scored])),
        "comfort_rate": 100.0 * float(np.mean([r["comfortable"] for r in scored])),
        **counts,
    }


def highway_figures(rows: list[dict]) -> dict:
    """`crash_rate` (percent of episodes with a crash), `mean_speed` [m/s] and `distance_m` [m]
    (means over episodes), `episodes`."""
    return {
        "crash_rate": 100.0 * float(np.mean([r["has_crash"] for r in rows])),
        "mean_speed": float(np.mean([r["mean_speed"] for r in rows])),
        "distance_m": float(np.mean([r["distance_m"] for r in rows])),
        "episodes": len(rows),
    }


def summary_columns(summary: dict[str, dict]) -> tuple[str, ...]:
    """The table's columns: highway-env's figures when every planner has them, else the score and
    the built-in simulator's figures, with the drivability checker's rates when every planner has
    them (SUMO)."""
    rows = summary.values()
    if summary and all("crash_rate" in row for row in rows):
        return HIGHWAY_SUMMARY_KEYS
    optional = (k for k in OPTIONAL_RATES if summary and all(k in r for r in rows))
    return ("score", *SUMMARY_KEYS, *optional)


def markdown_table(summary: dict[str, dict]) -> str:
    """The summary as a Markdown table, a row per planner ("-" for a figure it lacks), then a line
    per planner whose score is missing for some episodes."""
    columns = summary_columns(summary)
    lines = [
        "| planner |" + "".join(f" {HEADERS[c]} |" for c in columns),
        "|---|" + "---|" * len(columns),
    ]
    for planner, row in summary.items():
        cells = [_cell(row.get(c), c) for c in columns]
        lines.append(f"| {planner} | " + " | ".join(cells) + " |")
    notes = [
        f"score missing for {row['score_missing_episodes']} of {row['episodes']} episodes of "
        f"{planner} (recorded before the score, or by a simulator that does not score them)"
        for planner, row in summary.items()
        if row.get("score_missing_episodes")
    ]
    return "\n".join(lines) + "\n" + "".join(f"\n{note}\n" for note in notes)


def _cell(value: float | None, column: str) -> str:
    if value is None:
        return "-"
    return f"{value:.0f}" if column == "episodes" else f"{value:.2f}"


def write_report(
    out: Path,
    summary: dict[str, dict],
    records: list[dict],
    predictor: str,
    simulator: str,
    throughput: dict | None = None,
) -> None:
    """`summary.json` (the summary, predictor, simulator, failed episodes and this run's
    `throughput`), `summary.md` and the bar charts (when any episode succeeded)."""
    failures = [{"key": r["key"], "error": r["error"]} for r in records if "error" in r]
    write_json(
        out / "summary.json",
        {
            "planners": summary,
            "predictor": predictor,
            "simulator": simulator,
            "failures": failures,
            "throughput": throughput,
        },
    )
    with atomic_path(out / "summary.md") as tmp:
        Path(tmp).write_text(run_header(records, predictor, simulator) + markdown_table(summary))
    if summary:
        is_highway = summary_columns(summary) == HIGHWAY_SUMMARY_KEYS
        save_bar_charts(
            summary,
            out,
            HIGHWAY_BAR_CHART_METRICS if is_highway else BAR_CHART_METRICS,
            run_caption(records, predictor, simulator),
        )


def current_commit() -> str:
    """The git commit (HEAD) of the checkout the package runs from, or "" where git cannot tell
    (an install outside a checkout, no git)."""
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        )
    except (OSError, subprocess.CalledProcessError):
        return ""
    return done.stdout.strip()


def version_line() -> str:
    """The package version and, in a checkout, its commit: "tpp 0.3.0 (commit 0123456789ab)"."""
    commit = current_commit()
    return f"tpp {__version__}" + (f" (commit {commit[:12]})" if commit else "")


def run_header(records: list[dict], predictor: str, simulator: str) -> str:
    """What an evaluation ran, for the top of `summary.md`: simulator, predictor, planners, seeds,
    scenes, the package version and commit."""
    sources = sorted({record["source"] for record in records})
    planners = sorted({record["planner"] for record in records})
    seeds = sorted({record["seed"] for record in records})
    shown = ", ".join(Path(source).name for source in sources[:10])
    more = f" and {len(sources) - 10} more" if len(sources) > 10 else ""
    return (
        f"# tpp eval: {simulator} simulator, predictor {predictor or '-'}\n\n"
        f"{version_line()}; planners {', '.join(planners)}; seeds {', '.join(map(str, seeds))}; "
        f"{len(records)} episodes on {len(sources)} scenes: {shown}{more}. Rates are percent of "
        "simulated steps (crash rate: of episodes); settings in settings.json.\n\n"
    )


def run_caption(records: list[dict], predictor: str, simulator: str) -> str:
    """The settings of an evaluation in one line, for its charts."""
    num_scenes = len({record["source"] for record in records})
    seeds = sorted({record["seed"] for record in records})
    return (
        f"{simulator} simulator, predictor {predictor or '-'}, {len(records)} episodes on "
        f"{num_scenes} scenes, seeds {', '.join(map(str, seeds))}; rates in % of simulated "
        f"steps (crash rate: of episodes); {version_line()}"
    )


def save_bar_charts(
    summary: dict[str, dict],
    out: Path,
    metrics: tuple[str, ...] = BAR_CHART_METRICS,
    caption: str = "",
) -> None:
    """One bar chart per metric (`bar_<metric>.png`, planners side by side) and all of them in
    one figure (`metrics.png`), each with `caption` (the run's settings) below."""
    plt = pyplot()
    planners = list(summary)
    colors = ["tab:red", "tab:blue", "tab:green", "tab:orange"] * len(planners)

    def bars(ax, metric: str) -> None:
        values = [summary[p][metric] for p in planners]
        ax.bar(planners, values, color=colors[: len(planners)])
        ax.set_title(HEADERS.get(metric, metric))
        ax.set_xlabel("planner")
        if not any(values):  # all zero: an axis from 0, not a band around it
            ax.set_ylim(0.0, 1.0)

    figures = {"metrics.png": plt.subplots(1, len(metrics), figsize=(16, 3), dpi=100)}
    for ax, metric in zip(figures["metrics.png"][1], metrics):
        bars(ax, metric)
    for metric in metrics:
        figures[f"bar_{metric}.png"] = plt.subplots(figsize=(4, 3), dpi=100)
        bars(figures[f"bar_{metric}.png"][1], metric)
    for name, (fig, _) in figures.items():
        fig.text(0.5, 0.01, caption, ha="center", va="bottom", fontsize=7, wrap=True)
        fig.tight_layout(rect=(0, 0.12 if caption else 0, 1, 1))
        with atomic_path(out / name) as tmp:
            fig.savefig(tmp, format="png")
        plt.close(fig)
