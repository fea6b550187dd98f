"""Simulated LiDARs of every kind: scan pattern, ray casting, range noise, dropouts, reflectivity.

One sensor model, four scan patterns, one per kind of
:class:`fusion_data.lidar_models.Lidar` (LiDAR frame: x forward, y left, z up):

- ``circular`` (:class:`Mid40`, also the Mid-70): one laser steered by two
  Risley prisms turning in opposite directions. Each prism deflects the beam
  by half the field-of-view radius, so the deflection is the sum of two
  counter-rotating vectors: a rosette whose petals all pass through the centre
  and reach the edge of the cone. The prism speed ratio is irrational, so the
  pattern never repeats and its coverage grows with integration time, as the
  real sensor's does.
- ``rectangular`` (:class:`Avia`, also Horizon and HAP): azimuth and
  elevation each swing sinusoidally over the field of view at two speeds of
  irrational ratio, a Lissajous curve that never closes and so fills the
  whole rectangle over time (an ellipse-bound rosette would leave its corners
  empty).
- ``non-repetitive-360`` (:class:`Mid360`): the head turns once per scan,
  so every scan sees all azimuths, while the beam's elevation swings over
  ``vertical_range_deg`` at a speed of irrational ratio to the turn: each
  revolution falls between the lines of the previous ones.
- ``spinning`` (:class:`Spinning`: Velodyne, Ouster, Hesai): ``beams`` lasers
  at elevations evenly spread over ``vertical_range_deg`` fire together at
  each azimuth step (as an Ouster column does; a Velodyne fires them
  microseconds apart); the head turns clockwise seen from above, once per
  scan period, and the steps are as many as ``points_per_second`` allows.

Each point is measured from the moving sensor at its own time and reported
in the LiDAR frame with its own offset, with the Livox conventions: no return
gives a (0, 0, 0) point of reflectivity 0, a return closer than the 1 m blind
zone too, and the usable range shrinks for dark surfaces (90 m at 10 %,
260 m at 80 % reflectivity). A pattern is a function of the sensor's clock
(plus phases drawn once from the noise source), so consecutive calls
continue one another.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion_data.lidar_models import Lidar
from fusion_data.synth.motion import Motion
from fusion_data.synth.scene import NO_HIT, Scene

#: Prism speeds (rad/s): about 7,294 and -4,664 rpm.
PRISM_OMEGA = (2 * np.pi * 7294 / 60, -2 * np.pi * 4664 / 60)
#: Swing frequencies (Hz) of the rectangular pattern's azimuth and elevation: their ratio is the golden
#: ratio, the number worst approximated by fractions, so the curve's lines spread evenly (a ratio near a simple
#: fraction leaves gaps for many turns).
LISSAJOUS_HZ = (250 * (1 + np.sqrt(5)), 500.0)
#: Elevation swing frequency (Hz) of the 360-degree Livox pattern (about 62 swings per turn at 10 Hz).
MID360_ELEVATION_HZ = 500 * (np.sqrt(5) - 1)
BLIND_ZONE_M = 1.0
RANGE_NOISE_M = 0.02
DROPOUT = 0.004


@dataclass
class ScanPoints:
    """One scan: per-point offsets (ns) from the first point, xyz in the LiDAR frame, Livox fields.

    ``line`` is the laser (a spinning sensor's ring; 0 for the one-laser
    Livox patterns). ``shape`` (which world shape each point hit, -1 none) is
    ground truth for tests and the sidecar; it is not part of any message.
    """

    offset_ns: np.ndarray
    xyz: np.ndarray
    reflectivity: np.ndarray
    tag: np.ndarray
    line: np.ndarray
    shape: np.ndarray


def rosette_directions(times_s: np.ndarray, fov_deg: float, phase: float = 0.0) -> np.ndarray:
    """Unit beam directions (N, 3) in the LiDAR frame (x forward) at sensor times ``times_s``."""
    half = np.radians(fov_deg) / 2
    w1, w2 = PRISM_OMEGA
    a1 = w1 * times_s
    a2 = w2 * times_s + phase
    dy = 0.5 * half * (np.cos(a1) + np.cos(a2))
    dz = 0.5 * half * (np.sin(a1) + np.sin(a2))
    rho = np.hypot(dy, dz)
    s = np.where(rho > 0, np.sin(rho) / np.where(rho > 0, rho, 1.0), 1.0)
    return np.stack([np.cos(rho), s * dy, s * dz], axis=1)


def spherical_directions(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """Unit directions (N, 3) at azimuth (from +x towards +y) and elevation (towards +z), radians."""
    c = np.cos(elevation)
    return np.stack([c * np.cos(azimuth), c * np.sin(azimuth), np.sin(elevation)], axis=1)


class SimLidar:
    """A simulated LiDAR on the detector: turns sensor times into scans of the scene.

    The kinds differ only in :meth:`fire` (their scan pattern); build one
    with :func:`sim_lidar`, which picks the class from ``lidar.kind``.

    Args:
        scene: what the beams hit.
        detector: the body motion carrying the sensor.
        T_body_lidar: 4x4 extrinsic of the LiDAR on the body.
        lidar: the sensor's kind, angles and rates.
        rng: noise source (pattern phases, range noise, dropouts, reflectivity jitter).
    """

    def __init__(self, scene: Scene, detector: Motion, T_body_lidar: np.ndarray, lidar: Lidar,
                 rng: np.random.Generator) -> None:
        self.scene = scene
        self.detector = detector
        self.T_body_lidar = T_body_lidar
        self.lidar = lidar
        self.dt = 1.0 / lidar.points_per_second
        self.rng = rng

    @property
    def points_per_scan(self) -> int:
        """Points in one scan (message): ``points_per_second`` over ``scan_rate_hz``."""
        return max(1, round(self.lidar.points_per_second / self.lidar.scan_rate_hz))

    def fire(self, t0: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ``n`` beams from sensor time ``t0`` (s): offsets from ``t0`` (s), unit directions (n, 3), lasers."""
        raise NotImplementedError

    def measure(self, t0: float, n: int) -> ScanPoints:
        """``n`` consecutive points starting at recording time ``t0`` (s)."""
        offset_s, d_l, line = self.fire(t0, n)
        times = t0 + offset_s
        R_wb, p_wb = self.detector.pose_dense(times)
        R_bl = self.T_body_lidar[:3, :3]
        R_wl = R_wb @ R_bl
        o = p_wb + R_wb @ self.T_body_lidar[:3, 3]
        d_w = np.einsum("nij,nj->ni", R_wl, d_l)
        hits = self.scene.cast(o, d_w, times)

        refl = self.scene.reflectivity[np.maximum(hits.shape, 0)]
        refl = refl * (0.55 + 0.45 * hits.cos_incidence) * self.rng.normal(1.0, 0.08, n)
        refl = np.clip(refl, 1, 150)
        rng_m = hits.t + self.rng.normal(0.0, RANGE_NOISE_M, n)
        max_range = 90.0 * np.sqrt(refl / 10.0)
        ok = (hits.shape != NO_HIT) & (rng_m >= BLIND_ZONE_M) & (rng_m <= max_range)
        ok &= self.rng.random(n) >= DROPOUT
        xyz = np.where(ok[:, None], d_l * rng_m[:, None], 0.0).astype(np.float32)
        return ScanPoints(
            offset_ns=np.round(offset_s * 1e9).astype(np.uint32),
            xyz=xyz,
            reflectivity=np.where(ok, np.round(refl), 0).astype(np.uint8),
            tag=np.zeros(n, np.uint8),
            line=line,
            shape=np.where(ok, hits.shape, NO_HIT).astype(np.int32),
        )


