"""The `tpp` command line. Heavy imports happen inside the commands."""

from __future__ import annotations

import argparse
import json
import sys


def _plan(args: argparse.Namespace) -> int:
    from tpp.data.sources import load_scene
    from tpp.planner.export import plan_to_dict
    from tpp.registry import make_planner

    scene = load_scene(args.scene)
    config = _planner_config(args, seed=args.seed)
    planner = make_planner(args.planner, args.predictor, config)
    if scene.lane_map is not None:
        scene.lane_map.prepare()  # map preprocessing, once per map: not part of planning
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


def _planner_config(args: argparse.Namespace, seed: int = 0):
    from tpp.config import CostWeights, PlannerConfig, PredictorConfig, SamplerConfig

    defaults = CostWeights()
    corridor = getattr(args, "route_corridor", None)
    closest = getattr(args, "collision_closest_pair", None)
    return PlannerConfig(
        sampler=SamplerConfig(seed=seed),
        cost=CostWeights(
            route_heading=getattr(args, "route_heading", 0.0),
            route_corridor=defaults.route_corridor if corridor is None else corridor,
            collision_closest_pair=defaults.collision_closest_pair if closest is None else closest,
        ),
        predictor=PredictorConfig(
            is_ego_conditioned=not args.unconditioned,
            carry_braking=getattr(args, "carry_braking", False),
        ),
    )


def _sim_config(args: argparse.Namespace, keep_plans: bool = False):
    from tpp.sim.closed_loop import SimConfig

    return SimConfig(
        duration=args.duration,
        replan_interval=args.replan,
        agents=args.agents,
        follow_policy=not args.no_policy,
        spawn=_spawn(args),
        seed=args.seed,
        brake_rate=args.brake_rate,
        inattentive=args.inattentive,
        keep_plans=keep_plans,
    )


def _spawn(args: argparse.Namespace) -> int:
    """--spawn, by default 4 extra agents in the built-in simulator and none in SUMO."""
    if args.spawn is not None:
        return args.spawn
    return 0 if getattr(args, "sim", "builtin") == "sumo" else 4


def _sim(args: argparse.Namespace) -> int:
    from tpp.data.sources import load_episode_log
    from tpp.metrics.rollout import episode_metrics
    from tpp.registry import make_planner
    from tpp.sim.closed_loop import Simulation, rollout

    simulation = Simulation.create(
        load_episode_log(args.scene, args.ego), _sim_config(args, bool(args.gif))
    )
    planner = make_planner(args.planner, args.predictor, _planner_config(args))
    result = rollout(simulation, planner)
    metrics = episode_metrics(result)
    if args.gif:
        from tpp.viz.animate import save_rollout_gif

        save_rollout_gif(result, args.gif)
    if args.json:
        from tpp.io import write_json

        write_json(args.json, metrics)
    print(json.dumps(metrics, indent=1))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tpp.data.sources import expand_sources
    from tpp.eval.runner import EvalConfig, evaluate, markdown_table

    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    from tpp.planner.tpp import PLANNER_NAMES

    unknown = [p for p in planners if p not in PLANNER_NAMES]
    if unknown:
        raise ValueError(f"unknown planner(s) {unknown}; choose from {', '.join(PLANNER_NAMES)}")
    seeds = tuple(int(seed) for seed in args.seeds.split(","))
    config = EvalConfig(
        sim=_sim_config(args),
        planner=_planner_config(args),
        all_egos=args.ego == "all",
        seeds=seeds,
        simulator=args.sim,
    )
    if args.sim == "sumo":  # settings SUMO cannot honour fail now, not once per episode
        from tpp.integrations.commonroad_sumo import episode_config

        episode_config(config.sim)
        if args.ego:
            raise ValueError("--sim sumo drives the planning problem's ego only (no --ego)")
    total = len(expand_sources(args.scenes)) * len(planners) * len(seeds)
    with tqdm(total=total if args.ego != "all" else None, desc="episodes", unit="ep") as bar:
        summary = evaluate(
            args.scenes,
            planners,
            args.predictor,
            args.out,
            config,
            workers=args.workers,
            ray_address=args.ray,
            on_result=lambda record: bar.update(1),
        )
    print(markdown_table(summary), end="")
    print(f"wrote {args.out}/summary.json, episodes.jsonl, summary.md, metrics.png")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tpp.config import PlannerConfig
    from tpp.data.sources import load_episode_log
    from tpp.eval.runner import markdown_table, summarize
    from tpp.metrics.rollout import episode_metrics
    from tpp.registry import make_planner
    from tpp.sim.closed_loop import SimConfig, Simulation, rollout
    from tpp.viz.animate import save_rollout_gif

    out = Path(args.out)
    records = []
    for name in ("tpp", "ncr", "ncg"):
        simulation = Simulation.create(
            load_episode_log(args.scene),
            SimConfig(duration=args.duration, keep_plans=name == "tpp"),
        )
        result = rollout(simulation, make_planner(name, args.predictor, PlannerConfig()))
        metrics = episode_metrics(result)
        records.append({"planner": name, **metrics, "plan_ms": result.plan_ms.tolist()})
        if name == "tpp":
            save_rollout_gif(result, str(out / "demo.gif"))
    table = markdown_table(summarize(records))
    from tpp.io import atomic_path

    with atomic_path(out / "demo.md") as tmp:
        Path(tmp).write_text(f"{args.scene}, predictor {args.predictor}\n\n" + table)
    print(table, end="")
    print(f"wrote {out / 'demo.gif'} and {out / 'demo.md'}")
    return 0


