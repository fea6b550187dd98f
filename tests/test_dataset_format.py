"""The dataset layer on disk: XYZ encoding, PNG files, ids, labels, manifests, configs and the reader.

The references are independent of the code under test: the XYZ formula of
the format description computed by hand, PNG files parsed and written with
zlib/struct here, YOLO and COCO numbers worked out from the pixel-centre
convention, and a dataset folder written by hand from the format description.
"""

from __future__ import annotations

import csv
import json
import math
import os
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from faults import FullDiskFile
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from fusion_data import files
from fusion_data.config import validate
from fusion_data.dataset import format as fmt
from fusion_data.dataset.config import BuildConfig, LabelConfig, SplitConfig
from fusion_data.dataset.format import (
    decode_xyz,
    encode_xyz,
    png_damage,
    safe_name,
    sample_id,
    write_png,
)
from fusion_data.dataset.labels import Box, parse_yolo, read_coco, read_label_dir, to_yolo_lines
from fusion_data.dataset.manifest import Entry, assign_splits, read_manifest
from fusion_data.dataset.reader import Dataset
from fusion_data.errors import ConfigError, FusionError, InputError

# -- a PNG reader and writer of our own (zlib + struct), as a reader without our code would do ----------

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunks(data: bytes) -> list[tuple[bytes, bytes]]:
    assert data[:8] == PNG_SIGNATURE
    pos, out = 8, []
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        out.append((kind, body))
        pos += 12 + n
    return out


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    if pa <= pb and pa <= pc:
        return a
    return b if pb <= pc else c


def read_png(path: Path) -> tuple[dict, np.ndarray]:
    """(IHDR fields, array (H, W, channels) in the PNG's own channel order) of a non-interlaced PNG."""
    chunks = _chunks(Path(path).read_bytes())
    assert chunks[0][0] == b"IHDR"
    w, h, depth, colour, comp, filt, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    ihdr = {"width": w, "height": h, "bit_depth": depth, "colour_type": colour, "interlace": interlace}
    assert (comp, filt, interlace) == (0, 0, 0)
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[colour]
    bpp = channels * depth // 8
    stride = w * bpp
    raw = zlib.decompress(b"".join(body for kind, body in chunks if kind == b"IDAT"))
    assert len(raw) == h * (stride + 1)
    out = bytearray()
    prev = bytearray(stride)
    for y in range(h):
        ftype = raw[y * (stride + 1)]
        line = bytearray(raw[y * (stride + 1) + 1:(y + 1) * (stride + 1)])
        for i in range(stride):
            a = line[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            pred = [0, a, b, (a + b) // 2, _paeth(a, b, c)][ftype]
            line[i] = (line[i] + pred) & 0xFF
        out += line
        prev = line
    dtype = ">u2" if depth == 16 else np.uint8
    return ihdr, np.frombuffer(bytes(out), dtype).reshape(h, w, channels).astype(np.uint16 if depth == 16 else np.uint8)


def write_png_rgb16(path: Path, rgb: np.ndarray) -> None:
    """A 16-bit RGB PNG from an (H, W, 3) array in R, G, B order (no filter)."""
    h, w, _ = rgb.shape
    rows = b"".join(b"\x00" + rgb[y].astype(">u2").tobytes() for y in range(h))

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    data = (PNG_SIGNATURE + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))
    Path(path).write_bytes(data)


def ref_encode(c: float) -> int:
    """The format description, by hand: v = round(c / 0.01) + 32768 clipped to 1..65535 (ties to either neighbour)."""
    return int(min(max(math.floor(c * 100 + 0.5) + 32768, 1), 65535))


# -- XYZ encoding -------------------------------------------------------------------------------------

def _one_pixel(x: float, y: float, z: float) -> np.ndarray:
    return encode_xyz(np.array([[[x, y, z]]], np.float64), np.array([[True]]))[0, 0]


@pytest.mark.parametrize("coords,expect", [
    ((0.0, 0.0, 0.0), (32768, 32768, 32768)),
    ((1.0, -2.0, 3.5), (32868, 32568, 33118)),
    ((0.0149, 0.0151, -0.0151), (32769, 32770, 32766)),  # nearest centimetre
    ((-0.01, -1.234, 12.345678), (32767, 32768 - 123, 32768 + 1235)),
    ((327.67, -327.67, 327.66), (65535, 1, 65534)),  # the ends of the range
    ((400.0, -400.0, 1e6), (65535, 1, 65535)),  # clipped
    ((-327.675, -327.68, -1e9), (1, 1, 1)),  # clipped at 1: never 0 (0 is "no data")
])
def test_encode_xyz_values_opencv_order(coords, expect):
    v = _one_pixel(*coords)
    assert v.dtype == np.uint16
    # OpenCV channel order is (Z, Y, X): the PNG's B, G, R
    assert tuple(int(a) for a in v[::-1]) == expect
    assert tuple(int(a) for a in v[::-1]) == tuple(ref_encode(c) for c in coords)


@pytest.mark.parametrize("c", [0.125, -0.125, 0.375, 1.005, -2.015, 100.125, 0.005, -0.005])
def test_encode_half_centimetres_go_to_a_neighbour(c):
    v = int(_one_pixel(c, 0.0, 0.0)[2])
    lo = math.floor(c * 100) + 32768
    assert v in (lo, lo + 1)
    xyz, valid = decode_xyz(np.array([[[32768, 32768, v]]], np.uint16))
    assert valid[0, 0]
    assert abs(float(xyz[0, 0, 0]) - c) <= 0.005 + 1e-6


def test_decode_xyz_values_and_invalid():
    png = np.zeros((2, 3, 3), np.uint16)
    png[0, 0] = (33118, 32568, 32868)  # OpenCV order Z, Y, X
    png[0, 1] = (1, 65535, 32768)
    png[1, 2] = (0, 0, 1)  # one non-zero channel: data
    xyz, valid = decode_xyz(png)
    assert xyz.dtype == np.float32 and valid.dtype == np.bool_
    np.testing.assert_array_equal(valid, [[True, True, False], [False, False, True]])
    np.testing.assert_allclose(xyz[0, 0], [1.0, -2.0, 3.5], atol=1e-5)
    np.testing.assert_allclose(xyz[0, 1], [0.0, 327.67, -327.67], atol=1e-4)
    np.testing.assert_allclose(xyz[1, 2], [-327.67, -327.68, -327.68], atol=1e-4)
    assert (xyz[~valid] == 0).all()


def test_written_xyz_png_is_16_bit_rgb_holding_x_y_z(tmp_path):
    h, w = 5, 7
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-50, 50, (h, w, 3))
    valid = rng.random((h, w)) < 0.6
    valid[0, 0] = True
    valid[0, 1] = False
    xyz[0, 0] = (1.0, -2.0, 3.5)
    path = tmp_path / "x.png"
    write_png(path, encode_xyz(xyz, valid))
    ihdr, data = read_png(path)
    assert ihdr["bit_depth"] == 16 and ihdr["colour_type"] == 2  # 16-bit truecolour, no alpha
    assert (ihdr["width"], ihdr["height"]) == (w, h)
    # the PNG's own channel order is R, G, B = X, Y, Z
    assert tuple(int(a) for a in data[0, 0]) == (32868, 32568, 33118)
    expect = np.zeros((h, w, 3), np.int64)
    for yy in range(h):
        for xx in range(w):
            if valid[yy, xx]:
                expect[yy, xx] = [ref_encode(c) for c in xyz[yy, xx]]
    np.testing.assert_array_equal(data.astype(np.int64), expect)
    # OpenCV reads the same file in B, G, R order: Z, Y, X
    cv = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert cv.dtype == np.uint16 and cv.shape == (h, w, 3)
    np.testing.assert_array_equal(cv[..., ::-1], data)


