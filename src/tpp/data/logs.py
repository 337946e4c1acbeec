"""Recorded logs: load a file, pick ego tracks, cut the planning `Scene` at one time step."""

from __future__ import annotations

import numpy as np

from tpp.geometry import box_corners
from tpp.maps.lanes import LaneMap
from tpp.maps.polyline import arc_length, dedupe, interpolate
from tpp.types import (
    Agents,
    AgentType,
    EgoState,
    Scene,
    SceneLog,
    State,
    TrafficLights,
    scene_context,
)

# [m] a route from a log runs on this far past what the log gives: 20 s at 15 m/s, 10 s at 30 m/s
ROUTE_AHEAD = 300.0
ROUTE_JOIN = 10.0  # [m] a route's continuation joins its lane's centreline this far on
LANE_JOIN_DISTANCE = 3.0  # [m] a route point this near a lane's centreline (heading within
LANE_JOIN_HEADING = np.pi / 3  # [rad] this of the lane's) continues along that lane
MIN_ON_ROAD = 0.95  # share of an ego candidate's logged footprints inside the drivable area
MIN_ROUTE_TRAVEL = 5.0  # [m] a logged future shorter than this does not make a route
MIN_ROUTE_STEP = 0.1  # [m] route points closer than this to the previous one are dropped
DEFAULT_SPEED_LIMIT = 15.0  # [m/s] of a log whose map states none


def make_log(
    tracks: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]],
    ego_index: int,
    *,
    lane_map: LaneMap | None,
    speed_limits: np.ndarray,
    dt: float,
    name: str,
    goal: np.ndarray | None = None,
    route: np.ndarray | None = None,
    traffic_lights: TrafficLights | None = None,
) -> SceneLog:
    """The `SceneLog` of what a loader read: `tracks` (states `(num_tracks, num_steps, 4)`, valid,
    extent `(num_tracks, 2)`, kind, ids) and the map. Its speed limit is the median of the known
    (finite) `speed_limits` [m/s], else `DEFAULT_SPEED_LIMIT`; the goal by default the ego's last
    valid position. `traffic_lights` are passed on as they are."""
    states, valid, extent, kind, ids = tracks
    if goal is None:
        goal = states[ego_index, np.flatnonzero(valid[ego_index])[-1], :2].copy()
    known = speed_limits[np.isfinite(speed_limits)]
    return SceneLog(
        states=states,
        valid=valid,
        extent=extent,
        kind=kind,
        ids=tuple(ids),
        ego_index=ego_index,
        lane_map=lane_map,
        dt=dt,
        name=name,
        goal=goal,
        speed_limit=float(np.median(known)) if len(known) else DEFAULT_SPEED_LIMIT,
        route=route,
        traffic_lights=traffic_lights,
    )


def scene_at(log: SceneLog, step: int, ego_index: int | None = None, num_hist: int = 10) -> Scene:
    """The planning `Scene` at time index `step` with track `ego_index` (default the logged ego).

    Agents are the other tracks with `num_hist` steps of history ending at `step` (tracks invalid
    over all of them are dropped). The route is `ego_route`'s.
    """
    ego_index = log.ego_index if ego_index is None else int(ego_index)
    if not 0 <= ego_index < log.num_tracks:
        raise ValueError(f"ego_index {ego_index} is not a track (0..{log.num_tracks - 1})")
    if not 0 <= step < log.num_steps:
        raise ValueError(f"step {step} is outside the log (0..{log.num_steps - 1})")
    if num_hist < 1:
        raise ValueError(f"num_hist must be >= 1, got {num_hist}")
    if not log.valid[ego_index, step]:
        raise ValueError(f"track {log.ids[ego_index]!r} is not valid at step {step}")
    current = log.states[ego_index, step]
    length, width = log.extent[ego_index]
    ego = EgoState(
        x=float(current[State.X]),
        y=float(current[State.Y]),
        speed=max(float(current[State.V]), 0.0),
        yaw=float(current[State.YAW]),
        length=float(length),
        width=float(width),
    )

    first = step - num_hist + 1
    lo = max(first, 0)
    states = np.zeros((log.num_tracks, num_hist, 4))
    valid = np.zeros((log.num_tracks, num_hist), dtype=bool)
    states[:, lo - first :] = log.states[:, lo : step + 1]
    valid[:, lo - first :] = log.valid[:, lo : step + 1]
    keep = valid.any(axis=1)
    keep[ego_index] = False
    agents = Agents(
        states=states[keep],
        valid=valid[keep],
        extent=log.extent[keep],
        kind=log.kind[keep],
        ids=tuple(i for i, k in zip(log.ids, keep) if k),
    )
    goal = None if log.goal is None else np.asarray(log.goal, dtype=float)
    lights = log.traffic_lights
    return Scene(
        ego=ego,
        agents=agents,
        route=ego_route(log, ego_index, step, goal),
        goal=goal,
        metadata={"step": step, "ego_id": log.ids[ego_index]},
        traffic_lights=None if lights is None else lights.steps(step, 1),
        **scene_context(log),
    )


