"""The ego trajectory tree (paper §III-A), grown stage by stage with one batched pass per stage.

Per node of a stage, candidate children are: a constant-velocity child and a maximum-braking child
(straight lines built from the unicycle, always kept), and cubic splines to terminal states from the
acceleration x yaw-rate grid and, when a lane map is given, from lane terminals. Speed, heading,
accelerations, curvature and yaw rate are derived from the splines; candidates that break a limit
are dropped, and at most `max_children` survive per node.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from tpp.config import SamplerConfig
from tpp.dynamics import rollout
from tpp.sampler.spline import hermite_basis
from tpp.types import EgoStage, EgoTree, State

MOVING_SPEED = 0.1  # [m/s] below it the heading is undefined and held
CURVATURE_SPEED = 0.5  # [m/s] below it the curvature is reported as 0
CURVATURE_CHECK_SPEED = 1.0  # [m/s] the curvature limit applies above it
REVERSE_TOLERANCE = 0.05  # [m/s] velocity against the heading that counts as reversing
STATIONARY_SPEED = 1e-3  # [m/s] a spline that never exceeds it duplicates the stopped child
MAX_LANE_DISTANCE = 5.0  # [m] farther from every lane: no lane terminals
HEADING_TOLERANCE = 1e-6  # [rad] slack on the heading change per step
SPREAD_SPEED_WEIGHT = 1.0  # [s] weight of speed against position in 'spread' selection
NUM_STRAIGHT = 2  # children 0 (constant velocity) and 1 (maximum braking) of every node


def sample_tree(scene_or_root, config: SamplerConfig, lane_map=None) -> EgoTree:
    """Sample the ego trajectory tree.

    `scene_or_root`: a `tpp.types.Scene` (its ego state and, unless `lane_map` is given, its lane
    map are used) or a packed root state `(4,)` `[x, y, v, yaw]`. `lane_map`: a `tpp.maps.LaneMap`
    or None (grid terminals only). The same inputs and `config.seed` give the same tree.
    """
    if hasattr(scene_or_root, "ego"):
        root = np.asarray(scene_or_root.ego.array, dtype=float)
        if lane_map is None:
            lane_map = getattr(scene_or_root, "lane_map", None)
    else:
        root = np.asarray(scene_or_root, dtype=float).copy()
    _check_root(root)
    tables = _tables(config)
    rng = np.random.default_rng(config.seed)
    parents = root[None]
    stages = []
    for k in range(config.num_stages):
        stage = _sample_stage(parents, k, config, tables, lane_map, rng)
        stages.append(stage)
        parents = stage.states[:, -1]
    return EgoTree(root=root, stages=tuple(stages), dt=config.dt)


def sample_scene_tree(scene, config: SamplerConfig) -> EgoTree:
    """`sample_tree` from `scene.ego` with `scene.lane_map`."""
    return sample_tree(scene, config, scene.lane_map)


def _check_root(root: np.ndarray) -> None:
    if root.shape != (len(State),):
        raise ValueError(f"root state must have shape (4,) [x, y, v, yaw], got {root.shape}")
    for column in State:
        if not np.isfinite(root[column]):
            raise ValueError(f"root state {column.name.lower()} must be finite, got {root[column]}")
    if root[State.V] < 0:
        raise ValueError(f"root state v (speed) must be >= 0 (no reversing), got {root[State.V]}")


@dataclass(frozen=True)
class _Tables:
    """Arrays that depend on the configuration only."""

    num_steps: int
    dt: float  # [s]
    duration: float
    t: np.ndarray  # (K,) times within a stage
    terminal_basis: np.ndarray  # (2, 3K): response to [p1 - p0, v1] of position|velocity|accel
    start_basis: np.ndarray  # (3K,): response to v0
    grid_controls: np.ndarray  # (G, num_steps, 2)
    is_grid_duplicate: np.ndarray  # (G,) accel 0 and yaw rate 0: the constant-velocity child
    straight_decel: np.ndarray  # (2,) [0, max_decel]
    lane_deltas: np.ndarray  # (D,)
    lane_offsets: np.ndarray  # (O,)


@lru_cache(maxsize=16)
def _tables(config: SamplerConfig) -> _Tables:
    num_steps = config.steps_per_stage
    duration = num_steps * config.dt
    t = np.arange(num_steps + 1) * config.dt
    basis = hermite_basis(duration, t)  # (3, 4, K) over [p0, v0, p1, v1]
    accel, yaw_rate = np.meshgrid(
        np.asarray(config.accels, float), np.asarray(config.yaw_rates, float), indexing="ij"
    )
    accel, yaw_rate = accel.ravel(), yaw_rate.ravel()
    controls = np.broadcast_to(
        np.stack([accel, yaw_rate], axis=-1)[:, None, :], (accel.size, num_steps, 2)
    )
    return _Tables(
        num_steps=num_steps,
        dt=config.dt,
        duration=duration,
        t=t,
        terminal_basis=np.concatenate(list(basis[:, 2:4, :]), axis=-1),
        start_basis=basis[:, 1, :].reshape(-1),
        grid_controls=np.ascontiguousarray(controls),
        is_grid_duplicate=(accel == 0.0) & (yaw_rate == 0.0),
        straight_decel=np.array([0.0, config.limits.max_decel]),
        lane_deltas=np.asarray(config.lane_speed_deltas, float),
        lane_offsets=np.asarray(config.lane_offsets, float),
    )


def _sample_stage(
    parents: np.ndarray,
    stage_index: int,
    config: SamplerConfig,
    tables: _Tables,
    lane_map,
    rng: np.random.Generator,
) -> EgoStage:
    """Children of all `parents` `(P, 4)` at once."""
    limits = config.limits
    terminals, is_candidate = _grid_terminals(parents, tables)
    if lane_map is not None:
        lane_terminals, lane_valid = _lane_terminals(parents, config, tables, lane_map)
        terminals = np.concatenate([terminals, lane_terminals], axis=1)
        is_candidate = np.concatenate([is_candidate, lane_valid], axis=1)

    spline = _splines(parents, terminals, config, tables)
    straight = _straight(parents, tables, config.dt)
    speed0 = parents[:, State.V]
    straight_ok = np.stack([speed0 <= limits.max_speed, speed0 > 0.0], axis=1)
    is_feasible = np.concatenate([straight_ok, is_candidate & spline.is_feasible], axis=1)

    if config.selection == "spread":
        end = np.concatenate([straight.states[:, :, -1], spline.states[:, :, -1]], axis=1)
        keep = _select_spread(end, is_feasible, straight_ok, config.max_children)
    else:
        keep = _select_random(is_feasible, straight_ok, config.max_children, rng)

    parent, child = np.nonzero(keep)
    fields = {}
    for name in ("states", "accel", "yaw_rate", "curvature", "lat_accel", "jerk"):
        both = np.concatenate([getattr(straight, name), getattr(spline, name)], axis=1)
        fields[name] = both[parent, child]
    fields["states"][:, 0] = parents[parent]
    times = stage_index * tables.duration + tables.t
    return EgoStage(parent=parent, times=times, **fields)


def _grid_terminals(parents: np.ndarray, tables: _Tables) -> tuple[np.ndarray, np.ndarray]:
    """`(P, G, 4)` forward-simulated grid terminals and `(P, G)` whether each is a candidate."""
    num_parents, num_grid = len(parents), len(tables.grid_controls)
    start = np.broadcast_to(parents[:, None, :], (num_parents, num_grid, 4))
    controls = np.broadcast_to(tables.grid_controls, (num_parents, *tables.grid_controls.shape))
    terminals = rollout(start, controls, tables.dt)
    terminals = terminals[:, :, -1].copy()
    # From (near) standstill the cubic's initial direction of motion is that of its second-order
    # term; move the terminal sideways (a few cm) so that the ego drives off along its heading.
    is_slow = parents[:, State.V] < MOVING_SPEED
    if is_slow.any():
        cos0, sin0 = np.cos(parents[is_slow, State.YAW]), np.sin(parents[is_slow, State.YAW])
        t_slow = terminals[is_slow]
        dx = t_slow[..., State.X] - parents[is_slow, None, State.X]
        dy = t_slow[..., State.Y] - parents[is_slow, None, State.Y]
        v1, yaw1 = t_slow[..., State.V], t_slow[..., State.YAW]
        lateral = -sin0[:, None] * dx + cos0[:, None] * dy
        lateral_v1 = v1 * np.sin(yaw1 - parents[is_slow, None, State.YAW])
        shift = tables.duration * lateral_v1 / 3.0 - lateral
        t_slow[..., State.X] -= shift * sin0[:, None]
        t_slow[..., State.Y] += shift * cos0[:, None]
        terminals[is_slow] = t_slow
    is_candidate = np.broadcast_to(~tables.is_grid_duplicate, (num_parents, num_grid))
    return terminals, is_candidate


def _lane_terminals(
    parents: np.ndarray, config: SamplerConfig, tables: _Tables, lane_map
) -> tuple[np.ndarray, np.ndarray]:
    """`(P, L, 4)` terminals on and beside lane centrelines and `(P, L)` whether each is valid.

    Per parent: its lane at every offset and, with `use_neighbour_lanes`, the left and right
    neighbours at offset 0, each at every target speed.
    """
    num_parents = len(parents)
    proj = lane_map.project(parents[:, :2], parents[:, State.YAW])
    lane = np.asarray(proj.lane, dtype=int)
    is_near = (
        (lane >= 0)
        & (np.asarray(proj.distance) <= MAX_LANE_DISTANCE)
        & (np.abs(np.asarray(proj.heading_error)) < np.pi / 2)
    )
    lane = np.where(is_near, lane, 0)
    speed0 = parents[:, State.V, None]
    target = np.clip(speed0 + tables.lane_deltas, 0.0, config.limits.max_speed)  # (P, D)
    arc = np.asarray(proj.s)[:, None] + 0.5 * (speed0 + target) * tables.duration  # (P, D)
    num_deltas, num_offsets = len(tables.lane_deltas), len(tables.lane_offsets)

    lanes = [np.broadcast_to(lane[:, None, None], (num_parents, num_deltas, num_offsets))]
    arcs = [np.broadcast_to(arc[:, :, None], lanes[0].shape)]
    offsets = [np.broadcast_to(tables.lane_offsets, lanes[0].shape)]
    speeds = [np.broadcast_to(target[:, :, None], lanes[0].shape)]
    if config.use_neighbour_lanes:
        left = np.asarray(lane_map.left, dtype=int)
        right = np.asarray(lane_map.right, dtype=int)
        neighbours = np.stack([left[lane], right[lane]], axis=1)  # (P, 2)
        shape = (num_parents, 2, num_deltas)
        lanes.append(np.broadcast_to(neighbours[:, :, None], shape))
        arcs.append(np.broadcast_to(arc[:, None, :], shape))
        offsets.append(np.zeros(shape))
        speeds.append(np.broadcast_to(target[:, None, :], shape))
    lanes_flat = np.concatenate([a.reshape(num_parents, -1) for a in lanes], axis=1)
    arcs_flat = np.concatenate([a.reshape(num_parents, -1) for a in arcs], axis=1)
    offsets_flat = np.concatenate([a.reshape(num_parents, -1) for a in offsets], axis=1)
    speeds_flat = np.concatenate([a.reshape(num_parents, -1) for a in speeds], axis=1)
    is_valid = is_near[:, None] & (lanes_flat >= 0)

    xy, heading = lane_map.pose_at(
        np.where(is_valid, lanes_flat, lane[:, None]).ravel(), arcs_flat.ravel(), offsets_flat.ravel()
    )
    terminals = np.empty((*lanes_flat.shape, 4))
    terminals[..., :2] = np.asarray(xy).reshape(*lanes_flat.shape, 2)
    terminals[..., State.V] = speeds_flat
    # keep the terminal heading within pi of the parent's so the yaw stays continuous
    yaw0 = parents[:, State.YAW, None]
    heading = np.asarray(heading).reshape(lanes_flat.shape)
    terminals[..., State.YAW] = yaw0 + (heading - yaw0 + np.pi) % (2 * np.pi) - np.pi
    is_valid &= np.isfinite(terminals).all(axis=-1)
    return terminals, is_valid


@dataclass(frozen=True)
class _Children:
    """Candidate children of all parents; arrays `(P, C, K)`, `states` `(P, C, K, 4)`."""

    states: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    curvature: np.ndarray
    lat_accel: np.ndarray
    jerk: np.ndarray
    is_feasible: np.ndarray  # (P, C)


def _splines(
    parents: np.ndarray, terminals: np.ndarray, config: SamplerConfig, tables: _Tables
) -> _Children:
    """Cubic X(t), Y(t) from each parent `(P, 4)` to each terminal `(P, C, 4)`, derived quantities
    and feasibility."""
    limits = config.limits
    num_t = len(tables.t)
    x0, y0 = parents[:, State.X, None, None], parents[:, State.Y, None, None]
    v0, yaw0 = parents[:, State.V], parents[:, State.YAW]
    cos0, sin0 = np.cos(yaw0)[:, None, None], np.sin(yaw0)[:, None, None]

    v1, yaw1 = terminals[..., State.V], terminals[..., State.YAW]
    boundary = np.empty((*terminals.shape[:2], 2, 2))  # (P, C, xy, [p1 - p0, v1])
    boundary[:, :, 0, 0] = terminals[..., State.X] - x0[:, :, 0]
    boundary[:, :, 1, 0] = terminals[..., State.Y] - y0[:, :, 0]
    boundary[:, :, 0, 1] = v1 * np.cos(yaw1)
    boundary[:, :, 1, 1] = v1 * np.sin(yaw1)
    out = boundary @ tables.terminal_basis  # (P, C, 2, 3K)
    start = tables.start_basis * v0[:, None]  # (P, 3K)
    out[:, :, 0] += start[:, None] * cos0
    out[:, :, 1] += start[:, None] * sin0
    px, vx, ax = out[:, :, 0, :num_t], out[:, :, 0, num_t : 2 * num_t], out[:, :, 0, 2 * num_t :]
    py, vy, ay = out[:, :, 1, :num_t], out[:, :, 1, num_t : 2 * num_t], out[:, :, 1, 2 * num_t :]

    speed = np.hypot(vx, vy)
    is_moving = speed >= MOVING_SPEED
    safe_speed = np.where(is_moving, speed, 1.0)
    # unit heading: the direction of motion where moving, else the last one (or the start heading)
    ux = np.where(is_moving, vx / safe_speed, cos0)
    uy = np.where(is_moving, vy / safe_speed, sin0)
    ux[..., 0], uy[..., 0] = cos0[..., 0], sin0[..., 0]
    held = np.where(is_moving, np.arange(num_t), 0)
    held[..., 0] = 0
    np.maximum.accumulate(held, axis=-1, out=held)
    ux = np.take_along_axis(ux, held, axis=-1)
    uy = np.take_along_axis(uy, held, axis=-1)
    heading = yaw0[:, None, None] + np.arctan2(cos0 * uy - sin0 * ux, cos0 * ux + sin0 * uy)

    accel = ux * ax + uy * ay
    cross = vx * ay - vy * ax
    lat_accel = np.where(is_moving, cross / safe_speed, 0.0)
    yaw_rate = lat_accel / safe_speed
    curvature = np.where(speed >= CURVATURE_SPEED, yaw_rate / safe_speed, 0.0)
    jerk = np.gradient(accel, config.dt, axis=-1)

    is_bad = (
        (speed > limits.max_speed)
        | (accel > limits.max_accel)
        | (accel < -limits.max_decel)
        | (np.abs(lat_accel) > limits.max_lat_accel)
        | (np.abs(yaw_rate) > limits.max_yaw_rate)
        | ((np.abs(curvature) > limits.max_curvature) & (speed > CURVATURE_CHECK_SPEED))
        | (vx * ux + vy * uy < -REVERSE_TOLERANCE)
    )
    heading_step = np.abs(np.diff(heading, axis=-1))
    is_feasible = (
        ~is_bad.any(axis=-1)
        & (heading_step <= limits.max_yaw_rate * config.dt + HEADING_TOLERANCE).all(axis=-1)
        & (speed.max(axis=-1) > STATIONARY_SPEED)
    )
    states = np.stack([px + x0, py + y0, speed, heading], axis=-1)
    return _Children(states, accel, yaw_rate, curvature, lat_accel, jerk, is_feasible)


def _straight(parents: np.ndarray, tables: _Tables, dt: float) -> _Children:
    """Children 0 (constant velocity) and 1 (brake at `max_decel` to a stop and stay), straight
    along each parent's heading, from the unicycle in closed form: `(P, 2, K)`."""
    v0 = parents[:, State.V, None, None]
    decel = tables.straight_decel[None, :, None]
    t = tables.t
    with np.errstate(divide="ignore"):
        stop_time = np.where(decel > 0, v0 / np.where(decel > 0, decel, 1.0), np.inf)
    tt = np.minimum(t, stop_time)  # (P, 2, K)
    distance = v0 * tt - 0.5 * decel * tt**2
    shape = tt.shape
    states = np.empty((*shape, 4))
    yaw0 = parents[:, State.YAW, None, None]
    states[..., State.X] = parents[:, State.X, None, None] + distance * np.cos(yaw0)
    states[..., State.Y] = parents[:, State.Y, None, None] + distance * np.sin(yaw0)
    states[..., State.V] = np.maximum(v0 - decel * tt, 0.0)
    states[..., State.YAW] = yaw0
    accel = np.where(t < stop_time, -decel, 0.0)
    zeros = np.zeros(shape)
    jerk = np.gradient(accel, dt, axis=-1)
    feasible = np.ones(shape[:2], bool)
    return _Children(states, accel, zeros, zeros, zeros, jerk, feasible)


