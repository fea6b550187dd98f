"""``fusion detect --mcap FILE.mcap``: the run as a recording to open in Foxglove.

Every tracked camera frame becomes, at the frame's stamp (log time, publish
time and each message's ``timestamp`` alike):

- ``/camera/image/compressed`` (``foxglove.CompressedImage``): the frame the
  network saw, JPEG;
- ``/camera/calibration`` (``foxglove.CameraCalibration``): that image's
  intrinsics, so Foxglove's Image panel can draw the 3D topics over it;
- ``/camera/annotations`` (``foxglove.ImageAnnotations``): each box, the
  2-sigma ellipse of its centre (as in ``--video``) and ``class score``;
- ``/lidar/points`` (``foxglove.PointCloud``): the frame's accumulated cloud,
  x, y, z packed float32, in the LiDAR frame;
- ``/tf`` (``foxglove.FrameTransforms``): world -> LiDAR at the frame and
  LiDAR -> camera (the rig's extrinsics), so the cloud, the spheres and the
  image share one scene;
- ``/target/estimate``, ``/target/truth`` (``foxglove.SceneUpdate``): a sphere
  at the reported world position and one at the true position; a frame without
  one deletes the sphere shown before.

Each row of ``track.csv`` (a vEKF prediction or update) is a
``/target/track`` ``foxglove.SceneUpdate`` at its own stamp: the latest
:data:`TRACK_TAIL` estimates of the recording as a line strip (predictions and
updates in their own colours) and the 1-sigma ellipsoid of the newest.

Encoding: JSON messages on channels with JSON-schema encoded Foxglove
schemas (MCAP ``message_encoding`` ``json``, schema ``encoding``
``jsonschema``), written with the ``mcap`` package the project already needs.
Foxglove documents JSON-schema channels for its own schemas, JSON needs no
compiled protobuf descriptors or generated code in the project, and every
message stays readable with any JSON tool; bytes (the JPEG, the packed
points) are base64 strings, as Foxglove's JSON schemas declare them
(``contentEncoding: base64``). The cost is a third more bytes than protobuf
for images and clouds, partly won back by the chunks' zstd compression. The
schemas below are Foxglove's published ones, cut to the fields written here.

The file is written under a temporary name beside ``path`` and renamed over
it on a clean exit, so an exception (Ctrl-C included) leaves ``path`` as it
was, never half a file.
"""

from __future__ import annotations

import base64
import json
import os
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from mcap.writer import CompressionType, Writer

from fusion_data.files import fs_error, temp_path
from fusion_data.preprocess.geometry import rot_to_quat
from fusion_data.rig import Camera, Frames

#: Estimates of one recording drawn as its track, newest last (each message holds them all).
TRACK_TAIL = 300
#: Diameter (m) of the estimate's and the truth's spheres.
SPHERE_M = 0.3
JPEG_QUALITY = 90
#: Points of the polygon that draws a box centre's sigma ellipse.
ELLIPSE_POINTS = 24
FONT_PX = 12.0

Colour = tuple[float, float, float, float]
#: Boxes by class index (cycled); the sigma ellipse; the spheres; the track's rows by kind.
CLASS_COLOURS: tuple[Colour, ...] = ((0.0, 1.0, 0.0, 1.0), (1.0, 0.3, 0.3, 1.0), (0.3, 0.6, 1.0, 1.0),
                                     (1.0, 0.0, 1.0, 1.0))
ELLIPSE_COLOUR: Colour = (1.0, 0.78, 0.0, 1.0)
ESTIMATE_COLOUR: Colour = (1.0, 0.5, 0.0, 0.9)
TRUTH_COLOUR: Colour = (0.0, 0.9, 0.3, 0.9)
TRACK_COLOURS: dict[str, Colour] = {"predict": (0.4, 0.6, 1.0, 1.0), "update": (1.0, 0.5, 0.0, 1.0)}
TRACK_SIGMA_COLOUR: Colour = (1.0, 0.5, 0.0, 0.25)


