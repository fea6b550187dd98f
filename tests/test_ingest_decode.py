"""fusion_data.ingest.decode against independent references.

Messages are built as rosbags message objects and serialised by rosbags (not by
the project's encoder); point-cloud data blocks are packed here value by value
with ``struct``; images are mosaiced / compressed here or by cv2; pose matrices
come from cv2.Rodrigues of the axis-angle the quaternion was made from.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.typesys import Stores, get_typestore

from fusion_data.errors import InputError
from fusion_data.ingest.decode import (
    camera_info_of,
    decode_cloud,
    decode_livox,
    decode_pointcloud2,
    image_to_bgr,
    imu_of,
    poses_of,
    velocity_of,
)
from fusion_data.ingest.recording import Recording
from fusion_data.ingest.typestore import typestore
from fusion_data.ingest.wire import WireError

NS = 1_000_000_000
STAMP = 1_717_243_200_123_456_789
PROFILES = ("ros1", "ros2")
LIVOX = {"ros1": "livox_ros_driver/msg/CustomMsg", "ros2": "livox_ros_driver2/msg/CustomMsg"}
LIVOX_POINT = {"ros1": "livox_ros_driver/msg/CustomPoint", "ros2": "livox_ros_driver2/msg/CustomPoint"}


# -- rosbags helpers ------------------------------------------------------------------------------
def types(profile: str):
    return typestore(profile).types


def header(profile: str, stamp_ns: int, frame: str, seq: int = 7):
    t = types(profile)
    stamp = t["builtin_interfaces/msg/Time"](sec=stamp_ns // NS, nanosec=stamp_ns % NS)
    if profile == "ros1":
        return t["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame)
    return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def serialize(profile: str, msg, little: bool = True) -> bytes:
    store = typestore(profile)
    if profile == "ros1":
        return bytes(store.serialize_ros1(msg, msg.__msgtype__))
    return bytes(store.serialize_cdr(msg, msg.__msgtype__, little_endian=little))


def deserialize(profile: str, data: bytes, msgtype: str):
    store = typestore(profile)
    if profile == "ros1":
        return store.deserialize_ros1(data, msgtype)
    return store.deserialize_cdr(data, msgtype)


def roundtrip(profile: str, msg):
    """The object as a reader would hand it over: serialised and deserialised by rosbags."""
    return deserialize(profile, serialize(profile, msg), msg.__msgtype__)


def stamp_of(msg) -> int:
    return int(msg.header.stamp.sec) * NS + int(msg.header.stamp.nanosec)


# -- Livox CustomMsg --------------------------------------------------------------------------------
def livox_message(profile: str, n: int, frame: str, stamp_ns: int, timebase: int, rng: np.random.Generator):
    t = types(profile)
    point = t[LIVOX_POINT[profile]]
    pts = [point(offset_time=int(rng.integers(0, 100_000_000)), x=float(rng.uniform(-50, 50)),
                 y=float(rng.uniform(-50, 50)), z=float(rng.uniform(-5, 30)),
                 reflectivity=int(rng.integers(0, 256)), tag=int(rng.integers(0, 256)), line=int(rng.integers(0, 6)))
           for _ in range(n)]
    return t[LIVOX[profile]](header=header(profile, stamp_ns, frame), timebase=timebase, point_num=n,
                             lidar_id=int(rng.integers(0, 256)), rsvd=np.array([1, 2, 3], np.uint8), points=pts)


# every frame-id length 0..9 (CDR pads the string to the next 4/8-byte boundary) with 0, 1 and 2 points;
# 1000 points with the lengths around a boundary
LIVOX_CASES = [(n, k) for n in (0, 1, 2) for k in range(10)] + [(1000, k) for k in (0, 3, 4, 5, 8)]


@pytest.mark.parametrize("wire", ["ros1", "cdr", "cdr-be"])
@pytest.mark.parametrize("n,frame_len", LIVOX_CASES)
def test_decode_livox_matches_rosbags(wire: str, n: int, frame_len: int) -> None:
    profile = "ros1" if wire == "ros1" else "ros2"
    rng = np.random.default_rng(1000 * n + frame_len)
    frame = "abcdefghij"[:frame_len]
    # timebase before and after the header stamp (offsets may come out negative)
    timebase = STAMP + (-3_000_123 if frame_len % 2 else 2_500_077)
    msg = livox_message(profile, n, frame, STAMP, timebase, rng)
    raw = serialize(profile, msg, little=wire != "cdr-be")
    ref = deserialize(profile, raw, LIVOX[profile])
    cloud = decode_livox(raw, cdr=profile == "ros2")
    assert cloud.stamp_ns == stamp_of(ref) == STAMP
    assert cloud.frame_id == frame
    want_xyz = np.array([[p.x, p.y, p.z] for p in ref.points], np.float32).reshape(-1, 3)
    want_off = np.array([p.offset_time for p in ref.points], np.int64) + (ref.timebase - STAMP)
    assert cloud.xyz.dtype == np.float32 and cloud.xyz.shape == (n, 3)
    np.testing.assert_array_equal(cloud.xyz, want_xyz)
    assert cloud.offsets_ns is not None and cloud.offsets_ns.dtype == np.int64
    np.testing.assert_array_equal(cloud.offsets_ns, want_off)
    # decode_cloud dispatches on the message type
    via = decode_cloud(LIVOX[profile], raw, "ros1" if profile == "ros1" else "cdr")
    np.testing.assert_array_equal(via.xyz, want_xyz)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("n", [0, 1, 2, 50])
def test_decode_livox_truncated_raises(profile: str, n: int) -> None:
    rng = np.random.default_rng(n)
    raw = serialize(profile, livox_message(profile, n, "livox_frame", STAMP, STAMP, rng))
    cuts = {len(raw) - 1, len(raw) // 2, 10, 5, 3}
    for cut in sorted(cuts):
        with pytest.raises(WireError):
            decode_livox(raw[:cut], cdr=profile == "ros2")
    assert issubclass(WireError, InputError)


def test_decode_cloud_rejects_other_types() -> None:
    with pytest.raises(InputError):
        decode_cloud("sensor_msgs/msg/Image", b"\0" * 64, "ros1")


# -- PointCloud2 --------------------------------------------------------------------------------------
PACK = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
SIZE = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}
F4, F8, U1, U2, U4, I2 = 7, 8, 2, 4, 6, 3


def pack_cloud(fields, values, point_step: int, height: int, width: int, row_step: int, big: bool) -> bytes:
    """The data block, packed value by value (padding bytes filled with 0xA5 so stray reads show)."""
    buf = bytearray(b"\xa5" * (height * row_step))
    order = ">" if big else "<"
    for name, offset, datatype, count in fields:
        vals = np.asarray(values[name]).reshape(height * width, count)
        fmt = order + PACK[datatype]
        for i in range(height * width):
            r, c = divmod(i, width)
            base = r * row_step + c * point_step + offset
            for k in range(count):
                struct.pack_into(fmt, buf, base + k * SIZE[datatype], vals[i, k].item())
    return bytes(buf)


def cloud_message(profile: str, fields, values, *, point_step: int, height: int, width: int, row_pad: int = 0,
                  big: bool = False, stamp_ns: int = STAMP, frame: str = "lidar", extra_bytes: int = 0):
    t = types(profile)
    row_step = width * point_step + row_pad
    data = pack_cloud(fields, values, point_step, height, width, row_step, big) + b"\x5a" * extra_bytes
    pf = [t["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields]
    return t["sensor_msgs/msg/PointCloud2"](header=header(profile, stamp_ns, frame), height=height, width=width,
                                            fields=pf, is_bigendian=big, point_step=point_step, row_step=row_step,
                                            data=np.frombuffer(data, np.uint8), is_dense=True)


def _xyz(rng, n):
    return rng.uniform(-80, 80, (n, 3))


def _case(name: str, n: int, rng: np.random.Generator):
    """(fields in table order, values, point_step, height, width, row_pad, big, expected offsets or None)."""
    h, w = (3, n // 3) if name in ("rows_padded", "big_endian_rows") else (1, n)
    n = h * w
    xyz = _xyz(rng, n)
    vals = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    rel = np.sort(rng.integers(0, 100_000_000, n)).astype(np.int64)  # ns after the stamp
    before = -rel[::-1]  # ns before the stamp (stamp at the sweep end)
    if name == "xyz_padded":
        fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("intensity", 16, F4, 1)]
        vals["intensity"] = rng.uniform(0, 255, n)
        return fields, vals, 32, h, w, 0, False, None
    if name == "shuffled_extra":  # table order differs from byte order; extra fields incl. count 3
        fields = [("intensity", 0, F4, 1), ("rgb", 4, U1, 3), ("z", 20, F4, 1), ("ring", 8, U2, 1),
                  ("y", 16, F4, 1), ("x", 12, F4, 1), ("offset_time", 24, U4, 1)]
        vals.update(intensity=rng.uniform(0, 1, n), rgb=rng.integers(0, 256, (n, 3)), ring=rng.integers(0, 64, n),
                    offset_time=rel)
        return fields, vals, 28, h, w, 0, False, rel
    if name == "float64_time_f8":
        fields = [("x", 0, F8, 1), ("y", 8, F8, 1), ("z", 16, F8, 1), ("time", 24, F8, 1)]
        vals["time"] = rel / 1e9
        return fields, vals, 32, h, w, 0, False, rel
    if name == "unaligned_15":  # 15-byte points: every other float sits at an odd address
        fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("r", 12, U1, 1), ("g", 13, U1, 1),
                  ("b", 14, U1, 1)]
        vals.update(r=rng.integers(0, 256, n), g=rng.integers(0, 256, n), b=rng.integers(0, 256, n))
        return fields, vals, 15, h, w, 0, False, None
    if name == "rows_padded":
        fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("t", 12, U4, 1)]
        vals["t"] = rel
        return fields, vals, 18, h, w, 13, False, rel
    if name == "big_endian":
        fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("offset_time", 12, U4, 1), ("ring", 16, I2, 1)]
        vals.update(offset_time=rel, ring=rng.integers(-5, 60, n))
        return fields, vals, 18, h, w, 0, True, rel
    if name == "big_endian_rows":
        fields = [("z", 16, F8, 1), ("y", 8, F8, 1), ("x", 0, F8, 1), ("time", 24, F4, 1)]
        vals["time"] = (before / 1e9).astype(np.float32)
        return fields, vals, 29, h, w, 7, True, before
    if name == "time_f4_relative":  # Velodyne: float32 seconds, here before the stamp
        fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("intensity", 12, F4, 1), ("ring", 16, U2, 1),
                  ("time", 18, F4, 1)]
        vals.update(intensity=rng.uniform(0, 255, n), ring=rng.integers(0, 32, n),
                    time=(before / 1e9).astype(np.float32))
        return fields, vals, 22, h, w, 0, False, before
    if name == "t_f4_relative":
        fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("t", 12, F4, 1)]
        vals["t"] = (rel / 1e9).astype(np.float32)
        return fields, vals, 16, h, w, 0, False, rel
    if name == "timestamp_abs_seconds":  # Hesai / Robosense: float64 absolute seconds
        fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("intensity", 12, F4, 1),
                  ("timestamp", 16, F8, 1), ("ring", 24, U2, 1)]
        vals.update(intensity=rng.uniform(0, 255, n), ring=rng.integers(0, 32, n),
                    timestamp=(STAMP + rel) / 1e9)
        return fields, vals, 26, h, w, 0, False, rel
    if name == "timestamp_abs_ns":  # livox_ros_driver2 PointXYZRTLT: float64 absolute nanoseconds
        fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("intensity", 12, F4, 1), ("tag", 16, U1, 1),
                  ("line", 17, U1, 1), ("timestamp", 18, F8, 1)]
        vals.update(intensity=rng.uniform(0, 255, n), tag=rng.integers(0, 256, n), line=rng.integers(0, 6, n),
                    timestamp=(STAMP + rel).astype(np.float64))
        return fields, vals, 26, h, w, 0, False, rel
    if name == "time_sec_nsec":  # Luminar: absolute (sec, nsec) pairs, stamp at the sweep end
        fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("intensity", 16, F4, 1),
                  ("time_sec", 20, U4, 1), ("time_nsec", 24, U4, 1), ("laser_id", 28, U2, 1)]
        absolute = STAMP + before
        vals.update(intensity=rng.uniform(0, 1, n), time_sec=absolute // NS, time_nsec=absolute % NS,
                    laser_id=rng.integers(0, 4, n))
        return fields, vals, 32, h, w, 0, False, before
    raise AssertionError(name)


# tolerance (ns) per time encoding: what the stored representation itself can hold
TIME_TOL = {"float64_time_f8": 0, "time_f4_relative": 8, "t_f4_relative": 8, "big_endian_rows": 8,
            "timestamp_abs_seconds": 500, "timestamp_abs_ns": 256}
CASES = ["xyz_padded", "shuffled_extra", "float64_time_f8", "unaligned_15", "rows_padded", "big_endian",
         "big_endian_rows", "time_f4_relative", "t_f4_relative", "timestamp_abs_seconds", "timestamp_abs_ns",
         "time_sec_nsec"]


@pytest.mark.parametrize("wire", ["ros1", "cdr", "cdr-be"])
@pytest.mark.parametrize("case", CASES)
def test_decode_pointcloud2_layouts(case: str, wire: str) -> None:
    profile = "ros1" if wire == "ros1" else "ros2"
    rng = np.random.default_rng(zlib.crc32(case.encode()))
    n = 61 if case not in ("rows_padded", "big_endian_rows") else 63
    fields, vals, step, h, w, pad, big, want_off = _case(case, n, rng)
    frame = "f" * (len(case) % 10)
    msg = cloud_message(profile, fields, vals, point_step=step, height=h, width=w, row_pad=pad, big=big,
                        frame=frame, extra_bytes=3)
    raw = serialize(profile, msg, little=wire != "cdr-be")
    cloud = decode_pointcloud2(raw, cdr=profile == "ros2")
    assert cloud.stamp_ns == STAMP and cloud.frame_id == frame
    want_xyz = np.stack([vals["x"], vals["y"], vals["z"]], axis=1).astype(np.float32)
    assert cloud.xyz.dtype == np.float32
    np.testing.assert_array_equal(cloud.xyz, want_xyz)
    if want_off is None:
        assert cloud.offsets_ns is None
    else:
        assert cloud.offsets_ns is not None and cloud.offsets_ns.dtype.kind == "i"
        err = np.abs(cloud.offsets_ns.astype(np.int64) - want_off)
        assert err.max() <= TIME_TOL.get(case, 0), (case, err.max())
    via = decode_cloud("sensor_msgs/msg/PointCloud2", raw, "ros1" if profile == "ros1" else "cdr")
    np.testing.assert_array_equal(via.xyz, want_xyz)


@pytest.mark.parametrize("profile", PROFILES)
def test_decode_pointcloud2_empty(profile: str) -> None:
    fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("offset_time", 12, U4, 1)]
    msg = cloud_message(profile, fields, {k: np.zeros(0) for k in ("x", "y", "z", "offset_time")},
                        point_step=16, height=1, width=0)
    cloud = decode_pointcloud2(serialize(profile, msg), cdr=profile == "ros2")
    assert cloud.xyz.shape == (0, 3)
    assert cloud.offsets_ns is not None and cloud.offsets_ns.shape == (0,)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("missing", ["x", "y", "z"])
def test_decode_pointcloud2_missing_axis(profile: str, missing: str) -> None:
    fields = [f for f in [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1), ("intensity", 12, F4, 1)]
              if f[0] != missing]
    vals = {k: np.ones(4) for k in ("x", "y", "z", "intensity")}
    raw = serialize(profile, cloud_message(profile, fields, vals, point_step=16, height=1, width=4))
    with pytest.raises(InputError, match=repr(missing)):
        decode_pointcloud2(raw, cdr=profile == "ros2")


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("datatype", [0, 9, 200])
def test_decode_pointcloud2_unknown_datatype(profile: str, datatype: int) -> None:
    t = types(profile)
    fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1)]
    msg = cloud_message(profile, fields, {k: np.ones(2) for k in "xyz"}, point_step=16, height=1, width=2)
    msg.fields.append(t["sensor_msgs/msg/PointField"](name="weird", offset=12, datatype=datatype, count=1))
    with pytest.raises(InputError, match="weird"):
        decode_pointcloud2(serialize(profile, msg), cdr=profile == "ros2")


@pytest.mark.parametrize("profile", PROFILES)
def test_decode_pointcloud2_short_data_raises(profile: str) -> None:
    fields = [("x", 0, F4, 1), ("y", 4, F4, 1), ("z", 8, F4, 1)]
    msg = cloud_message(profile, fields, {k: np.ones(10) for k in "xyz"}, point_step=12, height=1, width=10)
    raw = serialize(profile, msg)
    with pytest.raises(WireError):
        decode_pointcloud2(raw[: len(raw) - 40], cdr=profile == "ros2")
    msg.width = 11  # the header claims more points than the data holds
    with pytest.raises(WireError):
        decode_pointcloud2(serialize(profile, msg), cdr=profile == "ros2")


# -- images -------------------------------------------------------------------------------------------
H, W = 48, 64


def smooth_bgr() -> np.ndarray:
    """A smooth colour image whose three channels differ clearly (so channel swaps show)."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    b = 40 + 170 * x / (W - 1)
    g = 60 + 120 * y / (H - 1)
    r = 200 - 60 * np.sin(np.pi * x / (W - 1)) * np.cos(0.5 * np.pi * y / (H - 1))
    return np.clip(np.round(np.dstack([b, g, r])), 0, 255).astype(np.uint8)


