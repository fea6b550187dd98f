"""Up-sampling projected LiDAR points to a dense XYZ image (the paper's eq. 4-5).

D = sum_i M_i / sum_i N_i, with M_{i,q} = K_d(|q - p_i|) K_r(P_i) P_i and
N_{i,q} = K_d(|q - p_i|) K_r(P_i) over the window of point i: the l x l pixel
centres nearest its image position p_i (the centre pixel is the one p_i falls
in). K_d = 1 / max(|q - p_i|, kd_cap) (capped, so a point on a pixel centre
does not get infinite weight); K_r = (d / d_max)^(-1/2), with d = |P_c| per
channel ``paper`` mode, as the authors' code does, or d = |P| for all
channels (``range`` mode); d_max is the frame's maximum. Pixels no window
reaches are invalid (and 0).

Three implementations with one contract (H x W x 3 float32 XYZ in metres,
H x W valid mask):

- ``original``: the authors' pixel-centric gather: points sorted by row; each
  pixel scans every point of its row band and keeps those whose window
  covers it. O(pixels x band).
- ``reordered``: point-centric scatter, exact weights (the paper's
  "smooth"): each point adds to its own l x l pixels. O(points x l^2).
- ``discretized``: the scatter with point positions rounded to ``gamma``
  pixels (0.1, 0.2, 1), so every K_d comes from a precomputed table.

All three are compiled loops (numba) with float64 accumulators, so the speed
ratios measure the algorithms, not the tools; ``original`` and ``reordered``
agree to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fusion_data.compiled import kernel
from fusion_data.upsampling import METHODS, Method

#: K_r treats distances below this (metres) as this, so a coordinate of exactly 0 has a finite weight.
KR_FLOOR_M = 1e-3


@dataclass(frozen=True)
class UpsampleParams:
    """How to up-sample (see the module docstring and the README's table).

    Attributes:
        method: ``original``, ``reordered`` or ``discretized``.
        kernel: l, the odd window size in pixels (the paper's Table I uses 5,
            its Fig. 3 uses 3; the authors' code's open window |du|, |dv| < 5
            is close to l = 9).
        gamma: position resolution of ``discretized`` in pixels; 1/gamma must
            be a whole number (0.1, 0.2, 0.25, 0.5, 1 ...).
        kd_cap: smallest distance (pixels) in K_d = 1/d.
        kr_mode: ``paper`` (per coordinate) or ``range``.
        sign: ``signed`` keeps the coordinates' signs; ``abs`` reproduces the
            authors' code, which averages |x|, |y|, |z|.
    """

    method: Method = "reordered"
    kernel: int = 5
    gamma: float = 0.1
    kd_cap: float = 0.05
    kr_mode: Literal["paper", "range"] = "paper"
    sign: Literal["signed", "abs"] = "signed"

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown up-sampling method {self.method!r} (known: {', '.join(METHODS)})")
        if self.kernel < 1 or self.kernel % 2 == 0:
            raise ValueError(f"kernel must be an odd number of pixels, got {self.kernel}")
        steps = 1.0 / self.gamma if self.gamma > 0 else 0.0
        if self.gamma <= 0 or abs(steps - round(steps)) > 1e-9:
            raise ValueError(f"gamma must be 1/n pixels for a whole n (0.1, 0.2, 1, ...), got {self.gamma}")
        if self.kd_cap <= 0:
            raise ValueError(f"kd_cap must be positive, got {self.kd_cap}")
        if self.kr_mode not in ("paper", "range"):
            raise ValueError(f"unknown kr_mode {self.kr_mode!r} (paper, range)")
        if self.sign not in ("signed", "abs"):
            raise ValueError(f"unknown sign mode {self.sign!r} (signed, abs)")


def point_weights(xyz: np.ndarray, kr_mode: str = "paper", sign: str = "signed") -> tuple[np.ndarray, np.ndarray]:
    """K_r P_i (N, 3) and K_r (N, 3) of points (all taken as in the image), float64."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 3)
    weighted, kr = np.empty_like(xyz), np.empty_like(xyz)
    _weights(xyz, np.ones(len(xyz), np.bool_), kr_mode == "paper", sign == "abs", weighted, kr)
    return weighted, kr


def upsample(uv: np.ndarray, xyz: np.ndarray, width: int, height: int,
             params: UpsampleParams = UpsampleParams()) -> tuple[np.ndarray, np.ndarray]:
    """Dense XYZ image (H, W, 3) float32 and valid mask (H, W) from points at pixel positions ``uv``.

    Args:
        uv: (N, 2) image positions (pixel centres at integers); points outside
            the image (-0.5 .. size - 0.5) and non-finite points are ignored.
        xyz: (N, 3) the points' coordinates (metres, LiDAR frame).
        width, height: image size.
        params: method and options.
    """
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
    xyz = np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 3)
    keep = np.empty(len(uv), np.bool_)
    half = params.kernel // 2
    # the pixels any window can reach: the accumulators cover only that box (a LiDAR's view is a
    # small part of the image), which keeps them in cache
    # (rounding to gamma can move a discretized window's centre by one pixel: one pixel of margin)
    x0, y0, x1, y1 = _inside(uv, xyz, width, height, half + (params.method == "discretized"), keep)
    out = np.zeros((height, width, 3), np.float32)
    valid = np.zeros((height, width), np.bool_)
    if x1 <= x0:
        return out, valid
    weighted, kr = np.empty_like(xyz), np.empty_like(xyz)
    _weights(xyz, keep, params.kr_mode == "paper", params.sign == "abs", weighted, kr)
    # per pixel of the box: sums of K_d K_r P (channels 0-2) and of K_d K_r (channels 3-5), side by side
    acc = np.zeros((y1 - y0, x1 - x0, 6))
    if params.method == "original":
        idx = np.nonzero(keep)[0]
        col = np.floor(uv[idx, 0] + 0.5).astype(np.int64)
        row = np.floor(uv[idx, 1] + 0.5).astype(np.int64)
        order = np.argsort(row, kind="stable")
        idx = idx[order]
        _gather(uv[idx], row[order], col[order], weighted[idx], kr[idx], half, params.kd_cap, x0, y0, acc)
    elif params.method == "reordered":
        _scatter(uv, keep, weighted, kr, half, params.kd_cap, x0, y0, acc)
    else:
        n = round(1.0 / params.gamma)
        _scatter_table(uv, keep, weighted, kr, half, n, kd_table(half, n, params.kd_cap), x0, y0, acc)
    _divide(acc, out[y0:y1, x0:x1], valid[y0:y1, x0:x1])
    return out, valid


