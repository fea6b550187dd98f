"""The simulated LiDAR of every kind (fusion_data.synth.lidar) and its recordings.

One preset per kind: the Mid-40's rosette (circular), the Avia's Lissajous
rectangle, the Mid-360's turning head and a VLP-32C's rings. Each scan's
beams lie in the sensor's field of view and cover it, at the configured rate
and points per scan, with per-point times; a spinning sensor's recording is a
velodyne_pointcloud PointCloud2 that the project's decoder reads.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from fusion_data.config import dump_yaml, load_model
from fusion_data.dataset.sidecar import load_truth
from fusion_data.ingest.decode import decode_cloud, read_pointcloud2
from fusion_data.ingest.recording import Recording
from fusion_data.lidar_models import Lidar
from fusion_data.rig import load_rig
from fusion_data.synth.config import SynthConfig
from fusion_data.synth.lidar import Avia, Mid40, Mid360, SimLidar, Spinning, sim_lidar
from fusion_data.synth.recorder import synthesize
from fusion_data.synth.scene import Scene
from fusion_data.synth.world import World, build_world

RIG = load_rig("bit-mid40-zed2")
KINDS = {"livox-mid40": Mid40, "livox-avia": Avia, "livox-mid360": Mid360, "velodyne-vlp32c": Spinning}
#: points are float32: their directions are good to about 1e-5 degrees
EPS_DEG = 1e-4


@pytest.fixture(scope="module")
def world() -> tuple[World, Scene]:
    w = build_world("GL", "hover", 0, "field")
    return w, Scene(w)


def _sensor(world: tuple[World, Scene], name: str, seed: int = 0) -> SimLidar:
    w, scene = world
    return sim_lidar(scene, w.detector, RIG.extrinsics.T_body_lidar.matrix(), Lidar.model_validate(name),
                     np.random.default_rng(seed))


def _angles(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth (from +x towards +y) and elevation of directions (N, 3), degrees."""
    d = np.asarray(d, np.float64)
    return np.degrees(np.arctan2(d[:, 1], d[:, 0])), np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))


def _widened(lidar: Lidar, eps: float) -> Lidar:
    """The same sensor with its field of view ``eps`` degrees wider on every side."""
    if lidar.kind == "circular":
        return lidar.model_copy(update={"fov_deg": (lidar.fov_deg or 0) + 2 * eps})
    if lidar.kind == "rectangular":
        return lidar.model_copy(update={"horizontal_fov_deg": (lidar.horizontal_fov_deg or 0) + 2 * eps,
                                        "vertical_fov_deg": (lidar.vertical_fov_deg or 0) + 2 * eps})
    lo, hi = lidar.vertical_range_deg or (0.0, 0.0)
    return lidar.model_copy(update={"vertical_range_deg": [lo - eps, hi + eps]})


@pytest.mark.parametrize("name", KINDS)
def test_sensor_of_each_kind_and_its_points_per_scan(world, name: str) -> None:
    s = _sensor(world, name)
    assert type(s) is KINDS[name]
    lidar = s.lidar
    # presets hold whole scans: points per scan is points per second over the scan rate, exactly
    assert s.points_per_scan == lidar.points_per_second / lidar.scan_rate_hz
    assert s.points_per_scan * lidar.scan_rate_hz == lidar.points_per_second
    if lidar.kind == "spinning":
        assert s.points_per_scan % (lidar.beams or 0) == 0  # whole azimuth steps
    scan = s.measure(1.0, s.points_per_scan)
    assert len(scan.xyz) == len(scan.offset_ns) == len(scan.line) == len(scan.shape) == s.points_per_scan


