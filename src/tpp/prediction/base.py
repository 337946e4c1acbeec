"""The predictor protocol, the registry of numpy predictors and helpers shared by the scenario-tree predictors.

Layout (DESIGN section 2): stage `k` has branching `B_k` and `M_k = B_1···B_k` scenario nodes,
row-major, so the children of scenario node `m` of stage `k-1` are `m·B_k + j`. A stage's
`states` are `(num_ego, M_k, num_agents, T_k, 4)` and its `prob` `(num_ego, M_k)`, where
`num_ego` is the stage's ego node count (ego-conditioned) or 1 (broadcast).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from tpp.types import Agents, EgoTree, ScenarioStage, ScenarioTree, Scene, State

BRAKING_WINDOW = 0.3  # [s] of history over which an agent's deceleration is measured
BRAKING_THRESHOLD = -2.0  # [m/s^2] decelerating harder than this is braking under way
BRAKING_CARRY = 1.0  # [s] after the prediction time that braking under way is carried on


class Predictor(Protocol):
    """Maps a scene and an ego trajectory tree to a scenario tree with one stage per ego stage."""

    name: str

    def predict(self, scene: Scene, ego_tree: EgoTree) -> ScenarioTree: ...


PREDICTORS: dict[str, Callable[..., Predictor]] = {}
"""The numpy predictors' factories by name; each takes `config: PredictorConfig` as a keyword.
`tpp.registry.make_predictor` resolves these, the learned models and checkpoint paths."""


def present_agents(scene: Scene) -> Agents:
    """The scene's agents that are observed now (the only ones predicted)."""
    agents = scene.agents
    if agents.is_present.all():
        return agents
    return agents.select(agents.is_present)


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
