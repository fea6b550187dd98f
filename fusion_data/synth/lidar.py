"""A Livox Mid-40 model: rosette scan pattern, ray casting, range noise, dropouts, reflectivity.

The Mid-40 steers one laser through two Risley prisms turning in opposite
directions. Each prism deflects the beam by half the field-of-view radius, so
the deflection is the sum of two counter-rotating vectors: a rosette whose
petals all pass through the centre and reach the edge of the 38.4 degree
circle. The prism speed ratio is irrational, so the pattern never repeats and
its coverage grows with integration time, as the real sensor's does.

Points are measured at 100 kHz (10 us apart) from the moving sensor; each is
reported in the LiDAR frame at its own time, with the Livox conventions: no
return gives a (0, 0, 0) point of reflectivity 0, a return closer than the
1 m blind zone too, and the usable range shrinks for dark surfaces
(90 m at 10 %, 260 m at 80 % reflectivity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion_data.synth.motion import Motion
from fusion_data.synth.scene import NO_HIT, Scene

#: Prism speeds (rad/s): about 7,294 and -4,664 rpm.
PRISM_OMEGA = (2 * np.pi * 7294 / 60, -2 * np.pi * 4664 / 60)
BLIND_ZONE_M = 1.0
RANGE_NOISE_M = 0.02
DROPOUT = 0.004


@dataclass
class ScanPoints:
    """One scan: per-point offsets (ns) from the first point, xyz in the LiDAR frame, Livox fields.

    ``shape`` (which world shape each point hit, -1 none) is ground truth for
    tests and the sidecar; it is not part of any message.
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


class Mid40:
    """Simulated Livox Mid-40 on the detector: turns sensor times into scans of the scene.

    Args:
        scene: what the beams hit.
        detector: the body motion carrying the sensor.
        T_body_lidar: 4x4 extrinsic of the LiDAR on the body.
        fov_deg, points_per_second: sensor numbers from the rig.
        rng: noise source (range noise, dropouts, reflectivity jitter).
    """

    def __init__(self, scene: Scene, detector: Motion, T_body_lidar: np.ndarray, fov_deg: float,
                 points_per_second: int, rng: np.random.Generator) -> None:
        self.scene = scene
        self.detector = detector
        self.T_body_lidar = T_body_lidar
        self.fov_deg = fov_deg
        self.dt = 1.0 / points_per_second
        self.rng = rng
        self.phase = float(rng.uniform(0, 2 * np.pi))

    def measure(self, t0: float, n: int) -> ScanPoints:
        """``n`` consecutive points starting at recording time ``t0`` (s)."""
        k = np.arange(n)
        times = t0 + k * self.dt
        d_l = rosette_directions(times, self.fov_deg, self.phase)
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
            offset_ns=np.round(k * self.dt * 1e9).astype(np.uint32),
            xyz=xyz,
            reflectivity=np.where(ok, np.round(refl), 0).astype(np.uint8),
            tag=np.zeros(n, np.uint8),
            line=np.zeros(n, np.uint8),
            shape=np.where(ok, hits.shape, NO_HIT).astype(np.int32),
        )
