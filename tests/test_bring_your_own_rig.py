"""The README's "Bring your own rig", as a user runs it: a recording of another LiDAR (a spinning 32-beam
sensor), `fusion rig init`, `fusion rig check`, `fusion build-dataset`, `fusion train`, `fusion eval`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import yaml

from fusion_data.dataset.reader import Dataset
from fusion_data.rig import load_rig


def _cli(*args: object, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def spinning(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2.5 s recording of the synthetic flight with a Velodyne VLP-32C instead of the Mid-40."""
    out = tmp_path_factory.mktemp("vlp") / "vlp.bag"
    res = _cli("-q", "synth", out, "--duration", "2.5", "--seed", "3", "--lidar", "velodyne-vlp32c")
    assert res.returncode == 0, res.stderr
    return out


def test_rig_init_then_check_then_build_train_and_eval(spinning, tmp_path):
    rig = tmp_path / "rig.yaml"
    res = _cli("rig", "init", spinning, "-o", rig)
    assert res.returncode == 0, res.stderr
    assert "matches preset velodyne-vlp32c" in res.stdout and "next: fusion rig check" in res.stdout
    drafted = load_rig(rig)
    assert drafted.lidar.kind == "spinning" and drafted.lidar.beams == 32 and drafted.lidar.scan_rate_hz == 10
    again = _cli("rig", "init", spinning, "-o", rig)
    assert again.returncode == 2 and "--overwrite" in again.stderr  # a written rig is never replaced silently

    overlay = tmp_path / "overlay.png"
    res = _cli("rig", "check", spinning, "--rig", rig, "--overlay", overlay)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 problem(s)" in res.stdout
    image = cv2.imread(str(overlay))
    assert image is not None and image.shape[:2] == (drafted.camera.height, drafted.camera.width)
    wrong = _cli("rig", "check", spinning, "--rig", "bit-mid40-zed2")
    assert wrong.returncode == 1 and "outside the rig's field of view" in wrong.stdout
    assert "lidar rate: rig 100 Hz" in wrong.stdout

    # 400 ms at 10 Hz: 4 scans per frame (k follows the drafted rate, not the Mid-40's 40)
    ds = tmp_path / "ds"
    res = _cli("build-dataset", spinning, "--rig", rig, "--subset", "GL", "--split", "train", "--out", ds)
    assert res.returncode == 0, res.stderr
    assert yaml.safe_load((ds / "dataset.yaml").read_text())["build"]["k"] == 4
    data = Dataset(ds)
    assert len(data.rows) >= 15 and min(r.xyz_pixels for r in data.rows) > 1000

    run = tmp_path / "run"
    res = _cli("train", ds, "--model", "nano", "--config", "cpu", "--imgsz", "96x64", "--epochs", "1",
               "--modality", "xyz", "-o", run)
    assert res.returncode == 0, res.stderr
    res = _cli("eval", run / "best.pt", "--data", ds, "--split", "train", "--out", tmp_path / "eval")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "eval" / "results.json").is_file()


def test_rig_init_names_what_is_missing(tmp_path):
    res = _cli("rig", "init", tmp_path / "nowhere.bag", "-o", tmp_path / "rig.yaml")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "nowhere.bag" in res.stderr and not (tmp_path / "rig.yaml").exists()
