"""Cross-check of our per-step collision and off-road tests against the CommonRoad drivability
checker (`commonroad-drivability-checker`, imported on first use).

For every simulated step of a rollout in a CommonRoad scenario's world frame:

- collision: the ego and every valid agent become `pycrcc.RectOBB` boxes; theirs is
  `ego.collide(agents)`, ours `collision_steps` (separating-axis test on the same boxes);
- off-road: theirs is the ego box not enclosed by the road, `obb_enclosure_polygons_static` against
  `create_road_polygons(scenario, "whole_polygon")` (the GPC union of the lane sections' hulls);
  ours is `offroad_steps` (a footprint corner outside the shapely union of the lanelet polygons:
  the scenario's lanelets alone, without the lanes the loader continues past the crop);
- road edge: theirs is the ego box touching the road-boundary obstacle
  (`create_road_boundary_obstacle(scenario, "obb_rectangles")`, thin boxes along the outline of
  that union, left open at lane ends without successor or predecessor), compared with our off-road
  test as well. It flags crossing the edge, not being wholly off the road or past a lane end.

`commonroad_dc.boundary` 2025.4 imports `commonroad.geometry.shape`, which commonroad-io 2026.1 no
longer has; it only needs it to wrap the boundary as a `StaticObstacle`, which we never ask for,
so a stand-in module is put in place while it is imported (and removed again).
"""

from __future__ import annotations

import contextlib
import sys
import types
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import shapely

from tpp.data.commonroad import lanelet_lane_map, read_scenario
from tpp.geometry import box_corners
from tpp.metrics.rollout import collision_steps, offroad_steps
from tpp.types import Rollout, SceneLog, State

FRAME_TOLERANCE = 1.0  # [m] how far the scenario's road may reach outside our drivable area

_INSTALL_HINT = "the drivability cross-check needs commonroad-dc: pip install 'tpp[commonroad]'"


def crosscheck(rollout: Rollout, scenario_path: str | Path) -> dict:
    """Compare our collision and off-road steps with the drivability checker's on `rollout`.

    `scenario_path`: the CommonRoad file the rollout was simulated in (its lanelet network gives
    their road; the agents come from the rollout). Returns, per test (`collision`, `offroad`,
    `road_edge`), the per-step `agreement` rate, the confusion counts `both`, `ours_only`,
    `theirs_only`, `neither` (summing to `steps`) and the steps where only one side fires, plus
    diagnostics of those steps: for collisions the closest agent's box distance (0 when touching
    or overlapping), for off-road the ego area outside our road and outside theirs [m^2].
    Raises ValueError when the rollout's map is not in the scenario's frame.
    """
    pycrcc, road_polygons, road_boundary, network = _their_road(Path(scenario_path))
    road_shape = _as_shapely(road_polygons)
    frame_offset = _frame_offset(rollout, road_shape)
    if frame_offset > FRAME_TOLERANCE:
        raise ValueError(
            f"{scenario_path}: the rollout's drivable area is {frame_offset:.1f} m off the "
            "scenario's road: not the same world frame"
        )
    from commonroad_dc.collision.trajectory_queries.trajectory_queries import (
        obb_enclosure_polygons_static,
    )

    ego_boxes = [_obb(pycrcc, row, rollout.ego_extent) for row in rollout.ego]
    their_collision = np.zeros(rollout.num_steps + 1, dtype=bool)
    for t, ego in enumerate(ego_boxes):
        agents = pycrcc.ShapeGroup()
        for a in np.flatnonzero(rollout.agent_valid[:, t]):
            agents.add_shape(_obb(pycrcc, rollout.agents[a, t], rollout.agent_extent[a]))
        their_collision[t] = agents.size() > 0 and ego.collide(agents)
    enclosure = [obb_enclosure_polygons_static(road_polygons, ego) for ego in ego_boxes]
    if any(is_error for _, is_error in enclosure):
        raise RuntimeError(f"{scenario_path}: the drivability checker's enclosure test failed")
    their_offroad = ~np.array([is_enclosed for is_enclosed, _ in enclosure], dtype=bool)
    their_edge = np.array([road_boundary.collide(ego) for ego in ego_boxes], dtype=bool)

    our_collision = collision_steps(rollout)
    lanelets, _ = lanelet_lane_map(network)
    on_lanelets = rollout if lanelets is None else replace(rollout, lane_map=lanelets)
    our_offroad = offroad_steps(on_lanelets)
    footprints = shapely.polygons(
        box_corners(rollout.ego[:, :2], rollout.ego[:, State.YAW], rollout.ego_extent)
    )
    collision = _compare(our_collision, their_collision)
    offroad = _compare(our_offroad, their_offroad)
    road_edge = _compare(our_offroad, their_edge)
    collision["gap_m"] = {
        str(t): _nearest_gap(rollout, footprints[t], t)
        for t in collision["ours_only_steps"] + collision["theirs_only_steps"]
    }
    our_road = getattr(on_lanelets.lane_map, "drivable", None)
    for result in (offroad, road_edge):
        result["outside_m2"] = {
            str(t): _outside_areas(footprints[t], our_road, road_shape)
            for t in result["ours_only_steps"] + result["theirs_only_steps"]
        }
    return {
        "scenario": str(scenario_path),
        "planner": rollout.planner,
        "steps": int(rollout.num_steps + 1),
        "frame_offset_m": frame_offset,
        "collision": collision,
        "offroad": offroad,
        "road_edge": road_edge,
    }


