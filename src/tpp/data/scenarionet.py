"""Read ScenarioNet scenario files (`.pkl`) into a `SceneLog`.

A ScenarioNet file is a pickled dict of numpy arrays and builtin containers. Pickle runs code on
load, so files are read with `RestrictedUnpickler`, which admits only the classes such a dict
needs and refuses everything else with `UnsafePickleError`.

Files of every origin ScenarioNet converts (Waymo, nuPlan, Argoverse 2, nuScenes) share one
layout, but not every field: the lane graph (`entry_lanes` / `exit_lanes`, `left_neighbor` /
`right_neighbor`), lane polygons, road edges (`ROAD_EDGE_*`) and traffic lights
(`dynamic_map_states`) are read where a file has them, and filled in from the lane geometry where
it does not. Stop signs (`STOP_SIGN` map features) join the traffic lights as entries in the
`LightState.STOP` state (`_read_stop_signs`).
"""

from __future__ import annotations

import logging
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from tpp.data.logs import make_log
from tpp.maps.drivable import open_map_ends
from tpp.maps.lanes import LaneMap
from tpp.maps.polyline import closest_point
from tpp.types import AgentType, LightState, SceneLog, TrafficLights

logger = logging.getLogger(__name__)

DEFAULT_LANE_WIDTH = 3.5  # [m] for a lane without a polygon
MIN_LANE_WIDTH = 2.5  # [m]
MAX_LANE_WIDTH = 5.0  # [m]
CONNECT_TOL = 0.5  # [m] lane end to successor start
DEFAULT_DT = 0.1  # [s]

ROAD_EDGE_CUT = 0.1  # [m] half the width of the cut a road edge makes in buffered centrelines

# track types with a kind of their own; every other type (TRAFFIC_CONE, TRAFFIC_BARRIER,
# TRAFFIC_OBJECT, UNSET, OTHER, none) is a static obstacle
TRACK_KINDS = {
    "VEHICLE": AgentType.VEHICLE,
    "CAR": AgentType.VEHICLE,
    "BUS": AgentType.VEHICLE,
    "TRUCK": AgentType.VEHICLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "CYCLIST": AgentType.CYCLIST,
    "BICYCLE": AgentType.CYCLIST,
    "MOTORCYCLIST": AgentType.CYCLIST,
    "MOTORCYCLE": AgentType.CYCLIST,
}
KNOWN_STATIC_KINDS = frozenset({"TRAFFIC_CONE", "TRAFFIC_BARRIER", "TRAFFIC_OBJECT"})
# a traffic light's state, by ScenarioNet's names (the four simplified ones, and Waymo's lane
# states, also as Waymo's enum numbers); anything else is UNKNOWN
LIGHT_STATES = {
    "TRAFFIC_LIGHT_RED": LightState.RED,
    "TRAFFIC_LIGHT_YELLOW": LightState.YELLOW,
    "TRAFFIC_LIGHT_GREEN": LightState.GREEN,
    "LANE_STATE_STOP": LightState.RED,
    "LANE_STATE_ARROW_STOP": LightState.RED,
    "LANE_STATE_CAUTION": LightState.YELLOW,
    "LANE_STATE_ARROW_CAUTION": LightState.YELLOW,
    "LANE_STATE_FLASHING_CAUTION": LightState.YELLOW,
    "LANE_STATE_GO": LightState.GREEN,
    "LANE_STATE_ARROW_GO": LightState.GREEN,
    1: LightState.RED,
    2: LightState.YELLOW,
    3: LightState.GREEN,
    4: LightState.RED,
    5: LightState.YELLOW,
    6: LightState.GREEN,
    8: LightState.YELLOW,
}
# [length, width] [m] where a track gives no usable size
DEFAULT_EXTENT = {
    AgentType.VEHICLE: (4.5, 2.0),
    AgentType.PEDESTRIAN: (0.7, 0.7),
    AgentType.CYCLIST: (1.8, 0.7),
    AgentType.STATIC: (0.5, 0.5),
}
# ScenarioNet's nuScenes converter writes this constant to lanes; nuScenes has no speed limits
_PLACEHOLDER_LIMIT_DATASETS = frozenset({"nuscenes"})

