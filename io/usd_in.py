"""USD ingest: cloth and collider `UsdGeom.Mesh` prims -> solver specs (SI, Y-up).

* Cloth (`load_cloth`): points at the shot's first frame with the prim's world transform
  (`ComputeLocalToWorldTransform`), converted once from the stage's `metersPerUnit` / `upAxis`
  into the solver frame (metres, Y-up; `wick.io.frames`); quads and n-gons are triangulated as
  fans (v0, v_i, v_i+1); `orientation = leftHanded` flips the winding. Pins come from a vertex
  primvar (default `primvars:wick:pin`, pinned where > 0.5) and/or explicit vertex indices; if
  the prim's points or transforms are time-sampled, the pins follow them (`pin_sample_times`,
  `pin_targets`). Material attributes authored on the prim (`wick:arealDensity` ...; SI units,
  see `MATERIAL_ATTRIBUTES`) override the material passed in.
* Collider (`load_collider`): a mesh with time-sampled transforms (rigid: `transforms` relative
  to the first sample, row-vector convention as in USD) or time-sampled points (deforming:
  `points`), sample times in seconds from the shot's first frame.

Every problem with an asset raises `AssetError` naming the file and the prim path (the CLI
maps it to exit code 2): missing / unreadable file, missing prim, not a mesh, empty mesh,
NaN or infinite points, bad topology, degenerate triangles (counted; dropped with a warning
when `drop_degenerate`, else an error). Non-manifold edges only warn.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings

import numpy as np

from wick.solver.spec import ClothMaterial, ClothSpec, ColliderSpec

from .frames import axis_matrix, from_solver, to_solver

__all__ = [
    "AssetError", "AssetWarning", "open_stage", "stage_frame", "to_solver_frame", "from_solver_frame",
    "read_mesh", "load_cloth", "load_collider", "MATERIAL_ATTRIBUTES",
]


class AssetError(Exception):
    """A USD asset cannot be used; the message names the file and the prim path."""


class AssetWarning(UserWarning):
    """A USD asset has a problem the solver can live with (non-manifold edges, dropped triangles)."""


MATERIAL_ATTRIBUTES = {
    "wick:arealDensity": "areal_density",
    "wick:stretchStiffness": "stretch_stiffness",
    "wick:shearStiffness": "shear_stiffness",
    "wick:bendStiffness": "bend_stiffness",
    "wick:damping": "damping",
    "wick:thickness": "thickness",
    "wick:friction": "friction",
    "wick:stretchLimit": "stretch_limit",
    "wick:compressLimit": "compress_limit",
    "wick:porosity": "porosity",
}
"""Prim attribute -> ClothMaterial field (values in SI units, whatever the stage units)."""

MAX_MESH_VERTICES = 4_000_000
"""Largest point count of one mesh prim [count]; bigger meshes are refused before any
processing (a cloth or collider that size does not fit a GPU next to its liquid)."""

MAX_MESH_FACE_VERTICES = 16_000_000
"""Largest faceVertexIndices length of one mesh prim [count]."""

DEGENERATE_AREA = 1.0e-12
"""A triangle is degenerate when its area is below this fraction of the mesh's bounding-box
diagonal squared, or when it repeats a vertex [-]."""


# --------------------------------------------------------------------------------------
# stage and frames
# --------------------------------------------------------------------------------------
def open_stage(path: str):
    """Open a USD stage, raising AssetError for a missing or unreadable file."""
    from pxr import Usd

    path = str(path)
    if not os.path.isfile(path):
        raise AssetError(f"{path}: USD file not found")
    try:
        stage = Usd.Stage.Open(path)
    except Exception as e:  # pxr raises Tf.ErrorException
        raise AssetError(f"{path}: cannot read USD file ({str(e).strip().splitlines()[-1] if str(e).strip() else e})") from None
    if stage is None:
        raise AssetError(f"{path}: cannot read USD file")
    return stage


def stage_frame(stage):
    """(meters_per_unit, up_axis 'Y' | 'Z') of a stage."""
    from pxr import UsdGeom

    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    up = str(UsdGeom.GetStageUpAxis(stage)).upper()
    return mpu, up


def to_solver_frame(points, meters_per_unit: float, up_axis: str) -> np.ndarray:
    """Stage-space points [units, up axis] -> solver frame [m, Y-up], float32[..., 3]."""
    return to_solver(points, meters_per_unit, up_axis)


def from_solver_frame(points, meters_per_unit: float, up_axis: str) -> np.ndarray:
    """Solver frame [m, Y-up] -> stage space [units, up axis] (inverse of to_solver_frame)."""
    return from_solver(points, meters_per_unit, up_axis)


def _solver_matrix(mpu: float, up: str) -> np.ndarray:
    """4x4 row-vector matrix taking stage world space to the solver frame."""
    m = np.eye(4)
    m[:3, :3] = axis_matrix(up) * float(mpu)
    return m


# --------------------------------------------------------------------------------------
# meshes
# --------------------------------------------------------------------------------------
def _get_mesh_prim(stage, path: str, prim_path: str):
    from pxr import Sdf, UsdGeom

    try:
        sdf_path = Sdf.Path(prim_path)
    except Exception:
        raise AssetError(f"{path}: invalid prim path {prim_path!r}") from None
    if not sdf_path.IsAbsolutePath() or not sdf_path.IsPrimPath():
        raise AssetError(f"{path}: invalid prim path {prim_path!r} (expected an absolute prim path)")
    prim = stage.GetPrimAtPath(sdf_path)
    if not prim or not prim.IsValid():
        raise AssetError(f"{path}: prim {prim_path} not found")
    if not prim.IsA(UsdGeom.Mesh):
        raise AssetError(f"{path}: prim {prim_path} is a {prim.GetTypeName() or 'typeless prim'}, not a UsdGeom.Mesh")
    return prim


def _time_samples(prim):
    """Sorted time codes at which the prim's points or any xformOp of it or its ancestors are sampled."""
    from pxr import UsdGeom

    codes = set(UsdGeom.Mesh(prim).GetPointsAttr().GetTimeSamples())
    p = prim
    while p and p.IsValid() and not p.IsPseudoRoot():
        x = UsdGeom.Xformable(p)
        if x:
            for op in x.GetOrderedXformOps():
                codes.update(op.GetAttr().GetTimeSamples())
        p = p.GetParent()
    return sorted(codes)