def test_xyz_png_from_another_writer_decodes(tmp_path):
    """A PNG written by hand (R, G, B = X, Y, Z) decodes through OpenCV + decode_xyz."""
    rgb = np.array([[[32868, 32568, 33118], [0, 0, 0]]], np.uint16)
    write_png_rgb16(tmp_path / "h.png", rgb)
    xyz, valid = decode_xyz(cv2.imread(str(tmp_path / "h.png"), cv2.IMREAD_UNCHANGED))
    np.testing.assert_array_equal(valid, [[True, False]])
    np.testing.assert_allclose(xyz[0, 0], [1.0, -2.0, 3.5], atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.float64, (4, 6, 3), elements=st.floats(-327.67, 327.67)),
       hnp.arrays(np.bool_, (4, 6)), st.sampled_from([np.float64, np.float32]))
def test_xyz_round_trip_within_5_mm(xyz, valid, dtype):
    xyz = xyz.astype(dtype)
    png = encode_xyz(xyz, valid)
    back, back_valid = decode_xyz(png)
    np.testing.assert_array_equal(back_valid, valid)
    assert (png[~valid] == 0).all() and (png[valid] >= 1).all()
    assert (back[~valid] == 0).all()
    if valid.any():
        err = np.abs(back[valid].astype(np.float64) - xyz[valid].astype(np.float64))
        assert err.max() <= 0.005 + 1e-4


def test_xyz_round_trip_through_file(tmp_path):
    rng = np.random.default_rng(2)
    xyz = rng.uniform(-300, 300, (37, 53, 3))
    valid = rng.random((37, 53)) < 0.3
    write_png(tmp_path / "a.png", encode_xyz(xyz, valid))
    back, back_valid = decode_xyz(cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_UNCHANGED))
    np.testing.assert_array_equal(back_valid, valid)
    assert np.abs(back[valid] - xyz[valid]).max() <= 0.005 + 1e-4
    assert (back[~valid] == 0).all()


# -- ids, names, atomic writes ---------------------------------------------------------------------------

SAFE = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789._-")


def test_sample_id_stable_and_safe():
    a = sample_id("flight 3/äöü: take#2", 1_717_243_200_049_999_999)
    assert a == sample_id("flight 3/äöü: take#2", 1_717_243_200_049_999_999)
    assert a.endswith("_1717243200049999999")
    assert set(a) <= SAFE
    assert sample_id("gl-hover-s0", 5) == "gl-hover-s0_5"
    assert sample_id("gl-hover-s0", 5) != sample_id("gl-hover-s0", 6)
    assert sample_id("rec", np.int64(12)) == "rec_12"


@pytest.mark.parametrize("name", ["a b", "../../etc/passwd", "...", "ü", "", "   ", "a/b\\c:d*e?f\"g<h>i|j",
                                  "\x00x", ".hidden", "name.", "__x__", "rec.bag", "x" * 80])
def test_safe_name_on_odd_names(name, tmp_path):
    s = safe_name(name)
    assert s and set(s) <= SAFE
    assert s not in (".", "..") and not s.startswith(".")
    assert "/" not in s and "\\" not in s
    (tmp_path / f"{s}_1.png").write_bytes(b"")  # a file of that name can be made, in that folder
    assert [p.name for p in tmp_path.iterdir()] == [f"{s}_1.png"]
    assert safe_name(name) == s


def test_safe_name_keeps_ordinary_names():
    assert safe_name("gl-hover-s0") == "gl-hover-s0"
    assert safe_name("Flight_01.v2") == "Flight_01.v2"
    assert safe_name("a b") == "a_b"


def test_sample_file_name_fits_the_file_system(tmp_path):
    name = "x" * 251  # from the legal file name "xxx...x.bag" (255 bytes)
    sid = sample_id(name, 1_717_243_200_049_999_999)
    assert len((sid + ".png").encode()) <= 255
    (tmp_path / f"{sid}.png").write_bytes(b"")


def test_write_png_replaces_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "f.png"
    write_png(p, np.zeros((4, 5, 3), np.uint8))
    p.write_bytes(b"old contents, longer than the new ones" * 100)
    write_png(p, np.full((4, 5, 3), 7, np.uint8))
    assert (cv2.imread(str(p)) == 7).all()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.png"]


