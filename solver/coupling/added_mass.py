"""Added-mass stabilisation of the two-way liquid-cloth coupling (wick's compound-node scheme).

Why: the coupling is partitioned. DFSPH solves the liquid with the cloth's pore particles as a
boundary that moves with the cloth's velocity at the start of the substep, and the reaction
force F on the pore particles goes to the cloth nodes. When the cloth is much lighter than the
liquid it stops (a 54 g hammock under a 2 kg ball of water), F accelerates the cloth nodes far
beyond the liquid's own speed: the classic added-mass instability of partitioned
fluid-structure coupling (Causin, Gerbeau & Nobile 2005, "Added-mass effect in the design of
partitioned algorithms for fluid-structure problems"; Foerster, Wall & Ramm 2007). More
substeps do not help: the ratio of liquid to cloth mass, not the step, drives it.

What wick does (the Robin / added-mass idea of these papers, written for particles):

1. `attach_liquid` (after liquid.step): each liquid particle i near the cloth is *attached* to
   the pore particles p in its support with weights

       c_ip = phi_i V_p W(x_i - x_p, h_ip) / S_i ,   S_i = sum_p V_p W(x_i - x_p, h_ip),
       phi_i = min(1, S_i / S_ref)                                               (A1)

   (S_ref = S at `depth` x r0 from a flat pore lattice, so the liquid within `depth` r0 of the
   cloth is fully attached and the attachment fades to zero at the edge of the support;
   sum_p c_ip = phi_i <= 1, no liquid mass is counted twice). The attached mass of a pore
   particle and of a node (barycentric weights w_pk, as the forces) is

       m_a,p = sum_i c_ip m_i ,    m_a,k = sum_p w_pk m_a,p .                    (A2)

   (A4, `node_coupling`) DFSPH stops the liquid against the cloth as against a wall, so
   one substep's impulse f_k dt on a node can carry the momentum of more liquid than the kernel
   layer: m_a,k is raised to |f_k dt| / v_ref - m_k (v_ref = the fastest attached particle
   before the step + |g| dt), and the share of (A3) is scaled by the same ratio.

2. The cloth solve (pd_wang2015.py) uses the inertia M'_k = m_k I + m_a,k n_k n_k^T of the
   compound "node + attached liquid" (n_k the node's area-weighted normal: a sheet pushing
   liquid along its normal must move it, a sheet sliding in its own plane displaces none),
   while every force keeps its true value (gravity m_k g, the liquid's F, the constraints):
   statics and the wet weight are unchanged, only the response is that of the heavier
   compound.

3. `share_motion` (after cloth.step): the attached liquid takes the same normal velocity
   change as the cloth it is attached to (and the matching displacement),

       dv_i = sum_p c_ip sum_k w_pk n_k n_k.(v_k^{n+1} - v_k^n),  v_i += dv_i,  x_i += dt dv_i  (A3)

   so what the compound gained along the normals is shared by mass: sum_i m_i dv_i =
   sum_k m_a,k n_k n_k.dv_k exactly (A1-A2 use the same c_ip), i.e. the total momentum of
   liquid + cloth is conserved, and the liquid in contact moves with the cloth instead of the
   cloth being kicked away from it. The cloth solve itself conserves the compound
   momentum of a cloth without pins exactly (a fixed number of Jacobi iterations alone does
   not; pd_wang2015.py projects the result).

4. (A5, `pore_attached_mass_approach_laned`, `node_predicted_force`; only with
   CouplingParams.concurrent_cloth, where the cloth steps beside the liquid and so cannot
   wait for the liquid's forces F^n of its own substep) the cloth takes

       f_k = F_k^{n-1} - Fhat_k^{n-1} + Fhat_k^n ,   Fhat_k = sum_p w_pk P_p / dt,
       P_p = V_p sum_i att_i W_ip m_i min(0, (v_i - v_p).d_ip) d_ip ,

   d_ip the unit vector from pore p to particle i: the momentum per substep that the attached
   liquid brings toward the cloth, which DFSPH will stop against the pores in this substep.
   The predictions telescope, so over a shot the cloth receives exactly the liquid's forces
   (one substep late); at an impact it yields in the substep of contact, as in the serial
   order. Without it the cloth yielded one substep late and the splash was faster (3.4x the
   impact speed against 2.8x serial in tests/test_coupling_impact.py; with it 2.5x).

5. (A6, `node_yield`, `pore_pressure_yield`; CouplingParams.compliant_pores, the default;
   serial order only) without it DFSPH meets the pores as a wall that holds still for the whole
   substep: a landing block is stopped against a cloth that is about to move, and (A3-A4) must
   hand the stopped momentum back (a heavy flat impact kicks the cloth, docs/wet_cloth.md
   "Limits"). With it the pores yield inside the pressure iterations: after every pressure
   increment of both solves (the liquid's `boundary_response` hook), each node takes the
   velocity change of its compound (the inertia M'_k of 2., with m_a,k of the last (A2))

       dv_k = M'_k^-1 F_k dt,   F_k = sum_p w_pk F_p   (the reactions summed so far in the step),

   and its pores move at v_p = sum_k w_pk (v_k^n + dv_k) in the next iteration's density
   rate (BK17 eq. 13's boundary term). The liquid is stopped by a cloth that gives way as it
   will in cloth.step, which still receives the whole F (so (A2-A4) keep the momentum exact).
   CCD pass 1 is unchanged: a particle it stops takes the cloth's velocity at the start of
   the substep and hands its relative momentum to the compound, which it is then attached to,
   so (A3) gives it the cloth's velocity change (a perfectly inelastic hit). (Taking its
   velocity relative to v_k^n + dv_k instead would give it the yield twice; measured at
   fig1_full's impact on the CPU: cloth 12.1 against 12.7 m/s, liquid 15.6 against 13.6 m/s,
   61 against 17 particles above 5 m/s after frame 11.) m_a,k regularises the Jacobi
   iteration: with the node's mass alone (3e-5 kg in fig1_full) the first increment, computed
   by every particle of the layer as if the wall were rigid, would throw it at many times the
   liquid's speed. A pinned node does not yield. The inertia M'_k (m_k, m_a,k, tau) is made once
   per substep, after (A2), from the masses of that substep's cloth step (`node_yield_inertia`):
   the next liquid step's yields read nothing the concurrent diffusion writes beside it.

"""

