"""USD ingest: unit/up-axis conversion (round trip), triangulation, pins, animation, bad inputs."""

import warnings

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, Vt  # noqa: E402

from wick.io import usd_in  # noqa: E402
from wick.io.usd_in import AssetError, AssetWarning  # noqa: E402


def _grid_quads(n, size):
    """n x n vertices, (n-1)^2 quads in the local XY plane (Z-up asset: a horizontal sheet)."""
    s = np.linspace(0.0, size, n)
    X, Y = np.meshgrid(s, s, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    quads = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            quads.append([a, a + n, a + n + 1, a + 1])
    return pts, np.asarray(quads)


def _write_mesh(stage, path, pts, faces, counts=None):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, p)) for p in pts]))
    faces = [list(map(int, f)) for f in faces]
    m.CreateFaceVertexCountsAttr(Vt.IntArray(counts if counts is not None else [len(f) for f in faces]))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([i for f in faces for i in f]))
    return m


@pytest.fixture
def cm_zup(tmp_path):
    """A centimetre, Z-up asset: a 50 cm sheet of quads at height 200 cm under a translated Xform,
    two pinned corners by primvar, material attributes, and an animated collider."""
    path = str(tmp_path / "cloth_cm_zup.usda")
    st = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageUpAxis(st, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(st, 0.01)
    xf = UsdGeom.Xform.Define(st, "/World")
    xf.AddTranslateOp().Set(Gf.Vec3d(10.0, 20.0, 200.0))
    pts, quads = _grid_quads(6, 50.0)
    m = _write_mesh(st, "/World/sheet", pts, quads)
    pin = np.zeros(len(pts), np.float32)
    pin[[0, 5]] = 1.0
    pv = UsdGeom.PrimvarsAPI(m.GetPrim()).CreatePrimvar("wick:pin", Sdf.ValueTypeNames.FloatArray,
                                                       UsdGeom.Tokens.vertex)
    pv.Set(Vt.FloatArray(pin.tolist()))
    m.GetPrim().CreateAttribute("wick:arealDensity", Sdf.ValueTypeNames.Float).Set(0.35)
    # animated collider: a triangle translated by 100 cm along +Z (up) between frames 1 and 25
    c = _write_mesh(st, "/World/board", [(0, 0, 0), (100, 0, 0), (0, 100, 0)], [(0, 1, 2)])
    op = UsdGeom.Xformable(c.GetPrim()).AddTranslateOp()
    op.Set(Gf.Vec3d(0, 0, 0), 1.0)
    op.Set(Gf.Vec3d(0, 0, 100.0), 25.0)
    # deforming collider: time-sampled points
    d = _write_mesh(st, "/World/flag", [(0, 0, 0), (100, 0, 0), (0, 100, 0)], [(0, 1, 2)])
    d.GetPointsAttr().Set(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(100, 0, 0), Gf.Vec3f(0, 100, 0)]), 1.0)
    d.GetPointsAttr().Set(Vt.Vec3fArray([Gf.Vec3f(0, 0, 50), Gf.Vec3f(100, 0, 50), Gf.Vec3f(0, 100, 50)]), 13.0)
    st.GetRootLayer().Save()
    return path, pts


def test_cm_zup_asset_lands_in_metres_y_up_and_round_trips(cm_zup):
    path, pts = cm_zup
    spec = usd_in.load_cloth(path, "/World/sheet", frame_start=1, fps=24)
    world_cm = pts + np.array([10.0, 20.0, 200.0])
    # Z-up cm -> Y-up m: (x, y, z) -> (x, z, -y) / 100
    expect = np.stack([world_cm[:, 0], world_cm[:, 2], -world_cm[:, 1]], 1) * 0.01
    np.testing.assert_allclose(spec.vertices, expect, atol=1e-6)
    assert np.allclose(spec.vertices[:, 1], 2.0)  # 200 cm up is 2 m along +Y
    # 25 quads -> 50 triangles, all facing +Y (the Z-up sheet faced +Z)
    assert spec.triangles.shape == (50, 3)
    v = spec.vertices.astype(np.float64)
    n = np.cross(v[spec.triangles[:, 1]] - v[spec.triangles[:, 0]], v[spec.triangles[:, 2]] - v[spec.triangles[:, 0]])
    assert np.all(n[:, 1] > 0)
    area = 0.5 * np.linalg.norm(n, axis=1).sum()
    assert area == pytest.approx(0.25, rel=1e-5)  # 50 cm x 50 cm
    # back out in the asset's own units and axis
    mpu, up = usd_in.stage_frame(Usd.Stage.Open(path))
    assert (mpu, up) == (0.01, "Z")
    np.testing.assert_allclose(usd_in.from_solver_frame(spec.vertices, mpu, up), world_cm, atol=1e-3)
    # pins from the primvar, material attribute
    assert spec.pin_indices.tolist() == [0, 5]
    assert spec.material.areal_density == pytest.approx(0.35)
    assert spec.pin_sample_times is None


