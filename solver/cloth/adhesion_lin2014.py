"""Wet cohesion: saturation-driven adhesion of cloth to cloth and to colliders, wet friction.

Seed §III uses the model of its reference [6] (W.-C. Lin 2014, "Coupling hair with smoothed
particle hydrodynamics fluids"): the saturation of each hair strand derives an adhesive force
between wet strands in contact, so wet hair clumps and dry hair slides free. wick applies the
idea to cloth vertices in contact, as a force-limited attachment acting on the inertial
targets of projective dynamics (before the PD iterations), with the collision pass and its
fail-safe unchanged and last.

* **Pairs**, found once per substep at the (collision-free) start positions x_n:
  - cloth-cloth: vertex i and its nearest cloth triangle t (of any cloth, not incident to i)
    whose closest point q = sum_k w_k x_k is within `thickness + contact_distance` of it
    (`release_distance` if i was stuck in the previous substep: a liquid bridge stretches
    before it breaks), with the offset along the triangle normal, |d . n_t| >= normal_cosine
    |d| for d = x_i - q (in-sheet neighbours, whose offsets lie in the sheet, never pair);
    n = sign(d . n_t) n_t;
  - cloth-collider: vertex i and the closest collider point within `thickness + collider
    thickness + contact_distance` (resp. `release_distance`); n = d / |d|.
* **Wetness** of a pair (Lin 2014: adhesion from the saturation of the elements in contact):
      s = (s_i + sum_k w_k s_k) / 2   (cloth-cloth),   s = s_i   (cloth-collider)      (A1)
      phi(s) = clamp((s - s_thr) / (1 - s_thr), 0, 1)                                   (A2)
  phi = 0 (dry, or below the threshold) makes no pair.
* **Bond**: gap g(x) = n . (x_i - q(x)) - h, h the distance the collision pass keeps (the
  cloth thickness, plus the collider's). A bond holds g <= -GAP_SLACK h with a pulling force
  lambda in [0, F_max] (a unilateral constraint with a force limit, like a Coulomb friction
  cone in the normal direction):
      F_max = phi(s) p_max A,   A = (rest area of vertex i) / 2                          (A3)
  (each overlap is seen from both layers, hence half the area). So a wet bond never pushes,
  only pulls as hard as needed to keep the layers in contact, never harder than F_max: the
  force that pulls two wet sheets apart is sum F_max = phi p_max x (overlap area).
* **Solve** (eq. A4), on the PD's inertial targets s = x_n + h v + h^2 (g + f_ext / m)
  (Bouaziz 2014 eq. 7), ITERATIONS projected Jacobi passes with mass splitting (Macklin et
  al. 2014: node k of a pass counts n_k times, once per bond it is in):
      W = h^2 (n_i / m_i + sum_k w_k^2 n_k / m_k),  lambda <- clamp(lambda + g / W, 0, F_max)
      s_i -= h^2 / m_i dlambda n,   s_k += h^2 w_k / m_k dlambda n
  Pinned nodes have 1/m = 0. The PD iterations then start from, and are pulled to, these
  targets (so elasticity and adhesion balance in the PD solve), and the collision passes and
  the fail-safe run after it: no penetration is ever traded for stickiness.
* **Output**: contact_adhesion_i = |sum of the bond forces on node i| [N] (eq. A5).
* **Wet friction**: the collision stage's friction coefficient of every node goes linearly
  from mu_dry (s = 0) to mu_wet (s >= 1):
      mu_i = mu_dry,i + (mu_wet - mu_dry,i) clamp(s_i, 0, 1)                            (A6)
  and the adhesive pull loads the friction cone (Derjaguin's form of Amontons' law,
  F_t <= mu (N + F_adh)): the Coulomb budget of a contact response at node i grows by
  mu h^2 F_adh,i / m_i, F_adh,i = sum of the F_max of the bonds on i (adhesion_push).     (A7)
"""

from __future__ import annotations

import numpy as np
import warp as wp
from ..build_options import module_options

from .collisions_bridson2002 import closest_point_triangle
from .device_loops import BLOCK_DIMS, run_if

LAUNCH_BLOCK_DIMS = BLOCK_DIMS
"""Block sizes besides 256 of this module's node and constraint launches (device_loops.BLOCK_DIMS)."""

wp.set_module_options(module_options("cloth"))  # forward-only kernels; fast math per WICK_FAST_MATH

ITERATIONS = 8
"""Projected Jacobi passes of eq. A4 per substep [count]."""
GAP_SLACK = 0.01
"""Bonds hold the gap at -GAP_SLACK x thickness, so a bonded vertex stays inside the collision
pass's proximity zone (which then restores the full thickness and applies friction) [-]."""


