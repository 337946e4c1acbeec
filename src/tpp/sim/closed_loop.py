"""Closed-loop simulation at the log's rate (10 Hz): stateless `reset` / `step`, and `rollout`.

The ego follows its latest plan through the unicycle (the plan's own acceleration and yaw rate at
each step), and the planner sees the acceleration it drove at over the last step
(`EgoState.accel`), so that it can charge a replan for the jerk of changing it. Replanning
happens every `replan_interval`; when a stage boundary of the plan comes
before the next replan, the ego's next segment is chosen by the **policy** from the scenario branch
that was observed (the predicted scenario node closest to what the agents did). Reactive agents
may also brake hard unprompted (`SimConfig.brake_rate`, `braking_events`), so that what the
traffic does is not fixed by the ego's motion alone. A generated scene's `TrafficScript`
(`SceneLog.script`: acceleration caps, stop lines, desired speeds, who ignores the ego) bounds
its scripted agents the same way; such a scene holds all its traffic, so nothing is spawned.
Reactive vehicles and cyclists obey a log's traffic lights (`SceneLog.traffic_lights`) on their
paths: a red light ahead, or a yellow one they can stop for at `LIGHT_STOP_DECEL`, is a stop line
like a script's. A stop sign on a reactive agent's path is a stop line until the agent has stood at
it for `STOP_SIGN_WAIT`; the simulator also remembers which stop signs the ego has stood at
(`tpp.types.STOP_SIGN_SPEED` within `STOP_SIGN_ZONE` before the line), and shows those to the
planner as GREEN.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from tpp.data.logs import ego_route
from tpp.dynamics import IDMParams, idm_accel
from tpp.geometry import front_point, wrap_angle
from tpp.maps.paths import AgentPaths
from tpp.maps.polyline import project
from tpp.planner.tpp import plan_batch
from tpp.sim.agents import PathBoxes, leaders, paths_from_log
from tpp.sim.spawn import spawn_agents
from tpp.types import (
    Agents,
    AgentType,
    EgoState,
    LightState,
    Plan,
    Rollout,
    Scene,
    SceneLog,
    State,
    TrafficLights,
    TrafficScript,
    scene_context,
    stands_at_stop_sign,
)

AGENT_MODELS = ("log", "reactive")
EGO_LOOKAHEAD = 1.0  # [s] reactive agents also yield to where the ego will be this soon
OBSERVATION_SCALE = 10.0  # [m] agents this far from the ego count half when matching a branch
SAME_WAY = np.radians(30.0)  # [rad] headings this close count as driving the same way
LIGHT_STOP_DECEL = 3.0  # [m/s^2] an agent stops for a yellow light when it can brake this gently
LIGHT_OVERRUN = 1.0  # [m] a front this little past a stop line is still at it (and stays)
LIGHT_ON_PATH = 1.5  # [m] a stop point this near an agent's path lies on it
LIGHT_LANE_CHECK = 8.0  # [m] the path this far past a stop point runs along the light's lane
LIGHT_KINDS = (AgentType.VEHICLE, AgentType.CYCLIST)  # who obeys traffic lights and stop signs
STOP_SIGN_WAIT = 1.0  # [s] a reactive agent stands this long at a stop sign before going on
_POSE_COLUMNS = np.array([True, True, False, True])  # x, y and yaw of a packed `State`


@dataclass(frozen=True)
class SimConfig:
    """Closed-loop settings. Times in seconds."""

    duration: float = 8.0  # [s] simulated after the start
    replan_interval: float = 0.2  # [s]
    agents: str = "reactive"  # "log" replay or IDM-"reactive"
    follow_policy: bool = True  # at a stage boundary before a replan, let the policy choose
    num_hist: int = 10  # steps of history the planner sees
    start_step: int | None = None  # log index to start at; None: num_hist - 1, or the ego's
    # last valid step before it (a CommonRoad ego exists at step 0 only)
    keep_plans: bool = False  # keep every plan in the rollout (for animations)
    spawn: int = 4  # extra agents spawned around the ego at the start (reactive agents only)
    seed: int = 0  # for spawning and braking events
    brake_rate: float = 0.0  # [1/s] how often each reactive agent brakes hard unprompted (0: never)
    brake_decel: float = 4.0  # [m/s^2] at least this hard during a braking event
    brake_seconds: tuple[float, float] = (1.0, 3.0)  # [s] a braking event's length, drawn uniformly
    # share of the reactive agents that do not yield to where the ego is going (they brake for the
    # ego's box on their path only, not for it about to cut in), drawn per agent from the seed
    inattentive: float = 0.0
    idm: IDMParams = field(default_factory=IDMParams)

    def __post_init__(self) -> None:
        if self.agents not in AGENT_MODELS:
            raise ValueError(f"SimConfig.agents must be one of {AGENT_MODELS}, got {self.agents!r}")
        for name in ("duration", "replan_interval"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SimConfig.{name} must be > 0 [s], got {getattr(self, name)}")
        if self.brake_rate < 0 or self.brake_decel <= 0:
            raise ValueError(
                f"SimConfig.brake_rate must be >= 0 and brake_decel > 0, got {self.brake_rate} "
                f"and {self.brake_decel}"
            )
        shortest, longest = self.brake_seconds
        if not 0 < shortest <= longest:
            raise ValueError(
                f"SimConfig.brake_seconds must be 0 < low <= high, got {self.brake_seconds}"
            )
        if self.brake_rate and self.agents != "reactive":
            raise ValueError("SimConfig.brake_rate needs reactive agents (agents='reactive')")
        if not 0 <= self.inattentive <= 1:
            raise ValueError(f"SimConfig.inattentive must be in [0, 1], got {self.inattentive}")
        if self.inattentive and self.agents != "reactive":
            raise ValueError("SimConfig.inattentive needs reactive agents (agents='reactive')")


@dataclass(frozen=True)
class SimState:
    """Everything the simulation carries from one step to the next.

    `step`: index into the log; `ego`: `(4,)`; `agents`: `(A, 4)` now; `agent_valid`: `(A,)`;
    `agent_s`: `(A,)` arc length along each reactive agent's path; `history` / `history_valid`:
    `(A, num_hist, 4)` / `(A, num_hist)` recent agent states, oldest first, and the ego's
    `(num_hist, 4)`. `reference`: `(R, 4)` the states the ego is following, `reference_step` the
    index into it; `plan` the plan that made it, `plan_step` steps since that plan. `accel`: the
    ego's acceleration over the last step [m/s^2] (at the start, the log's over the step before
    it, 0 where the log does not hold it). `sign_wait`: `(A, L)` [s] how long each reactive agent
    has stood at each stop sign of the log's lights (None: no lights on reactive paths, or no
    stop signs among them);
    `ego_stopped`: `(L,)` whether the ego has stood at each stop sign (None: no stop signs).
    `path_pose`: each reactive agent's point `(A, 2)` and segment heading `(A,)` at `agent_s` on
    its path (`AgentPaths.segment_pose`; None: not yet known).
    """

    step: int
    ego: np.ndarray
    agents: np.ndarray
    agent_valid: np.ndarray
    agent_s: np.ndarray
    history: np.ndarray
    history_valid: np.ndarray
    plan: Plan | None = None
    plan_step: int = 0
    reference: np.ndarray | None = None
    reference_step: int = 0
    stage_nodes: tuple[int, ...] = ()
    accel: float = 0.0
    sign_wait: np.ndarray | None = None
    ego_stopped: np.ndarray | None = None
    path_pose: tuple[np.ndarray, np.ndarray] | None = None


@dataclass(frozen=True)
class Simulation:
    """A log and how to simulate it. Build with `Simulation.create`."""

    log: SceneLog
    config: SimConfig
    tracks: np.ndarray  # (A,) log track indices of the other agents
    first_step: np.ndarray  # (A,) first valid log step at or after the start
    paths: AgentPaths
    desired_speed: np.ndarray  # (A,)
    route: np.ndarray | None
    start: int
    num_steps: int
    braking: np.ndarray | None = None  # (A, num_steps) agents in a braking event (None: none)
    inattentive: np.ndarray | None = None  # (A,) agents that do not yield to the ego (None: none)
    script: TrafficScript | None = None  # the log's script, rows for `tracks` (None: none)
    light_s: np.ndarray | None = None  # (A, L) each light's stop point along each path (inf: off;
    # None: no light on any path)
    boxes: PathBoxes | None = None  # of `paths`, for the leader search (None: made per step)
    # (A + 2, 2) half length and width [m] of the bodies an agent may follow: the agents, then
    # the ego twice (where it is and where it is going; None: made per step)
    half_extent: np.ndarray | None = None

    @staticmethod
    def create(log: SceneLog, config: SimConfig) -> Simulation:
        start = config.start_step
        if start is None:  # with a full history where the ego has one, else its first step
            ego_steps = np.flatnonzero(log.valid[log.ego_index])
            before = ego_steps[ego_steps <= config.num_hist - 1]
            start = int(before.max()) if len(before) else int(ego_steps[0])
        if not 0 <= start < log.num_steps:
            raise ValueError(
                f"SimConfig.start_step {start} is outside the log (0..{log.num_steps - 1})"
            )
        if not log.valid[log.ego_index, start]:
            raise ValueError(
                f"the ego track {log.ids[log.ego_index]!r} is not valid at step {start}"
            )
        num_steps = round(config.duration / log.dt)
        if config.agents == "log":
            num_steps = min(num_steps, log.num_steps - 1 - start)
        if config.spawn and config.agents == "reactive" and log.script is None:
            log = spawn_agents(log, start, config.spawn, config.seed)  # a scripted log is complete
        if log.lane_map is not None:
            log.lane_map.prepare()  # so that no planning call pays for map preprocessing
        tracks = np.array([i for i in range(log.num_tracks) if i != log.ego_index], dtype=int)
        valid_after = log.valid[tracks, start:]
        present = valid_after.any(axis=1) if len(tracks) else np.zeros(0, bool)
        tracks = tracks[present]
        first_step = (
            start + log.valid[tracks, start:].argmax(axis=1) if len(tracks) else np.zeros(0, int)
        )
        paths = paths_from_log(log, tracks, first_step)
        speeds = np.where(log.valid[tracks], log.states[tracks, :, State.V], 0.0)
        desired_speed = speeds.max(axis=1) if len(tracks) else np.zeros(0)
        route = ego_route(log, log.ego_index, start, log.goal)
        braking = (
            braking_events(len(tracks), num_steps, log.dt, config) if config.brake_rate else None
        )
        inattentive = inattentive_agents(len(tracks), config) if config.inattentive else None
        script = _script_rows(log.script, tracks) if config.agents == "reactive" else None
        if script is not None:
            desired_speed = np.where(
                np.isfinite(script.desired_speed), script.desired_speed, desired_speed
            )
            inattentive = script.ignores_ego | (False if inattentive is None else inattentive)
        light_s = None
        if config.agents == "reactive" and log.traffic_lights is not None and len(tracks):
            obeys = np.isin(log.kind[tracks], LIGHT_KINDS)
            light_s = lights_on_paths(paths, log.traffic_lights, log.lane_map, obeys)
            if not np.isfinite(light_s).any():  # no light on any path: none to heed
                light_s = None
        return Simulation(
            log,
            config,
            tracks,
            first_step,
            paths,
            desired_speed,
            route,
            start,
            num_steps,
            braking,
            inattentive,
            script,
            light_s,
            PathBoxes.of(paths),
            np.concatenate([log.extent[tracks], log.extent[[log.ego_index] * 2]]) / 2,
        )

    def reset(self) -> SimState:
        log, start, hist = self.log, self.start, self.config.num_hist
        window = np.arange(start - hist + 1, start + 1)
        in_log = window >= 0
        history = np.zeros((len(self.tracks), hist, 4))
        history_valid = np.zeros((len(self.tracks), hist), bool)
        history[:, in_log] = log.states[self.tracks][:, window[in_log]]
        history_valid[:, in_log] = log.valid[self.tracks][:, window[in_log]]
        ego = log.states[log.ego_index, start].copy()
        ego[State.V] = max(ego[State.V], 0.0)
        lights = log.traffic_lights
        has_signs = lights is not None and lights.is_stop_sign.any()
        return SimState(
            sign_wait=(
                np.zeros(self.light_s.shape)
                if self.light_s is not None and (lights.state == LightState.STOP).any()
                else None
            ),
            ego_stopped=self._ego_at_stop_signs(ego) if has_signs else None,
            accel=logged_accel(log, start),
            step=start,
            ego=ego,
            agents=log.states[self.tracks, start].copy(),
            agent_valid=log.valid[self.tracks, start].copy(),
            agent_s=np.zeros(len(self.tracks)),
            history=history,
            history_valid=history_valid,
        )

    def observe(self, state: SimState) -> Scene:
        """The planner's view at this step."""
        log = self.log
        length, width = log.extent[log.ego_index]
        ego = EgoState(
            *[float(v) for v in state.ego],
            length=float(length),
            width=float(width),
            accel=float(state.accel),
        )
        keep = state.agent_valid
        agents = Agents(
            states=state.history[keep],
            valid=state.history_valid[keep],
            extent=log.extent[self.tracks[keep]],
            kind=log.kind[self.tracks[keep]],
            ids=tuple(log.ids[i] for i in self.tracks[keep]),
        )
        lights = log.traffic_lights
        if lights is not None:
            lights = lights.steps(state.step, 1)
        if state.ego_stopped is not None and state.ego_stopped.any():
            passed = np.where(state.ego_stopped[:, None], int(LightState.GREEN), lights.state)
            lights = TrafficLights(lights.stop_point, lights.lane, passed)
        return Scene(
            ego=ego,
            agents=agents,
            route=self.route,
            goal=log.goal,
            traffic_lights=lights,
            **scene_context(log),
        )

    def needs_plan(self, state: SimState) -> bool:
        every = max(1, round(self.config.replan_interval / self.log.dt))
        return state.plan is None or state.plan_step >= every

    def with_plan(self, state: SimState, plan: Plan) -> SimState:
        first = plan.ego_tree.stages[0]
        reference = first.states[plan.stage_nodes[0]]
        if not self.config.follow_policy:
            reference = plan.trajectory
        return replace(
            state,
            plan=plan,
            plan_step=0,
            reference=reference,
            reference_step=0,
            stage_nodes=(plan.stage_nodes[0],),
        )

    def step(self, state: SimState, control: np.ndarray | None = None) -> SimState:
        """Advance by one log step: the ego along its reference (or by `control`, `(2,)`
        `[accel, yaw_rate]`, when given: no plan needed), the agents by their model."""
        if control is None:
            if state.reference is None:
                raise ValueError("Simulation.step needs a plan (call with_plan) or a control")
            state = self._extend_reference(state)
            now = state.reference[state.reference_step]
            then = state.reference[state.reference_step + 1]
            control = (  # `tpp.dynamics.controls_from_states` of the two
                (then[State.V] - now[State.V]) / self.log.dt,
                wrap_angle(then[State.YAW] - now[State.YAW]) / self.log.dt,
            )
        ego = _unicycle_step(state.ego, *np.asarray(control, dtype=float), self.log.dt)
        agents, valid, agent_s, sign_wait, path_pose = self._step_agents(state)
        history = np.concatenate([state.history[:, 1:], agents[:, None]], axis=1)
        history_valid = np.concatenate([state.history_valid[:, 1:], valid[:, None]], axis=1)
        return replace(
            state,
            step=state.step + 1,
            ego=ego,
            agents=agents,
            agent_valid=valid,
            agent_s=agent_s,
            history=history,
            history_valid=history_valid,
            plan_step=state.plan_step + 1,
            reference_step=state.reference_step + 1,
            accel=float(ego[State.V] - state.ego[State.V]) / self.log.dt,
            sign_wait=sign_wait,
            ego_stopped=(
                None
                if state.ego_stopped is None
                else state.ego_stopped | self._ego_at_stop_signs(ego)
            ),
            path_pose=path_pose,
        )

    def _ego_at_stop_signs(self, ego: np.ndarray) -> np.ndarray:
        """`(L,)` whether the ego `(4,)` stands at each stop sign of the log's lights now
        (`tpp.types.stands_at_stop_sign`, its front against the lines by
        `TrafficLights.line_offsets`)."""
        lights = self.log.traffic_lights
        front = front_point(ego[:2], ego[State.YAW], self.log.extent[self.log.ego_index, 0])
        along, is_at = lights.line_offsets(front[None], ego[None, State.YAW], self.log.lane_map)
        return lights.is_stop_sign & is_at[:, 0] & stands_at_stop_sign(along[:, 0], ego[State.V])

    def _extend_reference(self, state: SimState) -> SimState:
        """At the end of the followed segment, append the next stage's node: the policy's choice
        under the observed scenario branch (TPP), or the fixed path (open loop)."""
        if state.reference_step + 1 < len(state.reference):
            return state
        plan = state.plan
        stage = len(state.stage_nodes)  # stages already followed
        if stage >= plan.ego_tree.num_stages:  # past the horizon: keep speed and heading
            hold = state.reference[-1].copy()
            hold[:2] += (
                self.log.dt
                * hold[State.V]
                * np.array([np.cos(hold[State.YAW]), np.sin(hold[State.YAW])])
            )
            return replace(state, reference=np.vstack([state.reference, hold]))
        if plan.policy is not None:
            observed = self._observed_scenario(state, stage)
            node = int(plan.policy.choice[stage - 1][state.stage_nodes[-1], observed])
        else:
            node = plan.stage_nodes[stage]
        segment = plan.ego_tree.stages[stage].states[node]
        return replace(
            state,
            reference=np.vstack([state.reference, segment[1:]]),
            stage_nodes=(*state.stage_nodes, node),
        )

    def _observed_scenario(self, state: SimState, stage: int) -> int:
        """The scenario node of stage `stage` (1-based count of finished stages) closest to what the
        agents did, among the children of the branch observed so far."""
        plan = state.plan
        scenario = plan.scenario_tree
        ids = {name: i for i, name in enumerate(self.log.ids[t] for t in self.tracks)}
        rows = np.array([ids.get(name, -1) for name in scenario.agent_ids], dtype=int)
        parent = 0
        for k in range(stage):
            scenario_stage = scenario.stages[k]
            ego_row = state.stage_nodes[k] if scenario_stage.states.shape[0] > 1 else 0
            children = parent * scenario_stage.branching + np.arange(scenario_stage.branching)
            if k < stage - 1 or len(rows) == 0 or (rows < 0).all():
                observed = children[np.argmax(scenario_stage.prob[ego_row, children])]
            else:
                known = rows >= 0
                predicted = scenario_stage.states[ego_row][children][:, known, -1, :2]  # (B, A, 2)
                actual = state.agents[rows[known], :2]
                # agents near the ego decide which branch matters: weight by proximity
                distance = np.linalg.norm(actual - state.ego[:2], axis=-1)
                weight = 1.0 / (1.0 + (distance / OBSERVATION_SCALE) ** 2)
                error = (((predicted - actual[None]) ** 2).sum(-1) * weight).sum(-1)
                observed = children[int(np.argmin(error))]
            parent = int(observed)
        return parent

    def _step_agents(
        self, state: SimState
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, tuple | None]:
        """The agents' states `(A, 4)`, valid `(A,)`, arc lengths `(A,)`, stop-sign waits
        `(A, L)` (or None) and path pose (`SimState.path_pose`, or None) at the next step."""
        log, next_step = self.log, state.step + 1
        if self.config.agents == "log" or len(self.tracks) == 0:
            in_log = next_step < log.num_steps
            agents = log.states[self.tracks, next_step] if in_log else state.agents
            valid = (
                log.valid[self.tracks, next_step] if in_log else np.zeros(len(self.tracks), bool)
            )
            return agents.copy(), valid.copy(), state.agent_s, state.sign_wait, None
        dt, num_agents = log.dt, len(self.tracks)
        agents, is_valid = state.agents, state.agent_valid
        speed = agents[:, State.V]
        half_extent = self.half_extent
        if half_extent is None:
            half_extent = np.concatenate([log.extent[self.tracks], log.extent[[log.ego_index] * 2]])
            half_extent = half_extent / 2
        half_length = half_extent[:num_agents, 0]
        # the ego counts twice: where it is, and where it will be in EGO_LOOKAHEAD seconds at its
        # current velocity (an ego about to cut into an agent's path makes the agent brake;
        # its speed along that path is taken as 0, which is right for crossing traffic)
        ego_x, ego_y, ego_speed, ego_yaw = state.ego.tolist()
        ahead = EGO_LOOKAHEAD * ego_speed
        others_pose = np.empty((num_agents + 2, 3))  # x, y, yaw
        others_pose[:num_agents, :2] = agents[:, :2]
        others_pose[:num_agents, 2] = agents[:, State.YAW]
        others_pose[num_agents:] = [
            [ego_x, ego_y, ego_yaw],
            [ego_x + ahead * np.cos(ego_yaw), ego_y + ahead * np.sin(ego_yaw), ego_yaw],
        ]
        others_speed = np.append(speed, [ego_speed, 0.0])
        is_self = np.empty((num_agents, num_agents + 2), bool)
        is_self[:, :num_agents] = ~is_valid
        is_self.reshape(-1)[:: num_agents + 3] = True  # the diagonal
        is_self[:, num_agents] = False
        # where the ego will be only matters to crossing or merging agents: one driving the
        # ego's way sees the ego itself (else an ego behind it would make it brake)
        is_self[:, num_agents + 1] = np.abs(wrap_angle(agents[:, State.YAW] - ego_yaw)) < SAME_WAY
        # and an inattentive agent sees only the ego itself: it does not yield to it cutting in
        if self.inattentive is not None:
            is_self[:, num_agents + 1] |= self.inattentive
        is_searching = is_valid & ((self.desired_speed > 0.5) | (speed > 0.1))
        gap, leader = leaders(
            self.paths,
            state.agent_s,
            others_pose,
            half_extent,
            half_extent[:num_agents, 1],
            is_self,
            is_searching,
            self.boxes,
            state.path_pose,
        )
        gap = gap - half_length
        closing = speed - others_speed[leader]
        accel = idm_accel(speed, self.desired_speed, gap, closing, self.config.idm)
        if self.braking is not None and state.step - self.start < self.braking.shape[1]:
            is_braking = self.braking[:, state.step - self.start]
            accel = np.where(is_braking, np.minimum(accel, -self.config.brake_decel), accel)
        if self.script is not None:
            accel = self._scripted_accel(state, accel, speed, half_length)
        if self.light_s is not None:
            stop_s = self._light_stop(state, speed, half_length)
            accel = self._stop_line_accel(state, accel, speed, half_length, stop_s)
        new_speed = np.maximum(speed + accel * dt, 0.0)
        agent_s = np.where(is_valid, state.agent_s + (speed + new_speed) / 2 * dt, 0.0)
        path_pose = self.paths.segment_pose(agent_s)
        xy, heading = path_pose
        # one that has not moved along its path keeps its pose: a path's first segment may run at
        # an angle from where a car stands to its lane, and a parked car does not turn on the spot
        unmoved = (agent_s <= 0.0)[:, None]
        moved = np.concatenate([xy, new_speed[:, None], heading[:, None]], axis=1)
        new = np.where(unmoved & _POSE_COLUMNS, agents, moved)
        # one not on the road yet stays as it is, until it appears as the log has it
        appearing = ~is_valid & (self.first_step == next_step)
        new = np.where((~is_valid & ~appearing)[:, None], agents, new)
        if next_step < log.num_steps and appearing.any():
            new[appearing] = log.states[self.tracks[appearing], next_step]
        sign_wait = self._sign_wait(state, agent_s, new_speed, half_length)
        return new, is_valid | appearing, agent_s, sign_wait, path_pose

    def _sign_wait(
        self, state: SimState, agent_s: np.ndarray, speed: np.ndarray, half_length: np.ndarray
    ) -> np.ndarray | None:
        """`state.sign_wait` `(A, L)` [s] with this step added where an agent now stands at a
        stop sign on its path (`tpp.types.stands_at_stop_sign`)."""
        if state.sign_wait is None:
            return None
        room = self.light_s - (agent_s + half_length)[:, None]  # (A, L) front to the line
        standing = (
            self.log.traffic_lights.is_stop_sign[None]
            & stands_at_stop_sign(-room, speed[:, None])
            & state.agent_valid[:, None]
        )
        return state.sign_wait + np.where(standing, self.log.dt, 0.0)

    def _scripted_accel(
        self, state: SimState, accel: np.ndarray, speed: np.ndarray, half_length: np.ndarray
    ) -> np.ndarray:
        """`accel` `(A,)` bounded by the script: its cap at this step, and its stop line while
        that is up (`_stop_line_accel`)."""
        script = self.script
        column = min(state.step, script.accel_cap.shape[1] - 1)
        accel = np.minimum(accel, script.accel_cap[:, column])
        is_stopping = (
            np.isfinite(script.stop_s)
            & (state.step >= script.stop_from)
            & (state.step < script.stop_until)
        )
        stop_s = np.where(is_stopping, script.stop_s, np.inf)
        return self._stop_line_accel(state, accel, speed, half_length, stop_s)

    def _stop_line_accel(
        self,
        state: SimState,
        accel: np.ndarray,
        speed: np.ndarray,
        half_length: np.ndarray,
        stop_s: np.ndarray,
    ) -> np.ndarray:
        """`accel` `(A,)` bounded by IDM toward a stop line at arc length `stop_s` `(A,)` [m]
        along each path (inf: none): a standing leader whose near edge is the line, so that the
        agent's front stops at it."""
        is_stopping = np.isfinite(stop_s)
        if not is_stopping.any():
            return accel
        idm = self.config.idm
        gap = np.where(is_stopping, stop_s, 0.0) + idm.min_gap - state.agent_s - half_length
        stop_accel = idm_accel(speed, self.desired_speed, gap, speed, idm)
        return np.where(is_stopping, np.minimum(accel, stop_accel), accel)

    def _light_stop(
        self, state: SimState, speed: np.ndarray, half_length: np.ndarray
    ) -> np.ndarray:
        """`(A,)` the arc length [m] of the nearest light ahead each agent must stop at now (inf:
        none): red, yellow while the agent can still stop before it at `LIGHT_STOP_DECEL`, or a
        stop sign it has not yet stood at for `STOP_SIGN_WAIT`; a front up to `LIGHT_OVERRUN` past
        the line counts as before it."""
        light = self.log.traffic_lights.at(state.step)  # (L,)
        room = self.light_s - (state.agent_s + half_length)[:, None]  # (A, L) front to the line
        can_stop = room + LIGHT_OVERRUN >= (speed**2 / (2.0 * LIGHT_STOP_DECEL))[:, None]
        must_stop = (light == LightState.RED)[None] | (
            (light == LightState.YELLOW)[None] & can_stop
        )
        if state.sign_wait is not None:  # (None: no stop signs)
            must_stop |= (light == LightState.STOP)[None] & (
                state.sign_wait < STOP_SIGN_WAIT - 1e-9
            )
        must_stop &= room >= -LIGHT_OVERRUN
        must_stop &= state.agent_valid[:, None]
        return np.where(must_stop, self.light_s, np.inf).min(axis=1, initial=np.inf)