def image_message(profile: str, pixels: np.ndarray, encoding: str, pad: int = 5, big: bool = False,
                  stamp_ns: int = STAMP):
    """sensor_msgs/Image with ``pad`` garbage bytes after every row (step > width * bytes per pixel)."""
    h, w = pixels.shape[:2]
    row = np.ascontiguousarray(pixels).view(np.uint8).reshape(h, -1)
    padded = np.full((h, row.shape[1] + pad), 0xEE, np.uint8)
    padded[:, : row.shape[1]] = row
    msg = types(profile)["sensor_msgs/msg/Image"](
        header=header(profile, stamp_ns, "cam"), height=h, width=w, encoding=encoding, is_bigendian=int(big),
        step=padded.shape[1], data=padded.reshape(-1))
    return roundtrip(profile, msg)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("encoding", ["bgr8", "rgb8", "bgra8", "rgba8"])
def test_image_colour_encodings(profile: str, encoding: str) -> None:
    bgr = smooth_bgr()
    alpha = np.random.default_rng(0).integers(0, 256, (H, W, 1), dtype=np.uint8)
    pixels = {"bgr8": bgr, "rgb8": bgr[..., ::-1], "bgra8": np.concatenate([bgr, alpha], axis=2),
              "rgba8": np.concatenate([bgr[..., ::-1], alpha], axis=2)}[encoding]
    stamp, out = image_to_bgr(image_message(profile, pixels, encoding, pad=7))
    assert stamp == STAMP
    assert out.shape == (H, W, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, bgr)