def _world_points(prim, code, mpu, up, where):
    """Points of the mesh at time code `code` in the solver frame, float32[V, 3]."""
    from pxr import Usd, UsdGeom

    tc = Usd.TimeCode(code) if code is not None else Usd.TimeCode.Default()
    pts = UsdGeom.Mesh(prim).GetPointsAttr().Get(tc)
    if pts is None or len(pts) == 0:
        raise AssetError(f"{where}: empty mesh (no points)")
    if len(pts) > MAX_MESH_VERTICES:
        raise AssetError(f"{where}: {len(pts)} points is more than the {MAX_MESH_VERTICES} wick accepts for one "
                         "mesh (decimate it or split it)")
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(p)):
        bad = int((~np.isfinite(p)).any(axis=1).sum())
        raise AssetError(f"{where}: {bad} point(s) are NaN or infinite")
    m = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(tc), dtype=np.float64)
    if not np.all(np.isfinite(m)):
        raise AssetError(f"{where}: world transform is NaN or infinite")
    w = p @ m[:3, :3] + m[3, :3]
    return to_solver_frame(w, mpu, up), m


def _triangulate(prim, n_points: int, where: str):
    """Fan triangulation of faceVertexCounts/Indices, int64[T, 3] (+ source face per triangle)."""
    from pxr import UsdGeom

    mesh = UsdGeom.Mesh(prim)
    counts = mesh.GetFaceVertexCountsAttr().Get()
    idx = mesh.GetFaceVertexIndicesAttr().Get()
    if counts is None or idx is None or len(counts) == 0:
        raise AssetError(f"{where}: empty mesh (no faces)")
    if len(idx) > MAX_MESH_FACE_VERTICES:
        raise AssetError(f"{where}: {len(idx)} face-vertex indices is more than the {MAX_MESH_FACE_VERTICES} "
                         "wick accepts for one mesh")
    counts = np.asarray(counts, np.int64)
    idx = np.asarray(idx, np.int64)
    if np.any(counts < 3):
        raise AssetError(f"{where}: {int((counts < 3).sum())} face(s) with fewer than 3 vertices")
    if counts.sum() != len(idx):
        raise AssetError(f"{where}: faceVertexCounts sum {int(counts.sum())} != {len(idx)} faceVertexIndices")
    if idx.min() < 0 or idx.max() >= n_points:
        raise AssetError(f"{where}: faceVertexIndices out of range [0, {n_points})")
    tris = []
    face = []
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for n in np.unique(counts):
        sel = np.nonzero(counts == n)[0]
        base = start[sel]
        for k in range(1, n - 1):
            tris.append(np.stack([idx[base], idx[base + k], idx[base + k + 1]], axis=1))
            face.append(sel)
    tri = np.concatenate(tris)
    face = np.concatenate(face)
    order = np.lexsort((np.arange(len(face)), face))  # keep the authored face order
    tri, face = tri[order], face[order]
    orient = mesh.GetOrientationAttr().Get()
    if orient == "leftHanded":
        tri = tri[:, [0, 2, 1]]
    return tri, face


