"""``fusion detect`` end to end on a small trained model: every output read back, and its bad inputs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from fusion_data.config import dump_yaml
from fusion_data.rig import load_rig


def _cli(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=600)


def _rig_with(folder: Path, role: str, topic: str) -> Path:
    """The paper's rig as a file, with the topic of ``role`` changed."""
    doc = yaml.safe_load(dump_yaml(load_rig("bit-mid40-zed2")))
    doc["topics"][role] = topic
    path = folder / "rig.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.fixture(scope="module")
def detected(recording, overfit_run, tmp_path_factory) -> tuple[Path, Path, subprocess.CompletedProcess]:
    """The overfit model on the recording its eight training samples came from."""
    rec = recording(duration_s=3.0, seed=1).path
    out = tmp_path_factory.mktemp("detect") / "out"
    res = _cli("detect", rec, "--model", overfit_run[0] / "best.pt", "--out", out, "--video", out / "video.mp4",
               "--mcap", out / "run.mcap")
    return rec, out, res


def test_detect_writes_every_output_and_they_read_back(detected):
    rec, out, res = detected
    assert res.returncode == 0, res.stderr
    lines = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
    assert len(lines) == 30  # every camera frame of the 3 s recording at 10 Hz
    stamps = [line["stamp_ns"] for line in lines]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    found = [line for line in lines if line["detections"]]
    assert len(found) >= 8, "the overfit model finds the target in the frames it was trained on"
    for line in found:
        d = line["detections"][0]
        x0, y0, x1, y1 = d["box"]
        assert 0 <= x0 < x1 <= 672 and 0 <= y0 < y1 <= 376 and 0 < d["score"] <= 1 and len(d["sigma"]) == 4
        assert line["sample_id"] == f"{line['recording']}_{line['stamp_ns']}"
    coco = json.loads((out / "detections.coco.json").read_text())
    assert len(coco) == sum(len(line["detections"]) for line in lines)
    assert {c["image_id"] for c in coco} <= set(range(1, len(lines) + 1))
    with open(out / "track.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["kind"] for r in rows} == {"predict", "update"}
    assert all(np.isfinite([float(r[k]) for k in ("x", "y", "z", "var_x", "var_y", "var_z")]).all() for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 30 and summary["with_estimate"] >= 8
    assert set(summary["ms_per_frame"]) == {"pc_pre", "detector", "algorithm1", "vekf"}
    table = summary["table4"][rec.stem]
    assert max(table["vekf"]["rmse"]) < 0.5  # metres, world frame
    # Algorithm 1's raw updates: most on the target; a few may take a background cluster (the first isolated
    # one behind a target with too few returns in its box), which the vEKF's gate keeps out
    errors = [np.linalg.norm(np.subtract(x["algorithm1"], x["truth"])) for x in lines if x["algorithm1"]]
    assert len(errors) == table["algorithm1"]["n"] and np.median(errors) < 0.1
    assert np.mean(np.array(errors) < 0.5) >= 0.8, errors
    assert "vEKF RMSE x/y/z" in res.stdout
    video = cv2.VideoCapture(str(out / "video.mp4"))
    assert video.isOpened() and int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == sum(1 for x in lines if not x["skip"])
    ok, frame = video.read()
    assert ok and frame.shape == (376, 672, 3)
    from mcap.reader import make_reader

    with open(out / "run.mcap", "rb") as f:
        counts: dict[str, int] = {}
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts["/camera/image/compressed"] == sum(1 for x in lines if not x["skip"])
    assert counts["/target/track"] == len(rows)


def test_positions_follow_the_target_truth(detected):
    _, out, _ = detected
    lines = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
    positions = np.array([line["position"] for line in lines if line["position"] is not None])
    assert len(positions) >= 8 and np.ptp(positions, axis=0).max() < 1.0  # a hovering target stays put


def test_a_recording_without_velocity_still_detects(recording, overfit_run, tmp_path):
    rec = recording(duration_s=3.0, seed=1).path
    rig = _rig_with(tmp_path, "velocity", "/no/velocity")
    res = _cli("detect", rec, "--model", overfit_run[0] / "best.pt", "--out", tmp_path / "out", "--rig", rig)
    assert res.returncode == 0, res.stderr
    assert res.stderr.count("fusion: warning:") == 1 and "vEKF is off" in res.stderr
    assert (tmp_path / "out" / "track.csv").read_text().splitlines() == [
        "recording,stamp_ns,x,y,z,var_x,var_y,var_z,kind"]
    lines = (tmp_path / "out" / "detections.jsonl").read_text().splitlines()
    assert len(lines) == 30 and any(json.loads(x)["position"] for x in lines)  # Algorithm 1's own positions


def test_a_model_the_recording_cannot_feed_is_refused(recording, overfit_run, tmp_path):
    rec = recording(duration_s=3.0, seed=1).path
    rig = _rig_with(tmp_path, "lidar", "/no/lidar")
    res = _cli("detect", rec, "--model", overfit_run[0] / "best.pt", "--out", tmp_path / "out", "--rig", rig)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "/no/lidar" in res.stderr and str(rec) in res.stderr


def test_a_damaged_recording_gives_what_is_before_the_damage(recording, overfit_run, tmp_path):
    rec = recording(duration_s=3.0, seed=1).path
    cut = tmp_path / "cut.bag"
    data = rec.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    res = _cli("detect", cut, "--model", overfit_run[0] / "best.pt", "--out", tmp_path / "out")
    assert res.returncode == 2 and "fusion: error:" in res.stderr
    lines = (tmp_path / "out" / "detections.jsonl").read_text().splitlines()
    assert 5 < len(lines) < 30 and all(json.loads(x) for x in lines)


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_a_stopped_detect_leaves_whole_lines(recording, overfit_run, tmp_path, how):
    import os
    import signal
    import time

    rec = recording(duration_s=6.0, seed=4).path
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "fusion_cli.cli", "detect", rec, "--model",
                             overfit_run[0] / "best.pt", "--out", out, "--batch", "1"],
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    jsonl = out / "detections.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and (
            not jsonl.exists() or jsonl.read_text().count("\n") < 5):
        time.sleep(0.05)
    assert proc.poll() is None, "detect ended before it could be stopped"
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "fusion: interrupted: detect stopped after" in stderr
    text = jsonl.read_text()
    assert text.endswith("\n") and all(json.loads(line) for line in text.splitlines())
    rows = (out / "track.csv").read_text()
    assert rows.endswith("\n") and all(len(r.split(",")) == 9 for r in rows.splitlines())
