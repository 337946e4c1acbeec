"""`tpp highway`: seeded highway-env episodes of one environment and planner, through the
evaluation's highway simulator, its records and its summary."""

from __future__ import annotations

from collections.abc import Callable

from tpp.eval.report import HIGHWAY_SUMMARY_KEYS, summarize
from tpp.eval.runner import plan_episodes
from tpp.eval.simulators import make_episode_planner
from tpp.integrations.highway_env import HighwayConfig, HighwaySimulator
from tpp.sim.protocol import episode_record


def evaluate_highway(
    config: HighwayConfig,
    num_episodes: int,
    seed: int = 0,
    on_result: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Episodes of `config.env_id` with seeds `seed .. seed + num_episodes - 1` (the same for
    every planner), driven by `config.planner`; one record (`tpp.sim.protocol.episode_record`)
    per episode, passed to `on_result` as it finishes. An episode that fails raises."""
    if num_episodes < 1:
        raise ValueError(f"the number of episodes must be >= 1, got {num_episodes}")
    seeds = tuple(range(seed, seed + num_episodes))
    episodes = plan_episodes(
        [config.env_id], [config.planner], config.predictor, False, seeds, "highway"
    )
    simulator = HighwaySimulator(config)
    planner = make_episode_planner(episodes[0], simulator)
    records = []
    try:
        for episode in episodes:
            record = episode_record(episode, simulator.run(episode, planner))
            records.append(record)
            if on_result is not None:
                on_result(record)
    finally:
        simulator.close()
    return records


def summarize_highway(records: list[dict]) -> dict:
    """`crash_rate` (percent of episodes with a crash), `mean_speed` [m/s], `distance_m` [m],
    `episodes`, `plan_ms_p50` of one planner's episodes (zeros without any)."""
    summary = summarize(records)
    (row,) = summary.values() if summary else ({},)
    return {key: row.get(key, 0 if key == "episodes" else 0.0) for key in HIGHWAY_SUMMARY_KEYS}
