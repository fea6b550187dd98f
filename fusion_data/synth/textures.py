"""Texture images: tileable fractal noise, the ground's mipmapped colour atlas, the surface noise.

Textures give the camera something to see (edges, clutter, facades) at no
cost to the LiDAR, which only reads a reflectivity per surface. The shader
(``shader.py``) samples these images; the patterns themselves (facades,
stripes, bark, leaves) are functions of surface coordinates there.
Everything is a deterministic function of a seed.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np


def fractal_image(rng: np.random.Generator, size: int, beta: float = 2.0,
                  max_cycles: float | None = None) -> np.ndarray:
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

    All mip levels live in one flat array (``flat``; level k is ``sizes[k]``
    texels square and starts at ``offsets[k]``), the form the shader reads.

    Args:
        image: (S, S, 3) linear RGB albedo, S a power of two.
        metres: side length in metres covered by one tile.
    """

    def __init__(self, image: np.ndarray, metres: float) -> None:
        levels: list[np.ndarray] = [image.astype(np.float32)]
        while levels[-1].shape[0] > 8:
            levels.append(cv2.pyrDown(levels[-1]))
        self.sizes = np.array([lv.shape[0] for lv in levels], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes**2)[:-1]]).astype(np.int64)
        self.flat = np.concatenate([lv.reshape(-1, 3) for lv in levels])
        self.metres = metres
        self.texel = metres / image.shape[0]


@lru_cache(maxsize=1)
def surface_noise_image() -> np.ndarray:
    """The fixed tileable noise image that all surface textures sample (256 x 256, float32)."""
    return fractal_image(np.random.default_rng(20240601), 256, beta=2.4)
