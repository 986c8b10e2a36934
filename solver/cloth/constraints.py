"""Rest-state data of the cloth constraints (host, numpy) and their projections (Warp functions).

Projective dynamics (Bouaziz et al. 2014) writes every constraint energy as

    E_i(x) = w_i / 2 * || A_i S_i x - p_i ||^2 ,   p_i = projection of A_i S_i x onto the constraint set C_i,

so that, with the projections p_i held fixed, the global step is linear in x. wick uses three
kinds:

* strain (per triangle, Bouaziz 2014 sec. 5 "strain limiting"): A_i S_i x = F, the 3x2
  deformation gradient of the triangle w.r.t. its rest 2D frame, F = D_s D_m^{-1}. The
  projection clamps F's singular values into [compress_limit, stretch_limit]:
  T = U clamp(Sigma) V^T, weight w = stretch_stiffness * rest area.
* shear (per triangle): the same F projected onto the closest similarity U (s I) V^T with
  s = (sigma_1 + sigma_2) / 2, so shear (sigma_1 != sigma_2) costs energy even inside the
  strain limits; weight w = shear_stiffness * rest area.
* bending (per interior edge, the isometric quadratic bending of Bergou et al. 2006 written
  as a PD constraint): A x = sum_k K_k x_k over the hinge's four nodes (K from the rest
  cotangents), projected onto a vector of the rest length |A x_rest| along the current
  direction (zero for flat rest cloth); weight w = bend_stiffness * 3 / (A_0 + A_1).
* pins: attachment constraints with infinite weight (the node is set to its target).

The deformation gradient is linear in the triangle's nodes: F = sum_k x_k g_k^T with
g_1, g_2 the rows of D_m^{-1} and g_0 = -(g_1 + g_2); hence dE/dx_k = w (F - T) g_k and the
diagonal of the global matrix is w |g_k|^2 (used by the Jacobi solver, Wang 2015).
"""

from __future__ import annotations

import numpy as np
import warp as wp


# --------------------------------------------------------------------------------------
# host: rest-state precomputation
# --------------------------------------------------------------------------------------
def triangle_rest_data(x: np.ndarray, tri: np.ndarray):
    """Rest 2D frames of the triangles.

    Returns (dm_inv float32[T, 2, 2] = D_m^{-1}, area float32[T] [m^2]). Degenerate triangles
    (area < 1e-14 m^2) get D_m^{-1} = 0 and area 0 (they then carry no strain energy).
    """
    x = np.asarray(x, np.float64)
    tri = np.asarray(tri, np.int64).reshape(-1, 3)
    e1 = x[tri[:, 1]] - x[tri[:, 0]]
    e2 = x[tri[:, 2]] - x[tri[:, 0]]
    n = np.cross(e1, e2)
    area2 = np.linalg.norm(n, axis=1)
    ok = area2 > 2e-14
    l1 = np.linalg.norm(e1, axis=1)
    u = e1 / np.where(l1 > 0, l1, 1.0)[:, None]  # local 2D axis 1 along the first edge
    nn = n / np.where(ok, area2, 1.0)[:, None]
    w = np.cross(nn, u)  # local axis 2, in the triangle's plane
    dm = np.zeros((len(tri), 2, 2))
    dm[:, 0, 0] = l1
    dm[:, 1, 0] = 0.0
    dm[:, 0, 1] = np.einsum("ij,ij->i", e2, u)
    dm[:, 1, 1] = np.einsum("ij,ij->i", e2, w)
    dm_inv = np.zeros_like(dm)
    det = dm[:, 0, 0] * dm[:, 1, 1] - dm[:, 0, 1] * dm[:, 1, 0]
    good = ok & (np.abs(det) > 1e-14)
    dm_inv[good, 0, 0] = dm[good, 1, 1] / det[good]
    dm_inv[good, 0, 1] = -dm[good, 0, 1] / det[good]
    dm_inv[good, 1, 0] = -dm[good, 1, 0] / det[good]
    dm_inv[good, 1, 1] = dm[good, 0, 0] / det[good]
    area = np.where(good, 0.5 * area2, 0.0)
    return dm_inv.astype(np.float32), area.astype(np.float32)


def unique_edges(tri: np.ndarray) -> np.ndarray:
    """Unique undirected edges of a triangle list, int32[E, 2] (sorted node pairs)."""
    tri = np.asarray(tri, np.int64).reshape(-1, 3)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0).astype(np.int32)


