"""``fusion detect --mcap``: a small file of synthetic frames read back with the mcap reader, message by message."""

from __future__ import annotations

import base64
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fusion_eval import detect_mcap
from fusion_eval.detect_mcap import SCHEMAS, TOPICS, McapOutput
from mcap.reader import make_reader

from fusion_data.preprocess.geometry import quat_to_rot
from fusion_data.rig import Camera, Frames

W, H = 64, 48
CAMERA = Camera(model="OPENCV", width=W, height=H, params=[50.0, 52.0, 31.5, 23.5, -0.1, 0.01, 0.001, 0.0])
FRAMES = Frames(world="map", lidar="livox_frame", camera="camera_optical_frame")
T0 = 1_700_000_000_123_456_789
STAMPS = [T0 + i * 100_000_000 for i in range(3)]
#: LiDAR x forward, y left, z up -> camera x right, y down, z forward, 5 cm apart.
T_CAM_LIDAR = np.array([[0.0, -1, 0, 0], [0, 0, -1, -0.05], [1, 0, 0, 0], [0, 0, 0, 1]])
CLASSES = ["drone", "bird"]
#: Track rows: (stamp, recording, kind); the second recording starts its own track.
ROWS = [(STAMPS[0], "a", "update"), (STAMPS[0] + 50_000_000, "a", "predict"), (STAMPS[1], "a", "update"),
        (STAMPS[2], "b", "update")]


#: The fields of Foxglove's published schemas (docs.foxglove.dev, message schemas), written out independently of the
#: module: a field it declares must be one of these, under the same name.
PUBLISHED = {
    "foxglove.CompressedImage": {"timestamp", "frame_id", "data", "format"},
    "foxglove.CameraCalibration": {"timestamp", "frame_id", "width", "height", "distortion_model", "D", "K", "R", "P"},
    "foxglove.ImageAnnotations": {"circles", "points", "texts"},
    "foxglove.ImageAnnotations.points": {"timestamp", "type", "points", "outline_color", "outline_colors",
                                         "fill_color", "thickness"},
    "foxglove.ImageAnnotations.texts": {"timestamp", "position", "text", "font_size", "text_color", "background_color"},
    "foxglove.PointCloud": {"timestamp", "frame_id", "pose", "point_stride", "fields", "data"},
    "foxglove.PointCloud.fields": {"name", "offset", "type"},
    "foxglove.SceneUpdate": {"deletions", "entities"},
    "foxglove.SceneUpdate.deletions": {"timestamp", "type", "id"},
    "foxglove.SceneUpdate.entities": {"timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows",
                                      "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"},
    "foxglove.SceneUpdate.entities.metadata": {"key", "value"},
    "foxglove.SceneUpdate.entities.spheres": {"pose", "size", "color"},
    "foxglove.SceneUpdate.entities.lines": {"type", "pose", "thickness", "scale_invariant", "points", "color",
                                            "colors", "indices"},
    "foxglove.FrameTransforms": {"transforms"},
    "foxglove.FrameTransforms.transforms": {"timestamp", "parent_frame_id", "child_frame_id", "translation",
                                            "rotation"},
}


def _pose(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = t
    return T


def _inputs(i: int) -> dict[str, Any]:
    """Frame ``i``: a gradient image, two boxes, a random cloud, a pose; the estimate missing on the last frame."""
    rng = np.random.default_rng(i)
    bgr = np.dstack([np.tile(np.linspace(0, 255, W), (H, 1))] * 3).astype(np.uint8)
    det = np.array([[10.0, 5.0, 30.0, 25.5, 0.91, 0, 1.5, 2.0, 0.1, 0.2],
                    [40.0, 20.0, 60.0, 40.0, 0.42, 1, 3.0, 1.0, 0.3, 0.4]])
    cloud = rng.normal(0, 10, (50 + i, 3)).astype(np.float32)
    return {"stamp_ns": STAMPS[i], "bgr": bgr, "detections": det, "class_names": CLASSES, "cloud_lidar": cloud,
            "T_world_lidar": _pose(0.3 * i, (i, 2.0, 1.5)), "estimate_world": None if i == 2 else np.array([5.0, i, 2]),
            "truth_world": np.array([5.1, i, 2.1]),
            "T_world_cloud": _pose(0.3 * i + 0.01, (i + 0.1, 2.0, 1.5)) if i == 1 else None}


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]]]:
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    frames = [_inputs(i) for i in range(3)]
    with McapOutput(path, CAMERA, FRAMES, T_CAM_LIDAR) as out:
        for stamp, recording, kind in ROWS:
            out.track(stamp, np.array([5.0, stamp / 1e18, 2.0]), np.array([0.04, 0.01, 0.09]), kind, recording)
        for f in frames:
            out.frame(**f)
    return path, frames


