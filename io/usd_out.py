"""USD point caches: one layer per frame, stitched with value clips under a root ``<shot>.usd``.

Layout of a shot folder::

    <shot>.usd                        root: clips metadata over usd/frames/*, stage metadata
    <shot>.topology.usd               written by UsdUtils.StitchClips (prims and attribute specs)
    usd/<shot>.static.usd             constant data: mesh topology (sublayer of the root)
    usd/frames/<shot>.<FFFF>.usd      per frame: liquid Points, cloth and collider Meshes

Prims: ``/World/Liquid`` (UsdGeom.Points: points, velocities, widths (per point), ids
(int64), primvars:mass (float, vertex)); ``/World/Cloth/<name>`` (UsdGeom.Mesh: points,
normals, extent, primvars:wetness and primvars:contact_adhesion, float, vertex);
``/World/Colliders/<name>`` (UsdGeom.Mesh). Everything is written in the shot's output units
and up axis (converted once from the solver's SI Y-up frame here). Every file is written to a
temporary name and renamed, so a killed run never leaves a half-written layer.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdUtils, Vt

from .atomic import atomic_path
from .frames import from_solver, vector_from_solver

WORLD = "/World"
LIQUID = "/World/Liquid"
CLOTH_ROOT = "/World/Cloth"
COLLIDER_ROOT = "/World/Colliders"


def solver_to_output(points, meters_per_unit: float = 1.0, up_axis: str = "Y") -> np.ndarray:
    """Solver-frame points [m], Y-up -> output-frame points (units, up axis). float32 [..., 3]."""
    return from_solver(points, meters_per_unit, up_axis)


def frame_layer_path(out_dir, shot: str, frame: int) -> Path:
    return Path(out_dir) / "usd" / "frames" / f"{shot}.{frame:04d}.usd"


def _export_atomic(layer: Sdf.Layer, path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        if not layer.Export(str(tmp)):
            raise OSError(f"could not write USD layer {path}")


def _extent(p: np.ndarray, pad: np.ndarray | float = 0.0):
    if len(p) == 0:
        return Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(0, 0, 0)])
    lo = (p - pad).min(axis=0) if np.ndim(pad) else p.min(axis=0) - pad
    hi = (p + pad).max(axis=0) if np.ndim(pad) else p.max(axis=0) + pad
    return Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])


def _set_metadata(stage: Usd.Stage, meters_per_unit, up_axis, fps, start, end):
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up_axis == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
    stage.SetFramesPerSecond(float(fps))
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetStartTimeCode(float(start))
    stage.SetEndTimeCode(float(end))


class UsdCacheWriter:
    """Writes the per-frame layers and the stitched root of one shot."""

    def __init__(self, out_dir, shot: str, fps: float, frame_start: int, frame_end: int,
                 meters_per_unit: float = 1.0, up_axis: str = "Y", cloth_topology: dict | None = None,
                 collider_topology: dict | None = None):
        self.out_dir = Path(out_dir)
        self.shot = shot
        self.fps = float(fps)
        self.frame_start, self.frame_end = int(frame_start), int(frame_end)
        self.mpu = float(meters_per_unit)
        self.up = up_axis
        self.cloth_topology = cloth_topology or {}
        """name -> (faceVertexCounts int[F], faceVertexIndices int[sum counts])."""
        self.collider_topology = collider_topology or {}
        """name -> (faceVertexCounts, faceVertexIndices)."""
        self.root_path = self.out_dir / f"{shot}.usd"
        self.static_path = self.out_dir / "usd" / f"{shot}.static.usd"

    # ----------------------------------------------------------------------------------
    def write_static(self):
        """Constant data (mesh topology) shared by every frame."""
        stage = Usd.Stage.CreateInMemory()
        UsdGeom.Xform.Define(stage, WORLD)
        for root, topo in ((CLOTH_ROOT, self.cloth_topology), (COLLIDER_ROOT, self.collider_topology)):
            for name, (counts, indices) in topo.items():
                mesh = UsdGeom.Mesh.Define(stage, f"{root}/{name}")
                mesh.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
                mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in indices]))
                mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
                mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
                mesh.CreateDoubleSidedAttr(True)
                if root == COLLIDER_ROOT:
                    mesh.CreatePurposeAttr(UsdGeom.Tokens.default_)
        UsdGeom.Points.Define(stage, LIQUID)
        _set_metadata(stage, self.mpu, self.up, self.fps, self.frame_start, self.frame_end)
        _export_atomic(stage.GetRootLayer(), self.static_path)

    def write_frame(self, frame: int, state: dict) -> Path:
        """One frame layer from a Simulation.frame_state() dict (solver frame, SI)."""
        t = Usd.TimeCode(float(frame))
        stage = Usd.Stage.CreateInMemory()
        UsdGeom.Xform.Define(stage, WORLD)
        stage.SetDefaultPrim(stage.GetPrimAtPath(WORLD))
        _set_metadata(stage, self.mpu, self.up, self.fps, frame, frame)

        # --- liquid -------------------------------------------------------------------
        x = solver_to_output(state.get("liquid_x", np.zeros((0, 3), np.float32)), self.mpu, self.up)
        v = (vector_from_solver(state.get("liquid_v", np.zeros((0, 3))), self.up) / self.mpu).astype(np.float32)
        r = np.asarray(state.get("liquid_radius", np.zeros(0)), np.float64) / self.mpu
        ids = np.asarray(state.get("liquid_ids", np.zeros(0)), np.int64)
        mass = np.asarray(state.get("liquid_mass", np.zeros(0)), np.float32)
        pts = UsdGeom.Points.Define(stage, LIQUID)
        pts.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(x)), t)
        pts.CreateVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(v)), t)
        pts.CreateWidthsAttr().Set(Vt.FloatArray.FromNumpy((2.0 * r).astype(np.float32)), t)
        pts.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        pts.CreateIdsAttr().Set(Vt.Int64Array.FromNumpy(ids), t)
        pv = UsdGeom.PrimvarsAPI(pts.GetPrim()).CreatePrimvar("mass", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
        pv.Set(Vt.FloatArray.FromNumpy(mass), t)
        pts.CreateExtentAttr().Set(_extent(x, r[:, None] if len(r) else 0.0), t)

        # --- cloth ----------------------------------------------------------------------
        for name in self.cloth_topology:
            p = solver_to_output(state[f"cloth_{name}_points"], self.mpu, self.up)
            mesh = UsdGeom.Mesh.Define(stage, f"{CLOTH_ROOT}/{name}")
            mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(p)), t)
            if f"cloth_{name}_normals" in state:
                n = vector_from_solver(state[f"cloth_{name}_normals"], self.up).astype(np.float32)
                mesh.CreateNormalsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(n)), t)
                mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
            if f"cloth_{name}_velocities" in state:
                cv = (vector_from_solver(state[f"cloth_{name}_velocities"], self.up) / self.mpu).astype(np.float32)
                mesh.CreateVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(cv)), t)
            mesh.CreateExtentAttr().Set(_extent(p), t)
            api = UsdGeom.PrimvarsAPI(mesh.GetPrim())
            for pv_name in ("wetness", "contact_adhesion"):
                vals = np.asarray(state.get(f"cloth_{name}_{pv_name}", np.zeros(len(p))), np.float32)
                api.CreatePrimvar(pv_name, Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex).Set(
                    Vt.FloatArray.FromNumpy(vals), t)

        # --- colliders ------------------------------------------------------------------
        for name in self.collider_topology:
            key = f"collider_{name}_points"
            if key not in state:
                continue
            p = solver_to_output(state[key], self.mpu, self.up)
            mesh = UsdGeom.Mesh.Define(stage, f"{COLLIDER_ROOT}/{name}")
            mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(p)), t)
            mesh.CreateExtentAttr().Set(_extent(p), t)

        path = frame_layer_path(self.out_dir, self.shot, frame)
        _export_atomic(stage.GetRootLayer(), path)
        return path

    # ----------------------------------------------------------------------------------
    def write_root(self, frames) -> Path:
        """Stitch the frame layers (UsdUtils.StitchClips) and re-author stage metadata.

        StitchClips drops stage metadata and defaultPrim, so they are written again here.
        The root and its topology layer are built under temporary names and renamed.
        """
        frames = sorted(int(f) for f in frames)
        clip_files = [str(frame_layer_path(self.out_dir, self.shot, f)) for f in frames]
        for f in clip_files:
            if not os.path.exists(f):
                raise FileNotFoundError(f"missing frame layer {f}")
        pid = os.getpid()
        tmp_root = self.out_dir / f".tmp-{pid}-{self.shot}.usd"
        layer = Sdf.Layer.CreateNew(str(tmp_root))
        UsdUtils.StitchClips(layer, clip_files, Sdf.Path(WORLD), float(frames[0]), float(frames[-1]),
                             False, "default")
        # StitchClips named its topology and manifest layers after the temporary root.
        final = {}
        for kind in ("topology", "manifest"):
            tmp = self.out_dir / f".tmp-{pid}-{self.shot}.{kind}.usd"
            final[kind] = self.out_dir / f"{self.shot}.{kind}.usd"
            if tmp.exists():
                os.replace(tmp, final[kind])
        layer.subLayerPaths.clear()
        layer.subLayerPaths.append(f"./{final['topology'].name}")
        layer.subLayerPaths.append("./" + os.path.relpath(self.static_path, self.out_dir).replace(os.sep, "/"))
        stage = Usd.Stage.Open(layer)
        clips = Usd.ClipsAPI(stage.GetPrimAtPath(WORLD))
        if final["manifest"].exists():
            clips.SetClipManifestAssetPath(Sdf.AssetPath(f"./{final['manifest'].name}"))
        # Clip asset paths relative to the root, so the shot folder can be moved.
        clips.SetClipAssetPaths(Sdf.AssetPathArray(
            [Sdf.AssetPath("./" + os.path.relpath(c, self.out_dir).replace(os.sep, "/")) for c in clip_files]))
        _set_metadata(stage, self.mpu, self.up, self.fps, frames[0], frames[-1])
        stage.SetDefaultPrim(stage.GetPrimAtPath(WORLD))
        layer.Save()
        del stage
        os.replace(tmp_root, self.root_path)
        return self.root_path