@wp.func
def wet_factor(s: float, s_thr: float):
    """phi(s) of eq. A2 [-]."""
    return wp.clamp((s - s_thr) / wp.max(1.0 - s_thr, 1.0e-6), 0.0, 1.0)


@wp.func
def inv_mass(i: int, scale: wp.array(dtype=float), ms: wp.array(dtype=float), ml: wp.array(dtype=float)):
    return scale[i] / wp.max(ms[i] + ml[i], 1.0e-12)


@wp.func
def find_cloth_pair(
    i: int,
    x: wp.array(dtype=wp.vec3),
    tri: wp.array(dtype=wp.int32),
    tri_bvh: wp.uint64,
    thickness: wp.array(dtype=float),
    sat: wp.array(dtype=float),
    half_area: wp.array(dtype=float),
    contact_d: float,
    release_d: float,
    cos_min: float,
    p_max: float,
    s_thr: float,
    active: wp.array(dtype=wp.int32),
    pair_tri: wp.array(dtype=wp.int32),
    pair_bary: wp.array(dtype=wp.vec3),
    pair_n: wp.array(dtype=wp.vec3),
    pair_cap: wp.array(dtype=float),
    pair_lam: wp.array(dtype=float),
):
    """Cloth vertex i vs its nearest facing cloth triangle (eqs. A1-A3)."""
    p = x[i]
    h = thickness[i]
    r = contact_d
    if active[i] != 0:
        r = release_d
    reach = h + r
    query = wp.bvh_query_aabb(tri_bvh, p - wp.vec3(reach), p + wp.vec3(reach))
    f = int(0)
    best = int(-1)
    best_d = float(reach)
    best_w = wp.vec3(0.0)
    best_n = wp.vec3(0.0)
    while wp.bvh_query_next(query, f):
        ia = tri[3 * f]
        ib = tri[3 * f + 1]
        ic = tri[3 * f + 2]
        if ia == i or ib == i or ic == i:
            continue
        a = x[ia]
        b = x[ib]
        c = x[ic]
        w = closest_point_triangle(p, a, b, c)
        d = p - (w[0] * a + w[1] * b + w[2] * c)
        dist = wp.length(d)
        if dist < 1.0e-9 or dist >= best_d:
            continue
        nt = wp.cross(b - a, c - a)
        ln = wp.length(nt)
        if ln < 1.0e-20:
            continue
        nt = nt / ln
        dn = wp.dot(d, nt)
        if wp.abs(dn) < cos_min * dist:
            continue  # offset in the sheet: a neighbour, not a layer
        best = f
        best_d = dist
        best_w = w
        best_n = nt * wp.sign(dn)
    pair_tri[i] = -1
    pair_lam[i] = 0.0
    active[i] = 0
    if best < 0:
        return
    ia = tri[3 * best]
    ib = tri[3 * best + 1]
    ic = tri[3 * best + 2]
    s = 0.5 * (sat[i] + best_w[0] * sat[ia] + best_w[1] * sat[ib] + best_w[2] * sat[ic])  # A1
    phi = wet_factor(s, s_thr)  # A2
    if phi <= 0.0:
        return
    pair_tri[i] = best
    pair_bary[i] = best_w
    pair_n[i] = best_n
    pair_cap[i] = phi * p_max * half_area[i]  # A3
    active[i] = 1


@wp.func
def find_collider_pair(
    i: int,
    x: wp.array(dtype=wp.vec3),
    col_mesh: wp.uint64,
    col_x: wp.array(dtype=wp.vec3),
    col_tri: wp.array(dtype=wp.int32),
    col_thickness: wp.array(dtype=float),
    col_pad: float,
    thickness: wp.array(dtype=float),
    sat: wp.array(dtype=float),
    half_area: wp.array(dtype=float),
    contact_d: float,
    release_d: float,
    p_max: float,
    s_thr: float,
    active: wp.array(dtype=wp.int32),
    col_face: wp.array(dtype=wp.int32),
    col_bary: wp.array(dtype=wp.vec3),
    col_n: wp.array(dtype=wp.vec3),
    col_rest: wp.array(dtype=float),
    col_cap: wp.array(dtype=float),
    col_lam: wp.array(dtype=float),
):
    """Cloth vertex i vs the closest point of the colliders (eqs. A1-A3 with s = s_i)."""
    p = x[i]
    h = thickness[i]
    r = contact_d
    if active[i] != 0:
        r = release_d
    col_face[i] = -1
    col_lam[i] = 0.0
    active[i] = 0
    phi = wet_factor(sat[i], s_thr)
    if phi <= 0.0:
        return
    qr = wp.mesh_query_point_no_sign(col_mesh, p, h + r + col_pad)
    if not qr.result:
        return
    f = qr.face
    # wp.Mesh barycentrics: point = u v0 + v v1 + (1 - u - v) v2
    w = wp.vec3(qr.u, qr.v, 1.0 - qr.u - qr.v)
    q = w[0] * col_x[col_tri[3 * f]] + w[1] * col_x[col_tri[3 * f + 1]] + w[2] * col_x[col_tri[3 * f + 2]]
    d = p - q
    dist = wp.length(d)
    hh = h + col_thickness[f]
    if dist < 1.0e-9 or dist - hh >= r:
        return
    col_face[i] = f
    col_bary[i] = w
    col_n[i] = d / dist
    col_rest[i] = hh
    col_cap[i] = phi * p_max * half_area[i]
    active[i] = 1


