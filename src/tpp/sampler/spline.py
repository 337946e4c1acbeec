"""Cubic polynomials fitted in closed form to position and velocity at both ends.

For one coordinate, `p(t) = c0 + c1 t + c2 t^2 + c3 t^3` on `[0, T]` with `p(0) = p0`,
`p'(0) = v0`, `p(T) = p1`, `p'(T) = v1`. Everything broadcasts over leading axes.
"""

from __future__ import annotations

import numpy as np


def cubic_coefficients(
    p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray, duration: float
) -> np.ndarray:
    """`(..., 4)` coefficients `[c0, c1, c2, c3]` of the cubic meeting the four boundary values.

    `p0, v0, p1, v1`: broadcastable arrays `(...)` [m, m/s]; `duration`: T > 0 [s].
    """
    if not duration > 0:
        raise ValueError(f"duration must be > 0, got {duration}")
    p0, v0, p1, v1 = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (p0, v0, p1, v1)))
    T = float(duration)
    c2 = (3.0 * (p1 - p0) - (2.0 * v0 + v1) * T) / T**2
    c3 = (2.0 * (p0 - p1) + (v0 + v1) * T) / T**3
    return np.stack([p0, v0, c2, c3], axis=-1)


def evaluate(
    coeffs: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration and jerk, each `(..., num_t)`, at times `t` `(num_t,)`.

    `coeffs`: `(..., 4)` from `cubic_coefficients`.
    """
    coeffs = np.asarray(coeffs, dtype=float)
    t = np.asarray(t, dtype=float)
    c0, c1, c2, c3 = (coeffs[..., i, None] for i in range(4))
    position = c0 + t * (c1 + t * (c2 + t * c3))
    velocity = c1 + t * (2.0 * c2 + 3.0 * t * c3)
    acceleration = 2.0 * c2 + 6.0 * t * c3
    jerk = np.broadcast_to(6.0 * c3, acceleration.shape)
    return position, velocity, acceleration, jerk


def coefficient_matrix(duration: float) -> np.ndarray:
    """`(4, 4)` matrix `C` with `coeffs = C @ [p0, v0, p1, v1]`."""
    T = float(duration)
    return np.array(
        [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [-3.0 / T**2, -2.0 / T, 3.0 / T**2, -1.0 / T],
            [2.0 / T**3, 1.0 / T**2, -2.0 / T**3, 1.0 / T**2],
        ]
    )


def hermite_basis(duration: float, t: np.ndarray) -> np.ndarray:
    """`(3, 4, num_t)` basis: `[d, i, :]` is the d-th derivative (0 position, 1 velocity,
    2 acceleration) at times `t` of the cubic's response to boundary value `i` of
    `[p0, v0, p1, v1]`. So `position = [p0, v0, p1, v1] @ basis[0]`, batched as one matmul.
    """
    t = np.asarray(t, dtype=float)
    ones, zeros = np.ones_like(t), np.zeros_like(t)
    powers = np.stack(
        [
            np.stack([ones, t, t**2, t**3]),
            np.stack([zeros, ones, 2.0 * t, 3.0 * t**2]),
            np.stack([zeros, zeros, 2.0 * ones, 6.0 * t]),
        ]
    )  # (3 derivatives, 4 coefficients, num_t)
    return np.einsum("ji,djt->dit", coefficient_matrix(duration), powers)
