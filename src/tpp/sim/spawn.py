"""Extra agents spawned around the ego at the start of an episode, to force interaction.

Spawned agents stand on lane centrelines near the ego, heading along their lane, at a speed from
which they can still stop before the ego and before whatever stands ahead of them, and, in the
ego's way, fast enough for the ego to stop behind them; in the simulation they drive their lane
with IDM (they have no logged future), so they react to the ego like every other reactive agent.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from tpp.types import AgentType, SceneLog, State

SPAWN_RADIUS = (8.0, 35.0)  # [m] from the ego
MIN_SPACING = 9.0  # [m] centre to centre, from the ego and every agent present
COMFORT_DECEL = 4.0  # [m/s^2] a spawned agent can stop short of the ego braking at this
EXTENT = (4.6, 1.9)  # [m] length, width
EGO_WAY_HALF_WIDTH = 2.5  # [m] a car this close to the ego's heading line is in its way
SPAWN_BATCH = 32  # candidate points tested together


def spawn_agents(log: SceneLog, step: int, count: int, seed: int = 0) -> SceneLog:
    """`log` with up to `count` extra vehicle tracks, valid at `step` only, near the ego."""
    if count <= 0 or log.lane_map is None:
        return log
    rng = np.random.default_rng(seed)
    lane_map = log.lane_map
    ego = log.states[log.ego_index, step]
    points = np.concatenate(lane_map.centerlines)
    lanes = np.repeat(np.arange(lane_map.num_lanes), [len(c) for c in lane_map.centerlines])
    distance = np.linalg.norm(points - ego[:2], axis=1)
    candidates = np.flatnonzero((distance > SPAWN_RADIUS[0]) & (distance < SPAWN_RADIUS[1]))
    present = np.concatenate([ego[None, :2], log.states[log.valid[:, step], step, :2]])
    occupied = list(present)
    chosen: list[np.ndarray] = []
    order = rng.permutation(candidates)
    # in the order drawn, a batch at a time: the spacing from those present and the lane
    # projection for all of a batch at once, the rest (against those chosen) one by one
    for batch in np.array_split(order, np.arange(SPAWN_BATCH, len(order), SPAWN_BATCH)):
        if len(chosen) == count:
            break
        spacing = np.linalg.norm(present[None] - points[batch, None], axis=-1).min(axis=1)
        batch = batch[spacing >= MIN_SPACING]
        headings = lane_map.project(points[batch]).lane_heading
        for index, heading in zip(batch.tolist(), headings.tolist()):
            if len(chosen) == count:
                break
            point = points[index]
            if len(occupied) > len(present) and (
                np.linalg.norm(np.asarray(occupied[len(present) :]) - point, axis=1).min()
                < MIN_SPACING
            ):
                continue
            gap = min(float(distance[index]), _gap_ahead(point, heading, np.asarray(occupied)))
            gap = max(gap - MIN_SPACING / 2, 0.0)
            limit = float(np.nan_to_num(lane_map.speed_limits[lanes[index]], nan=log.speed_limit))
            fastest = min(limit, np.sqrt(2 * COMFORT_DECEL * gap))
            slowest = _slowest_ahead_of_ego(ego, point, heading)
            if slowest > fastest:
                continue
            speed = float(np.clip(rng.uniform(0.5, 1.0) * limit, slowest, fastest))
            chosen.append(np.array([point[0], point[1], speed, heading]))
            occupied.append(point)
    if not chosen:
        return log
    extra = len(chosen)
    states = np.zeros((extra, log.num_steps, 4))
    states[:, step] = np.array(chosen)
    valid = np.zeros((extra, log.num_steps), bool)
    valid[:, step] = True
    return replace(
        log,
        states=np.concatenate([log.states, states]),
        valid=np.concatenate([log.valid, valid]),
        extent=np.concatenate([log.extent, np.tile(EXTENT, (extra, 1))]),
        kind=np.concatenate([log.kind, np.full(extra, AgentType.VEHICLE)]),
        ids=(*log.ids, *(f"spawned-{i}" for i in range(extra))),
    )


def _slowest_ahead_of_ego(ego: np.ndarray, point: np.ndarray, heading: float) -> float:
    """The lowest speed [m/s] a car spawned at `point` in the ego's way, driving its way, may
    have: one the ego can match braking at `COMFORT_DECEL` before the gap closes (0 for a car
    elsewhere). Without it a slow car can appear just ahead of a fast ego, a crash no planner
    avoids."""
    ego_xy, ego_speed, ego_yaw = ego[:2], ego[State.V], ego[State.YAW]
    forward = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
    along, across = (
        (point - ego_xy) @ forward,
        (point - ego_xy) @ np.array([-forward[1], forward[0]]),
    )
    in_the_way = along > 0 and abs(across) < EGO_WAY_HALF_WIDTH
    same_way = np.cos(heading - ego_yaw) > 0
    if not (in_the_way and same_way):
        return 0.0
    gap = max(along - MIN_SPACING / 2, 0.0)
    return max(ego_speed - np.sqrt(2 * COMFORT_DECEL * gap), 0.0)


def _gap_ahead(point: np.ndarray, heading: float, others: np.ndarray) -> float:
    """Distance to the nearest of `others` `(K, 2)` within 30 degrees ahead of `point` [m], so that
    a spawned agent is not launched at a car it cannot stop for (inf when there is none)."""
    offset = others - point
    distance = np.linalg.norm(offset, axis=1)
    ahead = (
        offset @ np.array([np.cos(heading), np.sin(heading)]) > np.cos(np.radians(30)) * distance
    )
    return float(distance[ahead & (distance > 0)].min(initial=np.inf))
