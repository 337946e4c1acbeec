"""The ego trajectory tree (paper §III-A), grown stage by stage with one batched pass per stage.

Per node of a stage, the candidate children are a constant-velocity child and a maximum-braking
child (straight lines in closed form from the unicycle, always kept) and cubic splines to terminal
states from the acceleration x yaw-rate grid and, when a lane map is given, from lane terminals;
and, when the scene has a route, route children (`route_children`: the route's centreline at each
of `SamplerConfig.route_accels`, reached from the node's acceleration at `ROUTE_JERK`, kept like
the straight ones). Speed, heading, accelerations, curvature and yaw rate are derived from the
splines; candidates that break a limit are dropped, and at most `max_children` children (of that
stage) survive per node. Stages may differ in length (`SamplerConfig.stage_durations`); each
length has its own tables.

Children of a node come out contiguous and in candidate order: constant velocity first, then
maximum braking (absent when the node stands still, where it would repeat the first), then the
grid terminals, then the lane terminals, then the route children.

Lane terminals past a lane's end continue on one successor: at a fork, the one that stays with the
ego's route when the scene has one (the successor whose first `ROUTE_FORK_LENGTH` metres lie
nearest to it), else the straightest.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from functools import lru_cache

import numpy as np

from tpp.config import SamplerConfig
from tpp.dynamics import HEADING_SPEED
from tpp.errors import SceneError
from tpp.geometry import wrap_angle
from tpp.maps.polyline import (
    arc_length,
    dedupe,
    interpolate,
    resample,
    segment_projection,
    stretch_near,
)
from tpp.sampler.spline import hermite_basis
from tpp.types import EgoStage, EgoTree, State

CURVATURE_SPEED = 0.5  # [m/s] below it the curvature is reported as 0
CURVATURE_CHECK_SPEED = 1.0  # [m/s] the curvature limit applies above it
REVERSE_TOLERANCE = 0.05  # [m/s] velocity against the heading that counts as reversing
HEADING_TOLERANCE = 1e-6  # [rad] slack on the heading change per step
MAX_LANE_DISTANCE = 5.0  # [m] a node farther from every lane gets no lane terminals
DUPLICATE_DISTANCE = 0.05  # [m, m/s] a terminal this close to a straight child's end repeats it
SPREAD_SPEED_WEIGHT = 1.0  # [s] weight of speed against position in 'spread' selection
NUM_STRAIGHT = 2  # candidates 0 (constant velocity) and 1 (maximum braking) of every node
_LANE_OWN, _LANE_LEFT, _LANE_RIGHT = 0, 1, 2
ROUTE_JERK = 5.0  # [m/s^3] route children change acceleration at most this fast
ROUTE_SPACING = 1.0  # [m] the route is resampled at this spacing for its children
ROUTE_TANGENT_SPAN = 4.0  # [m] a route child's heading is the route's over this much of it
ROUTE_RETURN_TIME = 3.0  # [s] a route child returns from its parent's offset to the route in this
ROUTE_FORK_LENGTH = 20.0  # [m] of each successor lane compared with the route at a fork


def sample_tree(
    scene_or_root, config: SamplerConfig, lane_map=None, route: np.ndarray | None = None
) -> EgoTree:
    """Sample the ego trajectory tree.

    `scene_or_root`: a `tpp.types.Scene` (its ego state and, unless `lane_map` or `route` is
    given, its lane map and route) or a packed root state `(4,)` `[x, y, v, yaw]`. `lane_map`: a
    `tpp.maps.LaneMap` or None (grid terminals only). `route`: `(P, 2)` the ego's intended path,
    which lane terminals keep to at forks, or None. The same inputs and `config.seed` give the
    same tree. The route children of the first stage start at a scene's `ego.accel` (0 for a
    packed root).
    """
    accel = 0.0
    if hasattr(scene_or_root, "ego"):
        root = np.asarray(scene_or_root.ego.array, dtype=float)
        accel = scene_or_root.ego.accel
        if lane_map is None:
            lane_map = getattr(scene_or_root, "lane_map", None)
        if route is None:
            route = getattr(scene_or_root, "route", None)
    else:
        root = np.array(scene_or_root, dtype=float)
    _check_root(root)
    rng = np.random.default_rng(config.seed)
    parents = root[None]
    parent_accel = np.clip([accel], -config.limits.max_decel, config.limits.max_accel)
    route_path = RoutePath.near(route, root, config)
    stages = []
    start_step = 0  # stage k starts after the earlier stages' steps
    for num_steps, max_children in zip(config.stage_steps, config.stage_max_children):
        tables = _tables(config, num_steps)
        start_time = start_step * config.dt
        stage = _sample_stage(
            parents,
            start_time,
            max_children,
            config,
            tables,
            lane_map,
            route,
            rng,
            parent_accel,
            route_path,
        )
        stages.append(stage)
        parents, parent_accel = stage.states[:, -1], stage.accel[:, -1]
        start_step += num_steps
    return EgoTree(root=root, stages=tuple(stages), dt=config.dt)


def sample_scene_tree(scene, config: SamplerConfig) -> EgoTree:
    """`sample_tree` from `scene.ego` with `scene.lane_map` and `scene.route`."""
    return sample_tree(scene, config, scene.lane_map, scene.route)


def _check_root(root: np.ndarray) -> None:
    if root.shape != (len(State),):
        raise SceneError(f"root state must have shape (4,) [x, y, v, yaw], got {root.shape}")
    for column in State:
        if not np.isfinite(root[column]):
            raise SceneError(f"root state {column.name.lower()} must be finite, got {root[column]}")
    if root[State.V] < 0:
        raise SceneError(f"root state v (speed) must be >= 0 (no reversing), got {root[State.V]}")


@dataclass(frozen=True)
class _Tables:
    """Arrays that depend on the configuration and the stage's length only. K = the stage's
    steps + 1."""

    dt: float  # [s]
    duration: float  # [s]
    t: np.ndarray  # (K,) times within a stage
    basis: np.ndarray  # (3K, 3): response of position|velocity|accel to [p1 - p0, v0, v1]
    return_basis: np.ndarray  # (2, 2, K, 1): offset|rate of a route child's offset to [d0, d0']
    route_accel: np.ndarray  # (F,) `SamplerConfig.route_accels`
    route_accel_change: np.ndarray  # (K - 1, 1) [m/s^2] how far ROUTE_JERK moves them by each step
    grid_accel: np.ndarray  # (G,) grid acceleration of each grid terminal
    grid_yaw_rate: np.ndarray  # (G,)
    step_speed_gain: np.ndarray  # (A, n): accel * i * dt, i = 0..n-1 (start speed of each step)
    step_cos: np.ndarray  # (n, W): cos(yaw_rate * i * dt) * dt
    step_sin: np.ndarray  # (n, W)
    is_grid_candidate: np.ndarray  # (G,) false for accel 0 and yaw rate 0 (constant velocity)
    lane_kind: np.ndarray  # (L,) own / left / right lane of each lane terminal
    lane_delta: np.ndarray  # (L,) speed change [m/s]
    lane_offset: np.ndarray  # (L,) offset along the lane normal [m]


def _tables(config: SamplerConfig, num_steps: int) -> _Tables:
    """The tables of a stage of `num_steps` steps of `config.dt`."""
    try:
        return _cached_tables(config, num_steps)
    except TypeError:  # unhashable fields (lists instead of tuples)
        return _cached_tables.__wrapped__(config, num_steps)


@lru_cache(maxsize=16)
def _cached_tables(config: SamplerConfig, num_steps: int) -> _Tables:
    dt = config.dt
    duration = num_steps * dt
    t = np.arange(num_steps + 1) * dt
    hermite = hermite_basis(duration, t)  # (3, 4, K) over [p0, v0, p1, v1]
    # position = p0 + (p1 - p0) h01 + v0 h10 + v1 h11, since h00 + h01 = 1
    basis = np.concatenate(list(hermite[:, [2, 1, 3], :]), axis=-1).T.copy()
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
        return_basis=hermite_basis(ROUTE_RETURN_TIME, t)[:2, :2, :, None].copy(),
        route_accel=np.asarray(config.route_accels, dtype=float),
        route_accel_change=ROUTE_JERK * dt * np.arange(1, num_steps + 1)[:, None],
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
    start_time: float,
    max_children: int,
    config: SamplerConfig,
    tables: _Tables,
    lane_map,
    route: np.ndarray | None,
    rng: np.random.Generator,
    parent_accel: np.ndarray,
    route_path: RoutePath | None,
) -> EgoStage:
    """Children of all `parents` `(P, 4)` at once, at most `max_children` each, over the stage of
    `tables` that starts `start_time` [s] after the planning time. `parent_accel` `(P,)`
    [m/s^2]: each parent's, at which its route children start; `route_path`: the route they
    follow (None: no route children).

    Candidates are handled in each parent's frame (origin at its position, x along its heading):
    `along`, `side` positions, heading relative to the parent's.
    """
    limits = config.limits
    num_parents = len(parents)
    x0, y0, v0, yaw0 = parents.T
    cos0, sin0 = np.cos(yaw0), np.sin(yaw0)
    straight = _straight(parents, tables, limits.max_decel)
    is_straight_kept = np.empty((num_parents, NUM_STRAIGHT), bool)
    is_straight_kept[:, 0] = v0 <= limits.max_speed
    is_straight_kept[:, 1] = v0 > 0.0

    terminals, is_candidate = grid_terminals(parents, tables)
    if lane_map is not None:
        lane_terminals, is_lane_candidate = _lane_terminals(
            parents, config, tables, lane_map, route
        )
        terminals = np.concatenate([terminals, lane_terminals], axis=1)
        is_candidate = np.concatenate([is_candidate, is_lane_candidate], axis=1)
    dx, dy = terminals[..., State.X] - x0[:, None], terminals[..., State.Y] - y0[:, None]
    along = cos0[:, None] * dx + sin0[:, None] * dy  # (P, C)
    side = cos0[:, None] * dy - sin0[:, None] * dx
    v1 = terminals[..., State.V]
    # a spline ends exactly at its terminal: screen the terminals before fitting
    straight_end = straight.end.reshape(num_parents, NUM_STRAIGHT, 3)  # local [along, side, v]
    is_apart = (  # (P, NUM_STRAIGHT, C) from each straight child's end
        (np.abs(along[:, None] - straight_end[..., 0, None]) >= DUPLICATE_DISTANCE)
        | (np.abs(side) >= DUPLICATE_DISTANCE)[:, None]
        | (np.abs(v1[:, None] - straight_end[..., 2, None]) >= DUPLICATE_DISTANCE)
    )
    is_candidate &= (v1 <= limits.max_speed) & is_apart.all(axis=1)
    owner, which = np.nonzero(is_candidate)
    end = np.empty((2, len(owner)))
    end[0], end[1] = along[owner, which], side[owner, which]
    spline = _splines(
        v0[owner],
        yaw0[owner],
        end,
        v1[owner, which],
        terminals[owner, which, State.YAW] - yaw0[owner],
        config,
        tables,
    )

    followers = route_children(parents, parent_accel, route_path, config, tables)
    num_route = len(config.route_accels)
    num_spline = terminals.shape[1]
    num_candidates = NUM_STRAIGHT + num_spline + num_route
    is_feasible = np.zeros((num_parents, num_candidates), bool)
    is_feasible[:, :NUM_STRAIGHT] = is_straight_kept
    is_feasible[owner, NUM_STRAIGHT + which] = spline.is_feasible
    is_feasible[:, NUM_STRAIGHT + num_spline :] = followers.is_feasible.reshape(num_parents, -1)
    is_first = np.zeros(num_candidates, bool)  # kept before any other
    is_first[:NUM_STRAIGHT] = is_first[NUM_STRAIGHT + num_spline :] = True
    if config.selection == "spread":
        end = np.zeros((num_parents, num_candidates, 3))
        end[:, :NUM_STRAIGHT] = straight_end
        end[owner, NUM_STRAIGHT + which] = spline.end
        end[:, NUM_STRAIGHT + num_spline :] = followers.end.reshape(num_parents, num_route, 3)
        keep = _select_spread(end, is_feasible, max_children, is_first)
    else:
        keep = _select_random(is_feasible, max_children, rng, is_first)

    # column of the stacked [straight (P * 2), spline (N), route (P * F)] arrays of each
    # (parent, candidate)
    column = np.empty((num_parents, num_candidates), dtype=np.intp)
    column[:, :NUM_STRAIGHT] = np.arange(num_parents * NUM_STRAIGHT).reshape(-1, NUM_STRAIGHT)
    column[owner, NUM_STRAIGHT + which] = num_parents * NUM_STRAIGHT + np.arange(len(owner))
    column[:, NUM_STRAIGHT + num_spline :] = (
        num_parents * NUM_STRAIGHT + len(owner) + np.arange(num_parents * num_route)
    ).reshape(num_parents, num_route)
    parent, candidate = np.nonzero(keep)
    columns = column[parent, candidate]
    stacked = np.concatenate([straight.values, spline.values, followers.values], axis=2)
    picked = stacked[:, :, columns].transpose(0, 2, 1).copy()  # (len(_Q), num_nodes, K)

    local_x, local_y = picked[_Q.ALONG], picked[_Q.SIDE]
    cos_p, sin_p = cos0[parent, None], sin0[parent, None]
    states = np.empty((len(parent), len(tables.t), 4))
    states[..., State.X] = x0[parent, None] + cos_p * local_x - sin_p * local_y
    states[..., State.Y] = y0[parent, None] + sin_p * local_x + cos_p * local_y
    states[..., State.V] = picked[_Q.SPEED]
    states[..., State.YAW] = picked[_Q.HEADING]
    states[:, 0] = parents[parent]
    accel = picked[_Q.ACCEL]
    return EgoStage(
        parent=parent,
        states=states,
        accel=accel,
        yaw_rate=picked[_Q.YAW_RATE],
        curvature=picked[_Q.CURVATURE],
        lat_accel=picked[_Q.LAT_ACCEL],
        jerk=np.ascontiguousarray(_time_derivative(accel.T, tables.dt).T),
        times=start_time + tables.t,
    )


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
    is_slow = (v0 < HEADING_SPEED)[:, None]
    if is_slow.any():
        side = np.where(is_slow, tables.duration * v1 * np.sin(delta_yaw) / 3.0, side)
    terminals = np.empty((num_parents, len(tables.grid_accel), 4))
    terminals[..., State.X] = x0[:, None] + cos0 * along - sin0 * side
    terminals[..., State.Y] = y0[:, None] + sin0 * along + cos0 * side
    terminals[..., State.V] = v1
    terminals[..., State.YAW] = yaw0[:, None] + delta_yaw
    return terminals, np.zeros(terminals.shape[:2], bool) | tables.is_grid_candidate


def _lane_terminals(
    parents: np.ndarray,
    config: SamplerConfig,
    tables: _Tables,
    lane_map,
    route: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """`(P, L, 4)` terminals on and beside lane centrelines and `(P, L)` whether each is valid.

    Per parent: its lane at every offset and, with `use_neighbour_lanes`, the left and right
    neighbours at offset 0, each at every target speed, placed at the arc length that the mean of
    the start and target speeds covers over the stage.
    """
    proj = lane_map.project(parents[:, :2], parents[:, State.YAW])
    lane = proj.lane
    is_near = (
        (lane >= 0)
        & (proj.distance <= MAX_LANE_DISTANCE)
        & (np.abs(proj.heading_error) < np.pi / 2)
    )
    lane = np.where(is_near, lane, 0)
    choices = np.empty((len(lane), 3), np.intp)
    choices[:, _LANE_OWN] = lane
    choices[:, _LANE_LEFT], choices[:, _LANE_RIGHT] = lane_map.left[lane], lane_map.right[lane]
    lanes = choices[:, tables.lane_kind]  # (P, L)
    is_valid = is_near[:, None] & (lanes >= 0)
    lanes = np.where(is_valid, lanes, lane[:, None])
    speed0 = parents[:, State.V, None]
    target = np.minimum(np.maximum(speed0 + tables.lane_delta, 0.0), config.limits.max_speed)
    arc = proj.s[:, None] + 0.5 * (speed0 + target) * tables.duration
    lanes, arc = _follow_successors(lane_map, lanes, arc, route)
    offsets = np.zeros(lanes.shape) + tables.lane_offset
    xy, heading = lane_map.pose_at(lanes.ravel(), arc.ravel(), offsets.ravel())
    terminals = np.empty((*lanes.shape, 4))
    terminals[..., :2] = xy.reshape(*lanes.shape, 2)
    terminals[..., State.V] = target
    # the terminal heading within pi of the parent's, so that the yaw stays continuous
    yaw0 = parents[:, State.YAW, None]
    heading = heading.reshape(lanes.shape)
    terminals[..., State.YAW] = yaw0 + (heading - yaw0 + np.pi) % (2 * np.pi) - np.pi
    return terminals, is_valid & np.isfinite(terminals).all(axis=-1)


def _follow_successors(
    lane_map, lane: np.ndarray, s: np.ndarray, route: np.ndarray | None, max_hops: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Arc lengths past a lane's end moved onto its successor, lane after lane: at a fork the
    one along `route` (`route_successor`), without a route the straightest."""
    lengths = np.asarray(lane_map.lengths)
    is_past = s > lengths[lane]
    if not is_past.any():
        return lane, s
    successor = lane_map.straightest_successor.copy()  # forks along the route are set below
    lane, s = lane.copy(), s.copy()
    for _ in range(max_hops):
        hop = is_past & (successor[lane] >= 0)
        if not hop.any():
            break
        if route is not None:
            for fork in np.unique(lane[hop]):  # the few lanes left here, not tree nodes
                if len(lane_map.successors[fork]) > 1:
                    successor[fork] = route_successor(lane_map, int(fork), route)
        s[hop] -= lengths[lane[hop]]
        lane[hop] = successor[lane[hop]]
        is_past = s > lengths[lane]
    return lane, s


