"""The paper's Table I on this machine: pc_pre time per up-sampling method (``fusion bench preprocess``).

Input: k consecutive Mid-40 scans (1,000 points each at 100 Hz) of the
synthetic world seen from a moving detector, its pose trajectory at 100 Hz,
and the default rig's 672x376 camera. Every method is timed on the same
input, repeatedly, in one process: the up-sampling alone, and the whole
pc_pre (accumulation + projection + up-sampling). Ratios are against
``original`` in the same run; deviations are against ``original``'s image.

The library's three methods are compiled loops, so their ratios are the
algorithms' own. To show what the tool adds, the table also times numpy
implementations of ``original`` (the gather vectorised per row band) and of
``reordered`` (a scatter with ``np.bincount``): what the methods cost
written with numpy alone.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import TypeVar

import numpy as np

from fusion_data.bench import BenchReport
from fusion_data.preprocess.accumulate import Scan, accumulate, select_scans
from fusion_data.preprocess.camera import CameraModel
from fusion_data.preprocess.pipeline import FramePreprocessor
from fusion_data.preprocess.trajectory import PoseTrajectory
from fusion_data.preprocess.upsample import Method, UpsampleParams, point_weights, upsample
from fusion_data.rig import Rig, load_rig

#: The paper's Table I (Jetson Xavier NX, k = 40, l = 5), pc_pre in ms.
PAPER_MS = {"original": 647.42, "reordered": 83.35, "discretized 0.1": 65.98}
T = TypeVar("T")
#: An up-sampled XYZ image and its valid mask.
Image = tuple[np.ndarray, np.ndarray]
#: A pixel box x0, y0, x1, y1 (x1, y1 exclusive).
Box4 = tuple[int, int, int, int]
CASES: tuple[tuple[Method, float], ...] = (("original", 0.1), ("reordered", 0.1), ("discretized", 0.1),
                                           ("discretized", 0.2), ("discretized", 1.0))


@dataclass
class Row:
    """One method's measurements (milliseconds; deviation as a fraction)."""

    name: str
    upsample_ms: float
    upsample_iqr_ms: float
    pc_pre_ms: float
    pc_pre_iqr_ms: float
    ratio: float  # original's pc_pre / this pc_pre (both compiled)
    mean_deviation: float  # mean over original's valid pixels of |D - D_original| / |D_original|
    max_relative: float  # largest per-channel relative difference on common valid pixels
    same_mask: bool
    valid_pixels: int
    paper_ms: float | None
    ratio_numpy: float = 0.0  # the numpy original's pc_pre / this pc_pre


def synthetic_input(k: int = 40, seed: int = 0, rig: Rig | None = None) -> tuple[list[Scan], PoseTrajectory, int, Rig]:
    """k scans of the synthetic world from a detector flying a line, its trajectory, the frame time.

    The scans are the rig's LiDAR's (any kind, :func:`fusion_data.synth.lidar.sim_lidar`), one scan
    period apart from 1 s on; the frame time is half a period after the last scan's stamp.
    """
    from fusion_data.synth.lidar import sim_lidar
    from fusion_data.synth.scene import Scene
    from fusion_data.synth.world import build_world

    rig = rig or load_rig("bit-mid40-zed2")
    world = build_world("GL", "line", seed, "field")
    scene = Scene(world)
    T_body_lidar = rig.extrinsics.T_body_lidar.matrix()
    lidar = sim_lidar(scene, world.detector, T_body_lidar, rig.lidar, np.random.default_rng(seed))
    period = rig.lidar.scan_period_s
    n = lidar.points_per_scan
    t0 = 1.0
    scans = []
    for j in range(k):
        pts = lidar.measure(t0 + j * period, n)
        scans.append(Scan(pts.xyz, round((t0 + j * period) * 1e9), pts.offset_ns.astype(np.int64)))
    t_pose = np.arange(0.0, t0 + k * period + 0.2, 0.01)
    trajectory = PoseTrajectory((t_pose * 1e9).round().astype(np.int64), world.detector.matrix(t_pose))
    t_frame = scans[-1].stamp_ns + int(period * 1e9 / 2)
    return scans, trajectory, t_frame, rig


def _time(fn: Callable[[], T], repeats: int) -> tuple[float, float, T]:
    """Median and inter-quartile range (ms) of ``repeats`` calls, after one warm-up call."""
    result = fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    q1, _, q3 = statistics.quantiles(times, n=4) if len(times) > 1 else (times[0], 0, times[0])
    return statistics.median(times), q3 - q1, result