@pytest.mark.parametrize("name", KINDS)
def test_points_lie_in_the_field_of_view(world, name: str) -> None:
    """Every beam and every returned point (nonzero, at least the blind zone away) is in ``lidar.in_view``."""
    s = _sensor(world, name)
    lidar = s.lidar
    n = s.points_per_scan
    _, directions, _ = s.fire(1.0, n)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-12)
    assert _widened(lidar, 1e-9).in_view(directions).all()
    scan = s.measure(1.0, n)
    hit = np.any(scan.xyz != 0, axis=1)
    assert hit.mean() > 0.2, f"{name}: only {hit.mean():.0%} of the beams returned"
    assert (scan.shape[hit] >= 0).all() and (scan.shape[~hit] == -1).all()
    assert (scan.reflectivity[hit] >= 1).all() and (scan.reflectivity[~hit] == 0).all()
    pts = scan.xyz[hit].astype(np.float64)
    assert (np.linalg.norm(pts, axis=1) >= 1.0 - 1e-6).all()  # the blind zone
    assert _widened(lidar, EPS_DEG).in_view(pts).all()
    # each point lies along its own beam
    along = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    np.testing.assert_allclose(along, directions[hit], atol=1e-6)


def _coverage_circular(d: np.ndarray, fov: float, cell: float) -> float:
    """Share of the cone's cells (cell x cell degrees, in the angle-from-axis plane) some beam falls in."""
    theta = np.degrees(np.arccos(np.clip(d[:, 0], -1, 1)))
    phi = np.arctan2(d[:, 2], d[:, 1])
    xy = np.stack([theta * np.cos(phi), theta * np.sin(phi)], axis=1)
    g = np.arange(-fov / 2, fov / 2, cell) + cell / 2
    cx, cy = np.meshgrid(g, g, indexing="ij")
    inside = np.hypot(cx, cy) <= fov / 2 - cell
    idx = np.floor((xy + fov / 2) / cell).astype(int).clip(0, len(g) - 1)
    hit = np.zeros_like(inside)
    hit[idx[:, 0], idx[:, 1]] = True
    return float((hit & inside).sum() / inside.sum())


@pytest.mark.parametrize("name", KINDS)
def test_the_pattern_covers_the_field_of_view(world, name: str) -> None:
    """0.1 s of beams (one scan at 10 Hz, ten Mid-40 scans) reach the edges and fill the field of view."""
    s = _sensor(world, name)
    lidar = s.lidar
    n = round(0.1 * lidar.points_per_second)
    _, d, line = s.fire(1.0, n)
    az, el = _angles(d)
    if lidar.kind == "circular":
        angle = np.degrees(np.arccos(np.clip(d[:, 0], -1, 1)))
        assert angle.max() > 0.995 * (lidar.fov_deg or 0) / 2 and angle.min() < 0.5
        assert _coverage_circular(d, lidar.fov_deg or 0, 3.0) > 0.95
    elif lidar.kind == "rectangular":
        h, v = (lidar.horizontal_fov_deg or 0) / 2, (lidar.vertical_fov_deg or 0) / 2
        assert np.abs(az).max() > 0.995 * h and np.abs(el).max() > 0.995 * v
        counts, _, _ = np.histogram2d(az, el, bins=[round(h), round(v)], range=[[-h, h], [-v, v]])  # 2-degree cells
        assert (counts > 0).all(), f"{(counts == 0).sum()} empty cells"
    else:
        lo, hi = lidar.vertical_range_deg or (0.0, 0.0)
        assert el.min() < lo + 0.005 * (hi - lo) and el.max() > hi - 0.005 * (hi - lo)
        if lidar.kind == "spinning":  # every ring at every 5 degrees of azimuth
            counts, _, _ = np.histogram2d(az, line, bins=[72, lidar.beams or 0],
                                          range=[[-180, 180], [-0.5, (lidar.beams or 0) - 0.5]])
        else:  # 10 x 5 degree cells
            counts, _, _ = np.histogram2d(az, el, bins=[36, 12], range=[[-180, 180], [lo, hi]])
        assert (counts > 0).all(), f"{(counts == 0).sum()} empty cells"
    if lidar.kind != "spinning":  # the Livox patterns never repeat: the next 0.1 s falls elsewhere
        _, d2, _ = s.fire(1.1, n)
        assert np.abs(d2 - d).max() > 0.01