def _obj(**properties: dict) -> dict:
    return {"type": "object", "properties": properties}


def _arr(items: dict, n: int | None = None) -> dict:
    return {"type": "array", "items": items} | ({} if n is None else {"minItems": n, "maxItems": n})


def _enum(*names: str) -> dict:
    """A Foxglove enum as its JSON schemas spell it: integer constants, each titled."""
    return {"oneOf": [{"title": name, "const": i} for i, name in enumerate(names)]}


_NUM, _STR, _BOOL = {"type": "number"}, {"type": "string"}, {"type": "boolean"}
_UINT = {"type": "integer", "minimum": 0}
_BYTES = {"type": "string", "contentEncoding": "base64"}
_NSEC = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
_TIME = {"type": "object", "title": "time", "properties": {"sec": _UINT, "nsec": _NSEC}}
_DURATION = {"type": "object", "title": "duration", "properties": {"sec": {"type": "integer"}, "nsec": _NSEC}}
_VEC3 = _obj(x=_NUM, y=_NUM, z=_NUM)
_QUAT = _obj(x=_NUM, y=_NUM, z=_NUM, w=_NUM)
_POSE = _obj(position=_VEC3, orientation=_QUAT)
_COLOR = _obj(r=_NUM, g=_NUM, b=_NUM, a=_NUM)
_POINT2 = _obj(x=_NUM, y=_NUM)
_ENTITY = _obj(
    timestamp=_TIME, frame_id=_STR, id=_STR, lifetime=_DURATION, frame_locked=_BOOL,
    metadata=_arr(_obj(key=_STR, value=_STR)),
    spheres=_arr(_obj(pose=_POSE, size=_VEC3, color=_COLOR)),
    lines=_arr(_obj(type=_enum("LINE_STRIP", "LINE_LOOP", "LINE_LIST"), pose=_POSE, thickness=_NUM,
                    scale_invariant=_BOOL, points=_arr(_VEC3), colors=_arr(_COLOR))))

#: Foxglove's schemas by name (https://docs.foxglove.dev/docs/visualization/message-schemas), the fields used.
SCHEMAS: dict[str, dict] = {
    "foxglove.CompressedImage": _obj(timestamp=_TIME, frame_id=_STR, data=_BYTES, format=_STR),
    "foxglove.CameraCalibration": _obj(timestamp=_TIME, frame_id=_STR, width=_UINT, height=_UINT,
                                       distortion_model=_STR, D=_arr(_NUM), K=_arr(_NUM, 9), R=_arr(_NUM, 9),
                                       P=_arr(_NUM, 12)),
    "foxglove.ImageAnnotations": _obj(
        points=_arr(_obj(timestamp=_TIME, type=_enum("UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP", "LINE_LIST"),
                         points=_arr(_POINT2), outline_color=_COLOR, thickness=_NUM)),
        texts=_arr(_obj(timestamp=_TIME, position=_POINT2, text=_STR, font_size=_NUM, text_color=_COLOR,
                        background_color=_COLOR))),
    "foxglove.PointCloud": _obj(
        timestamp=_TIME, frame_id=_STR, pose=_POSE, point_stride=_UINT,
        fields=_arr(_obj(name=_STR, offset=_UINT, type=_enum("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32",
                                                             "INT32", "FLOAT32", "FLOAT64"))),
        data=_BYTES),
    "foxglove.SceneUpdate": _obj(deletions=_arr(_obj(timestamp=_TIME, type=_enum("MATCHING_ID", "ALL"), id=_STR)),
                                 entities=_arr(_ENTITY)),
    "foxglove.FrameTransforms": _obj(transforms=_arr(_obj(timestamp=_TIME, parent_frame_id=_STR, child_frame_id=_STR,
                                                          translation=_VEC3, rotation=_QUAT))),
}
#: Topic -> schema name.
TOPICS: dict[str, str] = {
    "/camera/image/compressed": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/camera/annotations": "foxglove.ImageAnnotations",
    "/lidar/points": "foxglove.PointCloud",
    "/target/estimate": "foxglove.SceneUpdate",
    "/target/truth": "foxglove.SceneUpdate",
    "/target/track": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransforms",
}
POINTS_LINE_LOOP = 2  # foxglove.PointsAnnotationType
LINE_STRIP = 0  # foxglove.LineType
FLOAT32 = 7  # foxglove.NumericType
MATCHING_ID = 0  # foxglove.SceneEntityDeletionType


