"""Draft a rig config from a recording (``fusion rig init``), so that nobody writes one by hand.

What is read, and from where:

- the topic of each role (camera, camera_info, lidar, pose, velocity, imu,
  target_pose, distractor_pose) by message type; where several fit, the
  names decide (``left``, ``rect``, ``color``, ``image_raw`` for a camera,
  ``odometry`` / ``local_position`` for the pose; the CameraInfo in the
  camera's namespace) and the draft lists the others;
- the camera model, size and intrinsics from the first CameraInfo (through
  :func:`fusion_data.camera_models.from_camera_info`; a rectified image topic
  takes the rectified camera, P, when CameraInfo describes the raw one);
- rates from each topic's message count over the time span of its files;
- the LiDAR's kind and angles from the directions of its points in the first
  second (a ``ring`` field: spinning; 300 degrees of azimuth or more: a 360
  kind; else the cone or the rectangle of the smaller solid angle that holds
  them), named after a preset when the angles match one;
- frames from the headers, extrinsics from the TF tree
  (:mod:`fusion_data.tf_tree`).

What cannot be decided becomes a ``# TODO:`` comment in the YAML and an
entry of :attr:`RigDraft.todos`. Without CameraInfo the draft knows the image
size but not the intrinsics: ``camera.params`` is then left empty, so that
the YAML does not load until someone fills them in (a guessed focal length
would build a dataset whose projections are silently wrong). Without TF
between camera and LiDAR, ``T_cam_lidar`` is a placeholder that only turns
the LiDAR's axes (x forward, z up) into the camera's optical axes (z forward,
y down); that draft loads, and its TODO says so.
"""

from __future__ import annotations

import json
import re
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

from fusion_data.camera_models import from_camera_info
from fusion_data.config import format_validation_error
from fusion_data.errors import FusionError, InputError
from fusion_data.ingest.decode import (
    CAMERA_INFO_TYPES,
    CAMERA_TYPES,
    IMU_TYPES,
    LIDAR_TYPES,
    POSE_TYPES,
    VELOCITY_TYPES,
    decode_cloud,
    field_view,
    image_to_bgr,
    read_pointcloud2,
)
from fusion_data.ingest.recording import RawMessage, Recording, TopicInfo
from fusion_data.ingest.wire import Cursor, WireError
from fusion_data.lidar_models import KIND_FIELDS, PRESETS, Lidar, LidarKind
from fusion_data.rig import Camera
from fusion_data.tf_tree import TF_TYPES, TfTree, frame_name, read_tf

#: The message types of each role, in the order the draft decides them (camera_info after the camera).
ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "camera": CAMERA_TYPES, "lidar": LIDAR_TYPES, "target_pose": POSE_TYPES, "distractor_pose": POSE_TYPES,
    "pose": POSE_TYPES, "velocity": VELOCITY_TYPES, "imu": IMU_TYPES, "camera_info": CAMERA_INFO_TYPES,
}
#: The order of the roles in the YAML (that of :class:`fusion_data.rig.Topics`).
TOPIC_ORDER = ("camera", "camera_info", "lidar", "pose", "velocity", "imu", "target_pose", "distractor_pose")
#: Name fragments that make a topic likelier (positive) or unlikelier (negative) for a role.
NAME_HINTS: dict[str, dict[str, int]] = {
    "camera": {"rect": 3, "image_raw": 2, "left": 2, "color": 2, "rgb": 1, "camera": 1, "right": -2, "infra": -3,
               "depth": -6, "disparity": -6, "confidence": -6, "thumbnail": -4, "mask": -4, "debug": -4},
    "lidar": {"lidar": 2, "velodyne_points": 2, "points": 1, "registered": -6, "map": -4, "filtered": -3,
              "deskew": -3, "undistort": -3, "ground": -4, "obstacle": -4, "crop": -3, "downsample": -3,
              "voxel": -3, "feature": -4, "surf": -4, "corner": -4},
    "pose": {"odometry": 3, "local_position": 3, "odom": 2, "pose": 1, "setpoint": -6, "goal": -6, "cmd": -6},
    "velocity": {"velocity_body": 4, "body": 2, "velocity": 1, "odom": 1, "local": -1, "setpoint": -6, "cmd": -6},
    "imu": {"imu/data": 2, "raw": -1, "mag": -3},
    "target_pose": {}, "distractor_pose": {},
}
#: Topics a role takes only when their name says so (the motion-capture poses of the other UAVs).
NAME_REQUIRED = {"target_pose": "target", "distractor_pose": "distractor"}
#: The rotation of the placeholder T_cam_lidar: LiDAR x forward, y left, z up -> camera z forward, x right, y down.
R_AXES = [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]
#: The camera parameters each model lists, for the YAML's comment.
PARAM_NAMES = {
    "SIMPLE_PINHOLE": "f, cx, cy", "PINHOLE": "fx, fy, cx, cy", "SIMPLE_RADIAL": "f, cx, cy, k",
    "RADIAL": "f, cx, cy, k1, k2", "OPENCV": "fx, fy, cx, cy, k1, k2, p1, p2",
    "FULL_OPENCV": "fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6", "OPENCV_FISHEYE": "fx, fy, cx, cy, k1, k2, k3, k4",
}

