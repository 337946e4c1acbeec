"""Building blocks for hand-made ego trees in tests."""

from __future__ import annotations

import numpy as np

from tpp.types import EgoStage

DT = 0.1  # [s]


def make_stage(parent: np.ndarray, states: np.ndarray, first_step: int = 0) -> EgoStage:
    """An `EgoStage` with the given parents `(n,)` and states `(n, T + 1, 4)`, derived
    quantities zero, starting `first_step` steps after the planning time."""
    num_nodes, num_rows = states.shape[:2]
    zeros = np.zeros((num_nodes, num_rows))
    return EgoStage(
        parent=np.asarray(parent, dtype=int),
        states=states,
        accel=zeros,
        yaw_rate=zeros,
        curvature=zeros,
        lat_accel=zeros,
        jerk=zeros,
        times=(first_step + np.arange(num_rows)) * DT,
    )
