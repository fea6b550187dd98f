"""One build per dataset folder: the lock, and a second build refused while one runs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from buildruns import cli, start, wait_for_rows

from fusion_data.dataset.build import build_dataset
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.lock import BuildLock, check_not_locked, lock_path
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.reader import Dataset
from fusion_data.errors import StateError
from fusion_data.rig import load_rig

RIG = load_rig("bit-mid40-zed2")
FAST = BuildConfig(k=10)


def test_the_lock_records_its_holder_and_refuses_a_second(tmp_path):
    out = tmp_path / "ds"
    with BuildLock(out):
        assert lock_path(out).read_text().strip() == str(os.getpid())
        with pytest.raises(StateError, match=f"{out} is being built by process {os.getpid()}"), BuildLock(out):
            pass
        with pytest.raises(StateError, match="is being built by process"):
            check_not_locked(out)
        assert lock_path(out).is_file()  # the refused one left the holder's file alone
    assert not lock_path(out).exists() and not (out / ".build").exists()
    check_not_locked(out)


def test_a_lock_file_left_by_a_killed_build_does_not_block(tmp_path):
    out = tmp_path / "ds"
    lock_path(out).parent.mkdir(parents=True)
    lock_path(out).write_text("999999\n")  # nobody holds it
    check_not_locked(out)
    with BuildLock(out):
        assert lock_path(out).read_text().strip() == str(os.getpid())


def test_a_build_refuses_a_folder_another_build_holds(recording, tmp_path):
    rec = recording(format="bag").path
    out = tmp_path / "ds"
    entries = [Entry([rec], "GL", "train")]
    with BuildLock(out):  # as a running build holds it
        res = cli("build-dataset", rec, "--subset", "GL", "--k", "10", "--out", out)
        assert res.returncode == 2
        assert res.stderr.strip().splitlines() == [
            f"fusion: error: {out} is being built by process {os.getpid()}; wait for it to end (or stop it), then "
            "run again with --resume"]
        for options in (dict(resume=True), dict(overwrite=True)):
            with pytest.raises(StateError, match="is being built by process"):
                build_dataset(entries, RIG, FAST, out, **options)
        assert sorted(p.name for p in out.rglob("*")) == [".build", "lock"]  # nothing else touched
    assert build_dataset(entries, RIG, FAST, out).samples > 0


@pytest.mark.slow
def test_a_second_build_started_while_one_runs_is_refused(recording, tmp_path):
    recs = [recording(duration_s=3.0, seed=1).path, recording(duration_s=3.0, seed=5, flight="circle").path]
    out = tmp_path / "ds"
    proc = start("-q", "build-dataset", *recs, "--subset", "GL", "--split", "train", "--k", "10", "--workers", "2",
                 "--out", out)
    wait_for_rows(proc, out, 2)
    assert proc.poll() is None, "the first build ended too soon"
    entries = [Entry([Path(p)], "GL", "train") for p in recs]
    with pytest.raises(StateError, match=f"is being built by process {proc.pid}"):
        build_dataset(entries, RIG, FAST, out, resume=True)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    ds = Dataset(out)  # the first build's dataset, whole: every sample once
    ids = [r.id for r in ds.rows]
    assert len(ids) == len(set(ids)) > 0
