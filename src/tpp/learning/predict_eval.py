"""Open-loop prediction metrics (`tpp predict-eval`): displacement errors of scenario trees.

A window is one log step with 1 s of history and the 2 s horizon after it recorded. The
conditioning ego is the logged ego or, where it has no recording (NGSIM), the recorded vehicle
with the most other vehicles within 30 m (`tpp.learning.windows.eval_ego`); ego-conditioned predictors get its
true future as a one-node-per-stage ego tree (`log_ego_tree`). Evaluated agents: the other
vehicles present now and recorded over the whole horizon. Per window and set of evaluated agents:

- `minADE` / `minFDE` [m]: of the best *joint* mode, the scenario leaf with the smallest mean ADE
  over the window's evaluated agents (its FDE is reported with it);
- `meanADE` / `meanFDE` [m]: averaged over the leaves weighted by their predicted probability.

Figures are means over agent-windows (`num_samples`); the top level over vehicles moving at
>= 1 m/s now, `"all"` over every evaluated vehicle, `"per_dataset"` by the source's folder and
`"per_log"` by the source's file name (moving vehicles likewise).
`counterfactual_comparison` scores a predictor with and without ego conditioning on
counterfactual windows (the ego's motion perturbed, the agents re-simulated), adding the rate of
predicted collisions with the ego. Its `"ego_affected"` figures keep the agents whose simulated
future the perturbation moved by more than `counterfactual.EGO_AFFECTED_M` (against a twin simulation
in which the ego drives its logged controls): the only ones ego conditioning can help with.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from tpp.data.logs import scene_at
from tpp.data.sources import iter_sources, log_from_scene
from tpp.data.synthetic import parse_source
from tpp.dynamics import MOVING_SPEED, controls_from_states
from tpp.geometry import boxes_overlap
from tpp.learning.counterfactual import counterfactual_starts, draw_counterfactual
from tpp.learning.frames import FUTURE_STEPS, NUM_HIST, STAGE_STEPS
from tpp.learning.splits import split_files
from tpp.learning.windows import eval_ego, load_training_log
from tpp.metrics.stats import bootstrap_difference
from tpp.prediction.base import Predictor, present_agents
from tpp.sim.closed_loop import SimConfig, Simulation
from tpp.types import (
    Agents,
    AgentType,
    EgoStage,
    EgoTree,
    ScenarioTree,
    Scene,
    SceneLog,
    State,
)

METRICS = ("minADE", "minFDE", "meanADE", "meanFDE")


def log_ego_tree(
    scene_log: SceneLog, ego_index: int, step: int, num_stages: int = 2, stage_steps: int = 10
) -> EgoTree:
    """The logged future of track `ego_index` from `step` as an ego tree with one node per stage."""

    dt = scene_log.dt
    end = step + num_stages * stage_steps
    if end >= scene_log.num_steps or not scene_log.valid[ego_index, step : end + 1].all():
        raise ValueError(
            f"track {scene_log.ids[ego_index]!r} is not recorded over steps {step}..{end}"
        )
    states = scene_log.states[ego_index, step : end + 1].copy()
    states[:, State.V] = np.maximum(states[:, State.V], 0.0)
    stages = []
    for k in range(num_stages):
        segment = states[k * stage_steps : (k + 1) * stage_steps + 1]
        controls = controls_from_states(segment, dt)
        controls = np.vstack([controls, controls[-1:]])
        speed = segment[:, State.V]
        jerk = np.gradient(controls[:, 0], dt)
        stages.append(
            EgoStage(
                parent=np.zeros(1, dtype=int),
                states=segment[None],
                accel=controls[None, :, 0],
                yaw_rate=controls[None, :, 1],
                curvature=(controls[:, 1] / np.maximum(speed, 0.5))[None],
                lat_accel=(speed * controls[:, 1])[None],
                jerk=jerk[None],
                times=(k * stage_steps + np.arange(stage_steps + 1)) * dt,
            )
        )
    return EgoTree(root=states[0], stages=tuple(stages), dt=dt)


def leaf_paths(tree: ScenarioTree, ego_path: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The scenario leaves along one ego path (one node per stage): states
    `(num_leaves, A, sum T_k, 4)` over the whole horizon and probabilities `(num_leaves,)`."""
    num_leaves = tree.stages[-1].num_modes
    leaves = np.arange(num_leaves)
    below = num_leaves
    pieces, prob = [], np.ones(num_leaves)
    for stage, node in zip(tree.stages, ego_path):
        below //= stage.branching
        mode = leaves // below  # the leaf's ancestor at this stage
        row = node if stage.states.shape[0] > 1 else 0
        pieces.append(stage.states[row, mode])
        prob = prob * stage.prob[row if stage.prob.shape[0] > 1 else 0, mode]
    return np.concatenate(pieces, axis=2), prob


