"""Training and evaluation windows for the learned behaviour model (numpy only, no torch).

A window is one prediction problem: 1 s of history (`NUM_HIST` steps ending now), the ego's state
now and its future (`FUTURE_STEPS` = 2 stages of `STAGE_STEPS`), the present agents' futures and
the lane segments near the ego. Everything is in the *scene frame*: centred at the ego's current
position and rotated to its heading, so the ego is at the origin facing +x.

The same featurisation (`featurize`) serves training and `LearnedPredictor.predict`, so the model
sees at inference exactly what it saw in training. Windows come from logs (every vehicle present
now is a target, moving or not; the logged ego, or any recorded vehicle where the log's ego has
no recording, is the conditioning ego) and from *counterfactual* simulation: the ego's logged
controls perturbed by an Ornstein–Uhlenbeck process on (accel, yaw rate), the other agents
re-simulated as IDM-reactive agents along their logged paths (`tpp.sim.closed_loop`), which gives
true targets under the counterfactual ego motion. Windows are cached as compressed `.npz`.

The split is by scene (`is_validation`): nuScenes scene-0916 and scene-1100, and 13 of the 61
NGSIM files (a fixed CRC-32 hash of the file stem, about one in five) are held out.
"""

from __future__ import annotations

import hashlib
import logging
import weakref
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from tpp.types import Agents, AgentType, Scene, SceneLog, State

log = logging.getLogger(__name__)

NUM_HIST = 10  # steps of history, the last one now
STAGE_STEPS = 10  # steps per prediction stage (1 s at 10 Hz)
NUM_STAGES = 2
FUTURE_STEPS = NUM_STAGES * STAGE_STEPS
MAX_AGENTS = 24  # agents per training window, nearest to the ego first
MAP_SEGMENTS = 32  # lane segments per scene, nearest to the ego first
SEGMENT_POINTS = 8  # points per lane segment
SEGMENT_SPACING = 2.0  # [m] between segment points
MAP_RADIUS = 80.0  # [m] lane segments farther from the ego are left out
AGENT_RADIUS = 80.0  # [m] training windows leave out agents farther from the ego
SIM_RADIUS = 60.0  # [m] counterfactual simulation: tracks farther from the ego are left out
EGO_AFFECTED_M = 0.5  # [m] a counterfactual agent is ego-affected beyond this displacement
VAL_NUSCENES = ("scene-0916", "scene-1100")
VAL_NGSIM_MODULUS = 5  # about one NGSIM file in this many is held out
VAL_NGSIM_SALT = "v1"  # prefix of the file stem hashed for the NGSIM split
CACHE_VERSION = 4


