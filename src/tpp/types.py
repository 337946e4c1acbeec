"""Plain data passed between the planning steps.

All arrays are numpy; positions in metres in a world frame, yaw in radians (counter-clockwise from
+x), speeds in m/s, time in seconds. A last axis that packs the ego/agent state uses `State`.

One axis order for every array over agents and time: `(..., agents, time, state)` (agents before
time, leading axes such as ego nodes or modes before both): `Agents.states` `(A, H, 4)`,
`ScenarioStage.states` `(E, M, A, T, 4)`, `SceneLog.states` `(tracks, steps, 4)`,
`Rollout.agents` `(A, T + 1, 4)`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING, Protocol

import numpy as np

from tpp.errors import SceneError
from tpp.geometry import wrap_angle
from tpp.maps.polyline import project

if TYPE_CHECKING:
    from tpp.maps.lanes import LaneMap


class State(IntEnum):
    """Columns of a packed state `(..., 4)`: the dynamically extended unicycle."""

    X = 0
    Y = 1
    V = 2
    YAW = 3


class AgentType(IntEnum):
    """What an agent is; every type counts as an obstacle."""

    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    STATIC = 3


@dataclass(frozen=True)
class EgoState:
    """The ego's current state and footprint, and the acceleration it is driving at (the
    simulator's last applied one; 0 where unknown), at which the ego tree's route children start
    (`tpp.sampler.tree.route_children`) and from which the planner charges the jerk of a new
    plan's first step (`tpp.planner.cost.start_jerk`)."""

    x: float  # [m]
    y: float  # [m]
    speed: float  # [m/s], >= 0
    yaw: float  # [rad]
    length: float = 4.5  # [m]
    width: float = 2.0  # [m]
    accel: float = 0.0  # [m/s^2] along the heading

    def __post_init__(self) -> None:
        for name in ("x", "y", "speed", "yaw", "length", "width", "accel"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise SceneError(f"EgoState.{name} must be finite, got {value!r}")
        if self.speed < 0:
            raise SceneError(f"EgoState.speed must be >= 0 (no reversing), got {self.speed}")
        if self.length <= 0 or self.width <= 0:
            raise SceneError(
                f"EgoState.length and width must be > 0, got {self.length}, {self.width}"
            )

    @property
    def array(self) -> np.ndarray:
        """`(4,)` packed state `[x, y, v, yaw]`."""
        return np.array([self.x, self.y, self.speed, self.yaw], dtype=float)

    @property
    def extent(self) -> np.ndarray:
        """`(2,)` `[length, width]`."""
        return np.array([self.length, self.width], dtype=float)


@dataclass(frozen=True)
class Agents:
    """The other road users with their recent history, sampled at the scene's `dt`.

    `states`: `(num_agents, num_hist, 4)` packed `State`, the last step is the current time.
    `valid`: `(num_agents, num_hist)` bool; invalid entries carry no meaning (may be anything).
    `extent`: `(num_agents, 2)` `[length, width]` [m]. `kind`: `(num_agents,)` `AgentType` ints.
    `ids`: one name per agent. An agent whose current step is invalid is ignored by the planner.
    """

    states: np.ndarray
    valid: np.ndarray
    extent: np.ndarray
    kind: np.ndarray
    ids: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        states = np.asarray(self.states, dtype=float)
        if states.ndim != 3 or states.shape[2] != len(State):
            raise SceneError(
                f"Agents.states must have shape (num_agents, num_hist, 4), got {states.shape}"
            )
        num_agents, num_hist = states.shape[:2]
        valid = np.asarray(self.valid, dtype=bool)
        if valid.shape != (num_agents, num_hist):
            raise SceneError(
                f"Agents.valid must have shape {(num_agents, num_hist)}, got {valid.shape}"
            )
        extent = (
            np.asarray(self.extent, dtype=float).reshape(-1, 2) if num_agents else np.zeros((0, 2))
        )
        if extent.shape != (num_agents, 2):
            raise SceneError(f"Agents.extent must have shape {(num_agents, 2)}, got {extent.shape}")
        kind = np.asarray(self.kind, dtype=int).reshape(num_agents)
        if num_agents and num_hist == 0:
            raise SceneError("Agents.states must hold at least the current step (num_hist >= 1)")
        bad = valid & ~np.isfinite(states).all(axis=2)
        if bad.any():
            agent, step = np.argwhere(bad)[0]
            raise SceneError(
                f"Agents.states has a non-finite value at agent {agent} step {step} marked valid"
            )
        if valid.any() and (states[..., State.V][valid] < -1e-6).any():
            raise SceneError("Agents.states speed (State.V) must be >= 0")
        if not np.isfinite(extent).all() or (extent <= 0).any():
            raise SceneError("Agents.extent must be finite and > 0")
        ids = tuple(self.ids) if self.ids else tuple(str(i) for i in range(num_agents))
        if len(ids) != num_agents:
            raise SceneError(f"Agents.ids has {len(ids)} names for {num_agents} agents")
        object.__setattr__(self, "states", np.where(valid[..., None], states, 0.0))
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "extent", extent)
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "ids", ids)

    @property
    def num_agents(self) -> int:
        return self.states.shape[0]

    @property
    def num_hist(self) -> int:
        return self.states.shape[1]

    @property
    def current(self) -> np.ndarray:
        """`(num_agents, 4)` the current packed states."""
        return self.states[:, -1]

    @property
    def is_present(self) -> np.ndarray:
        """`(num_agents,)` whether the agent is observed now."""
        return self.valid[:, -1]

    def select(self, mask: np.ndarray) -> Agents:
        """The agents where `mask` (bool `(num_agents,)`) is true."""
        mask = np.asarray(mask, dtype=bool)
        return Agents(
            states=self.states[mask],
            valid=self.valid[mask],
            extent=self.extent[mask],
            kind=self.kind[mask],
            ids=tuple(i for i, keep in zip(self.ids, mask) if keep),
        )

    @staticmethod
    def empty(num_hist: int = 1) -> Agents:
        return Agents(
            states=np.zeros((0, num_hist, 4)),
            valid=np.zeros((0, num_hist), bool),
            extent=np.zeros((0, 2)),
            kind=np.zeros(0, int),
        )


