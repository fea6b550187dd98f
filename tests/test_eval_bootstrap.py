"""The bootstrap intervals of Table III (fusion_eval.bootstrap) against independent computations, and the results
and table formats that carry them (version-1 results files still read, and print as before).

The references are fusion_train.metrics' own ``summary`` and ``mean_ap`` (themselves checked against a
brute-force darknet and pycocotools in test_train_metrics.py and test_metrics_references.py): a replicate that
draws image i w_i times must score as the image list in which image i is repeated w_i times.
"""

from __future__ import annotations

import numpy as np
import pytest
from fusion_eval.bootstrap import all_class_counts, resample_weights, row_intervals, weighted_map
from fusion_eval.evaluate import EvalSettings, format_rows, row_summaries
from fusion_eval.results import RESULTS_VERSION, BootstrapRecord, EvalResults
from fusion_eval.rows import rows_for
from fusion_eval.table import table, to_csv, to_latex, to_markdown
from fusion_train.metrics import match, mean_ap, summary

from fusion_data.errors import ConfigError, InputError

SUBSETS = ("GL", "LL", "CD", "GL-D")


def random_case(seed: int, images: int = 40, classes: int = 3, quality: float = 0.7):
    """Random scenes: per image 0-3 boxes of random classes (none in GL-D), detections near them (found with
    probability ``quality``, sometimes of the wrong class) and clutter; scores continuous, so no two are equal."""
    rng = np.random.default_rng(seed)
    subset_of = np.array([SUBSETS[i % len(SUBSETS)] for i in range(images)])
    dets, truths = [], []
    for s in subset_of:
        n = 0 if s == "GL-D" else int(rng.integers(0, 4))
        xy = rng.uniform(0, 200, (n, 2))
        truths.append(np.column_stack([rng.integers(0, classes, n), xy, xy + 20]).reshape(-1, 5))
        found = truths[-1][rng.random(n) < quality]
        near = np.column_stack([found[:, 1:] + rng.normal(0, 3, (len(found), 4)), rng.uniform(0.3, 1, len(found)),
                                np.where(rng.random(len(found)) < 0.9, found[:, 0], rng.integers(0, classes,
                                                                                                  len(found)))])
        k = int(rng.integers(0, 5))
        c = rng.uniform(0, 200, (k, 2))
        clutter = np.column_stack([c, c + 20, rng.uniform(0, 0.8, k), rng.integers(0, classes, k)])
        dets.append(np.concatenate([near, clutter]).reshape(-1, 6))
    return dets, truths, subset_of


def test_each_detection_of_a_curve_knows_its_image() -> None:
    dets, truths, _ = random_case(5)
    for c in range(3):
        curve = match(dets, truths, c)[0]
        assert sorted(zip(curve.image.tolist(), curve.scores.tolist(), strict=True)) == sorted(
            (i, float(s)) for i, d in enumerate(dets) for s in d[d[:, 5] == c, 4])


@pytest.mark.parametrize("table", [True, False, None])
def test_the_replicate_of_all_ones_is_the_point_estimate(table: bool | None) -> None:
    for seed in range(4):
        dets, truths, subset_of = random_case(seed)
        classes = all_class_counts(dets, truths, 3, table=table)
        for subsets in rows_for(set(subset_of.tolist())).values():
            mask = np.isin(subset_of, subsets)
            idx = np.nonzero(mask)[0]
            expected = summary([dets[i] for i in idx], [truths[i] for i in idx], 3)["map_darknet"]
            assert weighted_map(classes, mask[None, :].astype(float))[0] == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("table", [True, False])
