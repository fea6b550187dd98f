"""``fusion inspect`` and its helpers on a dataset built from a synthetic recording.

Every number of the report is checked against a count made here from the
files themselves (samples.csv read with csv, label files parsed by hand, XYZ
PNGs read with OpenCV); the automatic-label geometry against the pinhole
formula.
"""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion_data.dataset.autolabel import project_target, target_points
from fusion_data.dataset.brightness import brightness_stats, suggest_subset
from fusion_data.dataset.build import build_dataset
from fusion_data.dataset.config import BuildConfig, TargetModel
from fusion_data.dataset.inspect import inspect_dataset, preview
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.reader import Dataset
from fusion_data.errors import InputError
from fusion_data.preprocess.camera import CameraModel
from fusion_data.rig import load_rig

ROOT = Path(__file__).resolve().parents[1]
RIG = load_rig("bit-mid40-zed2")
SUBSETS = ("GL", "LL", "CD", "GL-D")
SPLITS = ("train", "val", "test")


@pytest.fixture(scope="session")
def gl_dataset(recording, tmp_path_factory) -> Path:
    """A GL / train dataset built from a 1.5 s synthetic recording."""
    rec = recording(duration_s=1.5)
    out = tmp_path_factory.mktemp("inspect") / "ds"
    summary = build_dataset([Entry([rec.path], "GL", "train")], RIG, BuildConfig(), out)
    assert summary.samples > 3
    return out


def _rows(root: Path) -> list[dict]:
    with open(root / "samples.csv", newline="") as f:
        return list(csv.DictReader(f))


def _label_lines(root: Path, row: dict) -> list[list[float]]:
    text = (root / row["label"]).read_text()
    return [[float(v) for v in line.split()] for line in text.splitlines() if line.strip()]


def test_counts_match_samples_csv(gl_dataset):
    rows = _rows(gl_dataset)
    rep = inspect_dataset(Dataset(gl_dataset))
    assert rep.samples == len(rows)
    for sub in SUBSETS:
        for split in SPLITS:
            n = sum(1 for r in rows if r["subset"] == sub and r["split"] == split)
            assert rep.counts[sub][split] == n, (sub, split)
    assert rep.counts["GL"]["train"] == len(rows)


def test_boxes_and_widths_match_label_files(gl_dataset):
    rows = _rows(gl_dataset)
    width = 672
    per_sample = {"0": 0, "1": 0, "2": 0, "3+": 0}
    widths = {"0-10": 0, "10-20": 0, "20-40": 0, "40-80": 0, "80-160": 0, "160+": 0}
    edges = [(0, 10, "0-10"), (10, 20, "10-20"), (20, 40, "20-40"), (40, 80, "40-80"), (80, 160, "80-160"),
             (160, float("inf"), "160+")]
    n_boxes = 0
    for r in rows:
        lines = _label_lines(gl_dataset, r)
        assert int(r["n_boxes"]) == len(lines)
        per_sample[str(len(lines)) if len(lines) < 3 else "3+"] += 1
        for line in lines:
            w = line[3] * width
            widths[next(name for a, b, name in edges if a <= w < b)] += 1
            n_boxes += 1
    assert n_boxes > 0
    rep = inspect_dataset(Dataset(gl_dataset))
    assert rep.boxes_per_sample == per_sample
    assert rep.box_widths == widths


