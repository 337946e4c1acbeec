"""The error the package raises for input it cannot plan on."""

from __future__ import annotations


class SceneError(ValueError):
    """A scene, or a part of one (ego, agents, lane map, route, goal), that is malformed: NaN or
    infinite states, sizes of zero or below, lanes of zero length, a map without lanes. The message
    names the field and the value that is wrong."""
