"""The lighting root: validates with UsdValidation (no errors), every asset it names exists,
volume time samples are exactly the frames written, fields are wired as renderers expect,
stage metadata is right, and the composed geometry stays within what Blender reads."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdVol

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_lighting_synth as S  # noqa: E402

from wick.io import usd_volumes as uv  # noqa: E402
from wick.io import vdb_out  # noqa: E402

pytestmark = pytest.mark.skipif(not vdb_out.have_openvdb(), reason="OpenVDB not installed")


def write_lead_cache(out):
    """The point cache as wick run writes it (wick.io.usd_out), from the synthetic states."""
    from wick.io.usd_out import UsdCacheWriter

    counts, idx = S.grid_topology()
    w = UsdCacheWriter(out, S.SHOT, S.FPS, S.FRAMES[0], S.FRAMES[-1], S.MPU, S.UP,
                       cloth_topology={S.CLOTH: (counts, idx)},
                       collider_topology={"ground": ([4], [0, 1, 2, 3])})
    w.write_static()
    for f in S.FRAMES:
        with np.load(out / "states" / f"{S.SHOT}.{f:04d}.npz") as st:
            state = {k: st[k] for k in st.files}
        state["collider_ground_points"] = np.float32([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]])
        w.write_frame(f, state)
    return w.write_root(list(S.FRAMES))


@pytest.fixture(scope="module", params=["usd_out", "synthetic"])
def shot(request, tmp_path_factory):
    from wick.pipeline.export_volumes import export_volumes

    out = tmp_path_factory.mktemp("light") / "shot"
    if request.param == "usd_out":
        S.make_shot(out, root_cache=False)
        write_lead_cache(out)
    else:
        S.make_shot(out, root_cache=True)
    res = export_volumes(out)
    return out, res


def test_lighting_root_validates_without_errors(shot):
    out, res = shot
    root = out / f"{S.SHOT}_lighting.usd"
    assert res["layers"]["lighting"] == root
    assert uv.validate_stage(root) == []
    assert uv.missing_assets(root) == []


def test_lighting_root_composition_and_metadata(shot):
    out, _ = shot
    layer = Sdf.Layer.FindOrOpen(str(out / f"{S.SHOT}_lighting.usd"))
    assert list(layer.subLayerPaths) == [f"./{S.SHOT}_volumes.usd", f"./{S.SHOT}.usd"]  # relative
    stage = Usd.Stage.Open(layer)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(S.MPU)
    assert stage.GetFramesPerSecond() == S.FPS and stage.GetTimeCodesPerSecond() == S.FPS
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (S.FRAMES[0], S.FRAMES[-1])
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/World")
    for path in ("/World/Liquid", f"/World/Cloth/{S.CLOTH}", "/World/Volumes/Wetness", "/World/Volumes/Liquid"):
        assert stage.GetPrimAtPath(path).IsValid(), path
    assert stage.GetPrimAtPath("/World/Liquid").IsA(UsdGeom.Points)
    # the cache's liquid points at frame 1002 are the state's particles in cm, Z-up
    x, _ = S.particles(1002)
    got = np.asarray(UsdGeom.Points.Get(stage, "/World/Liquid").GetPointsAttr().Get(1002))
    np.testing.assert_allclose(got, S.to_output(x), atol=1e-4)


def test_volume_fields_and_time_samples(shot):
    out, _ = shot
    stage = Usd.Stage.Open(str(out / f"{S.SHOT}_lighting.usd"))
    written = {k: sorted(int(p.name.split(".")[-2]) for p in (out / "vdb").glob(f"{S.SHOT}.{k}.*.vdb"))
               for k in ("wetness", "liquid")}
    assert written == {"wetness": list(S.FRAMES), "liquid": list(S.FRAMES)}
    expect = {
        "/World/Volumes/Wetness": {"wetness": ("wetness", "fogVolume", "wetness"),
                                   "density": ("wetness", "fogVolume", "wetness")},
        "/World/Volumes/Liquid": {"density": ("density", "fogVolume", "liquid"),
                                  "surface": ("surface", "levelSet", "liquid")},
    }
    for vpath, fields in expect.items():
        vol = UsdVol.Volume(stage.GetPrimAtPath(vpath))
        assert vol and set(vol.GetFieldPaths()) == set(fields)
        assert [int(t) for t in vol.GetExtentAttr().GetTimeSamples()] == written["liquid"]
        for rel, (name, cls, kind) in fields.items():
            f = UsdVol.OpenVDBAsset(stage.GetPrimAtPath(vol.GetFieldPath(rel)))
            assert f, rel
            assert f.GetFieldNameAttr().Get() == name and f.GetFieldClassAttr().Get() == cls
            attr = f.GetFilePathAttr()
            times = [int(t) for t in attr.GetTimeSamples()]
            assert times == written[kind]
            for t in times:
                ap = attr.Get(t)
                assert ap.path == f"./vdb/{S.SHOT}.{kind}.{t:04d}.vdb"  # relative asset path
                assert Path(ap.resolvedPath) == (out / "vdb" / f"{S.SHOT}.{kind}.{t:04d}.vdb").resolve()
                grids, meta = vdb_out.read_vdb(ap.resolvedPath)
                assert name in grids and meta["frame"] == t  # the file of that frame holds the field


def test_volume_extent_covers_the_active_voxels(shot):
    out, _ = shot
    stage = Usd.Stage.Open(str(out / f"{S.SHOT}_lighting.usd"))
    vs = S.VOXEL / S.MPU
    for f in S.FRAMES:
        ext = np.asarray(UsdVol.Volume.Get(stage, "/World/Volumes/Wetness").GetExtentAttr().Get(f))
        grids, _ = vdb_out.read_vdb(out / "vdb" / f"{S.SHOT}.wetness.{f:04d}.vdb")
        ijk, _ = vdb_out.grid_voxels(grids["wetness"])
        np.testing.assert_allclose(ext[0], ijk.min(0) * vs - vs / 2, atol=1e-4)
        np.testing.assert_allclose(ext[1], ijk.max(0) * vs + vs / 2, atol=1e-4)
        # the cloth (z = height in cm) lies inside the wetness extent
        z = S.cloth_height(f) / S.MPU
        assert ext[0][2] < z < ext[1][2]


def test_primvar_types_within_what_blender_reads(shot):
    out, _ = shot
    stage = Usd.Stage.Open(str(out / f"{S.SHOT}_lighting.usd"))
    for f in S.FRAMES:
        assert uv.blender_type_problems(stage, f) == []
    pts = UsdGeom.Points.Get(stage, "/World/Liquid")
    assert str(pts.GetIdsAttr().GetTypeName()) == "int64[]"
    assert pts.GetWidthsInterpolation() == UsdGeom.Tokens.vertex
    assert len(pts.GetWidthsAttr().Get(1001)) == len(pts.GetPointsAttr().Get(1001))
    wet = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(f"/World/Cloth/{S.CLOTH}")).GetPrimvar("wetness")
    assert str(wet.GetTypeName()) == "float[]"


def test_blender_check_catches_unsupported_types():
    stage = Usd.Stage.CreateInMemory()
    pts = UsdGeom.Points.Define(stage, "/P")
    pts.CreatePointsAttr([(0, 0, 0), (1, 0, 0)])
    pts.CreateWidthsAttr([0.1])  # constant, not per point
    spec = Sdf.AttributeSpec(stage.GetRootLayer().GetPrimAtPath("/P"), "ids", Sdf.ValueTypeNames.IntArray)
    spec.default = [0, 1]  # int32 ids (the schema says int64)
    UsdGeom.PrimvarsAPI(pts).CreatePrimvar("temp", Sdf.ValueTypeNames.DoubleArray).Set([1.0, 2.0])
    probs = uv.blender_type_problems(stage, Usd.TimeCode.Default().GetValue())
    assert len(probs) == 3
    assert any("double[]" in p for p in probs) and any("int64" in p for p in probs)
    assert any("widths" in p for p in probs)


def test_lighting_root_without_point_cache_defines_world(tmp_path):
    from wick.pipeline.export_volumes import export_volumes

    S.make_shot(tmp_path, frames=(1001,), root_cache=False)
    export_volumes(tmp_path)
    root = tmp_path / f"{S.SHOT}_lighting.usd"
    assert list(Sdf.Layer.FindOrOpen(str(root)).subLayerPaths) == [f"./{S.SHOT}_volumes.usd"]
    assert uv.validate_stage(root) == [] and uv.missing_assets(root) == []
