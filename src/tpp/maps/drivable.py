"""A signed distance field of the drivable area on a grid, for fast off-road costs.

Built once per map (rasterise with shapely, then two Euclidean distance transforms); a lookup is
one array index per point, however many points the planner asks about.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RESOLUTION = 0.5  # [m] grid cell size
BORDER = 10.0  # [m] grid margin around the drivable area
OUTSIDE = -BORDER  # [m] the signed distance reported beyond the grid


@dataclass(frozen=True)
class DrivableField:
    """`signed`: `(nx, ny)` float32 distance to the drivable area's edge [m], positive inside,
    negative outside, at cell centres `origin + (i + 0.5, j + 0.5) * resolution`."""

    origin: np.ndarray
    resolution: float
    signed: np.ndarray

    @staticmethod
    def from_geometry(drivable, resolution: float = RESOLUTION) -> DrivableField:
        import shapely
        from scipy.ndimage import distance_transform_edt

        low_x, low_y, high_x, high_y = shapely.bounds(drivable)
        origin = np.array([low_x - BORDER, low_y - BORDER])
        shape = np.ceil((np.array([high_x, high_y]) + BORDER - origin) / resolution).astype(int)
        xs = origin[0] + (np.arange(shape[0]) + 0.5) * resolution
        ys = origin[1] + (np.arange(shape[1]) + 0.5) * resolution
        grid_x, grid_y = np.meshgrid(xs, ys, indexing="ij")
        inside = shapely.contains_xy(drivable, grid_x.ravel(), grid_y.ravel()).reshape(grid_x.shape)
        inner = distance_transform_edt(inside, sampling=resolution)
        outer = distance_transform_edt(~inside, sampling=resolution)
        # a cell centre sits half a cell from the boundary between cells
        signed = np.where(inside, inner - resolution / 2, -(outer - resolution / 2))
        return DrivableField(origin=origin, resolution=resolution, signed=signed.astype(np.float32))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """`(N, 2)` points -> `(N,)` signed distance to the drivable edge [m] (nearest cell)."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        index = np.floor((points - self.origin) / self.resolution).astype(np.intp)
        nx, ny = self.signed.shape
        is_on_grid = (
            (index[:, 0] >= 0) & (index[:, 0] < nx) & (index[:, 1] >= 0) & (index[:, 1] < ny)
        )
        out = np.full(len(points), OUTSIDE, dtype=float)
        out[is_on_grid] = self.signed[index[is_on_grid, 0], index[is_on_grid, 1]]
        return out
