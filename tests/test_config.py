"""Rig and synth configs: the shipped preset against DESIGN.md section 5, error messages, round trips,
and the camera models' OpenCV distortion vectors against pycolmap and cv2."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import yaml

from fusion_data.config import dump_yaml, load_model, resolve_preset
from fusion_data.errors import ConfigError
from fusion_data.rig import Camera, Rig, load_rig
from fusion_data.synth.config import Rates, SynthConfig, WorldOptions

ROOT = Path(__file__).resolve().parents[1]
PRESET = "bit-mid40-zed2"
PRESET_FILE = ROOT / "configs" / "rig" / f"{PRESET}.yaml"

# DESIGN.md section 5, copied by hand (the reference, not read from the code)
DESIGN_SIZE = (672, 376)
DESIGN_K = (264.0, 263.7, 343.76, 183.88)  # fx, fy, cx, cy
DESIGN_R = [[0.01010, -0.99880, 0.04791], [-0.19554, -0.04896, -0.97947], [0.98064, 0.00053, -0.19580]]
DESIGN_T = [0.15531, -0.05984, 0.28375]
DESIGN_CAMERA_TOPIC = "/zed2/zed_node/left/image_rect_color"
DESIGN_LIDAR_TOPIC = "/livox/lidar"
DESIGN_POSE_TOPIC = "/mavros/local_position/pose"
DESIGN_VELOCITY_TOPIC = "/mavros/local_position/velocity_body"

# the COLMAP camera models the rig accepts
MODELS = ["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"]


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


def _check_design_numbers(rig: Rig) -> None:
    cam = rig.camera
    assert (cam.width, cam.height) == DESIGN_SIZE
    assert cam.model == "PINHOLE"
    assert tuple(cam.params) == pytest.approx(DESIGN_K, abs=1e-12)
    assert cam.rate_hz == pytest.approx(10.0)
    assert cam.encoding == "bgra8"
    K = cam.K
    assert K.shape == (3, 3)
    np.testing.assert_allclose(K, [[264.0, 0, 343.76], [0, 263.7, 183.88], [0, 0, 1]], atol=1e-12)
    name, D = cam.distortion  # rectified image: no distortion
    assert name == "plumb_bob"
    np.testing.assert_array_equal(D, np.zeros(5))

    assert rig.topics.camera == DESIGN_CAMERA_TOPIC
    assert rig.topics.lidar == DESIGN_LIDAR_TOPIC
    assert rig.topics.pose == DESIGN_POSE_TOPIC
    assert rig.topics.velocity == DESIGN_VELOCITY_TOPIC

    assert rig.lidar.fov_deg == pytest.approx(38.4)
    assert rig.lidar.points_per_second == 100_000
    assert rig.lidar.scan_rate_hz == pytest.approx(100.0)

    np.testing.assert_allclose(rig.extrinsics.T_cam_lidar.R, DESIGN_R, atol=1e-12)
    np.testing.assert_allclose(rig.extrinsics.T_cam_lidar.t, DESIGN_T, atol=1e-12)
    # body to LiDAR is not published: identity by default
    np.testing.assert_allclose(rig.extrinsics.T_body_lidar.matrix(), np.eye(4), atol=1e-12)


def test_preset_loads_by_name_with_design_numbers():
    rig = load_rig(PRESET)
    assert rig.name == PRESET
    _check_design_numbers(rig)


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
    _check_design_numbers(rig)


def test_preset_is_listed():
    with pytest.raises(ConfigError) as info:
        resolve_preset("rig", "nope")
    msg = str(info.value)
    assert "nope" in msg
    shipped = sorted(p.stem for p in (ROOT / "configs" / "rig").glob("*.yaml"))
    assert PRESET in shipped
    for name in shipped:
        assert name in msg, f"preset {name} not listed in: {msg}"


def test_extrinsic_matrix_is_a_proper_rotation_close_to_the_config():
    T = load_rig(PRESET).extrinsics.T_cam_lidar.matrix()
    assert T.shape == (4, 4)
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(R - np.asarray(DESIGN_R)).max() < 1e-4
    np.testing.assert_allclose(T[:3, 3], DESIGN_T, atol=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    # DESIGN: the LiDAR x axis looks forward, about 11 degrees above the camera axis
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
    expected = np.asarray(DESIGN_R) @ [10.0, 0.0, 0.0] + np.asarray(DESIGN_T)
    np.testing.assert_allclose(p_cam[:3], expected, atol=1e-3)
    uv, _ = cv2.projectPoints(p_cam[None, :3], np.zeros(3), np.zeros(3), rig.camera.K, np.zeros(5))
    u, v = uv.ravel()
    assert 0 <= u < DESIGN_SIZE[0] and 0 <= v < DESIGN_SIZE[1]
    assert v < DESIGN_SIZE[1] / 2  # above the image centre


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


def test_invalid_yaml_names_file_and_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\ndescription: ok\ntopics:\n  camera: /a: b\n  lidar: /livox/lidar\n", encoding="utf-8")
    msg = _config_error(path)
    assert "invalid YAML" in msg
    assert "line 4" in msg


def test_missing_file_is_a_config_error(tmp_path):
    path = tmp_path / "absent.yaml"
    with pytest.raises(ConfigError) as info:
        load_model(Rig, path)
    assert str(path) in str(info.value)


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


@pytest.mark.parametrize("model", MODELS)
def test_number_of_camera_params_follows_colmap(tmp_path, model):
    """The parameter count of each model comes from pycolmap; one more or one less is an error."""
    n = len(pycolmap.Camera.create_from_model_name(0, model, 300.0, 640, 480).params)
    one_focal = model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
    params = ([300.0, 320.0, 240.0] if one_focal else [300.0, 301.0, 320.0, 240.0]) + [0.0] * 12
    params = params[:n]
    assert len(Camera(model=model, width=640, height=480, params=params).params) == n
    for wrong in (params[:-1], params + [0.0]):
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


@pytest.mark.parametrize("text, kind", [("- a\n- b\n", "list"), ("just a string\n", "str")])
def test_top_level_not_a_mapping_is_rejected(tmp_path, text, kind):
    path = tmp_path / "list.yaml"
    path.write_text(text, encoding="utf-8")
    msg = _config_error(path)
    assert "mapping" in msg
    assert kind in msg


def test_missing_path_is_not_mistaken_for_a_preset(tmp_path):
    with pytest.raises(ConfigError):
        resolve_preset("rig", tmp_path / "no" / "such" / "dir" / f"{PRESET}.yaml")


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


def test_synth_config_round_trip(tmp_path):
    cfg = SynthConfig(
        scenario="GL-D", flight="circle", duration_s=2.5, seed=2**32 - 1, format="mcap-ros1",
        lidar_msg="pointcloud2", image="jpeg", jpeg_quality=75, compression="lz4", rig="some/where/rig.yaml",
        start_time_ns=1_600_000_000_123_456_789,
        world=WorldOptions(layout="forest", look_away_fraction=0.3),
        rates=Rates(pose_hz=50.0, imu_hz=400.0, mocap_hz=120.0),
    )
    default = SynthConfig()
    for field in SynthConfig.model_fields:  # every value differs from the default, so the test can fail
        assert getattr(cfg, field) != getattr(default, field), field
    for field in WorldOptions.model_fields:
        assert getattr(cfg.world, field) != getattr(default.world, field), field
    for field in Rates.model_fields:
        assert getattr(cfg.rates, field) != getattr(default.rates, field), field
    path = tmp_path / "synth.yaml"
    path.write_text(dump_yaml(cfg), encoding="utf-8")
    again = load_model(SynthConfig, path)
    assert again == cfg
    assert again.start_time_ns == 1_600_000_000_123_456_789


def test_synth_config_typo_is_named(tmp_path):
    path = _write(tmp_path / "synth.yaml", {"scenario": "LL", "world": {"layot": "forest"}})
    with pytest.raises(ConfigError) as info:
        load_model(SynthConfig, path)
    assert f"{path}: world.layot: unknown key; did you mean 'layout'?" in str(info.value)


# -- camera models -----------------------------------------------------------------------------

# (model, COLMAP params, expected CameraInfo distortion model, expected OpenCV / ROS D vector)
DISTORTION_CASES = [
    ("SIMPLE_PINHOLE", [500.0, 320.0, 240.0], "plumb_bob", [0, 0, 0, 0, 0]),
    ("PINHOLE", [500.0, 510.0, 320.0, 240.0], "plumb_bob", [0, 0, 0, 0, 0]),
    ("SIMPLE_RADIAL", [500.0, 320.0, 240.0, 0.11], "plumb_bob", [0.11, 0, 0, 0, 0]),
    ("RADIAL", [500.0, 320.0, 240.0, 0.11, -0.05], "plumb_bob", [0.11, -0.05, 0, 0, 0]),
    ("OPENCV", [500.0, 510.0, 320.0, 240.0, 0.11, -0.05, 0.001, 0.002], "plumb_bob", [0.11, -0.05, 0.001, 0.002, 0]),
    (
        "FULL_OPENCV",
        [500.0, 510.0, 320.0, 240.0, 0.11, -0.05, 0.001, 0.002, 0.01, 0.02, -0.01, 0.005],
        "rational_polynomial",
        [0.11, -0.05, 0.001, 0.002, 0.01, 0.02, -0.01, 0.005],
    ),
    ("OPENCV_FISHEYE", [500.0, 510.0, 320.0, 240.0, 0.11, -0.05, 0.01, -0.002], "equidistant",
     [0.11, -0.05, 0.01, -0.002]),
]

# normalised camera points, some well off axis
POINTS = np.array([[0.0, 0.0, 1.0], [0.1, 0.2, 1.0], [-0.3, 0.1, 1.0], [0.25, -0.2, 1.0], [-0.4, -0.3, 2.0]])


def test_distortion_cases_cover_every_model():
    assert sorted(c[0] for c in DISTORTION_CASES) == sorted(MODELS)


@pytest.mark.parametrize("model, params, name, D", DISTORTION_CASES, ids=[c[0] for c in DISTORTION_CASES])
def test_distortion_vector(model, params, name, D):
    cam = Camera(model=model, width=640, height=480, params=params)
    got_name, got_D = cam.distortion
    assert got_name == name
    assert np.asarray(got_D).shape == (len(D),)
    np.testing.assert_array_equal(got_D, D)
    fx, fy = (params[0], params[0]) if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else params[:2]
    cx, cy = (params[1], params[2]) if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else params[2:4]
    np.testing.assert_array_equal(cam.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


@pytest.mark.parametrize("model, params, name, D", DISTORTION_CASES, ids=[c[0] for c in DISTORTION_CASES])
def test_distortion_projects_like_pycolmap(model, params, name, D):
    """cv2 projecting with our (K, D) lands where pycolmap projects with the COLMAP params."""
    ref = pycolmap.Camera(model=model, width=640, height=480, params=params)
    expected = np.asarray(ref.img_from_cam(POINTS))
    cam = Camera(model=model, width=640, height=480, params=params)
    dist_model, dist = cam.distortion
    if dist_model == "equidistant":
        got, _ = cv2.fisheye.projectPoints(POINTS.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, dist)
    else:
        got, _ = cv2.projectPoints(POINTS, np.zeros(3), np.zeros(3), cam.K, dist)
    got = got.reshape(-1, 2)
    np.testing.assert_allclose(got, expected, atol=1e-6)
    # the points are far enough off axis that dropping the distortion would be seen
    if any(D):
        assert np.abs(expected - (POINTS[:, :2] / POINTS[:, 2:]) @ cam.K[:2, :2].T - cam.K[:2, 2]).max() > 0.5


def test_opencv_model_matches_pycolmap_for_the_preset_intrinsics():
    """The brief's explicit case: an OPENCV camera with the preset's K and some distortion."""
    params = [*DESIGN_K, -0.17, 0.027, 0.0004, -0.0008]
    cam = Camera(model="OPENCV", width=DESIGN_SIZE[0], height=DESIGN_SIZE[1], params=params)
    name, dist = cam.distortion
    assert name == "plumb_bob"
    ref = pycolmap.Camera(model="OPENCV", width=DESIGN_SIZE[0], height=DESIGN_SIZE[1], params=params)
    pts = np.array([[0.05, -0.02, 1.0], [0.6, 0.4, 1.0], [-0.9, 0.5, 1.0], [0.3, -0.6, 1.0]])
    got, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, dist)
    np.testing.assert_allclose(got.reshape(-1, 2), np.asarray(ref.img_from_cam(pts)), atol=1e-6)