_SAFE_BUILTINS = frozenset(
    {
        "dict",
        "list",
        "set",
        "frozenset",
        "tuple",
        "str",
        "int",
        "float",
        "complex",
        "bool",
        "bytes",
        "bytearray",
        "slice",
        "range",
    }
)
_SAFE_GLOBALS = frozenset(
    {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("collections", "OrderedDict"),
        ("collections", "defaultdict"),
        ("_codecs", "encode"),  # protocol 2 writes bytes (array data) as _codecs.encode(str)
    }
)


class UnsafePickleError(ValueError):
    """A pickle asked for a class or function outside the allowed set."""


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that builds only numpy arrays, numpy scalars and builtin containers."""

    def find_class(self, module: str, name: str) -> Any:
        if module == "__builtin__":  # protocol < 3 pickles name Python 2's module
            module = "builtins"
        if (module == "builtins" and name in _SAFE_BUILTINS) or (module, name) in _SAFE_GLOBALS:
            return super().find_class(module, name)
        if module.startswith(("numpy.dtypes", "numpy._core.dtypes")) and name.endswith("DType"):
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"refusing to unpickle {module}.{name}: not a numpy array or builtin"
        )


def restricted_load(path: str | Path) -> Any:
    """Unpickle `path` admitting only numpy arrays and builtin containers."""
    with open(path, "rb") as file:
        return RestrictedUnpickler(file).load()


def load_scenarionet(path: str | Path, *, connect_tol: float = CONNECT_TOL) -> SceneLog:
    """A ScenarioNet scenario as a `SceneLog`: every track, the lanes, the traffic lights and the
    ego (`sdc_id`).

    Lanes are the `map_features` of a type starting with "LANE", their graph as `_read_lanes`
    reads it (the file's links where it states them, else lane end and start points within
    `connect_tol` [m]). Tracks of a type other than a vehicle, pedestrian or cyclist are static
    obstacles. Traffic lights are `dynamic_map_states` (`_read_lights`), followed by the stop
    signs (`_read_stop_signs`). The goal is the ego's last valid position.
    """
    path = Path(path)
    data = restricted_load(path)
    if not isinstance(data, dict):
        raise ValueError(
            f"{path}: not a ScenarioNet scenario (a {type(data).__name__}, not a dict)"
        )
    for key in ("metadata", "tracks", "map_features"):
        if key not in data:
            raise ValueError(f"{path}: not a ScenarioNet scenario (missing key {key!r})")
    metadata = data["metadata"]
    if "sdc_id" not in metadata:
        raise ValueError(f"{path}: not a ScenarioNet scenario (missing key 'metadata.sdc_id')")
    sdc_id = str(metadata["sdc_id"])

    states, valid, extent, kind, ids = _read_tracks(data["tracks"], path)
    if sdc_id not in ids:
        raise ValueError(f"{path}: the ego track {sdc_id!r} (metadata.sdc_id) has no valid step")
    ego_index = ids.index(sdc_id)

    dataset = str(metadata.get("dataset", "")).lower()
    lane_map, limits, lane_index = _read_lanes(
        data["map_features"], connect_tol, use_limits=dataset not in _PLACEHOLDER_LIMIT_DATASETS
    )
    if lane_map is not None:
        lane_map = open_map_ends(lane_map)
    lights = _joined(
        _read_lights(data.get("dynamic_map_states") or {}, lane_index, lane_map, states.shape[1]),
        _read_stop_signs(data["map_features"], lane_index, lane_map, states.shape[1]),
    )
    return make_log(
        (states, valid, extent, kind, ids),
        ego_index,
        lane_map=lane_map,
        speed_limits=limits,
        dt=_read_dt(metadata),
        name=str(metadata.get("scenario_id", data.get("id", path.stem))),
        traffic_lights=lights,
    )


def _read_tracks(
    tracks: dict, path: Path
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Packed states `(num_tracks, num_steps, 4)`, valid, extent `(num_tracks, 2)`, kind, ids.

    Tracks without a valid step are left out."""
    rows = []
    read_as_static: set[str] = set()
    for track_id, track in tracks.items():
        try:
            state = track["state"]
            position = np.asarray(state["position"], dtype=float)
            heading = np.asarray(state["heading"], dtype=float).reshape(-1)
            velocity = np.asarray(state["velocity"], dtype=float)
            is_valid = np.asarray(state["valid"]).reshape(-1).astype(bool)
        except (KeyError, TypeError) as error:
            raise ValueError(f"{path}: track {track_id!r} lacks state field {error}") from error
        speed = np.linalg.norm(velocity[:, :2], axis=1)
        packed = np.stack([position[:, 0], position[:, 1], speed, heading], axis=1)
        is_valid &= np.isfinite(packed).all(axis=1)
        if not is_valid.any():
            continue
        type_name = str(track.get("type", "")).upper()
        kind = TRACK_KINDS.get(type_name, AgentType.STATIC)
        if kind == AgentType.STATIC and type_name not in KNOWN_STATIC_KINDS:
            read_as_static.add(type_name or "(none)")
        first = int(np.flatnonzero(is_valid)[0])
        rows.append((str(track_id), packed, is_valid, _extent(state, first, kind), kind))
    if read_as_static:
        logger.debug(
            "%s: tracks of types %s read as static obstacles", path, sorted(read_as_static)
        )
    if not rows:
        raise ValueError(f"{path}: no track has a valid step")
    num_steps = max(len(r[1]) for r in rows)
    states = np.zeros((len(rows), num_steps, 4))
    valid = np.zeros((len(rows), num_steps), dtype=bool)
    for i, (_, packed, is_valid, _, _) in enumerate(rows):
        states[i, : len(packed)] = np.where(is_valid[:, None], packed, 0.0)
        valid[i, : len(is_valid)] = is_valid
    extent = np.array([r[3] for r in rows], dtype=float)
    kind = np.array([int(r[4]) for r in rows], dtype=int)
    return states, valid, extent, kind, [r[0] for r in rows]


