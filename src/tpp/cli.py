"""The `tpp` command line, generated from the configuration dataclasses.

Every field of `EvalConfig` (its `planner` and `sim` sections, and the eval fields) is settable by
dotted name: `--set planner.cost.collision=800` (repeatable) or `--config FILE.toml` with tables
`[planner.cost]`, `[sim]`, ... The common flags in `SHORTHANDS` are names for the same fields.
Precedence, lowest first: the dataclass defaults, `SIMULATOR_DEFAULTS`, the file, the shorthands,
`--set`. `tpp config show` prints every settable name with its default, as TOML.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import fields, replace
from pathlib import Path

from tqdm import tqdm

from tpp import __version__
from tpp.bench import SCENE_PREDICTORS, recorded_sources, run_benchmarks, scene_benchmark
from tpp.commands_learning import DEVICE_HELP, add_learning_commands, check_device
from tpp.config import PlannerConfig, PredictorConfig
from tpp.data.sources import expand_sources, load_episode_log, load_scene
from tpp.eval.experiment import add_experiment_command
from tpp.eval.highway import evaluate_highway, summarize_highway
from tpp.eval.resume import WHERE_IT_RUNS
from tpp.eval.runner import (
    EPISODES_FILE,
    OWN_DRIVERS,
    SIMULATORS,
    EvalConfig,
    evaluate,
    markdown_table,
    read_records,
    summarize,
)
from tpp.eval.view import DEFAULT_REPLAYS, view_eval, view_scenes
from tpp.io import atomic_path, write_json
from tpp.metrics.rollout import episode_metrics
from tpp.metrics.score import episode_score
from tpp.planner.export import plan_to_dict
from tpp.registry import (
    PLANNER_HELP,
    PLANNER_NAMES,
    PREDICTOR_HELP,
    check_predictor_names,
    make_planner,
    make_predictor,
)
from tpp.settings import (
    Shorthand,
    add_settings_arguments,
    apply_layers,
    settings_layers,
    to_toml,
)
from tpp.sim.closed_loop import AGENT_MODELS, SimConfig, Simulation, rollout, rollout_batch
from tpp.viz.film import save_side_by_side
from tpp.viz.plot import save_plan_png

# the settings each command reads (a dotted name outside them is an error, never ignored)
COMMAND_SECTIONS = {
    "plan": ("planner",),
    "bench": ("planner",),  # the --scenes rows; the standard size is fixed
    "sim": ("planner", "sim"),
    "eval": tuple(field.name for field in fields(EvalConfig)),
    "view": ("planner", "sim", "seeds"),  # with --scene; DIR replays with DIR/settings.json
    "config": tuple(field.name for field in fields(EvalConfig)),
}
# settings that differ from the dataclass default for one simulator (file and flags still win)
SIMULATOR_DEFAULTS = {"sumo": {"sim.spawn": 0}}  # SUMO re-simulates the logged traffic only
SETTINGS_HELP = (
    "Any setting: --set NAME=VALUE (repeatable) or --config FILE.toml; `tpp config show` lists "
    "every NAME with its default. Precedence: defaults < --config < the flags above < --set."
)


def positive_int(text: str) -> int:
    """An argument that must be a whole number >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def output_file(*suffixes: str):
    """An argument naming a file to write: one of `suffixes`, in a folder that exists."""

    def check(text: str) -> str:
        path = Path(text)
        if not path.name.lower().endswith(suffixes):
            raise argparse.ArgumentTypeError(f"{text}: want a {' or '.join(suffixes)} file")
        if not path.parent.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: no folder {path.parent}")
        return text

    return check


