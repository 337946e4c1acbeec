"""The ego trajectory tree (paper §III-A), grown stage by stage with one batched pass per stage.

Per node of a stage, the candidate children are a constant-velocity child and a maximum-braking
child (straight lines in closed form from the unicycle, always kept) and cubic splines to terminal
states from the acceleration x yaw-rate grid and, when a lane map is given, from lane terminals.
Speed, heading, accelerations, curvature and yaw rate are derived from the splines; candidates that
break a limit are dropped, and at most `max_children` children survive per node.

Children of a node come out contiguous and in candidate order: constant velocity first, then
maximum braking (absent when the node stands still, where it would repeat the first), then the
grid terminals, then the lane terminals.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from tpp.config import SamplerConfig
from tpp.sampler.spline import hermite_basis
from tpp.types import EgoStage, EgoTree, State

MOVING_SPEED = 0.1  # [m/s] below it the heading is undefined and held
CURVATURE_SPEED = 0.5  # [m/s] below it the curvature is reported as 0
CURVATURE_CHECK_SPEED = 1.0  # [m/s] the curvature limit applies above it
REVERSE_TOLERANCE = 0.05  # [m/s] velocity against the heading that counts as reversing
HEADING_TOLERANCE = 1e-6  # [rad] slack on the heading change per step
MAX_LANE_DISTANCE = 5.0  # [m] a node farther from every lane gets no lane terminals
DUPLICATE_DISTANCE = 0.05  # [m, m/s] a terminal this close to a straight child's end repeats it
SPREAD_SPEED_WEIGHT = 1.0  # [s] weight of speed against position in 'spread' selection
NUM_STRAIGHT = 2  # candidates 0 (constant velocity) and 1 (maximum braking) of every node
_LANE_OWN, _LANE_LEFT, _LANE_RIGHT = 0, 1, 2


def sample_tree(scene_or_root, config: SamplerConfig, lane_map=None) -> EgoTree:
    """Sample the ego trajectory tree.

    `scene_or_root`: a `tpp.types.Scene` (its ego state and, unless `lane_map` is given, its lane
    map) or a packed root state `(4,)` `[x, y, v, yaw]`. `lane_map`: a `tpp.maps.LaneMap` or None
    (grid terminals only). The same inputs and `config.seed` give the same tree.
    """
    if hasattr(scene_or_root, "ego"):
        root = np.asarray(scene_or_root.ego.array, dtype=float)
        if lane_map is None:
            lane_map = getattr(scene_or_root, "lane_map", None)
    else:
        root = np.array(scene_or_root, dtype=float)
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
    """Arrays that depend on the configuration only. K = steps per stage + 1."""

    dt: float  # [s]
    duration: float  # [s]
    t: np.ndarray  # (K,) times within a stage
    basis: np.ndarray  # (3, 3K): response of position|velocity|accel to [p1 - p0, v0, v1]
    grid_accel: np.ndarray  # (G,) grid acceleration of each grid terminal
    grid_yaw_rate: np.ndarray  # (G,)
    step_speed_gain: np.ndarray  # (A, n): accel * i * dt, i = 0..n-1 (start speed of each step)
    step_cos: np.ndarray  # (n, W): cos(yaw_rate * i * dt) * dt
    step_sin: np.ndarray  # (n, W)
    is_grid_candidate: np.ndarray  # (G,) false for accel 0 and yaw rate 0 (constant velocity)
    lane_kind: np.ndarray  # (L,) own / left / right lane of each lane terminal
    lane_delta: np.ndarray  # (L,) speed change [m/s]
    lane_offset: np.ndarray  # (L,) offset along the lane normal [m]


@lru_cache(maxsize=16)
def _tables(config: SamplerConfig) -> _Tables:
    num_steps = config.steps_per_stage
    dt = config.dt
    duration = num_steps * dt
    t = np.arange(num_steps + 1) * dt
    hermite = hermite_basis(duration, t)  # (3, 4, K) over [p0, v0, p1, v1]
    # position = p0 + (p1 - p0) h01 + v0 h10 + v1 h11, since h00 + h01 = 1
    basis = np.concatenate(list(hermite[:, [2, 1, 3], :]), axis=-1)
    accels = np.asarray(config.accels, dtype=float)
    yaw_rates = np.asarray(config.yaw_rates, dtype=float)
    steps = np.arange(num_steps) * dt
    grid_accel, grid_yaw_rate = (a.ravel() for a in np.meshgrid(accels, yaw_rates, indexing="ij"))

    deltas = np.asarray(config.lane_speed_deltas, dtype=float)
    offsets = np.asarray(config.lane_offsets, dtype=float)
    kind = [np.full(deltas.size * offsets.size, _LANE_OWN)]
    delta = [np.repeat(deltas, offsets.size)]
    offset = [np.tile(offsets, deltas.size)]
    if config.use_neighbour_lanes:
        for side in (_LANE_LEFT, _LANE_RIGHT):
            kind.append(np.full(deltas.size, side))
            delta.append(deltas)
            offset.append(np.zeros(deltas.size))
    return _Tables(
        dt=dt,
        duration=duration,
        t=t,
        basis=basis,
        grid_accel=grid_accel,
        grid_yaw_rate=grid_yaw_rate,
        step_speed_gain=accels[:, None] * steps,
        step_cos=np.cos(steps[:, None] * yaw_rates) * dt,
        step_sin=np.sin(steps[:, None] * yaw_rates) * dt,
        is_grid_candidate=~((grid_accel == 0.0) & (grid_yaw_rate == 0.0)),
        lane_kind=np.concatenate(kind),
        lane_delta=np.concatenate(delta),
        lane_offset=np.concatenate(offset),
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
    num_parents = len(parents)
    straight = _straight(parents, tables, limits.max_decel)
    speed0 = parents[:, State.V]
    is_straight_kept = np.stack([speed0 <= limits.max_speed, speed0 > 0.0], axis=1)

    terminals, is_candidate = grid_terminals(parents, tables)
    if lane_map is not None:
        lane_terminals, is_lane_candidate = _lane_terminals(parents, config, tables, lane_map)
        terminals = np.concatenate([terminals, lane_terminals], axis=1)
        is_candidate = np.concatenate([is_candidate, is_lane_candidate], axis=1)
    # the spline ends exactly at its terminal: screen terminals before fitting
    straight_end = straight.states[:, :, -1, :3]  # (P, 2, 3)
    gap = np.abs(terminals[:, :, None, :3] - straight_end[:, None]).max(axis=-1)  # (P, C, 2)
    is_candidate = (
        is_candidate
        & (gap >= DUPLICATE_DISTANCE).all(axis=-1)
        & (terminals[..., State.V] <= limits.max_speed)
    )
    owner, which = np.nonzero(is_candidate)
    spline = _splines(parents, owner, terminals[owner, which], config, tables)

    num_candidates = NUM_STRAIGHT + terminals.shape[1]
    is_feasible = np.zeros((num_parents, num_candidates), bool)
    is_feasible[:, :NUM_STRAIGHT] = is_straight_kept
    is_feasible[owner, NUM_STRAIGHT + which] = spline.is_feasible
    if config.selection == "spread":
        end = np.zeros((num_parents, num_candidates, 3))
        end[:, :NUM_STRAIGHT] = straight_end
        end[owner, NUM_STRAIGHT + which] = spline.states[:, -1, :3]
        keep = _select_spread(end, is_feasible, config.max_children)
    else:
        keep = _select_random(is_feasible, config.max_children, rng)

    # rows of the stacked [straight (P * 2), spline (N)] arrays for each (parent, candidate)
    row = np.zeros((num_parents, num_candidates), dtype=np.intp)
    row[:, :NUM_STRAIGHT] = np.arange(num_parents * NUM_STRAIGHT).reshape(-1, NUM_STRAIGHT)
    row[owner, NUM_STRAIGHT + which] = num_parents * NUM_STRAIGHT + np.arange(len(owner))
    parent, candidate = np.nonzero(keep)
    rows = row[parent, candidate]
    fields = {}
    for name in ("states", "accel", "yaw_rate", "curvature", "lat_accel", "jerk"):
        a, b = getattr(straight, name), getattr(spline, name)
        fields[name] = np.concatenate([a.reshape(-1, *b.shape[1:]), b])[rows]
    fields["states"][:, 0] = parents[parent]
    return EgoStage(parent=parent, times=stage_index * tables.duration + tables.t, **fields)


def grid_terminals(parents: np.ndarray, tables: _Tables) -> tuple[np.ndarray, np.ndarray]:
    """`(P, G, 4)` grid terminals and `(P, G)` whether each is a candidate.

    The end of `tpp.dynamics.rollout` under each constant (accel, yaw rate) of the grid, in closed
    form (the same forward Euler sums, batched as one matrix product).
    """
    x0, y0, v0, yaw0 = parents.T
    num_parents = len(parents)
    speed = np.maximum(v0[:, None, None] + tables.step_speed_gain, 0.0)  # (P, A, n)
    along = (speed @ tables.step_cos).reshape(num_parents, -1)  # (P, G) in the parent's frame
    side = (speed @ tables.step_sin).reshape(num_parents, -1)
    cos0, sin0 = np.cos(yaw0)[:, None], np.sin(yaw0)[:, None]
    v1 = np.maximum(v0[:, None] + tables.grid_accel * tables.duration, 0.0)
    delta_yaw = tables.grid_yaw_rate * tables.duration
    # From (near) standstill the cubic starts moving along its second-order term, which points
    # along the heading when 3 (p1 - p0) - T v1 does: shift the terminal sideways (a few cm) so,
    # and the ego drives off along its heading instead of sideways.
    is_slow = (v0 < MOVING_SPEED)[:, None]
    side = np.where(is_slow, tables.duration * v1 * np.sin(delta_yaw) / 3.0, side)
    terminals = np.empty((num_parents, len(tables.grid_accel), 4))
    terminals[..., State.X] = x0[:, None] + cos0 * along - sin0 * side
    terminals[..., State.Y] = y0[:, None] + sin0 * along + cos0 * side
    terminals[..., State.V] = v1
    terminals[..., State.YAW] = yaw0[:, None] + delta_yaw
    return terminals, np.broadcast_to(tables.is_grid_candidate, terminals.shape[:2])


def _lane_terminals(
    parents: np.ndarray, config: SamplerConfig, tables: _Tables, lane_map
) -> tuple[np.ndarray, np.ndarray]:
    """`(P, L, 4)` terminals on and beside lane centrelines and `(P, L)` whether each is valid.

    Per parent: its lane at every offset and, with `use_neighbour_lanes`, the left and right
    neighbours at offset 0, each at every target speed, placed at the arc length that the mean of
    the start and target speeds covers over the stage.
    """
    proj = lane_map.project(parents[:, :2], parents[:, State.YAW])
    lane = np.asarray(proj.lane, dtype=np.intp)
    is_near = (
        (lane >= 0)
        & (np.asarray(proj.distance) <= MAX_LANE_DISTANCE)
        & (np.abs(np.asarray(proj.heading_error)) < np.pi / 2)
    )
    lane = np.where(is_near, lane, 0)
    left, right = np.asarray(lane_map.left), np.asarray(lane_map.right)
    choices = np.stack([lane, left[lane], right[lane]], axis=1)  # (P, 3)
    lanes = choices[:, tables.lane_kind]  # (P, L)
    is_valid = is_near[:, None] & (lanes >= 0)
    lanes = np.where(is_valid, lanes, lane[:, None])
    speed0 = parents[:, State.V, None]
    target = np.minimum(np.maximum(speed0 + tables.lane_delta, 0.0), config.limits.max_speed)
    arc = np.asarray(proj.s)[:, None] + 0.5 * (speed0 + target) * tables.duration
    lanes, arc = _follow_successors(lane_map, lanes, arc)
    offsets = np.broadcast_to(tables.lane_offset, lanes.shape)
    xy, heading = lane_map.pose_at(lanes.ravel(), arc.ravel(), offsets.ravel())
    terminals = np.empty((*lanes.shape, 4))
    terminals[..., :2] = np.asarray(xy).reshape(*lanes.shape, 2)
    terminals[..., State.V] = target
    # the terminal heading within pi of the parent's, so that the yaw stays continuous
    yaw0 = parents[:, State.YAW, None]
    heading = np.asarray(heading).reshape(lanes.shape)
    terminals[..., State.YAW] = yaw0 + (heading - yaw0 + np.pi) % (2 * np.pi) - np.pi
    return terminals, is_valid & np.isfinite(terminals).all(axis=-1)


def _follow_successors(
    lane_map, lane: np.ndarray, s: np.ndarray, max_hops: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Arc lengths past a lane's end moved onto its first successor (as `path_from` continues)."""
    lengths = np.asarray(lane_map.lengths)
    is_past = s > lengths[lane]
    if not is_past.any():
        return lane, s
    successor = np.array([nexts[0] if nexts else -1 for nexts in lane_map.successors], np.intp)
    lane, s = lane.copy(), s.copy()
    for _ in range(max_hops):
        hop = is_past & (successor[lane] >= 0)
        if not hop.any():
            break
        s[hop] -= lengths[lane[hop]]
        lane[hop] = successor[lane[hop]]
        is_past = s > lengths[lane]
    return lane, s


