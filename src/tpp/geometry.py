"""Planar geometry on arrays: angles, oriented boxes and their overlap and clearance."""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def front_point(xy: np.ndarray, yaw: np.ndarray, length) -> np.ndarray:
    """`(..., 2)` [m] the middle of the front of boxes `length` [m] long centred at `xy`
    `(..., 2)` and headed `yaw` `(...)` [rad]."""
    yaw = np.asarray(yaw, dtype=float)
    return np.asarray(xy, dtype=float) + 0.5 * np.asarray(length) * np.stack(
        [np.cos(yaw), np.sin(yaw)], axis=-1
    )


def box_corners(center: np.ndarray, yaw: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """Corners of oriented boxes, counter-clockwise from front-left.

    center: `(..., 2)`; yaw: `(...)`; extent: `(..., 2)` `[length, width]` (broadcastable).
    Returns `(..., 4, 2)`.
    """
    return np.stack(box_corners_xy(center, yaw, extent), axis=-1)


def box_corners_xy(
    center: np.ndarray, yaw: np.ndarray, extent: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`box_corners` as its x and y coordinates, `(..., 4)` each."""
    center, extent = np.asarray(center), np.asarray(extent)
    half_length, half_width = extent[..., 0] / 2, extent[..., 1] / 2
    cos, sin = np.cos(yaw), np.sin(yaw)
    forward_x, forward_y = cos * half_length, sin * half_length
    left_x, left_y = -sin * half_width, cos * half_width

    def corners(middle: np.ndarray, forward: np.ndarray, left: np.ndarray) -> np.ndarray:
        combos = [forward + left, -forward + left, -forward - left, forward - left]
        return middle[..., None] + np.stack(combos, axis=-1)

    return corners(center[..., 0], forward_x, left_x), corners(center[..., 1], forward_y, left_y)


def boxes_overlap(
    center_a: np.ndarray,
    yaw_a: np.ndarray,
    extent_a: np.ndarray,
    center_b: np.ndarray,
    yaw_b: np.ndarray,
    extent_b: np.ndarray,
) -> np.ndarray:
    """Whether oriented boxes overlap (separating-axis test, symmetric), elementwise over `...`.

    Shapes as in `box_corners`, broadcast together. Touching counts as overlap.
    """
    corners_a = box_corners(center_a, yaw_a, extent_a)
    corners_b = box_corners(center_b, yaw_b, extent_b)
    return _corners_overlap(corners_a, yaw_a, corners_b, yaw_b)


def _corners_overlap(
    corners_a: np.ndarray, yaw_a: np.ndarray, corners_b: np.ndarray, yaw_b: np.ndarray
) -> np.ndarray:
    """`boxes_overlap` from the boxes' corners `(..., 4, 2)` and headings `(...)`."""
    corners_a, corners_b = np.broadcast_arrays(corners_a, corners_b)
    yaw_a, yaw_b = np.broadcast_arrays(np.asarray(yaw_a, float), np.asarray(yaw_b, float))
    separated = np.zeros(corners_a.shape[:-2], dtype=bool)
    for yaw in (yaw_a, yaw_a + np.pi / 2, yaw_b, yaw_b + np.pi / 2):
        axis = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)[..., None, :]
        proj_a = (corners_a * axis).sum(-1)
        proj_b = (corners_b * axis).sum(-1)
        separated |= (proj_a.max(-1) < proj_b.min(-1)) | (proj_b.max(-1) < proj_a.min(-1))
    return ~separated


def covering_circles(length: np.ndarray, width: np.ndarray, num_circles: int = 3):
    """Circles along a box's long axis that together cover it.

    Returns `(offsets (num_circles, ...), radius (...))`: centre offsets along the heading [m],
    the circles first, and the common radius [m].
    """
    length = np.asarray(length, dtype=float)
    width = np.asarray(width, dtype=float)
    piece = length / num_circles
    fractions = (np.arange(num_circles) + 0.5) / num_circles - 0.5
    offsets = fractions.reshape((-1,) + (1,) * length.ndim) * length
    radius = np.hypot(piece / 2, width / 2)
    return offsets, radius


def circle_gap(
    center_a: np.ndarray,
    yaw_a: np.ndarray,
    extent_a: np.ndarray,
    center_b: np.ndarray,
    yaw_b: np.ndarray,
    extent_b: np.ndarray,
    num_circles: int = 3,
) -> np.ndarray:
    """The smallest gap between the covering circles of two boxes [m], negative where circles
    overlap.

    Each box is covered by `num_circles` circles along its length (`covering_circles`).
    Elementwise over broadcast `...` (centres `(..., 2)`, yaws `(...)`, extents `(..., 2)`);
    returns `(...)`. The circles lead the arrays, so every operation runs along the long
    broadcast axes, and the root is taken once, of the smallest squared distance."""
    extent_a, extent_b = np.asarray(extent_a, dtype=float), np.asarray(extent_b, dtype=float)
    center_a, center_b = np.asarray(center_a), np.asarray(center_b)
    num_batch = len(
        np.broadcast_shapes(
            *(x.shape[:-1] for x in (center_a, extent_a, center_b, extent_b)),
            np.shape(yaw_a),
            np.shape(yaw_b),
        )
    )

    def circles(center, yaw, extent):  # centres (C, ...) per axis, and the radius (...)
        offsets, radius = covering_circles(extent[..., 0], extent[..., 1], num_circles)
        offsets = offsets.reshape(
            (num_circles,) + (1,) * (num_batch + 1 - offsets.ndim) + offsets.shape[1:]
        )
        along = (np.cos(yaw), np.sin(yaw))
        return [center[..., axis] + offsets * along[axis] for axis in (0, 1)], radius

    a, radius_a = circles(center_a, yaw_a, extent_a)
    b, radius_b = circles(center_b, yaw_b, extent_b)
    squared = 0.0
    for a_axis, b_axis in zip(a, b):  # (circles of a, circles of b, ...)
        delta = a_axis[:, None] - b_axis[None, :]
        squared = squared + delta * delta
    smallest = squared.reshape(num_circles * num_circles, *squared.shape[2:]).min(0)
    return np.sqrt(smallest) - (radius_a + radius_b)


def box_gap(
    center_a: np.ndarray,
    yaw_a: np.ndarray,
    extent_a: np.ndarray,
    center_b: np.ndarray,
    yaw_b: np.ndarray,
    extent_b: np.ndarray,
) -> np.ndarray:
    """The exact distance between oriented boxes [m], 0 where they overlap (touching counts),
    elementwise over broadcast `...` (shapes as in `box_corners`): for boxes apart, the smallest
    distance from a corner of either to an edge of the other."""
    corners_a = box_corners(center_a, yaw_a, extent_a)
    corners_b = box_corners(center_b, yaw_b, extent_b)
    overlap = _corners_overlap(corners_a, yaw_a, corners_b, yaw_b)
    corners_a, corners_b = np.broadcast_arrays(corners_a, corners_b)
    gap = np.minimum(
        _corners_to_edges(corners_a, corners_b), _corners_to_edges(corners_b, corners_a)
    )
    return np.where(overlap, 0.0, gap)


def _corners_to_edges(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """`(...)` the smallest distance from `points` `(..., 4, 2)` to the edges of the quadrilateral
    `corners` `(..., 4, 2)`."""
    start = corners[..., None, :, :]  # (..., 1, 4 edges, 2)
    edge = np.roll(corners, -1, axis=-2)[..., None, :, :] - start
    offset = points[..., :, None, :] - start  # (..., 4 points, 4 edges, 2)
    along = (offset * edge).sum(-1) / np.maximum((edge * edge).sum(-1), 1e-12)
    nearest = np.clip(along, 0.0, 1.0)[..., None] * edge
    return np.sqrt(((offset - nearest) ** 2).sum(-1)).min(axis=(-1, -2))


def circumradius(extent: np.ndarray) -> np.ndarray:
    """Half a box's diagonal [m]: `(..., 2)` length, width -> `(...)`. Boxes whose centres are
    farther apart than the sum of theirs cannot touch."""
    extent = np.asarray(extent, dtype=float)
    return np.hypot(extent[..., 0], extent[..., 1]) / 2


def circle_reach(extent: np.ndarray, num_circles: int = 3) -> np.ndarray:
    """How far from a box's centre its covering circles reach [m]: `(..., 2)` -> `(...)`."""
    extent = np.asarray(extent)
    offsets, radius = covering_circles(extent[..., 0], extent[..., 1], num_circles)
    return np.abs(offsets).max(0) + radius