def _check_triangles(tri, x, where, drop_degenerate: bool):
    """Count (and drop or reject) degenerate triangles; warn about non-manifold edges."""
    x = np.asarray(x, np.float64)
    diag2 = float(np.sum((x.max(0) - x.min(0)) ** 2)) if len(x) else 0.0
    area = 0.5 * np.linalg.norm(np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]]), axis=1)
    rep = (tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2])
    bad = rep | (area <= DEGENERATE_AREA * max(diag2, 1e-30))
    nbad = int(bad.sum())
    if nbad:
        if not drop_degenerate or nbad == len(tri):
            raise AssetError(f"{where}: {nbad} degenerate triangle(s) of {len(tri)} (zero area or repeated vertex)")
        warnings.warn(f"{where}: dropped {nbad} degenerate triangle(s) of {len(tri)}", AssetWarning, stacklevel=3)
        tri = tri[~bad]
    key = np.sort(tri, axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    ndup = len(tri) - len(first)
    if ndup:  # the same three vertices twice (either winding): keep the first, warn
        warnings.warn(f"{where}: dropped {ndup} duplicate triangle(s) of {len(tri)}", AssetWarning, stacklevel=3)
        tri = tri[np.sort(first)]
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e.sort(axis=1)
    _, cnt = np.unique(e, axis=0, return_counts=True)
    nm = int((cnt > 2).sum())
    if nm:
        warnings.warn(f"{where}: {nm} non-manifold edge(s) (shared by more than two triangles)", AssetWarning,
                      stacklevel=3)
    return tri, nbad, nm


def _check_normals(prim, x, tri, where):
    """Warn when authored normals point against the winding (wick uses the winding)."""
    from pxr import UsdGeom

    try:
        nrm = UsdGeom.Mesh(prim).GetNormalsAttr().Get()
    except Exception:
        return
    if nrm is None or len(nrm) != len(x) or len(tri) == 0:
        return  # only per-vertex normals are compared; others are ignored like all normals
    n = np.asarray(nrm, np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(n)):
        warnings.warn(f"{where}: authored normals are not finite (ignored; wick uses the winding)", AssetWarning,
                      stacklevel=3)
        return
    xx = np.asarray(x, np.float64)
    fn = np.cross(xx[tri[:, 1]] - xx[tri[:, 0]], xx[tri[:, 2]] - xx[tri[:, 0]])
    # normals are in the prim's local frame; a rotation keeps the sign of the comparison only
    # without a transform, so compare in the local frame of the authored points
    pts = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(), np.float64).reshape(-1, 3)
    if len(pts) == len(xx):
        fn = np.cross(pts[tri[:, 1]] - pts[tri[:, 0]], pts[tri[:, 2]] - pts[tri[:, 0]])
    dots = np.einsum("ij,ij->i", fn, n[tri].sum(axis=1))
    frac = float(np.mean(dots < 0.0))
    if frac > 0.5:
        warnings.warn(f"{where}: {100 * frac:.0f}% of authored normals point against the face winding "
                      "(inverted normals; ignored, wick uses the winding)", AssetWarning, stacklevel=3)