@pytest.mark.parametrize("profile", PROFILES)
def test_image_mono8(profile: str) -> None:
    gray = smooth_bgr()[..., 1]
    _, out = image_to_bgr(image_message(profile, gray, "mono8", pad=3))
    np.testing.assert_array_equal(out, np.dstack([gray, gray, gray]))


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("big", [False, True])
def test_image_mono16(profile: str, big: bool) -> None:
    rng = np.random.default_rng(5)
    v = rng.integers(0, 65536, (H, W)).astype(np.uint16)
    stored = v.astype(">u2" if big else "<u2")
    _, out = image_to_bgr(image_message(profile, stored, "mono16", pad=5, big=big))  # odd step
    want = (v.astype(np.int64) * 255 / 65535)  # 16 -> 8 bits; >> 8 and a rounded scale are both fine
    assert out.shape == (H, W, 3)
    for c in range(3):
        assert np.abs(out[..., c].astype(np.int64) - want).max() <= 1.0


def mosaic(bgr: np.ndarray, pattern: str) -> np.ndarray:
    """Bayer mosaic: ``pattern`` names the 2x2 tile row by row (rggb: R G on the first row, G B on the second)."""
    idx = {"b": 0, "g": 1, "r": 2}
    out = np.empty(bgr.shape[:2], np.uint8)
    for dy in range(2):
        for dx in range(2):
            out[dy::2, dx::2] = bgr[dy::2, dx::2, idx[pattern[2 * dy + dx]]]
    return out


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_image_bayer(pattern: str) -> None:
    bgr = smooth_bgr()
    _, out = image_to_bgr(image_message("ros2", mosaic(bgr, pattern), f"bayer_{pattern}8", pad=9))
    assert out.shape == (H, W, 3)
    inner = (slice(2, -2), slice(2, -2))
    err = np.abs(out[inner].astype(float) - bgr[inner].astype(float)).mean(axis=(0, 1))
    assert err.max() < 3.0, err  # each channel close to the original
    swapped = np.abs(out[inner].astype(float) - bgr[inner][..., ::-1].astype(float)).mean()
    assert swapped > 20  # and in BGR order, not RGB


