"""USD volumes over the OpenVDB files and the shot's lighting root.

Layers written into the shot folder ``<out>/`` (all asset paths relative, ``./...``):

``<shot>_volumes.usd`` (text USD)
    ``/World/Volumes`` (Xform) with

    * ``/World/Volumes/Wetness`` (``UsdVol.Volume``): ``field:wetness`` and ``field:density``
      both target ``/World/Volumes/Wetness/wetness``, a ``UsdVol.OpenVDBAsset`` with
      ``fieldName = "wetness"``, ``fieldClass = "fogVolume"``, ``fieldDataType = "float"`` and a
      time-sampled ``filePath`` (one ``./vdb/<shot>.wetness.<FFFF>.vdb`` per frame, time code =
      frame number). ``field:density`` is the name renderers (Karma, Cycles, RenderMan) look
      for; shaders that want the saturation by name read ``wetness``.
    * ``/World/Volumes/Liquid`` (``UsdVol.Volume``): ``field:density`` ->
      ``Liquid/density`` (fog, ``fieldClass = "fogVolume"``) and ``field:surface`` ->
      ``Liquid/surface`` (level set, ``fieldClass = "levelSet"``), both on
      ``./vdb/<shot>.liquid.<FFFF>.vdb``.

    Each Volume has a time-sampled ``extent`` (the active voxels' bounds) [output units].
``<shot>_lighting.usd`` (text USD)
    the root lighting opens: ``subLayers = [./<shot>_volumes.usd, ./<shot>.usd]`` (the
    volumes over the point cache root written by ``wick.io.usd_out``: liquid points, cloth
    meshes, colliders), stage metadata ``upAxis``, ``metersPerUnit``, ``framesPerSecond``,
    ``timeCodesPerSecond``, ``startTimeCode``/``endTimeCode`` (the point cache's range, widened
    to the volume frames) and ``defaultPrim = "World"``.

Checks used by the tests and by ``wick export-volumes``: `validate_stage` (UsdValidation, all
registered validators), `missing_assets` (every layer and asset named, through
``UsdUtils.ComputeAllDependencies`` and the time samples of every asset attribute) and
`blender_type_problems` (authored primvars limited to what Blender's USD importer reads).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import List, Mapping, Optional, Sequence, Tuple

from pxr import Gf, Sdf, Usd, UsdGeom, UsdVol, Vt

__all__ = [
    "volumes_layer_name",
    "lighting_root_name",
    "write_volumes_layer",
    "write_lighting_root",
    "validate_stage",
    "missing_assets",
    "blender_type_problems",
    "BLENDER_PRIMVAR_TYPES",
]

BLENDER_PRIMVAR_TYPES = frozenset(
    {
        "float", "float[]",
        "float3", "float3[]", "color3f", "color3f[]", "normal3f", "normal3f[]",
        "point3f", "point3f[]", "vector3f", "vector3f[]",
        "int", "int[]",
    }
)
"""Primvar value types Blender's USD importer turns into attributes (float, float3 roles, int)."""


def volumes_layer_name(shot: str) -> str:
    return f"{shot}_volumes.usd"


def lighting_root_name(shot: str) -> str:
    return f"{shot}_lighting.usd"


def _export(layer: Sdf.Layer, path: Path) -> None:
    from wick.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        if not layer.Export(str(tmp), args={"format": "usda"}):
            raise OSError(f"could not write {path}")


def _set_stage_metadata(layer: Sdf.Layer, meta: Mapping, start: float, end: float) -> None:
    fps = float(meta.get("fps", 24.0))
    layer.defaultPrim = "World"
    layer.framesPerSecond = fps
    layer.timeCodesPerSecond = fps
    layer.startTimeCode = float(start)
    layer.endTimeCode = float(end)
    layer.pseudoRoot.SetInfo("upAxis", str(meta.get("up_axis", "Y")).upper())
    layer.pseudoRoot.SetInfo("metersPerUnit", float(meta.get("meters_per_unit", 1.0)))


def _extent_value(bbox) -> Vt.Vec3fArray:
    if bbox is None:
        return Vt.Vec3fArray([Gf.Vec3f(0.0), Gf.Vec3f(0.0)])
    lo, hi = bbox
    return Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])


def _field(stage: Usd.Stage, path: str, name: str, field_class: str, files: Mapping[int, str]):
    f = UsdVol.OpenVDBAsset.Define(stage, path)
    f.CreateFieldNameAttr(name)
    f.CreateFieldClassAttr(field_class)
    f.CreateFieldDataTypeAttr("float")
    attr = f.CreateFilePathAttr()
    for frame in sorted(files):
        attr.Set(Sdf.AssetPath(files[frame]), Usd.TimeCode(float(frame)))
    return f


