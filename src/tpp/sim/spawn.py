"""Extra agents spawned around the ego at the start of an episode, to force interaction.

Spawned agents stand on lane centrelines near the ego, heading along their lane, at a speed from
which they can still stop before the ego and before whatever stands ahead of them; in the simulation they drive their lane with IDM (they
have no logged future), so they react to the ego like every other reactive agent.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from tpp.types import AgentType, SceneLog

SPAWN_RADIUS = (8.0, 35.0)  # [m] from the ego
MIN_SPACING = 9.0  # [m] centre to centre, from the ego and every agent present
COMFORT_DECEL = 4.0  # [m/s^2] a spawned agent can stop short of the ego braking at this
EXTENT = (4.6, 1.9)  # [m] length, width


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
    occupied = [ego[:2], *log.states[log.valid[:, step], step, :2]]
    chosen: list[np.ndarray] = []
    for index in rng.permutation(candidates):
        if len(chosen) == count:
            break
        point = points[index]
        if min(np.linalg.norm(np.asarray(occupied) - point, axis=1)) < MIN_SPACING:
            continue
        projection = lane_map.project(point[None])
        heading = float(projection.lane_heading[0])
        gap = min(float(distance[index]), _gap_ahead(point, heading, np.asarray(occupied)))
        gap = max(gap - MIN_SPACING / 2, 0.0)
        limit = float(np.nan_to_num(lane_map.speed_limits[lanes[index]], nan=log.speed_limit))
        speed = min(rng.uniform(0.5, 1.0) * limit, np.sqrt(2 * COMFORT_DECEL * gap))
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


def _gap_ahead(point: np.ndarray, heading: float, others: np.ndarray) -> float:
    """Distance to the nearest of `others` `(K, 2)` within 30 degrees ahead of `point` [m], so that
    a spawned agent is not launched at a car it cannot stop for (inf when there is none)."""
    offset = others - point
    distance = np.linalg.norm(offset, axis=1)
    ahead = (
        offset @ np.array([np.cos(heading), np.sin(heading)]) > np.cos(np.radians(30)) * distance
    )
    return float(distance[ahead & (distance > 0)].min(initial=np.inf))
