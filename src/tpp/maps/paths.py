"""Agent reference paths: one resampled polyline per agent, looked up by arc length.

Both the closed-loop agents (`tpp.sim.agents`) and the reactive predictor
(`tpp.prediction.reactive`) drive their agents along these.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

COARSE_STRIDE = 4  # vertices per coarse projection candidate
NEWTON_STEPS = 2  # projection refinements along the tangent


@dataclass(frozen=True)
class PathProjection:
    """Points against agent paths: `(N, A)` arrays from `AgentPaths.project` (every point on
    every path), `(..., A)` from `project_own` (each on its own).

    `s`: arc length of the path point found [m]; `lateral`: signed offset from it along the left
    normal [m]; `along`: the offset along the tangent that is left (about 0 once converged) [m];
    `tx`, `ty`: the path's unit tangent there.
    """

    s: np.ndarray
    lateral: np.ndarray
    along: np.ndarray
    tx: np.ndarray
    ty: np.ndarray


@dataclass(frozen=True)
class AgentPaths:
    """Reference paths resampled every `spacing` [m], one per agent.

    `x`, `y`: `(num_agents, num_points)` vertices [m]; `heading`: `(num_agents, num_points)` the
    heading at each vertex [rad] (the central-difference tangent, unwrapped, for `from_vertices`;
    the heading of the segment that starts there for `padded`); `tx`, `ty`: its unit vector;
    `length`: `(num_agents,)` each path's own length [m] (vertices past it are padding).
    """

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    tx: np.ndarray
    ty: np.ndarray
    length: np.ndarray
    spacing: float

    @staticmethod
    def from_vertices(xy: np.ndarray, spacing: float) -> AgentPaths:
        """From vertices `(num_agents, num_points >= 2, 2)` spaced `spacing` [m] along each path;
        past a path's end the vertices continue it straight."""
        grad = np.gradient(xy, axis=1)
        heading = np.unwrap(np.arctan2(grad[..., 1], grad[..., 0]), axis=1)
        return AgentPaths(
            x=np.ascontiguousarray(xy[..., 0]),
            y=np.ascontiguousarray(xy[..., 1]),
            heading=heading,
            tx=np.cos(heading),
            ty=np.sin(heading),
            length=np.full(xy.shape[0], (xy.shape[1] - 1) * spacing),
            spacing=spacing,
        )

    @staticmethod
    def padded(lines: list[np.ndarray], spacing: float, extra_points: int) -> AgentPaths:
        """From polylines `(n_i >= 2, 2)` spaced `spacing` [m], padded to a common length plus
        `extra_points` by repeating each one's last vertex (and its last segment's heading)."""
        lengths = np.array([len(line) for line in lines], dtype=int)
        num_points = int(lengths.max(initial=2)) + extra_points
        x, y, heading = (np.zeros((len(lines), num_points)) for _ in range(3))
        if lines:
            flat = np.concatenate(lines)  # every line's vertices, one after the other
            delta = np.diff(flat, axis=0)
            last = np.cumsum(lengths) - 1  # each line's last vertex
            flat_heading = np.delete(np.arctan2(delta[:, 1], delta[:, 0]), last[:-1])
            column = np.arange(num_points)
            is_line = column < lengths[:, None]  # the rest repeats the last vertex
            x[is_line], y[is_line] = flat[:, 0], flat[:, 1]
            x[~is_line] = np.repeat(flat[last, 0], num_points - lengths)
            y[~is_line] = np.repeat(flat[last, 1], num_points - lengths)
            is_segment = column < lengths[:, None] - 1  # and the last segment's heading
            heading[is_segment] = flat_heading
            heading[~is_segment] = np.repeat(
                flat_heading[np.cumsum(lengths - 1) - 1], num_points - lengths + 1
            )
        length = (lengths - 1) * spacing
        return AgentPaths(
            x=x,
            y=y,
            heading=heading,
            tx=np.cos(heading),
            ty=np.sin(heading),
            length=length,
            spacing=spacing,
        )

    @cached_property
    def points(self) -> np.ndarray:
        """The vertices `(num_agents, num_points, 2)` [m]."""
        return np.stack([self.x, self.y], axis=-1)

    @cached_property
    def complex_points(self) -> np.ndarray:
        """The vertices as `x + iy` `(num_agents, num_points)` [m]: gathering one number per
        vertex is several times faster than gathering a pair."""
        return self.x + 1j * self.y

    def rows(self, index: np.ndarray) -> AgentPaths:
        """The paths `index` alone, in that order."""
        return replace(
            self,
            **{f: getattr(self, f)[index] for f in ("x", "y", "heading", "tx", "ty", "length")},
        )

    def locate(
        self, s: np.ndarray, rows: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Flat index of the segment start and the fraction along it for `s` `(..., A)` on the
        paths `rows` (broadcast with `s`; by default path `a` for column `a`). The last segment
        is extrapolated (the fraction may exceed 1)."""
        num_paths, num_points = self.x.shape
        u = s * (1.0 / self.spacing)
        i = np.floor(u).astype(np.intp)
        np.clip(i, 0, num_points - 2, out=i)
        f = u - i
        i += (np.arange(num_paths) if rows is None else rows) * num_points
        return i, f

    @staticmethod
    def lerp(values: np.ndarray, i: np.ndarray, f: np.ndarray) -> np.ndarray:
        """`values` `(num_paths, num_points)` interpolated at the flat index `i` and fraction `f`."""
        flat = values.reshape(-1)
        v0 = flat.take(i)
        return v0 + f * (flat.take(i + 1) - v0)

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`x`, `y` [m] and heading [rad] at arc length `s` `(..., A)` [m] on each agent's path."""
        i, f = self.locate(s)
        heading = self.lerp(self.heading, i, np.minimum(f, 1.0))
        return self.lerp(self.x, i, f), self.lerp(self.y, i, f), heading

    def segment_pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions `(A, 2)` [m] at arc lengths `s` `(A,)` [m] held within each path's length,
        and the heading of the segment each lies on `(A,)` [rad]."""
        s = np.minimum(np.maximum(s, 0.0), self.length)
        num_points = self.x.shape[1]
        index = np.minimum((s / self.spacing).astype(int), num_points - 2)
        fraction = (s / self.spacing - index)[:, None]
        flat = np.arange(0, len(s) * num_points, num_points) + index  # (A,) into (A, P)
        points = self.points.reshape(-1, 2)
        xy = points[flat] * (1 - fraction) + points[flat + 1] * fraction
        return xy, self.heading.reshape(-1)[flat]

    def frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`x`, `y` [m] and the (nearly unit) tangent `tx`, `ty` at `s` `(..., A)` [m]."""
        i, f = self.locate(s)
        g = np.minimum(f, 1.0)
        return (
            self.lerp(self.x, i, f),
            self.lerp(self.y, i, f),
            self.lerp(self.tx, i, g),
            self.lerp(self.ty, i, g),
        )

    def project(
        self, points: np.ndarray, s_init: np.ndarray | None = None, num_steps: int = NEWTON_STEPS
    ) -> PathProjection:
        """`points` `(N, 2)` on every path, `(N, A)` arrays. Newton steps along the tangent from
        `s_init` `(N, A)` [m], by default from the nearest of every `COARSE_STRIDE`-th vertex."""
        num_agents = self.x.shape[0]
        px, py = points[:, 0, None], points[:, 1, None]
        if s_init is None:
            cx = self.x[:, ::COARSE_STRIDE].reshape(-1)  # (A * Pc,)
            cy = self.y[:, ::COARSE_STRIDE].reshape(-1)
            score = (cx**2 + cy**2) - 2.0 * (px * cx + py * cy)  # squared distance - |p|^2
            best = score.reshape(len(points), num_agents, -1).argmin(-1)  # (N, A)
            s_init = best * (COARSE_STRIDE * self.spacing)
        return self._refined(px, py, s_init, num_steps)

    def project_own(self, points: np.ndarray, num_steps: int = NEWTON_STEPS) -> PathProjection:
        """`points` `(..., A, 2)`, point `a` on path `a` alone (what `project` finds for it
        there): `(..., A)` arrays."""
        px, py = points[..., 0], points[..., 1]
        cx, cy = self.x[:, ::COARSE_STRIDE], self.y[:, ::COARSE_STRIDE]  # (A, Pc)
        score = (cx**2 + cy**2) - 2.0 * (px[..., None] * cx + py[..., None] * cy)
        s_init = score.argmin(-1) * (COARSE_STRIDE * self.spacing)  # (..., A)
        return self._refined(px, py, s_init, num_steps)

    def _refined(
        self, px: np.ndarray, py: np.ndarray, s: np.ndarray, num_steps: int
    ) -> PathProjection:
        """Newton steps along the tangent from arc lengths `s` toward the points `px`, `py`."""
        x, y, tx, ty = self.frame(s)
        dx, dy = px - x, py - y
        along = dx * tx + dy * ty
        for _ in range(num_steps):
            s = s + along
            x, y, tx, ty = self.frame(s)
            dx, dy = px - x, py - y
            along = dx * tx + dy * ty
        return PathProjection(s=s, lateral=tx * dy - ty * dx, along=along, tx=tx, ty=ty)
