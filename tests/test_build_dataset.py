"""`fusion build-dataset`: formats, labels, splits, resume, workers, and bad input."""

from __future__ import annotations

import csv
import filecmp
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer

from fusion_data.config import dump_yaml
from fusion_data.dataset.advice import EmptyBuild
from fusion_data.dataset.build import build_dataset
from fusion_data.dataset.config import BuildConfig, LabelConfig, SplitConfig
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.reader import Dataset
from fusion_data.errors import InputError, StateError
from fusion_data.ingest.decode import decode_livox
from fusion_data.rig import load_rig
from fusion_data.synth.encode import CUSTOM_POINT_ROS1, MessageEncoder

RIG = load_rig("bit-mid40-zed2")
FAST = BuildConfig(k=10)  # 0.1 s of scans per frame: most frames of a short recording build


def _build(paths, out, cfg=FAST, subset="GL", split="train", name="flight", **kw):
    return build_dataset([Entry([Path(p) for p in paths], subset, split, name=name)], RIG, cfg, out, **kw)


def _xyz(out: Path, sid: str) -> np.ndarray:
    ds = Dataset(out)
    return ds.load(next(r for r in ds.rows if r.id == sid)).xyz


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.mark.parametrize("options", [
    dict(format="mcap"), dict(format="db3"), dict(format="mcap-ros1"),
    dict(format="bag", lidar_msg="pointcloud2"), dict(format="mcap", lidar_msg="pointcloud2", image="jpeg"),
])
def test_every_format_builds_the_same_dataset(recording, tmp_path, options):
    ref = _build([recording(format="bag").path], tmp_path / "ref")
    other = _build([recording(**options).path], tmp_path / "other")
    a, b = Dataset(ref.out), Dataset(other.out)
    assert [r.id for r in a.rows] == [r.id for r in b.rows] and len(a.rows) >= 8
    assert [r.n_boxes for r in a.rows] == [r.n_boxes for r in b.rows]
    for ra, rb in zip(a.rows, b.rows, strict=True):
        sa, sb = a.load(ra), b.load(rb)
        assert np.array_equal(sa.valid, sb.valid)
        assert np.abs(sa.xyz - sb.xyz).max() <= 0.01 + 1e-6
        assert [(x.x0, x.y0, x.x1, x.y1) for x in sa.boxes] == [(x.x0, x.y0, x.x1, x.y1) for x in sb.boxes]
        if options.get("image") != "jpeg":
            assert np.array_equal(sa.bgr, sb.bgr)


