"""`fusion bench`: the Table I analog runs and its numbers hold the equalities it reports; `bench all`."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def test_bench_preprocess_json(tmp_path):
    out = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "bench", "preprocess", "--repeats", "2", "--k", "8",
                          "--json"], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    rows = {r["name"]: r for r in doc["rows"]}
    assert list(rows) == ["original", "reordered", "discretized 0.1", "discretized 0.2", "discretized 1",
                          "original (numpy, row bands)", "reordered (numpy, bincount)"]
    # the exact methods and the numpy baselines reproduce original's image; discretization stays close
    for name in ("reordered", "original (numpy, row bands)", "reordered (numpy, bincount)"):
        assert rows[name]["same_mask"] and rows[name]["max_relative"] < 1e-6, name
    for name in ("discretized 0.1", "discretized 0.2", "discretized 1"):
        assert rows[name]["mean_deviation"] < 0.06, name
    assert rows["original"]["ratio"] == 1.0 and rows["original (numpy, row bands)"]["ratio_numpy"] == 1.0
    assert all(r["pc_pre_ms"] > 0 and r["valid_pixels"] > 1000 for r in rows.values())
    assert rows["reordered"]["pc_pre_ms"] < rows["original"]["pc_pre_ms"]
    assert 0 < doc["meta"]["peak_memory_mb"] < 100
    assert doc["meta"]["threads"] == 1


def test_bench_preprocess_table(tmp_path):
    out = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "bench", "preprocess", "--repeats", "1", "--k", "4"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "| discretized 0.1 |" in out.stdout and "647.42" in out.stdout


def _table(stdout: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in stdout.splitlines()
            if line.startswith("| ") and not line.startswith("| reader") and not line.startswith("| configuration")]


def test_bench_ingest_reads_the_same_scans_every_way(tmp_path):
    out = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "-q", "bench", "ingest", "--duration", "1",
                          "--repeats", "2"], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = _table(out.stdout)
    assert [r[0] for r in rows] == ["rosbags raw + numpy view (baseline)", "fusion Recording + decode_cloud",
                                    "rosbags deserialise_ros1"]
    # 1 s of the Mid-40 at 100 Hz: 100 scans of 1000 points, the same in every way
    assert {(r[1], r[2]) for r in rows} == {("100", "100000")}
    assert rows[0][6] == "100 %" and all(float(r[4]) > 0 for r in rows)


def test_bench_ingest_rejects_a_missing_topic(tmp_path, recording):
    rec = recording(format="bag").path
    out = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "bench", "ingest", str(rec), "--topic", "/nope"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 2 and out.stderr.startswith("fusion: error:") and "/nope" in out.stderr


def test_bench_build_times_every_configuration_on_the_same_samples(tmp_path):
    out = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "-q", "bench", "build", "--duration", "1.5",
                          "--count", "2", "--workers", "1,2", "--k", "10"], capture_output=True, text=True,
                         cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr
    rows = _table(out.stdout)
    assert [r[0] for r in rows] == ["1 worker, held to one core", "1 worker", "2 workers"]
    samples = {int(r[2]) for r in rows}
    assert len(samples) == 1 and samples.pop() >= 20
    assert rows[1][4] == "1.00x"
    line = next(x for x in out.stdout.splitlines() if x.startswith("automatic labels"))
    assert float(line.split("mean IoU ")[1].split()[0]) >= 0.85


def test_bench_all_collects_json_and_refuses_unknown_names():
    r = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "bench", "all", "--only", "eval", "--json"],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    rows = {row["what"]: row for row in doc["eval"]["rows"]}
    assert rows["COCO AP50 (101 points)"]["value"] == pytest.approx(
        rows["pycocotools evaluate + accumulate"]["value"], abs=1e-9)
    bad = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "bench", "all", "--only", "speed"],
                         capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and "unknown benchmark 'speed'" in bad.stderr


def test_bench_train_times_each_precision_and_layout(small_dataset):
    """--amp and --channels-last time the trainer's bf16 and NHWC steps, labelled as such, beside the loader."""
    r = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "bench", "train", str(small_dataset), "--models",
                        "nano", "--imgsz", "64x32", "--batch", "2", "--steps", "1", "--workers", "0", "--threads",
                        "1", "--amp", "--channels-last", "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["meta"]["channels_last"] is True and report["meta"]["amp"] is True
    whats = [row["what"] for row in report["rows"]]
    assert whats[0] == "train, bf16, channels-last" and all(row["images_per_s"] > 0 for row in report["rows"])
    assert any(w.startswith("loader") for w in whats)
