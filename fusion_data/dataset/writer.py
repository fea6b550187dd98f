"""Writing a job's samples: the rgb/, xyz/ and labels/ files, then the sample's row of the job's part list.

Encoding runs on one thread beside the build (OpenCV's PNG encoder releases
the GIL). Every file is written under a temporary name and renamed, and a
sample's row is written only after its files, in submission order: a row in
the part list means a whole sample on disk, whenever the build is killed.
"""

from __future__ import annotations

import csv
import threading
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from types import TracebackType
from typing import NamedTuple

import numpy as np

from fusion_data.dataset.format import encode_xyz, write_png
from fusion_data.dataset.parts import SampleRow
from fusion_data.files import atomic_write, fs_error


class Sample(NamedTuple):
    """A built sample, ready to write."""

    bgr: np.ndarray
    xyz: np.ndarray
    valid: np.ndarray
    label: str  # YOLO text
    row: SampleRow


class SampleWriter:
    """Writes samples on a thread, at most ``depth`` waiting (which bounds memory), each row after its files.

    Use as a context manager: leaving it waits for every waiting sample and
    raises the first error (an :class:`~fusion_data.errors.InputError` naming
    the file and the cause); after an error nothing more is written.
    """

    def __init__(self, out: Path, part: Path, depth: int = 4) -> None:
        self.out, self.part, self.depth = out, part, depth
        part.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.part_file = open(part, "a", newline="", encoding="utf-8")  # noqa: SIM115 - closed in close()
        except OSError as err:
            raise fs_error(part, err) from err
        self.rows = csv.writer(self.part_file)
        self.pool = ThreadPoolExecutor(max_workers=1)
        self.waiting: deque[Future[None]] = deque()
        self.failed = threading.Event()

    def __enter__(self) -> SampleWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def submit(self, sample: Sample) -> None:
        """Queue ``sample``; waits while ``depth`` samples are queued, and raises an earlier write's error."""
        while len(self.waiting) >= self.depth:
            self.waiting.popleft().result()
        self.waiting.append(self.pool.submit(self._write, sample))

    def _write(self, sample: Sample) -> None:
        if self.failed.is_set():
            return
        sid = sample.row.id
        path = self.out / "rgb" / f"{sid}.png"
        try:
            write_png(path, sample.bgr)
            path = self.out / "xyz" / f"{sid}.png"
            write_png(path, encode_xyz(sample.xyz, sample.valid))
            path = self.out / "labels" / f"{sid}.txt"
            atomic_write(path, sample.label)
            path = self.part
            self.rows.writerow(sample.row)
            self.part_file.flush()
        except OSError as err:
            self.failed.set()
            raise fs_error(path, err) from err

    def close(self) -> None:
        """Wait for every waiting sample; raise the first error."""
        try:
            while self.waiting:
                self.waiting.popleft().result()
        finally:
            self.pool.shutdown(wait=True)
            self.part_file.close()  # every row was flushed as it was written
