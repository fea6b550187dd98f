"""Compare a rig config with a recording (``fusion rig check``) and draw the LiDAR on one camera frame.

A rig written for one recording is often used on the next, and a wrong
number there does not fail: it builds a dataset whose projections are off.
This check reads what the recording says about its sensors and names each
disagreement:

- problems: a camera, LiDAR or pose topic missing; any rig topic of another
  message type; CameraInfo's size, fx, fy, cx or cy more than 0.5 px from the
  rig's camera, or its distortion coefficients other than the rig's; an
  image size other than the rig's; camera or LiDAR header frame ids other
  than ``rig.frames``; more than 1 % of the LiDAR's returns outside the rig
  LiDAR's field of view (widened by half a degree);
- warnings: an optional topic (camera_info, velocity, imu, target or
  distractor pose) missing; a camera or LiDAR rate more than 10 % off the
  rig's; a few returns outside the field of view; a fixed TF chain between
  the camera and LiDAR frames (or body and LiDAR) that disagrees with the
  rig's extrinsics; a damaged file.

The overlay shows one camera frame from the middle of the recording with the
LiDAR points of the 0.4 s before it projected through the rig's camera and
``T_cam_lidar``, coloured by range. The points are not motion-compensated:
on a moving rig they smear by the motion of those 0.4 s, which is fine for
judging an extrinsic by eye (edges that line up) but no measure of it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fusion_data.camera_models import FISHEYE, opencv_distortion, pinhole
from fusion_data.dataset.topics import camera_topic
from fusion_data.errors import FusionError, InputError
from fusion_data.files import atomic_write, check_out_file
from fusion_data.ingest.decode import decode_cloud, image_to_bgr
from fusion_data.ingest.recording import Recording
from fusion_data.preprocess.camera import CameraModel
from fusion_data.rig import Camera, Rig
from fusion_data.rig_draft import (
    MIN_RANGE_M,
    ROLE_TYPES,
    camera_from_info,
    first_message,
    image_size,
    sample_lidar,
    topic_rate,
)
from fusion_data.tf_tree import frame_name, read_tf

__all__ = ["RigCheck", "camera_from_info", "camera_info_problems", "check_rig"]

#: The roles a build cannot do without (a missing optional topic is a warning).
REQUIRED_ROLES = ("camera", "lidar", "pose")
#: How far (pixels) CameraInfo's fx, fy, cx or cy may be from the rig's.
PIXEL_TOLERANCE = 0.5
#: How far a distortion coefficient may be from the rig's.
DISTORTION_TOLERANCE = 1e-4
#: How far (share) a measured rate may be from the rig's before it is named.
RATE_TOLERANCE = 0.10
#: Shares of LiDAR returns outside the rig's field of view that are a problem, and a warning.
OUTSIDE_PROBLEM = 0.01
OUTSIDE_WARNING = 0.002
#: Degrees a return may lie beyond the rig's field of view and still count as in it (outermost beams on the
#: limits, float32 points, data-sheet angles rounded).
VIEW_MARGIN_DEG = 0.5
#: How far TF may be from the rig's extrinsics: degrees of rotation, metres of translation.
TF_ROTATION_DEG = 0.5
TF_TRANSLATION_M = 0.02
#: The overlay's LiDAR: the scans of this long before the frame.
OVERLAY_WINDOW_NS = 400_000_000
#: Scans logged up to this long after the frame still count (transport latencies differ per sensor).
OVERLAY_LATE_NS = 300_000_000
#: Frames tried after the middle one when no scan precedes it.
OVERLAY_TRIES = 5

_PINHOLE_NAMES = ("fx", "fy", "cx", "cy")
_DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
_FISHEYE_NAMES = ("k1", "k2", "k3", "k4")


# -- CameraInfo ---------------------------------------------------------------------------------


def _distortion_problems(camera: Camera, other: Camera) -> list[str]:
    """The coefficients in which two cameras' distortions differ (a fisheye and a pinhole model differ in all)."""
    if (camera.model == FISHEYE) != (other.model == FISHEYE):
        return [f"camera distortion: the rig's {camera.model} is {camera.distortion[0]}, "
                f"CameraInfo's is {other.distortion[0]}"]
    names = _FISHEYE_NAMES if camera.model == FISHEYE else _DISTORTION_NAMES
    mine, theirs = opencv_distortion(camera.model, camera.params), opencv_distortion(other.model, other.params)
    return [f"camera {n}: rig {a:.6g}, CameraInfo {b:.6g}" for n, a, b in zip(names, mine, theirs, strict=True)
            if abs(a - b) > DISTORTION_TOLERANCE]


