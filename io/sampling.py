"""Surface sampling of colliders and cloths (boundary and pore particles).

`prepare_scene(scene)` turns a `SceneSpec` coming from the config / USD reader into one the
solver can build directly:

(a) analytic colliders (plane, box, sphere) are triangulated with `trimesh.creation`, filling
    `ColliderSpec.vertices` float32[V, 3] and `ColliderSpec.triangles` int32[T, 3];
(b) every collider surface gets Akinci et al. 2012 boundary particles at spacing <= 2 r0
    (`ColliderSpec.boundary_face` int32[B], `ColliderSpec.boundary_bary` float32[B, 3]) on
    edge-aligned per-triangle lattices (`sample_surface_lattice`: no gaps along thin
    triangles, exact square lattices on plane patches and box faces); their positions follow
    the (animated) mesh through the barycentric weights;
(c) every cloth gets pore particles (seed 2.1) at the liquid particle spacing 2 r0, at least
    one per triangle (`ClothSpec.pore_face` int32[P], `ClothSpec.pore_bary` float32[P, 3]).

Sampling is a deterministic per-triangle lattice (`sample_surface_lattice` for colliders,
`sample_surface` for pores), so the same scene always gives the same particles; `seed` only
drives an optional jitter of the pore sampler.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from wick.solver.spec import ClothSpec, ColliderSpec, SceneSpec

__all__ = ["prepare_scene", "sample_surface", "sample_surface_lattice", "lattice_sample_count", "triangulate_collider", "sample_points"]


# --------------------------------------------------------------------------------------
def sample_surface(vertices, triangles, spacing: float, seed: int = 0, jitter: float = 0.0):
    """Sample a triangle mesh with about one point per `spacing`^2 of area.

    Each triangle of area A is split into n^2 congruent sub-triangles by the regular
    barycentric subdivision of order n = max(1, round(sqrt(A) / spacing)), and one sample is
    placed at the centroid of each sub-triangle. This gives (for well-shaped triangles) a
    uniform density of 1 / spacing^2 samples per m^2 (like a square lattice of that spacing),
    nearest-neighbour distances close to `spacing`, and at least one sample per triangle.

    Args:
        vertices: [V, 3] float positions [m].
        triangles: [T, 3] int vertex indices.
        spacing: target sample spacing [m].
        seed: seed of the optional jitter (deterministic for a given seed).
        jitter: optional random displacement in barycentric space as a fraction of a
            sub-triangle (0 = exact lattice) [-].

    Returns:
        (face int32[S], bary float32[S, 3]) with each row of `bary` summing to 1.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if t.shape[0] == 0:
        return np.zeros(0, np.int32), np.zeros((0, 3), np.float32)
    if spacing <= 0.0:
        raise ValueError(f"sample_surface: spacing must be > 0, got {spacing}")
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = np.maximum(1, np.rint(np.sqrt(area) / spacing)).astype(np.int64)

    faces = []
    barys = []
    # group triangles by subdivision order so each group is one vectorised pattern
    for order in np.unique(n):
        idx = np.nonzero(n == order)[0]
        pat = _subdivision_centroids(int(order))  # [n^2, 3]
        faces.append(np.repeat(idx, pat.shape[0]))
        barys.append(np.tile(pat, (idx.shape[0], 1)))
    face = np.concatenate(faces)
    bary = np.concatenate(barys)
    # keep the output ordered by face, then pattern (independent of grouping)
    order_ = np.argsort(face, kind="stable")
    face, bary = face[order_], bary[order_]

    if jitter > 0.0:
        rng = np.random.default_rng(seed)
        nn = n[face].astype(np.float64)
        d = rng.uniform(-1.0, 1.0, size=(face.shape[0], 2)) * (jitter / (3.0 * nn))[:, None]
        bary[:, 1] += d[:, 0]
        bary[:, 2] += d[:, 1]
        bary[:, 0] = 1.0 - bary[:, 1] - bary[:, 2]
        bary = np.clip(bary, 0.0, 1.0)
        bary /= bary.sum(axis=1, keepdims=True)
    return face.astype(np.int32), bary.astype(np.float32)


