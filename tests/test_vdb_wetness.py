"""Wetness volumes: OpenVDB files read back with the right grid, class, transform, metadata;
voxels only within the band around the cloth, values = the saturation of the closest cloth
point (exact analytic reference for a flat sheet with saturation linear in x), never above
s_max."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_lighting_synth as S  # noqa: E402

from wick.io import vdb_out  # noqa: E402

pytestmark = pytest.mark.skipif(not vdb_out.have_openvdb(), reason="OpenVDB not installed")

HALF_TOL = 2e-3  # half floats: 11-bit mantissa, relative 2^-11 ~ 5e-4, values <= ~1.2


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    from wick.pipeline.export_volumes import export_volumes

    out = tmp_path_factory.mktemp("wet") / "shot"
    S.make_shot(out)
    res = export_volumes(out)
    return out, res


def test_closest_point_on_triangle_exact_cases():
    a, b, c = np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.0, 1, 0]])
    pts = np.array([
        [0.2, 0.3, 0.7],     # above the interior: distance = height, bary = (0.5, 0.2, 0.3)
        [-1.0, -1.0, 0.0],   # beyond vertex a
        [0.5, -2.0, 1.0],    # beyond edge ab at t = 0.5
        [1.0, 1.0, 0.0],     # beyond edge bc at its midpoint
    ])
    d, w = vdb_out.closest_points_on_triangles(pts, np.repeat(a, 4, 0), np.repeat(b, 4, 0), np.repeat(c, 4, 0))
    np.testing.assert_allclose(d, [0.7, np.sqrt(2.0), np.sqrt(5.0), np.sqrt(0.5)], rtol=1e-12)
    np.testing.assert_allclose(w, [[0.5, 0.2, 0.3], [1, 0, 0], [0.5, 0.5, 0], [0, 0.5, 0.5]], atol=1e-12)


def test_closest_point_matches_dense_sampling():
    rng = np.random.default_rng(3)
    tri = rng.normal(size=(40, 3, 3))
    p = rng.normal(size=(40, 3)) * 2
    d, w = vdb_out.closest_points_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    q = np.einsum("ki,kij->kj", w, tri)  # the reported closest point
    np.testing.assert_allclose(np.linalg.norm(p - q, axis=1), d, rtol=1e-10)
    assert np.all(w >= -1e-12) and np.allclose(w.sum(1), 1.0)
    # brute force over a fine barycentric lattice: nothing on the triangle is closer
    n = 60
    u, v = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = u + v <= n
    bu, bv = u[keep] / n, v[keep] / n
    bw = np.stack([1 - bu - bv, bu, bv], 1)
    samples = np.einsum("si,kij->ksj", bw, tri)
    dmin = np.linalg.norm(samples - p[:, None], axis=2).min(1)
    assert np.all(d <= dmin + 1e-12)
    edge = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1).max() + np.linalg.norm(tri[:, 2] - tri[:, 0], axis=1).max()
    assert np.all(dmin - d <= edge / n)


def test_wetness_files_grids_and_metadata(shot):
    out, res = shot
    vdb = vdb_out.openvdb_module()
    names = sorted(p.name for p in (out / "vdb").glob("*.wetness.*.vdb"))
    assert names == [f"{S.SHOT}.wetness.{f:04d}.vdb" for f in S.FRAMES]  # own frame numbers, no gaps
    for f in S.FRAMES:
        grids, fmeta = vdb_out.read_vdb(out / "vdb" / f"{S.SHOT}.wetness.{f:04d}.vdb")
        assert list(grids) == ["wetness"]
        g = grids["wetness"]
        assert g.gridClass == vdb.GridClass.FOG_VOLUME
        assert g.background == 0.0
        assert g.metadata["is_saved_as_half_float"] is True
        assert g.transform.isLinear
        vs = S.VOXEL / S.MPU  # 0.5 cm voxels in the cm output frame
        np.testing.assert_allclose(g.transform.voxelSize(), (vs, vs, vs), rtol=1e-12)
        np.testing.assert_allclose(g.transform.indexToWorld((2, -3, 4)), (2 * vs, -3 * vs, 4 * vs), rtol=1e-12)
        for m in (g.metadata, fmeta):
            assert m["creator"] == "wick" and m["shot"] == S.SHOT and m["frame"] == f
            assert m["meters_per_unit"] == pytest.approx(S.MPU) and m["up_axis"] == S.UP
            assert m["units"] == "0.01 m"
            assert m["s_max"] == pytest.approx(S.S_MAX)


@pytest.mark.parametrize("frame", S.FRAMES)
def test_wetness_voxels_in_band_and_equal_closest_saturation(shot, frame):
    out, _ = shot
    grids, _ = vdb_out.read_vdb(out / "vdb" / f"{S.SHOT}.wetness.{frame:04d}.vdb")
    ijk, val = vdb_out.grid_voxels(grids["wetness"])
    vs = S.VOXEL / S.MPU
    band = S.BAND * vs
    c = ijk.astype(np.float64) * vs
    # the sheet in the output frame (cm, Z-up): x in [-10, 10], y in [-10, 10], z = height
    lo, hi = np.array([S.X0, -(S.Z0 + S.SIZE)]) / S.MPU, np.array([S.X0 + S.SIZE, -S.Z0]) / S.MPU
    z = S.cloth_height(frame) / S.MPU
    cxy = np.clip(c[:, :2], lo, hi)  # closest point of the rectangle
    dist = np.sqrt(((c[:, :2] - cxy) ** 2).sum(1) + (c[:, 2] - z) ** 2)
    assert len(val) > 1000
    assert dist.max() <= band * (1 + 1e-5)  # only within the band
    assert val.max() <= S.S_MAX + 1e-6 and val.min() > 0.0  # clamped to [0, s_max], zeros inactive
    expect = np.clip(S.wetness_of_x(cxy[:, 0] * S.MPU, frame), 0.0, S.S_MAX)
    np.testing.assert_allclose(val, expect, atol=HALF_TOL)
    assert np.any(np.isclose(val, S.S_MAX, atol=HALF_TOL))  # the clamp is reached
    # completeness: every voxel strictly inside the band with positive saturation is active
    rng_i = np.arange(np.floor((lo[0] - band) / vs), np.ceil((hi[0] + band) / vs) + 1)
    rng_j = np.arange(np.floor((lo[1] - band) / vs), np.ceil((hi[1] + band) / vs) + 1)
    rng_k = np.arange(np.floor((z - band) / vs), np.ceil((z + band) / vs) + 1)
    G = np.stack(np.meshgrid(rng_i, rng_j, rng_k, indexing="ij"), -1).reshape(-1, 3)
    gc = G * vs
    gxy = np.clip(gc[:, :2], lo, hi)
    gd = np.sqrt(((gc[:, :2] - gxy) ** 2).sum(1) + (gc[:, 2] - z) ** 2)
    gs = np.clip(S.wetness_of_x(gxy[:, 0] * S.MPU, frame), 0.0, S.S_MAX)
    want = (gd < band * (1 - 1e-5)) & (gs > 1e-3)
    have = {tuple(v) for v in ijk.tolist()}
    assert all(tuple(v) in have for v in G[want].astype(int).tolist())


def test_rasterize_wetness_is_deterministic_and_clamps():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    tri = np.array([[0, 1, 2]])
    ijk, val, dist = vdb_out.rasterize_wetness(pts, tri, [5.0, -1.0, 0.5], 0.1, 2.0, s_max=1.18)
    ijk2, val2, _ = vdb_out.rasterize_wetness(pts, tri, [5.0, -1.0, 0.5], 0.1, 2.0, s_max=1.18)
    assert np.array_equal(ijk, ijk2) and np.array_equal(val, val2)
    assert val.max() == pytest.approx(1.18) and val.min() == 0.0
    assert dist.max() <= 0.2 * (1 + 1e-6)
    # the voxel at vertex 0 carries vertex 0's saturation (clamped)
    k = np.flatnonzero((ijk == [0, 0, 0]).all(1))[0]
    assert val[k] == pytest.approx(1.18) and dist[k] == 0.0
