"""The closed-loop tables of the README: TPP, NCE, NCR, NCG x predictors on the shared nuScenes-mini
scenes (every qualifying vehicle as the ego) and the NGSIM scenes, reactive agents with spawning.

    python benchmarks/closed_loop.py --data ../shared/data --out results/closed_loop
        [--predictors kinematic,reactive] [--planners tpp,nce,ncr,ncg] [--replan 0.2]
        [--no-policy] [--spawn 4] [--workers 1] [--collision-weight 500] [--brake-rate 0]
        [--inattentive 0] [--kinematic-brake 3.0]

Each (dataset, predictor) pair is one resumable `tpp eval` output directory; the combined table
is written to `OUT/tables.md`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tpp.config import CostWeights, PlannerConfig, PredictorConfig
from tpp.eval.experiment import (
    DATASETS,
    closed_loop_markdown,
    closed_loop_verdicts,
    tpp_against_baselines,
)
from tpp.eval.runner import EvalConfig, evaluate, latest_records, read_records
from tpp.sim.closed_loop import SimConfig

PLANNERS = ["tpp", "nce", "ncr", "ncg"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default="../shared/data")
    parser.add_argument("--out", default="../runs/closed_loop")
    parser.add_argument("--predictors", default="kinematic,reactive")
    parser.add_argument("--replan", type=float, default=0.2)
    parser.add_argument("--no-policy", action="store_true")
    parser.add_argument("--spawn", type=int, default=4)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--planners", default=",".join(PLANNERS))
    parser.add_argument("--seeds", default="0,1", help="spawning seeds: episodes per ego")
    parser.add_argument(
        "--collision-weight",
        type=float,
        default=CostWeights().collision,
        help="weight of the collision cost term (CostWeights.collision)",
    )
    parser.add_argument(
        "--brake-rate",
        type=float,
        default=0.0,
        help="unprompted braking events per reactive agent and second (SimConfig.brake_rate)",
    )
    parser.add_argument(
        "--inattentive",
        type=float,
        default=0.0,
        help="share of the reactive agents that do not yield to the ego (SimConfig.inattentive)",
    )
    parser.add_argument(
        "--kinematic-brake",
        type=float,
        default=PredictorConfig().brake_decel,
        help="deceleration [m/s^2] of the kinematic predictor's braking mode",
    )
    args = parser.parse_args()
    planners = args.planners.split(",")
    out = Path(args.out)
    table: dict[str, dict[str, dict]] = {}
    paired: dict[str, dict[str, dict]] = {}
    for dataset, (folder, all_egos, duration) in DATASETS.items():
        for predictor in args.predictors.split(","):
            sim = SimConfig(
                duration=duration,
                replan_interval=args.replan,
                spawn=args.spawn,
                follow_policy=not args.no_policy,
                brake_rate=args.brake_rate,
                inattentive=args.inattentive,
            )
            seeds = tuple(int(seed) for seed in args.seeds.split(","))
            cost = CostWeights(collision=args.collision_weight)
            config = EvalConfig(
                sim=sim,
                planner=PlannerConfig(
                    cost=cost,
                    predictor=PredictorConfig(brake_decel=args.kinematic_brake),
                ),
                all_egos=all_egos,
                seeds=seeds,
            )
            summary = evaluate(
                [str(Path(args.data) / folder)],
                planners,
                predictor,
                out / f"{folder}_{predictor}",
                config,
                workers=args.workers,
            )
            table.setdefault(dataset, {})[predictor] = summary
            records = latest_records(read_records(out / f"{folder}_{predictor}" / "episodes.jsonl"))
            paired.setdefault(dataset, {})[predictor] = tpp_against_baselines(records, planners)
            print(closed_loop_markdown({dataset: {predictor: summary}}), flush=True)
    custom_collision = args.collision_weight != CostWeights().collision
    custom_brake = args.kinematic_brake != PredictorConfig().brake_decel
    kinematic_options = [f"braking mode {args.kinematic_brake} m/s^2"] if custom_brake else []
    heading = (
        f"replan {args.replan} s, reactive agents, {args.spawn} spawned, "
        f"{'most likely branch' if args.no_policy else 'policy'} past stage boundaries"
        f"{f', collision cost weight {args.collision_weight}' if custom_collision else ''}"
        f"{f', {args.brake_rate} braking events per agent-second' if args.brake_rate else ''}"
        f"{f', {args.inattentive:.0%} of the agents inattentive' if args.inattentive else ''}"
        f"{', kinematic predictor: ' + ', '.join(kinematic_options) if kinematic_options else ''}"
        "\n\n"
    )
    text = heading + closed_loop_markdown(table) + "\n" + closed_loop_verdicts(paired)
    (out / "tables.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
