"""The build's worker processes: they die with their parent, and a build stopped any way resumes to the same dataset."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from buildruns import children, cli, rows_written, same_dataset, start, wait_for_rows, wait_gone

from fusion_data.dataset.pool import _worker_start

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal and /proc: Linux only")

_POOL = textwrap.dedent("""
    import os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing
    from fusion_data.dataset.pool import _worker_start
    pool = ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("fork"), initializer=_worker_start,
                               initargs=(os.getpid(),))
    pids = set()
    while len(pids) < 2:
        pids.add(pool.submit(os.getpid).result())
    futures = [pool.submit(time.sleep, 60) for _ in range(2)]
    print(" ".join(map(str, sorted(pids))), flush=True)
    time.sleep(60)
""")


@linux
def test_workers_die_with_their_parent():
    parent = subprocess.Popen([sys.executable, "-c", _POOL], stdout=subprocess.PIPE, text=True)
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert len(workers) == 2 and set(workers) <= set(children(parent.pid))
    parent.kill()  # SIGKILL, as the OOM killer would: no chance to clean up
    parent.wait()
    assert wait_gone(workers) == []


@linux
def test_a_worker_whose_parent_is_already_gone_ends_at_once():
    ctx = multiprocessing.get_context("fork")
    orphan = ctx.Process(target=_worker_start, args=(os.getpid() + 1_000_000,))  # "started by" another process
    orphan.start()
    orphan.join(10)
    assert orphan.exitcode == 1
    worker = ctx.Process(target=_worker_start, args=(os.getpid(),))
    worker.start()
    worker.join(10)
    assert worker.exitcode == 0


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