def test_xyz_coverage_and_boxes_with_lidar(gl_dataset):
    rows = _rows(gl_dataset)
    fractions = []
    with_lidar = total = 0
    for r in rows:
        png = cv2.imread(str(gl_dataset / r["xyz"]), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and png.shape == (376, 672, 3)
        valid = (png != 0).any(axis=2)
        fractions.append(valid.mean())
        assert int(r["xyz_pixels"]) == int(valid.sum())
        for _, cx, cy, w, h in _label_lines(gl_dataset, r):
            # pixel i spans [i - 0.5, i + 0.5]; the box [cx - w/2, cx + w/2] (0..1 = the image) meets the pixels
            # whose centre lies within half a pixel of it
            x0, x1 = (cx - w / 2) * 672 - 0.5, (cx + w / 2) * 672 - 0.5
            y0, y1 = (cy - h / 2) * 376 - 0.5, (cy + h / 2) * 376 - 0.5
            xs = np.arange(672)
            ys = np.arange(376)
            mx = (xs + 0.5 > x0) & (xs - 0.5 < x1)
            my = (ys + 0.5 > y0) & (ys - 0.5 < y1)
            total += 1
            with_lidar += bool(valid[np.ix_(my, mx)].any())
    rep = inspect_dataset(Dataset(gl_dataset))
    assert rep.xyz_coverage == pytest.approx(float(np.mean(fractions)), abs=1e-12)
    assert 0 < rep.xyz_coverage < 1
    assert 0.0 <= rep.boxes_with_lidar <= 1.0
    assert rep.boxes_with_lidar > 0.5  # the synthetic target sits in the LiDAR's field of view
    assert rep.boxes_with_lidar == pytest.approx(with_lidar / total)
    assert rep.checked == sum(1 for r in rows if int(r["n_boxes"]) > 0)


def test_text_report_mentions_every_subset(gl_dataset):
    rows = _rows(gl_dataset)
    text = inspect_dataset(Dataset(gl_dataset)).text()
    lines = text.splitlines()
    assert f"{len(rows)} samples" in lines[0]
    for sub in SUBSETS:
        row = [line for line in lines if line.split()[:1] == [sub]]
        assert len(row) == 1, sub
        expect = [str(len(rows)), "0", "0"] if sub == "GL" else ["0", "0", "0"]
        assert row[0].split()[1:] == expect
    assert any(all(s in line for s in SPLITS) for line in lines)


def test_preview_mosaic_size(gl_dataset, tmp_path):
    path = preview(Dataset(gl_dataset), tmp_path / "sub" / "p.png")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.uint8
    assert img.shape == (3 * int(376 * 0.5), int(2 * 672 * 0.5), 3)  # 3 GL tiles of RGB | XYZ at half size
    assert img.std() > 0


def test_inspect_empty_dataset(gl_dataset, tmp_path):
    root = tmp_path / "empty"
    root.mkdir()
    (root / "dataset.yaml").write_text((gl_dataset / "dataset.yaml").read_text())
    (root / "samples.csv").write_text((gl_dataset / "samples.csv").read_text().splitlines()[0] + "\n")
    rep = inspect_dataset(Dataset(root))
    assert rep.samples == 0 and rep.xyz_coverage == 0 and rep.boxes_with_lidar is None
    assert "no labelled boxes" in rep.text()
    assert "no samples" in rep.text()
    img = cv2.imread(str(preview(Dataset(root), tmp_path / "e.png")))
    assert img.shape == (188, 672, 3)


def test_duplicate_sample_ids_after_safe_name(recording, tmp_path):
    """Two recordings whose names differ only in characters safe_name replaces would share sample ids."""
    rec = recording(duration_s=1.5)
    entries = [Entry([rec.path], "GL", "train", name="flight a"), Entry([rec.path], "GL", "test", name="flight_a")]
    with pytest.raises(InputError, match="flight"):
        build_dataset(entries, RIG, BuildConfig(), tmp_path / "ds")


# -- brightness and subset suggestion ---------------------------------------------------------------------------

def test_brightness_and_suggested_subsets(recording):
    stats = {}
    for scenario in ("GL", "LL", "CD"):
        rec = recording(duration_s=1.5, scenario=scenario)
        stats[scenario] = brightness_stats([str(rec.path)], RIG)
        s = stats[scenario]
        assert s["frames"] == 12
        assert 0 <= s["p10"] <= s["mean"] <= s["p90"] <= 255
    assert stats["GL"]["mean"] > stats["LL"]["mean"] > stats["CD"]["mean"]
    assert suggest_subset(stats["GL"]) == "GL"
    assert suggest_subset(stats["CD"]) == "CD"
    assert suggest_subset(stats["LL"]) in ("LL", "CD")


def test_brightness_matches_images(recording):
    """The mean grey of the sampled frames, recomputed from the recording with rosbags."""
    from readback import reader_store
    from rosbags.highlevel import AnyReader

    rec = recording(duration_s=1.5, scenario="LL")
    greys = []
    with AnyReader([rec.path], default_typestore=reader_store(True)) as reader:
        conns = [c for c in reader.connections if c.topic == RIG.topics.camera]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            img = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, 4)
            greys.append(cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY))
    every = max(len(greys) // 12, 1)
    picked = greys[::every][:12]
    stats = brightness_stats([str(rec.path)], RIG)
    assert stats["frames"] == len(picked)
    assert stats["mean"] == pytest.approx(float(np.mean([g.mean() for g in picked])), rel=1e-9)


def test_suggest_subset_thresholds():
    assert suggest_subset({"mean": 200.0}) == "GL"
    assert suggest_subset({"mean": 1.0}) == "CD"
    assert suggest_subset({"mean": 30.0}) == "LL"


# -- the CLI ---------------------------------------------------------------------------------------------------

def _fusion(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *args], capture_output=True, text=True, check=False,
                          cwd=cwd, timeout=120)