def _prepare(uv: np.ndarray, xyz: np.ndarray, width: int, height: int,
             p: UpsampleParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, Box4]:
    """The numpy baselines' common start: points in the image, weights, window centres, pixel box."""
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < height - 0.5)
    uv, xyz = uv[inside], xyz[inside]
    a, b = point_weights(xyz, p.kr_mode, p.sign)
    col = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    row = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    h = p.kernel // 2
    box = (max(int(col.min()) - h, 0), max(int(row.min()) - h, 0), min(int(col.max()) + h + 1, width),
           min(int(row.max()) + h + 1, height))
    return uv, a, b, col, row, box


def _finish(acc: np.ndarray, box: Box4, width: int, height: int) -> Image:
    x0, y0, x1, y1 = box
    out = np.zeros((height, width, 3), np.float32)
    valid = np.zeros((height, width), bool)
    ok = acc[..., 3] > 0
    sub = np.zeros((*acc.shape[:2], 3))
    sub[ok] = acc[ok, :3] / acc[ok, 3:]
    out[y0:y1, x0:x1], valid[y0:y1, x0:x1] = sub, ok
    return out, valid


def numpy_original(uv: np.ndarray, xyz: np.ndarray, width: int, height: int, p: UpsampleParams) -> Image:
    """The authors' pixel-centric gather in numpy, vectorised per row band (a baseline for the table)."""
    uv, a, b, col, row, box = _prepare(uv, xyz, width, height, p)
    x0, y0, x1, y1 = box
    h = p.kernel // 2
    order = np.argsort(row, kind="stable")
    uv, a, b, col, row = uv[order], a[order], b[order], col[order], row[order]
    xs = np.arange(x0, x1)[:, None]
    acc = np.zeros((y1 - y0, x1 - x0, 6))
    for y in range(y0, y1):
        lo, hi = np.searchsorted(row, [y - h, y + h + 1])
        if lo == hi:
            continue
        dist = np.hypot(xs - uv[lo:hi, 0], y - uv[lo:hi, 1])
        kd = np.where(np.abs(col[lo:hi] - xs) <= h, 1.0 / np.maximum(dist, p.kd_cap), 0.0)
        acc[y - y0, :, :3] = kd @ a[lo:hi]
        acc[y - y0, :, 3:] = kd @ b[lo:hi]
    return _finish(acc, box, width, height)


def numpy_reordered(uv: np.ndarray, xyz: np.ndarray, width: int, height: int, p: UpsampleParams) -> Image:
    """The point-centric scatter in numpy with ``np.bincount`` (a baseline for the table)."""
    uv, a, b, col, row, box = _prepare(uv, xyz, width, height, p)
    x0, y0, x1, y1 = box
    h = p.kernel // 2
    d = np.arange(-h, h + 1)
    px = (col[:, None, None] + d[None, None, :]).repeat(len(d), axis=1).reshape(len(uv), -1)
    py = (row[:, None, None] + d[None, :, None]).repeat(len(d), axis=2).reshape(len(uv), -1)
    ok = (px >= x0) & (px < x1) & (py >= y0) & (py < y1)
    kd = np.where(ok, 1.0 / np.maximum(np.hypot(px - uv[:, :1], py - uv[:, 1:]), p.kd_cap), 0.0)
    flat = (np.clip(py, y0, y1 - 1) - y0) * (x1 - x0) + np.clip(px, x0, x1 - 1) - x0
    n = (y1 - y0) * (x1 - x0)
    acc = np.stack([np.bincount(flat.ravel(), (kd * w[:, c : c + 1]).ravel(), n)
                    for w in (a, b) for c in range(3)], axis=1).reshape(y1 - y0, x1 - x0, 6)
    return _finish(acc, box, width, height)