def sample_surface_lattice(vertices, triangles, spacing: float):
    """Sample a triangle mesh on per-triangle edge-aligned lattices (boundary particles).

    Each triangle is parametrised from its vertex o with the largest angle along its two
    edges e1 = p - o, e2 = q - o: samples at o + (i + 1/2)/n1 e1 + (j + 1/2)/n2 e2 with
    n_k = ceil(|e_k| / spacing), kept where u + v < 1 (inside). Points exactly on the far
    edge p-q (u + v = 1) are kept by only one of the two triangles sharing that edge (the one
    with the lower index), so a rectangle split along its diagonal (plane patches, box faces)
    gets exactly the n1 x n2 square lattice of its sides, with no doubled or missing row at
    the diagonal. Spacing along every edge is <= `spacing` whatever the triangle's aspect
    ratio (long thin triangles get no gaps). A triangle with both edges <= `spacing` gets
    one sample at its centroid (icospheres: one per face), and every triangle gets at least
    one sample (its centroid when the lattice misses it).

    Returns (face int32[S], bary float32[S, 3]) ordered by face, rows summing to 1.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if t.shape[0] == 0:
        return np.zeros(0, np.int32), np.zeros((0, 3), np.float32)
    if spacing <= 0.0:
        raise ValueError(f"sample_surface_lattice: spacing must be > 0, got {spacing}")
    o_loc, n1, n2, keep_far = _lattice_layout(v, t, spacing)
    faces, barys = [], []
    T = t.shape[0]
    small = (n1 == 1) & (n2 == 1)
    for (a, b) in sorted(set(zip(n1[~small].tolist(), n2[~small].tolist()))):
        idx = np.nonzero((n1 == a) & (n2 == b) & ~small)[0]
        i, j = np.meshgrid(np.arange(a), np.arange(b), indexing="ij")
        i, j = i.ravel(), j.ravel()
        # integer test of u + v <= 1 with u = (2i+1)/(2a), v = (2j+1)/(2b)
        lhs = (2 * i + 1) * b + (2 * j + 1) * a
        inside = lhs < 2 * a * b
        on_far = lhs == 2 * a * b
        u, w = (i + 0.5) / a, (j + 0.5) / b
        for with_far in (True, False):
            sel_face = idx[keep_far[idx] == with_far]
            if sel_face.size == 0:
                continue
            m = (inside | on_far) if with_far else inside
            if not np.any(m):
                continue
            uu, ww = u[m], w[m]
            f = np.repeat(sel_face, uu.size)
            local = np.column_stack([1.0 - uu - ww, uu, ww])  # weights of (o, p, q)
            bl = np.tile(local, (sel_face.size, 1))
            faces.append(f)
            barys.append(_to_vertex_order(bl, o_loc[f]))
    face = np.concatenate(faces) if faces else np.zeros(0, np.int64)
    bary = np.concatenate(barys) if barys else np.zeros((0, 3))
    # triangles without a sample (small ones, slivers the lattice misses): the centroid
    missing = np.setdiff1d(np.arange(T), face)
    if missing.size:
        face = np.concatenate([face, missing])
        bary = np.concatenate([bary, np.full((missing.size, 3), 1.0 / 3.0)])
    order_ = np.lexsort((bary[:, 2], bary[:, 1], face))
    face, bary = face[order_], np.clip(bary[order_], 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return face.astype(np.int32), bary.astype(np.float32)


def lattice_sample_count(vertices, triangles, spacing: float) -> int:
    """Number of samples `sample_surface_lattice` places (without building them)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if t.shape[0] == 0:
        return 0
    _, n1, n2, keep_far = _lattice_layout(v, t, spacing)
    total = 0
    small = (n1 == 1) & (n2 == 1)
    total += int(small.sum())
    for (a, b) in set(zip(n1[~small].tolist(), n2[~small].tolist())):
        sel = (n1 == a) & (n2 == b) & ~small
        if a * b <= 4_000_000:
            i, j = np.meshgrid(np.arange(a), np.arange(b), indexing="ij")
            lhs = (2 * i + 1) * b + (2 * j + 1) * a
            n_in, n_far = int((lhs < 2 * a * b).sum()), int((lhs == 2 * a * b).sum())
        else:  # far beyond any real mesh: the area estimate (resource checks only)
            n_in, n_far = (a * b) // 2, 0
        k_far = int(keep_far[sel].sum())
        k_no = int(sel.sum()) - k_far
        total += k_far * max(n_in + n_far, 1) + k_no * max(n_in, 1)
    return total