@pytest.mark.parametrize("name", KINDS)
def test_per_point_times(world, name: str) -> None:
    """Offsets grow within a scan at the configured rate; consecutive calls continue one pattern."""
    s = _sensor(world, name)
    lidar = s.lidar
    n = s.points_per_scan
    scan = s.measure(2.0, n)
    off = scan.offset_ns.astype(np.int64)
    assert off[0] == 0 and (np.diff(off) >= 0).all()
    period_ns = 1e9 / lidar.scan_rate_hz
    if lidar.kind == "spinning":
        beams = lidar.beams or 0
        steps = off.reshape(-1, beams)
        assert (steps == steps[:, :1]).all()  # the beams of a step fire together
        step_ns = np.diff(steps[:, 0])
        assert (step_ns > 0).all() and np.abs(step_ns - beams * 1e9 / lidar.points_per_second).max() <= 1
        assert period_ns - 2 * step_ns[0] < off[-1] < period_ns  # about one scan period
    else:
        assert np.abs(np.diff(off) - 1e9 / lidar.points_per_second).max() <= 1  # 1 / points_per_second apart
        assert period_ns - 2e9 / lidar.points_per_second < off[-1] < period_ns
    # two scans in one call are the same beams as two calls
    offset_two, d_two, line_two = s.fire(2.0, 2 * n)
    _, d_next, line_next = s.fire(2.0 + offset_two[n], n)
    np.testing.assert_allclose(d_two[n:], d_next, atol=1e-9)
    np.testing.assert_array_equal(line_two[n:], line_next)


def test_spinning_rings(world) -> None:
    """``beams`` rings, 0 the lowest, evenly spread over the vertical range, one clockwise turn per scan."""
    s = _sensor(world, "velodyne-vlp32c")
    lidar = s.lidar
    beams = lidar.beams or 0
    lo, hi = lidar.vertical_range_deg or (0.0, 0.0)
    _, d, line = s.fire(1.0, s.points_per_scan)
    assert sorted(set(line.tolist())) == list(range(beams))
    az, el = _angles(d)
    per_ring = np.array([el[line == r] for r in range(beams)])  # (beams, steps)
    np.testing.assert_allclose(per_ring.max(axis=1) - per_ring.min(axis=1), 0.0, atol=1e-9)
    np.testing.assert_allclose(per_ring[:, 0], np.linspace(lo, hi, beams), atol=1e-9)
    turn = np.unwrap(np.radians(az[line == 0]))
    steps = s.points_per_scan // beams
    assert np.degrees(turn[-1] - turn[0]) == pytest.approx(-360 * (steps - 1) / steps, abs=1e-6)
    # the returned points keep their ring's elevation
    scan = s.measure(1.0, s.points_per_scan)
    hit = np.any(scan.xyz != 0, axis=1)
    _, el_hit = _angles(scan.xyz[hit])
    np.testing.assert_allclose(el_hit, np.linspace(lo, hi, beams)[scan.line[hit]], atol=EPS_DEG)


def test_a_lidar_preset_must_be_known(tmp_path: Path) -> None:
    cfg = SynthConfig(lidar="velodyne-vlp32c")
    assert SynthConfig().lidar is None
    path = tmp_path / "synth.yaml"
    path.write_text(dump_yaml(cfg), encoding="utf-8")
    assert load_model(SynthConfig, path) == cfg
    with pytest.raises(ValidationError, match=r"unknown LiDAR preset 'velodyne-vlp99'.*livox-mid40"):
        SynthConfig(lidar="velodyne-vlp99")