def _extent(state: dict, step: int, kind: AgentType) -> tuple[float, float]:
    """`(length, width)` at `step`, falling back to the type's default for missing or zero sizes.

    Vehicles and cyclists get length >= width (ScenarioNet's nuScenes ego has them swapped)."""
    default = DEFAULT_EXTENT[kind]
    size = []
    for name, fallback in zip(("length", "width"), default):
        try:
            value = float(np.asarray(state[name], dtype=float).reshape(-1)[step])
        except (KeyError, IndexError, TypeError, ValueError):
            value = np.nan
        size.append(value if np.isfinite(value) and value > 0.05 else fallback)
    length, width = size
    if kind in (AgentType.VEHICLE, AgentType.CYCLIST) and length < width:
        length, width = width, length
    return length, width


def _read_dt(metadata: dict) -> float:
    ts = metadata.get("ts")
    if ts is not None:
        steps = np.diff(np.asarray(ts, dtype=float).reshape(-1))
        steps = steps[np.isfinite(steps) & (steps > 0)]
        if len(steps):
            return round(float(np.median(steps)), 6)
    return DEFAULT_DT


def _read_lanes(
    features: dict, connect_tol: float, *, use_limits: bool
) -> tuple[LaneMap | None, np.ndarray, dict[str, int]]:
    """The `LaneMap` of the lane features (None when there is none), each lane's limit [m/s] and
    each lane feature's id -> its lane index.

    The lane graph is the file's where it states one: lane j follows lane i when i's `exit_lanes`
    or j's `entry_lanes` say so, and a lane that has either field, or that another lane's
    fields name, gets no other successor or predecessor, even where its end meets another
    lane's start (the file wins). Only between two lanes the file says nothing about is a
    successor inferred, from end and start points within `connect_tol` [m]. Likewise `left_neighbor` / `right_neighbor` (the first known lane listed,
    by id or as `{"feature_id": id}`) where a lane has them, else the neighbour the geometry
    shows. Ids that name no lane are ignored (one debug line).

    A lane's width is its polygon's area over its length, else twice the median of its half
    widths (`width`, `(P, 2)` left and right), else `DEFAULT_LANE_WIDTH`. The drivable area is
    the union of the lane polygons, and of the other lanes' centrelines buffered by half their
    width; where the file has road edges (`ROAD_EDGE_*` polylines), those buffered centrelines
    are cut along the edges and what lies beyond an edge, holding no centreline, is left out.
    Crosswalks are the `CROSSWALK` features' `polygon`s; the part of each on the road joins the
    drivable area (`LaneMap.from_centerlines`).
    """
    lanes, edges, crosswalks = [], [], []
    skipped = 0
    for feature_id, feature in features.items():
        kind = str(feature.get("type", ""))
        if kind == "CROSSWALK":
            outline = _polygon(feature.get("polygon"))
            if outline is not None:
                crosswalks.extend(_outlines(outline))
        if kind.startswith("ROAD_EDGE") and "polyline" in feature:
            edge = _distinct(np.asarray(feature["polyline"], dtype=float))
            if edge is not None:
                edges.append(edge)
        if not kind.startswith("LANE") or "polyline" not in feature:
            continue
        line = _distinct(np.asarray(feature["polyline"], dtype=float))
        if line is None:
            skipped += 1
            continue
        lanes.append((str(feature_id), feature, line))
    if skipped:
        logger.debug("skipped %d degenerate lane polylines", skipped)
    if not lanes:
        return None, np.zeros(0), {}
    lane_index = {feature_id: i for i, (feature_id, _, _) in enumerate(lanes)}

    centerlines, widths, limits, polygons, buffered = [], [], [], [], []
    for _, feature, line in lanes:
        length = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        polygon = _polygon(feature.get("polygon"))
        if polygon is not None:
            width = float(np.clip(polygon.area / length, MIN_LANE_WIDTH, MAX_LANE_WIDTH))
            polygons.append(polygon)
        else:
            width = _width(feature.get("width"))
            buffered.append(shapely.LineString(line).buffer(0.5 * width))
        limit_kmh = feature.get("speed_limit_kmh") if use_limits else None
        limit = float(limit_kmh) / 3.6 if limit_kmh is not None else np.nan
        centerlines.append(line)
        widths.append(width)
        limits.append(limit if np.isfinite(limit) and limit > 0 else np.nan)
    if buffered and edges:
        buffered = [_inside_road_edges(shapely.union_all(buffered), edges, centerlines)]
    drivable = shapely.union_all(polygons + buffered)

    successors, left, right = _stated_graph([feature for _, feature, _ in lanes], lane_index)
    stated = [s is not None for s in successors] + [n is not None for n in (*left, *right)]
    if not any(stated):  # a file without links (nuScenes): all from the geometry
        successors = left = right = None
    elif not all(stated):
        geometric = LaneMap.from_centerlines(
            centerlines, np.array(widths), drivable=drivable, connect_tol=connect_tol
        )
        unstated = {i for i, s in enumerate(successors) if s is None}
        unstated = {i for i in unstated if not any(i in s for s in successors if s is not None)}
        successors = [
            tuple(j for j in geometric.successors[i] if j in unstated) if s is None else s
            for i, s in enumerate(successors)
        ]
        left = [int(geometric.left[i]) if n is None else n for i, n in enumerate(left)]
        right = [int(geometric.right[i]) if n is None else n for i, n in enumerate(right)]
    lane_map = LaneMap.from_centerlines(
        centerlines,
        np.array(widths),
        successors=successors,
        left=left,
        right=right,
        speed_limits=np.array(limits),
        drivable=drivable,
        connect_tol=connect_tol,
        crosswalks=crosswalks,
    )
    return lane_map, np.array(limits), lane_index