def parse_seeds(text: str) -> tuple[int, ...]:
    """`0,1,2` or a range `0-4` (both ends included), or a mix: `0-2,7`."""
    seeds: list[int] = []
    for part in text.replace(" ", "").split(","):
        low, dash, high = part.partition("-")
        try:
            seeds += list(range(int(low), int(high) + 1)) if dash else [int(part)]
        except ValueError:
            raise argparse.ArgumentTypeError(f"seeds {text!r}: write 0,1,2 or 0-4") from None
    if not seeds:
        raise argparse.ArgumentTypeError(f"seeds {text!r}: no seed")
    return tuple(seeds)


SIM_EVAL = ("sim", "eval", "view")  # the commands that run closed-loop episodes
SHORTHANDS = (
    Shorthand("--duration", "sim.duration", "simulated seconds", commands=SIM_EVAL),
    Shorthand("--replan", "sim.replan_interval", "replanning interval [s]", commands=SIM_EVAL),
    Shorthand(
        "--agents", "sim.agents", "the other road users", choices=AGENT_MODELS, commands=SIM_EVAL
    ),
    Shorthand(
        "--spawn",
        "sim.spawn",
        "extra reactive agents spawned near the ego (SUMO: 0)",
        commands=SIM_EVAL,
    ),
    Shorthand(
        "--brake-rate",
        "sim.brake_rate",
        "braking events per reactive agent and second (>= 4 m/s^2 for 1-3 s, unprompted)",
        commands=SIM_EVAL,
    ),
    Shorthand(
        "--inattentive",
        "sim.inattentive",
        "share of the reactive agents that do not yield to the ego about to cut into their path",
        commands=SIM_EVAL,
    ),
    Shorthand(
        "--no-policy",
        "sim.follow_policy",
        "follow the most likely branch past a stage boundary",
        const=False,
        commands=SIM_EVAL,
    ),
    Shorthand(
        "--unconditioned",
        "planner.predictor.is_ego_conditioned",
        "predict without ego-conditioning (ablation)",
        commands=("plan", "sim", "eval", "view"),
        const=False,
    ),
    Shorthand(
        "--device",
        "planner.predictor.device",
        DEVICE_HELP,
        commands=("plan", "sim", "eval", "bench", "view"),
    ),
    Shorthand("--seed", "planner.sampler.seed", "sampler seed", commands=("plan",)),
    Shorthand(
        "--seed", "sim.seed", "seed for spawning, braking events, inattention", commands=("sim",)
    ),
    Shorthand(
        "--seeds",
        "seeds",
        "one episode per seed (spawning, braking, inattention): 0,1,2 or a range 0-4",
        commands=("eval", "view"),
        parse=parse_seeds,
    ),
    Shorthand("--sim", "simulator", "the simulator", commands=("eval",), choices=SIMULATORS),
)


def add_settings(parser: argparse.ArgumentParser, command: str) -> None:
    """The shorthands of `command`, `--set` and `--config` on `parser`."""
    add_settings_arguments(
        parser,
        EvalConfig,
        [shorthand for shorthand in SHORTHANDS if command in shorthand.commands],
        SETTINGS_HELP,
        "planner.cost.collision=800",
        SIMULATOR_DEFAULTS,
    )


def settings_from_args(args: argparse.Namespace) -> EvalConfig:
    """The configuration of `args`: defaults, then the simulator's, the file, flags and `--set`."""
    layers = settings_layers(args, EvalConfig)
    simulator = layers[1].get("simulator", EvalConfig().simulator)  # the short flags' value
    sections = COMMAND_SECTIONS[args.command]
    for layer in layers:
        outside = [n for n in layer if n.split(".")[0] not in sections]
        if outside:
            raise ValueError(
                f"tpp {args.command} reads no {', '.join(outside)} (its settings: "
                f"{', '.join(sections)})"
            )
    config = apply_layers(EvalConfig(), [SIMULATOR_DEFAULTS.get(simulator, {}), *layers])
    if args.command != "config":  # a device this machine lacks fails before any work
        check_device(config.planner.predictor.device)
    return config