@kernel(nogil=True)
def _inside(uv, xyz, width, height, half, keep):
    """Mark points that lie in the image with finite coordinates; return the pixel box
    (x0, y0, x1, y1, end exclusive) their windows reach, empty (0, 0, 0, 0) for none."""
    x0, y0, x1, y1 = width, height, 0, 0
    for i in range(uv.shape[0]):
        u, v = uv[i, 0], uv[i, 1]
        ok = (-0.5 <= u < width - 0.5 and -0.5 <= v < height - 0.5 and math.isfinite(xyz[i, 0])
              and math.isfinite(xyz[i, 1]) and math.isfinite(xyz[i, 2]))
        keep[i] = ok
        if ok:
            cu, cv = math.floor(u + 0.5), math.floor(v + 0.5)
            x0, x1 = min(x0, cu - half), max(x1, cu + half + 1)
            y0, y1 = min(y0, cv - half), max(y1, cv + half + 1)
    if x1 <= x0:
        return 0, 0, 0, 0
    return max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)


@kernel(nogil=True)
def _weights(xyz, keep, per_coordinate, absolute, weighted, kr):
    """K_r = (d / d_max)^(-1/2) (d_max over the kept points, d floored at KR_FLOOR_M) and K_r P_i,
    with P_i signed or |.|; the kernels add K_d times these."""
    n = xyz.shape[0]
    d_max = np.full(3, KR_FLOOR_M)
    for i in range(n):
        if not keep[i]:
            continue
        if per_coordinate:
            for c in range(3):
                d_max[c] = max(d_max[c], abs(xyz[i, c]))
        else:
            r = math.sqrt(xyz[i, 0] ** 2 + xyz[i, 1] ** 2 + xyz[i, 2] ** 2)
            for c in range(3):
                d_max[c] = max(d_max[c], r)
    for i in range(n):
        r = math.sqrt(xyz[i, 0] ** 2 + xyz[i, 1] ** 2 + xyz[i, 2] ** 2)
        for c in range(3):
            p = xyz[i, c]
            d = abs(p) if per_coordinate else r
            kr[i, c] = math.sqrt(d_max[c] / max(d, KR_FLOOR_M))
            weighted[i, c] = kr[i, c] * (abs(p) if absolute else p)