def _cot(a, b):
    """cot of the angle between vectors a and b (row-wise)."""
    c = np.einsum("ij,ij->i", a, b)
    s = np.linalg.norm(np.cross(a, b), axis=1)
    return c / np.maximum(s, 1e-20)


def bending_hinges(x: np.ndarray, tri: np.ndarray):
    """Interior edges as hinges (x0, x1 on the edge; x2, x3 opposite) with Bergou 2006 weights.

    Returns (hinge int32[H, 4], K float32[H, 4] the isometric-bending stencil, rest float32[H, 3]
    the rest value of sum_k K_k x_k, area_sum float32[H] = A_0 + A_1 [m^2]). Edges shared by
    more than two triangles (non-manifold) use the first two.
    """
    x = np.asarray(x, np.float64)
    tri = np.asarray(tri, np.int64).reshape(-1, 3)
    owner = {}
    hinges = []
    for t, (a, b, c) in enumerate(tri):
        for i, j, k in ((a, b, c), (b, c, a), (c, a, b)):
            key = (min(i, j), max(i, j))
            if key in owner:
                if owner[key] is not None:
                    i0, j0, k0 = owner[key]
                    hinges.append((i0, j0, k0, k))
                    owner[key] = None
            else:
                owner[key] = (i, j, k)
    if not hinges:
        z = np.zeros((0, 4))
        return z.astype(np.int32), z.astype(np.float32), np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    h = np.asarray(hinges, np.int64)
    x0, x1, x2, x3 = (x[h[:, k]] for k in range(4))
    e0, e1, e2, e3, e4 = x1 - x0, x2 - x0, x3 - x0, x2 - x1, x3 - x1
    c01, c02 = _cot(e0, e1), _cot(e0, e2)
    c03, c04 = _cot(-e0, e3), _cot(-e0, e4)
    K = np.stack([c03 + c04, c01 + c02, -c01 - c03, -c02 - c04], axis=1)
    a0 = 0.5 * np.linalg.norm(np.cross(e0, e1), axis=1)
    a1 = 0.5 * np.linalg.norm(np.cross(e0, e2), axis=1)
    rest = np.einsum("hk,hkd->hd", K, np.stack([x0, x1, x2, x3], axis=1))
    return h.astype(np.int32), K.astype(np.float32), rest.astype(np.float32), (a0 + a1).astype(np.float32)


def lumped_mass(x: np.ndarray, tri: np.ndarray, areal_density: float) -> np.ndarray:
    """Solid node mass [kg], float32[V]: areal density x one third of each adjacent triangle's area."""
    x = np.asarray(x, np.float64)
    tri = np.asarray(tri, np.int64).reshape(-1, 3)
    a = 0.5 * np.linalg.norm(np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]]), axis=1)
    m = np.zeros(len(x))
    for k in range(3):
        np.add.at(m, tri[:, k], a / 3.0)
    return (m * areal_density).astype(np.float32)


# --------------------------------------------------------------------------------------
# device: projections
# --------------------------------------------------------------------------------------
@wp.func
def eig_sym2(a: float, b: float, c: float):
    """Eigen-decomposition of the symmetric 2x2 [[a, b], [b, c]]: (l1 >= l2, unit v1)."""
    tr = a + c
    d = wp.sqrt(wp.max((a - c) * (a - c) * 0.25 + b * b, 0.0))
    l1 = tr * 0.5 + d
    l2 = tr * 0.5 - d
    v1 = wp.vec2(1.0, 0.0)
    if wp.abs(b) > 1.0e-20:
        v1 = wp.normalize(wp.vec2(l1 - c, b))
    elif c > a:
        v1 = wp.vec2(0.0, 1.0)
    return l1, l2, v1