def route_successor(lane_map, lane: int, route: np.ndarray) -> int:
    """The successor of `lane` whose first `ROUTE_FORK_LENGTH` metres lie nearest to `route`
    `(P, 2)` on average (ties: the straightest)."""
    fork = lane_map.centerlines[lane][-1:]
    route = stretch_near(np.asarray(route, dtype=float), fork, 2.0 * ROUTE_FORK_LENGTH)
    best, best_distance = -1, np.inf
    for candidate in lane_map.successors_by_turn[lane]:
        line = lane_map.centerlines[candidate]
        points = line[arc_length(line) <= ROUTE_FORK_LENGTH]
        _, distance, _ = segment_projection(points[:, None], route[None, :-1], route[None, 1:])
        mean = distance.min(axis=1).mean()
        if mean < best_distance - 1e-9:
            best, best_distance = candidate, mean
    return best


class _Q(IntEnum):
    """The quantities of candidate children: the first axis of `_Children.values`."""

    ALONG = 0  # [m] position in the parent's frame
    SIDE = 1  # [m]
    SPEED = 2  # [m/s]
    HEADING = 3  # [rad] absolute
    ACCEL = 4  # [m/s^2]
    YAW_RATE = 5  # [rad/s]
    CURVATURE = 6  # [1/m]
    LAT_ACCEL = 7  # [m/s^2]


