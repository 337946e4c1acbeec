"""Read CommonRoad scenarios (`.xml`, `.xml.gz`) into a `SceneLog` with `commonroad-io`.

Every track is resampled to `LOG_DT` (CommonRoad scenarios come at 0.1 s, 0.04 s (inD), 0.2 s,
...). The chosen planning problem's ego has no recording: it becomes a track valid only at step 0;
an obstacle standing where the ego starts is taken for the ego and dropped from the agents. Static
obstacles stand at speed 0 over the whole log. The log's goal and the end of its route come from
the problem's goal region. Traffic lights are the lanelet network's, at the lanelets that
reference them (`read_traffic_lights`).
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
from dataclasses import replace
from pathlib import Path

import numpy as np
import shapely

from tpp.data.logs import lane_route, make_log, smooth_tracks
from tpp.geometry import wrap_angle
from tpp.maps.drivable import open_map_ends
from tpp.maps.lanes import LaneMap
from tpp.maps.polyline import closest_point
from tpp.types import AgentType, LightState, SceneLog, State, TrafficLights

LOG_DT = 0.1  # [s] the step of every log read here: that of the other sources and the predictors
EGO_ID = "ego"
EGO_EXTENT = (4.5, 2.0)  # [m] length, width: the planning problem gives no ego shape
EGO_MATCH_DISTANCE = 0.5  # [m] an obstacle this close to the ego's initial position ...
EGO_MATCH_HEADING = 0.2  # [rad] ... and heading this close to its initial heading is the ego
GOALLESS_ROUTE_LENGTH = 200.0  # [m] the lanes-ahead route of a goal region without a position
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
    "building": AgentType.STATIC,
    "pillar": AgentType.STATIC,
    "median_strip": AgentType.STATIC,
}
UNREAD_TYPES = ("roadBoundary",)  # obstacles the lane map's drivable area already stands for
# a CommonRoad light's state (`TrafficLightState` values) as ours; red-yellow still means stop
LIGHT_STATES = {
    "red": LightState.RED,
    "redYellow": LightState.RED,
    "yellow": LightState.YELLOW,
    "green": LightState.GREEN,
    "inactive": LightState.UNKNOWN,
}


def load_commonroad(
    path: str | Path,
    problem: int | str | None = None,
    *,
    smooth: bool = False,
    smooth_window: int = 9,
) -> SceneLog:
    """A CommonRoad scenario as a `SceneLog`, at `LOG_DT` steps.

    Tracks are the dynamic obstacles (time step = array index once resampled), the static ones
    (valid at every step, speed 0) and last the ego of planning problem `problem` (an id, else an
    index in id order; None: the lowest id), valid only at step 0. Obstacles of type
    `UNREAD_TYPES` are left out, and so are the egos of the other planning problems. An obstacle
    within `EGO_MATCH_DISTANCE` and `EGO_MATCH_HEADING` of the ego's initial state is the ego
    itself (criticality scenarios list it among the obstacles): it is dropped, its shape kept as
    the ego's, and its id noted in `metadata["ego_obstacle_dropped"]`. Lanes are the lanelets with
    their successor and same-direction neighbour ids. The goal and the route's end come from the
    goal region (`goal_and_route`). `smooth`: Savitzky–Golay smoothing (`smooth_window` steps of
    `LOG_DT`) of the recorded tracks (`tpp.data.logs.smooth_tracks`), for the noisy NGSIM
    recordings. Traffic lights: `read_traffic_lights`. `metadata` also names the planning
    problem and the scenario's own step [s].
    """
    path = Path(path)
    scenario, problems = read_scenario(path)
    lane_map, lanelet_ids = lanelet_lane_map(scenario.lanelet_network)
    if lane_map is not None:
        lane_map = open_map_ends(lane_map)
    planning = planning_problem(problems, problem, path)
    obstacles = [
        obstacle
        for obstacle in (*scenario.dynamic_obstacles, *scenario.static_obstacles)
        if _type_name(obstacle.obstacle_type) not in UNREAD_TYPES
    ]
    scenario_dt = float(scenario.dt) if getattr(scenario, "dt", None) else LOG_DT
    states, valid = _recorded_tracks(obstacles)
    metadata: dict = {"scenario_dt": scenario_dt}
    ego_extent = EGO_EXTENT
    if planning is not None:
        initial = planning.initial_state
        if int(getattr(initial, "time_step", 0)) != 0:
            raise ValueError(f"{path}: the planning problem's initial state is not at time step 0")
        metadata["planning_problem"] = int(planning.planning_problem_id)
        match = ego_obstacle(states[:, 0], valid[:, 0], _pack(initial))
        if match is not None:
            dropped = obstacles.pop(match)
            metadata["ego_obstacle_dropped"] = str(dropped.obstacle_id)
            ego_extent = _extent(dropped.obstacle_shape, AgentType.VEHICLE)
            states, valid = np.delete(states, match, axis=0), np.delete(valid, match, axis=0)
    elif not any(_is_dynamic(obstacle) for obstacle in obstacles):
        raise ValueError(f"{path}: no planning problem and no dynamic obstacle to use as the ego")
    states, valid = resample_tracks(states, valid, scenario_dt, LOG_DT)
    if smooth:
        states = smooth_tracks(states, valid, window=smooth_window)

    kind = np.array([_kind(obstacle) for obstacle in obstacles], dtype=int)
    extent = np.array(
        [_extent(o.obstacle_shape, AgentType(k)) for o, k in zip(obstacles, kind)], dtype=float
    ).reshape(-1, 2)
    ids = [str(obstacle.obstacle_id) for obstacle in obstacles]
    goal = route = None
    if planning is not None:
        ego_row = np.zeros((1, states.shape[1], 4))
        ego_row[0, 0] = _pack(planning.initial_state)
        ego_valid = np.zeros((1, states.shape[1]), dtype=bool)
        ego_valid[0, 0] = True
        states, valid = np.concatenate([states, ego_row]), np.concatenate([valid, ego_valid])
        extent = np.concatenate([extent, [ego_extent]])
        kind = np.append(kind, int(AgentType.VEHICLE))
        ids.append(EGO_ID if EGO_ID not in ids else f"{EGO_ID}_{planning.planning_problem_id}")
        goal, route = goal_and_route(planning, scenario.lanelet_network, lane_map, lanelet_ids)
        ego_index = len(ids) - 1
    else:  # the dynamic obstacle recorded longest
        recorded = np.array([_is_dynamic(obstacle) for obstacle in obstacles])
        ego_index = int(np.argmax(np.where(recorded, valid.sum(axis=1), -1)))
    name = str(getattr(scenario, "scenario_id", "") or _stem(path))
    log = make_log(
        (states, valid, extent, kind, ids),
        ego_index,
        lane_map=lane_map,
        speed_limits=lane_map.speed_limits if lane_map else np.empty(0),
        dt=LOG_DT,
        name=name,
        goal=goal,
        route=route,
        traffic_lights=read_traffic_lights(
            scenario.lanelet_network, lane_map, lanelet_ids, scenario_dt, states.shape[1]
        ),
    )
    return replace(log, metadata=metadata)


def read_traffic_lights(
    network: object,
    lane_map: LaneMap | None,
    lanelet_ids: tuple[int, ...],
    scenario_dt: float,
    num_steps: int,
) -> TrafficLights | None:
    """The traffic lights of a lanelet network, one entry per lanelet that references a light
    (`lanelet.traffic_lights`) and per light it references (None when there is none).

    The stop point is the middle of the lanelet's stop line projected onto its centreline, else
    the centreline's end; the state at each of the log's `num_steps` steps of `LOG_DT` is the
    light's cycle (`light_states`) at the scenario's step of `scenario_dt` [s] it falls in."""
    if lane_map is None:
        return None
    lanes = {lanelet_id: lane for lane, lanelet_id in enumerate(lanelet_ids)}
    lights = {int(light.traffic_light_id): light for light in network.traffic_lights}
    scenario_steps = np.floor(np.arange(num_steps) * LOG_DT / scenario_dt + 1e-6).astype(int)
    points, lane_of, rows = [], [], []
    for lanelet in network.lanelets:
        lane = lanes.get(int(lanelet.lanelet_id))
        referenced = [lights[i] for i in sorted(lanelet.traffic_lights or ()) if i in lights]
        if lane is None or not referenced:
            continue
        point = _stop_point(lanelet.stop_line, lane_map.centerlines[lane])
        for light in referenced:
            points.append(point)
            lane_of.append(lane)
            rows.append(light_states(light, scenario_steps))
    if not rows:
        return None
    return TrafficLights(stop_point=np.array(points), lane=np.array(lane_of), state=np.array(rows))


def light_states(light: object, time_steps: np.ndarray) -> np.ndarray:
    """`(len(time_steps),)` `LightState` ints of a CommonRoad traffic light at the scenario's
    time steps: its cycle of `(state, duration)` elements repeated from `time_offset` on (as
    commonroad-io's `get_state_at_time_step` reads it); UNKNOWN where the light or its cycle is
    inactive or it has no cycle."""
    cycle = getattr(light, "traffic_light_cycle", None)
    elements = list(getattr(cycle, "cycle_elements", None) or [])
    unknown = np.full(len(time_steps), int(LightState.UNKNOWN), dtype=np.int8)
    if not elements or not getattr(light, "active", True) or not getattr(cycle, "active", True):
        return unknown
    durations = np.array([int(element.duration) for element in elements])
    if durations.sum() <= 0:
        return unknown
    states = np.array(
        [
            int(LIGHT_STATES.get(_type_name(element.state), LightState.UNKNOWN))
            for element in elements
        ]
    )
    phase = (np.asarray(time_steps) - int(cycle.time_offset or 0)) % durations.sum()
    return states[np.searchsorted(np.cumsum(durations), phase, side="right")].astype(np.int8)


def _stop_point(stop_line: object, centerline: np.ndarray) -> np.ndarray:
    """`(2,)` where traffic stops on a lanelet: the middle of its stop line projected onto the
    centreline `(P, 2)`, else the centreline's end."""
    ends = [getattr(stop_line, name, None) for name in ("start", "end")]
    if any(end is None for end in ends):
        return centerline[-1].copy()
    middle = 0.5 * (np.asarray(ends[0], dtype=float) + np.asarray(ends[1], dtype=float))
    if middle.shape != (2,) or not np.isfinite(middle).all():
        return centerline[-1].copy()
    return closest_point(middle, centerline)


def planning_problem(problems: object, which: int | str | None, path: Path) -> object | None:
    """The planning problem `which` of a scenario: the one with that id, else (a whole number
    that is no id) the one at that index in id order; None: the lowest id (None when there is
    none). An unknown `which` is an error that names the ids present."""
    table = getattr(problems, "planning_problem_dict", None) or {}
    ids = sorted(table)
    if which is None:
        return table[ids[0]] if ids else None
    key = _whole_number(which)
    if key in table:
        return table[key]
    if key is not None and 0 <= key < len(ids):
        return table[ids[key]]
    present = ", ".join(str(i) for i in ids) or "none"
    raise ValueError(
        f"{path}: no planning problem {which!r}; the ids present are {present}"
        + (f" (or an index 0..{len(ids) - 1})" if ids else "")
    )


def _whole_number(value: int | str) -> int | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, np.integer)):
        return int(value)
    text = str(value).strip()
    return int(text) if text.lstrip("-").isdigit() else None