def _select_random(
    is_feasible: np.ndarray, is_kept: np.ndarray, max_children: int, rng: np.random.Generator
) -> np.ndarray:
    """`(P, C)` mask: the always-kept straight children plus feasible extras drawn at random."""
    keys = rng.random(is_feasible.shape)
    keys[:, :NUM_STRAIGHT] = np.where(is_kept, -1.0, 2.0)
    keys[:, NUM_STRAIGHT:] = np.where(is_feasible[:, NUM_STRAIGHT:], keys[:, NUM_STRAIGHT:], 2.0)
    count = min(max_children, keys.shape[1])
    order = np.argsort(keys, axis=1, kind="stable")[:, :count]
    keep = np.zeros(is_feasible.shape, bool)
    rows = np.arange(len(keys))[:, None]
    keep[rows, order] = np.take_along_axis(keys, order, axis=1) < 1.5
    return keep


def _select_spread(
    end: np.ndarray, is_feasible: np.ndarray, is_kept: np.ndarray, max_children: int
) -> np.ndarray:
    """`(P, C)` mask: the straight children plus a greedy farthest-point choice of feasible
    extras on terminal `(x, y, v)`; `end`: `(P, C, 4)` terminal states."""
    features = np.concatenate(
        [end[..., :2], SPREAD_SPEED_WEIGHT * end[..., State.V, None]], axis=-1
    )  # (P, C, 3)
    keep = np.zeros(is_feasible.shape, bool)
    keep[:, :NUM_STRAIGHT] = is_kept
    dist = np.full(is_feasible.shape, np.inf)
    for j in range(NUM_STRAIGHT):
        d = np.linalg.norm(features - features[:, j, None], axis=-1)
        dist = np.where(is_kept[:, j, None], np.minimum(dist, d), dist)
    rows = np.arange(len(end))
    for _ in range(max_children - NUM_STRAIGHT):
        score = np.where(is_feasible & ~keep, dist, -1.0)
        pick = np.argmax(score, axis=1)
        has_pick = (score[rows, pick] >= 0) & (keep.sum(axis=1) < max_children)
        if not has_pick.any():
            break
        keep[rows[has_pick], pick[has_pick]] = True
        d = np.linalg.norm(features - features[rows, pick][:, None], axis=-1)
        dist = np.where(has_pick[:, None], np.minimum(dist, d), dist)
    return keep