@wp.func
def count_bonds(
    i: int,
    tri: wp.array(dtype=wp.int32),
    pair_tri: wp.array(dtype=wp.int32),
    pair_bary: wp.array(dtype=wp.vec3),
    pair_cap: wp.array(dtype=float),
    col_face: wp.array(dtype=wp.int32),
    col_cap: wp.array(dtype=float),
    count: wp.array(dtype=float),
    load: wp.array(dtype=float),
    any_bond: wp.array(dtype=wp.int32),
):
    """Bonds per node (mass splitting of eq. A4) and the adhesive load F_adh [N] of eq. A7;
    any_bond[0] = 1 when there is at least one bond (cleared before, by adhesion_boxes or
    clear_flag)."""
    f = pair_tri[i]
    if f >= 0 or col_face[i] >= 0:
        any_bond[0] = 1
    if f >= 0:
        w = pair_bary[i]
        c = pair_cap[i]
        wp.atomic_add(count, i, 1.0)
        wp.atomic_add(load, i, c)
        for k in range(3):
            if w[k] > 1.0e-6:
                j = tri[3 * f + k]
                wp.atomic_add(count, j, 1.0)
                wp.atomic_add(load, j, c * w[k])
    if col_face[i] >= 0:
        wp.atomic_add(count, i, 1.0)
        wp.atomic_add(load, i, col_cap[i])


@wp.kernel
def clear_flag(flag: wp.array(dtype=wp.int32)):
    """flag[0] = 0 (one thread)."""
    flag[0] = 0


@wp.kernel
def adhesion_boxes(x: wp.array(dtype=wp.vec3), tri: wp.array(dtype=wp.int32), pad: float,
                   lower: wp.array(dtype=wp.vec3), upper: wp.array(dtype=wp.vec3), any_bond: wp.array(dtype=wp.int32)):
    """Boxes of the cloth triangles at x grown by pad, for the pair search; any_bond[0] = 0
    (thread 0: the flag is set again by find_bonds, the next launch)."""
    t = wp.tid()
    if t == 0:
        any_bond[0] = 0
    lo = wp.vec3(1.0e30)
    hi = wp.vec3(-1.0e30)
    for k in range(3):
        xi = x[tri[3 * t + k]]
        lo = wp.min(lo, xi)
        hi = wp.max(hi, xi)
    lower[t] = lo - wp.vec3(pad)
    upper[t] = hi + wp.vec3(pad)