def _unicycle_step(ego: np.ndarray, accel: float, yaw_rate: float, dt: float) -> np.ndarray:
    """`tpp.dynamics.step` of one state `(4,)` by `accel` [m/s^2] and `yaw_rate` [rad/s] (the same
    operations, on floats)."""
    x, y, speed, yaw = ego.tolist()
    travel = speed * dt
    return np.array(
        [
            x + travel * np.cos(yaw),
            y + travel * np.sin(yaw),
            max(speed + accel * dt, 0.0),
            yaw + yaw_rate * dt,
        ]
    )


def _script_rows(script: TrafficScript | None, tracks: np.ndarray) -> TrafficScript | None:
    """The rows of `script` for the simulated `tracks`."""
    if script is None:
        return None
    return TrafficScript(
        accel_cap=script.accel_cap[tracks],
        desired_speed=script.desired_speed[tracks],
        stop_s=script.stop_s[tracks],
        stop_from=script.stop_from[tracks],
        stop_until=script.stop_until[tracks],
        ignores_ego=script.ignores_ego[tracks],
    )


def lights_on_paths(
    paths: AgentPaths, lights: TrafficLights, lane_map, obeys: np.ndarray
) -> np.ndarray:
    """`(A, L)` the arc length [m] along each agent's path at which it meets each light's stop
    point, inf where it does not: the point lies within `LIGHT_ON_PATH` of the path, and where
    the light's lane is known, the path `LIGHT_LANE_CHECK` on (at most to the lane's end) runs
    within `LIGHT_ON_PATH` of that lane (a light for the left turn stops no one going straight).
    Agents not `obeys` `(A,)` meet none."""
    on = paths.project(lights.stop_point)  # (L, A)
    s, lateral = on.s.T, on.lateral.T  # (A, L)
    meets = (
        obeys[:, None] & (np.abs(lateral) < LIGHT_ON_PATH) & (s >= 0) & (s <= paths.length[:, None])
    )
    if lane_map is not None:
        for light in np.flatnonzero(lights.lane >= 0):
            lane = lane_map.centerlines[int(lights.lane[light])]
            lane_s, _, _ = project(lights.stop_point[light][None], lane)
            ahead = min(
                LIGHT_LANE_CHECK, float(lane_map.lengths[int(lights.lane[light])] - lane_s[0])
            )
            x, y, _ = paths.pose(s[:, light] + max(ahead, 0.0))
            _, offset, _ = project(np.stack([x, y], axis=1), lane)
            meets[:, light] &= np.abs(offset) < LIGHT_ON_PATH
    return np.where(meets, s, np.inf)


