"""A build's progress on disk: one part list of finished samples per job, and a marker per finished job.

``OUT/.build/parts/<job>.csv`` gets a row for each sample once its files are
written, so a build killed at any moment knows which samples it has: a line
cut by the kill is dropped (and the file truncated to match), and ``--resume``
builds the rest. ``<job>.done.json`` holds a finished job's result. The rows
have the columns of samples.csv, which the finish merges them into.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

from fusion_data.dataset.format import SampleRow

BUILD_DIR = ".build"




def parts_dir(out: Path) -> Path:
    """The folder of the part lists and job markers."""
    return out / BUILD_DIR / "parts"


def part_path(out: Path, key: str) -> Path:
    """The part list of job ``key``."""
    return parts_dir(out) / f"{key}.csv"


def done_path(out: Path, key: str) -> Path:
    """The marker (and result) of finished job ``key``."""
    return parts_dir(out) / f"{key}.done.json"


def done_rows(part: Path) -> list[SampleRow]:
    """Complete rows of a part list (a line cut by a kill is dropped, and the file truncated to match)."""
    if not part.exists():
        return []
    data = part.read_bytes()
    end = data.rfind(b"\n") + 1
    if end != len(data):
        with open(part, "r+b") as f:
            f.truncate(end)
    return [SampleRow.from_csv(fields) for fields in csv.reader(io.StringIO(data[:end].decode("utf-8")))]
