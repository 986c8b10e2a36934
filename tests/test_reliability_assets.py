"""Broken USD assets, generated here, through `wick validate` on a config that references them:
each either exits 2 with a message naming the prim, or validates with an AssetWarning where
the problem is harmless (and the harmless fix is checked exactly)."""

import math
import textwrap
import time

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Gf, Usd, UsdGeom, Vt  # noqa: E402

from wick.io import usd_in  # noqa: E402
from wick.io.usd_in import AssetWarning  # noqa: E402
from wick.pipeline.cli import main  # noqa: E402


def _grid(n=5, size=0.5):
    """n x n vertices in the XZ plane at y = 0.3 (Y-up, metres), (n-1)^2 quads wound for +Y normals."""
    s = np.linspace(-size / 2, size / 2, n)
    X, Z = np.meshgrid(s, s, indexing="ij")
    pts = np.stack([X.ravel(), np.full(X.size, 0.3), Z.ravel()], 1)
    quads = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            quads.append([a, a + 1, a + n + 1, a + n])  # (+z then +x): normal +Y
    return pts, quads


def _stage(path, pts, faces, mpu=1.0, prim="/World/cloth", normals=None):
    st = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(st, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(st, mpu)
    UsdGeom.Xform.Define(st, "/World")
    m = UsdGeom.Mesh.Define(st, prim)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(pts, np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in faces]))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for f in faces for i in f]))
    if normals is not None:
        m.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(normals, np.float32)))
        m.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    st.GetRootLayer().Save()
    return m


def _shot(tmp_path, asset, prim="/World/cloth", as_collider=False, drop_degenerate=True):
    body = f"""
        shot: {{name: assets, frame_start: 1, frame_end: 2, substeps: 1, device: cpu}}
        liquid: {{particle_radius: 0.02, capacity: 200}}
    """
    if as_collider:
        body += f"""
        colliders:
          - {{type: usd, name: board, file: {asset}, prim: {prim}}}
        """
    else:
        body += f"""
        cloths:
          - name: sheet
            usd: {{file: {asset}, prim: {prim}}}
            drop_degenerate: {str(drop_degenerate).lower()}
        """
    p = tmp_path / "shot.yaml"
    p.write_text(textwrap.dedent(body))
    return p


def _validate(shot, capsys):
    rc = main(["validate", str(shot)])
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    return rc, out


def _expect_refused(tmp_path, capsys, asset, prim, needle, **kw):
    rc, out = _validate(_shot(tmp_path, asset, prim, **kw), capsys)
    assert rc == 2, out
    assert prim in out.err and needle in out.err, out.err
    return out.err


# ---------------------------------------------------------------------------------------
def test_missing_file_prim_and_wrong_type(tmp_path, capsys):
    pts, quads = _grid()
    _stage(tmp_path / "ok.usda", pts, quads)
    assert _validate(_shot(tmp_path, "ok.usda"), capsys)[0] == 0  # the sound asset passes
    _expect_refused(tmp_path, capsys, "ok.usda", "/World/nothing_here", "not found")
    _expect_refused(tmp_path, capsys, "ok.usda", "/World", "not a UsdGeom.Mesh")  # an Xform
    _expect_refused(tmp_path, capsys, "ok.usda", "/World/nothing_here", "not found", as_collider=True)
    rc, out = _validate(_shot(tmp_path, "missing.usda"), capsys)
    assert rc == 2 and "missing.usda" in out.err and "not found" in out.err


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("as_collider", [False, True])
def test_nonfinite_points(tmp_path, capsys, bad, as_collider):
    pts, quads = _grid()
    pts[7, 1] = bad
    pts[11, 0] = bad
    _stage(tmp_path / "nan.usda", pts, quads)
    err = _expect_refused(tmp_path, capsys, "nan.usda", "/World/cloth", "NaN or infinite", as_collider=as_collider)
    assert "2 point(s)" in err


@pytest.mark.parametrize("mpu", [0.0, -0.01, math.nan, math.inf])
def test_bad_meters_per_unit(tmp_path, capsys, mpu):
    pts, quads = _grid()
    _stage(tmp_path / "mpu.usda", pts, quads, mpu=mpu)
    _expect_refused(tmp_path, capsys, "mpu.usda", "/World/cloth", "metersPerUnit")