def test_write_png_on_a_full_disk_keeps_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    p = tmp_path / "f.png"
    p.write_bytes(b"old")
    real_open = open
    monkeypatch.setattr(files, "open", lambda *a, **k: FullDiskFile(real_open(*a, **k)), raising=False)
    with pytest.raises(OSError, match="No space"):
        write_png(p, np.zeros((4, 5, 3), np.uint8))
    assert p.read_bytes() == b"old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.png"]


# -- damaged PNG files, found before libpng sees them ---------------------------------------------------

def _png_bytes() -> bytes:
    ok, buf = cv2.imencode(".png", np.arange(60, dtype=np.uint8).reshape(4, 5, 3))
    assert ok
    return buf.tobytes()


def test_png_damage_of_a_whole_file_is_none():
    assert png_damage(_png_bytes()) is None


@pytest.mark.parametrize("cut", [1, 8, 12, 20, 40])
def test_png_damage_finds_every_truncation(cut):
    data = _png_bytes()
    assert "truncated" in png_damage(data[:-cut])


def test_png_damage_of_other_files():
    assert "not a PNG" in png_damage(b"GIF89a" + bytes(40))
    data = _png_bytes()
    idat = data.index(b"IDAT") - 4
    assert "IHDR" in png_damage(data[:8] + data[idat:])  # IHDR dropped


def test_read_png_names_the_file_and_the_damage(tmp_path):
    p = tmp_path / "x.png"
    p.write_bytes(_png_bytes()[:-30])
    with pytest.raises(InputError, match=r"x\.png: truncated PNG"):
        fmt.read_png(p)
    with pytest.raises(InputError, match=r"missing\.png: cannot read the image: no such file"):
        fmt.read_png(tmp_path / "missing.png")


# -- labels: YOLO ------------------------------------------------------------------------------------------

def _floats(line: str) -> list[float]:
    return [float(v) for v in line.split()]


def test_whole_image_box_is_centre_one_one():
    for w, h in [(672, 376), (1, 1), (640, 480)]:
        text = to_yolo_lines([Box(0, -0.5, -0.5, w - 0.5, h - 0.5)], w, h)
        assert text.endswith("\n") and len(text.splitlines()) == 1
        parts = text.split()
        assert parts[0] == "0"
        assert _floats(text)[1:] == [0.5, 0.5, 1.0, 1.0]
        boxes, problems = parse_yolo("0 0.5 0.5 1 1", w, h, 1, "x.txt")
        assert problems == []
        assert boxes == [Box(0, -0.5, -0.5, w - 0.5, h - 0.5)]


def test_yolo_numbers_by_hand():
    # pixels 10..19 by 5..10 of a 32x24 image: box [9.5, 4.5, 19.5, 10.5]
    text = to_yolo_lines([Box(2, 9.5, 4.5, 19.5, 10.5)], 32, 24)
    c, cx, cy, w, h = _floats(text)
    assert c == 2
    assert cx == pytest.approx(15 / 32, abs=1e-6) and cy == pytest.approx(8 / 24, abs=1e-6)
    assert w == pytest.approx(10 / 32, abs=1e-6) and h == pytest.approx(6 / 24, abs=1e-6)
    assert to_yolo_lines([], 32, 24) == ""
    assert parse_yolo("", 32, 24, 1, "e.txt") == ([], [])
    assert parse_yolo("\n  \n", 32, 24, 1, "e.txt") == ([], [])


@st.composite
def _boxes(draw):
    w = draw(st.integers(16, 2000))
    h = draw(st.integers(16, 2000))
    boxes = []
    for _ in range(draw(st.integers(0, 5))):
        x = sorted(draw(st.lists(st.floats(0, 1), min_size=2, max_size=2)))
        y = sorted(draw(st.lists(st.floats(0, 1), min_size=2, max_size=2)))
        x[1] = max(x[1], min(x[0] + 1 / w, 1.0))
        y[1] = max(y[1], min(y[0] + 1 / h, 1.0))
        x[0], y[0] = min(x[0], x[1] - 1 / w), min(y[0], y[1] - 1 / h)
        boxes.append(Box(draw(st.integers(0, 2)), -0.5 + x[0] * w, -0.5 + y[0] * h, -0.5 + x[1] * w,
                         -0.5 + y[1] * h))
    return w, h, boxes


@settings(max_examples=150, deadline=None)
@given(_boxes())
def test_yolo_round_trip(case):
    w, h, boxes = case
    text = to_yolo_lines(boxes, w, h)
    lines = text.splitlines()
    assert len(lines) == len(boxes)
    for line, b in zip(lines, boxes, strict=True):  # the numbers, by the pixel-centre convention
        c, cx, cy, bw, bh = _floats(line)
        assert c == b.cls
        assert cx == pytest.approx(((b.x0 + b.x1) / 2 + 0.5) / w, abs=1e-6)
        assert cy == pytest.approx(((b.y0 + b.y1) / 2 + 0.5) / h, abs=1e-6)
        assert bw == pytest.approx((b.x1 - b.x0) / w, abs=1e-6)
        assert bh == pytest.approx((b.y1 - b.y0) / h, abs=1e-6)
    back, problems = parse_yolo(text, w, h, 3, "r.txt")
    assert problems == []
    assert len(back) == len(boxes)
    for a, b in zip(back, boxes, strict=True):
        assert a.cls == b.cls
        tol = 1e-6 * max(w, h) + 1e-9
        assert np.allclose([a.x0, a.y0, a.x1, a.y1], [b.x0, b.y0, b.x1, b.y1], atol=tol)


BAD_LINES = [
    ("0 0.5 0.5 0.1", "5 values"),
    ("0 0.5 0.5 0.1 0.1 7", "5 values"),
    ("0 abc 0.5 0.1 0.1", "not numbers"),
    ("zero 0.5 0.5 0.1 0.1", "not numbers"),
    ("1 0.5 0.5 0.1 0.1", "class id"),
    ("-1 0.5 0.5 0.1 0.1", "class id"),
    ("0 0.5 0.5 0 0.1", "positive"),
    ("0 0.5 0.5 0.1 -0.1", "positive"),
    ("0 0.5 0.5 nan 0.1", "finite"),
    ("0 0.5 0.5 0.1 inf", "finite"),
    ("0 0.95 0.5 0.2 0.1", "leaves the image"),
    ("0 0.5 0.02 0.1 0.1", "leaves the image"),
    ("0 1.2 0.5 0.1 0.1", "leaves the image"),
]