from __future__ import annotations

import numpy as np
import warp as wp
from ..build_options import module_options

from ..lanes import lane_sum_float, lane_sum_vec3
from ..neighbors import COOP_LANES, GridView, grid_cell, grid_hash, grid_near, neighbor_cell, same_cell
from ..slots import slot, slots_max
from ..sph.dfsph_bender2017 import fixed_boundary_force
from ..sph.kernels import SUPPORT_PER_RADIUS, cubic_w, cubic_w_np

wp.set_module_options(module_options("coupling"))  # forward-only kernels; fast math per WICK_FAST_MATH
# forward-only kernels (compile time); the 27-cell grid walks (`for nb in range(27)`) stay
# rolled (Warp unrolls constant trip counts up to 16 only). Unrolled (max_unroll 27) they were
# slower on an H100 (fig1_full, same card, same run): coupling_attach 4.98 -> 8.20 and
# porous_absorb 5.01 -> 5.72 ms per frame (docs/performance.md, fifth session)

LAUNCH_BLOCK_DIMS = (COOP_LANES,)
"""Block sizes other than Warp's 256 that kernels of this module are launched with: the
*_coop kernels (neighbors.launch_walk); `wick bench --precompile-cuda` builds these variants
too."""

SHARE_GUARD = 2.0
"""Last-resort guard of (A3): an attached particle's velocity change in one substep is at most
SHARE_GUARD x v_ref (v_ref of A4) [-]."""

__all__ = ["attach_liquid", "pore_attached_mass", "node_coupling", "pore_attached_mass_approach_laned",
           "node_predicted_force", "node_pore_entry", "YieldView", "node_yield", "node_yield_inertia", "pore_pressure_yield", "pore_pressure_yield_gated", "pore_velocity_change",
           "share_motion", "SHARE_GUARD", "reference_attachment"]


def reference_attachment(r0: float, h_pore: float, depth: float, gamma: float) -> float:
    """S_ref of (A1): sum_p V_p W at normal distance depth x r0 from an infinite flat square
    pore lattice of spacing 2 r0 whose Akinci volumes are V = gamma / sum_k W(x_p - x_k) [-]."""
    s = 2.0 * r0
    n = int(np.ceil(h_pore / s)) + 1
    g = np.arange(-n, n + 1) * s
    X, Z = np.meshgrid(g, g, indexing="ij")
    rr = np.sqrt(X ** 2 + Z ** 2).ravel()
    vol = gamma / float(cubic_w_np(rr, h_pore).sum())
    d = np.sqrt(rr ** 2 + (depth * r0) ** 2)
    h_pair = 0.5 * (h_pore + SUPPORT_PER_RADIUS * r0)
    return float(vol * cubic_w_np(d, h_pair).sum())


@wp.func
def _attach_cell(xi: wp.vec3, hip: float, cc: wp.vec3i, pore_grid: GridView, pore_x: wp.array(dtype=wp.vec3),
                 pore_volume: wp.array(dtype=wp.float32), s: float):
    """(A1) of one grid cell: s + sum_p V_p W(x_i - x_p, h_ip) over the pore particles of cell cc."""
    b = grid_hash(cc, pore_grid.mask)
    for q in range(pore_grid.cell_start[b], pore_grid.cell_end[b]):
        p = pore_grid.sorted_index[q]
        xp = pore_x[p]
        if not same_cell(xp, cc, pore_grid.inv_cell_size):
            continue
        s += pore_volume[p] * cubic_w(wp.length(xi - xp), hip)
    return s


@wp.func
def _attach_finish(i: int, s: float, s_ref: float, v_before: wp.array(dtype=wp.vec3), att: wp.array(dtype=wp.float32),
                   v_attached_max: wp.array(dtype=wp.float32)):
    if s > 1.0e-12:
        att[i] = wp.min(1.0, s / s_ref) / s
        wp.atomic_max(v_attached_max, slot(i), wp.length(v_before[i]))  # SLOTS words (solver/slots.py)