def constant_velocity_rollout(
    log: SceneLog, num_steps: int = 80, speed: float | None = None, yaw_offset: float = 0.0
) -> Rollout:
    """A `Rollout` of the log's recorded traffic with an ego that drives straight at constant speed
    from its first valid state, ignoring everyone: a source of collisions and road departures.

    `speed` [m/s]: None keeps the first state's; `yaw_offset` [rad] turns the heading away from it.
    Runs `num_steps` steps from the ego's first valid step, fewer when the recording ends sooner.
    """
    start = int(np.flatnonzero(log.valid[log.ego_index])[0])
    num_steps = max(0, min(num_steps, log.num_steps - 1 - start))
    x, y, initial_speed, yaw = log.states[log.ego_index, start]
    speed = initial_speed if speed is None else speed
    yaw = yaw + yaw_offset
    distance = speed * log.dt * np.arange(num_steps + 1)
    ego = np.column_stack(
        [
            x + distance * np.cos(yaw),
            y + distance * np.sin(yaw),
            np.full(num_steps + 1, speed),
            np.full(num_steps + 1, yaw),
        ]
    )
    tracks = np.array([i for i in range(log.num_tracks) if i != log.ego_index], dtype=int)
    window = slice(start, start + num_steps + 1)
    return Rollout(
        ego=ego,
        ego_extent=log.extent[log.ego_index].astype(float),
        ego_accel=np.zeros(num_steps),
        ego_yaw_rate=np.zeros(num_steps),
        agents=log.states[tracks, window],
        agent_valid=log.valid[tracks, window],
        agent_extent=log.extent[tracks].astype(float),
        agent_kind=log.kind[tracks],
        dt=log.dt,
        lane_map=log.lane_map,
        route=log.route,
        plan_ms=np.zeros(0),
        name=log.name,
        planner="constant_velocity",
    )


def _compare(ours: np.ndarray, theirs: np.ndarray) -> dict:
    both = int((ours & theirs).sum())
    neither = int((~ours & ~theirs).sum())
    return {
        "agreement": (both + neither) / len(ours),
        "both": both,
        "ours_only": int((ours & ~theirs).sum()),
        "theirs_only": int((~ours & theirs).sum()),
        "neither": neither,
        "ours_only_steps": np.flatnonzero(ours & ~theirs).tolist(),
        "theirs_only_steps": np.flatnonzero(~ours & theirs).tolist(),
    }