@pytest.mark.parametrize("line,words", BAD_LINES)
def test_parse_yolo_problem_names_file_and_line(line, words):
    text = "0 0.5 0.5 0.1 0.1\n\n" + line + "\n0 0.25 0.25 0.5 0.5\n"
    boxes, problems = parse_yolo(text, 672, 376, 1, "labels/s1.txt")
    assert len(problems) == 1
    assert problems[0].startswith("labels/s1.txt:3:")
    assert words in problems[0]
    assert len(boxes) == 2  # the good lines stay, the bad one is left out


def test_parse_yolo_all_problems_at_once():
    text = "\n".join(line for line, _ in BAD_LINES) + "\n0 0.5 0.5 0.2 0.2\n"
    boxes, problems = parse_yolo(text, 100, 50, 1, "f.txt")
    assert [p.split(":")[1] for p in problems] == [str(i) for i in range(1, len(BAD_LINES) + 1)]
    assert len(boxes) == 1 and boxes[0].cls == 0
    assert np.allclose([boxes[0].x0, boxes[0].y0, boxes[0].x1, boxes[0].y1], [39.5, 19.5, 59.5, 29.5], atol=1e-9)


def test_read_label_dir_lists_everything(tmp_path):
    d = tmp_path / "lab"
    d.mkdir()
    (d / "s1.txt").write_text("0 0.5 0.5 0.5 0.5\n")
    (d / "s2.txt").write_text("0 0.5 0.5 0.5 0.5\n0 0.5 0.5\n1 0.5 0.5 0.5 0.5\n")
    (d / "s4.txt").write_text("")
    with pytest.raises(InputError) as info:
        read_label_dir(d, ["s1", "s2", "s3", "s4", "s5"], 64, 48, 1)
    msg = str(info.value)
    assert "4 label problem" in msg
    for part in ("s3.txt", "s5.txt", "s2.txt:2", "s2.txt:3"):
        assert part in msg
    assert "s1.txt" not in msg and "s4.txt" not in msg
    good = read_label_dir(d, ["s1", "s4"], 64, 48, 1)
    assert good == {"s1": [Box(0, 15.5, 11.5, 47.5, 35.5)], "s4": []}
    with pytest.raises(InputError, match="nope"):
        read_label_dir(tmp_path / "nope", ["s1"], 64, 48, 1)


# -- labels: COCO ------------------------------------------------------------------------------------------

W, H = 64, 48
CLASSES = ["target", "distractor"]


