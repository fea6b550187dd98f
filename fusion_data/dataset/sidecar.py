"""The ground-truth sidecar of a recording (``NAME.truth.json``): its file name, schema, reading and writing.

A sidecar lies next to its recording (``flight.bag`` / ``flight/`` /
``flight.mcap`` -> ``flight.truth.json``) and gives exact boxes of the
objects in every camera frame, so a dataset can be labelled without any
labelling tool. The synthetic world writes one for every recording; the
dataset build reads it (``labels.source: truth``).

Schema (JSON, version 1)::

    format          "fusion-synth-truth"
    version         1
    classes         class names (an object's ``class_id`` indexes this list)
    image_size      [width, height] of the camera
    box_convention  the text of BOX_CONVENTION
    ...             anything else describing the recording (scenario, seed, rig, ...)
    frames          one entry per camera frame, in time order:
        index       frame number in the recording
        stamp_ns    the image's header stamp (before any rig time offset)
        objects     one entry per object in front of the camera:
            class       its class name
            box         [x_min, y_min, x_max, y_max] of its visible part, or null when hidden
            box_full    the box of its whole projection (amodal)
            ...         more measurements (visible_fraction, lidar_points, distance_m, ...)

Boxes follow OpenCV's pixel convention (BOX_CONVENTION): integer coordinates
are pixel centres, the image spans -0.5 .. W - 0.5.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fusion_data.errors import InputError
from fusion_data.files import atomic_write, fs_error
from fusion_data.ingest.recording import recording_name

TRUTH_FORMAT = "fusion-synth-truth"
TRUTH_VERSION = 1
BOX_CONVENTION = (
    "[x_min, y_min, x_max, y_max] in pixels; integer coordinates are pixel centres "
    "(top-left pixel centre at 0,0), so the image spans -0.5..W-0.5"
)


def truth_path(recording: Path) -> Path:
    """The sidecar of a recording (``flight.bag``, ``.mcap``, ``.db3`` or a bag folder): ``flight.truth.json``."""
    return recording.with_name(recording_name(recording) + ".truth.json")


def write_truth(path: Path, header: dict[str, Any], frames: list[dict[str, Any]]) -> None:
    """Write a sidecar: ``header`` (format, version, classes, ...) and its ``frames``, atomically."""
    doc = dict(header)
    doc["frames"] = frames
    atomic_write(path, json.dumps(doc, indent=1))


def load_truth(path: str | Path) -> dict[str, Any]:
    """Read a sidecar, its frames checked against the schema.

    Raises:
        InputError: the file cannot be read, is not JSON, or a frame or object
            lacks what the schema requires (named by its position).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise fs_error(path, err, "cannot read the ground-truth sidecar") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not a ground-truth sidecar: invalid JSON ({err})") from err
    problem = _schema_problem(doc)
    if problem:
        raise InputError(f"{path}: not a valid ground-truth sidecar: {problem}")
    return doc


def _schema_problem(doc: object) -> str | None:
    """What in ``doc`` breaks the schema (the first problem found), or None."""
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        return "expected an object with a list 'frames'"
    for i, frame in enumerate(doc["frames"]):
        if not isinstance(frame, dict) or not isinstance(frame.get("stamp_ns"), int):
            return f"frames[{i}]: expected an object with an integer 'stamp_ns'"
        if not isinstance(frame.get("objects"), list):
            return f"frames[{i}]: expected a list 'objects'"
        for j, obj in enumerate(frame["objects"]):
            if not isinstance(obj, dict) or not isinstance(obj.get("class"), str):
                return f"frames[{i}].objects[{j}]: expected an object with a string 'class'"
            box = obj.get("box")
            if box is not None and not (isinstance(box, list) and len(box) == 4
                                        and all(isinstance(v, (int, float)) for v in box)):
                return f"frames[{i}].objects[{j}].box: expected four numbers or null, got {box!r}"
    return None