@dataclass(frozen=True)
class Scene:
    """Everything one planning call sees.

    `lane_map` may be None (no map: grid terminals only, no lane or off-road cost).
    `route`: `(num_points, 2)` polyline the ego should drive along [m], or None.
    `goal`: `(2,)` a goal position [m], or None.
    `traffic_lights`: the lights as they are now (`state` `(num_lights, 1)`), or None.
    """

    ego: EgoState
    agents: Agents
    lane_map: LaneMap | None = None
    route: np.ndarray | None = None
    goal: np.ndarray | None = None
    dt: float = 0.1  # [s] history sampling step
    name: str = "scene"
    speed_limit: float = 15.0  # [m/s] default desired speed where the map gives none
    metadata: dict = field(default_factory=dict, compare=False)
    traffic_lights: TrafficLights | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise SceneError(f"Scene.dt must be > 0, got {self.dt}")
        if not (np.isfinite(self.speed_limit) and self.speed_limit >= 0):
            raise SceneError(f"Scene.speed_limit must be finite and >= 0, got {self.speed_limit}")
        if self.route is not None:
            route = np.asarray(self.route, dtype=float)
            if route.ndim != 2 or route.shape[1] != 2 or len(route) < 2:
                raise SceneError(
                    f"Scene.route must have shape (num_points >= 2, 2), got {route.shape}"
                )
            if not np.isfinite(route).all():
                raise SceneError("Scene.route has non-finite points")
            object.__setattr__(self, "route", route)
        if self.goal is not None:
            goal = np.asarray(self.goal, dtype=float).reshape(-1)
            if goal.shape != (2,) or not np.isfinite(goal).all():
                raise SceneError(f"Scene.goal must be 2 finite numbers, got {self.goal!r}")
            object.__setattr__(self, "goal", goal)


@dataclass(frozen=True)
class EgoStage:
    """The ego tree's nodes of one stage.

    `parent`: `(num_nodes,)` index of each node's parent among the previous stage's nodes.
    `states`: `(num_nodes, num_steps + 1, 4)` from the segment's start (the parent's last row) to its end.
    `accel`, `yaw_rate`, `curvature`, `lat_accel`, `jerk`: `(num_nodes, num_steps + 1)` derived
    from the splines [m/s^2, rad/s, 1/m, m/s^2, m/s^3].
    `times`: `(num_steps + 1,)` seconds from the planning time.
    """

    parent: np.ndarray
    states: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    curvature: np.ndarray
    lat_accel: np.ndarray
    jerk: np.ndarray
    times: np.ndarray

    @property
    def num_nodes(self) -> int:
        return self.states.shape[0]

    @property
    def num_steps(self) -> int:
        return self.states.shape[1] - 1


