"""Stage costs `L_k(r, m)` of every ego node against every scenario node (paper §III-C).

Each running-cost term is evaluated at the steps of a stage after its start (times
t_{k-1}+dt .. t_k), summed times dt, and reported by name; the total is their weighted sum. Only
collision depends on the scenario node; the other terms are per ego node, broadcast over modes.
"""

from __future__ import annotations

import numpy as np

from tpp.config import CostWeights
from tpp.geometry import box_clearance
from tpp.types import EgoStage, EgoTree, ScenarioStage, ScenarioTree, Scene, StageCosts, State

TERM_NAMES = (
    "collision",
    "offroad",
    "lane_distance",
    "lane_heading",
    "progress",
    "speed",
    "accel",
    "jerk",
    "lat_accel",
    "yaw_rate",
)


def stage_costs(
    scene: Scene, ego_tree: EgoTree, scenario_tree: ScenarioTree, weights: CostWeights
) -> StageCosts:
    """Stage costs for the DP: per stage `(n_k, M_k)` total and per-term arrays."""
    if scenario_tree.num_stages != ego_tree.num_stages:
        raise ValueError(
            f"scenario tree has {scenario_tree.num_stages} stages, ego tree {ego_tree.num_stages}"
        )
    totals, terms = [], {name: [] for name in TERM_NAMES}
    for ego_stage, scenario_stage in zip(ego_tree.stages, scenario_tree.stages):
        stage_terms = _stage_terms(
            scene, ego_stage, scenario_stage, scenario_tree, weights, ego_tree.dt
        )
        total = sum(getattr(weights, name) * value for name, value in stage_terms.items())
        totals.append(total)
        for name, value in stage_terms.items():
            terms[name].append(value)
    return StageCosts(total=tuple(totals), terms={k: tuple(v) for k, v in terms.items()})


def _stage_terms(
    scene: Scene,
    ego_stage: EgoStage,
    scenario_stage: ScenarioStage,
    scenario_tree: ScenarioTree,
    weights: CostWeights,
    dt: float,
) -> dict[str, np.ndarray]:
    num_nodes, num_modes = ego_stage.num_nodes, scenario_stage.num_modes
    if scenario_stage.states.shape[3] != ego_stage.num_steps:
        raise ValueError(
            f"scenario stage has {scenario_stage.states.shape[3]} steps, ego stage {ego_stage.num_steps}"
        )
    shape = (num_nodes, num_modes)
    ego = ego_stage.states[:, 1:]  # (n, T, 4), the stage's steps after its start
    per_node = {
        **_map_terms(scene, ego, dt),
        "progress": -_progress(scene, ego_stage.states),
        "speed": ((ego[..., State.V] - scene.speed_limit) ** 2).sum(-1) * dt,
        "accel": (ego_stage.accel[:, 1:] ** 2).sum(-1) * dt,
        "jerk": (ego_stage.jerk[:, 1:] ** 2).sum(-1) * dt,
        "lat_accel": (ego_stage.lat_accel[:, 1:] ** 2).sum(-1) * dt,
        "yaw_rate": (ego_stage.yaw_rate[:, 1:] ** 2).sum(-1) * dt,
    }
    out = {name: np.broadcast_to(value[:, None], shape) for name, value in per_node.items()}
    out["collision"] = (
        collision_penalty(
            ego,
            scene.ego.extent,
            scenario_stage.states,
            scenario_tree.agent_extent,
            weights.collision_margin,
        ).sum(-1)
        * dt
    )
    return out


