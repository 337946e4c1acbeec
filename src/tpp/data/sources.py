"""Scene sources: `SRC` strings of the CLI turned into scenes."""

from __future__ import annotations

from tpp.types import Scene


def load_scene(source: str) -> Scene:
    """One scene from a `synthetic:NAME?seed=S` spec (file sources: ScenarioNet, CommonRoad)."""
    if source.startswith("synthetic:"):
        from tpp.data.synthetic import parse_source

        return parse_source(source)
    raise ValueError(
        f"cannot read scene source {source!r}: this version reads 'synthetic:NAME?seed=S' "
        "(NAME one of highway, merge, intersection)"
    )
