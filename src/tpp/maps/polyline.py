"""Vectorised polyline utilities. A polyline is a `(num_points, 2)` array of positions [m]."""

from __future__ import annotations

import numpy as np

MIN_SEGMENT_LENGTH = 1e-9  # [m] the shortest segment length divided by


def _as_polyline(poly: np.ndarray) -> np.ndarray:
    poly = np.asarray(poly, dtype=float)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 2:
        raise ValueError(f"a polyline must have shape (num_points >= 2, 2), got {poly.shape}")
    return poly


def _steps(poly: np.ndarray) -> np.ndarray:
    """`(num_points - 1,)` the length of each segment [m], one coordinate at a time."""
    step_x, step_y = poly[1:, 0] - poly[:-1, 0], poly[1:, 1] - poly[:-1, 1]
    return np.sqrt(step_x * step_x + step_y * step_y)


def dedupe(poly: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """The polyline without consecutive points closer than `tol` [m] (the first point is kept)."""
    poly = np.asarray(poly, dtype=float)
    if len(poly) < 2:
        return poly
    keep = np.empty(len(poly), bool)
    keep[0] = True
    np.greater(_steps(poly), tol, out=keep[1:])
    return poly[keep]


def arc_length(poly: np.ndarray) -> np.ndarray:
    """`(num_points,)` cumulative arc length [m], starting at 0."""
    poly = np.asarray(poly, dtype=float)
    out = np.zeros(max(len(poly), 1))
    _steps(poly).cumsum(out=out[1:])
    return out


def resample(poly: np.ndarray, spacing: float) -> np.ndarray:
    """`(num_out, 2)` points evenly spaced by at most `spacing` [m] along the polyline, both
    endpoints kept. Straight-line interpolation between the input points."""
    poly = _as_polyline(poly)
    if not spacing > 0:
        raise ValueError(f"resample spacing must be > 0, got {spacing}")
    s_cum = arc_length(poly)
    total = s_cum[-1]
    num = max(1, int(np.ceil(total / spacing - 1e-9)))
    s = _even(total, num)
    out = np.empty((num + 1, 2))
    out[:, 0] = np.interp(s, s_cum, poly[:, 0])
    out[:, 1] = np.interp(s, s_cum, poly[:, 1])
    return out


def _even(total: float, num: int) -> np.ndarray:
    """`np.linspace(0.0, total, num + 1)` for `total` >= 0 and `num` >= 1 (the same numbers, without
    its general set-up)."""
    s = np.arange(num + 1, dtype=float)
    step = total / num
    if step == 0:  # (as linspace: denormal steps)
        s /= num
        s *= total
    else:
        s *= step
    s[-1] = total
    return s


def densify(poly: np.ndarray, max_spacing: float) -> np.ndarray:
    """The polyline with every segment longer than `max_spacing` [m] split evenly; the input points
    are all kept, so the shape is unchanged."""
    poly = _as_polyline(poly)
    delta = np.diff(poly, axis=0)
    num_sub = np.maximum(1, np.ceil(np.linalg.norm(delta, axis=1) / max_spacing - 1e-9)).astype(int)
    seg = np.repeat(np.arange(len(delta)), num_sub)
    # fraction of the way along each segment for every new point
    first = np.concatenate([[0], np.cumsum(num_sub)[:-1]])
    frac = (np.arange(len(seg)) - first[seg]) / num_sub[seg]
    out = poly[seg] + frac[:, None] * delta[seg]
    return np.concatenate([out, poly[-1:]], axis=0)


def interpolate(
    poly: np.ndarray, s_cum: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Position `(N, 2)` and tangent heading `(N,)` [rad] at arc lengths `s` `(N,)` [m].

    `s_cum` is `arc_length(poly)`. Inside `[0, length]` the point lies on the polyline; before the
    start or beyond the end it is extrapolated linearly along the first / last segment (agents that
    drive off the end of a lane keep going straight). The heading is the segment's heading.
    """
    poly = np.asarray(poly, dtype=float)
    s_cum = np.asarray(s_cum, dtype=float)
    s = np.asarray(s, dtype=float)
    seg = np.clip(np.searchsorted(s_cum, s, side="right") - 1, 0, len(poly) - 2)
    start, end = poly[seg], poly[seg + 1]
    seg_len = np.maximum(s_cum[seg + 1] - s_cum[seg], MIN_SEGMENT_LENGTH)
    t = (s - s_cum[seg]) / seg_len
    delta_x, delta_y = end[..., 0] - start[..., 0], end[..., 1] - start[..., 1]
    xy = np.stack([start[..., 0] + t * delta_x, start[..., 1] + t * delta_y], axis=-1)
    return xy, np.arctan2(delta_y, delta_x)


def segment_projection(
    points: np.ndarray, start: np.ndarray, end: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project points onto segments, broadcasting `points (..., 2)` against `start`, `end` `(..., 2)`.

    Returns `t` (the clamped fraction along the segment, in [0, 1]), `distance` (to the closest
    point of the segment) and `lateral` (signed distance to the segment's line, left positive).
    """
    points, start, end = np.asarray(points, float), np.asarray(start, float), np.asarray(end, float)
    # one coordinate at a time: long inner loops instead of pairs
    delta_x, delta_y = end[..., 0] - start[..., 0], end[..., 1] - start[..., 1]
    seg_len = np.maximum(np.sqrt(delta_x * delta_x + delta_y * delta_y), MIN_SEGMENT_LENGTH)
    rel_x, rel_y = points[..., 0] - start[..., 0], points[..., 1] - start[..., 1]
    along = (rel_x * delta_x + rel_y * delta_y) / seg_len
    lateral = (delta_x * rel_y - delta_y * rel_x) / seg_len
    t = np.minimum(np.maximum(along / seg_len, 0.0), 1.0)
    distance = np.hypot(rel_x - t * delta_x, rel_y - t * delta_y)
    return t, distance, lateral


def stretch_near(poly: np.ndarray, points: np.ndarray, margin: float) -> np.ndarray:
    """The stretch of `poly` whose points lie within `margin` [m] of the bounding box of `points`
    `(N, 2)`, one point beyond at either end (the whole polyline when none does, or when that
    leaves fewer than two points): keeps projection onto a long route cheap."""
    if len(points) == 1:
        low, high = points[0] - margin, points[0] + margin
    else:
        low, high = points.min(0) - margin, points.max(0) + margin
    x, y = poly[:, 0], poly[:, 1]
    near = np.flatnonzero((x >= low[0]) & (x <= high[0]) & (y >= low[1]) & (y <= high[1]))
    if len(near) == 0:
        return poly
    first, last = max(near[0] - 1, 0), min(near[-1] + 2, len(poly))
    return poly[first:last] if last - first >= 2 else poly


def project(points: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact projection of `points (N, 2)` onto the closest segment of `poly`.

    Returns `s (N,)` arc length of the closest point (in [0, length]), `offset (N,)` signed
    distance to that segment's line (left of the travel direction positive; equal in size to the
    distance except past a corner or an end) and `heading (N,)` the segment's heading [rad].
    Cost `O(N * num_points)`; for many lanes use `LaneMap.project`.
    """
    poly = _as_polyline(poly)
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    start, end = poly[:-1], poly[1:]
    t, distance, lateral = segment_projection(points[:, None, :], start[None], end[None])
    best = np.argmin(distance, axis=1)  # (N,)
    rows = np.arange(len(points))
    s_cum = arc_length(poly)
    seg_len = np.diff(s_cum)
    s = s_cum[best] + t[rows, best] * seg_len[best]
    delta = end[best] - start[best]
    heading = np.arctan2(delta[:, 1], delta[:, 0])
    return s, lateral[rows, best], heading


def closest_point(point: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """`(2,)` [m] the point of `poly` nearest `point` `(2,)`."""
    s, _, _ = project(np.asarray(point, dtype=float)[None], poly)
    return interpolate(poly, arc_length(poly), s)[0][0]
