"""Seeded synthetic scenes: a multi-lane highway, an on-ramp merge and a 4-way intersection.

`make_scene("highway", seed=3, num_agents=8)` or `parse_source("synthetic:highway?seed=3")`.
Agents sit on lane centrelines with 1 s of history (10 steps at 0.1 s) back-propagated along their
lane at constant speed. The same seed gives the same scene.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import shapely

from tpp.maps.lanes import LaneMap
from tpp.types import Agents, AgentType, EgoState, Scene

DT = 0.1  # [s]
NUM_HIST = 10  # history steps, the last one is now
EGO_LENGTH = 4.5  # [m]
EGO_WIDTH = 2.0  # [m]
MIN_GAP = 8.0  # [m] bumper gap kept at spawn, plus GAP_TIME * speed
GAP_TIME = 0.5  # [s]


def _offset_line(ref: np.ndarray, offset: float) -> np.ndarray:
    """`ref` moved `offset` [m] along its left normal (vertex normals averaged from the segments)."""
    tangent = np.gradient(ref, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return ref + offset * normal


def _rotate(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.asarray(points) @ np.array([[c, s], [-s, c]])


def _box(x: float, y: float, yaw: float, length: float, width: float) -> shapely.Polygon:
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * 0.5 * np.array([length, width])
    return shapely.Polygon(_rotate(corners, yaw) + np.array([x, y]))


class _Spawner:
    """Places vehicles on lanes so that no two spawn boxes (stretched by a speed-dependent gap)
    overlap; the ego is placed first."""

    def __init__(self, lane_map: LaneMap, rng: np.random.Generator) -> None:
        self.lane_map = lane_map
        self.rng = rng
        self.boxes: list[shapely.Polygon] = []
        self.lane: list[int] = []
        self.s: list[float] = []
        self.speed: list[float] = []
        self.extent: list[tuple[float, float]] = []

    def try_add(self, lane: int, s: float, speed: float, extent: tuple[float, float]) -> bool:
        xy, heading = self.lane_map.pose_at(np.array([lane]), np.array([s]))
        gap = MIN_GAP + GAP_TIME * speed
        box = _box(xy[0, 0], xy[0, 1], heading[0], extent[0] + gap, extent[1] + 0.2)
        if any(box.intersects(other) for other in self.boxes):
            return False
        self.boxes.append(box)
        self.lane.append(lane)
        self.s.append(s)
        self.speed.append(speed)
        self.extent.append(extent)
        return True

    def add_random(
        self,
        lane: int,
        s_range: tuple[float, float],
        speed_range: tuple[float, float],
        tries: int = 60,
    ) -> bool:
        for _ in range(tries):
            s = float(self.rng.uniform(*s_range))
            speed = float(self.rng.uniform(*speed_range))
            extent = (float(self.rng.uniform(4.5, 5.0)), float(self.rng.uniform(1.8, 2.0)))
            if self.try_add(lane, s, speed, extent):
                return True
        return False

    def scene(self, ego: EgoState, route: np.ndarray, speed_limit: float) -> Scene:
        """The scene of the ego and the vehicles placed, on this lane map."""
        return Scene(
            ego=ego,
            agents=self.agents(),
            lane_map=self.lane_map,
            route=route,
            speed_limit=speed_limit,
            dt=DT,
        )

    def agents(self, start: int = 1) -> Agents:
        """The vehicles from index `start` on (index 0 is the ego) with constant-speed history."""
        lane = np.array(self.lane[start:], dtype=int)
        num = len(lane)
        if num == 0:
            return Agents.empty(NUM_HIST)
        s_now = np.array(self.s[start:])
        speed = np.array(self.speed[start:])
        back = (NUM_HIST - 1 - np.arange(NUM_HIST)) * DT  # (NUM_HIST,) seconds before now
        s_hist = s_now[:, None] - speed[:, None] * back[None, :]  # (num, NUM_HIST)
        xy, heading = self.lane_map.pose_at(np.repeat(lane, NUM_HIST), s_hist.reshape(-1))
        states = np.concatenate(
            [
                xy.reshape(num, NUM_HIST, 2),
                np.broadcast_to(speed[:, None, None], (num, NUM_HIST, 1)),
                heading.reshape(num, NUM_HIST, 1),
            ],
            axis=2,
        )
        return Agents(
            states=states,
            valid=np.ones((num, NUM_HIST), bool),
            extent=np.array(self.extent[start:]),
            kind=np.full(num, int(AgentType.VEHICLE)),
            ids=tuple(f"agent_{i}" for i in range(num)),
        )


def _ego_from(spawner: _Spawner, lane: int, s: float, speed: float) -> EgoState:
    if not spawner.try_add(lane, s, speed, (EGO_LENGTH, EGO_WIDTH)):
        raise RuntimeError("the ego must be placed first")
    xy, heading = spawner.lane_map.pose_at(np.array([lane]), np.array([s]))
    return EgoState(
        x=float(xy[0, 0]),
        y=float(xy[0, 1]),
        speed=speed,
        yaw=float(heading[0]),
        length=EGO_LENGTH,
        width=EGO_WIDTH,
    )


def _route(lane_map: LaneMap, lanes: list[int]) -> np.ndarray:
    pieces = [lane_map.centerlines[lanes[0]]] + [lane_map.centerlines[j][1:] for j in lanes[1:]]
    return np.concatenate(pieces, axis=0)


def highway(
    rng: np.random.Generator,
    num_lanes: int = 3,
    num_agents: int = 12,
    length: float = 500.0,
    lane_width: float = 3.7,
    curvature: float = 0.0,
    ego_speed: float = 25.0,
    speed_limit: float = 28.0,
) -> tuple[Scene, dict]:
    """Straight (or, with `curvature` [1/m], an arc) highway of `num_lanes` same-direction lanes;
    lane 0 is the rightmost. Ego in a middle lane 100 m from the start; traffic in every lane."""
    if num_lanes < 2:
        raise ValueError(f"highway needs num_lanes >= 2, got {num_lanes}")
    s_ref = np.linspace(0.0, length, int(length / 2.0) + 1)
    if abs(curvature) < 1e-9:
        ref = np.stack([s_ref, np.zeros_like(s_ref)], axis=1)
    else:
        angle = s_ref * curvature
        ref = np.stack([np.sin(angle) / curvature, (1 - np.cos(angle)) / curvature], axis=1)
    lines = [_offset_line(ref, i * lane_width) for i in range(num_lanes)]
    lane_map = LaneMap.from_centerlines(lines, lane_width, speed_limits=speed_limit)
    spawner = _Spawner(lane_map, rng)
    ego_lane = num_lanes // 2
    ego_s = 100.0
    ego = _ego_from(spawner, ego_lane, ego_s, float(ego_speed))
    lead_lanes = [ego_lane, *(j for j in (ego_lane - 1, ego_lane + 1) if 0 <= j < num_lanes)]
    placed = 0
    for lane in lead_lanes[:num_agents]:  # someone ahead in the ego's lane and its neighbours
        placed += spawner.add_random(lane, (ego_s + 20.0, ego_s + 70.0), (20.0, 28.0))
    order = rng.permutation(num_lanes)
    attempts = 0
    while placed < num_agents and attempts < 20 * num_agents:
        lane = int(order[attempts % num_lanes])
        attempts += 1
        placed += spawner.add_random(lane, (ego_s - 60.0, ego_s + 160.0), (20.0, 30.0), tries=10)
    scene = spawner.scene(ego, lane_map.centerlines[ego_lane], speed_limit)
    return scene, {"ego_lane": ego_lane}


def merge(
    rng: np.random.Generator,
    num_agents: int = 8,
    ego_on_ramp: int = 1,
    lane_width: float = 3.7,
    speed_limit: float = 25.0,
) -> tuple[Scene, dict]:
    """A 2-lane road along +x with an on-ramp joining the right lane at x = 200 m.

    Lanes: 0 right lane before the merge, 1 right lane after, 2 left lane before, 3 left lane after,
    4 the ramp (successor 1). With `ego_on_ramp` the ego drives the ramp, else the right lane; main
    road traffic reaches the merge point around when the ego does.
    """
    merge_x, road_end, ramp_len_x, ramp_drop = 200.0, 450.0, 180.0, 28.0
    before = np.linspace(0.0, merge_x, 101)
    after = np.linspace(merge_x, road_end, 126)
    lines = [
        np.stack([before, np.zeros_like(before)], axis=1),
        np.stack([after, np.zeros_like(after)], axis=1),
        np.stack([before, np.full_like(before, lane_width)], axis=1),
        np.stack([after, np.full_like(after, lane_width)], axis=1),
    ]
    u = np.linspace(0.0, 1.0, 91)
    smooth = u * u * (3 - 2 * u)
    ramp = np.stack([merge_x - ramp_len_x * (1 - u), -ramp_drop * (1 - smooth)], axis=1)
    lines.append(ramp)
    lane_map = LaneMap.from_centerlines(
        lines, lane_width, successors=[(1,), (), (3,), (), (1,)], speed_limits=speed_limit
    )
    spawner = _Spawner(lane_map, rng)
    ego_speed = float(rng.uniform(16.0, 20.0))
    ramp_length = float(lane_map.lengths[4])
    if ego_on_ramp:
        ego_lane, ego_s = 4, float(rng.uniform(80.0, 110.0))
        to_merge = ramp_length - ego_s
        route_lanes = [4, 1]
    else:
        ego_lane, ego_s = 0, float(rng.uniform(80.0, 110.0))
        to_merge = merge_x - ego_s
        route_lanes = [0, 1]
    ego = _ego_from(spawner, ego_lane, ego_s, ego_speed)
    eta = to_merge / ego_speed  # [s] when the ego reaches the merge point
    placed = 0
    for _ in range(6 * num_agents):
        if placed >= num_agents:
            break
        kind = rng.random()
        speed = float(rng.uniform(18.0, 26.0))
        if kind < 0.45 or (not ego_on_ramp and kind < 0.6):
            # right lane near the merge point: arrives there within +-2 s of the ego
            x = merge_x - speed * (eta + rng.uniform(-2.0, 2.0))
            lane, s = (0, x) if x < merge_x else (1, x - merge_x)
        elif kind < 0.8:
            x = merge_x - speed * (eta + rng.uniform(-3.0, 3.0))
            lane, s = (2, x) if x < merge_x else (3, x - merge_x)
        elif not ego_on_ramp:
            lane, s = 4, float(rng.uniform(30.0, ramp_length - 10.0))
            speed = float(rng.uniform(14.0, 20.0))
        else:
            lane, s = int(rng.choice([1, 3])), float(rng.uniform(10.0, 120.0))
        if s < 5.0 or s > lane_map.lengths[lane] - 5.0:
            continue
        extent = (float(rng.uniform(4.5, 5.0)), float(rng.uniform(1.8, 2.0)))
        placed += spawner.try_add(lane, float(s), speed, extent)
    scene = spawner.scene(ego, _route(lane_map, route_lanes), speed_limit)
    return scene, {"ego_lane": ego_lane, "route_lanes": route_lanes}


_TURNS = ("straight", "left", "right")


def _intersection_map(lane_width: float, half_box: float, arm: float, speed_limit: float):
    """Lanes of a 4-way junction of two 2-way roads (one lane each way), driving on the right.

    For arm `a` (0 south, 1 east, 2 north, 3 west; each the south arm rotated by a * 90 deg):
    lane `5a` enters the junction, `5a + 1` leaves it, `5a + 2/3/4` cross it straight / left / right.
    """
    h, c = half_box, 0.5 * lane_width
    y_in = np.linspace(-h - arm, -h, int(arm / 2.0) + 1)
    incoming = np.stack([np.full_like(y_in, c), y_in], axis=1)
    outgoing = np.stack([np.full_like(y_in, -c), y_in[::-1]], axis=1)
    straight = np.stack([np.full(2, c), np.array([-h, h])], axis=1)
    angle = np.linspace(0.0, 0.5 * np.pi, 25)
    left_r, right_r = h + c, h - c
    left = np.stack([-h + left_r * np.cos(angle), -h + left_r * np.sin(angle)], axis=1)
    right = np.stack([h - right_r * np.cos(angle), -h + right_r * np.sin(angle)], axis=1)
    lines = []
    for a in range(4):
        rot = a * 0.5 * np.pi
        lines += [_rotate(p, rot) for p in (incoming, outgoing, straight, left, right)]
    box = shapely.box(-h, -h, h, h)
    lane_map = LaneMap.from_centerlines(lines, lane_width, speed_limits=speed_limit)
    drivable = shapely.union_all([lane_map.drivable, box])
    return LaneMap.from_centerlines(
        lines,
        lane_width,
        successors=lane_map.successors,
        speed_limits=speed_limit,
        drivable=drivable,
        left=lane_map.left,
        right=lane_map.right,
    )


def _connector(arm: int, turn: str) -> tuple[int, int]:
    """(connector lane, exit lane) for entering from `arm` and turning `turn`."""
    offset = {"straight": 2, "left": 3, "right": 4}[turn]
    exit_arm = {"straight": arm + 2, "left": arm + 3, "right": arm + 1}[turn] % 4
    return 5 * arm + offset, 5 * exit_arm + 1


def intersection(
    rng: np.random.Generator,
    num_agents: int = 8,
    ego_turn: int = -1,
    lane_width: float = 3.5,
    speed_limit: float = 13.0,
) -> tuple[Scene, dict]:
    """Two 2-way roads crossing at the origin; the ego comes from the south (heading +y) and goes
    straight / left / right (`ego_turn` 0 / 1 / 2, -1 = seeded choice). Crossing traffic from east
    and west and oncoming traffic from the north reach the junction within about a second of the
    ego, 2-4 s from now; an oncoming car may already be turning left across the ego's path."""
    half_box, arm = 10.0, 100.0
    lane_map = _intersection_map(lane_width, half_box, arm, speed_limit)
    if ego_turn not in (-1, 0, 1, 2):
        raise ValueError(
            f"ego_turn must be -1 (random), 0 straight, 1 left or 2 right, got {ego_turn}"
        )
    turn = _TURNS[int(rng.integers(3))] if ego_turn == -1 else _TURNS[ego_turn]
    spawner = _Spawner(lane_map, rng)
    ego_speed = float(rng.uniform(8.0, 11.0))
    arm_length = float(lane_map.lengths[0])
    eta = float(rng.uniform(2.0, 3.5))  # [s] to the stop line
    ego = _ego_from(spawner, 0, arm_length - ego_speed * eta, ego_speed)
    connector, exit_lane = _connector(0, turn)
    route_lanes = [0, connector, exit_lane]

    placed = 0
    # an oncoming car turning left, already in the junction (its path crosses the ego's)
    if num_agents > 0 and rng.random() < 0.7:
        left_from_north, _ = _connector(2, "left")
        placed += spawner.add_random(left_from_north, (0.0, 6.0), (4.0, 7.0))
    arms = [1, 3, 2]  # east, west (crossing), north (oncoming)
    for i in range(6 * num_agents):
        if placed >= num_agents:
            break
        agent_arm = arms[i % len(arms)] if i < 9 else int(rng.choice([1, 2, 3, 0]))
        speed = float(rng.uniform(7.0, 12.0))
        if agent_arm == 0:  # behind the ego
            s = arm_length - ego_speed * eta - rng.uniform(15.0, 40.0)
        else:
            s = arm_length - speed * (
                eta + rng.uniform(-1.0, 1.0) + (i >= 3) * rng.uniform(1.5, 4.0)
            )
        if s < 5.0:
            continue
        placed += spawner.try_add(
            5 * agent_arm, float(s), speed, (rng.uniform(4.5, 5.0), rng.uniform(1.8, 2.0))
        )
    scene = spawner.scene(ego, _route(lane_map, route_lanes), speed_limit)
    return scene, {"ego_lane": 0, "ego_turn": turn, "route_lanes": route_lanes}


