"""The highway-env table of the README: TPP, NCR, NCG and highway-env's own IDM/MOBIL driver on
highway-v0, merge-v0, roundabout-v0 and intersection-v1, the same seeded episodes for each.

    python benchmarks/highway.py --out results/highway [--episodes 50] [--seed 0]
        [--envs highway-v0,merge-v0,roundabout-v0,intersection-v1] [--planners tpp,ncr,ncg,idm]
        [--predictor reactive]

Episodes are appended to `OUT/episodes.jsonl` as they finish (a rerun resumes); `OUT/summary.json`
and `OUT/summary.md` are rewritten after every (environment, planner) pair.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from tpp.eval.highway import evaluate_highway
from tpp.integrations.highway_env import ENV_IDS, HighwayConfig, summarize
from tpp.io import atomic_path, write_json

PLANNERS = ("tpp", "ncr", "ncg", "idm")
COLUMNS = ("crash_rate", "mean_speed", "distance_m", "episodes", "plan_ms_p50")


def load_records(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def summary_table(summary: dict) -> str:
    lines = [
        "| environment | planner | crash rate % | mean speed [m/s] | distance [m] | episodes "
        "| plan p50 [ms] |",
        "|---|---|---|---|---|---|---|",
    ]
    for env_id, planners in summary.items():
        for planner, row in planners.items():
            if not row["episodes"]:
                continue
            values = " | ".join(
                str(row[c]) if c == "episodes" else f"{row[c]:.2f}" for c in COLUMNS
            )
            lines.append(f"| {env_id} | {planner} | {values} |")
    return "\n".join(lines) + "\n"


def _ordered(names: set[str], order: tuple[str, ...]) -> list[str]:
    return sorted(
        names, key=lambda name: (order.index(name) if name in order else len(order), name)
    )


def write_summary(out: Path, records: list[dict], envs: list[str], planners: list[str]) -> dict:
    """Summaries of every (environment, planner) pair in `records` or asked for now."""
    envs = _ordered({*envs, *(r["env"] for r in records)}, ENV_IDS)
    planners = _ordered({*planners, *(r["planner"] for r in records)}, PLANNERS)
    summary = {
        env_id: {
            planner: summarize(
                [r for r in records if r["env"] == env_id and r["planner"] == planner]
            )
            for planner in planners
        }
        for env_id in envs
    }
    write_json(out / "summary.json", summary)
    with atomic_path(out / "summary.md") as tmp:
        Path(tmp).write_text(summary_table(summary))
    return summary


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="results/highway")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--envs", default=",".join(ENV_IDS))
    parser.add_argument("--planners", default=",".join(PLANNERS))
    parser.add_argument("--predictor", default="reactive")
    args = parser.parse_args()
    envs, planners = args.envs.split(","), args.planners.split(",")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = out / "episodes.jsonl"
    records = load_records(episodes)
    done = {(r["env"], r["planner"], r["seed"]) for r in records}
    total = len(envs) * len(planners) * args.episodes
    with tqdm(total=total, initial=len(done), desc="episodes", unit="ep") as bar:

        def append(record: dict) -> None:
            with episodes.open("a") as handle:
                handle.write(json.dumps(record) + "\n")
            records.append(record)
            bar.update(1)

        for env_id in envs:
            for planner in planners:
                bar.set_postfix_str(f"{env_id} {planner}")
                config = HighwayConfig(env_id=env_id, planner=planner, predictor=args.predictor)
                evaluate_highway(
                    config,
                    args.episodes,
                    args.seed,
                    on_result=append,
                    skip=lambda seed, e=env_id, p=planner: (e, p, seed) in done,
                )
                write_summary(out, records, envs, planners)
    print(summary_table(write_summary(out, records, envs, planners)), end="")


if __name__ == "__main__":
    main()
