"""The NGSIM scenes in the built-in simulator and in SUMO, side by side: TPP, NCE, NCR, NCG.

    python benchmarks/sumo_ngsim.py --data ../shared/data --out ../runs/sumo_ngsim
        [--planners tpp,nce,ncr,ncg] [--predictor kinematic] [--duration 8] [--every K]

The planning problem's ego of each scene drives for `--duration` seconds, replanning every 0.2 s,
among the recorded vehicles: in the built-in simulator as IDM-reactive agents along their logged
paths, in SUMO (commonroad-sumo) as SUMO vehicles on their recorded routes; no agents are spawned
in either, so both start from the same traffic. Each simulator is one resumable `tpp eval` output
directory (`OUT/builtin`, `OUT/sumo`); the side-by-side table goes to `OUT/summary.md`, with the
drivability checker's collision and off-road rates of the SUMO episodes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from tpp.data.sources import expand_sources
from tpp.eval.resume import EPISODES_FILE, finished_keys
from tpp.eval.runner import (
    OPTIONAL_RATES,
    SUMMARY_KEYS,
    EvalConfig,
    evaluate,
    plan_episodes,
    read_records,
)
from tpp.io import atomic_path
from tpp.sim.closed_loop import SimConfig

PLANNERS = ["tpp", "nce", "ncr", "ncg"]
SIMULATORS = ("builtin", "sumo")
COLUMNS = (*SUMMARY_KEYS, *OPTIONAL_RATES)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default="../shared/data")
    parser.add_argument("--out", default="../runs/sumo_ngsim")
    parser.add_argument("--planners", default=",".join(PLANNERS))
    parser.add_argument("--predictor", default="kinematic")
    parser.add_argument("--duration", type=float, default=8.0, help="simulated seconds")
    parser.add_argument(
        "--every", type=int, default=1, help="a fixed subset: every K-th scene, sorted by name"
    )
    args = parser.parse_args()
    planners = args.planners.split(",")
    scenes = expand_sources([str(Path(args.data) / "commonroad_ngsim")])[:: args.every]
    out = Path(args.out)
    summaries = {}
    sim = SimConfig(duration=args.duration, spawn=0)
    for simulator in SIMULATORS:
        wanted = {
            e.key for e in plan_episodes(scenes, planners, args.predictor, False, sim=simulator)
        }
        done = finished_keys(out / simulator / EPISODES_FILE) & wanted  # resumed: already there
        with tqdm(total=len(wanted), initial=len(done), desc=simulator, unit="ep") as bar:
            summaries[simulator] = evaluate(
                scenes,
                planners,
                args.predictor,
                out / simulator,
                EvalConfig(sim=sim, simulator=simulator),
                on_result=lambda record, bar=bar: bar.update(1),
            )
    table = side_by_side(summaries, planners)
    notes = sumo_notes(out / "sumo")
    subset = f" (every {args.every}-th by name)" if args.every > 1 else ""
    header = (
        f"{len(scenes)} NGSIM scenes{subset}, planning problem's ego, {args.duration:g} s, replanning "
        f"every 0.2 s, predictor {args.predictor}, no spawned agents. dc = the drivability "
        "checker's judgement of the same SUMO episodes.\n\n"
    )
    with atomic_path(out / "summary.md") as tmp:
        Path(tmp).write_text(header + table + "\n" + notes)
    print(header + table + "\n" + notes, end="")


def side_by_side(summaries: dict[str, dict], planners: list[str]) -> str:
    lines = [
        "| planner | simulator | collision % | off-road % | coverage | progress [m] | episodes "
        "| plan p50 [ms] | plan p99 [ms] | dc collision % | dc off-road % |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for planner in planners:
        for simulator, summary in summaries.items():
            row = summary.get(planner)
            if row is None:
                continue
            cells = [_cell(row, column) for column in COLUMNS]
            lines.append(f"| {planner} | {simulator} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def sumo_notes(sumo_dir: Path) -> str:
    """How many recorded vehicles SUMO took in, and the episodes that failed."""
    records = read_records(sumo_dir / "episodes.jsonl")
    finished = [r for r in records if "error" not in r]
    summary_path = sumo_dir / "summary.json"
    failures = json.loads(summary_path.read_text())["failures"] if summary_path.exists() else []
    recorded = sum(r["recorded_agents"] for r in finished)
    simulated = sum(r["simulated_agents"] for r in finished)
    lines = [
        f"SUMO took in {simulated} of the {recorded} recorded vehicles over the finished episodes "
        f"({100 * simulated / max(recorded, 1):.1f} %; commonroad-sumo finds no route for the "
        "rest, which then are absent from the SUMO episode).",
        f"Failed SUMO episodes: {len(failures)}.",
    ]
    lines += [f"- `{Path(f['key'].split('|')[0]).name}`: {f['error']}" for f in failures]
    return "\n".join(lines) + "\n"


def _cell(row: dict, column: str) -> str:
    if column not in row:
        return "–"
    return f"{row[column]:.0f}" if column == "episodes" else f"{row[column]:.2f}"


if __name__ == "__main__":
    main()
