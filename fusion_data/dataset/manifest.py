"""Which recordings go into a dataset, with their subset (GL, LL, CD, GL-D) and split.

A manifest is YAML (a list of entries, or ``recordings:`` holding one) or CSV
with a header; each entry has ``path`` (a file, a ROS2 bag folder, or several
files joined with ``;`` / a YAML list: one recording), ``subset``, and
optionally ``split``, ``notes``, ``name`` and ``rig`` (the recording's own
rig, a preset name or YAML, when its sensors are not the dataset's: its frames
are fitted to the dataset's image size). Relative paths are relative to the
manifest. Splits are by recording unless asked otherwise: the frames of one
recording never land in two splits, because neighbouring frames of one flight
are near copies and would leak the test set into training.
"""

from __future__ import annotations

import csv
import random
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from fusion_data.dataset.format import SPLITS
from fusion_data.errors import ConfigError, InputError
from fusion_data.files import fs_error
from fusion_data.rig import Rig, load_rig
from fusion_data.subsets import SUBSETS


@dataclass
class Entry:
    """One recording of the dataset."""

    paths: list[Path]
    subset: str | None = None
    split: str | None = None
    notes: str = ""
    name: str = field(default="")
    rig: Rig | None = None  # the recording's own rig (None: the dataset's)


def _entry(raw: object, base: Path, source: str, index: int) -> Entry:
    where = f"{source}: entry {index + 1}"
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a mapping such as 'path: a.bag, subset: GL', got {raw!r}")
    if None in raw:  # csv.DictReader puts the fields past the header under None
        raise ConfigError(f"{where}: more fields than the header ({', '.join(k for k in raw if k)}); quote values "
                          "that hold commas")
    unknown = set(raw) - {"path", "paths", "subset", "split", "notes", "name", "rig"}
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))} (path, subset, split, notes, name, "
                          "rig)")
    value = raw.get("path", raw.get("paths"))
    if value is None:
        raise ConfigError(f"{where}: no 'path'")
    items = value if isinstance(value, list) else [p for p in str(value).split(";") if p.strip()]
    if not items:
        raise ConfigError(f"{where}: empty 'path'")
    paths = [(base / str(p).strip()) if not Path(str(p).strip()).is_absolute() else Path(str(p).strip())
             for p in items]
    for p in paths:
        if not p.exists():
            raise InputError(f"{where}: recording {p} does not exist")
    subset = raw.get("subset") or None
    if subset is not None and subset not in SUBSETS:
        raise ConfigError(f"{where}: subset {subset!r} is not one of {', '.join(SUBSETS)}")
    split = raw.get("split") or None
    if split is not None and split not in SPLITS:
        raise ConfigError(f"{where}: split {split!r} is not one of {', '.join(SPLITS)}")
    return Entry(paths, subset, split, str(raw.get("notes") or ""), str(raw.get("name") or ""),
                 _rig(raw.get("rig"), base, where))


def _rig(value: object, base: Path, where: str) -> Rig | None:
    """An entry's own rig: a YAML path (relative to the manifest) or a preset name."""
    if value is None or value == "":
        return None
    text = str(value).strip()
    path = Path(text) if Path(text).is_absolute() else base / text
    try:
        return load_rig(path if path.is_file() else text)
    except ConfigError as err:
        raise ConfigError(f"{where}: rig: {err}") from err


def read_manifest(path: Path) -> list[Entry]:
    """Entries of a YAML or CSV manifest.

    Raises:
        InputError: the file or a recording it names is missing.
        ConfigError: an entry has an unknown key, subset or split.
    """
    if not path.is_file():
        raise InputError(f"{path}: no such manifest")
    base = path.parent
    try:
        rows = _csv_rows(path) if path.suffix.lower() == ".csv" else _yaml_rows(path)
    except OSError as err:
        raise fs_error(path, err, "cannot read the manifest") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a text file ({err})") from err
    return [_entry(r, base, str(path), i) for i, r in enumerate(rows)]


def _csv_rows(path: Path) -> list:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _yaml_rows(path: Path) -> list:
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: invalid YAML: {err}") from err
    rows = doc.get("recordings") if isinstance(doc, dict) else doc
    if not isinstance(rows, list):
        raise ConfigError(f"{path}: expected a list of recordings (or 'recordings:' holding one)")
    return rows


def assign_splits(entries: list[Entry], ratios: tuple[float, float, float], seed: int) -> None:
    """Give every entry without a split one, by recording, in proportion to ``ratios`` (train, val, test).

    Recordings are shuffled with ``seed`` and filled in turn so each split
    gets close to its share of recordings; with fewer recordings than splits
    the later splits stay empty.
    """
    free = [e for e in entries if e.split is None]
    order = sorted(range(len(free)), key=lambda i: free[i].name)
    random.Random(seed).shuffle(order)
    total = sum(ratios)
    counts = [0, 0, 0]
    for i in order:
        # the split furthest below its share
        need = [ratios[s] / total * (sum(counts) + 1) - counts[s] for s in range(3)]
        s = max(range(3), key=lambda j: (need[j], -j))
        counts[s] += 1
        free[i].split = SPLITS[s]
