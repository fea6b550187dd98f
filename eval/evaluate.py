"""``fusion eval``: a detector on a dataset split, AP per row of Table III, and the files that show it.

For one model file (checkpoint, ONNX or TorchScript) and one dataset split:
inference in batches with the model's own modality, normalisation and input
size (letterboxed as in training), the detections above ``conf`` kept with
their sigmas after NMS (at most :data:`MAX_DET` per image); then per row of Table III (GL, LL, CD, SUM,
GL-D+SUM; see :mod:`fusion_eval.rows`) and per class: darknet's AP
(all-point, the headline) with its bootstrap confidence interval over the
test images (:mod:`fusion_eval.bootstrap`), VOC 11-point AP, and COCO's
AP50, AP75 and AP50:95 (101 points), with the counts.

Written to the output folder, whole or not at all (staged beside it, then
moved over an earlier evaluation's files):

- ``results.json``: every number, thresholds, the bootstrap's settings,
  counts, the model's and the dataset's identity (format
  ``fusion-eval-results``, version 2);
- ``detections.coco.json`` (COCO results, with each detection's sigmas) and
  ``ground_truth.coco.json`` (COCO annotations of the same images), for
  other tools; boxes in COCO's pixel convention (left edge x = 0);
- ``pr/<row>.png``: precision-recall curves;
- ``examples/``: per subset the best and the worst images (fewest and most
  errors at score 0.25), with ground truth and detections drawn.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fusion_eval.bootstrap import LEVEL, REPLICATES, SEED, row_intervals
from fusion_eval.plots import annotate, pr_curve_png
from fusion_eval.results import (
    BootstrapRecord,
    DatasetIdentity,
    EvalResults,
    ModelIdentity,
    RowResult,
    Thresholds,
    write_results,
)
from fusion_eval.rows import rows_for
from fusion_eval.runner import Runner, load_runner
from fusion_eval.table import percent_cell
from fusion_train.data import DetectionDataset, load_raw
from fusion_train.metrics import all_point_ap, match, summary
from fusion_train.predict import predict
from fusion_train.predict import truths as read_truths

from fusion_data.dataset.format import write_png
from fusion_data.dataset.reader import Dataset, SampleRow
from fusion_data.errors import ConfigError, InputError
from fusion_data.files import atomic_write, check_out_dir, os_error_cause
from fusion_data.staging import staged_folder
from fusion_data.subsets import SUBSETS, Subset

EXAMPLE_THRESHOLD = 0.25
#: Detections kept per image after NMS, best first (darknet keeps all above the threshold; a cap bounds an
#: untrained model, which scores every anchor; 300 is three times COCO's 100 and far above any real scene).
MAX_DET = 300
COCO_MAX_DETS = 100


@dataclass
class EvalSettings:
    """Thresholds, selection and bootstrap (``bootstrap`` replicates, 0 for none; ``seed``) of one evaluation.

    Raises:
        ConfigError: a subset that is not one of the paper's, no subset, or a negative number of replicates.
    """

    split: str = "test"
    subsets: tuple[Subset, ...] = SUBSETS
    iou: float = 0.5
    conf: float = 0.005
    nms: float = 0.45
    batch: int = 8
    examples: int = 2
    bootstrap: int = REPLICATES
    seed: int = SEED

    def __post_init__(self) -> None:
        unknown = [s for s in self.subsets if s not in SUBSETS]
        if unknown or not self.subsets:
            raise ConfigError(f"subsets {','.join(self.subsets) or '(none)'}: choose from {', '.join(SUBSETS)}")
        if self.bootstrap < 0:
            raise ConfigError(f"bootstrap {self.bootstrap}: the number of replicates is 0 (none) or more")

    def bootstrap_record(self) -> BootstrapRecord | None:
        """The bootstrap these settings ask for (stratified by subset, at :data:`~fusion_eval.bootstrap.LEVEL`),
        or None for none."""
        if not self.bootstrap:
            return None
        return BootstrapRecord(replicates=self.bootstrap, level=LEVEL, seed=self.seed, strata="subset")


def check_compatible(runner: Runner, ds: Dataset) -> None:
    """A model whose channels the dataset lacks, or whose classes differ, is refused."""
    have = list(ds.meta.get("channels", []))
    missing = [c for c in runner.channels if c not in have]
    if missing:
        raise InputError(f"{runner.path}: a {runner.modality} model needs channels {','.join(runner.channels)}; "
                         f"{ds.root} has {','.join(have) or 'none'}")
    if list(runner.classes) != list(ds.classes):
        raise InputError(f"{runner.path}: classes {runner.classes} differ from {ds.root}'s {ds.classes}")


def dataset_identity(ds: Dataset, split: str) -> DatasetIdentity:
    """Path, fingerprint, split and the build settings that label a Table III column."""
    whole = ds.identity()
    return DatasetIdentity(split=split, **{key: whole[key] for key in (
        "path", "name", "fingerprint", "method", "gamma", "kernel", "k", "classes")})


def _select(ds: Dataset, settings: EvalSettings) -> list[SampleRow]:
    """The split's samples of the chosen subsets; none is an error that lists what the dataset has."""
    rows = ds.select(split=settings.split, subsets=list(settings.subsets))
    if not rows:
        have = sorted({(r.split, r.subset) for r in ds.rows})
        raise InputError(f"{ds.root}: no samples in split {settings.split!r} of subsets "
                         f"{','.join(settings.subsets)} (the dataset has: "
                         f"{', '.join(f'{sp}/{su}' for sp, su in have) or 'nothing'})")
    return rows