def ego_obstacle(start: np.ndarray, present: np.ndarray, ego: np.ndarray) -> int | None:
    """The obstacle that is the ego: of the obstacles' states `start (num_obstacles, 4)` at the
    ego's initial time step (`present (num_obstacles,)` where they exist), the closest within
    `EGO_MATCH_DISTANCE` of the ego's initial state `ego (4,)` and `EGO_MATCH_HEADING` of its
    heading; None when none is."""
    distance = np.linalg.norm(start[:, :2] - ego[:2], axis=1)
    heading = np.abs(wrap_angle(start[:, State.YAW] - ego[State.YAW]))
    fits = present & (distance <= EGO_MATCH_DISTANCE) & (heading <= EGO_MATCH_HEADING)
    if not fits.any():
        return None
    return int(np.flatnonzero(fits)[np.argmin(distance[fits])])


def resample_tracks(
    states: np.ndarray, valid: np.ndarray, dt_from: float, dt_to: float = LOG_DT
) -> tuple[np.ndarray, np.ndarray]:
    """Tracks `states (num_tracks, num_steps, 4)`, `valid (num_tracks, num_steps)` at steps of
    `dt_from` [s] resampled to steps of `dt_to` [s] over the same span (time 0 stays step 0).

    x, y and speed are interpolated linearly between the two recorded steps around each new
    time, the heading along the shorter turn between them (unwrapped); a new step is valid only
    when both are (one recorded step at the same time: that one). Unchanged when the steps agree.
    """
    if dt_from <= 0 or dt_to <= 0:
        raise ValueError(f"time steps must be positive, got {dt_from} s and {dt_to} s")
    if abs(dt_from - dt_to) <= 1e-9 * dt_to or states.shape[1] == 0:
        return states, valid
    num_from = states.shape[1]
    num_to = int(np.floor((num_from - 1) * dt_from / dt_to + 1e-6)) + 1
    at = np.arange(num_to) * (dt_to / dt_from)  # each new time in recorded steps
    nearest = np.rint(at)
    on_step = np.abs(at - nearest) < 1e-6
    lower = np.where(on_step, nearest, np.floor(at)).astype(int)
    upper = np.where(on_step, lower, np.minimum(lower + 1, num_from - 1))
    weight = np.where(on_step, 0.0, at - lower)
    before, after = states[:, lower], states[:, upper]
    out = before + weight[None, :, None] * (after - before)
    turn = wrap_angle(after[..., State.YAW] - before[..., State.YAW])
    out[..., State.YAW] = before[..., State.YAW] + weight[None] * turn
    both = valid[:, lower] & valid[:, upper]
    return np.where(both[..., None], out, 0.0), both


