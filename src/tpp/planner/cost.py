"""Stage costs `L_k(r, m)` of every ego node against every scenario node (paper §III-C).

Each running-cost term is evaluated at the steps of a stage after its start (times
t_{k-1}+dt .. t_k), summed times dt over that stage's own steps (stages may differ in length), and
reported by name; the total is their weighted sum. Only collision (and headway) depend on the
scenario node; the other terms are per ego node, computed at once for all stages of one length and
broadcast over modes.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from tpp.config import CostWeights
from tpp.geometry import box_corners_xy, circle_gap, circle_reach, front_point, wrap_angle
from tpp.maps.lanes import LaneProjection
from tpp.maps.polyline import arc_length, project, stretch_near
from tpp.types import (
    STOP_LINE_HEADING,
    AgentType,
    EgoStage,
    EgoState,
    EgoTree,
    LightState,
    ScenarioTree,
    Scene,
    StageCosts,
    State,
    stands_at_stop_sign,
)

LANE_STRIDE = 2  # lane-keeping terms are sampled every this many steps
ROUTE_MARGIN = 20.0  # [m] the route is projected onto within this of the states (progress only
# takes differences of arc length, so where the stretch starts does not matter)
STOP_LINE_RAMP = 1.0  # [m] the red-light penalty rises from 0 this far before a line to 1 at it
CROSSWALK_NEAR = 1.5  # [m] a pedestrian this near a crosswalk is on it or about to step onto it
CROSSWALK_LOOKAHEAD = 60.0  # [m] crosswalks the ego's path crosses within this are stop lines
STOP_LINE_DECEL = 3.0  # [m/s^2] a yellow light is a stop line when the ego can stop this gently

TERM_NAMES = (
    "collision",
    "headway",
    "offroad",
    "lane_distance",
    "lane_heading",
    "wrong_way",
    "progress",
    "speed",
    "overspeed",
    "accel",
    "jerk",
    "lat_accel",
    "yaw_rate",
    "red_light",
    "stop_sign",
    "crosswalk",
)


def stage_costs(
    scene: Scene, ego_tree: EgoTree, scenario_tree: ScenarioTree, weights: CostWeights
) -> StageCosts:
    """Stage costs for the DP: per stage `(n_k, M_k)` total and per-term arrays."""
    if scenario_tree.num_stages != ego_tree.num_stages:
        raise ValueError(
            f"scenario tree has {scenario_tree.num_stages} stages, ego tree {ego_tree.num_stages}"
        )
    per_node = _node_terms(scene, ego_tree, weights)  # name -> per stage (n_k,)
    totals, terms = [], {name: [] for name in TERM_NAMES}
    for k, (ego_stage, scenario_stage) in enumerate(zip(ego_tree.stages, scenario_tree.stages)):
        if scenario_stage.states.shape[3] != ego_stage.num_steps:
            raise ValueError(
                f"scenario stage {k + 1} has {scenario_stage.states.shape[3]} steps, "
                f"ego stage {ego_stage.num_steps}"
            )
        shape = (ego_stage.num_nodes, scenario_stage.num_modes)
        stage_terms = {
            name: np.broadcast_to(value[k][:, None], shape) for name, value in per_node.items()
        }
        collision, headway = pair_penalties(
            ego_stage.states[:, 1:],
            scene.ego.extent,
            scenario_stage.states,
            scenario_tree.agent_extent,
            weights,
        )
        stage_terms["collision"] = collision.sum(-1) * ego_tree.dt
        stage_terms["headway"] = headway.sum(-1) * ego_tree.dt
        totals.append(sum(getattr(weights, name) * stage_terms[name] for name in TERM_NAMES))
        for name in TERM_NAMES:
            terms[name].append(stage_terms[name])
    return StageCosts(total=tuple(totals), terms={k: tuple(v) for k, v in terms.items()})


def _node_terms(
    scene: Scene, ego_tree: EgoTree, weights: CostWeights
) -> dict[str, list[np.ndarray]]:
    """The terms that depend on the ego node only: name -> `(n_k,)` per stage. The stages of one
    length are evaluated at once (all of them in the usual layout of equal stages), each term
    summed over its stage's own steps."""
    stages = ego_tree.stages
    progress = -_progress(scene, ego_tree)
    out: dict[str, list[np.ndarray]] = {"progress": [progress[cut] for cut in _cuts(stages)]}
    lengths = [stage.num_steps for stage in stages]
    for num_steps in dict.fromkeys(lengths):
        group = [k for k, length in enumerate(lengths) if length == num_steps]
        flat = _equal_stage_terms(scene, [stages[k] for k in group], ego_tree.dt, weights)
        cuts = _cuts([stages[k] for k in group])
        for name, value in flat.items():
            out.setdefault(name, [np.empty(0)] * len(stages))
            for k, cut in zip(group, cuts):
                out[name][k] = value[cut]
    out["jerk"][0] = out["jerk"][0] + start_jerk(scene, ego_tree) ** 2 * ego_tree.dt
    return out