def to_frame(states: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Packed states `(..., 4)` from the world into the frame at `origin` `(3,)` `[x, y, yaw]`."""
    states = np.asarray(states, dtype=float)
    cos, sin = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = states[..., State.X] - origin[0], states[..., State.Y] - origin[1]
    out = np.empty(states.shape)
    out[..., State.X] = cos * dx + sin * dy
    out[..., State.Y] = -sin * dx + cos * dy
    out[..., State.V] = states[..., State.V]
    out[..., State.YAW] = states[..., State.YAW] - origin[2]
    return out


def from_frame(states: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """The inverse of `to_frame`."""
    states = np.asarray(states, dtype=float)
    cos, sin = np.cos(origin[2]), np.sin(origin[2])
    x, y = states[..., State.X], states[..., State.Y]
    out = np.empty(states.shape)
    out[..., State.X] = origin[0] + cos * x - sin * y
    out[..., State.Y] = origin[1] + sin * x + cos * y
    out[..., State.V] = states[..., State.V]
    out[..., State.YAW] = states[..., State.YAW] + origin[2]
    return out


def points_to_frame(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Points `(..., 2)` from the world into the frame at `origin`."""
    cos, sin = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = points[..., 0] - origin[0], points[..., 1] - origin[1]
    return np.stack([cos * dx + sin * dy, -sin * dx + cos * dy], axis=-1)


_SEGMENT_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def lane_segments(lane_map: object) -> np.ndarray:
    """All lane centrelines cut into fixed-size pieces: `(num_segments, SEGMENT_POINTS, 2)` [m],
    points `SEGMENT_SPACING` apart in the travel direction, consecutive pieces sharing an end
    point; a lane's last piece is padded by repeating its end. Cached per lane map."""
    cached = _SEGMENT_CACHE.get(lane_map)
    if cached is not None:
        return cached
    from tpp.maps.polyline import resample

    step = SEGMENT_POINTS - 1
    pieces = []
    for line in lane_map.centerlines:
        points = resample(line, SEGMENT_SPACING)
        for first in range(0, max(len(points) - 1, 1), step):
            piece = points[first : first + SEGMENT_POINTS]
            if len(piece) < SEGMENT_POINTS:
                piece = np.vstack([piece, np.repeat(piece[-1:], SEGMENT_POINTS - len(piece), 0)])
            pieces.append(piece)
    segments = np.array(pieces, dtype=float).reshape(-1, SEGMENT_POINTS, 2)
    _SEGMENT_CACHE[lane_map] = segments
    return segments


def nearby_segments(
    lane_map: object | None, origin: np.ndarray, num: int = MAP_SEGMENTS
) -> tuple[np.ndarray, np.ndarray]:
    """The `num` lane segments nearest to `origin` within `MAP_RADIUS`, in its frame:
    `(num, SEGMENT_POINTS, 2)` points and `(num,)` valid, nearest first."""
    points = np.zeros((num, SEGMENT_POINTS, 2))
    valid = np.zeros(num, dtype=bool)
    if lane_map is None:
        return points, valid
    segments = lane_segments(lane_map)
    distance = np.hypot(segments[..., 0] - origin[0], segments[..., 1] - origin[1]).min(axis=1)
    order = np.argsort(distance, kind="stable")[:num]
    order = order[distance[order] <= MAP_RADIUS]
    points[: len(order)] = points_to_frame(segments[order], origin)
    valid[: len(order)] = True
    return points, valid


@dataclass(frozen=True)
class SceneFeatures:
    """One scene as the model reads it, in the scene frame at `origin` `(3,)` `[x, y, yaw]`.

    `agent_hist`: `(A, NUM_HIST, 4)` packed states, the last step now; `agent_hist_valid`:
    `(A, NUM_HIST)`; `agent_valid`: `(A,)` whether the agent is present now (padding is not);
    `agent_extent`: `(A, 2)`; `agent_kind`: `(A,)`. `ego_current`: `(4,)` (`[0, 0, v, 0]`);
    `ego_extent`: `(2,)`. `map_points`: `(MAP_SEGMENTS, SEGMENT_POINTS, 2)`; `map_valid`:
    `(MAP_SEGMENTS,)`.
    """

    origin: np.ndarray
    agent_hist: np.ndarray
    agent_hist_valid: np.ndarray
    agent_valid: np.ndarray
    agent_extent: np.ndarray
    agent_kind: np.ndarray
    ego_current: np.ndarray
    ego_extent: np.ndarray
    map_points: np.ndarray
    map_valid: np.ndarray


def featurize(scene: Scene, agents: Agents, num_agents: int | None = None) -> SceneFeatures:
    """The features of `agents` (the scene's present agents, in their order) in the scene frame,
    padded with absent agents to `num_agents` when given (which must be >= the agent count)."""
    ego = scene.ego
    origin = np.array([ego.x, ego.y, ego.yaw])
    count = agents.num_agents
    size = count if num_agents is None else num_agents
    if size < count:
        raise ValueError(f"featurize: {count} agents do not fit in {size}")
    hist = np.zeros((size, NUM_HIST, 4))
    hist_valid = np.zeros((size, NUM_HIST), dtype=bool)
    keep = min(agents.num_hist, NUM_HIST)
    if count:
        hist[:count, NUM_HIST - keep :] = to_frame(agents.states[:, -keep:], origin)
        hist_valid[:count, NUM_HIST - keep :] = agents.valid[:, -keep:]
    hist[~hist_valid] = 0.0
    extent = np.tile([4.5, 2.0], (size, 1))
    extent[:count] = agents.extent
    kind = np.zeros(size, dtype=int)
    kind[:count] = agents.kind
    agent_valid = np.zeros(size, dtype=bool)
    agent_valid[:count] = agents.valid[:, -1]
    map_points, map_valid = nearby_segments(scene.lane_map, origin)
    return SceneFeatures(
        origin=origin,
        agent_hist=hist,
        agent_hist_valid=hist_valid,
        agent_valid=agent_valid,
        agent_extent=extent,
        agent_kind=kind,
        ego_current=np.array([0.0, 0.0, ego.speed, 0.0]),
        ego_extent=ego.extent,
        map_points=map_points,
        map_valid=map_valid,
    )


@dataclass(frozen=True)
class Windows(SceneFeatures):
    """A stack of `N` windows; the `SceneFeatures` fields with a leading `(N, ...)` axis, plus:

    `agent_future`: `(N, A, FUTURE_STEPS, 4)` the agents' states after now, scene frame;
    `future_valid`: `(N, A, FUTURE_STEPS)`; `ego_future`: `(N, FUTURE_STEPS, 4)` the
    conditioning ego's; `is_counterfactual`: `(N,)`; `agent_affected`: `(N, A)` the agents of
    a counterfactual window that the ego's perturbation moved (`ego_affected_ids`); `source`:
    `(N,)` index into `sources`.
    """

    agent_future: np.ndarray
    future_valid: np.ndarray
    ego_future: np.ndarray
    is_counterfactual: np.ndarray
    agent_affected: np.ndarray
    source: np.ndarray
    sources: tuple[str, ...] = ()

    def __len__(self) -> int:
        return self.agent_hist.shape[0]

    @property
    def is_target(self) -> np.ndarray:
        """`(N, A)` agents the losses and metrics score: vehicles present now."""
        return self.agent_valid & (self.agent_kind == AgentType.VEHICLE)

    def take(self, index: np.ndarray) -> Windows:
        index = np.asarray(index)
        arrays = {f.name: getattr(self, f.name)[index] for f in fields(self) if f.name != "sources"}
        return Windows(**arrays, sources=self.sources)

    def save(self, path: str | Path) -> None:
        from tpp.io import atomic_path

        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "sources"}
        with atomic_path(path) as tmp, open(tmp, "wb") as handle:
            np.savez_compressed(handle, sources=np.array(self.sources, dtype=str), **arrays)

    @staticmethod
    def load(path: str | Path) -> Windows:
        with np.load(path, allow_pickle=False) as data:
            arrays = {f.name: data[f.name] for f in fields(Windows) if f.name != "sources"}
            sources = tuple(str(s) for s in data["sources"])
        return Windows(**arrays, sources=sources)

    @staticmethod
    def concat(parts: list[Windows]) -> Windows:
        parts = [p for p in parts if len(p)]
        if not parts:
            raise ValueError("no windows to concatenate")
        sources: list[str] = []
        arrays: dict[str, list[np.ndarray]] = {}
        for part in parts:
            for f in fields(Windows):
                if f.name == "sources":
                    continue
                value = getattr(part, f.name)
                if f.name == "source":
                    value = value + len(sources)
                arrays.setdefault(f.name, []).append(value)
            sources.extend(part.sources)
        return Windows(**{k: np.concatenate(v) for k, v in arrays.items()}, sources=tuple(sources))