@dataclass(frozen=True)
class _Children:
    """Candidate children, arrays `(..., K)`, `states` `(..., K, 4)`, `is_feasible` `(...)`."""

    states: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    curvature: np.ndarray
    lat_accel: np.ndarray
    jerk: np.ndarray
    is_feasible: np.ndarray


def _splines(
    parents: np.ndarray,
    owner: np.ndarray,
    terminals: np.ndarray,
    config: SamplerConfig,
    tables: _Tables,
) -> _Children:
    """Cubic X(t), Y(t) from parent `owner` `(N,)` to each terminal `(N, 4)`: states, derived
    quantities `(N, K)` and feasibility `(N,)`."""
    limits = config.limits
    num, num_t = len(owner), len(tables.t)
    start = parents[owner]
    yaw0 = start[:, State.YAW, None]
    cos0, sin0 = np.cos(yaw0), np.sin(yaw0)
    v1, yaw1 = terminals[:, State.V], terminals[:, State.YAW]
    boundary = np.empty((num, 2, 3))  # (N, [x, y], [p1 - p0, v0, v1])
    boundary[:, :, 0] = terminals[:, :2] - start[:, :2]
    boundary[:, 0, 1] = start[:, State.V] * cos0[:, 0]
    boundary[:, 1, 1] = start[:, State.V] * sin0[:, 0]
    boundary[:, 0, 2] = v1 * np.cos(yaw1)
    boundary[:, 1, 2] = v1 * np.sin(yaw1)
    out = boundary @ tables.basis  # (N, 2, 3K)
    vx, ax = out[:, 0, num_t : 2 * num_t], out[:, 0, 2 * num_t :]
    vy, ay = out[:, 1, num_t : 2 * num_t], out[:, 1, 2 * num_t :]

    speed = np.sqrt(vx * vx + vy * vy)
    is_slow = speed < MOVING_SPEED
    inv_speed = 1.0 / np.maximum(speed, MOVING_SPEED)
    # unit heading: the direction of motion where moving, else held from the last moving sample
    # (or the start heading)
    ux, uy = vx * inv_speed, vy * inv_speed
    ux[:, 0], uy[:, 0] = cos0[:, 0], sin0[:, 0]
    any_slow = is_slow.any()
    if any_slow:
        held = np.where(is_slow, 0, np.arange(num_t))
        np.maximum.accumulate(held, axis=1, out=held)
        flat = held + (np.arange(num) * num_t)[:, None]
        ux, uy = ux.ravel()[flat], uy.ravel()[flat]
    heading = yaw0 + np.arctan2(cos0 * uy - sin0 * ux, cos0 * ux + sin0 * uy)

    accel = ux * ax + uy * ay
    lat_accel = (vx * ay - vy * ax) * inv_speed
    if any_slow:
        lat_accel[is_slow] = 0.0
    yaw_rate = lat_accel * inv_speed
    curvature = yaw_rate * inv_speed
    is_low = speed < CURVATURE_SPEED
    curvature[is_low] = 0.0
    jerk = _time_derivative(accel, tables.dt)

    is_feasible = (
        (speed.max(axis=1) <= limits.max_speed)
        & (accel.max(axis=1) <= limits.max_accel)
        & (accel.min(axis=1) >= -limits.max_decel)
        & (np.abs(lat_accel).max(axis=1) <= limits.max_lat_accel)
        & (np.abs(yaw_rate).max(axis=1) <= limits.max_yaw_rate)
        & (np.abs(np.diff(heading, axis=1)).max(axis=1)
           <= limits.max_yaw_rate * tables.dt + HEADING_TOLERANCE)
    )  # fmt: skip
    if (speed <= CURVATURE_CHECK_SPEED).any():
        fast_curvature = np.where(speed > CURVATURE_CHECK_SPEED, np.abs(curvature), 0.0)
        is_feasible &= fast_curvature.max(axis=1) <= limits.max_curvature
    else:
        is_feasible &= np.abs(curvature).max(axis=1) <= limits.max_curvature
    if any_slow:
        is_feasible &= (vx * ux + vy * uy).min(axis=1) >= -REVERSE_TOLERANCE

    states = np.empty((num, num_t, 4))
    states[..., State.X] = out[:, 0, :num_t] + start[:, State.X, None]
    states[..., State.Y] = out[:, 1, :num_t] + start[:, State.Y, None]
    states[..., State.V] = speed
    states[..., State.YAW] = heading
    return _Children(states, accel, yaw_rate, curvature, lat_accel, jerk, is_feasible)