def collision_penalty(
    ego: np.ndarray,
    ego_extent: np.ndarray,
    agents: np.ndarray,
    agent_extent: np.ndarray,
    margin: float,
) -> np.ndarray:
    """Smooth penalty on the oriented-box clearance, summed over agents, per step.

    ego: `(n, T, 4)`; agents: `(n or 1, M, A, T, 4)`; agent_extent: `(A, 2)`.
    Penalty per pair `(1 - clearance / margin)^2` for clearance below `margin` (growing further as
    the boxes overlap), else 0. Returns `(n, M, T)`.
    """
    num_nodes, num_steps = ego.shape[0], ego.shape[1]
    num_modes, num_agents = agents.shape[1], agents.shape[2]
    out = np.zeros((num_nodes, num_modes, num_steps))
    if num_agents == 0:
        return out
    ego_b = ego[:, None, None]  # (n, 1, 1, T, 4)
    delta = agents[..., :2] - ego_b[..., :2]  # (n, M, A, T, 2)
    center_distance = np.hypot(delta[..., 0], delta[..., 1])
    reach = (np.hypot(*ego_extent) + np.hypot(agent_extent[:, 0], agent_extent[:, 1])) / 2 + margin
    node, mode, agent, step = np.nonzero(center_distance < reach[None, None, :, None])
    if node.size == 0:
        return out
    agent_node = node if agents.shape[0] > 1 else np.zeros_like(node)
    ego_state = ego[node, step]
    agent_state = agents[agent_node, mode, agent, step]
    clearance = box_clearance(
        ego_state[:, :2],
        ego_state[:, State.YAW],
        ego_extent,
        agent_state[:, :2],
        agent_state[:, State.YAW],
        agent_extent[agent],
    )
    penalty = np.square(np.maximum(0.0, 1.0 - clearance / max(margin, 1e-6)))
    np.add.at(out, (node, mode, step), penalty)
    return out


def _map_terms(scene: Scene, ego: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Off-road and lane keeping per ego node, from one projection of every step onto the lanes."""
    num_nodes, num_steps = ego.shape[:2]
    lane_map = scene.lane_map
    if lane_map is None:
        zeros = np.zeros(num_nodes)
        return {"offroad": zeros, "lane_distance": zeros, "lane_heading": zeros}
    flat = ego.reshape(-1, 4)
    projection = lane_map.project(flat[:, :2], flat[:, State.YAW])
    lane = projection.lane
    half_width = lane_map.widths[lane] / 2
    left_room = half_width + np.where(
        lane_map.left[lane] >= 0, lane_map.widths[lane_map.left[lane]], 0.0
    )
    right_room = half_width + np.where(
        lane_map.right[lane] >= 0, lane_map.widths[lane_map.right[lane]], 0.0
    )
    ego_half_width = scene.ego.width / 2
    overhang = np.where(
        projection.offset >= 0,
        projection.offset + ego_half_width - left_room,
        -projection.offset + ego_half_width - right_room,
    )
    overhang = np.maximum(
        overhang, projection.distance - np.abs(projection.offset)
    )  # past lane ends
    offroad = np.square(np.maximum(overhang, 0.0)).reshape(num_nodes, num_steps)
    lane_distance = np.square(projection.offset).reshape(num_nodes, num_steps)
    lane_heading = np.square(projection.heading_error).reshape(num_nodes, num_steps)
    return {
        "offroad": offroad.sum(-1) * dt,
        "lane_distance": lane_distance.sum(-1) * dt,
        "lane_heading": lane_heading.sum(-1) * dt,
    }


def _progress(scene: Scene, states: np.ndarray) -> np.ndarray:
    """Distance gained over the stage [m]: along the route, toward the goal, or travelled."""
    start, end = states[:, 0, :2], states[:, -1, :2]
    if scene.goal is not None:
        return np.linalg.norm(start - scene.goal, axis=-1) - np.linalg.norm(
            end - scene.goal, axis=-1
        )
    if scene.route is not None:
        from tpp.maps.polyline import project

        s_start, _, _ = project(start, scene.route)
        s_end, _, _ = project(end, scene.route)
        return s_end - s_start
    return np.linalg.norm(np.diff(states[..., :2], axis=1), axis=-1).sum(-1)
