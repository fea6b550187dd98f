"""The build's worker processes: a build stopped any way (kill -9, Ctrl-C, SIGTERM) resumes to the same dataset."""

from __future__ import annotations

import os
import signal
import sys

import numpy as np
import pytest
from buildruns import children, cli, rows_written, same_dataset, start, wait_for_rows, wait_gone

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal and /proc: Linux only")


def _two_recordings(recording):
    return [recording(duration_s=3.0, seed=1).path, recording(duration_s=3.0, seed=5, flight="circle").path]


def _args(recs, out, *more):
    return ["-q", "build-dataset", *recs, "--subset", "GL", "--split", "train", "--k", "10", "--workers", "2",
            "--out", out, *more]


@linux
@pytest.mark.slow
def test_kill_9_of_a_parallel_build_then_resume_gives_the_same_dataset(recording, tmp_path):
    recs = _two_recordings(recording)
    full = cli(*_args(recs, tmp_path / "full"))
    assert full.returncode == 0, full.stderr
    n_full = len((tmp_path / "full" / "samples.csv").read_text().splitlines()) - 1
    for attempt, stop_at in enumerate(np.random.default_rng(7).integers(2, n_full - 8, 2)):
        out = tmp_path / f"killed{attempt}"
        proc = start(*_args(recs, out))
        wait_for_rows(proc, out, int(stop_at))
        workers = children(proc.pid)
        proc.kill()  # the parent only, as a user's OOM killer would
        proc.wait()
        assert len(workers) == 2, "the build ended before the kill; use longer recordings"
        assert wait_gone(workers) == [], "a worker outlived its killed parent"
        assert not (out / "dataset.yaml").exists()
        resumed = cli(*_args(recs, out, "--resume"))
        assert resumed.returncode == 0, resumed.stderr
        assert same_dataset(tmp_path / "full", out) == []


@linux
@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_a_stopped_build_says_what_it_kept_and_resumes(recording, tmp_path, how):
    recs = _two_recordings(recording)
    out = tmp_path / "ds"
    proc = start(*_args(recs, out), start_new_session=True)  # its own process group, as in a terminal
    wait_for_rows(proc, out, 6)
    workers = children(proc.pid)
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)  # the terminal signals the whole group
    else:
        proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode in (2, 130), stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "samples kept in" in lines[0] and "--resume" in lines[0], stderr
    kept = int(lines[0].split("samples kept in")[0].split()[-1])
    assert kept == rows_written(out) >= 6
    assert wait_gone(workers) == []
    resumed = cli(*_args(recs, out, "--resume"))
    assert resumed.returncode == 0, resumed.stderr
    assert len((out / "samples.csv").read_text().splitlines()) > kept
