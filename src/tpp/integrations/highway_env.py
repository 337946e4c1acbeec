"""Drive the ego of a highway-env environment with our planners (extra `highway`).

Every policy step (`POLICY_FREQUENCY`, the same for every planner) the controller reads
highway-env's road network (into a `LaneMap`, once per road geometry) and its vehicles (into
`Agents`, with a short history kept between steps) into a `Scene`, plans, and turns the plan's
first policy period into a continuous action `[acceleration, steering]` for highway-env's
kinematic bicycle. The action ranges are set from our `DynamicLimits`, so that every sampled plan
can be driven.

Planner `pdm` (the PDM-Closed-style peer) plans here like ours. Planner `idm` is highway-env's
own rule-based driver, not the route-following peer of that name: the ego is replaced by an
`IDMVehicle` (IDM longitudinally, MOBIL lane changes) at the same state, with the same route and
desired speed as our planners get; the action passed to the environment is then ignored. Metrics
are computed identically for all planners.

highway-env's reward functions are not used (those of `merge-v0` and `roundabout-v0` reject
continuous actions): the environment is a subclass whose rewards are zero.

`HighwaySimulator` puts this behind `tpp.sim.protocol.Simulator`, for `tpp eval --sim highway`
and `tpp highway`.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from tpp.config import HIGHWAY_PLANNER, DynamicLimits, PlannerConfig
from tpp.dynamics import fastest_drive
from tpp.geometry import wrap_angle
from tpp.maps.lanes import LaneMap
from tpp.maps.polyline import arc_length, dedupe, interpolate, project
from tpp.planner.rule_based import RULE_BASED_NAMES
from tpp.planner.tpp import PLANNER_NAMES, Planner
from tpp.prediction.base import Predictor
from tpp.sim.protocol import Episode
from tpp.types import Agents, AgentType, EgoState, EgoTree, Plan, ScenarioTree, Scene, State

ENV_IDS = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v1")
HIGHWAY_PLANNERS = (*PLANNER_NAMES, *RULE_BASED_NAMES)  # "idm" here: highway-env's own driver
POLICY_FREQUENCY = 5.0  # [Hz] decisions (and replans) per second, all planners
FALLBACK_DURATION = 20.0  # [s] episode limit where the environment sets none (merge-v0)
DESTINATIONS = {"roundabout-v0": "nxs"}  # the ego's goal node where the env does not configure one
PERCEPTION_RADIUS = 100.0  # [m] vehicles farther from the ego are not given to the planner
NUM_HIST = 6  # policy steps of agent history kept (1 s at 5 Hz, and now)
SCENE_DT = 0.1  # [s] the history the predictors get is resampled to this step (as in the logs)
SCENE_HIST = 10  # steps of history in the scene
CURVE_SPACING = 1.0  # [m] sampling of curved lanes into centrelines
CONNECT_TOL = 1.0  # [m] a lane that starts this close to another's end is its successor
ROUTE_EXTENSION = 100.0  # [m] the route runs on straight past its last lane
NEWTON_STEPS = 4
MAX_SLIP = 1.2  # [rad] bound on the slip angle while solving for the steering
DEFAULT_DESIRED_SPEED = 20.0  # [m/s] where the ego's lane has no speed limit
MAX_ROUTE_LANES = 50
CURVE_LAT_ACCEL = 3.0  # [m/s^2] lateral acceleration the desired speed allows in route curves
CURVE_DECEL = 2.0  # [m/s^2] braking the desired speed allows to slow for a curve ahead
CURVE_HORIZON = 4.0  # [s] curves this far ahead (at the current speed) lower the desired speed
MARGIN_TIME = 0.07  # [s] the collision margin grows with speed: this many seconds of travel

LaneKey = tuple[str, str, int]


def _require_highway_env():
    """Import highway-env (which registers its environments) or say which extra to install."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import highway_env
    except ModuleNotFoundError as error:
        raise ValueError(
            'the highway integration needs highway-env: pip install "tpp[highway]"'
        ) from error
    return highway_env