def stack_windows(samples: list[dict], sources: tuple[str, ...]) -> Windows:
    names = [f.name for f in fields(Windows) if f.name != "sources"]
    if not samples:
        empty = _empty_sample()
        return Windows(
            **{n: np.zeros((0, *np.shape(empty[n])), np.asarray(empty[n]).dtype) for n in names},
            sources=sources,
        )
    return Windows(**{n: np.stack([s[n] for s in samples]) for n in names}, sources=sources)


def _empty_sample() -> dict:
    return {
        "origin": np.zeros(3),
        "agent_hist": np.zeros((MAX_AGENTS, NUM_HIST, 4)),
        "agent_hist_valid": np.zeros((MAX_AGENTS, NUM_HIST), bool),
        "agent_valid": np.zeros(MAX_AGENTS, bool),
        "agent_extent": np.zeros((MAX_AGENTS, 2)),
        "agent_kind": np.zeros(MAX_AGENTS, int),
        "ego_current": np.zeros(4),
        "ego_extent": np.zeros(2),
        "map_points": np.zeros((MAP_SEGMENTS, SEGMENT_POINTS, 2)),
        "map_valid": np.zeros(MAP_SEGMENTS, bool),
        "agent_future": np.zeros((MAX_AGENTS, FUTURE_STEPS, 4)),
        "future_valid": np.zeros((MAX_AGENTS, FUTURE_STEPS), bool),
        "ego_future": np.zeros((FUTURE_STEPS, 4)),
        "is_counterfactual": False,
        "agent_affected": np.zeros(MAX_AGENTS, bool),
        "source": 0,
    }


def ego_has_future(scene_log: SceneLog, track: int, step: int) -> bool:
    """Whether `track` is recorded from `step` over the whole prediction horizon."""
    end = step + FUTURE_STEPS
    return end < scene_log.num_steps and bool(scene_log.valid[track, step : end + 1].all())