def ego_route(
    log: SceneLog, ego_index: int, step: int, goal: np.ndarray | None = None
) -> np.ndarray:
    """`(num_points, 2)` the path the ego should drive from log step `step`: the log's route for the
    logged ego when it has one (a CommonRoad goal region's); else its logged future when it moves;
    else along the lanes (to the goal's lane, or following the straightest successors); else a
    straight line of `ROUTE_AHEAD` toward the goal or along its heading. Each runs on `ROUTE_AHEAD`
    past its end (`extend_route`), so a drive longer than the log, or past its goal, is measured
    whole; the goal itself stays where the log puts it."""
    lane_map = log.lane_map
    if ego_index == log.ego_index and log.route is not None:
        return extend_route(np.asarray(log.route, dtype=float), lane_map)
    start = log.states[ego_index, step, :2]
    yaw = float(log.states[ego_index, step, State.YAW])
    future = _dedupe(log.states[ego_index, step:, :2][log.valid[ego_index, step:]])
    if len(future) >= 2 and np.linalg.norm(future[-1] - start) > MIN_ROUTE_TRAVEL:
        return extend_route(future, lane_map)
    if lane_map is not None:
        route = lane_route(lane_map, start, yaw, goal) if goal is not None else None
        if route is None:
            on = lane_map.project(start[None], np.array([yaw]))
            if on.distance[0] < LANE_JOIN_DISTANCE and abs(on.heading_error[0]) < LANE_JOIN_HEADING:
                route = lane_map.path_from(
                    int(on.lane[0]), float(on.s[0]), ROUTE_AHEAD, by_turn=True
                )
        if route is not None and len(route) >= 2:
            route = np.vstack([start, route]) if np.linalg.norm(route[0] - start) > 0.1 else route
            return extend_route(route, lane_map)
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    if goal is not None and np.linalg.norm(goal - start) > 1.0:
        direction = (goal - start) / np.linalg.norm(goal - start)
    return np.stack([start, start + ROUTE_AHEAD * direction])


def extend_route(
    path: np.ndarray, lane_map: LaneMap | None, length: float = ROUTE_AHEAD
) -> np.ndarray:
    """`path` `(num_points >= 2, 2)` [m] continued at least `length` [m] past its last point.

    Where the end lies on a lane (within `LANE_JOIN_DISTANCE`, heading within
    `LANE_JOIN_HEADING`), the continuation follows that lane and its successors, the straightest
    at each fork (`LaneMap.path_from(..., by_turn=True)`), joining the centreline `ROUTE_JOIN`
    ahead of the end's projection so that a path beside the centreline does not step sideways.
    What the lane graph does not give (no map, off the lanes, a dead end) goes straight on along
    the last heading.
    """
    path = np.asarray(path, dtype=float)
    end = path[-1]
    pieces = [path]
    if lane_map is not None:
        heading = _heading(path)
        on = lane_map.project(end[None], np.array([heading]))
        if on.distance[0] < LANE_JOIN_DISTANCE and abs(on.heading_error[0]) < LANE_JOIN_HEADING:
            lanes = lane_map.path_from(
                int(on.lane[0]), float(on.s[0]), length + ROUTE_JOIN, by_turn=True
            )
            s_lanes = arc_length(lanes)
            join = min(ROUTE_JOIN, float(s_lanes[-1]))
            joint, _ = interpolate(lanes, s_lanes, np.array([join]))
            pieces += [joint, lanes[s_lanes > join]]
    route = dedupe(np.concatenate(pieces))
    added = float(arc_length(route)[-1] - arc_length(path)[-1])
    if added < length:
        heading = _heading(route)
        direction = np.array([np.cos(heading), np.sin(heading)])
        route = np.vstack([route, route[-1] + (length - added) * direction])
    return route


