"""``wick preview OUT``: headless previews of a shot folder (no GPU, no USD, no OpenVDB).

Reads the compact states (``states/<shot>.<FFFF>.npz`` + ``states/meta.json``),
``ledger.csv`` and ``timings.csv`` and writes into ``<out>/preview/``:

* ``frames/<shot>.<FFFF>.png`` -- one image per frame: cloth triangles coloured by saturation
  (dry -> wet colour ramp over [0, s_max], Lambert-shaded with a head light), liquid particles
  as discs of their own radius, colliders in grey; orthographic camera, fixed over the shot;
* ``<shot>.contact.png`` -- a contact sheet of up to ``--sheet`` frames spread over the shot;
* ``<shot>.mp4`` -- the frames as an H.264 movie at the shot's fps (imageio-ffmpeg);
* ``<shot>.ledger.png`` -- mass ledger per frame (injected, free, absorbed, in flight, killed
  [kg]) and its relative error [-];
* ``<shot>.timings.png`` -- per-stage timings per frame [ms] (every column of timings.csv
  but ``frame``), stacked.

Rendering uses matplotlib's Agg backend (painter's algorithm in depth slabs), so it runs on
farm nodes without a display. Exit codes: 0 done, 2 bad input (no states, bad ``--frames``),
1 other failures.
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np

__all__ = [
    "Camera",
    "wetness_colormap",
    "render_frame",
    "render_frames",
    "contact_sheet",
    "write_movie",
    "plot_ledger",
    "plot_timings",
    "preview",
    "preview_shot",
    "register",
    "main",
]

DRY = (0.86, 0.80, 0.68)
"""Colour of dry cloth (saturation 0), linear RGB in [0, 1]."""
WET = (0.10, 0.22, 0.48)
"""Colour of saturated cloth (saturation s_max)."""
LIQUID = (0.25, 0.60, 0.95)
COLLIDER = (0.62, 0.62, 0.64)
BACKGROUND = (0.16, 0.16, 0.18)
VIEWS = {"persp": (35.0, 25.0), "front": (0.0, 0.0), "side": (90.0, 0.0), "top": (0.0, 90.0)}
"""Named views: (azimuth about the up axis, elevation) [deg] in the solver frame (Y-up)."""


def _mpl():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return matplotlib, plt


def wetness_colormap():
    """Matplotlib colormap from DRY (s = 0) to WET (s = s_max), linear."""
    matplotlib, _ = _mpl()
    from matplotlib.colors import LinearSegmentedColormap

    return LinearSegmentedColormap.from_list("wick_wetness", [DRY, WET])


@dataclass
class Camera:
    """Orthographic camera in the SOLVER frame (Y-up, metres).

    azimuth / elevation [deg]: the view direction turns by `azimuth` about +Y (0 looks along
    -Z) and tilts down by `elevation` (90 looks straight down). `center` [m] and `half_height`
    [m] frame the view; `width`/`height` are the image size [px].
    """

    azimuth: float = 35.0
    elevation: float = 25.0
    center: tuple = (0.0, 0.0, 0.0)
    half_height: float = 1.0
    width: int = 640
    height: int = 480

    def rotation(self) -> np.ndarray:
        """Row-vector rotation world -> camera (x right, y up, z towards the viewer)."""
        a, e = np.radians(self.azimuth), np.radians(self.elevation)
        ry = np.array([[np.cos(a), 0.0, -np.sin(a)], [0.0, 1.0, 0.0], [np.sin(a), 0.0, np.cos(a)]])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(e), np.sin(e)], [0.0, -np.sin(e), np.cos(e)]])
        return ry @ rx

    def project(self, p) -> np.ndarray:
        """World points [m] [N, 3] -> camera coordinates [m] [N, 3] (z towards the viewer)."""
        return (np.asarray(p, np.float64).reshape(-1, 3) - np.asarray(self.center, np.float64)) @ self.rotation()

    @property
    def light(self) -> np.ndarray:
        """Head light direction in the world (towards the viewer), unit [3]."""
        return self.rotation() @ np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------
def _load_meta(out: Path) -> dict:
    from .export_volumes import load_meta

    return load_meta(out)


def _triangles(topo) -> np.ndarray:
    from .export_volumes import _triangles as tri

    return tri(topo)


def _load_state(out: Path, shot: str, frame: int) -> dict:
    from .export_volumes import state_path

    with np.load(state_path(out, shot, frame)) as st:
        return {k: st[k] for k in st.files}


def _meshes(state: dict, meta: dict):
    """[(kind, name, points [V,3] m, tris [T,3], wetness [V] or None)] of a frame."""
    out = []
    for name, topo in (meta.get("cloth_topology") or {}).items():
        if f"cloth_{name}_points" in state:
            w = state.get(f"cloth_{name}_wetness")
            out.append(("cloth", name, np.asarray(state[f"cloth_{name}_points"], np.float64), _triangles(topo),
                        None if w is None else np.asarray(w, np.float64)))
    for name, topo in (meta.get("colliders") or {}).items():
        key = f"collider_{name}_points"
        if key in state and isinstance(topo, dict) and "faceVertexCounts" in topo:
            out.append(("collider", name, np.asarray(state[key], np.float64), _triangles(topo), None))
    return out


def _s_max(meta: dict, name: Optional[str] = None) -> float:
    s = meta.get("s_max", 1.0)
    if isinstance(s, dict):
        return float(s.get(name, max(s.values()) if s else 1.0))
    return float(s)


def fit_camera(out: Path, meta: dict, frames: Sequence[int], view: str = "persp",
               width: int = 640, height: int = 480) -> Camera:
    """A camera of `view` that frames the cloth and liquid of every frame (5 % margin)."""
    az, el = VIEWS[view]
    cam = Camera(az, el, (0.0, 0.0, 0.0), 1.0, width, height)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for f in frames:
        st = _load_state(out, str(meta["shot"]), f)
        pts = [m[2] for m in _meshes(st, meta) if m[0] == "cloth"]
        if "liquid_x" in st and len(st["liquid_x"]):
            pts.append(np.asarray(st["liquid_x"], np.float64))
        for p in pts:
            if len(p):
                q = cam.project(p)
                lo, hi = np.minimum(lo, q.min(0)), np.maximum(hi, q.max(0))
    if not np.all(np.isfinite(lo)):
        return cam
    mid = 0.5 * (lo + hi)
    centre = mid @ cam.rotation().T  # back to the world (rotation is orthonormal)
    aspect = width / height
    half = 0.5 * max(hi[1] - lo[1], (hi[0] - lo[0]) / aspect, 1e-3) * 1.05
    return Camera(az, el, tuple(map(float, centre)), float(half), width, height)


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------
def render_frame(state: dict, meta: dict, camera: Camera, label: Optional[str] = None,
                 slabs: int = 12) -> np.ndarray:
    """One preview image, uint8 [height, width, 3].

    Cloth face colour = ramp(mean node saturation / s_max) * (0.35 + 0.65 |n . l|) with l the
    head light; a face seen head-on has exactly the ramp colour. Liquid particles are discs of
    diameter 2 r (their own radius) at 80 % opacity. Depth order: the scene is cut into
    `slabs` depth slabs drawn far to near, faces then particles in each.
    """
    matplotlib, plt = _mpl()
    from matplotlib.collections import PolyCollection

    cmap = wetness_colormap()
    W, H = int(camera.width), int(camera.height)
    dpi = 100.0
    fig = plt.figure(figsize=(W / dpi, H / dpi), dpi=dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_facecolor(BACKGROUND)
    fig.patch.set_facecolor(BACKGROUND)
    aspect = W / H
    hh = camera.half_height
    ax.set_xlim(-hh * aspect, hh * aspect)
    ax.set_ylim(-hh, hh)
    ax.set_axis_off()
    light = camera.light

    polys, colours, depths = [], [], []
    for kind, name, p, tri, wet in _meshes(state, meta):
        if len(tri) == 0:
            continue
        q = camera.project(p)
        a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n, axis=1)
        shade = 0.35 + 0.65 * np.abs(n @ light) / np.where(nn > 0, nn, 1.0)
        if kind == "cloth":
            s = np.zeros(len(p)) if wet is None else wet
            smax = _s_max(meta, name)
            base = cmap(np.clip(s[tri].mean(1) / smax, 0.0, 1.0))[:, :3]
        else:
            base = np.tile(COLLIDER, (len(tri), 1))
        polys.append(q[tri][:, :, :2])
        colours.append(np.clip(base * shade[:, None], 0, 1))
        depths.append(q[tri][:, :, 2].mean(1))
    x = np.asarray(state.get("liquid_x", np.zeros((0, 3))), np.float64).reshape(-1, 3)
    r = np.asarray(state.get("liquid_radius", np.full(len(x), float(meta.get("particle_radius", 0.005)))))
    qx = camera.project(x) if len(x) else np.zeros((0, 3))
    polys = np.concatenate(polys) if polys else np.zeros((0, 3, 2))
    colours = np.concatenate(colours) if colours else np.zeros((0, 3))
    depths = np.concatenate(depths) if depths else np.zeros(0)
    all_d = np.concatenate([depths, qx[:, 2]])
    if len(all_d):
        edges = np.linspace(all_d.min(), all_d.max() + 1e-9, slabs + 1)
        px_per_m = H / (2.0 * hh)
        for k in range(slabs):
            sel = (depths >= edges[k]) & (depths < edges[k + 1])
            if np.any(sel):
                order = np.argsort(depths[sel], kind="stable")
                pc = PolyCollection(polys[sel][order], facecolors=colours[sel][order], edgecolors="none",
                                    antialiased=False, zorder=2 * k)
                ax.add_collection(pc)
            ps = (qx[:, 2] >= edges[k]) & (qx[:, 2] < edges[k + 1])
            if np.any(ps):
                size_pt = 2.0 * r[ps] * px_per_m * 72.0 / dpi  # diameter [points]
                ax.scatter(qx[ps, 0], qx[ps, 1], s=size_pt ** 2, c=[LIQUID], alpha=0.8,
                           linewidths=0, zorder=2 * k + 1)
    if label:
        ax.text(0.01, 0.99, label, transform=ax.transAxes, va="top", ha="left", color="white",
                fontsize=9, family="monospace", zorder=10 ** 6)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()
    plt.close(fig)
    return img


def _label(meta: dict, frame: int, state: dict) -> str:
    n = len(state.get("liquid_x", ()))
    t = float(state.get("time", np.nan))
    wets = [np.asarray(v).max() for k, v in state.items() if k.startswith("cloth_") and k.endswith("_wetness") and len(v)]
    s = f"  max s {max(wets):.2f}" if wets else ""
    return f"{meta['shot']}  {frame:04d}  t={t:.3f}s  {n} particles{s}"


def render_frames(out, frames: Optional[Sequence[int]] = None, view: str = "persp",
                  width: int = 640, height: int = 480) -> Dict[int, Path]:
    """Render the PNG frames into ``<out>/preview/frames/``. Returns {frame: png path}."""
    import imageio.v2 as imageio
    from .atomic import atomic_path
    from .export_volumes import BadInput, state_frames

    out = Path(out)
    meta = _load_meta(out)
    shot = str(meta["shot"])
    have = state_frames(out, shot)
    if not have:
        raise BadInput(f"{out}: no states/{shot}.<FFFF>.npz files")
    todo = have if frames is None else sorted(set(int(f) for f in frames))
    missing = sorted(set(todo) - set(have))
    if missing:
        raise BadInput(f"{out}: no state for frames {missing[:5]}{'...' if len(missing) > 5 else ''}")
    cam = fit_camera(out, meta, todo, view, width, height)
    res = {}
    for f in todo:
        st = _load_state(out, shot, f)
        img = render_frame(st, meta, cam, _label(meta, f, st))
        path = out / "preview" / "frames" / f"{shot}.{f:04d}.png"
        with atomic_path(path) as tmp:
            imageio.imwrite(tmp, img)
        res[f] = path
    return res


def contact_sheet(pngs: Dict[int, Path], path, count: int = 12, columns: int = 4, scale: int = 2) -> Path:
    """Tile up to `count` frames (first and last included, evenly spread), each shrunk by
    `scale` (block average), `columns` per row, into one PNG."""
    import imageio.v2 as imageio
    from .atomic import atomic_path

    frames = sorted(pngs)
    if not frames:
        raise ValueError("no frames for a contact sheet")
    pick = sorted(set(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)))
    tiles = []
    for i in pick:
        im = imageio.imread(pngs[frames[i]])[:, :, :3].astype(np.float64)
        h, w = (im.shape[0] // scale) * scale, (im.shape[1] // scale) * scale
        im = im[:h, :w].reshape(h // scale, scale, w // scale, scale, 3).mean((1, 3))
        tiles.append(im)
    th, tw = tiles[0].shape[:2]
    rows = (len(tiles) + columns - 1) // columns
    cols = min(columns, len(tiles))
    sheet = np.zeros((rows * th, cols * tw, 3))
    sheet[:] = np.asarray(BACKGROUND) * 255
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = t
    with atomic_path(path) as tmp:
        imageio.imwrite(tmp, np.clip(sheet.round(), 0, 255).astype(np.uint8))
    return Path(path)


def write_movie(pngs: Dict[int, Path], path, fps: float) -> Path:
    """H.264 MP4 of the frames in order (imageio-ffmpeg), yuv420p, at `fps`."""
    import imageio.v2 as imageio
    from .atomic import atomic_path

    with atomic_path(path) as tmp:
        w = imageio.get_writer(str(tmp), format="FFMPEG", fps=float(fps), codec="libx264",
                               quality=8, macro_block_size=16, pixelformat="yuv420p")
        try:
            for f in sorted(pngs):
                w.append_data(imageio.imread(pngs[f])[:, :, :3])
        finally:
            w.close()
    return Path(path)


def _integer_locator():
    from matplotlib.ticker import MaxNLocator

    return MaxNLocator(integer=True)


def _read_csv(path: Path) -> Dict[str, np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    cols: Dict[str, np.ndarray] = {}
    for k in rows[0].keys():
        vals = []
        for r in rows:
            try:
                vals.append(float(r.get(k, "nan") or "nan"))
            except ValueError:
                vals.append(np.nan)
        cols[k] = np.asarray(vals)
    return cols


LEDGER_MASSES = ("injected", "free", "absorbed", "in_flight", "killed")
"""Ledger columns plotted first as masses [kg]; any other numeric column but frame, time and
rel_error is plotted after them."""


def plot_ledger(csv_path, png_path, shot: str = "") -> Dict[str, np.ndarray]:
    """Plot ledger.csv (masses [kg] per frame, and |rel_error| (or |error|) [-] on a log axis).

    Returns the plotted series {column: y values} (x = ``frame``)."""
    _, plt = _mpl()
    from .atomic import atomic_path

    d = _read_csv(Path(csv_path))
    if "frame" not in d:
        raise ValueError(f"{csv_path}: no frame column")
    x = d["frame"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), dpi=100, sharex=True,
                                 gridspec_kw={"height_ratios": [3, 1]})
    plotted = {}
    err_key = "rel_error" if "rel_error" in d else ("error" if "error" in d else None)
    others = [k for k in d if k not in LEDGER_MASSES and k not in ("frame", "time", err_key)]
    for k in [k for k in LEDGER_MASSES if k in d] + others:
        if np.any(np.isfinite(d[k])):
            a1.plot(x, d[k], label=k)
            plotted[k] = d[k]
    a1.set_ylabel("mass [kg]")
    a1.legend(loc="upper left", fontsize=8)
    a1.set_title(f"{shot} mass ledger")
    a1.grid(alpha=0.3)
    if err_key is not None:
        e = np.abs(d[err_key])
        a2.semilogy(x, np.maximum(e, 1e-16), color="k")
        plotted[err_key] = d[err_key]
    a2.set_ylabel("|rel. error| [-]")
    a2.set_xlabel("frame")
    a2.grid(alpha=0.3)
    a2.xaxis.set_major_locator(_integer_locator())
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return plotted


def plot_timings(csv_path, png_path, shot: str = "") -> Dict[str, np.ndarray]:
    """Stacked per-stage timings [ms] per frame (every column but ``frame``).

    Returns the plotted series {stage: ms per frame}."""
    _, plt = _mpl()
    from .atomic import atomic_path

    d = _read_csv(Path(csv_path))
    if "frame" not in d:
        raise ValueError(f"{csv_path}: no frame column")
    x = d["frame"]
    stages = [k for k in d if k != "frame"]
    fig, ax = plt.subplots(figsize=(8, 4), dpi=100)
    bottom = np.zeros(len(x))
    plotted = {}
    for k in stages:
        y = np.nan_to_num(d[k])
        ax.bar(x, y, bottom=bottom, width=1.0, label=k[:-3] if k.endswith("_ms") else k)
        bottom += y
        plotted[k] = d[k]
    ax.set_xlabel("frame")
    ax.xaxis.set_major_locator(_integer_locator())
    ax.set_ylabel("time [ms]")
    ax.set_title(f"{shot} per-stage timings")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return plotted


def preview(out, frames: Optional[Sequence[int]] = None, view: str = "persp", width: int = 640,
            height: int = 480, movie: bool = True, sheet: int = 12) -> Dict[str, object]:
    """Everything ``wick preview`` writes; returns the paths {"frames": {f: png}, "contact",
    "movie", "ledger", "timings"} (entries absent when their input is)."""
    out = Path(out)
    meta = _load_meta(out)
    shot = str(meta["shot"])
    pdir = out / "preview"
    res: Dict[str, object] = {"frames": render_frames(out, frames, view, width, height)}
    res["contact"] = contact_sheet(res["frames"], pdir / f"{shot}.contact.png", count=sheet)
    if movie:
        res["movie"] = write_movie(res["frames"], pdir / f"{shot}.mp4", float(meta.get("fps", 24.0)))
    if (out / "ledger.csv").is_file():
        plot_ledger(out / "ledger.csv", pdir / f"{shot}.ledger.png", shot)
        res["ledger"] = pdir / f"{shot}.ledger.png"
    if (out / "timings.csv").is_file():
        plot_timings(out / "timings.csv", pdir / f"{shot}.timings.png", shot)
        res["timings"] = pdir / f"{shot}.timings.png"
    return res


preview_shot = preview
"""Alias used by the farm's Assemble task (``wick.pipeline.farm``)."""


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------
def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 640x480, not {text!r}")
    if w < 16 or h < 16 or w % 16 or h % 16:
        raise argparse.ArgumentTypeError("width and height must be multiples of 16 (H.264 blocks)")
    return w, h


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="shot output folder (with states/)")
    p.add_argument("--frames", default=None, help="frames to render, A-B (default: all states)")
    p.add_argument("--view", choices=sorted(VIEWS), default="persp", help="camera (default persp)")
    p.add_argument("--size", type=_size, default=(640, 480), help="image size WxH [px] (default 640x480)")
    p.add_argument("--sheet", type=int, default=12, help="frames on the contact sheet (default 12)")
    p.add_argument("--no-movie", action="store_true", help="skip the MP4")
    p.add_argument("--quiet", action="store_true")


def run_cli(args: argparse.Namespace) -> int:
    from .export_volumes import BadInput, parse_frames

    try:
        out = Path(args.out)
        if not out.is_dir():
            raise BadInput(f"{out}: no such folder")
        res = preview(out, parse_frames(args.frames), args.view, args.size[0], args.size[1],
                      movie=not args.no_movie, sheet=args.sheet)
        if not args.quiet:
            print(f"frames: {len(res['frames'])} PNG in {out / 'preview' / 'frames'}")
            for k in ("contact", "movie", "ledger", "timings"):
                if k in res:
                    print(f"{k}: {res[k]}")
        return 0
    except BadInput as e:
        print(f"wick preview: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001
        print(f"wick preview: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``preview`` to a ``wick`` argparse sub-parser set (``func`` -> exit code)."""
    p = subparsers.add_parser("preview", help="headless PNG/MP4 previews and ledger/timing plots of a shot",
                              description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    p.set_defaults(func=run_cli)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="wick preview")
    _add_arguments(p)
    return run_cli(p.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