def test_dataset_files_follow_the_format(recording, tmp_path):
    s = _build([recording(format="bag").path], tmp_path / "ds")
    meta = yaml.safe_load((s.out / "dataset.yaml").read_text())
    assert meta["format_version"] == 1 and meta["channels"] == ["R", "G", "B", "X", "Y", "Z"]
    assert meta["classes"] == ["target"] and meta["image_size"] == [672, 376]
    assert meta["counts"]["GL"]["train"] == s.samples
    rec = meta["recordings"][0]
    import hashlib
    assert rec["files"][0]["sha256"] == hashlib.sha256(Path(rec["files"][0]["path"]).read_bytes()).hexdigest()
    assert meta["build"]["k"] == 10 and meta["rig"]["name"] == "bit-mid40-zed2"
    with open(s.out / "samples.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == s.samples
    for r in rows:
        assert r["id"] == f"flight_{r['stamp_ns']}"
        for key in ("rgb", "xyz", "label"):
            assert (s.out / r[key]).is_file()
    # every sample's label is the sidecar's target box in YOLO form
    truth = json.loads(Path(str(recording(format="bag").path).replace(".bag", ".truth.json")).read_text())
    by_stamp = {f["stamp_ns"]: f for f in truth["frames"]}
    for r in rows:
        objs = [o for o in by_stamp[int(r["stamp_ns"])]["objects"] if o["class"] == "target" and o["box"]]
        lines = (s.out / r["label"]).read_text().splitlines()
        assert len(lines) == len(objs)
        for line, o in zip(lines, objs, strict=True):
            c, cx, cy, w, h = map(float, line.split())
            x0, y0, x1, y1 = o["box"]
            assert c == 0
            assert cx == pytest.approx(((x0 + x1) / 2 + 0.5) / 672, abs=1e-5)
            assert w == pytest.approx((x1 - x0) / 672, abs=1e-5)
            assert cy == pytest.approx(((y0 + y1) / 2 + 0.5) / 376, abs=1e-5)
            assert h == pytest.approx((y1 - y0) / 376, abs=1e-5)
    assert not (s.out / ".build").exists()


def test_distractor_recordings_have_no_target_labels(recording, tmp_path):
    s = _build([recording(format="bag", scenario="GL-D").path], tmp_path / "ds", subset="GL-D")
    ds = Dataset(s.out)
    assert len(ds.rows) > 0 and all(r.n_boxes == 0 for r in ds.rows)
    assert all((s.out / r.label).read_text() == "" for r in ds.rows)


def test_automatic_labels_match_the_ground_truth(recording, tmp_path):
    rec = recording(format="bag", duration_s=3.0, flight="circle", seed=5).path
    truth = _build([rec], tmp_path / "truth")
    auto = _build([rec], tmp_path / "auto", cfg=BuildConfig(k=10, labels=LabelConfig(
        source="topic", topic="/vrpn_client_node/target/pose")))
    a, b = Dataset(truth.out), Dataset(auto.out)
    ious = []
    for ra, rb in zip(a.rows, b.rows, strict=True):
        assert ra.id == rb.id
        ba, bb = a.boxes(ra), b.boxes(rb)
        if ba and ba[0].width >= 10:
            assert bb, f"{ra.id}: the target is in view but got no automatic box"
            x, y = ba[0], bb[0]
            iw = max(0.0, min(x.x1, y.x1) - max(x.x0, y.x0))
            ih = max(0.0, min(x.y1, y.y1) - max(x.y0, y.y0))
            ious.append(iw * ih / (x.width * x.height + y.width * y.height - iw * ih))
    print(f"automatic labels: mean IoU {np.mean(ious):.3f} over {len(ious)} boxes of 10 px or more")
    assert len(ious) >= 10 and np.mean(ious) >= 0.85


def test_labels_from_a_folder_and_their_problems(recording, tmp_path):
    rec = recording(format="bag").path
    ref = _build([rec], tmp_path / "ref")
    ds = Dataset(ref.out)
    labels = tmp_path / "labels"
    labels.mkdir()
    for r in ds.rows:
        (labels / f"{r.id}.txt").write_text((ref.out / r.label).read_text())
    again = _build([rec], tmp_path / "dir", cfg=BuildConfig(k=10, labels=LabelConfig(source="dir", path=str(labels))))
    assert filecmp.cmp(ref.out / "samples.csv", again.out / "samples.csv", shallow=False)
    cfg = BuildConfig(k=10, labels=LabelConfig(source="dir", path=str(labels)))
    bad, gone = ds.rows[0].id, ds.rows[1].id
    good = (labels / f"{bad}.txt").read_text()
    # bad lines: every one listed before anything is written
    (labels / f"{bad}.txt").write_text("3 0.5 0.5 0.1 0.1\n0 0.99 0.5 0.2 0.1\n")
    with pytest.raises(InputError) as err:
        _build([rec], tmp_path / "dir2", cfg=cfg)
    assert "class id 3" in str(err.value) and "leaves the image" in str(err.value)
    assert "--classes" in str(err.value)  # where the classes are set
    assert not (tmp_path / "dir2").exists()
    # a missing file shows only as the build reaches its sample: the others are written, that one left for --resume
    (labels / f"{bad}.txt").write_text(good)
    missing = (labels / f"{gone}.txt").read_text()
    (labels / f"{gone}.txt").unlink()
    with pytest.raises(InputError, match=f"{gone}.txt: missing.*") as err:
        _build([rec], tmp_path / "dir2", cfg=cfg)
    assert "--resume" in str(err.value)
    assert not (tmp_path / "dir2" / "labels" / f"{gone}.txt").exists()
    assert (tmp_path / "dir2" / "labels" / f"{ds.rows[2].id}.txt").is_file()
    (labels / f"{gone}.txt").write_text(missing)
    fixed = _build([rec], tmp_path / "dir2", cfg=cfg, resume=True)
    assert filecmp.cmp(ref.out / "samples.csv", fixed.out / "samples.csv", shallow=False)


def test_workers_give_the_same_dataset(recording, tmp_path):
    recs = [recording(format="bag", seed=s).path for s in (21, 22)]

    def entries():
        return [Entry([p], "GL", "train", name=f"r{i}") for i, p in enumerate(recs)]

    one = build_dataset(entries(), RIG, FAST, tmp_path / "one", workers=1)
    two = build_dataset(entries(), RIG, FAST, tmp_path / "two", workers=2)
    assert one.samples == two.samples > 0
    assert not filecmp.dircmp(one.out, two.out, ignore=["build_report.json"]).diff_files
    for sub in ("rgb", "xyz", "labels"):
        cmp = filecmp.dircmp(one.out / sub, two.out / sub)
        assert not cmp.diff_files and not cmp.left_only and not cmp.right_only
    # one long recording cut into time chunks for two workers: the same samples again
    chunks = build_dataset([Entry([recs[0]], "GL", "train", name="r0")], RIG, FAST, tmp_path / "chunks", workers=2)
    solo = build_dataset([Entry([recs[0]], "GL", "train", name="r0")], RIG, FAST, tmp_path / "solo", workers=1)
    assert len(chunks.jobs) == 2
    assert filecmp.cmp(chunks.out / "samples.csv", solo.out / "samples.csv", shallow=False)


@pytest.mark.slow
def test_resume_after_kill_gives_the_same_dataset(recording, tmp_path):
    rec = recording(format="bag", duration_s=6.0, seed=9).path
    full = _cli("-q", "build-dataset", rec, "--subset", "GL", "--split", "train", "--k", "10", "--out",
                tmp_path / "full")
    assert full.returncode == 0, full.stderr
    n_full = len((tmp_path / "full" / "samples.csv").read_text().splitlines()) - 1
    rng = np.random.default_rng(0)
    for attempt, stop_at in enumerate(sorted(rng.integers(3, n_full - 3, 2))):
        out = tmp_path / f"killed{attempt}"
        proc = subprocess.Popen([sys.executable, "-m", "fusion_cli.cli", "-q", "build-dataset", str(rec), "--subset",
                                 "GL", "--split", "train", "--k", "10", "--out", str(out)])
        deadline = time.time() + 120
        while time.time() < deadline:
            parts = list((out / ".build" / "parts").glob("*.csv")) if (out / ".build" / "parts").is_dir() else []
            if parts and parts[0].read_bytes().count(b"\n") >= stop_at:
                break
            if proc.poll() is not None:
                break
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert not (out / "dataset.yaml").exists(), "the build finished before the kill; use a longer recording"
        (out / "rgb" / f".half.png.{proc.pid}.tmp").write_bytes(b"\x89PNG")  # as if killed inside a write
        resumed = _cli("-q", "build-dataset", rec, "--subset", "GL", "--split", "train", "--k", "10", "--out", out,
                       "--resume")
        assert resumed.returncode == 0, resumed.stderr
        cmp = filecmp.dircmp(tmp_path / "full", out, ignore=["build_report.json"])
        assert not cmp.diff_files and not cmp.left_only and not cmp.right_only
        for sub in ("rgb", "xyz", "labels"):
            c = filecmp.dircmp(tmp_path / "full" / sub, out / sub)
            assert not c.diff_files and not c.left_only and not c.right_only
            assert not [n for n in os.listdir(out / sub) if n.startswith(".")]  # no temporary files left


def test_output_folder_rules(recording, tmp_path):
    a, b = recording(format="bag", seed=31).path, recording(format="bag", seed=32).path
    out = tmp_path / "ds"
    _build([a], out)
    with pytest.raises(StateError, match="already exists"):
        _build([b], out)
    with pytest.raises(StateError, match="other recordings or settings"):
        _build([b], out, resume=True)
    again = _build([a], out, resume=True)  # the same build: nothing to do
    assert again.samples > 0
    replaced = _build([b], out, overwrite=True)
    assert Dataset(out).rows[0].source == "flight" and replaced.samples > 0
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"x")
    with pytest.raises(StateError, match="not a fusion dataset"):
        _build([a], foreign, overwrite=True)
    assert (foreign / "holiday.jpg").exists()
    (tmp_path / "a-file").write_text("x")
    with pytest.raises(StateError, match="is an existing file"):
        _build([a], tmp_path / "a-file")


