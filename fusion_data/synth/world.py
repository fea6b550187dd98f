"""The synthetic world: scene layouts, lighting, and where the UAVs fly.

A seed picks one of four layouts around the target's hover point:

- ``field``: open grass, deciduous trees and bushes, a fence;
- ``street``: buildings along a road, parked cars, street lamps;
- ``forest``: a dense stand of dark conifers behind the target;
- ``hangar``: dark walls and crates close behind the target.

``forest`` and ``hangar`` put a dark target in front of dark backgrounds, the
hard good-light cases of the paper. Lighting follows the scenario: GL
daylight, LL night under a street lamp that lights the target, CD complete
darkness; GL-D is daylight with the distractor instead of the target.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import get_args

import numpy as np

from fusion_data.subsets import SUBSETS
from fusion_data.synth.config import Flight, Layout
from fusion_data.synth.motion import Motion, detector_flight, hovering_uav
from fusion_data.synth.shapes import Material, Shape
from fusion_data.synth.textures import GroundTexture, fractal_image
from fusion_data.synth.uav import model

LAYOUTS: tuple[Layout, ...] = get_args(Layout)
FLIGHTS: tuple[Flight, ...] = get_args(Flight)


@dataclass(frozen=True)
class Lighting:
    """How the scene is lit and how the camera responds (linear radiance, 1.0 = white at full exposure).

    Attributes:
        sun_dir: unit vector towards the sun (world frame); ``sun`` its RGB strength.
        ambient: RGB sky light on an upward-facing surface.
        sky_zenith, sky_horizon: RGB sky radiance straight up and at the horizon.
        lamp_pos: street lamp position, or None; ``lamp`` its RGB strength at 1 m.
        exposure: camera gain applied to radiance before the tone curve.
        noise: read noise (DN, after the tone curve); ``shot`` photon noise (DN per sqrt(DN)).
        black: black level (DN) added by the sensor.
        clouds: cloud cover of the sky texture in [0, 1].
    """

    sun_dir: np.ndarray
    sun: np.ndarray
    ambient: np.ndarray
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    lamp_pos: np.ndarray | None
    lamp: np.ndarray
    exposure: float
    noise: float
    shot: float
    black: float
    clouds: float
    lit_windows: float


@dataclass
class World:
    """Everything the sensors can see, and how the UAVs move.

    ``static`` shapes are in world coordinates; each entry of ``bodies`` is a
    UAV's shapes in its body frame with its :class:`Motion`.
    """

    layout: str
    scenario: str
    static: list[Shape]
    bodies: dict[str, tuple[list[Shape], Motion]]
    detector: Motion
    lighting: Lighting
    ground: GroundTexture
    sky_clouds: np.ndarray
    target_home: np.ndarray
    flight: dict = field(default_factory=dict)
    seed: int = 0


def _v(*x: float) -> np.ndarray:
    return np.array(x, dtype=np.float64)


class _Placer:
    """Places objects on the ground outside the flight area and off the line of sight."""

    def __init__(self, rng: np.random.Generator, centre: np.ndarray, keep_out: float,
                 sight: tuple[np.ndarray, np.ndarray] | None) -> None:
        self.rng = rng
        self.centre = centre[:2]
        self.sight = sight  # detector start and target home: nothing may stand between them
        # circles kept clear: the flight area, and (hover, line) the detector's own path
        self.clear = [(self.centre, keep_out)]
        if sight is not None:
            self.clear.append((sight[0][:2], 4.0))
        self.taken: list[tuple[np.ndarray, float]] = []

    def free(self, xy: np.ndarray, radius: float) -> bool:
        if any(np.linalg.norm(xy - c) < r + radius for c, r in self.clear):
            return False
        if self.sight is not None:
            a, b = self.sight[0][:2], self.sight[1][:2]
            ab = b - a
            s = np.clip(np.dot(xy - a, ab) / np.dot(ab, ab), 0, 1)
            if np.linalg.norm(a + s * ab - xy) < radius + 2.5:
                return False
        return all(np.linalg.norm(xy - q) > radius + r for q, r in self.taken)

    def place(self, radius: float, r_min: float, r_max: float, bearing: float | None = None,
              spread: float = np.pi, tries: int = 60) -> np.ndarray | None:
        """A free ground point at r_min..r_max from the centre, optionally within ``spread`` of ``bearing``."""
        for _ in range(tries):
            r = self.rng.uniform(r_min, r_max)
            a = (bearing if bearing is not None else 0.0) + self.rng.uniform(-spread, spread)
            xy = self.centre + r * _v(np.cos(a), np.sin(a))
            if self.free(xy, radius):
                self.taken.append((xy, radius))
                return xy
        return None


def _tree(xy: np.ndarray, rng: np.random.Generator, conifer: bool, dark: bool) -> list[Shape]:
    height = rng.uniform(4.0, 9.0) if conifer else rng.uniform(3.5, 7.0)
    trunk_r = rng.uniform(0.12, 0.25)
    bark = Material((0.09, 0.06, 0.04) if not dark else (0.035, 0.028, 0.022), 15, "bark", 0.5)
    green = (0.025, 0.05, 0.025) if dark else tuple(rng.uniform([0.05, 0.12, 0.03], [0.1, 0.22, 0.07]))
    leaves = Material(green, 20 if not dark else 12, "leaves", 0.4)
    trunk_h = height * (0.25 if conifer else 0.45)
    shapes = [Shape("cylinder", (trunk_r, trunk_r, trunk_h / 2), bark, t=(xy[0], xy[1], trunk_h / 2))]
    if conifer:
        crown_r = rng.uniform(1.0, 1.8)
        for k, frac in enumerate((0.0, 0.35)):
            r = crown_r * (1 - 0.4 * k)
            hz = (height - trunk_h) * (0.45 - 0.1 * k)
            shapes.append(Shape("ellipsoid", (r, r, hz), leaves,
                                t=(xy[0], xy[1], trunk_h + hz + frac * (height - trunk_h))))
    else:
        crown = rng.uniform(1.5, 2.8)
        shapes.append(Shape("ellipsoid", (crown, crown * rng.uniform(0.8, 1.1), (height - trunk_h) / 2 + 0.4),
                            leaves, t=(xy[0], xy[1], trunk_h + (height - trunk_h) / 2)))
    return shapes


def _building(xy: np.ndarray, rng: np.random.Generator, heading: float, dark: bool) -> list[Shape]:
    w, d, h = rng.uniform(5, 12), rng.uniform(5, 10), rng.uniform(5, 16)
    tone = rng.uniform(0.05, 0.09) if dark else rng.uniform(0.25, 0.6)
    tint = np.clip(tone * rng.uniform(0.85, 1.15, 3), 0, 1)
    wall = Material(tuple(tint), 30 if not dark else 10, "windows", rng.uniform(2.2, 3.2))
    c, s = np.cos(heading), np.sin(heading)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return [Shape("box", (w / 2, d / 2, h / 2), wall, R=R, t=(xy[0], xy[1], h / 2))]


def _lamp_post(xy: np.ndarray, height: float) -> list[Shape]:
    pole = Material((0.2, 0.2, 0.22), 25)
    head = Material((1.0, 0.85, 0.6), 60, emission=1.0)
    return [
        Shape("cylinder", (0.06, 0.06, height / 2), pole, t=(xy[0], xy[1], height / 2)),
        Shape("box", (0.25, 0.12, 0.06), head, t=(xy[0], xy[1], height + 0.06)),
    ]


def _ground(rng: np.random.Generator, layout: str) -> GroundTexture:
    size = 1024
    base = fractal_image(rng, size, beta=2.2)
    fine = fractal_image(rng, size, beta=0.8)
    if layout == "street":
        low, high = _v(0.07, 0.07, 0.075), _v(0.16, 0.16, 0.17)
    elif layout == "hangar":
        low, high = _v(0.12, 0.115, 0.1), _v(0.28, 0.27, 0.24)
    elif layout == "forest":
        low, high = _v(0.04, 0.05, 0.025), _v(0.12, 0.13, 0.06)
    else:
        low, high = _v(0.05, 0.11, 0.03), _v(0.16, 0.26, 0.08)
    mix = (0.65 * base + 0.35 * fine)[..., None]
    img = low + (high - low) * mix
    if layout == "field":
        soil = fractal_image(rng, size, beta=3.0, max_cycles=6) > 0.8  # bare soil patches
        img[soil] = _v(0.22, 0.17, 0.11) * (0.75 + 0.5 * fine[soil, None])
    return GroundTexture(img.astype(np.float32), metres=32.0)


def _lighting(scenario: str, rng: np.random.Generator, lamp_pos: np.ndarray | None) -> Lighting:
    elev = np.radians(rng.uniform(25, 65))
    az = rng.uniform(-np.pi, np.pi)
    sun_dir = _v(np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev))
    if scenario in ("GL", "GL-D"):
        return Lighting(sun_dir, _v(1.0, 0.96, 0.9) * rng.uniform(0.9, 1.2), _v(0.32, 0.36, 0.42),
                        _v(0.22, 0.42, 0.85), _v(0.72, 0.8, 0.9), None, _v(0, 0, 0),
                        exposure=1.0, noise=1.2, shot=0.15, black=0.0, clouds=rng.uniform(0.1, 0.6),
                        lit_windows=0.0)
    if scenario == "LL":
        return Lighting(sun_dir, _v(0, 0, 0), _v(0.004, 0.0045, 0.007),
                        _v(0.001, 0.0012, 0.003), _v(0.004, 0.003, 0.002), lamp_pos,
                        _v(1.0, 0.72, 0.42) * rng.uniform(2.5, 4.0),
                        exposure=2.0, noise=4.0, shot=0.6, black=2.0, clouds=0.0, lit_windows=0.25)
    if scenario == "CD":
        return Lighting(sun_dir, _v(0, 0, 0), _v(1e-5, 1e-5, 1.5e-5),
                        _v(1e-5, 1e-5, 2e-5), _v(2e-5, 2e-5, 2.5e-5), None, _v(0, 0, 0),
                        exposure=4.0, noise=2.0, shot=0.4, black=1.5, clouds=0.0, lit_windows=0.0)
    raise ValueError(f"unknown scenario {scenario!r}")


@dataclass
class _Site:
    """What every layout builder needs: where the target hovers, where nothing may stand, the layout's rng."""

    rng: np.random.Generator
    placer: _Placer
    target_home: np.ndarray
    keep_out: float  # radius around the target kept free of scenery (m)
    orbit: bool  # the detector flies around the target (square, circle)
    behind: float  # direction from the target away from the detector (rad)