#: How much of a topic its rate is measured over: seconds after its first message, and messages.
RATE_WINDOW_S = 2.0
RATE_MESSAGES = 1000
#: How much LiDAR the draft measures: seconds after the first scan, messages, points.
SAMPLE_S = 1.0
SAMPLE_MESSAGES = 200
SAMPLE_POINTS = 2_000_000
#: Points nearer than this (metres) are no returns (Livox reports a missed return as (0, 0, 0)).
MIN_RANGE_M = 0.05
#: The share of the directions the angles ignore at each end (stray returns).
OUTLIER_PERCENT = 0.05
#: An azimuth span from which a LiDAR sees all around.
FULL_CIRCLE_DEG = 300.0
#: A field of view centred further than this off the LiDAR's x axis is named as such.
CENTRE_TOLERANCE_DEG = 10.0
#: Angles within this (degrees, or this share of the angle, whichever is larger) match a preset.
PRESET_TOLERANCE_DEG = 1.5
PRESET_TOLERANCE = 0.05


# -- topics ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicChoice:
    """The topic picked for a role, every topic of a right type (``candidates``), and why this one."""

    role: str
    topic: str
    msgtype: str
    candidates: tuple[str, ...]
    reason: str

    def describe(self) -> str:
        """``/a [type]`` and, with several candidates, which others there were and why this one."""
        text = f"{self.role}: {self.topic} [{self.msgtype}]"
        others = [t for t in self.candidates if t != self.topic]
        return text + (f"; also {', '.join(others)}; picked {self.topic}: {self.reason}" if others else "")


def _hits(role: str, topic: str) -> dict[str, int]:
    """The name hints of ``role`` that ``topic`` contains."""
    name = topic.lower()
    return {frag: w for frag, w in NAME_HINTS[role].items() if frag in name}


def _score(role: str, topic: str, msgtype: str) -> int:
    """How likely ``topic`` is ``role``'s: its name hints, a raw image over a compressed one, TF poses last."""
    score = sum(_hits(role, topic).values())
    if msgtype == "sensor_msgs/msg/Image":
        score += 1
    if role == "pose" and msgtype in TF_TYPES:
        score -= 10
    return score


def _eligible(role: str, topic: str, chosen: Mapping[str, TopicChoice]) -> bool:
    """Whether ``topic`` may fill ``role`` at all (the other UAVs' poses and /tf_static are no body pose)."""
    name = topic.lower()
    if role in NAME_REQUIRED:
        return NAME_REQUIRED[role] in name
    if role == "pose":
        taken = {c.topic for r, c in chosen.items() if r in NAME_REQUIRED}
        return topic not in taken and "tf_static" not in name and not any(w in name for w in NAME_REQUIRED.values())
    return True


def _path_parts(topic: str) -> list[str]:
    return [p for p in topic.split("/") if p]


def _beside(camera: str | None, candidates: Sequence[str]) -> tuple[str, str]:
    """The CameraInfo that shares the most of the camera's namespace, and why."""
    if len(candidates) == 1:
        return candidates[0], "the only one"
    cam = _path_parts(camera or "")[:-1]

    def shared(topic: str) -> int:
        n = 0
        for a, b in zip(cam, _path_parts(topic)[:-1], strict=False):
            if a != b:
                break
            n += 1
        return n

    best = max(candidates, key=lambda t: (shared(t), -candidates.index(t)))
    return best, "it shares the camera's namespace" if shared(best) else "no CameraInfo shares the camera's namespace"


def _reason(role: str, best: str, candidates: Sequence[str], topics: Mapping[str, TopicInfo]) -> str:
    """Why ``best`` was picked among ``candidates``: its name hints, a raw image, or its name's order."""
    if len(candidates) == 1:
        return "the only one"
    hints = [f for f, w in _hits(role, best).items() if w > 0]
    why = [f"its name has {', '.join(hints)}"] if hints else []
    if topics[best].msgtype == "sensor_msgs/msg/Image" and \
            any(topics[t].msgtype != topics[best].msgtype for t in candidates):
        why.append("a raw image before a compressed one")
    return "; ".join(why) or "the first by name (no name hint decides)"


def _choose(role: str, topics: Mapping[str, TopicInfo], chosen: Mapping[str, TopicChoice]) -> TopicChoice | None:
    """The topic for ``role`` among those of a right type that hold messages, or None."""
    cands = [t for t, i in sorted(topics.items())
             if i.msgtype in ROLE_TYPES[role] and i.count > 0 and _eligible(role, t, chosen)]
    if not cands:
        return None
    if role == "camera_info":
        cam = chosen.get("camera")
        best, reason = _beside(cam.topic if cam else None, cands)
    else:
        best = min(cands, key=lambda t: (-_score(role, t, topics[t].msgtype), t))
        reason = _reason(role, best, cands, topics)
    return TopicChoice(role, best, topics[best].msgtype, tuple(cands), reason)


def choose_topics(topics: Mapping[str, TopicInfo]) -> dict[str, TopicChoice]:
    """The topic of each role a recording holds (roles it lacks are left out)."""
    chosen: dict[str, TopicChoice] = {}
    for role in ROLE_TYPES:
        choice = _choose(role, topics, chosen)
        if choice is not None:
            chosen[role] = choice
    return chosen


# -- rates -------------------------------------------------------------------------------------


def _stamp(msg: RawMessage) -> int:
    """A message's header stamp (its log time for the types without a header, or when it does not parse)."""
    if msg.msgtype in TF_TYPES:
        return msg.log_ns
    try:
        return Cursor(msg.data, msg.serialization == "cdr").header()[0]
    except WireError:
        return msg.log_ns


