"""Scene sources: every `SRC` of the command line resolved in one place.

`SRC` is `synthetic:NAME?seed=S`, `contingency:FAMILY?seed=S&count=N[&map=SRC]`, a ScenarioNet
`.pkl` or CommonRoad `.xml` / `.xml.gz` file, or a directory of such files. A CommonRoad file may
name one of its planning problems, `FILE.xml?problem=ID` (an id, else an index in id order); without
it (and for every file of a directory) the file's first problem, the lowest id.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from tpp.data import contingency
from tpp.data.commonroad import load_commonroad
from tpp.data.logs import scene_at
from tpp.data.scenarionet import load_scenarionet
from tpp.data.synthetic import parse_source
from tpp.types import AgentType, Scene, SceneError, SceneLog, State, scene_context

LOG_SUFFIXES = (".pkl", ".xml", ".xml.gz")
COMMONROAD_SUFFIXES = (".xml", ".xml.gz")
FILE_QUERY_KEYS = ("problem",)  # what `FILE?KEY=V` may set (CommonRoad files only)
SYNTHETIC_PREFIX = "synthetic:"
DEFAULT_STEP = 9  # the log step a file source is planned at: 1 s of history at 10 Hz


def is_synthetic(source: str) -> bool:
    return source.startswith(SYNTHETIC_PREFIX)


def is_generated(source: str) -> bool:
    """Whether a source is made here (`synthetic:` or `contingency:`) rather than read from a file."""
    return is_synthetic(source) or contingency.is_contingency(source)


def load_scene(source: str, step: int | None = None) -> Scene:
    """One planning scene from `synthetic:NAME?seed=S`, or from a ScenarioNet `.pkl` / CommonRoad
    `.xml(.gz)` file at log step `step` (default: 1 s in, or the last step of a shorter log)."""
    if is_synthetic(source):
        return parse_source(source)
    log = contingency_log(source) if contingency.is_contingency(source) else load_log(source)
    ego_steps = log.valid[log.ego_index].nonzero()[0]
    if step is None:
        step = int(ego_steps[ego_steps <= DEFAULT_STEP].max(initial=ego_steps[0]))
    with naming_the_source(source):
        return scene_at(log, step)


@contextlib.contextmanager
def naming_the_source(source: str | Path) -> Iterator[None]:
    """Re-raise a `SceneError` from the block with `source` in front of its message (unless the
    message names it already), so that a refused scene says which file it came from."""
    try:
        yield
    except SceneError as error:
        if str(source) in str(error):
            raise
        raise SceneError(f"{source}: {error}") from None


def split_file_source(source: str | Path) -> tuple[Path, dict[str, str]]:
    """A file source's path and its query: `FILE.xml?problem=ID` (or `.xml.gz`) names one planning
    problem of a CommonRoad file. A query on anything else, a key not in `FILE_QUERY_KEYS`, a key
    twice or without a value is an error that names it. A file whose name holds `?` is itself."""
    text = str(source)
    if "?" not in text or Path(text).is_file():
        return Path(text), {}
    path_text, query = text.split("?", 1)
    if not path_text.lower().endswith(COMMONROAD_SUFFIXES):
        raise ValueError(
            f"scene source {text!r}: only a CommonRoad file ({', '.join(COMMONROAD_SUFFIXES)}) "
            "takes a query (FILE.xml?problem=ID)"
        )
    params: dict[str, str] = {}
    for item in query.split("&"):
        key, _, value = item.partition("=")
        if key not in FILE_QUERY_KEYS:
            known = ", ".join(f"{name}=" for name in FILE_QUERY_KEYS)
            raise ValueError(f"scene source {text!r}: unknown key {key!r} (a file takes {known})")
        if key in params:
            raise ValueError(f"scene source {text!r}: {key}= is given twice")
        if not value.strip():
            raise ValueError(
                f"scene source {text!r}: {key}= needs a value (a planning problem id or index)"
            )
        params[key] = value.strip()
    return Path(path_text), params


def load_log(path: str | Path, **kwargs) -> SceneLog:
    """A `SceneLog` from a ScenarioNet `.pkl` or a CommonRoad `.xml` / `.xml.gz` file, the latter
    with the planning problem its `?problem=ID` query names (`split_file_source`); `kwargs` go to
    the file's reader."""
    source = str(path)
    path, query = split_file_source(path)
    if "problem" in query:
        if str(kwargs.get("problem", query["problem"])) != query["problem"]:
            raise ValueError(
                f"{source}: problem={kwargs['problem']!r} differs from the source's ?problem="
            )
        kwargs["problem"] = query["problem"]
    if path.is_dir():
        raise ValueError(f"{path} is a folder: name one scene file in it (tpp eval takes folders)")
    if not path.is_file():
        raise ValueError(f"no such log file: {path}")
    name = path.name.lower()
    if name.endswith(".pkl"):
        loader = load_scenarionet
    elif name.endswith((".xml", ".xml.gz")):
        loader = load_commonroad
    else:
        raise ValueError(f"cannot read {path}: expected a {', '.join(LOG_SUFFIXES)} file")
    try:
        with naming_the_source(path):
            log = loader(path, **kwargs)
    except ValueError:
        raise
    except Exception as error:  # a malformed file fails in the parser's own way: say which file
        raise ValueError(f"cannot read {path}: {type(error).__name__}: {error}") from None
    return replace(log, speed_limit=max(log.speed_limit, traffic_speed(log)))