@wp.kernel
def find_bonds(
    x: wp.array(dtype=wp.vec3),
    tri: wp.array(dtype=wp.int32),
    thickness: wp.array(dtype=float),
    sat: wp.array(dtype=float),
    half_area: wp.array(dtype=float),
    contact_d: float,
    release_d: float,
    cos_min: float,
    p_max: float,
    s_thr: float,
    friction_mode: int,
    mu_dry: wp.array(dtype=float),
    mu_wet: float,
    do_cloth: int,
    tri_bvh: wp.uint64,
    active_cloth: wp.array(dtype=wp.int32),
    pair_tri: wp.array(dtype=wp.int32),
    pair_bary: wp.array(dtype=wp.vec3),
    pair_n: wp.array(dtype=wp.vec3),
    pair_cap: wp.array(dtype=float),
    pair_lam: wp.array(dtype=float),
    do_col: int,
    col_mesh: wp.uint64,
    col_x: wp.array(dtype=wp.vec3),
    col_tri: wp.array(dtype=wp.int32),
    col_thickness: wp.array(dtype=float),
    col_pad: float,
    active_col: wp.array(dtype=wp.int32),
    col_face: wp.array(dtype=wp.int32),
    col_bary: wp.array(dtype=wp.vec3),
    col_n: wp.array(dtype=wp.vec3),
    col_rest: wp.array(dtype=float),
    col_cap: wp.array(dtype=float),
    col_lam: wp.array(dtype=float),
    mu: wp.array(dtype=float),
    count: wp.array(dtype=float),
    load: wp.array(dtype=float),
    any_bond: wp.array(dtype=wp.int32),
    contact_adhesion: wp.array(dtype=float),
    push: wp.array(dtype=float),
    bonds_last: wp.array(dtype=wp.int32),
):
    """Start of a substep for node i, in one launch: wet friction (eq. A6; friction_mode 1 =
    dry friction, 2 = eq. A6, 0 = untouched), its cloth and collider bonds (eqs. A1-A3), their
    counts and loads (count_bonds, into `count` / `load`, which are zero here: bond_outputs
    clears them), and the outputs of a substep without bonds (contact_adhesion = 0, no
    friction load; bond_outputs overwrites both when a bond exists)."""
    i = wp.tid()
    if i == 0:
        bonds_last[0] = 0
    if friction_mode == 1:
        mu[i] = mu_dry[i]
    elif friction_mode == 2:
        md = mu_dry[i]
        mu[i] = md + (mu_wet - md) * wp.clamp(sat[i], 0.0, 1.0)
    if do_cloth != 0:
        find_cloth_pair(i, x, tri, tri_bvh, thickness, sat, half_area, contact_d, release_d, cos_min, p_max, s_thr,
                        active_cloth, pair_tri, pair_bary, pair_n, pair_cap, pair_lam)
    if do_col != 0:
        find_collider_pair(i, x, col_mesh, col_x, col_tri, col_thickness, col_pad, thickness, sat, half_area,
                           contact_d, release_d, p_max, s_thr, active_col, col_face, col_bary, col_n, col_rest,
                           col_cap, col_lam)
    count_bonds(i, tri, pair_tri, pair_bary, pair_cap, col_face, col_cap, count, load, any_bond)
    contact_adhesion[i] = 0.0
    push[i] = 0.0


@wp.func
def bond_pos(s: wp.array(dtype=wp.vec3), d_prev: wp.array(dtype=wp.vec3), has_prev: int, j: int):
    """Position of node j in the current bond pass: s_j (+ the previous pass's correction)."""
    if has_prev != 0:
        return s[j] + d_prev[j]
    return s[j]