def read_mesh(path: str, prim_path: str, time_code=None, drop_degenerate: bool = True):
    """Triangulated mesh of a prim in the solver frame.

    Returns dict(vertices float32[V, 3] [m], triangles int32[T, 3], meters_per_unit, up_axis,
    degenerate (count), non_manifold (count), stage, prim)."""
    stage = open_stage(path)
    prim = _get_mesh_prim(stage, path, prim_path)
    where = f"{path}: prim {prim_path}"
    mpu, up = stage_frame(stage)
    if up not in ("Y", "Z"):
        raise AssetError(f"{where}: unsupported stage upAxis {up!r} (Y or Z)")
    if not (mpu > 0.0 and math.isfinite(mpu)):
        raise AssetError(f"{where}: invalid stage metersPerUnit {mpu} (must be a positive finite number)")
    x, _ = _world_points(prim, time_code, mpu, up, where)
    tri, _face = _triangulate(prim, len(x), where)
    tri, nbad, nm = _check_triangles(tri, x, where, drop_degenerate)
    _check_normals(prim, x, tri, where)
    return dict(vertices=x, triangles=tri.astype(np.int32), meters_per_unit=mpu, up_axis=up, degenerate=nbad,
                non_manifold=nm, stage=stage, prim=prim, where=where)


def _seconds(codes, frame_start, fps):
    return (np.asarray(codes, np.float64) - float(frame_start)) / float(fps)


# --------------------------------------------------------------------------------------
# cloth
# --------------------------------------------------------------------------------------
def load_cloth(path: str, prim_path: str, name: str | None = None, material: ClothMaterial | None = None,
               pin_primvar: str | None = "wick:pin", pin_indices=(), drop_degenerate: bool = True,
               frame_start: float = 1.0, fps: float = 24.0) -> ClothSpec:
    """Read a cloth mesh prim into a ClothSpec (solver frame, SI).

    Args:
        path: USD file.
        prim_path: absolute path of a UsdGeom.Mesh prim.
        name: cloth name (default: the prim's name).
        material: base material (default ClothMaterial()); `wick:*` prim attributes override it.
        pin_primvar: vertex primvar marking pins (> 0.5); None = no primvar pins.
        pin_indices: extra pinned vertex indices (asset point order).
        drop_degenerate: drop degenerate triangles with a warning instead of raising.
        frame_start, fps: shot timing; the rest state is read at time code `frame_start`, and
            time code c is at (c - frame_start) / fps seconds.
    """
    from pxr import UsdGeom

    codes_probe = None
    m = read_mesh(path, prim_path, time_code=frame_start, drop_degenerate=drop_degenerate)
    prim, where = m["prim"], m["where"]
    x, tri = m["vertices"], m["triangles"]
    V = len(x)
    # ---- material from prim attributes
    mat = dataclasses.replace(material) if material is not None else ClothMaterial()
    for attr_name, field in MATERIAL_ATTRIBUTES.items():
        a = prim.GetAttribute(attr_name)
        if a and a.HasAuthoredValue():
            val = a.Get()
            try:
                val = float(val)
            except (TypeError, ValueError):
                raise AssetError(f"{where}: attribute {attr_name} must be a number, got {val!r}") from None
            if not math.isfinite(val):
                raise AssetError(f"{where}: attribute {attr_name} is not finite")
            setattr(mat, field, val)
    # ---- pins
    pins = set(int(i) for i in pin_indices)
    out_of_range = [i for i in pins if i < 0 or i >= V]
    if out_of_range:
        raise AssetError(f"{where}: pin indices {sorted(out_of_range)[:5]} out of range [0, {V})")
    if pin_primvar:
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(pin_primvar)
        if pv and pv.HasValue():
            vals = pv.ComputeFlattened()
            interp = pv.GetInterpolation()
            arr = np.asarray(vals, np.float64).reshape(-1) if vals is not None else np.zeros(0)
            if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(arr) == V:
                pins.update(np.nonzero(arr > 0.5)[0].tolist())
            elif interp == UsdGeom.Tokens.constant and len(arr) >= 1:
                if arr[0] > 0.5:
                    pins.update(range(V))
            else:
                raise AssetError(f"{where}: primvar {pin_primvar} must have vertex interpolation with {V} values "
                                 f"(has {interp!r}, {len(arr)} values)")
    pin_idx = np.asarray(sorted(pins), np.int32)
    # ---- animated pins: follow the prim's own animation
    pin_times = pin_targets = None
    codes = _time_samples(prim)
    if len(pin_idx) and len(codes) > 1:
        mpu, up = m["meters_per_unit"], m["up_axis"]
        tg = []
        for c in codes:
            xc, _ = _world_points(prim, c, mpu, up, where)
            if len(xc) != V:
                raise AssetError(f"{where}: point count changes over time ({len(xc)} at time {c}, {V} at rest)")
            tg.append(xc[pin_idx])
        pin_times = _seconds(codes, frame_start, fps)
        pin_targets = np.asarray(tg, np.float32)
    return ClothSpec(
        name=name or prim.GetName(), vertices=x.astype(np.float32), triangles=tri.astype(np.int32), material=mat,
        pin_indices=pin_idx, pin_sample_times=pin_times, pin_targets=pin_targets, source_path=f"{path}:{prim_path}",
    )