def window_at(
    scene_log: SceneLog,
    step: int,
    ego_index: int,
    max_agents: int = MAX_AGENTS,
    is_counterfactual: bool = False,
    source: int = 0,
    affected_ids: frozenset[str] = frozenset(),
) -> dict:
    """One window (a dict of the `Windows` fields without the leading axis) at log index `step`
    with track `ego_index` as the conditioning ego; agents nearest to the ego first; the agents
    named in `affected_ids` marked `agent_affected`."""
    from tpp.data.logs import scene_at
    from tpp.prediction.base import present_agents

    scene = scene_at(scene_log, step, ego_index=ego_index, num_hist=NUM_HIST)
    agents = present_agents(scene)
    ego_xy = np.array([scene.ego.x, scene.ego.y])
    distance = np.hypot(*(agents.current[:, :2] - ego_xy).T) if agents.num_agents else np.zeros(0)
    order = np.argsort(distance, kind="stable")
    order = order[distance[order] <= AGENT_RADIUS][:max_agents]
    agents = agents.select(np.isin(np.arange(agents.num_agents), order))
    features = featurize(scene, agents, max_agents)
    track_of = {name: i for i, name in enumerate(scene_log.ids)}
    tracks = np.array([track_of[name] for name in agents.ids], dtype=int)
    future = np.zeros((max_agents, FUTURE_STEPS, 4))
    future_valid = np.zeros((max_agents, FUTURE_STEPS), bool)
    steps = slice(step + 1, step + 1 + FUTURE_STEPS)
    if len(tracks):
        future[: len(tracks)] = to_frame(scene_log.states[tracks, steps], features.origin)
        future_valid[: len(tracks)] = scene_log.valid[tracks, steps]
    future[~future_valid] = 0.0
    affected = np.zeros(max_agents, bool)
    affected[: len(tracks)] = np.isin(np.array(agents.ids, dtype=object), list(affected_ids))
    sample = {f.name: getattr(features, f.name) for f in fields(SceneFeatures)}
    sample.update(
        agent_future=future,
        future_valid=future_valid,
        ego_future=to_frame(scene_log.states[ego_index, steps], features.origin),
        is_counterfactual=is_counterfactual,
        agent_affected=affected,
        source=source,
    )
    return sample


def conditioning_egos(scene_log: SceneLog, step: int) -> list[int]:
    """Tracks fit to condition on at `step`: vehicles recorded over the whole horizon; the logged
    ego first when it qualifies."""
    end = step + FUTURE_STEPS
    if end >= scene_log.num_steps:
        return []
    ok = scene_log.valid[:, step : end + 1].all(axis=1) & (scene_log.kind == AgentType.VEHICLE)
    egos = [int(i) for i in np.flatnonzero(ok)]
    if scene_log.ego_index in egos:
        egos.remove(scene_log.ego_index)
        egos.insert(0, scene_log.ego_index)
    return egos


def eval_ego(scene_log: SceneLog, step: int) -> int | None:
    """The conditioning ego of an evaluation window: the logged ego when it is recorded over the
    horizon, else the fit vehicle with the most other vehicles within 30 m now (lowest index on
    ties); None when no track fits."""
    egos = conditioning_egos(scene_log, step)
    if not egos:
        return None
    if egos[0] == scene_log.ego_index:
        return egos[0]
    present = scene_log.valid[:, step] & (scene_log.kind == AgentType.VEHICLE)
    xy = scene_log.states[:, step, :2]
    counts = [
        int((present & (np.hypot(*(xy - xy[e]).T) < 30.0)).sum()) - 1 for e in egos
    ]  # minus the ego itself
    return egos[int(np.argmax(counts))]


def load_training_log(path: str | Path) -> SceneLog:
    """A log as training and evaluation read it: NGSIM (CommonRoad) tracks smoothed."""
    from tpp.data.sources import load_log

    name = str(path).lower()
    if name.endswith((".xml", ".xml.gz")):
        return load_log(path, smooth=True)
    return load_log(path)


def log_windows(
    scene_log: SceneLog,
    stride: int = 2,
    egos_per_step: int = 2,
    seed: int = 0,
    source: int = 0,
) -> list[dict]:
    """Windows every `stride` steps; per step the logged ego (when recorded) and up to
    `egos_per_step` in all other recorded vehicles chosen at random (seeded)."""
    rng = np.random.default_rng(seed)
    out = []
    for step in range(NUM_HIST - 1, scene_log.num_steps - FUTURE_STEPS, stride):
        egos = conditioning_egos(scene_log, step)
        if not egos:
            continue
        chosen = []
        if egos[0] == scene_log.ego_index:
            chosen.append(egos.pop(0))
        if egos and len(chosen) < egos_per_step:
            count = min(egos_per_step - len(chosen), len(egos))
            chosen += [egos[i] for i in sorted(rng.choice(len(egos), count, replace=False))]
        out += [window_at(scene_log, step, ego, source=source) for ego in chosen]
    return out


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
    from tpp.dynamics import controls_from_states
    from tpp.sim.closed_loop import SimConfig, Simulation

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
    config = SimConfig(duration=num_steps * dt, agents="reactive", start_step=start)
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


