"""Read CommonRoad scenarios (`.xml`, `.xml.gz`) into a `SceneLog` with `commonroad-io`.

The planning problem's ego has no recording: it becomes a track valid only at step 0, and the
log's goal is the centre of the goal region.
"""

from __future__ import annotations

import contextlib
import gzip
import io
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import shapely

from tpp.data.logs import lane_route, make_log, smooth_tracks
from tpp.maps.lanes import LaneMap
from tpp.types import AgentType, SceneLog

EGO_ID = "ego"
EGO_EXTENT = (4.5, 2.0)  # [m] length, width: the planning problem gives no ego shape
DEFAULT_EXTENT = {
    AgentType.VEHICLE: (4.5, 2.0),
    AgentType.PEDESTRIAN: (0.7, 0.7),
    AgentType.CYCLIST: (1.8, 0.7),
    AgentType.STATIC: (1.0, 1.0),
}
_KINDS = {
    "pedestrian": AgentType.PEDESTRIAN,
    "bicycle": AgentType.CYCLIST,
    "motorcycle": AgentType.CYCLIST,
    "parkedVehicle": AgentType.STATIC,
    "constructionZone": AgentType.STATIC,
    "roadBoundary": AgentType.STATIC,
    "building": AgentType.STATIC,
    "pillar": AgentType.STATIC,
    "median_strip": AgentType.STATIC,
}


def load_commonroad(path: str | Path, *, smooth: bool = False, smooth_window: int = 9) -> SceneLog:
    """A CommonRoad scenario as a `SceneLog`.

    Tracks are the dynamic obstacles (time step = array index) plus the planning problem's ego,
    which is last and valid only at step 0; its route follows the lane graph to the goal region's
    centre when the goal lies ahead along successors (else `scene_at` heads straight for it). Lanes are the lanelets with their successor and
    same-direction neighbour ids. `smooth`: Savitzky–Golay smoothing of the recorded tracks
    (`tpp.data.logs.smooth_tracks`), for the noisy NGSIM recordings.
    """
    path = Path(path)
    scenario, problems = read_scenario(path)
    lane_map = _lane_map(scenario.lanelet_network)

    obstacles = list(scenario.dynamic_obstacles)
    problem = _first_problem(problems)
    last_step = 0
    for obstacle in obstacles:
        last_step = max(last_step, int(obstacle.initial_state.time_step))
        trajectory = getattr(obstacle.prediction, "trajectory", None)
        if trajectory is not None and trajectory.state_list:
            last_step = max(last_step, int(trajectory.state_list[-1].time_step))
    num_tracks = len(obstacles) + (problem is not None)
    num_steps = last_step + 1
    states = np.zeros((num_tracks, num_steps, 4))
    valid = np.zeros((num_tracks, num_steps), dtype=bool)
    extent = np.zeros((num_tracks, 2))
    kind = np.zeros(num_tracks, dtype=int)
    ids: list[str] = []
    for i, obstacle in enumerate(obstacles):
        kind[i] = _kind(obstacle.obstacle_type)
        extent[i] = _extent(obstacle.obstacle_shape, AgentType(kind[i]))
        ids.append(str(obstacle.obstacle_id))
        trajectory = getattr(obstacle.prediction, "trajectory", None)
        track_states = [obstacle.initial_state, *(trajectory.state_list if trajectory else [])]
        for state in track_states:
            step = int(state.time_step)
            if 0 <= step < num_steps:
                packed = _pack(state)
                if np.isfinite(packed).all():
                    states[i, step], valid[i, step] = packed, True

    if smooth:
        states = smooth_tracks(states, valid, window=smooth_window)

    goal = None
    if problem is not None:
        ego = num_tracks - 1
        initial = problem.initial_state
        states[ego, 0] = _pack(initial)
        valid[ego, 0] = int(getattr(initial, "time_step", 0)) == 0
        extent[ego] = EGO_EXTENT
        kind[ego] = AgentType.VEHICLE
        ids.append(EGO_ID if EGO_ID not in ids else f"{EGO_ID}_{problem.planning_problem_id}")
        goal = _goal_centre(problem, scenario.lanelet_network)
        if not valid[ego, 0]:
            raise ValueError(f"{path}: the planning problem's initial state is not at time step 0")
    elif not ids:
        raise ValueError(f"{path}: no planning problem and no dynamic obstacle to use as the ego")
    ego_index = num_tracks - 1 if problem is not None else int(np.argmax(valid.sum(axis=1)))
    if goal is None:
        goal = states[ego_index, np.flatnonzero(valid[ego_index])[-1], :2].copy()

    route = None
    if problem is not None and goal is not None and lane_map is not None:
        ego_state = states[ego_index, 0]
        route = lane_route(lane_map, ego_state[:2], float(ego_state[3]), goal)
    dt = float(scenario.dt) if getattr(scenario, "dt", None) else 0.1
    name = str(getattr(scenario, "scenario_id", "") or _stem(path))
    return make_log(
        (states, valid, extent, kind, ids),
        ego_index,
        lane_map=lane_map,
        speed_limits=lane_map.speed_limits if lane_map else np.empty(0),
        dt=dt,
        name=name,
        goal=goal,
        route=route,
    )