def test_untagged_recording_gets_a_suggested_subset(recording, tmp_path):
    with pytest.raises(InputError) as err:
        build_dataset([Entry([recording(format="bag", scenario="CD").path])], RIG, FAST, tmp_path / "ds")
    assert "suggested subset CD" in str(err.value) and "mean grey" in str(err.value)


def test_split_by_frame_warns_and_splits(recording, tmp_path):
    cfg = BuildConfig(k=10, splits=SplitConfig(by="frame", ratios=[0.5, 0.25, 0.25]))
    with pytest.warns(UserWarning, match="near-identical"):
        s = build_dataset([Entry([recording(format="bag").path], "GL", name="flight")], RIG, cfg, tmp_path / "ds")
    splits = {r.split for r in Dataset(s.out).rows}
    assert len(splits) >= 2
    # on the command line the warning is one line, as errors are
    res = _cli("build-dataset", recording(format="bag").path, "--subset", "GL", "--k", "10", "--split-by-frame",
               "--out", tmp_path / "cli")
    assert res.returncode == 0, res.stderr
    warning = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(warning) == 1 and warning[0].startswith("fusion: warning: splitting by frame")


# -- bad input -----------------------------------------------------------------------------------

def _rewrite(src: Path, dst: Path, edit) -> None:
    """Copy a ROS1 bag (and its sidecar) message by message; ``edit(topic, log_ns, data)`` returns
    a list of (log_ns, data)."""
    side = Path(str(src).replace(".bag", ".truth.json"))
    Path(str(dst).replace(".bag", ".truth.json")).write_text(side.read_text())
    store = MessageEncoder("ros1").store
    with Ros1Reader(src) as reader, Ros1Writer(dst) as writer:
        conns = {}
        for c in reader.connections:
            conns[c.id] = writer.add_connection(c.topic, c.msgtype, typestore=store)
        for c, log_ns, data in reader.messages():
            for t, d in edit(c.topic, log_ns, bytes(data)):
                writer.write(conns[c.id], t, d)