@dataclass(frozen=True)
class HighwayConfig:
    """One highway-env evaluation: the environment, the planner and how the ego is driven.

    `duration`: episode limit [s]; None keeps the environment's own (`FALLBACK_DURATION` where it
    has none). `planner`: one of `HIGHWAY_PLANNERS`. `predictor`: a predictor name for our planners.
    """

    env_id: str = "highway-v0"
    planner: str = "tpp"
    predictor: str = "reactive"
    policy_frequency: float = POLICY_FREQUENCY  # [Hz]
    duration: float | None = None  # [s]
    perception_radius: float = PERCEPTION_RADIUS  # [m]
    num_hist: int = NUM_HIST
    curve_lat_accel: float = CURVE_LAT_ACCEL  # [m/s^2] see `curve_speed`
    margin_time: float = MARGIN_TIME  # [s] see `collision_margin`
    planner_config: PlannerConfig = HIGHWAY_PLANNER

    def __post_init__(self) -> None:
        if self.planner not in HIGHWAY_PLANNERS:
            raise ValueError(
                f"unknown planner {self.planner!r}; choose from {', '.join(HIGHWAY_PLANNERS)}"
            )
        if not (math.isfinite(self.policy_frequency) and self.policy_frequency > 0):
            raise ValueError(
                f"HighwayConfig.policy_frequency must be > 0, got {self.policy_frequency}"
            )
        if self.duration is not None and not self.duration > 0:
            raise ValueError(f"HighwayConfig.duration must be > 0 or None, got {self.duration}")
        if self.num_hist < 1:
            raise ValueError(f"HighwayConfig.num_hist must be >= 1, got {self.num_hist}")

    @property
    def control_period(self) -> float:
        """[s] how long one action is held."""
        return 1.0 / self.policy_frequency


def action_ranges(
    limits: DynamicLimits, length: float
) -> tuple[tuple[float, float], tuple[float, float]]:
    """highway-env's `acceleration_range` [m/s^2] and `steering_range` [rad] that match `limits`
    for a kinematic bicycle of `length` [m] (front wheel steering, centre of gravity mid-way)."""
    max_steering = steering_for_curvature(limits.max_curvature, length)
    return (-limits.max_decel, limits.max_accel), (-max_steering, max_steering)


def steering_for_curvature(curvature: float | np.ndarray, length: float) -> float | np.ndarray:
    """The front wheel angle [rad] at which highway-env's bicycle drives a path of `curvature`
    [1/m]: its heading turns at `v sin(beta) / (length / 2)` with slip `beta = atan(tan(delta)/2)`."""
    sin_beta = np.clip(np.asarray(curvature, dtype=float) * length / 2.0, -1.0, 1.0)
    steering = np.arctan(2.0 * np.tan(np.arcsin(sin_beta)))
    return float(steering) if np.ndim(steering) == 0 else steering


def make_env(config: HighwayConfig):
    """The highway-env environment `config.env_id` with continuous actions matching our limits.

    It is the registered environment's class with rewards switched off (we do not use them), the
    kinematic (not the dynamical) bicycle, and `config.policy_frequency`. Raises ValueError when
    the id cannot be made.
    """
    _require_highway_env()
    import gymnasium as gym

    try:
        spec = gym.spec(config.env_id)
    except gym.error.Error as error:
        raise ValueError(
            f"cannot make highway-env environment {config.env_id!r}: {error} "
            f"(tested: {', '.join(ENV_IDS)})"
        ) from error
    from gymnasium.envs.registration import load_env_creator

    base = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else None
    if not isinstance(base, type) or not hasattr(base, "_rewards"):
        raise ValueError(f"environment {config.env_id!r} is not a highway-env environment")
    env_class = type(f"Unrewarded{base.__name__}", (base,), {"_reward": _no_reward})
    env_class._rewards = _no_rewards
    length = 5.0  # highway-env's Vehicle.LENGTH [m]
    accel_range, steering_range = action_ranges(config.planner_config.sampler.limits, length)
    env_config = {
        **spec.kwargs.get("config", {}),
        "action": {
            "type": "ContinuousAction",
            "acceleration_range": list(accel_range),
            "steering_range": list(steering_range),
            "longitudinal": True,
            "lateral": True,
            "dynamical": False,
            "clip": True,
        },
        "policy_frequency": config.policy_frequency,
    }
    if config.duration is not None:
        env_config["duration"] = config.duration
    return env_class(config=env_config)


def _no_reward(self, action) -> float:
    return 0.0


