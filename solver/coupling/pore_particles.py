"""Pore particles (seed 2.1): boundary particles sampled on the cloth faces.

Each pore particle p lies on one cloth face (`pore_face`) at barycentric weights w_p
(`pore_bary`); every substep it takes position and velocity from the three face nodes,

    x_p = sum_k w_pk x_k,    v_p = sum_k w_pk v_k,

and DFSPH treats it as an Akinci et al. (2012/2013) boundary particle of volume
V_p = gamma / sum_k W(x_p - x_k, h) over the pore particles k (computed once, at rest;
gamma = 0.7 as the liquid's colliders). The
liquid's reaction force on p goes back to the three nodes by the same weights (the two-way
coupling, Akinci et al. 2013 "Coupling elastic solids with SPH fluids").

Sampling normally comes from `wick.io.sampling.prepare_scene`; `sample_pores` is the same
deterministic lattice (one sample per sub-triangle of the order n = round(sqrt(A) / spacing)
barycentric subdivision) for scenes built without it.
"""

from __future__ import annotations

import numpy as np
import warp as wp
from ..build_options import module_options


from ..neighbors import GridView, grid_cell, grid_hash, neighbor_cell, same_cell
from ..sph.kernels import cubic_w

wp.set_module_options(module_options("coupling"))  # forward-only kernels; fast math per WICK_FAST_MATH
# forward-only kernels (compile time); the 27-cell grid walks (`for nb in range(27)`) stay
# rolled (Warp unrolls constant trip counts up to 16 only). Unrolled (max_unroll 27) they were
# slower on an H100 (fig1_full, same card, same run): coupling_attach 4.98 -> 8.20 and
# porous_absorb 5.01 -> 5.72 ms per frame (docs/performance.md, fifth session)

__all__ = ["sample_pores", "interpolate_pores", "scatter_pore_forces", "pore_akinci_volume"]


def _subdivision_centroids(n: int) -> np.ndarray:
    """Barycentric centroids of the n^2 sub-triangles of the order-n subdivision, [n^2, 3]."""
    out = []
    for i in range(n):
        for j in range(n - i):
            out.append((i + 1.0 / 3.0, j + 1.0 / 3.0))
        for j in range(n - i - 1):
            out.append((i + 2.0 / 3.0, j + 2.0 / 3.0))
    uv = np.asarray(out, dtype=np.float64) / n
    return np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])


def sample_pores(vertices, triangles, spacing: float):
    """Deterministic pore samples of one cloth: (face int32[P], bary float32[P, 3]).

    About one sample per spacing^2 of area, at least one per triangle (same lattice as
    wick.io.sampling.sample_surface without jitter).
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(t) == 0:
        return np.zeros(0, np.int32), np.zeros((0, 3), np.float32)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = np.maximum(1, np.rint(np.sqrt(area) / spacing)).astype(np.int64)
    faces, barys = [], []
    for order in np.unique(n):  # one vectorised pattern per subdivision order
        idx = np.nonzero(n == order)[0]
        pat = _subdivision_centroids(int(order))
        faces.append(np.repeat(idx, len(pat)))
        barys.append(np.tile(pat, (len(idx), 1)))
    face = np.concatenate(faces)
    bary = np.concatenate(barys)
    o = np.argsort(face, kind="stable")  # ordered by face, then pattern
    return face[o].astype(np.int32), bary[o].astype(np.float32)


@wp.kernel
def interpolate_pores(
    node_x: wp.array(dtype=wp.vec3),
    node_v: wp.array(dtype=wp.vec3),
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_w: wp.array(dtype=wp.vec3),
    pore_x: wp.array(dtype=wp.vec3),
    pore_v: wp.array(dtype=wp.vec3),
):
    """x_p = sum_k w_pk x_k and v_p = sum_k w_pk v_k (seed 2.1)."""
    p = wp.tid()
    n = pore_nodes[p]
    w = pore_w[p]
    pore_x[p] = w[0] * node_x[n[0]] + w[1] * node_x[n[1]] + w[2] * node_x[n[2]]
    pore_v[p] = w[0] * node_v[n[0]] + w[1] * node_v[n[1]] + w[2] * node_v[n[2]]


@wp.kernel
def scatter_pore_forces(
    pore_force: wp.array(dtype=wp.vec3),
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_w: wp.array(dtype=wp.vec3),
    node_force: wp.array(dtype=wp.vec3),
):
    """Liquid force on pore particle p goes to its face nodes by w_p (two-way coupling)."""
    p = wp.tid()
    f = pore_force[p]
    n = pore_nodes[p]
    w = pore_w[p]
    wp.atomic_add(node_force, n[0], w[0] * f)
    wp.atomic_add(node_force, n[1], w[1] * f)
    wp.atomic_add(node_force, n[2], w[2] * f)


@wp.kernel
def pore_akinci_volume(
    pore_x: wp.array(dtype=wp.vec3),
    grid: GridView,
    h: float,
    gamma: float,
    pore_volume: wp.array(dtype=wp.float32),
):
    """Akinci et al. 2012 boundary volume V_p = gamma / sum_k W(x_p - x_k, h) over pore particles."""
    p = wp.tid()
    xp = pore_x[p]
    c = grid_cell(xp, grid.inv_cell_size)
    s = float(0.0)
    for nb in range(27):
        cc = neighbor_cell(c, nb)
        b = grid_hash(cc, grid.mask)
        for q in range(grid.cell_start[b], grid.cell_end[b]):
            k = grid.sorted_index[q]
            xk = pore_x[k]
            if not same_cell(xk, cc, grid.inv_cell_size):
                continue
            s += cubic_w(wp.length(xp - xk), h)
    pore_volume[p] = gamma / wp.max(s, 1.0e-12)
