"""Liquid-cloth continuous collision test (issue 4, item 8: no tunnelling).

The seed (III) notes that SPH alone tunnels through cloth at a fixed time step and uses CCD.
wick tests the swept segment of every liquid particle against the cloth triangles:

1. the start point x_old (position before `liquid.step`) is carried along with the cloth's
   own motion since the previous test: its closest point on the previous cloth configuration
   (face f, barycentric u, v, signed normal offset d0, within `map_distance`) is re-evaluated
   on the current configuration, x_old' = p_cur(f, u, v) + n_cur d0 + (tangential residual);
   so the test is in the cloth's frame and a moving cloth cannot sweep past a particle;
2. the segment x_old' -> x_new is cast against a `wp.Mesh` of the current cloth positions
   (refit every substep; `wp.mesh_query_ray` is a watertight ray-triangle test);
3. on a hit the particle is put back on its own side, `offset` from the surface, and its
   velocity relative to the cloth loses its component into the cloth.

With this, a liquid particle can reach the other side of a cloth only by absorption and
emission (seed 2.5-2.6).
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})  # forward-only kernels (compile time)


__all__ = ["LiquidClothCCD", "ccd_liquid_cloth"]


@wp.func
def _tri_point(x: wp.array(dtype=wp.vec3), tri: wp.array(dtype=wp.int32), f: int, u: float, v: float):
    return u * x[tri[3 * f]] + v * x[tri[3 * f + 1]] + (1.0 - u - v) * x[tri[3 * f + 2]]


@wp.func
def _tri_normal(x: wp.array(dtype=wp.vec3), tri: wp.array(dtype=wp.int32), f: int):
    a = x[tri[3 * f]]
    b = x[tri[3 * f + 1]]
    c = x[tri[3 * f + 2]]
    n = wp.cross(b - a, c - a)
    ln = wp.length(n)
    if ln > 0.0:
        return n / ln
    return wp.vec3(0.0)


@wp.kernel
def ccd_liquid_cloth(
    liq_count: wp.array(dtype=wp.int32),
    x_old: wp.array(dtype=wp.vec3),
    liq_x: wp.array(dtype=wp.vec3),
    liq_v: wp.array(dtype=wp.vec3),
    remove_flag: wp.array(dtype=wp.int32),
    mesh_prev: wp.uint64,
    mesh_cur: wp.uint64,
    tri: wp.array(dtype=wp.int32),
    cloth_prev: wp.array(dtype=wp.vec3),
    cloth_cur: wp.array(dtype=wp.vec3),
    cloth_v: wp.array(dtype=wp.vec3),
    map_distance: float,
    offset: float,
    hits: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    if i >= liq_count[0]:
        return
    if remove_flag[i] != 0:
        return
    x0 = x_old[i]
    x1 = liq_x[i]
    # 1. carry the start point with the cloth's motion since the previous test
    qp = wp.mesh_query_point_no_sign(mesh_prev, x0, map_distance)
    if qp.result:
        p_prev = _tri_point(cloth_prev, tri, qp.face, qp.u, qp.v)
        n_prev = _tri_normal(cloth_prev, tri, qp.face)
        d0 = wp.dot(x0 - p_prev, n_prev)
        tang = x0 - p_prev - d0 * n_prev
        x0 = _tri_point(cloth_cur, tri, qp.face, qp.u, qp.v) + d0 * _tri_normal(cloth_cur, tri, qp.face) + tang
    # 2. swept segment against the current cloth
    seg = x1 - x0
    ln = wp.length(seg)
    if ln <= 1.0e-12:
        return
    dirs = seg / ln
    hq = wp.mesh_query_ray(mesh_cur, x0, dirs, ln)
    if not hq.result:
        return
    n = _tri_normal(cloth_cur, tri, hq.face)
    if wp.dot(x0 - x1, n) < 0.0:
        n = -n  # normal toward the side the particle came from
    hit = x0 + dirs * hq.t
    # 3. stop just on its own side and remove the normal relative velocity
    liq_x[i] = hit + offset * n
    vc = _tri_point(cloth_v, tri, hq.face, hq.u, hq.v)
    vi = liq_v[i]
    vn = wp.dot(vi - vc, n)
    if vn < 0.0:
        liq_v[i] = vi - vn * n
    wp.atomic_add(hits, 0, 1)


class LiquidClothCCD:
    """Two refit-only meshes (previous and current cloth positions) and the CCD launch."""

    def __init__(self, tri_indices: wp.array, node_x: wp.array, r0: float, device):
        self.device = device
        self.tri = tri_indices
        """Cloth triangle node indices (global), int32[3T]."""
        self.x_prev = wp.clone(node_x)
        """Cloth node positions at the previous CCD [m], vec3[N]."""
        self.x_cur = wp.clone(node_x)
        """Cloth node positions at this CCD [m], vec3[N]."""
        self.mesh_prev = wp.Mesh(points=self.x_prev, indices=self.tri)
        self.mesh_cur = wp.Mesh(points=self.x_cur, indices=self.tri)
        self.offset = 0.5 * r0
        """Distance a stopped particle keeps from the cloth surface [m]."""
        self.map_distance = 4.0 * r0
        """Distance within which a start point is carried with the cloth motion [m]."""
        self.hits = wp.zeros(1, dtype=wp.int32, device=device)
        """Particles stopped by the CCD since the last reset [count], int32[1]."""

    def run(self, liquid, x_old: wp.array, cloth):
        # previous <- current, current <- cloth now (refit, no allocation)
        wp.copy(self.x_prev, self.x_cur)
        wp.copy(self.x_cur, cloth.x)
        self.mesh_prev.refit()
        self.mesh_cur.refit()
        cap = liquid.x.shape[0]
        wp.launch(ccd_liquid_cloth, dim=cap, device=self.device,
                  inputs=[liquid.count, x_old, liquid.x, liquid.v, liquid.remove_flag,
                          self.mesh_prev.id, self.mesh_cur.id, self.tri, self.x_prev, self.x_cur,
                          cloth.v, self.map_distance, self.offset],
                  outputs=[self.hits])

    def state_dict(self) -> dict:
        return {"ccd_x_cur": self.x_cur.numpy()}

    def load_state_dict(self, d: dict):
        if "ccd_x_cur" in d:
            self.x_cur.assign(np.asarray(d["ccd_x_cur"], np.float32))
            self.mesh_cur.refit()