def _stated_graph(
    features: list[dict], lane_index: dict[str, int]
) -> tuple[list[tuple[int, ...] | None], list[int | None], list[int | None]]:
    """The successors, left and right neighbours the lane features state, per lane (None where a
    lane states none: no `entry_lanes` / `exit_lanes` and named by no other lane's, no
    `left_neighbor` / `right_neighbor`). Ids naming no lane are left out."""
    num_lanes = len(features)
    unknown: set[str] = set()

    def indices(ids: object) -> list[int]:
        out = []
        for item in _id_list(ids):
            if item in lane_index:
                out.append(lane_index[item])
            else:
                unknown.add(item)
        return out

    states_links = [("exit_lanes" in f) or ("entry_lanes" in f) for f in features]
    successor_sets: list[list[int]] = [[] for _ in range(num_lanes)]
    for i, feature in enumerate(features):
        for j in indices(feature.get("exit_lanes")):
            if j != i and j not in successor_sets[i]:
                successor_sets[i].append(j)
        for j in indices(feature.get("entry_lanes")):
            if j != i and i not in successor_sets[j]:
                successor_sets[j].append(i)
    successors = [
        tuple(successor_sets[i]) if states_links[i] or successor_sets[i] else None
        for i in range(num_lanes)
    ]
    neighbours = []
    for side in ("left", "right"):
        side_lanes: list[int | None] = []
        for i, feature in enumerate(features):
            names = [f"{side}_neighbor", f"{side}_neighbors"]
            stated = [name for name in names if name in feature]
            if not stated:
                side_lanes.append(None)
                continue
            found = [j for name in stated for j in indices(feature[name]) if j != i]
            side_lanes.append(found[0] if found else -1)
        neighbours.append(side_lanes)
    if unknown:
        logger.debug("ignored %d lane ids that name no lane: %s", len(unknown), sorted(unknown)[:5])
    return successors, neighbours[0], neighbours[1]


