"""Building the RGBXYZ dataset from recordings (``fusion build-dataset``): the order of the whole build.

Every input is checked before the output folder is touched: recording names,
subsets (an untagged recording gets a suggested one), labels, every
recording's topics. Then the folder is locked (one build at a time), made
ready (fresh, resumed, replaced: :mod:`~fusion_data.dataset.output`), the
jobs run (:mod:`~fusion_data.dataset.pool`, each job one recording or a time
chunk of one: :mod:`~fusion_data.dataset.runner`), and the finish merges
their part lists into the dataset (:mod:`~fusion_data.dataset.finish`).

A build stopped at any moment (killed, Ctrl-C, a full disk) keeps every
finished sample; ``--resume`` continues it and ends with the same dataset as
an uninterrupted build. Where each step lives: message synchronisation in
:mod:`~fusion_data.dataset.sync`, one frame into a sample in
:mod:`~fusion_data.dataset.frames`, label sources in
:mod:`~fusion_data.dataset.label_sources`, writing in
:mod:`~fusion_data.dataset.writer`.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

from fusion_data.dataset.advice import EmptyBuild, check_yield
from fusion_data.dataset.brightness import brightness_stats, suggest_subset
from fusion_data.dataset.camera_fit import fit_camera
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.finish import BuildSummary, finish, read_summary
from fusion_data.dataset.format import safe_name
from fusion_data.dataset.jobs import Job, JobResult, plan_jobs
from fusion_data.dataset.label_sources import read_imported_labels
from fusion_data.dataset.lock import BuildLock
from fusion_data.dataset.manifest import Entry, assign_splits
from fusion_data.dataset.output import Plan, decide, discard, fingerprint, prepare
from fusion_data.dataset.parts import done_path, done_rows, part_path
from fusion_data.dataset.pool import run_jobs
from fusion_data.dataset.runner import run_job
from fusion_data.dataset.sidecar import truth_path
from fusion_data.dataset.skips import SKIP_REASONS
from fusion_data.dataset.topics import job_topics
from fusion_data.errors import InputError, Interrupted
from fusion_data.files import check_out_dir
from fusion_data.ingest.recording import Recording, recording_name
from fusion_data.processes import sigterm_raises
from fusion_data.rig import Rig
from fusion_data.rig_check import camera_from_info, camera_info_problems
from fusion_data.rig_draft import first_message

__all__ = ["SKIP_REASONS", "BuildSummary", "Job", "JobResult", "build_dataset", "run_job"]


def build_dataset(entries: list[Entry], rig: Rig, cfg: BuildConfig, out: Path, *, resume: bool = False,
                  overwrite: bool = False, workers: int = 1, progress: bool = False,
                  say: Callable[[str], None] = lambda s: None) -> BuildSummary:
    """Build the dataset of ``entries`` into ``out``.

    Raises:
        InputError: an untagged recording (with a suggested subset), a missing
            or wrong topic, missing sidecars or label files, a file that
            cannot be written (named with the cause; the build resumes).
        EmptyBuild: every frame was skipped (the main reason and its fix; the
            folder is left empty). More than half skipped only warns.
        StateError: ``out`` is a file, holds something else (see ``resume`` /
            ``overwrite``), or another build is writing it.
        Interrupted: Ctrl-C or SIGTERM (says how many samples are kept).
    """
    t0 = time.perf_counter()
    out = check_out_dir(Path(out), "dataset folder")
    cfg = check_inputs(entries, rig, cfg)
    digest = fingerprint(cfg, rig, entries)
    if decide(out, digest, resume, overwrite) is Plan.COMPLETE:
        say(f"  {out}: already complete")
        return read_summary(out)
    with BuildLock(out), sigterm_raises():
        plan = decide(out, digest, resume, overwrite, locked=True)  # again: nobody else can change it now
        if plan is Plan.COMPLETE:
            return read_summary(out)
        prepare(out, plan, digest)
        jobs = plan_jobs(entries, workers)
        try:
            results = _run(jobs, rig, cfg, out, plan is Plan.RESUME, workers, progress, say)
            try:
                check_yield(results, entries, rig, cfg)
            except EmptyBuild:
                discard(out)  # nothing to keep: the same folder takes the next try without --overwrite
                raise
            return finish(out, entries, jobs, results, rig, cfg, digest, time.perf_counter() - t0)
        except KeyboardInterrupt as err:
            kept = sum(len(done_rows(part_path(out, job.key))) for job in jobs)
            raise Interrupted(f"build stopped: {kept} samples kept in {out}; run the same command with --resume "
                              "to continue") from err


def check_inputs(entries: list[Entry], rig: Rig, cfg: BuildConfig) -> BuildConfig:
    """Check everything a build reads, before anything is written; names entries, assigns splits.

    Returns the config with ``labels.source: auto`` and the scans per frame (``k``, from ``accumulate_ms`` at
    the rig's scan rate unless given) resolved.

    Raises:
        InputError: see :func:`build_dataset`.
    """
    if not entries:
        raise InputError("no recordings given")
    _name(entries)
    _check_tagged(entries, rig)
    cfg = _resolve_scans(entries, rig, _resolve_labels(entries, cfg))
    if cfg.labels.source == "dir":
        read_imported_labels(Path(cfg.labels.path or ""), rig.camera.width, rig.camera.height, cfg.classes)
    if cfg.splits.by == "recording":
        ratios = cfg.splits.ratios
        assign_splits(entries, (ratios[0], ratios[1], ratios[2]), cfg.splits.seed)
    else:
        warnings.warn("splitting by frame puts near-identical neighbouring frames of one flight into different "
                      "splits: test results will be optimistic", stacklevel=3)
        for e in entries:
            e.split = None
    for e in entries:  # every recording opens and has its topics before anything is written
        with Recording(e.paths, name=e.name) as rec:
            _check_camera_info(e, rec, rig, cfg)
            if e.rig is not None:
                fit_camera(e.rig.camera, rig.camera.width, rig.camera.height, cfg.camera_fit, f"{e.paths[0]}")
            job_topics(rec, e.rig or rig, cfg)
    return cfg


def _check_camera_info(entry: Entry, rec: Recording, rig: Rig, cfg: BuildConfig) -> None:
    """Compare the rig's camera with the recording's first CameraInfo (when both name one): a warning when they
    disagree by more than half a pixel, or, with ``intrinsics: camera_info``, the recording's own camera
    (its entry then carries a rig with that camera)."""
    own = entry.rig or rig
    topic = own.topics.camera_info
    if topic is None or topic not in rec.topics:
        return
    info = first_message(rec, topic)
    rectified = "rect" in own.topics.camera.lower()
    if cfg.intrinsics == "camera_info":
        entry.rig = own.model_copy(update={"camera": camera_from_info(info, rectified, f"{entry.paths[0]} {topic}")})
        return
    problems = camera_info_problems(own.camera, info, rectified)
    if problems:
        warnings.warn(f"{entry.paths[0]}: the rig {own.name!r} disagrees with the recording's CameraInfo {topic}: "
                      f"{'; '.join(problems)}; --intrinsics camera_info takes the recording's", stacklevel=4)


def _resolve_scans(entries: list[Entry], rig: Rig, cfg: BuildConfig) -> BuildConfig:
    """The config with its ``k`` when every recording's LiDAR gives the same (else each job takes its own from
    ``accumulate_ms``); a warning for each rig without a pose topic."""
    rigs = {id(r): r for r in (e.rig or rig for e in entries)}.values()
    for r in rigs:
        if r.topics.pose is None:
            warnings.warn(f"the rig {r.name!r} has no pose topic: the {cfg.scans(r.lidar)} scan(s) of each frame "
                          "are accumulated without motion compensation (identity poses), right only for a rig "
                          "that stands still", stacklevel=4)
    ks = {cfg.scans(r.lidar) for r in rigs}
    return cfg.model_copy(update={"k": ks.pop()}) if len(ks) == 1 else cfg


def _name(entries: list[Entry]) -> None:
    """Give unnamed entries their file's name; refuse two names that would share sample ids."""
    for e in entries:
        e.name = e.name or recording_name(e.paths[0])
    names = [e.name for e in entries]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise InputError(f"two recordings are called {sorted(dup)[0]!r}; give them distinct names in the manifest")
    seen: dict[str, str] = {}
    for name in names:  # names become sample ids: two names of one safe form would share files
        first = seen.setdefault(safe_name(name), name)
        if first != name:
            raise InputError(f"recordings {first!r} and {name!r} both give sample ids {safe_name(name)}_*; "
                             "give them distinct names in the manifest")