def _no_rewards(self, action) -> dict[str, float]:
    return {}


def episode_duration(env, config: HighwayConfig) -> float:
    """The episode's time limit [s]: `config.duration`, else the environment's, else
    `FALLBACK_DURATION`."""
    if config.duration is not None:
        return float(config.duration)
    duration = env.unwrapped.config.get("duration")
    return float(duration) if duration else FALLBACK_DURATION


@dataclass(frozen=True)
class RoadMap:
    """A highway-env road network as our `LaneMap`; `keys[i]` is lane `i`'s highway-env index
    `(from node, to node, lane id)`."""

    lane_map: LaneMap
    keys: tuple[LaneKey, ...]

    def index(self, key: LaneKey) -> int:
        return self.keys.index(tuple(key))


def lane_keys(network) -> list[LaneKey]:
    """Every lane of a highway-env `RoadNetwork`, in the order of its graph."""
    return [
        (start, end, lane_id)
        for start, ends in network.graph.items()
        for end, lanes in ends.items()
        for lane_id in range(len(lanes))
    ]


def lane_centerline(lane, spacing: float = CURVE_SPACING) -> np.ndarray:
    """`(num_points, 2)` a highway-env lane's centre line [m]: the ends of a straight lane, points
    every `spacing` [m] or closer along a curved one."""
    from highway_env.road.lane import StraightLane

    length = float(lane.length)
    if isinstance(lane, StraightLane):
        s = np.array([0.0, length])
    else:
        s = np.linspace(0.0, length, max(2, math.ceil(length / spacing) + 1))
    return np.array([lane.position(float(si), 0.0) for si in s], dtype=float)


def road_map(
    network, keys: Sequence[LaneKey] | None = None, drivable: object | None = None
) -> RoadMap:
    """Read a highway-env `RoadNetwork` (its lanes `keys`, default all) into a `LaneMap`: centre
    lines, widths, speed limits and successors from the network graph (lane `b -> c` follows
    `a -> b` when it starts within `CONNECT_TOL` of its end). Neighbours are inferred by the
    `LaneMap`; the drivable area too, unless given (a shapely geometry)."""
    keys = lane_keys(network) if keys is None else [tuple(key) for key in keys]
    lanes = [network.get_lane(key) for key in keys]
    lines = [lane_centerline(lane) for lane in lanes]
    widths = [float(lane.width_at(0.0)) for lane in lanes]
    limits = [
        np.nan if getattr(lane, "speed_limit", None) is None else float(lane.speed_limit)
        for lane in lanes
    ]
    starts = np.array([line[0] for line in lines])
    by_start_node: dict[str, list[int]] = {}
    for i, (start, _, _) in enumerate(keys):
        by_start_node.setdefault(start, []).append(i)
    successors = []
    for i, (_, end, _) in enumerate(keys):
        candidates = np.array(by_start_node.get(end, []), dtype=int)
        if len(candidates):
            gap = np.linalg.norm(starts[candidates] - lines[i][-1], axis=1)
            candidates = candidates[np.argsort(gap, kind="stable")][np.sort(gap) <= CONNECT_TOL]
        successors.append(tuple(int(j) for j in candidates))
    lane_map = LaneMap.from_centerlines(
        lines, widths, successors=successors, speed_limits=limits, drivable=drivable
    ).prepare()
    return RoadMap(lane_map=lane_map, keys=tuple(keys))


def route_roads(network, lanes: Sequence[LaneKey]) -> list[LaneKey]:
    """Every lane of the roads (node pairs) that `lanes` run on: where the ego may drive."""
    roads = list(dict.fromkeys((start, end) for start, end, _ in lanes))
    return [(start, end, i) for start, end in roads for i in range(len(network.graph[start][end]))]


@dataclass(frozen=True)
class TrafficMapPredictor:
    """A predictor that sees the whole road network while the ego plans on its route's roads:
    `inner` predicts on `scene` with its lane map replaced by `lane_map`."""

    inner: Predictor
    lane_map: LaneMap

    @property
    def name(self) -> str:
        return self.inner.name

    def predict(
        self, scene: Scene, ego_tree: EgoTree, relevant: np.ndarray | None = None
    ) -> ScenarioTree:
        return self.inner.predict(replace(scene, lane_map=self.lane_map), ego_tree, relevant)