@dataclass(frozen=True)
class EgoTree:
    """The ego trajectory tree: the root state and one `EgoStage` per stage."""

    root: np.ndarray  # (4,) packed state
    stages: tuple[EgoStage, ...]
    dt: float  # [s]

    @property
    def num_stages(self) -> int:
        return len(self.stages)

    @property
    def parents(self) -> list[np.ndarray]:
        return [stage.parent for stage in self.stages]

    def path_states(self, nodes: list[int]) -> np.ndarray:
        """`(1 + sum num_steps, 4)` states along a path of one node per stage, root first."""
        pieces = [self.stages[0].states[nodes[0]]]
        for stage, node in zip(self.stages[1:], nodes[1:]):
            pieces.append(stage.states[node, 1:])
        return np.concatenate(pieces, axis=0)

    def ancestors(self, stage_index: int) -> np.ndarray:
        """`(num_nodes of that stage, stage_index + 1)` node index at stages 0..stage_index (0-based
        stage list index) for every node of stage `stage_index`."""
        num_nodes = self.stages[stage_index].num_nodes
        out = np.empty((num_nodes, stage_index + 1), dtype=int)
        out[:, stage_index] = np.arange(num_nodes)
        for k in range(stage_index, 0, -1):
            out[:, k - 1] = self.stages[k].parent[out[:, k]]
        return out


@dataclass(frozen=True)
class ScenarioStage:
    """The scenario tree's nodes of one stage, for every ego node of that stage.

    `branching`: children per scenario node of the previous stage (B_k); `num_modes` = M_k.
    `states`: `(num_ego, num_modes, num_agents, num_steps, 4)` agent states at the stage's steps
    after its start (times t_{k-1}+dt .. t_k); `num_ego` is the stage's ego node count, or 1 when the
    prediction does not depend on the ego (broadcast).
    `prob`: `(num_ego, num_modes)` conditional probability given the parent scenario node.
    """

    branching: int
    states: np.ndarray
    prob: np.ndarray

    @property
    def num_modes(self) -> int:
        return self.prob.shape[1]


@dataclass(frozen=True)
class ScenarioTree:
    """Predicted joint futures of all agents, one `ScenarioStage` per ego stage.

    `agent_extent`: `(num_agents, 2)`; `agent_kind`: `(num_agents,)`; only present agents are kept.
    `is_ego_conditioned`: whether stage states and probabilities vary with the ego node.
    """

    stages: tuple[ScenarioStage, ...]
    agent_extent: np.ndarray
    agent_kind: np.ndarray
    agent_ids: tuple[str, ...]
    is_ego_conditioned: bool

    @property
    def num_agents(self) -> int:
        return self.agent_extent.shape[0]

    @property
    def num_stages(self) -> int:
        return len(self.stages)

    def prob_table(self, num_ego: list[int]) -> list[np.ndarray]:
        """Probabilities per stage broadcast to `(n_k, M_k)` for the DP."""
        return [
            np.broadcast_to(stage.prob, (n, stage.num_modes))
            for stage, n in zip(self.stages, num_ego)
        ]


@dataclass(frozen=True)
class StageCosts:
    """Stage costs `(n_k, M_k)` per stage, the weighted total and every term by name."""

    total: tuple[np.ndarray, ...]
    terms: dict[str, tuple[np.ndarray, ...]]


class TreePolicy(Protocol):
    """A plan's closed-loop tree policy, as its readers use it (`tpp.planner.dp.Policy` is one)."""

    @property
    def choice(self) -> list[np.ndarray]:
        """Per stage `k = 1..N-1`, int `(n_k, M_k)`: the stage-`k+1` ego node taken at `(r, m)`."""
        ...