@pytest.mark.parametrize("profile", PROFILES)
def test_compressed_jpeg_and_png(profile: str) -> None:
    bgr = smooth_bgr()
    ctype = types(profile)["sensor_msgs/msg/CompressedImage"]
    ok, jpg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    msg = roundtrip(profile, ctype(header=header(profile, STAMP, "cam"), format="bgr8; jpeg compressed bgr8",
                                   data=jpg.reshape(-1)))
    stamp, out = image_to_bgr(msg)
    assert stamp == STAMP
    np.testing.assert_array_equal(out, cv2.imdecode(jpg, cv2.IMREAD_COLOR))
    assert np.abs(out.astype(float) - bgr).mean() < 3
    ok, png = cv2.imencode(".png", bgr)
    assert ok
    msg = roundtrip(profile, ctype(header=header(profile, STAMP + 5, "cam"), format="png", data=png.reshape(-1)))
    stamp, out = image_to_bgr(msg)
    assert stamp == STAMP + 5
    np.testing.assert_array_equal(out, bgr)  # lossless


def test_compressed_garbage_raises() -> None:
    ctype = types("ros2")["sensor_msgs/msg/CompressedImage"]
    msg = ctype(header=header("ros2", STAMP, "cam"), format="jpeg", data=np.arange(100, dtype=np.uint8))
    with pytest.raises(InputError):
        image_to_bgr(msg)