@pytest.fixture(scope="module")
def messages(written: tuple[Path, list]) -> dict[str, list[tuple[Any, Any, Any, dict]]]:
    """(schema, channel, message, decoded JSON) by topic, in log-time order."""
    by_topic: dict[str, list] = defaultdict(list)
    with open(written[0], "rb") as f:
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            by_topic[channel.topic].append((schema, channel, message, json.loads(message.data)))
    return by_topic


#: JSON schema type -> the Python types json.loads gives for it (a bool is no integer or number here).
JSON_TYPES: dict[str, type | tuple[type, ...]] = {"object": dict, "array": list, "string": str, "boolean": bool,
                                                  "integer": int, "number": (int, float)}


def _is(value: Any, kind: str) -> bool:
    return isinstance(value, JSON_TYPES[kind]) and (kind == "boolean" or not isinstance(value, bool))


def _check(value: Any, schema: dict, where: str = "$") -> None:
    """``value`` against one of the module's JSON schemas, strictly: every key must be declared."""
    if "oneOf" in schema:
        assert value in [c["const"] for c in schema["oneOf"]], where
        return
    kind = schema["type"]
    assert _is(value, kind), (where, value)
    if kind == "integer":
        assert schema.get("minimum", -np.inf) <= value <= schema.get("maximum", np.inf), where
    elif kind == "object":
        assert set(value) <= set(schema["properties"]), (where, set(value) - set(schema["properties"]))
        for key, v in value.items():
            _check(v, schema["properties"][key], f"{where}.{key}")
    elif kind == "array":
        assert schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", len(value)), where
        for i, v in enumerate(value):
            _check(v, schema["items"], f"{where}[{i}]")
    elif schema.get("contentEncoding") == "base64":
        base64.b64decode(value, validate=True)


def test_every_topic_has_its_foxglove_schema_json_encoded_and_its_count(messages):
    counts = {topic: len(m) for topic, m in messages.items()}
    # 3 frames; the estimate: 2 spheres, then one deletion; the truth on every frame; a track row each
    assert counts == {"/camera/image/compressed": 3, "/camera/calibration": 3, "/camera/annotations": 3,
                      "/lidar/points": 3, "/tf": 3, "/target/estimate": 3, "/target/truth": 3, "/target/track": 4}
    for topic, rows in messages.items():
        for schema, channel, _, _ in rows:
            assert (schema.name, schema.encoding, channel.message_encoding) == (TOPICS[topic], "jsonschema", "json")
            assert json.loads(schema.data)["title"] == schema.name


def test_every_payload_validates_against_its_schema(messages):
    for rows in messages.values():
        for schema, _, _, doc in rows:
            _check(doc, json.loads(schema.data))
            assert json.loads(schema.data) == {"title": schema.name, **SCHEMAS[schema.name]}


def test_the_schemas_use_foxgloves_field_names():
    for path, fields in PUBLISHED.items():
        package, name, *parts = path.split(".")
        schema = SCHEMAS[f"{package}.{name}"]
        for part in parts:
            schema = schema["properties"][part]["items"]
        assert set(schema["properties"]) <= fields, (path, set(schema["properties"]) - fields)