def topic_rate(rec: Recording, topic: str, seconds: float = RATE_WINDOW_S) -> float | None:
    """Messages per second over the topic's first ``seconds`` (at most :data:`RATE_MESSAGES` messages), from
    their header stamps; None with fewer than two messages.

    The topic's own stretch, not the file's: topics of one file may cover
    different stretches (the real Luminar bag of ../shared/data/real holds
    5 scans in 0.4 s of a 7.6 s file). Header stamps, not log times: those
    carry the recorder's jitter (the same bag's log times say 11 Hz, its
    stamps 10 Hz).
    """
    stamps: list[int] = []
    logs: list[int] = []
    for msg in rec.messages([topic]):
        if logs and (msg.log_ns > logs[0] + seconds * 1e9 or len(logs) >= RATE_MESSAGES):
            break
        stamps.append(_stamp(msg))
        logs.append(msg.log_ns)
    for times in (stamps, logs):  # log times when the stamps do not advance (drivers that leave them zero)
        span = max(times, default=0) - min(times, default=0)
        if len(times) >= 2 and span > 0:
            return (len(times) - 1) / (span / 1e9)
    return None


def nice_rate(rate: float) -> float:
    """A measured rate as a data sheet gives it: the nearest whole number when within 3 %, else 0.1 Hz."""
    near = round(rate)
    if near > 0 and abs(rate - near) <= 0.03 * rate:
        return float(near)
    return round(rate, 1)


def _rate_text(rate: float | None) -> str:
    return "rate unknown" if rate is None else f"{rate:.3g} Hz"


# -- camera ------------------------------------------------------------------------------------


def info_field(info: object, name: str) -> np.ndarray:
    """A CameraInfo array by its ROS1 name (``K``, ``D``, ``P``), also under ROS2's lower-case name."""
    value = getattr(info, name) if hasattr(info, name) else getattr(info, name.lower())
    return np.asarray(value, dtype=np.float64).ravel()


def _uses_projection(info: object, rectified: bool) -> bool:
    """Whether a rectified image follows P rather than K and D: CameraInfo describes the raw camera."""
    P = info_field(info, "P")
    return rectified and bool(info_field(info, "D").any()) and len(P) == 12 and bool(P[[0, 5]].all())


def camera_from_info(info: object, rectified: bool = False, source: str = "CameraInfo") -> Camera:
    """The rig camera a sensor_msgs/CameraInfo describes (ROS1 ``K``/``D`` or ROS2 ``k``/``d``).

    ``rectified``: the image topic is rectified (``image_rect``), so when
    CameraInfo holds the raw camera's distortion, the camera is P's pinhole.
    The rate is left at its default (CameraInfo does not state it).

    Raises:
        InputError: an unknown distortion model, or a K that is no camera (all zero: not calibrated).
    """
    if _uses_projection(info, rectified):
        P = info_field(info, "P")
        model, params = "PINHOLE", [float(P[0]), float(P[5]), float(P[2]), float(P[6])]
    else:
        model, params = from_camera_info(str(info.distortion_model),  # type: ignore[attr-defined]
                                         info_field(info, "D"), info_field(info, "K"), source)
    data = {"model": model, "width": int(info.width), "height": int(info.height),  # type: ignore[attr-defined]
            "params": params}
    try:
        return Camera.model_validate(data)
    except ValidationError as err:
        raise InputError(format_validation_error(err, Camera, source)) from err


def _known_encoding(encoding: str) -> bool:
    """Whether a rig camera takes this image encoding (the rig's own validator decides)."""
    try:
        Camera(width=1, height=1, params=[1.0, 1.0, 0.0, 0.0], encoding=encoding)
    except ValidationError:
        return False
    return True


def first_message(rec: Recording, topic: str) -> object:
    """The first message of ``topic``, deserialised.

    Raises:
        InputError: the topic holds no message (a count of 0, or all of them past a damage).
    """
    for msg in rec.messages([topic]):
        return rec.deserialize(msg)
    raise InputError(f"{rec.where}: {topic} holds no message")


def image_size(msg: object) -> tuple[int, int]:
    """(width, height) of an Image (its fields) or a CompressedImage (decoded)."""
    if hasattr(msg, "format"):
        _, bgr = image_to_bgr(msg)
        return bgr.shape[1], bgr.shape[0]
    return int(msg.width), int(msg.height)  # type: ignore[attr-defined]


# -- LiDAR -------------------------------------------------------------------------------------


@dataclass
class LidarSample:
    """The LiDAR's first second: the directions (N, 3) of its returns, how many messages and points
    (returns or not) that was, its frame, and the distinct values of a ``ring`` field (None without one)."""

    topic: str
    msgtype: str
    frame_id: str
    directions: np.ndarray
    messages: int
    points: int
    rings: int | None


def _rings(msg_data: bytes | memoryview, cdr: bool) -> set[int] | None:
    """The ``ring`` values of a PointCloud2 (None without that field)."""
    layout = read_pointcloud2(msg_data, cdr)
    if "ring" not in layout.fields:
        return None
    return {int(v) for v in np.unique(field_view(layout, "ring"))}


