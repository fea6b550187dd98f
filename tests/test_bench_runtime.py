"""``fusion bench runtime``: every stage of the per-frame chain is timed, and the report reads back as JSON."""

from __future__ import annotations

import json
import math

import pytest
from fusion_eval.runtime_benchmark import BACKENDS, runtime_report

from fusion_data.errors import ConfigError


def test_runtime_report_has_every_stage_with_positive_times():
    said: list[str] = []
    report = runtime_report(repeats=1, models=("nano",), imgsz=(64, 64), say=said.append)
    stages = [r.stage for r in report.rows]
    assert stages[0] == "pc_pre (discretized, gamma 0.1, l = 5, k = 40)"
    assert stages[1] == "detector input (XYZ quantised as stored, letterbox to 64x64, normalisation)"
    assert stages[2:6] == ["Algorithm 1 (observe, truth box)", "vEKF update alone",
                           "vEKF update thread: Algorithm 1 + update", "vEKF prediction thread: one prediction"]
    assert stages[6:10] == [f"detector nano, {label} (network + NMS)" for label in BACKENDS.values()]
    assert list(BACKENDS) == ["fp32", "bf16", "onnx", "int8"]
    best = report.extra["best_backend"]["nano"]
    assert best in BACKENDS and stages[10] == f"whole chain per frame, nano ({BACKENDS[best]})"
    assert len(stages) == 11 and len(said) == 2
    for r in report.rows:
        assert math.isfinite(r.median_ms) and r.median_ms > 0 and r.iqr_ms >= 0 and r.runs == 1, r
        assert math.isclose(r.frames_per_s, 1e3 / r.median_ms)
    goals = {r.stage.split(" (")[0].split(":")[0]: (r.goal, r.paper_ms) for r in report.rows if r.goal}
    assert goals == {"pc_pre": ("<= 10 ms", 65.98), "vEKF update thread": ("<= 1 ms", 11.56),
                     "vEKF prediction thread": ("<= 0.05 ms", 0.82),
                     "whole chain per frame, nano": (">= 10 frames/s", None)}
    assert report.extra["target"]["cluster_points"] > 10  # Algorithm 1 found the target in its truth box

    doc = json.loads(report.to_json())
    assert doc == json.loads(json.dumps(report.to_dict()))
    assert [r["stage"] for r in doc["rows"]] == stages
    assert doc["meta"]["machine"]["torch_threads"] >= 1 and doc["meta"]["imgsz"] == [64, 64]
    assert "| stage | this machine: median ms (IQR) |" in report.text()


def test_unknown_backend_is_refused_before_any_work():
    with pytest.raises(ConfigError, match="tensorrt"):
        runtime_report(backends=("fp32", "tensorrt"))