def test_a_replicate_scores_as_its_images_repeated(table: bool) -> None:
    """Both ways of counting the false positives (the per-image table, the summed weights) score the same."""
    rng = np.random.default_rng(7)
    for seed in range(4):
        dets, truths, _ = random_case(seed, images=30)
        classes = all_class_counts(dets, truths, 3, table=table)
        for _ in range(5):
            w = rng.integers(0, 4, len(truths))
            repeated = [i for i in range(len(truths)) for _ in range(w[i])]
            reference, per_class = mean_ap([dets[i] for i in repeated], [truths[i] for i in repeated], 3)
            got = weighted_map(classes, w[None, :].astype(float))[0]
            if all(ap is None for ap in per_class):
                assert np.isnan(got)  # no ground truth drawn: the replicate is left out
            else:
                assert got == pytest.approx(reference, abs=1e-12)


def test_the_interval_is_seeded() -> None:
    dets, truths, subset_of = random_case(3)
    rows = rows_for(set(subset_of.tolist()))
    first = row_intervals(dets, truths, subset_of, rows, 3, replicates=200, seed=5)
    assert row_intervals(dets, truths, subset_of, rows, 3, replicates=200, seed=5) == first
    assert row_intervals(dets, truths, subset_of, rows, 3, replicates=200, seed=6) != first


def test_the_interval_holds_the_estimate_and_narrows_with_more_images() -> None:
    widths = []
    for images in (40, 400):
        dets, truths, subset_of = random_case(11, images=images, classes=1)
        rows = row_summaries(dets, truths, subset_of, 1, bootstrap=BootstrapRecord(
            replicates=300, level=0.95, seed=0, strata="subset"))
        for name in ("SUM", "GL-D+SUM"):
            low, high = rows[name].ci_darknet or (np.nan, np.nan)
            assert low <= rows[name].map_darknet <= high, (images, name)
        widths.append(np.subtract(*rows["SUM"].ci_darknet[::-1]))
    assert widths[1] < widths[0] / 2  # about 1 / sqrt(10)


def test_each_replicate_keeps_each_subsets_image_count() -> None:
    strata = np.array(["GL"] * 7 + ["CD"] * 3 + ["GL"] * 2 + ["GL-D"] * 5)
    w = resample_weights(strata, 500, 0)
    assert w.shape == (500, len(strata)) and (w >= 0).all() and (w == np.round(w)).all()
    for s in ("GL", "CD", "GL-D"):
        assert (w[:, strata == s].sum(axis=1) == (strata == s).sum()).all()
    assert w.std(axis=0).min() > 0  # every image is sometimes drawn and sometimes not


def test_a_row_without_ground_truth_has_no_interval_and_bad_settings_are_refused() -> None:
    dets, truths, subset_of = random_case(2, images=8)
    truths = [np.zeros((0, 5)) for _ in truths]
    assert row_intervals(dets, truths, subset_of, {"SUM": ("GL", "LL", "CD")}, 3, replicates=20) == {"SUM": None}
    with pytest.raises(ConfigError, match="0 replicates"):
        row_intervals(dets, truths, subset_of, {"SUM": ("GL",)}, 3, replicates=0)
    with pytest.raises(ConfigError, match="bootstrap -1"):
        EvalSettings(bootstrap=-1)
    assert EvalSettings(bootstrap=0).bootstrap_record() is None


# --- the results file and the tables ---------------------------------------------------------------------


def _results(modality: str, bootstrap: BootstrapRecord | None, seed: int = 1) -> EvalResults:
    """A results record of one evaluation of ``random_case(seed)``."""
    dets, truths, subset_of = random_case(seed)
    return EvalResults.model_validate({
        "model": {"path": "m.pt", "name": f"{modality}.pt", "kind": "checkpoint", "sha256": "0", "modality": modality,
                  "channels": [], "classes": ["a", "b", "c"], "imgsz": [64, 64], "normalization": {}},
        "dataset": {"path": "d", "name": "d", "fingerprint": None, "split": "test", "method": "reordered",
                    "gamma": 0.1, "kernel": 5, "k": 3, "classes": ["a", "b", "c"]},
        "thresholds": {"iou": 0.5, "conf": 0.005, "nms": 0.45, "max_det": 300, "coco_max_dets": 100},
        "bootstrap": bootstrap, "counts": {s: int((subset_of == s).sum()) for s in SUBSETS},
        "rows": row_summaries(dets, truths, subset_of, 3, bootstrap=bootstrap), "seconds": 1.0, "created": "now"})


