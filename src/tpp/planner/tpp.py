"""Planners behind one interface: TPP (the policy) and the non-contingent baselines NCE/NCR/NCG.

All share the sampler, the predictor and the cost terms, so comparisons are fair; they differ only
in how the stage costs are solved.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tpp.config import PlannerConfig
from tpp.planner.cost import pair_reach, stage_costs
from tpp.planner.dp import most_likely_child, solve, solve_open_loop
from tpp.prediction.base import Predictor, present_agents, reachable_agents
from tpp.sampler.tree import sample_scene_tree
from tpp.types import EgoTree, Plan, ScenarioTree, Scene

OPEN_LOOP_MODES = {"nce": "expected", "ncr": "robust", "ncg": "greedy"}
PLANNER_NAMES = ("tpp", *OPEN_LOOP_MODES)


class Planner(Protocol):
    name: str

    def plan(self, scene: Scene) -> Plan: ...


class StepTimes:
    """Wall-clock milliseconds of a planning call's steps: calling it with a step's name adds the
    time since the last call (or since it was made) to `ms[name]`."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._clock = time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + (now - self._clock) * 1e3
        self._clock = now

    def restart(self) -> None:
        """The next step's time counts from now."""
        self._clock = time.perf_counter()


@dataclass
class TreePlanner:
    """Sample an ego tree, predict a scenario tree, cost it, solve it.

    `name` is "tpp" (dynamic programming for the policy) or one of `OPEN_LOOP_MODES`.
    `predictor` is any `tpp.prediction.Predictor`.
    """

    name: str
    predictor: Predictor
    config: PlannerConfig = field(default_factory=PlannerConfig)

    def __post_init__(self) -> None:
        if self.name not in PLANNER_NAMES:
            raise ValueError(
                f"unknown planner {self.name!r}; choose from {', '.join(PLANNER_NAMES)}"
            )

    def plan(self, scene: Scene) -> Plan:
        lap = StepTimes()
        ego_tree, relevant = self.grow(scene, lap)
        scenario_tree = self.predictor.predict(scene, ego_tree, relevant)
        lap("predict")
        return self.solve(ego_tree, scenario_tree, scene, lap)

    def grow(self, scene: Scene, lap: StepTimes) -> tuple[EgoTree, np.ndarray]:
        """Steps 1 and the first of 2: the ego tree and the agents that can reach it (timed
        into `lap` as "sample" and "predict")."""
        ego_tree = sample_scene_tree(scene, self.config.sampler)
        lap("sample")
        relevant = relevant_agents(scene, ego_tree, self.config)
        lap("predict")
        return ego_tree, relevant

    def solve(
        self, ego_tree: EgoTree, scenario_tree: ScenarioTree, scene: Scene, lap: StepTimes
    ) -> Plan:
        """Steps 3 to 5 on the predicted `scenario_tree`: the stage costs, the solve, the plan
        (timed into `lap` as "cost" and "solve"; its "total" is the sum of its steps)."""
        costs = stage_costs(scene, ego_tree, scenario_tree, self.config.cost)  # 3. stage costs
        lap("cost")
        parents = ego_tree.parents
        prob = scenario_tree.prob_table([stage.num_nodes for stage in ego_tree.stages])
        if self.name == "tpp":  # 4. solve
            policy = solve(parents, prob, list(costs.total))
            stage_nodes, scenario_nodes = policy.most_likely_path(prob)
            value = policy.root_value
            choice = policy.choice
        else:
            policy = None
            open_loop = solve_open_loop(
                parents, prob, list(costs.total), OPEN_LOOP_MODES[self.name]
            )
            stage_nodes = list(open_loop.path)
            scenario_nodes = most_likely_scenarios(prob, stage_nodes)
            value = open_loop.value
            choice = fixed_path_choice(prob, stage_nodes)
        lap("solve")
        first = stage_nodes[0]
        terms = {
            name: expected_cost(prob, list(term), first, choice)
            for name, term in costs.terms.items()
        }
        trajectory = ego_tree.path_states(stage_nodes)  # 5. extract the plan
        timing = lap.ms
        timing["total"] = sum(timing.values())
        return Plan(
            planner=self.name,
            trajectory=trajectory,
            stage_nodes=[int(n) for n in stage_nodes],
            scenario_nodes=[int(m) for m in scenario_nodes],
            ego_tree=ego_tree,
            scenario_tree=scenario_tree,
            policy=policy,
            value=float(value),
            cost_terms=terms,
            timing_ms=timing,
        )


