"""Which logs are held out for validation, and the log files under a data directory.

The split is by scene (`is_validation`): nuScenes scene-0916 and scene-1100, and 13 of the 61
NGSIM files (a fixed CRC-32 hash of the file stem, about one in five) are held out.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from pathlib import Path

from tpp.data.sources import iter_sources

VAL_NUSCENES = ("scene-0916", "scene-1100")
VAL_NGSIM_MODULUS = 5  # about one NGSIM file in this many is held out
VAL_NGSIM_SALT = "v1"  # prefix of the file stem hashed for the NGSIM split


def is_validation(path: str | Path) -> bool:
    """Whether a log file belongs to the validation split (by scene, deterministic)."""
    name = Path(path).name
    stem = name.split(".")[0]
    if stem in VAL_NUSCENES:
        return True
    if name.lower().endswith((".xml", ".xml.gz")):
        return zlib.crc32((VAL_NGSIM_SALT + stem).encode()) % VAL_NGSIM_MODULUS == 0
    return False


def split_files(files: Iterable[str], split: str) -> list[str]:
    """The files of `split`: "train", "val" or "all"."""
    if split not in ("train", "val", "all"):
        raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
    files = list(files)
    if split == "all":
        return files
    want = split == "val"
    return [f for f in files if is_validation(f) == want]


def data_files(data_dir: str | Path) -> list[str]:
    """The log files under a data directory (its `nuscenes_mini/` and `commonroad_ngsim/`, or the
    directory itself)."""

    root = Path(data_dir)
    if not root.is_dir():
        raise ValueError(f"data directory {root} does not exist")
    files: list[str] = []
    for sub in ("nuscenes_mini", "commonroad_ngsim"):
        if (root / sub).is_dir():
            files += iter_sources(root / sub)
    return files or iter_sources(root)