def sample_lidar(rec: Recording, topic: str, seconds: float = SAMPLE_S) -> LidarSample:
    """Read the LiDAR for ``seconds`` from its first message (at most :data:`SAMPLE_MESSAGES` messages and
    :data:`SAMPLE_POINTS` points). Raises InputError when a scan does not decode."""
    dirs: list[np.ndarray] = []
    rings: set[int] | None = None
    frame, msgtype, n_msgs, n_points, t0 = "", "", 0, 0, None
    for msg in rec.messages([topic]):
        t0 = msg.log_ns if t0 is None else t0
        if msg.log_ns > t0 + seconds * 1e9 or n_msgs >= SAMPLE_MESSAGES or n_points >= SAMPLE_POINTS:
            break
        cloud = decode_cloud(msg.msgtype, msg.data, msg.serialization)
        xyz = cloud.xyz.astype(np.float64)
        r = np.linalg.norm(xyz, axis=1)
        ok = np.isfinite(r) & (r > MIN_RANGE_M)
        dirs.append(xyz[ok] / r[ok, None])
        if msg.msgtype == "sensor_msgs/msg/PointCloud2":
            found = _rings(msg.data, msg.serialization == "cdr")
            rings = None if found is None else (rings or set()) | found
        frame, msgtype = frame or cloud.frame_id, msg.msgtype
        n_msgs, n_points = n_msgs + 1, n_points + len(xyz)
    d = np.concatenate(dirs) if dirs else np.zeros((0, 3))
    return LidarSample(topic, msgtype, frame, d, n_msgs, n_points, None if rings is None else len(rings))


@dataclass
class LidarFit:
    """The field of view the points show: the kind, its angle fields (as :class:`Lidar` takes them), the
    azimuth the view is centred on (0: the LiDAR's x axis), and what does not fit the schema."""

    kind: LidarKind
    angles: dict[str, Any]
    centre_azimuth_deg: float
    problem: str | None = None

    def describe(self) -> str:
        """The kind and its measured angles on one line."""
        angles = ", ".join(f"{k} {v}" for k, v in self.angles.items())
        return f"{self.kind} ({angles})"


def _ceil(v: float, step: float = 0.1) -> float:
    return round(float(np.ceil(v / step - 1e-9) * step), 6)


def _floor(v: float, step: float = 0.1) -> float:
    return round(float(np.floor(v / step + 1e-9) * step), 6)


def azimuth_interval(az_deg: np.ndarray) -> tuple[float, float]:
    """(span, centre) in degrees of the smallest azimuth interval that holds every direction."""
    a = np.sort(np.mod(az_deg, 360.0))
    gaps = np.diff(np.concatenate([a, [a[0] + 360.0]]))
    i = int(np.argmax(gaps))
    span = 360.0 - float(gaps[i])
    centre = float(np.mod(a[(i + 1) % len(a)] + span / 2 + 180.0, 360.0) - 180.0)
    return span, centre


def _angles(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Azimuth, elevation and angle off the x axis (degrees) of directions (N, 3)."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    return (np.degrees(np.arctan2(y, x)), np.degrees(np.arctan2(z, np.hypot(x, y))),
            np.degrees(np.arctan2(np.hypot(y, z), x)))


def _all_round(el: np.ndarray, rings: int | None) -> LidarFit:
    """A 360-degree LiDAR: spinning with its rings, or non-repetitive."""
    lo, hi = np.percentile(el, [OUTLIER_PERCENT, 100 - OUTLIER_PERCENT])
    angles: dict[str, Any] = {"vertical_range_deg": [max(-90.0, _floor(lo)), min(90.0, _ceil(hi))]}
    if rings:
        angles["beams"] = rings
    return LidarFit("spinning" if rings else "non-repetitive-360", angles, 0.0)


def _cone_or_rectangle(d: np.ndarray, centre: float) -> LidarFit:
    """The cone around the axis or the rectangle of azimuth by elevation, whichever holds the directions in
    the smaller solid angle (a disc of points fills its square's corners no more than a rectangle its cone).

    Both are symmetric about the axis, as :meth:`Lidar.in_view` takes them: the larger side of each angle counts.
    """
    c, s = np.cos(np.radians(-centre)), np.sin(np.radians(-centre))
    turned = d @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    az, el, off = _angles(turned)
    q = 100 - OUTLIER_PERCENT
    cone, h, v = (2 * float(np.percentile(a, q)) for a in (off, np.abs(az), np.abs(el)))
    cone_sr = 2 * np.pi * (1 - np.cos(np.radians(cone / 2)))
    rect_sr = np.radians(h) * 2 * np.sin(np.radians(v / 2))
    problem = None
    if centre:
        problem = (f"the points centre on azimuth {centre:.0f} deg of the LiDAR frame, but the rig's fields of view "
                   "centre on its x axis: give the LiDAR in a frame whose x axis looks forward")
    if cone < 180 and (cone_sr <= rect_sr or max(h, v) >= 180):
        return LidarFit("circular", {"fov_deg": _ceil(cone)}, centre, problem)
    if max(h, v) >= 180:
        return LidarFit("non-repetitive-360", {"vertical_range_deg": [_floor(el.min()), _ceil(el.max())]}, centre,
                        f"the points span {h:.0f} deg of azimuth: neither a cone nor a rectangle under 180 deg")
    return LidarFit("rectangular", {"horizontal_fov_deg": _ceil(h), "vertical_fov_deg": _ceil(v)}, centre, problem)


def fit_lidar(sample: LidarSample) -> LidarFit | None:
    """The kind and angles of the LiDAR's field of view from its sample; None without returns."""
    if len(sample.directions) < 100:
        return None
    az, el, _ = _angles(sample.directions)
    span, centre = azimuth_interval(az)
    if sample.rings or span >= FULL_CIRCLE_DEG:
        return _all_round(el, sample.rings)
    return _cone_or_rectangle(sample.directions, centre if abs(centre) > CENTRE_TOLERANCE_DEG else 0.0)


