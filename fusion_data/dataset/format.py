"""The RGBXYZ dataset on disk, format version 1, readable without this code.

::

    dataset.yaml     format version, classes, channel order, xyz encoding, image size,
                     resolved build and rig configs, counts per subset and split,
                     source recordings with their sha256
    samples.csv      one row per sample (id, split, subset, source, stamp_ns, ...)
    rgb/<id>.png     8-bit colour image as recorded
    xyz/<id>.png     16-bit 3-channel PNG of the up-sampled LiDAR XYZ (metres, LiDAR frame)
    labels/<id>.txt  YOLO lines "class cx cy w h", normalised; an empty file is a negative

XYZ encoding: per coordinate v = round(c / 0.01) + 32768, clipped to 1..65535;
v = 0 in all three channels means no LiDAR data at that pixel. The PNG's
red, green and blue channels hold X, Y and Z (so OpenCV, which reads in BGR
order, returns Z, Y, X). Paths in samples.csv are relative to the dataset
folder and may not leave it.
"""

from __future__ import annotations

import hashlib
import re
import struct
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from fusion_data.errors import InputError
from fusion_data.files import atomic_write, fs_error
from fusion_data.subsets import SUBSETS as SUBSETS  # the values of samples.csv's subset column

FORMAT_VERSION = 1
CHANNELS = ("R", "G", "B", "X", "Y", "Z")
XYZ_SCALE_M = 0.01
XYZ_OFFSET = 32768
SPLITS = ("train", "val", "test")


class SampleRow(NamedTuple):
    """One row of samples.csv (the fields are its columns, in order): what the build writes and the reader reads."""

    id: str
    split: str
    subset: str
    source: str
    stamp_ns: int
    n_points: int
    xyz_pixels: int
    n_boxes: int
    rgb: str
    xyz: str
    label: str

    @classmethod
    def from_csv(cls, fields: list[str]) -> SampleRow:
        """A row as csv reads it (every field text)."""
        sid, split, subset, source, stamp, n_points, xyz_pixels, n_boxes, rgb, xyz, label = fields
        return cls(sid, split, subset, source, int(stamp), int(n_points), int(xyz_pixels), int(n_boxes), rgb, xyz,
                   label)


SAMPLE_COLUMNS = SampleRow._fields
XYZ_ENCODING = {
    "png_channels": ["X", "Y", "Z"],
    "scale_m": XYZ_SCALE_M,
    "offset": XYZ_OFFSET,
    "invalid": 0,
    "frame": "LiDAR frame of the newest accumulated scan (x forward, y left, z up)",
}
#: PNG settings for the sample images: zlib level 1, the "sub" filter and run-length matching
#: encode 672x376 images in about a third of the default's time, and smaller (measured: RGB
#: 10 ms / 380 kB, XYZ 6 ms / 60 kB, against 28 ms / 420 kB and 13 ms / 66 kB).
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB,
              cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]


def sample_id(recording: str, stamp_ns: int) -> str:
    """A stable sample id: the recording's name and the frame's stamp (never changes on a rebuild)."""
    return f"{safe_name(recording)}_{int(stamp_ns)}"


#: Longest safe name kept whole; longer ones are cut and keep a hash of the whole name, so that
#: a sample file name stays under the usual 255-byte limit and ids stay distinct and stable.
MAX_NAME = 200


def safe_name(name: str) -> str:
    """A file-name-safe version of a recording name (at most MAX_NAME + 9 characters)."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "recording"
    if len(safe) > MAX_NAME:
        safe = f"{safe[:MAX_NAME]}-{hashlib.sha256(name.encode()).hexdigest()[:8]}"
    return safe


def encode_xyz(xyz: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """XYZ (H, W, 3) metres + valid (H, W) -> uint16 (H, W, 3) in OpenCV's channel order (Z, Y, X)."""
    out = np.zeros(xyz.shape, np.uint16)
    v = np.rint(xyz[valid].astype(np.float64) / XYZ_SCALE_M) + XYZ_OFFSET  # only the pixels with data
    out[valid] = np.clip(v, 1, 65535).astype(np.uint16)[:, ::-1]
    return out


def _decode_table() -> np.ndarray:
    """Metres of every 16-bit code, float32: ``(v - 32768) / 100``, and 0 for the no-data code 0.

    (v - 32768) is exact in float32 and the division correctly rounded, so the
    table equals the float64 formula cast to float32.
    """
    table = (np.arange(65536, dtype=np.float32) - np.float32(XYZ_OFFSET)) / np.float32(round(1 / XYZ_SCALE_M))
    table[0] = 0.0
    return table


