"""fusion demo --quick from nothing to Table III, its report, and continuing a finished or killed demo."""

from __future__ import annotations

import json
import multiprocessing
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
    from fusion_train.trainer import available_cpus

    from fusion_data.errors import InputError

    preset = replace(PRESETS["quick"], epochs=200)  # the good job alone would train for minutes
    jobs = [TrainJob("good", small_dataset, "rgb", tmp_path / "good"),
            TrainJob("bad", tmp_path / "no-such-dataset", "fused", tmp_path / "bad")]
    lines: list[str] = []
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="no-such-dataset"):
        train_jobs(jobs, preset, "cpu", False, lines.append)
    assert time.perf_counter() - t0 < 120
    threads = max(1, available_cpus() // 2)
    assert lines == [f"      2 models, 2 at a time, {threads} thread{'s' * (threads > 1)} each"]
    time.sleep(0.5)
    assert not multiprocessing.active_children(), "the other training process was left running"
    log = tmp_path / "good" / "log.csv"
    assert not log.is_file() or len(log.read_text().splitlines()) < 100


def test_recording_plan_gives_every_recording_its_own_seed_and_rotates_val_and_test_flights() -> None:
    from fusion_eval.demo import FLIGHT_PATTERNS, MIN_SECONDS, PRESETS, recording_plan

    from fusion_data.synth.world import FLIGHTS

    assert sorted(FLIGHT_PATTERNS) == sorted(FLIGHTS)
    for preset in PRESETS.values():
        plan = recording_plan(preset)
        assert len({r.seed for r in plan}) == len(plan) == len({r.name for r in plan})
        for subset in ("GL", "LL", "CD", "GL-D"):
            for layout in preset.layouts:
                flights = {split: [r.flight for r in plan if (r.subset, r.split, r.layout) == (subset, split, layout)]
                           for split in ("train", "val", "test")}
                assert sorted(flights["train"]) == sorted(FLIGHT_PATTERNS)
                assert len(flights["val"]) == len(flights["test"]) == 1 and flights["val"] != flights["test"]
        if len(preset.layouts) == 4:  # four layouts: every pattern is flown once in val and once in test
            for split in ("val", "test"):
                assert sorted(r.flight for r in plan if r.split == split and r.subset == "GL") == sorted(FLIGHTS)
        for split in ("train", "val", "test"):  # the preset's seconds per subset, unless recordings hit the minimum
            lengths = [r.seconds for r in plan if r.split == split and r.subset == "GL"]
            assert sum(lengths) == pytest.approx(max(preset.seconds[split], len(lengths) * MIN_SECONDS))


def _processes_with(marker: str) -> list[int]:
    """PIDs of the live processes whose environment holds ``marker`` (Linux /proc)."""
    pids = []
    for environ in Path("/proc").glob("[0-9]*/environ"):
        try:
            if marker.encode() in environ.read_bytes():
                pids.append(int(environ.parent.name))
        except OSError:
            continue
    return pids


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs Linux /proc")
def test_sigterm_during_parallel_training_stops_every_process_and_the_demo_continues(tmp_path: Path) -> None:
    import os
    import signal
    import uuid

    out, marker = tmp_path / "demo", f"FUSION_TEST_{uuid.uuid4().hex}"
    cmd = [sys.executable, "-m", "fusion_cli.cli", "demo", "--quick", "--out", str(out), "--device", "cpu"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, marker: "1"})
    for line in proc.stdout:
        if "at a time" in line:
            break
    time.sleep(3)  # the training processes are up
    assert len(_processes_with(marker)) >= 2
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    deadline = time.time() + 10
    while _processes_with(marker) and time.time() < deadline:
        time.sleep(0.2)
    assert not _processes_with(marker), "training processes outlived the demo"
    again = _demo("--quick", "--out", str(out), "--device", "cpu")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "(0 written now)" in again.stdout and "Table III" in again.stdout