class McapOutput:
    """The MCAP file of one ``fusion detect`` run (a context manager: renamed into place on a clean exit).

    ``camera``: the camera of the images :meth:`frame` is given (the frames fitted to the model's size);
    ``frames``: the rig's frame names (world, LiDAR, camera); ``T_cam_lidar``: LiDAR -> camera optical frame.
    """

    def __init__(self, path: Path, camera: Camera, frames: Frames, T_cam_lidar: np.ndarray) -> None:
        self.path, self.camera, self.frames = Path(path), camera, frames
        self.T_lidar_cam = np.linalg.inv(np.asarray(T_cam_lidar, np.float64))
        self._tmp = temp_path(self.path)
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._shown: dict[str, bool] = {"/target/estimate": False, "/target/truth": False}
        self._tail: deque[tuple[dict[str, float], dict[str, float]]] = deque(maxlen=TRACK_TAIL)  # point, colour
        self._tail_recording: str | None = None

    def __enter__(self) -> McapOutput:
        try:
            self._file = open(self._tmp, "wb")
            self._writer = Writer(self._file, compression=CompressionType.ZSTD)
            self._writer.start()
            schema_ids = {name: self._writer.register_schema(name, "jsonschema", json.dumps({"title": name, **s})
                                                             .encode()) for name, s in SCHEMAS.items()}
            self._channels = {topic: self._writer.register_channel(topic, "json", schema_ids[name])
                              for topic, name in TOPICS.items()}
        except OSError as err:
            self.__exit__(type(err), err, None)
            raise fs_error(self.path, err, "cannot write the MCAP file") from err
        return self

    def __exit__(self, *exc: object) -> None:
        """A clean exit finishes the file and renames it to ``path``; an exception drops it."""
        if self._file is None:
            return
        f, writer = self._file, self._writer
        self._file = self._writer = None
        try:
            if exc[0] is None and writer is not None:
                writer.finish()
            f.close()
            if exc[0] is None:
                os.replace(self._tmp, self.path)
        except OSError as err:
            raise fs_error(self.path, err, "cannot write the MCAP file") from err
        finally:
            self._tmp.unlink(missing_ok=True)

    def frame(self, stamp_ns: int, bgr: np.ndarray, detections: np.ndarray, class_names: Sequence[str],
              cloud_lidar: np.ndarray, T_world_lidar: np.ndarray, estimate_world: np.ndarray | None,
              truth_world: np.ndarray | None, T_world_cloud: np.ndarray | None = None) -> None:
        """One camera frame: its image, calibration and boxes, its cloud, the poses and the target's spheres.

        ``detections``: (M, 10) x0 y0 x1 y1 score class sigma_x sigma_y sigma_w sigma_h, in pixels, edge
        coordinates (the image spans 0..W, as in Foxglove's annotations). ``cloud_lidar``: (N, 3) float32 in the
        LiDAR frame at ``T_world_cloud`` (an accumulated cloud's newest scan), by default the frame's own
        ``T_world_lidar``. ``estimate_world``, ``truth_world``: the target's position (None: none known).

        Raises:
            ValueError: the image is not the size of the camera given at construction.
        """
        if bgr.shape[:2] != (self.camera.height, self.camera.width):
            raise ValueError(f"a {bgr.shape[1]}x{bgr.shape[0]} image for the {self.camera.width}x"
                             f"{self.camera.height} camera of {self.path}")
        t = _time(stamp_ns)
        self._write("/camera/image/compressed", stamp_ns, {"timestamp": t, "frame_id": self.frames.camera,
                                                           "data": _b64(_jpeg(bgr)), "format": "jpeg"})
        self._write("/camera/calibration", stamp_ns, self._calibration(t))
        self._write("/camera/annotations", stamp_ns, _annotations(t, detections, class_names))
        T_lidar_cloud = np.eye(4) if T_world_cloud is None else np.linalg.inv(T_world_lidar) @ T_world_cloud
        self._write("/lidar/points", stamp_ns, self._cloud(t, cloud_lidar, T_lidar_cloud))
        self._write("/tf", stamp_ns, {"transforms": [
            _transform(t, self.frames.world, self.frames.lidar, T_world_lidar),
            _transform(t, self.frames.lidar, self.frames.camera, self.T_lidar_cam)]})
        self._sphere("/target/estimate", "estimate", stamp_ns, estimate_world, ESTIMATE_COLOUR)
        self._sphere("/target/truth", "truth", stamp_ns, truth_world, TRUTH_COLOUR)

    def track(self, stamp_ns: int, position_world: np.ndarray, variance: np.ndarray, kind: str,
              recording: str = "") -> None:
        """One row of the vEKF's world estimate (``kind``: predict or update): the recording's track so far (a
        new ``recording`` starts a new one) and the newest estimate's 1-sigma ellipsoid.

        Raises:
            ValueError: ``kind`` is neither predict nor update.
        """
        if kind not in TRACK_COLOURS:
            raise ValueError(f"a track row of kind {kind!r}; the vEKF's rows are {' or '.join(TRACK_COLOURS)}")
        if recording != self._tail_recording:
            self._tail.clear()
            self._tail_recording = recording
        self._tail.append((_vec3(position_world), _color(TRACK_COLOURS[kind])))
        t = _time(stamp_ns)
        line = {"type": LINE_STRIP, "pose": _pose(np.eye(4)), "thickness": 2.0, "scale_invariant": True,
                "points": [p for p, _ in self._tail], "colors": [c for _, c in self._tail]}
        sigma = {"pose": _pose(_translation(position_world)), "size": _vec3(2 * np.sqrt(np.maximum(variance, 0.0))),
                 "color": _color(TRACK_SIGMA_COLOUR)}
        entity = self._entity(t, "track", spheres=[sigma], lines=[line],
                              metadata=[{"key": "kind", "value": kind}, {"key": "recording", "value": recording}])
        self._write("/target/track", stamp_ns, {"deletions": [], "entities": [entity]})

    def _write(self, topic: str, stamp_ns: int, message: dict[str, Any]) -> None:
        if self._writer is None:
            raise RuntimeError(f"{self.path}: McapOutput written outside its with block")
        data = json.dumps(message, separators=(",", ":"), allow_nan=False).encode()
        try:
            self._writer.add_message(self._channels[topic], log_time=int(stamp_ns), data=data,
                                     publish_time=int(stamp_ns))
        except OSError as err:
            raise fs_error(self.path, err, "cannot write the MCAP file") from err

    def _calibration(self, t: dict[str, int]) -> dict[str, Any]:
        """The image's intrinsics as CameraInfo states them (K, D; R identity, P = [K | 0])."""
        K = self.camera.K
        model, D = self.camera.distortion
        P = np.hstack([K, np.zeros((3, 1))])
        return {"timestamp": t, "frame_id": self.frames.camera, "width": self.camera.width,
                "height": self.camera.height, "distortion_model": model, "D": [float(v) for v in D],
                "K": [float(v) for v in K.ravel()], "R": [float(v) for v in np.eye(3).ravel()],
                "P": [float(v) for v in P.ravel()]}

    def _cloud(self, t: dict[str, int], points: np.ndarray, T_lidar_cloud: np.ndarray) -> dict[str, Any]:
        """The points packed as little-endian float32 x, y, z, 12 bytes a point, posed in the LiDAR frame."""
        packed = np.ascontiguousarray(np.asarray(points).reshape(-1, 3), dtype="<f4")
        fields = [{"name": name, "offset": 4 * i, "type": FLOAT32} for i, name in enumerate("xyz")]
        return {"timestamp": t, "frame_id": self.frames.lidar, "pose": _pose(T_lidar_cloud), "point_stride": 12,
                "fields": fields, "data": _b64(packed.tobytes())}

    def _sphere(self, topic: str, entity_id: str, stamp_ns: int, position: np.ndarray | None,
                colour: Colour) -> None:
        """A sphere at ``position`` in the world frame; without one, the deletion of the sphere shown before."""
        t = _time(stamp_ns)
        if position is None:
            if self._shown[topic]:
                self._write(topic, stamp_ns, {"deletions": [{"timestamp": t, "type": MATCHING_ID, "id": entity_id}],
                                              "entities": []})
            self._shown[topic] = False
            return
        sphere = {"pose": _pose(_translation(position)), "size": _vec3(np.full(3, SPHERE_M)), "color": _color(colour)}
        self._write(topic, stamp_ns, {"deletions": [], "entities": [self._entity(t, entity_id, spheres=[sphere])]})
        self._shown[topic] = True

    def _entity(self, t: dict[str, int], entity_id: str, **primitives: list[dict[str, Any]]) -> dict[str, Any]:
        """A scene entity in the world frame that stays until the next one of its id replaces it."""
        return {"timestamp": t, "frame_id": self.frames.world, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": False, **primitives}


def _annotations(t: dict[str, int], det: np.ndarray, class_names: Sequence[str]) -> dict[str, Any]:
    """Each box as a closed polygon, its centre's 2-sigma ellipse, and ``class score`` above it."""
    points, texts = [], []
    for x0, y0, x1, y1, score, cls, sx, sy in np.asarray(det, np.float64).reshape(-1, 10)[:, :8].tolist():
        k = int(cls)
        colour = _color(CLASS_COLOURS[k % len(CLASS_COLOURS)])
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        angle = np.linspace(0.0, 2 * np.pi, ELLIPSE_POINTS, endpoint=False)
        ellipse = list(zip(((x0 + x1) / 2 + 2 * sx * np.cos(angle)).tolist(),
                           ((y0 + y1) / 2 + 2 * sy * np.sin(angle)).tolist(), strict=True))
        for polygon, c in ((corners, colour), (ellipse, _color(ELLIPSE_COLOUR))):
            points.append({"timestamp": t, "type": POINTS_LINE_LOOP, "points": [{"x": x, "y": y} for x, y in polygon],
                           "outline_color": c, "thickness": 1.0})
        name = class_names[k] if 0 <= k < len(class_names) else str(k)
        texts.append({"timestamp": t, "position": {"x": x0, "y": max(y0 - 3.0, FONT_PX)}, "text": f"{name} {score:.2f}",
                      "font_size": FONT_PX, "text_color": colour, "background_color": _color((0.0, 0.0, 0.0, 0.5))})
    return {"points": points, "texts": texts}


def _transform(t: dict[str, int], parent: str, child: str, T_parent_child: np.ndarray) -> dict[str, Any]:
    """The child frame's pose in the parent frame (Foxglove's parent -> child transform)."""
    pose = _pose(T_parent_child)
    return {"timestamp": t, "parent_frame_id": parent, "child_frame_id": child, "translation": pose["position"],
            "rotation": pose["orientation"]}


def _time(stamp_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _translation(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _pose(T: np.ndarray) -> dict[str, Any]:
    x, y, z, w = rot_to_quat(np.asarray(T, np.float64)[:3, :3]).tolist()
    return {"position": _vec3(T[:3, 3]), "orientation": {"x": x, "y": y, "z": z, "w": w}}


def _vec3(v: np.ndarray) -> dict[str, float]:
    x, y, z = (float(c) for c in v)
    return {"x": x, "y": y, "z": z}


def _color(c: Colour) -> dict[str, float]:
    return dict(zip("rgba", c, strict=True))


def _jpeg(bgr: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError(f"OpenCV cannot encode a {bgr.shape} {bgr.dtype} image as JPEG")
    return buf.tobytes()


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")
