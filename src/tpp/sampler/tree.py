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

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from tpp.config import SamplerConfig
from tpp.dynamics import HEADING_SPEED
from tpp.errors import SceneError
from tpp.maps.polyline import (
    MIN_SEGMENT_LENGTH,
    arc_length,
    dedupe,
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
_X, _Y, _V, _YAW = (int(column) for column in State)  # `State`, as plain ints (see `_Q`)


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
    limits = config.limits
    draws = _Draws(config.seed)
    parents = root[None]
    parent_accel = np.array([min(max(accel, -limits.max_decel), limits.max_accel)], dtype=float)
    route_path = RoutePath.near(route, root, config)
    stages = []
    start_step = 0  # stage k starts after the earlier stages' steps
    for tables, max_children in _stage_tables(config):
        stage = _sample_stage(
            parents,
            start_step * config.dt,
            max_children,
            config,
            tables,
            lane_map,
            route,
            draws,
            parent_accel,
            route_path,
        )
        stages.append(stage)
        parents, parent_accel = stage.states[:, -1], stage.accel[:, -1]
        start_step += tables.num_steps
    return EgoTree(root=root, stages=tuple(stages), dt=config.dt)


def sample_scene_tree(scene, config: SamplerConfig) -> EgoTree:
    """`sample_tree` from `scene.ego` with `scene.lane_map` and `scene.route`."""
    return sample_tree(scene, config, scene.lane_map, scene.route)


def _check_root(root: np.ndarray) -> None:
    if root.shape != (len(State),):
        raise SceneError(f"root state must have shape (4,) [x, y, v, yaw], got {root.shape}")
    if np.isfinite(root).all() and root[State.V] >= 0:
        return
    for column in State:
        if not np.isfinite(root[column]):
            raise SceneError(f"root state {column.name.lower()} must be finite, got {root[column]}")
    raise SceneError(f"root state v (speed) must be >= 0 (no reversing), got {root[State.V]}")


_STREAM_LENGTH = 1 << 14  # uniform draws made once per seed (`_Draws`)


class _Draws:
    """The uniform draws of `np.random.default_rng(seed).random`, handed out in order: the same
    numbers as successive `random(shape)` calls of one generator (each double takes one draw of
    its stream), read from the first `_STREAM_LENGTH` of the seed's stream, made once."""

    def __init__(self, seed) -> None:
        self.seed = seed
        self.used = 0

    def next(self, shape: tuple[int, int]) -> np.ndarray:
        """The next `shape[0] * shape[1]` draws as `shape` (read-only)."""
        start, count = self.used, shape[0] * shape[1]
        self.used += count
        if isinstance(self.seed, int) and start + count <= _STREAM_LENGTH:
            return _stream(self.seed)[start : start + count].reshape(shape)
        return np.random.default_rng(self.seed).random(start + count)[start:].reshape(shape)


@lru_cache(maxsize=8)
def _stream(seed: int) -> np.ndarray:
    stream = np.random.default_rng(seed).random(_STREAM_LENGTH)
    stream.setflags(write=False)
    return stream


@dataclass(frozen=True)
class _Tables:
    """Arrays that depend on the configuration and the stage's length only. K = the stage's
    steps + 1."""

    num_steps: int
    dt: float  # [s]
    duration: float  # [s]
    t: np.ndarray  # (K,) times within a stage
    basis: np.ndarray  # (3K, 3): response of position|velocity|accel to [p1 - p0, v0, v1]
    return_basis: np.ndarray  # (2, 2, K, 1): offset|rate of a route child's offset to [d0, d0']
    route_accel: np.ndarray  # (F,) `SamplerConfig.route_accels`
    route_accel_change: np.ndarray  # (K - 1, 1, 1) [m/s^2] ROUTE_JERK's change by each step
    straight_decel: np.ndarray  # (2,) [m/s^2] the straight children's: 0 and `max_decel`
    straight_half_decel: np.ndarray  # (2,) half of it
    grid_accel: np.ndarray  # (G,) grid acceleration of each grid terminal
    grid_yaw_rate: np.ndarray  # (G,)
    grid_speed_change: np.ndarray  # (G,) [m/s] grid_accel * duration
    grid_yaw_change: np.ndarray  # (G,) [rad] grid_yaw_rate * duration
    grid_sin_yaw_change: np.ndarray  # (G,)
    step_speed_gain: np.ndarray  # (A, n): accel * i * dt, i = 0..n-1 (start speed of each step)
    step_cos_sin: np.ndarray  # (n, 2W): [cos | sin](yaw_rate * i * dt) * dt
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


def _stage_tables(config: SamplerConfig) -> tuple[tuple[_Tables, int], ...]:
    """Each stage's tables and children kept per node."""
    try:
        return _cached_stage_tables(config)
    except TypeError:
        return _cached_stage_tables.__wrapped__(config)


@lru_cache(maxsize=16)
def _cached_stage_tables(config: SamplerConfig) -> tuple[tuple[_Tables, int], ...]:
    return tuple(
        (_tables(config, num_steps), max_children)
        for num_steps, max_children in zip(config.stage_steps, config.stage_max_children)
    )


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
    decel = np.array([0.0, config.limits.max_decel])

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
        num_steps=num_steps,
        dt=dt,
        duration=duration,
        t=t,
        basis=basis,
        return_basis=hermite_basis(ROUTE_RETURN_TIME, t)[:2, :2, :, None].copy(),
        route_accel=np.asarray(config.route_accels, dtype=float),
        route_accel_change=ROUTE_JERK * dt * np.arange(1, num_steps + 1)[:, None, None],
        straight_decel=decel,
        straight_half_decel=0.5 * decel,
        grid_accel=grid_accel,
        grid_yaw_rate=grid_yaw_rate,
        grid_speed_change=grid_accel * duration,
        grid_yaw_change=grid_yaw_rate * duration,
        grid_sin_yaw_change=np.sin(grid_yaw_rate * duration),
        step_speed_gain=accels[:, None] * steps,
        step_cos_sin=np.concatenate(
            [np.cos(steps[:, None] * yaw_rates) * dt, np.sin(steps[:, None] * yaw_rates) * dt],
            axis=1,
        ),
        is_grid_candidate=~((grid_accel == 0.0) & (grid_yaw_rate == 0.0)),
        lane_kind=np.concatenate(kind),
        lane_delta=np.concatenate(delta),
        lane_offset=np.concatenate(offset),
    )


