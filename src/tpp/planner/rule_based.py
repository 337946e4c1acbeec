"""The rule-based peers of the tree planners: `idm` (after nuPlan's IDM planner) and `pdm` (after
PDM-Closed, Dauner et al., CoRL 2023).

Both drive the route's centreline (`Scene.route`) with the Intelligent Driver Model toward the
leader on it: the nearest agent of the predictor's most likely future whose box overlaps the
ego's corridor ahead. `idm` drives one proposal, at the speed limit on the centreline. `pdm`
drives `PeerConfig.speed_fractions` of the speed limit x `lateral_offsets` from the centreline, forecasts
every proposal against the most likely future, scores each with the closed-loop score's parts
(`tpp.metrics.score.forecast_scores`) and follows the best one.

A proposal is a unicycle rollout (the simulator's own dynamics): the yaw rate from pure pursuit
of a point `LOOKAHEAD_TIME` of travel ahead on the offset centreline, the acceleration from IDM,
both within the sampler's `DynamicLimits`; so the simulator reproduces it exactly, where
PDM-Closed tracks its proposals with an LQR controller on a kinematic bicycle. Each plan covers
the sampler's stage layout (`SamplerConfig.stage_durations`) and is given as an ego tree of one
node per stage, with the predictor's scenario tree for it and no policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from tpp.config import DynamicLimits, PlannerConfig, SamplerConfig
from tpp.dynamics import HEADING_SPEED, IDMParams, idm_accel
from tpp.dynamics import step as unicycle_step
from tpp.geometry import wrap_angle
from tpp.maps.lanes import LaneMap
from tpp.maps.polyline import arc_length, dedupe, interpolate, project, resample
from tpp.metrics.score import forecast_scores
from tpp.planner.tpp import StepTimes
from tpp.prediction.base import Predictor
from tpp.types import EgoStage, EgoTree, Plan, ScenarioStage, ScenarioTree, Scene, State

RULE_BASED_NAMES = ("pdm", "idm")
LOOKAHEAD_TIME = 1.0  # [s] pure pursuit aims this far ahead at the current speed ...
MIN_LOOKAHEAD = 4.0  # [m] ... and at least this far
CORRIDOR_MARGIN = 0.2  # [m] beyond the ego's half width: an agent this close is in its way
BLEND_LOOKAHEADS = 1.5  # the ego is taken to reach its offset this many lookaheads ahead
ROUTE_BEHIND = 10.0  # [m] of the route kept behind the ego
ROUTE_AHEAD = 60.0  # [m] of the route kept beyond the farthest the ego can drive in the horizon
ROUTE_SPACING = 1.0  # [m] the route is resampled at this spacing
ROUTE_OFF_ROAD = 1.0  # [m] a route point this far outside the drivable area is off the road
CURVE_LAT_ACCEL = 3.0  # [m/s^2] the desired speed takes the route's curves at this ...
CURVE_DECEL = 2.0  # [m/s^2] ... slowing for them at this
CURVE_WINDOW = 3.0  # [m] the route's turn is measured over this either side of a point
SCORE_TIE = 0.005  # proposals within this of the best score (0-1) tie: the first of them wins


@dataclass(frozen=True)
class Centreline:
    """The stretch of the route the proposals follow: `points` `(num_points, 2)` [m] and their
    arc lengths `s` `(num_points,)` [m]; `is_route_end`: the route ends where it ends (not cut)."""

    points: np.ndarray
    s: np.ndarray
    is_route_end: bool

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def curve_speed(self) -> np.ndarray:
        """`(num_points,)` [m/s] the highest speed at each point from which the ego can slow at
        `CURVE_DECEL` to take every curve ahead at `CURVE_LAT_ACCEL` (inf on a straight)."""
        heading = np.unwrap(np.arctan2(*np.diff(self.points, axis=0).T[::-1]))
        heading = np.concatenate([heading[:1], heading])  # per point: the segment arriving
        index = np.arange(len(self.points))
        window = max(round(CURVE_WINDOW / ROUTE_SPACING), 1)
        ahead = np.minimum(index + window, len(index) - 1)
        behind = np.maximum(index - window, 0)
        turn = np.abs(heading[ahead] - heading[behind])
        curvature = turn / np.maximum(self.s[ahead] - self.s[behind], 1e-6)
        with np.errstate(divide="ignore"):
            cap = np.sqrt(CURVE_LAT_ACCEL / curvature)  # (K,)
        to_curve = np.maximum(self.s[None, :] - self.s[:, None], 0.0)  # (K, K): from i to j
        reachable = np.sqrt(cap[None, :] ** 2 + 2.0 * CURVE_DECEL * to_curve)
        return np.where(index[None, :] >= index[:, None], reachable, np.inf).min(axis=1)


@dataclass(frozen=True)
class Forecast:
    """The predictor's most likely future of the present agents, per proposal.

    `states`: `(num_proposals or 1, num_agents, num_steps + 1, 4)` from now (row 1 when the
    prediction does not depend on the ego); `leaf`: `(num_proposals or 1,)` the most likely
    scenario leaf; `nodes`: `(num_proposals or 1, num_stages)` its scenario node per stage.
    """

    states: np.ndarray
    leaf: np.ndarray
    nodes: np.ndarray


@dataclass
class RuleBasedPlanner:
    """`name` "pdm" (proposals scored, the best followed) or "idm" (one proposal: the speed limit
    on the centreline). `predictor` is any `tpp.prediction.Predictor`; of `config` the sampler's
    stage layout, `dt` and `limits` apply."""

    name: str
    predictor: Predictor
    config: PlannerConfig = field(default_factory=PlannerConfig)

    def __post_init__(self) -> None:
        if self.name not in RULE_BASED_NAMES:
            raise ValueError(
                f"unknown rule-based planner {self.name!r}; choose from {', '.join(RULE_BASED_NAMES)}"
            )

    @property
    def idm(self) -> IDMParams:
        """The Intelligent Driver Model of `config.peers`."""
        peers = self.config.peers
        return IDMParams(
            max_accel=peers.max_accel,
            comfort_decel=peers.comfort_decel,
            time_headway=peers.time_headway,
            min_gap=peers.min_gap,
        )

    def proposal_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """`(num_proposals,)` speed fractions and lateral offsets [m], offsets varying fastest
        within a speed: `idm` has the one proposal of the first of each."""
        peers = self.config.peers
        if self.name == "idm":
            return np.array(peers.speed_fractions[:1], float), np.array(peers.lateral_offsets[:1])
        fractions, offsets = np.meshgrid(
            peers.speed_fractions, peers.lateral_offsets, indexing="ij"
        )
        return fractions.ravel().astype(float), offsets.ravel().astype(float)

    def plan(self, scene: Scene) -> Plan:
        lap = StepTimes()
        timing = lap.ms
        sampler = self.config.sampler
        fractions, offsets = self.proposal_grid()
        centreline = route_centreline(scene, sampler)
        desired = fractions * ego_speed_limit(scene)
        drive = {
            "scene": scene,
            "centreline": centreline,
            "offsets": offsets,
            "desired_speed": desired,
            "num_steps": sum(sampler.stage_steps),
            "dt": sampler.dt,
            "idm": self.idm,
            "limits": sampler.limits,
        }
        free = drive_proposals(**drive, agents=None, agent_extent=None)  # 1. free-road proposals
        lap("sample")
        scenario = self.predictor.predict(scene, proposal_tree(free, sampler))  # 2. predict
        lap("predict")
        forecast = most_likely_future(scenario, scene)
        states = drive_proposals(  # 3. the proposals behind the forecast leaders
            **drive, agents=forecast.states, agent_extent=scenario.agent_extent
        )
        lap("sample")
        if scenario.is_ego_conditioned:  # the future the proposals themselves meet
            scenario = self.predictor.predict(scene, proposal_tree(states, sampler))
            lap("predict")
            forecast = most_likely_future(scenario, scene)
        terms: dict[str, float] = {}
        chosen = 0
        value = 0.0
        if self.name == "pdm":  # 4. score the proposals against the forecast
            s_start, _, _ = project(states[:, 0, :2], centreline.points)
            s_end, _, _ = project(states[:, -1, :2], centreline.points)
            scores = forecast_scores(
                states,
                scene.ego.extent,
                forecast.states,
                scenario.agent_extent,
                scenario.agent_kind,
                s_end - s_start,
                sampler.dt,
                scene.lane_map,
                scene.speed_limit,
            )
            lap("cost")
            chosen = best_proposal(scores["score"])  # 5. the best
            terms = {name: float(values[chosen]) for name, values in scores.items()}
            value = 1.0 - terms["score"]
        lap("solve")
        ego_tree = proposal_tree(states[chosen : chosen + 1], sampler)  # 6. the plan
        row = chosen if forecast.nodes.shape[0] > 1 else 0
        timing["total"] = sum(timing.values())
        return Plan(
            planner=self.name,
            trajectory=states[chosen],
            stage_nodes=[0] * ego_tree.num_stages,
            scenario_nodes=[int(m) for m in forecast.nodes[row]],
            ego_tree=ego_tree,
            scenario_tree=scenario_rows(scenario, chosen),
            policy=None,
            value=float(value),
            cost_terms=terms,
            timing_ms=timing,
        )


def best_proposal(scores: np.ndarray) -> int:
    """The first proposal whose score is within `SCORE_TIE` of the best."""
    return int(np.flatnonzero(scores >= scores.max() - SCORE_TIE)[0])


def ego_speed_limit(scene: Scene) -> float:
    """[m/s] the speed limit of the ego's lane (closest with its heading), else the scene's."""
    if scene.lane_map is None:
        return float(scene.speed_limit)
    ego = scene.ego
    lane = scene.lane_map.project(np.array([[ego.x, ego.y]]), np.array([ego.yaw])).lane
    limit = float(scene.lane_map.speed_limits[lane[0]])
    return limit if np.isfinite(limit) else float(scene.speed_limit)


def route_centreline(scene: Scene, sampler: SamplerConfig) -> Centreline:
    """The route (or, without one, a straight line along the ego's heading; kept on the road by
    `on_the_road`) from `ROUTE_BEHIND` behind the ego to `ROUTE_AHEAD` beyond the farthest it can drive in the horizon (at the
    sampler's `max_accel`), resampled every `ROUTE_SPACING`."""
    ego = scene.ego
    horizon = sampler.horizon
    reach = ego.speed * horizon + 0.5 * sampler.limits.max_accel * horizon**2 + ROUTE_AHEAD
    if scene.route is None:
        heading = np.array([np.cos(ego.yaw), np.sin(ego.yaw)])
        points = np.array([ego.x, ego.y]) + np.array([-ROUTE_BEHIND, reach])[:, None] * heading
        return Centreline(points, arc_length(points), is_route_end=False)
    route = dedupe(scene.route)
    s_ego, _, _ = project(np.array([[ego.x, ego.y]]), route)
    if scene.lane_map is not None:
        route = on_the_road(route, float(s_ego[0]), scene.lane_map, reach)
    s_route = arc_length(route)
    low = max(float(s_ego[0]) - ROUTE_BEHIND, 0.0)
    high = min(float(s_ego[0]) + reach, float(s_route[-1]))
    inner = (s_route > low) & (s_route < high)
    ends, _ = interpolate(route, s_route, np.array([low, high]))
    points = dedupe(np.vstack([ends[:1], route[inner], ends[1:]]))
    if len(points) < 2:
        heading = np.array([np.cos(ego.yaw), np.sin(ego.yaw)])
        points = np.array([ego.x, ego.y]) + np.array([0.0, reach])[:, None] * heading
    points = resample(points, ROUTE_SPACING)
    return Centreline(points, arc_length(points), is_route_end=high >= s_route[-1] - 1e-6)


def on_the_road(route: np.ndarray, s_ego: float, lane_map: LaneMap, reach: float) -> np.ndarray:
    """`route` `(num_points, 2)`, but where it leaves the drivable area ahead of arc length
    `s_ego` [m] by more than `ROUTE_OFF_ROAD` (a logged path's straight extension past its end
    runs off the map), on from its last point on the road along the lane graph for `reach` [m]
    (`LaneMap.path_from`, the straightest successors)."""
    s_route = arc_length(route)
    signed = lane_map.drivable_field.signed_distance(route)
    is_off = (signed < -ROUTE_OFF_ROAD) & (s_route > s_ego)
    if not is_off.any():
        return route
    last = max(int(np.argmax(is_off)) - 1, 0)
    heading = np.arctan2(*(route[last + 1] - route[last])[::-1])
    on = lane_map.project(route[last : last + 1], np.array([heading]))
    if on.distance[0] > lane_map.widths[on.lane[0]] / 2:
        return route
    onward = lane_map.path_from(int(on.lane[0]), float(on.s[0]), reach, by_turn=True)
    return dedupe(np.vstack([route[: last + 1], onward]))


def agent_intervals(
    centreline: Centreline, agents: np.ndarray, agent_extent: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Each agent box's extent along and across the centreline, and its speed along it.

    `agents` `(..., num_agents, num_steps + 1, 4)`, `agent_extent` `(num_agents, 2)`; returns
    `s_low`, `s_high`, `lateral_low`, `lateral_high` [m] and `speed_along` [m/s], each of the
    agents' leading shape. Agents whose centre projects onto either end of the stretch are
    placed out of reach (their `s_low` is inf)."""
    shape = agents.shape[:-1]
    s, lateral, heading = project(agents[..., :2].reshape(-1, 2), centreline.points)
    s, lateral, heading = s.reshape(shape), lateral.reshape(shape), heading.reshape(shape)
    relative = wrap_angle(agents[..., State.YAW] - heading)
    half_length = agent_extent[:, None, 0] / 2
    half_width = agent_extent[:, None, 1] / 2
    along = np.abs(half_length * np.cos(relative)) + np.abs(half_width * np.sin(relative))
    across = np.abs(half_length * np.sin(relative)) + np.abs(half_width * np.cos(relative))
    is_beside_stretch = (s <= 1e-6) | (s >= centreline.length - 1e-6)
    s_low = np.where(is_beside_stretch, np.inf, s - along)
    speed_along = agents[..., State.V] * np.cos(relative)
    return s_low, s + along, lateral - across, lateral + across, speed_along


def drive_proposals(
    scene: Scene,
    centreline: Centreline,
    offsets: np.ndarray,
    desired_speed: np.ndarray,
    num_steps: int,
    dt: float,
    idm: IDMParams,
    limits: DynamicLimits,
    agents: np.ndarray | None,
    agent_extent: np.ndarray | None,
) -> np.ndarray:
    """`(num_proposals, num_steps + 1, 4)` the ego's unicycle driven `offsets` `(P,)` [m] beside
    the centreline at IDM toward `desired_speed` `(P,)` [m/s] (lowered where the centreline's
    curves ahead call for it, `Centreline.curve_speed`), every `dt` [s].

    The leader of a proposal at each step is the nearest agent of `agents` `(P or 1, num_agents,
    num_steps + 1, 4)` (None: a free road) whose box reaches into the ego's corridor (half its
    width plus `CORRIDOR_MARGIN` either side of its path, which runs from its lateral place now
    to its offset over `BLEND_LOOKAHEADS` pursuit lookaheads) with its far end ahead of the ego's
    centre; the gap is from the ego's front to the box's near end, and the route's end (where it
    is not cut) stands as a leader too. The yaw rate is
    pure pursuit of the offset centreline `max(MIN_LOOKAHEAD, LOOKAHEAD_TIME * speed)` ahead."""
    ego = scene.ego
    num_proposals = len(offsets)
    state = np.tile(ego.array, (num_proposals, 1))
    states = [state]
    half_length, half_width = ego.length / 2, ego.width / 2 + CORRIDOR_MARGIN
    if agents is not None:  # only those that come near the stretch can lead
        distance = np.linalg.norm(agents[..., :2] - ego.array[:2], axis=-1)  # (P or 1, A, T+1)
        is_near = (distance < centreline.length + ROUTE_BEHIND).any(axis=(0, 2))
        agents, agent_extent = agents[:, is_near], agent_extent[is_near]
    has_agents = agents is not None and agents.shape[1] > 0
    if has_agents:
        s_low, s_high, lat_low, lat_high, speed_along = agent_intervals(
            centreline, agents, agent_extent
        )
    max_decel = min(idm.max_decel, limits.max_decel)
    curve_speed = centreline.curve_speed()
    for t in range(num_steps):
        speed = state[:, State.V]
        s, lateral, _ = project(state[:, :2], centreline.points)
        desired = np.minimum(desired_speed, np.interp(s, centreline.s, curve_speed))
        gap = np.full(num_proposals, np.inf)
        leader_speed = np.zeros(num_proposals)
        if centreline.is_route_end:
            gap = centreline.length - (s + half_length)
        if has_agents:
            # where the ego will be across the centreline when it reaches each agent
            ahead = s_low[..., t] - s[:, None]  # (P, A)
            blend = np.clip(ahead / (BLEND_LOOKAHEADS * lookahead(speed))[:, None], 0.0, 1.0)
            path_lateral = lateral[:, None] + (offsets - lateral)[:, None] * blend
            is_in_way = (
                (lat_high[..., t] >= path_lateral - half_width)
                & (lat_low[..., t] <= path_lateral + half_width)
                & (s_high[..., t] > s[:, None])
            )  # (P, A)
            agent_gap = np.where(
                is_in_way, np.maximum(s_low[..., t] - (s + half_length)[:, None], 0.0), np.inf
            )
            nearest = agent_gap.argmin(axis=1)
            nearest_gap = agent_gap[np.arange(num_proposals), nearest]
            nearer = nearest_gap < gap
            rows = np.arange(num_proposals) if speed_along.shape[0] > 1 else 0
            gap = np.where(nearer, nearest_gap, gap)
            leader_speed = np.where(nearer, speed_along[rows, nearest, t], leader_speed)
        accel = peer_accel(speed, desired, np.maximum(gap, 0.0), speed - leader_speed, idm)
        accel = np.clip(accel, -max_decel, min(idm.max_accel, limits.max_accel))
        yaw_rate = pursuit_yaw_rate(state, centreline, s, offsets, limits)
        state = unicycle_step(state, np.stack([accel, yaw_rate], axis=-1), dt)
        states.append(state)
    return np.stack(states, axis=1)


def peer_accel(
    speed: np.ndarray,
    desired_speed: np.ndarray,
    gap: np.ndarray,
    closing_speed: np.ndarray,
    idm: IDMParams,
) -> np.ndarray:
    """[m/s^2] IDM (`tpp.dynamics.idm_accel`) with its free-road term bounded below by
    `-idm.comfort_decel`: an ego above its desired speed (a lower limit ahead, a slower
    proposal) slows at a comfortable rate, while the leader term brakes as hard as IDM says
    (the caller bounds the total)."""
    unbounded = replace(idm, max_decel=np.inf)
    free = idm_accel(speed, desired_speed, np.inf, 0.0, unbounded)
    total = idm_accel(speed, desired_speed, gap, closing_speed, unbounded)
    return np.maximum(free, -idm.comfort_decel) + (total - free)


def lookahead(speed: np.ndarray) -> np.ndarray:
    """[m] how far ahead pure pursuit aims at `speed` [m/s]."""
    return np.maximum(MIN_LOOKAHEAD, LOOKAHEAD_TIME * speed)


def pursuit_yaw_rate(
    state: np.ndarray,
    centreline: Centreline,
    s: np.ndarray,
    offsets: np.ndarray,
    limits: DynamicLimits,
) -> np.ndarray:
    """`(P,)` [rad/s] pure pursuit of the point `offsets` [m] beside the centreline a lookahead
    ahead of arc length `s` `(P,)`, within the limits' curvature, yaw rate and lateral
    acceleration (0 below `HEADING_SPEED`)."""
    speed = state[:, State.V]
    point, heading = interpolate(centreline.points, centreline.s, s + lookahead(speed))
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    target = point + offsets[:, None] * normal
    to_target = target - state[:, :2]
    distance = np.maximum(np.linalg.norm(to_target, axis=-1), 1e-6)
    bearing = wrap_angle(np.arctan2(to_target[:, 1], to_target[:, 0]) - state[:, State.YAW])
    curvature = np.clip(
        2.0 * np.sin(bearing) / distance, -limits.max_curvature, limits.max_curvature
    )
    bound = np.minimum(limits.max_yaw_rate, limits.max_lat_accel / np.maximum(speed, 1e-6))
    yaw_rate = np.clip(speed * curvature, -bound, bound)
    return np.where(speed < HEADING_SPEED, 0.0, yaw_rate)


def proposal_tree(states: np.ndarray, sampler: SamplerConfig) -> EgoTree:
    """An ego tree of one chain of nodes per proposal: `states` `(P, num_steps + 1, 4)` cut into
    the sampler's stages (node `p` of every stage is proposal `p`)."""
    num_proposals = len(states)
    dt = sampler.dt
    speed = states[..., State.V]
    accel = np.gradient(speed, dt, axis=1)
    yaw_rate = np.gradient(np.unwrap(states[..., State.YAW], axis=1), dt, axis=1)
    curvature = np.where(speed > HEADING_SPEED, yaw_rate / np.maximum(speed, 1e-6), 0.0)
    derived = {
        "accel": accel,
        "yaw_rate": yaw_rate,
        "curvature": curvature,
        "lat_accel": speed * yaw_rate,
        "jerk": np.gradient(accel, dt, axis=1),
    }
    stages, start = [], 0
    for k, steps in enumerate(sampler.stage_steps):
        window = slice(start, start + steps + 1)
        parent = np.zeros(num_proposals, int) if k == 0 else np.arange(num_proposals)
        stages.append(
            EgoStage(
                parent=parent,
                states=states[:, window],
                times=dt * np.arange(start, start + steps + 1),
                **{name: values[:, window] for name, values in derived.items()},
            )
        )
        start += steps
    return EgoTree(root=states[0, 0].copy(), stages=tuple(stages), dt=dt)


