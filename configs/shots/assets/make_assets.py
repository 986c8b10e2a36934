"""Regenerate the example USD assets used by configs/shots/usd_drape.yaml.

    .venv/bin/python configs/shots/assets/make_assets.py

towel.usda: a 60 x 60 cm towel of quads, authored in centimetres and Z-up (as many DCC
exports are), two corners pinned through the `primvars:wick:pin` vertex primvar, areal
density authored as `wick:arealDensity`. stool.usda: a rigid box seat (Z-up, cm) that slides
sideways over the shot through time-sampled transforms, so the towel has to follow it.
"""

from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

HERE = Path(__file__).resolve().parent


def towel(path: Path, n: int = 25, size_cm: float = 60.0, height_cm: float = 70.0):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    root = UsdGeom.Xform.Define(stage, "/Towel")
    stage.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, "/Towel/Geom")
    u = np.linspace(-size_cm / 2, size_cm / 2, n)
    xx, yy = np.meshgrid(u, u, indexing="xy")
    pts = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3)
    counts, idx = [], []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            counts.append(4)
            idx += [a, a + 1, a + n + 1, a + n]  # counter-clockwise seen from +Z: normal up
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(idx)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.AddTranslateOp().Set(Gf.Vec3d(0, 0, height_cm))
    pin = np.zeros(n * n, np.float32)
    pin[[n * (n - 1), n * n - 1]] = 1.0  # the two corners at +Y
    UsdGeom.PrimvarsAPI(mesh.GetPrim()).CreatePrimvar("wick:pin", Sdf.ValueTypeNames.FloatArray,
                                                      UsdGeom.Tokens.vertex).Set(Vt.FloatArray.FromNumpy(pin))
    mesh.GetPrim().CreateAttribute("wick:arealDensity", Sdf.ValueTypeNames.Float).Set(0.25)
    stage.GetRootLayer().Save()


def stool(path: Path, frames=(1001, 1048)):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetStartTimeCode(frames[0])
    stage.SetEndTimeCode(frames[1])
    stage.SetTimeCodesPerSecond(24)
    root = UsdGeom.Xform.Define(stage, "/Stool")
    stage.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, "/Stool/Seat")
    s = np.array([[x, y, z] for z in (-5, 5) for y in (-15, 15) for x in (-15, 15)], np.float32)
    faces = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(s))
    mesh.CreateFaceVertexCountsAttr([4] * 6)
    mesh.CreateFaceVertexIndicesAttr([i for f in faces for i in f])
    op = mesh.AddTranslateOp()
    op.Set(Gf.Vec3d(0, 0, 40), frames[0])
    op.Set(Gf.Vec3d(0, 0, 40), frames[0] + 12)
    op.Set(Gf.Vec3d(20, 0, 40), frames[1])
    stage.GetRootLayer().Save()


if __name__ == "__main__":
    towel(HERE / "towel.usda")
    stool(HERE / "stool.usda")
    print("wrote", HERE / "towel.usda", HERE / "stool.usda")
