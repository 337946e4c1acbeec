"""The scene frame and the model's view of a scene (numpy only, no torch).

Everything the model reads is in the *scene frame*: centred at the ego's current position and
rotated to its heading, so the ego is at the origin facing +x. The same featurisation
(`featurize`) serves training and `LearnedPredictor.predict`, so the model sees at inference
exactly what it saw in training.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from tpp.maps.lanes import LaneMap
from tpp.maps.polyline import resample
from tpp.types import Agents, Scene, State

NUM_HIST = 10  # steps of history, the last one now
STAGE_STEPS = 10  # steps per prediction stage (1 s at 10 Hz)
NUM_STAGES = 2
FUTURE_STEPS = NUM_STAGES * STAGE_STEPS
MAP_SEGMENTS = 32  # lane segments per scene, nearest to the ego first
SEGMENT_POINTS = 8  # points per lane segment
SEGMENT_SPACING = 2.0  # [m] between segment points
MAP_RADIUS = 80.0  # [m] lane segments farther from the ego are left out
PADDING_EXTENT = (4.5, 2.0)  # [m] length and width of a padding (absent) agent


def to_frame(states: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Packed states `(..., 4)` from the world into the frame at `origin` `(3,)` `[x, y, yaw]`."""
    states = np.asarray(states, dtype=float)
    cos, sin = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = states[..., State.X] - origin[0], states[..., State.Y] - origin[1]
    out = np.empty(states.shape)
    out[..., State.X] = cos * dx + sin * dy
    out[..., State.Y] = -sin * dx + cos * dy
    out[..., State.V] = states[..., State.V]
    out[..., State.YAW] = states[..., State.YAW] - origin[2]
    return out


def from_frame(states: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """The inverse of `to_frame`, in float64 for finite `states` of any float type: one
    product with the `(4, 4)` rotation, the fastest way through a stage's millions of numbers."""
    cos, sin = np.cos(origin[2]), np.sin(origin[2])
    rotation = np.array(
        [[cos, sin, 0.0, 0.0], [-sin, cos, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    )
    out = np.asarray(states).reshape(-1, 4) @ rotation
    out += [origin[0], origin[1], 0.0, origin[2]]
    return out.reshape(np.shape(states))


def points_to_frame(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Points `(..., 2)` from the world into the frame at `origin`."""
    cos, sin = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = points[..., 0] - origin[0], points[..., 1] - origin[1]
    return np.stack([cos * dx + sin * dy, -sin * dx + cos * dy], axis=-1)


_SEGMENT_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def lane_segments(lane_map: LaneMap) -> np.ndarray:
    """All lane centrelines cut into fixed-size pieces: `(num_segments, SEGMENT_POINTS, 2)` [m],
    points `SEGMENT_SPACING` apart in the travel direction, consecutive pieces sharing an end
    point; a lane's last piece is padded by repeating its end. Cached per lane map."""
    cached = _SEGMENT_CACHE.get(lane_map)
    if cached is not None:
        return cached

    step = SEGMENT_POINTS - 1
    pieces = []
    for line in lane_map.centerlines:
        points = resample(line, SEGMENT_SPACING)
        for first in range(0, max(len(points) - 1, 1), step):
            piece = points[first : first + SEGMENT_POINTS]
            if len(piece) < SEGMENT_POINTS:
                piece = np.vstack([piece, np.repeat(piece[-1:], SEGMENT_POINTS - len(piece), 0)])
            pieces.append(piece)
    segments = np.array(pieces, dtype=float).reshape(-1, SEGMENT_POINTS, 2)
    _SEGMENT_CACHE[lane_map] = segments
    return segments


def nearby_segments(
    lane_map: LaneMap | None, origin: np.ndarray, num: int = MAP_SEGMENTS
) -> tuple[np.ndarray, np.ndarray]:
    """The `num` lane segments nearest to `origin` within `MAP_RADIUS`, in its frame:
    `(num, SEGMENT_POINTS, 2)` points and `(num,)` valid, nearest first."""
    points = np.zeros((num, SEGMENT_POINTS, 2))
    valid = np.zeros(num, dtype=bool)
    if lane_map is None:
        return points, valid
    segments = lane_segments(lane_map)
    distance = np.hypot(segments[..., 0] - origin[0], segments[..., 1] - origin[1]).min(axis=1)
    order = np.argsort(distance, kind="stable")[:num]
    order = order[distance[order] <= MAP_RADIUS]
    points[: len(order)] = points_to_frame(segments[order], origin)
    valid[: len(order)] = True
    return points, valid


@dataclass(frozen=True)
class SceneFeatures:
    """One scene as the model reads it, in the scene frame at `origin` `(3,)` `[x, y, yaw]`.

    `agent_hist`: `(A, NUM_HIST, 4)` packed states, the last step now; `agent_hist_valid`:
    `(A, NUM_HIST)`; `agent_valid`: `(A,)` whether the agent is present now (padding is not);
    `agent_extent`: `(A, 2)`; `agent_kind`: `(A,)`. `ego_current`: `(4,)` (`[0, 0, v, 0]`);
    `ego_extent`: `(2,)`. `map_points`: `(MAP_SEGMENTS, SEGMENT_POINTS, 2)`; `map_valid`:
    `(MAP_SEGMENTS,)`.
    """

    origin: np.ndarray
    agent_hist: np.ndarray
    agent_hist_valid: np.ndarray
    agent_valid: np.ndarray
    agent_extent: np.ndarray
    agent_kind: np.ndarray
    ego_current: np.ndarray
    ego_extent: np.ndarray
    map_points: np.ndarray
    map_valid: np.ndarray


def padded(
    values: np.ndarray, size: int, fill: float | tuple[float, ...], dtype: type
) -> np.ndarray:
    """`values` `(count, ...)` followed by rows of `fill` up to `size` rows."""
    out = np.full((size, *np.shape(values)[1:]), fill, dtype=dtype)
    out[: len(values)] = values
    return out


def featurize(scene: Scene, agents: Agents, num_agents: int | None = None) -> SceneFeatures:
    """The features of `agents` (the scene's present agents, in their order) in the scene frame,
    padded with absent agents to `num_agents` when given (which must be >= the agent count)."""
    ego = scene.ego
    origin = np.array([ego.x, ego.y, ego.yaw])
    count = agents.num_agents
    size = count if num_agents is None else num_agents
    if size < count:
        raise ValueError(f"featurize: {count} agents do not fit in {size}")
    hist = np.zeros((size, NUM_HIST, 4))
    hist_valid = np.zeros((size, NUM_HIST), dtype=bool)
    keep = min(agents.num_hist, NUM_HIST)
    if count:
        hist[:count, NUM_HIST - keep :] = to_frame(agents.states[:, -keep:], origin)
        hist_valid[:count, NUM_HIST - keep :] = agents.valid[:, -keep:]
    hist[~hist_valid] = 0.0
    map_points, map_valid = nearby_segments(scene.lane_map, origin)
    return SceneFeatures(
        origin=origin,
        agent_hist=hist,
        agent_hist_valid=hist_valid,
        agent_valid=padded(agents.valid[:, -1], size, False, bool),
        agent_extent=padded(agents.extent, size, PADDING_EXTENT, float),
        agent_kind=padded(agents.kind, size, 0, int),
        ego_current=np.array([0.0, 0.0, ego.speed, 0.0]),
        ego_extent=ego.extent,
        map_points=map_points,
        map_valid=map_valid,
    )
