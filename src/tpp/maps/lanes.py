"""A lane map: centrelines, the lane graph, neighbours, speed limits, the drivable area and the
crosswalks.

Lanes are indexed `0..num_lanes-1`. Each centreline is a polyline in the travel direction,
densified to at most `MAX_SPACING` between points. Projection onto all lanes at once runs on flat
per-segment arrays and a KD-tree of segment midpoints, built once at construction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import shapely
from scipy.spatial import cKDTree

from tpp.errors import SceneError
from tpp.geometry import wrap_angle
from tpp.maps.drivable import DrivableField, crosswalk_shapes, crosswalks_on_road
from tpp.maps.polyline import (
    MIN_SEGMENT_LENGTH,
    arc_length,
    dedupe,
    densify,
    segment_projection,
)

MAX_SPACING = 2.0  # [m] the longest centreline segment kept
DRIVABLE_GROWTH = 0.05  # [m] the default drivable area is grown by this so adjacent lanes merge
HEADING_WEIGHT = 2.0  # [m/rad] heading error counted as distance when choosing a lane
NUM_CANDIDATES = 16  # nearest segment midpoints checked first per point (then 4x more, until exact)
SLIVER_CLOSING = 0.15  # [m] gaps up to twice this between drivable polygons are closed
GRID_CELL = 1.0  # [m] cell of the candidate grid that replaces most tree queries
GRID_MARGIN = 20.0  # [m] the grid reaches this far past the outermost segment midpoints
GRID_CANDIDATES = 8  # segments per grid cell
MAX_GRID_CELLS = 2_000_000
_SUCCESSOR_HEADING = math.radians(30.0)
_NEIGHBOUR_HEADING = math.radians(20.0)


@dataclass(frozen=True)
class _CandidateGrid:
    """Candidate segments per grid cell, the cells of `shape` `(nx, ny)` flat (cell = ix * ny +
    iy) from the corner `origin_x`, `origin_y` [m]: `candidates` `(nx * ny, k)`, and `radius`
    `(nx * ny,)` the distance from the cell centre to its k-th nearest segment midpoint [m]
    (every segment whose midpoint is closer is a candidate)."""

    origin_x: float
    origin_y: float
    shape: tuple[int, int]
    candidates: np.ndarray
    radius: np.ndarray
    half_diagonal: float

    @staticmethod
    def build(tree: cKDTree, k: int) -> _CandidateGrid | None:
        low = tree.mins - GRID_MARGIN
        shape = np.ceil((tree.maxes + GRID_MARGIN - low) / GRID_CELL).astype(int)
        if shape.prod() > MAX_GRID_CELLS:
            return None
        xs = low[0] + (np.arange(shape[0]) + 0.5) * GRID_CELL
        ys = low[1] + (np.arange(shape[1]) + 0.5) * GRID_CELL
        centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
        distance, candidates = tree.query(centres, k=k)
        distance = distance.reshape(len(centres), k)
        return _CandidateGrid(
            origin_x=float(low[0]),
            origin_y=float(low[1]),
            shape=(int(shape[0]), int(shape[1])),
            candidates=candidates.reshape(len(centres), k).astype(np.int32),
            radius=distance[:, -1].copy(),
            half_diagonal=GRID_CELL * math.sqrt(0.5),
        )

    def lookup(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Candidates `(N, k)` and radius `(N,)` of each point's cell; points off the grid get
        radius 0 (so the caller falls back to a tree query) and the first cell's candidates."""
        num_x, num_y = self.shape
        # one coordinate at a time; negative indices wrap to huge unsigned ones
        index_x = np.floor((points[:, 0] - self.origin_x) / GRID_CELL).astype(np.intp)
        index_y = np.floor((points[:, 1] - self.origin_y) / GRID_CELL).astype(np.intp)
        inside = (index_x.view(np.uintp) < num_x) & (index_y.view(np.uintp) < num_y)
        index_x *= num_y
        cell = np.add(index_x, index_y, out=index_x)
        if not inside.all():
            cell[~inside] = 0
            return self.candidates.take(cell, axis=0), np.where(inside, self.radius.take(cell), 0.0)
        return self.candidates.take(cell, axis=0), self.radius.take(cell)


@dataclass(frozen=True)
class LaneProjection:
    """Every point's closest lane. All arrays have shape `(num_points,)`.

    `lane`: lane index; `s`: arc length on that lane [m], in [0, length]; `offset`: signed lateral
    distance to the lane's centreline segment line, left positive [m]; `distance`: distance to the
    centreline [m] (= |offset| except past a lane's end or outside a corner); `lane_heading` [rad]
    there; `heading_error`: the given heading minus `lane_heading`, wrapped to [-pi, pi) (0 when no
    headings were given).
    """

    lane: np.ndarray
    s: np.ndarray
    offset: np.ndarray
    distance: np.ndarray
    lane_heading: np.ndarray
    heading_error: np.ndarray