def _field(site: _Site) -> list[Shape]:
    """Open grass: deciduous trees, bushes, a fence behind the target."""
    rng, placer, static = site.rng, site.placer, []
    for _ in range(int(rng.integers(8, 15))):
        xy = placer.place(3.0, site.keep_out + 4, 35)
        if xy is not None:
            static += _tree(xy, rng, conifer=bool(rng.random() < 0.2), dark=False)
    for _ in range(int(rng.integers(4, 9))):
        xy = placer.place(1.2, site.keep_out + 1, 20)
        if xy is not None:
            r = rng.uniform(0.5, 1.2)
            bush = Material(tuple(rng.uniform([0.05, 0.1, 0.03], [0.1, 0.2, 0.06])), 18, "leaves", 0.3)
            static.append(Shape("ellipsoid", (r, r * 1.2, r * 0.7), bush, t=(xy[0], xy[1], r * 0.4)))
    fence = Material((0.35, 0.28, 0.2), 20, "noise", 0.2)
    fx = site.target_home[:2] + (site.keep_out + 9) * _v(np.cos(site.behind), np.sin(site.behind))
    for k in range(-6, 7):
        p = fx + k * 1.5 * _v(-np.sin(site.behind), np.cos(site.behind))
        static.append(Shape("box", (0.05, 0.05, 0.6), fence, t=(p[0], p[1], 0.6)))
    return static