def _fits(key: str, got: np.ndarray, want: np.ndarray, within: bool) -> bool:
    """Whether measured angles match a preset's within the tolerance; ``within``: lie inside its view."""
    if key == "beams":
        return bool(got[0] <= want[0]) if within else bool(got[0] == want[0])
    tol = np.maximum(PRESET_TOLERANCE_DEG, PRESET_TOLERANCE * np.abs(want))
    if not within:
        return bool(np.all(np.abs(got - want) <= tol))
    outward = np.array([-1.0, 1.0]) if key == "vertical_range_deg" else np.ones(1)  # lower bound down, upper up
    return bool(np.all((got - want) * outward <= tol))


def match_preset(fit: LidarFit, within: bool = False) -> str | None:
    """The preset whose kind and angles the fit matches (the closest when several do), or None.

    ``within``: the preset whose view holds the measured one, for a LiDAR
    that sees part of its view return nothing (the upper beams outdoors see sky).
    """
    if fit.problem:
        return None
    found = []
    for name, preset in PRESETS.items():
        if preset["kind"] != fit.kind:
            continue
        pairs = [(key, np.ravel(fit.angles[key]).astype(float), np.ravel(preset[key]).astype(float))
                 for key in KIND_FIELDS[fit.kind]]
        if all(_fits(key, got, want, within) for key, got, want in pairs):
            found.append((sum(float(np.abs(got - want).sum()) for _, got, want in pairs), name))
    return min(found)[1] if found else None


def round_significant(value: float, digits: int = 3) -> int:
    """An integer rounded to ``digits`` significant digits (99,780 -> 99,800)."""
    if value <= 0:
        return 0
    scale = 10 ** max(0, int(np.floor(np.log10(value))) - digits + 1)
    return int(round(value / scale) * scale)


# -- the draft ---------------------------------------------------------------------------------


@dataclass
class RigDraft:
    """A drafted rig: what was found (typed), the YAML's values, its comments and its TODOs.

    ``config`` holds the rig's keys in YAML order; ``comments`` maps a dotted
    key (``camera.model``) to the comment written beside it, ``before`` to
    comment lines written above it. :attr:`todos` is what could not be decided.
    """

    name: str
    sources: list[str]
    topics: dict[str, TopicChoice] = field(default_factory=dict)
    frames: dict[str, str] = field(default_factory=dict)
    camera: Camera | None = None
    lidar: Lidar | None = None
    lidar_fit: LidarFit | None = None
    T_cam_lidar: np.ndarray | None = None
    T_body_lidar: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    todos: list[str] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    comments: dict[str, str] = field(default_factory=dict)
    before: dict[str, list[str]] = field(default_factory=dict)

    def note(self, key: str, value: Any, comment: str | None = None) -> None:
        """Set the YAML value at a dotted key (``camera.width``), with its comment."""
        *parents, last = key.split(".")
        node = self.config
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
        if comment:
            self.comments[key] = comment

    def todo(self, key: str, text: str) -> None:
        """Something the draft could not decide: a ``# TODO:`` above ``key`` and a summary line."""
        self.todos.append(text)
        self.before.setdefault(key, []).append(f"TODO: {text}")

    def yaml_text(self) -> str:
        """The rig as commented YAML that :func:`fusion_data.rig.load_rig` loads (when :attr:`todos` is empty;
        with TODOs it may not: an unknown intrinsic is left empty on purpose)."""
        head = [f"# Rig drafted by `fusion rig init` from {', '.join(self.sources)}.",
                "# Check each value against the sensors' data sheets and calibration, then run `fusion rig check`."]
        if self.todos:
            head.append(f"# {len(self.todos)} TODO(s) below: what the recording does not say.")
        return "\n".join([*head, "", *render_yaml(self.config, self.comments, self.before)]) + "\n"

    def summary(self) -> list[str]:
        """Lines to print: what was found, what was picked among several, and the TODOs."""
        return [*self.notes, *(f"TODO: {t}" for t in self.todos)]


# -- YAML rendering ----------------------------------------------------------------------------

_PLAIN = re.compile(r"[A-Za-z_/][\w/.\-, ()]*")
#: The column the comments beside values start at (as in configs/rig/*.yaml).
COMMENT_COLUMN = 28
#: Comment lines above keys are wrapped at this width.
COMMENT_WIDTH = 100