def _recorded_tracks(obstacles: list) -> tuple[np.ndarray, np.ndarray]:
    """`states (num_obstacles, num_steps, 4)` and `valid` of the obstacles at the scenario's own
    step: a dynamic obstacle where it has a finite state, a static one at every step (speed 0)."""
    moving = [o for o in obstacles if _is_dynamic(o)]
    last_step = 0
    for obstacle in moving:
        last_step = max(last_step, int(obstacle.initial_state.time_step))
        trajectory = getattr(obstacle.prediction, "trajectory", None)
        if trajectory is not None and trajectory.state_list:
            last_step = max(last_step, int(trajectory.state_list[-1].time_step))
    num_steps = last_step + 1
    states = np.zeros((len(obstacles), num_steps, 4))
    valid = np.zeros((len(obstacles), num_steps), dtype=bool)
    for i, obstacle in enumerate(obstacles):
        if not _is_dynamic(obstacle):
            packed = _pack(obstacle.initial_state)
            packed[State.V] = 0.0
            if np.isfinite(packed).all():
                states[i], valid[i] = packed, True
            continue
        trajectory = getattr(obstacle.prediction, "trajectory", None)
        for state in [obstacle.initial_state, *(trajectory.state_list if trajectory else [])]:
            step = int(state.time_step)
            packed = _pack(state)
            if 0 <= step < num_steps and np.isfinite(packed).all():
                states[i, step], valid[i, step] = packed, True
    return states, valid


