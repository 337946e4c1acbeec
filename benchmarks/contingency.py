"""The contingency table: TPP, NCE, NCR, NCG on every contingency family, paired, and the frontier
of collisions against progress as the collision weight moves.

    python benchmarks/contingency.py [--count 300]
        [--cells kinematic-lanes:long,reactive:long:100,kinematic-lanes:short:100,learned:short:20]
        [--sweep-count 100] [--weights 125,250,500,2000] [--families cut-in,...] [--duration 6]
        [--workers 2] [--out ../runs/contingency]

The defaults make the published table (docs/contingency.md, docs/runs/contingency_evidence.json).

Every cell `PREDICTOR:HORIZON[:COUNT]` runs COUNT (else `--count`) scenes of every family (seeds
0..COUNT-1, the same scenes and draws for every planner) at the default weights; `long` is the 4 s
tree (stages 1, 1, 2 s; 10, 4, 2 children), `short` the default 2 s tree. The sweep runs the first
cell's predictor and horizon at every collision weight on `--sweep-count` scenes per family (at the
default weight the cell's own episodes serve). The first cell runs first, then the sweep, then the
other cells. Every run is a resumable `tpp eval` folder under OUT. Writes `OUT/contingency.md`
(per family and cell: every planner's share of episodes with a collision, collision and off-road
rates, progress and score; TPP minus the best baseline in episodes with a collision, paired, with a
95 % interval; TPP against each baseline in words (`verdict`); and at equal progress from the
sweep), `OUT/contingency.json` and `OUT/contingency_frontier.png` (one panel per family: episodes
with a collision against progress, one curve per planner over the weights).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

from tpp.config import CostWeights, PlannerConfig, SamplerConfig
from tpp.data.contingency import FAMILIES
from tpp.eval.resume import EPISODES_FILE, latest_records, read_records
from tpp.eval.runner import EvalConfig, evaluate
from tpp.io import atomic_path, write_json
from tpp.metrics.stats import at_equal_progress, paired_difference
from tpp.sim.closed_loop import SimConfig
from tpp.viz.plot import pyplot

PLANNERS = ("tpp", "nce", "ncr", "ncg")
HORIZONS = {
    "long": SamplerConfig(stage_durations=(1.0, 1.0, 2.0), max_children=(10, 4, 2)),
    "short": SamplerConfig(),
}


def run_cell(
    family: str, predictor: str, horizon: str, count: int, weight: float, args, out: Path
) -> list[dict]:
    """The episode records of one family, predictor, horizon and collision weight (run what is
    missing first)."""
    config = EvalConfig(
        sim=SimConfig(duration=args.duration),
        planner=PlannerConfig(
            sampler=HORIZONS[horizon], cost=replace(CostWeights(), collision=weight)
        ),
    )
    evaluate(
        [f"contingency:{family}?seed=0&count={count}"],
        list(PLANNERS),
        predictor,
        out,
        config,
        workers=args.workers,
    )
    return latest_records(read_records(out / EPISODES_FILE))


def per_episode(records: list[dict]) -> list[dict]:
    """Records weighted per episode rather than per step: `steps` 1, and `collision_episode_rate`
    100 where the episode had a collision, else 0 (so that the statistics over `*_rate` metrics
    give percentages of episodes)."""
    return [
        {**r, "steps": 1, "collision_episode_rate": 100.0 * bool(r.get("has_collision"))}
        for r in records
        if "error" not in r
    ]


def planner_row(records: list[dict], planner: str) -> dict:
    rows = [r for r in records if r["planner"] == planner and "error" not in r]
    if not rows:
        return {"episodes": 0}
    steps = sum(r["steps"] for r in rows)

    def step_rate(key: str) -> float:
        return sum(r[key] * r["steps"] for r in rows) / steps

    return {
        "episodes": len(rows),
        "collision_episodes": 100.0 * sum(bool(r["has_collision"]) for r in rows) / len(rows),
        "collision_rate": step_rate("collision_rate"),
        "offroad_rate": step_rate("offroad_rate"),
        "progress_m": sum(r["progress_m"] for r in rows) / len(rows),
        "score": sum(r.get("score", math.nan) for r in rows) / len(rows),
    }


def compare(records: list[dict]) -> dict:
    """Every planner's row, TPP minus every baseline (paired: collision episodes, progress) and
    the baseline with the fewest collision episodes."""
    rows = {p: planner_row(records, p) for p in PLANNERS}
    baselines = [p for p in PLANNERS if p != "tpp" and rows[p]["episodes"]]
    best = min(baselines, key=lambda p: (rows[p]["collision_episodes"], -rows[p]["progress_m"]))
    episodes = per_episode(records)
    minus = {
        b: {
            "collision_episodes": paired_difference(episodes, "tpp", b, "collision_episode_rate"),
            "progress_m": paired_difference(records, "tpp", b, "progress_m"),
        }
        for b in baselines
    }
    return {
        "planners": rows,
        "best_baseline": best,
        "tpp_minus": minus,
        "tpp_minus_best": minus[best],
    }


def verdict(at_default: dict, at_equal: list[dict]) -> str:
    """TPP against one baseline in words: fewer or more collision episodes at equal progress
    where an interval of the sweep (`at_equal`: `at_equal_progress` at each weight) bears one
    out (read only where TPP's progress lies in the baseline's range), else the default weight's
    paired differences (`at_default`: `compare`'s `tpp_minus[baseline]`): collisions fewer, more,
    the same (in every pair) or not told apart; progress farther, shorter or as far."""
    finite = [d for d in at_equal if math.isfinite(d.get("difference", math.nan))]
    fewer = any(d["high"] < 0 for d in finite)
    more = any(d["low"] > 0 for d in finite)
    if fewer or more:
        which = "fewer and more" if fewer and more else "fewer" if fewer else "more"
        return f"{which} collisions at equal progress"
    coll, prog = at_default["collision_episodes"], at_default["progress_m"]
    if coll["high"] < 0:
        collisions = "fewer collisions"
    elif coll["low"] > 0:
        collisions = "more collisions"
    elif coll["low"] == coll["high"] == 0:
        collisions = "the same collision episodes"
    else:
        collisions = "collisions not told apart"
    distance = "farther" if prog["low"] > 0 else "shorter" if prog["high"] < 0 else "as far"
    return f"{collisions}, {distance}"


def frontier(sweep: dict[float, list[dict]]) -> dict:
    """TPP against every baseline at equal progress, at every weight of the sweep."""
    runs = {w: per_episode(records) for w, records in sweep.items()}
    return {
        w: {
            b: at_equal_progress(runs, "tpp", b, w, "collision_episode_rate")
            for b in PLANNERS
            if b != "tpp"
        }
        for w in sorted(runs)
    }


def interval(d: dict, unit: str = "") -> str:
    if not d or not math.isfinite(d.get("difference", math.nan)):
        return "n/a"
    return f"{d['difference']:+.1f}{unit} [{d['low']:+.1f}, {d['high']:+.1f}]"


def markdown(table: dict, fronts: dict, args) -> str:
    lines = [
        f"Contingency families, {args.duration:g} s episodes, reactive scripted agents; "
        f"`python benchmarks/contingency.py --count {args.count} --cells {args.cells} "
        f"--sweep-count {args.sweep_count} --weights {args.weights}`.",
        "",
        "| family | cell | planner | episodes | collision episodes % | collision % steps "
        "| off-road % | progress [m] | score |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for family, cells in table.items():
        for cell, result in cells.items():
            for planner, row in result["planners"].items():
                if not row["episodes"]:
                    continue
                lines.append(
                    f"| {family} | {cell} | {planner} | {row['episodes']} "
                    f"| {row['collision_episodes']:.1f} | {row['collision_rate']:.2f} "
                    f"| {row['offroad_rate']:.2f} | {row['progress_m']:.1f} | {row['score']:.1f} |"
                )
    lines += [
        "",
        "TPP minus the baseline with the fewest collision episodes (paired, 95 % interval):",
        "",
        "| family | cell | best baseline | collision episodes [pp] | progress [m] |",
        "|---|---|---|---|---|",
    ]
    for family, cells in table.items():
        for cell, result in cells.items():
            diff = result["tpp_minus_best"]
            lines.append(
                f"| {family} | {cell} | {result['best_baseline']} "
                f"| {interval(diff['collision_episodes'])} | {interval(diff['progress_m'])} |"
            )
    baselines = [p for p in PLANNERS if p != "tpp"]
    lines += [
        "",
        "TPP against each baseline: fewer or more collision episodes at equal progress where "
        "an interval of the sweep bears it out, else at the default weight (paired 95 % "
        'intervals; "not told apart": the interval holds zero):',
        "",
        "| family | cell | " + " | ".join(b.upper() for b in baselines) + " |",
        "|---|---|" + "---|" * len(baselines),
    ]
    for family, cells in table.items():
        for cell, result in cells.items():
            sweep = fronts.get(family, {}) if cell == next(iter(cells)) else {}
            words = [
                verdict(result["tpp_minus"][b], [by_weight[b] for by_weight in sweep.values()])
                if b in result["tpp_minus"]
                else "n/a"
                for b in baselines
            ]
            lines.append(f"| {family} | {cell} | " + " | ".join(words) + " |")
    if fronts:
        lines += [
            "",
            "At equal progress (collision weight sweep): TPP's collision episodes minus each "
            "baseline's at TPP's progress [pp], 95 % interval (n/a: outside the baseline's range):",
            "",
            "| family | weight | " + " | ".join(p for p in PLANNERS if p != "tpp") + " |",
            "|---|---|" + "---|" * (len(PLANNERS) - 1),
        ]
        for family, by_weight in fronts.items():
            for weight, against in by_weight.items():
                cells = " | ".join(interval(against[b]) for b in against)
                lines.append(f"| {family} | {weight:g} | {cells} |")
    return "\n".join(lines) + "\n"


def common_episodes(sweep: dict[float, list[dict]]) -> dict[float, list[dict]]:
    """Every weight's records of the episodes (scene, ego, seed) that every weight has."""
    keys = [{(r["source"], r["ego"], r["seed"]) for r in records} for records in sweep.values()]
    shared = set.intersection(*keys) if keys else set()
    return {
        weight: [r for r in records if (r["source"], r["ego"], r["seed"]) in shared]
        for weight, records in sweep.items()
    }


def plot_frontier(sweeps: dict[str, dict[float, list[dict]]], path: Path) -> None:
    """One panel per family: every planner's share of episodes with a collision against its mean
    progress at each collision weight (labelled), over the episodes every weight ran."""
    plt = pyplot()
    columns = 3
    rows = math.ceil(len(sweeps) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(12, 3.6 * rows), dpi=80, squeeze=False)
    for ax, (family, sweep) in zip(axes.flat, sweeps.items()):
        sweep = common_episodes(sweep)
        highest = 0.0
        for planner in PLANNERS:
            weights = sorted(sweep)
            points = [planner_row(sweep[w], planner) for w in weights]
            x = [p["progress_m"] for p in points]
            y = [p["collision_episodes"] for p in points]
            (line,) = ax.plot(x, y, marker="o", label=planner.upper())
            for weight, xi, yi in zip(weights, x, y):
                ax.annotate(f"{weight:g}", (xi, yi), fontsize=6, color=line.get_color())
            highest = max(highest, *y)
        episodes = len({r["source"] for r in next(iter(sweep.values()))})
        ax.set_title(f"{family} ({episodes} scenes)", fontsize=10)
        ax.set_xlabel("progress [m]")
        ax.set_ylabel("episodes with a collision [%]")
        ax.set_ylim(0, max(5.0, 1.15 * highest))
    for ax in list(axes.flat)[len(sweeps) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle("Collisions against progress as the collision weight (labels) moves", fontsize=11)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def parse_cell(cell: str, count: int) -> tuple[str, str, int]:
    """`PREDICTOR:HORIZON[:COUNT]` as (predictor, horizon, count), `count` where none is given."""
    parts = cell.split(":")
    if len(parts) not in (2, 3) or parts[1] not in HORIZONS:
        raise SystemExit(
            f"--cells: {cell!r} is not PREDICTOR:HORIZON[:COUNT] with a horizon of "
            f"{', '.join(HORIZONS)}"
        )
    if len(parts) == 3 and not (parts[2].isdigit() and int(parts[2]) > 0):
        raise SystemExit(f"--cells: {cell!r}: COUNT must be a whole number above 0")
    return parts[0], parts[1], int(parts[2]) if len(parts) == 3 else count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=300)
    parser.add_argument(
        "--cells",
        default="kinematic-lanes:long,reactive:long:100,kinematic-lanes:short:100,learned:short:20",
    )
    parser.add_argument("--sweep-count", type=int, default=100)
    parser.add_argument("--weights", default="125,250,500,2000")
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--duration", type=float, default=6.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="../runs/contingency")
    args = parser.parse_args()
    out = Path(args.out)
    families = args.families.split(",")
    cells = [parse_cell(cell, args.count) for cell in args.cells.split(",")]
    weights = [float(w) for w in args.weights.split(",")] if args.sweep_count else []
    default_weight = CostWeights().collision
    table: dict[str, dict] = {family: {} for family in families}
    sweeps: dict[str, dict[float, list[dict]]] = {}

    def run_table_cell(predictor: str, horizon: str, count: int) -> None:
        for family in families:
            folder = out / f"{predictor}_{horizon}" / family
            records = run_cell(family, predictor, horizon, count, default_weight, args, folder)
            table[family][f"{predictor}:{horizon}"] = compare(records)

    run_table_cell(*cells[0])
    predictor, horizon, count = cells[0]
    for family in families:
        for weight in weights:
            folder = out / "sweep" / f"w{weight:g}" / family
            if weight == default_weight and count >= args.sweep_count:
                folder = out / f"{predictor}_{horizon}" / family  # the cell's run holds these
            records = run_cell(family, predictor, horizon, args.sweep_count, weight, args, folder)
            sweeps.setdefault(family, {})[weight] = records
    for cell in cells[1:]:
        run_table_cell(*cell)
    fronts = {family: frontier(sweep) for family, sweep in sweeps.items()}
    text = markdown(table, fronts, args)
    with atomic_path(out / "contingency.md") as tmp:
        Path(tmp).write_text(text)
    write_json(out / "contingency.json", {"table": table, "at_equal_progress": fronts})
    if sweeps:
        plot_frontier(sweeps, out / "contingency_frontier.png")
    print(text)


if __name__ == "__main__":
    main()