def yaml_scalar(value: Any) -> str:
    """One value in YAML's flow style: numbers without float noise, strings plain when YAML reads them back."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        return np.format_float_positional(round(float(value), 6), trim="-")
    if isinstance(value, list | tuple):
        return "[" + ", ".join(yaml_scalar(v) for v in value) + "]"
    text = str(value)
    return text if _PLAIN.fullmatch(text) and yaml.safe_load(text) == text else json.dumps(text)


def _beside_comment(text: str, comment: str | None) -> str:
    if not comment:
        return text
    return (text.ljust(COMMENT_COLUMN) if len(text) < COMMENT_COLUMN else text + "  ") + f"# {comment}"


def _value_lines(prefix: str, value: Any, comment: str | None) -> list[str]:
    """``key: value`` lines; a matrix (list of lists) one row a line, aligned under its first row."""
    if isinstance(value, list) and value and all(isinstance(r, list) for r in value):
        rows = [yaml_scalar(r) for r in value]
        pad = " " * (len(prefix) + 1)
        lines = [f"{prefix}[{rows[0]}"] + [f"{pad}{r}" for r in rows[1:]]
        lines = [line + "," for line in lines[:-1]] + [lines[-1] + "]"]
        return [*lines[:-1], _beside_comment(lines[-1], comment)]
    return [_beside_comment(prefix + yaml_scalar(value), comment)]


def render_yaml(config: Mapping[str, Any], comments: Mapping[str, str], before: Mapping[str, list[str]],
                path: str = "", indent: int = 0) -> list[str]:
    """YAML lines of a nested mapping with comments beside (``comments``) and above (``before``) its keys."""
    lines: list[str] = []
    for key, value in config.items():
        dotted = f"{path}.{key}" if path else key
        pad = "  " * indent
        if indent == 0 and lines and isinstance(value, Mapping):
            lines.append("")
        for comment in before.get(dotted, []):
            wrapped = textwrap.wrap(comment, COMMENT_WIDTH - len(pad))
            lines += [f"{pad}# {wrapped[0]}", *(f"{pad}#   {w}" for w in wrapped[1:])]
        if isinstance(value, Mapping):
            lines.append(_beside_comment(f"{pad}{key}:", comments.get(dotted)))
            lines += render_yaml(value, comments, before, dotted, indent + 1)
        else:
            lines += _value_lines(f"{pad}{key}: ", value, comments.get(dotted))
    return lines


# -- drafting ----------------------------------------------------------------------------------


def _skeleton(name: str, description: str) -> dict[str, Any]:
    """The rig's sections in YAML order, for the draft to fill."""
    return {"name": name, "description": description, "topics": {},
            "frames": {"world": None, "body": None, "lidar": None, "camera": None},
            "camera": {}, "lidar": {}, "extrinsics": {}, "time_offsets": {}}


def _missing_message(rec: Recording, missing: Sequence[str]) -> str:
    """The one-line error for a recording without a camera or LiDAR topic."""
    what = " and no ".join(f"{role} topic ({' or '.join(ROLE_TYPES[role])})" for role in missing)
    listing = ", ".join(f"{t} [{i.msgtype}]" for t, i in sorted(rec.topics.items())) or "none"
    damage = "".join(f"; the recording is damaged: {d}" for d in rec.damage)
    return f"{rec.where}: no {what}; recording topics: {listing}{damage}"