def _id_list(ids: object) -> list[str]:
    """Feature ids as strings from one id, a list (or array) of ids, or of `{"feature_id": id}`
    dicts (Waymo's neighbours)."""
    if ids is None:
        return []
    if isinstance(ids, (str, bytes, int, np.integer, dict)):
        ids = [ids]
    elif isinstance(ids, np.ndarray):
        ids = ids.reshape(-1).tolist()
    out = []
    for item in ids:
        if isinstance(item, dict):
            item = item.get("feature_id", item.get("id"))
        if item is not None:
            out.append(str(item))
    return out


def _width(half_widths: object) -> float:
    """A lane's width [m] from its half widths `(P, 2)` [m] (left, right), else the default."""
    values = _float_array(half_widths)
    if values is None or values.ndim != 2 or values.shape[1] != 2:
        return DEFAULT_LANE_WIDTH
    total = values.sum(axis=1)
    total = total[np.isfinite(total) & (total > 0)]
    if not len(total):
        return DEFAULT_LANE_WIDTH
    return float(np.clip(np.median(total), MIN_LANE_WIDTH, MAX_LANE_WIDTH))


def _inside_road_edges(
    area: shapely.Geometry, edges: list[np.ndarray], centerlines: list[np.ndarray]
) -> shapely.Geometry:
    """`area` cut along the road edges (each widened to `2 * ROAD_EDGE_CUT`), keeping only the
    pieces a lane centreline runs through: what spills past a kerb is dropped."""
    cut = shapely.union_all([shapely.LineString(edge).buffer(ROAD_EDGE_CUT) for edge in edges])
    pieces = shapely.get_parts(shapely.difference(area, cut))
    lines = shapely.MultiLineString([line for line in centerlines])
    kept = [piece for piece in pieces if piece.intersects(lines)]
    # the cut itself, where it runs between two kept pieces, stays drivable (a lane marking
    # drawn as an edge, a median's end)
    return shapely.union_all(kept).buffer(ROAD_EDGE_CUT).intersection(area) if kept else area


def _read_lights(
    states: dict, lane_index: dict[str, int], lane_map: LaneMap | None, num_steps: int
) -> TrafficLights | None:
    """The traffic lights of `dynamic_map_states` (None when there is none).

    Each entry of type TRAFFIC_LIGHT (or without a type) gives its `stop_point` (else the start
    of its `lane`), the `lane` it controls (-1 where the id names no lane) and its state at each
    step (`state.object_state`, one name per step, `LIGHT_STATES`; padded with UNKNOWN to the
    log's `num_steps`). An entry with neither a stop point nor a known lane is left out."""
    points, lanes, rows = [], [], []
    dropped = 0
    for entry in states.values():
        if (
            not isinstance(entry, dict)
            or str(entry.get("type", "TRAFFIC_LIGHT")) != "TRAFFIC_LIGHT"
        ):
            continue
        lane_ids = _id_list(entry.get("lane"))
        lane = lane_index.get(lane_ids[0], -1) if lane_ids else -1
        point = _stop_point(entry.get("stop_point"))
        if point is None and lane >= 0 and lane_map is not None:
            point = lane_map.centerlines[lane][0]
        if point is None:
            dropped += 1
            continue
        state = entry.get("state", {})
        names = state.get("object_state", []) if isinstance(state, dict) else state
        row = np.full(num_steps, int(LightState.UNKNOWN), dtype=np.int8)
        for step, name in enumerate(list(names)[:num_steps]):
            key = name if isinstance(name, str) else _int_or_none(name)
            row[step] = int(LIGHT_STATES.get(key, LightState.UNKNOWN))
        points.append(point)
        lanes.append(lane)
        rows.append(row)
    if dropped:
        logger.debug("left out %d traffic lights with no stop point and no known lane", dropped)
    if not rows:
        return None
    return TrafficLights(stop_point=np.array(points), lane=np.array(lanes), state=np.array(rows))


