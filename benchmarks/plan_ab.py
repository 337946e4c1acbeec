"""TPP's plan time at a replan of recorded scenes under two commits of the code, their processes
alternated on one core, so that both see the machine as it is (its speed drifts by a third
between runs; compare only within one).

    taskset -c 0 python benchmarks/plan_ab.py --before 9e29c49 --after HEAD \
        --predictors kinematic,reactive,learned --rounds 2 SRC...

Each commit is checked out in a temporary git worktree (removed afterwards) and imported from it;
each round runs one process per commit and predictor over every scene: `--plans` timed plans per
scene after one to warm caches, at the replan `tpp bench --scenes` times (`tpp plan`'s, 1 s into
the log). Prints, per scene and predictor, each round's median plan time [ms], before -> after,
and the median over rounds of their ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def time_plans(predictor: str, sources: list[str], plans: int) -> dict[str, float]:
    """`{source: median plan time [ms]}` with the `tpp` this process imports
    (`tpp.bench.scene_benchmark`)."""
    from tpp.bench import scene_benchmark

    return {
        source: scene_benchmark(source, (predictor,), plans)["plan_ms_p50"][predictor]
        for source in sources
    }


def run_child(tree: Path, predictor: str, sources: list[str], plans: int) -> dict[str, float]:
    """`time_plans` in a fresh process that imports `tpp` from the worktree `tree`."""
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); sys.path.insert(0, sys.argv[2]); "
        "import tpp; assert tpp.__file__.startswith(sys.argv[2]), tpp.__file__; "
        "from plan_ab import time_plans; "
        "print(json.dumps(time_plans(sys.argv[3], sys.argv[5:], int(sys.argv[4]))))"
    )
    args = [str(Path(__file__).parent), str(tree / "src"), predictor, str(plans), *sources]
    done = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, check=False
    )
    if done.returncode:
        raise SystemExit(f"the timing process at {tree} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sources", nargs="+", help="recorded scene files")
    parser.add_argument("--before", required=True, help="commit (or ref) of the baseline")
    parser.add_argument("--after", default="HEAD", help="commit (or ref) to compare with it")
    parser.add_argument("--predictors", default="kinematic,reactive,learned")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--plans", type=int, default=15, help="timed plans per scene")
    args = parser.parse_args()
    sources = [str(Path(source).resolve()) for source in args.sources]
    missing = [source for source in sources if not Path(source).exists()]
    if missing:
        raise SystemExit(f"no such scene file: {', '.join(missing)}")
    predictors = args.predictors.split(",")
    with tempfile.TemporaryDirectory(prefix="plan_ab_") as folder:
        trees = {}
        for side in ("before", "after"):
            tree = Path(folder) / side
            ref = getattr(args, side)
            subprocess.run(
                ["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), ref],
                check=True,
                capture_output=True,
            )
            trees[side] = tree
        try:
            times = {(side, name): [] for side in trees for name in predictors}
            for _ in range(args.rounds):
                for name in predictors:
                    for side, tree in trees.items():
                        times[side, name].append(run_child(tree, name, sources, args.plans))
        finally:
            for tree in trees.values():
                subprocess.run(
                    ["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
                    check=False,
                    capture_output=True,
                )
    commits = [
        subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", ref],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        for ref in (args.before, args.after)
    ]
    print(f"plan p50 [ms], {commits[0]} -> {commits[1]}, alternated rounds: {args.rounds}")
    print("| scene | " + " | ".join(predictors) + " |\n|---|" + "---|" * len(predictors))
    for source in sources:
        cells = []
        for name in predictors:
            before = [run[source] for run in times["before", name]]
            after = [run[source] for run in times["after", name]]
            ratio = float(np.median(np.array(after) / np.array(before)))
            cells.append(
                ", ".join(f"{ms:.1f}" for ms in before)
                + " → "
                + ", ".join(f"{ms:.1f}" for ms in after)
                + f" (×{ratio:.2f})"
            )
        print(f"| {Path(source).name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
