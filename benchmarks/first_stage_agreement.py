"""How often TPP's first stage is the one an open-loop baseline would drive, on the logged scenes.

TPP and the baselines replan every 0.2 s and drive only the first 0.2 s of each plan, so they can
differ only where their first stages differ. TPP drives each episode (logged ego, reactive agents,
4 spawned, seed 0); at every replan NCE, NCR and NCG plan the same observed scene with the same
predictor, and their first-stage trajectories are compared with TPP's. Writes `OUT` (JSON) and
prints a table: the share of replans where each baseline's first stage is TPP's (within 1 cm),
and where it is not, how much faster TPP's first stage ends (m/s, mean) and the share of those
replans where TPP is the slower one.

    python benchmarks/first_stage_agreement.py --predictor kinematic --out results/agreement_kinematic.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tpp.data.sources import expand_sources, load_episode_log
from tpp.eval.experiment import DATASETS
from tpp.io import write_json
from tpp.registry import make_planner
from tpp.sim.closed_loop import SimConfig, Simulation, rollout
from tpp.types import State

BASELINES = ("nce", "ncr", "ncg")
SAME = 0.01  # [m] first stages closer than this everywhere are the same


def first_stage(plan) -> np.ndarray:
    """`(steps + 1, 4)` the states of the plan's first stage."""
    return plan.trajectory[: plan.ego_tree.stages[0].num_steps + 1]


class ComparingPlanner:
    """TPP, which drives; at every call the baselines plan the same scene, and per baseline it
    records whether its first stage is TPP's (`same`) and TPP's first-stage end speed minus the
    baseline's (`faster`, m/s)."""

    name = "tpp"

    def __init__(self, predictor: str) -> None:
        self.tpp = make_planner("tpp", predictor)
        self.baselines = {name: make_planner(name, predictor) for name in BASELINES}
        self.records = {name: {"same": [], "faster": []} for name in BASELINES}

    def plan(self, scene):
        plan = self.tpp.plan(scene)
        ours = first_stage(plan)
        for name, planner in self.baselines.items():
            theirs = first_stage(planner.plan(scene))
            record = self.records[name]
            record["same"].append(bool(np.abs(ours[:, :2] - theirs[:, :2]).max() < SAME))
            record["faster"].append(float(ours[-1, State.V] - theirs[-1, State.V]))
        return plan


def compare_episode(source: str, predictor: str, duration: float) -> dict[str, dict[str, list]]:
    """One TPP episode of `source` with the baselines compared at every replan."""
    simulation = Simulation.create(
        load_episode_log(source), SimConfig(duration=duration, spawn=4, seed=0)
    )
    planner = ComparingPlanner(predictor)
    rollout(simulation, planner)
    return planner.records


def summarize(results: list[dict]) -> dict[str, dict[str, float]]:
    table = {}
    for name in BASELINES:
        same = np.concatenate([r[name]["same"] for r in results]).astype(bool)
        faster = np.concatenate([r[name]["faster"] for r in results])[~same]
        table[name] = {
            "replans": int(same.size),
            "same_share": float(same.mean()) if same.size else float("nan"),
            "tpp_faster_by_mean": float(faster.mean()) if faster.size else 0.0,
            "tpp_slower_share": float((faster < 0).mean()) if faster.size else 0.0,
        }
    return table


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default="../shared/data")
    parser.add_argument("--predictor", default="kinematic")
    parser.add_argument("--out", default="../runs/agreement.json")
    args = parser.parse_args()
    report = {"predictor": args.predictor, "datasets": {}}
    for dataset, (folder, _all_egos, duration) in DATASETS.items():
        sources = expand_sources([str(Path(args.data) / folder)])
        results = []
        for source in tqdm(sources, desc=dataset):
            try:
                results.append(compare_episode(source, args.predictor, duration))
            except Exception as error:  # one bad scene must not stop the rest
                print(f"{source}: {type(error).__name__}: {error}")
        report["datasets"][dataset] = summarize(results)
    write_json(args.out, report)
    print("| data | baseline | replans | same first stage | TPP faster by [m/s] | TPP slower |")
    print("| --- | --- | --- | --- | --- | --- |")
    for dataset, table in report["datasets"].items():
        for name, row in table.items():
            print(
                f"| {dataset} | {name.upper()} | {row['replans']} | {100 * row['same_share']:.1f} % "
                f"| {row['tpp_faster_by_mean']:+.2f} | {100 * row['tpp_slower_share']:.0f} % |"
            )


if __name__ == "__main__":
    main()