def write_volumes_layer(out_dir, shot: str, meta: Mapping,
                        wetness: Optional[Mapping[int, Tuple[str, object]]] = None,
                        liquid: Optional[Mapping[int, Tuple[str, object]]] = None) -> Path:
    """Write ``<out>/<shot>_volumes.usd``.

    Args:
        out_dir: the shot folder.
        shot: shot name.
        meta: ``states/meta.json`` content (``fps``, ``meters_per_unit``, ``up_axis``, ``frames``).
        wetness / liquid: {frame: (relative path of the VDB from out_dir, bbox)} where bbox is
            ((xmin, ymin, zmin), (xmax, ymax, zmax)) [output units] or None for an empty grid.
            A missing or empty mapping leaves that Volume out.

    Returns: the layer path.
    """
    out = Path(out_dir)
    wetness = dict(wetness or {})
    liquid = dict(liquid or {})
    frames = sorted(set(wetness) | set(liquid))
    first, last = _frame_range(meta, frames)
    layer = Sdf.Layer.CreateAnonymous(".usda")
    _set_stage_metadata(layer, meta, first, last)
    stage = Usd.Stage.Open(layer)
    UsdGeom.Xform.Define(stage, "/World")
    UsdGeom.Xform.Define(stage, "/World/Volumes")
    if wetness:
        vol = UsdVol.Volume.Define(stage, "/World/Volumes/Wetness")
        files = {f: _rel(p) for f, (p, _) in wetness.items()}
        fld = _field(stage, "/World/Volumes/Wetness/wetness", "wetness", "fogVolume", files)
        vol.CreateFieldRelationship("wetness", fld.GetPath())
        vol.CreateFieldRelationship("density", fld.GetPath())
        ext = vol.CreateExtentAttr()
        for f in sorted(wetness):
            ext.Set(_extent_value(wetness[f][1]), Usd.TimeCode(float(f)))
    if liquid:
        vol = UsdVol.Volume.Define(stage, "/World/Volumes/Liquid")
        files = {f: _rel(p) for f, (p, _) in liquid.items()}
        dens = _field(stage, "/World/Volumes/Liquid/density", "density", "fogVolume", files)
        surf = _field(stage, "/World/Volumes/Liquid/surface", "surface", "levelSet", files)
        vol.CreateFieldRelationship("density", dens.GetPath())
        vol.CreateFieldRelationship("surface", surf.GetPath())
        ext = vol.CreateExtentAttr()
        for f in sorted(liquid):
            ext.Set(_extent_value(liquid[f][1]), Usd.TimeCode(float(f)))
    path = out / volumes_layer_name(shot)
    _export(layer, path)
    return path


def write_lighting_root(out_dir, shot: str, meta: Mapping, frames: Sequence[int] = ()) -> Path:
    """Write ``<out>/<shot>_lighting.usd`` composing the volumes layer over the point cache.

    Sub-layers that do not exist in ``out_dir`` are left out (so every path the root names
    exists); when the point cache ``<shot>.usd`` is absent the root defines ``/World`` itself.
    """
    out = Path(out_dir)
    first, last = _frame_range(meta, list(frames))
    cache = out / f"{shot}.usd"
    if cache.exists():  # the same time range as the point cache (the frames it holds)
        c = Sdf.Layer.OpenAsAnonymous(str(cache), metadataOnly=True)
        if c is not None and c.HasStartTimeCode() and c.HasEndTimeCode():
            first, last = float(c.startTimeCode), float(c.endTimeCode)
            if frames:
                first, last = min(first, float(min(frames))), max(last, float(max(frames)))
    layer = Sdf.Layer.CreateAnonymous(".usda")
    _set_stage_metadata(layer, meta, first, last)
    layer.comment = f"wick lighting root of shot {shot}: volumes over the point cache"
    subs = []
    for name in (volumes_layer_name(shot), f"{shot}.usd"):
        if (out / name).exists():
            subs.append(f"./{name}")
    layer.subLayerPaths = subs
    if not (out / f"{shot}.usd").exists():
        Sdf.PrimSpec(layer, "World", Sdf.SpecifierDef, "Xform")
    path = out / lighting_root_name(shot)
    _export(layer, path)
    return path