def _is_dynamic(obstacle: object) -> bool:
    return hasattr(obstacle, "prediction")


def goal_and_route(
    planning: object, network: object, lane_map: LaneMap | None, lanelet_ids: tuple[int, ...]
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The log's goal `(2,)` and the ego's route `(num_points, 2)` from a planning problem's goal
    region (each None where it gives none).

    The goal is the centre of the region's position (`_goal_centre`). With goal lanelets, the
    route follows the lane graph through the region to the end of the goal lanelet farthest along
    it; else to the lane nearest the goal, ending past it (`lane_route`). A region without a
    position: the route follows the lanes ahead (the straightest successors) for
    `GOALLESS_ROUTE_LENGTH`, and the goal is its end. No route without a lane map.
    """
    initial = planning.initial_state
    start = _pack(initial)
    centre = _goal_centre(planning, network)
    if lane_map is None:
        return centre, None
    lanes = {lanelet_id: lane for lane, lanelet_id in enumerate(lanelet_ids)}
    yaw = float(start[State.YAW])
    routes = [
        lane_route(lane_map, start[:2], yaw, _middle(lane_map, lane), extra=lane_map.lengths[lane])
        for lane in (lanes[i] for i in _goal_lanelets(planning) if i in lanes)
    ]
    reached = [route for route in routes if route is not None]
    if reached:
        return centre, max(reached, key=_path_length)
    if centre is not None:
        return centre, lane_route(lane_map, start[:2], float(start[State.YAW]), centre)
    on = lane_map.project(start[None, :2], np.array([start[State.YAW]]))
    if on.distance[0] > lane_map.widths[int(on.lane[0])] or abs(on.heading_error[0]) > np.pi / 3:
        return None, None
    route = lane_map.path_from(int(on.lane[0]), float(on.s[0]), GOALLESS_ROUTE_LENGTH, by_turn=True)
    return route[-1].copy(), route


def _middle(lane_map: LaneMap, lane: int) -> np.ndarray:
    """The point halfway along a lane's centreline."""
    return lane_map.pose_at(np.array([lane]), np.array([0.5 * lane_map.lengths[lane]]))[0][0]


def _path_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


def _goal_lanelets(planning: object) -> list[int]:
    """The goal region's lanelet ids, in the order of its goal states."""
    table = getattr(planning.goal, "lanelets_of_goal_position", None) or {}
    return [int(i) for key in sorted(table) for i in table[key]]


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


def _type_name(obstacle_type: object) -> str:
    return str(getattr(obstacle_type, "value", obstacle_type))


def _kind(obstacle: object) -> AgentType:
    """An obstacle's `AgentType` by its CommonRoad type (vehicles by default); a static obstacle
    that is no pedestrian or cyclist is `STATIC` (a parked car included)."""
    kind = _KINDS.get(_type_name(obstacle.obstacle_type), AgentType.VEHICLE)
    if not _is_dynamic(obstacle) and kind == AgentType.VEHICLE:
        return AgentType.STATIC
    return kind


def _extent(shape: object, kind: AgentType) -> tuple[float, float]:
    length = getattr(shape, "length", None)
    width = getattr(shape, "width", None)
    if length is None and getattr(shape, "radius", None) is not None:
        length = width = 2.0 * float(shape.radius)
    if length is None and getattr(shape, "vertices", None) is not None:  # a polygon: its box
        vertices = np.asarray(shape.vertices, dtype=float).reshape(-1, 2)
        length, width = np.ptp(vertices, axis=0) if len(vertices) else (None, None)
    default = DEFAULT_EXTENT[kind]
    size = [
        float(v) if v is not None and np.isfinite(v) and v > 0.05 else d
        for v, d in zip((length, width), default)
    ]
    return size[0], size[1]


def lanelet_lane_map(network: object) -> tuple[LaneMap | None, tuple[int, ...]]:
    """The lane map of a lanelet network, its drivable area the lanelets' alone (the loader then
    opens the lanes that run off the crop, `tpp.maps.drivable.open_map_ends`), and the lanelet id
    of each of its lanes."""
    lanelets = [ll for ll in network.lanelets if len(_distinct(ll.center_vertices)) >= 2]
    if not lanelets:
        return None, ()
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
    lane_map = LaneMap.from_centerlines(
        centerlines,
        np.array(widths),
        successors=successors,
        left=left,
        right=right,
        speed_limits=np.full(len(lanelets), np.nan),
        drivable=shapely.union_all(polygons),
    )
    return lane_map, tuple(int(ll.lanelet_id) for ll in lanelets)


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