@dataclass(frozen=True)
class Plan:
    """The result of one planning call.

    `trajectory`: `(num_steps + 1, 4)` states the ego follows along `stage_nodes` (the policy's
    choice under the most likely scenario branch), root first. `policy` is the full DP policy (None for
    open-loop planners, whose `stage_nodes` is the fixed path). `cost_terms`: the chosen plan's
    expected cost per term along `stage_nodes` and its most likely scenario path.
    """

    planner: str
    trajectory: np.ndarray
    stage_nodes: list[int]
    scenario_nodes: list[int]
    ego_tree: EgoTree
    scenario_tree: ScenarioTree
    policy: TreePolicy | None
    value: float
    cost_terms: dict[str, float]
    timing_ms: dict[str, float]


@dataclass(frozen=True)
class TrafficScript:
    """What the scripted tracks of a log do beyond driving reactively (`tpp.sim`'s IDM agents along
    their logged paths): the hidden intentions of a generated scene, applied by the simulator only.

    All arrays run over the log's tracks (rows of `SceneLog.states`): `accel_cap` `(tracks, steps)`
    [m/s^2] an upper bound on each track's acceleration at each log step (inf: none; 0 on a standing
    track keeps it standing); `desired_speed` `(tracks,)` [m/s] the speed it drives toward (NaN: its
    fastest logged speed); `stop_s` `(tracks,)` [m] the arc length along its path, from where it is
    at the start, at which its front stops and waits (inf: none), from log step `stop_from` until
    log step `stop_until` (both `(tracks,)`); `ignores_ego` `(tracks,)` whether it does not yield to
    where the ego is going (it still brakes for the ego standing in its way).
    """

    accel_cap: np.ndarray
    desired_speed: np.ndarray
    stop_s: np.ndarray
    stop_from: np.ndarray
    stop_until: np.ndarray
    ignores_ego: np.ndarray

    @staticmethod
    def free(num_tracks: int, num_steps: int) -> TrafficScript:
        """A script that changes nothing, to be filled in."""
        return TrafficScript(
            accel_cap=np.full((num_tracks, num_steps), np.inf),
            desired_speed=np.full(num_tracks, np.nan),
            stop_s=np.full(num_tracks, np.inf),
            stop_from=np.zeros(num_tracks, dtype=int),
            stop_until=np.zeros(num_tracks, dtype=int),
            ignores_ego=np.zeros(num_tracks, dtype=bool),
        )


class LightState(IntEnum):
    """A traffic light's state at one step, as `TrafficLights.state` stores it. `STOP` is a stop
    sign's: traffic stops at its line (below `STOP_SIGN_SPEED` within `STOP_SIGN_ZONE` before
    it), then goes on."""

    UNKNOWN = 0
    RED = 1
    YELLOW = 2
    GREEN = 3
    STOP = 4


STOP_SIGN_SPEED = 0.5  # [m/s] below this a front within STOP_SIGN_ZONE of a stop sign's line stops
STOP_SIGN_ZONE = 3.0  # [m] before a stop sign's line (and STOP_SIGN_OVERRUN past it)
STOP_SIGN_OVERRUN = 0.5  # [m]
STOP_LINE_HEADING = np.radians(60.0)  # [rad] a heading this near a line's lane faces the line