def camera_info_problems(camera: Camera, info: object, rectified: bool = False) -> list[str]:
    """How a deserialised sensor_msgs/CameraInfo (ROS1 ``K``/``D`` or ROS2 ``k``/``d``) disagrees with a rig
    camera: its size, fx, fy, cx or cy more than :data:`PIXEL_TOLERANCE` px apart, its distortion
    coefficients (one line each; empty when they agree).

    ``rectified``: the images are rectified, so a CameraInfo of the raw camera is read as P's pinhole
    (see :func:`fusion_data.rig_draft.camera_from_info`).
    """
    try:
        other = camera_from_info(info, rectified)
    except InputError as err:
        return [f"camera: {err}"]
    out = []
    if (camera.width, camera.height) != (other.width, other.height):
        out.append(f"camera size: rig {camera.width}x{camera.height}, CameraInfo {other.width}x{other.height}")
    for name, a, b in zip(_PINHOLE_NAMES, pinhole(camera.model, camera.params), pinhole(other.model, other.params),
                          strict=True):
        if abs(a - b) > PIXEL_TOLERANCE:
            out.append(f"camera {name}: rig {a:g}, CameraInfo {b:g} ({abs(a - b):.2f} px apart)")
    return out + _distortion_problems(camera, other)


# -- the report ---------------------------------------------------------------------------------


@dataclass
class RigCheck:
    """What a rig check found: what agreed (``checked``), ``problems`` (the rig is wrong for this
    recording), ``warnings`` (worth a look), and the overlay image written."""

    recording: str
    rig: str
    checked: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    overlay: Path | None = None

    def lines(self) -> list[str]:
        """The report to print: a head line, what agreed, then the problems and the warnings."""
        head = (f"rig {self.rig} against {self.recording}: {len(self.problems)} problem(s), "
                f"{len(self.warnings)} warning(s)")
        return [head, *(f"  ok: {c}" for c in self.checked), *(f"problem: {p}" for p in self.problems),
                *(f"warning: {w}" for w in self.warnings)]


def _rotation_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


