"""The compiled ray kernels against the numpy reference intersections of shapes.py.

(test_shapes.py checks the numpy reference itself against brute-force ray
marching, so the chain is kernel == numpy == brute force.)
"""

from __future__ import annotations

import numpy as np
import pytest

from fusion_data.preprocess.geometry import quat_to_rot
from fusion_data.synth import kernels
from fusion_data.synth.shapes import INTERSECT, NORMAL

KINDS = ("box", "cylinder", "ellipsoid")


def _random_shapes(rng: np.random.Generator, n: int):
    kinds = rng.choice(KINDS, n)
    size = rng.uniform(0.1, 1.5, (n, 3))
    size[kinds == "cylinder", 1] = size[kinds == "cylinder", 0]
    R = quat_to_rot(rng.normal(size=(n, 4)))
    t = rng.uniform(-4, 4, (n, 3))
    return kinds, size, R, t


def _reference(o, d, kinds, size, R, t):
    """Closest hit per ray, its shape and |cos incidence|, with the numpy functions."""
    best = np.full(len(d), np.inf)
    which = np.full(len(d), -1)
    cos = np.zeros(len(d))
    for s, (kind, sz, Rs, ts) in enumerate(zip(kinds, size, R, t, strict=True)):
        o_l = (o - ts) @ Rs
        d_l = d @ Rs
        tt = INTERSECT[kind](o_l, d_l, sz)
        win = tt < best
        best[win], which[win] = tt[win], s
        if win.any():
            p = o_l[win] + tt[win, None] * d_l[win]
            cos[win] = np.abs(np.einsum("ij,ij->i", NORMAL[kind](p, sz), d_l[win]))
    return best, which, cos


@pytest.mark.parametrize("seed", range(4))
def test_cast_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    kinds, size, R, t = _random_shapes(rng, 12)
    o = rng.uniform(-8, 8, (4000, 3))
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radius = np.array([np.linalg.norm(s) for s in size])  # a sphere around every kind
    best = np.full(len(d), np.inf)
    idx = np.full(len(d), -1, np.int32)
    cos = np.zeros(len(d))
    kernels.cast(o, d, np.array([kernels.KIND[k] for k in kinds]), R, t, size, radius,
                 np.arange(len(kinds), dtype=np.int32), best, idx, cos)
    ref_t, ref_idx, ref_cos = _reference(o, d, kinds, size, R, t)
    hit = np.isfinite(ref_t)
    assert hit.sum() > 200
    assert np.array_equal(np.isfinite(best), hit)
    np.testing.assert_allclose(best[hit], ref_t[hit], rtol=1e-12, atol=1e-12)
    assert np.array_equal(idx[hit], ref_idx[hit])
    np.testing.assert_allclose(cos[hit], ref_cos[hit], atol=1e-9)


def test_cast_keeps_closer_earlier_hits():
    """A shape behind what the ray already hit does not replace it."""
    o = np.zeros((1, 3))
    d = np.array([[1.0, 0.0, 0.0]])
    best = np.array([2.0])
    idx = np.array([7], np.int32)
    cos = np.array([0.5])
    kernels.cast(o, d, np.array([0]), np.eye(3)[None], np.array([[5.0, 0, 0]]), np.ones((1, 3)), np.array([2.0]),
                 np.array([3], np.int32), best, idx, cos)
    assert (best[0], idx[0], cos[0]) == (2.0, 7, 0.5)
    best[0] = 10.0
    kernels.cast(o, d, np.array([0]), np.eye(3)[None], np.array([[5.0, 0, 0]]), np.ones((1, 3)), np.array([2.0]),
                 np.array([3], np.int32), best, idx, cos)
    assert (best[0], idx[0], cos[0]) == (4.0, 3, 1.0)


@pytest.mark.parametrize("kind", KINDS)
def test_depth_test_matches_numpy(kind):
    rng = np.random.default_rng(5)
    size = np.array([0.6, 0.6, 0.4]) if kind == "cylinder" else np.array([0.6, 0.3, 0.4])
    R = quat_to_rot(rng.normal(size=4))
    centre = np.array([0.2, -0.1, 3.0])
    cam = np.array([0.0, 0.0, 0.0])
    rows, cols = 60, 80
    D = rng.normal(size=(rows, cols, 3)) * [0.2, 0.2, 0.0] + [0.0, 0.0, 1.0]
    D = (D / np.linalg.norm(D, axis=2, keepdims=True)).astype(np.float32)
    depth = np.full((rows, cols), 50.0, np.float32)
    depth[:, :10] = 1.0  # something closer already fills the left columns
    index = np.zeros((rows, cols), np.int16)
    silhouette = np.zeros((rows, cols), bool)
    o_l = R.T @ (cam - centre)
    won = kernels.depth_test(D, 5, 55, 0, 70, o_l, R, size, kernels.KIND[kind], depth, index, 9, silhouette, True)
    ref = INTERSECT[kind](o_l, D.astype(np.float64).reshape(-1, 3) @ R, size).reshape(rows, cols)
    inside = np.zeros((rows, cols), bool)
    inside[5:55, :70] = True
    hit = np.isfinite(ref) & inside
    assert won and hit.sum() > 50
    assert np.array_equal(silhouette, hit)  # every hit is marked, closer or not
    closer = hit & (ref < np.where(np.arange(cols) < 10, 1.0, 50.0)[None, :])
    assert np.array_equal(index == 9, closer)
    np.testing.assert_allclose(depth[closer], ref[closer], rtol=1e-6)
    untouched = ~closer
    assert np.all((depth[untouched] == 50.0) | (depth[untouched] == 1.0))


def test_depth_test_without_silhouette_leaves_the_dummy_alone():
    D = np.tile(np.array([0, 0, 1], np.float32), (4, 4, 1))
    depth = np.full((4, 4), np.inf, np.float32)
    index = np.zeros((4, 4), np.int16)
    dummy = np.zeros((1, 1), bool)
    won = kernels.depth_test(D, 0, 4, 0, 4, np.array([0, 0, -5.0]), np.eye(3), np.ones(3), 0, depth, index, 2,
                             dummy, False)
    assert won and np.all(depth == 4.0) and np.all(index == 2) and not dummy.any()
