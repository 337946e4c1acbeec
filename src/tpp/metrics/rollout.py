"""Metrics of one episode, every simulated step (not every replan)."""

from __future__ import annotations

import numpy as np

from tpp.geometry import box_corners, box_gap, boxes_overlap, circumradius, front_point
from tpp.maps.polyline import project
from tpp.types import LightState, Rollout, State, stands_at_stop_sign

APPEARED_S = 1.0  # [s] in the scene for less than this at first contact: "appeared"
CLOSE_GAP = 0.5  # [m] a step with another road user's box nearer than this is a close call
GAP_CAP = 10.0  # [m] clearances are capped at this (and "no one near" reads as it)
STOP_LINE_HALF_WIDTH = 2.0  # [m] a stop line's reach either side of its stop point (lane unknown)


def contacts(rollout: Rollout) -> np.ndarray:
    """`(num_agents, num_steps + 1)` bool: the ego's box overlaps each valid agent's box
    (symmetric SAT test)."""
    if rollout.agents.shape[0] == 0:
        return np.zeros((0, rollout.num_steps + 1), dtype=bool)
    return _ego_against_agents(boxes_overlap, rollout, False) & rollout.agent_valid


def _ego_against_agents(pairwise, rollout: Rollout, apart, within: float = 0.0) -> np.ndarray:
    """`pairwise(center, yaw, extent, other center, other yaw, other extent)` of the ego's box
    against every agent's at every step: `(num_agents, num_steps + 1)`, evaluated where the two
    boxes' circumcircles come within `within` [m] of each other and `apart` elsewhere (the value
    the caller takes for boxes at least that far apart)."""
    ego, agents = rollout.ego, rollout.agents  # (T+1, 4), (A, T+1, 4)
    radii = circumradius(rollout.ego_extent) + circumradius(rollout.agent_extent)  # (A,)
    centre_gap = np.linalg.norm(agents[..., :2] - ego[None, :, :2], axis=-1)  # (A, T+1)
    agent, step = np.nonzero(centre_gap <= radii[:, None] + within)  # NaN (invalid) never is
    out = np.full(centre_gap.shape, apart)
    out[agent, step] = pairwise(
        ego[step, :2],
        ego[step, State.YAW],
        rollout.ego_extent,
        agents[agent, step, :2],
        agents[agent, step, State.YAW],
        rollout.agent_extent[agent],
    )
    return out


def collision_steps(rollout: Rollout) -> np.ndarray:
    """`(num_steps + 1,)` bool: the ego touches any valid agent (`contacts`)."""
    return contacts(rollout).any(axis=0)


def clearance(rollout: Rollout) -> np.ndarray:
    """`(num_steps + 1,)` the gap [m] from the ego's box to the nearest valid agent's box
    (`tpp.geometry.box_gap`; 0 in contact), at most `GAP_CAP`."""
    out = np.full(rollout.num_steps + 1, GAP_CAP)
    if rollout.agents.shape[0] == 0:
        return out
    gap = _ego_against_agents(box_gap, rollout, np.inf, within=GAP_CAP)
    gap = np.where(rollout.agent_valid, gap, np.inf)
    gap = gap.min(axis=0)
    return np.minimum(gap, GAP_CAP)


def first_contact(rollout: Rollout) -> dict:
    """Where the ego first touches another road user, classed by the other's place in the ego's
    frame at that step: `appeared` (in the scene for less than `APPEARED_S`, a recorded track that
    starts beside the ego), `rear-ended` (behind the ego more than beside it, and faster),
    `front` (ahead more than beside it: the ego drives into it, or it cuts in close ahead) or
    `side`. Also the step, the other's offset [m] ahead and to the left, both speeds [m/s] and
    how long the other had been present [s]. `{"kind": "none"}` without a collision."""
    touching = contacts(rollout)
    steps = np.flatnonzero(touching.any(axis=0))
    if not len(steps):
        return {"kind": "none"}
    step = int(steps[0])
    ego = rollout.ego[step]
    other = int(np.flatnonzero(touching[:, step])[0])
    heading = np.array([np.cos(ego[State.YAW]), np.sin(ego[State.YAW])])
    offset = rollout.agents[other, step, :2] - ego[:2]
    ahead = float(offset @ heading)
    left = float(offset @ np.array([-heading[1], heading[0]]))
    absent = np.flatnonzero(~rollout.agent_valid[other, : step + 1])
    present_s = (step - int(absent[-1]) - 1 if len(absent) else step) * rollout.dt
    other_state = rollout.agents[other, step]
    speed_along = other_state[State.V] * np.cos(other_state[State.YAW] - ego[State.YAW])
    if len(absent) and present_s < APPEARED_S:
        kind = "appeared"
    elif -ahead >= abs(left) and speed_along > ego[State.V]:
        kind = "rear-ended"
    elif ahead >= abs(left):
        kind = "front"
    else:
        kind = "side"
    return {
        "kind": kind,
        "step": step,
        "ahead_m": round(ahead, 2),
        "left_m": round(left, 2),
        "ego_speed": round(float(ego[State.V]), 2),
        "other_speed": round(float(other_state[State.V]), 2),
        "other_present_s": round(present_s, 1),
    }


def offroad_steps(rollout: Rollout) -> np.ndarray:
    """`(num_steps + 1,)` bool: the ego's footprint is not wholly inside the drivable area (a box
    test, so a footprint that spans a traffic island with its corners on the road counts too)."""
    if rollout.lane_map is None:
        return np.zeros(rollout.num_steps + 1, dtype=bool)
    corners = box_corners(rollout.ego[:, :2], rollout.ego[:, State.YAW], rollout.ego_extent)
    return ~rollout.lane_map.covers_footprints(corners)


