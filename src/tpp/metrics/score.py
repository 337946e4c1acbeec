"""A nuPlan-style closed-loop score of one episode, after nuplan-devkit's closed-loop score (its
`docs/metrics_description.md` and `docs/nuplan_metrics_aggeregation.md`).

`score = product of the multipliers x weighted mean of the weighted metrics`, reported 0-100:

- multipliers: `no_at_fault` (0 after an at-fault hit of a vehicle or a pedestrian / cyclist,
  0.5 after one of a single static object, 0 after two, else 1), `drivable` (0 when a corner of the
  ego's box is more than `MAX_OUTSIDE` outside the drivable area at any step), `direction` (by the
  metres driven against the lane direction within `DIRECTION_WINDOW`: under `DIRECTION_TOLERATED`
  1, up to `DIRECTION_VIOLATION` 0.5, else 0), `progress_made` (1 when the ego progress ratio is at
  least `MIN_PROGRESS_RATIO`);
- weighted metrics (`WEIGHTS`): `ego_progress` (`min(1, max(ego, 2 m) / max(expert, 2 m))` of the
  metres gained along the route, 0 when the ego loses more than 2 m), `ttc` (1 when the time to
  collision stays at least `LEAST_TTC`), `speed_limit` (`max(0, 1 - integral of overspeed dt /
  (MAX_OVERSPEED x duration))`) and `comfort` (1 when every filtered signal stays within
  `COMFORT_BOUNDS`).

The expert whose progress the ego's is compared with is an `Expert`: the logged ego's own track
where the log holds it over the episode (`logged_expert`), else the reference driver
(`reference_expert`). Where this differs from nuPlan is in docs/score.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.signal import savgol_filter

from tpp.geometry import box_corners, boxes_overlap, circumradius, wrap_angle
from tpp.maps.lanes import LaneMap
from tpp.maps.polyline import arc_length, project
from tpp.metrics.rollout import contacts, progress_along, route_progress
from tpp.types import AgentType, Rollout, SceneLog, State

STOPPED_EGO_SPEED = 0.05  # [m/s] an ego this slow or slower stands still: hit, not hitting
STOPPED_TRACK_SPEED = 0.005  # [m/s] another road user this slow stands still
AHEAD_ANGLE = np.radians(20.0)  # [rad] a centre this close to the ego's heading is ahead
BEHIND_ANGLE = np.radians(150.0)  # [rad] a centre further round than this is behind
CROSSING_ANGLE = np.radians(45.0)  # [rad] a heading this far from the ego's crosses its way
COLLISION_ALLOWANCE = {"vru": 0, "vehicle": 0, "object": 1}  # at-fault hits a group may have
MAX_OUTSIDE = 0.3  # [m] how far a corner may stick out of the drivable area
DIRECTION_WINDOW = 1.0  # [s]
DIRECTION_TOLERATED = 2.0  # [m] against the lane within a window: still compliant
DIRECTION_VIOLATION = 6.0  # [m] beyond this: a violation (in between: half)
MIN_PROGRESS_RATIO = 0.2
PROGRESS_FLOOR = 2.0  # [m] progress below this counts as this much (ego and expert)
TTC_STEP = 0.1  # [s]
TTC_HORIZON = 3.0  # [s] projections at TTC_STEP, 2 TTC_STEP, ... before this
LEAST_TTC = 0.95  # [s]
MOVING_EGO_SPEED = 0.005  # [m/s] the time to collision of a slower ego is not measured
MAX_OVERSPEED = 2.23  # [m/s] (5 mph)
COMFORT_BOUNDS = {  # the nuPlan bounds: name -> (low, high) of the filtered signal
    "lon_accel": (-4.05, 2.40),  # [m/s^2]
    "lat_accel": (-4.89, 4.89),  # [m/s^2]
    "yaw_accel": (-1.93, 1.93),  # [rad/s^2]
    "yaw_rate": (-0.95, 0.95),  # [rad/s]
    "lon_jerk": (-4.13, 4.13),  # [m/s^3]
    "jerk": (-8.37, 8.37),  # [m/s^3] of the acceleration's magnitude
}
MULTIPLIERS = ("no_at_fault", "drivable", "direction", "progress_made")
WEIGHTS = {"ego_progress": 5.0, "ttc": 5.0, "speed_limit": 4.0, "comfort": 2.0}
SCORE_PARTS = tuple(f"score_{name}" for name in (*MULTIPLIERS, *WEIGHTS))
"""The record's keys of the score's parts, each 0-1 (the score itself, `score`, is 0-100)."""


@dataclass(frozen=True)
class Expert:
    """What the ego's progress is measured against: `progress_m` [m] gained along the route over
    the episode, by the logged ego (`kind` "log") or the reference driver ("reference")."""

    progress_m: float
    kind: str


def logged_expert(log: SceneLog, start: int, num_steps: int, route: np.ndarray | None):
    """The logged ego's track from log step `start` over `num_steps` steps as the `Expert` (its
    metres along `route`), or None when the log does not hold the whole of it (synthetic and
    contingency scenes hold history only; a CommonRoad planning problem's ego has its start)."""
    window = slice(start, start + num_steps + 1)
    valid = log.valid[log.ego_index, window]
    if len(valid) < num_steps + 1 or not valid.all():
        return None
    return Expert(progress_along(log.states[log.ego_index, window, :2], route), "log")


def reference_expert(rollout: Rollout, speed_limit: float | None = None) -> Expert:
    """The reference driver: it keeps the ego's start speed, capped at the speed limit there
    (`speed_limits`), along the route for the episode, so its progress is
    `min(route length ahead, v0 x duration)`."""
    start_speed = float(rollout.ego[0, State.V])
    start_limit = float(speed_limits(rollout, speed_limit)[0])
    reach = min(start_speed, start_limit) * rollout.num_steps * rollout.dt
    if rollout.route is not None:
        s, _, _ = project(rollout.ego[:1, :2], rollout.route)
        reach = min(reach, float(arc_length(rollout.route)[-1] - s[0]))
    return Expert(max(reach, 0.0), "reference")


def episode_expert(
    log: SceneLog, start: int, rollout: Rollout, speed_limit: float | None = None
) -> Expert:
    """The logged ego where the log holds its drive over the episode, else the reference driver."""
    logged = logged_expert(log, start, rollout.num_steps, rollout.route)
    return logged if logged is not None else reference_expert(rollout, speed_limit)


def episode_score(rollout: Rollout, log: SceneLog, start: int) -> dict[str, object]:
    """`closed_loop_score` of a rollout simulated from log step `start` of `log`, against
    `episode_expert`, the log's speed limit standing where a lane has none."""
    expert = episode_expert(log, start, rollout, log.speed_limit)
    return closed_loop_score(rollout, expert, log.speed_limit)


def closed_loop_score(
    rollout: Rollout, expert: Expert, speed_limit: float | None = None
) -> dict[str, object]:
    """The episode's score and its parts as JSON values: `score` (0-100), `SCORE_PARTS` (0-1),
    `at_fault_collision` and `comfortable` (bool), `expert` (its kind), `expert_progress_m`, and
    what the parts were judged on: `at_fault_collisions` (tracks), `max_outside_m`,
    `wrong_way_m`, `min_ttc_s` (at most `TTC_HORIZON`) and `comfort_breaches` (signal names);
    `jerk_ok_rate`: percent of the steps whose filtered longitudinal jerk is within its bound
    (`lon_jerk_within_bound`).

    `speed_limit` [m/s]: where the ego's lane has none (None: no limit there)."""
    in_lane = in_one_lane(rollout)
    at_fault = at_fault_collisions(rollout, in_lane)
    outside = max_outside(rollout)
    wrong_way = wrong_way_distance(rollout)
    ratio = progress_ratio(route_progress(rollout), expert.progress_m)
    ttc = time_to_collision(rollout, in_lane, at_fault)
    signals = comfort_signals(rollout)
    breaches = comfort_breaches(rollout, signals)
    parts = {
        "no_at_fault": no_at_fault_multiplier(rollout.agent_kind[at_fault]),
        "drivable": float(outside.max(initial=0.0) <= MAX_OUTSIDE),
        "direction": direction_multiplier(wrong_way),
        "progress_made": float(ratio >= MIN_PROGRESS_RATIO),
        "ego_progress": ratio,
        "ttc": float(ttc.min(initial=np.inf) >= LEAST_TTC),
        "speed_limit": speed_limit_compliance(rollout, speed_limits(rollout, speed_limit)),
        "comfort": float(not breaches),
    }
    weighted = sum(WEIGHTS[name] * parts[name] for name in WEIGHTS) / sum(WEIGHTS.values())
    score = float(np.prod([parts[name] for name in MULTIPLIERS])) * weighted
    return {
        "score": 100.0 * score,
        **{f"score_{name}": float(value) for name, value in parts.items()},
        "at_fault_collision": bool(at_fault.any()),
        "comfortable": not breaches,
        "expert": expert.kind,
        "expert_progress_m": float(expert.progress_m),
        "at_fault_collisions": int(at_fault.sum()),
        "max_outside_m": float(outside.max(initial=0.0)),
        "wrong_way_m": float(wrong_way),
        "min_ttc_s": round(float(min(ttc.min(initial=np.inf), TTC_HORIZON)), 3),
        "comfort_breaches": breaches,
        "jerk_ok_rate": 100.0 * float(lon_jerk_within_bound(signals).mean()),
    }


def in_one_lane(rollout: Rollout) -> np.ndarray:
    """`(num_steps + 1,)` bool: every corner of the ego's box lies within half a lane width of the
    centreline of the ego's lane or of a lane joined to it (successor or predecessor); the whole
    of it in one lane, as nuPlan's "in a single lane or lane connector" (True without a map).
    Lanes are picked with the ego's heading, so that lanes crossing at a junction do not count."""
    if rollout.lane_map is None:
        return np.ones(rollout.num_steps + 1, dtype=bool)
    return lane_membership(rollout.lane_map, rollout.ego, rollout.ego_extent)


def lane_membership(lane_map: LaneMap, ego: np.ndarray, ego_extent: np.ndarray) -> np.ndarray:
    """`in_one_lane` of ego states `(..., 4)` (any leading axes) of footprint `ego_extent`:
    `(...)` bool, each state on its own."""
    shape = ego.shape[:-1]
    ego = ego.reshape(-1, 4)
    num_states = len(ego)
    own = lane_map.project(ego[:, :2], ego[:, State.YAW]).lane
    corners = box_corners(ego[:, :2], ego[:, State.YAW], ego_extent)
    at = lane_map.project(corners.reshape(-1, 2), np.repeat(ego[:, State.YAW], 4))
    is_inside = (at.distance <= lane_map.widths[at.lane] / 2).reshape(num_states, 4)
    is_joined = _joined(lane_map, own[:, None], at.lane.reshape(num_states, 4))
    return (is_inside & is_joined).all(axis=1).reshape(shape)


def _joined(lane_map: LaneMap, lane_a: np.ndarray, lane_b: np.ndarray) -> np.ndarray:
    """Whether lanes `lane_a` and `lane_b` (broadcast) are the same or one follows the other."""
    num_lanes = lane_map.num_lanes
    edges = np.array(
        [(i, j) for i, nexts in enumerate(lane_map.successors) for j in nexts], dtype=int
    ).reshape(-1, 2)
    keys = np.concatenate(
        [edges[:, 0] * num_lanes + edges[:, 1], edges[:, 1] * num_lanes + edges[:, 0]]
    )
    lane_a, lane_b = np.broadcast_arrays(lane_a, lane_b)
    return (lane_a == lane_b) | np.isin(lane_a * num_lanes + lane_b, keys)


def first_contact_steps(rollout: Rollout) -> np.ndarray:
    """`(num_agents,)` the first step the ego's box touches each agent's, -1 for never: each track
    counts once."""
    touching = contacts(rollout)
    return np.where(touching.any(axis=1), touching.argmax(axis=1), -1)


def at_fault_collisions(rollout: Rollout, in_lane: np.ndarray | None = None) -> np.ndarray:
    """`(num_agents,)` bool: the ego's first contact with the agent is its fault, as nuPlan
    classes collisions. Not at fault: the ego stands still (`STOPPED_EGO_SPEED`), or the other is
    behind it (rear-ended). At fault: the other stands still (or is static), the ego's front edge
    touches it, or it is beside the ego while the ego is not wholly in one lane (`in_one_lane`).
    Bearings are taken from the ego box's centre."""
    in_lane = in_one_lane(rollout) if in_lane is None else in_lane
    return at_fault_hits(
        rollout.ego[None],
        rollout.ego_extent,
        rollout.agents[None],
        rollout.agent_extent,
        rollout.agent_kind,
        first_contact_steps(rollout)[None],
        in_lane[None],
    )[0]


def at_fault_hits(
    ego: np.ndarray,
    ego_extent: np.ndarray,
    agents: np.ndarray,
    agent_extent: np.ndarray,
    agent_kind: np.ndarray,
    first: np.ndarray,
    in_lane: np.ndarray,
) -> np.ndarray:
    """`at_fault_collisions` of several ego drives at once: `(num_drives, num_agents)` bool.

    `ego` `(num_drives, num_states, 4)`; `agents` `(num_drives or 1, num_agents, num_states, 4)`;
    `first` `(num_drives, num_agents)` the first contact steps (-1: none; `forecast_contacts`);
    `in_lane` `(num_drives, num_states)` (`in_one_lane`)."""
    at_fault = np.zeros(first.shape, dtype=bool)
    drive, hit = np.nonzero(first >= 0)
    if not len(hit):
        return at_fault
    step = first[drive, hit]
    ego_now = ego[drive, step]
    other = agents[drive if agents.shape[0] > 1 else 0, hit, step]
    is_ego_stopped = ego_now[:, State.V] <= STOPPED_EGO_SPEED
    is_other_stopped = (other[:, State.V] <= STOPPED_TRACK_SPEED) | (
        agent_kind[hit] == AgentType.STATIC
    )
    is_behind = _bearing(ego_now, other[:, :2]) > BEHIND_ANGLE
    corners = box_corners(ego_now[:, :2], ego_now[:, State.YAW], ego_extent)
    front_edges = shapely.linestrings(corners[:, [0, 3]])
    other_boxes = shapely.polygons(
        box_corners(other[:, :2], other[:, State.YAW], agent_extent[hit])
    )
    is_front = shapely.intersects(front_edges, other_boxes)
    at_fault[drive, hit] = ~is_ego_stopped & (
        is_other_stopped | (~is_behind & (is_front | ~in_lane[drive, step]))
    )
    return at_fault


def _bearing(ego: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The angle [rad, 0..pi] between the ego's heading and the direction to `points` (broadcast
    over `ego (..., 4)` and `points (..., 2)`; 0 for a point at the ego's centre)."""
    offset = points - ego[..., :2]
    direction = np.arctan2(offset[..., 1], offset[..., 0])
    return np.abs(wrap_angle(direction - ego[..., State.YAW]))


def no_at_fault_multiplier(kinds: np.ndarray) -> float:
    """The multiplier of at-fault hits of agents of `kinds` (`AgentType`, one per track): per
    group `max(0, 1 - hits / (allowance + 1))` (`COLLISION_ALLOWANCE`), multiplied."""
    kinds = np.asarray(kinds, dtype=int)
    hits = {
        "vru": np.isin(kinds, [AgentType.PEDESTRIAN, AgentType.CYCLIST]).sum(),
        "object": (kinds == AgentType.STATIC).sum(),
    }
    hits["vehicle"] = len(kinds) - hits["vru"] - hits["object"]
    return float(
        np.prod(
            [max(0.0, 1 - hits[g] / (allowed + 1)) for g, allowed in COLLISION_ALLOWANCE.items()]
        )
    )


def no_at_fault_multipliers(at_fault: np.ndarray, kinds: np.ndarray) -> np.ndarray:
    """`no_at_fault_multiplier` of several drives: `at_fault` `(num_drives, num_agents)` bool,
    `kinds` `(num_agents,)` `AgentType`; `(num_drives,)`."""
    kinds = np.asarray(kinds, dtype=int)
    is_vru = np.isin(kinds, [AgentType.PEDESTRIAN, AgentType.CYCLIST])
    is_object = kinds == AgentType.STATIC
    groups = {"vru": is_vru, "vehicle": ~is_vru & ~is_object, "object": is_object}
    out = np.ones(at_fault.shape[0])
    for group, allowed in COLLISION_ALLOWANCE.items():
        hits = (at_fault & groups[group]).sum(axis=1)
        out *= np.maximum(0.0, 1 - hits / (allowed + 1))
    return out


def max_outside(rollout: Rollout) -> np.ndarray:
    """`(num_steps + 1,)` how far [m] the ego box's corner furthest from the drivable area lies
    outside it (0 inside, and without a map)."""
    lane_map = rollout.lane_map
    if lane_map is None:
        return np.zeros(rollout.num_steps + 1)
    corners = box_corners(rollout.ego[:, :2], rollout.ego[:, State.YAW], rollout.ego_extent)
    corners = corners.reshape(-1, 2)
    area = lane_map.drivable_closed
    # a corner inside lies at 0: the distance, slow on a big map, only for those that are not
    distance = np.zeros(len(corners))
    outside = np.flatnonzero(~shapely.contains_xy(area, corners[:, 0], corners[:, 1]))
    distance[outside] = shapely.distance(area, shapely.points(corners[outside]))
    return distance.reshape(-1, 4).max(axis=1)


def wrong_way_distance(rollout: Rollout) -> float:
    """The most metres [m] the ego's centre moved against its lane's direction within any
    `DIRECTION_WINDOW` (0 without a map), as nuPlan counts movement along the baseline of the lane
    the ego is in. The lane is the one picked with the ego's heading where the centre lies within
    half its width (of lanes crossing at a junction, the ego's own), else the closest whatever
    the heading (the lane of oncoming traffic the ego is in); a step counts where the centre
    stays within half a width of the same lane."""
    lane_map = rollout.lane_map
    if lane_map is None or rollout.num_steps == 0:
        return 0.0
    return float(wrong_way_distances(lane_map, rollout.ego[None], rollout.dt)[0])


def wrong_way_distances(lane_map: LaneMap, ego: np.ndarray, dt: float) -> np.ndarray:
    """`wrong_way_distance` of several ego drives `(num_drives, num_states, 4)` sampled every
    `dt` [s] on `lane_map`: `(num_drives,)` [m]."""
    num_drives, num_states = ego.shape[:2]
    xy = ego[..., :2].reshape(-1, 2)
    yaw = ego[..., State.YAW].reshape(-1)
    own = lane_map.project(xy, yaw)
    closest = lane_map.project(xy)
    is_in_own = own.distance <= lane_map.widths[own.lane] / 2
    shape = (num_drives, num_states)
    lane = np.where(is_in_own, own.lane, closest.lane).reshape(shape)
    s = np.where(is_in_own, own.s, closest.s).reshape(shape)
    distance = np.where(is_in_own, own.distance, closest.distance).reshape(shape)
    is_inside = distance <= lane_map.widths[lane] / 2
    is_counted = (lane[:, 1:] == lane[:, :-1]) & is_inside[:, 1:] & is_inside[:, :-1]
    moves = np.where(is_counted, np.diff(s, axis=1), 0.0)
    along = np.concatenate([np.zeros((num_drives, 1)), np.cumsum(moves, axis=1)], axis=1)
    window = max(1, round(DIRECTION_WINDOW / dt))
    steps = np.arange(num_states)
    moved = along - along[:, np.maximum(steps - window, 0)]
    return np.maximum(0.0, -moved.min(axis=1))


def direction_multiplier(wrong_way: float) -> float:
    """1 below `DIRECTION_TOLERATED` metres against the lane, 0.5 up to `DIRECTION_VIOLATION`,
    else 0."""
    if wrong_way < DIRECTION_TOLERATED:
        return 1.0
    return 0.5 if wrong_way < DIRECTION_VIOLATION else 0.0


def progress_ratio(ego_progress: float, expert_progress: float) -> float:
    """`min(1, max(ego, floor) / max(expert, floor))` of metres along the route, 0 when the ego
    lost more than `PROGRESS_FLOOR`."""
    if ego_progress < -PROGRESS_FLOOR:
        return 0.0
    return min(1.0, max(ego_progress, PROGRESS_FLOOR) / max(expert_progress, PROGRESS_FLOOR))


def time_to_collision(
    rollout: Rollout, in_lane: np.ndarray | None = None, at_fault: np.ndarray | None = None
) -> np.ndarray:
    """`(num_steps + 1,)` the time to collision [s] at every step, inf where none is found.

    The ego's and the others' boxes are moved on at their speed and heading of the step, by
    `TTC_STEP` up to `TTC_HORIZON`; the time is the first at which they touch. Counted, as nuPlan
    counts them: the others ahead (centre within `AHEAD_ANGLE` of the heading) and, when the ego
    is not wholly in one lane, those not behind it; since the maps here have no intersection
    layer (where nuPlan counts every one not behind), also those not behind whose heading crosses
    the ego's (`CROSSING_ANGLE`). A track is dropped from its first contact on; at an at-fault
    contact the time is 0; an ego standing still (`MOVING_EGO_SPEED`) has none. `in_lane`,
    `at_fault`: `in_one_lane` and `at_fault_collisions` when already at hand."""
    in_lane = in_one_lane(rollout) if in_lane is None else in_lane
    at_fault = at_fault_collisions(rollout, in_lane) if at_fault is None else at_fault
    return times_to_collision(
        rollout.ego[None],
        rollout.ego_extent,
        rollout.agents[None],
        rollout.agent_valid[None],
        rollout.agent_extent,
        in_lane[None],
        first_contact_steps(rollout)[None],
        at_fault[None],
    )[0]


def times_to_collision(
    ego: np.ndarray,
    ego_extent: np.ndarray,
    agents: np.ndarray,
    agent_valid: np.ndarray,
    agent_extent: np.ndarray,
    in_lane: np.ndarray,
    first: np.ndarray,
    at_fault: np.ndarray,
    horizon: float = TTC_HORIZON,
) -> np.ndarray:
    """`time_to_collision` of several ego drives at once: `(num_drives, num_states)` [s],
    projected up to `horizon` [s] (inf where no contact comes before it).

    `ego` `(num_drives, num_states, 4)`; `agents` `(num_drives or 1, num_agents, num_states, 4)`
    and `agent_valid` `(num_drives or 1, num_agents, num_states)`; `in_lane` `(num_drives,
    num_states)`; `first`, `at_fault` `(num_drives, num_agents)` (`forecast_contacts`,
    `at_fault_hits`)."""
    num_drives, num_states = ego.shape[:2]
    ttc = np.full((num_drives, num_states), np.inf)
    num_agents = agents.shape[1]
    times = TTC_STEP * np.arange(1, round(horizon / TTC_STEP))  # (K,)
    if num_agents:
        agents = np.broadcast_to(agents, (num_drives, *agents.shape[1:]))
        valid = np.broadcast_to(agent_valid, agents.shape[:3])
        ego_b = ego[:, None]  # (D, 1, T+1, 4)
        bearing = _bearing(ego_b, agents[..., :2])  # (D, A, T+1)
        crossing = np.abs(wrap_angle(agents[..., State.YAW] - ego_b[..., State.YAW]))
        counted = bearing < AHEAD_ANGLE
        counted |= (bearing <= BEHIND_ANGLE) & (~in_lane[:, None] | (crossing > CROSSING_ANGLE))
        counted &= valid & (ego_b[..., State.V] > MOVING_EGO_SPEED)
        counted &= (first[..., None] < 0) | (np.arange(num_states) < first[..., None])
        radii = circumradius(ego_extent) + circumradius(agent_extent)  # (A,)
        reach = horizon * (ego_b[..., State.V] + agents[..., State.V])
        reach += radii[:, None]
        gap = np.linalg.norm(agents[..., :2] - ego_b[..., :2], axis=-1)
        drive, agent, step = np.nonzero(counted & (gap <= reach))
        if len(agent):
            ego_future = _moved(ego[drive, step], times)  # (P, K, 4)
            other_future = _moved(agents[drive, agent, step], times)
            # boxes whose circumcircles are apart cannot touch: test the others only
            centre_gap = np.linalg.norm(ego_future[..., :2] - other_future[..., :2], axis=-1)
            pair, when = np.nonzero(centre_gap <= radii[agent][:, None])
            touching = np.zeros(centre_gap.shape, dtype=bool)  # (P, K)
            touching[pair, when] = boxes_overlap(
                ego_future[pair, when, :2],
                ego_future[pair, when, State.YAW],
                ego_extent,
                other_future[pair, when, :2],
                other_future[pair, when, State.YAW],
                agent_extent[agent[pair]],
            )
            pair_ttc = np.where(touching.any(axis=1), times[touching.argmax(axis=1)], np.inf)
            np.minimum.at(ttc, (drive, step), pair_ttc)
    drive, agent = np.nonzero(at_fault)
    ttc[drive, first[drive, agent]] = 0.0
    return ttc


def _moved(states: np.ndarray, times: np.ndarray) -> np.ndarray:
    """`states (P, 4)` moved on at constant speed and heading for each of `times (K,)`:
    `(P, K, 4)`."""
    heading = np.stack([np.cos(states[:, State.YAW]), np.sin(states[:, State.YAW])], axis=-1)
    out = np.repeat(states[:, None], len(times), axis=1)
    out[..., :2] += (states[:, State.V, None] * times)[..., None] * heading[:, None]
    return out


def speed_limits(rollout: Rollout, fallback: float | None = None) -> np.ndarray:
    """`(num_steps + 1,)` the speed limit [m/s] at each step: that of the ego's lane (closest
    with its heading), else `fallback` (inf for None)."""
    limit = np.full(rollout.num_steps + 1, np.inf if fallback is None else float(fallback))
    lane_map = rollout.lane_map
    if lane_map is None:
        return limit
    lane = lane_map.project(rollout.ego[:, :2], rollout.ego[:, State.YAW]).lane
    lane_limit = lane_map.speed_limits[lane]
    return np.where(np.isfinite(lane_limit), lane_limit, limit)


def speed_limit_compliance(rollout: Rollout, limits: np.ndarray) -> float:
    """`max(0, 1 - integral of overspeed dt / (MAX_OVERSPEED x duration))`, the integral by the
    trapezoid rule over the steps (1 for an episode of no duration)."""
    duration = rollout.num_steps * rollout.dt
    if duration <= 0:
        return 1.0
    over = np.maximum(rollout.ego[:, State.V] - limits, 0.0)
    integral = rollout.dt * (over.sum() - 0.5 * (over[0] + over[-1]))
    return float(max(0.0, 1.0 - integral / (MAX_OVERSPEED * duration)))


def comfort_signals(rollout: Rollout) -> dict[str, np.ndarray]:
    """The ego's filtered comfort signals, `(num_steps + 1,)` each, named as `COMFORT_BOUNDS`.

    In the spirit of nuPlan's filters (Savitzky-Golay over the 10 Hz states, odd windows here):
    the longitudinal acceleration (the speed's central difference) and the lateral one (speed x
    yaw rate) smoothed over 7 samples (quadratic; nuPlan 8); the yaw rate and yaw acceleration
    as first and second derivatives of the unwrapped heading over 5 samples (quadratic, cubic);
    the longitudinal jerk and the jerk of the acceleration's magnitude as derivatives of the
    smoothed accelerations over 15 samples (quadratic). Windows shrink to a shorter episode."""
    return drive_comfort_signals(rollout.ego, rollout.dt)


def drive_comfort_signals(ego: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """`comfort_signals` of ego states `(..., num_states, 4)` sampled every `dt` [s] (any
    leading axes, e.g. several drives): each signal `(..., num_states)`."""
    speed = ego[..., State.V]
    heading = np.unwrap(ego[..., State.YAW], axis=-1)
    yaw_rate = _savgol(heading, 5, 2, dt, deriv=1)
    lon_accel = _savgol(
        np.gradient(speed, dt, axis=-1) if speed.shape[-1] > 1 else speed * 0, 7, 2, dt
    )
    lat_accel = _savgol(speed * yaw_rate, 7, 2, dt)
    return {
        "lon_accel": lon_accel,
        "lat_accel": lat_accel,
        "yaw_accel": _savgol(heading, 5, 3, dt, deriv=2),
        "yaw_rate": yaw_rate,
        "lon_jerk": _savgol(lon_accel, 15, 2, dt, deriv=1),
        "jerk": _savgol(np.hypot(lon_accel, lat_accel), 15, 2, dt, deriv=1),
    }


def _savgol(values: np.ndarray, window: int, order: int, dt: float, deriv: int = 0) -> np.ndarray:
    """A Savitzky-Golay filter of `window` samples along the last axis (at most the largest odd
    count the series holds); zeros for a derivative of a series too short to fit (`order` + 1
    samples or fewer)."""
    length = values.shape[-1]
    window = min(window, length if length % 2 else length - 1)
    if window <= order:
        return np.zeros(values.shape) if deriv else np.asarray(values, dtype=float)
    return savgol_filter(values, window, order, deriv=deriv, delta=dt, axis=-1)


def comfortable_drives(signals: dict[str, np.ndarray]) -> np.ndarray:
    """`(...)` bool: every signal of `drive_comfort_signals` stays within its `COMFORT_BOUNDS`
    over the last axis (the drives `comfort_breaches` finds nothing in)."""
    ok = True
    for name, (low, high) in COMFORT_BOUNDS.items():
        ok = ok & (signals[name] >= low).all(axis=-1) & (signals[name] <= high).all(axis=-1)
    return np.asarray(ok)


def lon_jerk_within_bound(signals: dict[str, np.ndarray]) -> np.ndarray:
    """`(num_steps + 1,)` bool: the filtered longitudinal jerk of `comfort_signals` is within
    its `COMFORT_BOUNDS` at each step."""
    low, high = COMFORT_BOUNDS["lon_jerk"]
    return (signals["lon_jerk"] >= low) & (signals["lon_jerk"] <= high)


def comfort_breaches(rollout: Rollout, signals: dict[str, np.ndarray] | None = None) -> list[str]:
    """The names of the comfort signals (`comfort_signals`, or `signals` where already made)
    that leave their `COMFORT_BOUNDS` at any step."""
    signals = comfort_signals(rollout) if signals is None else signals
    return [
        name
        for name, (low, high) in COMFORT_BOUNDS.items()
        if len(signals[name]) and (signals[name].min() < low or signals[name].max() > high)
    ]


def forecast_contacts(
    ego: np.ndarray, ego_extent: np.ndarray, agents: np.ndarray, agent_extent: np.ndarray
) -> np.ndarray:
    """`(num_drives, num_agents)` the first step each ego drive's box touches each agent's
    forecast box, -1 for never. `ego` `(num_drives, num_states, 4)`, `agents` `(num_drives or 1,
    num_agents, num_states, 4)` (every forecast state valid)."""
    if agents.shape[1] == 0:
        return np.full((ego.shape[0], 0), -1)
    touching = boxes_overlap(
        ego[:, None, :, :2],
        ego[:, None, :, State.YAW],
        ego_extent,
        agents[..., :2],
        agents[..., State.YAW],
        agent_extent[:, None],
    )  # (D, A, T+1)
    return np.where(touching.any(axis=-1), touching.argmax(axis=-1), -1)


def forecast_scores(
    ego: np.ndarray,
    ego_extent: np.ndarray,
    agents: np.ndarray,
    agent_extent: np.ndarray,
    agent_kind: np.ndarray,
    progress_m: np.ndarray,
    dt: float,
    lane_map: LaneMap | None,
    speed_limit: float | None,
) -> dict[str, np.ndarray]:
    """The closed-loop score's parts and the score (0-1) of several ego drives against one
    forecast of the others each, as a planner scores its proposals (PDM-Closed): `score` and every
    name of `MULTIPLIERS` and `WEIGHTS`, each `(num_drives,)`.

    `ego` `(num_drives, num_states, 4)` sampled every `dt` [s]; `agents` `(num_drives or 1,
    num_agents, num_states, 4)` the forecast, every state valid; `progress_m` `(num_drives,)`
    [m] each drive's progress along the route. The expert is the drive of most progress among
    those the multipliers other than `progress_made` do not rule out (all of them when every one
    is ruled out). The drivable area is read from the map's distance field (`drivable_field`),
    not from the exact polygon; without a map every state counts as in one lane and on the road.
    """
    num_drives, num_states = ego.shape[:2]
    agents = np.asarray(agents, dtype=float)
    valid = np.ones(agents.shape[:3], dtype=bool)
    if lane_map is None:
        in_lane = np.ones((num_drives, num_states), dtype=bool)
        outside = np.zeros(num_drives)
        wrong_way = np.zeros(num_drives)
        limits = np.full((num_drives, num_states), np.inf if speed_limit is None else speed_limit)
    else:
        in_lane = lane_membership(lane_map, ego, ego_extent)
        corners = box_corners(ego[..., :2], ego[..., State.YAW], ego_extent)
        signed = lane_map.drivable_field.signed_distance(corners.reshape(-1, 2))
        outside = np.maximum(-signed, 0.0).reshape(num_drives, -1).max(axis=1)
        wrong_way = wrong_way_distances(lane_map, ego, dt)
        lane = lane_map.project(ego[..., :2].reshape(-1, 2), ego[..., State.YAW].reshape(-1)).lane
        lane_limit = lane_map.speed_limits[lane].reshape(num_drives, num_states)
        fallback = np.inf if speed_limit is None else float(speed_limit)
        limits = np.where(np.isfinite(lane_limit), lane_limit, fallback)
    first = forecast_contacts(ego, ego_extent, agents, agent_extent)
    at_fault = at_fault_hits(ego, ego_extent, agents, agent_extent, agent_kind, first, in_lane)
    ttc = times_to_collision(  # only whether it stays above `LEAST_TTC` counts here
        ego, ego_extent, agents, valid, agent_extent, in_lane, first, at_fault, LEAST_TTC
    )
    parts = {
        "no_at_fault": no_at_fault_multipliers(at_fault, agent_kind),
        "drivable": (outside <= MAX_OUTSIDE).astype(float),
        "direction": np.where(
            wrong_way < DIRECTION_TOLERATED,
            1.0,
            np.where(wrong_way < DIRECTION_VIOLATION, 0.5, 0.0),
        ),
    }
    is_admitted = np.prod([parts[name] for name in parts], axis=0) > 0
    progress_m = np.asarray(progress_m, dtype=float)
    best = progress_m[is_admitted].max() if is_admitted.any() else progress_m.max()
    ratio = np.minimum(1.0, np.maximum(progress_m, PROGRESS_FLOOR) / max(best, PROGRESS_FLOOR))
    ratio = np.where(progress_m < -PROGRESS_FLOOR, 0.0, ratio)  # as `progress_ratio`
    duration = (num_states - 1) * dt
    over = np.maximum(ego[..., State.V] - limits, 0.0)
    integral = dt * (over.sum(axis=1) - 0.5 * (over[:, 0] + over[:, -1]))
    parts["progress_made"] = (ratio >= MIN_PROGRESS_RATIO).astype(float)
    parts["ego_progress"] = ratio
    parts["ttc"] = (ttc.min(axis=1) >= LEAST_TTC).astype(float)
    parts["speed_limit"] = (
        np.maximum(0.0, 1.0 - integral / (MAX_OVERSPEED * duration))
        if duration > 0
        else np.ones(num_drives)
    )
    parts["comfort"] = comfortable_drives(drive_comfort_signals(ego, dt)).astype(float)
    weighted = sum(WEIGHTS[name] * parts[name] for name in WEIGHTS) / sum(WEIGHTS.values())
    parts["score"] = np.prod([parts[name] for name in MULTIPLIERS], axis=0) * weighted
    return parts
