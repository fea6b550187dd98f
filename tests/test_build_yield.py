"""Builds that never fail silently: k from the accumulation time, no sample is an error with its fix, most
frames skipped is a warning, a rig without poses, the classes option."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from fusion_data.config import dump_yaml, validate
from fusion_data.dataset.advice import EmptyBuild
from fusion_data.dataset.build import build_dataset, check_inputs
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.reader import Dataset
from fusion_data.rig import Rig, load_rig

RIG = load_rig("bit-mid40-zed2")


def _rig(edit) -> tuple[Rig, dict]:
    doc = yaml.safe_load(dump_yaml(RIG))
    edit(doc)
    return validate(Rig, doc, "test rig"), doc


def _cli(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def _entry(path: Path) -> list[Entry]:
    return [Entry([path], "GL", "train", name="flight")]


def test_k_follows_the_accumulation_time_and_the_rigs_scan_rate(recording):
    path = recording(format="bag").path
    assert check_inputs(_entry(path), RIG, BuildConfig()).k == 40  # the paper's 400 ms at 100 Hz
    assert check_inputs(_entry(path), RIG, BuildConfig(accumulate_ms=100)).k == 10
    slow, _ = _rig(lambda d: d["lidar"].update(scan_rate_hz=10))
    assert check_inputs(_entry(path), slow, BuildConfig()).k == 4  # a 10 Hz sensor gets 4 scans
    assert check_inputs(_entry(path), slow, BuildConfig(k=7, accumulate_ms=1000)).k == 7  # k, when given, wins


def test_accumulate_ms_on_the_command_line_is_recorded_with_its_k(recording, tmp_path):
    res = _cli("build-dataset", recording(format="bag").path, "--subset", "GL", "--split", "train",
               "--accumulate-ms", "100", "--out", tmp_path / "ds")
    assert res.returncode == 0, res.stderr
    build = yaml.safe_load((tmp_path / "ds" / "dataset.yaml").read_text())["build"]
    assert (build["k"], build["accumulate_ms"]) == (10, 100.0)


def test_a_build_without_samples_fails_with_the_reason_and_its_fix(recording, tmp_path):
    rec = recording(format="bag").path
    _, doc = _rig(lambda d: d["lidar"].update(scan_rate_hz=1000))  # the rig says 1 kHz: 400 scans per frame
    rig_file = tmp_path / "rig.yaml"
    rig_file.write_text(yaml.safe_dump(doc))
    out = tmp_path / "ds"
    res = _cli("build-dataset", rec, "--subset", "GL", "--split", "train", "--rig", rig_file, "--out", out)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    line = res.stderr
    assert "no sample written" in line and "fewer than k LiDAR scans" in line and "k = 400" in line
    assert "the LiDAR runs at 100 Hz (the rig says 1000 Hz)" in line
    assert "use --k 40 or --accumulate-ms 400" in line and "lidar.scan_rate_hz: 100" in line
    assert not any(p.name != ".build" for p in out.iterdir())  # nothing left that a next try must overwrite
    res = _cli("build-dataset", rec, "--subset", "GL", "--split", "train", "--rig", rig_file, "--k", "40",
               "--out", out)
    assert res.returncode == 0, res.stderr
    assert Dataset(out).rows


def test_a_single_sweep_is_told_how_many_scans_it_has(recording, tmp_path):
    rec = recording(format="bag").path  # 1.5 s at 100 Hz
    with pytest.raises(EmptyBuild) as err:
        build_dataset(_entry(rec), RIG, BuildConfig(k=1000), tmp_path / "ds")
    assert "and the recording holds 15" in str(err.value)  # 150 scans, whatever the exact count
    assert "use --k " in str(err.value)


def test_most_frames_skipped_warns_and_keeps_the_dataset(recording, tmp_path):
    rec = recording(format="bag").path
    with pytest.warns(UserWarning, match=r"frames skipped, most because .* fewer than k LiDAR scans"):
        summary = build_dataset(_entry(rec), RIG, BuildConfig(k=100), tmp_path / "ds")  # the first second has none
    assert 0 < summary.samples < summary.frames / 2


def test_a_rig_without_a_pose_topic_builds_with_identity_poses(recording, tmp_path):
    rec = recording(format="bag").path
    fixed, _ = _rig(lambda d: d["topics"].pop("pose"))
    assert fixed.topics.pose is None
    with pytest.warns(UserWarning, match="no pose topic"):
        still = build_dataset(_entry(rec), fixed, BuildConfig(k=1), tmp_path / "fixed")
    moving = build_dataset(_entry(rec), RIG, BuildConfig(k=1), tmp_path / "moving")
    a, b = Dataset(still.out), Dataset(moving.out)
    assert [r.id for r in a.rows] == [r.id for r in b.rows] and a.rows
    for ra, rb in zip(a.rows[::5], b.rows[::5], strict=False):  # one scan needs no motion compensation
        np.testing.assert_array_equal(a.load(ra).xyz, b.load(rb).xyz)


def test_classes_from_the_command_line(recording, tmp_path):
    rec = recording(format="bag", scenario="GL-D").path
    res = _cli("build-dataset", rec, "--subset", "GL-D", "--split", "train", "--k", "10", "--classes",
               "target, distractor", "--out", tmp_path / "ds")
    assert res.returncode == 0, res.stderr
    ds = Dataset(tmp_path / "ds")
    assert yaml.safe_load((tmp_path / "ds" / "dataset.yaml").read_text())["classes"] == ["target", "distractor"]
    ids = {line.split()[0] for r in ds.rows for line in (tmp_path / "ds" / r.label).read_text().splitlines()}
    assert ids == {"1"}  # the distractor is labelled now, as class 1


def test_a_rig_off_the_recordings_camera_info_warns_or_takes_it(recording, tmp_path):
    rec = recording(format="bag").path

    def shift_cx(d):
        d["camera"]["params"][2] += 1.0

    off, _ = _rig(shift_cx)
    with pytest.warns(UserWarning, match=r"disagrees with the recording's CameraInfo .*cx: rig .*1\.00 px apart"):
        build_dataset(_entry(rec), off, BuildConfig(k=10), tmp_path / "off")
    taken = build_dataset(_entry(rec), off, BuildConfig(k=10, intrinsics="camera_info"), tmp_path / "taken")
    right = build_dataset(_entry(rec), RIG, BuildConfig(k=10), tmp_path / "right")
    a, b = Dataset(taken.out), Dataset(right.out)
    assert len(a.rows) == len(b.rows) > 5
    for ra, rb in zip(a.rows[::4], b.rows[::4], strict=False):  # the recording's own camera, not the rig's
        np.testing.assert_allclose(a.load(ra).xyz, b.load(rb).xyz, atol=2e-3)
