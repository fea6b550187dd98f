"""The LiDAR of a rig: its kind of field of view, its numbers, and presets of common sensors.

Four kinds cover the sensors UAVs carry. Directions are in the LiDAR frame
(x forward, y left, z up, as Livox, Velodyne, Ouster and Hesai publish):

- ``circular``: a solid-state cone of full angle ``fov_deg`` around +x
  (Livox Mid-40, Mid-70);
- ``rectangular``: ``horizontal_fov_deg`` of azimuth by ``vertical_fov_deg``
  of elevation around +x (Livox Avia, Horizon, HAP);
- ``non-repetitive-360``: all azimuths, elevations in ``vertical_range_deg``
  (Livox Mid-360);
- ``spinning``: all azimuths, ``beams`` rings spread over
  ``vertical_range_deg`` (Velodyne, Ouster, Hesai).

A rig names a preset (``lidar: livox-avia``, or ``lidar: {model:
livox-avia, scan_rate_hz: 50}`` to change some of its numbers) or gives the
kind and its angles. The build reads nothing of the sensor but its scan rate
(how many scans ``accumulate_ms`` is) and, through :meth:`Lidar.in_view`,
its field of view; the synthetic world also scans with it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, field_validator, model_validator

from fusion_data.config import StrictModel

if TYPE_CHECKING:  # numpy only where a direction is tested: the command line imports this schema to start
    import numpy as np

LidarKind = Literal["circular", "rectangular", "non-repetitive-360", "spinning"]
#: The angle fields each kind needs (any other angle field is refused for it).
KIND_FIELDS: dict[str, tuple[str, ...]] = {
    "circular": ("fov_deg",),
    "rectangular": ("horizontal_fov_deg", "vertical_fov_deg"),
    "non-repetitive-360": ("vertical_range_deg",),
    "spinning": ("vertical_range_deg", "beams"),
}
ANGLE_FIELDS = ("fov_deg", "horizontal_fov_deg", "vertical_fov_deg", "vertical_range_deg", "beams")

#: Data-sheet numbers of common sensors. ``scan_rate_hz`` is the rate messages are published at (Livox
#: drivers default to 10 Hz; the paper's Mid-40 ran at 100 Hz).
PRESETS: dict[str, dict[str, Any]] = {
    "livox-mid40": {"kind": "circular", "fov_deg": 38.4, "points_per_second": 100_000, "scan_rate_hz": 100.0},
    "livox-mid70": {"kind": "circular", "fov_deg": 70.4, "points_per_second": 100_000, "scan_rate_hz": 10.0},
    "livox-avia": {"kind": "rectangular", "horizontal_fov_deg": 70.4, "vertical_fov_deg": 77.2,
                   "points_per_second": 240_000, "scan_rate_hz": 10.0},
    "livox-horizon": {"kind": "rectangular", "horizontal_fov_deg": 81.7, "vertical_fov_deg": 25.1,
                      "points_per_second": 240_000, "scan_rate_hz": 10.0},
    "livox-hap": {"kind": "rectangular", "horizontal_fov_deg": 120.0, "vertical_fov_deg": 25.0,
                  "points_per_second": 452_000, "scan_rate_hz": 10.0},
    "livox-mid360": {"kind": "non-repetitive-360", "vertical_range_deg": [-7.0, 52.0],
                     "points_per_second": 200_000, "scan_rate_hz": 10.0},
    "velodyne-vlp16": {"kind": "spinning", "beams": 16, "vertical_range_deg": [-15.0, 15.0],
                       "points_per_second": 300_000, "scan_rate_hz": 10.0},
    "velodyne-vlp32c": {"kind": "spinning", "beams": 32, "vertical_range_deg": [-25.0, 15.0],
                        "points_per_second": 600_000, "scan_rate_hz": 10.0},
    "velodyne-hdl32e": {"kind": "spinning", "beams": 32, "vertical_range_deg": [-30.67, 10.67],
                        "points_per_second": 695_000, "scan_rate_hz": 10.0},
    "velodyne-hdl64e": {"kind": "spinning", "beams": 64, "vertical_range_deg": [-24.9, 2.0],
                        "points_per_second": 1_300_000, "scan_rate_hz": 10.0},
    "ouster-os1-64": {"kind": "spinning", "beams": 64, "vertical_range_deg": [-22.5, 22.5],
                      "points_per_second": 1_310_720, "scan_rate_hz": 10.0},
    "ouster-os0-128": {"kind": "spinning", "beams": 128, "vertical_range_deg": [-45.0, 45.0],
                       "points_per_second": 2_621_440, "scan_rate_hz": 10.0},
    "hesai-pandar64": {"kind": "spinning", "beams": 64, "vertical_range_deg": [-25.0, 15.0],
                       "points_per_second": 1_152_000, "scan_rate_hz": 10.0},
}


class Lidar(StrictModel):
    """A LiDAR: its kind, the angles of its field of view, points per second and scan (message) rate."""

    model: str | None = Field(None, description="a preset name (" + ", ".join(PRESETS) + ") or free text")
    kind: LidarKind
    fov_deg: float | None = Field(None, gt=0, description="circular: full cone angle")
    horizontal_fov_deg: float | None = Field(None, gt=0, lt=180, description="rectangular: azimuth span")
    vertical_fov_deg: float | None = Field(None, gt=0, lt=180, description="rectangular: elevation span")
    vertical_range_deg: list[float] | None = Field(None, description="360 kinds: lowest and highest elevation")
    beams: int | None = Field(None, ge=1, description="spinning: rings (lasers)")
    points_per_second: int = Field(gt=0)
    scan_rate_hz: float = Field(gt=0, allow_inf_nan=False, description="scans (messages) per second")

    @model_validator(mode="before")
    @classmethod
    def _preset(cls, data: object) -> object:
        """A preset name, or a mapping whose ``model`` is a preset: the preset's numbers under the given ones."""
        if isinstance(data, str):
            data = {"model": data}
        if isinstance(data, dict) and isinstance(data.get("model"), str):
            preset = PRESETS.get(data["model"])
            if preset is None and "kind" not in data:
                raise ValueError(f"unknown LiDAR model {data['model']!r}: name a preset ({', '.join(PRESETS)}) "
                                 "or give lidar.kind and its angles")
            if preset is not None:
                given_kind = data.get("kind", preset["kind"])
                base = preset if given_kind == preset["kind"] else \
                    {k: v for k, v in preset.items() if k not in ANGLE_FIELDS and k != "kind"}
                data = {**base, **data}
        return data

    @field_validator("fov_deg")
    @classmethod
    def _cone(cls, v: float | None) -> float | None:
        if v is not None and v >= 180:
            raise ValueError("a circular field of view is a cone under 180 degrees; a 360-degree "
                             "sensor is kind spinning or non-repetitive-360, with vertical_range_deg")
        return v

    @model_validator(mode="after")
    def _angles(self) -> Lidar:
        needed = KIND_FIELDS[self.kind]
        missing = [f for f in needed if getattr(self, f) is None]
        if missing:
            raise ValueError(f"a {self.kind} LiDAR needs {' and '.join(missing)}")
        extra = [f for f in ANGLE_FIELDS if f not in needed and getattr(self, f) is not None]
        if extra:
            raise ValueError(f"a {self.kind} LiDAR has no {' or '.join(extra)} (it takes {', '.join(needed)})")
        if self.vertical_range_deg is not None:
            lo_hi = self.vertical_range_deg
            if len(lo_hi) != 2 or not (-90 <= lo_hi[0] < lo_hi[1] <= 90):
                raise ValueError(f"vertical_range_deg must be [lowest, highest] elevation within -90..90, "
                                 f"got {lo_hi}")
        return self

    @property
    def scan_period_s(self) -> float:
        """Seconds between scans."""
        return 1.0 / self.scan_rate_hz

    def scans_in(self, ms: float) -> int:
        """How many scans ``ms`` milliseconds of accumulation hold (at least one)."""
        return max(1, round(ms * 1e-3 * self.scan_rate_hz))

    def in_view(self, directions: np.ndarray, margin_deg: float = 0.0) -> np.ndarray:
        """Whether each direction (N, 3) in the LiDAR frame lies in the field of view (N,) bool.

        ``margin_deg`` widens the view on every side: a sensor's outermost
        beams sit on its limits, and points stored as float32 land on either
        side of them.
        """
        import numpy as np

        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        x, y, z = d[:, 0], d[:, 1], d[:, 2]
        m = margin_deg
        if self.kind == "circular":
            angle = np.degrees(np.arctan2(np.hypot(y, z), x))
            return angle <= (self.fov_deg or 0) / 2 + m
        elevation = np.degrees(np.arctan2(z, np.hypot(x, y)))
        if self.kind == "rectangular":
            azimuth = np.degrees(np.arctan2(y, x))
            return (np.abs(azimuth) <= (self.horizontal_fov_deg or 0) / 2 + m) & \
                (np.abs(elevation) <= (self.vertical_fov_deg or 0) / 2 + m)
        lo, hi = self.vertical_range_deg or (0.0, 0.0)
        return (elevation >= lo - m) & (elevation <= hi + m) & (np.linalg.norm(d, axis=1) > 0)

    def describe(self) -> str:
        """One line: model, kind, angles and rates."""
        if self.kind == "circular":
            view = f"{self.fov_deg:g} deg cone"
        elif self.kind == "rectangular":
            view = f"{self.horizontal_fov_deg:g} x {self.vertical_fov_deg:g} deg"
        else:
            lo, hi = self.vertical_range_deg or (0.0, 0.0)
            view = f"360 deg x {lo:g}..{hi:g} deg" + (f", {self.beams} beams" if self.beams else "")
        name = f"{self.model} " if self.model else ""
        return (f"{name}({self.kind}, {view}, {self.points_per_second:,} points/s, "
                f"{self.scan_rate_hz:g} scans/s)")
