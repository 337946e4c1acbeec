"""Dynamic programming over the joint MDP of ego tree and scenario tree (DESIGN section 2).

Stages run ``k = 1..N``; every list argument holds one entry per stage, index ``k-1`` for stage
``k``. With ``n_k`` ego nodes and ``M_k = B_1···B_k`` scenario nodes at stage ``k``:

- ``ego_parent[k-1]``: int ``(n_k,)``, the parent of each stage-``k`` ego node among the
  ``n_{k-1}`` nodes of stage ``k-1`` (stage 0 is the root alone). Children of one parent need not
  be contiguous; every node of a stage ``< N`` has at least one child.
- ``prob[k-1]``: float ``(n_k, M_k)``, ``P(e_k = m | e_{k-1} = m // B_k, ego node r)``; the children
  of scenario node ``m`` of stage ``k-1`` are ``m·B_k + j``, and each sibling group sums to 1.
- ``cost[k-1]``: float ``(n_k, M_k)``, the stage cost ``L_k(r, m)``.

The closed-loop solver (:func:`solve`) runs the backward Bellman recursion with a few segment
reductions per stage; the open-loop baselines (:func:`solve_open_loop`) pick one ego leaf path.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

PROB_ATOL = 1e-6
"""Tolerance on the sum of each sibling group of scenario probabilities."""

OPEN_LOOP_MODES = ("expected", "robust", "greedy")


@dataclass(frozen=True)
class Policy:
    """A closed-loop tree policy: which ego child to take at every joint state.

    Attributes:
        root_choice: the stage-1 ego node the plan starts with, ``argmin root_q``.
        root_value: the optimal expected total cost, ``root_q[root_choice]``.
        root_q: ``(n_1,)``, the optimal expected total cost when starting with each stage-1 node.
        value: per stage ``k = 1..N``, ``(n_k, M_k)``: the optimal cost-to-go ``V_k(r, m)``,
            stage cost ``L_k(r, m)`` included.
        choice: per stage ``k = 1..N-1``, int ``(n_k, M_k)``: the stage-``k+1`` ego node taken at
            ``(r, m)``; among equal children the lowest index.
    """

    root_choice: int
    root_value: float
    root_q: np.ndarray
    value: list[np.ndarray]
    choice: list[np.ndarray]

    @property
    def num_stages(self) -> int:
        """The number of stages ``N``."""
        return len(self.value)

    @property
    def branching(self) -> list[int]:
        """The scenario branching factor ``B_k`` per stage."""
        num_modes = [1] + [v.shape[1] for v in self.value]
        return [m // m_prev for m_prev, m in itertools.pairwise(num_modes)]

    def follow(self, scenario_path: Sequence[int]) -> list[int]:
        """The ego node per stage when the traffic takes ``scenario_path``.

        Args:
            scenario_path: ``N`` ints, the scenario node ``m_k`` at each stage ``k``; consecutive
                entries must be parent and child (``m_k // B_k == m_{k-1}``).

        Returns:
            ``N`` ints, the ego node ``r_k`` the policy is at in each stage ``k``.
        """
        path = _check_scenario_path(scenario_path, self.branching)
        ego = [self.root_choice]
        for k, choice in enumerate(self.choice):
            ego.append(int(choice[ego[-1], path[k]]))
        return ego

    def most_likely_path(self, prob: Sequence[np.ndarray]) -> tuple[list[int], list[int]]:
        """The policy's branch along the most likely scenario child at each stage.

        Args:
            prob: the scenario probabilities the policy was solved with, ``(n_k, M_k)`` per stage.

        Returns:
            ``(ego, scenario)``: ``N`` ints each, the ego node and the scenario node per stage; the
            scenario child is the most likely one under the chosen ego node (ties: lowest index).
        """
        if len(prob) != self.num_stages:
            raise ValueError(f"prob: expected {self.num_stages} stages, got {len(prob)}")
        ego: list[int] = []
        scenario: list[int] = []
        for k, b in enumerate(self.branching):
            p = np.asarray(prob[k])
            if p.shape != self.value[k].shape:
                raise ValueError(
                    f"prob[{k}] (stage {k + 1}): shape {p.shape}, expected {self.value[k].shape}"
                )
            r = self.root_choice if k == 0 else int(self.choice[k - 1][ego[-1], scenario[-1]])
            ego.append(r)
            scenario.append(most_likely_child(p, r, scenario[-1] if scenario else 0, b))
        return ego, scenario


def most_likely_child(prob: np.ndarray, ego_node: int, parent: int, branching: int) -> int:
    """The most likely child of scenario node `parent` under `ego_node`, for a stage's
    ``(n_k, M_k)`` probabilities with `branching` children per node (ties: lowest index)."""
    first = parent * branching
    return first + int(np.argmax(prob[ego_node, first : first + branching]))


@dataclass(frozen=True)
class OpenLoopPlan:
    """One ego leaf path chosen without reacting to the traffic.

    Attributes:
        path: ``N`` ints, the ego node at each stage.
        value: the objective of ``path`` under ``mode``.
        mode: ``"expected"``, ``"robust"`` or ``"greedy"``.
        leaf_values: ``(n_N,)``, the objective of the ego path ending at each stage-``N`` node.
        expected_value: the expected total cost of ``path`` (equal to ``value`` when ``mode`` is
            ``"expected"``), to compare plans of different modes.
    """

    path: list[int]
    value: float
    mode: str
    leaf_values: np.ndarray
    expected_value: float


def solve(
    ego_parent: Sequence[np.ndarray], prob: Sequence[np.ndarray], cost: Sequence[np.ndarray]
) -> Policy:
    """Solve the joint MDP by backward recursion (DESIGN section 2).

    Args:
        ego_parent: per stage, int ``(n_k,)``, parent index among the stage-``k-1`` nodes.
        prob: per stage, ``(n_k, M_k)``, scenario probabilities conditioned on the ego node.
        cost: per stage, ``(n_k, M_k)``, finite stage costs ``L_k(r, m)``.

    Returns:
        The optimal :class:`Policy`.

    Raises:
        ValueError: if the arrays do not form an ego tree and a scenario tree as described in the
            module docstring (the message names the argument and the stage).
    """
    parent, prob, cost, branching = _validate(ego_parent, prob, cost)
    num_stages = len(cost)
    value: list[np.ndarray] = [np.empty(0)] * num_stages
    choice: list[np.ndarray] = [np.empty(0, dtype=np.intp)] * (num_stages - 1)
    value[-1] = cost[-1].copy()
    for k in range(num_stages - 1, 0, -1):
        q = _expectation(prob[k], value[k], branching[k])  # (n_{k+1}, M_k)
        best, choice[k - 1] = _min_over_children(q, parent[k], len(cost[k - 1]))
        value[k - 1] = cost[k - 1] + best
    root_q = _expectation(prob[0], value[0], branching[0])[:, 0]
    root_choice = int(np.argmin(root_q))
    return Policy(
        root_choice=root_choice,
        root_value=float(root_q[root_choice]),
        root_q=root_q,
        value=value,
        choice=choice,
    )


def solve_open_loop(
    ego_parent: Sequence[np.ndarray],
    prob: Sequence[np.ndarray],
    cost: Sequence[np.ndarray],
    mode: str,
) -> OpenLoopPlan:
    """Choose one ego leaf path, the same whatever the traffic does.

    For the ego path ending at leaf ``r_N`` the scenario leaf ``m_N`` has total cost
    ``Σ_k L_k(r_k, m_k)`` and probability ``Π_k prob[k-1][r_k, m_k]`` (``m_k`` the stage-``k``
    ancestor of ``m_N``). The objective per ego path is, by ``mode``:

    - ``"expected"`` (NCE): the expected total cost;
    - ``"robust"`` (NCR): the worst total cost over scenario leaves of non-zero probability;
    - ``"greedy"`` (NCG): the total cost on the most likely scenario leaf (ties: lowest index).

    The path with the lowest objective is chosen (ties: lowest leaf index).

    Args:
        ego_parent, prob, cost: as for :func:`solve`.
        mode: one of ``"expected"``, ``"robust"``, ``"greedy"``.

    Raises:
        ValueError: for an unknown ``mode`` or invalid arrays.
    """
    if mode not in OPEN_LOOP_MODES:
        raise ValueError(f"mode: expected one of {OPEN_LOOP_MODES}, got {mode!r}")
    parent, prob, cost, branching = _validate(ego_parent, prob, cost)
    total, likelihood = _leaf_totals(parent, prob, cost, branching)
    expected = (likelihood * total).sum(axis=1)
    if mode == "expected":
        leaf_values = expected
    elif mode == "robust":
        is_possible = _leaf_support(parent, prob, branching)
        leaf_values = np.where(is_possible, total, -np.inf).max(axis=1)
    else:
        leaf_values = total[np.arange(len(total)), np.argmax(likelihood, axis=1)]
    leaf = int(np.argmin(leaf_values))
    return OpenLoopPlan(
        path=[int(r) for r in _paths(parent)[leaf]],
        value=float(leaf_values[leaf]),
        mode=mode,
        leaf_values=leaf_values,
        expected_value=float(expected[leaf]),
    )


def ego_paths(ego_parent: Sequence[np.ndarray]) -> np.ndarray:
    """The root-to-leaf path of every stage-``N`` ego node.

    Args:
        ego_parent: per stage, int ``(n_k,)``, as for :func:`solve`.

    Returns:
        int ``(n_N, N)``: entry ``[i, k-1]`` is the stage-``k`` ancestor of leaf ``i``.
    """
    if len(ego_parent) == 0:
        raise ValueError("ego_parent: expected at least one stage")
    return _paths(_check_parents(ego_parent))


def _expectation(prob: np.ndarray, value: np.ndarray, branching: int) -> np.ndarray:
    """Expected value over each sibling group of scenario children.

    Args:
        prob, value: ``(n, M_k)``.
        branching: ``B_k``.

    Returns:
        ``(n, M_k // B_k)``: entry ``[r, m]`` is ``Σ_j prob[r, m·B_k+j] · value[r, m·B_k+j]``.
    """
    weighted = prob * value
    if branching == 1:
        return weighted
    return weighted.reshape(len(weighted), -1, branching).sum(axis=2)


def _min_over_children(
    q: np.ndarray, parent: np.ndarray, num_parents: int
) -> tuple[np.ndarray, np.ndarray]:
    """Minimum and first argmin over the children of each parent, per scenario column.

    Args:
        q: ``(n_children, M)``, a value per child node and scenario node.
        parent: int ``(n_children,)``; every parent in ``0..num_parents-1`` has a child.
        num_parents: the number of parent nodes.

    Returns:
        ``(best, arg)``, both ``(num_parents, M)``: the minimum of ``q`` over the children of each
        parent and the lowest child index attaining it.
    """
    order = np.argsort(parent, kind="stable")
    sorted_parent = parent[order]
    starts = np.searchsorted(sorted_parent, np.arange(num_parents))
    q_sorted = q[order]
    best = np.minimum.reduceat(q_sorted, starts, axis=0)
    # Children of one parent keep their index order after the stable sort, so the first sorted
    # position attaining the minimum is the lowest child index attaining it.
    position = np.arange(len(parent))[:, None]
    is_best = q_sorted == best[sorted_parent]
    first = np.minimum.reduceat(np.where(is_best, position, len(parent)), starts, axis=0)
    return best, order[first]


def _leaf_totals(
    parent: list[np.ndarray], prob: list[np.ndarray], cost: list[np.ndarray], branching: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Total cost and probability of every scenario leaf along every ego leaf path.

    Returns:
        ``(total, likelihood)``, both ``(n_N, M_N)``.
    """
    total = np.zeros((1, 1))
    likelihood = np.ones((1, 1))
    for p, b, pr, c in zip(parent, branching, prob, cost, strict=True):
        total = np.repeat(total[p], b, axis=1) + c
        likelihood = np.repeat(likelihood[p], b, axis=1) * pr
    return total, likelihood


def _leaf_support(
    parent: list[np.ndarray], prob: list[np.ndarray], branching: list[int]
) -> np.ndarray:
    """Bool ``(n_N, M_N)``: whether each scenario leaf has non-zero probability on each ego path."""
    is_possible = np.ones((1, 1), dtype=bool)
    for p, b, pr in zip(parent, branching, prob, strict=True):
        is_possible = np.repeat(is_possible[p], b, axis=1) & (pr > 0)
    return is_possible


def _paths(parent: list[np.ndarray]) -> np.ndarray:
    """Int ``(n_N, N)``, the ancestor at each stage of every leaf, from validated parents."""
    num_stages = len(parent)
    paths = np.empty((len(parent[-1]), num_stages), dtype=np.intp)
    paths[:, -1] = np.arange(len(parent[-1]))
    for k in range(num_stages - 1, 0, -1):
        paths[:, k - 1] = parent[k][paths[:, k]]
    return paths


def _validate(
    ego_parent: Sequence[np.ndarray], prob: Sequence[np.ndarray], cost: Sequence[np.ndarray]
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], list[int]]:
    """Check the arrays of section 2 and convert them.

    Returns:
        ``(parent, prob, cost, branching)``: int parents, float probabilities and costs, and
        ``B_k`` per stage.
    """
    num_stages = len(ego_parent)
    if num_stages == 0:
        raise ValueError("ego_parent: expected at least one stage")
    for name, arg in (("prob", prob), ("cost", cost)):
        if len(arg) != num_stages:
            raise ValueError(f"{name}: {len(arg)} stages, but ego_parent has {num_stages}")
    parent = _check_parents(ego_parent)
    probs: list[np.ndarray] = []
    costs: list[np.ndarray] = []
    branching: list[int] = []
    num_modes = 1
    for k in range(num_stages):
        p = _check_stage_array("prob", prob[k], k, len(parent[k]))
        if p.shape[1] % num_modes != 0:
            raise ValueError(
                f"prob[{k}] (stage {k + 1}): {p.shape[1]} scenario nodes is not a multiple of "
                f"the {num_modes} of stage {k}"
            )
        branching.append(p.shape[1] // num_modes)
        _check_probabilities(p, k, branching[-1])
        c = _check_stage_array("cost", cost[k], k, len(parent[k]))
        if c.shape != p.shape:
            raise ValueError(f"cost[{k}] (stage {k + 1}): shape {c.shape}, prob has {p.shape}")
        num_modes = p.shape[1]
        probs.append(p)
        costs.append(c)
    return parent, probs, costs, branching


def _check_parents(ego_parent: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Int ``(n_k,)`` parents per stage; every node of a stage ``< N`` has a child."""
    parent: list[np.ndarray] = []
    num_parents = 1
    for k, arg in enumerate(ego_parent):
        p = np.asarray(arg)
        where = f"ego_parent[{k}] (stage {k + 1})"
        if p.ndim != 1 or p.size == 0:
            raise ValueError(f"{where}: expected a non-empty 1-D array, got shape {p.shape}")
        if not np.issubdtype(p.dtype, np.integer):
            raise ValueError(f"{where}: expected integers, got dtype {p.dtype}")
        if p.min() < 0 or p.max() >= num_parents:
            raise ValueError(f"{where}: parent indices must lie in [0, {num_parents})")
        p = p.astype(np.intp, copy=False)
        childless = np.flatnonzero(np.bincount(p, minlength=num_parents) == 0)
        if childless.size:
            raise ValueError(
                f"{where}: node {childless[0]} of stage {k} has no child "
                f"({childless.size} childless nodes)"
            )
        parent.append(p)
        num_parents = len(p)
    return parent


def _check_stage_array(name: str, arg: np.ndarray, k: int, num_nodes: int) -> np.ndarray:
    """Float ``(num_nodes, M_k)`` with finite entries."""
    a = np.asarray(arg, dtype=float)
    where = f"{name}[{k}] (stage {k + 1})"
    if a.ndim != 2 or a.shape[0] != num_nodes or a.shape[1] == 0:
        raise ValueError(f"{where}: expected shape ({num_nodes}, M_{k + 1}), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{where}: entries must be finite")
    return a


def _check_probabilities(prob: np.ndarray, k: int, branching: int) -> None:
    """Non-negative entries, each sibling group summing to 1 within :data:`PROB_ATOL`."""
    where = f"prob[{k}] (stage {k + 1})"
    if (prob < 0).any():
        raise ValueError(f"{where}: probabilities must be non-negative")
    sums = prob.reshape(len(prob), -1, branching).sum(axis=2)  # (n_k, M_{k-1})
    bad = np.abs(sums - 1.0) > PROB_ATOL
    if bad.any():
        r, m = np.argwhere(bad)[0]
        raise ValueError(
            f"{where}: the children of scenario node {m} under ego node {r} sum to "
            f"{sums[r, m]:.9g}, not 1"
        )


def _check_scenario_path(scenario_path: Sequence[int], branching: list[int]) -> list[int]:
    """The path as ints, checked to be a chain of the scenario tree."""
    path = [int(m) for m in scenario_path]
    if len(path) != len(branching):
        raise ValueError(f"scenario_path: expected {len(branching)} stages, got {len(path)}")
    previous = 0
    for k, (m, b) in enumerate(zip(path, branching, strict=True)):
        if m // b != previous or m < 0:
            raise ValueError(
                f"scenario_path[{k}] (stage {k + 1}): node {m} is not a child of node {previous}"
            )
        previous = m
    return path