@pytest.mark.parametrize("encoding,pixels", [("bgr8", (H, W, 3)), ("mono8", (H, W)), ("mono16", (H, W)),
                                             ("bayer_rggb8", (H, W))])
def test_image_wrong_size_raises(encoding: str, pixels: tuple) -> None:
    dt = np.uint16 if encoding == "mono16" else np.uint8
    msg = image_message("ros2", np.zeros(pixels, dt), encoding, pad=0)
    short = types("ros2")["sensor_msgs/msg/Image"](
        header=msg.header, height=msg.height, width=msg.width, encoding=encoding, is_bigendian=0, step=msg.step,
        data=msg.data[: len(msg.data) - 1])
    with pytest.raises(InputError):
        image_to_bgr(short)
    narrow = types("ros2")["sensor_msgs/msg/Image"](
        header=msg.header, height=msg.height, width=msg.width, encoding=encoding, is_bigendian=0, step=msg.step - 1,
        data=msg.data)
    with pytest.raises(InputError):
        image_to_bgr(narrow)


@pytest.mark.parametrize("encoding", ["yuv422", "32FC1", "bgr16", "", "BGR8"])
def test_image_unknown_encoding_raises(encoding: str) -> None:
    msg = image_message("ros2", smooth_bgr(), "bgr8", pad=0)
    msg.encoding = encoding
    with pytest.raises(InputError):
        image_to_bgr(msg)


