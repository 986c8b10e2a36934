"""``wick export-volumes OUT [--frames A-B]``: OpenVDB volumes and the lighting root from the
compact per-frame states of a shot folder.

GPU farm nodes may lack OpenVDB: ``wick run`` always writes the USD point cache and
``states/<shot>.<FFFF>.npz`` + ``states/meta.json``; this command (on any machine with
OpenVDB, no GPU needed) turns the states into

* ``vdb/<shot>.wetness.<FFFF>.vdb`` (``wetness`` fog grid; only when the shot has cloth),
* ``vdb/<shot>.liquid.<FFFF>.vdb`` (``surface`` level set + ``density`` fog grid),
* ``<shot>_volumes.usd`` (UsdVol volumes over every VDB present in ``vdb/``),
* ``<shot>_lighting.usd`` (volumes layer over the point cache root ``<shot>.usd``).

Voxel size and band come from ``output.vdb`` of the shot's ``resolved_config.yaml`` (or the
``vdb_cfg`` argument / command line): ``voxel_size`` [m] (default 0.01), ``band_width``
[voxels] (default 3) and the optional ``liquid_voxel_size`` [m] (default: ``voxel_size``).
The rasterisers are deterministic, so exporting a copied folder reproduces the voxels of
``wick run`` exactly. Exit codes: 0 done, 2 bad input (no states, bad ``--frames``), 1 other
failures (e.g. OpenVDB missing).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "BadInput",
    "VdbSettings",
    "have_openvdb",
    "load_meta",
    "state_frames",
    "resolve_vdb_settings",
    "export_frame",
    "write_layers",
    "export_volumes",
    "parse_frames",
    "register",
    "main",
]


class BadInput(ValueError):
    """The output folder or the arguments cannot be used (exit code 2)."""


@dataclass(frozen=True)
class VdbSettings:
    voxel_size: float = 0.01
    """Voxel edge of the wetness grid (and of the liquid grids unless overridden) [m]."""
    band_width: float = 3.0
    """Band around the cloth surface and level-set half width [voxels]."""
    liquid_voxel_size: Optional[float] = None
    """Voxel edge of the liquid grids [m]; None = `voxel_size`."""

    @property
    def liquid_voxel(self) -> float:
        return float(self.liquid_voxel_size or self.voxel_size)


def have_openvdb() -> bool:
    """True when OpenVDB can be imported here (``wick run`` then also writes the volumes)."""
    from wick.io.vdb_out import have_openvdb as _have

    return _have()


# --------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------
_STATE_RE = re.compile(r"^(?P<shot>.+)\.(?P<frame>-?\d{4,})\.npz$")


def load_meta(out_dir) -> dict:
    """``<out>/states/meta.json`` as a dict (BadInput when missing or unreadable)."""
    p = Path(out_dir) / "states" / "meta.json"
    if not p.is_file():
        raise BadInput(f"{out_dir}: no states/meta.json (not a wick shot folder, or run without output.states)")
    try:
        meta = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise BadInput(f"{p}: cannot read ({e})") from e
    if "shot" not in meta:
        raise BadInput(f"{p}: no 'shot' entry")
    return meta


def state_frames(out_dir, shot: str) -> List[int]:
    """Frame numbers of the ``states/<shot>.<FFFF>.npz`` files present, ascending."""
    frames = []
    d = Path(out_dir) / "states"
    if not d.is_dir():
        return frames
    for p in d.iterdir():
        if p.name.startswith("."):
            continue  # temporaries of atomic writes
        m = _STATE_RE.match(p.name)
        if m and m.group("shot") == shot:
            frames.append(int(m.group("frame")))
    return sorted(frames)


def state_path(out_dir, shot: str, frame: int) -> Path:
    return Path(out_dir) / "states" / f"{shot}.{frame:04d}.npz"


def vdb_path(out_dir, shot: str, kind: str, frame: int) -> Path:
    """``<out>/vdb/<shot>.<kind>.<FFFF>.vdb`` with kind ``wetness`` or ``liquid``."""
    return Path(out_dir) / "vdb" / f"{shot}.{kind}.{frame:04d}.vdb"


def _get(obj, key, default=None):
    if obj is None:
        return default
    if isinstance(obj, Mapping):
        return obj.get(key, default)
    return getattr(obj, key, default)


def resolve_vdb_settings(out_dir, vdb_cfg=None) -> VdbSettings:
    """VDB settings: `vdb_cfg` (dict, pydantic ``VdbSection`` or VdbSettings; None entries
    ignored) over ``output.vdb`` of ``<out>/resolved_config.yaml`` over the ``vdb`` entry of
    ``states/meta.json`` over the defaults."""
    if isinstance(vdb_cfg, VdbSettings):
        return vdb_cfg
    base: dict = {}
    meta_file = Path(out_dir) / "states" / "meta.json"
    if meta_file.is_file():  # wick run copies output.vdb into meta.json as well
        try:
            base.update(json.loads(meta_file.read_text()).get("vdb") or {})
        except (OSError, ValueError):
            pass
    cfg_file = Path(out_dir) / "resolved_config.yaml"
    if cfg_file.is_file():
        try:
            import yaml

            data = yaml.safe_load(cfg_file.read_text()) or {}
            base.update((data.get("output") or {}).get("vdb") or {})
        except Exception as e:  # a broken config must not hide the states
            print(f"wick export-volumes: ignoring {cfg_file}: {e}", file=sys.stderr)
    vals = {}
    for k in ("voxel_size", "band_width", "liquid_voxel_size"):
        v = _get(vdb_cfg, k, None)
        if v is None:
            v = base.get(k)
        if v is not None:
            vals[k] = float(v)
    s = VdbSettings(**vals)
    if not (s.voxel_size > 0 and s.band_width > 0 and s.liquid_voxel > 0):
        raise BadInput(f"voxel sizes and band width must be > 0, got {s}")
    return s


def _triangles(topology: Mapping) -> np.ndarray:
    """Fan-triangulate a faceVertexCounts/faceVertexIndices topology: int64 [T, 3]."""
    counts = np.asarray(topology["faceVertexCounts"], np.int64)
    idx = np.asarray(topology["faceVertexIndices"], np.int64)
    if counts.size == 0:
        return np.zeros((0, 3), np.int64)
    if np.all(counts == 3):
        return idx.reshape(-1, 3)
    tris = []
    start = 0
    for c in counts:
        f = idx[start:start + c]
        for k in range(1, c - 1):
            tris.append((f[0], f[k], f[k + 1]))
        start += c
    return np.asarray(tris, np.int64).reshape(-1, 3)


def _in_units(metres: float, meters_per_unit: float) -> float:
    """A length [m] in output units, rounded to 12 significant digits (0.005 / 0.01 -> 0.5)."""
    return float(f"{float(metres) / float(meters_per_unit):.12g}")


def _to_output(points, meta) -> np.ndarray:
    from wick.io.frames import from_solver

    return from_solver(points, float(meta.get("meters_per_unit", 1.0)), str(meta.get("up_axis", "Y")))


# --------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------
def export_frame(out_dir, frame: int, meta: Optional[dict] = None, vdb_cfg=None) -> Dict[str, dict]:
    """Write the VDB files of one frame from its state file. Returns {kind: summary}."""
    from wick.io.vdb_out import write_liquid_vdb, write_wetness_vdb

    out = Path(out_dir)
    meta = meta if meta is not None else load_meta(out)
    shot = str(meta["shot"])
    settings = resolve_vdb_settings(out, vdb_cfg)
    sp = state_path(out, shot, frame)
    if not sp.is_file():
        raise BadInput(f"{sp}: missing state file")
    mpu = float(meta.get("meters_per_unit", 1.0))
    common = {
        "shot": shot,
        "frame": int(frame),
        "meters_per_unit": mpu,
        "up_axis": str(meta.get("up_axis", "Y")).upper(),
        "fps": float(meta.get("fps", 24.0)),
    }
    result: Dict[str, dict] = {}
    with np.load(sp) as st:
        if "time" in st:
            common["time"] = float(st["time"])
        topo = meta.get("cloth_topology") or {}
        if topo:
            pts, tris, wet, offset = [], [], [], 0
            s_max = meta.get("s_max")
            for name, t in topo.items():
                key = f"cloth_{name}_points"
                if key not in st:
                    raise BadInput(f"{sp}: no {key} for cloth {name!r} of meta.json")
                p = np.asarray(st[key], np.float32).reshape(-1, 3)
                w = np.asarray(st[f"cloth_{name}_wetness"], np.float32) if f"cloth_{name}_wetness" in st else np.zeros(len(p), np.float32)
                pts.append(_to_output(p, meta))
                tris.append(_triangles(t) + offset)
                wet.append(w.reshape(-1))
                offset += len(p)
            if isinstance(s_max, Mapping):  # per-cloth s_max: clamp each cloth's nodes first
                wet = [np.clip(w, 0.0, float(s_max.get(n, np.inf))) for w, n in zip(wet, topo)]
                s_max = max(float(v) for v in s_max.values()) if s_max else None
            m = dict(common, s_max=float(s_max) if s_max is not None else -1.0,
                     voxel_size_m=settings.voxel_size)
            result["wetness"] = write_wetness_vdb(
                vdb_path(out, shot, "wetness", frame), np.concatenate(pts), np.concatenate(tris),
                np.concatenate(wet), _in_units(settings.voxel_size, mpu), settings.band_width, meta=m,
                s_max=None if s_max is None else float(s_max))
        x = np.asarray(st["liquid_x"], np.float32).reshape(-1, 3) if "liquid_x" in st else np.zeros((0, 3), np.float32)
        if "liquid_radius" in st:
            r = np.asarray(st["liquid_radius"], np.float64).reshape(-1)
        else:
            r = np.full(len(x), float(meta.get("particle_radius", 0.005)))
        m = dict(common, voxel_size_m=settings.liquid_voxel)
        result["liquid"] = write_liquid_vdb(
            vdb_path(out, shot, "liquid", frame), _to_output(x, meta), r / mpu,
            _in_units(settings.liquid_voxel, mpu), settings.band_width, meta=m)
    return result


def _vdb_bbox(path: Path) -> Optional[Tuple[Tuple[float, ...], Tuple[float, ...]]]:
    """World bounds [output units] of the active voxels of every grid in a file (metadata only)."""
    from wick.io.vdb_out import openvdb_module

    vdb = openvdb_module()
    lo, hi = None, None
    for g in vdb.readAllGridMetadata(str(path)):
        gm = dict(g.metadata)
        if "file_bbox_min" not in gm or int(gm.get("file_voxel_count", 0)) == 0:
            continue
        vs = float(gm["voxel_size"])
        a = np.asarray(gm["file_bbox_min"], np.float64) * vs - 0.5 * vs
        b = np.asarray(gm["file_bbox_max"], np.float64) * vs + 0.5 * vs
        lo = a if lo is None else np.minimum(lo, a)
        hi = b if hi is None else np.maximum(hi, b)
    if lo is None:
        return None
    return tuple(map(float, lo)), tuple(map(float, hi))


def vdb_frames(out_dir, shot: str, kind: str) -> List[int]:
    """Frames with a ``vdb/<shot>.<kind>.<FFFF>.vdb`` file, ascending."""
    d = Path(out_dir) / "vdb"
    rx = re.compile(rf"^{re.escape(shot)}\.{kind}\.(-?\d{{4,}})\.vdb$")
    if not d.is_dir():
        return []
    return sorted(int(m.group(1)) for p in d.iterdir() if (m := rx.match(p.name)))


def write_layers(out_dir, meta: Optional[dict] = None) -> Dict[str, Path]:
    """(Re)write ``<shot>_volumes.usd`` over every VDB present and ``<shot>_lighting.usd``."""
    from wick.io.usd_volumes import write_lighting_root, write_volumes_layer

    out = Path(out_dir)
    meta = meta if meta is not None else load_meta(out)
    shot = str(meta["shot"])
    entries = {}
    for kind in ("wetness", "liquid"):
        entries[kind] = {
            f: (f"vdb/{vdb_path(out, shot, kind, f).name}", _vdb_bbox(vdb_path(out, shot, kind, f)))
            for f in vdb_frames(out, shot, kind)
        }
    frames = sorted(set(entries["wetness"]) | set(entries["liquid"]))
    paths = {}
    if frames:
        paths["volumes"] = write_volumes_layer(out, shot, meta, entries["wetness"], entries["liquid"])
    paths["lighting"] = write_lighting_root(out, shot, meta, frames)
    return paths


def export_volumes(out_dir, frames: Optional[Iterable[int]] = None, vdb_cfg=None,
                   layers: bool = True, progress=None) -> dict:
    """Build the VDBs of `frames` (default: every state present) and the USD layers.

    Args:
        out_dir: the shot folder (``states/`` must exist).
        frames: frame numbers, or None for all states; frames without a state are BadInput.
        vdb_cfg: settings overriding ``output.vdb`` of ``resolved_config.yaml`` (see
            `resolve_vdb_settings`).
        layers: also (re)write the volumes layer and the lighting root.
        progress: optional callable(frame, summaries) after each frame.

    Returns: {"frames": [...], "files": {frame: {kind: summary}}, "layers": {name: path}}.
    """
    out = Path(out_dir)
    meta = load_meta(out)
    shot = str(meta["shot"])
    have = state_frames(out, shot)
    if not have:
        raise BadInput(f"{out}: no states/{shot}.<FFFF>.npz files")
    if frames is None:
        todo = have
    else:
        todo = sorted(set(int(f) for f in frames))
        missing = sorted(set(todo) - set(have))
        if missing:
            raise BadInput(f"{out}: no state for frames {_ranges(missing)} (have {_ranges(have)})")
    if not have_openvdb():
        raise RuntimeError("OpenVDB is not installed here (python3-openvdb); run wick export-volumes elsewhere")
    settings = resolve_vdb_settings(out, vdb_cfg)
    files = {}
    for f in todo:
        files[f] = export_frame(out, f, meta, settings)
        if progress is not None:
            progress(f, files[f])
    paths = write_layers(out, meta) if layers else {}
    return {"frames": todo, "files": files, "layers": paths}


def _ranges(frames: Sequence[int]) -> str:
    if not frames:
        return "none"
    out, start, prev = [], frames[0], frames[0]
    for f in list(frames[1:]) + [None]:
        if f is not None and f == prev + 1:
            prev = f
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if f is not None:
            start = prev = f
    return ",".join(out)


def parse_frames(text: Optional[str]) -> Optional[List[int]]:
    """``"1001-1010"``, ``"1005"`` or ``"1001-1003,1010"`` -> frame list (None for None)."""
    if text is None:
        return None
    frames: List[int] = []
    for part in str(text).split(","):
        part = part.strip()
        m = re.fullmatch(r"(-?\d+)(?:\s*-\s*(-?\d+))?", part)
        if not m:
            raise BadInput(f"--frames: cannot read {part!r} (use A-B, e.g. 1001-1024)")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        if b < a:
            raise BadInput(f"--frames: {part!r} ends before it starts")
        frames.extend(range(a, b + 1))
    return frames


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------
def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="shot output folder (with states/)")
    p.add_argument("--frames", default=None, help="frames to export, A-B (default: all states)")
    p.add_argument("--voxel-size", type=float, default=None, help="override output.vdb.voxel_size [m]")
    p.add_argument("--band-width", type=float, default=None, help="override output.vdb.band_width [voxels]")
    p.add_argument("--liquid-voxel-size", type=float, default=None,
                   help="override output.vdb.liquid_voxel_size [m]")
    p.add_argument("--layers-only", action="store_true",
                   help="only rewrite <shot>_volumes.usd and <shot>_lighting.usd over the VDBs present")
    p.add_argument("--quiet", action="store_true")


def run_cli(args: argparse.Namespace) -> int:
    """Run ``export-volumes`` from parsed arguments; returns the exit code."""
    try:
        out = Path(args.out)
        if not out.is_dir():
            raise BadInput(f"{out}: no such folder")
        if args.layers_only:
            paths = write_layers(out)
            if not args.quiet:
                for k, v in paths.items():
                    print(f"{k}: {v}")
            return 0
        cfg = {"voxel_size": args.voxel_size, "band_width": args.band_width,
               "liquid_voxel_size": args.liquid_voxel_size}

        def _progress(frame, summ):
            if not args.quiet:
                parts = ", ".join(f"{k} {v['active_voxels']} voxels" for k, v in summ.items())
                print(f"frame {frame}: {parts}", flush=True)

        res = export_volumes(out, parse_frames(args.frames), cfg, progress=_progress)
        if not args.quiet:
            for k, v in res["layers"].items():
                print(f"{k}: {v}")
        return 0
    except BadInput as e:
        print(f"wick export-volumes: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - the CLI reports every failure with exit code 1
        print(f"wick export-volumes: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``export-volumes`` to a ``wick`` argparse sub-parser set (``func`` -> exit code)."""
    p = subparsers.add_parser(
        "export-volumes", help="build OpenVDB volumes and the lighting root from a shot's states",
        description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    p.set_defaults(func=run_cli)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="wick export-volumes")
    _add_arguments(p)
    return run_cli(p.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