def road_fingerprint(network) -> tuple:
    """A hashable summary of a road network's geometry, to reuse its map across episodes."""
    out = []
    for key in lane_keys(network):
        lane = network.get_lane(key)
        start, end = lane.position(0.0, 0.0), lane.position(float(lane.length), 0.0)
        out.append((key, *np.round(np.concatenate([start, end]), 3), round(float(lane.length), 3)))
    return tuple(out)


def route_lanes(network, lane_index: LaneKey, destination: str | None) -> list[LaneKey]:
    """The ego's lanes from `lane_index` on: along the network's shortest path to `destination`,
    or (without one) through the first next road at each node; on each next road the lane whose
    start is closest to the end of the previous one."""
    chain = [tuple(lane_index)]
    nodes: list[str] = []
    if destination is not None:
        nodes = network.shortest_path(lane_index[1], destination)
    else:
        node, seen = lane_index[1], {lane_index[0]}
        while node in network.graph and node not in seen and len(nodes) < MAX_ROUTE_LANES:
            nodes.append(node)
            seen.add(node)
            node = next(iter(network.graph[node]))
        if node not in seen or not nodes:
            nodes.append(node)
    for start, end in itertools.pairwise(nodes):
        previous_end = network.get_lane(chain[-1]).position(
            float(network.get_lane(chain[-1]).length), 0.0
        )
        lanes = network.graph[start][end]
        gaps = [np.linalg.norm(lane.position(0.0, 0.0) - previous_end) for lane in lanes]
        chain.append((start, end, int(np.argmin(gaps))))
    return chain


def route_polyline(roads: RoadMap, lanes: Sequence[LaneKey]) -> np.ndarray:
    """`(num_points, 2)` the centre lines of `lanes` joined, run on straight `ROUTE_EXTENSION`."""
    lane_map = roads.lane_map
    line = dedupe(np.concatenate([lane_map.centerlines[roads.index(key)] for key in lanes]))
    direction = line[-1] - line[-2]
    direction = direction / max(np.linalg.norm(direction), 1e-9)
    return np.vstack([line, line[-1] + ROUTE_EXTENSION * direction])


@dataclass(frozen=True)
class AgentHistory:
    """The other road users seen so far, one row each, at the policy steps.

    `vehicles`: the highway-env objects (kept, so that identities stay unique); `states`:
    `(num_agents, num_hist, 4)` packed `State`, oldest first; `valid`: `(num_agents, num_hist)`;
    `extent`: `(num_agents, 2)`; `kind`: `(num_agents,)` `AgentType`.
    """

    vehicles: tuple = ()
    states: np.ndarray = field(default_factory=lambda: np.zeros((0, NUM_HIST, 4)))
    valid: np.ndarray = field(default_factory=lambda: np.zeros((0, NUM_HIST), bool))
    extent: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, int))


def vehicle_state(vehicle) -> np.ndarray:
    """`(4,)` packed `State` of a highway-env vehicle or object (speed clipped at 0)."""
    x, y = vehicle.position
    return np.array([x, y, max(float(vehicle.speed), 0.0), float(vehicle.heading)])


def update_history(
    history: AgentHistory, others: Sequence, num_hist: int = NUM_HIST
) -> AgentHistory:
    """The history one policy step later: every object in `others` gets its current state appended
    (a new one starts with an invalid past); objects no longer seen are dropped."""
    if history.states.shape[1] != num_hist:
        history = AgentHistory(
            states=np.zeros((0, num_hist, 4)), valid=np.zeros((0, num_hist), bool)
        )
    row_of = {id(vehicle): i for i, vehicle in enumerate(history.vehicles)}
    rows = np.array([row_of.get(id(vehicle), -1) for vehicle in others], dtype=int)
    num_agents = len(others)
    states = np.zeros((num_agents, num_hist, 4))
    valid = np.zeros((num_agents, num_hist), bool)
    seen = rows >= 0
    states[seen, :-1] = history.states[rows[seen], 1:]
    valid[seen, :-1] = history.valid[rows[seen], 1:]
    if num_agents:
        states[:, -1] = np.array([vehicle_state(vehicle) for vehicle in others])
        valid[:, -1] = True
    from highway_env.vehicle.kinematics import Vehicle

    return AgentHistory(
        vehicles=tuple(others),
        states=states,
        valid=valid,
        extent=np.array([[float(v.LENGTH), float(v.WIDTH)] for v in others], dtype=float).reshape(
            -1, 2
        ),
        kind=np.array(
            [AgentType.VEHICLE if isinstance(v, Vehicle) else AgentType.STATIC for v in others],
            dtype=int,
        ),
    )