def test_log_publish_and_message_times_are_the_stamps(messages):
    def stamps(doc: Any) -> list[int]:  # every {sec, nsec} timestamp inside a message
        if isinstance(doc, dict):
            here = [doc["timestamp"]["sec"] * 1_000_000_000 + doc["timestamp"]["nsec"]] if "timestamp" in doc else []
            return here + [s for k, v in doc.items() if k != "timestamp" for s in stamps(v)]
        return [s for v in doc for s in stamps(v)] if isinstance(doc, list) else []

    assert [m.log_time for _, _, m, _ in messages["/camera/image/compressed"]] == STAMPS
    assert [m.log_time for _, _, m, _ in messages["/target/track"]] == [r[0] for r in ROWS]
    for rows in messages.values():
        for _, _, m, doc in rows:
            assert m.publish_time == m.log_time
            assert set(stamps(doc)) <= {m.log_time}


def test_the_image_decodes_to_the_frame(messages, written):
    for (_, _, _, doc), f in zip(messages["/camera/image/compressed"], written[1], strict=True):
        assert (doc["format"], doc["frame_id"]) == ("jpeg", FRAMES.camera)
        img = cv2.imdecode(np.frombuffer(base64.b64decode(doc["data"]), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (H, W, 3)
        assert np.abs(img.astype(int) - f["bgr"]).mean() < 3  # JPEG at quality 90


def test_the_calibration_is_the_cameras(messages):
    doc = messages["/camera/calibration"][0][3]
    assert (doc["width"], doc["height"], doc["frame_id"], doc["distortion_model"]) == (W, H, FRAMES.camera,
                                                                                       "plumb_bob")
    np.testing.assert_array_equal(np.reshape(doc["K"], (3, 3)), CAMERA.K)
    np.testing.assert_array_equal(doc["D"], CAMERA.distortion[1])
    np.testing.assert_array_equal(np.reshape(doc["P"], (3, 4))[:, :3], CAMERA.K)


def test_the_cloud_unpacks_to_the_same_points_and_is_posed(messages, written):
    for (_, _, _, doc), f in zip(messages["/lidar/points"], written[1], strict=True):
        assert (doc["frame_id"], doc["point_stride"]) == (FRAMES.lidar, 12)
        assert [(x["name"], x["offset"], x["type"]) for x in doc["fields"]] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]
        points = np.frombuffer(base64.b64decode(doc["data"]), "<f4").reshape(-1, 3)
        np.testing.assert_array_equal(points, f["cloud_lidar"])
        T_lidar_cloud = np.eye(4) if f["T_world_cloud"] is None else np.linalg.inv(f["T_world_lidar"]) @ f[
            "T_world_cloud"]
        np.testing.assert_allclose(_matrix(doc["pose"]["position"], doc["pose"]["orientation"]), T_lidar_cloud,
                                   atol=1e-12)


def _matrix(t: dict[str, float], q: dict[str, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(np.array([q["x"], q["y"], q["z"], q["w"]]))
    T[:3, 3] = [t["x"], t["y"], t["z"]]
    return T


def test_tf_places_the_lidar_in_the_world_and_the_camera_on_the_lidar(messages, written):
    for (_, _, _, doc), f in zip(messages["/tf"], written[1], strict=True):
        world, camera = doc["transforms"]
        assert (world["parent_frame_id"], world["child_frame_id"]) == (FRAMES.world, FRAMES.lidar)
        assert (camera["parent_frame_id"], camera["child_frame_id"]) == (FRAMES.lidar, FRAMES.camera)
        np.testing.assert_allclose(_matrix(world["translation"], world["rotation"]), f["T_world_lidar"], atol=1e-12)
        np.testing.assert_allclose(_matrix(camera["translation"], camera["rotation"]), np.linalg.inv(T_CAM_LIDAR),
                                   atol=1e-12)


def test_annotations_draw_each_box_its_ellipse_and_its_score(messages):
    doc = messages["/camera/annotations"][0][3]
    boxes, ellipses = doc["points"][0::2], doc["points"][1::2]
    assert [(p["x"], p["y"]) for p in boxes[0]["points"]] == [(10.0, 5.0), (30.0, 5.0), (30.0, 25.5), (10.0, 25.5)]
    assert all(b["type"] == 2 for b in doc["points"])  # LINE_LOOP
    xs = [p["x"] for p in ellipses[1]["points"]]
    assert min(xs) == pytest.approx(50.0 - 2 * 3.0) and max(xs) == pytest.approx(50.0 + 2 * 3.0)
    assert [t["text"] for t in doc["texts"]] == ["drone 0.91", "bird 0.42"]


def test_the_estimate_and_truth_are_spheres_and_a_lost_estimate_is_deleted(messages, written):
    estimate = [doc for _, _, _, doc in messages["/target/estimate"]]
    for doc, f in zip(estimate[:2], written[1], strict=False):
        (entity,) = doc["entities"]
        assert (entity["id"], entity["frame_id"]) == ("estimate", FRAMES.world)
        p = entity["spheres"][0]["pose"]["position"]
        assert [p["x"], p["y"], p["z"]] == f["estimate_world"].tolist()
    stamp = {"sec": STAMPS[2] // 1_000_000_000, "nsec": STAMPS[2] % 1_000_000_000}
    assert estimate[2] == {"deletions": [{"timestamp": stamp, "type": 0, "id": "estimate"}], "entities": []}
    truth = messages["/target/truth"][2][3]["entities"][0]["spheres"][0]["pose"]["position"]
    assert [truth["x"], truth["y"], truth["z"]] == written[1][2]["truth_world"].tolist()


def test_the_track_is_a_line_strip_per_recording_with_its_sigma(messages):
    docs = [doc["entities"][0] for _, _, _, doc in messages["/target/track"]]
    assert [len(e["lines"][0]["points"]) for e in docs] == [1, 2, 3, 1]  # the second recording starts afresh
    assert all(len(e["lines"][0]["colors"]) == len(e["lines"][0]["points"]) for e in docs)
    assert [e["metadata"][0]["value"] for e in docs] == [r[2] for r in ROWS]
    size = docs[0]["spheres"][0]["size"]
    assert [size["x"], size["y"], size["z"]] == pytest.approx([0.4, 0.2, 0.6])


def test_the_track_keeps_only_its_tail(tmp_path, monkeypatch):
    monkeypatch.setattr(detect_mcap, "TRACK_TAIL", 4)
    with McapOutput(tmp_path / "t.mcap", CAMERA, FRAMES, T_CAM_LIDAR) as out:
        for i in range(7):
            out.track(T0 + i, np.array([i, 0.0, 0.0]), np.ones(3), "predict")
    with open(tmp_path / "t.mcap", "rb") as f:
        *_, (_, _, last) = make_reader(f).iter_messages()
    assert [p["x"] for p in json.loads(last.data)["entities"][0]["lines"][0]["points"]] == [3, 4, 5, 6]


def test_an_exception_leaves_no_file_and_the_old_one_untouched(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError, match="stop"), McapOutput(path, CAMERA, FRAMES, T_CAM_LIDAR) as out:
        out.frame(**_inputs(0))
        raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []
    path.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt), McapOutput(path, CAMERA, FRAMES, T_CAM_LIDAR) as out:
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == [path] and path.read_bytes() == b"old"


def test_refuses_an_image_of_another_size_and_an_unknown_track_kind(tmp_path):
    with McapOutput(tmp_path / "x.mcap", CAMERA, FRAMES, T_CAM_LIDAR) as out:
        with pytest.raises(ValueError, match="32x48 image for the 64x48 camera"):
            out.frame(**{**_inputs(0), "bgr": np.zeros((H, 32, 3), np.uint8)})
        with pytest.raises(ValueError, match="kind 'smooth'"):
            out.track(T0, np.zeros(3), np.ones(3), "smooth")