def test_cli_inspect_prints_table_and_writes_preview(gl_dataset, tmp_path):
    out = tmp_path / "out.png"
    res = _fusion("inspect", str(gl_dataset), "--preview", str(out), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert any(line.split()[:4] == ["subset", "train", "val", "test"] for line in lines)
    for sub in SUBSETS:
        assert any(line.split()[:1] == [sub] for line in lines), sub
    assert "LiDAR coverage" in res.stdout
    img = cv2.imread(str(out))
    assert img is not None and img.shape == (564, 672, 3)


def test_cli_inspect_not_a_dataset(tmp_path):
    folder = tmp_path / "not-a-dataset"
    folder.mkdir()
    res = _fusion("inspect", str(folder), cwd=tmp_path)
    assert res.returncode == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fusion: error: ")
    assert "not-a-dataset" in err[0] and "dataset.yaml" in err[0]
    assert "Traceback" not in res.stderr + res.stdout


# -- automatic labels -------------------------------------------------------------------------------------------

ZED = CameraModel("PINHOLE", 672, 376, [264, 263.7, 343.76, 183.88])
# the target's body frame (x forward, y left, z up) seen from the camera (x right, y down, z forward)
R_CAM_TARGET = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _T(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@pytest.mark.parametrize("distance", [3.0, 10.0, 25.0])
def test_project_target_straight_ahead(distance):
    # a thin plate 0.5 m wide (target y) and 0.3 m high (target z), 2 cm deep (target x)
    model = TargetModel(kind="box", size=[0.02, 0.5, 0.3], center=[0.0, 0.0, 0.0])
    box = project_target(target_points(model), _T(R_CAM_TARGET, [0, 0, distance]), ZED, cls=0, min_box_px=1.0)
    assert box is not None and box.cls == 0
    assert (box.x0 + box.x1) / 2 == pytest.approx(343.76, abs=1e-6)
    assert (box.y0 + box.y1) / 2 == pytest.approx(183.88, abs=1e-6)
    near = distance - 0.01  # the near face is the widest
    assert box.width == pytest.approx(264 * 0.5 / near, rel=1e-9)
    assert box.height == pytest.approx(263.7 * 0.3 / near, rel=1e-9)
    assert box.width == pytest.approx(264 * 0.5 / distance, rel=0.01)  # f * size / distance


def test_project_target_off_axis():
    model = TargetModel(kind="box", size=[0.02, 0.4, 0.4], center=[0.0, 0.0, 0.0])
    # 1 m to the right and 0.5 m up at 8 m: u = cx + f X / Z, v = cy + f Y / Z
    box = project_target(target_points(model), _T(R_CAM_TARGET, [1.0, -0.5, 8.0]), ZED)
    near, far = 8.0 - 0.01, 8.0 + 0.01  # each edge comes from the face that pushes it outwards
    assert box.x0 == pytest.approx(343.76 + 264 * 0.8 / far, rel=1e-9)
    assert box.x1 == pytest.approx(343.76 + 264 * 1.2 / near, rel=1e-9)
    assert box.y0 == pytest.approx(183.88 + 263.7 * -0.7 / near, rel=1e-9)
    assert box.y1 == pytest.approx(183.88 + 263.7 * -0.3 / far, rel=1e-9)


def test_project_target_behind_or_outside():
    model = TargetModel(kind="box", size=[0.02, 0.5, 0.3], center=[0.0, 0.0, 0.0])
    pts = target_points(model)
    assert project_target(pts, _T(R_CAM_TARGET, [0, 0, -10.0]), ZED) is None
    assert project_target(pts, _T(R_CAM_TARGET, [0, 0, 0.005]), ZED) is None  # straddles the camera plane
    assert project_target(pts, _T(R_CAM_TARGET, [0, 0, 2000.0]), ZED) is None  # under min_box_px
    assert project_target(pts, _T(R_CAM_TARGET, [200.0, 0, 10.0]), ZED) is None  # far off the image


def test_target_points_box_corners():
    model = TargetModel(kind="box", size=[0.4, 0.6, 0.2], center=[1.0, -2.0, 0.5])
    pts = target_points(model)
    assert pts.shape == (8, 3)
    expect = {(round(1.0 + sx * 0.2, 9), round(-2.0 + sy * 0.3, 9), round(0.5 + sz * 0.1, 9))
              for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)}
    assert {tuple(round(float(v), 9) for v in p) for p in pts} == expect


def test_target_points_quadrotor_extent():
    model = TargetModel()
    pts = target_points(model)
    # four rotor rims of rotor_radius around motors at motor_radius on the diagonals (X configuration)
    reach = model.motor_radius / np.sqrt(2) + model.rotor_radius
    assert np.abs(pts[:, :2]).max() == pytest.approx(reach, abs=1e-9)
    assert np.hypot(pts[:, 0], pts[:, 1]).max() == pytest.approx(model.motor_radius + model.rotor_radius, abs=1e-9)
    assert pts[:, 2].min() == pytest.approx(model.bottom_z) and pts[:, 2].max() == pytest.approx(model.top_z)