def _heading(path: np.ndarray) -> float:
    """The heading [rad] of a polyline's last segment."""
    delta = path[-1] - path[-2]
    return float(np.arctan2(delta[1], delta[0]))


def lane_route(
    lane_map: LaneMap, start: np.ndarray, yaw: float, goal: np.ndarray, extra: float = 30.0
) -> np.ndarray | None:
    """`(num_points, 2)` a path along lane centrelines from `start` (heading `yaw` [rad]) to the
    lane closest to `goal`, ending `extra` [m] past the goal's projection (or at that lane's end).

    The fewest lanes are used, following successors and same-direction neighbours (a lane change
    moves over halfway along the remaining lane). None when the goal's lane cannot be reached.
    """
    from collections import deque

    begin = lane_map.project(np.asarray(start, dtype=float)[None], np.array([yaw]))
    target = lane_map.project(np.asarray(goal, dtype=float)[None])
    first, last = int(begin.lane[0]), int(target.lane[0])
    parent: dict[int, tuple[int, bool]] = {first: (-1, False)}
    queue = deque([first])
    while queue and last not in parent:
        lane = queue.popleft()
        moves = [(j, False) for j in lane_map.successors[lane]]
        moves += [(int(j), True) for j in (lane_map.left[lane], lane_map.right[lane]) if j >= 0]
        for nxt, is_change in moves:
            if nxt not in parent:
                parent[nxt] = (lane, is_change)
                queue.append(nxt)
    if last not in parent:
        return None
    chain = [(last, False)]
    while parent[chain[-1][0]][0] != -1:
        lane, _ = chain[-1]
        chain.append(parent[lane])
        chain[-2] = (lane, parent[lane][1])
    chain.reverse()  # (lane, whether it is entered by a lane change)

    pieces = []
    s_from = float(begin.s[0])
    for k, (lane, _) in enumerate(chain):
        length = float(lane_map.lengths[lane])
        if k == len(chain) - 1:
            s_to = max(min(float(target.s[0]) + extra, length), s_from)
        elif chain[k + 1][1]:
            s_to = 0.5 * (s_from + length)
        else:
            s_to = length
        pieces.append(_lane_piece(lane_map, lane, s_from, s_to))
        if k + 1 < len(chain):
            nxt, is_change = chain[k + 1]
            if is_change:
                s_from = float(_s_on_lane(lane_map, nxt, pieces[-1][-1]))
            else:
                s_from = 0.0
    route = dedupe(np.concatenate(pieces))
    return route if len(route) >= 2 else None


def _lane_piece(lane_map: LaneMap, lane: int, s_from: float, s_to: float) -> np.ndarray:
    """`(num_points, 2)` lane `lane`'s centreline between arc lengths `s_from` and `s_to` [m]."""
    line = lane_map.centerlines[lane]
    s_cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    inner = line[(s_cum > s_from) & (s_cum < s_to)]
    ends = lane_map.pose_at(np.array([lane, lane]), np.array([s_from, s_to]))[0]
    return np.concatenate([ends[:1], inner, ends[1:]])


def _s_on_lane(lane_map: LaneMap, lane: int, point: np.ndarray) -> float:
    """The arc length [m] on `lane` closest to `point`."""
    line = lane_map.centerlines[lane]
    s_cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    seg = line[1:] - line[:-1]
    t = np.clip(
        np.einsum("ij,ij->i", point - line[:-1], seg) / np.einsum("ij,ij->i", seg, seg), 0, 1
    )
    distance = np.linalg.norm(line[:-1] + t[:, None] * seg - point, axis=1)
    k = int(np.argmin(distance))
    return float(s_cum[k] + t[k] * np.linalg.norm(seg[k]))


