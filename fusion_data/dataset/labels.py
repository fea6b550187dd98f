"""Labels: YOLO text files, COCO JSON import, and boxes in pixel coordinates.

Boxes inside the project are ``[x_min, y_min, x_max, y_max]`` in pixels with
pixel centres at integer coordinates (the image spans -0.5 .. W - 0.5). On
disk they are YOLO lines ``class cx cy w h`` normalised by the image size
(the image spans 0 .. 1). COCO's ``bbox`` is ``[x, y, w, h]`` with the image
spanning 0 .. W.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusion_data.errors import InputError
from fusion_data.files import fs_error, os_error_cause


@dataclass(frozen=True)
class Box:
    """One labelled box: class index and pixel box (OpenCV convention)."""

    cls: int
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def width(self) -> float:
        return self.x1 - self.x0

    @property
    def height(self) -> float:
        return self.y1 - self.y0


def to_yolo_lines(boxes: list[Box], width: int, height: int) -> str:
    """The YOLO text of a sample (empty for a negative)."""
    lines = []
    for b in boxes:
        cx = ((b.x0 + b.x1) / 2 + 0.5) / width
        cy = ((b.y0 + b.y1) / 2 + 0.5) / height
        lines.append(f"{b.cls} {cx:.6f} {cy:.6f} {b.width / width:.6f} {b.height / height:.6f}")
    return "".join(line + "\n" for line in lines)


def parse_yolo(text: str, width: int, height: int, n_classes: int, source: str) -> tuple[list[Box], list[str]]:
    """Boxes of a YOLO label text, and a list of problems (line by line; boxes with problems are left out)."""
    boxes, problems = [], []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 5:
            problems.append(f"{source}:{i}: expected 5 values 'class cx cy w h', got {len(parts)}")
            continue
        try:
            cls = int(parts[0])
            cx, cy, w, h = (float(v) for v in parts[1:])
        except ValueError:
            problems.append(f"{source}:{i}: not numbers: {line.strip()!r}")
            continue
        if not 0 <= cls < n_classes:
            problems.append(f"{source}:{i}: class id {cls} outside 0..{n_classes - 1}")
            continue
        if not np.isfinite([cx, cy, w, h]).all():
            problems.append(f"{source}:{i}: values must be finite, got {line.strip()!r}")
            continue
        if not (w > 0 and h > 0):
            problems.append(f"{source}:{i}: width and height must be positive numbers")
            continue
        eps = 1e-4
        if cx - w / 2 < -eps or cy - h / 2 < -eps or cx + w / 2 > 1 + eps or cy + h / 2 > 1 + eps:
            problems.append(f"{source}:{i}: box ({cx:g}, {cy:g}, {w:g}, {h:g}) leaves the image (0..1)")
            continue
        x0 = (cx - w / 2) * width - 0.5
        y0 = (cy - h / 2) * height - 0.5
        boxes.append(Box(cls, x0, y0, x0 + w * width, y0 + h * height))
    return boxes, problems


def _classes_hint(problems: list[str]) -> str:
    """Where the dataset's classes are set, when a problem is a class outside them."""
    if any("class id" in p or "dataset classes" in p for p in problems):
        return ("; the dataset's classes are set with --classes NAME,NAME (or `classes:` in the build config), "
                "in the order of the class ids")
    return ""


def read_label_dir(folder: Path, ids: list[str], width: int, height: int, n_classes: int) -> dict[str, list[Box]]:
    """YOLO files ``<id>.txt`` of a labelling tool for the given sample ids.

    Raises:
        InputError: listing every problem (missing files, bad lines) at once.
    """
    if not folder.is_dir():
        raise InputError(f"{folder}: no such label folder")
    out, problems = {}, []
    for sid in ids:
        f = folder / f"{sid}.txt"
        if not f.is_file():
            problems.append(f"{f}: missing (every sample needs a label file; an empty file is a negative)")
            continue
        try:
            text = f.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            problems.append(f"{f}: not a text file (YOLO lines 'class cx cy w h')")
            continue
        except OSError as err:
            problems.append(f"{f}: cannot read: {os_error_cause(err)}")
            continue
        boxes, bad = parse_yolo(text, width, height, n_classes, str(f))
        problems += bad
        out[sid] = boxes
    if problems:
        raise InputError(f"{folder}: {len(problems)} label problem(s): " + "; ".join(problems[:20])
                         + ("; ..." if len(problems) > 20 else "") + _classes_hint(problems))
    return out


def read_coco(path: Path, ids: list[str] | None, width: int, height: int,
              classes: list[str]) -> dict[str, list[Box]]:
    """COCO JSON of a labelling tool: images named ``<id>.png`` (any folder), categories by name.

    Args:
        ids: the sample ids that need labels (each must have an image entry);
            None: every image of the file.

    Raises:
        InputError: listing every problem at once.
    """
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise InputError(f"{path}: no such COCO file") from err
    except OSError as err:
        raise fs_error(path, err, "cannot read the COCO file") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not valid JSON: {err}") from err
    if not isinstance(doc, dict) or not all(isinstance(doc.get(k, []), list)
                                            for k in ("images", "categories", "annotations")):
        raise InputError(f"{path}: not a COCO file (expected an object with lists 'images', 'categories', "
                         "'annotations')")
    try:
        return _coco_boxes(path, doc, ids, width, height, classes)
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise InputError(f"{path}: malformed COCO entry ({type(err).__name__}: {err})") from err


def _coco_boxes(path: Path, doc: dict, ids: list[str] | None, width: int, height: int,
                classes: list[str]) -> dict[str, list[Box]]:
    problems = []
    cat: dict[object, int] = {}
    foreign: dict[object, str] = {}  # categories of other names: a problem only where an annotation uses one
    for c in doc.get("categories", []):
        if c.get("name") in classes:
            cat[c.get("id")] = classes.index(c["name"])
        else:
            foreign[c.get("id")] = str(c.get("name"))
    images = {im["id"]: Path(im["file_name"]).stem for im in doc.get("images", [])}
    if ids is None:
        ids = list(images.values())
    wanted = set(ids)
    out: dict[str, list[Box]] = {sid: [] for sid in images.values() if sid in wanted}
    for sid in ids:
        if sid not in out:
            problems.append(f"{path}: no image entry for sample {sid}")
    for ann in doc.get("annotations", []):
        image = images.get(ann.get("image_id"))
        if image is None or image not in out:
            continue
        sid = image
        cid = ann.get("category_id")
        if cid not in cat:
            what = (f"category {foreign[cid]!r} is not one of the dataset classes {classes}" if cid in foreign
                    else f"category_id {cid} is not in the file's categories")
            problems.append(f"{path}: annotation {ann.get('id')} of {sid}: {what}")
            continue
        x, y, w, h = (float(v) for v in ann["bbox"])
        if w <= 0 or h <= 0 or x < -1e-3 or y < -1e-3 or x + w > width + 1e-3 or y + h > height + 1e-3:
            problems.append(f"{path}: annotation {ann.get('id')} of {sid}: bbox {ann['bbox']} leaves the "
                            f"{width}x{height} image")
            continue
        out[sid].append(Box(cat[ann["category_id"]], x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5))
    if problems:
        raise InputError(f"{path}: {len(problems)} label problem(s): " + "; ".join(problems[:20])
                         + ("; ..." if len(problems) > 20 else "") + _classes_hint(problems))
    return out


def clip_box(box: np.ndarray, width: int, height: int) -> np.ndarray:
    """A pixel box clipped to the image (-0.5 .. size - 0.5)."""
    return np.clip(box, -0.5, [width - 0.5, height - 0.5, width - 0.5, height - 0.5])