class _SEG:
    """The rows of `LaneMap._segments`, one column per centreline segment: its start `X`, `Y`
    [m], unit direction `DIR_X`, `DIR_Y`, `LENGTH` [m], `HEADING` [rad], the step `DX`, `DY` to
    its end [m], `SPAN` its length at least `MIN_SEGMENT_LENGTH` (as
    `segment_projection` takes it), the arc length `S` [m] of its start on its lane,
    `SAFE_LENGTH` its length at least 1e-9 m, and `NORMAL_X`, `NORMAL_Y` its unit left normal.
    The rows a candidate search reads come first. Plain ints, not an `IntEnum`: they index arrays
    in every lookup, where an enum member costs a lookup and a conversion each time."""

    X = 0
    Y = 1
    DIR_X = 2
    DIR_Y = 3
    LENGTH = 4
    HEADING = 5
    DX = 6
    DY = 7
    SPAN = 8
    S = 9
    SAFE_LENGTH = 10
    NORMAL_X = 11
    NORMAL_Y = 12
    COUNT = 13


_NUM_SEARCH_ROWS = _SEG.HEADING + 1  # the rows of `_SEG` a candidate search reads
_NUM_PROJECTION_ROWS = _SEG.S + 1  # ... and a projection


MAX_KEPT_PATHS = 4096  # lane paths a map keeps (`LaneMap.path_through`)


