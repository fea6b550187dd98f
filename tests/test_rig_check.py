"""Checking a rig against a recording (fusion_data.rig_check): the right rig passes, each wrong number is named.

The synthetic recordings are made with bit-mid40-zed2, so that rig is right
for them; each test changes one thing in a copy of it.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from fusion_data.errors import InputError, StateError
from fusion_data.rig import Camera, Rig, load_rig
from fusion_data.rig_check import camera_info_problems, check_rig
from fusion_data.rig_draft import draft_rig

RIG = load_rig("bit-mid40-zed2")


@pytest.fixture(scope="module", params=["bag", "mcap"])
def synth(request, recording) -> Path:
    """A 1 s synthetic recording: ROS1 bag, or ROS2 bag folder with MCAP storage."""
    return recording(duration_s=1.0, seed=1, format=request.param).path


@pytest.fixture(scope="module")
def bag(recording) -> Path:
    return recording(duration_s=1.0, seed=1, format="bag").path


def changed(**sections: dict) -> Rig:
    """The paper's rig with some keys of some sections replaced."""
    data = RIG.model_dump()
    for name, values in sections.items():
        data[name] = {**data[name], **values}
    return Rig.model_validate(data)


def test_the_right_rig_has_no_problems_and_an_overlay(synth, tmp_path):
    out = tmp_path / "overlay.png"
    check = check_rig([synth], RIG, out)
    assert check.problems == []
    # the GL scenario flies no distractor: its topic is missing, which for an optional topic is a warning
    assert len(check.warnings) == 1 and check.warnings[0].startswith("distractor_pose topic")
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (RIG.camera.height, RIG.camera.width, 3)
    assert check.overlay == out
    line = next(c for c in check.checked if c.startswith("overlay"))
    drawn = int(line.split(" with ")[1].split(" of ")[0].replace(",", ""))
    assert drawn > 1000
    assert check.lines()[0].endswith("0 problem(s), 1 warning(s)")


def test_a_drafted_rig_passes_its_own_check(synth, tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text(draft_rig([synth]).yaml_text())
    check = check_rig([synth], load_rig(path))
    assert (check.problems, check.warnings) == ([], [])


def test_cx_one_pixel_off_is_a_camera_problem(bag):
    params = list(RIG.camera.params)
    params[2] += 1.0
    check = check_rig([bag], changed(camera={"params": params}))
    assert [p for p in check.problems if "cx" in p] == [
        f"camera cx: rig {params[2]:g}, CameraInfo {RIG.camera.params[2]:g} (1.00 px apart) ({RIG.topics.camera_info})"]
    assert not any(p.startswith(("camera fx", "camera fy", "camera cy")) for p in check.problems)


def test_a_wrong_topic_is_named(bag):
    check = check_rig([bag], changed(topics={"lidar": "/velodyne_points", "pose": RIG.topics.imu}))
    assert any(p.startswith("lidar topic /velodyne_points is not in the recording") and "/livox/lidar" in p
               for p in check.problems)
    assert any(p.startswith(f"pose topic {RIG.topics.imu} is sensor_msgs/msg/Imu") for p in check.problems)


def test_rates_view_and_tf_are_compared(bag):
    T = RIG.extrinsics.model_dump()
    T["T_cam_lidar"]["t"] = [0.3, -0.06, 0.28]
    mid20 = {"model": None, "kind": "circular", "fov_deg": 20.0, "scan_rate_hz": 10.0}
    check = check_rig([bag], changed(camera={"rate_hz": 30.0}, lidar=mid20, extrinsics=T))
    problems, warnings = " | ".join(check.problems), " | ".join(check.warnings)
    # a 20 degree cone holds a Mid-40's returns only in part
    assert "returns of /livox/lidar lie outside the rig's field of view (circular, 20 deg cone" in problems
    assert "camera rate: rig 30 Hz" in warnings and "lidar rate: rig 10 Hz" in warnings
    assert "T_cam_lidar: TF (zed2_left_camera_optical_frame <- livox_frame (from /tf_static))" in warnings


def test_frame_ids_are_compared(bag):
    check = check_rig([bag], changed(frames={"camera": "camera_link", "lidar": "/livox_frame"}))
    assert check.problems == [f"camera frame: {RIG.topics.camera} says 'zed2_left_camera_optical_frame', "
                              "the rig's frames.camera is 'camera_link'"]  # a leading slash is no difference


def test_the_compressed_sibling_counts_as_the_camera(recording, tmp_path):
    jpeg = recording(duration_s=1.0, seed=1, format="bag", image="jpeg").path
    out = tmp_path / "overlay.png"
    check = check_rig([jpeg], RIG, out)
    assert check.problems == []
    topic = f"{RIG.topics.camera}/compressed"
    assert f"camera topic {topic} [sensor_msgs/msg/CompressedImage], 10 messages" in check.checked
    image = cv2.imread(str(out))
    assert image is not None and image.shape[:2] == (RIG.camera.height, RIG.camera.width)


def test_errors_name_the_file(bag, tmp_path):
    with pytest.raises(InputError, match=r"missing\.bag: no such recording"):
        check_rig([tmp_path / "missing.bag"], RIG)
    (tmp_path / "taken").mkdir()
    with pytest.raises(StateError, match="taken"):
        check_rig([bag], RIG, tmp_path / "taken")


def _info(camera: Camera, ros2: bool = False, **change: object) -> SimpleNamespace:
    model, D = camera.distortion
    fields = {"width": camera.width, "height": camera.height, "distortion_model": model, "D": list(D),
              "K": camera.K.ravel().tolist(), "P": np.hstack([camera.K, np.zeros((3, 1))]).ravel().tolist(), **change}
    return SimpleNamespace(**{(k.lower() if ros2 and len(k) == 1 else k): v for k, v in fields.items()})


def test_camera_info_problems():
    cam = Camera(model="OPENCV", width=640, height=480, params=[500, 501, 320, 240, -0.1, 0.02, 0.0, 0.0])
    assert camera_info_problems(cam, _info(cam)) == []
    assert camera_info_problems(cam, _info(cam, ros2=True)) == []
    K = cam.K.copy()
    K[1, 1] += 0.4  # within half a pixel
    K[0, 2] -= 0.6
    assert camera_info_problems(cam, _info(cam, ros2=True, K=K.ravel().tolist())) == \
        ["camera cx: rig 320, CameraInfo 319.4 (0.60 px apart)"]
    assert camera_info_problems(cam, _info(cam, D=[-0.1, 0.03, 0, 0, 0])) == ["camera k2: rig 0.02, CameraInfo 0.03"]
    fisheye = _info(cam, distortion_model="equidistant", D=[0.1, 0, 0, 0])
    assert camera_info_problems(cam, fisheye) == [
        "camera distortion: the rig's OPENCV is plumb_bob, CameraInfo's is equidistant"]
    assert camera_info_problems(cam, _info(cam, width=1280)) == ["camera size: rig 640x480, CameraInfo 1280x480"]
    assert camera_info_problems(cam, _info(cam, distortion_model="mystery"))[0].startswith("camera: CameraInfo")