@dataclass(frozen=True)
class _Layout:
    """Where a stage's candidates sit: `columns` `(P, C)` the column of each parent's candidate
    in the stage's `(_Q.COUNT, K, 2P + P * S + P * F)` array of candidate quantities (the
    straight children, then the splines, then the route children, parent-major in each), and
    `is_first` `(C,)` the candidates kept before any other (the straight and the route ones)."""

    columns: np.ndarray
    is_first: np.ndarray


@lru_cache(maxsize=64)
def _layout(num_parents: int, num_spline: int, num_route: int) -> _Layout:
    num_first = NUM_STRAIGHT * num_parents
    columns = np.concatenate(
        [
            np.arange(num_first).reshape(num_parents, NUM_STRAIGHT),
            num_first + np.arange(num_parents * num_spline).reshape(num_parents, num_spline),
            num_first
            + num_parents * num_spline
            + np.arange(num_parents * num_route).reshape(num_parents, num_route),
        ],
        axis=1,
    )
    is_first = np.zeros(NUM_STRAIGHT + num_spline + num_route, bool)
    is_first[:NUM_STRAIGHT] = is_first[NUM_STRAIGHT + num_spline :] = True
    columns.setflags(write=False)
    is_first.setflags(write=False)
    return _Layout(columns, is_first)


