"""The units of work of a build: a recording, or a time chunk of one, and what building it did.

One job per recording; when there are more workers than recordings, each
recording is cut into time chunks so that every worker has one. A job's key
names its part list, so the same recordings and worker count always give the
same keys (which ``--resume`` relies on); a build resumed with another worker
count has other keys and builds again what the old ones held.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusion_data.dataset.format import safe_name
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.skips import Skip
from fusion_data.ingest.recording import Recording
from fusion_data.rig import Rig


@dataclass
class Job:
    """A recording, or a time chunk of one, to build."""

    index: int
    name: str
    paths: list[str]
    subset: str
    split: str | None  # None: split by frame
    start_ns: int | None = None  # camera stamps in [start, stop)
    stop_ns: int | None = None
    chunk: int = 0
    chunks: int = 1  # how many chunks the recording is cut into
    rig: Rig | None = None  # the recording's own rig (None: the dataset's)

    @property
    def key(self) -> str:
        """The job's name in ``.build/parts``: a chunk's key differs from a whole recording's (and from a chunk
        of another cut), so a build resumed with another worker count never takes one for the other."""
        key = f"{self.index:04d}-{safe_name(self.name)}-{self.chunk:03d}"
        return key if self.chunks == 1 else f"{key}-of-{self.chunks:03d}"

    def holds(self, t: int) -> bool:
        """Whether a frame at ``t`` belongs to this job (always, unless it is a chunk)."""
        return self.start_ns is None or self.start_ns <= t < self.stop_ns  # type: ignore[operator]


@dataclass
class JobResult:
    """What one job did: frames seen, samples written, skips by reason (with a first example of each)."""

    key: str
    name: str
    chunk: int
    frames: int = 0
    samples: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    examples: dict[str, str] = field(default_factory=dict)  # a first message per skip reason
    dropped_points: dict[str, int] = field(default_factory=dict)
    damage: list[str] = field(default_factory=list)
    label_problems: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def skip(self, skip: Skip) -> None:
        """Count a skipped frame (or scan) and keep the first example of its reason."""
        self.skipped[skip.reason] = self.skipped.get(skip.reason, 0) + 1
        self.examples.setdefault(skip.reason, skip.example)

    def drop(self, dropped: dict[str, int]) -> None:
        """Add the points accumulation dropped (by reason) for one sample."""
        for reason, n in dropped.items():
            self.dropped_points[reason] = self.dropped_points.get(reason, 0) + n

    def line(self) -> str:
        """One line for the terminal."""
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())) or "none"
        chunk = f" (chunk {self.chunk})" if self.chunk else ""
        return (f"  {self.name}{chunk}: {self.samples} samples from {self.frames} frames in {self.seconds:.1f} s; "
                f"skipped: {skipped}")


def plan_jobs(entries: list[Entry], workers: int) -> list[Job]:
    """One job per recording; a long recording is cut into time chunks when there are more workers than
    recordings."""
    jobs = []
    chunks = max(1, workers // max(len(entries), 1)) if workers > len(entries) else 1
    for i, e in enumerate(entries):
        paths = [str(p) for p in e.paths]
        if chunks == 1:
            jobs.append(Job(i, e.name, paths, e.subset or "", e.split, rig=e.rig))
            continue
        with Recording(paths) as rec:
            t0, t1 = rec.span_ns
        edges = np.linspace(t0, t1 + 1, chunks + 1).astype(np.int64)
        for c in range(chunks):
            jobs.append(Job(i, e.name, paths, e.subset or "", e.split, int(edges[c]), int(edges[c + 1]), c, chunks,
                            e.rig))
    return jobs
