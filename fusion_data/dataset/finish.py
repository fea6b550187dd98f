"""The end of a build: the part lists merged into samples.csv, dataset.yaml and build_report.json written.

Rows are ordered by recording (manifest order), then by stamp, whatever order
the jobs ran in, so any worker count gives the same files. The build folder
(``.build``) is removed last: until then a kill leaves a build that
``--resume`` finishes.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import shutil
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import yaml

from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.format import CHANNELS, FORMAT_VERSION, SAMPLE_COLUMNS, SPLITS, XYZ_ENCODING, SampleRow
from fusion_data.dataset.jobs import Job, JobResult
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.parts import BUILD_DIR, done_rows, part_path
from fusion_data.dataset.skips import SKIP_REASONS
from fusion_data.errors import InputError, StateError
from fusion_data.files import atomic_write, fs_error, sha256_file, yaml_dump
from fusion_data.rig import Rig
from fusion_data.subsets import SUBSETS

Counts = dict[str, dict[str, int]]


@dataclass
class BuildSummary:
    """The whole build: dataset folder, counts, per-job results."""

    out: Path
    samples: int
    frames: int
    skipped: dict[str, int]
    seconds: float
    jobs: list[JobResult]
    counts: Counts  # samples per subset, then split
    damage: list[str]

    @property
    def rate(self) -> float:
        return self.samples / max(self.seconds, 1e-9)


def merged_rows(out: Path, entries: list[Entry], jobs: list[Job]) -> list[SampleRow]:
    """Every job's finished samples, recordings in manifest order, frames in time order.

    Raises:
        StateError: a sample is listed twice (the folder had two writers at once).
    """
    rows = [row for job in jobs for row in done_rows(part_path(out, job.key))]
    order = {e.name: i for i, e in enumerate(entries)}
    rows.sort(key=lambda r: (order[r.source], r.stamp_ns))
    twice = sorted({a.id for a, b in itertools.pairwise(rows) if a.id == b.id})
    if twice:
        raise StateError(f"{out}: {len(twice)} sample(s) are listed twice (first {twice[0]}): two builds wrote "
                         "this folder at once; build it again with --overwrite")
    return rows


def subset_counts(rows: list[SampleRow]) -> Counts:
    """Samples per subset and split, every subset and split present."""
    counts: Counts = {s: {sp: 0 for sp in SPLITS} for s in SUBSETS}
    for r in rows:
        counts[r.subset][r.split] += 1
    return counts


def recordings_meta(entries: list[Entry], rows: list[SampleRow]) -> list[dict]:
    """The recordings of dataset.yaml: name, subset, split, notes, every file with its sha256, samples."""
    per_recording = Counter(r.source for r in rows)
    recordings = []
    for e in entries:
        files = []
        for p in e.paths:
            for f in sorted(q for q in Path(p).rglob("*") if q.is_file()) if Path(p).is_dir() else [Path(p)]:
                digest, size = _sha256(f)
                files.append({"path": str(f.resolve()), "sha256": digest, "bytes": size})
        own = {"rig": e.rig.model_dump(mode="json")} if e.rig is not None else {}
        recordings.append({"name": e.name, "subset": e.subset, "split": e.split or "by frame", "notes": e.notes,
                           "files": files, "samples": per_recording[e.name], **own})
    return recordings


def _sha256(path: Path) -> tuple[str, int]:
    try:
        return sha256_file(path)
    except OSError as err:
        raise fs_error(path, err, "cannot read the recording") from err


def finish(out: Path, entries: list[Entry], jobs: list[Job], results: list[JobResult], rig: Rig,
           cfg: BuildConfig, fingerprint: str, seconds: float) -> BuildSummary:
    """Merge the part lists into samples.csv, write dataset.yaml and build_report.json, remove ``.build``.

    Raises:
        InputError: a file cannot be written (named with the cause); the build stays resumable.
        StateError: see :func:`merged_rows`.
    """
    rows = merged_rows(out, entries, jobs)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SAMPLE_COLUMNS)
    w.writerows(rows)
    counts = subset_counts(rows)
    doc = {
        "format_version": FORMAT_VERSION,
        "classes": cfg.classes,
        "channels": list(CHANNELS),
        "image_size": [rig.camera.width, rig.camera.height],
        "xyz_encoding": XYZ_ENCODING,
        "samples": len(rows),
        "counts": counts,
        "recordings": recordings_meta(entries, rows),
        "build": cfg.model_dump(mode="json"),
        "rig": rig.model_dump(mode="json"),
        "fingerprint": fingerprint,  # of the config, rig and recordings: lets --resume recognise the build
    }
    skipped: Counter[str] = Counter()
    for r in results:
        skipped.update(r.skipped)
    damage = sorted({d for r in results for d in r.damage})
    frames = sum(r.frames for r in results)
    report = {"seconds": seconds, "samples": len(rows), "frames": frames, "skipped": dict(skipped),
              "skip_reasons": SKIP_REASONS, "damage": damage, "jobs": [asdict(r) for r in results]}
    for name, data in (("samples.csv", buf.getvalue()), ("dataset.yaml", yaml_dump(doc)),
                       ("build_report.json", json.dumps(report, indent=1))):
        try:
            atomic_write(out / name, data)
        except OSError as err:
            raise fs_error(out / name, err) from err
    shutil.rmtree(out / BUILD_DIR, ignore_errors=True)
    return BuildSummary(out, len(rows), frames, dict(skipped), seconds, results, counts, damage)


def read_summary(out: Path) -> BuildSummary:
    """The summary of a finished build, from its build_report.json and dataset.yaml.

    Raises:
        InputError: either file is missing or unreadable.
    """
    try:
        report = json.loads((out / "build_report.json").read_text(encoding="utf-8"))
        doc = yaml.safe_load((out / "dataset.yaml").read_text(encoding="utf-8"))
        return BuildSummary(out, report["samples"], report["frames"], report["skipped"], report["seconds"],
                            [JobResult(**j) for j in report["jobs"]], doc["counts"], report["damage"])
    except OSError as err:
        raise fs_error(out, err, "cannot read the finished build") from err
    except (ValueError, KeyError, TypeError, yaml.YAMLError) as err:
        raise InputError(f"{out}: the finished build's build_report.json or dataset.yaml is unreadable ({err}); "
                         "build it again with --overwrite") from err