class _Drafter:
    """Fills a :class:`RigDraft` section by section from one open recording."""

    def __init__(self, rec: Recording, partial: bool) -> None:
        self.rec, self.partial = rec, partial
        self.tree: TfTree = read_tf(rec)
        names = ", ".join(p.name for p in rec.paths)
        self.d = RigDraft(rec.name, [str(p) for p in rec.paths],
                          config=_skeleton(rec.name, f"drafted by fusion rig init from {names}"))
        self.sources: dict[str, str] = {}  # frame role -> where its id came from

    def run(self) -> RigDraft:
        start, stop = self.rec.span_ns
        self.d.notes.append(f"{self.rec.where}: {(stop - start) / 1e9:.1f} s, {len(self.rec.topics)} topics")
        self.d.notes += [f"warning: {d}" for d in self.rec.damage]
        self.topics()
        self.camera()
        self.lidar()
        self.body_and_world()
        self.extrinsics()
        for key in ("camera_ns", "lidar_ns", "pose_ns"):
            self.d.note(f"time_offsets.{key}", 0)
        self.d.before["time_offsets"] = ["A recording cannot tell its sensors' clock offsets: 0 until measured."]
        return self.d

    # -- topics ----------------------------------------------------------------------------
    def topics(self) -> None:
        """Pick each role's topic; a camera and a LiDAR are required unless the draft is partial."""
        d = self.d
        d.topics = choose_topics(self.rec.topics)
        missing = [r for r in ("camera", "lidar") if r not in d.topics]
        if missing and not self.partial:
            raise InputError(_missing_message(self.rec, missing))
        for role in TOPIC_ORDER:
            key, choice = f"topics.{role}", d.topics.get(role)
            if choice is None:
                d.note(key, None, "none in the recording")
                if role == "pose":
                    d.todo(key, "no pose topic: a rig that moves needs one (else scans are accumulated "
                           "without motion compensation)")
                continue
            rate = _rate_text(topic_rate(self.rec, choice.topic))
            d.note(key, choice.topic, f"{choice.msgtype}, {rate}")
            if len(choice.candidates) > 1:
                d.before[key] = [f"{role} topics: {', '.join(choice.candidates)}",
                                 f"picked {choice.topic}: {choice.reason}"]
            d.notes.append(f"{choice.describe()}; {rate}")

    # -- camera ----------------------------------------------------------------------------
    def camera(self) -> None:
        """Size and frame from the first image, model and intrinsics from the first CameraInfo."""
        d, cam = self.d, self.d.topics.get("camera")
        if cam is None:
            d.note("camera.model", "PINHOLE")
            d.note("camera.params", [])
            d.todo("camera", "no camera topic: give the camera's model, size and params")
            return
        msg = first_message(self.rec, cam.topic)
        size = image_size(msg)
        self.frame("camera", msg.header.frame_id, f"header of {cam.topic}")  # type: ignore[attr-defined]
        camera, source = self._intrinsics(cam.topic, size)
        d.camera = camera
        model = camera.model if camera else "PINHOLE"
        d.note("camera.model", model, source)
        d.note("camera.width", size[0])
        d.note("camera.height", size[1], "from the first image")
        d.note("camera.params", camera.params if camera else [], PARAM_NAMES[model])
        rate = topic_rate(self.rec, cam.topic)
        d.note("camera.rate_hz", nice_rate(rate) if rate else 10.0, f"measured {_rate_text(rate)}")
        if rate is None:
            d.todo("camera.rate_hz", f"{cam.topic} holds one image: give the camera's frame rate")
        encoding = getattr(msg, "encoding", None)
        if encoding is not None and _known_encoding(encoding):
            d.note("camera.encoding", encoding)
        d.notes.append(f"camera: {model} {size[0]}x{size[1]}, {source}")

    def _intrinsics(self, image_topic: str, size: tuple[int, int]) -> tuple[Camera | None, str]:
        """The camera of the chosen CameraInfo (None, with a TODO, without a usable one) and where it came from."""
        choice = self.d.topics.get("camera_info")
        if choice is None:
            self.d.todo("camera.params", "no CameraInfo in the recording: calibrate the camera and give its model "
                        "and params (left empty, the rig does not load until then)")
            return None, "no CameraInfo: intrinsics unknown"
        info = first_message(self.rec, choice.topic)
        rectified = "rect" in image_topic.lower()
        try:
            camera = camera_from_info(info, rectified, f"CameraInfo {choice.topic}")
        except InputError as err:
            self.d.todo("camera.params", f"{err}: calibrate the camera and give its model and params")
            return None, f"CameraInfo {choice.topic} unusable"
        if (camera.width, camera.height) != size:
            self.d.todo("camera", f"CameraInfo {choice.topic} is for {camera.width}x{camera.height} images, "
                        f"the images are {size[0]}x{size[1]} (binning or ROI?): check the intrinsics")
        how = "P of a rectified image" if _uses_projection(info, rectified) else \
            f"{info.distortion_model or 'no'} distortion"  # type: ignore[attr-defined]
        return camera, f"from CameraInfo {choice.topic} ({how})"

    # -- LiDAR -----------------------------------------------------------------------------
    def lidar(self) -> None:
        """Kind, angles, rates and frame from the LiDAR's first second."""
        d, choice = self.d, self.d.topics.get("lidar")
        if choice is None:
            d.note("lidar.kind", None)
            d.todo("lidar", "no LiDAR topic: give the LiDAR's preset (model) or kind and angles")
            return
        sample = sample_lidar(self.rec, choice.topic)
        self.frame("lidar", sample.frame_id, f"header of {choice.topic}")
        fit = fit_lidar(sample)
        d.lidar_fit = fit
        if fit is None:
            d.note("lidar.kind", None)
            d.todo("lidar", f"no returns in the first {SAMPLE_S:g} s of {choice.topic}: give the LiDAR's preset "
                   "(model) or kind and angles")
            return
        self._lidar_config(sample, fit, topic_rate(self.rec, choice.topic))
        try:
            d.lidar = Lidar.model_validate(d.config["lidar"])
        except ValidationError:
            d.lidar = None  # a TODO already says what is missing

    def _lidar_config(self, sample: LidarSample, fit: LidarFit, rate: float | None) -> None:
        d = self.d
        preset = match_preset(fit)
        rate_hz = nice_rate(rate) if rate else None
        per_scan = sample.points / max(sample.messages, 1)
        if preset:
            d.note("lidar.model", preset, "the measured angles match this preset")
        how = f"{sample.rings} rings" if sample.rings else "the point directions"
        d.note("lidar.kind", fit.kind, f"from {how}" + (" (Livox CustomMsg)" if "livox" in sample.msgtype else ""))
        for key in KIND_FIELDS[fit.kind]:
            value = PRESETS[preset][key] if preset else fit.angles[key]
            measured = fit.angles[key]
            d.note(f"lidar.{key}", value, f"measured {yaml_scalar(measured)}" if measured != value else "measured")
        pps = round_significant(per_scan * rate_hz) if rate_hz else None
        d.note("lidar.points_per_second", pps, f"{per_scan:,.0f} points per scan")
        d.note("lidar.scan_rate_hz", rate_hz, f"measured {_rate_text(rate)}")
        if fit.problem:
            d.todo("lidar", fit.problem)
        holding = None if preset else match_preset(fit, within=True)
        if holding:
            view = ", ".join(f"{k} {yaml_scalar(PRESETS[holding][k])}" for k in KIND_FIELDS[fit.kind])
            d.todo("lidar", f"the returns cover {fit.describe()}, inside {holding}'s {view}: if part of the view "
                   f"returned nothing (sky), the LiDAR may be the preset {holding} (then write model: {holding} "
                   "and its angles)")
        if rate_hz is None:
            d.todo("lidar.scan_rate_hz", f"{sample.topic} holds one scan: give the scan rate and points per second")
        match = f"; matches preset {preset}" if preset else \
            f"; no preset matches, the view lies inside {holding}'s" if holding else "; no preset matches"
        d.notes.append(f"lidar: {fit.describe()} from {how}, {per_scan:,.0f} points per scan, "
                       f"{_rate_text(rate)}{match}")

    # -- frames and extrinsics -------------------------------------------------------------
    def frame(self, role: str, frame_id: str | None, source: str) -> None:
        """Set a frame id (the first source that gives one wins)."""
        other = {"body": "world", "world": "body"}.get(role)
        if frame_id and self.d.frames.get(role) is None and (other is None or
                                                              frame_name(frame_id) != self.d.frames.get(other)):
            self.d.frames[role] = frame_name(frame_id)
            self.sources[role] = source
            self.d.note(f"frames.{role}", frame_name(frame_id), source)

    def body_and_world(self) -> None:
        """Body and world frames from the pose, the TF tree above the LiDAR, the velocity or the IMU."""
        pose = self.d.topics.get("pose")
        if pose is not None and pose.msgtype in TF_TYPES:
            # the moving edge nearest above the LiDAR: the body in its world (poses_of reads that one edge)
            for frame in self.tree.ancestors(self.d.frames.get("lidar", "")):
                edge = self.tree.edges.get(frame)
                if edge is not None and not edge.fixed:
                    self.frame("world", edge.parent, f"moving TF edge on {pose.topic}")
                    self.frame("body", frame, f"moving TF edge on {pose.topic}")
                    break
        elif pose is not None:
            msg = first_message(self.rec, pose.topic)
            self.frame("world", msg.header.frame_id, f"header of {pose.topic}")  # type: ignore[attr-defined]
            self.frame("body", getattr(msg, "child_frame_id", None), f"child frame of {pose.topic}")
        self.frame("body", self._fixed_root(self.d.frames.get("lidar")), "the fixed TF tree above the LiDAR")
        for role in ("velocity", "imu"):
            choice = self.d.topics.get(role)
            if choice is not None and self.d.frames.get("body") is None:
                msg = first_message(self.rec, choice.topic)
                # an Odometry's twist is in its child frame; a TwistStamped's and an Imu's in their header's
                body = getattr(msg, "child_frame_id", None) if choice.msgtype == "nav_msgs/msg/Odometry" else \
                    msg.header.frame_id  # type: ignore[attr-defined]
                where = "child frame" if choice.msgtype == "nav_msgs/msg/Odometry" else "header"
                self.frame("body", body, f"{where} of {choice.topic}")
        self._defaults(pose is not None)
        self.d.notes.append("frames: " + ", ".join(f"{r} {self.d.frames[r]} ({self.sources.get(r, 'default')})"
                                                   for r in ("world", "body", "lidar", "camera")))

    def _fixed_root(self, frame: str | None) -> str | None:
        """The highest frame above ``frame`` joined to it by fixed TF edges (None when there is none)."""
        if not frame:
            return None
        top = frame_name(frame)
        while top in self.tree.edges and self.tree.edges[top].fixed and self.tree.edges[top].parent != frame:
            top = self.tree.edges[top].parent
        return top if top != frame_name(frame) else None

    def _defaults(self, has_pose: bool) -> None:
        """The Rig's default ids for the frames nothing named, with a TODO where they matter."""
        defaults = {"world": "map", "body": "base_link", "lidar": "livox_frame", "camera": "camera_optical_frame"}
        pose = self.d.topics.get("pose")
        for role, default in defaults.items():
            if self.d.frames.get(role) is None:
                self.d.frames[role] = default
                self.d.note(f"frames.{role}", default, "default: nothing in the recording names it")
                tf_pose = pose is not None and pose.msgtype in TF_TYPES
                if (role == "body" and has_pose) or (role == "world" and tf_pose):
                    self.d.todo(f"frames.{role}", f"the recording does not name the {role} frame")

    def extrinsics(self) -> None:
        """T_cam_lidar and T_body_lidar from the fixed TF chain between the frames, else placeholders."""
        fr = self.d.frames
        self.d.T_cam_lidar = self._transform("T_cam_lidar", fr["camera"], fr["lidar"], np.array(R_AXES), True)
        self.d.T_body_lidar = self._transform("T_body_lidar", fr["body"], fr["lidar"], np.eye(3),
                                              "pose" in self.d.topics)

    def _transform(self, name: str, target: str, source: str, R: np.ndarray, needed: bool) -> np.ndarray:
        """The TF chain's T_target_source, or a placeholder of rotation ``R`` (a TODO when ``needed``)."""
        key = f"extrinsics.{name}"
        chain = self.tree.chain(target, source)
        T = np.eye(4)
        T[:3, :3] = R
        if target == source:
            self.d.before[key] = [f"{target} is the LiDAR frame itself: identity"]
            T = np.eye(4)
        elif chain is not None and chain.fixed:
            self.d.before[key] = [f"from TF: {chain.describe()}"]
            T = chain.T
        else:
            why = f"only moving TF joins {target} and {source} ({chain.describe()})" if chain else \
                f"no TF joins {target} and {source}"
            self.d.before[key] = ["placeholder: " + ("the LiDAR's axes turned into the camera's optical axes"
                                                     if name == "T_cam_lidar" else "identity")]
            if needed:
                self.d.todo(key, f"{why}: calibrate and give R and t")
        self.d.note(f"{key}.R", [[round(float(v), 6) for v in row] for row in T[:3, :3]])
        self.d.note(f"{key}.t", [round(float(v), 6) for v in T[:3, 3]], "metres")
        self.d.notes.append(f"{name}: {self.d.before[key][0]}")
        return T


def draft_rig(paths: Sequence[Path], partial: bool = False) -> RigDraft:
    """Draft a rig config from the files of one recording (see the module's docstring for what is read).

    ``partial``: draft even without a camera or LiDAR topic (their sections
    become TODOs) instead of refusing the recording.

    Raises:
        InputError: a path is missing or not a recording; the recording has no
            camera or no LiDAR topic (unless ``partial``); a message does not decode.
    """
    with Recording(list(paths)) as rec:
        try:
            return _Drafter(rec, partial).run()
        except InputError:
            raise
        except FusionError as err:  # a config-side error of a message (a bad CameraInfo): name the recording
            raise InputError(f"{rec.where}: {err}") from err