def _obb(pycrcc: types.ModuleType, state: np.ndarray, extent: np.ndarray) -> object:
    return pycrcc.RectOBB(
        float(extent[0]) / 2,
        float(extent[1]) / 2,
        float(state[State.YAW]),
        float(state[State.X]),
        float(state[State.Y]),
    )


def _nearest_gap(rollout: Rollout, footprint: shapely.Geometry, t: int) -> float:
    """Distance [m] from the ego's box to the nearest valid agent's box at step `t`."""
    valid = np.flatnonzero(rollout.agent_valid[:, t])
    if len(valid) == 0:
        return float("inf")
    agents = rollout.agents[valid, t]
    boxes = shapely.polygons(
        box_corners(agents[:, :2], agents[:, State.YAW], rollout.agent_extent[valid])
    )
    return float(shapely.distance(footprint, boxes).min())


def _outside_areas(
    footprint: shapely.Geometry, ours: shapely.Geometry | None, theirs: shapely.Geometry
) -> list[float]:
    """`[area outside our road, area outside theirs]` of the ego footprint [m^2]."""
    outside_ours = footprint.area if ours is None else footprint.difference(ours).area
    return [round(float(outside_ours), 4), round(float(footprint.difference(theirs).area), 4)]


def _frame_offset(rollout: Rollout, road: shapely.Geometry) -> float:
    """How far [m] the farthest vertex of their road lies outside the rollout's drivable area (0
    when the rollout has no map to compare): 0 in the same frame, since our area is the same
    lanelets' (and lanes that run off the crop go on, `tpp.maps.drivable.open_map_ends`)."""
    ours = getattr(rollout.lane_map, "drivable", None)
    if ours is None:
        return 0.0
    vertices = shapely.points(shapely.get_coordinates(road))
    return float(shapely.distance(ours, vertices).max(initial=0.0))


def _as_shapely(road_polygons: object) -> shapely.Geometry:
    """The union of a ShapeGroup of `pycrcc.Polygon`s as a shapely geometry."""
    pieces = [
        shapely.Polygon(polygon.vertices(), polygon.hole_vertices())
        for polygon in road_polygons.unpack()
    ]
    return shapely.union_all([shapely.make_valid(p) for p in pieces])


def _their_road(path: Path) -> tuple[types.ModuleType, object, object, object]:
    """`(pycrcc, road polygons, road boundary, lanelet network)` of a CommonRoad scenario, the
    polygons and the boundary ShapeGroups."""

    try:
        import commonroad_dc.pycrcc as pycrcc

        with _shape_module_stand_in():
            from commonroad_dc.boundary.boundary import (
                create_road_boundary_obstacle,
                create_road_polygons,
            )
    except ImportError as error:
        raise ImportError(_INSTALL_HINT) from error
    scenario, _ = read_scenario(path)
    polygons = create_road_polygons(scenario, method="whole_polygon", triangulate=False)
    boundary = create_road_boundary_obstacle(
        scenario, method="obb_rectangles", return_scenario_obstacle=False
    )
    return pycrcc, polygons, boundary, scenario.lanelet_network


@contextlib.contextmanager
def _shape_module_stand_in() -> Iterator[None]:
    """While importing `commonroad_dc.boundary`: a `commonroad.geometry.shape` module where
    commonroad-io has none (2026.1 moved its shapes to `commonroad.geometry.obstacle_shapes`)."""
    name = "commonroad.geometry.shape"
    try:
        __import__(name)
    except ImportError:
        pass
    else:
        yield
        return

    def unavailable(*args: object, **kwargs: object) -> None:
        raise NotImplementedError(f"{name} is missing from this commonroad-io")

    stand_in = types.ModuleType(name)
    for shape in ("Shape", "Polygon", "ShapeGroup", "Rectangle", "Circle"):
        setattr(stand_in, shape, type(shape, (), {"__init__": unavailable}))
    sys.modules[name] = stand_in
    try:
        yield
    finally:
        sys.modules.pop(name, None)
