"""The camera's per-pixel shading as one compiled loop (numba).

For every ray sample the depth pass has resolved (closest shape and
distance), the shader evaluates the surface (local point, normal, procedural
texture, ground texture with mip level) and the light (sky, sun with a
Blinn-Phong highlight, street lamp with a broad glossy lobe, emission, haze)
and writes linear radiance. Doing this per pixel in one loop avoids the dozens
of whole-image temporaries the same arithmetic needs in numpy.

Inputs are plain arrays so the kernel compiles once: the scene's shape table
(``scene.ShapeTable``, with world poses for the frame), the ground texture
atlas, the surface noise image, and the lighting packed by
:func:`pack_lighting`.
"""

from __future__ import annotations

import math

import numpy as np

from fusion_data.compiled import kernel
from fusion_data.synth.kernels import normal

#: Texture codes of :class:`~fusion_data.synth.shapes.Material` names.
TEXTURE = {"none": 0, "noise": 1, "leaves": 2, "bark": 3, "stripes": 4, "windows": 5}
_NOISE_TEXELS = 32.0  # noise image texels per unit of texture coordinate
_LIT_WINDOW = (0.5, 0.38, 0.2)
_CLOUD = (0.85, 0.86, 0.88)
HAZE_M = 350.0


def pack_lighting(light: object) -> np.ndarray:
    """The scenario's :class:`~fusion_data.synth.world.Lighting` as the float array the kernel reads.

    Layout: sun_dir 0:3, sun 3:6, ambient 6:9, sky_zenith 9:12, sky_horizon 12:15,
    lamp_pos 15:18, lamp 18:21, has_lamp 21, clouds 22, lit_windows 23, haze 24.
    """
    lamp_pos = light.lamp_pos if light.lamp_pos is not None else np.zeros(3)  # type: ignore[attr-defined]
    return np.concatenate([
        light.sun_dir, light.sun, light.ambient, light.sky_zenith, light.sky_horizon,  # type: ignore[attr-defined]
        lamp_pos, light.lamp,  # type: ignore[attr-defined]
        [float(light.lamp_pos is not None), light.clouds, light.lit_windows,  # type: ignore[attr-defined]
         float(np.any(light.sun > 0))],  # type: ignore[attr-defined]
    ]).astype(np.float64)


@kernel(inline="always")
def _hash01(ix: int, iy: int, iz: int, seed: int) -> float:
    """Pseudo-random value in [0, 1) for an integer lattice point (32-bit integer hash)."""
    m = 0xFFFFFFFF
    h = ((ix & m) * 0x8DA6B343) & m
    h ^= ((iy & m) * 0xD8163841) & m
    h ^= ((iz & m) * 0xCB1AB31F) & m
    h ^= seed & m
    h ^= h >> 13
    h = (h * 0x5BD1E995) & m
    h ^= h >> 15
    return h / 4294967296.0


