"""Lane maps: centrelines, lane graph, drivable area and vectorised projection."""

from tpp.maps.lanes import LaneMap, LaneProjection
from tpp.maps.polyline import arc_length, interpolate, project, resample

__all__ = ["LaneMap", "LaneProjection", "arc_length", "interpolate", "project", "resample"]