@wp.kernel
def solve_bonds(
    s: wp.array(dtype=wp.vec3),
    tri: wp.array(dtype=wp.int32),
    thickness: wp.array(dtype=float),
    inv_mass_scale: wp.array(dtype=float),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    count: wp.array(dtype=float),
    h2: float,
    pair_tri: wp.array(dtype=wp.int32),
    pair_bary: wp.array(dtype=wp.vec3),
    pair_n: wp.array(dtype=wp.vec3),
    pair_cap: wp.array(dtype=float),
    pair_lam: wp.array(dtype=float),
    col_x: wp.array(dtype=wp.vec3),
    col_tri: wp.array(dtype=wp.int32),
    col_face: wp.array(dtype=wp.int32),
    col_bary: wp.array(dtype=wp.vec3),
    col_n: wp.array(dtype=wp.vec3),
    col_rest: wp.array(dtype=float),
    col_cap: wp.array(dtype=float),
    col_lam: wp.array(dtype=float),
    any_bond: wp.array(dtype=wp.int32),
    has_prev: int,
    d_prev: wp.array(dtype=wp.vec3),
    d_clear: wp.array(dtype=wp.vec3),
    s_out: wp.array(dtype=wp.vec3),
    dx: wp.array(dtype=wp.vec3),
):
    """One projected Jacobi pass of eq. A4 over the bonds of vertex i (corrections into dx,
    which is zero on entry); nothing to do when there is no bond at all (any_bond[0] == 0).

    has_prev = 1: the positions of this pass are s + d_prev (the corrections of the previous
    pass, applied here on the fly instead of by a launch of their own): node i also writes its
    own s_out[i] = s[i] + d_prev[i] (s_out is another buffer than s) and clears d_clear[i] (the
    corrections of the pass before, read by no one any more); see WetAdhesion._passes."""
    i = wp.tid()
    if any_bond[0] == 0:
        return
    if has_prev != 0:
        s_out[i] = s[i] + d_prev[i]
        d_clear[i] = wp.vec3(0.0)
    mi = inv_mass(i, inv_mass_scale, m_solid, m_liquid)
    f = pair_tri[i]
    if f >= 0:
        ia = tri[3 * f]
        ib = tri[3 * f + 1]
        ic = tri[3 * f + 2]
        w = pair_bary[i]
        n = pair_n[i]
        ma = inv_mass(ia, inv_mass_scale, m_solid, m_liquid)
        mb = inv_mass(ib, inv_mass_scale, m_solid, m_liquid)
        mc = inv_mass(ic, inv_mass_scale, m_solid, m_liquid)
        W = h2 * (count[i] * mi + w[0] * w[0] * count[ia] * ma + w[1] * w[1] * count[ib] * mb
                  + w[2] * w[2] * count[ic] * mc)
        if W > 0.0:
            g = wp.dot(n, bond_pos(s, d_prev, has_prev, i) - (w[0] * bond_pos(s, d_prev, has_prev, ia) + w[1] * bond_pos(
                s, d_prev, has_prev, ib) + w[2] * bond_pos(s, d_prev, has_prev, ic))) - thickness[i] * (1.0 - GAP_SLACK)
            lam = pair_lam[i]
            lam_new = wp.clamp(lam + g / W, 0.0, pair_cap[i])
            dl = (lam_new - lam) * h2
            pair_lam[i] = lam_new
            wp.atomic_sub(dx, i, n * (dl * mi))
            wp.atomic_add(dx, ia, n * (dl * w[0] * ma))
            wp.atomic_add(dx, ib, n * (dl * w[1] * mb))
            wp.atomic_add(dx, ic, n * (dl * w[2] * mc))
    c = col_face[i]
    if c >= 0 and mi > 0.0:
        w = col_bary[i]
        q = w[0] * col_x[col_tri[3 * c]] + w[1] * col_x[col_tri[3 * c + 1]] + w[2] * col_x[col_tri[3 * c + 2]]
        n = col_n[i]
        g = wp.dot(n, bond_pos(s, d_prev, has_prev, i) - q) - col_rest[i] * (1.0 - GAP_SLACK)
        lam = col_lam[i]
        lam_new = wp.clamp(lam + g / (h2 * count[i] * mi), 0.0, col_cap[i])
        col_lam[i] = lam_new
        wp.atomic_sub(dx, i, n * ((lam_new - lam) * h2 * mi))


@wp.kernel
def bond_finish(src: wp.array(dtype=wp.vec3), d_last: wp.array(dtype=wp.vec3), d_other: wp.array(dtype=wp.vec3),
                any_bond: wp.array(dtype=wp.int32), set_iterates: int, x: wp.array(dtype=wp.vec3),
                xk: wp.array(dtype=wp.vec3), xkm1: wp.array(dtype=wp.vec3)):
    """After the last bond pass: x = src + d_last (its corrections), d_last and d_other
    cleared (zero for the next substep); set_iterates = 1 (the passes on the inertial
    targets): also xk = xkm1 = x, so the PD iterations start from the bonded targets. Nothing
    when there is no bond (then the corrections are zero and xk = xkm1 = s already)."""
    i = wp.tid()
    if any_bond[0] == 0:
        return
    xi = src[i] + d_last[i]
    x[i] = xi
    d_last[i] = wp.vec3(0.0)
    d_other[i] = wp.vec3(0.0)
    if set_iterates != 0:
        xk[i] = xi
        xkm1[i] = xi


@wp.kernel
def bond_forces(
    tri: wp.array(dtype=wp.int32),
    pair_tri: wp.array(dtype=wp.int32),
    pair_bary: wp.array(dtype=wp.vec3),
    pair_n: wp.array(dtype=wp.vec3),
    pair_lam: wp.array(dtype=float),
    col_face: wp.array(dtype=wp.int32),
    col_n: wp.array(dtype=wp.vec3),
    col_lam: wp.array(dtype=float),
    any_bond: wp.array(dtype=wp.int32),
    force: wp.array(dtype=wp.vec3),
):
    """Sum of the bond forces on every node [N] (eq. A5); nothing without bonds."""
    i = wp.tid()
    if any_bond[0] == 0:
        return
    f = pair_tri[i]
    if f >= 0:
        w = pair_bary[i]
        fv = pair_n[i] * pair_lam[i]
        wp.atomic_sub(force, i, fv)
        wp.atomic_add(force, tri[3 * f], fv * w[0])
        wp.atomic_add(force, tri[3 * f + 1], fv * w[1])
        wp.atomic_add(force, tri[3 * f + 2], fv * w[2])
    if col_face[i] >= 0:
        wp.atomic_sub(force, i, col_n[i] * col_lam[i])