_BUILDERS: dict[str, Callable[..., tuple[Scene, dict]]] = {
    "highway": highway,
    "merge": merge,
    "intersection": intersection,
}
SCENE_NAMES: tuple[str, ...] = tuple(_BUILDERS)


def scene_parameters(name: str) -> dict[str, object]:
    """The overridable parameters of scene `name` and their defaults."""
    builder = _builder(name)
    params = list(inspect.signature(builder).parameters.values())[1:]
    return {p.name: p.default for p in params}


def _builder(name: str) -> Callable[..., tuple[Scene, dict]]:
    if name not in _BUILDERS:
        raise ValueError(f"unknown synthetic scene {name!r}; valid names: {', '.join(SCENE_NAMES)}")
    return _BUILDERS[name]


def make_scene(name: str, seed: int = 0, **overrides: float) -> Scene:
    """The synthetic scene `name` (one of `SCENE_NAMES`) for `seed`; `overrides` set the scene's
    parameters (see `scene_parameters(name)`)."""
    builder = _builder(name)
    valid = scene_parameters(name)
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {', '.join(unknown)} for synthetic scene {name!r}; "
            f"valid: {', '.join(valid) or 'none'}"
        )
    for key, value in overrides.items():
        _check_parameter(name, key, value)
    scene, info = builder(np.random.default_rng(seed), **overrides)
    query = "".join(f"&{k}={v}" for k, v in sorted(overrides.items()))
    metadata = {"source": "synthetic", "scene": name, "seed": seed, "overrides": dict(overrides)}
    metadata.update(info)
    return replace(scene, goal=None, name=f"synthetic:{name}?seed={seed}{query}", metadata=metadata)


