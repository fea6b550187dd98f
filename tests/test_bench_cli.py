"""`fusion bench preprocess`: the Table I analog runs, and its numbers hold the equalities it reports."""

from __future__ import annotations

import json
import subprocess
import sys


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
