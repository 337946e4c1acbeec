"""The predictor protocol, the registry of numpy predictors and helpers shared by the scenario-tree predictors.

Layout (DESIGN section 2): stage `k` has branching `B_k` and `M_k = B_1···B_k` scenario nodes,
row-major, so the children of scenario node `m` of stage `k-1` are `m·B_k + j`. A stage's
`states` are `(num_ego, M_k, num_agents, T_k, 4)` and its `prob` `(num_ego, M_k)`, where
`num_ego` is the stage's ego node count (ego-conditioned) or 1 (broadcast).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from tpp.types import Agents, EgoTree, ScenarioStage, ScenarioTree, Scene, State

BRAKING_WINDOW = 0.3  # [s] of history over which an agent's deceleration is measured
BRAKING_THRESHOLD = -2.0  # [m/s^2] decelerating harder than this is braking under way
BRAKING_CARRY = 1.0  # [s] after the prediction time that braking under way is carried on
REACH_ACCEL = 4.0  # [m/s^2] no predictor speeds an agent up harder than this (tested)
REACH_LATERAL = 4.0  # [m] beside its path an agent may end up: a lane change, a drift, the path's
# blend from the agent's exact position into its lane


class Predictor(Protocol):
    """Maps a scene and an ego trajectory tree to a scenario tree with one stage per ego stage.

    `relevant`: `(A,)` bool over the scene's present agents (`present_agents`), the ones the tree
    must hold (None: all). The agents left out are still read where they shape a relevant one's
    future (a leader, the context of a learned model), so each relevant agent's prediction is
    the one it gets without `relevant`.
    """

    name: str

    def predict(
        self, scene: Scene, ego_tree: EgoTree, relevant: np.ndarray | None = None
    ) -> ScenarioTree: ...


PREDICTORS: dict[str, Callable[..., Predictor]] = {}
"""The numpy predictors' factories by name; each takes `config: PredictorConfig` as a keyword.
`tpp.registry.make_predictor` resolves these, the learned models and checkpoint paths."""


def present_agents(scene: Scene) -> Agents:
    """The scene's agents that are observed now (the only ones predicted)."""
    agents = scene.agents
    if agents.is_present.all():
        return agents
    return agents.select(agents.is_present)


def agent_reach(agents: Agents, horizon: float) -> np.ndarray:
    """`(A,)` [m] how far each agent can get from where it is now within `horizon` [s]: at its
    speed now, speeding up at `REACH_ACCEL`, and `REACH_LATERAL` to the side."""
    speed = np.maximum(np.nan_to_num(agents.current[:, State.V]), 0.0)
    return speed * horizon + 0.5 * REACH_ACCEL * horizon**2 + REACH_LATERAL


def reachable_agents(agents: Agents, ego_tree: EgoTree, margin: np.ndarray | float) -> np.ndarray:
    """`(A,)` bool: the agents that can come within `margin` [m] (per agent or one for all) of a
    point the ego tree passes through, within the tree's horizon (`agent_reach`). The others
    cannot touch any ego node, so costs against them are zero whatever they do."""
    if agents.num_agents == 0:
        return np.zeros(0, dtype=bool)
    horizon = sum(stage.num_steps for stage in ego_tree.stages) * ego_tree.dt
    points = np.concatenate(
        [ego_tree.root[None, :2]]
        + [stage.states[:, 1:, :2].reshape(-1, 2) for stage in ego_tree.stages]
    )
    distance, _ = cKDTree(points).query(np.nan_to_num(agents.current[:, :2], nan=np.inf))
    return distance <= agent_reach(agents, horizon) + margin


def select_agents(tree: ScenarioTree, keep: np.ndarray) -> ScenarioTree:
    """`tree` with only the agents `keep` (bool `(A,)` or indices, in order)."""
    keep = np.flatnonzero(keep) if np.asarray(keep).dtype == bool else np.asarray(keep)
    return dataclasses.replace(
        tree,
        stages=tuple(
            dataclasses.replace(stage, states=stage.states[:, :, keep]) for stage in tree.stages
        ),
        agent_extent=tree.agent_extent[keep],
        agent_kind=tree.agent_kind[keep],
        agent_ids=tuple(tree.agent_ids[i] for i in keep),
    )