POSITIVE_PARAMETERS = ("length", "lane_width", "speed_limit", "num_lanes")
SIGNED_PARAMETERS = ("curvature", "ego_turn")  # any sign; every other parameter is >= 0


def _check_parameter(scene: str, key: str, value: float) -> None:
    """A synthetic scene's parameter is finite; counts (`num_*`) are whole; sizes and speed
    limits are > 0, counts and speeds >= 0."""
    if not np.isfinite(value):
        raise ValueError(f"synthetic scene {scene!r}: {key} must be finite, got {value}")
    if key.startswith("num_") and value != int(value):
        raise ValueError(f"synthetic scene {scene!r}: {key} must be a whole number, got {value}")
    if key in POSITIVE_PARAMETERS and value <= 0:
        raise ValueError(f"synthetic scene {scene!r}: {key} must be > 0, got {value}")
    if key not in SIGNED_PARAMETERS and value < 0:
        raise ValueError(f"synthetic scene {scene!r}: {key} must be >= 0, got {value}")


def _parse_number(key: str, text: str) -> int | float:
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"synthetic source parameter {key}={text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"synthetic source parameter {key}={text!r} is not finite")
    return value


def parse_source(spec: str) -> Scene:
    """The scene for `"synthetic:NAME"`, `"synthetic:NAME?seed=S"` or with more `&key=value`
    parameters (numbers), e.g. `"synthetic:highway?seed=2&num_agents=8"`."""
    prefix = "synthetic:"
    if not isinstance(spec, str) or not spec.startswith(prefix):
        raise ValueError(f"synthetic source must start with {prefix!r}, got {spec!r}")
    body = spec[len(prefix) :]
    name, _, query = body.partition("?")
    if not name:
        raise ValueError(
            f"synthetic source {spec!r} names no scene; valid names: {', '.join(SCENE_NAMES)}"
        )
    _builder(name)
    params: dict[str, int | float] = {}
    if query:
        for item in query.split("&"):
            key, eq, text = item.partition("=")
            if not key or not eq or not text:
                raise ValueError(
                    f"synthetic source {spec!r}: malformed parameter {item!r}, want key=value"
                )
            if key in params:
                raise ValueError(f"synthetic source {spec!r}: parameter {key!r} given twice")
            params[key] = _parse_number(key, text)
    seed = params.pop("seed", 0)
    if not isinstance(seed, int):
        raise ValueError(f"synthetic source {spec!r}: seed must be an integer, got {seed!r}")
    return make_scene(name, seed, **params)