@wp.func
def project_strain(f0: wp.vec3, f1: wp.vec3, lo: float, hi: float, shear_w: float, strain_w: float):
    """Weighted PD target for a 3x2 deformation gradient F = [f0 f1].

    Returns the two columns of  (strain_w * U clamp(S, lo, hi) V^T + shear_w * U (s I) V^T)
    / (strain_w + shear_w), s = mean singular value: the combined projection of the strain
    and shear constraints (both share F's SVD, so their sum is one quadratic in F).
    """
    # F^T F = V S^2 V^T
    a = wp.dot(f0, f0)
    b = wp.dot(f0, f1)
    c = wp.dot(f1, f1)
    l1, l2, v1 = eig_sym2(a, b, c)
    v2 = wp.vec2(-v1[1], v1[0])
    s1 = wp.sqrt(wp.max(l1, 0.0))
    s2 = wp.sqrt(wp.max(l2, 0.0))
    u1 = f0 * v1[0] + f1 * v1[1]
    u2 = f0 * v2[0] + f1 * v2[1]
    if s1 > 1.0e-12:
        u1 = u1 / s1
    else:
        u1 = wp.vec3(1.0, 0.0, 0.0)
    if s2 > 1.0e-9 * wp.max(s1, 1.0e-12):
        u2 = u2 / s2
    else:
        # collapsed direction: any unit vector orthogonal to u1
        t = wp.cross(u1, wp.vec3(0.0, 1.0, 0.0))
        if wp.length(t) < 1.0e-3:
            t = wp.cross(u1, wp.vec3(1.0, 0.0, 0.0))
        u2 = wp.normalize(t)
    c1 = wp.clamp(s1, lo, hi)
    c2 = wp.clamp(s2, lo, hi)
    sm = 0.5 * (s1 + s2)
    wsum = strain_w + shear_w
    t1 = (strain_w * c1 + shear_w * sm) / wsum
    t2 = (strain_w * c2 + shear_w * sm) / wsum
    # T = t1 u1 v1^T + t2 u2 v2^T ; columns
    p0 = u1 * (t1 * v1[0]) + u2 * (t2 * v2[0])
    p1 = u1 * (t1 * v1[1]) + u2 * (t2 * v2[1])
    return p0, p1


def nearest_pin_paths(n_nodes: int, edges: np.ndarray, edge_len: np.ndarray, pin_nodes: np.ndarray):
    """Multi-source Dijkstra over the edge graph from the pinned nodes.

    Returns (source int32[N]: index into pin_nodes of the nearest pin by path length, -1 when
    unreachable or pinned; length float32[N]: that rest path length [m]). Edge paths are
    never shorter than the geodesic, so tethers built on them never over-constrain."""
    import heapq

    src = np.full(n_nodes, -1, np.int64)
    dist = np.full(n_nodes, np.inf)
    adj = [[] for _ in range(n_nodes)]
    for (a, b), l in zip(np.asarray(edges).tolist(), np.asarray(edge_len, np.float64).tolist()):
        adj[a].append((b, l))
        adj[b].append((a, l))
    heap = []
    for k, p in enumerate(np.asarray(pin_nodes).tolist()):
        dist[p] = 0.0
        src[p] = k
        heap.append((0.0, p))
    heapq.heapify(heap)
    while heap:
        d, i = heapq.heappop(heap)
        if d > dist[i]:
            continue
        for j, l in adj[i]:
            nd = d + l
            if nd < dist[j]:
                dist[j] = nd
                src[j] = src[i]
                heapq.heappush(heap, (nd, j))
    src[np.asarray(pin_nodes, np.int64)] = -1
    dist[~np.isfinite(dist)] = 0.0
    return src.astype(np.int32), dist.astype(np.float32)


# --------------------------------------------------------------------------------------
# the constraint gradient gathered per node (PD local step without atomics)
# --------------------------------------------------------------------------------------
def node_corner_csr(n_nodes: int, elems: np.ndarray):
    """Incidence of nodes in elements (triangles [T, 3] or hinges [H, 4]), elements in
    increasing order per node.

    Returns (start int32[N + 1], entry int32[M K]): the entries of node i are
    entry[start[i]:start[i + 1]], each `element * K + corner`."""
    elems = np.asarray(elems).reshape(len(elems), -1) if len(elems) else np.zeros((0, 1), np.int64)
    M, K = elems.shape
    node = elems.reshape(-1).astype(np.int64)
    code = np.arange(M * K, dtype=np.int64)  # element * K + corner, increasing with the element
    order = np.lexsort((code, node))
    start = np.zeros(n_nodes + 1, np.int64)
    np.add.at(start, node + 1, 1)
    return np.cumsum(start).astype(np.int32), code[order].astype(np.int32)