def visible_objects(env, radius: float = PERCEPTION_RADIUS) -> list:
    """The vehicles (other than the ego) and collidable objects within `radius` [m] of the ego."""
    road, ego = env.unwrapped.road, env.unwrapped.vehicle
    candidates = [v for v in road.vehicles if v is not ego]
    candidates += [o for o in road.objects if getattr(o, "collidable", True)]
    return [o for o in candidates if np.linalg.norm(o.position - ego.position) <= radius]


def desired_speed(env) -> float:
    """[m/s] the speed limit of the ego's current lane (`DEFAULT_DESIRED_SPEED` without one)."""
    limit = getattr(env.unwrapped.vehicle.lane, "speed_limit", None)
    return float(limit) if limit else DEFAULT_DESIRED_SPEED


def curve_speed(
    route: np.ndarray,
    position: np.ndarray,
    speed: float,
    lat_accel: float = CURVE_LAT_ACCEL,
    decel: float = CURVE_DECEL,
    horizon: float = CURVE_HORIZON,
) -> float:
    """[m/s] the highest speed now from which the ego can slow down (at `decel` [m/s^2]) to every
    curve of `route` ahead within `horizon` [s] at `speed` (plus 10 m), taking each curve at
    `lat_accel` [m/s^2]; inf on a straight route."""
    along, _, _ = project(np.asarray(position, dtype=float)[None], route)
    s_cum = arc_length(route)
    turn = np.abs(wrap_angle(np.diff(np.arctan2(*np.diff(route, axis=0).T[::-1]))))  # (P - 2,)
    span = 0.5 * (s_cum[2:] - s_cum[:-2])  # arc length each vertex's turn is spread over
    curvature = turn / np.maximum(span, 1e-6)
    ahead = s_cum[1:-1] - float(along[0])
    near = (ahead >= -2.0) & (ahead <= speed * horizon + 10.0) & (curvature > 1e-3)
    if not near.any():
        return math.inf
    allowed = np.sqrt(lat_accel / curvature[near] + 2.0 * decel * np.maximum(ahead[near], 0.0))
    return float(allowed.min())


def resample_history(
    states: np.ndarray,
    valid: np.ndarray,
    step: float,
    dt: float = SCENE_DT,
    num_out: int = SCENE_HIST,
) -> tuple[np.ndarray, np.ndarray]:
    """A history sampled every `step` [s] resampled every `dt` [s] by linear interpolation.

    `states`: `(num_agents, num_hist, 4)`, `valid`: `(num_agents, num_hist)`, the last step now.
    Returns `(num_agents, num_out, 4)` and `(num_agents, num_out)`, the last step now; a step is
    valid where both samples around it are (headings are interpolated the short way round).
    """
    num_agents, num_hist = valid.shape
    times = dt * np.arange(1 - num_out, 1)  # (num_out,) [s], <= 0
    position = (num_hist - 1) + times / step  # fractional index into the source
    low = np.clip(np.floor(position + 1e-9).astype(int), 0, num_hist - 1)
    high = np.clip(low + 1, 0, num_hist - 1)
    frac = np.clip(position - low, 0.0, 1.0)[None, :, None]
    inside = position >= -1e-9
    a, b = states[:, low], states[:, high]
    out = a + frac * (b - a)
    out[..., State.YAW] = a[..., State.YAW] + frac[..., 0] * wrap_angle(
        b[..., State.YAW] - a[..., State.YAW]
    )
    out_valid = valid[:, low] & (valid[:, high] | (frac[..., 0] < 1e-9)) & inside[None]
    return np.where(out_valid[..., None], out, 0.0), out_valid.reshape(num_agents, num_out)


def collision_margin(speed: float, base: float, margin_time: float = MARGIN_TIME) -> float:
    """[m] the clearance under which the collision cost rises: `base` (the planner's own), or
    `margin_time` seconds of travel at `speed` [m/s] where that is more (at 28 m/s a metre of
    clearance is gone in 0.04 s)."""
    return max(base, margin_time * speed)


