"""Augmentations that keep the RGB image and the XYZ image of a sample consistent (numpy / OpenCV only).

A sample here is a BGR uint8 image, an XYZ image of the same size, and boxes
as an (N, 5) array
``class, x0, y0, x1, y1`` in pixel-edge coordinates (the left edge of the
image is x = 0, the right edge x = width). The XYZ image is either float32
metres (0 where there is no LiDAR data) or, as the training loader keeps it,
the dataset's uint16 PNG encoding (``v = round(c / 0.01) + 32768``, 0 for no
data, OpenCV's Z, Y, X channel order): every operation here is exact on the
encoding, and decoding once after the warp costs a fraction of decoding the
full-size image.

- ``hflip``: mirrors the scene. The image columns reverse and, because the
  LiDAR y axis points left, the y coordinate of every XYZ pixel changes sign
  (x forward and z up stay). This is exact for a camera whose optical axis
  lies in the LiDAR's x-z plane, and close for the default rig (the LiDAR
  axis is 0.6 degrees off that plane, the principal point 8 px off centre).
- ``affine``: one scale and translation applied to both images (and used for
  the letterbox): RGB with bilinear interpolation, XYZ with nearest-neighbour,
  because interpolating between a near and a far surface, or between data
  and no data, would invent points that no surface holds. Coordinates keep
  their values: zooming stands for a change of image scale, not of range.
- ``range_zoom``: what a zoom by z means physically for XYZ. A target that
  looks z times larger is at 1/z its range: every pixel's ray direction
  (offset from the image centre) grows by z and its range shrinks by z, so
  the forward coordinate X is divided by z while Y = X tan(azimuth) and
  Z = X tan(elevation) keep their values (exact for a zoom about the
  principal point and a LiDAR x axis along the optical axis; the default
  rig's principal point is 8 px off centre, its axes 0.6 degrees apart).
- ``hsv``: hue, saturation and exposure jitter of the RGB image only
  (darknet's defaults 0.1, 1.5, 1.5); XYZ is a measurement, not a colour.
- ``mosaic``: four samples in the quadrants of one, each already letterboxed
  to a quadrant (boxes cut at the quadrant borders).
"""

from __future__ import annotations

import cv2
import numpy as np

from fusion_data.dataset.format import XYZ_OFFSET

#: RGB value of the letterbox padding (darknet pads with 0.5 grey); XYZ padding is 0, no data.
PAD_BGR = (127, 127, 127)
#: Boxes cut by a border are dropped below this size (pixels) or this fraction of their area.
MIN_BOX_PX = 2.0
MIN_BOX_AREA_KEPT = 0.2


def hflip(bgr: np.ndarray, xyz: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mirror the scene left-right: columns reversed, LiDAR y negated, boxes mirrored."""
    width = bgr.shape[1]
    xyz = cv2.flip(xyz, 1)  # as xyz[:, ::-1].copy(), 15x faster
    # y negated; in the uint16 encoding -y is 65536 - v, uint16 negation, which also keeps 0 (no data) at 0
    np.negative(xyz[..., 1], out=xyz[..., 1])
    boxes = boxes.copy()
    boxes[:, [1, 3]] = width - boxes[:, [3, 1]]
    return cv2.flip(bgr, 1), xyz, boxes


def range_zoom(xyz: np.ndarray, zoom: float) -> np.ndarray:
    """The XYZ image of the scene at ``1 / zoom`` its range: X divided by ``zoom``, Y and Z kept.

    ``xyz`` is float32 metres (X, Y, Z) or the dataset's uint16 encoding (OpenCV's Z, Y, X order); pixels
    without data stay without data.
    """
    if zoom == 1.0:
        return xyz
    out = xyz.copy()
    if xyz.dtype != np.uint16:
        out[..., 0] /= np.float32(zoom)
        return out
    valid = (xyz[..., 0] | xyz[..., 1] | xyz[..., 2]) != 0  # not .any(axis=2): 20x slower over 3 channels
    code = np.rint((xyz[..., 2].astype(np.float64) - XYZ_OFFSET) / zoom) + XYZ_OFFSET
    out[..., 2] = np.where(valid, np.clip(code, 1, 65535), 0).astype(np.uint16)
    return out


def hsv(bgr: np.ndarray, rng: np.random.Generator, hue: float, saturation: float, exposure: float) -> np.ndarray:
    """Random hue shift and saturation / exposure factors, each factor in [1/f, f] (log-uniform)."""
    if hue == 0 and saturation == 1 and exposure == 1:
        return bgr
    h, s, v = cv2.split(cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV))
    dh = rng.uniform(-hue, hue) * 180.0
    fs = float(np.exp(rng.uniform(-np.log(saturation), np.log(saturation))))
    fv = float(np.exp(rng.uniform(-np.log(exposure), np.log(exposure))))
    lut = np.arange(256, dtype=np.float32)
    h = cv2.LUT(h, ((lut + dh) % 180).astype(np.uint8))
    s = cv2.LUT(s, np.clip(lut * fs, 0, 255).astype(np.uint8))
    v = cv2.LUT(v, np.clip(lut * fv, 0, 255).astype(np.uint8))
    return cv2.cvtColor(cv2.merge([h, s, v]), cv2.COLOR_HSV2BGR)


def affine(bgr: np.ndarray, xyz: np.ndarray, boxes: np.ndarray, scale: float, shift: tuple[float, float],
           out_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map both images by ``p' = scale * p + shift`` (edge coordinates) onto an ``out_wh`` canvas.

    Returns the warped BGR and XYZ images and the boxes, clipped to the canvas;
    boxes cut by the border to less than :data:`MIN_BOX_PX` or to less than
    :data:`MIN_BOX_AREA_KEPT` of their area are dropped.
    """
    # OpenCV samples at pixel centres: p_c = p_e - 0.5
    tx = shift[0] + 0.5 * scale - 0.5
    ty = shift[1] + 0.5 * scale - 0.5
    m = np.array([[scale, 0.0, tx], [0.0, scale, ty]])
    w, h = out_wh
    out_bgr = cv2.warpAffine(bgr, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=PAD_BGR)
    out_xyz = cv2.warpAffine(xyz, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=(0, 0, 0))
    return out_bgr, out_xyz, transform_boxes(boxes, scale, shift, out_wh)