def _coco(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "coco.json"
    p.write_text(json.dumps(doc))
    return p


def _yolo_of_coco(cls: int, x: float, y: float, w: float, h: float) -> str:
    """COCO [x, y, w, h] (image spans 0..W) as a YOLO line, by hand."""
    return f"{cls} {(x + w / 2) / W!r} {(y + h / 2) / H!r} {w / W!r} {h / H!r}"


def test_read_coco_equals_yolo(tmp_path):
    doc = {
        "images": [{"id": 10, "file_name": "some/folder/s1.png", "width": W, "height": H},
                   {"id": 11, "file_name": "s2.png", "width": W, "height": H},
                   {"id": 12, "file_name": "other.png", "width": W, "height": H}],
        "categories": [{"id": 7, "name": "distractor"}, {"id": 3, "name": "target"}],
        "annotations": [
            {"id": 1, "image_id": 10, "category_id": 3, "bbox": [0, 0, W, H]},
            {"id": 2, "image_id": 10, "category_id": 7, "bbox": [10, 20, 5, 4]},
            {"id": 3, "image_id": 12, "category_id": 3, "bbox": [1, 1, 2, 2]},
            {"id": 4, "image_id": 11, "category_id": 3, "bbox": [60.25, 40.5, 3.75, 7.5]},
        ],
    }
    got = read_coco(_coco(tmp_path, doc), ["s1", "s2"], W, H, CLASSES)
    assert set(got) == {"s1", "s2"}
    yolo_s1 = "\n".join([_yolo_of_coco(0, 0, 0, W, H), _yolo_of_coco(1, 10, 20, 5, 4)])
    yolo_s2 = _yolo_of_coco(0, 60.25, 40.5, 3.75, 7.5)
    for sid, text in (("s1", yolo_s1), ("s2", yolo_s2)):
        expect, problems = parse_yolo(text, W, H, 2, sid)
        assert problems == []
        assert len(got[sid]) == len(expect)
        for a, b in zip(got[sid], expect, strict=True):
            assert a.cls == b.cls
            assert np.allclose([a.x0, a.y0, a.x1, a.y1], [b.x0, b.y0, b.x1, b.y1], atol=1e-9)
    # and in pixels: the whole image is [-0.5, -0.5, W - 0.5, H - 0.5]
    assert got["s1"][0] == Box(0, -0.5, -0.5, W - 0.5, H - 0.5)
    assert got["s1"][1] == Box(1, 9.5, 19.5, 14.5, 23.5)


def test_read_coco_negative_sample(tmp_path):
    doc = {"images": [{"id": 1, "file_name": "s1.png"}], "categories": [{"id": 1, "name": "target"}],
           "annotations": []}
    assert read_coco(_coco(tmp_path, doc), ["s1"], W, H, CLASSES) == {"s1": []}


def test_read_coco_problems_all_at_once(tmp_path):
    doc = {
        "images": [{"id": 1, "file_name": "s1.png"}, {"id": 2, "file_name": "s2.png"}],
        "categories": [{"id": 1, "name": "target"}, {"id": 2, "name": "bird"}],
        "annotations": [
            {"id": 5, "image_id": 1, "category_id": 1, "bbox": [60, 10, 10, 10]},  # x + w = 70 > 64
            {"id": 6, "image_id": 2, "category_id": 1, "bbox": [-3, 0, 10, 10]},
            {"id": 7, "image_id": 2, "category_id": 1, "bbox": [5, 5, 0, 10]},
            {"id": 8, "image_id": 2, "category_id": 1, "bbox": [0, 0, W, H]},  # fine
            {"id": 11, "image_id": 1, "category_id": 2, "bbox": [0, 0, 5, 5]},  # not a dataset class
        ],
    }
    path = _coco(tmp_path, doc)
    with pytest.raises(InputError) as info:
        read_coco(path, ["s1", "s2", "s3"], W, H, CLASSES)
    msg = str(info.value)
    assert msg.startswith(str(path))
    assert "'bird'" in msg
    assert "s3" in msg and "no image entry" in msg
    for ann in ("annotation 5", "annotation 6", "annotation 7"):
        assert ann in msg
    assert "annotation 8" not in msg
    assert "5 label problem" in msg


def test_read_coco_annotation_of_undefined_category(tmp_path):
    doc = {"images": [{"id": 1, "file_name": "s1.png"}], "categories": [{"id": 1, "name": "target"}],
           "annotations": [{"id": 9, "image_id": 1, "category_id": 42, "bbox": [1, 1, 5, 5]}]}
    with pytest.raises(InputError, match="42"):
        read_coco(_coco(tmp_path, doc), ["s1"], W, H, CLASSES)


def test_read_coco_other_categories_matter_only_where_used(tmp_path):
    doc = {"images": [{"id": 1, "file_name": "s1.png"}],
           "categories": [{"id": 1, "name": "target"}, {"id": 2, "name": "bird"}],
           "annotations": [{"id": 9, "image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5]}]}
    assert len(read_coco(_coco(tmp_path, doc), ["s1"], W, H, CLASSES)["s1"]) == 1
    doc["annotations"].append({"id": 10, "image_id": 1, "category_id": 2, "bbox": [1, 1, 5, 5]})
    with pytest.raises(InputError, match="annotation 10 of s1: category 'bird'"):
        read_coco(_coco(tmp_path, doc), ["s1"], W, H, CLASSES)


def test_read_coco_missing_or_broken_file(tmp_path):
    with pytest.raises(InputError, match="no such COCO file"):
        read_coco(tmp_path / "none.json", ["s1"], W, H, CLASSES)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match=r"bad\.json"):
        read_coco(tmp_path / "bad.json", ["s1"], W, H, CLASSES)


# -- manifests ---------------------------------------------------------------------------------------------

@pytest.fixture
def recs(tmp_path) -> Path:
    """A manifest folder with recordings beside it: recs/a.bag, recs/b1.bag, recs/b2.bag, recs/ros2/ (a folder)."""
    base = tmp_path / "project"
    (base / "recs" / "ros2").mkdir(parents=True)
    for name in ("a.bag", "b1.bag", "b2.bag"):
        (base / "recs" / name).write_bytes(b"x")
    (base / "recs" / "ros2" / "metadata.yaml").write_text("x")
    return base


def _same(paths: list[Path], expect: list[Path]) -> bool:
    return [Path(p).resolve() for p in paths] == [p.resolve() for p in expect]


@pytest.mark.parametrize("wrapped", [False, True])
def test_read_manifest_yaml(recs, tmp_path, monkeypatch, wrapped):
    absolute = tmp_path / "elsewhere.bag"
    absolute.write_bytes(b"x")
    entries = [
        {"path": "recs/a.bag", "subset": "GL", "split": "train", "notes": "sunny, windy"},
        {"path": ["recs/b1.bag", "recs/b2.bag"], "subset": "LL"},
        {"path": "recs/b1.bag;recs/b2.bag", "subset": "CD", "split": "test", "name": "joined"},
        {"path": str(absolute), "subset": "GL-D", "split": "val"},
        {"path": "recs/ros2"},
    ]
    m = recs / "manifest.yaml"
    m.write_text(yaml.safe_dump({"recordings": entries} if wrapped else entries))
    monkeypatch.chdir(tmp_path)  # relative to the manifest, not the working directory
    got = read_manifest(m)
    assert len(got) == 5
    assert _same(got[0].paths, [recs / "recs/a.bag"]) and (got[0].subset, got[0].split) == ("GL", "train")
    assert got[0].notes == "sunny, windy"
    assert _same(got[1].paths, [recs / "recs/b1.bag", recs / "recs/b2.bag"])
    assert (got[1].subset, got[1].split, got[1].notes) == ("LL", None, "")
    assert _same(got[2].paths, [recs / "recs/b1.bag", recs / "recs/b2.bag"]) and got[2].name == "joined"
    assert (got[2].subset, got[2].split) == ("CD", "test")
    assert _same(got[3].paths, [absolute]) and (got[3].subset, got[3].split) == ("GL-D", "val")
    assert _same(got[4].paths, [recs / "recs/ros2"]) and got[4].subset is None


def test_read_manifest_csv(recs, tmp_path, monkeypatch):
    m = recs / "manifest.csv"
    with open(m, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "subset", "split", "notes"])
        w.writerow(["recs/a.bag", "GL", "train", "first flight, calm"])
        w.writerow(["recs/b1.bag;recs/b2.bag", "LL", "", ""])
        w.writerow(["recs/ros2", "CD", "test", "lamp off"])
    monkeypatch.chdir(tmp_path)
    got = read_manifest(m)
    assert [(e.subset, e.split, e.notes) for e in got] == [("GL", "train", "first flight, calm"), ("LL", None, ""),
                                                            ("CD", "test", "lamp off")]
    assert _same(got[0].paths, [recs / "recs/a.bag"])
    assert _same(got[1].paths, [recs / "recs/b1.bag", recs / "recs/b2.bag"])
    assert _same(got[2].paths, [recs / "recs/ros2"])


def test_read_manifest_relative_manifest_path(recs, monkeypatch):
    (recs / "m.yaml").write_text("- path: recs/a.bag\n  subset: GL\n")
    monkeypatch.chdir(recs)
    got = read_manifest(Path("m.yaml"))
    assert _same(got[0].paths, [recs / "recs/a.bag"])


def test_read_manifest_missing_recording(recs):
    m = recs / "m.yaml"
    m.write_text("- path: recs/a.bag\n  subset: GL\n- path: [recs/b1.bag, recs/gone.bag]\n  subset: LL\n")
    with pytest.raises(InputError) as info:
        read_manifest(m)
    msg = str(info.value)
    assert str(m) in msg and "entry 2" in msg and "gone.bag" in msg
    with pytest.raises(InputError, match="no such manifest"):
        read_manifest(recs / "none.yaml")


@pytest.mark.parametrize("text,words", [
    ("- path: recs/a.bag\n  subset: GL\n  spilt: train\n", "spilt"),
    ("- path: recs/a.bag\n  subset: XX\n", "XX"),
    ("- path: recs/a.bag\n  subset: gl\n", "gl"),
    ("- path: recs/a.bag\n  subset: GL\n  split: training\n", "training"),
    ("- subset: GL\n", "path"),
    ("recordings: 3\n", "list"),
    ("- path: [unclosed\n", "YAML"),
])
def test_read_manifest_config_errors(recs, text, words):
    m = recs / "m.yaml"
    m.write_text(text)
    with pytest.raises(ConfigError) as info:
        read_manifest(m)
    assert str(m) in str(info.value) and words in str(info.value)


def test_read_manifest_csv_errors(recs):
    m = recs / "m.csv"
    m.write_text("path,subset,split\nrecs/a.bag,GL,train\nrecs/a.bag,GL,dev\n")
    with pytest.raises(ConfigError, match=r"entry 2.*dev"):
        read_manifest(m)
    m.write_text("path,subset,weather\nrecs/a.bag,GL,sun\n")
    with pytest.raises(ConfigError, match="weather"):
        read_manifest(m)


def test_read_manifest_csv_row_with_extra_field(recs):
    m = recs / "m.csv"
    m.write_text("path,subset,split,notes\nrecs/a.bag,GL,train,windy, sunny\n")
    with pytest.raises(ConfigError, match="entry 1"):
        read_manifest(m)


def test_read_manifest_entry_not_a_mapping(recs):
    m = recs / "m.yaml"
    m.write_text("- recs/a.bag\n- recs/b1.bag\n")
    with pytest.raises(ConfigError, match="entry 1"):
        read_manifest(m)


@pytest.mark.parametrize("text", ["- path: ''\n  subset: GL\n", "- path: []\n  subset: GL\n"])
def test_read_manifest_empty_path(recs, text):
    m = recs / "m.yaml"
    m.write_text(text)
    with pytest.raises(FusionError, match="entry 1"):
        read_manifest(m)


def _entries(n: int) -> list[Entry]:
    return [Entry([Path(f"r{i}.bag")], "GL", None, name=f"rec{i:02d}") for i in range(n)]


def test_assign_splits_by_recording():
    ratios = (0.7, 0.15, 0.15)
    a = _entries(20)
    assign_splits(a, ratios, seed=3)
    splits = [e.split for e in a]
    assert set(splits) <= {"train", "val", "test"} and None not in splits
    n = {s: splits.count(s) for s in ("train", "val", "test")}
    assert abs(n["train"] - 14) <= 1 and abs(n["val"] - 3) <= 1 and abs(n["test"] - 3) <= 1
    b = _entries(20)
    assign_splits(b, ratios, seed=3)
    assert [e.split for e in b] == splits  # deterministic
    c = _entries(20)[::-1]  # the order of the manifest does not matter, only names and seed
    assign_splits(c, ratios, seed=3)
    assert {e.name: e.split for e in c} == {e.name: e.split for e in a}
    others = []
    for seed in range(4, 10):
        d = _entries(20)
        assign_splits(d, ratios, seed=seed)
        others.append([e.split for e in d])
    assert any(o != splits for o in others)


@pytest.mark.parametrize("ratios,expect", [((0.5, 0.25, 0.25), (10, 5, 5)), ((1, 0, 0), (20, 0, 0)),
                                           ((8, 1, 1), (16, 2, 2)), ((0, 1, 1), (0, 10, 10))])
def test_assign_splits_proportions(ratios, expect):
    e = _entries(20)
    assign_splits(e, ratios, seed=0)
    assert tuple(sum(x.split == s for x in e) for s in ("train", "val", "test")) == expect


def test_assign_splits_keeps_given_splits():
    e = _entries(10)
    e[0].split, e[4].split, e[9].split = "test", "val", "test"
    assign_splits(e, (1.0, 0.0, 0.0), seed=1)
    assert [x.split for x in e] == ["test", "train", "train", "train", "val", "train", "train", "train", "train",
                                    "test"]


# -- build config validation ----------------------------------------------------------------------------------

def test_label_config_needs():
    with pytest.raises(ConfigError) as info:
        validate(BuildConfig, {"labels": {"source": "dir"}}, "build.yaml")
    assert "build.yaml" in str(info.value) and "labels.path" in str(info.value)
    with pytest.raises(ConfigError) as info:
        validate(BuildConfig, {"labels": {"source": "topic"}}, "build.yaml")
    assert "labels.topic" in str(info.value)
    assert validate(LabelConfig, {"source": "dir", "path": "labels/"}, "x").path == "labels/"
    assert validate(LabelConfig, {"source": "topic", "topic": "/t"}, "x").topic == "/t"
    assert validate(BuildConfig, {}, "x").labels.source == "auto"
    with pytest.raises(ConfigError, match=r"labels\.source"):
        validate(BuildConfig, {"labels": {"source": "manual"}}, "x")


@pytest.mark.parametrize("ratios", [[0.5, 0.5], [0.7, 0.15, 0.1, 0.05], [1.0, -0.1, 0.1], [0, 0, 0], []])
def test_split_config_bad_ratios(ratios):
    with pytest.raises(ConfigError, match="ratios"):
        validate(BuildConfig, {"splits": {"ratios": ratios}}, "build.yaml")


def test_split_config_nan_ratio():
    with pytest.raises(ConfigError, match="ratios"):
        validate(SplitConfig, {"ratios": [float("nan"), 1.0, 1.0]}, "build.yaml")


def test_split_config_good_ratios():
    assert validate(SplitConfig, {"ratios": [1, 0, 0]}, "x").ratios == [1, 0, 0]
    assert validate(SplitConfig, {"ratios": [8, 1, 1], "seed": 4}, "x").seed == 4


def test_build_config_unknown_keys_named():
    with pytest.raises(ConfigError) as info:
        validate(BuildConfig, {"kk": 5}, "build.yaml")
    assert "build.yaml" in str(info.value) and "kk" in str(info.value)
    with pytest.raises(ConfigError, match=r"labels\.sorce.*source"):
        validate(BuildConfig, {"labels": {"sorce": "dir"}}, "build.yaml")
    with pytest.raises(ConfigError, match=r"splits\.ratio\b"):
        validate(BuildConfig, {"splits": {"ratio": [1, 0, 0]}}, "build.yaml")


# -- the reader, on a dataset written by hand from the format description -----------------------------------

DW, DH = 32, 24
COLUMNS = ["id", "split", "subset", "source", "stamp_ns", "n_points", "xyz_pixels", "n_boxes", "rgb", "xyz", "label"]


def _hand_dataset(root: Path) -> dict:
    """Three samples (train/GL with one box, val/LL negative, test/CD with two boxes), written without our code."""
    for d in ("rgb", "xyz", "labels"):
        (root / d).mkdir(parents=True)
    (root / "dataset.yaml").write_text(yaml.safe_dump({
        "format_version": 1, "classes": ["target", "distractor"], "channels": list("RGBXYZ"),
        "image_size": [DW, DH],
        "xyz_encoding": {"png_channels": ["X", "Y", "Z"], "scale_m": 0.01, "offset": 32768, "invalid": 0},
    }))
    rng = np.random.default_rng(7)
    samples = {}
    specs = [("rec_100", "train", "GL", ["0 0.46875 0.3333333333 0.3125 0.25"],
              [Box(0, 9.5, 4.5, 19.5, 10.5)]),
             ("rec_200", "val", "LL", [], []),
             ("other_300", "test", "CD", ["1 0.5 0.5 1 1", "0 0.015625 0.0208333333 0.03125 0.0416666667"],
              [Box(1, -0.5, -0.5, DW - 0.5, DH - 0.5), Box(0, -0.5, -0.5, 0.5, 0.5)])]
    rows = []
    for sid, split, subset, lines, boxes in specs:
        bgr = rng.integers(0, 256, (DH, DW, 3), dtype=np.uint8)
        assert cv2.imwrite(str(root / "rgb" / f"{sid}.png"), bgr)
        cm = rng.integers(-3000, 3000, (DH, DW, 3))  # centimetres
        valid = rng.random((DH, DW)) < 0.4
        enc = np.where(valid[..., None], cm + 32768, 0).astype(np.uint16)
        write_png_rgb16(root / "xyz" / f"{sid}.png", enc)  # R, G, B = X, Y, Z
        (root / "labels" / f"{sid}.txt").write_text("".join(line + "\n" for line in lines))
        rows.append([sid, split, subset, sid.split("_")[0], sid.split("_")[1], 1000, int(valid.sum()), len(boxes),
                     f"rgb/{sid}.png", f"xyz/{sid}.png", f"labels/{sid}.txt"])
        samples[sid] = {"bgr": bgr, "xyz": cm * 0.01, "valid": valid, "boxes": boxes}
    with open(root / "samples.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerows(rows)
    return samples


def test_sample_columns_are_the_documented_ones():
    assert tuple(COLUMNS) == fmt.SAMPLE_COLUMNS
    assert fmt.SAMPLE_COLUMNS[:5] == ("id", "split", "subset", "source", "stamp_ns")


def test_dataset_reader_on_hand_made_dataset(tmp_path):
    root = tmp_path / "ds"
    expect = _hand_dataset(root)
    ds = Dataset(root)
    assert len(ds) == 3 and ds.classes == ["target", "distractor"] and (ds.width, ds.height) == (DW, DH)
    assert [r.id for r in ds.rows] == ["rec_100", "rec_200", "other_300"]
    r0 = ds.rows[0]
    assert (r0.split, r0.subset, r0.source, r0.stamp_ns, r0.n_points, r0.n_boxes) == ("train", "GL", "rec", 100,
                                                                                       1000, 1)
    assert r0.xyz_pixels == int(expect["rec_100"]["valid"].sum())
    assert [r.id for r in ds.select("train")] == ["rec_100"]
    assert [r.id for r in ds.select(subsets=["LL", "CD"])] == ["rec_200", "other_300"]
    assert [r.id for r in ds.select("test", ["CD", "GL"])] == ["other_300"]
    assert ds.select("test", ["GL"]) == []
    assert len(ds.select()) == 3
    for row in ds.rows:
        s = ds.load(row)
        e = expect[row.id]
        np.testing.assert_array_equal(s.bgr, e["bgr"])
        np.testing.assert_array_equal(s.valid, e["valid"])
        np.testing.assert_allclose(s.xyz[e["valid"]], e["xyz"][e["valid"]], atol=1e-5)
        assert (s.xyz[~e["valid"]] == 0).all()
        assert len(s.boxes) == len(e["boxes"])
        for a, b in zip(s.boxes, e["boxes"], strict=True):
            assert a.cls == b.cls
            assert np.allclose([a.x0, a.y0, a.x1, a.y1], [b.x0, b.y0, b.x1, b.y1], atol=1e-5)


def test_dataset_reader_errors(tmp_path):
    with pytest.raises(InputError) as info:
        Dataset(tmp_path / "empty")
    assert "dataset.yaml" in str(info.value) and "empty" in str(info.value)
    root = tmp_path / "ds"
    _hand_dataset(root)
    meta = yaml.safe_load((root / "dataset.yaml").read_text())
    (root / "dataset.yaml").write_text(yaml.safe_dump({**meta, "format_version": 2}))
    with pytest.raises(InputError) as info:
        Dataset(root)
    assert "dataset.yaml" in str(info.value) and "2" in str(info.value)


def _rewrite_csv(root: Path, edit) -> None:
    with open(root / "samples.csv", newline="") as f:
        rows = list(csv.reader(f))
    rows = edit(rows)
    with open(root / "samples.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)


def test_dataset_reader_wrong_columns(tmp_path):
    root = tmp_path / "ds"
    _hand_dataset(root)
    _rewrite_csv(root, lambda rows: [[c for i, c in enumerate(r) if i != 6] for r in rows])  # no xyz_pixels
    with pytest.raises(InputError, match=r"samples\.csv.*columns"):
        Dataset(root)
    (root / "samples.csv").unlink()
    with pytest.raises(InputError, match=r"samples\.csv"):
        Dataset(root)


@pytest.mark.parametrize("column,value", [(8, "../x.png"), (9, "xyz/../../x.png"), (10, "/etc/passwd"),
                                          (8, ""), (9, "..")])
def test_dataset_reader_paths_leaving_the_folder(tmp_path, column, value):
    root = tmp_path / "ds"
    _hand_dataset(root)
    if value.startswith("/"):
        value = str(tmp_path / "outside.txt")

    def edit(rows):
        rows[2][column] = value
        return rows

    _rewrite_csv(root, edit)
    with pytest.raises(InputError) as info:
        Dataset(root)
    assert "samples.csv:3" in str(info.value)
    assert COLUMNS[column] in str(info.value)


def test_dataset_reader_bad_number(tmp_path):
    root = tmp_path / "ds"
    _hand_dataset(root)

    def edit(rows):
        rows[2][5] = "many"
        return rows

    _rewrite_csv(root, edit)
    with pytest.raises(InputError, match=r"samples\.csv:3"):
        Dataset(root)


def test_dataset_reader_empty_meta(tmp_path):
    root = tmp_path / "ds"
    _hand_dataset(root)
    (root / "dataset.yaml").write_text("")
    with pytest.raises(InputError, match=r"dataset\.yaml"):
        Dataset(root)


def test_dataset_reader_bad_label_file(tmp_path):
    root = tmp_path / "ds"
    _hand_dataset(root)
    (root / "labels" / "rec_100.txt").write_text("0 0.5 0.5 0.1 0.1\n0 0.99 0.5 0.1 0.1\n")
    ds = Dataset(root)
    with pytest.raises(InputError, match=r"rec_100\.txt:2"):
        ds.load(ds.rows[0])
    os.remove(root / "xyz" / "rec_200.png")
    with pytest.raises(InputError, match="rec_200"):
        ds.load(ds.rows[1])


def test_dataset_reader_missing_label_file(tmp_path):
    root = tmp_path / "ds"
    _hand_dataset(root)
    (root / "labels" / "rec_100.txt").unlink()
    ds = Dataset(root)
    with pytest.raises(InputError, match=r"labels/rec_100\.txt: no such label file"):
        ds.boxes(ds.rows[0])


@pytest.mark.parametrize("name", ["labels/rec_100.txt", "dataset.yaml", "samples.csv"])
def test_dataset_reader_text_file_not_utf8(tmp_path, name):
    root = tmp_path / "ds"
    _hand_dataset(root)
    path = root / name
    path.write_bytes(path.read_bytes() + b"\n# caf\xe9\n")  # Latin-1, not UTF-8
    with pytest.raises(InputError, match=f"{name}: the .* is not UTF-8 text") as info:
        ds = Dataset(root)
        ds.boxes(ds.rows[0])
    assert isinstance(info.value.__cause__, UnicodeDecodeError)


def test_dataset_reader_truncated_and_wrong_images(tmp_path):
    root = tmp_path / "ds"
    _hand_dataset(root)
    rgb = root / "rgb" / "rec_100.png"
    rgb.write_bytes(rgb.read_bytes()[:100])
    ds = Dataset(root)
    with pytest.raises(InputError, match=r"rgb/rec_100\.png: truncated PNG"):
        ds.load(ds.rows[0])
    xyz = root / "xyz" / "rec_200.png"
    assert cv2.imwrite(str(xyz), np.zeros((DH, DW, 3), np.uint8))  # 8-bit, not the XYZ encoding
    with pytest.raises(InputError, match=r"xyz/rec_200\.png: expected a 16-bit 3-channel XYZ PNG, got uint8"):
        ds.load(ds.rows[1])


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float32, (5, 7, 3), elements=st.floats(-400.0, 400.0, width=32)),
       hnp.arrays(np.bool_, (5, 7)))
def test_quantize_xyz_is_the_code_round_trip_bit_for_bit(xyz, valid):
    """Coordinates beyond the codes' +-327.67 m clip as the codes do; invalid pixels are 0 whatever they held."""
    xyz = xyz.copy()
    xyz[~valid] = np.nan  # what an invalid pixel holds does not matter
    expected, _ = fmt.decode_xyz(fmt.encode_xyz(np.nan_to_num(xyz), valid))
    got = fmt.quantize_xyz(xyz, valid)
    assert got.dtype == np.float32 and got.tobytes() == expected.tobytes()


def test_letterboxing_the_quantised_xyz_gives_what_letterboxing_its_codes_gives():
    """``fusion detect`` letterboxes the quantised metres; evaluation letterboxes the files' codes and decodes."""
    from fusion_train.data import letterboxed

    rng = np.random.default_rng(3)
    xyz = rng.uniform(-60, 60, (376, 672, 3)).astype(np.float32)
    valid = rng.random((376, 672)) < 0.1
    bgr = rng.integers(0, 255, (376, 672, 3), dtype=np.uint8)
    for imgsz in ((512, 512), (320, 192), (96, 64)):
        _, codes, _, _ = letterboxed(bgr, fmt.encode_xyz(xyz, valid), np.zeros((0, 5)), imgsz)
        _, metres, _, _ = letterboxed(bgr, fmt.quantize_xyz(xyz, valid), np.zeros((0, 5)), imgsz)
        assert metres.tobytes() == fmt.decode_xyz(codes)[0].tobytes()