@dataclass(frozen=True)
class _Children:
    """Candidate children, time-major: `values` `(len(_Q), K, M)` for M candidates (the
    quantities by `_Q`), `is_feasible` `(M,)`."""

    values: np.ndarray
    is_feasible: np.ndarray

    @property
    def end(self) -> np.ndarray:
        """`(M, 3)` the last `[along, side, speed]`."""
        return self.values[_Q.ALONG : _Q.SPEED + 1, -1].T


def _splines(
    v0: np.ndarray,
    yaw0: np.ndarray,
    end: np.ndarray,
    v1: np.ndarray,
    delta_yaw: np.ndarray,
    config: SamplerConfig,
    tables: _Tables,
) -> _Children:
    """Cubic X(t), Y(t) in each parent's frame, from the origin at speed `v0` `(N,)` along x to
    `end` `(2, N)` at speed `v1` and heading `delta_yaw` `(N,)` relative to the start; `yaw0`
    `(N,)` is the parent's heading. Returns states and
    derived quantities `(K, N)` and feasibility `(N,)`."""
    limits = config.limits
    num, num_t = len(v0), len(tables.t)
    boundary = np.zeros((3, 2, num))  # ([p1 - p0, v0, v1], [x, y], N)
    boundary[0] = end
    boundary[1, 0] = v0
    boundary[2, 0], boundary[2, 1] = v1 * np.cos(delta_yaw), v1 * np.sin(delta_yaw)
    out = tables.basis @ boundary.reshape(3, 2 * num)  # (3K, 2N)
    vx, vy = out[num_t : 2 * num_t, :num], out[num_t : 2 * num_t, num:]
    ax, ay = out[2 * num_t :, :num], out[2 * num_t :, num:]

    values = np.empty((len(_Q), num_t, num))
    values[_Q.ALONG], values[_Q.SIDE] = out[:num_t, :num], out[:num_t, num:]
    speed = np.sqrt(vx * vx + vy * vy, out=values[_Q.SPEED])
    is_slow = speed < HEADING_SPEED
    inv_speed = 1.0 / np.maximum(speed, HEADING_SPEED)
    # unit heading: the direction of motion where moving, else held from the last moving sample
    # (or the start heading)
    ux, uy = vx * inv_speed, vy * inv_speed
    ux[0], uy[0] = 1.0, 0.0
    any_slow = bool(is_slow.any())
    if any_slow:
        cols = np.flatnonzero(is_slow[1:].any(axis=0))
        sub_x, sub_y, sub_slow = ux[:, cols], uy[:, cols], is_slow[:, cols]
        for k in range(1, num_t):
            np.copyto(sub_x[k], sub_x[k - 1], where=sub_slow[k])
            np.copyto(sub_y[k], sub_y[k - 1], where=sub_slow[k])
        ux[:, cols], uy[:, cols] = sub_x, sub_y
    heading = np.arctan2(uy, ux, out=values[_Q.HEADING])
    heading += yaw0

    accel = np.add(ux * ax, uy * ay, out=values[_Q.ACCEL])
    lat_accel = np.multiply(vx * ay - vy * ax, inv_speed, out=values[_Q.LAT_ACCEL])
    if any_slow:
        lat_accel[is_slow] = 0.0
    yaw_rate = np.multiply(lat_accel, inv_speed, out=values[_Q.YAW_RATE])
    curvature = np.multiply(yaw_rate, inv_speed, out=values[_Q.CURVATURE])
    curvature[speed < CURVATURE_SPEED] = 0.0
    # (3, N) the peak |yaw rate|, |curvature|, |lateral acceleration| over time, at once
    peak = np.maximum.reduce(np.abs(values[_Q.YAW_RATE : _Q.LAT_ACCEL + 1]), axis=1)
    is_feasible = (
        (_max0(speed) <= limits.max_speed)
        & (_max0(accel) <= limits.max_accel)
        & (np.minimum.reduce(accel, axis=0) >= -limits.max_decel)
        & (peak[2] <= limits.max_lat_accel)
        & (peak[0] <= limits.max_yaw_rate)
        & (_max0(np.abs(heading[1:] - heading[:-1]))
           <= limits.max_yaw_rate * tables.dt + HEADING_TOLERANCE)
    )  # fmt: skip
    if (speed <= CURVATURE_CHECK_SPEED).any():
        fast_curvature = np.where(speed > CURVATURE_CHECK_SPEED, np.abs(curvature), 0.0)
        is_feasible &= _max0(fast_curvature) <= limits.max_curvature
    else:
        is_feasible &= peak[1] <= limits.max_curvature
    if any_slow:
        along_heading = vx[:, cols] * ux[:, cols] + vy[:, cols] * uy[:, cols]
        is_feasible[cols] &= np.minimum.reduce(along_heading, axis=0) >= -REVERSE_TOLERANCE
    return _Children(values, is_feasible)