def _straight(parents: np.ndarray, tables: _Tables, max_decel: float) -> _Children:
    """Candidates 0 (constant velocity) and 1 (brake at `max_decel` to a stop, then stand),
    straight along each parent's heading, in closed form: arrays `(P, 2, K)`."""
    v0 = parents[:, State.V, None]
    t = tables.t
    stop_time = v0 / max_decel  # (P, 1)
    tt = np.minimum(t, stop_time)  # (P, K)
    num_parents, num_t = tt.shape
    states = np.empty((num_parents, NUM_STRAIGHT, num_t, 4))
    distance = np.stack([v0 * t, v0 * tt - 0.5 * max_decel * tt**2], axis=1)  # (P, 2, K)
    yaw0 = parents[:, State.YAW, None, None]
    states[..., State.X] = parents[:, State.X, None, None] + distance * np.cos(yaw0)
    states[..., State.Y] = parents[:, State.Y, None, None] + distance * np.sin(yaw0)
    states[:, 0, :, State.V] = v0
    states[:, 1, :, State.V] = np.maximum(v0 - max_decel * tt, 0.0)
    states[..., State.YAW] = yaw0
    accel = np.zeros((num_parents, NUM_STRAIGHT, num_t))
    accel[:, 1] = np.where(t < stop_time, -max_decel, 0.0)
    zeros = np.zeros_like(accel)
    jerk = _time_derivative(accel, tables.dt)
    return _Children(states, accel, zeros, zeros, zeros, jerk, np.ones(accel.shape[:2], bool))