def _lattice_layout(v, t, spacing):
    """Per triangle: local index of the largest-angle vertex o, lattice counts n1, n2 along
    its two edges, and whether the triangle keeps the samples on its far edge."""
    T = t.shape[0]
    P = v[t]  # [T, 3, 3]
    cosines = np.zeros((T, 3))
    for k in range(3):
        a = P[:, (k + 1) % 3] - P[:, k]
        b = P[:, (k + 2) % 3] - P[:, k]
        na = np.linalg.norm(a, axis=1)
        nb = np.linalg.norm(b, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.einsum("ij,ij->i", a, b) / (na * nb)
        cosines[:, k] = np.where(np.isfinite(c), c, 1.0)
    o_loc = np.argmin(cosines, axis=1)  # largest angle
    ar = np.arange(T)
    o = P[ar, o_loc]
    p = P[ar, (o_loc + 1) % 3]
    q = P[ar, (o_loc + 2) % 3]
    with np.errstate(invalid="ignore", over="ignore"):
        n1 = np.ceil(np.linalg.norm(p - o, axis=1) / spacing - 1e-3)
        n2 = np.ceil(np.linalg.norm(q - o, axis=1) / spacing - 1e-3)
    n1 = np.where(np.isfinite(n1), np.maximum(n1, 1), 1).astype(np.int64)
    n2 = np.where(np.isfinite(n2), np.maximum(n2, 1), 1).astype(np.int64)
    # far edge (p, q) shared with another triangle: only the lower face index keeps it
    gp = t[ar, (o_loc + 1) % 3]
    gq = t[ar, (o_loc + 2) % 3]
    ekey = np.minimum(gp, gq) * (int(t.max()) + 1) + np.maximum(gp, gq)
    all_e = np.concatenate([np.minimum(t[:, [0, 1, 2]], t[:, [1, 2, 0]]) * (int(t.max()) + 1)
                            + np.maximum(t[:, [0, 1, 2]], t[:, [1, 2, 0]])], axis=0).reshape(-1)
    all_f = np.repeat(ar, 3)
    order_ = np.lexsort((all_f, all_e))
    e_sorted, f_sorted = all_e[order_], all_f[order_]
    first = np.searchsorted(e_sorted, ekey, side="left")
    keep_far = f_sorted[first] == ar  # this face is the lowest index on its far edge
    return o_loc, n1, n2, keep_far


def _to_vertex_order(local, o_loc):
    """Barycentric weights of (o, p, q) -> weights of the triangle's vertices (0, 1, 2)."""
    out = np.empty_like(local)
    ar = np.arange(local.shape[0])
    out[ar, o_loc] = local[:, 0]
    out[ar, (o_loc + 1) % 3] = local[:, 1]
    out[ar, (o_loc + 2) % 3] = local[:, 2]
    return out


def _subdivision_centroids(n: int) -> np.ndarray:
    """Barycentric centroids of the n^2 sub-triangles of the order-n subdivision, [n^2, 3]."""
    out = []
    for i in range(n):  # rows along the (v1) direction
        for j in range(n - i):  # "up" triangles
            out.append(((i + 1.0 / 3.0), (j + 1.0 / 3.0)))
        for j in range(n - i - 1):  # "down" triangles
            out.append(((i + 2.0 / 3.0), (j + 2.0 / 3.0)))
    uv = np.asarray(out, dtype=np.float64) / n
    return np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])