@wp.kernel
def attach_liquid(
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_radius: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    pore_grid: GridView,
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    h_pore: float,
    s_ref: float,
    v_before: wp.array(dtype=wp.vec3),
    att: wp.array(dtype=wp.float32),
    v_attached_max: wp.array(dtype=wp.float32),
):
    """(A1), per liquid particle (a gather over the pore grid, no atomics but one max):
    att_i = phi_i / S_i, so c_ip = att_i V_p W_ip; the largest speed of an attached particle
    before the liquid step goes to v_attached_max (SLOTS words). (A2) is `pore_attached_mass`.
    `attach_liquid_coop` is the same with the 27 cells shared by a block of lanes."""
    i = wp.tid()
    if i >= liq_count[0]:
        return
    att[i] = 0.0
    if remove_flag[i] != 0:
        return
    xi = liq_x[i]
    hip = 0.5 * (SUPPORT_PER_RADIUS * liq_radius[i] + h_pore)
    c = grid_cell(xi, pore_grid.inv_cell_size)
    s = float(0.0)
    if grid_near(pore_grid, c):  # (far from every pore: the 27 cells are empty, s stays 0)
        for nb in range(27):
            s = _attach_cell(xi, hip, neighbor_cell(c, nb), pore_grid, pore_x, pore_volume, s)
    _attach_finish(i, s, s_ref, v_before, att, v_attached_max)


@wp.kernel
def attach_liquid_coop(
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_radius: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    pore_grid: GridView,
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    h_pore: float,
    s_ref: float,
    v_before: wp.array(dtype=wp.vec3),
    att: wp.array(dtype=wp.float32),
    v_attached_max: wp.array(dtype=wp.float32),
    n_listed: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    blocks: int,
):
    """`attach_liquid` with one block of lanes per particle (neighbors.launch_listed_walk), over
    the particles near a pore only (neighbors.list_near; att is zeroed before, which is what
    attach_liquid gives every other particle): block b takes the listed particles b, b +
    blocks, ...; lane l walks cells l, l + B, ... of the 27 (B = block_dim: 32 on the GPU, 1 on
    the CPU, where the sum is the same as attach_liquid's bit for bit), then the block sums the
    lanes' partial sums (wp.tile_sum, a fixed order). The branches depend on the particle only,
    so the lanes of a block stay together."""
    b, lane = wp.tid()
    for k in range(b, n_listed[0], blocks):
        i = listed[k]
        if remove_flag[i] == 0:
            xi = liq_x[i]
            hip = 0.5 * (SUPPORT_PER_RADIUS * liq_radius[i] + h_pore)
            c = grid_cell(xi, pore_grid.inv_cell_size)
            s = float(0.0)
            for nb in range(lane, 27, wp.block_dim()):
                s = _attach_cell(xi, hip, neighbor_cell(c, nb), pore_grid, pore_x, pore_volume, s)
            total = wp.tile_sum(wp.tile(s))
            if lane == 0:
                _attach_finish(i, total[0], s_ref, v_before, att, v_attached_max)


