"""fusion_data.rig: the shipped preset against the authors' published numbers, the rig's own checks
(rotations, camera parameters, projection matrices) with messages that name the file and key, round trips."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import yaml

from fusion_data.camera_models import CAMERA_MODELS
from fusion_data.config import dump_yaml
from fusion_data.errors import ConfigError
from fusion_data.rig import Camera, Rig, load_rig

ROOT = Path(__file__).resolve().parents[1]
PRESET = "bit-mid40-zed2"
PRESET_FILE = ROOT / "configs" / "rig" / f"{PRESET}.yaml"

# the authors' public ROS node, copied by hand (the reference, not read from the code)
PAPER_SIZE = (672, 376)
PAPER_K = (264.0, 263.7, 343.76, 183.88)  # fx, fy, cx, cy
PAPER_R = [[0.01010, -0.99880, 0.04791], [-0.19554, -0.04896, -0.97947], [0.98064, 0.00053, -0.19580]]
PAPER_T = [0.15531, -0.05984, 0.28375]
PAPER_CAMERA_TOPIC = "/zed2/zed_node/left/image_rect_color"
PAPER_LIDAR_TOPIC = "/livox/lidar"
PAPER_POSE_TOPIC = "/mavros/local_position/pose"
PAPER_VELOCITY_TOPIC = "/mavros/local_position/velocity_body"



def _preset_data() -> dict:
    return yaml.safe_load(PRESET_FILE.read_text(encoding="utf-8"))


def _write(path: Path, data: object) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def _config_error(path: Path) -> str:
    """Load ``path`` as a rig, expect a ConfigError, return its message."""
    with pytest.raises(ConfigError) as info:
        load_rig(path)
    msg = str(info.value)
    assert str(path) in msg, f"message does not name the file: {msg}"
    assert "\n" not in msg, f"message is not one line: {msg!r}"
    return msg


# -- the preset --------------------------------------------------------------------------------


def _check_paper_numbers(rig: Rig) -> None:
    cam = rig.camera
    assert (cam.width, cam.height) == PAPER_SIZE
    assert cam.model == "PINHOLE"
    assert tuple(cam.params) == pytest.approx(PAPER_K, abs=1e-12)
    assert cam.rate_hz == pytest.approx(10.0)
    assert cam.encoding == "bgra8"
    K = cam.K
    assert K.shape == (3, 3)
    np.testing.assert_allclose(K, [[264.0, 0, 343.76], [0, 263.7, 183.88], [0, 0, 1]], atol=1e-12)
    name, D = cam.distortion  # rectified image: no distortion
    assert name == "plumb_bob"
    np.testing.assert_array_equal(D, np.zeros(5))

    assert rig.topics.camera == PAPER_CAMERA_TOPIC
    assert rig.topics.lidar == PAPER_LIDAR_TOPIC
    assert rig.topics.pose == PAPER_POSE_TOPIC
    assert rig.topics.velocity == PAPER_VELOCITY_TOPIC

    assert rig.lidar.fov_deg == pytest.approx(38.4)
    assert rig.lidar.points_per_second == 100_000
    assert rig.lidar.scan_rate_hz == pytest.approx(100.0)

    np.testing.assert_allclose(rig.extrinsics.T_cam_lidar.R, PAPER_R, atol=1e-12)
    np.testing.assert_allclose(rig.extrinsics.T_cam_lidar.t, PAPER_T, atol=1e-12)
    # body to LiDAR is not published: identity by default
    np.testing.assert_allclose(rig.extrinsics.T_body_lidar.matrix(), np.eye(4), atol=1e-12)


def test_preset_loads_by_name_with_the_paper_numbers():
    rig = load_rig(PRESET)
    assert rig.name == PRESET
    _check_paper_numbers(rig)


def test_preset_loads_by_name_with_yaml_suffix():
    assert load_rig(f"{PRESET}.yaml") == load_rig(PRESET)


def test_preset_loads_by_path(tmp_path):
    by_name = load_rig(PRESET)
    assert load_rig(PRESET_FILE) == by_name
    assert load_rig(str(PRESET_FILE)) == by_name
    copied = tmp_path / "my-rig.yaml"  # an unrelated folder and file name
    shutil.copyfile(PRESET_FILE, copied)
    rig = load_rig(copied)
    assert rig == by_name
    _check_paper_numbers(rig)


def test_extrinsic_matrix_is_a_proper_rotation_close_to_the_config():
    T = load_rig(PRESET).extrinsics.T_cam_lidar.matrix()
    assert T.shape == (4, 4)
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(R - np.asarray(PAPER_R)).max() < 1e-4
    np.testing.assert_allclose(T[:3, 3], PAPER_T, atol=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    # the LiDAR x axis looks forward, about 11 degrees above the camera axis
    # (optical frame: z forward, y down)
    x_lidar_in_cam = R[:, 0]
    tilt = math.degrees(math.acos(x_lidar_in_cam[2]))
    assert 10.0 < tilt < 12.5
    assert x_lidar_in_cam[1] < 0  # above: towards -y


def test_extrinsic_maps_a_lidar_point_into_the_camera():
    """T_cam_lidar maps LiDAR points into the camera: a point 10 m ahead of the LiDAR is in the image."""
    rig = load_rig(PRESET)
    T = rig.extrinsics.T_cam_lidar.matrix()
    p_cam = T @ np.array([10.0, 0.0, 0.0, 1.0])
    expected = np.asarray(PAPER_R) @ [10.0, 0.0, 0.0] + np.asarray(PAPER_T)
    np.testing.assert_allclose(p_cam[:3], expected, atol=1e-3)
    uv, _ = cv2.projectPoints(p_cam[None, :3], np.zeros(3), np.zeros(3), rig.camera.K, np.zeros(5))
    u, v = uv.ravel()
    assert 0 <= u < PAPER_SIZE[0] and 0 <= v < PAPER_SIZE[1]
    assert v < PAPER_SIZE[1] / 2  # above the image centre


# -- error messages ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "parent, typo, right",
    [
        (("camera",), "widht", "width"),
        (("extrinsics",), "T_cam_lidr", "T_cam_lidar"),
        ((), "topcs", "topics"),
        (("lidar",), "scan_rate", "scan_rate_hz"),
    ],
)
def test_typo_key_names_file_and_path_and_suggests(tmp_path, parent, typo, right):
    data = _preset_data()
    node = data
    for key in parent:
        node = node[key]
    node[typo] = node.pop(right)  # the typo a person makes: the right key misspelled
    path = _write(tmp_path / "rig.yaml", data)
    msg = _config_error(path)
    dotted = ".".join((*parent, typo))
    assert f"{path}: {dotted}: unknown key; did you mean '{right}'?" in msg, msg


def test_unknown_key_without_a_close_match_lists_the_valid_keys(tmp_path):
    data = _preset_data()
    data["camera"]["fxx"] = 264.0
    path = _write(tmp_path / "rig.yaml", data)
    msg = _config_error(path)
    assert f"{path}: camera.fxx: unknown key" in msg
    for key in ("width", "height", "params", "model"):
        assert key in msg


def test_deep_typo_names_the_full_dotted_path(tmp_path):
    data = _preset_data()
    data["extrinsics"]["T_body_lidar"]["tt"] = data["extrinsics"]["T_body_lidar"].pop("t")
    path = _write(tmp_path / "rig.yaml", data)
    msg = _config_error(path)
    assert f"{path}: extrinsics.T_body_lidar.tt: unknown key; did you mean 't'?" in msg


def test_wrong_type_names_the_key(tmp_path):
    data = _preset_data()
    data["camera"]["width"] = "abc"
    path = _write(tmp_path / "rig.yaml", data)
    msg = _config_error(path)
    assert f"{path}: camera.width:" in msg
    assert "'abc'" in msg


@pytest.mark.parametrize("width", [0, -672])
def test_non_positive_image_size_is_rejected(tmp_path, width):
    data = _preset_data()
    data["camera"]["width"] = width
    msg = _config_error(_write(tmp_path / "rig.yaml", data))
    assert "camera.width" in msg


@pytest.mark.parametrize("parent, key", [(("topics",), "lidar"), (("camera",), "params"), ((), "extrinsics")])
def test_missing_required_key_is_named(tmp_path, parent, key):
    data = _preset_data()
    node = data
    for k in parent:
        node = node[k]
    del node[key]
    path = _write(tmp_path / "rig.yaml", data)
    msg = _config_error(path)
    assert f"{path}: {'.'.join((*parent, key))}:" in msg
    assert "required" in msg.lower()


@pytest.mark.parametrize(
    "R",
    [
        [[1, 0, 0], [0, 1, 0], [0, 0, 2]],  # scaled
        [[1, 0, 0], [0, 1, 0], [0, 0, -1]],  # reflection: orthonormal but det -1
        [[0.5, 0, 0], [0, 0.5, 0], [0, 0, 0.5]],
        [[1, 0.01, 0], [0, 1, 0], [0, 0, 1]],  # sheared beyond the tolerance
        [[1, 0, 0], [0, 1, 0]],  # not 3x3
    ],
)
def test_non_rotation_is_rejected(tmp_path, R):
    data = _preset_data()
    data["extrinsics"]["T_cam_lidar"]["R"] = R
    msg = _config_error(_write(tmp_path / "rig.yaml", data))
    assert "extrinsics.T_cam_lidar.R" in msg


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("field", ["R", "t"])
def test_non_finite_extrinsic_is_rejected(tmp_path, field):
    path = tmp_path / "rig.yaml"
    text = PRESET_FILE.read_text(encoding="utf-8")
    if field == "R":
        text = text.replace("R: [[0.01010, -0.99880, 0.04791]", "R: [[.nan, -0.99880, 0.04791]")
    else:
        text = text.replace("t: [0.15531, -0.05984, 0.28375]", "t: [.nan, -0.05984, 0.28375]")
    assert ".nan" in text
    path.write_text(text, encoding="utf-8")
    assert f"extrinsics.T_cam_lidar.{field}" in _config_error(path)


@pytest.mark.parametrize("model", CAMERA_MODELS)
def test_number_of_camera_params_follows_colmap(tmp_path, model):
    """The parameter count of each model comes from pycolmap; one more or one less is an error."""
    n = len(pycolmap.Camera.create_from_model_name(0, model, 300.0, 640, 480).params)
    one_focal = model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
    params = ([300.0, 320.0, 240.0] if one_focal else [300.0, 301.0, 320.0, 240.0]) + [0.0] * 12
    params = params[:n]
    assert len(Camera(model=model, width=640, height=480, params=params).params) == n
    for wrong in (params[:-1], [*params, 0.0]):
        data = _preset_data()
        data["camera"]["model"] = model
        data["camera"]["params"] = wrong
        msg = _config_error(_write(tmp_path / f"rig-{len(wrong)}.yaml", data))
        assert "camera" in msg and model in msg and str(n) in msg, msg


@pytest.mark.parametrize("fx", [0.0, -264.0, float("nan")])
def test_bad_focal_length_is_rejected(tmp_path, fx):
    data = _preset_data()
    data["camera"]["params"][0] = fx
    assert "camera" in _config_error(_write(tmp_path / "rig.yaml", data))


def test_empty_file_is_rejected(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("", encoding="utf-8")
    msg = _config_error(path)
    # names what is missing
    for key in ("name", "topics", "camera", "extrinsics"):
        assert f"{path}: {key}:" in msg
    assert "required" in msg.lower()


# -- round trips -------------------------------------------------------------------------------


def test_rig_round_trip(tmp_path):
    rig = load_rig(PRESET)
    path = tmp_path / "dumped.yaml"
    path.write_text(dump_yaml(rig), encoding="utf-8")
    assert load_rig(path) == rig


def test_modified_rig_round_trip(tmp_path):
    """A rig with distortion, optional topics left out and a rotated body extrinsic survives dump and load."""
    data = _preset_data()
    data["camera"].update(model="FULL_OPENCV", params=[500.5, 501.25, 320.125, 240.0625, 0.1, -0.02, 1e-3, -2e-3,
                                                      3e-4, 0.01, -0.005, 1e-5], rate_hz=15, encoding="rgb8")
    del data["topics"]["imu"], data["topics"]["distractor_pose"]
    a = math.radians(30)
    data["extrinsics"]["T_body_lidar"] = {"R": [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0],
                                                [0, 0, 1]], "t": [0.1, -0.2, 0.3]}
    data["time_offsets"] = {"camera_ns": -30_000_000, "lidar_ns": 1234, "pose_ns": 2**40}
    rig = load_rig(_write(tmp_path / "modified.yaml", data))
    assert rig.topics.imu is None
    path = tmp_path / "dumped.yaml"
    path.write_text(dump_yaml(rig), encoding="utf-8")
    again = load_rig(path)
    assert again == rig
    assert again.time_offsets.pose_ns == 2**40


# -- T_cam_lidar as a projection matrix ----------------------------------------------------------


def _with_projection(data: dict, P: np.ndarray) -> dict:
    data["extrinsics"]["T_cam_lidar"] = {"P": np.asarray(P).tolist()}
    return data


def test_projection_matrix_gives_the_same_transform(tmp_path):
    rig = load_rig(PRESET)
    P = 3.5 * rig.camera.K @ rig.extrinsics.T_cam_lidar.matrix()[:3]  # P is defined up to scale
    again = load_rig(_write(tmp_path / "rig.yaml", _with_projection(_preset_data(), P)))
    np.testing.assert_allclose(again.extrinsics.T_cam_lidar.matrix(), rig.extrinsics.T_cam_lidar.matrix(), atol=1e-9)
    path = tmp_path / "dumped.yaml"
    path.write_text(dump_yaml(again), encoding="utf-8")
    assert load_rig(path) == again


def test_bad_projection_matrix_names_the_file_and_key(tmp_path):
    msg = _config_error(_write(tmp_path / "rig.yaml", _with_projection(_preset_data(), np.zeros((3, 4)))))
    assert "extrinsics.T_cam_lidar.P" in msg and "rank 3" in msg


def test_projection_matrix_of_another_camera_is_refused(tmp_path):
    rig = load_rig(PRESET)
    K = rig.camera.K * [[1.1], [1.0], [1.0]]
    msg = _config_error(_write(tmp_path / "rig.yaml",
                               _with_projection(_preset_data(), K @ rig.extrinsics.T_cam_lidar.matrix()[:3])))
    assert "implies K" in msg


def test_projection_matrix_and_rotation_together_are_refused(tmp_path):
    data = _preset_data()
    rig = load_rig(PRESET)
    data["extrinsics"]["T_cam_lidar"]["P"] = (rig.camera.K @ rig.extrinsics.T_cam_lidar.matrix()[:3]).tolist()
    assert "either R and t, or P" in _config_error(_write(tmp_path / "rig.yaml", data))


def test_the_rig_takes_every_encoding_the_decoder_reads():
    from types import SimpleNamespace

    import numpy as np

    from fusion_data.camera_models import IMAGE_ENCODINGS
    from fusion_data.config import validate
    from fusion_data.errors import ConfigError
    from fusion_data.ingest.decode import image_to_bgr

    doc = load_rig("bit-mid40-zed2").model_dump(mode="json")
    for enc in IMAGE_ENCODINGS:
        doc["camera"]["encoding"] = enc
        assert validate(Rig, doc, "rig.yaml").camera.encoding == enc
        ch = {"bgra8": 4, "rgba8": 4, "bgr8": 3, "rgb8": 3}.get(enc, 1) * (2 if enc == "mono16" else 1)
        msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0)), height=4, width=6,
                              step=6 * ch, encoding=enc, is_bigendian=0, data=np.zeros(4 * 6 * ch, np.uint8))
        assert image_to_bgr(msg)[1].shape == (4, 6, 3)  # the decoder reads it
    doc["camera"]["encoding"] = "yuv422"
    with pytest.raises(ConfigError, match="yuv422.*mono16"):
        validate(Rig, doc, "rig.yaml")
