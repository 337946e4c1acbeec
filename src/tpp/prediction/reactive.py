"""An ego-conditioned scenario tree without learning: agents follow their lanes under IDM.

Each agent gets two reference paths (routes) per `predict` call: its lane from its current
position on through successors (`LaneMap.path_from`), taking the straightest successor at every
fork (route 0) or the next straightest (route 1), or a straight line along its heading where
there is no map or no lane fits (pedestrians and static objects always). The path is
blended from the agent's exact position into the lane centreline and resampled at a uniform
spacing, so positions along paths are a vectorised lookup. Longitudinal motion is the Intelligent
Driver Model, integrated at the ego tree's `dt` for all (ego node, scenario node, agent) at once.
Leaders: the nearest other agent ahead on the path (chosen once from the current positions and
assumed to keep to the same path) and, in the yield mode, the ego.

Joint modes per stage (the first `num_modes` of these, all agents at once):
  0 `YIELD`: IDM with the ego as a leader when the ego node is on the agent's path ahead of it, or
     will enter it later in the same stage (then the entry point is the leader); an agent that
     decelerated harder than 2 m/s^2 over the last 0.3 s of its history keeps braking at least
     that hard for the first second (it may be braking for something the map does not show).
  1 `NO_YIELD`: IDM ignoring the ego.
  2 `DEVIATE`: ignoring the ego, every vehicle drifts laterally toward a neighbour lane (the side
     it is already moving to if that has one, else left if there is one, else right; without a
     map or lane, 3.5 m to the left), at most 0.1 m per metre travelled and 1 m/s; later stages
     keep drifting toward that target whatever their mode. Vehicles on a lane without neighbours
     stay in lane (the mode is then `NO_YIELD` for them). A vehicle with a fork ahead takes route 1
     instead (the other branch, from the stage on in which the mode is chosen, if it has not
     passed the fork; it then does not yield to the ego, which is located on route 0's paths).
     A vehicle whose lateral motion would take it out of its lane within 2 s is changing lanes:
     its path is the neighbour lane's in every mode, and its `DEVIATE` turns back.
  3 `HURRY`: ignoring the ego, IDM with a 20 % higher desired speed and a 30 % shorter headway.
     With `brake_mode` (the predictor "reactive-brake", four modes) mode 3 is `BRAKE` instead:
     ignoring the ego, every agent brakes at least at `PredictorConfig.brake_decel` for the whole
     stage (to a stop), as a car may for what the map does not show.
Probabilities depend on the ego node: with `tau` the smallest time gap [s], over the stage's rows,
from an agent (kept at its start speed) to the ego node where the ego is on the agent's path ahead
of it, `P(yield | yield or not) = 0.5 + 0.45 exp(-tau / 2 s)` (0.5 without interaction);
`DEVIATE` and `HURRY` get 0.1 each, `BRAKE` 0.2. Causal consistency holds by construction: stage
`k` reads only the ego node's own stage-`k` states and its parent scenario node's end state, itself
computed from the ancestors.
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass, fields
from enum import IntEnum

import numpy as np

from tpp.config import PredictorConfig
from tpp.dynamics import IDMParams, idm_accel
from tpp.maps.lanes import MAX_KEPT_PATHS
from tpp.maps.paths import AgentPaths, PathProjection
from tpp.prediction.base import (
    BRAKING_CARRY,
    PREDICTORS,
    braking_under_way,
    make_tree,
    neighbour_side,
    present_agents,
    stage_start,
    tile_mode_prob,
)
from tpp.types import (
    Agents,
    AgentType,
    EgoState,
    EgoTree,
    ScenarioStage,
    ScenarioTree,
    Scene,
    State,
)


class Mode(IntEnum):
    YIELD = 0
    NO_YIELD = 1
    DEVIATE = 2
    HURRY = 3


class Carry(IntEnum):
    """Columns of the per-(ego node, scenario node, agent) state carried between stages."""

    S = 0  # [m] arc length along the agent's path since the prediction time
    V = 1  # [m/s] speed
    D = 2  # [m] lateral offset from the path, left positive
    D_TARGET = 3  # [m] lateral offset the agent drifts toward
    ROUTE = 4  # which of the agent's routes it follows (0: the straightest at every fork)


PATH_SPACING = 1.0  # [m] resampled path vertex spacing
NUM_ROUTES = 2  # routes per agent: the straightest successor at every fork, and the next one
FORK_TOL = 0.3  # [m] routes this far apart have forked
PROJECTION_TOL = 1.0  # [m] a projection that moves more than this has not converged
AGENT_LATERAL_TOL = 1.5  # [m] another agent within this of a path is on it
EGO_LATERAL_MARGIN = 0.5  # [m] ego on a path: |lateral| < half widths + this
LANE_MATCH_DISTANCE = 1.5  # [m] beyond half the lane width an agent is off its lane
LANE_MATCH_HEADING = np.pi / 3  # [rad]
DEFAULT_LANE_WIDTH = 3.5  # [m]
LATERAL_SLOPE = 0.1  # [m/m] lateral drift per metre travelled at most
MAX_LATERAL_SPEED = 1.0  # [m/s] at the stage's start speed
LANE_CHANGE_LOOKAHEAD = 2.0  # [s] how far an agent's lateral motion is carried on
MIN_LANE_CHANGE_SPEED = 0.3  # [m/s] lateral speed below which no lane change is under way
DRIFT_SIDE_TOL = 0.3  # [m] an offset (after the lookahead) this far right makes DEVIATE go right
DEVIATE_PROB = 0.1
HURRY_PROB = 0.1
BRAKE_PROB = 0.2  # about one agent's chance of a hard braking over a 2 s horizon, set a priori
HURRY_SPEED_SCALE = 1.2
HURRY_HEADWAY_SCALE = 0.7
YIELD_TAU_SCALE = 2.0  # [s]
SPLIT_MIN_SAVED = 16  # `ReactivePredictor._solve` splits off at least this many agents or none


@dataclass(frozen=True)
class _Context:
    """Everything per agent `(A,)` that one `predict` call computes once."""

    paths: AgentPaths  # route 0 of every agent
    route_paths: AgentPaths  # every route: row `r * A + a` is agent `a`'s route `r`
    fork_s: np.ndarray  # [m] arc length where route 1 leaves route 0, inf where they agree
    desired_speed: np.ndarray  # [m/s]
    max_accel: np.ndarray  # [m/s^2], 0 for agents that do not move by themselves
    leader: np.ndarray  # index of the agent ahead on the path, -1 for none
    leader_s: np.ndarray  # [m] its arc length on this agent's path now
    leader_cos: np.ndarray  # cos of its heading relative to this agent's path
    leader_length: np.ndarray  # [m] half the two lengths
    lateral_target: np.ndarray  # [m] the DEVIATE mode's lateral offset
    ego_lateral_tol: np.ndarray  # [m]
    braking: np.ndarray  # [m/s^2] deceleration under way (negative), inf where none
    ego_length: np.ndarray  # [m] half the ego's and this agent's lengths


@dataclass(frozen=True)
class _EgoOnPaths:
    """Where the ego node is on each agent's path, at or after each of its stage rows.

    All arrays `(num_ego, A, T + 1)`: `is_on_path` whether the ego is on the path at that row and
    `row_s` its arc length there [m]; `is_entering` whether it is on the path at that row or later
    in the stage; `s` its arc length [m] and `v` its speed along the path [m/s] at that row (or at
    the row it first enters the path).
    """

    is_on_path: np.ndarray
    row_s: np.ndarray
    is_entering: np.ndarray
    s: np.ndarray
    v: np.ndarray


@dataclass(frozen=True)
class _Motion:
    """Some agents' motion over one stage of `J` jobs: arc length `s` [m], speed `v` [m/s],
    lateral offset `d` [m] and the heading offset of the lateral motion `yaw_offset` [rad], all
    `(T, J, D)` at the end of each step; `route` `(J, D)` the route each follows."""

    s: np.ndarray
    v: np.ndarray
    d: np.ndarray
    yaw_offset: np.ndarray
    route: np.ndarray


def _context_of(ctx: _Context, keep: np.ndarray) -> _Context:
    """The context of the agents `keep` (indices, in order) alone; every leader of theirs must
    be among them."""
    num_agents = len(ctx.leader)
    position = np.full(num_agents, -1)
    position[keep] = np.arange(len(keep))
    leader = ctx.leader[keep]
    per_agent = {
        f.name: getattr(ctx, f.name)[keep]
        for f in fields(ctx)
        if f.name not in ("paths", "route_paths", "leader")
    }
    route_rows = (np.arange(NUM_ROUTES)[:, None] * num_agents + keep).reshape(-1)
    return _Context(
        paths=ctx.paths.rows(keep),
        route_paths=ctx.route_paths.rows(route_rows),
        leader=np.where(leader >= 0, position[np.maximum(leader, 0)], -1),
        **per_agent,
    )


def _ego_of(ego: _EgoOnPaths, keep: np.ndarray) -> _EgoOnPaths:
    """`ego` against the paths of the agents `keep` alone."""
    return _EgoOnPaths(**{f.name: getattr(ego, f.name)[:, keep] for f in fields(ego)})


def _ego_dependent(leader: np.ndarray, ego: _EgoOnPaths | None) -> np.ndarray:
    """`(A,)` the agents whose motion can depend on the ego: those whose path some ego node
    enters, and whoever follows one of them (`leader` `(A,)`, -1 for none)."""
    if ego is None:
        return np.zeros(len(leader), dtype=bool)
    dependent = ego.is_entering.any(axis=(0, 2))
    has_leader = leader >= 0
    while True:
        grown = dependent | (has_leader & dependent[np.maximum(leader, 0)])
        if (grown == dependent).all():
            return dependent
        dependent = grown


def _with_leaders(leader: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """`(A,)` the agents `chosen` and every agent ahead of one of them along leader chains."""
    closed = chosen.copy()
    while True:
        grown = closed.copy()
        grown[leader[closed & (leader >= 0)]] = True
        if (grown == closed).all():
            return closed
        closed = grown


def _integrated_agents(
    ctx: _Context | None,
    egos: list[_EgoOnPaths | None],
    relevant: np.ndarray | None,
    num_agents: int,
) -> list[np.ndarray]:
    """Per stage, indices of the agents `predict` integrates so that every `relevant` one (bool
    `(A,)`, None: all) moves as it does among all: those, the agents whose end state a later
    stage's yield probability reads (the ego is on their path then), and the agents ahead of any
    of them along leader chains. A stage's agents are among the stage before's."""
    if relevant is None or ctx is None:
        return [np.arange(num_agents)] * len(egos)
    needed = np.asarray(relevant, dtype=bool).copy()
    per_stage = []
    for ego in egos[::-1]:
        per_stage.append(np.flatnonzero(_with_leaders(ctx.leader, needed)))
        if ego is not None:  # the stage before must carry the agents this one's yield reads
            needed = needed | (ego.is_on_path.any(axis=(0, 2)) & (ctx.max_accel > 0))
    return per_stage[::-1]


_ROUTE_LINES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _route_line(lane_map, chain: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The centreline through the lanes `chain` from the first one's start, without its
    zero-length pieces: `(points (M, 2), arc length (M,), unit direction of the last piece
    (2,))`, None where it has no length; kept per map like `LaneMap.path_through`."""
    lines = _ROUTE_LINES.setdefault(lane_map, {})
    key = tuple(chain)
    if key in lines:
        return lines[key]
    poly = lane_map.path_through(chain, 0.0)
    seg = np.diff(poly, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    line = None
    if (seg_len > 1e-9).any():
        keep = np.concatenate([[True], seg_len > 1e-9])
        seg, seg_len = seg[keep[1:]], seg_len[keep[1:]]
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        line = (poly[keep], cum, seg[-1] / seg_len[-1])
    if len(lines) < MAX_KEPT_PATHS:
        lines[key] = line
    return line


def _line_to_grid(
    line: tuple[np.ndarray, np.ndarray, np.ndarray],
    s_start: np.ndarray,
    num_points: int,
    spacing: float,
) -> np.ndarray:
    """`(N, num_points, 2)` uniform resamplings of one `_route_line` for `N` agents on it: from
    each one's arc length `s_start` `(N,)` [m] on, extended straight past the line's end."""
    poly, cum, direction = line
    need = float(np.max(s_start)) + (num_points - 1) * spacing
    far = max(need - cum[-1], 0.0) + spacing
    poly = np.vstack([poly, poly[-1] + direction * far])
    cum = np.append(cum, cum[-1] + far)
    at = s_start[:, None] + np.arange(num_points) * spacing  # (N, P)
    return np.stack([np.interp(at, cum, poly[:, 0]), np.interp(at, cum, poly[:, 1])], axis=-1)


def _route_grids(
    lane_map,
    lane: np.ndarray,
    s_start: np.ndarray,
    xy: np.ndarray,
    yaw: np.ndarray,
    speed: np.ndarray,
    reach: np.ndarray,
    num_points: int,
) -> np.ndarray:
    """`(NUM_ROUTES, A, num_points, 2)` every agent's routes resampled every `PATH_SPACING`:
    along its lane `lane` `(A,)` from arc length `s_start` through successors (route `r` takes
    the `r`-th straightest at every fork), extended straight past the end and blended in from
    its position `xy` over `max(15 m, 3 s x speed)` (the shift fading out as a raised cosine);
    a straight line along its heading `yaw` where it has no lane (-1) or the lane path has no
    length. `reach` `(A,)` [m]: how far each agent's path must reach."""
    direction = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    grid = np.arange(num_points) * PATH_SPACING
    straight = xy[:, None] + direction[:, None] * grid[:, None]  # (A, P, 2)
    out = np.repeat(straight[None], NUM_ROUTES, axis=0)
    for lane_index in np.unique(lane[lane >= 0]):
        users = np.flatnonzero(lane == lane_index)
        length = float((s_start[users] + reach[users]).max())
        chains = [
            lane_map.successor_chain(int(lane_index), 0.0, length, choose=route, by_turn=True)
            for route in range(NUM_ROUTES)
        ]
        for route, chain in enumerate(chains):
            if route and chain == chains[0]:  # no fork within reach: the same path
                out[route, users] = out[0, users]
                continue
            line = _route_line(lane_map, chain)
            if line is not None:
                out[route, users] = _line_to_grid(line, s_start[users], num_points, PATH_SPACING)
    # a straight line starts where the agent is: its shift is 0
    blend = np.maximum(15.0, 3.0 * speed)
    weight = 0.5 * (1.0 + np.cos(np.pi * np.clip(grid / blend[:, None], 0.0, 1.0)))  # (A, P)
    return out + (xy - out[:, :, 0])[:, :, None] * weight[..., None]


def _lane_changes(
    lane_map,
    proj,
    width: np.ndarray,
    xy: np.ndarray,
    speed: np.ndarray,
    yaw: np.ndarray,
    on_lane: np.ndarray,
):
    """Each agent's lane and its `DEVIATE` lateral target [m] (left positive), with lane changes
    under way taken into account: an agent whose offset from its lane centre, carried on by its
    lateral speed for `LANE_CHANGE_LOOKAHEAD`, would leave its lane toward a neighbour lane is
    given that neighbour as its lane (every mode completes the change; `DEVIATE` turns back).
    Other agents deviate toward the side they are moving to, where that side has a neighbour,
    else left, else right. Returns the lane `(A,)` (-1 off lane), the lateral target `(A,)` and
    the projection on the lanes chosen. `width`: `(A,)` the width [m] of each agent's lane in
    `proj`."""
    left = np.asarray(lane_map.left)[proj.lane]
    right = np.asarray(lane_map.right)[proj.lane]
    lateral_speed = speed * np.sin(proj.heading_error)  # [m/s] left positive
    ahead = proj.offset + LANE_CHANGE_LOOKAHEAD * lateral_speed  # [m] offset in the lookahead
    is_moving_over = np.abs(lateral_speed) > MIN_LANE_CHANGE_SPEED
    to_left = on_lane & (left >= 0) & is_moving_over & (ahead > 0.5 * width)
    to_right = on_lane & (right >= 0) & is_moving_over & (ahead < -0.5 * width) & ~to_left
    # where the neighbour lane is not the one found near the agent's point moved across, the
    # change is ignored (lanes that are neighbours in the graph but apart in space)
    changing = to_left | to_right
    new_lane = np.where(to_left, left, np.where(to_right, right, proj.lane))
    if changing.any():
        rows = np.flatnonzero(changing)
        shift = np.where(to_left, 1.0, -1.0)[rows] * width[rows] - proj.offset[rows]
        normal = np.stack([-np.sin(proj.lane_heading[rows]), np.cos(proj.lane_heading[rows])], 1)
        moved = lane_map.project(xy[rows] + shift[:, None] * normal, yaw[rows])
        found = moved.lane == new_lane[rows]
        rows, moved = rows[found], _select(moved, found)
        changing[:] = False
        changing[rows] = True
        new_lane = np.where(changing, new_lane, proj.lane)
        proj = _replace_rows(proj, rows, moved)
    # toward the motion under way where that side has a neighbour, else left, else right
    side = neighbour_side(ahead < -DRIFT_SIDE_TOL, left >= 0, right >= 0)
    target = side * width
    # a lane change under way: DEVIATE turns back to the lane it came from
    back = np.where(new_lane == left, -1.0, 1.0)
    target = np.where(changing, back * width, target)
    lane = np.where(on_lane, new_lane, -1)
    return lane, target, proj


def _select(proj, keep: np.ndarray):
    """The projection of the points `keep` selects."""
    return type(proj)(**{f: getattr(proj, f)[keep] for f in proj.__dataclass_fields__})


def _replace_rows(proj, rows: np.ndarray, other):
    """`proj` with its points `rows` replaced by those of `other`."""
    fields = {}
    for f in proj.__dataclass_fields__:
        value = getattr(proj, f).copy()
        value[rows] = getattr(other, f)
        fields[f] = value
    return type(proj)(**fields)


def _build_context(
    scene: Scene, agents: Agents, ego: EgoState, horizon: float, idm: IDMParams
) -> _Context:
    current = agents.current
    num_agents = agents.num_agents
    xy, speed, yaw = current[:, :2], current[:, State.V], current[:, State.YAW]
    is_road_user = np.isin(agents.kind, (AgentType.VEHICLE, AgentType.CYCLIST))
    lane = np.full(num_agents, -1)
    limit = np.full(num_agents, np.nan)
    lateral_target = np.where(agents.kind == AgentType.VEHICLE, DEFAULT_LANE_WIDTH, 0.0)
    lane_map = scene.lane_map
    if lane_map is not None:
        proj = lane_map.project(xy, yaw)
        widths = np.asarray(getattr(lane_map, "widths", np.full(lane_map.num_lanes, 3.5)))
        width = widths[proj.lane]
        on_lane = (
            is_road_user
            & (proj.distance < 0.5 * width + LANE_MATCH_DISTANCE)
            & (np.abs(proj.heading_error) < LANE_MATCH_HEADING)
        )
        limit = np.where(on_lane, lane_map.speed_limit_at(proj.lane), np.nan)
        lane, lane_target, proj = _lane_changes(lane_map, proj, width, xy, speed, yaw, on_lane)
        lateral_target = np.where(is_road_user, lane_target, 0.0)
    limit = np.where(np.isfinite(limit), limit, scene.speed_limit)
    is_vehicle = agents.kind == AgentType.VEHICLE
    desired_speed = np.where(is_vehicle, np.maximum(limit, speed), np.maximum(speed, 0.1))
    max_accel = np.where(agents.kind == AgentType.STATIC, 0.0, idm.max_accel)

    reach = HURRY_SPEED_SCALE * desired_speed * horizon + 0.5 * idm.max_accel * horizon**2 + 10.0
    num_points = int(np.ceil(reach.max() / PATH_SPACING)) + 2
    s_start = proj.s if lane_map is not None else np.zeros(num_agents)
    xy_grid = _route_grids(lane_map, lane, s_start, xy, yaw, speed, reach, num_points)
    paths = AgentPaths.from_vertices(xy_grid[0], PATH_SPACING)
    route_paths = AgentPaths.from_vertices(xy_grid.reshape(-1, num_points, 2), PATH_SPACING)
    apart = np.linalg.norm(xy_grid[1] - xy_grid[0], axis=-1) > FORK_TOL  # (A, P)
    fork_s = np.where(apart.any(-1), apart.argmax(-1) * PATH_SPACING, np.inf)
    # at a fork ahead, DEVIATE takes the other branch rather than drifting to a neighbour lane
    lateral_target = np.where(np.isfinite(fork_s), 0.0, lateral_target)

    # leaders: other agents now on my path ahead of me, heading my way; the nearest one
    proj_on = paths.project(xy)  # (A other, A path)
    s_on, lat_on, along_on = proj_on.s, proj_on.lateral, proj_on.along
    cos_rel = np.cos(yaw)[:, None] * proj_on.tx + np.sin(yaw)[:, None] * proj_on.ty
    is_leader = (
        ~np.eye(num_agents, dtype=bool)
        & (np.abs(lat_on) < AGENT_LATERAL_TOL)
        & (np.abs(along_on) < PROJECTION_TOL)
        & (s_on > 0.0)
        & (cos_rel > 0.0)
    )
    s_masked = np.where(is_leader, s_on, np.inf)
    leader = s_masked.argmin(axis=0)
    has_leader = np.isfinite(s_masked.min(axis=0))
    cols = np.arange(num_agents)
    length = agents.extent[:, 0]
    return _Context(
        paths=paths,
        route_paths=route_paths,
        fork_s=fork_s,
        desired_speed=np.maximum(desired_speed, 0.1),
        max_accel=max_accel,
        leader=np.where(has_leader, leader, -1),
        leader_s=np.where(has_leader, s_on[leader, cols], np.inf),
        leader_cos=np.where(has_leader, cos_rel[leader, cols], 0.0),
        leader_length=0.5 * (length + length[leader]),
        lateral_target=lateral_target,
        ego_lateral_tol=0.5 * (ego.width + agents.extent[:, 1]) + EGO_LATERAL_MARGIN,
        braking=braking_under_way(agents, scene.dt),
        ego_length=0.5 * (ego.length + length),
    )


def _ego_on_paths(ctx: _Context, ego_states: np.ndarray) -> _EgoOnPaths:
    """The ego nodes' stage states `(num_ego, T + 1, 4)` against every agent path."""
    num_ego, num_rows = ego_states.shape[:2]
    xy = ego_states[..., :2]
    # the nodes of a parent all start where it ends: each start projected once
    distinct, index = _unique_rows(xy[:, 0])
    first = ctx.paths.project(xy[distinct, 0])
    first = PathProjection(**{f.name: getattr(first, f.name)[index] for f in fields(first)})
    # warm start: the row-0 solution moved by the ego's displacement along the tangent there
    shift = xy - xy[:, :1]  # (E, T+1, 2)
    s_init = first.s[:, None] + shift[..., 0, None] * first.tx[:, None]
    s_init += shift[..., 1, None] * first.ty[:, None]  # (E, T+1, A)
    proj = ctx.paths.project(xy.reshape(-1, 2), s_init.reshape(num_ego * num_rows, -1), 1)
    s, lateral, along = (
        v.reshape(num_ego, num_rows, -1) for v in (proj.s, proj.lateral, proj.along)
    )
    yaw = ego_states[..., State.YAW, None]
    cos_rel = np.cos(yaw) * proj.tx.reshape(s.shape) + np.sin(yaw) * proj.ty.reshape(s.shape)
    v = np.maximum(ego_states[..., State.V, None] * cos_rel, 0.0)
    on_path = (
        (np.abs(lateral) < ctx.ego_lateral_tol)
        & (np.abs(along) < PROJECTION_TOL)
        & (s > -ctx.ego_length)
    )
    s, v, on_path = (np.moveaxis(x, 1, 2) for x in (s, v, on_path))  # (E, A, T+1)
    entry = np.where(on_path, np.arange(num_rows), num_rows)
    entry = np.minimum.accumulate(entry[..., ::-1], axis=-1)[..., ::-1]  # first on-path row >= t
    is_entering = entry < num_rows
    entry = np.minimum(entry, num_rows - 1)
    return _EgoOnPaths(
        is_on_path=on_path,
        row_s=s,
        is_entering=is_entering,
        s=np.take_along_axis(s, entry, -1),
        v=np.take_along_axis(v, entry, -1),
    )


def _unique_rows(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First index of each distinct row of `key` `(N, K)` and every row's distinct-row index.

    Rows are told apart by one random projection each (equal rows project equally) and the
    grouping checked against the rows themselves; only where two distinct rows project alike
    are the rows sorted as bytes."""
    key = np.ascontiguousarray(key, dtype=float)
    _, first, inverse = np.unique(
        np.einsum("ij,j->i", key, _projection(key.shape[1])), return_index=True, return_inverse=True
    )
    if not np.array_equal(key[first][inverse], key):  # two rows projected alike: sort them
        rows = key.view(np.dtype((np.void, key.itemsize * key.shape[1]))).ravel()
        _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)


@functools.lru_cache(maxsize=8)
def _projection(width: int) -> np.ndarray:
    """A fixed random direction `(width,)` that `_unique_rows` projects rows onto."""
    return np.random.default_rng(0).standard_normal(width)


class ReactivePredictor:
    """IDM agents along their lanes that may yield to the ego's hypothesised motion."""

    name = "reactive"

    def __init__(
        self,
        config: PredictorConfig | None = None,
        num_modes: int = 3,
        idm: IDMParams | None = None,
        brake_mode: bool = False,
    ) -> None:
        if num_modes not in (1, 2, 3, 4):
            raise ValueError(f"ReactivePredictor.num_modes must be 1, 2, 3 or 4, got {num_modes}")
        self.config = PredictorConfig() if config is None else config
        self.num_modes = num_modes
        self.brake_mode = brake_mode  # mode 3 brakes (BRAKE) instead of hurrying (HURRY)
        self.idm = IDMParams() if idm is None else idm

    def predict(
        self, scene: Scene, ego_tree: EgoTree, relevant: np.ndarray | None = None
    ) -> ScenarioTree:
        agents = present_agents(scene)
        num_agents = agents.num_agents
        is_conditioned = self.config.is_ego_conditioned
        num_modes = self.num_modes
        dt = ego_tree.dt
        horizon = sum(stage.num_steps for stage in ego_tree.stages) * dt
        ctx = _build_context(scene, agents, scene.ego, horizon, self.idm) if num_agents else None
        egos = [
            _ego_on_paths(ctx, stage.states) if is_conditioned and ctx is not None else None
            for stage in ego_tree.stages
        ]
        per_stage = _integrated_agents(ctx, egos, relevant, num_agents)
        keep, sub = None, ctx
        initial = np.zeros((num_agents, len(Carry)))
        initial[:, Carry.V] = agents.current[:, State.V]
        stages = []
        end = None
        for k, (stage, ego) in enumerate(zip(ego_tree.stages, egos)):
            if keep is None or len(per_stage[k]) < len(keep):
                keep = per_stage[k]
                sub = ctx if ctx is None or len(keep) == num_agents else _context_of(ctx, keep)
                # the integrated agents whose states the tree holds (the others lead them)
                outputs = np.arange(len(keep))
                if relevant is not None:
                    outputs = np.flatnonzero(np.asarray(relevant)[keep])
            num_ego = stage.num_nodes if is_conditioned else 1
            start = stage_start(end, initial, stage.parent, num_modes, num_ego)  # (E, M, A, 4)
            num_scen = start.shape[1]
            mode = np.arange(num_scen) % num_modes
            if ctx is None:
                states = np.zeros((num_ego, num_scen, 0, stage.num_steps, len(State)))
                prob = self._stage_prob(None, start[:, ::num_modes], None, dt)
                stages.append(ScenarioStage(num_modes, states, prob))
                end = start
                continue
            is_deviate = (mode == Mode.DEVIATE)[None, :, None]
            start[..., Carry.D_TARGET] = np.where(
                is_deviate, ctx.lateral_target, start[..., Carry.D_TARGET]
            )
            # DEVIATE takes the other branch of a fork the agent has not passed yet
            start[..., Carry.ROUTE] = np.where(
                is_deviate & (start[..., Carry.S] < ctx.fork_s), 1.0, start[..., Carry.ROUTE]
            )
            prob = self._stage_prob(ctx, start[:, ::num_modes], ego, dt)
            sub_ego = ego if ego is None or sub is ctx else _ego_of(ego, keep)
            sub_start = start if sub is ctx else start[:, :, keep]
            # jobs per distinct (start state, parameters, ego node it reacts to) in `_solve`:
            # many (ego node, scenario node) pairs share one, since a mode that ignores the ego,
            # an ego node on no agent's path, or an agent the ego never meets does not depend on
            # the ego node
            is_fourth = np.broadcast_to(mode == Mode.HURRY, (num_ego, num_scen))
            is_hurry = is_fourth & (not self.brake_mode)
            is_brake = is_fourth & self.brake_mode
            is_braking = np.isfinite(sub.braking).any()
            keeps_braking = np.broadcast_to((mode == Mode.YIELD) & is_braking, is_hurry.shape)
            ego_index = np.full((num_ego, num_scen), -1)
            if sub_ego is not None:
                # the ego is a leader only where it is on an agent's path ahead of the agent
                ego_front = np.where(sub_ego.is_on_path, sub_ego.row_s, -np.inf).max(axis=-1)
                reacts = (ego_front[:, None, :] > sub_start[..., Carry.S]).any(axis=-1)  # (E, M)
                reacts &= mode == Mode.YIELD
                ego_index = np.where(reacts, np.arange(num_ego)[:, None], -1)
            states, sub_end = self._solve(
                sub,
                sub_start.reshape(num_ego * num_scen, len(keep), len(Carry)),
                np.stack([is_hurry, is_brake, keeps_braking], -1).reshape(-1, 3),
                ego_index.reshape(-1),
                sub_ego,
                stage.times[1:],
                dt,
                outputs,
                with_end=k + 1 < ego_tree.num_stages,  # the last stage's end is never read
            )
            states = states.reshape(num_ego, num_scen, len(outputs), stage.num_steps, len(State))
            stages.append(ScenarioStage(num_modes, states, prob))
            if sub_end is not None:
                end = start.copy()  # agents not integrated keep their start (never read again)
                end[:, :, keep] = sub_end.reshape(num_ego, num_scen, len(keep), len(Carry))
        if relevant is not None:
            agents = agents.select(relevant)
        return make_tree(stages, agents, is_ego_conditioned=is_conditioned)

    def _solve(
        self,
        ctx: _Context,
        start: np.ndarray,
        flags: np.ndarray,
        ego_index: np.ndarray,
        ego: _EgoOnPaths | None,
        times: np.ndarray,
        dt: float,
        outputs: np.ndarray,
        with_end: bool = True,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """States `(R, K, T, 4)` of the agents `outputs` `(K,)` (indices, in order) and end carry
        `(R, A, C)` of all agents (None unless `with_end`), for `R` rows (ego node, scenario
        node) from their start carry `(R, A, C)`, `flags` `(R, 3)` (hurry, brake, keeps braking)
        and `ego_index` `(R,)` (the ego node a row reacts to, -1 for none).

        One job per distinct row, in two groups of agents: those whose motion cannot depend
        on the ego (`_ego_dependent`) are integrated without it, keyed by their own start states
        only, so rows that differ elsewhere share them; the others, with the agents ahead of
        them along leader chains, per distinct row and ego node. Where that would split off fewer
        than `SPLIT_MIN_SAVED` agents, all agents are one group (in small scenes the
        per-call cost of a second integration outweighs the saving)."""
        num_rows, num_agents = start.shape[:2]
        states = np.empty((num_rows, len(outputs), len(times), len(State)))
        end = np.empty((num_rows, num_agents, len(Carry))) if with_end else None
        column = np.full(num_agents, -1)  # where an agent's states go, -1 for nowhere
        column[outputs] = np.arange(len(outputs))
        reacts = ego is not None and bool((ego_index >= 0).any())
        dependent = _ego_dependent(ctx.leader, ego if reacts else None)
        with_leaders = _with_leaders(ctx.leader, dependent)
        if num_agents - with_leaders.sum() < SPLIT_MIN_SAVED:  # splitting would not pay
            dependent = with_leaders = np.ones(num_agents, dtype=bool)
        for group, with_ego in ((~dependent, False), (dependent, True)):
            if not group.any():
                continue
            keep = np.flatnonzero(with_leaders if with_ego else group)
            index = ego_index if with_ego else np.full(num_rows, -1)
            if group.all():
                part, sub, sub_ego = start, ctx, ego if with_ego else None
            else:
                part, sub = start[:, keep], _context_of(ctx, keep)
                sub_ego = _ego_of(ego, keep) if with_ego else None
            key = np.concatenate([part.reshape(num_rows, -1), flags, index[:, None]], axis=1)
            job, inverse = _unique_rows(key)
            written = np.flatnonzero(group[keep])  # the leaders only carried the others
            drawn = written[column[keep[written]] >= 0]
            job_end, motion = self._integrate(
                sub,
                part[job],
                *(flags[job, c] for c in range(3)),
                index[job],
                sub_ego,
                times,
                dt,
                drawn,
            )  # (J, K, C), the drawn agents' (T, J, D)
            job_states = self._states(sub, motion, drawn)
            if group.all():
                return job_states[inverse], job_end[inverse] if with_end else None
            states[:, column[keep[drawn]]] = job_states[inverse]
            if with_end:
                end[:, keep[written]] = job_end[:, written][inverse]
        return states, end

    def _mode_prob(self, p_yield: np.ndarray) -> np.ndarray:
        """`(..., B)` joint mode probabilities from `P(yield | yield or not)` `(...)`."""
        fourth = BRAKE_PROB if self.brake_mode else HURRY_PROB
        extra = {1: 0.0, 2: 0.0, 3: DEVIATE_PROB, 4: DEVIATE_PROB + fourth}[self.num_modes]
        weights = [(1.0 - extra) * p_yield, (1.0 - extra) * (1.0 - p_yield)]
        weights += [np.full_like(p_yield, DEVIATE_PROB), np.full_like(p_yield, fourth)]
        if self.num_modes == 1:
            return np.ones((*p_yield.shape, 1))
        return np.stack(weights[: self.num_modes], axis=-1)

    def _stage_prob(
        self,
        ctx: _Context | None,
        parent_start: np.ndarray,
        ego: _EgoOnPaths | None,
        dt: float,
    ) -> np.ndarray:
        """`(num_ego, M_k)` from the parents' end states `(num_ego, M_{k-1}, A, 4)`."""
        if ego is None or ctx is None:
            p_yield = np.full(parent_start.shape[:2], 0.5)
        else:
            # only agents that move and have some ego node on their path can yield
            near = np.flatnonzero(ego.is_on_path.any(axis=(0, 2)) & (ctx.max_accel > 0))
            s0, v0 = (parent_start[:, :, near, c, None] for c in (Carry.S, Carry.V))
            times = np.arange(ego.row_s.shape[-1]) * dt  # (T+1,)
            ego_s = ego.row_s[:, None, near]  # (E, 1, N, T+1)
            is_ahead = ego.is_on_path[:, None, near] & (ego_s > s0)
            # the gap at each ego row if the agent kept its speed, in seconds at that speed
            gap = np.maximum(ego_s - s0 - v0 * times - ctx.ego_length[near, None], 0.0)
            tau = np.where(is_ahead, gap / np.maximum(v0, 1.0), np.inf).min(
                (-2, -1), initial=np.inf
            )
            p_yield = np.where(
                np.isfinite(tau), 0.5 + 0.45 * np.exp(-np.minimum(tau, 1e6) / YIELD_TAU_SCALE), 0.5
            )
        return tile_mode_prob(self._mode_prob(p_yield), parent_start.shape[1])

    def _integrate(
        self,
        ctx: _Context,
        start: np.ndarray,
        is_hurry: np.ndarray,
        is_brake: np.ndarray,
        keeps_braking: np.ndarray,
        ego_index: np.ndarray,
        ego: _EgoOnPaths | None,
        times: np.ndarray,
        dt: float,
        drawn: np.ndarray,
    ) -> tuple[np.ndarray, _Motion]:
        """IDM along the path and lateral drift over one stage for `J` jobs.

        `start`: `(J, A, C)` carry (`Carry`) at the stage start; `is_hurry`: `(J,)` the `HURRY`
        parameters; `is_brake`: `(J,)` every agent brakes (`BRAKE`); `keeps_braking`: `(J,)`
        braking under way is carried on (`YIELD`);
        `ego_index`: `(J,)` the ego node a job reacts to, -1 for none; `times`:
        `(T,)` seconds from the prediction time at the end of each step; `drawn`: `(D,)` the
        agents whose motion over the stage is returned (indices). Returns the carry at the
        stage's end `(J, A, C)` and the drawn agents' motion.
        """
        idm = self.idm
        num_steps = len(times)
        s0, v0, d0, d_target = (start[..., c] for c in (Carry.S, Carry.V, Carry.D, Carry.D_TARGET))
        # the ego is on route 0's paths: an agent on another route does not yield to it
        on_route0 = start[..., Carry.ROUTE] == 0
        s, v = s0.copy(), v0.copy()
        desired_speed = ctx.desired_speed * np.where(is_hurry, HURRY_SPEED_SCALE, 1.0)[:, None]
        headway = idm.time_headway * np.where(is_hurry, HURRY_HEADWAY_SCALE, 1.0)[:, None]
        leader = np.where(ctx.leader >= 0, ctx.leader, np.arange(len(ctx.leader)))
        leader_offset = ctx.leader_s - ctx.leader_length  # inf without a leader
        braking = np.where(keeps_braking[:, None], ctx.braking, np.inf)  # (J, A)
        brake_bound = np.where(is_brake, -self.config.brake_decel, np.inf)[:, None]  # (J, 1)
        reacts = ego is not None and bool((ego_index >= 0).any())
        if reacts:
            rows = np.maximum(ego_index, 0)
            ego_entering = ego.is_entering[rows] & (ego_index >= 0)[:, None, None]
            ego_entering = np.moveaxis(ego_entering, -1, 0).copy()  # (T+1, J, A)
            ego_s = np.moveaxis(ego.s[rows], -1, 0).copy()
            ego_v = np.moveaxis(ego.v[rows], -1, 0).copy()
            ego_length = ctx.ego_length
        path_s, speed = np.empty((2, num_steps, *s.shape))  # (T, J, A)
        for t in range(num_steps):
            gap = leader_offset + s.take(leader, axis=1) - s
            lead_v = v.take(leader, axis=1) * ctx.leader_cos
            if reacts:
                ego_gap = ego_s[t] - s - ego_length
                use = ego_entering[t] & (ego_s[t] > s) & (ego_gap < gap) & on_route0
                gap = np.where(use, ego_gap, gap)
                lead_v = np.where(use, ego_v[t], lead_v)
            accel = idm_accel(
                v,
                desired_speed,
                gap,
                v - lead_v,
                idm,
                max_accel=ctx.max_accel,
                time_headway=headway,
            )
            if times[t] <= BRAKING_CARRY + 1e-9:
                np.minimum(accel, braking, out=accel)
            np.minimum(accel, brake_bound, out=accel)
            np.maximum(accel, -idm.max_decel, out=accel)
            v_next = v + accel * dt
            np.maximum(v_next, 0.0, out=v_next)
            s = s + (v + v_next) * (0.5 * dt)
            v = v_next
            path_s[t], speed[t] = s, v
        # lateral drift toward the target: at most `LATERAL_SLOPE` metres per metre travelled
        # and `MAX_LATERAL_SPEED` at the stage's start speed, so a stopped agent stays put
        slope = np.minimum(LATERAL_SLOPE, MAX_LATERAL_SPEED / np.maximum(v0, 0.1))  # (J, A)
        end = start.copy()
        end[..., Carry.S], end[..., Carry.V] = s, v
        reach = slope * (s - s0)
        end[..., Carry.D] = d0 + np.clip(d_target - d0, -reach, reach)
        if len(drawn) < s.shape[1]:
            path_s, speed = path_s[..., drawn], speed[..., drawn]
            s0, d0, d_target, slope = (x[:, drawn] for x in (s0, d0, d_target, slope))
        reach = slope * (path_s - s0)  # (T, J, D)
        d = d0 + np.clip(d_target - d0, -reach, reach)
        step = np.diff(path_s, axis=0, prepend=s0[None])
        d_step = np.diff(d, axis=0, prepend=d0[None])
        yaw_offset = d_step / np.maximum(step, 1e-6)  # atan(x) ~ x for these small slopes
        route = start[:, drawn, Carry.ROUTE].astype(np.intp)
        return end, _Motion(path_s, speed, d, yaw_offset, route)

    def _states(self, ctx: _Context, motion: _Motion, agents: np.ndarray) -> np.ndarray:
        """Packed agent states `(J, D, T, 4)` of `ctx`'s agents `agents` `(D,)` from their motion
        over the stage."""
        num_agents = len(ctx.leader)
        paths = ctx.route_paths
        i, f = paths.locate(motion.s, motion.route * num_agents + agents)
        g = np.minimum(f, 1.0)
        x, y = paths.lerp(paths.x, i, f), paths.lerp(paths.y, i, f)
        tx, ty = paths.lerp(paths.tx, i, g), paths.lerp(paths.ty, i, g)
        heading = paths.lerp(paths.heading, i, g)
        d = motion.d
        states = np.empty((*motion.s.shape, len(State)))  # (T, J, D, 4)
        states[..., State.X] = x - d * ty
        states[..., State.Y] = y + d * tx
        states[..., State.V] = motion.v
        states[..., State.YAW] = heading + motion.yaw_offset
        return np.ascontiguousarray(states.transpose(1, 2, 0, 3))


PREDICTORS["reactive"] = ReactivePredictor


def reactive_brake(config: PredictorConfig | None = None) -> ReactivePredictor:
    """The predictor "reactive-brake": yield, no yield, deviate and brake (four joint modes)."""
    predictor = ReactivePredictor(config, num_modes=4, brake_mode=True)
    predictor.name = "reactive-brake"
    return predictor


PREDICTORS["reactive-brake"] = reactive_brake
