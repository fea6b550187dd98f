"""The LiDAR schema: presets, the four kinds of field of view, and the errors a user's rig gets."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_data.config import validate
from fusion_data.errors import ConfigError
from fusion_data.lidar_models import PRESETS, Lidar
from fusion_data.rig import Rig, load_rig


def _direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_loads_and_round_trips(name: str) -> None:
    lidar = Lidar.model_validate(name)
    assert lidar.model == name and lidar.kind == PRESETS[name]["kind"]
    assert Lidar.model_validate(lidar.model_dump()) == lidar
    assert name in lidar.describe()


def test_paper_rig_keeps_its_mid40() -> None:
    lidar = load_rig("bit-mid40-zed2").lidar
    assert (lidar.kind, lidar.fov_deg, lidar.scan_rate_hz) == ("circular", 38.4, 100.0)
    assert lidar.scans_in(400) == 40


def test_preset_numbers_can_be_changed() -> None:
    lidar = Lidar.model_validate({"model": "livox-avia", "scan_rate_hz": 50})
    assert lidar.scan_rate_hz == 50 and lidar.horizontal_fov_deg == 70.4
    assert lidar.scans_in(400) == 20
    assert Lidar.model_validate({"model": "velodyne-vlp16", "scan_rate_hz": 20}).scans_in(400) == 8


def test_scans_in_never_gives_zero() -> None:
    assert Lidar.model_validate({"model": "velodyne-vlp16", "scan_rate_hz": 1}).scans_in(100) == 1


def test_circular_view_is_a_cone() -> None:
    lidar = Lidar.model_validate("livox-mid40")
    d = np.stack([_direction(0, 0), _direction(19.1, 0), _direction(0, -19.1), _direction(14, 14),
                  _direction(19.3, 0), _direction(180, 0)])
    # (14, 14) is 19.7 degrees off the axis: outside although each angle alone is inside
    assert lidar.in_view(d).tolist() == [True, True, True, False, False, False]


def test_rectangular_view_is_azimuth_by_elevation() -> None:
    lidar = Lidar.model_validate("livox-horizon")  # 81.7 x 25.1
    d = np.stack([_direction(40, 12), _direction(-40, -12), _direction(41, 0), _direction(0, 13),
                  _direction(35, 12.5)])
    assert lidar.in_view(d).tolist() == [True, True, False, False, True]


@pytest.mark.parametrize("name", ["velodyne-vlp16", "livox-mid360"])
def test_360_views_take_every_azimuth_within_the_elevations(name: str) -> None:
    lidar = Lidar.model_validate(name)
    lo, hi = lidar.vertical_range_deg or (0, 0)
    for az in (0, 90, 179, -120):
        d = np.stack([_direction(az, lo + 0.5), _direction(az, hi - 0.5), _direction(az, lo - 1),
                      _direction(az, hi + 1)])
        assert lidar.in_view(d).tolist() == [True, True, False, False]


def _rig_with(lidar: object) -> dict:
    doc = load_rig("bit-mid40-zed2").model_dump(mode="json")
    doc["lidar"] = lidar
    return doc


def test_a_spinning_lidar_is_described_by_its_kind() -> None:
    rig = validate(Rig, _rig_with({"kind": "spinning", "beams": 64, "vertical_range_deg": [-24.9, 2.0],
                                   "points_per_second": 1_300_000, "scan_rate_hz": 10}), "rig.yaml")
    assert rig.lidar.kind == "spinning" and rig.lidar.model is None
    assert validate(Rig, _rig_with("ouster-os1-64"), "rig.yaml").lidar.beams == 64


@pytest.mark.parametrize("lidar, words", [
    ({"model": "livox-mid40", "fov_deg": 360}, ["rig.yaml", "lidar", "360-degree", "spinning"]),
    ({"kind": "spinning", "beams": 32, "points_per_second": 1, "scan_rate_hz": 10}, ["vertical_range_deg"]),
    ({"model": "livox-mid40", "beams": 3}, ["circular", "no beams"]),
    ("velodyne-vlp17", ["unknown LiDAR model", "velodyne-vlp16"]),
    ({"kind": "non-repetitive-360", "vertical_range_deg": [30, -7], "points_per_second": 1, "scan_rate_hz": 10},
     ["vertical_range_deg", "lowest"]),
    ({"model": "livox-avia", "scan_rate_hz": 0}, ["scan_rate_hz"]),
])
def test_bad_lidars_name_the_key(lidar: object, words: list[str]) -> None:
    with pytest.raises(ConfigError) as err:
        validate(Rig, _rig_with(lidar), "rig.yaml")
    for word in words:
        assert word in str(err.value)