def _dedupe(points: np.ndarray) -> np.ndarray:
    """Points at least `MIN_ROUTE_STEP` from the previously kept one."""
    if len(points) == 0:
        return points
    kept = [points[0]]
    for point in points[1:]:
        if np.linalg.norm(point - kept[-1]) >= MIN_ROUTE_STEP:
            kept.append(point)
    return np.array(kept)


def candidate_egos(log: SceneLog, min_length_s: float = 8.0, min_speed: float = 2.0) -> list[int]:
    """Vehicle tracks fit to be the ego, the logged ego first when it qualifies.

    A candidate is valid without a gap from step 0 for at least `min_length_s` [s], moves at a
    mean speed of at least `min_speed` [m/s] over that stretch, and (with a map) drives on the
    road: its footprint starts inside the drivable area and stays there (`_stays_on_road`)."""
    min_steps = max(1, round(min_length_s / log.dt))
    out = []
    for i in range(log.num_tracks):
        if log.kind[i] != AgentType.VEHICLE:
            continue
        run = _leading_run(log.valid[i])
        if run < min_steps:
            continue
        if log.states[i, :run, State.V].mean() < min_speed:
            continue
        if log.lane_map is not None and not _stays_on_road(log, i, run):
            continue
        out.append(i)
    if log.ego_index in out:
        out.remove(log.ego_index)
        out.insert(0, log.ego_index)
    return out


def _stays_on_road(log: SceneLog, track: int, run: int, share: float = MIN_ON_ROAD) -> bool:
    """Whether the track's footprint starts inside the drivable area and stays inside it for at
    least `share` of its first `run` steps (a car leaving a car park is no test of a road planner,
    nor a route through a part of the map that has no lanes)."""

    states = log.states[track, :run]
    corners = box_corners(states[:, :2], states[:, State.YAW], log.extent[track])
    covered = log.lane_map.covers_footprints(corners)
    return bool(covered[0] and covered.mean() >= share)


def _leading_run(valid: np.ndarray) -> int:
    """The number of valid steps from step 0 before the first invalid one."""
    gaps = np.flatnonzero(~valid)
    return int(gaps[0]) if len(gaps) else len(valid)


def smooth_tracks(
    states: np.ndarray, valid: np.ndarray, window: int = 9, min_speed: float = 0.5
) -> np.ndarray:
    """Tracks `(num_tracks, num_steps, 4)` with their jitter smoothed out.

    Over each contiguous valid stretch of at least `window` steps (odd), x, y and speed are
    Savitzky–Golay filtered (quadratic, `window` steps); the heading becomes the direction of the
    smoothed motion wherever the recorded speed is at least `min_speed` [m/s] (a standing vehicle
    keeps its recorded heading). Shorter stretches and invalid entries are returned unchanged.
    """
    from scipy.signal import savgol_filter

    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be an odd number >= 3, got {window}")
    states = np.asarray(states, dtype=float)
    valid = np.asarray(valid, dtype=bool)
    out = states.copy()
    for i in range(states.shape[0]):
        for start, stop in _runs(valid[i]):
            if stop - start < window:
                continue
            piece = states[i, start:stop]
            xy = savgol_filter(piece[:, :2], window, 2, axis=0, mode="interp")
            velocity = savgol_filter(piece[:, :2], window, 2, deriv=1, axis=0, mode="interp")
            speed = savgol_filter(piece[:, State.V], window, 2, mode="interp")
            moving = (piece[:, State.V] >= min_speed) & (np.linalg.norm(velocity, axis=1) > 1e-6)
            heading = np.arctan2(velocity[:, 1], velocity[:, 0])
            out[i, start:stop, :2] = xy
            out[i, start:stop, State.V] = np.maximum(speed, 0.0)
            out[i, start:stop, State.YAW] = np.where(moving, heading, piece[:, State.YAW])
    return out


def _runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """`(start, stop)` of each contiguous stretch of true values."""
    padded = np.concatenate([[False], valid, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(int)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))