def _version_1(results: EvalResults) -> dict:
    """The document a version-1 fusion wrote of ``results``."""
    doc = results.to_json()
    del doc["bootstrap"]
    for row in doc["rows"].values():
        del row["ci_darknet"]
    return {**doc, "format_version": 1}


BOOT = BootstrapRecord(replicates=100, level=0.95, seed=0, strata="subset")


def test_results_carry_the_intervals_and_version_1_still_reads() -> None:
    results = _results("rgb", BOOT)
    doc = results.to_json()
    assert doc["format_version"] == RESULTS_VERSION == 2 and doc["bootstrap"]["strata"] == "subset"
    assert EvalResults.from_json(doc, "x") == results
    old = EvalResults.from_json(_version_1(results), "old.json")
    assert old.bootstrap is None and all(r.ci_darknet is None for r in old.rows.values())
    assert old.rows["SUM"].map_darknet == results.rows["SUM"].map_darknet
    with pytest.raises(InputError, match="ci_darknet"):  # still strict: a version-2 row needs its interval
        EvalResults.from_json({**_version_1(results), "format_version": 2, "bootstrap": None}, "bad.json")
    with pytest.raises(InputError, match="format version 3, this fusion reads versions 1 and 2"):
        EvalResults.from_json({**doc, "format_version": 3}, "new.json")


def test_tables_show_the_intervals_beside_the_values() -> None:
    results = [_results("rgb", BOOT, 1), _results("fused", BOOT, 2)]
    parts = table(results)
    assert parts.intervals is not None
    low, high = results[1].rows["GL"].ci_darknet or (0.0, 0.0)
    cell = f"{100 * results[1].rows['GL'].map_darknet:.2f} [{100 * low:.2f}, {100 * high:.2f}]"
    md = to_markdown(*parts).splitlines()
    assert md[2].startswith("| GL | ") and md[2].endswith(f" | {cell} |")
    assert md[-1] == ("[low, high]: 95 % bootstrap interval over the test images (100 replicates, seed 0, "
                      "stratified by subset).")
    csv_text = to_csv(*parts).splitlines()
    assert csv_text[0] == ("test subset,vision-only,vision-only ci_low,vision-only ci_high,fused (smooth),"
                           "fused (smooth) ci_low,fused (smooth) ci_high")
    assert csv_text[1].split(",")[4:] == [parts.cells[0][1], f"{100 * low:.2f}", f"{100 * high:.2f}"]
    tex = to_latex(*parts)
    best = max(parts.cells[0], key=float)
    assert rf"\textbf{{{best}}} [" in tex and tex.startswith("% [low, high]: 95 % bootstrap")
    assert "[low, high]" in format_rows(results[1]) and f"| {cell} |" in format_rows(results[1])


def test_tables_without_intervals_print_as_before() -> None:
    plain = [_results("rgb", None, 1), EvalResults.from_json(_version_1(_results("fused", BOOT, 2)), "old")]
    parts = table(plain)
    assert parts.intervals is None and "[" not in to_markdown(*parts) and "ci_low" not in to_csv(*parts)
    assert to_csv(*parts).splitlines()[0] == "test subset,vision-only,fused (smooth)"
    assert "[" not in format_rows(plain[0])
    mixed = table([_results("rgb", None, 1), _results("fused", BOOT, 2)])
    assert mixed.intervals is not None and mixed.intervals.note.endswith("; none drawn for vision-only.")
    assert to_csv(*mixed).splitlines()[1].split(",")[2:4] == ["", ""]  # vision-only: empty bounds
    assert table([_results("fused", BOOT, 2)], "map_coco").intervals is None  # intervals are darknet's only