def most_likely_future(scenario: ScenarioTree, scene: Scene) -> Forecast:
    """The most likely scenario leaf of each ego chain of `scenario` (one node per stage per
    proposal, `proposal_tree`) and the agents' states along it, from their current ones."""
    num_rows = max(stage.prob.shape[0] for stage in scenario.stages)
    log_prob = np.zeros((num_rows, 1))
    with np.errstate(divide="ignore"):
        for stage in scenario.stages:
            log_prob = np.repeat(log_prob, stage.branching, axis=1) + np.log(stage.prob)
    leaf = log_prob.argmax(axis=1)  # (E,)
    below = np.cumprod([stage.branching for stage in scenario.stages][::-1])[::-1]
    below = np.append(below[1:], 1)  # leaves under one node of each stage
    nodes = leaf[:, None] // below[None]  # (E, N)
    index = {name: i for i, name in enumerate(scene.agents.ids)}
    rows = np.array([index[name] for name in scenario.agent_ids], dtype=int)
    current = scene.agents.current[rows]  # (A, 4)
    pieces = [np.broadcast_to(current[None, :, None], (num_rows, len(rows), 1, 4))]
    for k, stage in enumerate(scenario.stages):
        ego_rows = np.arange(num_rows) if stage.states.shape[0] > 1 else np.zeros(num_rows, int)
        pieces.append(stage.states[ego_rows, nodes[:, k]])  # (E, A, T_k, 4)
    return Forecast(states=np.concatenate(pieces, axis=2), leaf=leaf, nodes=nodes)


def scenario_rows(scenario: ScenarioTree, proposal: int) -> ScenarioTree:
    """`scenario` for the one chain of `proposal` (its ego-conditioned rows; broadcast stages
    as they are)."""
    stages = tuple(
        stage
        if stage.states.shape[0] == 1
        else ScenarioStage(
            branching=stage.branching,
            states=stage.states[proposal : proposal + 1],
            prob=stage.prob[proposal : proposal + 1],
        )
        for stage in scenario.stages
    )
    return ScenarioTree(
        stages=stages,
        agent_extent=scenario.agent_extent,
        agent_kind=scenario.agent_kind,
        agent_ids=scenario.agent_ids,
        is_ego_conditioned=scenario.is_ego_conditioned,
    )
