"""fusion demo --quick from nothing to Table III, its report, and continuing a finished or killed demo."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _demo(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", "demo", *args], capture_output=True, text=True,
                          check=False, timeout=600)


@pytest.mark.slow
def test_quick_demo_from_nothing_to_table_iii(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    t0 = time.perf_counter()
    r = _demo("--quick", "--out", str(out), "--device", "cpu")
    seconds = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    assert seconds < 180, f"the quick demo took {seconds:.0f} s"
    for n, stage in enumerate(("synthesise", "build", "train", "evaluate", "write the report"), 1):
        assert f"[{n}/5] {stage}" in r.stdout
    table = r.stdout.split("Table III (mAP-50, %):")[1].strip().splitlines()
    assert table[0] == "| test subset | vision-only | LiDAR-only | fused (gamma=0.1) |"
    assert [line.split("|")[1].strip() for line in table[2:7]] == ["GL", "LL", "CD", "SUM", "GL-D+SUM"]
    assert "total" in r.stdout
    readme = (out / "README.md").read_text()
    assert "| GL-D+SUM |" in readme and "## Settings" in readme and "## Time per stage" in readme
    assert (out / "preview.png").is_file() and (out / "table.tex").is_file()
    assert all(f"(eval/fused/examples/{s}_best_" in readme for s in ("GL", "LL", "CD", "GL-D"))
    for modality in ("rgb", "xyz", "fused"):
        results = json.loads((out / "eval" / modality / "results.json").read_text())
        assert results["model"]["modality"] == modality and results["dataset"]["split"] == "test"
        assert set(results["counts"]) == {"GL", "LL", "CD", "GL-D"}
        assert (out / "eval" / modality / "pr" / "GL-D+SUM.png").is_file()
    # a finished demo is not redone; another size into the same folder is refused
    again = _demo("--quick", "--out", str(out), "--device", "cpu")
    assert again.returncode == 0 and "(0 written now)" in again.stdout and "done before" in again.stdout
    other = _demo("--out", str(out), "--device", "cpu")
    assert other.returncode == 2 and "another size" in other.stderr and other.stderr.count("\n") == 1


@pytest.mark.slow
def test_parallel_training_fails_fast_with_the_failing_jobs_error(tmp_path: Path, small_dataset: Path) -> None:
    """One job of a CPU pool fails: its one-line error comes back at once, the long job is stopped."""
    from dataclasses import replace

    from fusion_eval.demo import PRESETS, TrainJob, train_jobs

    from fusion_data.errors import InputError

    preset = replace(PRESETS["quick"], epochs=200)  # the good job alone would train for minutes
    jobs = [TrainJob("good", small_dataset, "rgb", tmp_path / "good"),
            TrainJob("bad", tmp_path / "no-such-dataset", "fused", tmp_path / "bad")]
    lines: list[str] = []
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="no-such-dataset"):
        train_jobs(jobs, preset, "cpu", False, lines.append)
    assert time.perf_counter() - t0 < 60
    assert lines == ["      2 models, 2 at a time, 1 thread each"]
    log = tmp_path / "good" / "log.csv"
    assert not log.is_file() or len(log.read_text().splitlines()) < 100