def _cuts(stages: list[EgoStage]) -> list[slice]:
    """Where each stage's nodes lie in an array over the nodes of `stages`, one after the other."""
    ends = np.cumsum([stage.num_nodes for stage in stages]).tolist()
    return [slice(start, end) for start, end in zip([0, *ends[:-1]], ends)]


def start_jerk(scene: Scene, ego_tree: EgoTree) -> np.ndarray:
    """`(n_1,)` [m/s^3] the jerk of going from the ego's acceleration (`scene.ego.accel`) to each
    first-stage node's starting one within a step: what a replan makes the ego feel, which the
    jerk term charges beside the jerk within the stages."""
    first = ego_tree.stages[0]
    return (first.accel[:, 0] - scene.ego.accel) / ego_tree.dt


def _equal_stage_terms(
    scene: Scene, stages: list[EgoStage], dt: float, weights: CostWeights
) -> dict[str, np.ndarray]:
    """The per-node terms but progress of `stages` of one length, nodes concatenated `(sum n_k,)`."""
    ego = np.concatenate([stage.states[:, 1:] for stage in stages])  # (sum n_k, T, 4)

    def integral(name: str) -> np.ndarray:
        values = np.concatenate([getattr(stage, name)[:, 1:] for stage in stages])
        return (values**2).sum(-1) * dt

    return {
        **_map_terms(scene, ego, dt, weights.offroad_margin),
        "speed": ((ego[..., State.V] - scene.speed_limit) ** 2).sum(-1) * dt,
        "overspeed": (np.maximum(ego[..., State.V] - scene.speed_limit, 0.0) ** 2).sum(-1) * dt,
        "accel": integral("accel"),
        "jerk": integral("jerk"),
        "lat_accel": integral("lat_accel"),
        "yaw_rate": integral("yaw_rate"),
        "red_light": red_light_penalty(scene, ego) * dt,
        "stop_sign": stop_sign_penalty(scene, ego) * dt,
        "crosswalk": crosswalk_penalty(scene, ego) * dt,
    }


def red_light_penalty(scene: Scene, ego: np.ndarray) -> np.ndarray:
    """`(N,)` the steps of each node's states `ego` `(N, T, 4)` its front spends at or past a
    stop line it must stop at, summed (rising from 0 `STOP_LINE_RAMP` before the line to 1 at it).

    The lights are `scene.traffic_lights` as they are now, held over the horizon: a red light,
    or a yellow one the ego can still stop for at `STOP_LINE_DECEL`, whose stop line lies ahead
    of the ego's front now. A front is at a line where it lies within the line's half width
    across it, heading within `STOP_LINE_HEADING` of the line's lane (of the ego's heading now,
    where the lane is unknown). 0 without lights."""
    lights = scene.traffic_lights
    if lights is None or lights.num_lights == 0:
        return np.zeros(len(ego))
    heading, half_width, room = _lines_ahead(scene)
    state = lights.state[:, 0]
    stops = (room > 0.0) & (
        (state == LightState.RED)
        | ((state == LightState.YELLOW) & (room >= scene.ego.speed**2 / (2.0 * STOP_LINE_DECEL)))
    )
    points = lights.stop_point[stops]
    return _past_lines(scene, ego, points, heading[stops], half_width[stops])