def plan_batch(planners: Sequence[Planner], scenes: Sequence[Scene]) -> list[Plan]:
    """Each planner's plan of its scene (planner `i` plans `scenes[i]`), the same plans as
    `planner.plan(scene)` gives. The tree planners that share one predictor with a
    `predict_batch` (the learned ones) predict in one batch; each of their plans is timed with
    an equal share of the batch's prediction time. Any other planner plans alone."""
    if len(planners) != len(scenes):
        raise ValueError(f"plan_batch: {len(planners)} planners for {len(scenes)} scenes")
    plans: list[Plan | None] = [None] * len(scenes)
    batches: dict[int, list[int]] = {}  # id of a shared batching predictor -> planner indices
    for i, planner in enumerate(planners):
        predictor = getattr(planner, "predictor", None)
        if isinstance(planner, TreePlanner) and hasattr(predictor, "predict_batch"):
            batches.setdefault(id(predictor), []).append(i)
        else:
            plans[i] = planner.plan(scenes[i])
    for members in batches.values():
        laps = [StepTimes() for _ in members]
        grown = [planners[i].grow(scenes[i], lap) for i, lap in zip(members, laps)]
        begin = time.perf_counter()
        scenario_trees = planners[members[0]].predictor.predict_batch(
            [scenes[i] for i in members],
            [ego_tree for ego_tree, _ in grown],
            [relevant for _, relevant in grown],
        )
        share = (time.perf_counter() - begin) * 1e3 / len(members)
        for i, lap, (ego_tree, _), scenario_tree in zip(members, laps, grown, scenario_trees):
            lap.ms["predict"] += share
            lap.restart()
            plans[i] = planners[i].solve(ego_tree, scenario_tree, scenes[i], lap)
    return plans


def relevant_agents(scene: Scene, ego_tree: EgoTree, config: PlannerConfig) -> np.ndarray:
    """`(A,)` bool over the scene's present agents: those that can come near enough to some ego
    node within the horizon for a cost term to see them. Only they are predicted and costed; the
    others leave every stage cost as it is, so the plan is the one made with all of them."""
    agents = present_agents(scene)
    margin = pair_reach(ego_tree, scene.ego.extent, agents.extent, config.cost)
    return reachable_agents(agents, ego_tree, margin)


def expected_cost(
    prob: list[np.ndarray], cost: list[np.ndarray], first: int, choice: list[np.ndarray]
) -> float:
    """Expected total of `cost` when the ego starts with stage-1 node `first` and then follows
    `choice` (per stage `(n_k, M_k)` the stage-k+1 node taken at (r, m)); vectorised policy
    evaluation by backward recursion."""
    value = np.asarray(cost[-1], dtype=float)
    for k in range(len(cost) - 2, -1, -1):
        num_modes = cost[k].shape[1]
        branching = cost[k + 1].shape[1] // num_modes
        rows = choice[k]  # (n_k, M_k)
        columns = np.arange(num_modes)[:, None] * branching + np.arange(branching)  # (M_k, B)
        child_value = (prob[k + 1][rows[..., None], columns] * value[rows[..., None], columns]).sum(
            -1
        )
        value = cost[k] + child_value
    return float((prob[0][first] * value[first]).sum())


def fixed_path_choice(prob: list[np.ndarray], path: list[int]) -> list[np.ndarray]:
    """The `choice` arrays of an open-loop plan: whatever is observed, take the next path node."""
    return [np.full(prob[k].shape, path[k + 1], dtype=int) for k in range(len(path) - 1)]


def most_likely_scenarios(prob: list[np.ndarray], path: list[int]) -> list[int]:
    """The most likely scenario node per stage along a fixed ego path (ties: lowest index)."""
    nodes: list[int] = []
    for k, node in enumerate(path):
        branching = prob[k].shape[1] // (prob[k - 1].shape[1] if k else 1)
        nodes.append(most_likely_child(prob[k], node, nodes[-1] if nodes else 0, branching))
    return nodes
