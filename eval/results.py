"""The results of one evaluation as typed records, and their file (``results.json``, format version 2).

:class:`EvalResults` holds what ``fusion eval`` measured: the model's and the
dataset's identity, the thresholds, how the confidence intervals were drawn
(:class:`BootstrapRecord`, or none), the image counts per subset and one
:class:`RowResult` per row of Table III (with a :class:`ClassResult` per
class). ``to_json`` gives the document written to ``results.json`` (keys in
the order of the fields, ``format`` and ``format_version`` first);
``from_json`` validates a document read back, so a hand-edited or foreign
file is one error naming the key that is wrong. Version 1 (before the
intervals) is still read: it has no bootstrap and no interval.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fusion_data.config import format_validation_error
from fusion_data.errors import InputError
from fusion_data.files import atomic_write

RESULTS_FORMAT = "fusion-eval-results"
RESULTS_VERSION = 2
#: Every version this fusion reads (1: written before the confidence intervals).
READ_VERSIONS = (1, 2)

#: The metrics a Table III cell can show (fields of :class:`RowResult`).
Metric = Literal["map_darknet", "map_voc11", "map_coco", "map75_coco", "map_coco_50_95"]


class _Record(BaseModel):
    """A part of a results document: every key required, no unknown key, not changed after it is made."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


class ModelIdentity(_Record):
    """The evaluated model file and the metadata it was run with."""

    path: str
    name: str
    kind: str  # checkpoint, onnx or torchscript
    sha256: str
    modality: str
    channels: list[str]
    classes: list[str]
    imgsz: list[int]
    normalization: dict[str, Any]


class DatasetIdentity(_Record):
    """The evaluated dataset and split, with the build settings that label a Table III column."""

    path: str
    name: str
    fingerprint: str | None
    split: str
    method: str | None
    gamma: float | None
    kernel: int | None
    k: int | None
    classes: list[str]


class Thresholds(_Record):
    """The thresholds of the evaluation."""

    iou: float
    conf: float
    nms: float
    max_det: int
    coco_max_dets: int


class BootstrapRecord(_Record):
    """How the intervals of the rows were drawn: a percentile bootstrap over the test images
    (:mod:`fusion_eval.bootstrap`), each subset's images resampled within the subset."""

    replicates: Annotated[int, Field(gt=0)]
    level: Annotated[float, Field(gt=0, lt=1)]
    seed: int
    strata: Literal["subset"]

    def describe(self) -> str:
        """What a bracketed interval is, in one phrase (the line under a table)."""
        return (f"{100 * self.level:g} % bootstrap interval over the test images ({self.replicates} replicates, "
                f"seed {self.seed}, stratified by {self.strata})")


class ClassResult(_Record):
    """One class of one row: counts, the APs (``None`` without ground truth) and the final recall."""

    class_index: int = Field(alias="class")
    ground_truth: int
    detections: int
    true_positives: int
    ap_darknet: float | None
    ap_voc11: float | None
    ap_coco: float | None
    ap75_coco: float | None
    ap_coco_50_95: float | None
    recall: float | None


class RowResult(_Record):
    """One row of Table III: the mean APs over the classes, the interval of the headline one (``None`` when not
    drawn or without ground truth), the counts, the classes and the pooled subsets."""

    map_darknet: float | None
    ci_darknet: tuple[float, float] | None
    map_voc11: float | None
    map_coco: float | None
    map75_coco: float | None
    map_coco_50_95: float | None
    images: int
    ground_truth: int
    detections: int
    per_class: list[ClassResult]
    subsets: list[str]

    def metric(self, name: Metric) -> float | None:
        """The value of one metric (a Table III cell)."""
        return getattr(self, name)


class EvalResults(_Record):
    """Everything one evaluation measured."""

    model: ModelIdentity
    dataset: DatasetIdentity
    thresholds: Thresholds
    bootstrap: BootstrapRecord | None
    counts: dict[str, int]
    rows: dict[str, RowResult]
    seconds: float
    created: str

    def to_json(self) -> dict[str, Any]:
        """The ``results.json`` document."""
        return {"format": RESULTS_FORMAT, "format_version": RESULTS_VERSION,
                **self.model_dump(mode="json", by_alias=True)}

    @classmethod
    def from_json(cls, doc: Any, source: str) -> EvalResults:
        """A ``results.json`` document read back.

        Raises:
            InputError: not a fusion results document, a format version it does not read, or a key missing or
                wrong.
        """
        if not isinstance(doc, dict) or doc.get("format") != RESULTS_FORMAT:
            raise InputError(f"{source}: not a fusion results file (no '{RESULTS_FORMAT}' format field)")
        version = doc.get("format_version")
        if version not in READ_VERSIONS:
            raise InputError(f"{source}: results format version {version}, this fusion reads versions "
                             f"{' and '.join(map(str, READ_VERSIONS))}")
        body = {k: v for k, v in doc.items() if k not in ("format", "format_version")}
        if version == 1:
            body = _from_version_1(body)
        try:
            return cls.model_validate(body)
        except ValidationError as err:
            raise InputError(format_validation_error(err, cls, source)) from err


def _from_version_1(body: dict[str, Any]) -> dict[str, Any]:
    """A version-1 body in the current shape: no bootstrap was drawn, so no row has an interval (a malformed
    body is left for validation to name)."""
    body = {**body, "bootstrap": None}
    if isinstance(body.get("rows"), dict):
        body["rows"] = {name: {**row, "ci_darknet": None} if isinstance(row, dict) else row
                        for name, row in body["rows"].items()}
    return body


def write_results(path: Path, results: EvalResults) -> None:
    """``results`` as indented JSON, atomically."""
    atomic_write(path, json.dumps(results.to_json(), indent=1).encode())


def read_results(path: str | Path) -> EvalResults:
    """A results file (or the ``results.json`` in a folder).

    Raises:
        InputError: missing, not JSON, not a fusion results file, of another format version, or malformed.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise InputError(f"{path}: no such results file")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not JSON ({err})") from err
    return EvalResults.from_json(doc, str(path))