def scene_from_env(
    env, roads: RoadMap, route: np.ndarray, history: AgentHistory, step: float, speed_limit: float
) -> Scene:
    """The planner's view of a highway-env environment now: the ego (position, direction of
    travel, speed, size), the agents of `history` (updated to now, sampled every `step` [s] and
    resampled to `SCENE_DT`), the road as our map, the ego's route and desired speed [m/s]."""
    ego = env.unwrapped.vehicle
    x, y, speed, _ = vehicle_state(ego)
    yaw = travel_heading(ego)  # the unicycle's yaw is the direction of travel
    states, valid = resample_history(history.states, history.valid, step)
    agents = Agents(
        states=states,
        valid=valid,
        extent=history.extent,
        kind=history.kind,
        ids=tuple(f"{type(v).__name__}-{i}" for i, v in enumerate(history.vehicles)),
    )
    return Scene(
        ego=EgoState(
            x=x,
            y=y,
            speed=speed,
            yaw=yaw,
            length=float(ego.LENGTH),
            width=float(ego.WIDTH),
            accel=driven_accel(ego),
        ),
        agents=agents,
        lane_map=roads.lane_map,
        route=route,
        dt=SCENE_DT,
        name=type(env.unwrapped).__name__,
        speed_limit=speed_limit,
    )


def driven_accel(vehicle) -> float:
    """[m/s^2] the acceleration a highway-env vehicle drives at: its action's (0 without one)."""
    action = getattr(vehicle, "action", None) or {}
    return float(action.get("acceleration", 0.0))


def travel_heading(vehicle) -> float:
    """[rad] the direction a highway-env bicycle moves in: its heading plus the slip angle
    `beta = atan(tan(delta) / 2)` of its current steering `delta`."""
    steering = float(getattr(vehicle, "action", {}).get("steering", 0.0))
    return float(vehicle.heading) + math.atan(math.tan(steering) / 2.0)


def controls_from_plan(
    trajectory: np.ndarray,
    plan_dt: float,
    speed: float,
    heading: float,
    period: float,
    length: float,
) -> tuple[float, float]:
    """The acceleration [m/s^2] and front wheel angle [rad] that, held for `period` [s], take
    highway-env's kinematic bicycle (`length` [m], now at `speed` [m/s] with body `heading`
    [rad]) to the plan's speed and direction of travel `period` seconds ahead.

    `trajectory`: `(num_steps + 1, 4)` planned states every `plan_dt` [s], the first being now;
    its yaw is the direction of travel. The bicycle moves in direction `heading + beta` with slip
    `beta = atan(tan(delta) / 2)`, and its heading turns at `v sin(beta) / (length / 2)`: the
    direction of travel after `period` is `heading + beta + c sin(beta)`, `c = 2 v period /
    length`, solved for `beta` by Newton's method.
    """
    trajectory = np.asarray(trajectory, dtype=float)
    if trajectory.ndim != 2 or trajectory.shape[1] != len(State) or len(trajectory) < 2:
        raise ValueError(
            f"trajectory must have shape (num_steps + 1 >= 2, 4), got {trajectory.shape}"
        )
    if not (plan_dt > 0 and period > 0 and length > 0):
        raise ValueError("plan_dt, period and length must be > 0")
    times = plan_dt * np.arange(len(trajectory))
    at = min(period, times[-1])
    yaw = trajectory[0, State.YAW] + np.concatenate(
        [[0.0], np.cumsum(wrap_angle(np.diff(trajectory[:, State.YAW])))]
    )  # unwrapped
    target_speed = float(np.interp(at, times, trajectory[:, State.V]))
    target_yaw = float(np.interp(at, times, yaw))
    accel = (target_speed - speed) / at
    turn = float(wrap_angle(target_yaw - heading))
    c = 2.0 * max(0.5 * (speed + target_speed), 0.0) * at / length
    beta = turn / (1.0 + c)
    for _ in range(NEWTON_STEPS):
        beta -= (beta + c * math.sin(beta) - turn) / (1.0 + c * math.cos(beta))
        beta = float(np.clip(beta, -MAX_SLIP, MAX_SLIP))
    return float(accel), math.atan(2.0 * math.tan(beta))