@dataclass(frozen=True, eq=False)
class LaneMap:
    """Lanes and the drivable area. Build it with `LaneMap.from_centerlines`.

    `centerlines`: one `(num_points_i, 2)` polyline per lane [m]. `widths`: `(num_lanes,)` [m].
    `successors` / `predecessors`: the lane graph, a tuple of lane indices per lane.
    `left` / `right`: `(num_lanes,)` the same-direction neighbour lane, -1 for none.
    `speed_limits`: `(num_lanes,)` [m/s], NaN where unknown. `drivable`: a shapely geometry.
    `crosswalks`: one `(num_points_i, 2)` polygon outline per crosswalk [m] (none by default).
    Equality is identity (the arrays do not compare).
    """

    centerlines: tuple[np.ndarray, ...]
    widths: np.ndarray
    successors: tuple[tuple[int, ...], ...]
    predecessors: tuple[tuple[int, ...], ...]
    left: np.ndarray
    right: np.ndarray
    speed_limits: np.ndarray
    drivable: shapely.Geometry
    crosswalks: tuple[np.ndarray, ...] = ()
    # derived, flat over all segments of all lanes (segments of a lane are contiguous, in order)
    seg_start: np.ndarray = field(init=False, repr=False, compare=False)  # (S, 2)
    seg_end: np.ndarray = field(init=False, repr=False, compare=False)  # (S, 2)
    seg_lane: np.ndarray = field(init=False, repr=False, compare=False)  # (S,)
    seg_s: np.ndarray = field(init=False, repr=False, compare=False)  # (S,) s at segment start
    seg_length: np.ndarray = field(init=False, repr=False, compare=False)  # (S,)
    seg_heading: np.ndarray = field(init=False, repr=False, compare=False)  # (S,)
    lane_first_seg: np.ndarray = field(init=False, repr=False, compare=False)  # (L,)
    lane_num_segs: np.ndarray = field(init=False, repr=False, compare=False)  # (L,)
    seg_tree: cKDTree = field(init=False, repr=False, compare=False)
    _lengths: np.ndarray = field(init=False, repr=False, compare=False)
    _seg_key: np.ndarray = field(init=False, repr=False, compare=False)
    _lane_key: np.ndarray = field(init=False, repr=False, compare=False)
    _half_seg_max: float = field(init=False, repr=False, compare=False)
    _segments: np.ndarray = field(init=False, repr=False, compare=False)  # (_SEG.COUNT, S)
    _lane_span: np.ndarray = field(init=False, repr=False, compare=False)  # (L, 2) first, last seg
    _lane_reach: np.ndarray = field(init=False, repr=False, compare=False)  # (L, 2) key, length

    def __post_init__(self) -> None:
        num_lanes = len(self.centerlines)
        if num_lanes == 0:
            raise SceneError("LaneMap needs at least one lane")
        lines = tuple(np.asarray(c, dtype=float) for c in self.centerlines)
        for i, line in enumerate(lines):
            if line.ndim != 2 or line.shape[1] != 2 or len(line) < 2:
                raise SceneError(
                    f"lane {i}: centreline must have shape (>= 2, 2), got {line.shape}"
                )
            if not np.isfinite(line).all():
                raise SceneError(f"lane {i}: centreline has non-finite points")
            if not (np.diff(line, axis=0) != 0).any():
                raise SceneError(f"lane {i}: centreline has zero length (all points equal)")
        for name in ("widths", "left", "right", "speed_limits"):
            value = np.asarray(getattr(self, name))
            if value.shape != (num_lanes,):
                raise SceneError(
                    f"LaneMap.{name} must have shape ({num_lanes},), got {value.shape}"
                )
        limits = np.asarray(self.speed_limits, dtype=float)
        is_bad_limit = ~np.isnan(limits) & ~(np.isfinite(limits) & (limits >= 0))
        if is_bad_limit.any():
            bad = int(np.flatnonzero(is_bad_limit)[0])
            raise SceneError(
                f"lane {bad}: speed limit must be finite and >= 0 (NaN: unknown), got {limits[bad]}"
            )
        if len(self.successors) != num_lanes or len(self.predecessors) != num_lanes:
            raise SceneError("LaneMap.successors and predecessors need one entry per lane")
        set_ = object.__setattr__
        set_(self, "centerlines", lines)
        set_(self, "widths", np.asarray(self.widths, dtype=float))
        set_(self, "left", np.asarray(self.left, dtype=int))
        set_(self, "right", np.asarray(self.right, dtype=int))
        set_(self, "speed_limits", np.asarray(self.speed_limits, dtype=float))
        set_(self, "crosswalks", _checked_crosswalks(self.crosswalks))
        set_(self, "successors", tuple(tuple(int(j) for j in s) for s in self.successors))
        set_(self, "predecessors", tuple(tuple(int(j) for j in p) for p in self.predecessors))

        num_segs = np.array([len(line) - 1 for line in lines])
        s_cums = [arc_length(line) for line in lines]
        lengths = np.array([s[-1] for s in s_cums])
        seg_start = np.concatenate([line[:-1] for line in lines])
        seg_end = np.concatenate([line[1:] for line in lines])
        delta = seg_end - seg_start
        seg_lane = np.repeat(np.arange(num_lanes), num_segs)
        seg_s = np.concatenate([s[:-1] for s in s_cums])
        # a sorted key over all segments: lane i's s values shifted past every earlier lane
        lane_key = np.concatenate([[0.0], np.cumsum(lengths + 1.0)[:-1]])
        set_(self, "seg_start", seg_start)
        set_(self, "seg_end", seg_end)
        set_(self, "seg_lane", seg_lane)
        set_(self, "seg_s", seg_s)
        set_(self, "seg_length", np.linalg.norm(delta, axis=1))
        set_(self, "seg_heading", np.arctan2(delta[:, 1], delta[:, 0]))
        set_(self, "lane_first_seg", np.concatenate([[0], np.cumsum(num_segs)[:-1]]))
        set_(self, "lane_num_segs", num_segs)
        set_(self, "seg_tree", cKDTree(0.5 * (seg_start + seg_end)))
        unit = delta / np.maximum(self.seg_length, 1e-9)[:, None]
        set_(self, "_lengths", lengths)
        set_(self, "_seg_key", seg_s + lane_key[seg_lane])
        set_(self, "_lane_key", lane_key)
        set_(self, "_half_seg_max", 0.5 * float(self.seg_length.max()))
        step_x, step_y = seg_end[:, 0] - seg_start[:, 0], seg_end[:, 1] - seg_start[:, 1]
        rows = {
            _SEG.X: seg_start[:, 0],
            _SEG.Y: seg_start[:, 1],
            _SEG.DIR_X: unit[:, 0],
            _SEG.DIR_Y: unit[:, 1],
            _SEG.LENGTH: self.seg_length,
            _SEG.HEADING: self.seg_heading,
            _SEG.DX: step_x,
            _SEG.DY: step_y,
            _SEG.SPAN: np.maximum(np.sqrt(step_x * step_x + step_y * step_y), MIN_SEGMENT_LENGTH),
            _SEG.S: seg_s,
            _SEG.SAFE_LENGTH: np.maximum(self.seg_length, 1e-9),
            _SEG.NORMAL_X: -np.sin(self.seg_heading),
            _SEG.NORMAL_Y: np.cos(self.seg_heading),
        }
        set_(self, "_segments", np.stack([rows[row] for row in range(_SEG.COUNT)]))
        first_seg = self.lane_first_seg
        set_(self, "_lane_span", np.stack([first_seg, first_seg + num_segs - 1], axis=1))
        set_(self, "_lane_reach", np.stack([lane_key, lengths], axis=1))
        shapely.prepare(self.drivable)

    @classmethod
    def from_centerlines(
        cls,
        centerlines: Sequence[np.ndarray],
        widths: float | Sequence[float] | np.ndarray,
        *,
        successors: Sequence[Sequence[int]] | None = None,
        left: Sequence[int] | np.ndarray | None = None,
        right: Sequence[int] | np.ndarray | None = None,
        speed_limits: float | Sequence[float] | np.ndarray | None = None,
        drivable: shapely.Geometry | None = None,
        lane_polygons: Sequence[object] | None = None,
        connect_tol: float = 0.5,
        crosswalks: Sequence[np.ndarray] = (),
    ) -> LaneMap:
        """Build a map from centrelines in the travel direction, inferring what is not given.

        `widths`, `speed_limits`: one value or one per lane [m], [m/s] (speed limits default NaN).
        `successors` default: lane j follows lane i when i's end is within `connect_tol` [m] of j's
        start and their headings there agree within 30 deg. `predecessors` always come from
        `successors`. `left` / `right` default: the lane whose centreline lies about one width to
        that side at the lane's midpoint (within half a width), heading within 20 deg.
        `drivable` default: the union of `lane_polygons` if given, else of every centreline buffered
        by half its width (flat caps, filled at lane joints) and grown by `DRIVABLE_GROWTH`.
        `crosswalks`: polygon outlines `(P, 2)` [m]; the part of each that lies on the road
        (`tpp.maps.drivable.crosswalks_on_road`) joins the drivable area.
        """
        num_lanes = len(centerlines)
        if num_lanes == 0:
            raise SceneError("LaneMap needs at least one lane")
        lines = []
        for i, line in enumerate(centerlines):
            line = np.asarray(line, dtype=float)
            if line.ndim != 2 or line.shape[1] != 2:
                raise SceneError(
                    f"lane {i}: centreline must have shape (num_points, 2), got {line.shape}"
                )
            if not np.isfinite(line).all():
                raise SceneError(f"lane {i}: centreline has non-finite points")
            line = dedupe(line)
            if len(line) < 2:
                raise SceneError(f"lane {i}: centreline needs at least 2 distinct points")
            lines.append(densify(line, MAX_SPACING))
        widths_arr = np.broadcast_to(np.asarray(widths, dtype=float), (num_lanes,)).copy()
        if not (np.isfinite(widths_arr) & (widths_arr > 0)).all():
            bad = int(np.flatnonzero(~(np.isfinite(widths_arr) & (widths_arr > 0)))[0])
            raise SceneError(f"lane {bad}: width must be finite and > 0, got {widths_arr[bad]}")
        if speed_limits is None:
            limits = np.full(num_lanes, np.nan)
        else:
            limits = np.broadcast_to(np.asarray(speed_limits, dtype=float), (num_lanes,)).copy()

        if successors is None:
            succ = _infer_successors(lines, connect_tol)
        else:
            if len(successors) != num_lanes:
                raise SceneError(f"successors needs {num_lanes} entries, got {len(successors)}")
            succ = tuple(tuple(int(j) for j in s) for s in successors)
            for i, s in enumerate(succ):
                if any(not 0 <= j < num_lanes for j in s):
                    raise SceneError(f"lane {i}: successor index out of range in {s}")
        pred_lists: list[list[int]] = [[] for _ in range(num_lanes)]
        for i, s in enumerate(succ):
            for j in s:
                pred_lists[j].append(i)
        pred = tuple(tuple(p) for p in pred_lists)

        if left is None or right is None:
            inferred_left, inferred_right = _infer_neighbours(lines, widths_arr)
            left = inferred_left if left is None else left
            right = inferred_right if right is None else right
        left_arr = np.asarray(left, dtype=int).reshape(num_lanes)
        right_arr = np.asarray(right, dtype=int).reshape(num_lanes)

        if drivable is None:
            if lane_polygons is not None:
                drivable = shapely.union_all(list(lane_polygons))
            else:
                drivable = _default_drivable(lines, widths_arr, succ, pred)
        crosswalks = _checked_crosswalks(crosswalks)
        if crosswalks:
            drivable = crosswalks_on_road(drivable, crosswalks)
        return cls(
            centerlines=tuple(lines),
            widths=widths_arr,
            successors=succ,
            predecessors=pred,
            left=left_arr,
            right=right_arr,
            speed_limits=limits,
            drivable=drivable,
            crosswalks=crosswalks,
        )

    @property
    def num_lanes(self) -> int:
        return len(self.centerlines)

    @property
    def lengths(self) -> np.ndarray:
        """`(num_lanes,)` centreline lengths [m]."""
        return self._lengths

    def project(
        self,
        points: np.ndarray,
        headings: np.ndarray | None = None,
        num_candidates: int = NUM_CANDIDATES,
    ) -> LaneProjection:
        """The closest lane of every point `(N, 2)`.

        With `headings (N,)` [rad] the lane minimising `distance + 2.0 * |heading_error|` is chosen
        (an ego on a two-way road picks its own direction), else the closest. Candidates are the
        segments of the point's grid cell (`_CandidateGrid`), then those with the
        `num_candidates` nearest midpoints; a point whose candidates cannot prove the optimum is
        retried with 4x as many (at last all segments), so the answer is exact.
        """
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        num_points = len(points)
        if headings is not None:
            headings = np.asarray(headings, dtype=float)
            if headings.shape != (num_points,):
                headings = np.broadcast_to(headings, (num_points,))
        if num_points == 0:
            empty = np.zeros(0)
            return LaneProjection(np.zeros(0, int), empty, empty, empty, empty, empty)
        num_segs = len(self.seg_lane)
        k = num_candidates
        grid = self._candidate_grid if num_candidates == NUM_CANDIDATES else None
        if grid is not None:  # first round from the precomputed grid: no tree query
            cand, radius = grid.lookup(points)
            best_seg, best_cost = self._best_segments(points, headings, cand)
            # exact when no segment outside the cell's candidates can beat `cost`
            rows = np.flatnonzero(best_cost + self._half_seg_max + grid.half_diagonal >= radius)
            if not len(rows):
                return self._projection_on(points, headings, best_seg)
            # the rest from the tree, at the same count first: most of them need no more
        else:
            rows = np.arange(num_points)
            best_seg = np.zeros(num_points, dtype=int)
            best_cost = np.zeros(num_points)
        while len(rows):
            k = min(k, num_segs)
            sub_head = None if headings is None else headings[rows]
            if k == num_segs:  # exhaustive, in chunks to bound memory
                for chunk in np.array_split(np.arange(len(rows)), len(rows) * k // 1_000_000 + 1):
                    cand = np.broadcast_to(np.arange(num_segs), (len(chunk), num_segs))
                    head = None if sub_head is None else sub_head[chunk]
                    seg, cost = self._best_segments(points[rows[chunk]], head, cand)
                    best_seg[rows[chunk]], best_cost[rows[chunk]] = seg, cost
                break
            mid_dist, cand = self.seg_tree.query(points[rows], k=k)
            mid_dist, cand = mid_dist.reshape(len(rows), k), cand.reshape(len(rows), k)
            seg, cost = self._best_segments(points[rows], sub_head, cand)
            best_seg[rows], best_cost[rows] = seg, cost
            # a segment beating `cost` has its midpoint within `cost` + half its length
            rows = rows[mid_dist[:, -1] < cost + self._half_seg_max]
            k *= 4
        return self._projection_on(points, headings, best_seg)

    @cached_property
    def _candidate_grid(self) -> _CandidateGrid | None:
        """Each `GRID_CELL` cell's `NUM_CANDIDATES` nearest segment midpoints, built on first use
        (None for a map too large to grid)."""
        return _CandidateGrid.build(self.seg_tree, min(GRID_CANDIDATES, len(self.seg_lane)))

    def _best_segments(
        self, points: np.ndarray, headings: np.ndarray | None, cand: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The best of candidate segments `cand (N, k)` per point, and its cost."""
        at = self._segments[:_NUM_SEARCH_ROWS].take(cand, axis=1)  # (rows, N, k)
        rel = points.T[:, :, None] - at[_SEG.X : _SEG.Y + 1]  # (2, N, k) [x, y] from the start
        direction = at[_SEG.DIR_X : _SEG.DIR_Y + 1]
        product = rel * direction
        along = np.add(product[0], product[1], out=product[0])
        along = np.minimum(np.maximum(along, 0.0), at[_SEG.LENGTH])
        rel -= np.multiply(along, direction, out=product)  # from the closest point
        cost = np.hypot(rel[0], rel[1])
        if headings is not None:
            err = np.abs((headings[:, None] - at[_SEG.HEADING] + np.pi) % (2 * np.pi) - np.pi)
            cost += HEADING_WEIGHT * err
        best = cost.argmin(axis=1)
        best += np.arange(0, cost.size, cost.shape[1])  # flat indices
        return cand.take(best), cost.take(best)

    def _projection_on(
        self, points: np.ndarray, headings: np.ndarray | None, seg: np.ndarray
    ) -> LaneProjection:
        at = self._segments[:_NUM_PROJECTION_ROWS].take(seg, axis=1)  # (rows, N)
        # `segment_projection` onto each point's segment, from the segment's rows
        step, span = at[_SEG.DX : _SEG.DY + 1], at[_SEG.SPAN]
        rel = points.T - at[_SEG.X : _SEG.Y + 1]  # (2, N) [x, y] from the start
        product = rel * step  # [x dx, y dy]
        along = (product[0] + product[1]) / span
        np.multiply(step, rel[::-1], out=product)  # [dx y, dy x]
        lateral = (product[0] - product[1]) / span
        t = np.minimum(np.maximum(along / span, 0.0), 1.0)
        rel -= t * step  # from the closest point
        distance = np.hypot(rel[0], rel[1])
        lane_heading = at[_SEG.HEADING]
        if headings is None:
            heading_error = np.zeros(len(points))
        else:
            heading_error = wrap_angle(headings - lane_heading)
        return LaneProjection(
            lane=self.seg_lane.take(seg),
            s=at[_SEG.S] + t * at[_SEG.LENGTH],
            offset=lateral,
            distance=distance,
            lane_heading=lane_heading,
            heading_error=heading_error,
        )

    def pose_at(
        self, lane: np.ndarray, s: np.ndarray, offset: np.ndarray | float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Position `(N, 2)` and lane heading `(N,)` at arc length `s` [m] on `lane`, moved `offset`
        [m] along the lane's left normal. Past either end of a lane the centreline is extrapolated
        straight along its first / last segment."""
        lane = np.asarray(lane, dtype=int).reshape(-1)
        s = np.asarray(s, dtype=float).reshape(-1)
        if lane.shape != s.shape:
            lane, s = np.broadcast_arrays(lane, s)
        offset = np.asarray(offset, dtype=float)
        if offset.shape != lane.shape:
            offset = np.broadcast_to(offset, lane.shape)
        if lane.size and (lane.min() < 0 or lane.max() >= self.num_lanes):
            raise IndexError(f"lane index out of range [0, {self.num_lanes})")
        x, y, heading = self.pose_xy(lane, s, offset)
        return np.stack([x, y], axis=1), heading

    def pose_xy(
        self, lane: np.ndarray, s: np.ndarray, offset: np.ndarray | float = 0.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`pose_at` for valid lane indices `lane` and arc lengths `s` [m] and offsets [m] of
        broadcastable shapes, unchecked: `x`, `y` [m] and the lane heading [rad], each of the
        broadcast shape."""
        span, reach = self._lane_span.take(lane, axis=0), self._lane_reach.take(lane, axis=0)
        key = reach[..., 0] + np.minimum(np.maximum(s, 0.0), reach[..., 1])
        seg = self._seg_key.searchsorted(key, side="right") - 1
        seg = np.minimum(np.maximum(seg, span[..., 0]), span[..., 1])
        at = self._segments.take(seg, axis=1)  # (_SEG.COUNT, ...)
        t = (s - at[_SEG.S]) / at[_SEG.SAFE_LENGTH]
        x = at[_SEG.X] + t * at[_SEG.DX] + offset * at[_SEG.NORMAL_X]
        y = at[_SEG.Y] + t * at[_SEG.DY] + offset * at[_SEG.NORMAL_Y]
        return x, y, at[_SEG.HEADING]

    @cached_property
    def neighbours(self) -> np.ndarray:
        """`(num_lanes, 3)` each lane, its left and its right neighbour (-1: none)."""
        table = np.stack([np.arange(self.num_lanes), self.left, self.right], axis=1)
        table.setflags(write=False)
        return table

    @cached_property
    def drivable_field(self):
        """The signed distance field (`tpp.maps.drivable.DrivableField`) of the area footprints
        are tested against (`drivable_closed`), built on first use and kept."""

        return DrivableField.from_geometry(self.drivable_closed)

    def prepare(self) -> LaneMap:
        """Build the lazily computed lookups (drivable distance field, closed drivable area,
        projection grid) now, so that no planning call pays for them. Returns the map."""
        _ = self.drivable_field, self.drivable_closed, self._candidate_grid
        return self

    @cached_property
    def drivable_closed(self):
        """The drivable area with gaps narrower than 2 x SLIVER_CLOSING (between neighbouring lane
        polygons) closed,
        prepared for fast predicates: what a whole footprint is tested against."""
        import shapely

        closed = self.drivable.buffer(SLIVER_CLOSING).buffer(-SLIVER_CLOSING)
        shapely.prepare(closed)
        return closed

    def covers_footprints(self, corners: np.ndarray) -> np.ndarray:
        """Whether each box `(N, 4, 2)` lies wholly inside the (closed) drivable area: `(N,)`."""
        import shapely

        boxes = shapely.polygons(np.asarray(corners, dtype=float))
        return shapely.covers(self.drivable_closed, boxes)

    @cached_property
    def crosswalk_polygons(self) -> np.ndarray:
        """`(num_crosswalks,)` the crosswalks as shapely polygons, prepared."""
        polygons = crosswalk_shapes(self.crosswalks)
        shapely.prepare(polygons)
        return polygons

    def crosswalk_distance(self, points: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
        """`(N, C)` the distance [m] from each point `(N, 2)` to each crosswalk (0 inside it), of
        all crosswalks or the indices `which` `(C,)`."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        polygons = self.crosswalk_polygons if which is None else self.crosswalk_polygons[which]
        return shapely.distance(shapely.points(points)[:, None], polygons[None, :])

    def is_drivable(self, points: np.ndarray) -> np.ndarray:
        """`(N,)` whether each point `(N, 2)` lies inside the drivable area."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        return shapely.contains_xy(self.drivable, points[:, 0], points[:, 1])

    @cached_property
    def successors_by_turn(self) -> tuple[tuple[int, ...], ...]:
        """Each lane's successors, the straightest first: ordered by how far each successor
        lane turns from the lane's end heading to its own end heading [rad]."""
        _, end = _end_headings(list(self.centerlines))
        return tuple(
            tuple(sorted(nexts, key=lambda j, i=i: abs(wrap_angle(end[j] - end[i]))))
            for i, nexts in enumerate(self.successors)
        )

    @cached_property
    def straightest_successor(self) -> np.ndarray:
        """`(num_lanes,)` each lane's straightest successor (`successors_by_turn`), -1 where none."""
        return np.array([nexts[0] if nexts else -1 for nexts in self.successors_by_turn], dtype=int)

    def path_from(
        self, lane: int, s: float, length: float, choose: int = 0, by_turn: bool = False
    ) -> np.ndarray:
        """`(num_points, 2)` the centreline from `(lane, s)` on through successors (successor
        `choose % count` at each junction, of `successors_by_turn` if `by_turn` (the straightest
        first), else in the lane graph's order; stopping at a dead end or a loop back to the start
        lane after 1000 lanes), at least `length` [m] long when the lane graph allows."""
        return self.path_through(self.successor_chain(lane, s, length, choose, by_turn), s).copy()

    def successor_chain(
        self, lane: int, s: float, length: float, choose: int = 0, by_turn: bool = False
    ) -> list[int]:
        """The lanes `path_from` with the same arguments runs through, `lane` first."""
        successors = self.successors_by_turn if by_turn else self.successors
        lane = int(lane)
        chain = [lane]
        first = float(self._lengths[lane])
        covered = first - min(max(float(s), 0.0), first)  # np.clip, without its cost per call
        for _ in range(1000):
            if covered >= length or not successors[lane]:
                break
            nexts = successors[lane]
            lane = nexts[choose % len(nexts)]
            chain.append(lane)
            covered += self._lengths[lane]
        return chain

    def path_through(self, chain: list[int], s: float) -> np.ndarray:
        """`(num_points, 2)` the centreline of the lanes `chain` (each a successor of the one
        before) from arc length `s` [m] on the first; read-only, kept per map (a closed loop asks
        for the same lanes at every replan)."""
        key = (tuple(chain), float(s))
        path = self._paths_through.get(key)
        if path is None:
            path = self._path_through(chain, float(s))
            path.setflags(write=False)
            if len(self._paths_through) < MAX_KEPT_PATHS:
                self._paths_through[key] = path
        return path

    @cached_property
    def _paths_through(self) -> dict[tuple, np.ndarray]:
        return {}

    def _path_through(self, chain: list[int], s: float) -> np.ndarray:
        lane = chain[0]
        line = self.centerlines[lane]
        s_cum = arc_length(line)
        s = float(np.clip(s, 0.0, self._lengths[lane]))
        start, _ = self.pose_at(np.array([lane]), np.array([s]))
        pieces = [start, line[s_cum > s + 1e-6]] + [self.centerlines[k][1:] for k in chain[1:]]
        path = dedupe(np.concatenate(pieces, axis=0))
        if len(path) < 2:  # s at the very end of a dead-end lane: step back along its last segment
            path = np.concatenate([self.centerlines[chain[-1]][-2:-1], path])
        return path

    def speed_limit_at(self, lane: np.ndarray) -> np.ndarray:
        """`(N,)` speed limit [m/s] of each lane index, NaN where unknown."""
        return self.speed_limits[np.asarray(lane, dtype=int)]


def _end_headings(lines: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    start = np.array([np.arctan2(*(line[1] - line[0])[::-1]) for line in lines])
    end = np.array([np.arctan2(*(line[-1] - line[-2])[::-1]) for line in lines])
    return start, end


def _infer_successors(lines: list[np.ndarray], tol: float) -> tuple[tuple[int, ...], ...]:
    starts = np.array([line[0] for line in lines])
    ends = np.array([line[-1] for line in lines])
    start_heading, end_heading = _end_headings(lines)
    gap = np.linalg.norm(ends[:, None, :] - starts[None, :, :], axis=2)  # (L, L) end i -> start j
    turn = np.abs(wrap_angle(start_heading[None, :] - end_heading[:, None]))
    ok = (gap <= tol) & (turn < _SUCCESSOR_HEADING)
    np.fill_diagonal(ok, False)
    out = []
    for i in range(len(lines)):
        js = np.flatnonzero(ok[i])
        out.append(tuple(int(j) for j in js[np.argsort(gap[i, js], kind="stable")]))
    return tuple(out)


def _infer_neighbours(lines: list[np.ndarray], widths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    num_lanes = len(lines)
    left = np.full(num_lanes, -1)
    right = np.full(num_lanes, -1)
    seg_start = np.concatenate([line[:-1] for line in lines])
    seg_end = np.concatenate([line[1:] for line in lines])
    seg_lane = np.repeat(np.arange(num_lanes), [len(line) - 1 for line in lines])
    delta = seg_end - seg_start
    seg_heading = np.arctan2(delta[:, 1], delta[:, 0])
    tree = cKDTree(0.5 * (seg_start + seg_end))
    reach = 2.0 * float(widths.max()) + MAX_SPACING
    for i, line in enumerate(lines):
        s_cum = arc_length(line)
        k = int(np.clip(np.searchsorted(s_cum, 0.5 * s_cum[-1]) - 1, 0, len(line) - 2))
        frac = (0.5 * s_cum[-1] - s_cum[k]) / max(s_cum[k + 1] - s_cum[k], 1e-9)
        mid = line[k] + frac * (line[k + 1] - line[k])
        heading = np.arctan2(*(line[k + 1] - line[k])[::-1])
        tangent = np.array([np.cos(heading), np.sin(heading)])
        normal = np.array([-tangent[1], tangent[0]])
        segs = np.array(tree.query_ball_point(mid, reach), dtype=int)
        segs = segs[(seg_lane[segs] != i)]
        if len(segs) == 0:
            continue
        t, distance, _ = segment_projection(mid, seg_start[segs], seg_end[segs])
        # the closest segment of each other lane
        order = np.lexsort((distance, seg_lane[segs]))
        lanes_sorted = seg_lane[segs][order]
        keep = order[np.concatenate([[True], lanes_sorted[1:] != lanes_sorted[:-1]])]
        closest = seg_start[segs][keep] + t[keep, None] * delta[segs][keep]
        rel = closest - mid
        lateral = rel @ normal
        along = rel @ tangent
        other = seg_lane[segs][keep]
        width = 0.5 * (widths[i] + widths[other])
        aligned = np.abs(wrap_angle(seg_heading[segs][keep] - heading)) < _NEIGHBOUR_HEADING
        abeam = np.abs(along) < 0.5 * width
        for side, out in ((1.0, left), (-1.0, right)):
            miss = np.abs(side * lateral - width)
            ok = aligned & abeam & (miss < 0.5 * width)
            if ok.any():
                out[i] = int(other[ok][np.argmin(miss[ok])])
    return left, right


def _checked_crosswalks(crosswalks: Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
    """The crosswalk outlines as `(P, 2)` float arrays (the first two columns of each); one with
    fewer than 3 points or a non-finite one is a `SceneError`."""
    out = []
    for i, outline in enumerate(crosswalks):
        outline = np.asarray(outline, dtype=float)
        if outline.ndim != 2 or outline.shape[1] < 2 or len(outline) < 3:
            raise SceneError(f"crosswalk {i}: needs shape (>= 3, 2), got {outline.shape}")
        if not np.isfinite(outline[:, :2]).all():
            raise SceneError(f"crosswalk {i}: has non-finite points")
        out.append(outline[:, :2])
    return tuple(out)


def _default_drivable(
    lines: list[np.ndarray],
    widths: np.ndarray,
    successors: tuple[tuple[int, ...], ...],
    predecessors: tuple[tuple[int, ...], ...],
) -> shapely.Geometry:
    pieces = [
        shapely.LineString(line).buffer(0.5 * w + DRIVABLE_GROWTH, cap_style="flat")
        for line, w in zip(lines, widths)
    ]
    # discs at lane joints fill the wedge that flat caps leave where a lane bends into the next
    joints = [line[-1] for line, succ in zip(lines, successors) if succ]
    joints += [line[0] for line, pred in zip(lines, predecessors) if pred]
    joint_width = [w for w, succ in zip(widths, successors) if succ]
    joint_width += [w for w, pred in zip(widths, predecessors) if pred]
    if joints:
        discs = shapely.buffer(shapely.points(np.array(joints)), 0.5 * np.array(joint_width))
        pieces.extend(discs.tolist())
    return shapely.union_all(pieces)
