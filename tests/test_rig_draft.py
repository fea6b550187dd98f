"""Drafting a rig from a recording (fusion_data.rig_draft) and the TF tree it reads (fusion_data.tf_tree).

The synthetic recordings are made with the paper's rig (bit-mid40-zed2), so
a draft of one must give that rig back: its topics, its camera, a Mid-40 at
100 Hz, and (from /tf_static) its extrinsics. Variants of a recording
(a second camera, no CameraInfo, no TF, TF on /tf) are copies written with
the synthetic writers.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from fusion_data.errors import ConfigError, InputError
from fusion_data.ingest.recording import Recording
from fusion_data.lidar_models import PRESETS
from fusion_data.preprocess.geometry import invert, make_T, rot_to_quat, rot_z
from fusion_data.rig import load_rig
from fusion_data.rig_draft import (
    R_AXES,
    LidarSample,
    camera_from_info,
    draft_rig,
    fit_lidar,
    match_preset,
    yaml_scalar,
)
from fusion_data.synth.encode import MessageEncoder
from fusion_data.synth.writers import open_writer
from fusion_data.tf_tree import TfTree, read_tf

RIG = load_rig("bit-mid40-zed2")
LEFT = RIG.topics.camera
RIGHT = LEFT.replace("left", "right")


@pytest.fixture(scope="module", params=["bag", "mcap"])
def synth(request, recording) -> Path:
    """A 1 s synthetic recording: ROS1 bag, or ROS2 bag folder with MCAP storage."""
    return recording(duration_s=1.0, seed=1, format=request.param).path


@pytest.fixture(scope="module")
def draft(synth):
    return draft_rig([synth])


@pytest.fixture(scope="module")
def bag(recording) -> Path:
    return recording(duration_s=1.0, seed=1, format="bag").path


def copy_bag(src: Path, dst: Path, drop: tuple[str, ...] = (), extra: dict[str, str] | None = None,
             add: list[tuple[str, str, int, bytes]] | None = None) -> Path:
    """A ROS1 bag of ``src``'s messages without the ``drop`` topics, with each ``extra`` topic (new -> old) a
    copy of an old one, and the ``add`` messages (topic, type, log time, data)."""
    extra, add = extra or {}, add or []
    with Recording([src]) as rec:
        w = open_writer("bag", dst)
        handles = {t: w.add_topic(t, i.msgtype) for t, i in rec.topics.items() if t not in drop}
        handles |= {new: w.add_topic(new, rec.topics[old].msgtype) for new, old in extra.items()}
        for t, msgtype, _, _ in add:
            handles[t] = handles.get(t) or w.add_topic(t, msgtype)
        messages = [(m.log_ns, m.topic, bytes(m.data)) for m in rec.messages(rec.topics)]
        messages += [(log, new, data) for log, t, data in messages for new, old in extra.items() if t == old]
        messages += [(log, t, data) for t, _, log, data in add]
        for log, topic, data in sorted(messages, key=lambda m: m[0]):
            if topic in handles:
                w.write(handles[topic], log, data)
        w.close()
    return dst


# -- the synthetic recordings give the synthetic rig back ------------------------------------------


def test_every_topic_is_found(draft):
    expected = {k: v for k, v in RIG.topics.model_dump().items() if v is not None}
    expected.pop("distractor_pose")  # the GL scenario flies no distractor
    assert {role: c.topic for role, c in draft.topics.items()} == expected


def test_camera_from_camera_info_is_the_rigs(draft):
    assert draft.camera is not None
    assert (draft.camera.model, draft.camera.width, draft.camera.height) == ("PINHOLE", 672, 376)
    np.testing.assert_allclose(draft.camera.params, RIG.camera.params)
    assert draft.config["camera"]["rate_hz"] == RIG.camera.rate_hz


def test_lidar_is_a_mid40_at_100_hz(draft):
    fit = draft.lidar_fit
    assert fit is not None and fit.kind == "circular"
    assert abs(fit.angles["fov_deg"] - 38.4) < 1.0
    assert draft.lidar is not None and draft.lidar.model == "livox-mid40"
    assert draft.lidar.scan_rate_hz == 100
    assert draft.lidar.points_per_second == 100_000
    assert any("matches preset livox-mid40" in line for line in draft.summary())


def test_extrinsics_come_from_tf(draft):
    assert draft.T_cam_lidar is not None and draft.T_body_lidar is not None
    np.testing.assert_allclose(draft.T_cam_lidar, RIG.extrinsics.T_cam_lidar.matrix(), atol=1e-6)
    np.testing.assert_allclose(draft.T_body_lidar, RIG.extrinsics.T_body_lidar.matrix(), atol=1e-6)
    assert draft.frames == RIG.frames.model_dump()


def test_the_yaml_loads_as_the_same_rig(draft, tmp_path):
    assert draft.todos == []
    path = tmp_path / "rig.yaml"
    path.write_text(draft.yaml_text())
    rig = load_rig(path)
    assert rig.camera == RIG.camera
    assert rig.topics.model_dump() == {**RIG.topics.model_dump(), "distractor_pose": None}
    assert rig.lidar == RIG.lidar
    np.testing.assert_allclose(rig.extrinsics.T_cam_lidar.matrix(), RIG.extrinsics.T_cam_lidar.matrix(), atol=1e-5)
    assert rig.frames == RIG.frames
    assert "# from TF: zed2_left_camera_optical_frame <- livox_frame (from /tf_static)" in draft.yaml_text()


@pytest.mark.parametrize("preset,kind", [("livox-avia", "rectangular"), ("velodyne-vlp16", "spinning"),
                                         ("livox-mid360", "non-repetitive-360")])
def test_synthetic_lidars_of_each_kind(recording, tmp_path, preset, kind):
    """The synthetic world scans with any preset (a VLP-16 writes velodyne PointCloud2 with a ring field)."""
    draft = draft_rig([recording(duration_s=0.5, seed=1, format="bag", lidar=preset).path])
    assert draft.lidar_fit is not None and draft.lidar_fit.kind == kind
    if preset == "livox-mid360":  # its upper elevations see sky: a view inside the preset's, named as a TODO
        assert match_preset(draft.lidar_fit) is None
        assert any("the LiDAR may be the preset livox-mid360" in t for t in draft.todos)
        return
    assert draft.todos == []
    path = tmp_path / "rig.yaml"
    path.write_text(draft.yaml_text())
    lidar = load_rig(path).lidar
    assert (lidar.model, lidar.kind, lidar.scan_rate_hz) == (preset, kind, PRESETS[preset]["scan_rate_hz"])


# -- recordings the synthetic world does not write ----------------------------------------------------


def test_two_cameras_are_listed_and_one_is_picked(bag, tmp_path):
    info = RIG.topics.camera_info or ""
    both = copy_bag(bag, tmp_path / "two.bag", extra={RIGHT: LEFT, info.replace("left", "right"): info})
    draft = draft_rig([both])
    assert draft.topics["camera"].topic == LEFT
    assert draft.topics["camera"].candidates == (LEFT, RIGHT)
    assert draft.topics["camera_info"].topic == info  # the one beside the chosen camera
    line = next(s for s in draft.summary() if s.startswith("camera:"))
    assert RIGHT in line and f"picked {LEFT}" in line and "left" in line
    text = draft.yaml_text()
    assert f"  # camera topics: {LEFT}, {RIGHT}\n  # picked {LEFT}: its name has rect, left" in text


def test_without_camera_info_the_intrinsics_are_a_todo(bag, tmp_path):
    draft = draft_rig([copy_bag(bag, tmp_path / "noinfo.bag", drop=(RIG.topics.camera_info or "",))])
    assert draft.camera is None
    assert any("no CameraInfo" in t for t in draft.todos)
    text = draft.yaml_text()
    assert "# TODO: no CameraInfo in the recording" in text
    assert (draft.config["camera"]["width"], draft.config["camera"]["height"]) == (672, 376)
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="params"):  # left empty on purpose: no guessed intrinsics
        load_rig(path)


def test_without_tf_the_extrinsics_are_placeholders(bag, tmp_path):
    draft = draft_rig([copy_bag(bag, tmp_path / "notf.bag", drop=("/tf_static",))])
    assert draft.T_cam_lidar is not None
    np.testing.assert_array_equal(draft.T_cam_lidar[:3, :3], R_AXES)
    assert any("no TF joins zed2_left_camera_optical_frame and livox_frame" in t for t in draft.todos)
    path = tmp_path / "rig.yaml"
    path.write_text(draft.yaml_text())
    assert load_rig(path).camera == RIG.camera  # a placeholder extrinsic still loads


def test_tf_on_tf_is_composed_through_the_body(bag, tmp_path):
    """Camera and LiDAR each under the body on /tf (repeated, so fixed), the body moving in the map."""
    enc = MessageEncoder("ros1")
    T_body_lidar = make_T(rot_z(0.3), np.array([0.1, 0.0, -0.05]))
    T_body_cam = T_body_lidar @ invert(RIG.extrinsics.T_cam_lidar.matrix())
    fr = RIG.frames
    add = []
    for i in range(3):
        t = 1_717_243_200_000_000_000 + i * 100_000_000
        tfs = [(fr.body, fr.lidar, T_body_lidar), (fr.body, fr.camera, T_body_cam),
               (fr.world, fr.body, make_T(np.eye(3), np.array([i, 0.0, 0.0])))]
        data = enc.tf_message(t, [(p, c, T[:3, 3], rot_to_quat(T[:3, :3])) for p, c, T in tfs])
        add.append(("/tf", "tf2_msgs/msg/TFMessage", t, data))
    draft = draft_rig([copy_bag(bag, tmp_path / "tf.bag", drop=("/tf_static",), add=add)])
    assert draft.T_cam_lidar is not None and draft.T_body_lidar is not None
    np.testing.assert_allclose(draft.T_cam_lidar, RIG.extrinsics.T_cam_lidar.matrix(), atol=1e-6)
    np.testing.assert_allclose(draft.T_body_lidar, T_body_lidar, atol=1e-6)
    assert draft.frames["body"] == fr.body
    assert not draft.todos
    # without another pose, /tf is the pose: the moving edge above the LiDAR names the body and its world
    only_tf = draft_rig([copy_bag(bag, tmp_path / "tfpose.bag", drop=("/tf_static", RIG.topics.pose or ""), add=add)])
    assert only_tf.topics["pose"].topic == "/tf"
    assert (only_tf.frames["world"], only_tf.frames["body"]) == (fr.world, fr.body)


# -- errors -------------------------------------------------------------------------------------------


def test_a_missing_path_is_named(tmp_path):
    with pytest.raises(InputError, match=r"nothing\.bag: no such recording"):
        draft_rig([tmp_path / "nothing.bag"])


def test_a_recording_without_a_camera_is_named(bag, tmp_path):
    path = copy_bag(bag, tmp_path / "nocam.bag", drop=(LEFT,))
    with pytest.raises(InputError, match=r"nocam.bag: no camera topic \(sensor_msgs/msg/Image") as err:
        draft_rig([path])
    assert "\n" not in str(err.value) and "/livox/lidar [livox_ros_driver/msg/CustomMsg]" in str(err.value)


def test_a_damaged_file_is_named(bag, tmp_path):
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[:5000])
    with pytest.raises(InputError, match=r"cut.bag: no camera topic .* and no lidar topic .*damaged") as err:
        draft_rig([cut])
    assert "\n" not in str(err.value)
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag" * 10)
    with pytest.raises(InputError, match=r"junk\.bag"):
        draft_rig([junk])


def test_a_cut_recording_is_drafted_with_a_warning(bag, tmp_path):
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    draft = draft_rig([cut])
    assert any(line.startswith("warning: ") and "cut.bag" in line for line in draft.summary())
    assert draft.lidar_fit is not None and draft.lidar_fit.kind == "circular"


# -- the pieces ---------------------------------------------------------------------------------------


def _sample(directions: np.ndarray, rings: int | None = None) -> LidarSample:
    return LidarSample("/points", "sensor_msgs/msg/PointCloud2", "lidar", directions, 1, len(directions), rings)


def _directions(az_deg: np.ndarray, el_deg: np.ndarray) -> np.ndarray:
    az, el = np.radians(az_deg), np.radians(el_deg)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def test_lidar_kinds_from_point_directions():
    rng = np.random.default_rng(0)
    n = 50_000
    # an Avia: 70.4 x 77.2 deg filled
    avia = fit_lidar(_sample(_directions(rng.uniform(-35.2, 35.2, n), rng.uniform(-38.6, 38.6, n))))
    assert avia is not None and avia.kind == "rectangular" and match_preset(avia) == "livox-avia"
    # a Mid-70 cone: 70.4 deg, only its lower half returns (sky)
    theta, phi = np.radians(35.2) * np.sqrt(rng.random(n)), rng.uniform(np.pi, 2 * np.pi, n)
    cone = np.stack([np.cos(theta), np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)], axis=1)
    mid70 = fit_lidar(_sample(cone))
    assert mid70 is not None and mid70.kind == "circular" and match_preset(mid70) == "livox-mid70"
    # a Mid-360 and a VLP-16
    mid360 = fit_lidar(_sample(_directions(rng.uniform(-180, 180, n), rng.uniform(-7, 52, n))))
    assert mid360 is not None and mid360.kind == "non-repetitive-360" and match_preset(mid360) == "livox-mid360"
    rings = np.linspace(-15, 15, 16)[rng.integers(0, 16, n)]
    vlp = fit_lidar(_sample(_directions(rng.uniform(-180, 180, n), rings), rings=16))
    assert vlp is not None and vlp.kind == "spinning"
    assert vlp.angles == {k: PRESETS["velodyne-vlp16"][k] for k in ("vertical_range_deg", "beams")}
    assert match_preset(vlp) == "velodyne-vlp16"


def test_a_view_off_the_x_axis_is_named():
    rng = np.random.default_rng(1)
    fit = fit_lidar(_sample(_directions(rng.uniform(30, 150, 20_000), rng.uniform(-14, 3, 20_000))))
    assert fit is not None and fit.kind == "rectangular" and fit.problem and "azimuth 90 deg" in fit.problem
    assert match_preset(fit) is None


def test_camera_from_info_reads_ros2_names_and_rectified_topics():
    D = [-0.1, 0.05, 0.001, -0.002, 0.0]
    K = [500.0, 0, 320.5, 0, 501.0, 240.5, 0, 0, 1]
    P = [480.0, 0, 322.0, 0, 0, 481.0, 238.0, 0, 0, 0, 1, 0]
    info = SimpleNamespace(width=640, height=480, distortion_model="plumb_bob", d=D, k=K, p=P)
    raw = camera_from_info(info)
    assert raw.model == "OPENCV" and raw.params == [500.0, 501.0, 320.5, 240.5, -0.1, 0.05, 0.001, -0.002]
    rect = camera_from_info(info, rectified=True)
    assert rect.model == "PINHOLE" and rect.params == [480.0, 481.0, 322.0, 238.0]
    with pytest.raises(InputError, match="CameraInfo"):
        camera_from_info(SimpleNamespace(width=640, height=480, distortion_model="plumb_bob", d=[], k=[0] * 9, p=P))


def test_yaml_scalars_read_back():
    for value in ["null", "yes", "a: b", "1.0", "/camera/image_raw", "x # y", "", "tab\there", 1e-6, -0.0, 3,
                  [1.5, 2], "drafted from a.bag, b.bag"]:
        assert yaml.safe_load(f"k: {yaml_scalar(value)}")["k"] == value


def test_tf_chains_compose_up_and_down():
    """map -> base -> {lidar, gimbal -> camera}: camera <- lidar walks up to base and down again."""
    T = {name: make_T(rot_z(a), np.array([a, 2 * a, -a])) for name, a in
         [("base", 0.1), ("lidar", 0.2), ("gimbal", 0.3), ("camera", 0.4)]}
    tree = TfTree()
    tree.add("map", "base", T["base"], False, "/tf")
    tree.add("map", "base", T["base"] @ make_T(np.eye(3), np.ones(3)), False, "/tf")  # it moves
    tree.add("/base", "lidar", T["lidar"], True, "/tf_static")
    tree.add("base", "gimbal", T["gimbal"], True, "/tf_static")
    tree.add("gimbal", "camera", T["camera"], True, "/tf_static")
    chain = tree.chain("camera", "lidar")
    assert chain is not None and chain.fixed and chain.frames == ["camera", "gimbal", "base", "lidar"]
    np.testing.assert_allclose(chain.T, invert(T["gimbal"] @ T["camera"]) @ T["lidar"], atol=1e-12)
    world = tree.chain("map", "camera")
    assert world is not None and not world.fixed
    assert not tree.edges["base"].fixed and tree.edges["lidar"].parent == "base"
    assert tree.chain("camera", "elsewhere") is None


def test_tf_of_a_real_recording(real_data):
    """rosbag.js's fixture: /tf_static (tf2) holds turtle1 -> carrot, /tf (the old tf type) the turtles."""
    with Recording([real_data / "compressed_ros1" / "example-lz4.bag"]) as rec:
        tree = read_tf(rec)
    assert tree.edges["carrot"].static and tree.edges["carrot"].parent == "turtle1"
    chain = tree.chain("carrot", "turtle2")
    assert chain is not None and chain.frames == ["carrot", "turtle1", "world", "turtle2"] and not chain.fixed


# -- real recordings ----------------------------------------------------------------------------------


def test_real_luminar_scan_is_rectangular(real_data):
    path = real_data / "luminar_pointcloud" / "luminar_pointcloud.bag"
    with pytest.raises(InputError, match="no camera topic"):
        draft_rig([path])
    draft = draft_rig([path], partial=True)
    lidar = next(line for line in draft.summary() if line.startswith("lidar: rectangular"))
    assert "no preset matches" in lidar
    assert draft.config["lidar"]["scan_rate_hz"] == 10
    assert draft.frames["lidar"] == "luminar_lidar"
    assert any("azimuth 90 deg" in t for t in draft.todos)  # the Luminar looks along its frame's y axis


def test_real_recordings_without_sensors_are_refused(real_data):
    for path in [real_data / "imu_odometry" / "husky_imu_odom_gps.bag",
                 real_data / "ros2_mcap_edge" / "topics_and_services.mcap"]:
        with pytest.raises(InputError, match=f"{path.name}: no camera topic .* and no lidar topic"):
            draft_rig([path])