def _highway(args: argparse.Namespace) -> int:
    from tpp.eval.highway import evaluate_highway
    from tpp.integrations.highway_env import HighwayConfig, summarize

    config = HighwayConfig(
        env_id=args.env, planner=args.planner, predictor=args.predictor, duration=args.duration
    )
    records = evaluate_highway(config, args.episodes, args.seed)
    summary = {
        "env": args.env,
        "planner": args.planner,
        "predictor": "" if args.planner == "idm" else args.predictor,
        "policy_frequency": config.policy_frequency,
        "seed": args.seed,
        **summarize(records),
    }
    if args.out:
        from tpp.io import write_json

        write_json(args.out, summary)
    print(json.dumps(summary, indent=1))
    return 0


def _add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--predictor",
        default="reactive",
        help="cv, ctr, kinematic, kinematic-single, reactive, reactive-brake, learned, raster, "
        "predictionnet or a checkpoint path",
    )
    parser.add_argument("--duration", type=float, default=8.0, help="simulated seconds")
    parser.add_argument(
        "--unconditioned", action="store_true", help="predict without ego-conditioning (ablation)"
    )
    parser.add_argument("--replan", type=float, default=0.2, help="replanning interval [s]")
    parser.add_argument("--agents", default="reactive", choices=["reactive", "log"])
    parser.add_argument(
        "--spawn",
        type=int,
        default=None,
        help="extra agents spawned near the ego (reactive agents; default 4, none with --sim sumo)",
    )
    parser.add_argument(
        "--brake-rate",
        type=float,
        default=0.0,
        help="braking events per reactive agent and second: it brakes at >= 4 m/s^2 for 1-3 s "
        "unprompted (default 0: never)",
    )
    parser.add_argument(
        "--inattentive",
        type=float,
        default=0.0,
        help="share of the reactive agents that do not yield to the ego about to cut into their "
        "path (they brake for its box only; default 0)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed for spawning, braking events and inattention"
    )
    parser.add_argument(
        "--ego", default="", help="track id to drive (default: the logged ego); eval: 'all'"
    )
    parser.add_argument(
        "--no-policy",
        action="store_true",
        help="follow the most likely branch past a stage boundary",
    )
    parser.add_argument(
        "--route-heading",
        type=float,
        default=0.0,
        help="cost weight of the heading error against the route's direction (default 0: off)",
    )
    parser.add_argument(
        "--route-corridor",
        type=float,
        help="the ego's distance [m] from its route at which the route heading cost is off (default 4)",
    )
    parser.add_argument(
        "--collision-closest-pair",
        action=argparse.BooleanOptionalAction,
        help="collision cost from the closest circle pair of two boxes (default; "
        "--no-collision-closest-pair: their sum over the circles)",
    )
    parser.add_argument(
        "--carry-braking",
        action="store_true",
        help="the kinematic predictor carries an agent's braking under way on for 1 s",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tpp", description="Tree Policy Planning for autonomous vehicles"
    )
    commands = parser.add_subparsers(dest="command", required=True)

    plan = commands.add_parser("plan", help="one planning call on a scene")
    plan.add_argument("--scene", default="synthetic:highway?seed=0", help="scene source (SRC)")
    plan.add_argument("--planner", default="tpp", choices=["tpp", "nce", "ncr", "ncg"])
    plan.add_argument(
        "--predictor",
        default="reactive",
        help="cv, ctr, kinematic, kinematic-single, reactive, reactive-brake, learned, raster, "
        "predictionnet or a checkpoint path",
    )
    plan.add_argument("--seed", type=int, default=0, help="sampler seed")
    plan.add_argument(
        "--unconditioned", action="store_true", help="predict without ego-conditioning (ablation)"
    )
    plan.add_argument("--json", help="write the plan as JSON here")
    plan.add_argument("--png", help="draw the plan here")
    plan.set_defaults(run=_plan)

    sim = commands.add_parser("sim", help="one closed-loop episode, animated")
    sim.add_argument("--scene", default="synthetic:merge?seed=0", help="scene source (SRC)")
    sim.add_argument("--planner", default="tpp", choices=["tpp", "nce", "ncr", "ncg"])
    sim.add_argument("--gif", help="write an animation here")
    sim.add_argument("--json", help="write the metrics here")
    _add_sim_arguments(sim)
    sim.set_defaults(run=_sim)

    evaluation = commands.add_parser("eval", help="closed-loop evaluation of planners on scenes")
    evaluation.add_argument("--scenes", nargs="+", required=True, help="scene sources (SRC...)")
    evaluation.add_argument("--planners", default="tpp,nce,ncr,ncg")
    evaluation.add_argument("--out", required=True, help="output directory")
    evaluation.add_argument(
        "--workers", type=int, default=1, help="parallel episodes on this machine"
    )
    evaluation.add_argument("--seeds", default="0", help="spawning seeds, one episode each: 0,1,2")
    evaluation.add_argument(
        "--ray", help="run episodes on a Ray cluster at this address ('auto', 'local')"
    )
    evaluation.add_argument(
        "--sim",
        default="builtin",
        choices=["builtin", "sumo"],
        help="the built-in simulator, or SUMO (commonroad-sumo) on CommonRoad scenes",
    )
    _add_sim_arguments(evaluation)
    evaluation.set_defaults(run=_eval)

    demo = commands.add_parser(
        "demo", help="the main job: a closed-loop drive on a synthetic scene"
    )
    demo.add_argument("--scene", default="synthetic:merge?seed=0")
    demo.add_argument("--predictor", default="learned")
    demo.add_argument("--duration", type=float, default=8.0)
    demo.add_argument("--out", default="out")
    demo.set_defaults(run=_demo)

    bench = commands.add_parser("bench", help="median timings at the standard size")
    bench.add_argument("--out", help="write the JSON here")
    bench.add_argument("--repeats", type=int, default=50)
    bench.set_defaults(run=_bench)

    highway = commands.add_parser(
        "highway", help="drive the ego of a highway-env environment (extra: highway)"
    )
    highway.add_argument("--env", default="highway-v0", help="highway-env id, e.g. merge-v0")
    highway.add_argument(
        "--planner",
        default="tpp",
        choices=["tpp", "nce", "ncr", "ncg", "idm"],
        help="idm: highway-env's own IDM/MOBIL driver",
    )
    highway.add_argument("--episodes", type=int, default=10)
    highway.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i")
    highway.add_argument("--out", help="write the JSON here")
    highway.add_argument(
        "--predictor",
        default="reactive",
        help="cv, ctr, kinematic, kinematic-single, reactive, reactive-brake, learned or a path",
    )
    highway.add_argument(
        "--duration", type=float, help="episode limit [s] (default: the environment's)"
    )
    highway.set_defaults(run=_highway)

    from tpp.commands_learning import add_learning_commands

    add_learning_commands(commands)
    from tpp.eval.experiment import add_experiment_command

    add_experiment_command(commands)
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