def traffic_speed(log: SceneLog, quantile: float = 85.0) -> float:
    """The `quantile`-th percentile speed of the moving vehicles in a log [m/s] (0 when none move):
    a stand-in for the speed limit where the data has none (NGSIM, nuScenes)."""
    vehicles = log.kind == AgentType.VEHICLE
    speed = log.states[vehicles][..., State.V][log.valid[vehicles]]
    moving = speed[speed > 1.0]
    return float(np.percentile(moving, quantile)) if moving.size else 0.0


def iter_sources(src: str | Path) -> list[str]:
    """The log files a source names: the file itself (with its `?problem=` query, if any), or a
    directory's log files (sorted)."""
    path, query = split_file_source(src)
    if query:
        if not path.is_file():
            raise ValueError(f"scene source {str(src)!r}: no such file {str(path)!r}")
        return [str(src)]
    if path.is_dir():
        files = [p for p in path.iterdir() if p.is_file() and p.name.lower().endswith(LOG_SUFFIXES)]
        if not files:
            raise ValueError(f"no scene files ({', '.join(LOG_SUFFIXES)}) in the folder {path}")
        return sorted(str(p) for p in files)
    if path.is_file():
        return [str(path)]
    raise ValueError(f"scene source {str(src)!r} does not exist")


def expand_sources(sources: Iterable[str]) -> list[str]:
    """Directories become their scene files; synthetic specs pass through."""
    out: list[str] = []
    for source in sources:
        if is_synthetic(source):
            out.append(source)
        elif contingency.is_contingency(source):
            out.extend(contingency.expand_spec(source))
        else:
            out.extend(iter_sources(source))
    return out


def load_episode_log(source: str, ego: str = "") -> SceneLog:
    """The `SceneLog` of a source with the requested ego track."""
    if is_synthetic(source):
        scene_log = log_from_scene(parse_source(source))
    elif contingency.is_contingency(source):
        scene_log = contingency_log(source)
    else:
        scene_log = _recorded_log(source)
    if ego:
        if ego not in scene_log.ids:
            raise ValueError(f"{source}: no track {ego!r} to use as the ego")
        scene_log = replace(scene_log, ego_index=scene_log.ids.index(ego), goal=None, route=None)
    return scene_log


def contingency_log(source: str) -> SceneLog:
    """The `SceneLog` of one `contingency:` scene, on the lane map of its `map=` source if any."""
    spec = contingency.parse_spec(source)
    if not spec.map:
        return contingency.make_log(source)
    if is_generated(spec.map):
        raise ValueError(f"{source!r}: map= names a scene file or folder, got {spec.map!r}")
    lane_map = _recorded_log(iter_sources(spec.map)[0]).lane_map
    if lane_map is None:
        raise ValueError(f"{source!r}: the scene {spec.map!r} has no lane map")
    return contingency.make_log(source, lane_map)


@functools.lru_cache(maxsize=4)
def _recorded_log(source: str) -> SceneLog:
    """A recorded source's `SceneLog`, read once per process for the episodes that share it (its
    planners, seeds and egos: reading and parsing a scene costs more than simulating it). Its
    arrays are made read-only, so that no episode can change what the next one reads."""
    scene_log = load_log(source)
    for array in (scene_log.states, scene_log.valid, scene_log.extent, scene_log.kind):
        array.setflags(write=False)
    return scene_log


def log_from_scene(scene: Scene) -> SceneLog:
    """A `SceneLog` holding a scene's history only (the ego at its current state), so a synthetic
    scene can be simulated with reactive agents."""
    agents = scene.agents
    num_hist = max(agents.num_hist, 1)
    ego_states = np.zeros((1, num_hist, 4))
    ego_states[0, -1] = scene.ego.array
    ego_valid = np.zeros((1, num_hist), bool)
    ego_valid[0, -1] = True
    return SceneLog(
        states=np.concatenate([ego_states, agents.states.reshape(-1, num_hist, 4)]),
        valid=np.concatenate([ego_valid, agents.valid.reshape(-1, num_hist)]),
        extent=np.concatenate([scene.ego.extent[None], agents.extent]),
        kind=np.concatenate([[0], agents.kind]).astype(int),
        ids=("ego", *agents.ids),
        ego_index=0,
        goal=scene.goal,
        route=scene.route,
        **scene_context(scene),
    )
