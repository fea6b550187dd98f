"""The output folder of a build: a fresh build, a resumed one, one replaced (``--overwrite``), or a refusal.

A folder is the build's when it holds a finished dataset (``dataset.yaml``)
or a build in progress (``.build/state.json``, written before anything else).
The state records the build's fingerprint (a hash of the config, the rig and
the recordings), so ``--resume`` continues only the same build and finds a
finished one complete. Anything else in the folder is never touched: a
non-empty folder that is not a fusion dataset is refused, even with
``--overwrite``.

:func:`decide` only looks; :func:`prepare` makes the folder ready and runs
under the folder's :class:`~fusion_data.dataset.lock.BuildLock`.
"""

from __future__ import annotations

import enum
import hashlib
import json
import shutil
from pathlib import Path

import yaml

from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.lock import check_not_locked, lock_path
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.parts import BUILD_DIR, parts_dir
from fusion_data.errors import StateError
from fusion_data.files import atomic_write, fs_error
from fusion_data.rig import Rig

SAMPLE_DIRS = ("rgb", "xyz", "labels")
DATASET_FILES = ("samples.csv", "dataset.yaml", "build_report.json")


class Plan(enum.Enum):
    """What a build does with its output folder."""

    FRESH = "fresh"  # empty or missing: build from scratch
    RESUME = "resume"  # the same build, interrupted: continue it
    OVERWRITE = "overwrite"  # a dataset of ours: remove it, then build from scratch
    COMPLETE = "complete"  # the same build, finished: nothing to do


def fingerprint(cfg: BuildConfig, rig: Rig, entries: list[Entry]) -> str:
    """A hash of everything the dataset depends on: config, rig, and each recording's name, files, subset, split."""
    doc = {"config": cfg.model_dump(mode="json"), "rig": rig.model_dump(mode="json"),
           "recordings": [{"name": e.name, "paths": [str(Path(p).resolve()) for p in e.paths], "subset": e.subset,
                           "split": e.split, **({"rig": e.rig.model_dump(mode="json")} if e.rig else {})}
                          for e in entries]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _state_path(out: Path) -> Path:
    return out / BUILD_DIR / "state.json"


def _is_empty(out: Path) -> bool:
    """Nothing in ``out`` but (perhaps) a ``.build`` a build left before it recorded its state."""
    return not _state_path(out).exists() and all(p.name == BUILD_DIR for p in out.iterdir())


def decide(out: Path, fingerprint: str, resume: bool, overwrite: bool, locked: bool = False) -> Plan:
    """What to do with the folder ``out`` (or where it will be); only looks at it.

    ``locked``: this process holds the folder's lock (else a build that holds it is refused).

    Raises:
        StateError: another build holds ``out``, or ``out`` holds something
            else than this build (the message says which option would help).
    """
    if not locked:
        check_not_locked(out)
    try:
        if not out.exists() or _is_empty(out):
            return Plan.FRESH
    except OSError as err:
        raise fs_error(out, err, "cannot read the dataset folder") from err
    state, finished = _state_path(out), out / "dataset.yaml"
    if overwrite:
        if not (finished.is_file() or state.is_file()):
            raise StateError(f"{out}: not a fusion dataset; refusing to overwrite it (choose another --out)")
        return Plan.OVERWRITE
    if resume and state.is_file():
        if _recorded(state, "fingerprint") != fingerprint:
            raise StateError(f"{out}: holds a build of other recordings or settings; use --overwrite to replace "
                             "it, or another --out")
        return Plan.RESUME
    if resume and finished.is_file():
        if _recorded(finished, "fingerprint") != fingerprint:
            raise StateError(f"{out}: holds a finished build of other recordings or settings; use --overwrite "
                             "to replace it, or another --out")
        return Plan.COMPLETE
    raise StateError(f"{out}: already exists and is not empty; use --resume to continue a build, "
                     "--overwrite to replace it, or another --out")


def _recorded(path: Path, key: str) -> object:
    """A key of a JSON or YAML file the build wrote (None when unreadable)."""
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))  # JSON is YAML
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
    return doc.get(key) if isinstance(doc, dict) else None


def prepare(out: Path, plan: Plan, fingerprint: str) -> None:
    """Make ``out`` ready for ``plan`` (not COMPLETE): remove an old dataset, create the folders, drop the
    temporary files a killed build was writing, record the build's state.

    Raises:
        InputError: a file or folder cannot be created or removed (named with the cause).
    """
    try:
        if plan is not Plan.RESUME:
            _clear(out)
        for name in (*SAMPLE_DIRS, f"{BUILD_DIR}/parts"):
            (out / name).mkdir(parents=True, exist_ok=True)
        for folder in (out, *(out / name for name in SAMPLE_DIRS), out / BUILD_DIR, parts_dir(out)):
            for tmp in folder.glob(".*.tmp"):  # atomic_write's temporary names: never part of the dataset
                tmp.unlink()
        atomic_write(_state_path(out), json.dumps({"fingerprint": fingerprint}))
    except OSError as err:
        raise fs_error(out, err, "cannot prepare the dataset folder") from err


def discard(out: Path) -> None:
    """Remove the build in ``out`` (a build without samples: nothing to keep), leaving the folder empty.

    Raises:
        InputError: a file or folder cannot be removed (named with the cause).
    """
    try:
        _clear(out)
    except OSError as err:
        raise fs_error(out, err, "cannot clear the dataset folder") from err


def _clear(out: Path) -> None:
    """Remove a dataset and build state of ours from ``out`` (the lock file stays: it is held)."""
    for name in SAMPLE_DIRS:
        if (out / name).is_dir():
            shutil.rmtree(out / name)
    for name in DATASET_FILES:
        (out / name).unlink(missing_ok=True)
    build = out / BUILD_DIR
    if build.is_dir():
        for p in build.iterdir():
            if p == lock_path(out):
                continue
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()