# -- poses, velocities, IMU, camera info --------------------------------------------------------------
def random_pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(translation, quaternion xyzw, rotation matrix from cv2.Rodrigues of the same axis-angle)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.1, 3.0)
    q = np.r_[axis * np.sin(angle / 2), np.cos(angle / 2)]
    R, _ = cv2.Rodrigues(axis * angle)
    return rng.uniform(-20, 20, 3), q, R


def expected_T(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def geo(profile: str, p, q):
    t = types(profile)
    return (t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))


def transform_stamped(profile: str, stamp: int, parent: str, child: str, p, q):
    t = types(profile)
    tr = t["geometry_msgs/msg/Transform"](translation=t["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                                          rotation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    return t["geometry_msgs/msg/TransformStamped"](header=header(profile, stamp, parent), child_frame_id=child,
                                                   transform=tr)


def twist(profile: str, v, w):
    t = types(profile)
    vec = t["geometry_msgs/msg/Vector3"]
    return t["geometry_msgs/msg/Twist"](linear=vec(x=v[0], y=v[1], z=v[2]), angular=vec(x=w[0], y=w[1], z=w[2]))


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("kind", ["PoseStamped", "PoseWithCovarianceStamped", "Odometry", "TransformStamped"])
def test_poses_of_single_pose_types(profile: str, kind: str) -> None:
    t = types(profile)
    rng = np.random.default_rng(zlib.crc32(kind.encode()))
    p, q, R = random_pose(rng)
    point, quat = geo(profile, p, q)
    pose = t["geometry_msgs/msg/Pose"](position=point, orientation=quat)
    hdr = header(profile, STAMP, "world")
    if kind == "PoseStamped":
        msg = t["geometry_msgs/msg/PoseStamped"](header=hdr, pose=pose)
    elif kind == "PoseWithCovarianceStamped":
        pwc = t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.arange(36.0))
        msg = t["geometry_msgs/msg/PoseWithCovarianceStamped"](header=hdr, pose=pwc)
    elif kind == "Odometry":
        pwc = t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
        twc = t["geometry_msgs/msg/TwistWithCovariance"](twist=twist(profile, [1, 2, 3], [4, 5, 6]),
                                                          covariance=np.zeros(36))
        msg = t["nav_msgs/msg/Odometry"](header=hdr, child_frame_id="body", pose=pwc, twist=twc)
    else:
        msg = transform_stamped(profile, STAMP, "world", "body", p, q)
    msgtype = msg.__msgtype__
    out = poses_of(roundtrip(profile, msg), msgtype, "world", "body")
    assert len(out) == 1
    stamp, T = out[0]
    assert stamp == STAMP
    np.testing.assert_allclose(T, expected_T(p, R), atol=1e-12)


@pytest.mark.parametrize("msgtype", ["tf2_msgs/msg/TFMessage", "tf/msg/tfMessage", "ros2"])
def test_poses_of_tf_filters_parent_child(msgtype: str) -> None:
    profile = "ros2" if msgtype == "ros2" else "ros1"
    msgtype = "tf2_msgs/msg/TFMessage" if msgtype == "ros2" else msgtype
    rng = np.random.default_rng(3)
    poses = [random_pose(rng) for _ in range(6)]
    frames = [("world", "body"), ("world", "other"), ("/world", "/body"), ("body", "world"), ("map", "body"),
              ("world", "body/sub")]
    items = [transform_stamped(profile, STAMP + i * 1000, par, ch, poses[i][0], poses[i][1])
             for i, (par, ch) in enumerate(frames)]
    msg = roundtrip(profile, types(profile)[msgtype](transforms=items))
    for parent, child in [("world", "body"), ("/world", "body"), ("world", "/body")]:
        out = poses_of(msg, msgtype, parent, child)
        assert [s for s, _ in out] == [STAMP, STAMP + 2000]
        for (_, T), i in zip(out, (0, 2), strict=True):
            np.testing.assert_allclose(T, expected_T(poses[i][0], poses[i][2]), atol=1e-12)
    out = poses_of(msg, msgtype, "body", "world")
    assert len(out) == 1 and out[0][0] == STAMP + 3000
    assert poses_of(msg, msgtype, "world", "camera") == []
    empty = roundtrip(profile, types(profile)[msgtype](transforms=[]))
    assert poses_of(empty, msgtype, "world", "body") == []


def test_poses_of_rejects_other_types() -> None:
    with pytest.raises(InputError):
        poses_of(object(), "sensor_msgs/msg/Imu", "a", "b")


