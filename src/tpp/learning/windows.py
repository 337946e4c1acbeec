"""Training and evaluation windows for the learned behaviour model (numpy only, no torch).

A window is one prediction problem: 1 s of history (`NUM_HIST` steps ending now), the ego's state
now and its future (`FUTURE_STEPS` = 2 stages of `STAGE_STEPS`), the present agents' futures and
the lane segments near the ego, all in the scene frame (`tpp.learning.frames`). Windows come from
logs (every vehicle present now is a target, moving or not; the logged ego, or any recorded
vehicle where the log's ego has no recording, is the conditioning ego) and from counterfactual
simulation (`tpp.learning.counterfactual`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from tpp.data.logs import scene_at
from tpp.data.sources import load_log
from tpp.io import atomic_path
from tpp.learning.frames import (
    FUTURE_STEPS,
    MAP_SEGMENTS,
    NUM_HIST,
    SEGMENT_POINTS,
    SceneFeatures,
    featurize,
    to_frame,
)
from tpp.prediction.base import present_agents
from tpp.types import AgentType, SceneLog

MAX_AGENTS = 24  # agents per training window, nearest to the ego first
AGENT_RADIUS = 80.0  # [m] training windows leave out agents farther from the ego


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
