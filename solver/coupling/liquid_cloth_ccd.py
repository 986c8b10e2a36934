"""Liquid-cloth continuous collision test (issue 4, item 8: no tunnelling).

The seed (III) notes that SPH alone tunnels through cloth at a fixed time step and uses CCD.
wick tests swept segments of the liquid particles against the cloth triangles twice per
substep, so both the liquid's and the cloth's motion are covered:

* pass 1 (`before_cloth`, after `liquid.step`): each particle's segment x_old -> x_new
  against the cloth as the liquid saw it (a `wp.Mesh` over the cloth positions, refit);
* pass 2 (`after_cloth`, after `cloth.step`): the cloth has moved; each particle near it is
  carried along with the cloth's motion: its closest point on the cloth before the step (face
  f, barycentric u, v, normal offset d0, within `map_distance`) is re-evaluated after the step,
  x' = p_new(f, u, v) + n_new d0 + (tangential residual), and the segment x' -> x is tested
  against the moved cloth; so a cloth cannot sweep past a particle either.

`wp.mesh_query_ray` is a watertight ray-triangle test. On a hit the particle is put back on
its own side, at max(`offset`, half its previous normal distance) from the surface at the hit
point (so a column of fast particles does not collapse onto one point), and its velocity
relative to the cloth loses its component into the cloth; that momentum goes to the three
nodes of the hit face by its barycentric weights (as `cloth.external_force` = impulse / dt),
so the CCD conserves momentum (coupling.ccd_impulse). With this, a liquid particle
reaches the other side of a cloth only by absorption and emission (seed 2.5-2.6).
"""

from __future__ import annotations

import numpy as np
import warp as wp
from ..build_options import module_options

wp.set_module_options(module_options("ccd"))  # forward-only kernels; fast math per WICK_FAST_MATH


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
    use_map: int,
    map_distance: wp.array(dtype=wp.float32),
    offset: float,
    liq_mass: wp.array(dtype=wp.float32),
    inv_dt: float,
    hits: wp.array(dtype=wp.int32),
    cloth_force: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if i >= liq_count[0]:
        return
    if remove_flag[i] != 0:
        return
    x0 = x_old[i]
    x1 = liq_x[i]
    # carry the start point with the cloth's motion (pass 2)
    if use_map != 0:
        qp = wp.mesh_query_point_no_sign(mesh_prev, x0, map_distance[0])
        if qp.result:
            p_prev = _tri_point(cloth_prev, tri, qp.face, qp.u, qp.v)
            n_prev = _tri_normal(cloth_prev, tri, qp.face)
            dp = wp.dot(x0 - p_prev, n_prev)
            tang = x0 - p_prev - dp * n_prev
            x0 = _tri_point(cloth_cur, tri, qp.face, qp.u, qp.v) + dp * _tri_normal(cloth_cur, tri, qp.face) + tang
    # swept segment against the current cloth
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
    # stop on its own side, at max(offset, half its previous distance) from the surface (a
    # column of particles does not collapse onto one point), and remove the normal velocity
    d0 = wp.abs(wp.dot(x0 - hit, n))
    liq_x[i] = hit + wp.max(offset, 0.5 * d0) * n
    vc = _tri_point(cloth_v, tri, hq.face, hq.u, hq.v)
    vi = liq_v[i]
    vn = wp.dot(vi - vc, n)
    if vn < 0.0:
        liq_v[i] = vi - vn * n
        if inv_dt > 0.0:
            # the momentum taken from the particle goes to the face nodes (momentum conserved)
            f = n * (liq_mass[i] * vn * inv_dt)
            fc = hq.face
            wp.atomic_add(cloth_force, tri[3 * fc], f * hq.u)
            wp.atomic_add(cloth_force, tri[3 * fc + 1], f * hq.v)
            wp.atomic_add(cloth_force, tri[3 * fc + 2], f * (1.0 - hq.u - hq.v))
    wp.atomic_add(hits, 0, 1)


@wp.kernel
def _max_displacement(x0: wp.array(dtype=wp.vec3), x1: wp.array(dtype=wp.vec3), base: float,
                      out: wp.array(dtype=wp.float32)):
    """out[0] = max(base, 2 max_n |x1_n - x0_n|): the reach of the carry-along query [m]."""
    n = wp.tid()
    wp.atomic_max(out, 0, wp.max(base, 2.0 * wp.length(x1[n] - x0[n])))


@wp.kernel
def _land_force(pending: wp.array(dtype=wp.vec3), force: wp.array(dtype=wp.vec3)):
    """force += pending; pending = 0 (pass 1's momentum after a concurrent cloth step) [N]."""
    n = wp.tid()
    force[n] = force[n] + pending[n]
    pending[n] = wp.vec3(0.0)