def evaluate(model: str | Path, dataset: str | Path, settings: EvalSettings, out: str | Path,
             device: str = "cpu", progress: bool = False, runner: Runner | None = None,
             say: Callable[[str], None] | None = None) -> EvalResults:
    """Evaluate one model file on a dataset split and write the results folder; returns the results.

    The folder is written whole or not at all: its files are staged beside it
    and replace an earlier evaluation's only once all are written
    (``results.json`` last).

    Raises:
        StateError: ``out`` is a file or cannot be written (checked before any work).
        InputError: unreadable model or dataset, an incompatible model, a split without samples, or
            the results cannot be written (a full disk; an earlier evaluation in ``out`` is kept).
    """
    t0 = time.perf_counter()
    out = check_out_dir(out, "evaluation folder")
    runner = runner or load_runner(model, device)
    ds = Dataset(dataset)
    check_compatible(runner, ds)
    rows = _select(ds, settings)
    data = DetectionDataset(ds, rows, runner.modality, runner.normalization, runner.imgsz, None)
    dets = [det for _, det in predict(runner.decoded, data, settings.batch, settings.conf, settings.nms,
                                      max_det=MAX_DET, progress=f"eval {runner.path.name}" if progress else None)]
    truths = [read_truths(data, i) for i in range(len(rows))]
    subset_of = np.array([r.subset for r in rows])
    bootstrap = settings.bootstrap_record()
    results = EvalResults(
        model=ModelIdentity.model_validate(runner.identity()), dataset=dataset_identity(ds, settings.split),
        thresholds=Thresholds(iou=settings.iou, conf=settings.conf, nms=settings.nms, max_det=MAX_DET,
                              coco_max_dets=COCO_MAX_DETS),
        bootstrap=bootstrap, counts={s: int((subset_of == s).sum()) for s in sorted(set(subset_of.tolist()))},
        rows=row_summaries(dets, truths, subset_of, len(ds.classes), settings.iou, bootstrap),
        seconds=time.perf_counter() - t0, created=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    try:
        with staged_folder(out, last="results.json") as stage:
            _write_pr_curves(stage / "pr", runner, ds, dets, truths, subset_of, settings.iou)
            _write_coco(stage, ds, rows, dets, truths)
            _write_examples(stage / "examples", ds, data, dets, truths, subset_of, settings.examples)
            write_results(stage / "results.json", results)
    except OSError as err:
        raise InputError(f"{out}: cannot write the evaluation: {os_error_cause(err)}") from err
    if say is not None:
        say(format_rows(results))
    return results


def row_summaries(dets: list[np.ndarray], truths: list[np.ndarray], subset_of: np.ndarray, n_classes: int,
                  iou: float = 0.5, bootstrap: BootstrapRecord | None = None) -> dict[str, RowResult]:
    """Every Table III row computable from the subsets present: the metrics summary of its pooled images, and
    with ``bootstrap`` the interval of its darknet mAP (one draw of images shared by all rows).

    Args:
        dets: per image, (N, >= 6) detections ``x0, y0, x1, y1, score, class, ...``.
        truths: per image, (M, 5) ground truth.
        subset_of: per image, its subset (GL, LL, CD or GL-D).
    """
    rows = rows_for(set(np.asarray(subset_of).tolist()))
    intervals = (row_intervals(dets, truths, subset_of, rows, n_classes, iou, bootstrap.replicates, bootstrap.seed,
                               bootstrap.level) if bootstrap is not None else {})
    out = {}
    for name, subsets in rows.items():
        idx = np.nonzero(np.isin(subset_of, subsets))[0]
        s = summary([dets[i][:, :6] for i in idx], [truths[i] for i in idx], n_classes, iou)
        out[name] = RowResult.model_validate({**s, "ci_darknet": intervals.get(name), "subsets": list(subsets)})
    return out


def format_rows(results: EvalResults) -> str:
    """The rows of one evaluation as a small Markdown table (AP in percent; the darknet AP's interval in
    brackets, said under the table, when drawn)."""
    iou = results.thresholds.iou
    title = (f"{results.model.name} ({results.model.modality}) on {results.dataset.name} "
             f"{results.dataset.split}, IoU {iou:g}")
    header = (f"| row | images | targets | detections | AP{100 * iou:g} darknet | AP{100 * iou:g} COCO | "
              "AP50:95 COCO |")
    lines = [title, header, "|---|---|---|---|---|---|---|"]
    for name, r in results.rows.items():
        lines.append(f"| {name} | {r.images} | {r.ground_truth} | {r.detections} "
                     f"| {percent_cell(r.map_darknet, r.ci_darknet)} | {percent_cell(r.map_coco)} "
                     f"| {percent_cell(r.map_coco_50_95)} |")
    if results.bootstrap is not None:
        lines += ["", f"AP{100 * iou:g} darknet [low, high]: {results.bootstrap.describe()}."]
    return "\n".join(lines)


def _write_pr_curves(folder: Path, runner: Runner, ds: Dataset, dets: list[np.ndarray], truths: list[np.ndarray],
                     subset_of: np.ndarray, iou: float) -> None:
    """``folder/<row>.png``: per row of Table III, precision over recall of each class."""
    folder.mkdir()
    for name, subsets in rows_for(set(subset_of.tolist())).items():
        idx = np.nonzero(np.isin(subset_of, subsets))[0]
        d = [dets[i][:, :6] for i in idx]
        g = [truths[i] for i in idx]
        curves = []
        for c in range(len(ds.classes)):
            curve = match(d, g, c, (iou,))[0]
            rec, prec = curve.recall_precision() if curve.n_truth else (np.zeros(0), np.zeros(0))
            ap = all_point_ap(rec, prec) if curve.n_truth and len(rec) else (0.0 if curve.n_truth else None)
            curves.append((ds.classes[c], rec, prec, ap))
        pr_curve_png(folder / f"{name}.png", curves, f"{runner.path.name}: {name} (IoU {iou:g})")


def _write_coco(out: Path, ds: Dataset, rows: list[SampleRow], dets: list[np.ndarray],
                truths: list[np.ndarray]) -> None:
    """COCO annotations of the evaluated images and COCO results of the detections (with their sigmas)."""
    images = [{"id": i + 1, "file_name": r.rgb, "sample_id": r.id, "subset": r.subset, "width": ds.width,
               "height": ds.height} for i, r in enumerate(rows)]
    categories = [{"id": c + 1, "name": n} for c, n in enumerate(ds.classes)]
    anns, k = [], 1
    for i, g in enumerate(truths):
        for c, x0, y0, x1, y1 in g:
            anns.append({"id": k, "image_id": i + 1, "category_id": int(c) + 1, "bbox": [x0, y0, x1 - x0, y1 - y0],
                         "area": (x1 - x0) * (y1 - y0), "iscrowd": 0})
            k += 1
    atomic_write(out / "ground_truth.coco.json",
                 json.dumps({"images": images, "annotations": anns, "categories": categories}).encode())
    res = [{"image_id": i + 1, "category_id": int(c) + 1, "bbox": [x0, y0, x1 - x0, y1 - y0], "score": s,
            "sigmas": [sx, sy, sw, sh]}
           for i, d in enumerate(dets) for x0, y0, x1, y1, s, c, sx, sy, sw, sh in d.tolist()]
    atomic_write(out / "detections.coco.json", json.dumps(res).encode())


def _errors(det: np.ndarray, truth: np.ndarray) -> int:
    """Missed boxes plus false detections at the example threshold (IoU 0.5, same class)."""
    d = det[det[:, 4] >= EXAMPLE_THRESHOLD]
    if not len(truth):
        return len(d)
    if not len(d):
        return len(truth)
    dets = [np.column_stack([d[:, :5], d[:, 5]])]
    tp = sum(int(match(dets, [truth], c, (0.5,))[0].tp.sum()) for c in np.unique(truth[:, 0]).astype(int))
    return (len(truth) - tp) + (len(d) - tp)


def _write_examples(folder: Path, ds: Dataset, data: DetectionDataset, dets: list[np.ndarray],
                    truths: list[np.ndarray], subset_of: np.ndarray, n: int) -> None:
    """Per subset the ``n`` images with the fewest and the ``n`` with the most errors, annotated."""
    folder.mkdir()
    for subset in sorted(set(subset_of.tolist())):
        idx = np.nonzero(subset_of == subset)[0]
        errors = {int(i): _errors(dets[i], truths[i]) for i in idx}
        order = sorted(errors, key=lambda i: errors[i])  # stable: ties keep the dataset's order
        picks = [("best", i) for i in order[:n]] + [("worst", i) for i in order[::-1][:n] if i not in order[:n]]
        for kind, i in picks:
            bgr, _, _ = load_raw(ds, data.rows[i])
            caption = f"{subset} {kind}: {data.rows[i].id} ({errors[i]} errors at score 0.25)"
            img = annotate(bgr, truths[i], dets[i], ds.classes, EXAMPLE_THRESHOLD, caption)
            write_png(folder / f"{subset}_{kind}_{data.rows[i].id}.png", img)