def run_table1(repeats: int = 20, k: int = 40, kernel: int = 5, seed: int = 0) -> list[Row]:
    """Time every method on the same synthetic frame: :data:`CASES`, then the numpy baselines."""
    scans, trajectory, t_frame, rig = synthetic_input(k, seed)
    camera = CameraModel.from_rig(rig.camera)
    T_cam_lidar = rig.extrinsics.T_cam_lidar.matrix()
    T_body_lidar = rig.extrinsics.T_body_lidar.matrix()
    stamps = np.array([s.stamp_ns for s in scans], np.int64)
    W, H = camera.width, camera.height

    def front() -> tuple[np.ndarray, np.ndarray]:
        """Accumulation and projection: the part of pc_pre every method shares."""
        chosen = [scans[i] for i in select_scans(stamps, t_frame, k)]
        cloud = accumulate(chosen, trajectory, T_body_lidar)
        return camera.project(cloud.points, T_cam_lidar).uv, cloud.points

    uv, xyz = front()
    def whole(fn: Callable[..., Image], params: UpsampleParams) -> Image:
        return fn(*front(), W, H, params)

    cases: list[tuple[str, Method, float, Callable[..., Image]]] = [
        (f"discretized {g:g}" if m == "discretized" else m, m, g, upsample) for m, g in CASES]
    cases += [("original (numpy, row bands)", "original", 0.1, numpy_original),
              ("reordered (numpy, bincount)", "reordered", 0.1, numpy_reordered)]
    rows, reference = [], None
    for name, method, gamma, fn in cases:
        params = UpsampleParams(method=method, kernel=kernel, gamma=gamma)
        runs = repeats if fn is upsample else max(3, repeats // 5)  # the numpy baselines are slow
        up_ms, up_iqr, (img, valid) = _time(partial(fn, uv, xyz, W, H, params), runs)
        pc_ms, pc_iqr, _ = _time(partial(whole, fn, params), runs)
        if reference is None:
            reference = (img, valid, pc_ms)
        ref_img, ref_valid, ref_ms = reference
        both = valid & ref_valid
        norm = np.linalg.norm(ref_img[ref_valid], axis=1)
        dev = np.linalg.norm(img[ref_valid] - ref_img[ref_valid], axis=1) / np.maximum(norm, 1e-9)
        rel = np.abs(img[both] - ref_img[both]) / np.maximum(np.abs(ref_img[both]), 1e-6)
        rows.append(Row(name, up_ms, up_iqr, pc_ms, pc_iqr, ref_ms / pc_ms, float(dev.mean()),
                        float(rel.max()) if rel.size else 0.0, bool(np.array_equal(valid, ref_valid)),
                        int(valid.sum()), PAPER_MS.get(name)))
    numpy_ms = next(r.pc_pre_ms for r in rows if r.name.startswith("original (numpy"))
    for r in rows:
        r.ratio_numpy = numpy_ms / r.pc_pre_ms
    return rows


def peak_memory_mb(k: int = 40, seed: int = 0, gamma: float = 0.1) -> float:
    """Peak memory (MB, as numpy reports it to tracemalloc) of one pc_pre at ``gamma`` beyond its input."""
    import tracemalloc

    scans, trajectory, t_frame, rig = synthetic_input(k, seed)
    pre = FramePreprocessor(CameraModel.from_rig(rig.camera), rig.extrinsics.T_cam_lidar.matrix(),
                            rig.extrinsics.T_body_lidar.matrix(), k, UpsampleParams(method="discretized", gamma=gamma))
    pre(scans, trajectory, t_frame)  # compile / load the kernels first
    tracemalloc.start()
    pre(scans, trajectory, t_frame)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 1e6


def format_table(rows: list[Row]) -> str:
    """Markdown table of :func:`run_table1`'s rows."""
    lines = [
        ("| method | up-sampling ms (IQR) | pc_pre ms (IQR) | x original | x original (numpy) | mean deviation "
         "| same mask | paper pc_pre ms (Jetson NX) |"),
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper = f"{r.paper_ms:.2f}" if r.paper_ms is not None else "-"
        lines.append(
            f"| {r.name} | {r.upsample_ms:.2f} ({r.upsample_iqr_ms:.2f}) | {r.pc_pre_ms:.2f} ({r.pc_pre_iqr_ms:.2f}) "
            f"| {r.ratio:.1f} | {r.ratio_numpy:.1f} | {100 * r.mean_deviation:.2f} % "
            f"| {'yes' if r.same_mask else 'no'} | {paper} |"
        )
    return "\n".join(lines)


def table1_report(repeats: int = 20, k: int = 40, kernel: int = 5, seed: int = 0) -> BenchReport:
    """``fusion bench preprocess``: Table I on this machine, with the peak memory of one pc_pre.

    OpenCV is held to one thread here; numpy's BLAS and numba need
    :func:`fusion_data.bench.single_thread` before they are imported.
    """
    import cv2

    cv2.setNumThreads(1)
    rows = run_table1(repeats=repeats, k=k, kernel=kernel, seed=seed)
    peak = peak_memory_mb(k, seed)
    meta = {"k": k, "kernel": kernel, "repeats": repeats, "seed": seed,
            "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "threads": 1,
            "peak_memory_mb": peak}
    return BenchReport(meta, rows, [
        f"pc_pre, k = {k} scans, l = {kernel}, 672x376, synthetic Mid-40 frame; {repeats} runs per method, "
        "median (IQR), one thread",
        format_table(rows),
        f"peak memory of one pc_pre (discretized 0.1): {peak:.1f} MB"])
