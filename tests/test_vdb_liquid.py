"""Liquid volumes: `surface` narrow-band level set of the union of the particle spheres (each
with its own radius) and `density` fog, checked voxel by voxel against the exact signed
distance; negative at every particle centre, +background far away."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_lighting_synth as S  # noqa: E402

from wick.io import vdb_out  # noqa: E402

pytestmark = pytest.mark.skipif(not vdb_out.have_openvdb(), reason="OpenVDB not installed")


def exact_sdf(c, x, r):
    """min_i |c - x_i| - r_i, brute force over all particles."""
    d = np.linalg.norm(c[:, None, :] - x[None, :, :], axis=2) - r[None, :]
    return d.min(1)


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    from wick.pipeline.export_volumes import export_volumes

    out = tmp_path_factory.mktemp("liq") / "shot"
    S.make_shot(out)
    export_volumes(out)
    return out


@pytest.mark.parametrize("frame", S.FRAMES)
def test_liquid_grids_read_back_and_match_the_exact_sdf(shot, frame):
    vdb = vdb_out.openvdb_module()
    grids, fmeta = vdb_out.read_vdb(shot / "vdb" / f"{S.SHOT}.liquid.{frame:04d}.vdb")
    assert sorted(grids) == ["density", "surface"]
    surf, dens = grids["surface"], grids["density"]
    vs = S.VOXEL / S.MPU
    bg = S.BAND * vs
    assert surf.gridClass == vdb.GridClass.LEVEL_SET and dens.gridClass == vdb.GridClass.FOG_VOLUME
    assert surf.background == pytest.approx(bg, rel=1e-3) and dens.background == 0.0
    for g in (surf, dens):
        np.testing.assert_allclose(g.transform.voxelSize(), (vs,) * 3, rtol=1e-12)
        assert g.metadata["is_saved_as_half_float"] is True
        assert g.metadata["frame"] == frame and g.metadata["shot"] == S.SHOT
    assert fmeta["frame"] == frame and fmeta["up_axis"] == "Z"

    x, r = S.particles(frame)
    xo, ro = S.to_output(x), r.astype(np.float64) / S.MPU
    ijk, val = vdb_out.grid_voxels(surf)
    sdf = exact_sdf(ijk * vs, xo, ro)
    assert np.all(np.abs(sdf) < bg * (1 + 1e-4))  # narrow band only
    np.testing.assert_allclose(val, sdf, atol=2e-3 * bg)
    acc = surf.getConstAccessor()
    for p in xo:  # negative at each particle centre (voxel nearest to it)
        assert acc.getValue(tuple(int(v) for v in np.rint(p / vs))) < 0.0
    far = tuple(int(v) for v in np.rint((xo.max(0) + 10 * ro.max() + 5 * bg) / vs))
    assert acc.getValue(far) == pytest.approx(bg, rel=1e-3) and not acc.isValueOn(far)
    # every voxel in the band around the particles is present (nothing missing)
    lo = np.floor((xo.min(0) - ro.max() - bg) / vs).astype(int)
    hi = np.ceil((xo.max(0) + ro.max() + bg) / vs).astype(int)
    G = np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    gs = exact_sdf(G * vs, xo, ro)
    have = {tuple(v) for v in ijk.tolist()}
    inner = G[np.abs(gs) < bg * (1 - 1e-4)]  # (float32 points: tolerance at the band edge only)
    assert all(tuple(v) in have for v in inner.tolist())
    # density = clamp(0.5 - sdf / voxel, 0, 1) on every voxel with sdf < voxel / 2
    dijk, dval = vdb_out.grid_voxels(dens)
    dexp = np.clip(0.5 - exact_sdf(dijk * vs, xo, ro) / vs, 0, 1)
    np.testing.assert_allclose(dval, dexp, atol=2e-3)
    dhave = {tuple(v) for v in dijk.tolist()}
    assert all(tuple(v) in dhave for v in G[gs < 0.5 * vs * (1 - 1e-4)].tolist())
    assert np.all(exact_sdf(dijk * vs, xo, ro) < 0.5 * vs * (1 + 1e-4))


def test_level_set_interior_is_filled_negative(tmp_path):
    """A large sphere: deep interior (no active voxels) reads -background after the flood fill."""
    p = tmp_path / "big.vdb"
    vdb_out.write_liquid_vdb(p, np.zeros((1, 3)), np.array([1.0]), 0.05, 3.0, meta={"frame": 1})
    grids, _ = vdb_out.read_vdb(p)
    acc = grids["surface"].getConstAccessor()
    bg = 0.15
    assert acc.getValue((0, 0, 0)) == pytest.approx(-bg, rel=1e-3)
    assert acc.getValue((14, 0, 0)) == pytest.approx(-bg, rel=1e-3)  # 0.3 inside: beyond the band
    assert acc.getValue((20, 0, 0)) == pytest.approx(0.0, abs=1e-3)  # on the surface
    assert acc.getValue((30, 0, 0)) == pytest.approx(bg, rel=1e-3)
    assert acc.getValue((0, -40, 0)) == pytest.approx(bg, rel=1e-3)


def test_empty_liquid_frame_writes_valid_empty_grids(tmp_path):
    vdb = vdb_out.openvdb_module()
    p = tmp_path / "empty.vdb"
    s = vdb_out.write_liquid_vdb(p, np.zeros((0, 3)), np.zeros(0), 0.01, 3.0, meta={"frame": 1001})
    assert s["active_voxels"] == 0 and s["bbox_world"] is None
    grids, _ = vdb_out.read_vdb(p)
    assert grids["surface"].gridClass == vdb.GridClass.LEVEL_SET
    assert grids["surface"].activeVoxelCount() == 0 and grids["density"].activeVoxelCount() == 0
    assert grids["surface"].getConstAccessor().getValue((0, 0, 0)) == pytest.approx(0.03, rel=1e-3)
