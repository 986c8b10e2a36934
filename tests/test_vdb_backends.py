"""The Warp (CPU) rasterisers agree with the float64 numpy reference: same voxels (up to
float32 rounding exactly on the band edge) and values within float32 precision."""

from __future__ import annotations

import numpy as np
import pytest

from wick.io import vdb_out

pytest.importorskip("warp")


def _wavy_sheet(n=21, h=0.01):
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    p = np.stack([ii.ravel() * h, 0.03 * np.sin(ii.ravel() * 0.5) + 0.02 * np.cos(jj.ravel() * 0.7), jj.ravel() * h], 1)
    a = (ii[:-1, :-1] * n + jj[:-1, :-1]).ravel()
    tri = np.concatenate([np.stack([a, a + n, a + n + 1], 1), np.stack([a, a + n + 1, a + 1], 1)])
    return p, tri


def _match(ka, kb):
    common, ia, ib = np.intersect1d(ka, kb, return_indices=True)
    return common, ia, ib


def test_wetness_warp_matches_numpy():
    p, tri = _wavy_sheet()
    w = np.random.default_rng(1).uniform(-0.3, 1.6, len(p))
    iw, vw, dw = vdb_out.rasterize_wetness(p, tri, w, 0.004, 3.0, 1.18, backend="warp")
    i_n, vn, dn = vdb_out.rasterize_wetness(p, tri, w, 0.004, 3.0, 1.18, backend="numpy")
    kw, kn = vdb_out._voxel_keys(iw), vdb_out._voxel_keys(i_n)
    common, a, b = _match(kw, kn)
    assert len(common) >= 0.999 * max(len(kw), len(kn))
    # voxels in only one of them lie on the band edge (distance = band to float32 rounding)
    odd = np.concatenate([dw[~np.isin(kw, common)], dn[~np.isin(kn, common)]])
    np.testing.assert_allclose(odd, 0.012, rtol=1e-5)
    np.testing.assert_allclose(dw[a], dn[b], atol=1e-6)
    dv = np.abs(vw[a] - vn[b])
    # equal distances to two faces (to float32 rounding) may pick a different closest point:
    # a handful of voxels differ slightly, all others agree to float32 precision
    assert np.mean(dv <= 1e-4) > 0.999 and dv.max() < 0.01
    assert vw.max() <= 1.18 + 1e-6 and vw.min() >= 0.0


def test_liquid_warp_matches_numpy():
    rng = np.random.default_rng(2)
    x = rng.uniform(0, 0.1, (300, 3))
    r = rng.uniform(0.002, 0.006, 300)
    iw, sw = vdb_out.rasterize_liquid(x, r, 0.003, 3.0, backend="warp")
    i_n, sn = vdb_out.rasterize_liquid(x, r, 0.003, 3.0, backend="numpy")
    kw, kn = vdb_out._voxel_keys(iw), vdb_out._voxel_keys(i_n)
    common, a, b = _match(kw, kn)
    assert len(common) >= 0.999 * max(len(kw), len(kn))
    np.testing.assert_allclose(sw[a], sn[b], atol=1e-6)


def test_candidate_voxels_tiles_equal_one_block():
    rng = np.random.default_rng(3)
    lo = rng.integers(-40, 40, (50, 3))
    hi = lo + rng.integers(0, 3, (50, 3))
    one = vdb_out.candidate_voxels(lo, hi, 3)
    tiled = vdb_out.candidate_voxels(lo, hi, 3, max_cells=20 ** 3)  # many small tiles
    np.testing.assert_array_equal(one, tiled)
    # reference: union of the dilated boxes
    _, ref = vdb_out._box_voxels(lo - 3, hi + 3)
    ref = np.unique(ref, axis=0)
    assert len(one) == len(ref)
    assert set(map(tuple, one.tolist())) == set(map(tuple, ref.tolist()))
