"""A build that wrote no samples, or skipped most frames: the main reason, and what to change.

A build never ends quietly with an empty dataset: when every frame was
skipped it fails with the commonest skip reason, its first example and the
fix (a 10 Hz LiDAR under k = 40 is told to use ``--k 4`` or
``--accumulate-ms 400``); when more than half the frames were skipped it
warns the same way and keeps the dataset.
"""

from __future__ import annotations

import warnings
from collections import Counter

from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.jobs import JobResult
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.skips import SKIP_REASONS
from fusion_data.errors import FusionError, InputError
from fusion_data.ingest.recording import Recording
from fusion_data.rig import Rig
from fusion_data.rig_draft import nice_rate, topic_rate

#: Reasons counted per LiDAR scan, not per camera frame.
SCAN_REASONS = ("lidar_decode", "duplicate_scan")
#: A rig's scan rate this far from the measured one is called wrong.
RATE_TOLERANCE = 0.1


class EmptyBuild(InputError):
    """Every frame of a build was skipped: no dataset was written."""


def check_yield(results: list[JobResult], entries: list[Entry], rig: Rig, cfg: BuildConfig) -> None:
    """Fail a build without samples; warn when more than half its frames were skipped.

    Raises:
        EmptyBuild: no sample (the message names the main reason and its fix).
    """
    samples, frames = sum(r.samples for r in results), sum(r.frames for r in results)
    skipped: Counter[str] = Counter()
    examples: dict[str, str] = {}
    for r in results:
        skipped.update({k: v for k, v in r.skipped.items() if k not in SCAN_REASONS})
        for k, v in r.examples.items():
            examples.setdefault(k, v)
    if samples and sum(skipped.values()) * 2 <= frames:
        return
    if not skipped:
        if samples:
            return
        raise EmptyBuild(f"no sample: the recordings hold no camera frames on {rig.topics.camera} that the build "
                         "could use" + _scan_problems(results))
    reason, n = skipped.most_common(1)[0]
    why = f"{n} of {frames} frames: {SKIP_REASONS.get(reason, reason)} (e.g. {examples.get(reason, '?')})"
    fix = advice(reason, entries, rig, cfg)
    if not samples:
        raise EmptyBuild(f"no sample written: {why}; {fix}" + _scan_problems(results))
    warnings.warn(f"{frames - samples} of {frames} frames skipped, most because {why}; {fix}", stacklevel=3)


def _scan_problems(results: list[JobResult]) -> str:
    """The scans that did not decode or repeated a stamp, when there were any."""
    bad = {k: sum(r.skipped.get(k, 0) for r in results) for k in SCAN_REASONS}
    parts = [f"{n} scans: {SKIP_REASONS[k]}" for k, n in bad.items() if n]
    return f" (also {', '.join(parts)})" if parts else ""


def advice(reason: str, entries: list[Entry], rig: Rig, cfg: BuildConfig) -> str:
    """What to change for frames skipped for ``reason``."""
    if reason == "few_scans":
        return _scan_advice(entries, rig, cfg)
    return {
        "no_pose": ("check topics.pose and time_offsets.pose_ns in the rig, or raise pose_tolerance_ms; a rig that "
                    "stands still can leave topics.pose out"),
        "no_target_pose": "check --auto-label's topic, labels.target_frame and time_offsets.pose_ns",
        "image_decode": "check the camera topic's encoding (fusion rig check RECORDING --rig RIG)",
        "image_size": ("the rig's camera is not the recording's: draft a rig from the recording with fusion rig "
                       "init RECORDING -o rig.yaml, or give each camera's rig in the manifest"),
        "duplicate_stamp": "the camera driver repeats stamps: check its clock",
        "no_truth": "the sidecar (NAME.truth.json) does not belong to this recording: synthesise it again",
        "no_label": "label the listed samples and run again with --resume",
    }.get(reason, "see build_report.json")


def _scan_advice(entries: list[Entry], rig: Rig, cfg: BuildConfig) -> str:
    """The LiDAR's measured rate and the k (or accumulation time) that fits it."""
    k = cfg.scans(rig.lidar)
    measured = _scan_rate(entries, rig)
    if measured is None:
        return f"lower --k (now {k}) or --accumulate-ms (now {cfg.accumulate_ms:g})"
    rate, total = measured
    fit = max(1, min(round(rate * cfg.accumulate_ms / 1000), total))
    said = rig.lidar.scan_rate_hz
    wrong_rate = abs(rate - said) > RATE_TOLERANCE * said
    line = f"the LiDAR runs at {rate:g} Hz" + (f" (the rig says {said:g} Hz)" if wrong_rate else "")
    if total < k:
        line += f" and the recording holds {total} scans"
    fix = f"use --k {fit} or --accumulate-ms {fit / rate * 1000:.0f}"
    if wrong_rate:
        fix += f", or set lidar.scan_rate_hz: {rate:g} in the rig"
    return f"{line}; {fix}"


def _scan_rate(entries: list[Entry], rig: Rig) -> tuple[float, int] | None:
    """Scans per second (from the scans' stamps, as ``fusion rig init`` measures it, rounded as a data sheet
    gives it) and scans in all of the first recording; None when it cannot be measured."""
    try:
        with Recording(entries[0].paths, name=entries[0].name) as rec:
            info = rec.topics.get(rig.topics.lidar)
            rate = topic_rate(rec, rig.topics.lidar) if info is not None else None
    except (FusionError, OSError):
        return None
    if info is None or rate is None:
        return None
    return nice_rate(rate), info.count