def _sample_stage(
    parents: np.ndarray,
    start_time: float,
    max_children: int,
    config: SamplerConfig,
    tables: _Tables,
    lane_map,
    route: np.ndarray | None,
    draws: _Draws,
    parent_accel: np.ndarray,
    route_path: RoutePath | None,
) -> EgoStage:
    """Children of all `parents` `(P, 4)` at once, at most `max_children` each, over the stage of
    `tables` that starts `start_time` [s] after the planning time. `parent_accel` `(P,)`
    [m/s^2]: each parent's, at which its route children start; `route_path`: the route they
    follow (None: no route children).

    Candidates are handled in each parent's frame (origin at its position, x along its heading):
    `along`, `side` positions, heading relative to the parent's. Each family fills its own array
    of quantities `(_Q.COUNT, K, candidates)`; joined, the splines' and the route children's
    limits are checked in one pass and the children are gathered from it in one take.
    """
    limits = config.limits
    num_parents, num_t = len(parents), len(tables.t)
    frame = np.empty((6, num_parents))  # x, y, v, yaw, cos(yaw), sin(yaw) of each parent
    frame[:4] = parents.T
    _, _, v0, yaw0, cos0, sin0 = frame
    np.cos(yaw0, out=cos0)
    np.sin(yaw0, out=sin0)
    num_grid = len(tables.grid_accel)
    num_spline = num_grid + (len(tables.lane_kind) if lane_map is not None else 0)
    num_route = len(tables.route_accel)
    # columns of `values`: straight (P * 2), splines (P * S), route children (P * F)
    first_spline = NUM_STRAIGHT * num_parents
    first_route = first_spline + num_parents * num_spline
    # each family into its own contiguous array (strided writes cost more than one copy)
    straight = np.empty((_Q.COUNT, num_t, first_spline))
    _straight(parents, tables, straight)

    # the spline terminals (x, y, v, yaw), screened before fitting (a spline ends exactly there)
    terminals = np.empty((4, num_parents, num_spline))
    is_candidate = np.empty((num_parents, num_spline), bool)
    _grid_terminals(parents, cos0, sin0, tables, terminals[:, :, :num_grid])
    is_candidate[:, :num_grid] = tables.is_grid_candidate
    if lane_map is not None:
        is_valid = _lane_terminals(
            parents, config, tables, lane_map, route, terminals[:, :, num_grid:]
        )
        is_candidate[:, num_grid:] = is_valid
        if np.count_nonzero(is_valid) < is_valid.size:  # (fitted, then dropped: keep it finite)
            np.copyto(
                terminals[:, :, num_grid:], 0.0, where=~np.isfinite(terminals[:, :, num_grid:])
            )
    # boundary values of the splines in the parent's frame: [p1 - p0, v0, v1] x [along, side]
    boundary = np.empty((3, 2, num_parents, num_spline))
    delta = terminals[_X : _Y + 1] - frame[:2, :, None]  # (2, P, S) [dx, dy]
    rotation = frame[4:6, :, None]  # (2, P, 1) [cos, sin]
    product = rotation * delta  # [cos dx, sin dy]
    along = np.add(product[0], product[1], out=boundary[0, 0])  # (P, S)
    product = np.multiply(rotation, delta[::-1], out=product)  # [cos dy, sin dx]
    side = np.subtract(product[0], product[1], out=boundary[0, 1])
    boundary[1, 0] = v0[:, None]
    boundary[1, 1] = 0.0
    v1 = terminals[_V]
    delta_yaw = terminals[_YAW] - yaw0[:, None]
    np.multiply(v1, np.cos(delta_yaw), out=boundary[2, 0])
    np.multiply(v1, np.sin(delta_yaw), out=boundary[2, 1])
    straight_end = straight[_Q.ALONG : _Q.SPEED + 1 : 2, -1].reshape(2, -1, 2, 1)
    is_apart = (  # (P, NUM_STRAIGHT, S) from each straight child's end [along, speed]
        (np.abs(along[:, None] - straight_end[0]) >= DUPLICATE_DISTANCE)
        | (np.abs(side) >= DUPLICATE_DISTANCE)[:, None]
        | (np.abs(v1[:, None] - straight_end[1]) >= DUPLICATE_DISTANCE)
    )
    is_candidate &= v1 <= limits.max_speed
    is_candidate &= is_apart[:, 0]
    is_candidate &= is_apart[:, 1]
    splines = np.empty((_Q.COUNT, num_t, first_route - first_spline))
    spline_ok = _splines(boundary, yaw0, config, tables, splines)

    route_block = np.empty((_Q.COUNT, num_t, num_parents * num_route))
    if route_path is not None and num_route:
        is_near = route_children(frame, parent_accel, route_path, config, tables, route_block)
    else:
        route_block[:] = 0.0
        is_near = np.zeros(num_parents, bool)

    num_candidates = NUM_STRAIGHT + num_spline + num_route
    values = np.concatenate([straight, splines, route_block], axis=2)  # (_Q.COUNT, K, columns)
    ok = _keeps_limits(values[:, :, first_spline:], config, tables.dt)
    is_feasible = np.empty((num_parents, num_candidates), bool)
    is_feasible[:, 0] = v0 <= limits.max_speed
    is_feasible[:, 1] = v0 > 0.0
    spline_feasible = is_feasible[:, NUM_STRAIGHT : NUM_STRAIGHT + num_spline]
    np.logical_and(
        ok[: num_parents * num_spline].reshape(num_parents, -1), is_candidate, out=spline_feasible
    )
    spline_feasible &= spline_ok.reshape(num_parents, -1)
    np.logical_and(
        ok[num_parents * num_spline :].reshape(num_parents, -1),
        is_near[:, None],
        out=is_feasible[:, NUM_STRAIGHT + num_spline :],
    )
    layout = _layout(num_parents, num_spline, num_route)
    if config.selection == "spread":
        end = values[_Q.ALONG : _Q.SPEED + 1, -1].take(layout.columns, axis=1)  # (3, P, C)
        keep = _select_spread(end, is_feasible, max_children, layout.is_first)
    else:
        keys = draws.next(is_feasible.shape)
        keep = _select_random(is_feasible, max_children, keys, layout.is_first)

    parent, candidate = np.nonzero(keep)
    columns = layout.columns[parent, candidate]
    picked = values.transpose(0, 2, 1)[:, columns]  # (_Q.COUNT, num_nodes, K)
    local_x, local_y = picked[_Q.ALONG], picked[_Q.SIDE]
    at = frame.take(parent, axis=1)[:, :, None]  # (6, num_nodes, 1)
    states = np.empty((len(parent), num_t, 4))
    head = at[0:2] + at[4:6] * local_x  # [x0 + cos x, y0 + sin x]
    turn = at[5:3:-1] * local_y  # [sin y, cos y]
    np.subtract(head[0], turn[0], out=states[..., _X])
    np.add(head[1], turn[1], out=states[..., _Y])
    states[..., _V : _YAW + 1] = picked[_Q.SPEED : _Q.HEADING + 1].transpose(1, 2, 0)
    states[:, 0] = parents.take(parent, axis=0)
    accel = picked[_Q.ACCEL]
    return EgoStage(
        parent=parent,
        states=states,
        accel=accel,
        yaw_rate=picked[_Q.YAW_RATE],
        curvature=picked[_Q.CURVATURE],
        lat_accel=picked[_Q.LAT_ACCEL],
        jerk=_time_derivative(accel, tables.dt, np.empty_like(accel)),
        times=start_time + tables.t,
    )