def _street(site: _Site) -> list[Shape]:
    """Buildings along a road and parked cars."""
    rng, placer, static = site.rng, site.placer, []
    for _ in range(int(rng.integers(5, 9))):
        xy = placer.place(7.0, site.keep_out + 7, 40)
        if xy is not None:
            static += _building(xy, rng, heading=float(np.arctan2(xy[1], xy[0])), dark=False)
    car = [(0.6, 0.05, 0.05), (0.1, 0.15, 0.4), (0.8, 0.8, 0.8), (0.05, 0.05, 0.05)]
    for _ in range(int(rng.integers(2, 6))):
        xy = placer.place(2.5, site.keep_out + 1, 18)
        if xy is not None:
            m = Material(car[int(rng.integers(len(car)))], 40, specular=0.8)
            h = float(rng.uniform(0, np.pi))
            R = np.array([[np.cos(h), -np.sin(h), 0], [np.sin(h), np.cos(h), 0], [0, 0, 1]])
            static += [Shape("box", (2.2, 0.9, 0.5), m, R=R, t=(xy[0], xy[1], 0.65))]
    return static


def _forest(site: _Site) -> list[Shape]:
    """A dense stand of dark conifers behind the target (all around it when the detector orbits)."""
    static: list[Shape] = []
    for _ in range(int(site.rng.integers(25, 40))):
        xy = site.placer.place(1.4, site.keep_out + 2, 30, bearing=site.behind if not site.orbit else None,
                               spread=np.radians(70) if not site.orbit else np.pi)
        if xy is not None:
            static += _tree(xy, site.rng, conifer=True, dark=True)
    return static