def _straight(parents: np.ndarray, tables: _Tables, max_decel: float) -> _Children:
    """Candidates 0 (constant velocity) and 1 (brake at `max_decel` to a stop, then stand),
    straight along each parent's heading, in closed form: arrays `(K, P * 2)`, parent-major."""
    v0, yaw0 = parents[:, State.V, None], parents[:, State.YAW, None]  # (P, 1)
    decel = np.array([0.0, max_decel])
    stop_time = np.full((len(parents), 2), np.inf)
    stop_time[:, 1] = v0[:, 0] / max_decel
    t = tables.t[:, None, None]
    tt = np.minimum(t, stop_time)  # (K, P, 2)
    values = np.zeros((len(_Q), *tt.shape))  # the side and the turning quantities stay 0
    values[_Q.ALONG] = (v0 - 0.5 * decel * tt) * tt
    values[_Q.SPEED] = np.maximum(v0 - decel * tt, 0.0)
    values[_Q.HEADING] = yaw0
    values[_Q.ACCEL] = np.where(t < stop_time, -decel, 0.0)
    return _Children(values.reshape(len(_Q), len(tables.t), -1), np.ones(2 * len(parents), bool))


@dataclass(frozen=True)
class RoutePath:
    """The stretch of the route a tree's route children follow: `points` `(N, 2)` [m] every
    `ROUTE_SPACING`, their arc lengths `s` `(N,)` [m] and `direction` `(N, 2)` the unit
    tangent there, smoothed over `ROUTE_TANGENT_SPAN` (the chord that far around each point).
    `segments` `(N - 1, len(_SEGMENT))`: what a pose reads of each segment, made once."""

    points: np.ndarray
    s: np.ndarray
    direction: np.ndarray
    segments: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        start, end = self.points[:-1], self.points[1:]
        turn = self.direction[1:] - self.direction[:-1]
        columns = (
            self.s[:-1],
            self.s[1:] - self.s[:-1],
            start[:, 0],
            end[:, 0] - start[:, 0],
            start[:, 1],
            end[:, 1] - start[:, 1],
            self.direction[:-1, 0],
            turn[:, 0],
            self.direction[:-1, 1],
            turn[:, 1],
        )
        object.__setattr__(self, "segments", np.stack(columns, axis=1))

    @staticmethod
    def near(route: np.ndarray | None, root: np.ndarray, config: SamplerConfig):
        """The stretch of `route` `(R, 2)` the tree from `root` `(4,)` can reach within its
        horizon at the top speed; None without a route (or a route of a single point)."""
        if route is None or not len(config.route_accels):
            return None
        route = dedupe(np.asarray(route, dtype=float))
        if len(route) < 2:
            return None
        reach = config.limits.max_speed * config.horizon + ROUTE_TANGENT_SPAN
        points = dedupe(stretch_near(route, root[None, :2], reach))
        points = resample(points if len(points) >= 2 else route, ROUTE_SPACING)
        s = arc_length(points)
        half = ROUTE_TANGENT_SPAN / 2
        ends, _ = interpolate(points, s, np.concatenate([s + half, s - half]))
        chord_x = ends[: len(s), 0] - ends[len(s) :, 0]
        chord_y = ends[: len(s), 1] - ends[len(s) :, 1]
        size = np.sqrt(chord_x * chord_x + chord_y * chord_y)
        return RoutePath(points, s, np.stack([chord_x / size, chord_y / size], axis=1))

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position `x`, `y` `(...)` on the path and smoothed tangent heading `(...)` [rad] at
        arc lengths `s` `(...)` [m] (extrapolated straight past either end)."""
        seg = np.minimum(np.maximum(self.s.searchsorted(s, side="right") - 1, 0), len(self.s) - 2)
        at = self.segments[seg]  # (..., len(_SEGMENT))
        fraction = (s - at[..., _SEGMENT.S]) / at[..., _SEGMENT.LENGTH]
        x = at[..., _SEGMENT.X] + fraction * at[..., _SEGMENT.DX]
        y = at[..., _SEGMENT.Y] + fraction * at[..., _SEGMENT.DY]
        inside = np.minimum(np.maximum(fraction, 0.0), 1.0)
        direction_x = at[..., _SEGMENT.UX] + inside * at[..., _SEGMENT.DUX]
        direction_y = at[..., _SEGMENT.UY] + inside * at[..., _SEGMENT.DUY]
        return x, y, np.arctan2(direction_y, direction_x)

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length `(P,)` [m] of the closest point of the path to each point `xy` `(P, 2)`
        and the signed distance `(P,)` [m] to that segment's line, left positive (as
        `tpp.maps.polyline.project`)."""
        t, distance, lateral = segment_projection(
            xy[:, None, :], self.points[None, :-1], self.points[None, 1:]
        )
        best = distance.argmin(axis=1)
        rows = np.arange(len(xy))
        at = self.segments[best]
        return at[:, _SEGMENT.S] + t[rows, best] * at[:, _SEGMENT.LENGTH], lateral[rows, best]


