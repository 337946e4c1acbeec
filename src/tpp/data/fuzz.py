"""Random scenes for fuzzing the planner, careless inputs among them.

`random_scene(rng)` draws a lane map (or none), an ego, agents, a route and a goal, mostly sane and
now and then broken the ways real files are: repeated centreline points, lanes of two points or of
zero length, no lane at all, widths and extents of zero or below, NaN or infinite states, negative
speeds, routes that stand still. Invalid history steps of agents carry NaN, as padded logs do. The
same generator state gives the same scene.
"""

from __future__ import annotations

import numpy as np

from tpp.config import DynamicLimits
from tpp.geometry import wrap_angle
from tpp.maps.lanes import LaneMap
from tpp.types import Agents, AgentType, EgoState, Plan, Scene, State

FAULT_RATE = 0.03  # probability of each kind of broken input in one scene
MAX_AGENTS = 30
MAX_HIST = 10  # history steps, the last one is now
MAX_LANES = 6
AREA = 60.0  # [m] half the side of the square the scene is drawn in
HISTORY_STEPS = (0.1, 0.1, 0.04, 0.2)  # [s] the scene's history step, drawn from these
FEASIBILITY_TOLERANCE = (
    1e-6  # [m/s, m/s^2, rad/s, rad] slack on every limit a plan is checked against
)


def _is_faulty(rng: np.random.Generator) -> bool:
    return bool(rng.random() < FAULT_RATE)


def _bad_number(rng: np.random.Generator) -> float:
    """NaN, an infinity, or a value of zero or below."""
    return float(rng.choice([np.nan, np.inf, -np.inf, 0.0, -1.0]))


def random_centerline(rng: np.random.Generator, origin: np.ndarray) -> np.ndarray:
    """`(num_points, 2)` one lane centreline [m] near `origin` `(2,)`: a straight line, an arc or a
    random walk, or a degenerate one (two points, repeated points, all points equal, a non-finite
    point)."""
    start = origin + rng.uniform(-AREA, AREA, 2)
    heading = rng.uniform(-np.pi, np.pi)
    length = rng.uniform(5.0, 150.0)
    num_points = int(rng.integers(2, 40))
    s = np.linspace(0.0, length, num_points)
    shape = rng.choice(["straight", "arc", "walk", "two_points", "repeated"])
    if shape == "arc":
        curvature = rng.uniform(-0.1, 0.1)
        angle = heading + curvature * s
        step = np.diff(s, prepend=0.0)
        line = start + np.cumsum(step[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1), 0)
    elif shape == "walk":
        angle = heading + np.cumsum(rng.normal(0.0, 0.3, num_points))
        step = np.full(num_points, length / num_points)
        step[0] = 0.0
        line = start + np.cumsum(step[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1), 0)
    else:
        direction = np.array([np.cos(heading), np.sin(heading)])
        line = start + s[:, None] * direction
        if shape == "two_points":
            line = line[[0, -1]]
        elif shape == "repeated":
            line = np.repeat(line, rng.integers(1, 4, len(line)), axis=0)
    if _is_faulty(rng):
        line = np.repeat(line[:1], len(line), axis=0)  # zero length
    if _is_faulty(rng):
        line[int(rng.integers(len(line)))] = _bad_number(rng)
    return line


def random_lane_map(rng: np.random.Generator, origin: np.ndarray) -> LaneMap:
    """A map of random centrelines near `origin` `(2,)` (none, now and then); widths [m] and speed
    limits [m/s] now and then broken."""
    num_lanes = 0 if _is_faulty(rng) else int(rng.integers(1, MAX_LANES + 1))
    centerlines = [random_centerline(rng, origin) for _ in range(num_lanes)]
    widths = rng.uniform(2.5, 4.5, num_lanes)
    if num_lanes and _is_faulty(rng):
        widths[int(rng.integers(num_lanes))] = _bad_number(rng)
    speed_limits = rng.uniform(5.0, 30.0, num_lanes)
    speed_limits[rng.random(num_lanes) < 0.5] = np.nan  # unknown
    if num_lanes and _is_faulty(rng):
        speed_limits[int(rng.integers(num_lanes))] = float(rng.choice([np.inf, -5.0]))
    return LaneMap.from_centerlines(centerlines, widths, speed_limits=speed_limits)


