"""Benchmarks at the standard size; pin to one core to compare with the targets:

taskset -c 0 python benchmarks/run.py [--out FILE]
"""

from __future__ import annotations

import argparse
import json

from tpp.bench import TARGETS_MS, run_benchmarks


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out")
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()
    results = run_benchmarks(args.repeats)
    for name, value in results.items():
        target = TARGETS_MS.get(name)
        note = f"  (target <= {target} ms)" if target else ""
        print(f"{name:22s} {value:10.3f}{note}")
    if args.out:
        from tpp.io import write_json

        write_json(args.out, results)
    else:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
