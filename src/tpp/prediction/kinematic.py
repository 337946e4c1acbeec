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
Each stage continues from its parent scenario node's end state, through the unicycle (zero yaw
rate but for "ctr"; `tpp.dynamics.rollout`, so speed never goes below zero).
"""

from __future__ import annotations

import numpy as np

from tpp.config import PredictorConfig
from tpp.dynamics import MOVING_SPEED, rollout
from tpp.geometry import wrap_angle
from tpp.prediction.base import (
    PREDICTORS,
    make_tree,
    present_agents,
    stage_start,
    tile_mode_prob,
)
from tpp.types import Agents, EgoTree, ScenarioStage, ScenarioTree, Scene, State


class _AccelModePredictor:
    """Joint modes in which each agent holds a longitudinal acceleration of its own (the table of
    `mode_accel_table`, which a subclass provides), zero yaw rate but where `yaw_rates` says."""

    name = "accel_modes"

    def yaw_rates(self, agents: Agents, dt: float) -> np.ndarray:
        """`(A,)` [rad/s] every agent's yaw rate over the prediction (here 0), from its history
        sampled every `dt` [s]."""
        return np.zeros(agents.num_agents)

    def mode_accel_table(self, scene: Scene, agents: Agents) -> tuple[np.ndarray, np.ndarray]:
        """`(B, A)` [m/s^2] each agent's acceleration in each joint mode, and the modes'
        probabilities `(B,)`."""
        raise NotImplementedError

    def predict(
        self, scene: Scene, ego_tree: EgoTree, relevant: np.ndarray | None = None
    ) -> ScenarioTree:
        agents = present_agents(scene)
        yaw_rates = self.yaw_rates(agents, scene.dt)
        accel_table, mode_prob = self.mode_accel_table(scene, agents)  # of all: who brakes
        if relevant is not None:
            agents, yaw_rates = agents.select(relevant), yaw_rates[relevant]
            accel_table = accel_table[:, relevant]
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
            controls[..., 1] = yaw_rates[None, None, :, None]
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