def _hangar(site: _Site) -> list[Shape]:
    """Dark walls (one, or four around an orbit) and crates close behind the target."""
    rng, static = site.rng, []
    wall = Material(tuple(rng.uniform(0.04, 0.08) * np.ones(3)), 12, "noise", 1.5)
    dist = site.keep_out + rng.uniform(2, 6)
    for k in range(4 if site.orbit else 1):
        a = site.behind + k * np.pi / 2
        c = site.target_home[:2] + dist * _v(np.cos(a), np.sin(a))
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        static.append(Shape("box", (0.3, dist * 1.6, 4.0), wall, R=R, t=(c[0], c[1], 4.0)))
    crate = Material((0.12, 0.1, 0.07), 20, "noise", 0.3)
    for _ in range(int(rng.integers(3, 7))):
        xy = site.placer.place(1.0, site.keep_out + 0.5, dist - 0.8)
        if xy is not None:
            size = rng.uniform(0.3, 0.7)
            static.append(Shape("box", (size, size, size), crate, t=(xy[0], xy[1], size)))
    return static


#: The scenery of each layout.
_LAYOUTS: dict[str, Callable[[_Site], list[Shape]]] = {
    "field": _field, "street": _street, "forest": _forest, "hangar": _hangar,
}


def _street_lamp(site: _Site, bearing: float) -> tuple[list[Shape], np.ndarray]:
    """A lamp post close beside the target, 70-110 degrees off the detector's bearing: at night it lights
    the side the camera sees, and it stays clear of the detector's path. Its shapes and the lamp's position."""
    rng = site.rng
    a = bearing + rng.choice([-1.0, 1.0]) * rng.uniform(1.2, 1.9)
    r = (site.keep_out if site.orbit else 2.0) + rng.uniform(0.5, 2.0)
    xy = site.target_home[:2] + r * _v(np.cos(a), np.sin(a))
    height = float(rng.uniform(4.0, 5.5))
    site.placer.taken.append((xy, 0.5))
    return _lamp_post(xy, height), _v(xy[0], xy[1], height)


def build_world(scenario: str, flight: str, seed: int, layout: str = "auto",
                look_away_fraction: float = 0.15) -> World:
    """Build the world, lighting and motions for one recording, deterministically from ``seed``."""
    if scenario not in SUBSETS:
        raise ValueError(f"unknown scenario {scenario!r}")
    seq = np.random.SeedSequence(seed)
    r_layout, r_flight, r_uav, r_light, r_tex = (np.random.default_rng(s) for s in seq.spawn(5))
    if layout == "auto":
        layout = LAYOUTS[int(r_layout.integers(len(LAYOUTS)))]
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}")

    target_home = _v(0.0, 0.0, r_flight.uniform(1.6, 2.6))
    detector, params = detector_flight(flight, r_flight, target_home, look_away_fraction)
    orbit = flight in ("square", "circle")
    keep_out = params.distance * (1.5 if flight == "square" else 1.0) + 2.5 if orbit else 3.0
    det_start = detector.position(np.zeros(1))[0]
    placer = _Placer(r_layout, target_home, keep_out, None if orbit else (det_start, target_home))
    site = _Site(r_layout, placer, target_home, keep_out, orbit, behind=params.bearing + np.pi)
    # The lamp lights the target at night (LL); the street layout has one in daylight too.
    # It is placed first, so that nothing else stands on it.
    lamp_shapes, lamp_pos = _street_lamp(site, params.bearing) if scenario == "LL" or layout == "street" \
        else ([], None)
    static = _LAYOUTS[layout](site) + lamp_shapes
    uav_name = "distractor" if scenario == "GL-D" else "target"
    bodies = {uav_name: (model(uav_name), hovering_uav(r_uav, target_home))}

    lighting = _lighting(scenario, r_light, lamp_pos if scenario == "LL" else None)
    sky = fractal_image(r_tex, 256, beta=2.5)
    return World(
        layout=layout, scenario=scenario, static=static, bodies=bodies, detector=detector,
        lighting=lighting, ground=_ground(r_tex, layout), sky_clouds=sky, target_home=target_home,
        flight={"kind": flight, "distance_m": params.distance, "bearing_rad": params.bearing,
                "altitude_m": params.altitude, "speed_mps": params.speed,
                "dark_background": layout in ("forest", "hangar")},
        seed=seed,
    )
