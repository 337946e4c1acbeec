"""Scene sources: the synthetic generator (default); real-data adapters live beside it."""

from tpp.data.synthetic import SCENE_NAMES, make_scene, parse_source

__all__ = ["SCENE_NAMES", "make_scene", "parse_source"]