def sample_points(vertices, triangles, face, bary) -> np.ndarray:
    """Positions [m] float32[S, 3] of samples (face, bary) on a mesh."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    tri = t[np.asarray(face, dtype=np.int64)]
    b = np.asarray(bary, dtype=np.float64)
    p = v[tri[:, 0]] * b[:, 0:1] + v[tri[:, 1]] * b[:, 1:2] + v[tri[:, 2]] * b[:, 2:3]
    return p.astype(np.float32)


# --------------------------------------------------------------------------------------
def _frame_from_normal(normal):
    n = np.asarray(normal, dtype=np.float64)
    nrm = np.linalg.norm(n)
    if nrm < 1e-12:
        raise ValueError("plane collider: normal must be non-zero")
    n = n / nrm
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    return t1, t2, n


def triangulate_collider(c: ColliderSpec, r0: float):
    """Triangle mesh of an analytic collider: (vertices float32[V, 3], triangles int32[T, 3]).

    * plane: a square patch of edge `size` centred at `center`, facing `normal`
      (counter-clockwise seen from the normal side), split in a grid of at most 64 x 64 quads;
    * box: the 12 triangles of `half_extents` around `center` (outward normals);
    * sphere: an icosphere of `radius` around `center` with the smallest subdivision (<= 7)
      whose longest edge is <= 2 r0;
    * mesh: returned as given.
    """
    import trimesh  # io/ may use trimesh

    kind = c.kind.lower()
    if kind == "mesh":
        if c.vertices is None or c.triangles is None:
            raise ValueError(f"collider {c.name!r}: mesh kind needs vertices and triangles")
        return (np.asarray(c.vertices, np.float32).reshape(-1, 3),
                np.asarray(c.triangles, np.int32).reshape(-1, 3))
    center = np.asarray(c.center, dtype=np.float64)
    if kind == "plane":
        t1, t2, n = _frame_from_normal(c.normal)
        k = int(min(64, max(1, math.ceil(c.size / max(64.0 * r0, 1e-9)))))
        s = np.linspace(-0.5 * c.size, 0.5 * c.size, k + 1)
        uu, vv = np.meshgrid(s, s, indexing="ij")
        verts = center + uu.reshape(-1, 1) * t1 + vv.reshape(-1, 1) * t2
        tris = []
        for i in range(k):
            for j in range(k):
                a = i * (k + 1) + j
                b = (i + 1) * (k + 1) + j
                tris.append((a, b, b + 1))
                tris.append((a, b + 1, a + 1))
        tris = np.asarray(tris, np.int64)
        # make the winding agree with the normal
        v0, v1, v2 = verts[tris[0, 0]], verts[tris[0, 1]], verts[tris[0, 2]]
        if np.dot(np.cross(v1 - v0, v2 - v0), n) < 0.0:
            tris = tris[:, [0, 2, 1]]
        return verts.astype(np.float32), tris.astype(np.int32)
    if kind == "box":
        ext = 2.0 * np.asarray(c.half_extents, dtype=np.float64)
        if np.any(ext <= 0.0):
            raise ValueError(f"collider {c.name!r}: box half_extents must be > 0, got {c.half_extents}")
        m = trimesh.creation.box(extents=ext)
        return (np.asarray(m.vertices + center, np.float32),
                np.asarray(m.faces, np.int32))
    if kind == "sphere":
        if c.radius <= 0.0:
            raise ValueError(f"collider {c.name!r}: sphere radius must be > 0, got {c.radius}")
        # smallest subdivision whose longest edge is <= 2 r0 (at most 7: 327,680 faces)
        for sub in range(8):
            m = trimesh.creation.icosphere(subdivisions=sub, radius=c.radius)
            e = m.vertices[m.edges_unique[:, 0]] - m.vertices[m.edges_unique[:, 1]]
            if np.linalg.norm(e, axis=1).max() <= 2.0 * r0:
                break
        return (np.asarray(m.vertices + center, np.float32),
                np.asarray(m.faces, np.int32))
    raise ValueError(f"collider {c.name!r}: unknown kind {c.kind!r} (plane, box, sphere, mesh)")


# --------------------------------------------------------------------------------------
def prepare_scene(scene: SceneSpec, boundary_spacing: float | None = None) -> SceneSpec:
    """Return a copy of `scene` with collider meshes, boundary samples and pore samples.

    `boundary_spacing` [m] is the collider sample spacing (default 2 r0, the liquid particle
    spacing); pore particles always use 2 r0. Fields already present (mesh vertices,
    boundary_face/bary, pore_face/bary) are kept. The input scene is not modified.
    """
    r0 = float(scene.liquid.particle_radius)
    spacing = 2.0 * r0
    b_spacing = spacing if boundary_spacing is None else float(boundary_spacing)
    colliders = []
    for i, c in enumerate(scene.colliders):
        if c.vertices is None or c.triangles is None:
            verts, tris = triangulate_collider(c, r0)
        else:
            verts = np.asarray(c.vertices, np.float32).reshape(-1, 3)
            tris = np.asarray(c.triangles, np.int32).reshape(-1, 3)
        bf, bb = c.boundary_face, c.boundary_bary
        if bf is None or bb is None:
            bf, bb = sample_surface_lattice(verts, tris, b_spacing)
        colliders.append(dataclasses.replace(
            c, vertices=verts, triangles=tris,
            boundary_face=np.asarray(bf, np.int32), boundary_bary=np.asarray(bb, np.float32)))
    cloths = []
    for i, cl in enumerate(scene.cloths):
        pf, pb = cl.pore_face, cl.pore_bary
        if pf is None or pb is None:
            pf, pb = sample_surface(cl.vertices, cl.triangles, spacing, seed=scene.seed + 2000 + i)
        cloths.append(dataclasses.replace(
            cl, pore_face=np.asarray(pf, np.int32), pore_bary=np.asarray(pb, np.float32)))
    return dataclasses.replace(scene, colliders=colliders, cloths=cloths)
