"""Where one closed-loop episode's time goes: the planner, the simulator (its set-up and steps; the
set-up alone beside it) and the metrics with the score, as shares of the episode's wall time, per
recorded scene. Wall clocks wrap the parts (no profiler, whose overhead would inflate the
simulator's many small calls); each episode runs once to load and warm caches, then once timed.

    taskset -c 0 python benchmarks/episode_share.py ../shared/data/nuscenes_mini/scene-0103.pkl \
        ../shared/data/commonroad_ngsim/USA_US101-22_1_T-1.xml.gz [--predictor kinematic] \
        [--planner tpp] [--seed 0]
"""

from __future__ import annotations

import argparse
import functools
import time
from unittest import mock

import tpp.eval.simulators as simulators
from tpp.config import PlannerConfig
from tpp.registry import make_planner
from tpp.sim.closed_loop import Simulation
from tpp.sim.protocol import Episode

PARTS = ("plan", "simulator", "set-up", "metrics")


def timed(spent: dict[str, float], parts: tuple[str, ...], function):
    """`function` adding its wall time [s] to `spent[part]` for each of `parts`."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            for part in parts:
                spent[part] = spent.get(part, 0.0) + time.perf_counter() - start

    return wrapper


def episode_shares(source: str, planner_name: str, predictor: str, seed: int) -> dict:
    """`{"wall_s", "plan", "simulator", "set-up", "metrics"}`: the timed episode's wall time [s]
    and each part's share of it [%] (the set-up is part of the simulator's)."""
    spent: dict[str, float] = {}
    planner = make_planner(planner_name, predictor, PlannerConfig())
    planner.plan = timed(spent, ("plan",), planner.plan)
    episode = Episode(source=source, ego="", planner=planner_name, predictor=predictor, seed=seed)
    patches = [
        mock.patch.object(Simulation, "step", timed(spent, ("simulator",), Simulation.step)),
        mock.patch.object(
            Simulation,
            "create",
            staticmethod(timed(spent, ("simulator", "set-up"), Simulation.create)),
        ),
        mock.patch.object(
            simulators, "episode_metrics", timed(spent, ("metrics",), simulators.episode_metrics)
        ),
        mock.patch.object(
            simulators, "episode_score", timed(spent, ("metrics",), simulators.episode_score)
        ),
    ]
    for patch in patches:
        patch.start()
    try:
        simulators.BuiltinSimulator().run(episode, planner)  # loads the scene, warms caches
        spent.clear()
        start = time.perf_counter()
        simulators.BuiltinSimulator().run(episode, planner)
        wall = time.perf_counter() - start
    finally:
        for patch in patches:
            patch.stop()
    return {"wall_s": wall, **{part: 100.0 * spent.get(part, 0.0) / wall for part in PARTS}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sources", nargs="+", help="scene sources")
    parser.add_argument("--planner", default="tpp")
    parser.add_argument("--predictor", default="kinematic")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(
        "| scene | episode [s] | plan | simulator | set-up | metrics |\n|---|---|---|---|---|---|"
    )
    for source in args.sources:
        row = episode_shares(source, args.planner, args.predictor, args.seed)
        shares = " | ".join(f"{row[part]:.0f} %" for part in PARTS)
        print(f"| {source.split('/')[-1]} | {row['wall_s']:.2f} | {shares} |", flush=True)


if __name__ == "__main__":
    main()
