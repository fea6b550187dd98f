"""fusion eval and fusion table: Table III rows, exported models scored as their checkpoint, files, bad input."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from fusion_eval.compare import unique_names
from fusion_eval.evaluate import EvalSettings, evaluate, row_summaries
from fusion_eval.results import EvalResults, read_results
from fusion_eval.table import column_label, table, to_csv, to_latex, to_markdown
from fusion_train.export import export

from fusion_data.errors import ConfigError, InputError

pytest.importorskip("onnxruntime")


def _box(x, y, s=10.0):
    return [x, y, x + s, y + s]


def _det(x, y, score, cls=0):
    return [*_box(x, y), score, cls, 0.1, 0.1, 0.1, 0.1]


# --- the rows of Table III, by hand --------------------------------------------------------------------------


def _hand_case():
    """One image per subset; GL and LL detected perfectly, CD with one false positive ranked first,
    GL-D (no target) with one confident false positive."""
    truths = [np.array([[0, *_box(0, 0)]]), np.array([[0, *_box(50, 50)]]), np.array([[0, *_box(20, 20)]]),
              np.zeros((0, 5))]
    dets = [np.array([_det(0, 0, 0.9)]), np.array([_det(50, 50, 0.8)]),
            np.array([_det(80, 80, 0.7), _det(20, 20, 0.6)]), np.array([_det(5, 5, 0.95)])]
    return dets, truths, np.array(["GL", "LL", "CD", "GL-D"])


def test_each_row_pools_its_subsets() -> None:
    dets, truths, subsets = _hand_case()
    rows = row_summaries(dets, truths, subsets, 1)
    assert list(rows) == ["GL", "LL", "CD", "SUM", "GL-D+SUM"]
    assert rows["GL"].map_darknet == 1.0 and rows["LL"].map_darknet == 1.0
    # CD: FP (0.7) then TP (0.6): precision 1/2 at recall 1
    assert rows["CD"].map_darknet == pytest.approx(0.5)
    # SUM pools: TP 0.9, TP 0.8, FP 0.7, TP 0.6 -> recall 1/3, 2/3 at precision 1, recall 1 at 3/4
    assert rows["SUM"].map_darknet == pytest.approx(2 / 3 + 1 / 3 * 3 / 4)
    assert rows["SUM"].map_darknet != pytest.approx(np.mean([1.0, 1.0, 0.5]))  # not the mean of the rows
    # GL-D adds only a false positive, ranked first: precisions 0, 1/2, 2/3, 2/4, 3/5 at recalls 0, 1/3, 2/3,
    # 2/3, 1; their envelope is 2/3, 2/3, 3/5 over the three recall steps
    assert rows["GL-D+SUM"].map_darknet == pytest.approx(1 / 3 * 2 / 3 + 1 / 3 * 2 / 3 + 1 / 3 * 3 / 5)
    assert rows["GL-D+SUM"].map_darknet < rows["SUM"].map_darknet
    assert rows["GL-D+SUM"].subsets == ["GL", "LL", "CD", "GL-D"]


def test_gl_d_false_positives_lower_only_the_last_row() -> None:
    dets, truths, subsets = _hand_case()
    clean = [d if s != "GL-D" else np.zeros((0, 10)) for d, s in zip(dets, subsets, strict=True)]
    with_fp, without = row_summaries(dets, truths, subsets, 1), row_summaries(clean, truths, subsets, 1)
    for row in ("GL", "LL", "CD", "SUM"):
        assert with_fp[row].map_darknet == without[row].map_darknet
    assert without["GL-D+SUM"].map_darknet == without["SUM"].map_darknet
    assert with_fp["GL-D+SUM"].map_darknet < without["GL-D+SUM"].map_darknet


def test_rows_of_the_subsets_present_only() -> None:
    dets, truths, subsets = _hand_case()
    rows = row_summaries(dets[:1], truths[:1], subsets[:1], 1)
    assert list(rows) == ["GL"]  # no SUM of GL alone under the pooled row's name
    rows = row_summaries(dets[:3], truths[:3], subsets[:3], 1)
    assert list(rows) == ["GL", "LL", "CD", "SUM"]


def test_unique_folder_names_of_several_models() -> None:
    paths = [Path("runs/a/best.pt"), Path("runs/b/best.pt"), Path("m.onnx"), Path("x/c/last.pt"), Path("y/c/last.pt")]
    assert unique_names(paths) == ["a-best.pt", "b-best.pt", "m.onnx", "c-last.pt-1", "c-last.pt-2"]


def test_settings_refuse_unknown_subsets() -> None:
    assert EvalSettings().subsets == ("GL", "LL", "CD", "GL-D")
    with pytest.raises(ConfigError, match="subsets GL,XX: choose from GL, LL, CD, GL-D"):
        EvalSettings(subsets=("GL", "XX"))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="subsets"):
        EvalSettings(subsets=())


# --- a trained model, its exports, the files ----------------------------------------------------------------


@pytest.fixture(scope="module")
def exported(overfit_run: tuple[Path, float], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    run, _ = overfit_run
    folder = tmp_path_factory.mktemp("exported")
    ckpt = run / "last.pt"
    return {"checkpoint": ckpt, "onnx": export(ckpt, "onnx", folder / "m.onnx").path,
            "torchscript": export(ckpt, "torchscript", folder / "m.torchscript").path}


def test_exported_models_score_as_their_checkpoint(exported: dict[str, Path], eight_samples: Path,
                                                   tmp_path: Path) -> None:
    settings = EvalSettings(split="train")
    scores = {k: evaluate(p, eight_samples, settings, tmp_path / k).rows["GL"].map_darknet
              for k, p in exported.items()}
    assert scores["checkpoint"] > 0.9
    for kind in ("onnx", "torchscript"):
        assert abs(scores[kind] - scores["checkpoint"]) <= 0.001, scores


def test_eval_files_and_coco_json_agree_with_pycocotools(exported: dict[str, Path], eight_samples: Path,
                                                         tmp_path: Path) -> None:
    coco_mod = pytest.importorskip("pycocotools.coco")
    from pycocotools.cocoeval import COCOeval

    results = evaluate(exported["checkpoint"], eight_samples, EvalSettings(split="train"), tmp_path)
    assert read_results(tmp_path) == results  # the file reads back to the same records
    assert results.model.modality == "fused" and results.dataset.method == "discretized"
    assert results.counts == {"GL": 8}
    doc = json.loads((tmp_path / "results.json").read_text())
    assert list(doc) == ["format", "format_version", "model", "dataset", "thresholds", "bootstrap", "counts", "rows",
                         "seconds", "created"]
    assert list(doc["rows"]["GL"]) == ["map_darknet", "ci_darknet", "map_voc11", "map_coco", "map75_coco",
                                       "map_coco_50_95", "images", "ground_truth", "detections", "per_class", "subsets"]
    assert doc["bootstrap"] == {"replicates": 1000, "level": 0.95, "seed": 0, "strata": "subset"}
    low, high = doc["rows"]["GL"]["ci_darknet"]
    assert low <= doc["rows"]["GL"]["map_darknet"] <= high
    assert doc["rows"]["GL"]["per_class"][0]["class"] == 0 and doc["thresholds"]["max_det"] == 300
    assert sorted(p.name for p in tmp_path.iterdir()) == ["detections.coco.json", "examples", "ground_truth.coco.json",
                                                          "pr", "results.json"]  # nothing staged is left
    assert {p.name for p in (tmp_path / "pr").iterdir()} == {"GL.png"}
    assert len(list((tmp_path / "examples").glob("GL_*.png"))) >= 2
    with contextlib.redirect_stdout(io.StringIO()):
        gt = coco_mod.COCO(str(tmp_path / "ground_truth.coco.json"))
        dt = gt.loadRes(str(tmp_path / "detections.coco.json"))
        e = COCOeval(gt, dt, "bbox")
        e.evaluate()
        e.accumulate()
        e.summarize()
    assert e.stats[1] == pytest.approx(results.rows["GL"].map_coco, abs=1e-9)
    assert e.stats[0] == pytest.approx(results.rows["GL"].map_coco_50_95, abs=1e-9)
    dets = json.loads((tmp_path / "detections.coco.json").read_text())
    assert all(len(d["sigmas"]) == 4 for d in dets)


def _fake_results(base: EvalResults, modality: str, method: str, gamma: float, ap: float) -> EvalResults:
    r = base.to_json()
    r["model"]["modality"] = modality
    r["dataset"]["method"], r["dataset"]["gamma"] = method, gamma
    for row in r["rows"].values():
        row["map_darknet"], row["ci_darknet"] = ap, [ap - 0.05, ap + 0.01]
    return EvalResults.from_json(r, "fake")


def test_table_iii_columns_and_formats(exported: dict[str, Path], eight_samples: Path, tmp_path: Path) -> None:
    base = evaluate(exported["checkpoint"], eight_samples, EvalSettings(split="train"), tmp_path / "e")
    results = [_fake_results(base, "fused", "discretized", 0.2, 0.9), _fake_results(base, "xyz", "reordered", 0.1, 0.8),
               _fake_results(base, "fused", "reordered", 0.1, 0.95), _fake_results(base, "rgb", "reordered", 0.1, 0.5)]
    parts = table(results)
    labels, names, cells = parts.labels, parts.names, parts.cells
    assert labels == ["vision-only", "LiDAR-only", "fused (smooth)", "fused (gamma=0.2)"]
    assert names == ["GL"] and cells[0] == ["50.00", "80.00", "95.00", "90.00"]
    md, csv_text, tex = to_markdown(*parts), to_csv(*parts), to_latex(*parts)
    assert md.splitlines()[0] == "| test subset | vision-only | LiDAR-only | fused (smooth) | fused (gamma=0.2) |"
    assert md.splitlines()[2] == ("| GL | 50.00 [45.00, 51.00] | 80.00 [75.00, 81.00] | 95.00 [90.00, 96.00] "
                                  "| 90.00 [85.00, 91.00] |")
    assert md.splitlines()[-1] == ("[low, high]: 95 % bootstrap interval over the test images (1000 replicates, "
                                   "seed 0, stratified by subset).")
    assert csv_text.splitlines()[1] == "GL,50.00,45.00,51.00,80.00,75.00,81.00,95.00,90.00,96.00,90.00,85.00,91.00"
    assert r"\textbf{95.00} [90.00, 96.00]" in tex and r"$\gamma$=0.2" in tex
    assert column_label(results[0]) == "fused (gamma=0.2)"
    # without intervals (--bootstrap 0, or results of version 1) the table is as it was
    assert to_markdown(labels, names, cells).splitlines()[2] == "| GL | 50.00 | 80.00 | 95.00 | 90.00 |"
    assert to_csv(labels, names, cells).splitlines()[1] == "GL,50.00,80.00,95.00,90.00"
    assert r"\textbf{95.00} &" in to_latex(labels, names, cells)


def test_cli_eval_of_several_models_prints_table_iii(exported: dict[str, Path], eight_samples: Path,
                                                     tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "eval", str(exported["checkpoint"]),
                        str(exported["onnx"]), "--data", str(eight_samples), "--split", "train", "-o", str(tmp_path)],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    assert "Table III" in r.stdout and (tmp_path / "table.tex").is_file()
    assert "[low, high]: 95 % bootstrap interval" in r.stdout
    t = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "table", str(tmp_path / "last.pt"),
                        str(tmp_path / "m.onnx")],
                       capture_output=True, text=True, check=False)
    assert t.returncode == 0, t.stderr
    assert "| GL |" in t.stdout and "1000 replicates, seed 0" in t.stdout
    off = tmp_path / "off"
    r = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "eval", str(exported["checkpoint"]), "--data",
                        str(eight_samples), "--split", "train", "--bootstrap", "0", "--examples", "0", "-o", str(off)],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    assert read_results(off).bootstrap is None and "[" not in r.stdout.split("AP50:95 COCO |")[1]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *args], capture_output=True, text=True,
                          check=False, env={**os.environ})


def test_bad_input_is_one_line(exported: dict[str, Path], eight_samples: Path, tmp_path: Path) -> None:
    cases = []
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(exported["onnx"].read_bytes()[:4000])
    cases.append((["eval", str(cut), "--data", str(eight_samples), "--split", "train"], "cut.onnx"))
    cases.append((["eval", str(exported["checkpoint"]), "--data", str(eight_samples), "--split", "test"],
                  "no samples in split 'test'"))
    results = tmp_path / "old.json"
    doc = {"format": "fusion-eval-results", "format_version": 99, "model": {}, "dataset": {}, "rows": {}}
    results.write_text(json.dumps(doc))
    cases.append((["table", str(results)], "format version 99"))
    rgb_only = tmp_path / "rgb-only"
    shutil.copytree(eight_samples, rgb_only)
    meta = yaml.safe_load((rgb_only / "dataset.yaml").read_text())
    meta["channels"] = ["R", "G", "B"]
    (rgb_only / "dataset.yaml").write_text(yaml.safe_dump(meta))
    cases.append((["eval", str(exported["checkpoint"]), "--data", str(rgb_only), "--split", "train"],
                  "needs channels R,G,B,X,Y,Z"))
    cases.append((["eval", str(exported["checkpoint"]), "--data", str(eight_samples), "--subsets", "GL,XX"],
                  "--subsets"))
    for args, message in cases:
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert message in r.stderr and r.stderr.count("\n") == 1, (args, r.stderr)
    with pytest.raises(InputError, match="no such model file"):
        evaluate(tmp_path / "none.pt", eight_samples, EvalSettings(split="train"), tmp_path / "x")