def grid_terminals(parents: np.ndarray, tables: _Tables) -> tuple[np.ndarray, np.ndarray]:
    """`(P, G, 4)` grid terminals and `(P, G)` whether each is a candidate.

    The end of `tpp.dynamics.rollout` under each constant (accel, yaw rate) of the grid, in closed
    form (the same forward Euler sums, batched as one matrix product).
    """
    yaw0 = parents[:, _YAW]
    terminals = np.empty((4, len(parents), len(tables.grid_accel)))
    _grid_terminals(parents, np.cos(yaw0), np.sin(yaw0), tables, terminals)
    is_candidate = np.broadcast_to(tables.is_grid_candidate, terminals.shape[1:])
    return np.moveaxis(terminals, 0, -1), is_candidate


def _grid_terminals(
    parents: np.ndarray, cos0: np.ndarray, sin0: np.ndarray, tables: _Tables, out: np.ndarray
) -> None:
    """The grid terminals into `out` `(4, P, G)` (x, y, v, yaw); `cos0`, `sin0` `(P,)` of the
    parents' headings."""
    x0, y0, v0, yaw0 = parents.T
    num_parents = len(parents)
    speed = np.maximum(v0[:, None, None] + tables.step_speed_gain, 0.0)  # (P, A, n)
    along_side = (speed @ tables.step_cos_sin).reshape(num_parents, len(speed[0]), 2, -1)
    along = along_side[:, :, 0].reshape(num_parents, -1)  # (P, G) in the parent's frame
    side = along_side[:, :, 1].reshape(num_parents, -1)
    cos0, sin0 = cos0[:, None], sin0[:, None]
    v1 = np.maximum(v0[:, None] + tables.grid_speed_change, 0.0, out=out[_V])
    # From (near) standstill the cubic starts moving along its second-order term, which points
    # along the heading when 3 (p1 - p0) - T v1 does: shift the terminal sideways (a few cm) so,
    # and the ego drives off along its heading instead of sideways.
    is_slow = (v0 < HEADING_SPEED)[:, None]
    if np.count_nonzero(is_slow):
        side = np.where(is_slow, tables.duration * v1 * tables.grid_sin_yaw_change / 3.0, side)
    out[_X] = x0[:, None] + cos0 * along - sin0 * side
    out[_Y] = y0[:, None] + sin0 * along + cos0 * side
    np.add(yaw0[:, None], tables.grid_yaw_change, out=out[_YAW])


def _lane_terminals(
    parents: np.ndarray,
    config: SamplerConfig,
    tables: _Tables,
    lane_map,
    route: np.ndarray | None,
    out: np.ndarray,
) -> np.ndarray:
    """Terminals on and beside lane centrelines into `out` `(4, P, L)` (x, y, v, yaw); returns
    `(P, L)` whether each is valid.

    Per parent: its lane at every offset and, with `use_neighbour_lanes`, the left and right
    neighbours at offset 0, each at every target speed, placed at the arc length that the mean of
    the start and target speeds covers over the stage.
    """
    yaw0 = parents[:, _YAW]
    proj = lane_map.project(parents[:, :2], yaw0)
    is_near = (proj.distance <= MAX_LANE_DISTANCE) & (np.abs(proj.heading_error) < np.pi / 2)
    lane = proj.lane * is_near  # 0 where no lane is near
    lanes = lane_map.neighbours.take(lane, axis=0).take(tables.lane_kind, axis=1)  # (P, L)
    is_valid = (lanes >= 0) & is_near[:, None]
    np.copyto(lanes, lane[:, None], where=~is_valid)
    speed0 = parents[:, _V, None]
    target = np.minimum(
        np.maximum(speed0 + tables.lane_delta, 0.0), config.limits.max_speed, out=out[_V]
    )
    arc = proj.s[:, None] + 0.5 * (speed0 + target) * tables.duration
    lanes, arc = _follow_successors(lane_map, lanes, arc, route)
    out[_X], out[_Y], heading = lane_map.pose_xy(lanes, arc, tables.lane_offset)
    # the terminal heading within pi of the parent's, so that the yaw stays continuous
    yaw0 = yaw0[:, None]
    np.subtract(yaw0 + _mod_2pi(heading - yaw0 + np.pi), np.pi, out=out[_YAW])
    return is_valid & np.isfinite(out).all(axis=0)


def _mod_2pi(angle: np.ndarray) -> np.ndarray:
    """`angle % (2 * np.pi)` (the same numbers but the sign of a zero), by the faster `np.fmod`;
    `_mod_2pi(a + np.pi) - np.pi` is `tpp.geometry.wrap_angle(a)`."""
    turns = np.fmod(angle, 2 * np.pi)
    np.add(turns, 2 * np.pi, out=turns, where=turns < 0.0)
    return turns