def logged_accel(log: SceneLog, step: int) -> float:
    """[m/s^2] the logged ego's speed difference into log step `step` over `log.dt`, 0 where the
    log does not hold the step before (a CommonRoad planning problem's ego, the first step)."""
    ego = log.ego_index
    if step < 1 or not log.valid[ego, step - 1 : step + 1].all():
        return 0.0
    speed = np.maximum(log.states[ego, step - 1 : step + 1, State.V], 0.0)
    return float(speed[1] - speed[0]) / log.dt


def braking_events(num_agents: int, num_steps: int, dt: float, config: SimConfig) -> np.ndarray:
    """`(num_agents, num_steps)`: which agent brakes at which simulated step. Events start as a
    Poisson process of `config.brake_rate` per agent and second and last `config.brake_seconds`;
    drawn from `config.seed` alone, so every planner meets the same events in an episode."""
    rng = np.random.default_rng([config.seed, 1])  # a stream apart from spawning's
    counts = rng.poisson(config.brake_rate * num_steps * dt, num_agents)
    most = int(counts.max(initial=0))
    start = rng.uniform(0, num_steps, (num_agents, most, 1))
    end = start + rng.uniform(*config.brake_seconds, (num_agents, most, 1)) / dt
    is_event = (np.arange(most) < counts[:, None])[..., None]
    steps = np.arange(num_steps)
    return (is_event & (steps >= start) & (steps < end)).any(axis=1)