class _SEGMENT(IntEnum):
    """The columns of `RoutePath.segments`: a segment's start `s` and `LENGTH` [m], its start
    point `X`, `Y` and the step `DX`, `DY` to its end [m], the unit tangent `UX`, `UY` at its
    start and the change `DUX`, `DUY` to its end."""

    S = 0
    LENGTH = 1
    X = 2
    DX = 3
    Y = 4
    DY = 5
    UX = 6
    DUX = 7
    UY = 8
    DUY = 9


def route_children(
    parents: np.ndarray,
    parent_accel: np.ndarray,
    path: RoutePath | None,
    config: SamplerConfig,
    tables: _Tables,
) -> _Children:
    """Candidates that drive along the route (`path`), in closed form: from each parent, the
    acceleration moves from the parent's (`parent_accel` `(P,)` [m/s^2]) to each of
    `config.route_accels` at `ROUTE_JERK`; the drive follows the route's centreline at the
    distance that speed covers (forward Euler, as `tpp.dynamics.rollout`), beside it by an
    offset that returns from the parent's to 0 over `ROUTE_RETURN_TIME` along a cubic that starts
    at the parent's heading; the heading is the route's tangent (over `ROUTE_TANGENT_SPAN`) plus
    the offset's turn. Arrays `(K, P * F)`, parent-major; feasible where the parent is within
    `MAX_LANE_DISTANCE` of the route heading along it and the drive keeps the limits. None of
    them without a route."""
    targets = tables.route_accel  # (F,)
    num_parents, num_route = len(parents), len(targets)
    num, num_t = num_parents * num_route, len(tables.t)
    if path is None or num_route == 0:
        return _Children(np.zeros((len(_Q), num_t, num)), np.zeros(num, bool))
    limits, dt = config.limits, tables.dt
    x0, y0, v0, yaw0 = parents.T
    s0, offset0 = path.project(parents[:, :2])
    error0 = wrap_angle(yaw0 - path.pose(s0)[2])
    is_near = (np.abs(offset0) <= MAX_LANE_DISTANCE) & (np.abs(error0) < np.pi / 2)
    # per candidate (M = P * F, parent-major): (P, F) tables raveled, or a parent's value repeated
    gap = (parent_accel[:, None] - targets).ravel()
    target = np.empty((num_parents, num_route))
    target[:] = targets
    # the acceleration over each step, moving to its target at ROUTE_JERK from the start's
    change = np.maximum(np.abs(gap) - tables.route_accel_change, 0.0)
    accel = np.minimum(
        np.maximum(target.ravel() + np.sign(gap) * change, -limits.max_decel), limits.max_accel
    )  # (K - 1, M)
    values = np.empty((len(_Q), num_t, num))
    speed = values[_Q.SPEED]
    speed[0] = v0.repeat(num_route)
    speed[1:] = np.maximum(speed[0] + (accel * dt).cumsum(axis=0), 0.0)
    travelled = np.zeros((num_t, num))
    travelled[1:] = (speed[:-1] * dt).cumsum(axis=0)
    # the offset's cubic: from (offset0, its rate at the parent's heading) to (0, 0)
    rate0 = (v0 * np.tan(np.minimum(np.maximum(error0, -1.4), 1.4))).repeat(num_route)
    start_offset = offset0.repeat(num_route)
    basis = tables.return_basis  # (2, 2, K, 1)
    offset = start_offset * basis[0, 0] + rate0 * basis[0, 1]
    offset_rate = start_offset * basis[1, 0] + rate0 * basis[1, 1]
    centre_x, centre_y, tangent = path.pose(s0.repeat(num_route) + travelled)
    start_yaw = yaw0.repeat(num_route)
    turn = np.arctan2(offset_rate, np.maximum(speed, HEADING_SPEED))
    heading = values[_Q.HEADING]
    heading[:] = start_yaw + wrap_angle(tangent + turn - start_yaw)
    heading[0] = start_yaw
    dx = centre_x + offset * -np.sin(tangent) - x0.repeat(num_route)
    dy = centre_y + offset * np.cos(tangent) - y0.repeat(num_route)
    cos0, sin0 = np.cos(start_yaw), np.sin(start_yaw)
    values[_Q.ALONG] = cos0 * dx + sin0 * dy
    values[_Q.SIDE] = cos0 * dy - sin0 * dx
    # acceleration and yaw rate: the time derivatives of speed and heading, at once
    derivative = _time_derivative(values[_Q.SPEED : _Q.HEADING + 1].transpose(1, 0, 2), dt)
    values[_Q.ACCEL : _Q.YAW_RATE + 1] = derivative.transpose(1, 0, 2)
    yaw_rate = values[_Q.YAW_RATE]
    lat_accel = np.multiply(speed, yaw_rate, out=values[_Q.LAT_ACCEL])
    curvature = values[_Q.CURVATURE]
    curvature[:] = np.where(speed >= CURVATURE_SPEED, yaw_rate / np.maximum(speed, 1e-9), 0.0)
    fast_curvature = np.where(speed > CURVATURE_CHECK_SPEED, np.abs(curvature), 0.0)
    is_feasible = (
        is_near.repeat(num_route)
        & (_max0(speed) <= limits.max_speed)
        & (_max0(np.abs(lat_accel)) <= limits.max_lat_accel)
        & (_max0(np.abs(yaw_rate)) <= limits.max_yaw_rate)
        & (_max0(np.abs(heading[1:] - heading[:-1]))
           <= limits.max_yaw_rate * dt + HEADING_TOLERANCE)
        & (_max0(fast_curvature) <= limits.max_curvature)
    )  # fmt: skip
    return _Children(values, is_feasible)


