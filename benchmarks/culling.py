"""TPP's planning time on recorded scenes with and without agent culling, paired: at the replan
`tpp plan` makes on each scene, plans alternate between culling (the planner as it is: only the
agents that can come near an ego node are predicted and costed) and all agents (the planner as
it was before culling), so both arms see the same machine. Per scene and predictor: agents,
agents kept, and the median and p99 of each step [ms]; whether both arms gave the same plan.

    taskset -c 0 python benchmarks/culling.py ../shared/data/nuscenes_mini \
        ../shared/data/commonroad_ngsim [--predictors kinematic,reactive,learned] [--repeats 10] \
        [--out ../runs/culling.json]
"""

from __future__ import annotations

import argparse
from unittest import mock

import numpy as np

import tpp.planner.tpp as tree_planner
from tpp.bench import PLAN_STEPS, recorded_sources
from tpp.config import PlannerConfig
from tpp.data.sources import load_scene
from tpp.io import write_json
from tpp.prediction.base import present_agents
from tpp.registry import make_predictor
from tpp.sampler.tree import sample_scene_tree

ARMS = ("all", "culled")


def paired_times(planner, scene, repeats: int) -> tuple[dict[str, dict[str, np.ndarray]], bool]:
    """`{arm: {step: (repeats,) ms}}` of alternating plans, after one of each to warm caches, and
    whether the arms' plans agree (stage nodes and trajectory)."""
    times = {arm: {step: [] for step in PLAN_STEPS} for arm in ARMS}
    plans = {}
    for repeat in range(repeats + 1):
        for arm in ARMS:
            if arm == "all":
                with mock.patch.object(tree_planner, "relevant_agents", lambda *args: None):
                    plan = planner.plan(scene)
            else:
                plan = planner.plan(scene)
            plans[arm] = plan
            for step in PLAN_STEPS:
                if repeat:
                    times[arm][step].append(plan.timing_ms[step])
    same = plans["all"].stage_nodes == plans["culled"].stage_nodes and np.array_equal(
        plans["all"].trajectory, plans["culled"].trajectory
    )
    return {arm: {k: np.array(v) for k, v in steps.items()} for arm, steps in times.items()}, same


def scene_row(source: str, predictors: list[str], repeats: int) -> dict:
    scene = load_scene(source)
    if scene.lane_map is not None:
        scene.lane_map.prepare()
    config = PlannerConfig()
    tree = sample_scene_tree(scene, config.sampler)
    kept = tree_planner.relevant_agents(scene, tree, config)
    row = {
        "source": source,
        "agents": int(present_agents(scene).num_agents),
        "agents_kept": int(kept.sum()),
    }
    for name in predictors:
        planner = tree_planner.TreePlanner("tpp", make_predictor(name, config.predictor), config)
        times, same = paired_times(planner, scene, repeats)
        row[name] = {
            arm: {
                "p50": {step: float(np.median(ms)) for step, ms in steps.items()},
                "p99": {step: float(np.percentile(ms, 99)) for step, ms in steps.items()},
            }
            for arm, steps in times.items()
        }
        row[name]["same_plan"] = same
    return row


def summary_table(rows: list[dict], predictors: list[str]) -> str:
    """Per dataset: scenes, agents, kept agents, and per predictor the median over scenes of the
    plan's p50, the largest p50 and the largest p99, all agents -> culled [ms]."""
    lines = [
        "| data | scenes | agents | kept | "
        + " | ".join(f"{name} p50 med / max, p99 max" for name in predictors)
        + " |",
        "|---" * (4 + len(predictors)) + "|",
    ]
    datasets = {"nuScenes-mini": "nuscenes", "NGSIM": "commonroad"}
    for label, key in datasets.items():
        group = [row for row in rows if key in row["source"]]
        if not group:
            continue
        agents = [row["agents"] for row in group]
        kept = [row["agents_kept"] for row in group]
        cells = []
        for name in predictors:

            def figures(arm: str, name: str = name, group: list = group) -> str:
                p50 = [row[name][arm]["p50"]["total"] for row in group]
                p99 = [row[name][arm]["p99"]["total"] for row in group]
                return f"{np.median(p50):.1f} / {max(p50):.1f}, {max(p99):.1f}"

            cells.append(f"{figures('all')} → {figures('culled')}")
        lines.append(
            f"| {label} | {len(group)} | {min(agents)}–{max(agents)} | {sum(kept)} of "
            f"{sum(agents)} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sources", nargs="+", help="scene files or folders")
    parser.add_argument("--predictors", default="kinematic,reactive,learned")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", default="../runs/culling.json")
    args = parser.parse_args()
    predictors = args.predictors.split(",")
    rows = []
    sources = recorded_sources(args.sources)
    for index, source in enumerate(sources):
        rows.append(scene_row(source, predictors, args.repeats))
        row = rows[-1]
        print(
            f"[{index + 1}/{len(sources)}] {source.split('/')[-1]} agents {row['agents']} kept "
            f"{row['agents_kept']} "
            + " ".join(
                f"{name} {row[name]['all']['p50']['total']:.1f}->"
                f"{row[name]['culled']['p50']['total']:.1f} ms"
                + ("" if row[name]["same_plan"] else " DIFFERENT PLAN")
                for name in predictors
            ),
            flush=True,
        )
        write_json(args.out, {"rows": rows, "predictors": predictors, "repeats": args.repeats})
    print(summary_table(rows, predictors))


if __name__ == "__main__":
    main()
