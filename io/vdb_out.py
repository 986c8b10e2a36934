"""OpenVDB volumes of a frame: cloth wetness (fog) and the liquid surface (level set + fog).

Everything in this module is in the shot's OUTPUT frame (the USD cache's units and up axis:
points already converted with ``wick.io.frames.from_solver``); the caller converts the voxel
size from metres with ``voxel_size_m / meters_per_unit``.

Grids written (OpenVDB 10 through Debian's ``python3-openvdb``: ``import openvdb``, falling
back to ``import pyopenvdb``):

``<shot>.wetness.<FFFF>.vdb``
    ``wetness`` FloatGrid, grid class FOG_VOLUME, background 0. Every voxel whose centre lies
    within ``band_width`` voxels of a cloth triangle holds the saturation s [-] of the closest
    point of the cloth surface (barycentric interpolation of the node saturations), clamped
    to [0, s_max]; voxels whose value is exactly 0 stay inactive (they equal the background).
``<shot>.liquid.<FFFF>.vdb``
    ``surface`` FloatGrid, grid class LEVEL_SET, background = band half width in world units,
    signed distance [output units] to the union of the particle spheres (each particle with
    its own radius), negative inside, active only within ``band_width`` voxels of the surface
    (interior tiles and voxels are -background after ``signedFloodFill``);
    ``density`` FloatGrid, FOG_VOLUME, background 0: the voxel's liquid fill fraction
    estimated from the signed distance, clamp(0.5 - sdf / voxel_size, 0, 1) [-] (1 inside,
    0.5 on the surface, 0 more than half a voxel outside).

Both files store floats as half (``saveFloatAsHalf``), use a linear transform with the voxel
size in output units (voxel (i, j, k) is centred at (i, j, k) * voxel_size), and carry
metadata ``creator``, ``shot``, ``frame``, ``meters_per_unit``, ``up_axis``, ``units``
(``"<meters_per_unit> m"``), ``voxel_size_m`` and ``band_width_voxels`` on every grid and in
the file. Files are written to a hidden temporary sibling and moved into place with
``os.replace`` (atomic).

The rasterisers run on Warp's CPU device (`wick.io._vdb_warp`: BVH closest-point and
hash-grid queries over candidate voxels from `candidate_voxels`), with the float64 numpy code
here as the reference and the fallback (``backend="numpy"``). Both are deterministic (the
same inputs give the same voxels bit for bit), so ``wick export-volumes`` on another machine
reproduces ``wick run``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Iterable, Mapping, Optional, Tuple

import numpy as np

__all__ = [
    "openvdb_module",
    "have_openvdb",
    "closest_points_on_triangles",
    "rasterize_wetness",
    "rasterize_liquid",
    "candidate_voxels",
    "write_wetness_vdb",
    "write_liquid_vdb",
    "read_vdb",
    "grid_voxels",
    "CREATOR",
]

CREATOR = "wick"
_BRICK = 8  # OpenVDB leaf size: dense bricks copied into the grid are leaf-aligned
_MAX_PAIRS = 1 << 21  # candidate (voxel, primitive) pairs evaluated per numpy chunk

_vdb = None


def openvdb_module():
    """The OpenVDB Python module (``openvdb`` first, else ``pyopenvdb``); ImportError if none."""
    global _vdb
    if _vdb is None:
        try:
            import openvdb as mod  # type: ignore
        except ImportError:
            import pyopenvdb as mod  # type: ignore
        _vdb = mod
    return _vdb


def have_openvdb() -> bool:
    """True when an OpenVDB Python binding can be imported."""
    try:
        openvdb_module()
    except ImportError:
        return False
    return True


# --------------------------------------------------------------------------------------
# Geometry (numpy)
# --------------------------------------------------------------------------------------
def closest_points_on_triangles(p, a, b, c) -> Tuple[np.ndarray, np.ndarray]:
    """Closest point of triangle (a, b, c) to p, row by row.

    Args: p, a, b, c: float64 [K, 3] (any length unit).
    Returns: (dist [K] float64 in the same unit, bary [K, 3] float64 barycentric weights of
    the closest point with respect to (a, b, c), summing to 1).

    Inside the triangle's prism the closest point is the orthogonal projection onto the plane;
    otherwise it lies on one of the three edges (closest point on each segment, keep the
    nearest). Degenerate (zero-area) triangles fall back to the edges.
    """
    p = np.asarray(p, np.float64)
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    c = np.asarray(c, np.float64)
    e0 = b - a
    e1 = c - a
    n = np.cross(e0, e1)
    nn = np.einsum("ij,ij->i", n, n)
    ok = nn > 1e-30
    inv = np.where(ok, 1.0 / np.where(ok, nn, 1.0), 0.0)
    ap = p - a
    # barycentrics of the plane projection: v = ((ap x e1) . n)/|n|^2 ... (Cramer's rule)
    v = np.einsum("ij,ij->i", np.cross(ap, e1), n) * inv
    w = np.einsum("ij,ij->i", np.cross(e0, ap), n) * inv
    u = 1.0 - v - w
    inside = ok & (u >= 0.0) & (v >= 0.0) & (w >= 0.0)
    proj = a + v[:, None] * e0 + w[:, None] * e1
    best_d2 = np.where(inside, np.einsum("ij,ij->i", p - proj, p - proj), np.inf)
    bary = np.stack([u, v, w], axis=1)
    bary[~inside] = 0.0
    # edges: (a,b) weights (1-t, t, 0); (b,c) (0, 1-t, t); (c,a) (t, 0, 1-t)
    for (s0, s1, i0, i1) in ((a, b, 0, 1), (b, c, 1, 2), (c, a, 2, 0)):
        d = s1 - s0
        dd = np.einsum("ij,ij->i", d, d)
        t = np.einsum("ij,ij->i", p - s0, d) / np.where(dd > 0.0, dd, 1.0)
        t = np.clip(np.where(dd > 0.0, t, 0.0), 0.0, 1.0)
        q = s0 + t[:, None] * d
        d2 = np.einsum("ij,ij->i", p - q, p - q)
        better = d2 < best_d2
        if np.any(better):
            best_d2 = np.where(better, d2, best_d2)
            nb = np.zeros((int(better.sum()), 3))
            nb[:, i0] = 1.0 - t[better]
            nb[:, i1] = t[better]
            bary[better] = nb
    return np.sqrt(best_d2), bary


def _box_voxels(lo: np.ndarray, hi: np.ndarray):
    """All integer voxels of boxes [lo_k, hi_k] (inclusive, int64 [K, 3]).

    Returns (owner int64 [M], ijk int64 [M, 3]) with owner = box index of each voxel.
    """
    ext = np.maximum(hi - lo + 1, 0)
    counts = ext[:, 0] * ext[:, 1] * ext[:, 2]
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(lo), dtype=np.int64), counts)
    if total == 0:
        return owner, np.zeros((0, 3), np.int64)
    start = np.cumsum(counts) - counts
    local = np.arange(total, dtype=np.int64) - start[owner]
    ex = ext[owner]
    k = local % ex[:, 2]
    rest = local // ex[:, 2]
    j = rest % ex[:, 1]
    i = rest // ex[:, 1]
    ijk = lo[owner] + np.stack([i, j, k], axis=1)
    return owner, ijk


def _chunks(counts: np.ndarray, limit: int = _MAX_PAIRS) -> Iterable[slice]:
    """Consecutive slices of primitives whose candidate counts sum to about `limit`."""
    n = len(counts)
    start = 0
    csum = np.cumsum(counts)
    while start < n:
        base = csum[start - 1] if start > 0 else 0
        stop = int(np.searchsorted(csum, base + limit, side="right"))
        stop = max(stop, start + 1)
        yield slice(start, min(stop, n))
        start = stop


def _voxel_keys(ijk: np.ndarray) -> np.ndarray:
    """Injective int64 key of int voxel coordinates (|i| < 2^20 each)."""
    o = ijk.astype(np.int64) + (1 << 20)
    if o.size and (o.min() < 0 or o.max() >= (1 << 21)):
        raise ValueError("voxel coordinates beyond +-2^20 voxels: voxel size too small for the scene")
    return (o[:, 0] << 42) | (o[:, 1] << 21) | o[:, 2]


def _min_combine(ijk: np.ndarray, dist: np.ndarray, *payload: np.ndarray):
    """Keep, for each distinct voxel, the row with the smallest `dist` (ties: first row).

    Returns (ijk [U, 3], dist [U], *payload[U]) sorted by voxel key (deterministic).
    """
    if len(dist) == 0:
        return (ijk[:0], dist[:0]) + tuple(p[:0] for p in payload)
    keys = _voxel_keys(ijk)
    order = np.lexsort((np.arange(len(dist)), dist, keys))
    ks = keys[order]
    first = np.ones(len(ks), bool)
    first[1:] = ks[1:] != ks[:-1]
    sel = order[first]
    return (ijk[sel], dist[sel]) + tuple(p[sel] for p in payload)


def _dilate(mask: np.ndarray, d: int) -> np.ndarray:
    """Dilation of a boolean 3-D array by a cube of half width `d` voxels (separable)."""
    for ax in range(3):
        out = mask.copy()
        n = mask.shape[ax]
        for s in range(1, min(d, n - 1) + 1):
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[ax], b[ax] = slice(s, None), slice(None, -s)
            out[tuple(a)] |= mask[tuple(b)]
            out[tuple(b)] |= mask[tuple(a)]
        mask = out
    return mask


def candidate_voxels(lo: np.ndarray, hi: np.ndarray, dilate: int, max_cells: int = 1 << 24) -> np.ndarray:
    """Every voxel within `dilate` voxels (per axis) of the index boxes [lo_k, hi_k].

    Args: lo, hi: int [K, 3] inclusive box corners; dilate: int >= 0.
    Returns int64 [M, 3] sorted by voxel key. Dense boolean tiles of at most `max_cells`
    cells keep the memory bounded for large scenes.
    """
    lo = np.asarray(lo, np.int64).reshape(-1, 3)
    hi = np.asarray(hi, np.int64).reshape(-1, 3)
    if len(lo) == 0:
        return np.zeros((0, 3), np.int64)
    d = int(dilate)
    g0 = lo.min(0) - d
    g1 = hi.max(0) + d
    side = max(16, int(round(max_cells ** (1.0 / 3.0))) - 2 * d)
    out = []
    for i0 in range(int(g0[0]), int(g1[0]) + 1, side):
        for j0 in range(int(g0[1]), int(g1[1]) + 1, side):
            for k0 in range(int(g0[2]), int(g1[2]) + 1, side):
                t0 = np.array([i0, j0, k0])
                t1 = np.minimum(t0 + side - 1, g1)
                e0, e1 = t0 - d, t1 + d  # the tile extended by the dilation
                sel = np.all(hi >= e0, axis=1) & np.all(lo <= e1, axis=1)
                if not np.any(sel):
                    continue
                blo = np.maximum(lo[sel], e0)
                bhi = np.minimum(hi[sel], e1)
                _, v = _box_voxels(blo, bhi)
                mask = np.zeros(tuple(e1 - e0 + 1), bool)
                v = v - e0
                mask[v[:, 0], v[:, 1], v[:, 2]] = True
                mask = _dilate(mask, d)[d:d + (t1 - t0 + 1)[0], d:d + (t1 - t0 + 1)[1], d:d + (t1 - t0 + 1)[2]]
                out.append(np.argwhere(mask) + t0)
    if not out:
        return np.zeros((0, 3), np.int64)
    ijk = np.concatenate(out).astype(np.int64)
    return ijk[np.argsort(_voxel_keys(ijk), kind="stable")]


def _backend(backend: str) -> str:
    """'warp' (Warp's CPU device, fast) or 'numpy' (reference); 'auto' = warp when importable."""
    if backend not in ("auto", "warp", "numpy"):
        raise ValueError(f"backend must be auto, warp or numpy, not {backend!r}")
    if backend == "auto":
        try:
            import warp  # noqa: F401
        except ImportError:
            return "numpy"
        return "warp"
    return backend


def rasterize_wetness(points, triangles, wetness, voxel_size: float, band_width: float = 3.0,
                      s_max: Optional[float] = None, backend: str = "auto"):
    """Saturation of a triangle surface rasterised onto the voxels of a band around it.

    Args:
        points: cloth vertex positions [output units], shape [V, 3], float.
        triangles: vertex indices, shape [T, 3], int.
        wetness: node saturation s [-], shape [V], float.
        voxel_size: voxel edge [output units].
        band_width: band half width [voxels]; a voxel is kept when the distance from its
            centre (i, j, k) * voxel_size to the closest triangle is <= band_width * voxel_size.
        s_max: upper clamp of the values (None: no upper clamp); the lower clamp is 0.
        backend: "warp" (BVH closest-point queries on Warp's CPU device), "numpy" (exact
            per-triangle reference in float64) or "auto" (warp when importable).

    Returns:
        (ijk int32 [M, 3], value float32 [M] saturation of the closest surface point,
        dist float32 [M] distance to the surface [output units]), sorted by voxel.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    tri = np.asarray(triangles, np.int64).reshape(-1, 3)
    sat = np.asarray(wetness, np.float64).reshape(-1)
    if len(sat) != len(pts):
        raise ValueError(f"wetness has {len(sat)} values for {len(pts)} points")
    vs = float(voxel_size)
    band = float(band_width) * vs
    if len(tri) == 0:
        return np.zeros((0, 3), np.int32), np.zeros(0, np.float32), np.zeros(0, np.float32)
    A, B, C = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    hi_clamp = np.inf if s_max is None else float(s_max)
    if _backend(backend) == "warp":
        from . import _vdb_warp

        bmin = np.minimum(np.minimum(A, B), C)
        bmax = np.maximum(np.maximum(A, B), C)
        cand = candidate_voxels(np.floor(bmin / vs).astype(np.int64), np.ceil(bmax / vs).astype(np.int64),
                                int(np.ceil(float(band_width) - 1e-9)))
        d, val = _vdb_warp.wetness_query(pts, tri, sat, cand, vs, band * 1.001)
        keep = d <= band * (1.0 + 1e-6)
        val = np.clip(val[keep], 0.0, hi_clamp)
        return cand[keep].astype(np.int32), val.astype(np.float32), d[keep].astype(np.float32)
    tmin = np.minimum(np.minimum(A, B), C) - band
    tmax = np.maximum(np.maximum(A, B), C) + band
    lo = np.ceil(tmin / vs - 1e-9).astype(np.int64)
    hi = np.floor(tmax / vs + 1e-9).astype(np.int64)
    ext = np.maximum(hi - lo + 1, 0)
    counts = ext.prod(axis=1)
    amin, amax = tmin + band, tmax - band  # the triangles' own bounding boxes
    nrm = np.cross(B - A, C - A)
    nlen = np.linalg.norm(nrm, axis=1)
    nhat = np.where(nlen[:, None] > 0.0, nrm / np.where(nlen > 0.0, nlen, 1.0)[:, None], 0.0)
    band_cull = band * (1.0 + 1e-9)
    parts = []
    for sl in _chunks(counts):
        owner, ijk = _box_voxels(lo[sl], hi[sl])
        owner = owner + sl.start
        centre = ijk.astype(np.float64) * vs
        # cheap lower bounds of the distance (to the triangle's box, to its plane) drop most
        # pairs before the exact test; they only remove pairs farther than the band
        q = np.maximum(np.maximum(amin[owner] - centre, centre - amax[owner]), 0.0)
        near = np.einsum("ij,ij->i", q, q) <= band_cull * band_cull
        near &= np.abs(np.einsum("ij,ij->i", nhat[owner], centre - A[owner])) <= band_cull
        owner, ijk, centre = owner[near], ijk[near], centre[near]
        d, bary = closest_points_on_triangles(centre, A[owner], B[owner], C[owner])
        keep = d <= band * (1.0 + 1e-9)
        owner, ijk, d, bary = owner[keep], ijk[keep], d[keep], bary[keep]
        val = np.einsum("ij,ij->i", bary, sat[tri[owner]])
        parts.append(_min_combine(ijk, d, val))
    ijk = np.concatenate([p[0] for p in parts])
    d = np.concatenate([p[1] for p in parts])
    val = np.concatenate([p[2] for p in parts])
    ijk, d, val = _min_combine(ijk, d, val)
    val = np.clip(val, 0.0, hi_clamp)
    return ijk.astype(np.int32), val.astype(np.float32), d.astype(np.float32)


def rasterize_liquid(x, radii, voxel_size: float, band_width: float = 3.0, backend: str = "auto"):
    """Signed distance to a union of spheres on the voxels that can be within the band.

    Args:
        x: particle centres [output units], shape [N, 3].
        radii: particle radii [output units], shape [N].
        voxel_size: voxel edge [output units].
        band_width: level-set half width [voxels].
        backend: "warp" (hash-grid queries on Warp's CPU device), "numpy" (float64
            reference) or "auto" (warp when importable).

    Returns:
        (ijk int32 [M, 3], sdf float32 [M]) for every voxel within radius_i + band of some
        particle i, sdf = min_i (|c - x_i| - r_i) [output units] exact on those voxels (any
        voxel with sdf < band lies in the box of the particle that attains the minimum).
    """
    xs = np.asarray(x, np.float64).reshape(-1, 3)
    rs = np.asarray(radii, np.float64).reshape(-1)
    if len(rs) != len(xs):
        raise ValueError(f"{len(rs)} radii for {len(xs)} particles")
    vs = float(voxel_size)
    band = float(band_width) * vs
    if len(xs) == 0:
        return np.zeros((0, 3), np.int32), np.zeros(0, np.float32)
    if _backend(backend) == "warp":
        from . import _vdb_warp

        reach = float(rs.max()) + band
        c0 = np.floor(xs / vs).astype(np.int64)
        cand = candidate_voxels(c0, np.ceil(xs / vs).astype(np.int64), int(np.ceil(reach / vs - 1e-9)))
        sdf = _vdb_warp.sphere_query(xs, rs, cand, vs, reach * 1.001)
        keep = sdf < band
        return cand[keep].astype(np.int32), sdf[keep].astype(np.float32)
    reach = (rs + band)[:, None]
    lo = np.ceil((xs - reach) / vs - 1e-9).astype(np.int64)
    hi = np.floor((xs + reach) / vs + 1e-9).astype(np.int64)
    counts = np.maximum(hi - lo + 1, 0).prod(axis=1)
    parts = []
    for sl in _chunks(counts):
        owner, ijk = _box_voxels(lo[sl], hi[sl])
        owner = owner + sl.start
        diff = ijk.astype(np.float64) * vs - xs[owner]
        sdf = np.sqrt(np.einsum("ij,ij->i", diff, diff)) - rs[owner]
        keep = sdf < band
        parts.append(_min_combine(ijk[keep], sdf[keep]))
    ijk = np.concatenate([p[0] for p in parts])
    sdf = np.concatenate([p[1] for p in parts])
    ijk, sdf = _min_combine(ijk, sdf)
    return ijk.astype(np.int32), sdf.astype(np.float32)


# --------------------------------------------------------------------------------------
# Grids
# --------------------------------------------------------------------------------------
def _fill_grid(grid, ijk: np.ndarray, values: np.ndarray, background: float) -> None:
    """Set voxels `ijk` to `values` (active) in leaf-aligned dense bricks.

    Each brick is filled with `background` first; ``copyFromArray(tolerance=0)`` then leaves
    the voxels equal to the background inactive, so the set of active voxels is exactly the
    given voxels whose value differs from the background.
    """
    if len(ijk) == 0:
        return
    ijk = np.asarray(ijk, np.int64)
    brick = np.floor_divide(ijk, _BRICK)
    keys = _voxel_keys(brick)
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    ends = np.r_[starts[1:], len(ks)]
    local = ijk - brick * _BRICK
    dense = np.empty((_BRICK, _BRICK, _BRICK), np.float32)
    for s, e in zip(starts, ends):
        rows = order[s:e]
        dense.fill(background)
        li = local[rows]
        dense[li[:, 0], li[:, 1], li[:, 2]] = values[rows]
        origin = tuple(int(v) for v in brick[rows[0]] * _BRICK)
        grid.copyFromArray(dense, ijk=origin, tolerance=0.0)


def _common_meta(meta: Optional[Mapping]) -> Dict[str, object]:
    """Grid/file metadata (OpenVDB accepts str, bool, int, float and 3-tuples)."""
    m: Dict[str, object] = {"creator": CREATOR}
    for k, v in dict(meta or {}).items():
        if isinstance(v, (bool, int, float, str)):
            m[str(k)] = v
        elif isinstance(v, (np.integer,)):
            m[str(k)] = int(v)
        elif isinstance(v, (np.floating,)):
            m[str(k)] = float(v)
        elif v is not None:
            m[str(k)] = str(v)
    if "meters_per_unit" in m and "units" not in m:
        m["units"] = f"{float(m['meters_per_unit']):g} m"
    return m


def _new_grid(name: str, grid_class, background: float, voxel_size: float, meta: Mapping):
    vdb = openvdb_module()
    g = vdb.FloatGrid(float(background))
    g.name = name
    g.gridClass = grid_class
    g.transform = vdb.createLinearTransform(voxelSize=float(voxel_size))
    g.saveFloatAsHalf = True
    g.creator = CREATOR
    for k, v in meta.items():
        g[k] = v
    return g


def _write_atomic(path, grids, meta: Mapping) -> Path:
    from wick.io.atomic import atomic_path  # noqa: WPS433 (stdlib-only helper)

    vdb = openvdb_module()
    target = Path(path)
    with atomic_path(target) as tmp:
        vdb.write(str(tmp), grids=list(grids), metadata=dict(meta))
    return target


def write_wetness_vdb(path, points, triangles, wetness, voxel_size: float, band_width: float = 3.0,
                      meta: Optional[Mapping] = None, s_max: Optional[float] = None,
                      backend: str = "auto") -> Dict[str, object]:
    """Write the ``wetness`` fog grid of one frame (see the module docstring).

    Args:
        path: target ``.vdb`` file (written atomically).
        points: cloth vertices in the OUTPUT frame [output units], shape [V, 3].
        triangles: int [T, 3] (several cloths may be concatenated with offset indices).
        wetness: node saturation [-], shape [V].
        voxel_size: voxel edge [output units].
        band_width: band half width [voxels].
        meta: metadata (``shot``, ``frame``, ``meters_per_unit``, ``up_axis``, ``s_max`` ...).
        s_max: clamp of the values (default ``meta["s_max"]``, else unclamped above).
        backend: rasteriser, see `rasterize_wetness`.

    Returns: a summary dict (``path``, ``active_voxels``, ``bbox_world`` ((min), (max)) of the
    active voxels' cells in output units or None when empty, ``max_value``).
    """
    vdb = openvdb_module()
    m = _common_meta(meta)
    if s_max is None and "s_max" in m:
        s_max = float(m["s_max"])
    m["voxel_size"] = float(voxel_size)
    m["band_width_voxels"] = float(band_width)
    ijk, val, _ = rasterize_wetness(points, triangles, wetness, voxel_size, band_width, s_max, backend)
    g = _new_grid("wetness", vdb.GridClass.FOG_VOLUME, 0.0, voxel_size, m)
    _fill_grid(g, ijk, val, 0.0)
    _write_atomic(path, [g], m)
    return _summary(path, g, voxel_size)


def write_liquid_vdb(path, x, radii, voxel_size: float, band_width: float = 3.0,
                     meta: Optional[Mapping] = None, backend: str = "auto") -> Dict[str, object]:
    """Write the ``surface`` level set and the ``density`` fog of the liquid of one frame.

    Args:
        path: target ``.vdb`` file (written atomically).
        x: particle centres in the OUTPUT frame [output units], shape [N, 3].
        radii: particle radii [output units], shape [N].
        voxel_size: voxel edge [output units].
        band_width: level-set half width [voxels] (background = band_width * voxel_size).
        meta: metadata as for `write_wetness_vdb`.
        backend: rasteriser, see `rasterize_liquid`.

    Returns: a summary dict (``path``, ``active_voxels`` of ``surface``, ``bbox_world`` of the
    ``density`` grid's active cells in output units or None when empty).
    """
    vdb = openvdb_module()
    m = _common_meta(meta)
    m["voxel_size"] = float(voxel_size)
    m["band_width_voxels"] = float(band_width)
    vs = float(voxel_size)
    bg = float(band_width) * vs
    ijk, sdf = rasterize_liquid(x, radii, vs, band_width, backend)
    surf = _new_grid("surface", vdb.GridClass.LEVEL_SET, bg, vs, m)
    band = np.abs(sdf) < bg
    _fill_grid(surf, ijk[band], sdf[band], bg)
    if len(ijk):
        surf.signedFloodFill()
    dens_val = np.clip(0.5 - sdf.astype(np.float64) / vs, 0.0, 1.0).astype(np.float32)
    dens = _new_grid("density", vdb.GridClass.FOG_VOLUME, 0.0, vs, m)
    on = dens_val > 0.0
    _fill_grid(dens, ijk[on], dens_val[on], 0.0)
    _write_atomic(path, [surf, dens], m)
    out = _summary(path, dens, vs)
    out["surface_active_voxels"] = int(surf.activeVoxelCount())
    return out


def _summary(path, grid, voxel_size: float) -> Dict[str, object]:
    n = int(grid.activeVoxelCount())
    bbox = None
    if n:
        (i0, j0, k0), (i1, j1, k1) = grid.evalActiveVoxelBoundingBox()
        h = 0.5 * float(voxel_size)
        bbox = (
            (i0 * voxel_size - h, j0 * voxel_size - h, k0 * voxel_size - h),
            (i1 * voxel_size + h, j1 * voxel_size + h, k1 * voxel_size + h),
        )
    lo, hi = grid.evalMinMax() if n else (0.0, 0.0)
    return {"path": str(path), "active_voxels": n, "bbox_world": bbox, "max_value": float(hi)}


# --------------------------------------------------------------------------------------
# Reading back
# --------------------------------------------------------------------------------------
def grid_voxels(grid) -> Tuple[np.ndarray, np.ndarray]:
    """Active voxels of a grid: (ijk int32 [M, 3], values float32 [M]) sorted by (i, j, k).

    Active tiles are expanded voxel by voxel (wick's grids have none).
    """
    ijk = []
    val = []
    for it in grid.iterOnValues():
        lo, hi = it.min, it.max
        if it.count == 1:
            ijk.append(lo)
            val.append(it.value)
        else:
            g = np.stack(np.meshgrid(*[np.arange(lo[a], hi[a] + 1) for a in range(3)], indexing="ij"), -1)
            g = g.reshape(-1, 3)
            ijk.extend(map(tuple, g))
            val.extend([it.value] * len(g))
    if not ijk:
        return np.zeros((0, 3), np.int32), np.zeros(0, np.float32)
    ijk = np.asarray(ijk, np.int32)
    val = np.asarray(val, np.float32)
    order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
    return ijk[order], val[order]


def read_vdb(path) -> Tuple[Dict[str, object], Dict[str, object]]:
    """Read every grid of a ``.vdb`` file: ({grid name: grid}, file metadata)."""
    vdb = openvdb_module()
    grids, meta = vdb.readAll(str(path))
    return {g.name: g for g in grids}, dict(meta)