def _max0(values: np.ndarray) -> np.ndarray:
    """Maximum over the first (time) axis (the ufunc directly: less call overhead)."""
    return np.maximum.reduce(values, axis=0)


def _time_derivative(values: np.ndarray, dt: float) -> np.ndarray:
    """Finite-difference derivative along the first (time) axis: central inside, one-sided at
    the ends."""
    out = np.empty_like(values)
    out[1:-1] = (values[2:] - values[:-2]) / (2.0 * dt)
    out[0] = (values[1] - values[0]) / dt
    out[-1] = (values[-1] - values[-2]) / dt
    return out


def _select_random(
    is_feasible: np.ndarray, max_children: int, rng: np.random.Generator, is_first: np.ndarray
) -> np.ndarray:
    """`(P, C)` mask: the feasible candidates `is_first` `(C,)` marks (the straight ones and the
    route children) plus feasible others drawn at random."""
    keys = rng.random(is_feasible.shape)
    keys[:, is_first] = -1.0
    keys[~is_feasible] = 2.0
    count = min(max_children, keys.shape[1])
    order = np.argpartition(keys, count - 1, axis=1)[:, :count]
    rows = np.arange(len(keys))[:, None]
    keep = np.zeros(is_feasible.shape, bool)
    keep[rows, order] = keys[rows, order] < 1.5
    return keep