@wp.func
def triangle_residual(
    t: int,
    x: wp.array(dtype=wp.vec3),
    tri: wp.array(dtype=wp.int32),
    dm_inv: wp.array(dtype=wp.mat22),
    tri_w_strain: wp.array(dtype=float),
    tri_w_shear: wp.array(dtype=float),
    lo: wp.array(dtype=float),
    hi: wp.array(dtype=float),
):
    """w (F - p) of triangle t's strain + shear constraint, F = [e1 e2] D_m^{-1}: its two
    columns (r0, r1) [N m], zero for a triangle without weight."""
    ws = tri_w_strain[t]
    wsh = tri_w_shear[t]
    w = ws + wsh
    r0 = wp.vec3(0.0)
    r1 = wp.vec3(0.0)
    if w > 0.0:
        a = x[tri[3 * t + 0]]
        e1 = x[tri[3 * t + 1]] - a
        e2 = x[tri[3 * t + 2]] - a
        d = dm_inv[t]
        f0 = e1 * d[0, 0] + e2 * d[1, 0]
        f1 = e1 * d[0, 1] + e2 * d[1, 1]
        p0, p1 = project_strain(f0, f1, lo[t], hi[t], wsh, ws)
        r0 = (f0 - p0) * w
        r1 = (f1 - p1) * w
    return r0, r1


@wp.func
def triangle_corner_gradient(r0: wp.vec3, r1: wp.vec3, d: wp.mat22, corner: int):
    """The gradient w S^T A^T (A S x - p) of one triangle at one corner [N], from its residual
    columns: g_1 = row 0 of D_m^{-1}, g_2 = row 1, g_0 = -(g_1 + g_2)."""
    gr1 = r0 * d[0, 0] + r1 * d[0, 1]
    gr2 = r0 * d[1, 0] + r1 * d[1, 1]
    if corner == 1:
        return gr1
    if corner == 2:
        return gr2
    return -(gr1 + gr2)


@wp.func
def hinge_residual(
    e: int,
    x: wp.array(dtype=wp.vec3),
    hinge: wp.array(dtype=wp.vec4i),
    K: wp.array(dtype=wp.vec4),
    rest_len: wp.array(dtype=float),
    w_bend: wp.array(dtype=float),
):
    """w (A x - p) of hinge e's bending constraint [N], zero for a hinge without weight; its
    node in slot k gets residual * K[e][k]."""
    wb = w_bend[e]
    r = wp.vec3(0.0)
    if wb > 0.0:
        h = hinge[e]
        k = K[e]
        ax = x[h[0]] * k[0] + x[h[1]] * k[1] + x[h[2]] * k[2] + x[h[3]] * k[3]
        l = wp.length(ax)
        p = wp.vec3(0.0)
        if l > 1.0e-12:
            p = ax * (rest_len[e] / l)
        r = (ax - p) * wb
    return r


@wp.func
def constraint_gradient(
    i: int,
    x: wp.array(dtype=wp.vec3),
    tri: wp.array(dtype=wp.int32),
    dm_inv: wp.array(dtype=wp.mat22),
    tri_w_strain: wp.array(dtype=float),
    tri_w_shear: wp.array(dtype=float),
    lo: wp.array(dtype=float),
    hi: wp.array(dtype=float),
    hinge: wp.array(dtype=wp.vec4i),
    K: wp.array(dtype=wp.vec4),
    rest_len: wp.array(dtype=float),
    w_bend: wp.array(dtype=float),
    node_tri_start: wp.array(dtype=wp.int32),
    node_tri: wp.array(dtype=wp.int32),
    node_hinge_start: wp.array(dtype=wp.int32),
    node_hinge: wp.array(dtype=wp.int32),
):
    """sum_i w_i S^T A^T (A S x - p) of node i, summed over its triangles then its hinges in
    increasing order (each triangle's projection is recomputed by its three nodes, each hinge's
    by its four), so no atomics and a fixed summation order."""
    acc = wp.vec3(0.0)
    for q in range(node_tri_start[i], node_tri_start[i + 1]):
        code = node_tri[q]
        t = code // 3
        if tri_w_strain[t] + tri_w_shear[t] <= 0.0:
            continue
        r0, r1 = triangle_residual(t, x, tri, dm_inv, tri_w_strain, tri_w_shear, lo, hi)
        acc = acc + triangle_corner_gradient(r0, r1, dm_inv[t], code - 3 * t)
    for q in range(node_hinge_start[i], node_hinge_start[i + 1]):
        code = node_hinge[q]
        e = code // 4
        if w_bend[e] <= 0.0:
            continue
        acc = acc + hinge_residual(e, x, hinge, K, rest_len, w_bend) * K[e][code - 4 * e]
    return acc