def random_ego(rng: np.random.Generator, lane_map: LaneMap | None, origin: np.ndarray) -> EgoState:
    """An ego on or near a lane (or anywhere near `origin` `(2,)`), at any speed up to beyond the
    dynamic limits."""
    if lane_map is not None and rng.random() < 0.7:
        lane = int(rng.integers(lane_map.num_lanes))
        s = rng.uniform(0.0, lane_map.lengths[lane])
        xy, heading = lane_map.pose_at(np.array([lane]), np.array([s]), rng.normal(0.0, 1.0))
        x, y = xy[0]
        yaw = heading[0] + rng.normal(0.0, 0.2)
    else:
        x, y = origin + rng.uniform(-AREA, AREA, 2)
        yaw = rng.uniform(-4.0 * np.pi, 4.0 * np.pi)
    values = {
        "x": float(x),
        "y": float(y),
        "speed": float(rng.choice([0.0, 1e-4, rng.uniform(0.0, 35.0), rng.uniform(0.0, 15.0)])),
        "yaw": float(yaw),
        "length": float(rng.uniform(3.0, 6.0)),
        "width": float(rng.uniform(1.5, 2.5)),
        "accel": float(rng.uniform(-8.0, 4.0)),
    }
    if _is_faulty(rng):
        values[str(rng.choice(list(values)))] = _bad_number(rng)
    return EgoState(**values)


def random_agents(rng: np.random.Generator, ego: EgoState, dt: float) -> Agents:
    """0..`MAX_AGENTS` agents around the ego with constant-velocity histories at `dt` [s]; some
    absent now or in the past (NaN there), now and then one on the ego; extents and states now
    and then broken."""
    num_agents = int(rng.integers(0, MAX_AGENTS + 1))
    num_hist = int(rng.integers(1, MAX_HIST + 1))
    centre = np.array([ego.x, ego.y])
    position = centre + rng.uniform(-AREA, AREA, (num_agents, 2)) * rng.uniform(0.0, 1.0)
    if num_agents and rng.random() < 0.1:
        position[0] = centre
    speed = rng.uniform(0.0, 30.0, num_agents) * (rng.random(num_agents) < 0.8)
    yaw = rng.uniform(-np.pi, np.pi, num_agents)
    back = (num_hist - 1 - np.arange(num_hist)) * dt  # (num_hist,) seconds before now
    direction = np.stack([np.cos(yaw), np.sin(yaw)], 1)  # (A, 2)
    states = np.empty((num_agents, num_hist, 4))
    states[..., :2] = position[:, None] - (speed[:, None] * back)[..., None] * direction[:, None]
    states[..., 2] = speed[:, None]
    states[..., 3] = yaw[:, None]
    valid = rng.random((num_agents, num_hist)) < 0.9
    valid[:, -1] |= rng.random(num_agents) < 0.7
    states[~valid] = np.nan
    extent = np.stack([rng.uniform(0.3, 12.0, num_agents), rng.uniform(0.3, 3.0, num_agents)], 1)
    if num_agents and _is_faulty(rng):
        extent[int(rng.integers(num_agents)), int(rng.integers(2))] = _bad_number(rng)
    if num_agents and _is_faulty(rng):
        agent, step = int(rng.integers(num_agents)), int(rng.integers(num_hist))
        states[agent, step, int(rng.integers(4))] = _bad_number(rng)
        valid[agent, step] = True
    return Agents(
        states=states,
        valid=valid,
        extent=extent,
        kind=rng.integers(0, len(AgentType), num_agents),
    )


def random_route(rng: np.random.Generator, lane_map: LaneMap | None, ego: EgoState) -> np.ndarray:
    """`(num_points, 2)` a lane's centreline, a line ahead of the ego or a degenerate polyline."""
    if lane_map is not None and rng.random() < 0.5:
        return lane_map.centerlines[int(rng.integers(lane_map.num_lanes))].copy()
    ahead = np.array([np.cos(ego.yaw), np.sin(ego.yaw)])
    s = np.linspace(0.0, rng.uniform(0.0, 200.0), int(rng.integers(2, 30)))
    route = np.array([ego.x, ego.y]) + s[:, None] * ahead
    if _is_faulty(rng):
        route = np.repeat(route[:1], len(route), axis=0)
    return route


