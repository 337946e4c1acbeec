"""The `tpp` command line. Heavy imports happen inside the commands."""

from __future__ import annotations

import argparse
import json
import sys


def _plan(args: argparse.Namespace) -> int:
    from tpp.config import PlannerConfig, SamplerConfig
    from tpp.data.sources import load_scene
    from tpp.planner.tpp import make_planner
    from tpp.report import plan_to_dict

    scene = load_scene(args.scene)
    config = PlannerConfig(sampler=SamplerConfig(seed=args.seed))
    planner = make_planner(args.planner, args.predictor, config)
    plan = planner.plan(scene)
    data = plan_to_dict(plan)
    if args.json:
        from tpp.io import write_json

        write_json(args.json, data)
    if args.png:
        from tpp.viz.plot import save_plan_png

        save_plan_png(scene, plan, args.png)
    nodes = sum(stage.num_nodes for stage in plan.ego_tree.stages)
    leaves = plan.scenario_tree.stages[-1].num_modes
    print(
        f"{scene.name}: {args.planner} with {args.predictor}, {nodes} ego nodes, {leaves} scenario leaves"
    )
    print(
        "cost terms of the plan: " + ", ".join(f"{k} {v:.2f}" for k, v in plan.cost_terms.items())
    )
    print("timing [ms]: " + ", ".join(f"{k} {v:.2f}" for k, v in plan.timing_ms.items()))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from tpp.bench import run_benchmarks
    from tpp.io import write_json

    results = run_benchmarks(repeats=args.repeats)
    if args.out:
        write_json(args.out, results)
    print(json.dumps(results, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tpp", description="Tree Policy Planning for autonomous vehicles"
    )
    commands = parser.add_subparsers(dest="command", required=True)

    plan = commands.add_parser("plan", help="one planning call on a scene")
    plan.add_argument("--scene", default="synthetic:highway?seed=0", help="scene source (SRC)")
    plan.add_argument("--planner", default="tpp", choices=["tpp", "nce", "ncr", "ncg"])
    plan.add_argument("--predictor", default="reactive", help="cv, kinematic, reactive")
    plan.add_argument("--seed", type=int, default=0, help="sampler seed")
    plan.add_argument("--json", help="write the plan as JSON here")
    plan.add_argument("--png", help="draw the plan here")
    plan.set_defaults(run=_plan)

    bench = commands.add_parser("bench", help="median timings at the standard size")
    bench.add_argument("--out", help="write the JSON here")
    bench.add_argument("--repeats", type=int, default=50)
    bench.set_defaults(run=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except ValueError as error:
        print(f"tpp {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