@pytest.mark.parametrize("profile", PROFILES)
def test_velocity_of(profile: str) -> None:
    t = types(profile)
    v, w = np.array([0.5, -1.25, 2.0]), np.array([0.01, -0.02, 0.3])
    ts = t["geometry_msgs/msg/TwistStamped"](header=header(profile, STAMP, "body"), twist=twist(profile, v, w))
    stamp, lin, ang = velocity_of(roundtrip(profile, ts), "geometry_msgs/msg/TwistStamped")
    assert stamp == STAMP
    np.testing.assert_array_equal(lin, v)
    np.testing.assert_array_equal(ang, w)
    p, q = geo(profile, [1, 2, 3], [0, 0, 0, 1])
    odom = t["nav_msgs/msg/Odometry"](
        header=header(profile, STAMP + 1, "odom"), child_frame_id="base",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=t["geometry_msgs/msg/Pose"](position=p, orientation=q),
                                                       covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist(profile, 2 * v, 3 * w), covariance=np.zeros(36)))
    stamp, lin, ang = velocity_of(roundtrip(profile, odom), "nav_msgs/msg/Odometry")
    assert stamp == STAMP + 1
    np.testing.assert_array_equal(lin, 2 * v)
    np.testing.assert_array_equal(ang, 3 * w)


@pytest.mark.parametrize("profile", PROFILES)
def test_imu_of(profile: str) -> None:
    t = types(profile)
    vec = t["geometry_msgs/msg/Vector3"]
    q = np.array([0.1, -0.2, 0.3, np.sqrt(1 - 0.14)])
    msg = t["sensor_msgs/msg/Imu"](
        header=header(profile, STAMP, "imu"), orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2],
                                                                                            w=q[3]),
        orientation_covariance=np.zeros(9), angular_velocity=vec(x=0.1, y=0.2, z=-0.3),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=vec(x=0.5, y=-0.4, z=9.81),
        linear_acceleration_covariance=np.zeros(9))
    stamp, o, w, a = imu_of(roundtrip(profile, msg))
    assert stamp == STAMP
    np.testing.assert_array_equal(o, q)
    np.testing.assert_array_equal(w, [0.1, 0.2, -0.3])
    np.testing.assert_array_equal(a, [0.5, -0.4, 9.81])


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("model,D,colmap,params", [
    ("plumb_bob", [-0.1, 0.05, 0.001, -0.002, 0.0], "OPENCV", [-0.1, 0.05, 0.001, -0.002]),
    ("plumb_bob", [-0.1, 0.05, 0.001, -0.002, 0.01], "FULL_OPENCV", [-0.1, 0.05, 0.001, -0.002, 0.01, 0, 0, 0]),
    ("plumb_bob", [0.0] * 5, "PINHOLE", []),
    ("equidistant", [0.1, -0.01, 0.002, -0.0005], "OPENCV_FISHEYE", [0.1, -0.01, 0.002, -0.0005]),
])
def test_camera_info_of(profile: str, model: str, D: list, colmap: str, params: list) -> None:
    t = types(profile)
    K = np.array([[700.5, 0, 640.25], [0, 701.5, 360.75], [0, 0, 1]])
    P = np.zeros((3, 4))
    P[:, :3] = K
    names = ("D", "K", "R", "P") if profile == "ros1" else ("d", "k", "r", "p")
    arrays = dict(zip(names, (np.array(D, float), K.ravel(), np.eye(3).ravel(), P.ravel()), strict=True))
    roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    msg = t["sensor_msgs/msg/CameraInfo"](header=header(profile, STAMP, "cam"), height=720, width=1280,
                                          distortion_model=model, binning_x=0, binning_y=0, roi=roi, **arrays)
    cam = camera_info_of(roundtrip(profile, msg))
    assert (cam.model, cam.width, cam.height) == (colmap, 1280, 720)
    np.testing.assert_allclose(cam.params, [700.5, 701.5, 640.25, 360.75, *params])


# -- real recordings ----------------------------------------------------------------------------------
def test_real_luminar_pointcloud2(real_data: Path) -> None:
    """Real PointCloud2 (x,y,z,intensity float32, time_sec/time_nsec uint32, laser_id) against rosbags."""
    store = get_typestore(Stores.ROS1_NOETIC)
    n = 0
    with Ros1Reader(real_data / "luminar_pointcloud" / "luminar_pointcloud.bag") as reader:
        conns = [c for c in reader.connections if c.topic == "/luminar_pointcloud"]
        for _, _, raw in reader.messages(conns):
            ref = store.deserialize_ros1(raw, "sensor_msgs/msg/PointCloud2")
            dt = np.dtype({"names": [f.name for f in ref.fields],
                           "formats": [{7: "<f4", 6: "<u4", 4: "<u2", 2: "u1"}[f.datatype] for f in ref.fields],
                           "offsets": [f.offset for f in ref.fields], "itemsize": ref.point_step})
            assert not ref.is_bigendian and ref.height == 1
            pts = np.frombuffer(bytes(ref.data), dt, count=ref.width)
            stamp = stamp_of(ref)
            cloud = decode_pointcloud2(raw, cdr=False)
            assert cloud.stamp_ns == stamp and cloud.frame_id == ref.header.frame_id
            np.testing.assert_array_equal(cloud.xyz, np.stack([pts["x"], pts["y"], pts["z"]], axis=1))
            want = pts["time_sec"].astype(np.int64) * NS + pts["time_nsec"].astype(np.int64) - stamp
            np.testing.assert_array_equal(cloud.offsets_ns, want)
            assert cloud.offsets_ns.max() <= 0  # header stamp at the sweep end
            assert cloud.offsets_ns.max() > -1_000_000
            assert -95e6 < cloud.offsets_ns.min() < -80e6  # about 88 ms of sweep
            n += 1
    assert n == 5


