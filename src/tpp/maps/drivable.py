"""A signed distance field of the drivable area on a grid, for fast off-road costs.

Built once per map: rasterise with shapely and take two Euclidean distance transforms, then replace
the distances of the cells near the edge by the exact distance to the area's boundary (a nearest
query over its segments), so that the edge lies where the polygons put it and not on a cell
boundary. A lookup interpolates bilinearly between the four nearest cell centres: a few array
indexings per point, however many points the planner asks about.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

RESOLUTION = 0.5  # [m] grid cell size
BORDER = 10.0  # [m] grid margin around the drivable area
OUTSIDE = -BORDER  # [m] the signed distance reported beyond the grid
EXACT_BAND = 2.0  # [m] cells whose rasterised distance is within this get the exact distance
MAX_CELLS = 8_000_000  # about the most cells: a larger area gets coarser ones, to fit in memory


@dataclass(frozen=True)
class DrivableField:
    """`signed`: `(nx, ny)` float32 distance to the drivable area's edge [m], positive inside,
    negative outside, at cell centres `origin + (i + 0.5, j + 0.5) * resolution`. Cells are
    `RESOLUTION` wide, or wider where the area would need more than about `MAX_CELLS` of them."""

    origin: np.ndarray
    resolution: float
    signed: np.ndarray

    @staticmethod
    def from_geometry(drivable, resolution: float = RESOLUTION) -> DrivableField:
        import shapely
        from scipy.ndimage import distance_transform_edt

        low_x, low_y, high_x, high_y = shapely.bounds(drivable)
        origin = np.array([low_x - BORDER, low_y - BORDER])
        span = np.array([high_x, high_y]) + BORDER - origin
        if span.prod() / resolution**2 > MAX_CELLS:
            coarse = float(np.sqrt(span.prod() / MAX_CELLS))
            logging.getLogger(__name__).warning(
                "drivable area of %.0f m x %.0f m: off-road distances on %.1f m cells, not %.1f m",
                *span,
                coarse,
                resolution,
            )
            resolution = coarse
        shape = np.ceil((np.array([high_x, high_y]) + BORDER - origin) / resolution).astype(int)
        xs = origin[0] + (np.arange(shape[0]) + 0.5) * resolution
        ys = origin[1] + (np.arange(shape[1]) + 0.5) * resolution
        grid_x, grid_y = np.meshgrid(xs, ys, indexing="ij")
        inside = shapely.contains_xy(drivable, grid_x.ravel(), grid_y.ravel()).reshape(grid_x.shape)
        inner = distance_transform_edt(inside, sampling=resolution)
        outer = distance_transform_edt(~inside, sampling=resolution)
        # a cell centre sits half a cell from the boundary between cells
        signed = np.where(inside, inner - resolution / 2, -(outer - resolution / 2))
        near = np.abs(signed) <= EXACT_BAND
        if near.any():
            points = np.stack([grid_x[near], grid_y[near]], axis=1)
            exact = boundary_distance(drivable, points)
            signed[near] = np.where(inside[near], exact, -exact)
        return DrivableField(origin=origin, resolution=resolution, signed=signed.astype(np.float32))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """`(N, 2)` points -> `(N,)` signed distance to the drivable edge [m], interpolated
        bilinearly between cell centres; `OUTSIDE` beyond the grid."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        return self.signed_distance_xy(points[:, 0], points[:, 1])

    def signed_distance_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """`signed_distance` of the points with coordinates `x`, `y` `(...)` [m] -> `(...)`."""
        nx, ny = self.signed.shape
        # in units of cell centres, one coordinate at a time (long inner loops)
        cell_x = (np.asarray(x, dtype=float) - self.origin[0]) / self.resolution - 0.5
        cell_y = (np.asarray(y, dtype=float) - self.origin[1]) / self.resolution - 0.5
        low_x, low_y = np.floor(cell_x), np.floor(cell_y)
        fx, fy = cell_x - low_x, cell_y - low_y
        low_x, low_y = low_x.astype(np.intp), low_y.astype(np.intp)
        # negative indices wrap to huge unsigned ones: one comparison per axis
        is_on_grid = (low_x.view(np.uintp) < nx - 1) & (low_y.view(np.uintp) < ny - 1)
        corner = np.where(is_on_grid, low_x * ny + low_y, 0)  # flat index of (i, j)
        flat = self.signed.ravel()
        gx = 1 - fx
        bottom = flat.take(corner) * gx + flat.take(corner + ny) * fx
        corner += 1
        top = flat.take(corner) * gx + flat.take(corner + ny) * fx
        return np.where(is_on_grid, bottom * (1 - fy) + top * fy, OUTSIDE)