def test_animated_colliders(cm_zup):
    path, _ = cm_zup
    rigid = usd_in.load_collider(path, "/World/board", frame_start=1, fps=24)
    np.testing.assert_allclose(rigid.sample_times, [0.0, 1.0])
    assert rigid.points is None and rigid.transforms.shape == (2, 4, 4)
    np.testing.assert_allclose(rigid.transforms[0], np.eye(4), atol=1e-9)
    # 100 cm up (+Z in the asset) is +1 m along solver +Y
    p1 = rigid.vertices.astype(np.float64) @ rigid.transforms[1][:3, :3] + rigid.transforms[1][3, :3]
    np.testing.assert_allclose(p1 - rigid.vertices, [[0, 1.0, 0]] * 3, atol=1e-6)
    deform = usd_in.load_collider(path, "/World/flag", frame_start=1, fps=24)
    np.testing.assert_allclose(deform.sample_times, [0.0, 0.5])
    assert deform.points.shape == (2, 3, 3)
    np.testing.assert_allclose(deform.points[1] - deform.points[0], [[0, 0.5, 0]] * 3, atol=1e-6)


def test_ngon_fan_triangulation_and_config_pins(tmp_path):
    path = str(tmp_path / "ngon.usda")
    st = Usd.Stage.CreateNew(path)
    hexagon = [(np.cos(a), 0.0, np.sin(a)) for a in np.linspace(0, 2 * np.pi, 7)[:-1]]
    _write_mesh(st, "/hex", hexagon, [list(range(6))])
    st.GetRootLayer().Save()
    spec = usd_in.load_cloth(path, "/hex", pin_indices=[3])
    assert spec.triangles.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]]
    assert spec.pin_indices.tolist() == [3]


def _bad_stage(tmp_path, kind):
    path = str(tmp_path / f"bad_{kind}.usda")
    st = Usd.Stage.CreateNew(path)
    quad = [(0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)]
    if kind == "not_mesh":
        UsdGeom.Sphere.Define(st, "/obj")
    elif kind == "empty":
        UsdGeom.Mesh.Define(st, "/obj")
    elif kind == "nan":
        _write_mesh(st, "/obj", [(0, 0, 0), (float("nan"), 0, 0), (1, 0, 1)], [(0, 1, 2)])
    elif kind == "degenerate":
        _write_mesh(st, "/obj", quad + [(2, 0, 0)], [(0, 1, 2), (0, 2, 3), (0, 1, 4)])  # last is collinear
    elif kind == "nonmanifold":
        _write_mesh(st, "/obj", quad + [(0.5, 1, 0.5)], [(0, 1, 2), (0, 2, 3), (0, 2, 4)])
    st.GetRootLayer().Save()
    return path


@pytest.mark.parametrize("kind, words", [
    ("not_mesh", "not a UsdGeom.Mesh"),
    ("empty", "empty mesh"),
    ("nan", "NaN or infinite"),
])
def test_bad_inputs_raise_asset_error_naming_the_prim(tmp_path, kind, words):
    path = _bad_stage(tmp_path, kind)
    with pytest.raises(AssetError) as e:
        usd_in.load_cloth(path, "/obj")
    assert "/obj" in str(e.value) and path in str(e.value) and words in str(e.value)
    with pytest.raises(AssetError, match="/obj"):
        usd_in.load_collider(path, "/obj")


def test_missing_file_unreadable_file_missing_prim(tmp_path):
    with pytest.raises(AssetError, match="not found"):
        usd_in.load_cloth(str(tmp_path / "nope.usda"), "/obj")
    junk = tmp_path / "junk.usda"
    junk.write_text("#usda 1.0\nthis is not usd {{{\n")
    with pytest.raises(AssetError, match="cannot read"):
        usd_in.load_cloth(str(junk), "/obj")
    path = _bad_stage(tmp_path, "nonmanifold")
    with pytest.raises(AssetError, match="prim /missing not found"):
        usd_in.load_cloth(path, "/missing")


def test_degenerate_triangles_counted_then_dropped_or_rejected(tmp_path):
    path = _bad_stage(tmp_path, "degenerate")
    with pytest.raises(AssetError, match=r"/obj: 1 degenerate triangle\(s\) of 3"):
        usd_in.load_cloth(path, "/obj", drop_degenerate=False)
    with pytest.warns(AssetWarning, match=r"/obj: dropped 1 degenerate"):
        spec = usd_in.load_cloth(path, "/obj", drop_degenerate=True)
    assert spec.triangles.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_non_manifold_edges_warn(tmp_path):
    path = _bad_stage(tmp_path, "nonmanifold")
    with pytest.warns(AssetWarning, match=r"/obj: 1 non-manifold edge"):
        spec = usd_in.load_cloth(path, "/obj")
    assert len(spec.triangles) == 3


def test_pin_index_out_of_range(tmp_path):
    path = _bad_stage(tmp_path, "nonmanifold")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssetWarning)
        with pytest.raises(AssetError, match=r"/obj: pin indices \[99\]"):
            usd_in.load_cloth(path, "/obj", pin_indices=[99])
