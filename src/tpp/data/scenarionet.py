"""Read ScenarioNet scenario files (`.pkl`) into a `SceneLog`.

A ScenarioNet file is a pickled dict of numpy arrays and builtin containers. Pickle runs code on
load, so files are read with `RestrictedUnpickler`, which admits only the classes such a dict
needs and refuses everything else with `UnsafePickleError`.
"""

from __future__ import annotations

import logging
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from tpp.data.logs import make_log
from tpp.maps.lanes import LaneMap
from tpp.types import AgentType, SceneLog

logger = logging.getLogger(__name__)

DEFAULT_LANE_WIDTH = 3.5  # [m] for a lane without a polygon
MIN_LANE_WIDTH = 2.5  # [m]
MAX_LANE_WIDTH = 5.0  # [m]
CONNECT_TOL = 0.5  # [m] lane end to successor start
DEFAULT_DT = 0.1  # [s]

TRACK_KINDS = {
    "VEHICLE": AgentType.VEHICLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "CYCLIST": AgentType.CYCLIST,
    "TRAFFIC_CONE": AgentType.STATIC,
    "TRAFFIC_BARRIER": AgentType.STATIC,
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
    """A ScenarioNet scenario as a `SceneLog`: every track, the lanes and the ego (`sdc_id`).

    Lanes are the `map_features` of a type starting with "LANE"; successors are rebuilt from lane
    end and start points within `connect_tol` [m] (the files store no connectivity). The goal is
    the ego's last valid position.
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
    lane_map, limits = _read_lanes(
        data["map_features"], connect_tol, use_limits=dataset not in _PLACEHOLDER_LIMIT_DATASETS
    )
    return make_log(
        (states, valid, extent, kind, ids),
        ego_index,
        lane_map=lane_map,
        speed_limits=limits,
        dt=_read_dt(metadata),
        name=str(metadata.get("scenario_id", data.get("id", path.stem))),
    )


def _read_tracks(
    tracks: dict, path: Path
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Packed states `(num_tracks, num_steps, 4)`, valid, extent `(num_tracks, 2)`, kind, ids.

    Tracks without a valid step are left out."""
    rows = []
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
        kind = TRACK_KINDS.get(str(track.get("type", "")).upper(), AgentType.VEHICLE)
        first = int(np.flatnonzero(is_valid)[0])
        rows.append((str(track_id), packed, is_valid, _extent(state, first, kind), kind))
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
) -> tuple[LaneMap | None, np.ndarray]:
    """The `LaneMap` of the lane features (None when there is none) and each lane's limit [m/s]."""

    centerlines, widths, limits, pieces = [], [], [], []
    skipped = 0
    for feature in features.values():
        if not str(feature.get("type", "")).startswith("LANE") or "polyline" not in feature:
            continue
        line = _distinct(np.asarray(feature["polyline"], dtype=float))
        if line is None:
            skipped += 1
            continue
        length = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        polygon = _polygon(feature.get("polygon"))
        if polygon is not None:
            width = float(np.clip(polygon.area / length, MIN_LANE_WIDTH, MAX_LANE_WIDTH))
            pieces.append(polygon)
        else:
            width = DEFAULT_LANE_WIDTH
            pieces.append(shapely.LineString(line).buffer(0.5 * width))
        limit_kmh = feature.get("speed_limit_kmh") if use_limits else None
        limit = float(limit_kmh) / 3.6 if limit_kmh is not None else np.nan
        centerlines.append(line)
        widths.append(width)
        limits.append(limit if np.isfinite(limit) and limit > 0 else np.nan)
    if skipped:
        logger.debug("skipped %d degenerate lane polylines", skipped)
    if not centerlines:
        return None, np.zeros(0)
    lane_map = LaneMap.from_centerlines(
        centerlines,
        np.array(widths),
        speed_limits=np.array(limits),
        drivable=shapely.union_all(pieces),
        connect_tol=connect_tol,
    )
    return lane_map, np.array(limits)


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


def _polygon(points: object) -> shapely.Geometry | None:
    """A valid shapely polygon of a point list `(P, >=2)`, or None."""
    if points is None:
        return None
    xy = np.asarray(points, dtype=float)
    if xy.ndim != 2 or xy.shape[1] < 2 or len(xy) < 3 or not np.isfinite(xy[:, :2]).all():
        return None
    polygon = shapely.make_valid(shapely.Polygon(xy[:, :2]))
    return polygon if polygon.area > 1e-3 else None