def _plan(args: argparse.Namespace) -> int:
    scene = load_scene(args.scene)
    planner = make_planner(args.planner, args.predictor, settings_from_args(args).planner)
    if scene.lane_map is not None:
        scene.lane_map.prepare()  # map preprocessing, once per map: not part of planning
    plan = planner.plan(scene)
    if args.json:
        write_json(args.json, plan_to_dict(plan))
    if args.png:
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
    predictors = tuple(name.strip() for name in args.predictors.split(",") if name.strip())
    check_predictor_names(predictors)  # refused now, not after the standard benchmarks
    sources = recorded_sources(args.scenes) if args.scenes else []
    planner = settings_from_args(args).planner
    if planner != PlannerConfig() and not sources:
        raise ValueError("tpp bench: planner settings apply to the --scenes rows; give --scenes")
    results: dict = run_benchmarks(repeats=args.repeats)
    if sources:
        with tqdm(total=len(sources) * len(predictors), desc="scenes", unit="plan") as bar:
            results["scenes"] = [
                scene_benchmark(
                    source, predictors, args.scene_repeats, lambda _: bar.update(1), planner
                )
                for source in sources
            ]
    if args.out:
        write_json(args.out, results)
    print(json.dumps({k: v for k, v in results.items() if k != "scenes"}, indent=1))
    if sources:
        print(scene_table(results["scenes"], predictors), end="")
    return 0