def normalized_action(
    accel: float,
    steering: float,
    accel_range: tuple[float, float],
    steering_range: tuple[float, float],
) -> np.ndarray:
    """`(2,)` highway-env's ContinuousAction in [-1, 1] for a physical acceleration and steering
    (clipped to the ranges)."""

    def to_unit(value: float, bounds: tuple[float, float]) -> float:
        low, high = bounds
        return float(np.clip(2.0 * (value - low) / (high - low) - 1.0, -1.0, 1.0))

    return np.array([to_unit(accel, accel_range), to_unit(steering, steering_range)])


def use_idm_ego(env, route: Sequence[LaneKey], target_speed: float) -> None:
    """Replace the ego by highway-env's `IDMVehicle` (IDM and MOBIL) at the same state, driving
    `route` at `target_speed` [m/s]."""
    from highway_env.vehicle.behavior import IDMVehicle

    unwrapped = env.unwrapped
    old = unwrapped.vehicle
    driver = IDMVehicle(
        unwrapped.road,
        np.array(old.position, dtype=float),
        heading=float(old.heading),
        speed=float(old.speed),
        target_lane_index=tuple(old.lane_index),
        target_speed=float(target_speed),
        route=[tuple(key) for key in route],
    )
    vehicles = unwrapped.road.vehicles
    vehicles[vehicles.index(old)] = driver
    unwrapped.vehicle = driver


def episode_maps(env, env_id: str, maps: dict | None = None) -> tuple[object, RoadMap, list]:
    """For the episode `env` was just reset to: the whole road network's lane map (the traffic's),
    the ego's map (its route's lanes on the whole drivable road) and its route's lane keys.
    `maps` caches road maps by geometry across episodes."""
    maps = {} if maps is None else maps
    unwrapped = env.unwrapped
    network = unwrapped.road.network
    fingerprint = road_fingerprint(network)
    if fingerprint not in maps:
        maps[fingerprint] = road_map(network)
    destination = unwrapped.config.get("destination") or DESTINATIONS.get(env_id)
    lanes = route_lanes(network, unwrapped.vehicle.lane_index, destination)
    if (fingerprint, tuple(lanes)) not in maps:
        maps[fingerprint, tuple(lanes)] = road_map(
            network, route_roads(network, lanes), drivable=maps[fingerprint].lane_map.drivable
        )
    return maps[fingerprint].lane_map, maps[fingerprint, tuple(lanes)], lanes


def free_road_bound(
    env, env_id: str, duration: float, limits: DynamicLimits, maps: dict | None = None
) -> float:
    """[m/s] the highest mean speed any driver within `limits` could reach over `duration` [s]
    from the ego's state in the episode `env` was just reset to, along its route on an empty
    road at the lane speed limit (`tpp.dynamics.fastest_drive`). `maps`: as `episode_maps`."""
    _, roads, lanes = episode_maps(env, env_id, maps)
    route = route_polyline(roads, lanes)
    ego = env.unwrapped.vehicle
    along, _, _ = project(np.asarray(ego.position, dtype=float)[None], route)
    s_cum = arc_length(route)
    start, _ = interpolate(route, s_cum, along)
    ahead = np.concatenate([start, route[s_cum > along[0]]])
    distance = fastest_drive(
        ahead,
        max(float(ego.speed), 0.0),
        desired_speed(env),
        duration,
        limits.max_accel,
        limits.max_lat_accel,
        limits.max_yaw_rate,
    )
    return distance / duration


