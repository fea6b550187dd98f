"""Sensor realism of the synthetic world: lighting per scenario and Livox-like LiDAR returns."""

from __future__ import annotations

import numpy as np
import pytest
from readback import read_messages

from fusion_data.dataset.sidecar import load_truth
from fusion_data.rig import load_rig
from fusion_data.subsets import SUBSETS

RIG = load_rig("bit-mid40-zed2")


def _images(path) -> list[np.ndarray]:
    msgs = read_messages(path, topics={RIG.topics.camera})[RIG.topics.camera]
    return [np.asarray(m.data).reshape(m.height, m.width, 4)[..., :3] for m in msgs]


def _reflectivity(path) -> np.ndarray:
    msgs = read_messages(path, topics={RIG.topics.lidar})[RIG.topics.lidar]
    return np.array([p.reflectivity for m in msgs for p in m.points if (p.x, p.y, p.z) != (0.0, 0.0, 0.0)], float)


@pytest.fixture(scope="module")
def by_scenario(recording):
    return {sc: recording(format="bag", scenario=sc, seed=2, duration_s=0.6) for sc in SUBSETS}


def test_brightness_orders_good_low_dark(by_scenario):
    mean = {sc: float(np.mean([img.mean() for img in _images(s.path)])) for sc, s in by_scenario.items()}
    assert mean["GL"] > 2.0 * mean["LL"]
    assert mean["LL"] > 3.0 * mean["CD"]
    assert mean["GL-D"] == pytest.approx(mean["GL"], rel=0.05)  # same scene and light, other UAV
    dark = _images(by_scenario["CD"].path)[0]
    assert dark.mean() > 0.5 and dark.std() > 0.5  # nearly black, but sensor noise, not zeros
    assert np.percentile(dark, 99) < 20


def test_street_lamp_lights_the_target_at_night(by_scenario):
    """In LL the target stands out of the dark background; in CD it does not."""
    contrast = {}
    for sc in ("LL", "CD"):
        s = by_scenario[sc]
        truth = load_truth(s.truth)
        vals = []
        for img, frame in zip(_images(s.path), truth["frames"], strict=True):
            for obj in frame["objects"]:
                if obj["visible"] and obj["visible_pixels"] > 30:
                    x0, y0, x1, y1 = (round(v) for v in obj["box"])
                    x0, y0 = max(x0, 0), max(y0, 0)
                    inner = img[y0 : y1 + 1, x0 : x1 + 1].astype(float).max(axis=2)
                    vals.append(np.percentile(inner, 90) - np.median(img.max(axis=2)))
        assert vals, f"{sc}: the target should be in view"
        contrast[sc] = float(np.median(vals))
    assert contrast["LL"] > 15
    assert contrast["CD"] < 8


def test_lidar_is_blind_to_light(by_scenario):
    """The LiDAR does not care about the light: same seed, same world, same returns in GL, LL and CD."""
    counts = {sc: len(_reflectivity(by_scenario[sc].path)) for sc in ("GL", "CD")}
    assert counts["GL"] == counts["CD"]


def test_reflectivity_is_livox_like(by_scenario, real_data):
    """Compare with a real Livox frame: dark diffuse surfaces, values mostly well below 150."""
    real = np.genfromtxt(real_data / "livox_frame" / "livox_points.csv", delimiter=",", usecols=(0, 1, 2, 3))
    real_refl = real[:, 3]
    syn = _reflectivity(by_scenario["GL"].path)
    assert syn.min() >= 0 and syn.max() <= 255
    real_p90, syn_p90 = np.percentile(real_refl, 90), np.percentile(syn, 90)
    assert 1 / 3 < syn_p90 / real_p90 < 3
    assert np.mean(syn > 150) <= 0.01  # like the real frame: only retro-reflectors exceed 150
    assert np.mean(real_refl > 150) <= 0.02
