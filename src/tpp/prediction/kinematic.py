"""Kinematic scenario trees, not ego-conditioned: every agent drives straight along its heading.

`ConstantVelocityPredictor` ("cv"): one mode per stage, everyone keeps speed.
`KinematicPredictor` ("kinematic", the paper's 2-mode model): per stage, joint mode 0 everyone
keeps speed (probability `keep_prob`), joint mode 1 everyone brakes at `brake_decel` to a stop.
`SingleBrakePredictor` ("kinematic-single"): joint mode 0 everyone keeps speed; mode `j` the
`j`-th nearest moving agent ahead of the ego brakes at `brake_decel` while everyone else keeps
speed (`config.single_brake_agents` such modes): one car braking on its own, which the joint
braking mode cannot hold (the simulator's braking events are each agent's own). In closed loop
it is no better than "kinematic" (README, "Single cars braking").
`ConstantTurnPredictor` ("ctr"): one mode, everyone keeps speed and its yaw rate now (a
reference for the learned models: it is what turning cars mostly do over 2 s).
`LaneChangePredictor` ("kinematic-lanes"): the two modes of "kinematic" and a third in which every
moving vehicle at a junction turns (`turning_paths`, `path_following_rates`) and every other one on
a lane with a neighbour lane changes toward it (`lane_change_controls`): a car that turns or goes
straight on, changes lane or keeps it, which straight lines along the heading cannot hold.
Each stage continues from its parent scenario node's end state, through the unicycle (zero yaw
rate but for "ctr" and the turns and lane changes of "kinematic-lanes"; `tpp.dynamics.rollout`,
so speed never goes below zero).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tpp.config import PredictorConfig
from tpp.dynamics import MOVING_SPEED, rollout
from tpp.geometry import wrap_angle
from tpp.maps.paths import AgentPaths
from tpp.maps.polyline import arc_length, dedupe
from tpp.prediction.base import (
    PREDICTORS,
    make_tree,
    neighbour_side,
    present_agents,
    stage_start,
    tile_mode_prob,
)
from tpp.types import Agents, AgentType, EgoTree, ScenarioStage, ScenarioTree, Scene, State


class _AccelModePredictor:
    """Joint modes in which each agent holds a longitudinal acceleration of its own (the table of
    `mode_accel_table`, which a subclass provides), zero yaw rate but where `yaw_rates` or
    `mode_yaw_rates` says."""

    name = "accel_modes"

    def yaw_rates(self, agents: Agents, dt: float) -> np.ndarray:
        """`(A,)` [rad/s] every agent's yaw rate over the prediction (here 0), from its history
        sampled every `dt` [s]."""
        return np.zeros(agents.num_agents)

    def mode_accel_table(self, scene: Scene, agents: Agents) -> tuple[np.ndarray, np.ndarray]:
        """`(B, A)` [m/s^2] each agent's acceleration in each joint mode, and the modes'
        probabilities `(B,)`."""
        raise NotImplementedError

    def turn_sides(self, scene: Scene, agents: Agents) -> np.ndarray | None:
        """`(A,)` what `mode_yaw_rates` reads of each agent (here nothing: None)."""
        return None

    def mode_yaw_rates(
        self, scene: Scene, sides: np.ndarray | None, start: np.ndarray, num_steps: int, dt: float
    ) -> np.ndarray | None:
        """`(M, A, num_steps)` [rad/s] each agent's yaw rate over a stage in each scenario node
        `M` (its joint mode `m % B`) from the stage's start states `start` `(M, A, 4)` and
        `turn_sides`, or None for `yaw_rates` in every mode (here)."""
        return None

    def predict(
        self, scene: Scene, ego_tree: EgoTree, relevant: np.ndarray | None = None
    ) -> ScenarioTree:
        agents = present_agents(scene)
        yaw_rates = self.yaw_rates(agents, scene.dt)
        accel_table, mode_prob = self.mode_accel_table(scene, agents)  # of all: who brakes
        if relevant is not None:
            agents, yaw_rates = agents.select(relevant), yaw_rates[relevant]
            accel_table = accel_table[:, relevant]
        sides = self.turn_sides(scene, agents)
        current = agents.current  # (A, 4)
        num_modes = len(mode_prob)
        stages = []
        end = None
        for stage in ego_tree.stages:
            start = stage_start(end, current, stage.parent, num_modes, 1)  # (1, M, A, 4)
            num_scen = start.shape[1]
            accel = accel_table[np.arange(num_scen) % num_modes]  # (M, A)
            controls = np.zeros((*start.shape[:3], stage.num_steps, 2))
            controls[..., 0] = accel[None, :, :, None]
            turning = self.mode_yaw_rates(scene, sides, start[0], stage.num_steps, ego_tree.dt)
            controls[..., 1] = yaw_rates[None, None, :, None] if turning is None else turning
            states = rollout(start, controls, ego_tree.dt)[..., 1:, :]  # (1, M, A, T, 4)
            end = states[..., -1, :]
            prob = tile_mode_prob(mode_prob, num_scen // num_modes)
            stages.append(ScenarioStage(branching=num_modes, states=states, prob=prob))
        return make_tree(stages, agents, is_ego_conditioned=False)


class _ConstantAccelPredictor(_AccelModePredictor):
    """Joint modes of one constant acceleration for every agent: `mode_accels` `(B,)` [m/s^2],
    `mode_prob` `(B,)` summing to 1."""

    name = "constant_accel"

    def __init__(self, mode_accels: np.ndarray, mode_prob: np.ndarray) -> None:
        self.mode_accels = np.asarray(mode_accels, dtype=float)
        self.mode_prob = np.asarray(mode_prob, dtype=float)

    def mode_accel_table(self, scene: Scene, agents: Agents) -> tuple[np.ndarray, np.ndarray]:
        table = np.repeat(self.mode_accels[:, None], agents.num_agents, axis=1)
        return table, self.mode_prob


class ConstantVelocityPredictor(_ConstantAccelPredictor):
    """One mode: every agent keeps its speed and heading."""

    name = "cv"

    def __init__(self, config: PredictorConfig | None = None) -> None:
        super().__init__(mode_accels=np.zeros(1), mode_prob=np.ones(1))


class KinematicPredictor(_ConstantAccelPredictor):
    """Two joint modes per stage: keep speed (`config.keep_prob`) or brake at `config.brake_decel`."""

    name = "kinematic"

    def __init__(self, config: PredictorConfig | None = None) -> None:
        config = PredictorConfig() if config is None else config
        super().__init__(
            mode_accels=np.array([0.0, -config.brake_decel]),
            mode_prob=np.array([config.keep_prob, 1.0 - config.keep_prob]),
        )


LANE_CHANGE_PROB = 0.1  # "kinematic-lanes": probability of the lane-change mode
LANE_CHANGE_SPEED = 1.0  # [m/s] sideways speed of a lane change
LANE_CHANGE_TURN = 0.3  # [s] a lane change turns onto its heading over this much of a stage
LANE_CHANGE_KINDS = (AgentType.VEHICLE, AgentType.CYCLIST)
ON_LANE_HEADING = np.pi / 4  # [rad] farther from its lane's heading an agent is not on the lane
SIDE_SPEED = 0.2  # [m/s] sideways speed from which an agent changes toward the side it moves to
TURN_REACH = 4.0  # [s] at its speed: a fork this near ahead is one an agent may turn at
TURN_MIN = 0.5  # [rad] a path that turns by less (over the reach) is no turn
COMMITTED_TURN = 0.2  # [rad] turned this far from its turning lane's start: in the turn
PATH_SPACING = 1.0  # [m] vertex spacing of a turning agent's path


class LaneChangePredictor(KinematicPredictor):
    """Three joint modes per stage: keep speed, brake (as "kinematic", together `1 -
    LANE_CHANGE_PROB` in the ratio `config.keep_prob`), and leave the lane (`LANE_CHANGE_PROB`):
    at constant speed every moving vehicle or cyclist at a junction turns (`turning_paths`: it
    follows a turning lane it is on, or the turn at a fork ahead that comes nearest to the ego),
    and every other one on a lane with a neighbour lane heads toward it
    (`lane_change_controls`); the others keep speed in it. One in the turn already (its heading
    `COMMITTED_TURN` from its turning lane's start) follows that lane in every mode. Without a
    lane map nobody leaves their lane."""

    name = "kinematic-lanes"

    def __init__(self, config: PredictorConfig | None = None) -> None:
        super().__init__(config)
        self.mode_accels = np.append(self.mode_accels, 0.0)
        self.mode_prob = np.append(self.mode_prob * (1.0 - LANE_CHANGE_PROB), LANE_CHANGE_PROB)

    def turn_sides(self, scene: Scene, agents: Agents) -> Deviations | None:
        if scene.lane_map is None:
            return None
        lane_map, current = scene.lane_map, agents.current
        proj = lane_map.project(current[:, :2], current[:, State.YAW])  # once, for both
        turning, committed, paths = turning_paths(lane_map, agents, scene.ego.array[:2], proj)
        side = np.where(turning, 0.0, lane_change_sides(lane_map, agents, proj))
        return Deviations(side=side, turning=turning, committed=committed, paths=paths)

    def mode_yaw_rates(
        self, scene: Scene, sides: Deviations | None, start: np.ndarray, num_steps: int, dt: float
    ) -> np.ndarray | None:
        num_modes = len(self.mode_prob)
        rates = np.zeros((*start.shape[:2], num_steps))
        deviating = np.arange(len(start)) % num_modes == num_modes - 1
        if sides is None:
            return rates
        if sides.side.any():
            rates[deviating] = lane_change_controls(
                scene.lane_map, start[deviating], sides.side, num_steps, dt
            )
        if sides.turning.any():
            # the turners in the third mode, and those in the turn already in every mode
            follows = deviating[:, None] | sides.committed[sides.turning][None]  # (M, turners)
            accel = np.broadcast_to(
                self.mode_accels[np.arange(len(start)) % num_modes, None], follows.shape
            )
            turners = start[:, sides.turning]
            rows, columns = np.nonzero(follows)
            following = path_following_rates(sides.paths, turners, accel, num_steps, dt)
            rates[rows, np.flatnonzero(sides.turning)[columns]] = following[rows, columns]
        return rates


@dataclass(frozen=True)
class Deviations:
    """How each agent `(A,)` leaves its lane in the third mode of "kinematic-lanes": `side` of a
    lane change (+1 left, -1 right, 0 none), whether it is `turning`, whether it is `committed` to
    the turn (in every mode), and the paths the turning ones follow (`tpp.maps.paths.AgentPaths`,
    one row per turning agent, in order; None if none)."""

    side: np.ndarray
    turning: np.ndarray
    committed: np.ndarray
    paths: AgentPaths | None


def turning_paths(
    lane_map, agents: Agents, ego_xy: np.ndarray, proj=None
) -> tuple[np.ndarray, np.ndarray, AgentPaths | None]:
    """`(A,)` which agents turn in the third mode of "kinematic-lanes", `(A,)` which of them are in
    the turn already, and their paths. An agent that `may_leave_lane` turns where its lane leaves
    a fork and turns by `TURN_MIN` or more within `TURN_REACH` at its speed (it follows that lane;
    in the turn already, and so in every mode, once its heading is `COMMITTED_TURN` or more from
    the lane's start heading), or where a fork lies within that reach ahead (it takes, of the
    fork's lanes other than the straightest, the one whose path comes nearest to `ego_xy` `(2,)`);
    then on along the straightest successors. `proj`: the agents' `lane_map.project` (None: made
    here)."""
    current = agents.current
    if proj is None:
        proj = lane_map.project(current[:, :2], current[:, State.YAW])
    successors = lane_map.successors_by_turn
    leaves_fork = np.zeros(lane_map.num_lanes, dtype=bool)  # a lane that is one way of a fork
    for nexts in successors:
        if len(nexts) > 1:
            leaves_fork[list(nexts)] = True
    candidates = np.flatnonzero(may_leave_lane(lane_map, agents, proj))
    reach = np.maximum(current[:, State.V] * TURN_REACH, 10.0)  # [m]
    num_points = int(reach[candidates].max(initial=0.0) / PATH_SPACING) + 2
    turning = np.zeros(agents.num_agents, dtype=bool)
    committed = np.zeros(agents.num_agents, dtype=bool)
    grids = []
    for a in candidates:
        lane, s = int(proj.lane[a]), float(proj.s[a])
        chains = [lane_map.successor_chain(lane, s, reach[a])]  # along the straightest
        if not leaves_fork[lane]:
            chains = _fork_turns(lane_map, chains[0], s, reach[a])
        paths = [_grid(lane_map.path_through(chain, s), num_points) for chain in chains]
        paths = [p for p in paths if p is not None and _turn_of(p, reach[a]) >= TURN_MIN]
        if paths:
            gaps = [np.hypot(*(path - ego_xy).T).min() for path in paths]
            turning[a] = True
            grids.append(paths[int(np.argmin(gaps))])
            if leaves_fork[lane]:
                first = np.diff(lane_map.centerlines[lane][:2], axis=0)[0]
                turned = wrap_angle(current[a, State.YAW] - np.arctan2(first[1], first[0]))
                committed[a] = abs(turned) >= COMMITTED_TURN
    paths = AgentPaths.from_vertices(np.stack(grids), PATH_SPACING) if grids else None
    return turning, committed, paths


def _fork_turns(lane_map, chain: list[int], s: float, reach: float) -> list[list[int]]:
    """The chains that take each lane other than the straightest at the first fork of `chain`
    (which starts at arc length `s` [m] on its first lane) within `reach` [m], then on along the
    straightest; none where no fork lies within reach."""
    successors = lane_map.successors_by_turn
    covered = lane_map.lengths[chain[0]] - s  # [m] to the end of the chain's lane `i`
    for i, lane in enumerate(chain):
        if covered > reach:
            return []
        if len(successors[lane]) > 1:
            return [
                [*chain[: i + 1], *lane_map.successor_chain(turn, 0.0, reach - covered)]
                for turn in successors[lane][1:]
            ]
        if i + 1 < len(chain):
            covered += lane_map.lengths[chain[i + 1]]
    return []


def _grid(path: np.ndarray, num_points: int) -> np.ndarray | None:
    """`(num_points, 2)` vertices `PATH_SPACING` apart along `path` `(P, 2)`, on straight past its
    end (None for a path of no length)."""
    path = dedupe(path)
    if len(path) < 2:
        return None
    along = arc_length(path)
    spots = np.arange(num_points) * PATH_SPACING
    grid = np.stack([np.interp(spots, along, path[:, k]) for k in range(2)], axis=-1)
    past = spots > along[-1]
    direction = (path[-1] - path[-2]) / (along[-1] - along[-2])
    grid[past] = path[-1] + (spots[past] - along[-1])[:, None] * direction
    return grid


def _turn_of(path: np.ndarray, reach: float) -> float:
    """[rad] how far the heading of `path` `(P, 2)` (vertices `PATH_SPACING` apart) turns over
    its first `reach` [m]."""
    within = path[: max(2, int(reach / PATH_SPACING) + 1)]
    step = np.diff(within, axis=0)
    heading = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    return float(np.abs(heading - heading[0]).max())


def path_following_rates(
    paths: AgentPaths, start: np.ndarray, accel: np.ndarray, num_steps: int, dt: float
) -> np.ndarray:
    """`(M, A, num_steps)` [rad/s] yaw rates that take each agent `a` from its start state `start`
    `(M, A, 4)` at acceleration `accel` `(M, A)` [m/s^2] (to a stop, as `tpp.dynamics.rollout`
    drives) along `paths` row `a`: at every step the heading of its path half a step ahead of
    where it is along it (from its projection on the path)."""
    s0 = paths.project_own(start[..., :2]).s  # (M, A)
    times = np.arange(num_steps + 1) * dt  # [s] when each move starts (the last: the next stage's)
    speed = np.maximum(start[..., State.V, None] + accel[..., None] * times, 0.0)  # (M, A, T + 1)
    middle = s0[..., None] + np.cumsum(speed, axis=-1) * dt - speed * (dt / 2)  # of every move
    _, _, heading = paths.pose(np.moveaxis(middle, -1, 0))  # (T + 1, M, A)
    heading = np.moveaxis(heading, 0, -1)  # (M, A, T + 1): the heading each move should have
    previous = np.concatenate([start[..., State.YAW, None], heading[..., 1:-1]], axis=-1)
    return wrap_angle(heading[..., 1:] - previous) / dt


def lane_change_sides(lane_map, agents: Agents, proj=None) -> np.ndarray:
    """`(A,)` the side each agent changes lane to in "kinematic-lanes": +1 left, -1 right, 0 none.
    A moving vehicle or cyclist on a lane (within its width of the centreline and
    `ON_LANE_HEADING` of its heading) changes toward the side it already moves to (`SIDE_SPEED`
    or faster) where that side has a neighbour lane, else left where there is one, else right.
    `proj`: the agents' `lane_map.project` (None: made here)."""
    current = agents.current
    if proj is None:
        proj = lane_map.project(current[:, :2], current[:, State.YAW])
    left = np.asarray(lane_map.left)[proj.lane] >= 0
    right = np.asarray(lane_map.right)[proj.lane] >= 0
    sideways = current[:, State.V] * np.sin(proj.heading_error)  # [m/s] left positive
    side = neighbour_side(sideways <= -SIDE_SPEED, left, right)
    return np.where(may_leave_lane(lane_map, agents, proj), side, 0.0)


def may_leave_lane(lane_map, agents: Agents, proj) -> np.ndarray:
    """`(A,)` the agents that may change lane or turn in "kinematic-lanes": moving vehicles and
    cyclists on a lane (within its width of the centreline and `ON_LANE_HEADING` of its heading,
    as `proj`, their `lane_map.project`, reads them)."""
    on_lane = (proj.distance <= np.asarray(lane_map.widths)[proj.lane]) & (
        np.abs(proj.heading_error) < ON_LANE_HEADING
    )
    moving = agents.current[:, State.V] >= MOVING_SPEED
    return on_lane & np.isin(agents.kind, LANE_CHANGE_KINDS) & moving


def lane_change_controls(
    lane_map, start: np.ndarray, side: np.ndarray, num_steps: int, dt: float
) -> np.ndarray:
    """`(M, A, num_steps)` [rad/s] yaw rates that turn each agent from its start state `(M, A,
    4)` onto the heading of a lane change to `side` `(A,)` (+1 left, -1 right, 0 none: no turn):
    its lane's heading there plus the angle of `LANE_CHANGE_SPEED` sideways at its speed, over
    the first `LANE_CHANGE_TURN` of the stage; a stage that starts on that heading (a change
    already under way) keeps it."""
    changing = np.broadcast_to(side, start.shape[:2]) != 0  # (M, A)
    moving = start[changing]  # only these are projected and turned
    proj = lane_map.project(moving[:, :2], moving[:, State.YAW])
    speed = np.maximum(moving[:, State.V], MOVING_SPEED)
    side_of = np.broadcast_to(side, start.shape[:2])[changing]
    target = proj.lane_heading + side_of * np.arctan2(LANE_CHANGE_SPEED, speed)
    turn_steps = min(num_steps, max(1, round(LANE_CHANGE_TURN / dt)))
    rates = np.zeros((*start.shape[:2], num_steps))
    turn_rate = wrap_angle(target - moving[:, State.YAW]) / (turn_steps * dt)
    rates[changing, :turn_steps] = turn_rate[:, None]
    return rates


def nearest_moving_ahead(scene: Scene, agents: Agents, count: int) -> np.ndarray:
    """Indices of the (at most) `count` agents nearest to the ego whose centre lies ahead of the
    ego's and that move at `MOVING_SPEED` or more, nearest first."""
    ego = scene.ego
    offset = agents.current[:, :2] - np.array([ego.x, ego.y])
    ahead = offset @ np.array([np.cos(ego.yaw), np.sin(ego.yaw)])
    candidate = (ahead > 0.0) & (agents.current[:, State.V] >= MOVING_SPEED)
    distance = np.where(candidate, np.hypot(offset[:, 0], offset[:, 1]), np.inf)
    order = np.argsort(distance, kind="stable")[:count]
    return order[np.isfinite(distance[order])]


class SingleBrakePredictor(_AccelModePredictor):
    """Joint mode 0: everyone keeps speed (`config.keep_prob`); modes 1..K: the K nearest moving
    agents ahead of the ego, K at most `config.single_brake_agents`, each braking alone at
    `config.brake_decel` (sharing the rest of the probability equally). Fewer modes where fewer
    agents qualify (one, keep speed, where none does)."""

    name = "kinematic-single"

    def __init__(self, config: PredictorConfig | None = None) -> None:
        self.config = PredictorConfig() if config is None else config

    def mode_accel_table(self, scene: Scene, agents: Agents) -> tuple[np.ndarray, np.ndarray]:
        braking = nearest_moving_ahead(scene, agents, self.config.single_brake_agents)
        num_brake = len(braking)
        table = np.zeros((1 + num_brake, agents.num_agents))
        table[1 + np.arange(num_brake), braking] = -self.config.brake_decel
        if num_brake == 0:
            return table, np.ones(1)
        keep = self.config.keep_prob
        return table, np.array([keep] + [(1.0 - keep) / num_brake] * num_brake)


TURN_RATE_STEPS = 3  # steps of history the yaw rate now is read over
MAX_TURN_RATE = 1.0  # [rad/s]


class ConstantTurnPredictor(_ConstantAccelPredictor):
    """One mode: every agent keeps its speed and its yaw rate now, read over the last
    `TURN_RATE_STEPS` steps of its history (0 where those are not all recorded)."""

    name = "ctr"

    def __init__(self, config: PredictorConfig | None = None) -> None:
        super().__init__(mode_accels=np.zeros(1), mode_prob=np.ones(1))

    def yaw_rates(self, agents: Agents, dt: float) -> np.ndarray:
        k = TURN_RATE_STEPS
        if agents.num_hist <= k:
            return np.zeros(agents.num_agents)
        change = wrap_angle(agents.states[:, -1, State.YAW] - agents.states[:, -1 - k, State.YAW])
        seen = agents.valid[:, -1 - k :].all(axis=1)
        rate = np.clip(change / (k * dt), -MAX_TURN_RATE, MAX_TURN_RATE)
        return np.where(seen, rate, 0.0)


PREDICTORS["cv"] = ConstantVelocityPredictor
PREDICTORS["kinematic"] = KinematicPredictor
PREDICTORS["ctr"] = ConstantTurnPredictor
PREDICTORS["kinematic-single"] = SingleBrakePredictor
PREDICTORS["kinematic-lanes"] = LaneChangePredictor