def window_errors(pred: np.ndarray, prob: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """Per-agent errors of one window: `pred` `(num_leaves, A, T, 2)`, `prob` `(num_leaves,)`,
    `truth` `(A, T, 2)` for the evaluated agents. The best joint leaf minimises the mean ADE over
    the `A` agents. Returns `(A,)` arrays under `METRICS`."""
    disp = np.linalg.norm(pred - truth[None], axis=-1)  # (L, A, T)
    ade, fde = disp.mean(-1), disp[..., -1]  # (L, A)
    best = int(np.argmin(ade.mean(axis=1)))
    prob = np.asarray(prob, dtype=float) / np.sum(prob)
    return {
        "minADE": ade[best],
        "minFDE": fde[best],
        "meanADE": prob @ ade,
        "meanFDE": prob @ fde,
    }


@dataclass
class _Tally:
    values: dict[str, list[np.ndarray]] = field(default_factory=dict)
    windows: int = 0

    def add(self, errors: dict[str, np.ndarray]) -> None:
        for name, value in errors.items():
            self.values.setdefault(name, []).append(np.atleast_1d(value))
        self.windows += 1

    def summary(self) -> dict:
        out: dict = {}
        for name in self.values or dict.fromkeys(METRICS):
            joined = np.concatenate(self.values[name]) if self.values.get(name) else np.zeros(0)
            out[name] = float(joined.mean()) if len(joined) else float("nan")
        first = next(iter(self.values.values()), [])
        out["num_samples"] = int(sum(len(v) for v in first))
        out["num_windows"] = self.windows
        return out

    def per_window(self) -> dict[str, list[float]]:
        """Each window's agent count (`"agents"`) and summed errors, for paired comparisons."""
        first = next(iter(self.values.values()), [])
        out = {"agents": [float(len(v)) for v in first]}
        out.update({name: [float(v.sum()) for v in arrays] for name, arrays in self.values.items()})
        return out


def load_eval_log(source: str) -> SceneLog:
    """A log file (NGSIM smoothed) or a synthetic scene played forward (`synthetic_log`)."""
    if source.startswith("synthetic:"):
        return synthetic_log(source)

    return load_training_log(source)


def synthetic_log(spec: str, future_steps: int | None = None) -> SceneLog:
    """A synthetic scene's history followed by `future_steps` simulated steps: the agents
    IDM-reactive, the ego at constant velocity."""

    future_steps = FUTURE_STEPS if future_steps is None else future_steps
    scene = parse_source(spec)
    history = log_from_scene(scene)
    start = history.num_steps - 1
    simulation = Simulation.create(
        history,
        SimConfig(duration=future_steps * history.dt, agents="reactive", start_step=start, spawn=0),
    )
    state = simulation.reset()
    num_tracks = history.num_tracks
    states = np.zeros((num_tracks, start + 1 + future_steps, 4))
    valid = np.zeros((num_tracks, start + 1 + future_steps), dtype=bool)
    states[:, : start + 1] = history.states
    valid[:, : start + 1] = history.valid
    for t in range(future_steps):
        state = simulation.step(state, np.zeros(2))
        states[0, start + 1 + t] = state.ego
        valid[0, start + 1 + t] = True
        states[simulation.tracks, start + 1 + t] = state.agents
        valid[simulation.tracks, start + 1 + t] = state.agent_valid
    states[..., State.V] = np.maximum(states[..., State.V], 0.0)

    return replace(history, states=states, valid=valid)


@dataclass(frozen=True)
class ScoredWindow:
    """One evaluation window: `scene` (the ego and agents now); `agents`, its present agents;
    `pred` `(L, A, T, 4)` and `prob` `(L,)` the predicted leaves; `truth` `(A, T, 2)`;
    `is_eval` `(A,)` the vehicles recorded over the whole horizon; `is_moving` `(A,)` those of
    them moving at >= MOVING_SPEED now."""

    scene: Scene
    agents: Agents
    pred: np.ndarray
    prob: np.ndarray
    truth: np.ndarray
    is_eval: np.ndarray
    is_moving: np.ndarray


def scored_windows(
    predictor: Predictor, scene_log: SceneLog, steps: Iterable[int]
) -> Iterator[ScoredWindow]:
    """The windows of `scene_log` at `steps` that have a conditioning ego and an evaluated
    vehicle, each predicted by `predictor` (module docstring)."""

    track_of = {name: i for i, name in enumerate(scene_log.ids)}
    for step in steps:
        ego = eval_ego(scene_log, step)
        if ego is None:
            continue
        scene = scene_at(scene_log, step, ego_index=ego, num_hist=NUM_HIST)
        agents = present_agents(scene)
        tracks = np.array([track_of[name] for name in agents.ids], dtype=int)
        window = slice(step + 1, step + 1 + FUTURE_STEPS)
        if not len(tracks):
            continue
        is_eval = (agents.kind == AgentType.VEHICLE) & scene_log.valid[tracks, window].all(axis=1)
        if not is_eval.any():
            continue
        tree = predictor.predict(scene, log_ego_tree(scene_log, ego, step, stage_steps=STAGE_STEPS))
        pred, prob = leaf_paths(tree, [0] * tree.num_stages)
        is_moving = is_eval & (agents.current[:, State.V] >= MOVING_SPEED)
        truth = scene_log.states[tracks, window, :2]
        yield ScoredWindow(scene, agents, pred, prob, truth, is_eval, is_moving)


def evaluate_windows(
    predictor: Predictor,
    sources: Iterable[str],
    stride: int = 5,
    progress: bool = False,
    scene_logs: Callable[[str], list[CounterfactualCase]] | None = None,
) -> dict:
    """The metrics (module docstring) of `predictor` over the windows of `sources`, every
    `stride` steps (default: the source's log and every `stride`-th step with a fit ego), or
    over the `(log, window steps, affected ids)` cases that `scene_logs` maps a source to
    (`CounterfactualCase`), which add `"ego_affected"`: the moving agents among those ids,
    scored under the same best joint leaf."""

    sources = list(sources)
    moving, everyone, affected = _Tally(), _Tally(), _Tally()
    per_dataset: dict[str, _Tally] = {}
    per_log: dict[str, _Tally] = {}
    iterator = sources
    if progress:
        iterator = tqdm(sources, desc="predict-eval", unit="log")
    for source in iterator:
        dataset = "synthetic" if source.startswith("synthetic:") else Path(source).parent.name
        tally = per_dataset.setdefault(dataset, _Tally())
        log_tally = per_log.setdefault(Path(source).name, _Tally())
        if scene_logs is None:
            scene_log = load_eval_log(source)
            steps = range(NUM_HIST - 1, scene_log.num_steps - FUTURE_STEPS, stride)
            cases = [(scene_log, list(steps), None)]
        else:
            cases = scene_logs(source)
        for scene_log, steps, affected_ids in cases:
            for window in scored_windows(predictor, scene_log, steps):
                pred, prob, truth = window.pred[..., :2], window.prob, window.truth
                is_eval, is_moving = window.is_eval, window.is_moving
                everyone.add(window_errors(pred[:, is_eval], prob, truth[is_eval]))
                if is_moving.any():
                    errors = window_errors(pred[:, is_moving], prob, truth[is_moving])
                    moving.add(errors)
                    tally.add(errors)
                    log_tally.add(errors)
                    if affected_ids is not None:
                        ids = np.array(window.agents.ids, dtype=object)[is_moving]
                        keep = np.isin(ids, list(affected_ids))
                        if keep.any():
                            affected.add({name: v[keep] for name, v in errors.items()})
    out = moving.summary()
    out["all"] = everyone.summary()
    if scene_logs is not None:
        out["ego_affected"] = affected.summary()
        out["ego_affected"]["per_window"] = affected.per_window()
    out["per_dataset"] = {name: t.summary() for name, t in sorted(per_dataset.items())}
    out["per_log"] = {name: t.summary() for name, t in sorted(per_log.items())}
    return out


class CounterfactualCase(NamedTuple):
    """A counterfactual log, its window `steps` and the ids of the agents that the ego's
    perturbation moved (`counterfactual.counterfactual_case`)."""

    log: SceneLog
    steps: list[int]
    affected_ids: frozenset[str]


def counterfactual_logs(source: str, num: int, seed: int = 0) -> list[CounterfactualCase]:
    """`num` counterfactual logs of a source (`counterfactual.counterfactual_case`), each with its one
    window step and its ego-affected agents."""

    scene_log = load_eval_log(source)
    rng = np.random.default_rng(seed)
    starts = counterfactual_starts(scene_log)
    out = []
    for _ in range(num if starts else 0):
        case = draw_counterfactual(scene_log, starts, rng)
        if case is not None:
            out.append(CounterfactualCase(case[0], [NUM_HIST], case[1]))
    return out


def ego_collisions(predictor: Predictor, cases: list[CounterfactualCase]) -> dict[str, float]:
    """Predicted collisions with the ego's true future over counterfactual windows (the ego is
    track 0 of every log): `ego_collision_rate` [%] of vehicle agent-windows, probability-weighted
    over leaves; `ego_collision_window_rate` [%] the probability that some agent collides, per
    window; `true_collision_rate` [%] of agent-windows that collide in the simulation; the same
    two agent-window rates over the ego-affected vehicles (`..._affected`, nan without any)."""

    agent_rates, window_rates, true_rates, is_affected = [], [], [], []
    for scene_log, steps, affected_ids in cases:
        track_of = {name: i for i, name in enumerate(scene_log.ids)}
        for step in steps:
            scene = scene_at(scene_log, step, ego_index=0, num_hist=NUM_HIST)
            agents = present_agents(scene)
            is_vehicle = agents.kind == AgentType.VEHICLE
            if not is_vehicle.any():
                continue
            tracks = np.array([track_of[name] for name in agents.ids], dtype=int)
            tree = predictor.predict(scene, log_ego_tree(scene_log, 0, step))
            pred, prob = leaf_paths(tree, [0] * tree.num_stages)  # (L, A, T, 4)
            ego = scene_log.states[0, step + 1 : step + 1 + FUTURE_STEPS]  # (T, 4)
            ego_extent = scene_log.extent[0]
            extent = agents.extent[None, :, None]
            hit = boxes_overlap(
                pred[..., :2],
                pred[..., State.YAW],
                extent,
                ego[:, :2],
                ego[:, State.YAW],
                ego_extent,
            ).any(-1)[:, is_vehicle]  # (L, A')
            prob = prob / prob.sum()
            agent_rates.append(prob @ hit)
            window_rates.append(float(prob @ hit.any(-1)))
            truth = scene_log.states[tracks, step + 1 : step + 1 + FUTURE_STEPS]
            true_hit = boxes_overlap(
                truth[..., :2],
                truth[..., State.YAW],
                agents.extent[:, None],
                ego[:, :2],
                ego[:, State.YAW],
                ego_extent,
            ).any(-1)[is_vehicle]
            true_rates.append(true_hit.astype(float))
            ids = np.array(agents.ids, dtype=object)[is_vehicle]
            is_affected.append(np.isin(ids, list(affected_ids)))
    if not agent_rates:
        return {"ego_collision_rate": float("nan"), "ego_collision_window_rate": float("nan")}
    predicted, true = np.concatenate(agent_rates), np.concatenate(true_rates)
    affected = np.concatenate(is_affected)

    def percent(values: np.ndarray) -> float:
        return 100.0 * float(values.mean()) if len(values) else float("nan")

    return {
        "ego_collision_rate": percent(predicted),
        "ego_collision_window_rate": 100.0 * float(np.mean(window_rates)),
        "true_collision_rate": percent(true),
        "ego_collision_rate_affected": percent(predicted[affected]),
        "true_collision_rate_affected": percent(true[affected]),
    }


def counterfactual_comparison(
    make: Callable[[bool], Predictor],
    sources: Iterable[str],
    per_log: int = 20,
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """`make(is_ego_conditioned)` -> predictor, scored on the same counterfactual windows of
    `sources` (`per_log` each): displacement metrics and `ego_collisions`, per variant, the
    same over the ego-affected agents under `"ego_affected"`, and their paired difference
    (`"ego_affected_difference"`: conditioned minus unconditioned, per metric, with a 95 %
    bootstrap interval over the windows)."""
    sources = list(sources)
    cases = {
        source: counterfactual_logs(source, per_log, seed + i) for i, source in enumerate(sources)
    }
    out = {}
    for name, conditioned in (("conditioned", True), ("unconditioned", False)):
        predictor = make(conditioned)
        result = evaluate_windows(
            predictor, sources, progress=progress, scene_logs=lambda source: cases[source]
        )
        rates = ego_collisions(predictor, [c for s in sources for c in cases[s]])
        for key in ("ego_collision_rate", "true_collision_rate"):
            result["ego_affected"][key] = rates.pop(f"{key}_affected", float("nan"))
        result.update(rates)
        out[name] = result
    out["ego_affected_difference"] = _conditioning_difference(
        out["conditioned"]["ego_affected"].pop("per_window"),
        out["unconditioned"]["ego_affected"].pop("per_window"),
    )
    return out


def _conditioning_difference(conditioned: dict, unconditioned: dict) -> dict[str, dict]:
    """Conditioned minus unconditioned error per metric over the ego-affected agents, with a 95 %
    bootstrap interval over the windows (both variants score the same windows and agents)."""

    if conditioned["agents"] != unconditioned["agents"]:
        raise ValueError("the two variants scored different ego-affected agents")
    weight = np.array(conditioned["agents"])
    return {
        name: bootstrap_difference(
            np.array(conditioned[name]) - np.array(unconditioned[name]), weight
        )
        for name in METRICS
        if name in conditioned
    }


def expand_eval_sources(sources: Iterable[str], split: str = "all") -> list[str]:
    """Log files and synthetic specs of `sources` (directories expanded), filtered to `split`
    ("train", "val", "all"; synthetic sources count as "all" only)."""

    files: list[str] = []
    synthetic: list[str] = []
    for source in sources:
        if source.startswith("synthetic:"):
            synthetic.append(source)
        else:
            files.extend(iter_sources(source))
    files = split_files(files, split)
    return files + (synthetic if split == "all" else [])