def _time_derivative(values: np.ndarray, dt: float) -> np.ndarray:
    """Finite-difference derivative along the last axis: central inside, one-sided at the ends."""
    out = np.empty_like(values)
    out[..., 1:-1] = (values[..., 2:] - values[..., :-2]) / (2.0 * dt)
    out[..., 0] = (values[..., 1] - values[..., 0]) / dt
    out[..., -1] = (values[..., -1] - values[..., -2]) / dt
    return out


def _select_random(
    is_feasible: np.ndarray, max_children: int, rng: np.random.Generator
) -> np.ndarray:
    """`(P, C)` mask: the feasible straight candidates plus feasible others drawn at random."""
    keys = rng.random(is_feasible.shape)
    keys[:, :NUM_STRAIGHT] = -1.0
    keys[~is_feasible] = 2.0
    count = min(max_children, keys.shape[1])
    order = np.argpartition(keys, count - 1, axis=1)[:, :count]
    keep = np.zeros(is_feasible.shape, bool)
    np.put_along_axis(keep, order, np.take_along_axis(keys, order, axis=1) < 1.5, axis=1)
    return keep


def _select_spread(end: np.ndarray, is_feasible: np.ndarray, max_children: int) -> np.ndarray:
    """`(P, C)` mask: the feasible straight candidates plus a greedy farthest-point choice of
    feasible others on terminal `(x, y, v)`; `end`: `(P, C, 3)` terminal `[x, y, v]`."""
    features = end * np.array([1.0, 1.0, SPREAD_SPEED_WEIGHT])
    keep = np.zeros(is_feasible.shape, bool)
    keep[:, :NUM_STRAIGHT] = is_feasible[:, :NUM_STRAIGHT]
    dist = np.full(is_feasible.shape, np.inf)
    for j in range(NUM_STRAIGHT):
        d = np.linalg.norm(features - features[:, j, None], axis=-1)
        dist = np.where(keep[:, j, None], np.minimum(dist, d), dist)
    rows = np.arange(len(end))
    for _ in range(max_children - NUM_STRAIGHT):
        score = np.where(is_feasible & ~keep, dist, -1.0)
        pick = np.argmax(score, axis=1)
        has_pick = score[rows, pick] >= 0.0
        if not has_pick.any():
            break
        keep[rows[has_pick], pick[has_pick]] = True
        d = np.linalg.norm(features - features[rows, pick][:, None], axis=-1)
        dist = np.where(has_pick[:, None], np.minimum(dist, d), dist)
    return keep