def transform_boxes(boxes: np.ndarray, scale: float, shift: tuple[float, float],
                    out_wh: tuple[int, int]) -> np.ndarray:
    """Boxes under ``p' = scale * p + shift``, clipped to the canvas, small remnants of cut boxes dropped."""
    if not len(boxes):
        return boxes.reshape(0, 5)
    b = boxes.astype(np.float64).copy()
    b[:, [1, 3]] = b[:, [1, 3]] * scale + shift[0]
    b[:, [2, 4]] = b[:, [2, 4]] * scale + shift[1]
    area = (b[:, 3] - b[:, 1]) * (b[:, 4] - b[:, 2])
    before = b[:, 1:].copy()
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, out_wh[0])
    b[:, [2, 4]] = b[:, [2, 4]].clip(0, out_wh[1])
    bw, bh = b[:, 3] - b[:, 1], b[:, 4] - b[:, 2]
    cut = (b[:, 1:] != before).any(1)
    remnant = (bw >= MIN_BOX_PX) & (bh >= MIN_BOX_PX) & (bw * bh >= MIN_BOX_AREA_KEPT * np.maximum(area, 1e-12))
    # a small box left whole is kept (a far-away UAV is a target, not background); only remnants of cut ones go
    keep = (bw > 0) & (bh > 0) & (remnant | ~cut)
    return b[keep]


def letterbox_params(src_wh: tuple[int, int], out_wh: tuple[int, int]) -> tuple[float, tuple[float, float]]:
    """Scale and shift that fit an image into ``out_wh`` keeping its aspect ratio, centred."""
    s = min(out_wh[0] / src_wh[0], out_wh[1] / src_wh[1])
    return s, ((out_wh[0] - s * src_wh[0]) / 2, (out_wh[1] - s * src_wh[1]) / 2)


def random_affine(src_wh: tuple[int, int], out_wh: tuple[int, int], rng: np.random.Generator, scale: float,
                  translate: float) -> tuple[float, tuple[float, float]]:
    """The letterbox, zoomed by a factor in [1 - scale, 1 + scale] and shifted by up to ``translate`` x size."""
    s, (dx, dy) = letterbox_params(src_wh, out_wh)
    z = rng.uniform(1 - scale, 1 + scale) if scale else 1.0
    cx, cy = out_wh[0] / 2, out_wh[1] / 2
    # zoom about the canvas centre, then shift
    dx = cx + (dx - cx) * z + (rng.uniform(-translate, translate) * out_wh[0] if translate else 0.0)
    dy = cy + (dy - cy) * z + (rng.uniform(-translate, translate) * out_wh[1] if translate else 0.0)
    return s * z, (dx, dy)


def mosaic(samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]], out_wh: tuple[int, int],
           rng: np.random.Generator, range_zoom_xyz: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Four (bgr, xyz, boxes) samples letterboxed into the quadrants around a random centre.

    With ``range_zoom_xyz`` each quadrant's XYZ is :func:`range_zoom` ed by its scale against the whole
    canvas's letterbox (a quadrant shows its scene smaller: farther away).
    """
    w, h = out_wh
    cx = int(rng.uniform(0.25, 0.75) * w)
    cy = int(rng.uniform(0.25, 0.75) * h)
    bgr = np.full((h, w, 3), PAD_BGR[0], np.uint8)
    xyz = np.zeros((h, w, 3), samples[0][1].dtype)
    all_boxes = []
    cells = [(0, 0, cx, cy), (cx, 0, w, cy), (0, cy, cx, h), (cx, cy, w, h)]
    for (sb, sx, boxes), (x0, y0, x1, y1) in zip(samples, cells, strict=True):
        cw, ch = x1 - x0, y1 - y0
        if cw < 1 or ch < 1:
            continue
        s, (dx, dy) = letterbox_params((sb.shape[1], sb.shape[0]), (cw, ch))
        qb, qx, qboxes = affine(sb, sx, boxes, s, (dx, dy), (cw, ch))
        if range_zoom_xyz:
            qx = range_zoom(qx, s / letterbox_params((sb.shape[1], sb.shape[0]), out_wh)[0])
        bgr[y0:y1, x0:x1] = qb
        xyz[y0:y1, x0:x1] = qx
        qboxes = qboxes.copy()
        qboxes[:, [1, 3]] += x0
        qboxes[:, [2, 4]] += y0
        all_boxes.append(qboxes)
    return bgr, xyz, np.concatenate(all_boxes) if all_boxes else np.zeros((0, 5))