def coverage(
    positions: np.ndarray, cell: float = 2.0, sigma: float = 1.0, threshold: float = 0.1
) -> int:
    """Grid cells (`cell` metres square) whose Gaussian-kernel density of visited positions exceeds
    `threshold`, as BITS measures coverage. positions: `(num_steps, 2)` [m]."""
    positions = np.asarray(positions, dtype=float)
    low = np.floor((positions.min(0) - 3 * sigma) / cell) * cell
    high = positions.max(0) + 3 * sigma
    xs = np.arange(low[0], high[0] + cell, cell) + cell / 2
    ys = np.arange(low[1], high[1] + cell, cell) + cell / 2
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    density = np.zeros(len(grid))
    for chunk in np.array_split(positions, max(1, len(positions) // 256)):
        squared = ((grid[:, None] - chunk[None]) ** 2).sum(-1)
        density += np.exp(-squared / (2 * sigma**2)).sum(1)
    return int((density > threshold).sum())


def route_progress(rollout: Rollout) -> float:
    """Metres gained along the route (or the distance driven when there is none)."""
    return progress_along(rollout.ego[:, :2], rollout.route)


def progress_along(positions: np.ndarray, route: np.ndarray | None) -> float:
    """Metres gained along `route` from the first to the last of `positions` `(N, 2)` [m] (the
    distance driven through them when there is no route)."""
    positions = np.asarray(positions, dtype=float)
    if route is None:
        return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
    s, _, _ = project(positions[[0, -1]], route)
    return float(s[1] - s[0])


def red_light_violations(rollout: Rollout) -> int:
    """How many traffic lights the ego's front crossed the stop line of while red (0 without
    lights). A stop line runs across the light's lane at its stop point, half the lane's width
    either side (`STOP_LINE_HALF_WIDTH` where the lane is unknown, across the ego's heading),
    and is crossed by a front driving the lane's way (within `tpp.types.STOP_LINE_HEADING`) from before it
    to on or past it between two steps, the light red at the second."""
    lights = rollout.traffic_lights
    if lights is None or lights.num_lights == 0:
        return 0
    crossed = _crossed_lines(*_front_lines(rollout))
    crossed &= lights.state[:, 1 : rollout.ego.shape[0]] == LightState.RED
    return int(crossed.any(axis=1).sum())


def stop_sign_violations(rollout: Rollout) -> int:
    """How many stop signs' lines the ego's front crossed (as `red_light_violations` tells a
    crossing) without having stood at them first (`tpp.types.stands_at_stop_sign`) at some step up
    to the crossing (0 without stop signs)."""
    lights = rollout.traffic_lights
    if lights is None or not lights.is_stop_sign.any():
        return 0
    along, is_at = _front_lines(rollout)
    speed = rollout.ego[:, State.V]
    stood = is_at & stands_at_stop_sign(along, speed[None])
    has_stood = np.logical_or.accumulate(stood, axis=1)  # (L, T + 1)
    ran = _crossed_lines(along, is_at) & ~has_stood[:, 1:] & lights.is_stop_sign[:, None]
    return int(ran.any(axis=1).sum())


def _front_lines(rollout: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """`(L, T + 1)` the ego's front past each stop line [m] and whether it is at it
    (`TrafficLights.line_offsets`)."""
    yaw = rollout.ego[:, State.YAW]
    front = front_point(rollout.ego[:, :2], yaw, rollout.ego_extent[0])
    return rollout.traffic_lights.line_offsets(front, yaw, rollout.lane_map, STOP_LINE_HALF_WIDTH)


def _crossed_lines(along: np.ndarray, is_at: np.ndarray) -> np.ndarray:
    """`(L, T)` whether the ego's front crossed each stop line between steps t and t + 1 (of
    `_front_lines`): from before it to on or past it, at it at t + 1."""
    return (along[:, :-1] < 0.0) & (along[:, 1:] >= 0.0) & is_at[:, 1:]


def episode_metrics(rollout: Rollout) -> dict[str, float]:
    """Named metrics of one episode. Rates are percent of simulated steps; `close_rate` counts
    the steps with another road user's box nearer than `CLOSE_GAP` (contact included) and
    `min_clearance_m` is the smallest gap to one (`clearance`); `red_light_violations` counts
    the red lights the ego drove through (`red_light_violations`, 0 without lights) and
    `stop_sign_violations` the stop signs it drove through without stopping."""
    collided = collision_steps(rollout)
    offroad = offroad_steps(rollout)
    gap = clearance(rollout)
    dt = rollout.dt
    speed = rollout.ego[:, State.V]
    jerk = np.diff(rollout.ego_accel) / dt if len(rollout.ego_accel) > 1 else np.zeros(1)
    lat_accel = speed[:-1] * rollout.ego_yaw_rate
    plan_ms = rollout.plan_ms if len(rollout.plan_ms) else np.zeros(1)
    return {
        "steps": int(rollout.num_steps + 1),
        "collision_rate": float(collided.mean() * 100),
        "offroad_rate": float(offroad.mean() * 100),
        "has_collision": bool(collided.any()),
        "has_offroad": bool(offroad.any()),
        "close_rate": float((gap < CLOSE_GAP).mean() * 100),
        "min_clearance_m": float(gap.min()),
        "coverage": coverage(rollout.ego[:, :2]),
        "progress_m": route_progress(rollout),
        "red_light_violations": red_light_violations(rollout),
        "stop_sign_violations": stop_sign_violations(rollout),
        "mean_speed": float(speed.mean()),
        "jerk_rms": float(np.sqrt(np.mean(jerk**2))),
        "lat_accel_rms": float(np.sqrt(np.mean(lat_accel**2))),
        "plan_ms_p50": float(np.percentile(plan_ms, 50)),
        "plan_ms_p99": float(np.percentile(plan_ms, 99)),
    }