@wp.kernel
def attach_liquid_laned(
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_radius: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    pore_grid: GridView,
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    h_pore: float,
    s_ref: float,
    v_before: wp.array(dtype=wp.vec3),
    att: wp.array(dtype=wp.float32),
    v_attached_max: wp.array(dtype=wp.float32),
    n_listed: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    groups: int,
    lanes: int,
):
    """`attach_liquid_coop` with `lanes` threads of a warp per listed particle
    (CouplingParams.pore_walk_lanes; neighbors.launch_laned_listed_walk): group g of lanes takes
    the listed particles g, g + groups, ... in rounds that every thread runs (the warp
    shuffles need the whole warp), lane l walks cells l, l + lanes, ... (lanes = 1 on the CPU:
    attach_liquid bit for bit)."""
    tid = wp.tid()
    g = tid // lanes
    lane = tid - g * lanes
    n = n_listed[0]
    for r in range((n + groups - 1) // groups):
        k = g + r * groups
        i = int(-1)
        s = float(0.0)
        if k < n:
            i = listed[k]
            if remove_flag[i] == 0:
                xi = liq_x[i]
                hip = 0.5 * (SUPPORT_PER_RADIUS * liq_radius[i] + h_pore)
                c = grid_cell(xi, pore_grid.inv_cell_size)
                for nb in range(lane, 27, lanes):
                    s = _attach_cell(xi, hip, neighbor_cell(c, nb), pore_grid, pore_x, pore_volume, s)
            else:
                i = -1
        s = lane_sum_float(s, lanes)
        if lane == 0 and i >= 0:
            _attach_finish(i, s, s_ref, v_before, att, v_attached_max)


@wp.func
def _attached_mass_cell(xp: wp.vec3, h_pore: float, cc: wp.vec3i, liq_grid: GridView, n_liq: int,
                        liq_x: wp.array(dtype=wp.vec3), liq_mass: wp.array(dtype=wp.float32),
                        liq_radius: wp.array(dtype=wp.float32), att: wp.array(dtype=wp.float32), acc: float):
    """(A2) of one grid cell: acc + sum_i att_i W(x_i - x_p, h_ip) m_i over the particles of cell cc."""
    b = grid_hash(cc, liq_grid.mask)
    for q in range(liq_grid.cell_start[b], liq_grid.cell_end[b]):
        i = liq_grid.sorted_index[q]
        if i >= n_liq:
            continue
        a = att[i]
        if a <= 0.0:
            continue
        xi = liq_x[i]
        if not same_cell(xi, cc, liq_grid.inv_cell_size):
            continue
        hip = 0.5 * (SUPPORT_PER_RADIUS * liq_radius[i] + h_pore)
        acc += a * cubic_w(wp.length(xi - xp), hip) * liq_mass[i]
    return acc


@wp.kernel
def pore_attached_mass(
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    h_pore: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    att: wp.array(dtype=wp.float32),
    pore_added: wp.array(dtype=wp.float32),
):
    """(A2) m_a,p = sum_i c_ip m_i = V_p sum_i att_i m_i W(x_i - x_p, h_ip), per pore particle:
    a gather over the liquid grid (built at the same positions as `attach_liquid` read). It
    replaces a scatter of one atomic add per (particle, pore) pair, which neighbouring
    particles (sorted by cell) issued to the same pores at once. `pore_attached_mass_coop`:
    the same with a block of lanes per pore."""
    p = wp.tid()
    xp = pore_x[p]
    n_liq = liq_count[0]
    acc = float(0.0)
    c = grid_cell(xp, liq_grid.inv_cell_size)
    for nb in range(27):
        acc = _attached_mass_cell(xp, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x, liq_mass, liq_radius,
                                  att, acc)
    pore_added[p] = pore_volume[p] * acc


@wp.kernel
def pore_attached_mass_coop(
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    h_pore: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    att: wp.array(dtype=wp.float32),
    pore_added: wp.array(dtype=wp.float32),
):
    """`pore_attached_mass` with one block of lanes per pore (as attach_liquid_coop)."""
    p, lane = wp.tid()
    xp = pore_x[p]
    n_liq = liq_count[0]
    acc = float(0.0)
    c = grid_cell(xp, liq_grid.inv_cell_size)
    for nb in range(lane, 27, wp.block_dim()):
        acc = _attached_mass_cell(xp, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x, liq_mass, liq_radius,
                                  att, acc)
    total = wp.tile_sum(wp.tile(acc))
    if lane == 0:
        pore_added[p] = pore_volume[p] * total[0]


@wp.kernel
def pore_attached_mass_laned(
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    h_pore: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    att: wp.array(dtype=wp.float32),
    count: int,
    lanes: int,
    pore_added: wp.array(dtype=wp.float32),
):
    """`pore_attached_mass` with `lanes` threads of a warp per pore (CouplingParams.walk_lanes;
    solver/lanes.py; lanes = 1 on the CPU: pore_attached_mass bit for bit)."""
    tid = wp.tid()
    p = tid // lanes
    lane = tid - p * lanes
    acc = float(0.0)
    if p < count:
        xp = pore_x[p]
        n_liq = liq_count[0]
        c = grid_cell(xp, liq_grid.inv_cell_size)
        for nb in range(lane, 27, lanes):
            acc = _attached_mass_cell(xp, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x, liq_mass, liq_radius,
                                      att, acc)
    acc = lane_sum_float(acc, lanes)
    if lane == 0 and p < count:
        pore_added[p] = pore_volume[p] * acc


@wp.func
def _attached_mass_approach_cell(xp: wp.vec3, vp: wp.vec3, h_pore: float, cc: wp.vec3i, liq_grid: GridView,
                                 n_liq: int, liq_x: wp.array(dtype=wp.vec3), liq_v: wp.array(dtype=wp.vec3),
                                 liq_mass: wp.array(dtype=wp.float32), liq_radius: wp.array(dtype=wp.float32),
                                 att: wp.array(dtype=wp.float32), acc: float, mom: wp.vec3):
    """(A2) and (A5) of one grid cell in one pass over its particles: `_attached_mass_cell`'s
    acc (the same bits), and acc + sum_i att_i W(x_i - x_p, h_ip) m_i min(0, u_ip) d_ip,
    d_ip = (x_i - x_p) / |x_i - x_p|, u_ip = (v_i - v_p).d_ip: the attached liquid's momentum
    toward the pore particle."""
    b = grid_hash(cc, liq_grid.mask)
    for q in range(liq_grid.cell_start[b], liq_grid.cell_end[b]):
        i = liq_grid.sorted_index[q]
        if i >= n_liq:
            continue
        a = att[i]
        if a <= 0.0:
            continue
        xi = liq_x[i]
        if not same_cell(xi, cc, liq_grid.inv_cell_size):
            continue
        hip = 0.5 * (SUPPORT_PER_RADIUS * liq_radius[i] + h_pore)
        r = xi - xp
        ln = wp.length(r)
        awm = a * cubic_w(ln, hip) * liq_mass[i]
        acc += awm
        if ln > 1.0e-9:
            dd = r / ln
            u = wp.dot(liq_v[i] - vp, dd)
            if u < 0.0:
                mom += dd * (awm * u)
    return acc, mom


@wp.kernel
def pore_attached_mass_approach_laned(
    pore_x: wp.array(dtype=wp.vec3),
    pore_v: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    h_pore: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_v: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    att: wp.array(dtype=wp.float32),
    count: int,
    lanes: int,
    pore_added: wp.array(dtype=wp.float32),
    pore_momentum: wp.array(dtype=wp.vec3),
):
    """`pore_attached_mass_laned` (A2) and the predictor's momentum (A5) in one walk over the
    liquid grid (the concurrent cloth needs both of the same particles at the same positions):
    pore_added[p] = m_a,p (the bits of pore_attached_mass_laned), pore_momentum[p] = P_p =
    V_p sum_i att_i W_ip m_i min(0, u_ip) d_ip [kg m/s], the momentum the attached liquid brings
    toward the pore (node_predicted_force)."""
    tid = wp.tid()
    p = tid // lanes
    lane = tid - p * lanes
    acc = float(0.0)
    mom = wp.vec3(0.0)
    if p < count:
        xp = pore_x[p]
        vp = pore_v[p]
        n_liq = liq_count[0]
        c = grid_cell(xp, liq_grid.inv_cell_size)
        for nb in range(lane, 27, lanes):
            acc, mom = _attached_mass_approach_cell(xp, vp, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x,
                                                    liq_v, liq_mass, liq_radius, att, acc, mom)
    acc = lane_sum_float(acc, lanes)
    mom = lane_sum_vec3(mom, lanes)
    if lane == 0 and p < count:
        pore_added[p] = pore_volume[p] * acc
        pore_momentum[p] = pore_volume[p] * mom


@wp.func
def node_pore_entry(node_pore: wp.array(dtype=wp.int32), pore_w: wp.array(dtype=wp.vec3), q: int):
    """Entry q of the node -> pore CSR (coupler.node_pore, codes 3 p + j: pore p, its j-th face
    node): (p, w_pk), the pore particle and its barycentric weight on the node."""
    code = node_pore[q]
    p = code // 3
    return p, pore_w[p][code - 3 * p]


@wp.kernel
def node_predicted_force(
    pore_momentum: wp.array(dtype=wp.vec3),
    pore_w: wp.array(dtype=wp.vec3),
    node_pore_start: wp.array(dtype=wp.int32),
    node_pore: wp.array(dtype=wp.int32),
    inv_dt: float,
    f_ext: wp.array(dtype=wp.vec3),
    f_pred: wp.array(dtype=wp.vec3),
):
    """(A5) per node, the concurrent cloth's predictor: the liquid's force of this substep is
    not known yet (the liquid steps beside the cloth), so the cloth takes the liquid's force of
    the last substep F^{n-1}, corrected by a prediction,

        f_k = F_k^{n-1} - Fhat_k^{n-1} + Fhat_k^n,   Fhat_k = sum_p w_pk P_p / dt,

    the momentum per substep that the attached liquid brings toward the cloth (the liquid
    DFSPH stops against the pores in this substep). The predictions telescope: over the shot
    the cloth receives exactly the liquid's forces, one substep late, but at an impact it
    yields in the substep of contact, as in the serial order. f_pred holds Fhat of the last
    substep [N]."""
    k = wp.tid()
    fh = wp.vec3(0.0)
    for q in range(node_pore_start[k], node_pore_start[k + 1]):
        p, w = node_pore_entry(node_pore, pore_w, q)
        fh = fh + w * pore_momentum[p]
    fh = fh * inv_dt
    f_ext[k] = f_ext[k] + fh - f_pred[k]
    f_pred[k] = fh


@wp.kernel
def node_coupling(
    pore_force: wp.array(dtype=wp.vec3),
    pore_added: wp.array(dtype=wp.float32),
    pore_w: wp.array(dtype=wp.vec3),
    node_pore_start: wp.array(dtype=wp.int32),
    node_pore: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    tri: wp.array(dtype=wp.int32),
    node_tri_start: wp.array(dtype=wp.int32),
    node_tri: wp.array(dtype=wp.int32),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    v_attached_max: wp.array(dtype=wp.float32),
    g_dt: float,
    dt: float,
    tau: float,
    f_ext: wp.array(dtype=wp.vec3),
    m_added: wp.array(dtype=float),
    normal: wp.array(dtype=wp.vec3),
    ratio: wp.array(dtype=float),
    v_before: wp.array(dtype=wp.vec3),
):
    """Everything of the coupling that node k gathers from its pore particles and triangles,
    after the walks of (A1-A2), in one launch (gathers in increasing pore / triangle order:
    the sums of the scatters they replace, in the same order, without atomics):

    1. the liquid's reaction on the pore particles, F_k += sum_p w_pk F_p (two-way coupling),
       added to what f_ext[k] already holds (the liquid-cloth CCD's impulses / dt);
    2. (A2) m_a,k = sum_p w_pk m_a,p;
    3. the area-weighted unit normal n_k of the node (the sum of its triangles' twice-area
       normals, normalised; zero stays zero), at the cloth's positions x;
    4. (A4) m_a,k = max(m_a,k, |n_k.F_k| dt / v_ref - m_k), v_ref = the fastest attached
       liquid before the step + |g| dt: DFSPH stops the liquid against the cloth as against a
       wall, so the impulse F_k dt on a node can carry the momentum of more liquid than the
       kernel layer (the pressure of the liquid behind it); the compound is made at least as
       heavy as the liquid whose momentum it received, so the node is never kicked faster than
       the liquid that pushes it. ratio_k = m_a,k(A4) / m_a,k(A2) scales the share of (A3) so
       the momentum stays exact;
    5. the node's velocity before cloth.step, for (A3)."""
    k = wp.tid()
    fk = f_ext[k]
    ma = float(0.0)
    for q in range(node_pore_start[k], node_pore_start[k + 1]):
        p, w = node_pore_entry(node_pore, pore_w, q)
        fk = fk + w * pore_force[p]
        m = pore_added[p]
        if m != 0.0:
            ma = ma + w * m
    f_ext[k] = fk
    nrm = wp.vec3(0.0)
    for q in range(node_tri_start[k], node_tri_start[k + 1]):
        t = node_tri[q] // 3
        a = tri[3 * t]
        b = tri[3 * t + 1]
        c = tri[3 * t + 2]
        nrm = nrm + wp.cross(x[b] - x[a], x[c] - x[a])
    ln = wp.length(nrm)
    if ln > 0.0:
        nrm = nrm / ln
    normal[k] = nrm
    v_before[k] = v[k]
    ratio[k] = 1.0
    if ma > 0.0:
        v_ref = slots_max(v_attached_max, 0) + g_dt
        fn = wp.abs(wp.dot(nrm, fk))
        if tau > 0.0:
            fn = wp.length(fk)
        need = fn * dt / wp.max(v_ref, 1.0e-6) - (m_solid[k] + m_liquid[k])
        if need > ma:
            ratio[k] = need / ma
            ma = need
    m_added[k] = ma


@wp.struct
class YieldView:
    """What (A6) reads: the liquid's boundary reactions summed so far in the step and the
    compounds' inertia."""

    boundary_force: wp.array(dtype=wp.vec3)
    """Liquid reactions on the boundary particles [N], vec3[B] (colliders first, then pores)."""
    boundary_force_fixed: wp.array(dtype=wp.int64)
    """The same in fixed point (dfsph_bender2017.FORCE_FIXED_SCALE per N), int64[3 B], read when
    `fixed` != 0 (deterministic mode)."""
    fixed: int
    offset: int
    """Collider boundary particles before the first pore particle [count]."""
    pore_added: wp.array(dtype=wp.float32)
    """(A2) m_a,p of the last attachment [kg], float32[P]."""
    pore_w: wp.array(dtype=wp.vec3)
    """Barycentric weights w_pk of each pore particle's face nodes [-], vec3[P]."""
    node_pore_start: wp.array(dtype=wp.int32)
    """CSR offsets of each node's pore entries, int32[N + 1]."""
    node_pore: wp.array(dtype=wp.int32)
    """CSR entries 3 p + j (pore p, its j-th face node), int32[3 P]."""
    m_solid: wp.array(dtype=float)
    """Node cloth masses m_k [kg], float32[N]."""
    m_liquid: wp.array(dtype=float)
    """Node absorbed liquid masses [kg], float32[N]."""
    normal: wp.array(dtype=wp.vec3)
    """Node unit normals of the last (A4) gather [-], vec3[N] (read only when tau < 1)."""
    inv_mass_scale: wp.array(dtype=float)
    """1 for a free node, 0 for a pinned one (cloth.node_inv_mass_scale) [-], float32[N]: a
    pinned node follows its pin, not the liquid, so its pores do not yield."""
    tau: float
    dt: float
    inertia: wp.array(dtype=wp.vec2)
    """(m_k + m_a,k, m_k + tau m_a,k) of each node [kg], vec2[N], (0, 0) for a pinned or
    massless node: the compound's normal and tangential inertia, made once per substep by
    `node_yield_inertia` (after the attachment, from the masses the cloth's step will use), so
    the pressure iterations' yields gather only the forces."""


@wp.kernel
def node_yield_inertia(Y: YieldView, inertia: wp.array(dtype=wp.vec2)):
    """(A6) per node, once per substep after (A2): inertia_k = (m_k + m_a,k, m_k + tau m_a,k),
    m_k = m_solid + m_liquid, m_a,k = sum_p w_pk m_a,p over node k's pore particles (in the
    order of its CSR entries); (0, 0) for a pinned node or one without mass (it does not
    yield)."""
    k = wp.tid()
    ma = float(0.0)
    for q in range(Y.node_pore_start[k], Y.node_pore_start[k + 1]):
        p, w = node_pore_entry(Y.node_pore, Y.pore_w, q)
        ma = ma + w * Y.pore_added[p]
    m = float(Y.m_solid[k] + Y.m_liquid[k])
    out = wp.vec2(0.0, 0.0)
    if m > 0.0 and Y.inv_mass_scale[k] > 0.0:
        out = wp.vec2(m + ma, m + Y.tau * ma)
    inertia[k] = out


@wp.func
def node_yield(k: int, Y: YieldView):
    """(A6) dv_k = M'_k^-1 F_k dt, F_k = sum_p w_pk F_p over node k's pore particles,
    M'_k = m_k I + m_a,k (tau I + (1 - tau) n_k n_k^T) (Y.inertia: `node_yield_inertia`); 0 for
    a pinned node [m/s]."""
    f = wp.vec3(0.0)
    for q in range(Y.node_pore_start[k], Y.node_pore_start[k + 1]):
        p, w = node_pore_entry(Y.node_pore, Y.pore_w, q)
        b = Y.offset + p
        fp = wp.vec3(0.0)
        if Y.fixed != 0:
            fp = fixed_boundary_force(Y.boundary_force_fixed, b)
        else:
            fp = Y.boundary_force[b]
        f = f + w * fp
    M = Y.inertia[k]
    dv = wp.vec3(0.0)
    if M[0] > 0.0:
        if Y.tau >= 1.0:
            dv = f * (Y.dt / M[0])
        else:
            n = Y.normal[k]
            fn = wp.dot(n, f)
            dv = n * (fn * Y.dt / M[0]) + (f - n * fn) * (Y.dt / M[1])
    return dv


@wp.func
def pore_yield_velocity(p: int, Y: YieldView, pore_nodes: wp.array(dtype=wp.vec3i), pore_v: wp.array(dtype=wp.vec3)):
    """v_b of pore particle p: v_p + sum_k w_pk dv_k, dv_k = node_yield(k) (pore_pressure_yield)."""
    n = pore_nodes[p]
    w = Y.pore_w[p]
    return pore_v[p] + w[0] * node_yield(n[0], Y) + w[1] * node_yield(n[1], Y) + w[2] * node_yield(n[2], Y)


@wp.kernel
def pore_pressure_yield(
    Y: YieldView,
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_v: wp.array(dtype=wp.vec3),
    boundary_v: wp.array(dtype=wp.vec3),
):
    """(A6) inside the DFSPH pressure iterations (CouplingParams.compliant_pores), one launch
    per pressure increment: each pore particle's boundary velocity for the next iteration,

        v_b = v_p + sum_k w_pk dv_k,   dv_k = node_yield(k)  (the compound's response to the
        reactions summed so far),

    v_p = sum_k w_pk v_k^n of the cloth at the substep's start. Each pore recomputes its three
    nodes' dv (one launch instead of a node pass and a pore pass)."""
    p = wp.tid()
    boundary_v[Y.offset + p] = pore_yield_velocity(p, Y, pore_nodes, pore_v)


@wp.kernel
def pore_pressure_yield_gated(
    Y: YieldView,
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_v: wp.array(dtype=wp.vec3),
    live: wp.array(dtype=wp.int32),
    boundary_v: wp.array(dtype=wp.vec3),
):
    """pore_pressure_yield after a gated pressure iteration (LiquidParams.solve_unroll):
    nothing when live[0] == 0 (the iteration did not run; the velocities it would write are
    those already there, since the reactions have not changed)."""
    if live[0] == 0:
        return
    p = wp.tid()
    boundary_v[Y.offset + p] = pore_yield_velocity(p, Y, pore_nodes, pore_v)


@wp.kernel
def pore_velocity_change(
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_w: wp.array(dtype=wp.vec3),
    v_new: wp.array(dtype=wp.vec3),
    v_old: wp.array(dtype=wp.vec3),
    node_normal: wp.array(dtype=wp.vec3),
    ratio: wp.array(dtype=float),
    tau: float,
    pore_dv: wp.array(dtype=wp.vec3),
):
    """(A3), per pore particle: dv_p = sum_k w_pk ratio_k (tau dv_k + (1 - tau) n_k n_k.dv_k),
    dv_k = v_k^{n+1} - v_k^n, the velocity change its attached liquid takes per unit c_ip
    (computed once per pore instead of once per (particle, pore) pair)."""
    p = wp.tid()
    n = pore_nodes[p]
    w = pore_w[p]
    dvp = wp.vec3(0.0)
    for k in range(3):
        nk = node_normal[n[k]]
        dvk = v_new[n[k]] - v_old[n[k]]
        dvp += (dvk * tau + nk * ((1.0 - tau) * wp.dot(nk, dvk))) * (w[k] * ratio[n[k]])
    pore_dv[p] = dvp


@wp.func
def _share_cell(xi: wp.vec3, hip: float, cc: wp.vec3i, pore_grid: GridView, pore_x: wp.array(dtype=wp.vec3),
                pore_volume: wp.array(dtype=wp.float32), pore_dv: wp.array(dtype=wp.vec3), dv: wp.vec3):
    """(A3) of one grid cell: dv + sum_p V_p W(x_i - x_p, h_ip) dv_p over the pores of cell cc."""
    b = grid_hash(cc, pore_grid.mask)
    for q in range(pore_grid.cell_start[b], pore_grid.cell_end[b]):
        p = pore_grid.sorted_index[q]
        xp = pore_x[p]
        if not same_cell(xp, cc, pore_grid.inv_cell_size):
            continue
        wgt = pore_volume[p] * cubic_w(wp.length(xi - xp), hip)
        if wgt > 0.0:
            dv += wgt * pore_dv[p]
    return dv


@wp.func
def _share_finish(i: int, dv: wp.vec3, a: float, v_attached_max: wp.array(dtype=wp.float32), g_dt: float,
                  dv_factor: float, dt: float, liq_x: wp.array(dtype=wp.vec3), liq_v: wp.array(dtype=wp.vec3),
                  clamped: wp.array(dtype=wp.int32)):
    dv = dv * a
    ldv = wp.length(dv)
    dv_max = dv_factor * (slots_max(v_attached_max, 0) + g_dt)
    if ldv > dv_max:  # last-resort guard (counted): never more than dv_max in one substep
        dv = dv * (dv_max / ldv)
        wp.atomic_add(clamped, 0, 1)
    liq_v[i] = liq_v[i] + dv
    liq_x[i] = liq_x[i] + dv * dt


@wp.kernel
def share_motion(
    liq_count: wp.array(dtype=wp.int32),
    x_att: wp.array(dtype=wp.vec3),
    att: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    pore_grid: GridView,
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_dv: wp.array(dtype=wp.vec3),
    h_pore: float,
    v_attached_max: wp.array(dtype=wp.float32),
    g_dt: float,
    dv_factor: float,
    dt: float,
    liq_x: wp.array(dtype=wp.vec3),
    liq_v: wp.array(dtype=wp.vec3),
    clamped: wp.array(dtype=wp.int32),
):
    """(A3) dv_i = sum_p c_ip dv_p (dv_p of `pore_velocity_change`); v_i += dv_i,
    x_i += dt dv_i; |dv_i| <= dv_factor (v_ref of A4) (a last-resort guard, counted in `clamped`).
    The weights c_ip are those of attach_liquid (same positions x_att, same att_i).
    `share_motion_coop`: the same with a block of lanes per particle."""
    i = wp.tid()
    if i >= liq_count[0]:
        return
    a = att[i]
    if a <= 0.0:
        return
    xi = x_att[i]
    hip = 0.5 * (SUPPORT_PER_RADIUS * liq_radius[i] + h_pore)
    c = grid_cell(xi, pore_grid.inv_cell_size)
    dv = wp.vec3(0.0)
    for nb in range(27):
        dv = _share_cell(xi, hip, neighbor_cell(c, nb), pore_grid, pore_x, pore_volume, pore_dv, dv)
    _share_finish(i, dv, a, v_attached_max, g_dt, dv_factor, dt, liq_x, liq_v, clamped)


@wp.kernel
def share_motion_coop(
    liq_count: wp.array(dtype=wp.int32),
    x_att: wp.array(dtype=wp.vec3),
    att: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    pore_grid: GridView,
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_dv: wp.array(dtype=wp.vec3),
    h_pore: float,
    v_attached_max: wp.array(dtype=wp.float32),
    g_dt: float,
    dv_factor: float,
    dt: float,
    liq_x: wp.array(dtype=wp.vec3),
    liq_v: wp.array(dtype=wp.vec3),
    clamped: wp.array(dtype=wp.int32),
    n_listed: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    blocks: int,
):
    """`share_motion` with one block of lanes per particle, over the list of attach_liquid_coop
    (the same positions x_att and pore grid: a particle off the list is not attached)."""
    b, lane = wp.tid()
    for k in range(b, n_listed[0], blocks):
        i = listed[k]
        a = att[i]
        if a > 0.0:
            xi = x_att[i]
            hip = 0.5 * (SUPPORT_PER_RADIUS * liq_radius[i] + h_pore)
            c = grid_cell(xi, pore_grid.inv_cell_size)
            dv = wp.vec3(0.0)
            for nb in range(lane, 27, wp.block_dim()):
                dv = _share_cell(xi, hip, neighbor_cell(c, nb), pore_grid, pore_x, pore_volume, pore_dv, dv)
            total = wp.tile_sum(wp.tile(dv, preserve_type=True))
            if lane == 0:
                _share_finish(i, total[0], a, v_attached_max, g_dt, dv_factor, dt, liq_x, liq_v, clamped)


@wp.kernel
def share_motion_laned(
    liq_count: wp.array(dtype=wp.int32),
    x_att: wp.array(dtype=wp.vec3),
    att: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    pore_grid: GridView,
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_dv: wp.array(dtype=wp.vec3),
    h_pore: float,
    v_attached_max: wp.array(dtype=wp.float32),
    g_dt: float,
    dv_factor: float,
    dt: float,
    liq_x: wp.array(dtype=wp.vec3),
    liq_v: wp.array(dtype=wp.vec3),
    clamped: wp.array(dtype=wp.int32),
    n_listed: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    groups: int,
    lanes: int,
):
    """`share_motion_coop` with `lanes` threads of a warp per listed particle (as
    attach_liquid_laned)."""
    tid = wp.tid()
    g = tid // lanes
    lane = tid - g * lanes
    n = n_listed[0]
    for r in range((n + groups - 1) // groups):
        k = g + r * groups
        i = int(-1)
        a = float(0.0)
        dv = wp.vec3(0.0)
        if k < n:
            i = listed[k]
            a = att[i]
            if a > 0.0:
                xi = x_att[i]
                hip = 0.5 * (SUPPORT_PER_RADIUS * liq_radius[i] + h_pore)
                c = grid_cell(xi, pore_grid.inv_cell_size)
                for nb in range(lane, 27, lanes):
                    dv = _share_cell(xi, hip, neighbor_cell(c, nb), pore_grid, pore_x, pore_volume, pore_dv, dv)
            else:
                i = -1
        dv = lane_sum_vec3(dv, lanes)
        if lane == 0 and i >= 0:
            _share_finish(i, dv, a, v_attached_max, g_dt, dv_factor, dt, liq_x, liq_v, clamped)