def _read_stop_signs(
    features: dict, lane_index: dict[str, int], lane_map: LaneMap | None, num_steps: int
) -> TrafficLights | None:
    """The stop signs of the `STOP_SIGN` map features, as `TrafficLights` entries in the
    `LightState.STOP` state at every step (None when there is none).

    A sign gives one entry per lane of its `lane` list (ids of the lanes it controls) that the
    map holds; its stop point is the point of that lane's centreline nearest the sign's
    `position` (x, y[, z]), else the lane's end where the position is missing or not finite.
    A sign that names no known lane is left out (one debug line)."""
    points, lanes = [], []
    dropped = 0
    for feature in features.values():
        if not isinstance(feature, dict) or str(feature.get("type", "")) != "STOP_SIGN":
            continue
        controlled = [lane_index[i] for i in _id_list(feature.get("lane")) if i in lane_index]
        if lane_map is None or not controlled:
            dropped += 1
            continue
        position = _stop_point(feature.get("position"))
        for lane in dict.fromkeys(controlled):
            line = lane_map.centerlines[lane]
            if position is None:
                points.append(line[-1])
            else:
                points.append(closest_point(position, line))
            lanes.append(lane)
    if dropped:
        logger.debug("left out %d stop signs that name no known lane", dropped)
    if not points:
        return None
    state = np.full((len(points), num_steps), int(LightState.STOP), dtype=np.int8)
    return TrafficLights(stop_point=np.array(points), lane=np.array(lanes), state=state)


def _joined(*parts: TrafficLights | None) -> TrafficLights | None:
    """The entries of every `TrafficLights` in `parts`, in order (None when there is none)."""
    present = [part for part in parts if part is not None]
    if len(present) <= 1:
        return present[0] if present else None
    return TrafficLights(
        stop_point=np.concatenate([part.stop_point for part in present]),
        lane=np.concatenate([part.lane for part in present]),
        state=np.concatenate([part.state for part in present]),
    )


def _stop_point(value: object) -> np.ndarray | None:
    """The xy of a stop point `(>=2,)` (or the first finite row of `(N, >=2)`), or None."""
    xy = _float_array(value)
    if xy is None:
        return None
    xy = xy.reshape(-1, xy.shape[-1]) if xy.ndim >= 1 and xy.size else np.zeros((0, 2))
    if xy.shape[1] < 2:
        return None
    xy = xy[np.isfinite(xy[:, :2]).all(axis=1), :2]
    return xy[0].copy() if len(xy) else None


def _float_array(value: object) -> np.ndarray | None:
    """`value` as a float array, or None where it is None or holds no numbers."""
    if value is None:
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None


def _int_or_none(value: object) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def _distinct(points: np.ndarray) -> np.ndarray | None:
    """The finite xy points of a polyline `(P, >=2)` without repeats, or None if < 2 remain."""
    if points.ndim != 2 or points.shape[1] < 2:
        return None
    xy = points[:, :2]
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) < 2:
        return None
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
    xy = xy[keep]
    return xy if len(xy) >= 2 else None


def _outlines(area: shapely.Geometry) -> list[np.ndarray]:
    """The exterior outline `(P, 2)` of each polygon of `area`."""
    return [
        np.asarray(part.exterior.coords)[:-1, :2]
        for part in shapely.get_parts(area)
        if isinstance(part, shapely.Polygon) and not part.is_empty
    ]


def _polygon(points: object) -> shapely.Geometry | None:
    """A valid shapely polygon of a point list `(P, >=2)`, or None."""
    if points is None:
        return None
    xy = np.asarray(points, dtype=float)
    if xy.ndim != 2 or xy.shape[1] < 2 or len(xy) < 3 or not np.isfinite(xy[:, :2]).all():
        return None
    polygon = shapely.make_valid(shapely.Polygon(xy[:, :2]))
    return polygon if polygon.area > 1e-3 else None
