"""Median timings at the standard size (DESIGN section 7), for `tpp bench` and `benchmarks/`, and
the planner's time at a replan of recorded scenes (`tpp bench --scenes SRC...`).

Standard size: 2 stages x 1 s at 0.1 s, <= 10 children per ego node (<= 100 leaves), 4 joint modes
per stage (16 scenario leaves), 12 agents, on the synthetic highway. Run it pinned to one core
(`taskset -c 0 tpp bench`) to compare with the one-core targets.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from tpp.config import PlannerConfig
from tpp.data.sources import expand_sources, is_synthetic, load_scene, log_from_scene
from tpp.data.synthetic import parse_source
from tpp.planner.cost import stage_costs
from tpp.planner.dp import solve
from tpp.planner.tpp import TreePlanner, relevant_agents
from tpp.prediction.reactive import ReactivePredictor
from tpp.registry import make_planner, make_predictor
from tpp.sampler.tree import sample_scene_tree
from tpp.sim.closed_loop import SimConfig, Simulation, rollout
from tpp.types import Scene

STANDARD_SCENE = "synthetic:highway?seed=0&num_agents=12"
TARGETS_MS = {
    "sample_ms": 1.0,
    "cost_ms": 5.0,
    "solve_ms": 0.2,
    "plan_kinematic_ms": 10.0,
    "predict_learned_ms": 60.0,
    "plan_learned_ms": 80.0,
}


def call_times_ms(function: Callable[[], object], repeats: int) -> np.ndarray:
    """`(repeats,)` wall times [ms] of `repeats` calls of `function`, after one to warm caches."""
    function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return np.array(times) * 1e3


def median_ms(function: Callable[[], object], repeats: int) -> float:
    return float(np.median(call_times_ms(function, repeats)))


def standard_inputs():
    scene = parse_source(STANDARD_SCENE)
    config = PlannerConfig()
    tree = sample_scene_tree(scene, config.sampler)
    scenarios = ReactivePredictor(config.predictor, num_modes=4).predict(scene, tree)
    return scene, config, tree, scenarios


def sim_realtime_factor(duration: float = 8.0) -> float:
    """Simulated seconds per wall second, TPP with the kinematic predictor, replanning at 0.2 s."""

    simulation = Simulation.create(
        log_from_scene(parse_source(STANDARD_SCENE)), SimConfig(duration=duration, spawn=0)
    )
    planner = make_planner("tpp", "kinematic", PlannerConfig())
    start = time.perf_counter()
    rollout(simulation, planner)
    return duration / (time.perf_counter() - start)


def learned_ms(scene, tree, config, repeats: int, device: str = "cpu") -> dict[str, float]:
    """`predict_learned_ms` (the whole tree) and `plan_learned_ms`, the model on torch `device`
    ("cpu", "cuda", "cuda:N"); empty without torch."""
    try:
        from tpp.learning.learned import default_predictor
    except ImportError:
        return {}

    predictor = default_predictor(dataclasses.replace(config.predictor, device=device))
    planner = TreePlanner("tpp", predictor, config)
    count = max(5, repeats // 5)
    return {
        "predict_learned_ms": median_ms(lambda: predictor.predict(scene, tree), count),
        "plan_learned_ms": median_ms(lambda: planner.plan(scene), count),
    }


def train_step_ms(repeats: int = 10, batch_size: int = 32, device: str = "cpu") -> float:
    """Median time [ms] of one `training_step` of the default learned model (forward over both
    stages, the losses, backward, the optimiser) on `batch_size` windows of the synthetic
    highway, padded to `MAX_AGENTS` agents as in training, on torch `device` ("cpu", "cuda",
    "cuda:N"; a CUDA step is timed to its end); nan without torch."""
    try:
        import torch
    except ImportError:
        return float("nan")
    from tpp.learning.config import TrainConfig
    from tpp.learning.device import resolve_device
    from tpp.learning.frames import FUTURE_STEPS
    from tpp.learning.predict_eval import synthetic_log
    from tpp.learning.raster_models import make_model
    from tpp.learning.training import WindowBatch, training_step
    from tpp.learning.windows import log_windows, stack_windows

    scene_log = synthetic_log("synthetic:highway?seed=0&num_agents=20", FUTURE_STEPS + 8)
    samples = log_windows(scene_log, stride=1, egos_per_step=4)[:batch_size]
    torch_device = resolve_device(device)
    batch = WindowBatch.from_windows(stack_windows(samples, ("synthetic",))).to(torch_device)
    torch.manual_seed(0)
    model = make_model().to(torch_device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    config = TrainConfig()

    def step() -> None:
        training_step(model, optimizer, batch, config)
        if torch_device.type == "cuda":
            torch.cuda.synchronize(torch_device)

    return median_ms(step, repeats)


def predictor_ms(names, repeats: int = 20) -> dict[str, float]:
    """Median time [ms] of each named predictor for the standard tree (all ego nodes, 16
    scenario leaves, 12 agents)."""

    scene, config, tree, _ = standard_inputs()
    out = {}
    for name in names:
        predictor = make_predictor(name, config.predictor)
        out[name] = median_ms(lambda predictor=predictor: predictor.predict(scene, tree), repeats)
    return out


def run_benchmarks(repeats: int = 50) -> dict[str, float]:
    """The keys of DESIGN section 4 that exist so far, in milliseconds (medians)."""

    scene, config, tree, scenarios = standard_inputs()
    costs = stage_costs(scene, tree, scenarios, config.cost)
    parents = tree.parents
    prob = scenarios.prob_table([stage.num_nodes for stage in tree.stages])
    total = list(costs.total)
    kinematic = make_planner("tpp", "kinematic", config)
    reactive = make_planner("tpp", "reactive", config)
    learned = learned_ms(scene, tree, config, repeats)
    results = {
        "sample_ms": median_ms(lambda: sample_scene_tree(scene, config.sampler), repeats),
        "cost_ms": median_ms(lambda: stage_costs(scene, tree, scenarios, config.cost), repeats),
        "solve_ms": median_ms(lambda: solve(parents, prob, total), repeats * 4),
        "plan_kinematic_ms": median_ms(lambda: kinematic.plan(scene), repeats),
        "plan_reactive_ms": median_ms(lambda: reactive.plan(scene), max(5, repeats // 5)),
        **learned,
        "train_step_ms": train_step_ms(max(3, repeats // 5)),
        "sim_realtime_factor": sim_realtime_factor(),
        "ego_nodes": int(sum(stage.num_nodes for stage in tree.stages)),
        "scenario_leaves": int(scenarios.stages[-1].num_modes),
        "agents": int(scenarios.num_agents),
    }
    return results


SCENE_PREDICTORS = ("kinematic", "reactive", "learned")
PLAN_STEPS = ("sample", "predict", "cost", "solve", "total")  # the keys of `Plan.timing_ms`


def plan_step_ms(planner: TreePlanner, scene: Scene, repeats: int) -> dict[str, np.ndarray]:
    """`{step: (repeats,) [ms]}` of `repeats` planning calls on `scene` (after one to warm caches),
    each step as the planner times it (`PLAN_STEPS`)."""
    planner.plan(scene)
    timings = [planner.plan(scene).timing_ms for _ in range(repeats)]
    return {step: np.array([timing[step] for timing in timings]) for step in PLAN_STEPS}


def scene_benchmark(
    source: str,
    predictors: tuple[str, ...] = SCENE_PREDICTORS,
    repeats: int = 10,
    on_done: Callable[[str], None] | None = None,
    config: PlannerConfig | None = None,
) -> dict:
    """TPP's planning time at the replan `tpp plan` makes on a recorded scene (1 s into the log),
    per predictor: `{"source", "agents", "ego_nodes", "plan_ms_p50": {predictor: ms}, "plan_ms_p99":
    {...}, "steps_ms_p50": {predictor: {step: ms}}, "steps_ms_p99": {...}}` (the learned predictors
    run on one torch thread), with `"agents_kept"` the agents the plan predicts and costs
    (`tpp.planner.tpp.relevant_agents`). `on_done(predictor)` is called as each predictor finishes. `config`:
    the planner's settings (default `PlannerConfig()`), e.g. another stage layout."""
    scene = load_scene(source)
    if scene.lane_map is not None:
        scene.lane_map.prepare()  # map preprocessing, once per map: not part of planning
    config = PlannerConfig() if config is None else config
    tree = sample_scene_tree(scene, config.sampler)  # the same for every predictor
    result: dict = {
        "source": source,
        "agents": int(scene.agents.num_agents),
        "agents_kept": int(relevant_agents(scene, tree, config).sum()),  # predicted and costed
        "ego_nodes": int(sum(stage.num_nodes for stage in tree.stages)),
    }
    for key in ("plan_ms_p50", "plan_ms_p99", "steps_ms_p50", "steps_ms_p99"):
        result[key] = {}
    for name in predictors:
        planner = TreePlanner("tpp", make_predictor(name, config.predictor), config)
        times = plan_step_ms(planner, scene, repeats)
        p50 = {step: float(np.median(ms)) for step, ms in times.items()}
        p99 = {step: float(np.percentile(ms, 99)) for step, ms in times.items()}
        result["plan_ms_p50"][name], result["plan_ms_p99"][name] = p50["total"], p99["total"]
        result["steps_ms_p50"][name], result["steps_ms_p99"][name] = p50, p99
        if on_done is not None:
            on_done(name)
    return result


def recorded_sources(sources: list[str]) -> list[str]:
    """The scene files `sources` name (directories expanded); synthetic specs are refused, since the
    standard size already times the synthetic highway."""
    synthetic = [source for source in sources if is_synthetic(source)]
    if synthetic:
        raise ValueError(f"bench --scenes times recorded scenes, not {', '.join(synthetic)}")
    return expand_sources(sources)
