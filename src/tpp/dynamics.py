"""Motion models: the dynamically extended unicycle (state `(x, y, v, yaw)`, input
`(accel, yaw_rate)`) for the ego and predictions, and the Intelligent Driver Model for the speed of
agents that follow a path."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tpp.geometry import wrap_angle
from tpp.maps.polyline import arc_length, resample
from tpp.types import State

__all__ = [
    "IDMParams",
    "controls_from_states",
    "fastest_drive",
    "idm_accel",
    "rollout",
    "step",
    "wrap_angle",
]


def rollout(initial: np.ndarray, controls: np.ndarray, dt: float) -> np.ndarray:
    """Integrate the unicycle (forward Euler on position with the step's start speed and yaw).

    initial: `(..., 4)` packed states; controls: `(..., num_steps, 2)` `[accel, yaw_rate]`.
    Speed is clipped at 0 (the unicycle does not reverse). Returns `(..., num_steps + 1, 4)`.
    """
    initial = np.asarray(initial, dtype=float)
    controls = np.asarray(controls, dtype=float)
    accel, yaw_rate = controls[..., 0], controls[..., 1]
    num_steps = controls.shape[-2]
    speed = np.empty((*accel.shape[:-1], num_steps + 1))
    speed[..., 0] = initial[..., State.V]
    for t in range(num_steps):
        speed[..., t + 1] = np.maximum(speed[..., t] + accel[..., t] * dt, 0.0)
    yaw = initial[..., State.YAW, None] + np.concatenate(
        [np.zeros((*yaw_rate.shape[:-1], 1)), np.cumsum(yaw_rate * dt, axis=-1)], axis=-1
    )
    step = speed[..., :-1] * dt
    x = initial[..., State.X, None] + np.concatenate(
        [np.zeros((*step.shape[:-1], 1)), np.cumsum(step * np.cos(yaw[..., :-1]), axis=-1)],
        axis=-1,
    )
    y = initial[..., State.Y, None] + np.concatenate(
        [np.zeros((*step.shape[:-1], 1)), np.cumsum(step * np.sin(yaw[..., :-1]), axis=-1)],
        axis=-1,
    )
    return np.stack([x, y, speed, yaw], axis=-1)


def step(state: np.ndarray, control: np.ndarray, dt: float) -> np.ndarray:
    """One step of `rollout`: `(..., 4)`, `(..., 2)` -> `(..., 4)`."""
    return rollout(state, np.asarray(control)[..., None, :], dt)[..., -1, :]


def controls_from_states(states: np.ndarray, dt: float) -> np.ndarray:
    """The `(accel, yaw_rate)` that take each step to the next: `(..., T+1, 4)` -> `(..., T, 2)`."""
    accel = np.diff(states[..., State.V], axis=-1) / dt
    yaw_rate = wrap_angle(np.diff(states[..., State.YAW], axis=-1)) / dt
    return np.stack([accel, yaw_rate], axis=-1)


MOVING_SPEED = 1.0  # [m/s] a road user at least this fast counts as moving
HEADING_SPEED = 0.1  # [m/s] below it a heading is undefined (held, not steered)


@dataclass(frozen=True)
class IDMParams:
    """Intelligent Driver Model parameters (Treiber et al. 2000)."""

    max_accel: float = 1.5  # [m/s^2]
    comfort_decel: float = 2.0  # [m/s^2]
    time_headway: float = 1.2  # [s]
    min_gap: float = 2.0  # [m]
    exponent: float = 4.0
    max_decel: float = 8.0  # [m/s^2] the hardest braking applied


def idm_accel(
    speed: np.ndarray,
    desired_speed: np.ndarray,
    gap: np.ndarray,
    closing_speed: np.ndarray,
    params: IDMParams,
    *,
    max_accel: np.ndarray | float | None = None,
    time_headway: np.ndarray | float | None = None,
) -> np.ndarray:
    """IDM acceleration [m/s^2], elementwise (all arguments broadcast); `gap` = inf for no leader.

    `max_accel` [m/s^2] and `time_headway` [s] override `params`' per agent or per mode.
    """
    max_accel = params.max_accel if max_accel is None else max_accel
    time_headway = params.time_headway if time_headway is None else time_headway
    inv_sqrt_ab = 1.0 / (2.0 * np.sqrt(params.max_accel * params.comfort_decel))
    desired_gap = np.maximum(speed * (time_headway + closing_speed * inv_sqrt_ab), 0.0)
    desired_gap += params.min_gap
    interaction = desired_gap / np.maximum(gap, 0.1)
    free = speed * (1.0 / np.maximum(desired_speed, 0.1))
    if params.exponent == 4.0:
        free = free * free
        free *= free
    else:
        free = free**params.exponent
    accel = max_accel * (1.0 - free - interaction * interaction)
    return np.clip(accel, -params.max_decel, max_accel)


CURVATURE_WINDOW = 2.0  # [m] `fastest_drive` averages the path's turn over this length


def fastest_drive(
    path: np.ndarray,
    initial_speed: float,
    speed_limit: float,
    duration: float,
    max_accel: float,
    max_lat_accel: float,
    max_yaw_rate: float = np.inf,
    spacing: float = 0.25,
) -> float:
    """[m] the farthest a vehicle can drive along `path` `(num_points, 2)` [m] in `duration` [s]
    from `initial_speed` [m/s] on an empty road: at most `speed_limit`, `max_lat_accel` [m/s^2]
    and `max_yaw_rate` [rad/s] in the path's curves, accelerating at most `max_accel` [m/s^2].
    (Braking is not limited: slowing for curves ahead only lowers the bound, and the bound is
    an upper one.) Curvature is the turn of the path per arc length, over vertices resampled
    every `spacing` [m] and averaged over `CURVATURE_WINDOW`; past the path's end the road is
    straight."""

    points = resample(np.asarray(path, dtype=float), spacing)
    s = arc_length(points)
    heading = np.unwrap(np.arctan2(*np.diff(points, axis=0).T[::-1]))  # per segment
    heading = np.concatenate([heading[:1], heading])  # per vertex: the segment arriving
    # the turn over a window of `CURVATURE_WINDOW` metres around each vertex, per metre
    half = max(round(0.5 * CURVATURE_WINDOW / spacing), 1)
    ahead = np.minimum(np.arange(len(points)) + half, len(points) - 1)
    behind = np.maximum(np.arange(len(points)) - half, 0)
    curvature = np.abs(heading[ahead] - heading[behind]) / np.maximum(s[ahead] - s[behind], 1e-9)
    with np.errstate(divide="ignore"):
        cap = np.minimum(np.sqrt(max_lat_accel / curvature), max_yaw_rate / curvature)
    cap = np.minimum(cap, speed_limit)
    # forward pass: v^2 grows by at most 2 a ds, and never exceeds the curve cap
    speed = np.empty(len(points))
    speed[0] = initial_speed
    for i in range(1, len(points)):
        grown = np.sqrt(speed[i - 1] ** 2 + 2.0 * max_accel * (s[i] - s[i - 1]))
        speed[i] = min(grown, cap[i])
    # time along the path (trapezoid in 1/v), then straight road at the last speed, accelerating
    mean_speed = 0.5 * (speed[1:] + speed[:-1])
    elapsed = np.concatenate([[0.0], np.cumsum(np.diff(s) / np.maximum(mean_speed, 1e-6))])
    if elapsed[-1] >= duration:
        return float(np.interp(duration, elapsed, s))
    left, v = duration - elapsed[-1], speed[-1]
    to_limit = max(speed_limit - v, 0.0) / max_accel
    if left <= to_limit:
        return float(s[-1] + v * left + 0.5 * max_accel * left**2)
    return float(
        s[-1] + v * to_limit + 0.5 * max_accel * to_limit**2 + speed_limit * (left - to_limit)
    )