class _Checker:
    """Runs each comparison of one rig against one open recording into a :class:`RigCheck`."""

    def __init__(self, rec: Recording, rig: Rig) -> None:
        self.rec, self.rig = rec, rig
        self.result = RigCheck(rec.where, rig.name)
        self.result.warnings += [f"the recording is damaged: {d}" for d in rec.damage]
        self.present: dict[str, str] = {}  # role -> its topic, when there with a right type

    def run(self, overlay: Path | None) -> RigCheck:
        self.topics()
        if "camera" in self.present:
            self.camera()
        if "camera_info" in self.present:
            self.camera_info()
        if "lidar" in self.present:
            self.lidar()
        self.extrinsics()
        if overlay is not None and {"camera", "lidar"} <= self.present.keys():
            self.overlay(overlay)
        return self.result

    def topics(self) -> None:
        """Each topic the rig names: in the recording (the camera's ``/compressed`` sibling counts, as it does for
        the build), of a type its role takes. A missing optional topic is a warning."""
        for role, topic in self.rig.topics.model_dump().items():
            if topic is None:
                continue
            topic = camera_topic(self.rec, self.rig) if role == "camera" else topic
            info, types = self.rec.topics.get(topic), ROLE_TYPES[role]
            if info is None:
                right = [t for t, i in sorted(self.rec.topics.items()) if i.msgtype in types]
                found = self.result.problems if role in REQUIRED_ROLES else self.result.warnings
                found.append(f"{role} topic {topic} is not in the recording (topics of a right type: "
                             f"{', '.join(right) or 'none'})")
            elif info.msgtype not in types:
                self.result.problems.append(f"{role} topic {topic} is {info.msgtype}, not {' or '.join(types)}")
            elif not info.count:
                self.result.problems.append(f"{role} topic {topic} holds no message")
            else:
                self.present[role] = topic
                self.result.checked.append(f"{role} topic {topic} [{info.msgtype}], {info.count} messages")

    def frame_id(self, sensor: str, topic: str, got: str, want: str) -> None:
        """A header frame id against ``rig.frames``."""
        if frame_name(got) != frame_name(want):
            self.result.problems.append(f"{sensor} frame: {topic} says {got!r}, the rig's frames.{sensor} is {want!r}")
        else:
            self.result.checked.append(f"{sensor} frame {got}")

    def rate(self, sensor: str, topic: str, want: float) -> None:
        """A measured rate against the rig's (a warning beyond :data:`RATE_TOLERANCE`)."""
        got = topic_rate(self.rec, topic)
        if got is None:
            self.result.warnings.append(f"{sensor} rate: {topic} has too few messages to measure it")
        elif abs(got - want) > RATE_TOLERANCE * want:
            self.result.warnings.append(f"{sensor} rate: rig {want:g} Hz, {topic} {got:.3g} Hz")
        else:
            self.result.checked.append(f"{sensor} rate {got:.3g} Hz (rig {want:g} Hz)")

    def camera(self) -> None:
        """The first image's size and frame id, and the camera rate."""
        cam, topic = self.rig.camera, self.present["camera"]
        msg = first_message(self.rec, topic)
        width, height = image_size(msg)
        if (width, height) != (cam.width, cam.height):
            self.result.problems.append(f"camera size: rig {cam.width}x{cam.height}, {topic} {width}x{height}")
        else:
            self.result.checked.append(f"camera size {width}x{height}")
        self.frame_id("camera", topic, msg.header.frame_id, self.rig.frames.camera)  # type: ignore[attr-defined]
        self.rate("camera", topic, cam.rate_hz)

    def camera_info(self) -> None:
        """The first CameraInfo's size, intrinsics and distortion against the rig's camera."""
        topic = self.present["camera_info"]
        info = first_message(self.rec, topic)
        image_topic = self.present.get("camera", self.rig.topics.camera)
        problems = camera_info_problems(self.rig.camera, info, "rect" in image_topic.lower())
        self.result.problems += [f"{p} ({topic})" for p in problems]
        if not problems:
            self.result.checked.append(f"camera model, size, intrinsics and distortion agree with {topic}")

    def lidar(self) -> None:
        """The LiDAR's frame id, scan rate, and the share of its returns inside the rig's field of view."""
        topic, lidar = self.rig.topics.lidar, self.rig.lidar
        sample = sample_lidar(self.rec, topic)
        if sample.messages:
            self.frame_id("lidar", topic, sample.frame_id, self.rig.frames.lidar)
        self.rate("lidar", topic, lidar.scan_rate_hz)
        if not len(sample.directions):
            self.result.warnings.append(f"lidar: no returns in the first scans of {topic}")
            return
        outside = float(np.mean(~lidar.in_view(sample.directions, VIEW_MARGIN_DEG)))
        text = (f"lidar: {outside:.1%} of {len(sample.directions):,} returns of {topic} lie outside the rig's "
                f"field of view {lidar.describe()}")
        if outside > OUTSIDE_PROBLEM:
            self.result.problems.append(text)
        elif outside > OUTSIDE_WARNING:
            self.result.warnings.append(text)
        else:
            self.result.checked.append(f"lidar returns inside the field of view ({outside:.2%} outside)")

    def extrinsics(self) -> None:
        """The rig's extrinsics against fixed TF chains between the same frames, where the recording has them."""
        tree = read_tf(self.rec)
        fr, ex = self.rig.frames, self.rig.extrinsics
        for name, target, T_rig in (("T_cam_lidar", fr.camera, ex.T_cam_lidar.matrix()),
                                    ("T_body_lidar", fr.body, ex.T_body_lidar.matrix())):
            chain = tree.chain(target, fr.lidar) if target != fr.lidar else None
            if chain is None or not chain.fixed or len(chain.frames) < 2:
                continue
            angle = _rotation_deg(chain.T[:3, :3].T @ T_rig[:3, :3])
            shift = float(np.linalg.norm(chain.T[:3, 3] - T_rig[:3, 3]))
            if angle > TF_ROTATION_DEG or shift > TF_TRANSLATION_M:
                self.result.warnings.append(f"{name}: TF ({chain.describe()}) is {angle:.2f} deg and {shift:.3f} m "
                                            "from the rig's")
            else:
                self.result.checked.append(f"{name} agrees with TF ({chain.describe()})")

    def overlay(self, path: Path) -> None:
        """Write the overlay image, or say why there is none."""
        found = _frame_and_points(self.rec, self.rig, self.present["camera"])
        if found is None:
            self.result.warnings.append(f"overlay: no camera frame after the middle of {self.rec.where}")
            return
        bgr, stamp, xyz = found
        image, drawn = draw_points(bgr, xyz, self.rig)
        ok, png = cv2.imencode(".png", image)
        if not ok:
            raise InputError(f"{path}: OpenCV could not encode the overlay as PNG")
        atomic_write(path, png.tobytes())
        self.result.overlay = path
        self.result.checked.append(f"overlay {path}: the frame stamped {stamp / 1e9:.3f} s with {drawn:,} of the "
                                   f"{len(xyz):,} LiDAR points of the {OVERLAY_WINDOW_NS / 1e9:g} s before it")
        if not len(xyz):
            self.result.warnings.append(f"overlay: no LiDAR scan stamped in the {OVERLAY_WINDOW_NS / 1e9:g} s before "
                                        "the frames after the middle (clocks apart? see time_offsets)")
        elif not drawn:
            self.result.warnings.append("overlay: none of the LiDAR points lands in the image (check T_cam_lidar)")