def kd_table(half: int, steps: int, cap: float) -> np.ndarray:
    """K_d for every sub-pixel offset and window pixel: (steps, steps, 2h+1, 2h+1), indexed [jy, jx, dy, dx].

    Offset index j stands for the position (j - steps // 2) / steps pixels from the window's centre pixel.
    """
    f = (np.arange(steps) - steps // 2) / steps
    d = np.arange(-half, half + 1, dtype=np.float64)
    dist = np.hypot(d[None, None, :, None] - f[:, None, None, None], d[None, None, None, :] - f[None, :, None, None])
    return 1.0 / np.maximum(dist, cap)


@kernel(nogil=True, inline="always")
def _add(cell, kd, a, b, i):
    """One point's share in one pixel: K_d K_r P into channels 0-2, K_d K_r into 3-5."""
    cell[0] += kd * a[i, 0]
    cell[1] += kd * a[i, 1]
    cell[2] += kd * a[i, 2]
    cell[3] += kd * b[i, 0]
    cell[4] += kd * b[i, 1]
    cell[5] += kd * b[i, 2]


@kernel(nogil=True)
def _scatter(uv, keep, a, b, half, cap, x0, y0, acc):
    """Point-centric: each point adds to the pixels of its window (acc covers pixels from x0, y0)."""
    height, width = acc.shape[0], acc.shape[1]
    for i in range(uv.shape[0]):
        if not keep[i]:
            continue
        u, v = uv[i, 0] - x0, uv[i, 1] - y0
        cu, cv = math.floor(u + 0.5), math.floor(v + 0.5)
        for y in range(max(cv - half, 0), min(cv + half + 1, height)):
            row = acc[y]
            dy2 = (y - v) * (y - v)
            for x in range(max(cu - half, 0), min(cu + half + 1, width)):
                _add(row[x], 1.0 / max(math.sqrt((x - u) * (x - u) + dy2), cap), a, b, i)


@kernel(nogil=True)
def _scatter_table(uv, keep, a, b, half, steps, table, x0, y0, acc):
    """The scatter with positions rounded to 1/steps pixel and K_d read from ``table``."""
    height, width = acc.shape[0], acc.shape[1]
    mid = steps // 2
    for i in range(uv.shape[0]):
        if not keep[i]:
            continue
        # position in whole steps of 1/steps pixel, its window centre and sub-pixel offset index
        au = math.floor((uv[i, 0] - x0) * steps + 0.5)
        av = math.floor((uv[i, 1] - y0) * steps + 0.5)
        cu = (2 * au + steps) // (2 * steps)
        cv = (2 * av + steps) // (2 * steps)
        weights = table[av - cv * steps + mid, au - cu * steps + mid]
        for y in range(max(cv - half, 0), min(cv + half + 1, height)):
            row = acc[y]
            wrow = weights[y - cv + half]
            for x in range(max(cu - half, 0), min(cu + half + 1, width)):
                _add(row[x], wrow[x - cu + half], a, b, i)


@kernel(nogil=True)
def _gather(uv, row, col, a, b, half, cap, x0, y0, acc):
    """Pixel-centric: each pixel scans the points of its row band (points sorted by window row)."""
    height, width = acc.shape[0], acc.shape[1]
    n = row.shape[0]
    start = 0
    for yy in range(height):
        y = yy + y0
        while start < n and row[start] < y - half:
            start += 1
        stop = start
        while stop < n and row[stop] <= y + half:
            stop += 1
        for xx in range(width):
            x = xx + x0
            cell = acc[yy, xx]
            for i in range(start, stop):
                if abs(col[i] - x) > half:
                    continue
                _add(cell, 1.0 / max(math.sqrt((x - uv[i, 0]) ** 2 + (y - uv[i, 1]) ** 2), cap), a, b, i)


@kernel(nogil=True)
def _divide(acc, out, valid):
    """D = sum M / sum N where any window reached the pixel; 0 and invalid elsewhere."""
    for y in range(acc.shape[0]):
        for x in range(acc.shape[1]):
            ok = acc[y, x, 3] > 0.0
            valid[y, x] = ok
            for c in range(3):
                out[y, x, c] = acc[y, x, c] / acc[y, x, 3 + c] if ok else 0.0