class LiquidClothCCD:
    """Two refit-only meshes (cloth before / after `cloth.step`) and the two CCD passes."""

    def __init__(self, tri_indices: wp.array, node_x: wp.array, r0: float, device, inv_dt: float = 0.0):
        self.device = device
        self.inv_dt = float(inv_dt)
        """1 / substep [1/s]: the momentum taken from stopped particles goes to the cloth as
        `cloth.external_force` (impulse / dt; pass 2's lands in the next substep); 0 = off."""
        self.tri = tri_indices
        """Cloth triangle node indices (global), int32[3T]."""
        self.x_prev = wp.clone(node_x)
        """Cloth node positions before cloth.step [m], vec3[N]."""
        self.x_cur = wp.clone(node_x)
        """Cloth node positions after cloth.step [m], vec3[N]."""
        self.mesh_prev = wp.Mesh(points=self.x_prev, indices=self.tri)
        self.mesh_cur = wp.Mesh(points=self.x_cur, indices=self.tri)
        self.offset = 1.0 * r0
        """Smallest distance a stopped particle keeps from the cloth surface [m]."""
        self.map_base = 4.0 * r0
        """Least distance within which a particle is carried with the cloth motion [m]."""
        self.map_distance = wp.array([self.map_base], dtype=wp.float32, device=device)
        """Carry-along reach of this substep: max(map_base, 2 x largest node displacement) [m], float32[1]."""
        self.hits = wp.zeros(1, dtype=wp.int32, device=device)
        """Particles stopped by the CCD since the start [count], int32[1]."""
        self.v_prev = None
        """Cloth node velocities at the start of the substep [m/s], vec3[N] (`snapshot`;
        concurrent cloth only, else None)."""
        self.pending_force = None
        """Pass 1's momentum for the cloth, waiting for a concurrent cloth step to end [N],
        vec3[N] (zero between substeps; concurrent cloth only, else None)."""

    def enable_concurrent(self, cloth):
        """Concurrent cloth (CouplingParams.concurrent_cloth): the copies `snapshot` fills (made
        once, at build)."""
        self.v_prev = wp.clone(cloth.v)
        self.pending_force = wp.zeros_like(cloth.external_force)

    def snapshot(self, cloth):
        """Concurrent cloth: remember the cloth as the liquid sees it (positions and velocities
        at the start of the substep) before `cloth.step` starts beside the liquid step; pass 1
        then reads only these copies, and writes the momentum it takes to `pending_force`,
        which `land_pending` hands to the cloth after both steps (in the next substep's force,
        as pass 2's)."""
        wp.copy(self.x_prev, cloth.x)
        wp.copy(self.v_prev, cloth.v)

    def prepare_before(self, cloth):
        """Pass 1's mesh: the cloth as it stands at the start of the substep (x_prev, its
        refit). Reads only cloth.x, so it may run beside the liquid step (coupling.
        overlap_cloth_prep); `before_cloth(prepared=True)` then skips it."""
        wp.copy(self.x_prev, cloth.x)
        self.mesh_prev.refit()

    def before_cloth(self, liquid, x_old: wp.array, cloth, concurrent: bool = False, prepared: bool = False):
        """Pass 1: segments x_old -> x against the cloth as the liquid saw it. `concurrent`:
        the cloth is stepping beside this pass; read the copies of `snapshot`, write the
        momentum to `pending_force`. `prepared`: `prepare_before` has run in this substep."""
        if concurrent:
            self.mesh_prev.refit()
        elif not prepared:
            self.prepare_before(cloth)
        self._launch(liquid, x_old, self.mesh_prev, self.mesh_prev, self.x_prev, self.x_prev, cloth, 0,
                     cloth_v=self.v_prev if concurrent else None, force_out=self.pending_force if concurrent else None)

    def land_pending(self, cloth):
        """After a concurrent cloth step: pass 1's momentum into `cloth.external_force` (applied
        in the next cloth step), `pending_force` cleared."""
        wp.launch(_land_force, dim=self.pending_force.shape[0], device=self.device,
                  inputs=[self.pending_force], outputs=[cloth.external_force])

    def prepare_after(self, cloth):
        """Pass 2's mesh: the cloth after its step (x_cur, its refit) and the carry-along
        reach from its largest node displacement. Reads only the cloth (x_prev, cloth.x), so it
        may run beside (A3)'s share of the cloth's motion (coupling.overlap_cloth_prep);
        `after_cloth(prepared=True)` then skips it."""
        wp.copy(self.x_cur, cloth.x)
        self.mesh_cur.refit()
        self.map_distance.fill_(self.map_base)
        wp.launch(_max_displacement, dim=self.x_cur.shape[0], device=self.device,
                  inputs=[self.x_prev, self.x_cur, self.map_base], outputs=[self.map_distance])

    def after_cloth(self, liquid, x_tmp: wp.array, cloth, start_given: bool = False, prepared: bool = False):
        """Pass 2: the cloth moved from x_prev to cloth.x; particles are carried along.

        x_tmp: scratch for the segment starts; with `start_given` it already holds them (the
        positions relative to the cloth before its step, when the coupler has moved the liquid
        attached to the cloth since: added_mass.py), else liquid.x is copied into it.
        `prepared`: `prepare_after` has run since the cloth step."""
        if not prepared:
            self.prepare_after(cloth)
        if not start_given:
            wp.copy(x_tmp, liquid.x)
        self._launch(liquid, x_tmp, self.mesh_prev, self.mesh_cur, self.x_prev, self.x_cur, cloth, 1)

    def _launch(self, liquid, x_old, mesh_prev, mesh_cur, x_prev, x_cur, cloth, use_map, cloth_v=None,
                force_out=None):
        wp.launch(ccd_liquid_cloth, dim=liquid.x.shape[0], device=self.device,
                  inputs=[liquid.count, x_old, liquid.x, liquid.v, liquid.remove_flag,
                          mesh_prev.id, mesh_cur.id, self.tri, x_prev, x_cur,
                          cloth.v if cloth_v is None else cloth_v, int(use_map), self.map_distance, self.offset,
                          liquid.mass, self.inv_dt],
                  outputs=[self.hits, cloth.external_force if force_out is None else force_out])