@wp.kernel
def bond_outputs(force: wp.array(dtype=wp.vec3), m_solid: wp.array(dtype=float), m_liquid: wp.array(dtype=float),
                 h2: float, any_bond: wp.array(dtype=wp.int32), count: wp.array(dtype=float),
                 load: wp.array(dtype=float), out: wp.array(dtype=float), push: wp.array(dtype=float),
                 bonds_last: wp.array(dtype=wp.int32)):
    """contact_adhesion = |force| (eq. A5) and the friction load h^2 F_adh / m (eq. A7); force,
    count and load cleared for the next substep; bonds_last[0] = 1. Nothing without bonds
    (find_bonds wrote the outputs of a substep without bonds)."""
    i = wp.tid()
    if any_bond[0] == 0:
        return
    if i == 0:
        bonds_last[0] = 1
    out[i] = wp.length(force[i])
    force[i] = wp.vec3(0.0)
    push[i] = h2 * load[i] / wp.max(m_solid[i] + m_liquid[i], 1.0e-12)
    count[i] = 0.0
    load[i] = 0.0


class WetAdhesion:
    """Preallocated bond buffers and the per-substep passes of wet cohesion for a ClothSolver."""

    def __init__(self, cs, scene, device):
        p = scene.adhesion
        self.cs = cs
        self.params = p
        self.device = d = device
        N = cs.node_count
        col = cs.collisions
        if p.release_distance < p.contact_distance:
            raise ValueError("adhesion.release_distance must be >= adhesion.contact_distance")
        self.cloth_cloth = bool(p.cloth_cloth and col is not None and col.self_collision and cs.tri_count)
        """Cloth-cloth adhesion is active (needs self-collision, which keeps the layers apart)."""
        self.colliders = col.colliders if (p.cloth_collider and col is not None) else None
        """The ColliderSet the cloth adheres to (None: no collider adhesion)."""
        tri = cs.tri_indices.numpy().reshape(-1, 3)
        area = np.zeros(N, np.float64)
        for k in range(3):
            np.add.at(area, tri[:, k], cs.tri_rest_area.astype(np.float64) / 3.0)
        self.half_area = wp.array((0.5 * area).astype(np.float32), dtype=float, device=d)
        """Half the lumped rest area of each node, the A of eq. A3 [m^2], shape [N], float32."""
        self.count = wp.zeros(N, dtype=float, device=d)
        """Bonds each node takes part in (mass splitting of eq. A4) [count], shape [N], float32."""
        self.load = wp.zeros(N, dtype=float, device=d)
        """Adhesive load F_adh of eq. A7 (sum of the bond caps on the node) [N], shape [N], float32."""
        self.d_bufs = tuple(wp.zeros(N, dtype=wp.vec3, device=d) for _ in range(3))
        """Scratch: bond corrections of three consecutive passes [m], 3 x shape [N], vec3 (zero
        between substeps)."""
        self.s_tmp = wp.zeros(N, dtype=wp.vec3, device=d)
        """Scratch: second position buffer of the bond passes [m], shape [N], vec3."""
        self.force = wp.zeros(N, dtype=wp.vec3, device=d)
        """Scratch: bond force sum per node [N], shape [N], vec3."""
        self.pair_tri = wp.full(N, -1, dtype=wp.int32, device=d)
        """Cloth triangle each vertex is bonded to (-1 = none), shape [N], int32."""
        self.pair_bary = wp.zeros(N, dtype=wp.vec3, device=d)
        """Barycentric weights of the closest point on pair_tri [-], shape [N], vec3."""
        self.pair_n = wp.zeros(N, dtype=wp.vec3, device=d)
        """Unit bond normal, from the triangle towards the vertex [-], shape [N], vec3."""
        self.pair_cap = wp.zeros(N, dtype=float, device=d)
        """Force limit F_max of the bond (eq. A3) [N], shape [N], float32."""
        self.pair_lam = wp.zeros(N, dtype=float, device=d)
        """Bond force lambda of this substep [N], shape [N], float32."""
        self.active_cloth = wp.zeros(N, dtype=wp.int32, device=d)
        """1 where the vertex was bonded to cloth in the last substep (release hysteresis), int32[N]."""
        self.col_face = wp.full(N, -1, dtype=wp.int32, device=d)
        """Collider triangle each vertex is bonded to (-1 = none), shape [N], int32."""
        self.col_bary = wp.zeros(N, dtype=wp.vec3, device=d)
        """wp.Mesh barycentrics (u, v, 1 - u - v) of the collider point [-], shape [N], vec3."""
        self.col_n = wp.zeros(N, dtype=wp.vec3, device=d)
        """Unit normal from the collider point towards the vertex [-], shape [N], vec3."""
        self.col_rest = wp.zeros(N, dtype=float, device=d)
        """Distance kept by collisions, cloth + collider thickness [m], shape [N], float32."""
        self.col_cap = wp.zeros(N, dtype=float, device=d)
        """Force limit F_max of the collider bond (eq. A3) [N], shape [N], float32."""
        self.col_lam = wp.zeros(N, dtype=float, device=d)
        """Collider bond force of this substep [N], shape [N], float32."""
        self.active_collider = wp.zeros(N, dtype=wp.int32, device=d)
        """1 where the vertex was bonded to a collider in the last substep, int32[N]."""
        # wet friction (eq. A6) writes the collision stage's per-node friction
        self.wet_friction = p.friction_wet is not None or p.friction_dry is not None
        if self.wet_friction:
            mu_dry = cs.node_friction if p.friction_dry is None else np.full(N, p.friction_dry, np.float32)
            self.mu_dry = wp.array(mu_dry.astype(np.float32), dtype=float, device=d)
            """Dry friction coefficient per node [-], shape [N], float32."""
            self.mu_wet = float(p.friction_wet) if p.friction_wet is not None else None
        self.any_bond = wp.zeros(1, dtype=wp.int32, device=d)
        """1 when this substep has at least one bond, else 0 (then the passes of eq. A4 are
        skipped on the device: device_loops.run_if) [-], shape [1], int32."""
        if self.cloth_cloth:
            self.tri_lower = wp.zeros(cs.tri_count, dtype=wp.vec3, device=d)
            self.tri_upper = wp.zeros(cs.tri_count, dtype=wp.vec3, device=d)
            self.pad = 0.0
            """Box growth of the pair search's triangle boxes [m]: none. The query of a vertex
            grows its own box by its reach (thickness + contact or release distance), which
            finds every triangle within that reach; growing the triangle boxes by the largest
            reach as well (before issue 7) doubled it and, in a flat sheet, quadrupled the
            candidates that could only be rejected."""
            self._boxes()
            self.tri_bvh = wp.Bvh(self.tri_lower, self.tri_upper)
        if self.colliders is not None:
            self.col_pad = float(self.colliders.tri_thickness.numpy().max()) if self.colliders.triangle_count else 0.0
        self.bonds_last = wp.zeros(1, dtype=wp.int32, device=d)
        """1 when the last substep had a bond (its passes ran), else 0 [-], shape [1], int32."""
        self._dummy_v = wp.zeros(1, dtype=wp.vec3, device=d)
        self._dummy_i = wp.zeros(3, dtype=wp.int32, device=d)

    def _boxes(self):
        cs = self.cs
        wp.launch(adhesion_boxes, dim=cs.tri_count, device=self.device,
                  inputs=[cs.x, cs.tri_indices, self.pad], outputs=[self.tri_lower, self.tri_upper, self.any_bond])

    def _col_arrays(self):
        if self.colliders is not None:
            return self.colliders.vertices, self.colliders.triangles
        return self._dummy_v, self._dummy_i

    # ----------------------------------------------------------------------------------
    def prepare(self):
        """Start of a substep (positions cs.x, saturation cs.node_saturation, colliders at the
        end of the substep): wet friction (eq. A6) and the bonds (eqs. A1-A3), in one launch
        after the pair-search boxes (find_bonds)."""
        cs, p, d = self.cs, self.params, self.device
        N = cs.node_count
        if self.cloth_cloth:
            self._boxes()  # (also clears any_bond)
            self.tri_bvh.refit()
        else:
            wp.launch(clear_flag, dim=1, device=d, outputs=[self.any_bond])
        mode = 0
        if self.wet_friction:
            mode = 1 if self.mu_wet is None else 2
        c = self.colliders
        cx, ct = self._col_arrays()
        wp.launch(find_bonds, dim=N, device=d, block_dim=cs.node_block_dim,
                  inputs=[cs.x, cs.tri_indices, cs.collisions.thickness, cs.node_saturation, self.half_area,
                          float(p.contact_distance), float(p.release_distance), float(p.normal_cosine),
                          float(p.max_pressure), float(p.saturation_threshold),
                          mode, self.mu_dry if self.wet_friction else self.half_area,
                          float(self.mu_wet) if (self.wet_friction and self.mu_wet is not None) else 0.0,
                          int(self.cloth_cloth), self.tri_bvh.id if self.cloth_cloth else wp.uint64(0),
                          self.active_cloth, self.pair_tri, self.pair_bary, self.pair_n, self.pair_cap, self.pair_lam,
                          int(c is not None), c.mesh.id if c is not None else wp.uint64(0), cx, ct,
                          c.tri_thickness if c is not None else self.half_area, self.col_pad if c is not None else 0.0,
                          self.active_collider, self.col_face, self.col_bary, self.col_n, self.col_rest,
                          self.col_cap, self.col_lam],
                  outputs=[cs.collisions.friction, self.count, self.load, self.any_bond, cs.contact_adhesion,
                           cs.collisions.adhesion_push, self.bonds_last])

    def _passes(self, x, h2: float, pd=None, outputs: bool = False):
        """ITERATIONS projected Jacobi passes of eq. A4 on x [m] (in place) in ITERATIONS + 1
        launches: pass k applies the corrections of pass k - 1 on the fly (solve_bonds,
        has_prev), the positions alternating between x and `s_tmp` and the corrections
        rotating over three buffers (pass k reads d[k-1], adds into d[k], clears d[k+1]), and
        bond_finish applies the last one. pd given: the result also becomes pd.xk = pd.xkm1
        (the bonded targets); outputs: then the bond forces, contact_adhesion and the friction
        load (eqs. A5, A7)."""
        cs, d = self.cs, self.device
        N = cs.node_count
        cx, ct = self._col_arrays()
        D = self.d_bufs
        src = x
        for k in range(ITERATIONS):
            dst = x if k == 0 else (self.s_tmp if k % 2 else x)
            wp.launch(solve_bonds, dim=N, device=d, block_dim=cs.node_block_dim,
                      inputs=[src, cs.tri_indices, cs.collisions.thickness, cs.node_inv_mass_scale,
                              cs.node_solid_mass, cs.node_liquid_mass, self.count, h2,
                              self.pair_tri, self.pair_bary, self.pair_n, self.pair_cap, self.pair_lam,
                              cx, ct, self.col_face, self.col_bary, self.col_n, self.col_rest, self.col_cap,
                              self.col_lam, self.any_bond, int(k > 0), D[(k - 1) % 3], D[(k + 1) % 3],
                              dst if k > 0 else self.s_tmp],
                      outputs=[D[k % 3]])
            src = dst
        K = ITERATIONS
        wp.launch(bond_finish, dim=N, device=d,
                  inputs=[src, D[(K - 1) % 3], D[(K + 1) % 3], self.any_bond, int(pd is not None), x,
                          pd.xk if pd is not None else x, pd.xkm1 if pd is not None else x])
        if outputs:
            wp.launch(bond_forces, dim=N, device=d,
                      inputs=[cs.tri_indices, self.pair_tri, self.pair_bary, self.pair_n, self.pair_lam,
                              self.col_face, self.col_n, self.col_lam, self.any_bond], outputs=[self.force])
            wp.launch(bond_outputs, dim=N, device=d,
                      inputs=[self.force, cs.node_solid_mass, cs.node_liquid_mass, h2, self.any_bond],
                      outputs=[self.count, self.load, cs.contact_adhesion, cs.collisions.adhesion_push,
                               self.bonds_last])

    def apply(self, pd, h: float):
        """Eq. A4 on the PD's inertial targets pd.s (called by JacobiPD.solve between the
        prediction and the iterations), which then also start the iterations (xk = xkm1 = s)."""
        run_if(self.any_bond, self._passes, x=pd.s, h2=float(h) * float(h), pd=pd)

    def correct(self, x, h: float):
        """After the PD iterations, before strain limiting and collisions: eq. A4 again on the
        PD result x [m] (in place), continuing the bond forces of `apply` within the same limit
        F_max (the bonds also hold against the elastic forces); then contact_adhesion (eq. A5)
        and the friction load of eq. A7. All of it only when a bond exists (find_bonds wrote the
        outputs of a substep without bonds)."""
        run_if(self.any_bond, self._passes, x=x, h2=float(h) * float(h), outputs=True)

    # ----------------------------------------------------------------------------------
    def stats(self) -> dict:
        """Host counts of the current bonds (reads the device)."""
        return {"cloth_bonds": int((self.pair_tri.numpy() >= 0).sum()),
                "collider_bonds": int((self.col_face.numpy() >= 0).sum())}

    def state_dict(self) -> dict:
        return {"active_cloth": self.active_cloth.numpy().copy(), "active_collider": self.active_collider.numpy().copy()}

    def load_state_dict(self, d: dict):
        for k in ("active_cloth", "active_collider"):
            if k in d:
                getattr(self, k).assign(np.asarray(d[k], np.int32))
