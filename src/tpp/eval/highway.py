"""highway-env episodes driven by a planner made by name."""

from __future__ import annotations

from tpp.integrations.highway_env import HighwayConfig, evaluate
from tpp.planner.tpp import TreePlanner
from tpp.registry import make_planner


def make_controller(config: HighwayConfig) -> TreePlanner | None:
    """Our planner for `config` (None for `idm`, highway-env's own driver)."""
    if config.planner == "idm":
        return None
    return make_planner(config.planner, config.predictor, config.planner_config)


def evaluate_highway(
    config: HighwayConfig, num_episodes: int, seed: int = 0, **options
) -> list[dict]:
    """`tpp.integrations.highway_env.evaluate` with the planner `config` names."""
    return evaluate(config, num_episodes, seed, make_controller(config), **options)
