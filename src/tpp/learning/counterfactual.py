"""Counterfactual windows: the ego's logged controls perturbed by an Ornstein–Uhlenbeck process
on (accel, yaw rate), the other agents re-simulated as IDM-reactive agents along their logged
paths (`tpp.sim.closed_loop`), which gives true targets under the counterfactual ego motion.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import replace

import numpy as np

from tpp.dynamics import controls_from_states
from tpp.learning.frames import FUTURE_STEPS, NUM_HIST
from tpp.learning.windows import conditioning_egos, window_at
from tpp.sim.closed_loop import SimConfig, Simulation
from tpp.types import AgentType, SceneLog, State

log = logging.getLogger(__name__)
SIM_RADIUS = 60.0  # [m] counterfactual simulation: tracks farther from the ego are left out
EGO_AFFECTED_M = 0.5  # [m] a counterfactual agent is ego-affected beyond this displacement


def counterfactual_log(
    scene_log: SceneLog,
    ego_index: int,
    start: int,
    rng: np.random.Generator,
    num_steps: int = NUM_HIST + FUTURE_STEPS,
    accel_sigma: float = 2.0,
    yaw_rate_sigma: float = 0.15,
    theta: float = 1.0,
) -> SceneLog:
    """A `num_steps + 1`-step log re-simulated from log index `start`: track `ego_index` drives
    its logged controls plus Ornstein–Uhlenbeck noise (`theta` [1/s] mean reversion, stationary
    standard deviations `accel_sigma` [m/s^2] and `yaw_rate_sigma` [rad/s]); the other agents are
    IDM-reactive along their logged paths (`Simulation.step(state, control)`)."""

    dt = scene_log.dt
    # only the tracks present near the ego at the start take part (the simulation is quadratic)
    xy = scene_log.states[:, start, :2]
    near = np.hypot(*(xy - xy[ego_index]).T) <= SIM_RADIUS
    keep = np.flatnonzero((scene_log.valid[:, start] & near) | (np.arange(len(near)) == ego_index))
    scene_log = replace(
        scene_log,
        states=scene_log.states[keep],
        valid=scene_log.valid[keep],
        extent=scene_log.extent[keep],
        kind=scene_log.kind[keep],
        ids=tuple(scene_log.ids[i] for i in keep),
        ego_index=int(np.flatnonzero(keep == ego_index)[0]),
        goal=None,
        route=None,
    )
    ego_index = scene_log.ego_index
    config = SimConfig(duration=num_steps * dt, agents="reactive", start_step=start, spawn=0)
    simulation = Simulation.create(scene_log, config)
    end = min(start + num_steps, scene_log.num_steps - 1)
    logged = scene_log.states[ego_index, start : end + 1]
    base = np.zeros((num_steps, 2))
    if scene_log.valid[ego_index, start : end + 1].all() and end > start:
        base[: end - start] = controls_from_states(logged, dt)
    base[:, 1] = np.clip(base[:, 1], -1.0, 1.0)
    noise = np.zeros(2)
    scale = np.array([accel_sigma, yaw_rate_sigma]) * np.sqrt(2.0 * theta)
    state = simulation.reset()
    tracks = simulation.tracks
    ego_states = [state.ego]
    agent_states, agent_valid = [state.agents], [state.agent_valid]
    for t in range(num_steps):
        noise = noise - theta * noise * dt + scale * np.sqrt(dt) * rng.standard_normal(2)
        control = base[t] + noise
        control[0] = np.clip(control[0], -8.0, 4.0)
        control[1] = np.clip(control[1], -1.0, 1.0)
        state = simulation.step(state, control)
        ego_states.append(state.ego)
        agent_states.append(state.agents)
        agent_valid.append(state.agent_valid)
    agents = np.stack(agent_states, axis=1).reshape(len(tracks), num_steps + 1, 4)
    valid = np.stack(agent_valid, axis=1).reshape(len(tracks), num_steps + 1)
    agents[..., State.V] = np.maximum(agents[..., State.V], 0.0)
    return SceneLog(
        states=np.concatenate([np.array(ego_states)[None], agents]),
        valid=np.concatenate([np.ones((1, num_steps + 1), bool), valid]),
        extent=np.concatenate([scene_log.extent[ego_index][None], scene_log.extent[tracks]]),
        kind=np.concatenate([[AgentType.VEHICLE], scene_log.kind[tracks]]).astype(int),
        ids=(scene_log.ids[ego_index], *(scene_log.ids[i] for i in tracks)),
        ego_index=0,
        lane_map=scene_log.lane_map,
        dt=dt,
        name=f"{scene_log.name}:counterfactual@{start}",
    )


def ego_affected_ids(
    counterfactual: SceneLog, twin: SceneLog, steps: Iterable[int]
) -> frozenset[str]:
    """Ids of the agents of `counterfactual` whose position over the 2 s after any of `steps`
    lies more than `EGO_AFFECTED_M` from the same agent's in `twin` (steps where both record
    it); the ego (track 0) excluded."""
    twin_track = {name: i for i, name in enumerate(twin.ids)}
    out = set()
    for track, name in enumerate(counterfactual.ids[1:], start=1):
        other = twin_track.get(name)
        if other is None:
            continue
        for step in steps:
            window = slice(step + 1, step + 1 + FUTURE_STEPS)
            both = counterfactual.valid[track, window] & twin.valid[other, window]
            gap = np.hypot(
                *(counterfactual.states[track, window, :2] - twin.states[other, window, :2]).T
            )
            if (gap[both] > EGO_AFFECTED_M).any():
                out.add(name)
                break
    return frozenset(out)


def counterfactual_case(
    scene_log: SceneLog, ego_index: int, start: int, rng: np.random.Generator
) -> tuple[SceneLog, frozenset[str]]:
    """`counterfactual_log` and the ids of its agents that the ego's perturbation moved at its
    window step `NUM_HIST`: against a twin simulation with the ego on its logged controls, no
    noise (`ego_affected_ids`). Draws from `rng` only what `counterfactual_log` draws."""
    counterfactual = counterfactual_log(scene_log, ego_index, start, rng)
    twin = counterfactual_log(
        scene_log,
        ego_index,
        start,
        np.random.default_rng(0),
        accel_sigma=0.0,
        yaw_rate_sigma=0.0,
    )
    return counterfactual, ego_affected_ids(counterfactual, twin, [NUM_HIST])


def counterfactual_starts(scene_log: SceneLog) -> list[int]:
    """The log steps a counterfactual may start from: those with a conditioning ego."""
    return [s for s in range(scene_log.num_steps) if conditioning_egos(scene_log, s)]


def draw_counterfactual(
    scene_log: SceneLog, starts: list[int], rng: np.random.Generator
) -> tuple[SceneLog, frozenset[str]] | None:
    """One `counterfactual_case` from a random step of `starts` (`counterfactual_starts`) and
    conditioning ego (the logged ego where it is recorded, else a random recorded vehicle), or
    None where its simulation fails."""
    start = int(rng.choice(starts))
    egos = conditioning_egos(scene_log, start)
    ego = egos[0] if egos[0] == scene_log.ego_index else int(rng.choice(egos))
    try:
        return counterfactual_case(scene_log, ego, start, rng)
    except ValueError as error:
        log.debug("counterfactual at step %s failed: %s", start, error)
        return None


def counterfactual_windows(
    scene_log: SceneLog, num: int, seed: int = 0, source: int = 0
) -> list[dict]:
    """`num` counterfactual windows (`draw_counterfactual`; up to `3 num` draws)."""
    rng = np.random.default_rng(seed)
    starts = counterfactual_starts(scene_log)
    out = []
    for _ in range(num * 3):
        if len(out) >= num or not starts:
            break
        case = draw_counterfactual(scene_log, starts, rng)
        if case is None:
            continue
        sim_log, affected_ids = case
        out.append(
            window_at(
                sim_log,
                NUM_HIST,
                0,
                is_counterfactual=True,
                source=source,
                affected_ids=affected_ids,
            )
        )
    return out