@pytest.mark.parametrize("name", ["example-lz4.bag", "example-bz2.bag"])
def test_real_compressed_bags_tf(real_data: Path, name: str) -> None:
    path = real_data / "compressed_ros1" / name
    # the independent reference: rosbags' AnyReader with the bag's own definitions
    ref: dict[tuple[str, str, str], list] = {}
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic in ("/tf", "/tf_static")]
        for conn, _, raw in reader.messages(connections=conns):
            for tr in reader.deserialize(raw, conn.msgtype).transforms:
                key = (conn.topic, tr.header.frame_id, tr.child_frame_id)
                v, r = tr.transform.translation, tr.transform.rotation
                ref.setdefault(key, []).append((stamp_of(tr), [v.x, v.y, v.z], [r.x, r.y, r.z, r.w]))
    assert set(ref) == {("/tf", "world", "turtle1"), ("/tf", "world", "turtle2"), ("/tf_static", "turtle1", "carrot")}
    with Recording([path]) as rec:
        assert rec.damage == []
        assert rec.topics["/tf"].msgtype == "tf/msg/tfMessage"
        assert rec.topics["/tf_static"].msgtype == "tf2_msgs/msg/TFMessage"
        for (topic, parent, child), want in ref.items():
            got, slashed = [], 0
            for m in rec.messages([topic]):
                msg = rec.deserialize(m)
                got += poses_of(msg, m.msgtype, parent, child)
                slashed += len(poses_of(msg, m.msgtype, "/" + parent, "/" + child))  # leading '/' tolerated
            assert len(got) == len(want) == slashed > 0, (topic, parent, child)
            for (stamp, T), (wstamp, p, q) in zip(got, want, strict=True):
                assert stamp == wstamp
                np.testing.assert_allclose(T[:3, 3], p)
                x, y, z, w = np.array(q) / np.linalg.norm(q)
                R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                              [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                              [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
                np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)
            assert all(np.allclose(T[3], [0, 0, 0, 1]) for _, T in got)


def test_real_husky_odometry_and_imu(real_data: Path) -> None:
    path = real_data / "imu_odometry" / "husky_imu_odom_gps.bag"
    with Recording([path]) as rec:
        odom_topic = "/husky_velocity_controller/odom"
        assert rec.topics[odom_topic].msgtype == "nav_msgs/msg/Odometry"
        stamps, n = [], 0
        for m in rec.messages([odom_topic]):
            msg = rec.deserialize(m)
            out = poses_of(msg, m.msgtype, "whatever", "frames")  # Odometry: the body's pose, frames ignored
            assert len(out) == 1
            stamp, T = out[0]
            assert stamp == stamp_of(msg)
            o, p = msg.pose.pose.orientation, msg.pose.pose.position
            x, y, z, w = np.array([o.x, o.y, o.z, o.w]) / np.linalg.norm([o.x, o.y, o.z, o.w])
            R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                          [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                          [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
            if n % 97 == 0:
                np.testing.assert_allclose(T, expected_T(np.array([p.x, p.y, p.z]), R), atol=1e-12)
                np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
            vstamp, lin, ang = velocity_of(msg, m.msgtype)
            assert vstamp == stamp
            tw = msg.twist.twist
            np.testing.assert_array_equal(lin, [tw.linear.x, tw.linear.y, tw.linear.z])
            np.testing.assert_array_equal(ang, [tw.angular.x, tw.angular.y, tw.angular.z])
            stamps.append(stamp)
            n += 1
        assert n == 3952
        assert np.all(np.diff(stamps) > 0)
        assert np.median(np.diff(stamps)) == pytest.approx(0.1e9, rel=0.05)  # 10 Hz odometry
        stamps = []
        for m in rec.messages(["/imu/data"]):
            msg = rec.deserialize(m)
            stamp, q, w, a = imu_of(msg)
            assert stamp == stamp_of(msg)
            assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-3)
            np.testing.assert_array_equal(a, [msg.linear_acceleration.x, msg.linear_acceleration.y,
                                              msg.linear_acceleration.z])
            np.testing.assert_array_equal(w, [msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z])
            stamps.append(stamp)
        assert len(stamps) == 11865
        assert np.all(np.diff(stamps) > 0)