def _rel(p: str) -> str:
    p = str(p).replace(os.sep, "/")
    return p if p.startswith("./") or p.startswith("../") else f"./{p}"


def _frame_range(meta: Mapping, frames: Sequence[int]) -> Tuple[float, float]:
    """Start/end time codes: the frames written, else the shot's range of meta.json."""
    if frames:
        return float(min(frames)), float(max(frames))
    fr = meta.get("frames")
    if fr and len(fr) == 2:
        return float(fr[0]), float(fr[1])
    return 1001.0, 1001.0


# --------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------
def validate_stage(stage_or_path) -> List[Tuple[str, str, str]]:
    """Run every registered UsdValidation validator on a stage.

    Returns a list of (type, error name, message) for the errors only (warnings and infos
    are left out).
    """
    from pxr import UsdValidation

    stage = Usd.Stage.Open(str(stage_or_path)) if not isinstance(stage_or_path, Usd.Stage) else stage_or_path
    reg = UsdValidation.ValidationRegistry()
    ctx = UsdValidation.ValidationContext(reg.GetOrLoadAllValidators())
    out = []
    for e in ctx.Validate(stage):
        if e.GetType() == UsdValidation.ValidationErrorType.Error:
            out.append((str(e.GetType()), str(e.GetName()), str(e.GetMessage())))
    return out


def missing_assets(root_path) -> List[str]:
    """Every layer or asset a stage names (sub-layers, references, clips, time-sampled asset
    attributes) that cannot be resolved to an existing file; [] when all exist."""
    from pxr import UsdUtils

    root_path = str(root_path)
    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(root_path)
    missing = [str(u) for u in unresolved]
    for a in assets:
        if not os.path.exists(str(a)):
            missing.append(str(a))
    stage = Usd.Stage.Open(root_path)
    for prim in stage.Traverse():
        for attr in prim.GetAttributes():
            if attr.GetTypeName() not in (Sdf.ValueTypeNames.Asset, Sdf.ValueTypeNames.AssetArray):
                continue
            times = attr.GetTimeSamples() or [Usd.TimeCode.Default()]
            for t in times:
                v = attr.Get(t)
                vals = v if isinstance(v, (list, tuple, Sdf.AssetPathArray)) else [v]
                for ap in vals:
                    if ap is None or not ap.path:
                        continue
                    if not ap.resolvedPath or not os.path.exists(ap.resolvedPath):
                        missing.append(f"{prim.GetPath()}.{attr.GetName()}@{t}: {ap.path}")
    return sorted(set(missing))


def blender_type_problems(stage_or_path, time=None) -> List[str]:
    """Problems Blender's USD importer would have with the geometry of a stage.

    * authored primvars must be float, float3 (any role) or int (scalars or arrays);
    * ``UsdGeom.Points``: ``ids`` (when authored) must be ``int64[]``, ``widths`` must be per
      point (``vertex``/``varying`` interpolation, one width per point) at `time`.

    Returns human-readable problems; [] when none.
    """
    stage = Usd.Stage.Open(str(stage_or_path)) if not isinstance(stage_or_path, Usd.Stage) else stage_or_path
    t = Usd.TimeCode(float(time)) if time is not None else Usd.TimeCode(stage.GetStartTimeCode())
    problems = []
    for prim in stage.Traverse():
        for pv in UsdGeom.PrimvarsAPI(prim).GetAuthoredPrimvars():
            tn = str(pv.GetTypeName())
            if tn not in BLENDER_PRIMVAR_TYPES:
                problems.append(f"{pv.GetAttr().GetPath()}: primvar type {tn} is not read by Blender")
        if prim.IsA(UsdGeom.Points):
            pts = UsdGeom.Points(prim)
            n = len(pts.GetPointsAttr().Get(t) or [])
            ids = pts.GetIdsAttr()
            if ids.HasAuthoredValue():
                specs = ids.GetPropertyStack(t)
                tn = str(specs[0].typeName) if specs else str(ids.GetTypeName())
                if tn != "int64[]" or not isinstance(ids.Get(t), (Vt.Int64Array, type(None))):
                    problems.append(f"{prim.GetPath()}.ids is {tn}, not int64[]")
            w = pts.GetWidthsAttr()
            if w.HasAuthoredValue():
                nw = len(w.Get(t) or [])
                interp = pts.GetWidthsInterpolation()
                if interp not in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) or nw != n:
                    problems.append(
                        f"{prim.GetPath()}.widths: {nw} values ({interp}) for {n} points, not per point")
    return problems
