"""Plans as plain JSON-ready data."""

from __future__ import annotations

import numpy as np

from tpp.types import Plan


def _rounded(array: np.ndarray, digits: int = 4) -> list:
    return np.round(np.asarray(array, dtype=float), digits).tolist()


def plan_to_dict(plan: Plan) -> dict:
    """The ego tree (all nodes), the plan, the scenario tree along the plan's ego path, the cost
    terms of the plan by name and the timings."""
    ego_stages = [
        {"parent": stage.parent.astype(int).tolist(), "states": _rounded(stage.states)}
        for stage in plan.ego_tree.stages
    ]
    scenario_stages = []
    for k, stage in enumerate(plan.scenario_tree.stages):
        row = plan.stage_nodes[k] if stage.states.shape[0] > 1 else 0
        scenario_stages.append(
            {
                "ego_node": plan.stage_nodes[k],
                "branching": stage.branching,
                "prob": _rounded(stage.prob[row], 6),
                "states": _rounded(stage.states[row]),
            }
        )
    return {
        "planner": plan.planner,
        "ego_tree": {
            "dt": plan.ego_tree.dt,
            "root": _rounded(plan.ego_tree.root),
            "stages": ego_stages,
        },
        "plan": {
            "trajectory": _rounded(plan.trajectory),
            "stage_nodes": plan.stage_nodes,
            "scenario_nodes": plan.scenario_nodes,
            "value": plan.value,
            "cost_terms": {name: float(value) for name, value in plan.cost_terms.items()},
        },
        "scenario_tree": {
            "agent_ids": list(plan.scenario_tree.agent_ids),
            "agent_extent": _rounded(plan.scenario_tree.agent_extent),
            "is_ego_conditioned": plan.scenario_tree.is_ego_conditioned,
            "stages": scenario_stages,
        },
        "timing_ms": {name: round(value, 3) for name, value in plan.timing_ms.items()},
    }