def _livox(data: bytes, xyz: np.ndarray | None = None, stamp: int | None = None) -> bytes:
    """A Livox scan re-encoded with other points or another stamp."""
    cloud = decode_livox(data, cdr=False)
    pts = cloud.xyz if xyz is None else xyz
    arr = np.zeros(len(pts), CUSTOM_POINT_ROS1)
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if xyz is None:
        arr["offset_time"] = cloud.offsets_ns
    s = cloud.stamp_ns if stamp is None else stamp
    return MessageEncoder("ros1").livox_custom(s, cloud.frame_id, 0, s, arr)


def test_bad_scans_and_stamps_are_survived_and_counted(recording, tmp_path):
    src = recording(format="bag", duration_s=2.0, seed=41).path
    lidar, cam = RIG.topics.lidar, RIG.topics.camera
    count = {"scan": 0, "frame": 0}

    def edit(topic, log_ns, data):
        if topic == lidar:
            count["scan"] += 1
            n = count["scan"]
            if n == 50:  # an empty scan
                return [(log_ns, _livox(data, np.zeros((0, 3), np.float32)))]
            if n == 60:  # NaN and inf points
                cloud = decode_livox(data, cdr=False)
                xyz = cloud.xyz.copy()
                xyz[:100] = np.nan
                xyz[100:110, 1] = np.inf
                return [(log_ns, _livox(data, xyz))]
            if n == 70:  # a scan whose stamp goes back in time (logged in order)
                cloud = decode_livox(data, cdr=False)
                return [(log_ns, _livox(data, stamp=cloud.stamp_ns - 25_000_000))]
            if n == 80:  # the same scan twice
                return [(log_ns, data), (log_ns + 1, data)]
        if topic == cam:
            count["frame"] += 1
            if count["frame"] == 12:  # a frame recorded twice
                return [(log_ns, data), (log_ns + 1000, data)]
        return [(log_ns, data)]

    dst = tmp_path / "bad.bag"
    _rewrite(src, dst, edit)
    s = _build([dst], tmp_path / "ds")
    job = s.jobs[0]
    assert job.skipped.get("duplicate_stamp") == 1 and job.skipped.get("duplicate_scan") == 1
    assert job.dropped_points.get("nonfinite", 0) >= 110
    ds = Dataset(s.out)
    assert len(ds.rows) >= 10
    for r in ds.rows:
        assert np.isfinite(ds.load(r).xyz).all()
    report = json.loads((s.out / "build_report.json").read_text())
    assert report["skipped"]["duplicate_stamp"] == 1


def test_pose_gap_skips_the_frames_in_it(recording, tmp_path):
    src = recording(format="bag", duration_s=2.0, seed=42).path
    t0 = None

    def edit(topic, log_ns, data):
        nonlocal t0
        t0 = log_ns if t0 is None else t0
        if topic == RIG.topics.pose and 0.9e9 <= log_ns - t0 <= 1.6e9:
            return []
        return [(log_ns, data)]

    dst = tmp_path / "gap.bag"
    _rewrite(src, dst, edit)
    s = _build([dst], tmp_path / "ds")
    assert s.skipped.get("no_pose", 0) >= 3
    assert "no pose" in s.jobs[0].examples["no_pose"]
    ok = _build([src], tmp_path / "ok")
    assert s.samples == ok.samples - s.skipped["no_pose"]