@kernel(inline="always")
def _noise(img: np.ndarray, u: float, v: float, offset: int) -> float:
    size = img.shape[0]
    shift = (offset * 7919) % (size * size)
    iu = (math.floor(u * _NOISE_TEXELS) + shift) % size
    iv = (math.floor(v * _NOISE_TEXELS) + shift // size) % size
    return img[iv, iu]


@kernel(inline="always")
def _pattern(tex: int, kind: int, px: float, py: float, pz: float, nx: float, ny: float, nz: float,
             scale: float, offset: int, noise: np.ndarray) -> float:
    """Brightness factor of a procedural texture at a local surface point."""
    if tex == 0:
        return 1.0
    if tex == 4:  # stripes along z
        return 0.55 + 0.45 * (math.floor(pz / scale + 1e3) % 2)
    if tex == 5:  # facade: dark window panes on walls, none on roofs
        along = py if abs(nx) > 0.5 else px
        u = (along / scale) % 1.0
        v = (pz / (1.2 * scale)) % 1.0
        pane = 0.25 < u < 0.75 and 0.35 < v < 0.8 and abs(nz) < 0.5
        return 0.25 if pane else 1.0
    # texture coordinates on the surface (metres)
    if kind == 0:
        ax, ay, az = abs(nx), abs(ny), abs(nz)
        axis = 0 if (ax >= ay and ax >= az) else (1 if ay >= az else 2)
        u = py if axis == 0 else px
        v = py if axis == 2 else pz
    else:
        radius = max(math.sqrt(px * px + py * py), 0.05)
        if kind == 1 and abs(nz) > 0.5:
            u, v = px, py
        else:
            u, v = math.atan2(py, px) * radius, pz
    if tex == 1:
        return 0.75 + 0.5 * _noise(noise, u / scale, v / scale, offset)
    if tex == 2:
        a = _noise(noise, u / scale, v / scale, offset)
        b = _noise(noise, u / (0.3 * scale), v / (0.3 * scale), offset + 1)
        return 0.45 + 1.1 * (0.6 * a + 0.4 * b)
    return 0.6 + 0.7 * _noise(noise, u * 8.0 / scale, v * 0.7 / scale, offset)  # bark


@kernel(nogil=True)
def shade(D: np.ndarray, depth: np.ndarray, index: np.ndarray, o: np.ndarray,
          kind: np.ndarray, R: np.ndarray, T: np.ndarray, size: np.ndarray, mat: np.ndarray,
          noise: np.ndarray, atlas: np.ndarray, atlas_sizes: np.ndarray, atlas_offsets: np.ndarray,
          ground_metres: float, texel: float, pixel_angle: float, clouds_img: np.ndarray,
          L: np.ndarray, out: np.ndarray) -> None:
    """Radiance of every sample into ``out`` (rows, cols, 3).

    ``D`` world ray directions, ``depth`` and ``index`` from the depth pass
    (index -1 sky, 0 ground, k shape k of the table), ``o`` the camera
    centre, ``pixel_angle`` the angle one sample subtends (for the ground's
    mip level), ``L`` the packed lighting.
    """
    rows, cols = index.shape
    has_sun = L[24] > 0.0
    has_lamp = L[21] > 0.0
    n_levels = atlas_sizes.shape[0]
    cloud_n = clouds_img.shape[0]
    for r in range(rows):
        for c in range(cols):
            dx, dy, dz = D[r, c, 0], D[r, c, 1], D[r, c, 2]
            k = index[r, c]
            if k < 0:  # sky: gradient by elevation, clouds by direction
                elev = min(max(dz, 0.0), 1.0)
                mix = math.sqrt(elev)
                cr = L[12] * (1 - mix) + L[9] * mix
                cg = L[13] * (1 - mix) + L[10] * mix
                cb = L[14] * (1 - mix) + L[11] * mix
                cover_amount = L[22]
                if cover_amount > 0:
                    az = (math.atan2(dy, dx) / (2 * math.pi) + 0.5) * cloud_n
                    ev = min(elev * 4.0, 0.999) * cloud_n
                    cv = clouds_img[int(ev) % cloud_n, int(az) % cloud_n]
                    cover = min(max((cv - (1 - cover_amount)) / max(cover_amount, 1e-3), 0.0), 1.0)
                    cr = cr * (1 - 0.8 * cover) + 0.8 * cover * _CLOUD[0]
                    cg = cg * (1 - 0.8 * cover) + 0.8 * cover * _CLOUD[1]
                    cb = cb * (1 - 0.8 * cover) + 0.8 * cover * _CLOUD[2]
                out[r, c, 0], out[r, c, 1], out[r, c, 2] = cr, cg, cb
                continue
            t = depth[r, c]
            wx, wy, wz = o[0] + t * dx, o[1] + t * dy, o[2] + t * dz
            er = eg = eb = 0.0
            spec = 0.0
            if k == 0:  # ground: mip level from the sample's footprint
                nx, ny, nz = 0.0, 0.0, 1.0
                footprint = t * pixel_angle / math.sqrt(max(abs(dz), 0.02))
                level = math.floor(math.log2(max(footprint / texel, 1.0)) + 0.5)
                level = min(level, n_levels - 1)
                n = atlas_sizes[level]
                iu = math.floor(wx / ground_metres * n) % n
                iv = math.floor(wy / ground_metres * n) % n
                j = atlas_offsets[level] + iv * n + iu
                ar, ag, ab = atlas[j, 0], atlas[j, 1], atlas[j, 2]
            else:
                Rk = R[k]
                qx, qy, qz = wx - T[k, 0], wy - T[k, 1], wz - T[k, 2]
                px = Rk[0, 0] * qx + Rk[1, 0] * qy + Rk[2, 0] * qz
                py = Rk[0, 1] * qx + Rk[1, 1] * qy + Rk[2, 1] * qz
                pz = Rk[0, 2] * qx + Rk[1, 2] * qy + Rk[2, 2] * qz
                s0, s1, s2 = size[k, 0], size[k, 1], size[k, 2]
                lx, ly, lz = normal(kind[k], px, py, pz, s0, s1, s2)
                nx = Rk[0, 0] * lx + Rk[0, 1] * ly + Rk[0, 2] * lz
                ny = Rk[1, 0] * lx + Rk[1, 1] * ly + Rk[1, 2] * lz
                nz = Rk[2, 0] * lx + Rk[2, 1] * ly + Rk[2, 2] * lz
                m = mat[k]
                tex, scale, offset = int(m[3]), m[4], int(m[7])
                f = _pattern(tex, kind[k], px, py, pz, lx, ly, lz, scale, offset, noise)
                ar, ag, ab = m[0] * f, m[1] * f, m[2] * f
                spec = m[5]
                er, eg, eb = m[6] * m[0], m[6] * m[1], m[6] * m[2]
                if tex == 5 and L[23] > 0 and f < 0.5:  # some window panes are lit at night
                    cx = math.floor(px / scale)
                    cy = math.floor(py / scale)
                    cz = math.floor(pz / (1.2 * scale))
                    if _hash01(cx, cy, cz, offset) < L[23]:
                        er += _LIT_WINDOW[0]
                        eg += _LIT_WINDOW[1]
                        eb += _LIT_WINDOW[2]
            amb = 0.6 + 0.4 * nz
            cr, cg, cb = ar * amb * L[6], ag * amb * L[7], ab * amb * L[8]
            if has_sun:
                ndl = max(nx * L[0] + ny * L[1] + nz * L[2], 0.0)
                cr += ar * ndl * L[3]
                cg += ag * ndl * L[4]
                cb += ab * ndl * L[5]
                if spec > 0 and ndl > 0:
                    hx, hy, hz = L[0] - dx, L[1] - dy, L[2] - dz
                    hn = math.sqrt(hx * hx + hy * hy + hz * hz)
                    hi = spec * max((nx * hx + ny * hy + nz * hz) / hn, 0.0) ** 48
                    cr += hi * L[3]
                    cg += hi * L[4]
                    cb += hi * L[5]
            if has_lamp:
                lx, ly, lz = L[15] - wx, L[16] - wy, L[17] - wz
                dist2 = max(lx * lx + ly * ly + lz * lz, 0.25)
                inv = 1.0 / math.sqrt(dist2)
                lx, ly, lz = lx * inv, ly * inv, lz * inv
                ndl = max(nx * lx + ny * ly + nz * lz, 0.0)
                cr += ar * ndl / dist2 * L[18]
                cg += ag * ndl / dist2 * L[19]
                cb += ab * ndl / dist2 * L[20]
                if spec > 0 and ndl > 0:
                    # a broad glossy lobe: the lamp's reflection on shells and rotors makes
                    # the target stand out at night, as the paper observes for its LL subset
                    hx, hy, hz = lx - dx, ly - dy, lz - dz
                    hn = math.sqrt(hx * hx + hy * hy + hz * hz)
                    glint = 4.0 * spec * max((nx * hx + ny * hy + nz * hz) / hn, 0.0) ** 12 / dist2
                    cr += glint * L[18]
                    cg += glint * L[19]
                    cb += glint * L[20]
            cr += er
            cg += eg
            cb += eb
            if has_sun:  # aerial haze towards the horizon colour
                fog = math.exp(-t / HAZE_M)
                cr = cr * fog + L[12] * (1 - fog)
                cg = cg * fog + L[13] * (1 - fog)
                cb = cb * fog + L[14] * (1 - fog)
            out[r, c, 0], out[r, c, 1], out[r, c, 2] = cr, cg, cb
