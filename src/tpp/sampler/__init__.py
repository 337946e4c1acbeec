"""The ego motion sampler: the ego trajectory tree (paper §III-A)."""

from tpp.sampler.spline import cubic_coefficients, evaluate
from tpp.sampler.tree import sample_scene_tree, sample_tree

__all__ = ["cubic_coefficients", "evaluate", "sample_scene_tree", "sample_tree"]