def _select_spread(
    end: np.ndarray, is_feasible: np.ndarray, max_children: int, is_first: np.ndarray
) -> np.ndarray:
    """`(P, C)` mask: the feasible candidates `is_first` `(C,)` marks plus a greedy
    farthest-point choice of feasible others on terminal `(x, y, v)`; `end`: `(P, C, 3)`
    terminal `[x, y, v]`."""
    fx, fy = end[..., 0], end[..., 1]
    fv = SPREAD_SPEED_WEIGHT * end[..., 2]
    rows = np.arange(len(end))

    def squared_distance(pick: np.ndarray) -> np.ndarray:  # (P,) -> (P, C)
        px, py, pv = fx[rows, pick, None], fy[rows, pick, None], fv[rows, pick, None]
        return (fx - px) ** 2 + (fy - py) ** 2 + (fv - pv) ** 2

    keep = np.zeros(is_feasible.shape, bool)
    keep[:, is_first] = is_feasible[:, is_first]
    dist = np.full(is_feasible.shape, np.inf)
    for j in np.flatnonzero(is_first):
        d = squared_distance(np.full(len(end), j))
        dist = np.where(keep[:, j, None], np.minimum(dist, d), dist)
    for _ in range(max_children):
        score = np.where(is_feasible & ~keep, dist, -1.0)
        pick = np.argmax(score, axis=1)
        has_pick = (score[rows, pick] >= 0.0) & (keep.sum(axis=1) < max_children)
        if not has_pick.any():
            break
        keep[rows[has_pick], pick[has_pick]] = True
        dist = np.where(has_pick[:, None], np.minimum(dist, squared_distance(pick)), dist)
    return keep
