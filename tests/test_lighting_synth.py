"""Synthetic shot folders for the lighting-output tests (no simulator needed).

`make_shot(out)` writes what ``wick run`` leaves in ``<out>/`` (states + meta, a point-cache
root ``<shot>.usd``, ledger.csv, timings.csv, resolved_config.yaml) for a flat square cloth
falling 1 cm per frame with a saturation field linear in x, and a few liquid particles. The
output frame is centimetres, Z-up, so every unit / axis conversion is exercised.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

SHOT = "synth"
FRAMES = (1001, 1002, 1003)
FPS = 24.0
MPU = 0.01  # output units: cm
UP = "Z"
S_MAX = 1.18
CLOTH = "sheet"
N = 11  # vertices per side
SIZE = 0.2  # m
X0, Z0 = -0.1, -0.1  # solver-frame corner of the sheet [m]
Y0 = 0.30  # solver-frame height of the sheet at frame 1001 [m]
DROP = 0.01  # m per frame
RADIUS = 0.006  # m
VOXEL = 0.005  # m
BAND = 3.0


def wetness_of_x(x_solver, frame):
    """Saturation [-] of a node at solver x [m]: linear in x, from -0.2 to 1.5 (+0.05 / frame),
    so both clamps (0 and s_max) are exercised."""
    t = (np.asarray(x_solver) - X0) / SIZE
    return (-0.2 + 1.7 * t + 0.05 * (frame - FRAMES[0])).astype(np.float32)


def cloth_height(frame):
    return Y0 - DROP * (frame - FRAMES[0])


def particles(frame):
    """Liquid centres [m] (solver frame) and radii [m] of a frame: a 2x2x2 block + one drop."""
    g = np.array([[i, j, k] for i in range(2) for j in range(2) for k in range(2)], np.float64)
    x = 0.01 + 0.011 * g + np.array([0.0, cloth_height(frame) + 0.03, 0.0])
    x = np.vstack([x, [[-0.05, cloth_height(frame) + 0.08 - 0.02 * (frame - FRAMES[0]), 0.04]]])
    r = np.full(len(x), RADIUS)
    r[-1] = 0.8 * RADIUS  # a shrunk (partly absorbed) particle
    return x.astype(np.float32), r.astype(np.float32)


def grid_topology():
    counts, idx = [], []
    for i in range(N - 1):
        for j in range(N - 1):
            a, b, c, d = i * N + j, (i + 1) * N + j, (i + 1) * N + j + 1, i * N + j + 1
            counts.append(4)
            idx += [a, b, c, d]
    return counts, idx


def cloth_points(frame):
    ii, jj = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    x = X0 + SIZE * ii.ravel() / (N - 1)
    z = Z0 + SIZE * jj.ravel() / (N - 1)
    y = np.full_like(x, cloth_height(frame))
    return np.stack([x, y, z], 1).astype(np.float32)


def to_output(p):
    p = np.asarray(p, np.float64)
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], 1) / MPU  # Y-up -> Z-up, m -> cm


def make_shot(out, frames=FRAMES, root_cache=True, with_config=True):
    out = Path(out)
    (out / "states").mkdir(parents=True, exist_ok=True)
    counts, idx = grid_topology()
    meta = {
        "shot": SHOT, "fps": FPS, "frames": [frames[0], frames[-1]], "meters_per_unit": MPU,
        "up_axis": UP, "cloth_topology": {CLOTH: {"faceVertexCounts": counts, "faceVertexIndices": idx}},
        "colliders": {}, "s_max": S_MAX, "particle_radius": RADIUS,
    }
    (out / "states" / "meta.json").write_text(json.dumps(meta))
    for k, f in enumerate(frames):
        p = cloth_points(f)
        x, r = particles(f)
        np.savez(out / "states" / f"{SHOT}.{f:04d}.npz",
                 liquid_x=x, liquid_v=np.zeros_like(x), liquid_radius=r,
                 liquid_mass=(1000.0 * (2 * r) ** 3).astype(np.float32),
                 liquid_ids=np.arange(len(x), dtype=np.int64),
                 **{f"cloth_{CLOTH}_points": p, f"cloth_{CLOTH}_wetness": wetness_of_x(p[:, 0], f),
                    f"cloth_{CLOTH}_normals": np.tile(np.float32([0, 1, 0]), (len(p), 1))},
                 time=np.float64(k / FPS), frame_index=np.int64(k))
    if with_config:
        (out / "resolved_config.yaml").write_text(
            f"shot:\n  name: {SHOT}\noutput:\n  vdb:\n    voxel_size: {VOXEL}\n    band_width: {BAND}\n")
    with open(out / "ledger.csv", "w") as fh:
        fh.write("frame,time,injected,free,absorbed,in_flight,killed,rel_error\n")
        for k, f in enumerate(frames):
            fh.write(f"{f},{k / FPS},{0.01 * (k + 1)},{0.006 * (k + 1)},{0.004 * (k + 1)},0,0,{1e-7 * k}\n")
    with open(out / "timings.csv", "w") as fh:
        fh.write("frame,neighbors,dfsph,cloth,porous\n")
        for k, f in enumerate(frames):
            fh.write(f"{f},{1 + k},{5 + k},{3.5},{0.5 * k}\n")
    if root_cache:
        write_root_cache(out, frames)
    return meta


def write_root_cache(out, frames=FRAMES):
    """A point-cache root like wick.io.usd_out's (time samples instead of value clips)."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    out = Path(out)
    stage = Usd.Stage.CreateNew(str(out / f"{SHOT}.usd"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, MPU)
    stage.SetFramesPerSecond(FPS)
    stage.SetTimeCodesPerSecond(FPS)
    stage.SetStartTimeCode(frames[0])
    stage.SetEndTimeCode(frames[-1])
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    UsdGeom.Scope.Define(stage, "/World/Cloth")
    UsdGeom.Scope.Define(stage, "/World/Colliders")
    pts = UsdGeom.Points.Define(stage, "/World/Liquid")
    mesh = UsdGeom.Mesh.Define(stage, f"/World/Cloth/{CLOTH}")
    counts, idx = grid_topology()
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(idx)
    wet = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("wetness", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
    ground = UsdGeom.Mesh.Define(stage, "/World/Colliders/ground")
    ground.CreatePointsAttr([(-50, -50, 0), (50, -50, 0), (50, 50, 0), (-50, 50, 0)])
    ground.CreateFaceVertexCountsAttr([4])
    ground.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    ground.CreateExtentAttr([(-50, -50, 0), (50, 50, 0)])
    for f in frames:
        t = Usd.TimeCode(f)
        p = to_output(cloth_points(f))
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(p.astype(np.float32)), t)
        mesh.CreateExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([p.min(0), p.max(0)]).astype(np.float32)), t)
        wet.Set(Vt.FloatArray.FromNumpy(wetness_of_x(cloth_points(f)[:, 0], f)), t)
        x, r = particles(f)
        xo = to_output(x).astype(np.float32)
        pts.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(xo), t)
        pts.GetIdsAttr().Set(Vt.Int64Array.FromNumpy(np.arange(len(x), dtype=np.int64)), t)
        pts.GetWidthsAttr().Set(Vt.FloatArray.FromNumpy((2 * r / MPU).astype(np.float32)), t)
        pts.CreateExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([xo.min(0) - 1, xo.max(0) + 1]).astype(np.float32)), t)
    pts.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    stage.GetRootLayer().Save()


def test_synthetic_shot_matches_the_state_contract(tmp_path):
    meta = make_shot(tmp_path)
    files = sorted(p.name for p in (tmp_path / "states").iterdir())
    assert files == ["meta.json"] + [f"{SHOT}.{f:04d}.npz" for f in FRAMES]
    with np.load(tmp_path / "states" / f"{SHOT}.1001.npz") as st:
        assert st["liquid_x"].dtype == np.float32 and st["liquid_x"].shape[1] == 3
        assert st["liquid_ids"].dtype == np.int64
        assert st[f"cloth_{CLOTH}_points"].shape == (N * N, 3)
        assert st[f"cloth_{CLOTH}_wetness"].min() < 0 < S_MAX < st[f"cloth_{CLOTH}_wetness"].max()
    assert len(meta["cloth_topology"][CLOTH]["faceVertexCounts"]) == (N - 1) ** 2
    # the output-frame conversion used by the synthetic root agrees with wick.io.frames
    from wick.io.frames import from_solver

    p = cloth_points(1002)
    np.testing.assert_allclose(from_solver(p, MPU, UP), to_output(p), rtol=1e-6, atol=1e-4)