def test_truncated_bag_builds_what_is_before_the_damage(recording, tmp_path):
    src = recording(format="bag", duration_s=2.0, seed=43).path
    data = src.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    (tmp_path / "cut.truth.json").write_text(Path(str(src).replace(".bag", ".truth.json")).read_text())
    out = tmp_path / "ds"
    res = _cli("-q", "build-dataset", cut, "--subset", "GL", "--split", "train", "--k", "10", "--out", out)
    assert res.returncode == 2
    assert "cut.bag" in res.stderr and "byte" in res.stderr
    ds = Dataset(out)  # what was readable is a complete dataset
    whole = _build([src], tmp_path / "whole", name="cut")
    assert 0 < len(ds.rows) < whole.samples
    assert [r.id for r in ds.rows] == [r.id for r in Dataset(whole.out).rows][: len(ds.rows)]


_PEAK_RSS = """
import resource, sys
from pathlib import Path
from fusion_data.dataset.advice import EmptyBuild
from fusion_data.dataset.build import build_dataset
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.manifest import Entry
from fusion_data.rig import load_rig
s = build_dataset([Entry([Path(sys.argv[1])], "GL", "train")], load_rig("bit-mid40-zed2"), BuildConfig(k=40),
                  Path(sys.argv[2]))
print(s.samples, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


@pytest.mark.slow
def test_memory_stays_bounded_whatever_the_recording_length(recording, tmp_path):
    """Peak memory of a build does not grow with the recording: the buffers hold k scans and the pose window."""
    peaks = {}
    for seconds in (2.0, 10.0):
        rec = recording(format="bag", duration_s=seconds, seed=47).path
        res = subprocess.run([sys.executable, "-c", _PEAK_RSS, str(rec), str(tmp_path / f"ds{seconds}")],
                             capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        samples, peak_kb = map(int, res.stdout.split())
        peaks[seconds] = (samples, peak_kb / 1024)
    (n_short, short), (n_long, long) = peaks[2.0], peaks[10.0]
    assert n_long > 4 * n_short  # five times the recording (the first 0.4 s build no sample)
    assert long < short + 40, f"peak RSS {short:.0f} MB for 2 s, {long:.0f} MB for 10 s"


def test_missing_and_wrong_topics_are_explained(recording, tmp_path):
    rec = recording(format="bag").path
    rig_file = tmp_path / "rig.yaml"
    doc = yaml.safe_load(dump_yaml(RIG))
    doc["topics"]["lidar"] = "/livox/lidr"
    rig_file.write_text(yaml.safe_dump(doc))
    res = _cli("build-dataset", rec, "--subset", "GL", "--rig", rig_file, "--out", tmp_path / "a")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "'/livox/lidr' is not in the recording" in res.stderr and "right type: /livox/lidar" in res.stderr
    assert str(rec) in res.stderr and not (tmp_path / "a").exists()  # names the file; nothing written
    doc["topics"]["lidar"] = RIG.topics.lidar
    doc["topics"]["pose"] = RIG.topics.imu
    rig_file.write_text(yaml.safe_dump(doc))
    res = _cli("build-dataset", rec, "--subset", "GL", "--rig", rig_file, "--out", tmp_path / "b")
    assert res.returncode == 2 and "is sensor_msgs/msg/Imu, expected one of" in res.stderr
    assert "/mavros/local_position/pose" in res.stderr  # suggested


def test_wrong_image_size_is_reported(recording, tmp_path):
    doc = yaml.safe_load(dump_yaml(RIG))
    doc["camera"]["width"] = 640
    from fusion_data.config import validate
    from fusion_data.rig import Rig

    rig = validate(Rig, doc, "test rig")
    with pytest.raises(EmptyBuild) as err:
        build_dataset([Entry([recording(format="bag").path], "GL", "train")], rig, FAST, tmp_path / "ds")
    message = str(err.value)
    assert "no sample written" in message and "the image size differs from the rig's camera" in message
    assert "672x376" in message and "640x376" in message and "fusion rig init" in message


def test_manifest_naming_a_missing_file(tmp_path):
    m = tmp_path / "flights.yaml"
    m.write_text("- {path: nowhere.bag, subset: GL}\n")
    res = _cli("build-dataset", "--manifest", m, "--out", tmp_path / "ds")
    assert res.returncode == 2 and "nowhere.bag does not exist" in res.stderr and "entry 1" in res.stderr