def test_bad_topology(tmp_path, capsys):
    pts, quads = _grid()
    _stage(tmp_path / "idx.usda", pts, quads[:-1] + [[0, 1, 99]])
    _expect_refused(tmp_path, capsys, "idx.usda", "/World/cloth", "out of range")
    _stage(tmp_path / "two.usda", pts, quads + [[0, 1]])
    _expect_refused(tmp_path, capsys, "two.usda", "/World/cloth", "fewer than 3 vertices")


def test_zero_area_triangles(tmp_path, capsys):
    pts, quads = _grid()
    # two zero-area triangles: a repeated vertex and three collinear vertices (0, 1, 2 on a row)
    faces = quads + [[0, 0, 6], [0, 1, 2]]
    _stage(tmp_path / "zero.usda", pts, faces)
    with pytest.warns(AssetWarning, match=r"/World/cloth: dropped 2 degenerate triangle\(s\) of 34"):
        rc, _ = _validate(_shot(tmp_path, "zero.usda"), capsys)
    assert rc == 0
    with pytest.warns(AssetWarning):
        m = usd_in.read_mesh(str(tmp_path / "zero.usda"), "/World/cloth")
    assert m["triangles"].shape == (32, 3) and m["degenerate"] == 2
    # refused when the config says so, and when every triangle is degenerate
    _expect_refused(tmp_path, capsys, "zero.usda", "/World/cloth", "degenerate", drop_degenerate=False)
    _stage(tmp_path / "flat.usda", [[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]])
    _expect_refused(tmp_path, capsys, "flat.usda", "/World/cloth", "degenerate")


def test_duplicate_triangles_warn_and_are_dropped(tmp_path, capsys):
    pts, quads = _grid()
    tris = [[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads]
    faces = tris + [tris[3], tris[5][::-1], tris[5]]  # same winding, reversed winding, twice
    _stage(tmp_path / "dup.usda", pts, faces)
    with pytest.warns(AssetWarning, match=r"/World/cloth: dropped 3 duplicate triangle"):
        rc, _ = _validate(_shot(tmp_path, "dup.usda"), capsys)
    assert rc == 0
    with pytest.warns(AssetWarning):
        spec = usd_in.load_cloth(str(tmp_path / "dup.usda"), "/World/cloth")
    assert spec.triangles.shape == (32, 3)
    np.testing.assert_array_equal(spec.triangles, np.asarray(tris, np.int32))  # first kept, order kept


def test_inverted_normals_warn(tmp_path, capsys):
    pts, quads = _grid()
    _stage(tmp_path / "inv.usda", pts, quads, normals=np.tile([0.0, -1.0, 0.0], (len(pts), 1)))
    with pytest.warns(AssetWarning, match=r"/World/cloth: 100% of authored normals point against"):
        rc, _ = _validate(_shot(tmp_path, "inv.usda"), capsys)
    assert rc == 0
    # the same mesh with normals along the winding is silent
    _stage(tmp_path / "up.usda", pts, quads, normals=np.tile([0.0, 1.0, 0.0], (len(pts), 1)))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", AssetWarning)
        assert _validate(_shot(tmp_path, "up.usda"), capsys)[0] == 0


def test_non_manifold_edges_warn(tmp_path, capsys):
    pts, quads = _grid()
    pts = np.vstack([pts, [[0.0, 0.6, 0.0]]])  # a fin on the edge (6, 7)
    fin = [6, 7, len(pts) - 1]
    _stage(tmp_path / "fin.usda", pts, quads + [fin])
    with pytest.warns(AssetWarning, match=r"/World/cloth: 1 non-manifold edge"):
        rc, _ = _validate(_shot(tmp_path, "fin.usda"), capsys)
    assert rc == 0


def test_ten_million_vertices_refused_by_size(tmp_path, capsys):
    n = 10_000_000
    pts = np.zeros((n, 3), np.float32)
    pts[1, 0] = pts[2, 2] = 1.0
    _stage(tmp_path / "huge.usdc", pts, [[0, 1, 2]])
    del pts
    t0 = time.perf_counter()
    err = _expect_refused(tmp_path, capsys, "huge.usdc", "/World/cloth", f"{n} points")
    assert str(usd_in.MAX_MESH_VERTICES) in err
    assert time.perf_counter() - t0 < 20.0  # refused before any per-vertex processing