# --------------------------------------------------------------------------------------
# colliders
# --------------------------------------------------------------------------------------
def load_collider(path: str, prim_path: str, times=None, name: str | None = None, frame_start: float = 1.0,
                  fps: float = 24.0, drop_degenerate: bool = True) -> ColliderSpec:
    """Read a collider mesh prim into a ColliderSpec (kind "mesh", solver frame, SI).

    Animation: time-sampled points (deforming; `points` [S, V, 3]) or, with static points,
    time-sampled transforms on the prim or its ancestors (rigid; `transforms` [S, 4, 4]
    relative to the first sample, so `vertices` are the first sample's positions).

    Args:
        times: optional explicit time codes to sample (default: the authored time samples).
        frame_start, fps: time code c is at (c - frame_start) / fps seconds.
    """
    from pxr import Usd, UsdGeom

    stage = open_stage(path)
    prim = _get_mesh_prim(stage, path, prim_path)
    where = f"{path}: prim {prim_path}"
    codes = list(times) if times is not None else _time_samples(prim)
    first = codes[0] if codes else None
    m = read_mesh(path, prim_path, time_code=first, drop_degenerate=drop_degenerate)
    x, tri = m["vertices"], m["triangles"]
    mpu, up = m["meters_per_unit"], m["up_axis"]
    prim = m["prim"]
    spec = ColliderSpec(name=name or prim.GetName(), kind="mesh", vertices=x, triangles=tri)
    if len(codes) > 1:
        points_animated = len(UsdGeom.Mesh(prim).GetPointsAttr().GetTimeSamples()) > 1
        spec.sample_times = _seconds(codes, frame_start, fps)
        if points_animated:
            pts = []
            for c in codes:
                xc, _ = _world_points(prim, c, mpu, up, where)
                if len(xc) != len(x):
                    raise AssetError(f"{where}: point count changes over time ({len(xc)} at time {c}, {len(x)} first)")
                pts.append(xc)
            spec.points = np.asarray(pts, np.float32)
        else:
            S = _solver_matrix(mpu, up)
            mats = [np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(c)), np.float64) @ S
                    for c in codes]
            try:
                inv0 = np.linalg.inv(mats[0])
            except np.linalg.LinAlgError:
                raise AssetError(f"{where}: singular world transform at time {codes[0]}") from None
            spec.transforms = np.asarray([inv0 @ mm for mm in mats], np.float64)
    return spec
