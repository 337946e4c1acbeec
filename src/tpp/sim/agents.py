"""Other road users in closed loop: log replay, and IDM-reactive agents along their logged paths.

IDM-reactive agents keep the geometry of their logged path (extended straight past its end, or
their lane continued when there is no logged future) and choose their speed with the Intelligent
Driver Model toward the nearest leader on that path, the ego included: they brake for the ego.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from tpp.maps.paths import AgentPaths
from tpp.maps.polyline import resample
from tpp.types import SceneLog, State

PATH_SPACING = 1.0  # [m] agent paths are resampled to this
LOOK_AHEAD = 60  # path points (metres) searched ahead for a leader
PATH_EXTENSION = 250.0  # [m] straight extension past the end of a logged path
CHUNK = 10  # path points per box of `PathBoxes` (`LOOK_AHEAD` is a whole number of them)
BOX_MARGIN = 1e-6  # [m] a box's test keeps bodies this much beyond reach (for rounding)


@dataclass(frozen=True)
class PathBoxes:
    """The bounding box of `CHUNK` consecutive vertices of every path from each vertex on (the
    last vertex repeated past a path's end), computed once per episode: where along the path
    ahead a body can be near it.

    `bounds`: `(4, num_agents, num_points)` the box's low x, low y and negated high x, high y
    [m]: a point packed as `(x, y, -x, -y)` lies in the box grown by `r` where it is at least
    `bounds - r` in all four (`_inside`).
    """

    bounds: np.ndarray

    @staticmethod
    def of(paths: AgentPaths) -> PathBoxes:
        span = {"size": CHUNK, "axis": 1, "mode": "nearest", "origin": -(CHUNK // 2)}
        low_x, low_y = minimum_filter1d(paths.x, **span), minimum_filter1d(paths.y, **span)
        high_x, high_y = maximum_filter1d(paths.x, **span), maximum_filter1d(paths.y, **span)
        return PathBoxes(np.stack([low_x, low_y, -high_x, -high_y]))


def leaders(
    paths: AgentPaths,
    s: np.ndarray,
    others_pose: np.ndarray,
    others_half_extent: np.ndarray,
    half_width: np.ndarray,
    is_self: np.ndarray,
    is_searching: np.ndarray,
    boxes: PathBoxes | None = None,
    pose: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """For each agent, the nearest other body on its path ahead within `LOOK_AHEAD` metres.

    A body is on the path when its oriented box, seen across the path, comes within the
    agent's half width (plus a margin): a car standing across the lane blocks it with its
    length, one driving along it with its width.

    s: `(A,)`; others_pose: `(O, 3)` x, y [m], heading [rad]; others_half_extent: `(O, 2)`
    half length, half width [m]; half_width: `(A,)`; is_self: `(A, O)` masks an agent out of
    its own search; is_searching: `(A,)` which agents need a leader at all (a parked car does
    not); boxes: `PathBoxes.of(paths)`, and pose: `paths.segment_pose(s)`, made here when not
    given. Returns `(gap (A,), leader (A,))`: the distance along the path from the agent's
    position to the near edge of the leader's box [m] (inf for none), and its index (0 where
    there is none).
    """
    num_agents, num_others = len(s), len(others_pose)
    gap = np.full(num_agents, np.inf)
    leader = np.zeros(num_agents, dtype=int)
    searching = np.flatnonzero(is_searching)
    if searching.size == 0:
        return gap, leader
    boxes = PathBoxes.of(paths) if boxes is None else boxes
    here, heading = paths.segment_pose(s) if pose is None else pose
    num_points = paths.x.shape[1]
    others_x, others_y = others_pose[:, 0], others_pose[:, 1]
    others_z = others_x + 1j * others_y
    packed = np.stack([others_x, others_y, -others_x, -others_y])  # (4, O)
    radius = np.hypot(*others_half_extent.T)  # (O,)
    # the boxes of the path ahead, `CHUNK` points each: (4, searching, LOOK_AHEAD // CHUNK)
    start = (s[searching] / PATH_SPACING).astype(int)
    box_start = np.minimum(start[:, None] + np.arange(0, LOOK_AHEAD, CHUNK), num_points - 1)
    ahead_boxes = boxes.bounds.reshape(4, -1)[:, searching[:, None] * num_points + box_start]
    span = ahead_boxes.min(axis=2)  # (4, searching) the box of all the points ahead
    # a body is on the path only within `reach` of one of its points ahead: outside the box
    # around them, grown by that, it cannot be; first the box of all of them, then each box
    # (the agent's half width taken off the boxes and the rest added to the bodies: the same
    # test but for rounding, which the margin covers)
    grown = packed + (radius + 0.3 + BOX_MARGIN)
    row, other = np.nonzero(_inside(grown[:, None], (span - half_width[searching])[..., None]))
    agent = searching[row]  # (pairs,)
    offset = others_z[other] - (here[searching, 0] + 1j * here[searching, 1])[row]
    along = (offset * np.exp(-1j * heading[searching])[row]).real
    keep = np.flatnonzero(
        (np.abs(offset) < LOOK_AHEAD * PATH_SPACING + 5)
        & (along > -5.0)
        & ~is_self.reshape(-1)[agent * num_others + other]
    )
    row, other, agent = row[keep], other[keep], agent[keep]
    grown = packed[:, other] + (half_width[agent] + radius[other] + 0.3 + BOX_MARGIN)
    pair, box = np.nonzero(_inside(grown[..., None], ahead_boxes[:, row]))  # (pair_boxes,)
    if pair.size == 0:
        return gap, leader
    is_near = np.bincount(pair, minlength=row.size) > 0  # the pairs near a box, alone
    near = np.flatnonzero(is_near)
    row, other, agent = row[near], other[near], agent[near]
    pair = (np.cumsum(is_near) - 1)[pair]
    # the distance to every point of the boxes a body is near, inf elsewhere: (pairs, LOOK_AHEAD)
    point = (start[row[pair]] + CHUNK * box)[:, None] + np.arange(CHUNK)  # (pair_boxes, CHUNK)
    np.minimum(point, num_points - 1, out=point)
    distance = np.full((row.size, LOOK_AHEAD // CHUNK, CHUNK), np.inf)
    distance[pair, box] = np.abs(
        paths.complex_points.reshape(-1)[agent[pair, None] * num_points + point]
        - others_z[other[pair], None]
    )
    distance = distance.reshape(row.size, LOOK_AHEAD)
    nearest = distance.argmin(axis=1)  # points past the agent's (the first of equals)
    lateral = distance.min(axis=1)
    start = start[row]
    vertex = np.minimum(start + nearest, num_points - 1)
    relative = others_pose[other, 2] - paths.heading.reshape(-1)[agent * num_points + vertex]
    sin, cos = np.abs(np.sin(relative)), np.abs(np.cos(relative))
    other_length, other_width = others_half_extent[other].T
    across = other_length * sin + other_width * cos  # the box's half extent across the path
    lengthwise = other_length * cos + other_width * sin  # and along it
    ahead = nearest * PATH_SPACING - (s[agent] - start * PATH_SPACING)
    is_on_path = (
        (lateral < half_width[agent] + across + 0.3) & (ahead > 0) & (nearest < LOOK_AHEAD - 1)
    )
    # per agent the nearest (the first of equals): (searching, O)
    distance = np.full((searching.size, num_others), np.inf)
    distance[row, other] = np.where(is_on_path, ahead - lengthwise, np.inf)
    gap[searching] = distance.min(axis=1)
    leader[searching] = distance.argmin(axis=1)
    return gap, leader


def _inside(point: np.ndarray, low: np.ndarray) -> np.ndarray:
    """Whether points packed as `(x, y, -x, -y)` `(4, ...)` are at least `low` `(4, ...)` in all
    four (in a box of `PathBoxes.bounds`), broadcast."""
    return (point[0] >= low[0]) & (point[1] >= low[1]) & (point[2] >= low[2]) & (point[3] >= low[3])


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