def stands_at_stop_sign(past: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Whether a front `past` [m] past a stop sign's line (negative before it) at `speed` [m/s]
    stands at it: slower than `STOP_SIGN_SPEED`, from `STOP_SIGN_ZONE` before the line to
    `STOP_SIGN_OVERRUN` past it (broadcast)."""
    return (past >= -STOP_SIGN_ZONE) & (past <= STOP_SIGN_OVERRUN) & (speed < STOP_SIGN_SPEED)


@dataclass(frozen=True)
class TrafficLights:
    """The traffic lights and stop signs of a log: where each one's stop line is and its state at
    every step.

    `stop_point`: `(num_lights, 2)` [m] the point on the controlled lane where traffic stops;
    `lane`: `(num_lights,)` the controlled lane's index in the log's `LaneMap` (-1: unknown);
    `state`: `(num_lights, num_steps)` `LightState` ints over the log's steps. A stop sign is an
    entry whose state is `LightState.STOP` at every step, one entry per lane it controls: it
    rides along wherever the lights go (log, planning scene, rollout), and who has already
    stopped at it is the simulator's to remember (its planning scene shows a sign the ego has
    stopped at as GREEN).
    """

    stop_point: np.ndarray
    lane: np.ndarray
    state: np.ndarray

    def __post_init__(self) -> None:
        stop_point = np.asarray(self.stop_point, dtype=float).reshape(-1, 2)
        num_lights = len(stop_point)
        lane = np.asarray(self.lane, dtype=int).reshape(-1)
        state = np.asarray(self.state, dtype=np.int8)
        if lane.shape != (num_lights,):
            raise SceneError(
                f"TrafficLights.lane must have shape ({num_lights},), got {lane.shape}"
            )
        if state.ndim != 2 or state.shape[0] != num_lights:
            raise SceneError(
                f"TrafficLights.state must have shape ({num_lights}, num_steps), got {state.shape}"
            )
        if not np.isfinite(stop_point).all():
            raise SceneError("TrafficLights.stop_point has non-finite points")
        if not np.isin(state, [int(s) for s in LightState]).all():
            raise SceneError(
                f"TrafficLights.state holds values outside {[int(s) for s in LightState]}"
            )
        object.__setattr__(self, "stop_point", stop_point)
        object.__setattr__(self, "lane", lane)
        object.__setattr__(self, "state", state)

    @property
    def num_lights(self) -> int:
        return self.stop_point.shape[0]

    def at(self, step: int) -> np.ndarray:
        """`(num_lights,)` every light's state at log step `step` (the last one past the end)."""
        return self.state[:, min(max(step, 0), self.state.shape[1] - 1)]

    def stop_lines(
        self, lane_map: LaneMap | None, default_half_width: float = 2.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """`(num_lights,)` each stop line's heading [rad], the way its lane runs at the stop point
        (NaN where the lane is unknown), and half its width [m]: half its lane's, else
        `default_half_width`."""
        heading = np.full(self.num_lights, np.nan)
        half_width = np.full(self.num_lights, float(default_half_width))
        if lane_map is not None:
            for light in np.flatnonzero(self.lane >= 0):
                lane = int(self.lane[light])
                _, _, lane_heading = project(
                    self.stop_point[light][None], lane_map.centerlines[lane]
                )
                heading[light] = lane_heading[0]
                half_width[light] = 0.5 * lane_map.widths[lane]
        return heading, half_width

    @property
    def is_stop_sign(self) -> np.ndarray:
        """`(num_lights,)` which entries are stop signs (`LightState.STOP` at their first step)."""
        if self.state.shape[1] == 0:
            return np.zeros(self.num_lights, dtype=bool)
        return self.state[:, 0] == LightState.STOP

    def line_offsets(
        self,
        front: np.ndarray,
        yaw: np.ndarray,
        lane_map: LaneMap | None,
        default_half_width: float = 2.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where fronts `front` `(N, 2)` [m] heading `yaw` `(N,)` [rad] lie against each stop
        line: `(num_lights, N)` how far past it [m] (negative before it), along the way its lane
        runs at the stop point, and whether they are at it: within its half width across it
        (`stop_lines`) and heading within `STOP_LINE_HEADING` of its lane. The line of an unknown
        lane runs across each front's own heading."""
        heading, half_width = self.stop_lines(lane_map, default_half_width)
        known = np.isfinite(heading)[:, None]
        line_heading = np.where(known, heading[:, None], np.asarray(yaw)[None])  # (L, N)
        rel = np.asarray(front)[None] - self.stop_point[:, None]  # (L, N, 2)
        cos, sin = np.cos(line_heading), np.sin(line_heading)
        along = rel[..., 0] * cos + rel[..., 1] * sin
        across = rel[..., 1] * cos - rel[..., 0] * sin
        turn = np.abs(wrap_angle(np.asarray(yaw)[None] - line_heading))
        is_at = (~known | (turn < STOP_LINE_HEADING)) & (np.abs(across) <= half_width[:, None])
        return along, is_at

    def steps(self, first: int, count: int) -> TrafficLights:
        """The lights over log steps `first .. first + count - 1` (the last state held past the
        end), as a rollout starting at `first` sees them."""
        columns = np.clip(np.arange(first, first + count), 0, self.state.shape[1] - 1)
        return TrafficLights(self.stop_point, self.lane, self.state[:, columns])


@dataclass(frozen=True)
class SceneLog:
    """A whole recording: every track over every step, the map, and which track is the ego.

    `states`: `(num_tracks, num_steps, 4)` packed `State`; `valid`: `(num_tracks, num_steps)`;
    `extent`: `(num_tracks, 2)`; `kind`: `(num_tracks,)` `AgentType`; `ids`: one name per track.
    `ego_index`: the logged ego's track. `goal`: `(2,)` or None (then the ego's logged end point).
    """

    states: np.ndarray
    valid: np.ndarray
    extent: np.ndarray
    kind: np.ndarray
    ids: tuple[str, ...]
    ego_index: int
    lane_map: LaneMap | None
    dt: float = 0.1  # [s]
    name: str = "log"
    goal: np.ndarray | None = None
    speed_limit: float = 15.0  # [m/s]
    route: np.ndarray | None = None  # (P, 2) the ego's intended path; None: its logged path
    script: TrafficScript | None = None  # what scripted tracks intend (generated scenes only)
    metadata: dict = field(default_factory=dict)  # what made the log (a generated scene's draw)
    traffic_lights: TrafficLights | None = None  # the recorded lights' states (None: none known)

    def __post_init__(self) -> None:
        num_tracks, num_steps = self.states.shape[:2]
        lights = self.traffic_lights
        if lights is not None and lights.state.shape[1] != num_steps:
            raise SceneError(
                f"SceneLog.traffic_lights.state must have {num_steps} steps (columns), "
                f"got {lights.state.shape[1]}"
            )
        if self.script is not None and self.script.accel_cap.shape != (num_tracks, num_steps):
            raise SceneError(
                f"SceneLog.script.accel_cap must be {(num_tracks, num_steps)}, "
                f"got {self.script.accel_cap.shape}"
            )
        if self.states.shape != (num_tracks, num_steps, 4):
            raise SceneError(
                f"SceneLog.states must be (num_tracks, num_steps, 4), got {self.states.shape}"
            )
        if self.valid.shape != (num_tracks, num_steps):
            raise SceneError(
                f"SceneLog.valid must be {(num_tracks, num_steps)}, got {self.valid.shape}"
            )
        if not 0 <= self.ego_index < num_tracks:
            raise SceneError(
                f"SceneLog.ego_index {self.ego_index} is not a track (0..{num_tracks - 1})"
            )
        if not self.valid[self.ego_index].any():
            raise SceneError(f"SceneLog ego track {self.ids[self.ego_index]!r} has no valid step")

    @property
    def num_tracks(self) -> int:
        return self.states.shape[0]

    @property
    def num_steps(self) -> int:
        return self.states.shape[1]


@dataclass(frozen=True)
class Rollout:
    """One closed-loop episode over `num_steps + 1` simulated steps.

    `ego`: `(num_steps + 1, 4)`; `ego_extent`: `(2,)`; `agents`: `(num_agents, num_steps + 1, 4)`;
    `agent_valid`: `(num_agents, num_steps + 1)`; `agent_extent`: `(num_agents, 2)`;
    `agent_kind`: `(num_agents,)`. `ego_accel`, `ego_yaw_rate`: `(num_steps,)` the inputs applied.
    `plan_ms`: planning time of each replan; `plans`: what was planned at each replan (time index
    and `Plan`), kept only when asked for (for animations). `route`: `(P, 2)` or None.
    """

    ego: np.ndarray
    ego_extent: np.ndarray
    ego_accel: np.ndarray
    ego_yaw_rate: np.ndarray
    agents: np.ndarray
    agent_valid: np.ndarray
    agent_extent: np.ndarray
    agent_kind: np.ndarray
    dt: float
    lane_map: LaneMap | None
    route: np.ndarray | None
    plan_ms: np.ndarray
    name: str = "episode"
    planner: str = ""
    plans: tuple = ()
    traffic_lights: TrafficLights | None = None  # over the rollout's num_steps + 1 steps

    @property
    def num_steps(self) -> int:
        return self.ego.shape[0] - 1


SCENE_CONTEXT = ("lane_map", "dt", "name", "speed_limit")
"""The fields a `Scene` and the `SceneLog` it comes from (or goes to) share as they are."""


def scene_context(source: Scene | SceneLog) -> dict:
    """`SCENE_CONTEXT` of a scene or log, as keyword arguments for the other."""
    return {name: getattr(source, name) for name in SCENE_CONTEXT}