def random_scene(rng: np.random.Generator) -> Scene:
    """One random `Scene` from `rng`: a map of up to `MAX_LANES` lanes or none, an ego at any
    state, up to `MAX_AGENTS` agents, a route and a goal or none; now and then far from the origin
    (as in map coordinates), with a history step of 0.04 or 0.2 s instead of 0.1 s.

    Broken inputs raise `tpp.types.SceneError` here, as the constructors refuse them, or later,
    from the planner; every other exception is a fault of the code.
    """
    origin = rng.uniform(-1e6, 1e6, 2) if rng.random() < 0.1 else np.zeros(2)  # map coordinates
    dt = float(rng.choice(HISTORY_STEPS))
    lane_map = random_lane_map(rng, origin) if rng.random() < 0.75 else None
    ego = random_ego(rng, lane_map, origin)
    agents = random_agents(rng, ego, dt)
    route = random_route(rng, lane_map, ego) if rng.random() < 0.6 else None
    goal = np.array([ego.x, ego.y]) + rng.uniform(-100.0, 100.0, 2) if rng.random() < 0.3 else None
    speed_limit = float(rng.uniform(1.0, 35.0))
    if _is_faulty(rng):
        speed_limit = _bad_number(rng)
    return Scene(
        ego=ego,
        agents=agents,
        lane_map=lane_map,
        route=route,
        goal=goal,
        dt=dt,
        name="fuzz",
        speed_limit=speed_limit,
    )


def plan_violations(plan: Plan, scene: Scene, limits: DynamicLimits) -> list[str]:
    """What is wrong with a plan for `scene`, one name per broken rule (empty: none).

    `empty`: no trajectory or not one row per step of the tree; `non_finite`: a NaN or infinite
    state or derived quantity; `start`: the trajectory does not start at the ego; `reversing`: a
    speed below 0; `speed`: above `limits.max_speed` (or the ego's speed, where that is higher);
    `accel`, `lat_accel`, `yaw_rate`: the chosen nodes beyond `limits`; `heading_step`: the heading
    turning faster than `limits.max_yaw_rate` between two states.
    """
    trajectory = np.asarray(plan.trajectory, dtype=float)
    num_steps = sum(stage.num_steps for stage in plan.ego_tree.stages)
    if trajectory.ndim != 2 or trajectory.shape != (num_steps + 1, len(State)) or num_steps == 0:
        return ["empty"]
    stages_nodes = list(zip(plan.ego_tree.stages, plan.stage_nodes))
    derived = {
        name: np.concatenate([getattr(stage, name)[node] for stage, node in stages_nodes])
        for name in ("accel", "lat_accel", "yaw_rate")
    }
    if not np.isfinite(trajectory).all() or not all(np.isfinite(v).all() for v in derived.values()):
        return ["non_finite"]
    found = []
    if not np.allclose(trajectory[0], scene.ego.array, atol=1e-6):
        found.append("start")
    speed = trajectory[:, State.V]
    if (speed < -FEASIBILITY_TOLERANCE).any():
        found.append("reversing")
    if (speed > max(limits.max_speed, scene.ego.speed) + FEASIBILITY_TOLERANCE).any():
        found.append("speed")
    accel = derived["accel"]
    if (accel > limits.max_accel + FEASIBILITY_TOLERANCE).any() or (
        accel < -limits.max_decel - FEASIBILITY_TOLERANCE
    ).any():
        found.append("accel")
    if (np.abs(derived["lat_accel"]) > limits.max_lat_accel + FEASIBILITY_TOLERANCE).any():
        found.append("lat_accel")
    if (np.abs(derived["yaw_rate"]) > limits.max_yaw_rate + FEASIBILITY_TOLERANCE).any():
        found.append("yaw_rate")
    heading_step = np.abs(wrap_angle(np.diff(trajectory[:, State.YAW])))
    if (heading_step > limits.max_yaw_rate * plan.ego_tree.dt + FEASIBILITY_TOLERANCE).any():
        found.append("heading_step")
    return found
