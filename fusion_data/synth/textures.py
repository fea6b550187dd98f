"""Procedural textures: tileable noise, tiled ground images and surface patterns.

Textures give the camera something to see (edges, clutter, facades) at no
cost to the LiDAR, which only reads a reflectivity per surface. Everything is
a deterministic function of coordinates and a seed.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from fusion_data.synth.shapes import Material


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Pseudo-random values in [0, 1) for integer lattice points (a 32-bit integer hash)."""
    h = (ix.astype(np.uint32) * np.uint32(0x8DA6B343)) ^ (iy.astype(np.uint32) * np.uint32(0xD8163841))
    h ^= iz.astype(np.uint32) * np.uint32(0xCB1AB31F)
    h ^= np.uint32(seed & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x5BD1E995)
    h ^= h >> np.uint32(15)
    return h.astype(np.float32) / np.float32(2**32)


def fractal_image(rng: np.random.Generator, size: int, beta: float = 2.0, max_cycles: float | None = None) -> np.ndarray:
    """Seamlessly tileable fractal noise (size, size) in [0, 1].

    White noise shaped in the Fourier domain to a 1/f^beta power spectrum
    (larger beta: smoother), optionally cut off above ``max_cycles`` cycles per
    tile. Periodic by construction, so tiled ground shows no seams.
    """
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size) * size
    fr = np.hypot(f[:, None], f[None, :])
    gain = np.zeros_like(fr)
    gain[fr > 0] = fr[fr > 0] ** (-beta / 2)
    if max_cycles is not None:
        gain[fr > max_cycles] = 0.0
    img = np.real(np.fft.ifft2(np.fft.fft2(white) * gain)).astype(np.float32)
    lo, hi = np.percentile(img, [1, 99])
    return np.clip((img - lo) / max(hi - lo, 1e-6), 0, 1)


class GroundTexture:
    """A tiled colour image on the ground plane with a mipmap pyramid against aliasing.

    All mip levels live in one flat array, so sampling any mix of levels is a
    single gather.

    Args:
        image: (S, S, 3) linear RGB albedo, S a power of two.
        metres: side length in metres covered by one tile.
    """

    def __init__(self, image: np.ndarray, metres: float) -> None:
        levels = [image.astype(np.float32)]
        while levels[-1].shape[0] > 8:
            levels.append(cv2.pyrDown(levels[-1]))
        self.sizes = np.array([lv.shape[0] for lv in levels], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes**2)[:-1]]).astype(np.int64)
        self.flat = np.concatenate([lv.reshape(-1, 3) for lv in levels])
        self.metres = metres
        self.texel = metres / image.shape[0]

    def sample(self, xy: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) at ground points ``xy`` (N, 2) seen with a pixel footprint (metres) each."""
        level = np.log2(np.maximum(footprint / self.texel, 1.0))
        level = np.minimum(np.rint(level), len(self.sizes) - 1).astype(np.int64)
        n = self.sizes[level]
        uv = xy / self.metres
        iu = np.floor(uv[:, 0] * n).astype(np.int64) % n
        iv = np.floor(uv[:, 1] * n).astype(np.int64) % n
        return self.flat[self.offsets[level] + iv * n + iu]


#: Texels per unit of texture coordinate in the surface noise image; features are about one unit.
_NOISE_TEXELS = 32


@lru_cache(maxsize=1)
def _surface_noise_image() -> np.ndarray:
    """The fixed tileable noise image all surface textures sample (256 x 256, 8 units per tile)."""
    return fractal_image(np.random.default_rng(20240601), 256, beta=2.4)


def surface_uv(kind: str, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """2D texture coordinates (metres on the surface) of local points ``p`` with normals ``n``."""
    if kind == "box":
        axis = np.argmax(np.abs(n), axis=1)
        u = np.where(axis == 0, p[:, 1], p[:, 0])
        v = np.where(axis == 2, p[:, 1], p[:, 2])
        return np.stack([u, v], axis=1)
    radius = np.hypot(p[:, 0], p[:, 1])
    around = np.arctan2(p[:, 1], p[:, 0]) * np.maximum(radius, 0.05)
    if kind == "cylinder":
        cap = np.abs(n[:, 2]) > 0.5
        return np.stack([np.where(cap, p[:, 0], around), np.where(cap, p[:, 1], p[:, 2])], axis=1)
    return np.stack([around, p[:, 2]], axis=1)


def surface_noise(uv: np.ndarray, offset: int) -> np.ndarray:
    """Smooth noise in [0, 1] at texture coordinates ``uv`` (N, 2); ``offset`` decorrelates shapes."""
    image = _surface_noise_image()
    size = image.shape[0]
    shift = (offset * 7919) % (size * size)
    iu = (np.floor(uv[:, 0] * _NOISE_TEXELS).astype(np.int64) + shift) % size
    iv = (np.floor(uv[:, 1] * _NOISE_TEXELS).astype(np.int64) + shift // size) % size
    return image[iv, iu]


def surface_albedo(material: Material, kind: str, p: np.ndarray, n: np.ndarray, offset: int) -> np.ndarray:
    """Albedo (N, 3) of ``material`` on a shape of ``kind`` at local points ``p`` with normals ``n``."""
    base = np.asarray(material.color, np.float32)
    s = material.scale
    tex = material.texture
    if tex == "none" or len(p) == 0:
        return np.broadcast_to(base, (len(p), 3)).copy()
    if tex == "stripes":
        band = (np.floor(p[:, 2] / s + 1e3) % 2).astype(np.float32)
        return base * (0.55 + 0.45 * band)[:, None]
    if tex == "windows":
        return base * facade_pattern(p, n, s)[:, None]
    uv = surface_uv(kind, p, n)
    if tex == "noise":
        return base * (0.75 + 0.5 * surface_noise(uv / s, offset))[:, None]
    if tex == "leaves":
        v = 0.6 * surface_noise(uv / s, offset) + 0.4 * surface_noise(uv / (0.3 * s), offset + 1)
        return base * (0.45 + 1.1 * v)[:, None]
    if tex == "bark":
        v = surface_noise(uv * np.array([8.0, 0.7], np.float32) / s, offset)
        return base * (0.6 + 0.7 * v)[:, None]
    raise ValueError(f"unknown texture {tex!r}")


def facade_pattern(p: np.ndarray, n: np.ndarray, spacing: float) -> np.ndarray:
    """Brightness factor of a building facade: dark window panes on a wall, none on the roof."""
    along = np.where(np.abs(n[:, 0]) > 0.5, p[:, 1], p[:, 0])
    u = np.mod(along / spacing, 1.0)
    v = np.mod(p[:, 2] / (1.2 * spacing), 1.0)
    window = (u > 0.25) & (u < 0.75) & (v > 0.35) & (v < 0.8) & (np.abs(n[:, 2]) < 0.5)
    return np.where(window, 0.25, 1.0).astype(np.float32)


def lit_windows(p: np.ndarray, n: np.ndarray, spacing: float, fraction: float, seed: int) -> np.ndarray:
    """Which facade points are panes of windows lit at night (a ``fraction`` of them, fixed per window)."""
    pane = facade_pattern(p, n, spacing) < 0.5
    cell = np.floor(p / np.array([spacing, spacing, 1.2 * spacing], np.float32)).astype(np.int64)
    return pane & (_hash(cell[:, 0], cell[:, 1], cell[:, 2], seed) < fraction)