def _follow_successors(
    lane_map, lane: np.ndarray, s: np.ndarray, route: np.ndarray | None, max_hops: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Arc lengths past a lane's end moved onto its successor, lane after lane: at a fork the
    one along `route` (`route_successor`), without a route the straightest."""
    lengths = np.asarray(lane_map.lengths)
    is_past = s > lengths.take(lane)
    if not np.count_nonzero(is_past):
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


class _Q:
    """The quantities of candidate children: the first axis of a stage's candidate array
    `(_Q.COUNT, K, num_candidates)`, time-major. Plain ints, not an `IntEnum`: they index arrays
    at every step, where an enum member costs a lookup and a conversion each time."""

    ALONG = 0  # [m] position in the parent's frame
    SIDE = 1  # [m]
    SPEED = 2  # [m/s]
    HEADING = 3  # [rad] absolute
    ACCEL = 4  # [m/s^2]
    YAW_RATE = 5  # [rad/s]
    CURVATURE = 6  # [1/m]
    LAT_ACCEL = 7  # [m/s^2]
    COUNT = 8


_UNIT_X = np.array([[1.0], [0.0]])  # (2, 1) the start heading in the parent's frame


def _splines(
    boundary: np.ndarray,
    yaw0: np.ndarray,
    config: SamplerConfig,
    tables: _Tables,
    out: np.ndarray,
) -> np.ndarray:
    """Cubic X(t), Y(t) in each parent's frame, from the origin along x to each terminal:
    `boundary` `(3, 2, P, S)` the values `[p1 - p0, v0, v1] x [along, side]`; `yaw0` `(P,)` the
    parents' headings. Writes the quantities into `out` `(_Q.COUNT, K, P * S)` and returns
    `(P * S,)` whether each keeps the limits only splines can break (acceleration, braking, no
    reversing); `_keeps_limits` checks the others."""
    limits = config.limits
    num_t = len(tables.t)
    num = boundary[0, 0].size
    raw = tables.basis @ boundary.reshape(3, 2 * num)  # (3K, 2N): [position|velocity|accel]
    out[_Q.ALONG : _Q.SIDE + 1] = raw[:num_t].reshape(num_t, 2, num).transpose(1, 0, 2)
    velocity = raw[num_t : 2 * num_t].reshape(num_t, 2, num)  # (K, [x, y], N)
    acceleration = raw[2 * num_t :].reshape(num_t, 2, num)
    vx, vy = velocity[:, 0], velocity[:, 1]
    ax, ay = acceleration[:, 0], acceleration[:, 1]

    square = velocity * velocity
    speed = np.sqrt(np.add(square[:, 0], square[:, 1], out=out[_Q.SPEED]), out=out[_Q.SPEED])
    is_slow = speed < HEADING_SPEED
    inv_speed = 1.0 / np.maximum(speed, HEADING_SPEED)
    # unit heading: the direction of motion where moving, else held from the last moving sample
    # (or the start heading)
    unit = velocity * inv_speed[:, None]  # (K, 2, N)
    unit[0] = _UNIT_X
    any_slow = np.count_nonzero(is_slow) > 0
    if any_slow:
        last_moving = np.where(is_slow, 0, _step_index(num_t))  # (K, N)
        np.maximum.accumulate(last_moving, axis=0, out=last_moving)
        last_moving *= 2 * num
        unit = unit.take(last_moving[:, None] + _column_index(num))  # flat (K, 2, N) indices
    heading = np.arctan2(unit[:, 1], unit[:, 0], out=out[_Q.HEADING])
    heading.reshape(num_t, len(yaw0), -1)[:] += yaw0[:, None]

    product = unit * acceleration
    accel = np.add(product[:, 0], product[:, 1], out=out[_Q.ACCEL])
    lat_accel = np.multiply(vx * ay - vy * ax, inv_speed, out=out[_Q.LAT_ACCEL])
    if any_slow:
        lat_accel[is_slow] = 0.0
    yaw_rate = np.multiply(lat_accel, inv_speed, out=out[_Q.YAW_RATE])
    curvature = np.multiply(yaw_rate, inv_speed, out=out[_Q.CURVATURE])
    curvature[speed < CURVATURE_SPEED] = 0.0
    is_feasible = (_max0(accel) <= limits.max_accel) & (
        np.minimum.reduce(accel, axis=0) >= -limits.max_decel
    )
    if any_slow:  # (a moving spline's velocity lies along its heading)
        product = velocity * unit
        along_heading = np.add(product[:, 0], product[:, 1], out=product[:, 0])
        is_feasible &= np.minimum.reduce(along_heading, axis=0) >= -REVERSE_TOLERANCE
    return is_feasible


@lru_cache(maxsize=64)
def _column_index(num: int) -> np.ndarray:
    """`(2, N)` 0..2N-1: the flat offsets of a `(K, 2, N)` array's columns within a row."""
    index = np.arange(2 * num).reshape(2, num)
    index.setflags(write=False)
    return index


@lru_cache(maxsize=16)
def _step_index(num_t: int) -> np.ndarray:
    """`(K, 1)` 0..K-1."""
    index = np.arange(num_t)[:, None]
    index.setflags(write=False)
    return index


def _straight(parents: np.ndarray, tables: _Tables, out: np.ndarray) -> None:
    """Candidates 0 (constant velocity) and 1 (brake at `max_decel` to a stop, then stand),
    straight along each parent's heading, in closed form, into `out` `(_Q.COUNT, K, P * 2)`,
    parent-major."""
    v0, yaw0 = parents[:, _V, None], parents[:, _YAW, None]  # (P, 1)
    decel = tables.straight_decel
    stop_time = np.empty((len(parents), 2))
    stop_time[:, 0] = np.inf
    np.divide(v0[:, 0], decel[1], out=stop_time[:, 1])
    t = tables.t[:, None, None]
    tt = np.minimum(t, stop_time)  # (K, P, 2)
    values = out.reshape(_Q.COUNT, *tt.shape)
    np.multiply(v0 - tables.straight_half_decel * tt, tt, out=values[_Q.ALONG])
    np.maximum(v0 - decel * tt, 0.0, out=values[_Q.SPEED])
    values[_Q.HEADING] = yaw0
    values[_Q.ACCEL] = np.where(t < stop_time, -decel, 0.0)
    values[_Q.SIDE] = 0.0  # the side and the turning quantities stay 0
    values[_Q.YAW_RATE :] = 0.0


def _keeps_limits(values: np.ndarray, config: SamplerConfig, dt: float) -> np.ndarray:
    """`(N,)` whether each candidate of `values` `(_Q.COUNT, K, N)` keeps the speed, lateral
    acceleration, yaw rate, heading change and (above `CURVATURE_CHECK_SPEED`) curvature
    limits: the check splines and route children share."""
    limits = config.limits
    speed, heading = values[_Q.SPEED], values[_Q.HEADING]
    # (3, K, N) |yaw rate|, |curvature|, |lateral acceleration| and their peaks over time
    magnitude = np.abs(values[_Q.YAW_RATE : _Q.LAT_ACCEL + 1])
    peak = np.maximum.reduce(magnitude, axis=1)
    is_feasible = (
        (_max0(speed) <= limits.max_speed)
        & (peak[2] <= limits.max_lat_accel)
        & (peak[0] <= limits.max_yaw_rate)
        & (_max0(np.abs(heading[1:] - heading[:-1]))
           <= limits.max_yaw_rate * dt + HEADING_TOLERANCE)
    )  # fmt: skip
    if np.count_nonzero(speed <= CURVATURE_CHECK_SPEED):
        fast_curvature = np.where(speed > CURVATURE_CHECK_SPEED, magnitude[1], 0.0)
        is_feasible &= _max0(fast_curvature) <= limits.max_curvature
    else:
        is_feasible &= peak[1] <= limits.max_curvature
    return is_feasible


@dataclass(frozen=True)
class RoutePath:
    """The stretch of the route a tree's route children follow, resampled every
    `ROUTE_SPACING`, with its unit tangent at each point smoothed over `ROUTE_TANGENT_SPAN` (the
    chord that far around the point): `segments` `(_SEGMENT.COUNT, N - 1)` what a pose or a
    projection reads of each of its segments, `knots` `(N - 2,)` [m] the arc lengths of its inner
    points."""

    segments: np.ndarray
    knots: np.ndarray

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
        # (a stretch of a deduplicated polyline is deduplicated, and has two points or more)
        points = resample(stretch_near(route, root[None, :2], reach), ROUTE_SPACING)
        num = len(points)
        segments = np.empty((_SEGMENT.COUNT, num - 1))
        x, y = points[:, 0], points[:, 1]
        step_x = np.subtract(x[1:], x[:-1], out=segments[_SEGMENT.DX])
        step_y = np.subtract(y[1:], y[:-1], out=segments[_SEGMENT.DY])
        step = np.sqrt(step_x * step_x + step_y * step_y)
        s = np.empty(num)  # arc length, as `tpp.maps.polyline.arc_length`
        s[0] = 0.0
        np.add.accumulate(step, out=s[1:])
        np.maximum(step, MIN_SEGMENT_LENGTH, out=segments[_SEGMENT.SPAN])
        segments[_SEGMENT.X], segments[_SEGMENT.Y], segments[_SEGMENT.S] = x[:-1], y[:-1], s[:-1]
        length = np.subtract(s[1:], s[:-1], out=segments[_SEGMENT.LENGTH])
        knots = s[1:-1]
        # the chord over ROUTE_TANGENT_SPAN around each point, its ends placed as
        # `tpp.maps.polyline.interpolate` places them
        half = ROUTE_TANGENT_SPAN / 2
        around = np.concatenate([s + half, s - half])  # (2N,)
        seg = knots.searchsorted(around, side="right")
        at = segments[: _SEGMENT.S + 1].take(seg, axis=1)
        fraction = (around - at[_SEGMENT.S]) / np.maximum(length, MIN_SEGMENT_LENGTH).take(seg)
        end_x = at[_SEGMENT.X] + fraction * at[_SEGMENT.DX]
        end_y = at[_SEGMENT.Y] + fraction * at[_SEGMENT.DY]
        chord_x, chord_y = end_x[:num] - end_x[num:], end_y[:num] - end_y[num:]
        size = np.sqrt(chord_x * chord_x + chord_y * chord_y)
        unit_x, unit_y = chord_x / size, chord_y / size
        segments[_SEGMENT.UX], segments[_SEGMENT.UY] = unit_x[:-1], unit_y[:-1]
        np.subtract(unit_x[1:], unit_x[:-1], out=segments[_SEGMENT.DUX])
        np.subtract(unit_y[1:], unit_y[:-1], out=segments[_SEGMENT.DUY])
        return RoutePath(segments, knots)

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position `(2, ...)` [m] on the path and smoothed tangent heading `(...)` [rad] at
        arc lengths `s` `(...)` [m] (extrapolated straight past either end)."""
        at = self.segments.take(self.knots.searchsorted(s, side="right"), axis=1)
        fraction = (s - at[_SEGMENT.S]) / at[_SEGMENT.LENGTH]
        xy = at[_SEGMENT.X : _SEGMENT.Y + 1] + fraction * at[_SEGMENT.DX : _SEGMENT.DY + 1]
        inside = np.minimum(np.maximum(fraction, 0.0), 1.0)
        direction = at[_SEGMENT.UX : _SEGMENT.UY + 1] + inside * at[_SEGMENT.DUX : _SEGMENT.DUY + 1]
        return xy, np.arctan2(direction[1], direction[0])

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length `(P,)` [m] of the closest point of the path to each point `xy` `(P, 2)`
        and the signed distance `(P,)` [m] to that segment's line, left positive (as
        `tpp.maps.polyline.project`)."""
        segments = self.segments
        step_x, step_y, span = segments[_SEGMENT.DX], segments[_SEGMENT.DY], segments[_SEGMENT.SPAN]
        rel_x = xy[:, 0, None] - segments[_SEGMENT.X]  # (P, N - 1)
        rel_y = xy[:, 1, None] - segments[_SEGMENT.Y]
        along = (rel_x * step_x + rel_y * step_y) / span
        t = np.minimum(np.maximum(along / span, 0.0), 1.0)
        distance = np.hypot(rel_x - t * step_x, rel_y - t * step_y)
        best = distance.argmin(axis=1)
        flat = best + np.arange(0, t.size, t.shape[1])
        at = segments.take(best, axis=1)  # (_SEGMENT.COUNT, P)
        rel_x, rel_y = rel_x.take(flat), rel_y.take(flat)
        lateral = (at[_SEGMENT.DX] * rel_y - at[_SEGMENT.DY] * rel_x) / at[_SEGMENT.SPAN]
        return at[_SEGMENT.S] + t.take(flat) * at[_SEGMENT.LENGTH], lateral


class _SEGMENT:
    """The rows of `RoutePath.segments`: a segment's start point `X`, `Y` and the step `DX`, `DY`
    to its end [m], its start `S` along the path and `LENGTH` there [m], `SPAN` [m] its straight
    length (at least `MIN_SEGMENT_LENGTH`, as `tpp.maps.polyline.segment_projection` takes it),
    the unit tangent `UX`, `UY` at its start and the change `DUX`, `DUY` to its end. Plain ints, as
    `_Q`."""

    X = 0
    Y = 1
    DX = 2
    DY = 3
    S = 4
    LENGTH = 5
    SPAN = 6
    UX = 7
    UY = 8
    DUX = 9
    DUY = 10
    COUNT = 11


def route_children(
    frame: np.ndarray,
    parent_accel: np.ndarray,
    path: RoutePath,
    config: SamplerConfig,
    tables: _Tables,
    out: np.ndarray,
) -> np.ndarray:
    """Candidates that drive along the route (`path`), in closed form: from each parent, the
    acceleration moves from the parent's (`parent_accel` `(P,)` [m/s^2]) to each of
    `config.route_accels` at `ROUTE_JERK`; the drive follows the route's centreline at the
    distance that speed covers (forward Euler, as `tpp.dynamics.rollout`), beside it by an
    offset that returns from the parent's to 0 over `ROUTE_RETURN_TIME` along a cubic that starts
    at the parent's heading; the heading is the route's tangent (over `ROUTE_TANGENT_SPAN`) plus
    the offset's turn. `frame` `(6, P)`: each parent's x, y [m], v [m/s], yaw [rad] and the cos
    and sin of its yaw. Writes the quantities into `out` `(_Q.COUNT, K, P * F)`, parent-major, and returns `(P,)` whether each parent is within
    `MAX_LANE_DISTANCE` of the route heading along it (its route children are feasible where
    they also keep the limits, `_keeps_limits`)."""
    targets = tables.route_accel  # (F,)
    num_parents, num_route = frame.shape[1], len(targets)
    num_t = len(tables.t)
    limits, dt = config.limits, tables.dt
    v0, yaw0 = frame[_V], frame[_YAW]
    s0, offset0 = path.project(frame[:2].T)
    values = out.reshape(_Q.COUNT, num_t, num_parents, num_route)  # (.., K, P, F)
    # the acceleration over each step, moving to its target at ROUTE_JERK from the start's
    gap = parent_accel[:, None] - targets  # (P, F)
    change = np.maximum(np.abs(gap) - tables.route_accel_change, 0.0)
    accel = np.minimum(
        np.maximum(targets + np.sign(gap) * change, -limits.max_decel), limits.max_accel
    )  # (K - 1, P, F)
    speed = values[_Q.SPEED]
    speed[0] = v0[:, None]
    accel *= dt
    np.maximum(np.add(np.add.accumulate(accel, out=accel), speed[0], out=accel), 0.0, out=speed[1:])
    travelled = np.empty(speed.shape)
    travelled[0] = 0.0
    np.add.accumulate(np.multiply(speed[:-1], dt, out=travelled[1:]), out=travelled[1:])
    travelled += s0[:, None]
    centre, tangent = path.pose(travelled)  # (2, K, P, F), (K, P, F)
    error0 = _mod_2pi(yaw0 - tangent[0, :, 0] + np.pi) - np.pi  # (wrapped; the pose at s0)
    is_near = (np.abs(offset0) <= MAX_LANE_DISTANCE) & (np.abs(error0) < np.pi / 2)
    # the offset's cubic: from (offset0, its rate at the parent's heading) to (0, 0), per parent
    rate0 = v0 * np.tan(np.minimum(np.maximum(error0, -1.4), 1.4))
    basis = tables.return_basis[:, :, :, 0]  # (2 [offset, rate], 2, K)
    offset, offset_rate = (offset0 * basis[:, 0, :, None] + rate0 * basis[:, 1, :, None])[..., None]
    start_yaw = yaw0[:, None]
    turn = np.arctan2(offset_rate, np.maximum(speed, HEADING_SPEED))
    heading = values[_Q.HEADING]
    turn += tangent
    turn -= start_yaw
    turn += np.pi
    relative = _mod_2pi(turn)  # wrapped as `wrap_angle`: to [-pi, pi) after the next line
    relative -= np.pi
    np.add(start_yaw, relative, out=heading)
    heading[0] = start_yaw
    normal = np.empty(centre.shape)  # the route's left normal [-sin, cos] at the tangent
    np.negative(np.sin(tangent, out=normal[0]), out=normal[0])
    np.cos(tangent, out=normal[1])
    delta = centre + offset * normal - frame[:2, None, :, None]  # [dx, dy] from the parent
    rotation = frame[4:6, None, :, None]  # [cos, sin] of the parent's heading
    product = rotation * delta  # [cos dx, sin dy]
    np.add(product[0], product[1], out=values[_Q.ALONG])
    np.multiply(rotation, delta[::-1], out=product)  # [cos dy, sin dx]
    np.subtract(product[0], product[1], out=values[_Q.SIDE])
    # acceleration and yaw rate: the time derivatives of speed and heading, at once
    _time_derivative(out[_Q.SPEED : _Q.HEADING + 1], dt, out[_Q.ACCEL : _Q.YAW_RATE + 1])
    speed, yaw_rate = out[_Q.SPEED], out[_Q.YAW_RATE]
    np.multiply(speed, yaw_rate, out=out[_Q.LAT_ACCEL])
    curvature = np.divide(yaw_rate, np.maximum(speed, 1e-9), out=out[_Q.CURVATURE])
    curvature[speed < CURVATURE_SPEED] = 0.0
    return is_near


def _max0(values: np.ndarray) -> np.ndarray:
    """Maximum over the first (time) axis (the ufunc directly: less call overhead)."""
    return np.maximum.reduce(values, axis=0)


def _time_derivative(values: np.ndarray, dt: float, out: np.ndarray) -> np.ndarray:
    """`out`: the finite-difference derivative of `values` along axis 1 (time): central inside,
    one-sided at the ends."""
    inner = np.subtract(values[:, 2:], values[:, :-2], out=out[:, 1:-1])
    inner /= 2.0 * dt
    first = np.subtract(values[:, 1], values[:, 0], out=out[:, 0])
    first /= dt
    last = np.subtract(values[:, -1], values[:, -2], out=out[:, -1])
    last /= dt
    return out


def _select_random(
    is_feasible: np.ndarray, max_children: int, draws: np.ndarray, is_first: np.ndarray
) -> np.ndarray:
    """`(P, C)` mask: the feasible candidates `is_first` `(C,)` marks (the straight ones and the
    route children) plus feasible others drawn at random (`draws` `(P, C)` uniform in [0, 1))."""
    keys = np.where(is_first, -1.0, draws)
    keys[~is_feasible] = 2.0
    count = min(max_children, keys.shape[1])
    order = np.argpartition(keys, count - 1, axis=1)[:, :count]
    flat = order + np.arange(0, keys.size, keys.shape[1])[:, None]
    keep = np.zeros(is_feasible.shape, bool)
    keep.put(flat, keys.take(flat) < 1.5)
    return keep


def _select_spread(
    end: np.ndarray, is_feasible: np.ndarray, max_children: int, is_first: np.ndarray
) -> np.ndarray:
    """`(P, C)` mask: the feasible candidates `is_first` `(C,)` marks plus a greedy
    farthest-point choice of feasible others on terminal `(x, y, v)`; `end`: `(3, P, C)`
    terminal `[x, y, v]`."""
    fx, fy = end[0], end[1]
    fv = SPREAD_SPEED_WEIGHT * end[2]
    rows = np.arange(len(fx))

    def squared_distance(pick: np.ndarray) -> np.ndarray:  # (P,) -> (P, C)
        px, py, pv = fx[rows, pick, None], fy[rows, pick, None], fv[rows, pick, None]
        return (fx - px) ** 2 + (fy - py) ** 2 + (fv - pv) ** 2

    keep = np.zeros(is_feasible.shape, bool)
    keep[:, is_first] = is_feasible[:, is_first]
    dist = np.full(is_feasible.shape, np.inf)
    for j in np.flatnonzero(is_first):
        d = squared_distance(np.full(len(fx), j))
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