@pytest.mark.parametrize("fmt", ["bag", "mcap"])
def test_spinning_recording_decodes_with_velodyne_fields(tmp_path: Path, fmt: str) -> None:
    """A VLP-32C recording: PointCloud2 with x, y, z, intensity, ring, time, read by the project's decoder."""
    cfg = SynthConfig(lidar="velodyne-vlp32c", duration_s=0.3, seed=4, format=fmt)  # lidar_msg: custom (default)
    summary = synthesize(cfg, tmp_path / ("v.bag" if fmt == "bag" else "v"))
    lidar = Lidar.model_validate("velodyne-vlp32c")
    truth = load_truth(summary.truth)
    assert truth["config"]["lidar"] == "velodyne-vlp32c"
    assert Lidar.model_validate(truth["rig"]["lidar"]) == lidar  # the sidecar's rig is the one that recorded
    topic = RIG.topics.lidar
    period_ns = 1e9 / lidar.scan_rate_hz
    with Recording([summary.path]) as rec:
        assert rec.topics[topic].msgtype == "sensor_msgs/msg/PointCloud2"
        msgs = list(rec.messages([topic]))
        assert len(msgs) == summary.counts[topic] == 3  # scans at 0, 0.1 and 0.2 s
        stamps = []
        for m in msgs:
            layout = read_pointcloud2(m.data, m.serialization == "cdr")
            assert layout.frame_id == RIG.frames.lidar
            assert layout.fields == {"x": (0, "f4", 1), "y": (4, "f4", 1), "z": (8, "f4", 1),
                                     "intensity": (12, "f4", 1), "ring": (16, "u2", 1), "time": (18, "f4", 1)}
            assert layout.point_step == 22 and layout.height == 1
            n = layout.width
            assert 0.3 * 60_000 < n <= 60_000  # the beams with a return
            ring = np.ndarray((n,), "<u2", layout.data, offset=16, strides=(22,))
            time_s = np.ndarray((n,), "<f4", layout.data, offset=18, strides=(22,))
            intensity = np.ndarray((n,), "<f4", layout.data, offset=12, strides=(22,))
            cloud = decode_cloud(m.msgtype, m.data, m.serialization)
            assert cloud.stamp_ns == layout.stamp_ns and cloud.xyz.shape == (n, 3)
            assert np.isfinite(cloud.xyz).all() and np.any(cloud.xyz != 0, axis=1).all()
            assert cloud.offsets_ns is not None
            np.testing.assert_array_equal(cloud.offsets_ns, np.round(time_s.astype(np.float64) * 1e9))
            assert cloud.offsets_ns[0] >= 0 and (np.diff(cloud.offsets_ns) >= 0).all()
            assert cloud.offsets_ns[-1] < period_ns and cloud.offsets_ns[-1] > 0.95 * period_ns  # about one turn
            assert set(ring.tolist()) <= set(range(32)) and len(set(ring.tolist())) >= 16
            assert intensity.min() >= 1 and intensity.max() <= 150
            _, el = _angles(cloud.xyz)
            for r in set(ring.tolist()):  # one elevation per ring
                assert np.ptp(el[ring == r]) < 1e-3
            stamps.append(cloud.stamp_ns)
    assert np.diff(stamps).tolist() == [period_ns] * 2


def test_livox_kind_recording_keeps_livox_messages(tmp_path: Path) -> None:
    """A Mid-360 replacing the rig's Mid-40: CustomMsg at its own rate and points per scan."""
    summary = synthesize(SynthConfig(lidar="livox-mid360", duration_s=0.2, seed=4), tmp_path / "m.bag")
    topic = RIG.topics.lidar
    with Recording([summary.path]) as rec:
        assert rec.topics[topic].msgtype == "livox_ros_driver/msg/CustomMsg"
        msgs = list(rec.messages([topic]))
        assert len(msgs) == 2
        for m in msgs:
            cloud = decode_cloud(m.msgtype, m.data, m.serialization)
            assert cloud.xyz.shape == (20_000, 3) and cloud.offsets_ns is not None
            np.testing.assert_array_equal(cloud.offsets_ns, np.arange(20_000) * 5_000)  # 200,000 points/s
            hit = np.any(cloud.xyz != 0, axis=1)
            assert hit.mean() > 0.1
            assert _widened(Lidar.model_validate("livox-mid360"), EPS_DEG).in_view(cloud.xyz[hit]).all()