def inattentive_agents(num_agents: int, config: SimConfig) -> np.ndarray:
    """`(num_agents,)`: which agents do not yield to where the ego is going, each with probability
    `config.inattentive`, drawn from `config.seed` alone (every planner meets the same ones)."""
    rng = np.random.default_rng([config.seed, 2])  # a stream apart from spawning's and braking's
    return rng.random(num_agents) < config.inattentive


def rollout(simulation: Simulation, planner, progress=None) -> Rollout:
    """Run one episode: replan on schedule, step, record. `planner.plan(scene) -> Plan`;
    `progress()` is called after every step."""
    return rollout_batch([simulation], [planner], progress)[0]


def rollout_batch(simulations: list[Simulation], planners: list, progress=None) -> list[Rollout]:
    """Run episodes side by side (planner `i` drives simulation `i`), each step for all of them:
    the episodes that replan at a step plan together (`tpp.planner.tpp.plan_batch`: the tree
    planners that share a learned predictor predict in one batch), and each episode is what it
    is alone. `progress()` is called after every step of every episode."""
    if len(simulations) != len(planners):
        raise ValueError(f"rollout_batch: {len(planners)} planners for {len(simulations)} episodes")
    states = [simulation.reset() for simulation in simulations]
    records = [_Record(state) for state in states]
    for step in range(max((s.num_steps for s in simulations), default=0)):
        running = [i for i, s in enumerate(simulations) if step < s.num_steps]
        replan = [i for i in running if simulations[i].needs_plan(states[i])]
        scenes = [simulations[i].observe(states[i]) for i in replan]
        for i, plan in zip(replan, plan_batch([planners[i] for i in replan], scenes)):
            simulation = simulations[i]
            records[i].plan_ms.append(plan.timing_ms["total"])
            if simulation.config.keep_plans:
                records[i].plans.append((states[i].step - simulation.start, plan))
            states[i] = simulation.with_plan(states[i], plan)
        for i in running:
            before = states[i].ego
            states[i] = simulations[i].step(states[i])
            records[i].add(states[i], before, simulations[i].log.dt)
            if progress is not None:
                progress()
    return [
        record.rollout(simulation, getattr(planner, "name", ""))
        for record, simulation, planner in zip(records, simulations, planners)
    ]