def boundary_distance(area, points: np.ndarray) -> np.ndarray:
    """`(N,)` distance [m] from each point `(N, 2)` to the nearest edge of the (multi)polygon
    `area`: a nearest query over the segments of its rings."""
    import shapely

    rings = shapely.get_parts(shapely.boundary(area))
    coords, ring = shapely.get_coordinates(rings, return_index=True)
    same_ring = ring[1:] == ring[:-1]
    segments = shapely.linestrings(
        np.stack([coords[:-1][same_ring], coords[1:][same_ring]], axis=1)
    )
    tree = shapely.STRtree(segments)
    _, distance = tree.query_nearest(
        shapely.points(points), return_distance=True, all_matches=False
    )
    return distance


def crosswalk_shapes(crosswalks) -> np.ndarray:
    """`(C,)` valid shapely polygons of the crosswalk outlines `(P, 2)` [m]."""
    import shapely

    return shapely.make_valid(
        np.array([shapely.Polygon(np.asarray(c)[:, :2]) for c in crosswalks], dtype=object)
    )


def crosswalks_on_road(drivable, crosswalks: tuple[np.ndarray, ...]):
    """`drivable` (a shapely geometry) with the part of each crosswalk outline `(P, 2)` [m] that
    lies on the road: the crosswalk within the convex hull of where it overlaps the drivable
    area, so the stretch between two lanes (a median's gap, an unmapped corner) joins and its
    ends on the pavement do not. A crosswalk off the drivable area adds nothing."""
    import shapely

    polygons = crosswalk_shapes(crosswalks)
    overlap = shapely.intersection(polygons, drivable)
    on_road = shapely.intersection(polygons, shapely.convex_hull(overlap))
    return shapely.union_all([drivable, *on_road[~shapely.is_empty(on_road)]])


OPEN_END_REACH = 200.0  # [m] how far a lane that runs off the map is continued
OPEN_END_PROBE = (1.0, 12.0)  # [m] the stretch past a lane's end where the road would go on
OPEN_END_PROBE_WIDTHS = 3.0  # lane widths across that stretch
OPEN_END_SEEN = 0.5  # [m^2] drivable area in the probe that means the road goes on there
OPEN_END_EDGE = 10.0  # [m] a lane end this near the map's outline (its convex hull) is at its edge


def open_map_ends(lane_map):
    """`lane_map` (a `tpp.maps.lanes.LaneMap`) with `open_ends` added to its drivable area."""
    import dataclasses

    drivable = open_ends(
        lane_map.drivable, lane_map.centerlines, lane_map.widths, lane_map.successors
    )
    return (
        lane_map
        if drivable is lane_map.drivable
        else dataclasses.replace(lane_map, drivable=drivable)
    )


def open_ends(drivable, centerlines, widths: np.ndarray, successors):
    """`drivable` (a shapely geometry) with every lane that runs off the map continued along
    its last heading at its width, `OPEN_END_REACH` [m] or until it meets the drivable area
    again. A lane runs off the map where it ends without a successor within `OPEN_END_EDGE` of
    the map's outline (the drivable area's convex hull) and no drivable area lies in the
    stretch `OPEN_END_PROBE` past its end, `OPEN_END_PROBE_WIDTHS` lane widths across: a
    recorded map's crop ends there, not the road, and a vehicle driving on is not off the road.
    A lane that ends inside the map (a dead end, a merge into a neighbour, a junction the map
    leaves out) is left as it is.

    `centerlines`: `(P_i, 2)` [m] per lane in the travel direction; `widths`: `(L,)` [m];
    `successors`: per lane, the indices of the lanes that follow it."""
    import shapely

    outline = shapely.boundary(shapely.convex_hull(drivable))
    extensions = []
    for line, width, after in zip(centerlines, widths, successors):
        end = np.asarray(line[-1], dtype=float)
        if len(after) or shapely.distance(outline, shapely.Point(end)) > OPEN_END_EDGE:
            continue
        delta = end - np.asarray(line[-2], dtype=float)
        direction = delta / max(float(np.hypot(*delta)), 1e-9)
        normal = np.array([-direction[1], direction[0]])
        near, far = OPEN_END_PROBE
        half = 0.5 * OPEN_END_PROBE_WIDTHS * float(width)
        probe = shapely.Polygon(
            [
                end + near * direction + half * normal,
                end + far * direction + half * normal,
                end + far * direction - half * normal,
                end + near * direction - half * normal,
            ]
        )
        if shapely.intersection(probe, drivable).area > OPEN_END_SEEN:
            continue
        half = 0.5 * float(width)
        strip = shapely.Polygon(
            [
                end + half * normal,
                end + OPEN_END_REACH * direction + half * normal,
                end + OPEN_END_REACH * direction - half * normal,
                end - half * normal,
            ]
        ).buffer(0.05)
        beyond = shapely.get_parts(shapely.difference(strip, drivable))
        if not len(beyond):
            continue
        # the piece that starts at the lane's end, up to where the strip meets the road again
        touching = beyond[shapely.distance(beyond, shapely.Point(end)) < 0.5 * width]
        extensions += list(touching[:1])
    if not extensions:
        return drivable
    return shapely.union_all([drivable, *extensions])
