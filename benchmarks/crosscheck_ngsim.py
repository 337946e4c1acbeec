"""Our collision and off-road tests against the CommonRoad drivability checker on the NGSIM scenes.

python benchmarks/crosscheck_ngsim.py [--scenes DIR] [--limit N] [--out FILE] [--workers N]

Per scene, five episodes: one closed-loop (TPP, kinematic predictor, reactive agents, 8 s from the
planning problem's initial state) and four constant-velocity egos through the recorded traffic,
which ignore it and so collide and leave the road: at the initial speed and heading (`cv`), faster
(`cv_fast`: 1.5 times the initial speed + 3 m/s) and turned 0.2 rad to either side (`cv_left`,
`cv_right`). Writes every scene's `crosscheck` result and the totals as JSON (`--out`, default
`crosscheck_ngsim.json`) and prints the totals as Markdown. Needs `pip install 'tpp[commonroad]'`.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from tpp.eval.pool import process_map

DEFAULT_SCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "commonroad_ngsim"
TESTS = ("collision", "offroad", "road_edge")
COUNTS = ("both", "ours_only", "theirs_only", "neither")
VARIANTS = ("closed_loop", "cv", "cv_fast", "cv_left", "cv_right")
AREA_EPS = 1e-6  # [m^2] less ego area than this outside a road counts as inside it


def run_scene(path: str) -> dict:
    """Every variant's `crosscheck` result for one scenario file (or the error that stopped it)."""
    from tpp.data.sources import load_log
    from tpp.metrics.crosscheck import constant_velocity_rollout, crosscheck
    from tpp.registry import make_planner
    from tpp.sim.closed_loop import SimConfig, Simulation, rollout
    from tpp.types import State

    started = time.perf_counter()
    out: dict = {"scene": Path(path).name}
    try:
        log = load_log(path)
        # the planning problem's ego exists at step 0 only, so the episode starts there
        simulation = Simulation.create(log, SimConfig(duration=8.0, start_step=0, spawn=0))
        initial_speed = float(log.states[log.ego_index, 0, State.V])
        rollouts = {
            "closed_loop": rollout(simulation, make_planner("tpp", "kinematic")),
            "cv": constant_velocity_rollout(log),
            "cv_fast": constant_velocity_rollout(log, speed=1.5 * initial_speed + 3.0),
            "cv_left": constant_velocity_rollout(log, yaw_offset=0.2),
            "cv_right": constant_velocity_rollout(log, yaw_offset=-0.2),
        }
        out["variants"] = {name: crosscheck(result, path) for name, result in rollouts.items()}
    except Exception as error:  # one bad scene must not stop the comparison
        out["error"] = f"{type(error).__name__}: {error}"
    out["seconds"] = round(time.perf_counter() - started, 2)
    return out


def causes(result: dict) -> dict[str, int]:
    """Off-road disagreements of one `crosscheck` result by cause, from the ego area outside each
    road: whether the two roads differ there, or the tests differ on the same geometry."""
    counts = dict.fromkeys(
        (
            "theirs_only_corners_inside_edge_crossed",
            "theirs_only_their_road_smaller",
            "ours_only_our_road_smaller",
            "ours_only_other",
        ),
        0,
    )
    offroad = result["offroad"]
    for t in offroad["theirs_only_steps"]:
        outside_ours, _ = offroad["outside_m2"][str(t)]
        key = "corners_inside_edge_crossed" if outside_ours > AREA_EPS else "their_road_smaller"
        counts[f"theirs_only_{key}"] += 1
    for t in offroad["ours_only_steps"]:
        _, outside_theirs = offroad["outside_m2"][str(t)]
        counts[
            "ours_only_our_road_smaller" if outside_theirs <= AREA_EPS else "ours_only_other"
        ] += 1
    return counts


def totals(scenes: list[dict]) -> dict:
    """Per variant and test: summed confusion counts, step agreement, episodes flagged by either
    side and agreement on whether an episode has any flagged step; off-road disagreement causes."""
    out: dict = {}
    for variant in VARIANTS:
        results = [s["variants"][variant] for s in scenes if "variants" in s]
        row: dict = {"episodes": len(results), "steps": sum(r["steps"] for r in results)}
        for test in TESTS:
            counts = {c: sum(r[test][c] for r in results) for c in COUNTS}
            ours = np.array([r[test]["both"] + r[test]["ours_only"] > 0 for r in results])
            theirs = np.array([r[test]["both"] + r[test]["theirs_only"] > 0 for r in results])
            row[test] = {
                **counts,
                "agreement": (counts["both"] + counts["neither"]) / max(row["steps"], 1),
                "min_episode_agreement": min((r[test]["agreement"] for r in results), default=1.0),
                "episodes_ours": int(ours.sum()),
                "episodes_theirs": int(theirs.sum()),
                "episode_agreement": float((ours == theirs).mean()) if len(results) else 1.0,
            }
        row["offroad_causes"] = {}
        for result in results:
            for cause, count in causes(result).items():
                row["offroad_causes"][cause] = row["offroad_causes"].get(cause, 0) + count
        out[variant] = row
    return out


def markdown(summary: dict) -> str:
    lines = [
        "| episodes | test | steps | agreement % | both | ours only | theirs only | neither "
        "| episodes flagged ours / theirs |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for variant, row in summary.items():
        for test in TESTS:
            cell = row[test]
            lines.append(
                f"| {variant} ({row['episodes']}) | {test} | {row['steps']} "
                f"| {100 * cell['agreement']:.2f} | {cell['both']} | {cell['ours_only']} "
                f"| {cell['theirs_only']} | {cell['neither']} "
                f"| {cell['episodes_ours']} / {cell['episodes_theirs']} |"
            )
    lines += ["", "| episodes | off-road disagreement cause | steps |", "|---|---|---|"]
    for variant, row in summary.items():
        for cause, count in row["offroad_causes"].items():
            if count:
                lines.append(f"| {variant} | {cause} | {count} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=str(DEFAULT_SCENES), help="directory of .xml.gz files")
    parser.add_argument("--limit", type=int, help="only the first N files (sorted)")
    parser.add_argument("--out", default="crosscheck_ngsim.json")
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    args = parser.parse_args()
    from tpp.data.sources import iter_sources
    from tpp.io import write_json

    files = iter_sources(args.scenes)[: args.limit]
    if not files:
        raise SystemExit(f"no CommonRoad files in {args.scenes}")
    started = time.perf_counter()
    scenes = list(process_map(run_scene, files, args.workers, is_ordered=True))
    failed = [s for s in scenes if "error" in s]
    summary = totals(scenes)
    write_json(
        args.out,
        {
            "scenes_dir": args.scenes,
            "files": len(files),
            "failed": [{"scene": s["scene"], "error": s["error"]} for s in failed],
            "seconds": round(time.perf_counter() - started, 1),
            "totals": summary,
            "scenes": scenes,
        },
    )
    print(f"{len(files)} scenes ({len(failed)} failed) in {time.perf_counter() - started:.0f} s")
    for scene in failed:
        print(f"  {scene['scene']}: {scene['error']}")
    print(markdown(summary))


if __name__ == "__main__":
    main()