def stop_sign_penalty(scene: Scene, ego: np.ndarray) -> np.ndarray:
    """`(N,)` as `red_light_penalty`, for the stop signs (`LightState.STOP`) whose line lies
    ahead of the ego's front now, unless the ego stands at it now (`stands_at_stop_sign`): a sign is
    a stop line until the ego has stopped at it (the simulator shows a sign the ego has stopped
    at as GREEN, so it stays passed). 0 without signs."""
    lights = scene.traffic_lights
    if lights is None or not lights.is_stop_sign.any():
        return np.zeros(len(ego))
    heading, half_width, room = _lines_ahead(scene)
    stops = lights.is_stop_sign & (room > 0.0) & ~stands_at_stop_sign(-room, scene.ego.speed)
    points = lights.stop_point[stops]
    return _past_lines(scene, ego, points, heading[stops], half_width[stops])


def crosswalk_penalty(scene: Scene, ego: np.ndarray) -> np.ndarray:
    """`(N,)` as `red_light_penalty`, for the crosswalks (`scene.lane_map.crosswalks`) that a
    pedestrian is on or within `CROSSWALK_NEAR` of now and that the ego's path ahead crosses: each
    is a stop line where the path first enters it (`_crosswalk_lines`). A crosswalk the ego's
    front is on now is left to be cleared. 0 without crosswalks or pedestrians."""
    lane_map = scene.lane_map
    if lane_map is None or not lane_map.crosswalks:
        return np.zeros(len(ego))
    agents = scene.agents
    walking = agents.is_present & (agents.kind == AgentType.PEDESTRIAN)
    if not walking.any():
        return np.zeros(len(ego))
    near = lane_map.crosswalk_distance(agents.current[walking, :2]) <= CROSSWALK_NEAR
    root_front = _front(scene.ego)
    is_off = lane_map.crosswalk_distance(root_front[None])[0] > 0.0
    which = np.flatnonzero(near.any(axis=0) & is_off)
    if not len(which):
        return np.zeros(len(ego))
    points, heading, half_width = _crosswalk_lines(scene, which)
    return _past_lines(scene, ego, points, heading, half_width)