def read_scenario(path: Path) -> tuple[object, object]:
    try:
        from commonroad.common.file_reader import CommonRoadFileReader
    except ImportError as error:
        raise ImportError(
            "reading CommonRoad files needs commonroad-io: pip install 'tpp[commonroad]'"
        ) from error
    if not path.is_file():
        raise ValueError(f"no such CommonRoad file: {path}")
    with _plain_xml(path) as xml_path, _quiet():
        try:
            return CommonRoadFileReader(xml_path).open()
        except Exception as error:
            raise ValueError(f"{path}: not a readable CommonRoad scenario ({error})") from error


@contextlib.contextmanager
def _plain_xml(path: Path) -> Iterator[str]:
    """A path to the plain XML of `path`, decompressed into a temporary file when gzipped."""
    if not path.name.lower().endswith(".gz"):
        yield str(path)
        return
    handle, tmp = tempfile.mkstemp(suffix=".xml")
    try:
        with os.fdopen(handle, "wb") as out, gzip.open(path, "rb") as src:
            shutil.copyfileobj(src, out)
        yield tmp
    finally:
        os.unlink(tmp)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence commonroad-io's format notices (stdout prints and logging warnings)."""
    cr_logger = logging.getLogger("commonroad")
    level = cr_logger.level
    cr_logger.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        cr_logger.setLevel(level)


def _stem(path: Path) -> str:
    name = path.name
    for suffix in (".xml.gz", ".xml"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def _first_problem(problems: object) -> object | None:
    table = getattr(problems, "planning_problem_dict", None) or {}
    return table[min(table)] if table else None


def _pack(state: object) -> np.ndarray:
    position = np.asarray(getattr(state, "position", (np.nan, np.nan)), dtype=float).reshape(-1)
    if position.size < 2:  # a shape, not a point: take its centre
        centre = getattr(state.position, "center", None)
        position = np.asarray(centre if centre is not None else (np.nan, np.nan), dtype=float)
    speed = abs(_number(getattr(state, "velocity", 0.0)))
    yaw = _number(getattr(state, "orientation", 0.0))
    return np.array([position[0], position[1], speed, yaw], dtype=float)


def _number(value: object) -> float:
    """A float of a state value that may be an `Interval` (its midpoint) or None (NaN)."""
    if value is None:
        return np.nan
    if hasattr(value, "start") and hasattr(value, "end"):
        return 0.5 * (float(value.start) + float(value.end))
    return float(value)


def _kind(obstacle_type: object) -> AgentType:
    return _KINDS.get(str(getattr(obstacle_type, "value", obstacle_type)), AgentType.VEHICLE)


def _extent(shape: object, kind: AgentType) -> tuple[float, float]:
    length = getattr(shape, "length", None)
    width = getattr(shape, "width", None)
    if length is None and getattr(shape, "radius", None) is not None:
        length = width = 2.0 * float(shape.radius)
    default = DEFAULT_EXTENT[kind]
    size = [
        float(v) if v is not None and np.isfinite(v) and v > 0.05 else d
        for v, d in zip((length, width), default)
    ]
    return size[0], size[1]


def _lane_map(network: object) -> LaneMap | None:
    lanelets = [ll for ll in network.lanelets if len(_distinct(ll.center_vertices)) >= 2]
    if not lanelets:
        return None
    index = {ll.lanelet_id: i for i, ll in enumerate(lanelets)}
    centerlines = [_distinct(ll.center_vertices) for ll in lanelets]
    widths = []
    for ll in lanelets:
        gap = np.linalg.norm(np.asarray(ll.left_vertices) - np.asarray(ll.right_vertices), axis=1)
        widths.append(float(gap.mean()) if len(gap) and gap.mean() > 0.1 else 3.5)
    successors = tuple(
        tuple(index[j] for j in (ll.successor or []) if j in index) for ll in lanelets
    )

    def neighbour(ll: object, side: str) -> int:
        other = getattr(ll, f"adj_{side}")
        same = getattr(ll, f"adj_{side}_same_direction")
        return index.get(other, -1) if other is not None and same else -1

    left = np.array([neighbour(ll, "left") for ll in lanelets], dtype=int)
    right = np.array([neighbour(ll, "right") for ll in lanelets], dtype=int)
    polygons = [shapely.make_valid(ll.polygon.shapely_object) for ll in lanelets]
    return LaneMap.from_centerlines(
        centerlines,
        np.array(widths),
        successors=successors,
        left=left,
        right=right,
        speed_limits=np.full(len(lanelets), np.nan),
        drivable=shapely.union_all(polygons),
    )


def _distinct(vertices: object) -> np.ndarray:
    xy = np.asarray(vertices, dtype=float).reshape(-1, 2)
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) == 0:
        return xy
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
    return xy[keep]


def _goal_centre(problem: object, network: object) -> np.ndarray | None:
    """The centre of the goal region's position shapes, else of its goal lanelets, else None."""
    shapes = []
    for state in getattr(problem.goal, "state_list", []) or []:
        position = getattr(state, "position", None)
        geometry = getattr(position, "shapely_object", None)
        if geometry is not None and not geometry.is_empty:
            shapes.append(geometry)
    if not shapes:
        table = getattr(problem.goal, "lanelets_of_goal_position", None) or {}
        for lanelet_ids in table.values():
            for lanelet_id in lanelet_ids:
                lanelet = network.find_lanelet_by_id(lanelet_id)
                if lanelet is not None:
                    shapes.append(lanelet.polygon.shapely_object)
    if not shapes:
        return None
    centre = shapely.union_all(shapes).centroid
    return None if centre.is_empty else np.array([centre.x, centre.y])
