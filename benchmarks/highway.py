"""highway-env closed loop: every planner on every environment, seeded episodes, through
`tpp.eval.runner.evaluate` (simulator `highway`, the scenes are environment ids).

Each environment is one evaluation directory `OUT/ENV_ID` (its `episodes.jsonl`, `settings.json`,
`summary.json`; a rerun resumes); `OUT/summary.json` holds `{env: {planner: summary}}` and
`OUT/summary.md` the table.

    python benchmarks/highway.py --episodes 50 --out ../runs/highway
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tpp.eval.runner import EvalConfig, evaluate
from tpp.integrations.highway_env import ENV_IDS, HighwayConfig
from tpp.io import atomic_path, write_json

PLANNERS = ("tpp", "ncr", "ncg", "idm")
COLUMNS = ("crash_rate", "mean_speed", "distance_m", "episodes", "plan_ms_p50")


def summary_table(summary: dict) -> str:
    lines = [
        "| environment | planner | crash rate % | mean speed [m/s] | distance [m] | episodes "
        "| plan p50 [ms] |",
        "|---|---|---|---|---|---|---|",
    ]
    for env_id, planners in summary.items():
        for planner, row in planners.items():
            values = " | ".join(
                str(row[c]) if c == "episodes" else f"{row[c]:.2f}" for c in COLUMNS
            )
            lines.append(f"| {env_id} | {planner} | {values} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="../runs/highway")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--envs", default=",".join(ENV_IDS))
    parser.add_argument("--planners", default=",".join(PLANNERS))
    parser.add_argument("--predictor", default="reactive")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    out = Path(args.out)
    seeds = tuple(range(args.seed, args.seed + args.episodes))
    config = EvalConfig(simulator="highway", highway=HighwayConfig(), seeds=seeds)
    planners = args.planners.split(",")
    summary = {
        env_id: evaluate(
            [env_id], planners, args.predictor, out / env_id, config, workers=args.workers
        )
        for env_id in args.envs.split(",")
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "summary.json", summary)
    with atomic_path(out / "summary.md") as tmp:
        Path(tmp).write_text(summary_table(summary))
    print(summary_table(summary), end="")


if __name__ == "__main__":
    main()