def _crosswalk_lines(scene: Scene, which: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(C', 2)` where the ego's path ahead (its route from its front on, `CROSSWALK_LOOKAHEAD`
    long, else straight along its heading) first enters each crosswalk of `which`, `(C',)` the
    path's heading there [rad] and half the crosswalk's reach across it [m]; crosswalks the path
    does not enter are left out."""
    import shapely

    root_front = _front(scene.ego)
    path = _path_ahead(scene, root_front)
    line = shapely.LineString(path)
    s_path = arc_length(path)
    points, heading, half_width = [], [], []
    for polygon in scene.lane_map.crosswalk_polygons[which]:
        inside = shapely.intersection(line, polygon)
        if inside.is_empty:
            continue
        coords = shapely.get_coordinates(inside)
        s = float(shapely.line_locate_point(line, shapely.points(coords)).min())
        segment = min(int(np.searchsorted(s_path, s, side="right")) - 1, len(path) - 2)
        delta = path[segment + 1] - path[segment]
        angle = float(np.arctan2(delta[1], delta[0]))
        entry = path[segment] + (s - s_path[segment]) / max(np.hypot(*delta), 1e-9) * delta
        outline = shapely.get_coordinates(polygon)
        normal = np.array([-np.sin(angle), np.cos(angle)])
        points.append(entry)
        heading.append(angle)
        half_width.append(float(np.abs((outline - entry) @ normal).max()))
    return np.array(points).reshape(-1, 2), np.array(heading), np.array(half_width)


def _path_ahead(scene: Scene, start: np.ndarray) -> np.ndarray:
    """`(P, 2)` the ego's route from its point nearest `start` `(2,)` on, `CROSSWALK_LOOKAHEAD`
    [m] long (straight along the ego's heading from `start` without a route)."""
    heading = np.array([np.cos(scene.ego.yaw), np.sin(scene.ego.yaw)])
    if scene.route is None:
        return np.stack([start, start + CROSSWALK_LOOKAHEAD * heading])
    route = scene.route
    s_route = arc_length(route)
    s_start = float(project(start[None], route)[0][0])
    keep = (s_route > s_start) & (s_route < s_start + CROSSWALK_LOOKAHEAD)
    first = np.interp(s_start, s_route, route[:, 0]), np.interp(s_start, s_route, route[:, 1])
    ahead = np.vstack([np.array(first)[None], route[keep]])
    return ahead if len(ahead) >= 2 else np.stack([start, start + CROSSWALK_LOOKAHEAD * heading])


def _front(ego: EgoState) -> np.ndarray:
    """`(2,)` the middle of the ego's front [m]."""
    return front_point(np.array([ego.x, ego.y]), ego.yaw, ego.length)


def _lines_ahead(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(L,)` each stop line's heading [rad] (the ego's heading now where its lane is unknown),
    half width [m] and how far ahead of the ego's front it lies now along that heading [m]."""
    lights = scene.traffic_lights
    heading, half_width = lights.stop_lines(scene.lane_map)
    heading = np.where(np.isfinite(heading), heading, scene.ego.yaw)  # (L,)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)  # (L, 2)
    # (L,) how far each line lies ahead of the ego's front now
    room = ((lights.stop_point - _front(scene.ego)) * direction).sum(1)
    return heading, half_width, room


def _past_lines(
    scene: Scene, ego: np.ndarray, points: np.ndarray, heading: np.ndarray, half_width: np.ndarray
) -> np.ndarray:
    """`(N,)` the steps of `ego` `(N, T, 4)` whose front is at or past one of the stop lines at
    `points` `(L, 2)` [m] across `heading` `(L,)` [rad], `half_width` `(L,)` [m] either side,
    summed, each rising from 0 `STOP_LINE_RAMP` before the line to 1 at it; a front counts
    where it heads within `STOP_LINE_HEADING` of the line's heading."""
    if not len(points):
        return np.zeros(len(ego))
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)  # (L, 2)
    yaw = ego[..., State.YAW]  # (N, T)
    front = front_point(ego[..., :2], yaw, scene.ego.length)
    rel = front[:, :, None] - points  # (N, T, L, 2)
    along = (rel * direction).sum(-1)
    across = rel[..., 1] * direction[:, 0] - rel[..., 0] * direction[:, 1]
    facing = np.abs(wrap_angle(yaw[..., None] - heading)) < STOP_LINE_HEADING
    at_line = facing & (np.abs(across) <= half_width)
    ramp = np.clip((along + STOP_LINE_RAMP) / STOP_LINE_RAMP, 0.0, 1.0)
    return np.where(at_line, ramp, 0.0).sum(axis=(1, 2))


def pair_reach(ego_tree: EgoTree, ego_extent, agent_extent: np.ndarray, weights: CostWeights):
    """`(A,)` [m] the centre distance between the ego and each agent beyond which no pair term
    (collision, headway) charges anything, at any node of `ego_tree`."""
    reach = collision_reach(ego_extent, agent_extent, weights.collision_margin)
    if weights.headway > 0:
        top_speed = max(float(stage.states[..., State.V].max()) for stage in ego_tree.stages)
        half_length, half_width = _headway_halves(ego_extent, agent_extent)
        desired = max(HEADWAY_MIN_GAP, top_speed * weights.headway_time)
        reach = np.maximum(reach, desired + half_length + half_width)
    return reach


def collision_reach(ego_extent, agent_extent: np.ndarray, margin: float) -> np.ndarray:
    """`(A,)` [m] the centre distance under which the ego's and an agent's covering circles can be
    closer than `margin`."""
    return circle_reach(ego_extent) + circle_reach(agent_extent) + margin


def _headway_halves(ego_extent, agent_extent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(A,)` half the two lengths and half the two widths plus `HEADWAY_LATERAL_SLACK` [m]."""
    half_length = 0.5 * (ego_extent[0] + agent_extent[:, 0])
    half_width = 0.5 * (ego_extent[1] + agent_extent[:, 1]) + HEADWAY_LATERAL_SLACK
    return half_length, half_width


def pair_offsets(ego: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """`(n, M, A, T)` complex: each agent's position minus the ego's (`x + iy` [m]) at each
    step, for ego states `(n, T, 4)` and agent states `(n or 1, M, A, T, 4)`: what the pair
    terms share."""
    # positions as complex numbers x + iy: one strided read per array instead of two
    agent_xy = np.ascontiguousarray(agents).view(np.complex128)[..., 0]  # (n or 1, M, A, T)
    ego_xy = np.ascontiguousarray(ego).view(np.complex128)[:, None, None, :, 0]  # (n, 1, 1, T)
    return agent_xy - ego_xy


def pair_penalties(
    ego: np.ndarray,
    ego_extent: np.ndarray,
    agents: np.ndarray,
    agent_extent: np.ndarray,
    weights: CostWeights,
) -> tuple[np.ndarray, np.ndarray]:
    """`collision_penalty` and `headway_penalty` (0 where `weights.headway` is 0), each
    `(n, M, T)`, from one pass over the pairs' offsets and centre distances. Shapes as in
    `collision_penalty`."""
    offset = pair_offsets(ego, agents)
    distance = np.abs(offset)  # (n, M, A, T)
    collision = _collision(
        ego, ego_extent, agents, agent_extent, weights.collision_margin, offset, distance
    )
    if weights.headway > 0:
        headway = _headway(ego, ego_extent, agent_extent, weights.headway_time, offset, distance)
    else:
        headway = np.zeros(collision.shape)
    return collision, headway


def collision_penalty(
    ego: np.ndarray,
    ego_extent: np.ndarray,
    agents: np.ndarray,
    agent_extent: np.ndarray,
    margin: float,
) -> np.ndarray:
    """Smooth penalty on the clearance between the ego's and each agent's box, per step.

    ego: `(n, T, 4)`; agents: `(n or 1, M, A, T, 4)`; agent_extent: `(A, 2)`. Both boxes are covered
    by circles; the closest circle pair adds `(1 - gap / margin)^2` when closer than `margin`, so the
    penalty starts at `margin` clearance and keeps growing as the boxes overlap more deeply.
    Summed over agents; returns `(n, M, T)`.
    """
    offset = pair_offsets(ego, agents)
    return _collision(ego, ego_extent, agents, agent_extent, margin, offset, np.abs(offset))


def _collision(ego, ego_extent, agents, agent_extent, margin, offset, distance) -> np.ndarray:
    """`collision_penalty` given the pairs' `offset` (`pair_offsets`) and its size `distance`."""
    reach = collision_reach(ego_extent, agent_extent, margin)  # (A,)
    num_nodes, num_modes, num_agents, num_steps = offset.shape
    rows = distance.reshape(num_nodes * num_modes, num_agents * num_steps)  # long inner loops
    flat = np.flatnonzero(rows < reach.repeat(num_steps))  # the pairs whose circles can come near
    if flat.size == 0:
        return np.zeros(_per_step_shape(offset))
    node, mode, agent, step = np.unravel_index(flat, offset.shape)
    ego_state = ego[node, step]
    agent_state = agents[node if agents.shape[0] > 1 else 0, mode, agent, step]
    gap = circle_gap(
        ego_state[:, :2],
        ego_state[:, State.YAW],
        ego_extent,
        agent_state[:, :2],
        agent_state[:, State.YAW],
        agent_extent[agent],
    )
    margin = max(margin, 1e-6)
    penalty = np.square(np.maximum(0.0, 1.0 - gap / margin))
    return _sum_over_agents(offset.shape, flat, penalty)


def _per_step_shape(offset: np.ndarray) -> tuple[int, int, int]:
    """`(n, M, T)` of pair offsets `(n, M, A, T)`."""
    num_nodes, num_modes, _, num_steps = offset.shape
    return num_nodes, num_modes, num_steps


def _sum_over_agents(shape: tuple, flat: np.ndarray, values: np.ndarray) -> np.ndarray:
    """`(n, M, T)` the sums over agents of `values` `(N,)` given at the flat indices `flat`
    `(N,)` of an `(n, M, A, T)` array `shape`."""
    num_nodes, num_modes, num_agents, num_steps = shape
    index = flat // (num_agents * num_steps) * num_steps + flat % num_steps  # into (n, M, T)
    size = num_nodes * num_modes * num_steps
    return np.bincount(index, values, size).reshape(num_nodes, num_modes, num_steps)


HEADWAY_MIN_GAP = 2.0  # [m] the desired gap at standstill
HEADWAY_LATERAL_SLACK = 0.3  # [m] an agent this much beside the ego's width is still ahead of it


def headway_penalty(
    ego: np.ndarray,
    ego_extent: np.ndarray,
    agents: np.ndarray,
    agent_extent: np.ndarray,
    time_gap: float,
) -> np.ndarray:
    """Penalty on following too closely, per step: `(n, M, T)` like `collision_penalty`.

    An agent is ahead of the ego when its centre is in front of the ego's and less than half the
    two widths (plus `HEADWAY_LATERAL_SLACK`) to the side, in the ego's frame. The bumper gap `g`
    [m] to it (centre distance along the ego's heading less half the two lengths) is compared with
    the desired gap `g* = max(HEADWAY_MIN_GAP, v * time_gap)` at the ego's speed `v`; each agent
    ahead closer than that adds `(1 - g / g*)^2` (at most 1: overlap is the collision term's).
    """
    offset = pair_offsets(ego, agents)
    return _headway(ego, ego_extent, agent_extent, time_gap, offset, np.abs(offset))


def _headway(ego, ego_extent, agent_extent, time_gap, offset, distance) -> np.ndarray:
    """`headway_penalty` given the pairs' `offset` (`pair_offsets`) and its size `distance`."""
    desired = np.maximum(HEADWAY_MIN_GAP, ego[..., State.V] * time_gap)  # (n, T)
    half_length, half_width = _headway_halves(ego_extent, agent_extent)  # (A,) each
    reach = desired[:, None, None, :] + half_length[:, None] + half_width[:, None]  # (n, 1, A, T)
    flat = np.flatnonzero(distance < reach)
    if flat.size == 0:
        return np.zeros(_per_step_shape(offset))
    num_agents, num_steps = offset.shape[2:]
    node_step = flat // (offset.shape[1] * num_agents * num_steps) * num_steps + flat % num_steps
    agent = flat // num_steps % num_agents
    # the offset in the ego's frame: rotate by -yaw
    rotation = np.exp(-1j * ego[..., State.YAW]).reshape(-1)  # (n * T,)
    local = offset.reshape(-1)[flat] * rotation[node_step]
    ahead = np.flatnonzero((local.real > 0) & (np.abs(local.imag) < half_width[agent]))
    gap = local.real[ahead] - half_length[agent[ahead]]
    ratio = gap / desired.reshape(-1)[node_step[ahead]]
    penalty = np.square(np.clip(1.0 - ratio, 0.0, 1.0))
    return _sum_over_agents(offset.shape, flat[ahead], penalty)


def _map_terms(
    scene: Scene, ego: np.ndarray, dt: float, offroad_margin: float
) -> dict[str, np.ndarray]:
    """Off-road (the footprint's outline against the drivable area's signed distance field) and
    lane keeping (distance and heading to the closest lane centreline), per ego node."""
    num_nodes = ego.shape[0]
    lane_map = scene.lane_map
    if lane_map is None:
        zeros = np.zeros(num_nodes)
        return {"offroad": zeros, "lane_distance": zeros, "lane_heading": zeros, "wrong_way": zeros}
    flat = ego.reshape(-1, 4)
    outline = _footprint_outline(flat, scene.ego.extent, 2 * offroad_margin)  # (N, P) x, y
    signed = lane_map.drivable_field.signed_distance_xy(*outline)
    depth = np.maximum(offroad_margin - signed, 0.0)  # [m] past the margin, per outline point
    offroad = (depth + depth**2).sum(-1)  # linear so that small violations already count
    sampled, lane_dt = _lane_samples(ego, dt)
    projection = lane_map.project(sampled[:, :2], sampled[:, State.YAW])

    def per_node(values: np.ndarray, step_dt: float) -> np.ndarray:
        return values.reshape(num_nodes, -1).sum(-1) * step_dt

    return {
        "offroad": per_node(offroad, dt),
        "lane_distance": per_node(np.square(projection.offset), lane_dt),
        "lane_heading": per_node(np.square(projection.heading_error), lane_dt),
        "wrong_way": per_node(against_lane_speed(lane_map, sampled, projection), lane_dt),
    }


def against_lane_speed(lane_map, states: np.ndarray, own: LaneProjection) -> np.ndarray:
    """`(N,)` [m/s] how fast each state `(N, 4)` drives against the direction of the lane it is
    in: its speed times minus the cosine of its heading error, where it lies within half the
    width of a lane headed more than 90 degrees away from it and within half the width of no lane
    of its own direction (`own`: the states' projection with their headings); else 0. Summed over
    time it is the metres driven the wrong way that the score's driving-direction check counts
    (`tpp.metrics.score.wrong_way_distance`)."""
    out = np.zeros(len(states))
    is_own = (own.distance <= lane_map.widths[own.lane] / 2) & (
        np.abs(own.heading_error) <= np.pi / 2
    )
    rows = np.flatnonzero(~is_own)
    if not len(rows):
        return out
    closest = lane_map.project(states[rows, :2])
    along = np.cos(states[rows, State.YAW] - closest.lane_heading)
    inside = closest.distance <= lane_map.widths[closest.lane] / 2
    out[rows] = np.where(inside, np.maximum(0.0, -along) * states[rows, State.V], 0.0)
    return out


def _lane_samples(ego: np.ndarray, dt: float) -> tuple[np.ndarray, float]:
    """The states `(n * K, 4)` the lane terms are evaluated at, and the time [s] each
    stands for. Lane keeping is smooth along a segment: every LANE_STRIDE-th step (ending at the
    stage's end), each standing for LANE_STRIDE steps, halves the projection work."""
    num_nodes, num_steps = ego.shape[:2]
    sampled = ego[:, ::-1][:, ::LANE_STRIDE].reshape(-1, 4)
    return sampled, dt * num_steps / (len(sampled) // num_nodes)


def _footprint_outline(
    states: np.ndarray, extent: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """Points along the footprint's edges, their x and y `(N, P)` for states `(N, 4)`, at most
    `spacing` apart and starting at each corner: a box whose corners are on the road can still cut
    across a kerb or a gap between them, and any edge that crosses the drivable boundary then has
    a point within `spacing / 2` of it."""
    corners = box_corners_xy(states[:, :2], states[:, State.YAW], extent)  # FL RL RR FR, (N, 4)
    length, width = np.asarray(extent, dtype=float)[:2]
    edge, fraction = _outline_places(float(length), float(width), float(spacing))
    outline = []
    for corner in corners:  # x, then y
        start, end = corner[:, edge], corner[:, (edge + 1) % 4]  # (N, P)
        outline.append(start + fraction * (end - start))
    return outline[0], outline[1]


@lru_cache(maxsize=16)
def _outline_places(length: float, width: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """`(P,)` each outline point's edge (from corner `edge` to the next) and `(P,)` its place
    along that edge, in [0, 1), for a box `length` x `width` [m] and points `spacing` [m] apart."""
    edge, fraction = [], []
    for side, size in enumerate((length, width, length, width)):
        count = max(1, int(np.ceil(size / max(spacing, 1e-3))))
        edge.append(np.full(count, side))
        fraction.append(np.arange(count) / count)
    return np.concatenate(edge), np.concatenate(fraction)


def _progress(scene: Scene, ego_tree: EgoTree) -> np.ndarray:
    """Distance gained over each node's stage [m], stages concatenated: along the route, else
    toward the goal, else travelled."""
    stages = ego_tree.stages
    if scene.route is None and scene.goal is None:
        return np.concatenate(
            [np.linalg.norm(np.diff(s.states[..., :2], axis=1), axis=-1).sum(-1) for s in stages]
        )
    ends = np.concatenate([ego_tree.root[None, :2]] + [s.states[:, -1, :2] for s in stages])
    if scene.route is not None:
        along, _, _ = project(ends, stretch_near(scene.route, ends, ROUTE_MARGIN))
    else:
        along = -np.linalg.norm(ends - scene.goal, axis=-1)
    first = np.cumsum([0, 1] + [s.num_nodes for s in stages])  # where each stage starts in `ends`
    return np.concatenate(
        [
            along[first[k + 1] :][: s.num_nodes] - along[first[k] + s.parent]
            for k, s in enumerate(stages)
        ]
    )