def _check_tagged(entries: list[Entry], rig: Rig) -> None:
    """Refuse recordings without a subset, suggesting one for each from its brightness."""
    untagged = [e for e in entries if e.subset is None]
    if not untagged:
        return
    lines = []
    for e in untagged:
        stats = brightness_stats([str(p) for p in e.paths], e.rig or rig)
        lines.append(f"{e.paths[0]}: mean grey {stats['mean']:.1f} (10-90 %: {stats['p10']:.0f}-"
                     f"{stats['p90']:.0f}) over {stats['frames']} frames, suggested subset {suggest_subset(stats)}")
    raise InputError(f"{len(untagged)} recording(s) have no subset (GL, LL, CD, GL-D); tag them in a manifest or "
                     "with --subset: " + "; ".join(lines))


def _resolve_labels(entries: list[Entry], cfg: BuildConfig) -> BuildConfig:
    """``labels.source: auto`` becomes ``truth`` when every recording has a sidecar (else an error)."""
    if cfg.labels.source != "auto":
        return cfg
    missing = [e.paths[0] for e in entries if not truth_path(Path(e.paths[0])).is_file()]
    if missing:
        raise InputError(f"{missing[0]}: no labels: it has no synthetic sidecar; give --labels DIR, "
                         "--auto-label TOPIC or --no-labels")
    return cfg.model_copy(update={"labels": cfg.labels.model_copy(update={"source": "truth"})})


def _run(jobs: list[Job], rig: Rig, cfg: BuildConfig, out: Path, resume: bool, workers: int, progress: bool,
         say: Callable[[str], None]) -> list[JobResult]:
    """Every job's result: finished ones (``resume``) from their markers, the others built now.

    Raises:
        InputError: labels were missing for some samples (the others are written; fix and resume).
    """
    finished = {job.key: r for job in jobs if resume and (r := _finished(out, job)) is not None}
    built = run_jobs([j for j in jobs if j.key not in finished], rig, cfg, out, workers, progress, say)
    results = {**finished, **{r.key: r for r in built}}
    ordered = [results[j.key] for j in jobs]
    problems = [p for r in ordered for p in r.label_problems]
    if problems:
        raise InputError(f"{len(problems)} label problem(s); the other samples are written, fix the labels and run "
                         "again with --resume: " + "; ".join(problems[:20]) + ("; ..." if len(problems) > 20 else ""))
    return ordered


def _finished(out: Path, job: Job) -> JobResult | None:
    """The result a finished job left (None: not finished, or a marker that cannot be read: build it again)."""
    try:
        return JobResult(**json.loads(done_path(out, job.key).read_text(encoding="utf-8")))
    except (OSError, ValueError, TypeError):
        return None