class _Record:
    """What `rollout_batch` keeps of one episode as it runs, from its first `state`."""

    def __init__(self, state: SimState) -> None:
        self.ego, self.agents, self.valid = [state.ego], [state.agents], [state.agent_valid]
        self.accel, self.yaw_rate, self.plan_ms, self.plans = [], [], [], []

    def add(self, state: SimState, ego_before: np.ndarray, dt: float) -> None:
        """The state after a step from an ego at `ego_before`."""
        self.accel.append(state.accel)
        self.yaw_rate.append(float(wrap_angle(state.ego[State.YAW] - ego_before[State.YAW])) / dt)
        self.ego.append(state.ego)
        self.agents.append(state.agents)
        self.valid.append(state.agent_valid)

    def rollout(self, simulation: Simulation, planner_name: str) -> Rollout:
        log, num, num_tracks = simulation.log, len(self.ego), len(simulation.tracks)
        return Rollout(
            ego=np.array(self.ego),
            ego_extent=log.extent[log.ego_index].astype(float),
            ego_accel=np.array(self.accel),
            ego_yaw_rate=np.array(self.yaw_rate),
            agents=np.array(self.agents).reshape(num, num_tracks, 4).transpose(1, 0, 2),
            agent_valid=np.array(self.valid).reshape(num, num_tracks).T,
            agent_extent=log.extent[simulation.tracks].astype(float),
            agent_kind=log.kind[simulation.tracks],
            dt=log.dt,
            lane_map=log.lane_map,
            route=simulation.route,
            plan_ms=np.array(self.plan_ms),
            name=log.name,
            planner=planner_name,
            plans=tuple(self.plans),
            traffic_lights=(
                None
                if log.traffic_lights is None
                else log.traffic_lights.steps(simulation.start, num)
            ),
        )
