"""Closed-loop metrics: pure functions of a `Rollout`."""

from tpp.metrics.rollout import collision_steps, coverage, episode_metrics, offroad_steps

__all__ = ["collision_steps", "coverage", "episode_metrics", "offroad_steps"]
