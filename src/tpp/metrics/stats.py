"""Statistics over episode records: paired differences with bootstrap intervals, and comparisons
at equal progress. Records are `tpp eval`'s episode dicts (`source`, `ego`, `seed`, `planner`,
`steps` and the metrics)."""

from __future__ import annotations

import numpy as np


def paired_difference(
    records: list[dict],
    planner: str,
    baseline: str,
    metric: str = "collision_rate",
    resamples: int = 2000,
    seed: int = 0,
) -> dict[str, float]:
    """`planner`'s `metric` minus `baseline`'s over the episodes both finished (same scene, ego
    and seed), with a 95 % bootstrap interval over those episode pairs: `{"difference", "low",
    "high", "pairs"}` (NaN without pairs). A rate (a percent of steps, `*_rate`) is weighted by
    the episodes' steps; any other metric (`progress_m`) is the mean of the episodes' differences.
    An interval that excludes 0 is a difference the episodes bear out."""
    by_key = by_episode(records, (planner, baseline))
    pairs = [(row[planner], row[baseline]) for row in by_key.values()]
    if not pairs:
        return {"difference": float("nan"), "low": float("nan"), "high": float("nan"), "pairs": 0}
    if metric.endswith("_rate"):  # percent of the steps: weighted by the episodes' steps
        weight = np.array([a["steps"] for a, _ in pairs], dtype=float)
        delta = np.array([a[metric] * a["steps"] - b[metric] * b["steps"] for a, b in pairs])
    else:  # every episode counts once
        weight = np.ones(len(pairs))
        delta = np.array([a[metric] - b[metric] for a, b in pairs], dtype=float)
    return bootstrap_difference(delta, weight, resamples, seed)


def bootstrap_difference(
    delta: np.ndarray, weight: np.ndarray, resamples: int = 2000, seed: int = 0
) -> dict[str, float]:
    """`sum(delta) / sum(weight)` over pairs (a pair's summed difference and its weight: steps,
    agents, or 1), with a 95 % bootstrap interval over the pairs: `{"difference", "low", "high",
    "pairs"}` (NaN without pairs or weight)."""
    delta, weight = np.asarray(delta, dtype=float), np.asarray(weight, dtype=float)
    if not len(delta) or weight.sum() <= 0:
        return {"difference": float("nan"), "low": float("nan"), "high": float("nan"), "pairs": 0}
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(delta), size=(resamples, len(delta)))
    boot = delta[picks].sum(1) / weight[picks].sum(1)
    return {
        "difference": float(delta.sum() / weight.sum()),
        "low": float(np.percentile(boot, 2.5)),
        "high": float(np.percentile(boot, 97.5)),
        "pairs": len(delta),
    }


def at_equal_progress(
    runs: dict[float, list[dict]],
    planner: str,
    baseline: str,
    setting: float,
    metric: str = "collision_rate",
    resamples: int = 2000,
    seed: int = 0,
) -> dict[str, float]:
    """`planner`'s step-weighted `metric` (a percent of steps) at `setting` minus `baseline`'s at
    the same mean progress, with a 95 % bootstrap interval over the episodes.

    `runs` maps a setting (e.g. the collision cost weight) to the episode records of one run of
    both planners; the baseline's `(progress, metric)` points over the settings are joined by
    straight lines, and read at the progress `planner` makes at `setting`. The episodes (scene,
    ego, seed) that every run finished for both planners are resampled together, so each
    resample redraws both curves. Returns `{"difference", "low", "high", "progress_m",
    "episodes", "resamples_inside"}` (the last: the share of resamples within the baseline's
    range). NaN where `planner`'s progress lies outside the baseline's range (no extrapolation);
    the resamples where it does are left out of the interval."""
    if setting not in runs:
        raise ValueError(f"no run at setting {setting}; runs: {sorted(runs)}")
    names = (planner, baseline)
    tables = {value: by_episode(records, names) for value, records in runs.items()}
    keys = sorted(set.intersection(*(set(table) for table in tables.values())))
    nan = float("nan")
    if not keys:
        empty = {"difference": nan, "low": nan, "high": nan, "progress_m": nan}
        return {**empty, "episodes": 0, "resamples_inside": 0.0}
    values = sorted(runs)
    # (setting, planner, episode) arrays: metric steps, steps, progress
    rows = [[[tables[v][k][name] for k in keys] for name in names] for v in values]
    steps = np.array([[[r["steps"] for r in by] for by in row] for row in rows], dtype=float)
    hits = np.array([[[r[metric] * r["steps"] for r in by] for by in row] for row in rows]) / 100
    progress = np.array([[[r["progress_m"] for r in by] for by in row] for row in rows])
    mine = values.index(setting)

    def difference(picks: np.ndarray) -> tuple[float, float]:
        rate = 100 * hits[..., picks].sum(-1) / steps[..., picks].sum(-1)  # (settings, 2)
        reach = progress[..., picks].mean(-1)
        order = np.argsort(reach[:, 1])
        at, line = reach[mine, 0], reach[order, 1]
        if not line[0] <= at <= line[-1]:
            return nan, float(at)
        return float(rate[mine, 0] - np.interp(at, line, rate[order, 1])), float(at)

    value, reached = difference(np.arange(len(keys)))
    rng = np.random.default_rng(seed)
    boot = np.array(
        [difference(rng.integers(0, len(keys), len(keys)))[0] for _ in range(resamples)]
    )
    inside = boot[np.isfinite(boot)]
    low, high = np.percentile(inside, [2.5, 97.5]) if len(inside) else (nan, nan)
    return {
        "difference": value,
        "low": float(low),
        "high": float(high),
        "progress_m": reached,
        "episodes": len(keys),
        "resamples_inside": len(inside) / resamples,
    }


def by_episode(records: list[dict], planners: tuple[str, ...]) -> dict[tuple, dict[str, dict]]:
    """`{(source, ego, seed): {planner: record}}` over the episodes every one of `planners`
    finished without error."""
    table: dict[tuple, dict[str, dict]] = {}
    for record in records:
        if "error" not in record and record["planner"] in planners:
            key = (record["source"], record["ego"], record["seed"])
            table.setdefault(key, {})[record["planner"]] = record
    return {key: row for key, row in table.items() if len(row) == len(planners)}