def run_episode(
    env,
    config: HighwayConfig,
    seed: int,
    planner=None,
    maps: dict | None = None,
    on_plan: Callable[[Scene, Plan], None] | None = None,
) -> dict:
    """Drive one seeded episode of `env` with `config.planner`; its metrics (`HighwaySimulator.run`).

    `planner`: our planner (made with `config.planner_config`) or None for `idm`. `maps`: a cache
    of road maps by geometry, shared across episodes. `on_plan` is called with every scene and plan.
    """
    if (planner is None) != (config.planner == "idm"):
        raise ValueError(
            f"planner {config.planner!r} needs {'no' if planner is not None else 'a'} planner "
            "object (idm is highway-env's own driver)"
        )
    env.reset(seed=seed)
    unwrapped = env.unwrapped
    traffic_map, roads, lanes = episode_maps(env, config.env_id, maps)
    if planner is not None:  # the traffic is predicted on the whole network
        planner = replace(planner, predictor=TrafficMapPredictor(planner.predictor, traffic_map))
    route = route_polyline(roads, lanes)
    speed_limit = desired_speed(env)
    if planner is None:
        use_idm_ego(env, lanes, speed_limit)
    action_config = unwrapped.config["action"]
    accel_range = tuple(action_config["acceleration_range"])
    steering_range = tuple(action_config["steering_range"])
    period = 1.0 / float(unwrapped.config["policy_frequency"])
    max_steps = round(episode_duration(env, config) / period)
    history = AgentHistory(
        states=np.zeros((0, config.num_hist, 4)), valid=np.zeros((0, config.num_hist), bool)
    )
    base_margin = planner.config.cost.collision_margin if planner is not None else 0.0
    speeds, plan_ms = [], []
    distance, is_crashed, num_steps = 0.0, False, 0
    while num_steps < max_steps:
        ego = unwrapped.vehicle
        action = np.zeros(2)
        if planner is not None:
            history = update_history(
                history, visible_objects(env, config.perception_radius), config.num_hist
            )
            ego_speed = max(float(ego.speed), 0.0)
            target = min(
                speed_limit, curve_speed(route, ego.position, ego_speed, config.curve_lat_accel)
            )
            scene = scene_from_env(env, roads, route, history, period, target)
            margin = collision_margin(ego_speed, base_margin, config.margin_time)
            step_planner = planner
            if margin != base_margin:
                cost = replace(planner.config.cost, collision_margin=margin)
                step_planner = replace(planner, config=replace(planner.config, cost=cost))
            clock = time.perf_counter()
            plan = step_planner.plan(scene)
            plan_ms.append((time.perf_counter() - clock) * 1e3)
            if on_plan is not None:
                on_plan(scene, plan)
            accel, steering = controls_from_plan(
                plan.trajectory,
                plan.ego_tree.dt,
                scene.ego.speed,
                float(ego.heading),
                period,
                float(ego.LENGTH),
            )
            action = normalized_action(accel, steering, accel_range, steering_range)
        before = np.array(ego.position, dtype=float)
        _, _, terminated, truncated, info = env.step(action)
        ego = unwrapped.vehicle
        num_steps += 1
        distance += float(np.linalg.norm(np.asarray(ego.position) - before))
        speeds.append(float(ego.speed))
        is_crashed = is_crashed or bool(info.get("crashed", False)) or bool(ego.crashed)
        if terminated or truncated:
            break
    return {
        "steps": num_steps,
        "has_crash": is_crashed,
        "mean_speed": float(np.mean(speeds)) if speeds else 0.0,
        "distance_m": distance,
        "duration_s": num_steps * period,
        "plan_ms": np.round(plan_ms, 3).tolist(),
    }


@dataclass(frozen=True)
class HighwaySimulator:
    """The `tpp.sim.protocol.Simulator` of highway-env: each episode's source is an environment id,
    its seed the environment's reset seed; planner `idm` (no planner object) is highway-env's own
    driver. `config` gives every episode's settings (its env id, planner and predictor are the
    episode's). The environments and road maps are kept across episodes."""

    config: HighwayConfig = field(default_factory=HighwayConfig)
    envs: dict = field(default_factory=dict, compare=False)
    maps: dict = field(default_factory=dict, compare=False)

    @property
    def planner_config(self) -> PlannerConfig:
        return self.config.planner_config

    def run(self, episode: Episode, planner: Planner | None) -> dict:
        """The episode's metrics: `has_crash` (the ego crashed at any step), `mean_speed` [m/s]
        over policy steps, `distance_m` travelled [m], `steps` policy steps, `duration_s`
        simulated [s], `plan_ms` per replan."""
        if episode.ego:
            raise ValueError("--sim highway drives the environment's ego only (no --ego)")
        config = replace(
            self.config,
            env_id=episode.source,
            planner=episode.planner,
            predictor=episode.predictor or self.config.predictor,
        )
        if episode.source not in self.envs:
            self.envs[episode.source] = make_env(config)
        return run_episode(self.envs[episode.source], config, episode.seed, planner, self.maps)

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()