def scene_table(rows: list[dict], predictors: tuple[str, ...]) -> str:
    """Markdown: per scene its agents and each predictor's plan p50 / p99 [ms]."""
    head = "| scene | agents | " + " | ".join(f"{name} p50 / p99 [ms]" for name in predictors)
    lines = [head + " |", "|---|---|" + "---|" * len(predictors)]
    for row in rows:
        cells = [
            f"{row['plan_ms_p50'][name]:.1f} / {row['plan_ms_p99'][name]:.1f}"
            for name in predictors
        ]
        lines.append(
            f"| {Path(row['source']).name} | {row['agents']} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines) + "\n"


def _sim(args: argparse.Namespace) -> int:
    config = settings_from_args(args)
    sim = replace(config.sim, keep_plans=config.sim.keep_plans or bool(args.gif))
    simulation = Simulation.create(load_episode_log(args.scene, args.ego), sim)
    result = rollout(simulation, make_planner(args.planner, args.predictor, config.planner))
    metrics = episode_metrics(result)
    if args.gif:
        save_side_by_side({args.planner: result}, args.gif)
    if args.json:
        write_json(args.json, metrics)
    print(json.dumps(metrics, indent=1))
    return 0


def _eval(args: argparse.Namespace) -> int:
    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    config = settings_from_args(args)
    known = (*PLANNER_NAMES, *OWN_DRIVERS.get(config.simulator, ()))
    unknown = [p for p in planners if p not in known]
    if unknown:
        raise ValueError(f"unknown planner(s) {unknown}; choose from {', '.join(known)}")
    if any(p not in OWN_DRIVERS.get(config.simulator, ()) for p in planners):
        check_predictor_names((args.predictor,))
    if args.ego == "all":
        config = replace(config, all_egos=True)
    if config.simulator == "sumo":  # settings SUMO cannot honour fail now, not once per episode
        from tpp.integrations.commonroad_sumo import episode_config

        episode_config(config.sim)
        if args.ego:
            raise ValueError("--sim sumo drives the planning problem's ego only (no --ego)")
    if config.simulator != "highway":
        expand_sources(args.scenes)  # a missing or empty source fails before any episode runs
    with tqdm(desc="episodes", unit="ep") as bar:

        def start(todo: int, done: int) -> None:
            bar.total = todo
            bar.set_postfix_str(f"{done} done before" if done else "")
            bar.refresh()

        try:
            summary = evaluate(
                args.scenes,
                planners,
                args.predictor,
                args.out,
                config,
                workers=args.workers,
                ray_address=args.ray,
                batch=getattr(args, "batch", None),
                on_result=lambda record: bar.update(1),
                on_start=start,
            )
        except KeyboardInterrupt:
            bar.close()
            kept = len(read_records(Path(args.out) / EPISODES_FILE))
            print(
                f"interrupted: {kept} episodes kept in {args.out}/{EPISODES_FILE}; "
                "rerun the same command to resume",
                file=sys.stderr,
            )
            return 130
    report = json.loads((Path(args.out) / "summary.json").read_text())
    for failure in report["failures"]:
        first_line = (failure["error"].strip().splitlines() or [""])[-1]
        print(f"failed: {failure['key']}: {first_line}", file=sys.stderr)
    if not summary:
        print(
            f"tpp eval: error: no episode succeeded ({len(report['failures'])} failed)",
            file=sys.stderr,
        )
        return 1
    print(markdown_table(summary), end="")
    run = report["throughput"]
    if run["episodes"]:
        print(
            f"{run['episodes']} episodes in {run['wall_s'] / 60:.1f} min: "
            f"{run['episodes_per_minute']:.1f} episodes per minute ({run['workers']} worker(s))"
        )
    if report["failures"]:
        print(f"{len(report['failures'])} episodes failed (listed above, and in summary.json)")
    print(f"wrote {args.out}/summary.json, episodes.jsonl, summary.md, metrics.png")
    return 0


def _view(args: argparse.Namespace) -> int:
    if bool(args.dir) == bool(args.scene):
        raise ValueError("give an eval folder (tpp view DIR) or --scene SRC..., one of the two")
    given = {
        name: value for layer in settings_layers(args, EvalConfig) for name, value in layer.items()
    }
    outside = [name for name in given if name not in WHERE_IT_RUNS]
    if args.dir and outside:
        raise ValueError(
            f"DIR is replayed with {args.dir}/settings.json; settings ({', '.join(outside)}) "
            f"apply to --scene (with DIR: {', '.join(WHERE_IT_RUNS)} only)"
        )
    if args.dir and (args.planner or args.predictor):
        raise ValueError("--planner and --predictor apply to --scene (DIR names its own)")
    if args.scene and args.episode:
        raise ValueError("--episode names episodes of DIR, not of --scene")
    planners = [p.strip() for p in (args.planner or "tpp").split(",") if p.strip()]
    unknown = [p for p in planners if p not in PLANNER_NAMES]
    if unknown:
        raise ValueError(f"unknown planner(s) {unknown}; choose from {', '.join(PLANNER_NAMES)}")
    predictor = args.predictor or "reactive"
    if args.scene:
        check_predictor_names((predictor,))
        config = settings_from_args(args)
    try:
        import bokeh  # noqa: F401  (checked before any replay)
    except ImportError:
        raise ValueError("tpp view needs Bokeh: pip install 'tpp[view]'") from None
    options = {"workers": args.workers, "inline_bytes": int(args.inline_mb * 1e6)}
    with tqdm(desc="replays", unit="ep", delay=1.0) as bar:  # not shown for an early error

        def start(total: int) -> None:
            bar.total = total
            bar.refresh()

        def finished(record: dict) -> None:
            if "error" in record:
                bar.write(f"failed: {record['key']}: {record['error'].strip().splitlines()[-1]}")
            bar.update(1)

        options |= {"on_start": start, "on_result": finished}
        if args.dir:
            check_device(given.get("planner.predictor.device", "cpu"))
            report = view_eval(
                args.dir, args.out, args.replay, tuple(args.episode), given, **options
            )
        else:
            report = view_scenes(args.scene, planners, predictor, args.out, config, **options)
    if args.scene and not report["replayed"]:
        print("tpp view: error: no episode succeeded", file=sys.stderr)
        return 1
    files = Path(args.out).with_name(Path(args.out).stem + "_files")
    beside = (
        f" and {report['files']} files ({report['files_bytes'] / 1e6:.1f} MB) in {files}"
        if report["files"]
        else ""
    )
    print(
        f"wrote {args.out} ({report['page_bytes'] / 1e6:.1f} MB){beside}: "
        f"{report['episodes']} episodes, {report['replayed']} replayed"
    )
    if report["mismatched"]:
        print(
            f"{report['mismatched']} replays differ from their stored records (noted on the page)",
            file=sys.stderr,
        )
    return 0


DEMO_SCENE = "contingency:lead-brake?seed=0"  # TPP keeps its speed where NCR brakes hard
DEMO_COLUMNS = """Columns: score is the nuPlan-style closed-loop score, 0-100 (at-fault collisions,
the drivable area, direction and progress multiply; time to collision, speed-limit compliance,
progress against a reference driver and comfort are weighted; docs/score.md); collision % and
off-road % are percent of the simulated steps (10 Hz) on
which the ego touched another road user or left the drivable area; coverage is the number of 2 m
cells the ego's positions cover (BITS); progress [m] is the distance along the route; plan p50 and
p99 [ms] are percentiles of the planning time per replan (every 0.2 s; the three planners share
one learned predictor, which predicts for their replans in one batch, each taking a third).
"""


DEMO_FILM = """The film [demo.gif](demo.gif) drives the same episode three times on one clock,
one panel per planner: TPP (the tree policy: at each replan it keeps one branch per predicted
scenario and takes the one the traffic turns out to need), NCR (open loop on the same tree, the
plan of least worst-case cost) and NCG (open loop, the plan for the most likely scenario). Each
panel shows the ego (red) and its trail, the other road users (blue), and at the latest replan
(every 0.2 s) the ego tree (grey), the predicted scenario branches (green, darker where more
likely), the policy's branches (dashed orange), the branch it then drove (thick orange) and the
most likely plan (red); axes in metres. Its title names the moments the planner brakes harder than
3 m/s^2 or collides. The strips give, one line per planner, the ego's speed
[m/s], the gap to the nearest road user [m] (capped at 10 m) and the chosen plan's cost at each
replan, with the current time as a black cursor.
"""


def _demo(args: argparse.Namespace) -> int:
    check_device(args.device)
    out = Path(args.out)
    records, results = [], {}
    names = ("tpp", "ncr", "ncg")
    sim = SimConfig(duration=args.duration, keep_plans=True, spawn=0)
    simulations = [Simulation.create(load_episode_log(args.scene), sim) for _ in names]
    config = PlannerConfig(predictor=PredictorConfig(device=args.device))
    predictor = make_predictor(args.predictor, config.predictor)  # shared: predicts in one batch
    planners = [make_planner(name, predictor, config) for name in names]
    for name, simulation, result in zip(names, simulations, rollout_batch(simulations, planners)):
        metrics = {
            **episode_metrics(result),
            **episode_score(result, simulation.log, simulation.start),
        }
        records.append({"planner": name, **metrics, "plan_ms": result.plan_ms.tolist()})
        results[name] = result
    save_side_by_side(results, str(out / "demo.gif"))
    table = markdown_table(summarize(records))
    with atomic_path(out / "demo.md") as tmp:
        Path(tmp).write_text(
            f"# tpp demo: {args.scene}, predictor {args.predictor}, {args.duration:g} s\n\n"
            f"![TPP, NCR and NCG side by side](demo.gif)\n\n{DEMO_FILM}\n{table}\n{DEMO_COLUMNS}"
        )
    print(table, end="")
    print(f"wrote {out / 'demo.gif'} and {out / 'demo.md'}")
    return 0


def _highway(args: argparse.Namespace) -> int:
    from tpp.integrations.highway_env import HighwayConfig

    config = HighwayConfig(
        env_id=args.env, planner=args.planner, predictor=args.predictor, duration=args.duration
    )
    crashes: list[bool] = []
    with tqdm(total=args.episodes, desc="episodes", unit="ep") as bar:

        def finished(record: dict) -> None:
            crashes.append(bool(record["has_crash"]))
            bar.set_postfix_str(f"{sum(crashes)} crashed", refresh=False)
            bar.update(1)

        records = evaluate_highway(config, args.episodes, args.seed, on_result=finished)
    summary = {
        "env": args.env,
        "planner": args.planner,
        "predictor": "" if args.planner == "idm" else args.predictor,
        "policy_frequency": config.policy_frequency,
        "seed": args.seed,
        **summarize_highway(records),
    }
    if args.out:
        write_json(args.out, summary)
    print(json.dumps(summary, indent=1))
    return 0


def _config_show(args: argparse.Namespace) -> int:
    print(to_toml(settings_from_args(args)), end="")
    return 0


def _command(commands, name: str, help: str) -> argparse.ArgumentParser:
    return commands.add_parser(  # no abbreviations: --seed must not pass for --seeds
        name,
        help=help,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        allow_abbrev=False,
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tpp", description="Tree Policy Planning for autonomous vehicles"
    )
    parser.add_argument("--version", action="version", version=f"tpp {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    plan = _command(commands, "plan", "one planning call on a scene")
    plan.add_argument("--scene", default="synthetic:highway?seed=0", help="scene source (SRC)")
    plan.add_argument("--planner", default="tpp", choices=PLANNER_NAMES, help=PLANNER_HELP)
    plan.add_argument("--predictor", default="reactive", help=PREDICTOR_HELP)
    plan.add_argument("--json", type=output_file(".json"), help="write the plan as JSON here")
    plan.add_argument("--png", type=output_file(".png"), help="draw the plan here")
    add_settings(plan, "plan")
    plan.set_defaults(run=_plan)

    sim = _command(commands, "sim", "one closed-loop episode, animated")
    sim.add_argument("--scene", default="synthetic:merge?seed=0", help="scene source (SRC)")
    sim.add_argument("--planner", default="tpp", choices=PLANNER_NAMES, help=PLANNER_HELP)
    sim.add_argument("--predictor", default="reactive", help=PREDICTOR_HELP)
    sim.add_argument("--ego", default="", help="track id to drive ('': the logged ego)")
    sim.add_argument("--gif", type=output_file(".gif"), help="write an animation here")
    sim.add_argument("--json", type=output_file(".json"), help="write the metrics here")
    add_settings(sim, "sim")
    sim.set_defaults(run=_sim)

    evaluation = _command(commands, "eval", "closed-loop evaluation of planners on scenes")
    evaluation.add_argument(
        "--scenes", nargs="+", required=True, help="scene sources (SRC...); highway-env ids"
    )
    evaluation.add_argument(
        "--planners",
        default="tpp,nce,ncr,ncg",
        help=f"comma-separated; {PLANNER_HELP}; with --sim highway, idm is highway-env's own "
        "IDM/MOBIL driver instead",
    )
    evaluation.add_argument("--predictor", default="reactive", help=PREDICTOR_HELP)
    evaluation.add_argument("--out", required=True, help="output directory")
    evaluation.add_argument(
        "--ego", default="", help="track id to drive ('': the logged ego; 'all': every one)"
    )
    evaluation.add_argument(
        "--workers", type=positive_int, default=1, help="parallel episodes here"
    )
    evaluation.add_argument("--ray", help="run episodes on a Ray cluster ('auto', 'local')")
    evaluation.add_argument(
        "--batch",
        type=positive_int,
        metavar="N",
        default=argparse.SUPPRESS,
        help="episodes a worker steps side by side, their learned predictions batched "
        "(default: 8 with a learned predictor, else 1)",
    )
    add_settings(evaluation, "eval")
    evaluation.set_defaults(run=_eval)

    view = _command(
        commands, "view", "a self-contained HTML page to browse and replay an eval's episodes"
    )
    view.add_argument("dir", nargs="?", help="an eval output folder (tpp eval --out DIR)")
    view.add_argument(
        "--out", required=True, type=output_file(".html"), help="write the page here (FILE.html)"
    )
    view.add_argument(
        "--scene", nargs="+", help="instead of DIR: run fresh episodes of these sources (SRC...)"
    )
    view.add_argument(
        "--planner", help=f"with --scene: comma-separated (default tpp); {PLANNER_HELP}"
    )
    view.add_argument("--predictor", help=f"with --scene (default reactive); {PREDICTOR_HELP}")
    view.add_argument(
        "--replay",
        type=positive_int,
        default=DEFAULT_REPLAYS,
        help="with DIR: replay at most this many episodes, whole groups of one scene, ego and "
        "seed, collisions and the lowest scores first",
    )
    view.add_argument(
        "--episode",
        action="append",
        default=[],
        metavar="KEY",
        help="with DIR: replay this episode (its key in episodes.jsonl) and its group instead "
        "(repeatable)",
    )
    view.add_argument("--workers", type=positive_int, default=1, help="parallel replays here")
    view.add_argument(
        "--inline-mb",
        type=float,
        default=3.0,
        help="replay data up to this many MB goes into the page, the rest into FILE_files/",
    )
    add_settings(view, "view")
    view.set_defaults(run=_view)

    demo = _command(
        commands, "demo", "the main job: TPP, NCR and NCG side by side on one scene, filmed"
    )
    demo.add_argument("--scene", default=DEMO_SCENE, help="scene source (SRC)")
    demo.add_argument("--predictor", default="learned", help=PREDICTOR_HELP)
    demo.add_argument("--duration", type=float, default=8.0, help="simulated seconds")
    demo.add_argument("--out", default="out", help="output directory")
    demo.add_argument("--device", default="cpu", help=DEVICE_HELP)
    demo.set_defaults(run=_demo)

    bench = _command(
        commands, "bench", "median timings at the standard size (and on recorded scenes)"
    )
    bench.add_argument("--out", type=output_file(".json"), help="write the JSON here")
    bench.add_argument("--repeats", type=int, default=50, help="timed calls per figure")
    bench.add_argument(
        "--scenes", nargs="+", help="also time TPP at a replan of these recorded scenes (SRC...)"
    )
    bench.add_argument(
        "--predictors",
        default=",".join(SCENE_PREDICTORS),
        help="with --scenes: the predictors to time the plan with",
    )
    bench.add_argument(
        "--scene-repeats", type=int, default=10, help="with --scenes: timed plans per predictor"
    )
    add_settings(bench, "bench")
    bench.set_defaults(run=_bench)

    highway = _command(commands, "highway", "drive the ego of a highway-env environment")
    highway.add_argument("--env", default="highway-v0", help="highway-env id, e.g. merge-v0")
    highway.add_argument(
        "--planner",
        default="tpp",
        choices=PLANNER_NAMES,
        help="tpp, nce, ncr, ncg, pdm (PDM-Closed-style); idm here is highway-env's own "
        "IDM/MOBIL driver, not the route-following idm of the other commands",
    )
    highway.add_argument("--predictor", default="reactive", help=PREDICTOR_HELP)
    highway.add_argument("--episodes", type=int, default=10)
    highway.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i")
    highway.add_argument("--out", type=output_file(".json"), help="write the JSON here")
    highway.add_argument("--duration", type=float, help="episode limit [s] (None: the env's)")
    highway.set_defaults(run=_highway)

    config = _command(commands, "config", "the settings: `tpp config show` prints them as TOML")
    config.add_argument("action", choices=["show"], help="show: every setting and its value")
    config.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    config.add_argument("--config", metavar="FILE.toml", help="settings from a TOML file")
    config.set_defaults(run=_config_show)

    add_learning_commands(commands)
    add_experiment_command(commands, main)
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