_DECODE = _decode_table()
#: What code 0 means as a coordinate (the table's entry 0 means no data instead).
_ZERO_CODE = -np.float32(XYZ_OFFSET) / np.float32(round(1 / XYZ_SCALE_M))


def decode_xyz(png: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint16 (H, W, 3) as OpenCV reads it -> (XYZ float32 metres, 0 where invalid; valid mask).

    A table lookup, three times faster than the arithmetic (training loaders
    call this for every sample). Our writer never codes a coordinate of a
    pixel with data as 0 (codes are clipped to 1..65535); a pixel from another
    writer with some channels 0 and others not is data, and its 0 channels
    decode to -327.68 m as the formula says.
    """
    valid = (png[..., 0] | png[..., 1] | png[..., 2]) != 0
    codes: np.ndarray = cv2.cvtColor(png, cv2.COLOR_BGR2RGB)  # uint16, as the input
    xyz = np.take(_DECODE, codes)
    # channel by channel: numpy's reductions over a last axis of 3 are 20x slower than these element-wise ops
    partial = valid & (np.minimum(np.minimum(codes[..., 0], codes[..., 1]), codes[..., 2]) == 0)
    if partial.any():
        xyz[partial] = np.where(codes[partial] == 0, _ZERO_CODE, xyz[partial])
    return xyz, valid


def quantize_xyz(xyz: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """XYZ metres as the dataset stores them: ``decode_xyz(encode_xyz(xyz, valid))[0]`` bit for bit, without the
    codes: float32, 0 where invalid.

    What ``fusion detect`` feeds a model trained on the dataset's files, three times faster than the round trip
    (it decodes every pixel of the network input; this computes only the pixels with data, a few percent of a
    frame). Nearest-neighbour resampling commutes with it, so letterboxing after it gives what letterboxing the
    codes and decoding them gives.
    """
    out = np.zeros(xyz.shape, np.float32)
    codes = np.clip(np.rint(xyz[valid].astype(np.float64) / XYZ_SCALE_M) + XYZ_OFFSET, 1, 65535).astype(np.float32)
    out[valid] = (codes - np.float32(XYZ_OFFSET)) / np.float32(round(1 / XYZ_SCALE_M))  # as the decode table
    return out


def write_png(path: Path, image: np.ndarray) -> None:
    """An image (uint8 BGR or uint16) as PNG, atomically.

    Raises:
        ValueError: OpenCV cannot encode the array (not an image).
        OSError: the file cannot be written (the previous one, if any, is kept).
    """
    ok, buf = cv2.imencode(".png", image, PNG_PARAMS)
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode a {image.dtype} array of shape {image.shape} as PNG")
    atomic_write(path, buf.tobytes())


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_damage(data: bytes) -> str | None:
    """What is wrong with the structure of a PNG file's bytes, or ``None`` when nothing is.

    Checks the signature, that IHDR comes first, that every chunk ends inside
    the file and that the last one is IEND: a truncated or cut file is found
    here, before libpng, which would print its own line on stderr. Chunk CRCs
    are not checked (libpng does, while decoding): that would cost as much as a
    tenth of the decode.
    """
    if not data.startswith(_PNG_SIGNATURE):
        return "not a PNG file (no PNG signature)"
    pos, first = len(_PNG_SIGNATURE), True
    while pos + 12 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        if first and kind != b"IHDR":
            return "damaged PNG (IHDR is not the first chunk)"
        end = pos + 12 + length
        if end > len(data):
            return f"truncated PNG ({len(data)} bytes; a {kind.decode('latin-1')!r} chunk ends at byte {end})"
        if kind == b"IEND":
            return None
        pos, first = end, False
    return f"truncated PNG ({len(data)} bytes, no IEND chunk)"


def read_png(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """A PNG file decoded by OpenCV (``flags`` as for ``cv2.imread``).

    Raises:
        InputError: the file is missing or unreadable, truncated or damaged.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise fs_error(path, err, "cannot read the image") from err
    damage = png_damage(data)
    if damage is None:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        if image is not None:
            return image
        damage = "damaged PNG (OpenCV cannot decode it)"
    raise InputError(f"{path}: {damage}")