# -- the overlay --------------------------------------------------------------------------------


def _points_before(clouds: deque[tuple[int, np.ndarray]], stamp_ns: int) -> np.ndarray:
    """The returns (N, 3) of the scans stamped in the :data:`OVERLAY_WINDOW_NS` up to ``stamp_ns``."""
    parts = [xyz for t, xyz in clouds if stamp_ns - OVERLAY_WINDOW_NS <= t <= stamp_ns]
    xyz = np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)
    r = np.linalg.norm(xyz, axis=1)
    return xyz[np.isfinite(r) & (r > MIN_RANGE_M)]


def _frame_and_points(rec: Recording, rig: Rig, cam: str) -> tuple[np.ndarray, int, np.ndarray] | None:
    """(BGR image, stamp ns, LiDAR points) of the first frame logged after the middle of the recording that has
    scans before it (trying :data:`OVERLAY_TRIES` frames); None without a frame there. Stamps are shifted by
    the rig's time offsets; ``cam`` is the camera topic (the rig's, or its ``/compressed`` sibling)."""
    lid, offsets = rig.topics.lidar, rig.time_offsets
    start, stop = rec.span_ns
    middle = (start + stop) // 2
    clouds: deque[tuple[int, np.ndarray]] = deque()
    pending: tuple[np.ndarray, int, int] | None = None  # image, stamp, log time
    tries = 0
    for msg in rec.messages([cam, lid], start_ns=middle - OVERLAY_WINDOW_NS - OVERLAY_LATE_NS):
        if msg.topic == lid:
            cloud = decode_cloud(msg.msgtype, msg.data, msg.serialization)
            clouds.append((cloud.stamp_ns + offsets.lidar_ns, cloud.xyz))
            while clouds[0][0] < clouds[-1][0] - 4 * OVERLAY_WINDOW_NS:
                clouds.popleft()
        elif pending is None and msg.log_ns >= middle:
            stamp, bgr = image_to_bgr(rec.deserialize(msg))
            pending = (bgr, stamp + offsets.camera_ns, msg.log_ns)
        if pending is not None and msg.log_ns > pending[2] + OVERLAY_LATE_NS:
            points = _points_before(clouds, pending[1])
            if len(points) or tries >= OVERLAY_TRIES:
                return pending[0], pending[1], points
            pending, tries = None, tries + 1
    return None if pending is None else (pending[0], pending[1], _points_before(clouds, pending[1]))


def draw_points(bgr: np.ndarray, xyz: np.ndarray, rig: Rig) -> tuple[np.ndarray, int]:
    """The image with the LiDAR points (N, 3) projected through the rig's camera and ``T_cam_lidar``, 2x2 px
    each, coloured by range (turbo: near red, far blue; the nearest drawn last); and how many were drawn."""
    image = bgr.copy()
    proj = CameraModel.from_rig(rig.camera).project(xyz, rig.extrinsics.T_cam_lidar.matrix())
    h, w = image.shape[:2]
    u, v = np.round(proj.uv[:, 0]), np.round(proj.uv[:, 1])
    keep = proj.valid & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    if not keep.any():
        return image, 0
    rng = np.linalg.norm(xyz[keep].astype(np.float64), axis=1)
    order = np.argsort(-rng)
    u, v, rng = u[keep][order].astype(int), v[keep][order].astype(int), rng[order]
    lo, hi = np.percentile(rng, [2, 98])
    level = 255 - np.clip((rng - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    colours = cv2.applyColorMap(level.reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)
    for du in (0, 1):
        for dv in (0, 1):
            image[np.minimum(v + dv, h - 1), np.minimum(u + du, w - 1)] = colours
    cv2.putText(image, f"{len(rng):,} points, {lo:.1f} m (red) .. {hi:.1f} m (blue)", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return image, len(rng)


def check_rig(paths: Sequence[Path], rig: Rig, overlay: Path | None = None) -> RigCheck:
    """Compare ``rig`` with the recording made of ``paths`` (see the module's docstring), writing the overlay
    PNG to ``overlay`` when given.

    Raises:
        InputError: a path is missing or not a recording, or a message does not decode.
        StateError: ``overlay`` cannot be written (checked before anything is read).
    """
    if overlay is not None:
        check_out_file(overlay, "overlay image")
    with Recording(list(paths)) as rec:
        try:
            return _Checker(rec, rig).run(overlay)
        except InputError:
            raise
        except FusionError as err:  # a config-side error raised while reading: name the recording
            raise InputError(f"{rec.where}: {err}") from err
