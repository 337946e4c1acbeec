"""The training and validation window sets of a data directory: log and counterfactual windows
per log, cached as compressed `.npz`."""

from __future__ import annotations

import hashlib
from pathlib import Path

from tqdm import tqdm

from tpp.learning.config import WindowConfig
from tpp.learning.counterfactual import counterfactual_windows
from tpp.learning.splits import data_files, split_files
from tpp.learning.windows import Windows, load_training_log, log_windows, stack_windows

CACHE_VERSION = 4
DEFAULT_CACHE_DIR = "~/.cache/tpp"


def build_windows(files: list[str], config: WindowConfig, progress: bool = False) -> Windows:
    """Log windows (`log_windows`) and counterfactual windows (`counterfactual_windows`) of each
    of `files`, seeded per file."""
    parts = []
    iterator = files
    if progress:
        iterator = tqdm(files, desc="windows", unit="log")
    for index, path in enumerate(iterator):
        scene_log = load_training_log(path)
        seed = config.seed * 1000 + index
        samples = log_windows(scene_log, config.stride, config.egos_per_step, seed, source=0)
        if config.counterfactual_per_log:
            samples += counterfactual_windows(
                scene_log, config.counterfactual_per_log, seed, source=0
            )
        parts.append(stack_windows(samples, (str(path),)))
    return Windows.concat(parts)


def cached_windows(
    files: list[str], config: WindowConfig, cache_dir: str | Path | None, progress: bool = False
) -> Windows:
    """`build_windows`, cached as a compressed `.npz` under `cache_dir` keyed by the files, their
    sizes and the configuration (None: no cache)."""
    if cache_dir is None:
        return build_windows(files, config, progress)
    key = hashlib.sha1(
        repr(
            (
                CACHE_VERSION,
                config,
                [(Path(f).name, Path(f).stat().st_size) for f in files],
            )
        ).encode()
    ).hexdigest()[:16]
    path = Path(cache_dir).expanduser() / f"windows-{key}.npz"
    if path.is_file():
        return Windows.load(path)
    windows = build_windows(files, config, progress)
    windows.save(path)
    return windows


def split_windows(
    data_dir: str | Path,
    config: WindowConfig,
    cache_dir: str | Path | None = DEFAULT_CACHE_DIR,
    progress: bool = False,
    limit_files: int | None = None,
) -> tuple[Windows, Windows | None]:
    """The training and validation windows of the logs under `data_dir` (`data_files`, split
    by `is_validation`; the first `limit_files` only when given), through `cached_windows`;
    validation None when no log is held out."""
    files = data_files(data_dir)[:limit_files]
    train_files, val_files = split_files(files, "train"), split_files(files, "val")
    if not train_files:
        raise ValueError(f"no training logs under {data_dir}")
    train = cached_windows(train_files, config, cache_dir, progress)
    val = cached_windows(val_files, config, cache_dir, progress) if val_files else None
    return train, val
