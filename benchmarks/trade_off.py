"""Collisions against progress as one cost weight moves, and TPP against each baseline at equal
progress (`tpp.eval.runner.at_equal_progress`).

    python benchmarks/trade_off.py --runs results/sweep_collision/w250 results/sweep_collision/w500 ...
        [--weight collision] [--at 250,500,1000,2000] [--out results/sweep_collision]

Each run is an output directory of `benchmarks/closed_loop.py` (one predictor); the weight of
each is read from its `settings.json` (`planner.cost.<weight>`). Writes `OUT/trade_off.md`,
`OUT/trade_off.json` and `OUT/trade_off.png` (one panel per dataset).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tpp.eval.experiment import DATASETS
from tpp.eval.experiment import planner_order as _order
from tpp.eval.runner import SETTINGS_FILE, latest_records, read_records, summarize
from tpp.io import atomic_path, write_json
from tpp.metrics.stats import at_equal_progress


def read_sweep(runs: list[Path], weight: str) -> dict[str, dict[float, list[dict]]]:
    """`{dataset folder and predictor: {weight value: records}}` over the `runs`."""
    sweep: dict[str, dict[float, list[dict]]] = {}
    for run in runs:
        folders = sorted(path for path in run.iterdir() if (path / "episodes.jsonl").exists())
        if not folders:
            raise SystemExit(f"{run}: no closed-loop output (no */episodes.jsonl)")
        for folder in folders:
            path = folder / SETTINGS_FILE
            if not path.exists():
                raise SystemExit(f"{path} is missing: the run's {weight} weight is unknown")
            cost = json.loads(path.read_text())["planner"]["cost"]
            if weight not in cost:
                raise SystemExit(f"{path}: no cost weight {weight!r}; known: {', '.join(cost)}")
            value = float(cost[weight])
            records = latest_records(read_records(folder / "episodes.jsonl"))
            sweep.setdefault(folder.name, {})[value] = records
    return sweep


def trade_off(sweep: dict[str, dict[float, list[dict]]], at: list[float]) -> dict:
    """Per cell: every planner's summary at every weight, and TPP at each weight of `at` against
    each baseline at equal progress in collision and off-road rate."""
    out = {}
    for cell, runs in sweep.items():
        planners = sorted({r["planner"] for records in runs.values() for r in records})
        points = {value: summarize(records) for value, records in sorted(runs.items())}
        equal = {
            value: {
                baseline: {
                    metric: at_equal_progress(runs, "tpp", baseline, value, metric)
                    for metric in ("collision_rate", "offroad_rate")
                }
                for baseline in planners
                if baseline != "tpp"
            }
            for value in at
            if value in runs
        }
        out[cell] = {"points": points, "equal_progress": equal}
    return out


def _dataset(cell: str) -> str:
    for name, (folder, _, _) in DATASETS.items():
        if cell.startswith(folder):
            return name + cell[len(folder) :].replace("_", " ")
    return cell


def markdown(result: dict, weight: str) -> str:
    lines = [
        f"| data | {weight} weight | planner | collision % | collision episodes | off-road % "
        "| progress [m] | episodes |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for cell, part in result.items():
        for value, summary in part["points"].items():
            for planner in sorted(summary, key=_order):
                row = summary[planner]
                lines.append(
                    f"| {_dataset(cell)} | {value:g} | {planner} | {row['collision_rate']:.2f} "
                    f"| {row['episodes_with_collision']} | {row['offroad_rate']:.2f} "
                    f"| {row['progress_m']:.2f} | {row['episodes']} |"
                )
    lines += [
        "",
        f"TPP at each {weight} weight minus each baseline at the same progress (the baseline's "
        "curve over the weights read at TPP's progress), 95 % bootstrap interval over the episodes:",
        "",
        f"| data | TPP's {weight} weight | baseline | TPP progress [m] | Δ collision % [95 % CI] "
        "| Δ off-road % [95 % CI] | episodes |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for cell, part in result.items():
        for value, by_baseline in part["equal_progress"].items():
            for baseline, metrics in sorted(by_baseline.items(), key=lambda i: _order(i[0])):
                collision, offroad = metrics["collision_rate"], metrics["offroad_rate"]
                lines.append(
                    f"| {_dataset(cell)} | {value:g} | {baseline.upper()} "
                    f"| {collision['progress_m']:.2f} | {_interval(collision)} "
                    f"| {_interval(offroad)} | {collision['episodes']} |"
                )
    return "\n".join(lines) + "\n"


def _interval(result: dict) -> str:
    if result["difference"] != result["difference"]:  # NaN
        return "outside the baseline's progress"
    text = f"{result['difference']:+.2f} [{result['low']:+.2f}, {result['high']:+.2f}]"
    if result["resamples_inside"] < 0.95:
        text += f" ({100 * result['resamples_inside']:.0f} % of resamples in range)"
    return f"**{text}**" if result["low"] > 0 or result["high"] < 0 else text


def save_chart(result: dict, weight: str, path: Path) -> None:
    """Collision % against progress, one line per planner through its weights, per cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(result), figsize=(5.2 * len(result), 3.8), squeeze=False)
    for axis, (cell, part) in zip(axes[0], result.items(), strict=True):
        planners = sorted({p for summary in part["points"].values() for p in summary}, key=_order)
        for planner in planners:
            points = [
                (value, summary[planner])
                for value, summary in part["points"].items()
                if planner in summary
            ]
            x = [row["progress_m"] for _, row in points]
            y = [row["collision_rate"] for _, row in points]
            axis.plot(x, y, marker="o", label=planner.upper())
            for (value, _), xi, yi in zip(points, x, y, strict=True):
                axis.annotate(
                    f"{value:g}", (xi, yi), fontsize=6, xytext=(2, 2), textcoords="offset points"
                )
        axis.set_title(_dataset(cell), fontsize=9)
        axis.set_xlabel("progress [m]")
        axis.set_ylabel("collision [% of steps]")
        axis.legend(fontsize=7)
    figure.suptitle(f"points labelled with the {weight} cost weight", fontsize=8)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=120)
    plt.close(figure)


def _json_keys(value):
    """`value` with every dict key a string (JSON's): the weights are floats."""
    if isinstance(value, dict):
        return {str(key): _json_keys(item) for key, item in value.items()}
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", type=Path, required=True)
    parser.add_argument("--weight", default="collision", help="the CostWeights field swept")
    parser.add_argument(
        "--at", default="", help="TPP's weights to compare at, comma-separated (default: all)"
    )
    parser.add_argument("--out", type=Path, default=Path("../runs/sweep_collision"))
    args = parser.parse_args()
    sweep = read_sweep(args.runs, args.weight)
    every = sorted({value for runs in sweep.values() for value in runs})
    at = [float(value) for value in args.at.split(",")] if args.at else every
    result = trade_off(sweep, at)
    args.out.mkdir(parents=True, exist_ok=True)
    text = markdown(result, args.weight)
    with atomic_path(args.out / "trade_off.md") as tmp:
        Path(tmp).write_text(text)
    write_json(args.out / "trade_off.json", _json_keys(result))
    save_chart(result, args.weight, args.out / "trade_off.png")
    print(text)


if __name__ == "__main__":
    main()
