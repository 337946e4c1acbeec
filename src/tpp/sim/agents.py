"""Other road users in closed loop: log replay, and IDM-reactive agents along their logged paths.

IDM-reactive agents keep the geometry of their logged path (extended straight past its end, or
their lane continued when there is no logged future) and choose their speed with the Intelligent
Driver Model toward the nearest leader on that path, the ego included: they brake for the ego.
"""

from __future__ import annotations

import numpy as np

from tpp.maps.paths import AgentPaths
from tpp.maps.polyline import resample
from tpp.types import SceneLog, State

PATH_SPACING = 1.0  # [m] agent paths are resampled to this
LOOK_AHEAD = 60  # path points (metres) searched ahead for a leader
PATH_EXTENSION = 250.0  # [m] straight extension past the end of a logged path


def leaders(
    paths: AgentPaths,
    s: np.ndarray,
    others_pose: np.ndarray,
    others_half_extent: np.ndarray,
    half_width: np.ndarray,
    is_self: np.ndarray,
    is_searching: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """For each agent, the nearest other body on its path ahead within `LOOK_AHEAD` metres.

    A body is on the path when its oriented box, seen across the path, comes within the
    agent's half width (plus a margin): a car standing across the lane blocks it with its
    length, one driving along it with its width.

    s: `(A,)`; others_pose: `(O, 3)` x, y [m], heading [rad]; others_half_extent: `(O, 2)`
    half length, half width [m]; half_width: `(A,)`; is_self: `(A, O)` masks an agent out of
    its own search; is_searching: `(A,)` which agents need a leader at all (a parked car does
    not). Returns `(gap (A,), leader (A,))`: the distance along the path from the agent's
    position to the near edge of the leader's box [m] (inf for none), and its index.
    """
    num_agents = len(s)
    gap = np.full(num_agents, np.inf)
    leader = np.zeros(num_agents, dtype=int)
    here, heading = paths.segment_pose(s)
    others_xy = others_pose[:, :2]
    searching = np.flatnonzero(is_searching)
    others_z = others_xy @ np.array([1.0, 1j])  # (O,) x + iy
    offset = others_z[None] - (here[searching] @ np.array([1.0, 1j]))[:, None]  # (searching, O)
    along = (offset * np.exp(-1j * heading[searching])[:, None]).real
    # a body is on the path only within `reach` of one of its points ahead: outside the box
    # around them, grown by that, it cannot be
    start = (s[searching] / PATH_SPACING).astype(int)
    window = np.minimum(start[:, None] + np.arange(LOOK_AHEAD), paths.points.shape[1] - 1)
    ahead_points = paths.complex_points[searching[:, None], window]  # (searching, W) x + iy
    reach = half_width[searching, None] + np.hypot(*others_half_extent.T)[None] + 0.3
    near_x = _within(others_z.real, ahead_points.real, reach)
    near_y = _within(others_z.imag, ahead_points.imag, reach)
    is_candidate = (
        (np.abs(offset) < LOOK_AHEAD * PATH_SPACING + 5)
        & (along > -5.0)
        & ~is_self[searching]
        & near_x
        & near_y
    )
    row, other = np.nonzero(is_candidate)  # candidate pairs only: cheap on big logs
    agent = searching[row]
    if agent.size == 0:
        return gap, leader
    start, window, path = start[row], window[row], ahead_points[row]  # per pair
    distance = np.abs(path - others_z[other][:, None])  # (pairs, W)
    nearest = distance.argmin(-1)
    lateral = distance[np.arange(agent.size), nearest]
    path_heading = paths.heading[agent, window[np.arange(agent.size), nearest]]
    relative = others_pose[other, 2] - path_heading
    sin, cos = np.abs(np.sin(relative)), np.abs(np.cos(relative))
    other_length, other_width = others_half_extent[other].T
    across = other_length * sin + other_width * cos  # the box's half extent across the path
    lengthwise = other_length * cos + other_width * sin  # and along it
    ahead = nearest * PATH_SPACING - (s[agent] - start * PATH_SPACING)
    is_on_path = (
        (lateral < half_width[agent] + across + 0.3) & (ahead > 0) & (nearest < LOOK_AHEAD - 1)
    )
    distance = np.where(is_on_path, ahead - lengthwise, np.inf)
    order = np.lexsort((distance, agent))  # per agent, nearest first
    first = np.ones(order.size, dtype=bool)
    first[1:] = agent[order][1:] != agent[order][:-1]
    chosen = order[first]
    gap[agent[chosen]] = distance[chosen]
    leader[agent[chosen]] = other[chosen]
    return gap, leader


def _within(value: np.ndarray, points: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """`(A, O)` whether each of `value` `(O,)` lies within `reach` `(A, O)` of the span of each
    row of `points` `(A, W)`."""
    low, high = points.min(axis=1), points.max(axis=1)
    return (value[None] >= low[:, None] - reach) & (value[None] <= high[:, None] + reach)


def paths_from_log(log: SceneLog, tracks: np.ndarray, start: np.ndarray) -> AgentPaths:
    """Each track's logged path from its step `start[i]` on, extended straight past its end (or its
    lane continued when the log has no future and a map is given)."""
    num_tracks = len(tracks)
    if num_tracks == 0:
        return AgentPaths.padded([], PATH_SPACING, LOOK_AHEAD)
    # every track's valid points, by track and step, without those within 0.05 m of the one
    # before (`dedupe`); no track is valid between the earliest start and its own
    column = int(start.min())
    row, step = np.nonzero(log.valid[tracks, column:])
    xy = log.states[tracks[row], column + step, :2]
    is_first = np.concatenate([[True], row[1:] != row[:-1]])
    kept = np.flatnonzero(
        is_first | np.concatenate([[False], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0.05])
    )
    counts = np.bincount(row[kept], minlength=num_tracks)
    first, last = np.flatnonzero(is_first), kept[np.cumsum(counts) - 1]
    is_parked = (counts < 2) | (
        np.linalg.norm(xy[last] - xy[first], axis=1) < 1.0
    )  # no path of its own
    lines: list[np.ndarray | None] = [None] * num_tracks
    for i, points in enumerate(np.split(xy[kept], np.cumsum(counts)[:-1])):
        if not is_parked[i]:
            lines[i] = resample(_extended(points), PATH_SPACING)
    parked = np.flatnonzero(is_parked)
    yaw = log.states[tracks[parked], column + step[first[parked]], State.YAW]
    is_straight = np.ones(len(parked), dtype=bool)
    lane_map = log.lane_map
    if lane_map is not None and len(parked):
        projection = lane_map.project(xy[first[parked]], yaw)
        near = (projection.distance < 2.0) & (np.abs(projection.heading_error) < 0.6)
        for k in np.flatnonzero(near):
            path = lane_map.path_from(int(projection.lane[k]), float(projection.s[k]), 300.0)
            if len(path) >= 2:
                here = xy[first[parked[k]]]
                if np.linalg.norm(path[0] - here) > 0.05:
                    path = np.vstack([here, path[1:]])
                lines[parked[k]] = resample(_extended(path), PATH_SPACING)
                is_straight[k] = False
    straight = parked[is_straight]
    for i, line in zip(straight, _straight_lines(xy[first[straight]], yaw[is_straight])):
        lines[i] = line
    return AgentPaths.padded(lines, PATH_SPACING, LOOK_AHEAD)


def _straight_lines(xy: np.ndarray, yaw: np.ndarray) -> list[np.ndarray]:
    """For each start `(K, 2)` [m] and heading `(K,)` [rad], the path of an agent with no lane to
    follow: straight ahead for `PATH_EXTENSION`, `_extended`, resampled every `PATH_SPACING`;
    the numbers of `resample(_extended(...))` to the bit (`np.linspace` and `np.interp` written
    out), without a loop."""
    if len(xy) == 0:
        return []
    ahead = xy + np.stack([np.cos(yaw), np.sin(yaw)], axis=1) * PATH_EXTENSION
    direction = ahead - xy
    direction = direction / np.maximum(np.linalg.norm(direction, axis=1), 1e-9)[:, None]
    end = ahead + direction * PATH_EXTENSION
    first_length = np.linalg.norm(ahead - xy, axis=1)  # `arc_length`
    second_length = np.linalg.norm(end - ahead, axis=1)
    total = first_length + second_length
    num = np.maximum(1, np.ceil(total / PATH_SPACING - 1e-9).astype(int))  # `resample`
    index = np.arange(num.max() + 1)
    s = index * (total / num)[:, None]  # `np.linspace(0, total, num + 1)`
    s[np.arange(len(num)), num] = total
    is_second = s >= first_length[:, None]  # the segment `np.interp` finds
    coords = []
    for axis in (0, 1):
        start, middle, stop = xy[:, axis, None], ahead[:, axis, None], end[:, axis, None]
        first_slope = (middle - start) / first_length[:, None]
        second_slope = (stop - middle) / (total - first_length)[:, None]
        value = np.where(
            is_second,
            second_slope * (s - first_length[:, None]) + middle,
            first_slope * s + start,
        )
        value = np.where(s == 0.0, start, value)  # at a vertex, the vertex itself
        value = np.where(s == first_length[:, None], middle, value)
        coords.append(np.where(s >= total[:, None], stop, value))
    points = np.stack(coords, axis=-1)  # (K, max(num) + 1, 2)
    return [points[k, : n + 1] for k, n in enumerate(num)]


def _extended(xy: np.ndarray) -> np.ndarray:
    """A path continued straight for `PATH_EXTENSION` past its end, so that no agent runs out of
    road (a lane that dead-ends at the edge of a map crop, a log that stops)."""
    direction = xy[-1] - xy[-2]
    direction = direction / max(np.linalg.norm(direction), 1e-9)
    return np.vstack([xy, xy[-1] + direction * PATH_EXTENSION])