def is_validation(path: str | Path) -> bool:
    """Whether a log file belongs to the validation split (by scene, deterministic)."""
    name = Path(path).name
    stem = name.split(".")[0]
    if stem in VAL_NUSCENES:
        return True
    if name.lower().endswith((".xml", ".xml.gz")):
        return zlib.crc32((VAL_NGSIM_SALT + stem).encode()) % VAL_NGSIM_MODULUS == 0
    return False


def split_files(files: Iterable[str], split: str) -> list[str]:
    """The files of `split`: "train", "val" or "all"."""
    if split not in ("train", "val", "all"):
        raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
    files = list(files)
    if split == "all":
        return files
    want = split == "val"
    return [f for f in files if is_validation(f) == want]


def data_files(data_dir: str | Path) -> list[str]:
    """The log files under a data directory (its `nuscenes_mini/` and `commonroad_ngsim/`, or the
    directory itself)."""
    from tpp.data.sources import iter_sources

    root = Path(data_dir)
    if not root.is_dir():
        raise ValueError(f"data directory {root} does not exist")
    files: list[str] = []
    for sub in ("nuscenes_mini", "commonroad_ngsim"):
        if (root / sub).is_dir():
            files += iter_sources(root / sub)
    return files or iter_sources(root)


@dataclass(frozen=True)
class WindowConfig:
    """How windows are built from a set of logs."""

    stride: int = 2  # [steps] between log windows
    egos_per_step: int = 2  # conditioning egos per window step
    counterfactual_per_log: int = 40  # counterfactual windows per log
    seed: int = 0


def build_windows(files: list[str], config: WindowConfig, progress: bool = False) -> Windows:
    """Log and counterfactual windows from `files` (see the module docstring)."""
    parts = []
    iterator = files
    if progress:
        from tqdm import tqdm

        iterator = tqdm(files, desc="windows", unit="log")
    for index, path in enumerate(iterator):
        scene_log = load_training_log(path)
        seed = config.seed * 1000 + index
        samples = log_windows(scene_log, config.stride, config.egos_per_step, seed, source=0)
        if config.counterfactual_per_log:
            samples += counterfactual_windows(
                scene_log, config.counterfactual_per_log, seed, source=0
            )
        parts.append(stack_windows(samples, (str(path),)))
    return Windows.concat(parts)


def cached_windows(
    files: list[str], config: WindowConfig, cache_dir: str | Path | None, progress: bool = False
) -> Windows:
    """`build_windows`, cached as a compressed `.npz` under `cache_dir` keyed by the files, their
    sizes and the configuration (None: no cache)."""
    if cache_dir is None:
        return build_windows(files, config, progress)
    key = hashlib.sha1(
        repr(
            (
                CACHE_VERSION,
                config,
                [(Path(f).name, Path(f).stat().st_size) for f in files],
            )
        ).encode()
    ).hexdigest()[:16]
    path = Path(cache_dir).expanduser() / f"windows-{key}.npz"
    if path.is_file():
        return Windows.load(path)
    windows = build_windows(files, config, progress)
    windows.save(path)
    return windows


DEFAULT_CACHE_DIR = "~/.cache/tpp"


def split_windows(
    data_dir: str | Path,
    config: WindowConfig,
    cache_dir: str | Path | None = DEFAULT_CACHE_DIR,
    progress: bool = False,
    limit_files: int | None = None,
) -> tuple[Windows, Windows | None]:
    """The training and validation windows of the logs under `data_dir` (`data_files`, split
    by `is_validation`; the first `limit_files` only when given), through `cached_windows`;
    validation None when no log is held out."""
    files = data_files(data_dir)[:limit_files]
    train_files, val_files = split_files(files, "train"), split_files(files, "val")
    if not train_files:
        raise ValueError(f"no training logs under {data_dir}")
    train = cached_windows(train_files, config, cache_dir, progress)
    val = cached_windows(val_files, config, cache_dir, progress) if val_files else None
    return train, val