class Mid40(SimLidar):
    """``circular``: the Livox Mid-40 (and Mid-70) rosette over the ``fov_deg`` cone (one prism phase drawn)."""

    def __init__(self, scene: Scene, detector: Motion, T_body_lidar: np.ndarray, lidar: Lidar,
                 rng: np.random.Generator) -> None:
        super().__init__(scene, detector, T_body_lidar, lidar, rng)
        self.phase = float(rng.uniform(0, 2 * np.pi))

    def fire(self, t0: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        offset_s = np.arange(n) * self.dt
        directions = rosette_directions(t0 + offset_s, self.lidar.fov_deg or 0.0, self.phase)
        return offset_s, directions, np.zeros(n, np.uint16)


class Avia(SimLidar):
    """``rectangular``: a Lissajous curve over ``horizontal_fov_deg`` x ``vertical_fov_deg`` (Avia, Horizon, HAP)."""

    def __init__(self, scene: Scene, detector: Motion, T_body_lidar: np.ndarray, lidar: Lidar,
                 rng: np.random.Generator) -> None:
        super().__init__(scene, detector, T_body_lidar, lidar, rng)
        self.phases = rng.uniform(0, 2 * np.pi, 2)

    def fire(self, t0: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        offset_s = np.arange(n) * self.dt
        t = t0 + offset_s
        half_az = np.radians(self.lidar.horizontal_fov_deg or 0.0) / 2
        half_el = np.radians(self.lidar.vertical_fov_deg or 0.0) / 2
        az = half_az * np.sin(2 * np.pi * LISSAJOUS_HZ[0] * t + self.phases[0])
        el = half_el * np.sin(2 * np.pi * LISSAJOUS_HZ[1] * t + self.phases[1])
        return offset_s, spherical_directions(az, el), np.zeros(n, np.uint16)


class Mid360(SimLidar):
    """``non-repetitive-360``: one turn per scan, the elevation swinging over ``vertical_range_deg`` (Mid-360)."""

    def __init__(self, scene: Scene, detector: Motion, T_body_lidar: np.ndarray, lidar: Lidar,
                 rng: np.random.Generator) -> None:
        super().__init__(scene, detector, T_body_lidar, lidar, rng)
        self.phases = rng.uniform(0, 2 * np.pi, 2)

    def fire(self, t0: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        offset_s = np.arange(n) * self.dt
        t = t0 + offset_s
        lo, hi = np.radians(self.lidar.vertical_range_deg or (0.0, 0.0))
        az = 2 * np.pi * self.lidar.scan_rate_hz * t + self.phases[0]
        el = (lo + hi) / 2 + (hi - lo) / 2 * np.sin(2 * np.pi * MID360_ELEVATION_HZ * t + self.phases[1])
        return offset_s, spherical_directions(az, el), np.zeros(n, np.uint16)


class Spinning(SimLidar):
    """``spinning``: ``beams`` rings, all fired at each azimuth step, one clockwise turn per scan.

    Ring r (0 the lowest, as Velodyne numbers them) sits at elevation
    lo + r (hi - lo) / (beams - 1) of ``vertical_range_deg`` (one beam: the
    middle); the beams of a step share its time and azimuth. A scan is whole
    steps, so its points are a multiple of ``beams``.
    """

    def __init__(self, scene: Scene, detector: Motion, T_body_lidar: np.ndarray, lidar: Lidar,
                 rng: np.random.Generator) -> None:
        super().__init__(scene, detector, T_body_lidar, lidar, rng)
        self.beams = lidar.beams or 1
        lo, hi = lidar.vertical_range_deg or (0.0, 0.0)
        self.elevations = np.radians(np.linspace(lo, hi, self.beams) if self.beams > 1 else [(lo + hi) / 2])
        self.phase = float(rng.uniform(0, 2 * np.pi))

    @property
    def points_per_scan(self) -> int:
        """Whole azimuth steps of all beams: ``points_per_second`` over ``scan_rate_hz``, rounded to ``beams``."""
        steps = round(self.lidar.points_per_second / (self.lidar.scan_rate_hz * self.beams))
        return max(1, steps) * self.beams

    def fire(self, t0: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = np.arange(n)
        offset_s = (k // self.beams) * (self.beams * self.dt)  # the step's time, shared by its beams
        az = self.phase - 2 * np.pi * self.lidar.scan_rate_hz * (t0 + offset_s)
        ring = k % self.beams
        return offset_s, spherical_directions(az, self.elevations[ring]), ring.astype(np.uint16)


#: The simulated sensor of each kind.
KIND_SENSOR: dict[str, type[SimLidar]] = {
    "circular": Mid40, "rectangular": Avia, "non-repetitive-360": Mid360, "spinning": Spinning,
}


def sim_lidar(scene: Scene, detector: Motion, T_body_lidar: np.ndarray, lidar: Lidar,
              rng: np.random.Generator) -> SimLidar:
    """The simulated sensor of ``lidar``'s kind (arguments as :class:`SimLidar`'s)."""
    return KIND_SENSOR[lidar.kind](scene, detector, T_body_lidar, lidar, rng)
