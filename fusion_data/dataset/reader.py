"""Reading an RGBXYZ dataset (format version 1) back: metadata, sample rows, images, XYZ and boxes.

A damaged dataset is an :class:`~fusion_data.errors.InputError` naming the
file and what is wrong with it (missing, not UTF-8, invalid YAML or CSV,
truncated PNG, a wrong kind of image), never a crash deep in a decoder.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from fusion_data.dataset.format import FORMAT_VERSION, SAMPLE_COLUMNS, SampleRow, decode_xyz, read_png
from fusion_data.dataset.labels import Box, parse_yolo
from fusion_data.errors import InputError
from fusion_data.files import fs_error


def read_text(path: Path, what: str) -> str:
    """A UTF-8 text file of the dataset.

    Raises:
        InputError: ``path`` is missing, unreadable or not UTF-8 (named as ``what``).
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError as err:
        raise InputError(f"{path}: no such {what}") from err
    except OSError as err:
        raise fs_error(path, err, f"cannot read the {what}") from err
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        bad = data[err.start:err.start + 1]
        raise InputError(f"{path}: the {what} is not UTF-8 text (byte {err.start} is {bad!r})") from err


@dataclass
class Sample:
    """A loaded sample: BGR image, XYZ (metres) and its valid mask, boxes in pixels."""

    row: SampleRow
    bgr: np.ndarray
    xyz: np.ndarray
    valid: np.ndarray
    boxes: list[Box]


class Dataset:
    """An RGBXYZ dataset folder.

    Raises:
        InputError: the folder is not a dataset, of another format version, or
            its samples.csv names files outside the folder.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        meta = self.root / "dataset.yaml"
        if not meta.is_file():
            raise InputError(f"{self.root}: not a dataset (no dataset.yaml)")
        try:
            self.meta = yaml.safe_load(read_text(meta, "dataset metadata file"))
        except yaml.YAMLError as err:
            raise InputError(f"{meta}: invalid YAML: {str(err).splitlines()[0]}") from err
        if not isinstance(self.meta, dict):
            raise InputError(f"{meta}: expected a mapping of dataset metadata, got {type(self.meta).__name__}")
        if self.meta.get("format_version") != FORMAT_VERSION:
            raise InputError(f"{meta}: format version {self.meta.get('format_version')}, this reader reads "
                             f"{FORMAT_VERSION}")
        try:
            self.classes: list[str] = [str(c) for c in self.meta["classes"]]
            self.width, self.height = (int(v) for v in self.meta["image_size"])
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"{meta}: 'classes' and 'image_size' (width, height) are required ({err})") from err
        self.rows = self._read_rows()

    def _read_rows(self) -> list[SampleRow]:
        path = self.root / "samples.csv"
        if not path.is_file():
            raise InputError(f"{self.root}: no samples.csv")
        reader = csv.DictReader(io.StringIO(read_text(path, "sample list"), newline=""))
        if tuple(reader.fieldnames or ()) != SAMPLE_COLUMNS:
            raise InputError(f"{path}: columns {reader.fieldnames}, expected {list(SAMPLE_COLUMNS)}")
        root = self.root.resolve()
        try:
            return [self._row(r, f"{path}:{i}", root) for i, r in enumerate(reader, 2)]
        except csv.Error as err:
            raise InputError(f"{path}: not a valid CSV file ({err})") from err

    def _row(self, r: dict[str, str], where: str, root: Path) -> SampleRow:
        """One line of samples.csv; its paths must stay inside the (resolved) dataset folder ``root``."""
        if None in r.values() or None in r:
            raise InputError(f"{where}: {len(SAMPLE_COLUMNS)} fields expected")
        for key in ("rgb", "xyz", "label"):
            p = (self.root / r[key]).resolve()
            if Path(r[key]).is_absolute() or root not in p.parents:
                raise InputError(f"{where}: {key} path {r[key]!r} leaves the dataset folder")
        try:
            return SampleRow(r["id"], r["split"], r["subset"], r["source"], int(r["stamp_ns"]), int(r["n_points"]),
                             int(r["xyz_pixels"]), int(r["n_boxes"]), r["rgb"], r["xyz"], r["label"])
        except ValueError as err:
            raise InputError(f"{where}: a value that is not an integer ({err})") from err

    def identity(self) -> dict[str, Any]:
        """What outputs made from this dataset record of it (checkpoints, results): where it is, which
        build it holds (the fingerprint), its classes, channels and image size, and the build settings."""
        build = self.meta.get("build", {}) or {}
        return {"path": str(self.root.resolve()), "name": self.root.name, "fingerprint": self.meta.get("fingerprint"),
                "classes": self.classes, "channels": list(self.meta.get("channels", [])),
                "image_size": [self.width, self.height],
                **{key: build.get(key) for key in ("method", "gamma", "kernel", "k")}}

    def __len__(self) -> int:
        return len(self.rows)

    def select(self, split: str | None = None, subsets: list[str] | None = None) -> list[SampleRow]:
        """Rows of a split and/or subsets."""
        return [r for r in self.rows
                if (split is None or r.split == split) and (subsets is None or r.subset in subsets)]

    def boxes(self, row: SampleRow) -> list[Box]:
        """The row's labelled boxes (pixels).

        Raises:
            InputError: the label file is missing, not UTF-8, or holds a malformed line.
        """
        path = self.root / row.label
        boxes, problems = parse_yolo(read_text(path, "label file"), self.width, self.height, len(self.classes),
                                     str(path))
        if problems:
            raise InputError("; ".join(problems))
        return boxes

    def read_images(self, row: SampleRow) -> tuple[np.ndarray, np.ndarray]:
        """The sample's BGR image and its XYZ PNG as stored (uint16, OpenCV's Z, Y, X channel order).

        Raises:
            InputError: an image is missing, truncated or damaged, or the XYZ file is no 16-bit 3-channel PNG.
        """
        return read_png(self.root / row.rgb, cv2.IMREAD_COLOR), self.read_xyz(row)

    def read_xyz(self, row: SampleRow) -> np.ndarray:
        """The sample's XYZ PNG as stored (uint16, OpenCV's Z, Y, X channel order), without its image.

        Raises:
            InputError: the file is missing, truncated or damaged, or no 16-bit 3-channel PNG.
        """
        png = read_png(self.root / row.xyz, cv2.IMREAD_UNCHANGED)
        if png.dtype != np.uint16 or png.ndim != 3 or png.shape[2] != 3:
            raise InputError(f"{self.root / row.xyz}: expected a 16-bit 3-channel XYZ PNG, got {png.dtype} of "
                             f"shape {png.shape}")
        return png

    def load(self, row: SampleRow) -> Sample:
        """Images and boxes of one sample."""
        bgr, png = self.read_images(row)
        xyz, valid = decode_xyz(png)
        return Sample(row, bgr, xyz, valid, self.boxes(row))