def braking_under_way(agents: Agents, dt: float) -> np.ndarray:
    """Each agent's deceleration [m/s^2] over the last `BRAKING_WINDOW` of its history where it
    is braking harder than `BRAKING_THRESHOLD`, else inf (no bound on its acceleration)."""
    steps = max(round(BRAKING_WINDOW / dt), 1)
    if agents.states.shape[1] <= steps:
        return np.full(agents.num_agents, np.inf)
    speed = agents.states[:, :, State.V]
    seen = agents.valid[:, -1] & agents.valid[:, -1 - steps]
    accel = (speed[:, -1] - speed[:, -1 - steps]) / (steps * dt)
    return np.where(seen & (accel < BRAKING_THRESHOLD), accel, np.inf)


def neighbour_side(
    toward_right: np.ndarray, has_left: np.ndarray, has_right: np.ndarray
) -> np.ndarray:
    """`(A,)` the side of a lane change, +1.0 left, -1.0 right, 0.0 none: right where the agent
    already moves `toward_right` and has a right neighbour lane, else left where it has a left
    one, else right where it has a right one."""
    prefer_right = toward_right & has_right
    return np.where(prefer_right, -1.0, np.where(has_left, 1.0, np.where(has_right, -1.0, 0.0)))


def stage_start(
    prev_end: np.ndarray | None,
    current: np.ndarray,
    ego_parent: np.ndarray,
    branching: int,
    num_ego: int,
) -> np.ndarray:
    """Every stage-`k` (ego node, scenario node)'s start value: its parents' stage-`k-1` end value.

    `prev_end`: `(num_ego_prev, M_{k-1}, ...)` end values of stage `k-1`, or None at stage 1 where
    `current` `(...)` (the agents' current values) is the start of the single root node.
    `ego_parent`: `(n_k,)` parent ego node of each stage-`k` ego node (used when `num_ego > 1` and
    the previous stage was ego-conditioned; a broadcast previous stage is read at row 0).
    Returns `(num_ego, M_{k-1} * branching, ...)`: entry `(r, m)` is `prev_end[p(r), m // branching]`.
    """
    if prev_end is None:
        prev_end = np.asarray(current)[None, None]
    num_prev = prev_end.shape[1]
    if prev_end.shape[0] == 1:
        ego_index = np.zeros(num_ego, dtype=int)
    else:
        ego_index = np.asarray(ego_parent, dtype=int)
        if len(ego_index) != num_ego:
            raise ValueError(
                f"an ego-conditioned stage cannot be followed by one with num_ego={num_ego} "
                f"for {len(ego_index)} ego nodes"
            )
    mode_index = np.arange(num_prev * branching) // branching
    return prev_end[ego_index[:, None], mode_index[None, :]]


def tile_mode_prob(mode_prob: np.ndarray, num_prev: int) -> np.ndarray:
    """`(num_ego, num_prev * B)` from a per-mode probability `(B,)` shared by every parent node,
    or from `(num_ego, num_prev, B)` per parent node."""
    mode_prob = np.asarray(mode_prob, dtype=float)
    if mode_prob.ndim == 1:
        return np.tile(mode_prob, num_prev)[None]
    return mode_prob.reshape(mode_prob.shape[0], -1)


def make_tree(
    stages: list[ScenarioStage], agents: Agents, is_ego_conditioned: bool
) -> ScenarioTree:
    return ScenarioTree(
        stages=tuple(stages),
        agent_extent=agents.extent.copy(),
        agent_kind=agents.kind.copy(),
        agent_ids=agents.ids,
        is_ego_conditioned=is_ego_conditioned,
    )
