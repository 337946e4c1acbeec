"""Scene sources: `SRC` strings of the CLI turned into scenes."""

from __future__ import annotations

from tpp.types import Scene

DEFAULT_STEP = 9  # the log step a file source is planned at: 1 s of history at 10 Hz


def load_scene(source: str, step: int | None = None) -> Scene:
    """One planning scene from `synthetic:NAME?seed=S`, or from a ScenarioNet `.pkl` / CommonRoad
    `.xml(.gz)` file at log step `step` (default: 1 s in, or the last step of a shorter log)."""
    if source.startswith("synthetic:"):
        from tpp.data.synthetic import parse_source

        return parse_source(source)
    from tpp.data.logs import load_log, scene_at

    log = load_log(source)
    ego_steps = log.valid[log.ego_index].nonzero()[0]
    if step is None:
        step = int(ego_steps[ego_steps <= DEFAULT_STEP].max(initial=ego_steps[0]))
    return scene_at(log, step)
