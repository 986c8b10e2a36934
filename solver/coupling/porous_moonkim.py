"""The porous model of the seed paper (Moon & Kim, "Physics-Based Cloth and Liquid Interaction
using GPU Optimization"), sections 2.3-2.7, eqs 1-9, as Warp kernels.

Readings (see /work/shared/seed/NOTES.md and docs/wet_cloth.md):

* Liquid masses of nodes and pore particles are float64 (exact bookkeeping for the ledger);
  liquid particle masses are the liquid's float32, and every change of a particle's mass is
  measured as float64(m_old) - float64(m_new) so what leaves a particle is exactly what the
  nodes receive.
* Pore-particle weights are used in float64 with w2 = 1 - w0 - w1, so eq 5 conserves mass.
* The seed's rate equations (§2.5 "eq 4", eq 8) are not dimensionally closed. wick reads
  them as SPH exchanges with the dimensionless kernel weight h_ij^2 V_j lap W_ij
  (lap W = Mueller 2003 viscosity-kernel Laplacian, >= 0, NOTES decision), so k^a and k^d
  are rates [1/s] in [0, 1] and the absorption/diffusion time scales do not depend on the
  particle size:
    absorption (2.5):  dm_i = dt sum_j k^a a_ij |v_jf| h_ij^2 V_j lapW_ij m_j,cap
    diffusion (8-9):   dm_{a<-b} = dt k^d h^2 (V_a + V_b)/2 lapW_ab (s_b - s_a + eta^d cos th_ab) m_donor
  with m_j,cap = (1 - Phi_j) V_j rho0 (the pore's term of eq 1).
"""

from __future__ import annotations

import warp as wp
from ..build_options import module_options


from ..lanes import lane_sum_f64, lane_sum_vec3
from ..neighbors import COOP_LANES, GridView, grid_cell, grid_hash, grid_near, neighbor_cell, same_cell
from ..sph.kernels import cubic_grad_w, viscosity_laplacian

wp.set_module_options(module_options("coupling"))  # forward-only kernels; fast math per WICK_FAST_MATH
# forward-only kernels (compile time); the 27-cell grid walks (`for nb in range(27)`) stay
# rolled (Warp unrolls constant trip counts up to 16 only). Unrolled (max_unroll 27) they were
# slower on an H100 (fig1_full, same card, same run): coupling_attach 4.98 -> 8.20 and
# porous_absorb 5.01 -> 5.72 ms per frame (docs/performance.md, fifth session)

LAUNCH_BLOCK_DIMS = (COOP_LANES,)
"""Block sizes other than Warp's 256 that kernels of this module are launched with: the
*_coop kernels (neighbors.launch_walk); `wick bench --precompile-cuda` builds these variants
too."""

SUPPORT = wp.constant(4.0)
"""Support radius per particle radius h = 4 r [-] (same as solver.sph.kernels)."""


# --------------------------------------------------------------------------------------
# 2.3 Porosity (eqs 1-3)
# --------------------------------------------------------------------------------------
@wp.kernel
def node_saturation(
    node_mass: wp.array(dtype=wp.float64),
    node_max_mass: wp.array(dtype=wp.float64),
    node_sat: wp.array(dtype=wp.float32),
    node_snap: wp.array(dtype=wp.float64),
):
    """Eq 2: s_n = m_nf / m_nf,max (0 where the node holds no pore particle); snapshot m_nf."""
    n = wp.tid()
    m = node_mass[n]
    mx = node_max_mass[n]
    node_snap[n] = m
    if mx > wp.float64(0.0):
        node_sat[n] = wp.float32(m / mx)
    else:
        node_sat[n] = 0.0


@wp.kernel
def pore_saturation(
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_wd: wp.array(dtype=wp.vec3d),
    node_sat: wp.array(dtype=wp.float32),
    node_snap: wp.array(dtype=wp.float64),
    node_wsum: wp.array(dtype=wp.float64),
    pore_sat: wp.array(dtype=wp.float32),
    pore_mass: wp.array(dtype=wp.float64),
):
    """Eq 3: s_p = s_0 w_0 + s_1 w_1 + s_2 w_2; pore liquid mass by eq 7's split of the node
    masses, m_p = sum_k w_k m_k / w'_k (2.7: 'hand node mass to pore particles the same way';
    sums over p back to the node masses exactly)."""
    p = wp.tid()
    n = pore_nodes[p]
    w = pore_wd[p]
    s = float(0.0)
    m = wp.float64(0.0)
    for k in range(3):
        s += wp.float32(w[k]) * node_sat[n[k]]
        ws = node_wsum[n[k]]
        if ws > wp.float64(0.0):
            m += w[k] * node_snap[n[k]] / ws
    pore_sat[p] = s
    pore_mass[p] = m


# --------------------------------------------------------------------------------------
# 2.4 Pore flow (eqs 4-5)
# --------------------------------------------------------------------------------------
@wp.func
def _flow_liquid_cell(xp: wp.vec3, h_pore: float, cc: wp.vec3i, liq_grid: GridView, n_liq: int,
                      liq_x: wp.array(dtype=wp.vec3), liq_mass: wp.array(dtype=wp.float32),
                      liq_density: wp.array(dtype=wp.float32), liq_radius: wp.array(dtype=wp.float32),
                      remove_flag: wp.array(dtype=wp.int32), rho0: float, acc: wp.vec3):
    """Eq 4 over the SPH particles of one grid cell cc: acc + sum_i V_i grad_p W(x_p - x_i)."""
    b = grid_hash(cc, liq_grid.mask)
    for q in range(liq_grid.cell_start[b], liq_grid.cell_end[b]):
        i = liq_grid.sorted_index[q]
        if i >= n_liq:
            continue
        if remove_flag[i] != 0:
            continue
        xi = liq_x[i]
        if not same_cell(xi, cc, liq_grid.inv_cell_size):
            continue
        hij = 0.5 * (h_pore + SUPPORT * liq_radius[i])
        d = xp - xi
        if wp.length_sq(d) >= hij * hij:
            continue
        rho = liq_density[i]
        if rho <= 0.0:
            rho = rho0
        acc += (liq_mass[i] / rho) * cubic_grad_w(d, hij)
    return acc


@wp.func
def _flow_boundary_cell(xp: wp.vec3, h_pore: float, cc: wp.vec3i, bnd_grid: GridView, n_b: int,
                        bnd_x: wp.array(dtype=wp.vec3), bnd_volume: wp.array(dtype=wp.float32), acc: wp.vec3):
    """Eq 4 over the non-pore boundary particles of one grid cell cc (Akinci volumes)."""
    b = grid_hash(cc, bnd_grid.mask)
    for q in range(bnd_grid.cell_start[b], bnd_grid.cell_end[b]):
        k = bnd_grid.sorted_index[q]
        if k >= n_b:
            continue
        xk = bnd_x[k]
        if not same_cell(xk, cc, bnd_grid.inv_cell_size):
            continue
        d = xp - xk
        if wp.length_sq(d) >= h_pore * h_pore:
            continue
        acc += bnd_volume[k] * cubic_grad_w(d, h_pore)
    return acc


@wp.func
def _flow_finish(p: int, acc: wp.vec3, k_p: float, gravity: wp.vec3, eps: float,
                 pore_pressure: wp.array(dtype=wp.vec3), flow: wp.array(dtype=wp.vec3)):
    pp = -k_p * acc  # eq 4 (pressure force: away from the neighbouring liquid)
    pore_pressure[p] = pp
    a = pp + gravity
    flow[p] = a / (wp.length(a) + eps)  # eq 5


@wp.kernel
def pore_flow(
    pore_x: wp.array(dtype=wp.vec3),
    h_pore: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_density: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    bnd_grid: GridView,
    bnd_count: wp.array(dtype=wp.int32),
    bnd_x: wp.array(dtype=wp.vec3),
    bnd_volume: wp.array(dtype=wp.float32),
    rho0: float,
    k_p: float,
    gravity: wp.vec3,
    eps: float,
    pore_pressure: wp.array(dtype=wp.vec3),
    flow: wp.array(dtype=wp.vec3),
):
    """Eq 4: P' = k^p sum_i V_i grad_p W(x_p - x_i) over neighbouring SPH particles
    (V_i = m_i / rho_i) and non-pore boundary particles (Akinci volumes);
    eq 5: v_pf = (P' + g) / (|P' + g| + eps).

    Sign (wick's reading, the seed does not fix the gradient's convention): P' is added to g
    in eq 5 like a body force, so it is read as the virtual pressure *force* of Darcy flow,
    v ~ -grad P + rho g, which pushes liquid away from where liquid is: P' = -k^p sum_i V_i
    grad_p W(x_p - x_i) = k^p sum_i V_i grad_i W(x_i - x_p) points from the neighbouring liquid
    toward (and through) the pore. A pore under a puddle flows down through the cloth, a pore
    with no liquid around flows along gravity (dripping).
    `pore_flow_coop`: the same with a block of lanes per pore."""
    p = wp.tid()
    xp = pore_x[p]
    acc = wp.vec3(0.0)
    n_liq = liq_count[0]
    c = grid_cell(xp, liq_grid.inv_cell_size)
    for nb in range(27):
        acc = _flow_liquid_cell(xp, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x, liq_mass, liq_density,
                                liq_radius, remove_flag, rho0, acc)
    n_b = bnd_count[0]
    if n_b > 0:
        c = grid_cell(xp, bnd_grid.inv_cell_size)
        for nb in range(27):
            acc = _flow_boundary_cell(xp, h_pore, neighbor_cell(c, nb), bnd_grid, n_b, bnd_x, bnd_volume, acc)
    _flow_finish(p, acc, k_p, gravity, eps, pore_pressure, flow)


@wp.kernel
def pore_flow_coop(
    pore_x: wp.array(dtype=wp.vec3),
    h_pore: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_density: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    bnd_grid: GridView,
    bnd_count: wp.array(dtype=wp.int32),
    bnd_x: wp.array(dtype=wp.vec3),
    bnd_volume: wp.array(dtype=wp.float32),
    rho0: float,
    k_p: float,
    gravity: wp.vec3,
    eps: float,
    pore_pressure: wp.array(dtype=wp.vec3),
    flow: wp.array(dtype=wp.vec3),
):
    """`pore_flow` with one block of lanes per pore (wp.launch_tiled): lane l walks cells l,
    l + B, ... of the 27 of each grid (B = block_dim: 32 on the GPU, 1 on the CPU, where the
    sum is pore_flow's bit for bit), then the block sums the lanes (wp.tile_sum, fixed order)."""
    p, lane = wp.tid()
    xp = pore_x[p]
    acc = wp.vec3(0.0)
    n_liq = liq_count[0]
    c = grid_cell(xp, liq_grid.inv_cell_size)
    for nb in range(lane, 27, wp.block_dim()):
        acc = _flow_liquid_cell(xp, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x, liq_mass, liq_density,
                                liq_radius, remove_flag, rho0, acc)
    n_b = bnd_count[0]
    if n_b > 0:
        c = grid_cell(xp, bnd_grid.inv_cell_size)
        for nb in range(lane, 27, wp.block_dim()):
            acc = _flow_boundary_cell(xp, h_pore, neighbor_cell(c, nb), bnd_grid, n_b, bnd_x, bnd_volume, acc)
    total = wp.tile_sum(wp.tile(acc, preserve_type=True))
    if lane == 0:
        _flow_finish(p, total[0], k_p, gravity, eps, pore_pressure, flow)


@wp.kernel
def pore_flow_laned(
    pore_x: wp.array(dtype=wp.vec3),
    h_pore: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_density: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    bnd_grid: GridView,
    bnd_count: wp.array(dtype=wp.int32),
    bnd_x: wp.array(dtype=wp.vec3),
    bnd_volume: wp.array(dtype=wp.float32),
    rho0: float,
    k_p: float,
    gravity: wp.vec3,
    eps: float,
    count: int,
    lanes: int,
    pore_pressure: wp.array(dtype=wp.vec3),
    flow: wp.array(dtype=wp.vec3),
):
    """`pore_flow` with `lanes` threads of a warp per pore (CouplingParams.walk_lanes;
    solver/lanes.py): lane l walks cells l, l + lanes, ... of the 27 of each grid, warp shuffles
    sum the lanes (lanes = 1 on the CPU: pore_flow bit for bit)."""
    tid = wp.tid()
    p = tid // lanes
    lane = tid - p * lanes
    acc = wp.vec3(0.0)
    if p < count:
        xp = pore_x[p]
        n_liq = liq_count[0]
        c = grid_cell(xp, liq_grid.inv_cell_size)
        for nb in range(lane, 27, lanes):
            acc = _flow_liquid_cell(xp, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x, liq_mass, liq_density,
                                    liq_radius, remove_flag, rho0, acc)
        n_b = bnd_count[0]
        if n_b > 0:
            c = grid_cell(xp, bnd_grid.inv_cell_size)
            for nb in range(lane, 27, lanes):
                acc = _flow_boundary_cell(xp, h_pore, neighbor_cell(c, nb), bnd_grid, n_b, bnd_x, bnd_volume, acc)
    acc = lane_sum_vec3(acc, lanes)
    if lane == 0 and p < count:
        _flow_finish(p, acc, k_p, gravity, eps, pore_pressure, flow)


# --------------------------------------------------------------------------------------
# 2.5 Absorption (section eq "4" and eq 5)
# --------------------------------------------------------------------------------------
ABSORB_SIGN = wp.constant(-1.0)
"""cos th_ij of the absorption term = ABSORB_SIGN (x_i - x_j).v_jf / (|x_i - x_j| |v_jf|): -1 reads
th_ij as the angle between the particle's way into the pore (x_j - x_i) and the flow (wick's
reading, docs/wet_cloth.md: a puddle over-saturates the cloth under it and drips through)."""


@wp.func
def absorption_weight(
    d: wp.vec3, r: float, hij: float, s_j: float, vf: wp.vec3, cap: float, vol: float, k_a: float, s_max: float
):
    """k^a a_ij |v_jf| h_ij^2 V_j lapW_ij m_j,cap [kg/s] for SPH particle i and pore j, d = x_i - x_j.

    a_ij = max(0, min(s_max - s_j, s_max - s_j + (s_max - 1) cos th_ij)), th_ij the angle
    between the particle's way into the pore, x_j - x_i, and v_jf (wick's reading): liquid that
    the flow carries into the pore (a puddle on a cloth whose flow goes down through it) fills
    it up to s_max and so passes through (emission), liquid on the far side of the flow fills
    it only to 1 ("cannot pass"). wick caps the term at s_max - s_j since s_max is 'the
    maximum saturation that can be absorbed' (text of 2.5), and clamps it at 0 (absorption
    never gives mass back; emission does). |v_jf| = 0 means no flow (text of 2.4)."""
    lv = wp.length(vf)
    if lv <= 1.0e-12 or r <= 1.0e-12 * hij:
        return 0.0
    cos_t = ABSORB_SIGN * wp.dot(d, vf) / (r * lv)
    a0 = s_max - s_j
    a1 = a0 + (s_max - 1.0) * cos_t
    a = wp.max(0.0, wp.min(a0, a1))
    return k_a * a * lv * hij * hij * vol * viscosity_laplacian(r, hij) * cap


@wp.func
def _absorb_cell(xi: wp.vec3, hij: float, cc: wp.vec3i, pore_grid: GridView, pore_x: wp.array(dtype=wp.vec3),
                 pore_volume: wp.array(dtype=wp.float32), pore_sat: wp.array(dtype=wp.float32),
                 flow: wp.array(dtype=wp.vec3), pore_cap: wp.array(dtype=wp.float32), k_a: float, s_max: float,
                 total: wp.float64):
    """Seed 2.5 step 1 over the pores of one grid cell cc: total + sum_j absorption_weight_ij."""
    b = grid_hash(cc, pore_grid.mask)
    for q in range(pore_grid.cell_start[b], pore_grid.cell_end[b]):
        j = pore_grid.sorted_index[q]
        xj = pore_x[j]
        if not same_cell(xj, cc, pore_grid.inv_cell_size):
            continue
        d = xi - xj
        r = wp.length(d)
        if r >= hij:
            continue
        total += wp.float64(absorption_weight(d, r, hij, pore_sat[j], flow[j], pore_cap[j],
                                              pore_volume[j], k_a, s_max))
    return total


@wp.func
def _absorb_finish(i: int, m: float, total: wp.float64, m_min: float, dt: float, remove_flag: wp.array(dtype=wp.int32),
                   liq_mass: wp.array(dtype=wp.float32), abs_scale: wp.array(dtype=wp.float64)):
    if total <= wp.float64(0.0):
        return
    dm = wp.float64(dt) * total
    m64 = wp.float64(m)
    new_m = float(0.0)
    if dm >= m64 - wp.float64(m_min):
        remove_flag[i] = 1  # whole particle absorbed (2.5), removed at compaction
    else:
        new_m = wp.float32(m64 - dm)
    liq_mass[i] = new_m
    abs_scale[i] = (m64 - wp.float64(new_m)) / total  # removed (exact in float64) per unit weight


@wp.kernel
def absorb_liquid(
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    pore_grid: GridView,
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_sat: wp.array(dtype=wp.float32),
    flow: wp.array(dtype=wp.vec3),
    pore_cap: wp.array(dtype=wp.float32),
    k_a: float,
    s_max: float,
    h_pore: float,
    m_min: float,
    dt: float,
    abs_scale: wp.array(dtype=wp.float64),
):
    """Seed 2.5, per liquid particle (step 1 of 3): dm_i = dt sum_j k^a (s_max - s_j +
    (s_max - 1) cos th_ij) V_j lapW_ij (read as absorption_weight); if dm_i >= m_i - m_f,min
    the whole particle is absorbed and flagged for removal, else its mass drops by dm_i. The
    mass removed is shared among the pores j by their part of the sum: abs_scale_i =
    removed_i / sum_j weight_ij (0: no absorption), for `pore_absorb` (step 2). The radius
    follows in `resize_absorbed` (step 3): step 2 still needs the support h_i it had here.
    `absorb_liquid_coop`: the same with a block of lanes per particle."""
    i = wp.tid()
    if i >= liq_count[0]:
        return
    abs_scale[i] = wp.float64(0.0)
    if remove_flag[i] != 0:
        return
    m = liq_mass[i]
    if m <= 0.0:
        return
    xi = liq_x[i]
    hij = 0.5 * (SUPPORT * liq_radius[i] + h_pore)
    c = grid_cell(xi, pore_grid.inv_cell_size)
    total = wp.float64(0.0)
    if grid_near(pore_grid, c):  # (far from every pore: the 27 cells are empty, total stays 0)
        for nb in range(27):
            total = _absorb_cell(xi, hij, neighbor_cell(c, nb), pore_grid, pore_x, pore_volume, pore_sat, flow,
                                 pore_cap, k_a, s_max, total)
    _absorb_finish(i, m, total, m_min, dt, remove_flag, liq_mass, abs_scale)


@wp.kernel
def absorb_liquid_coop(
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    pore_grid: GridView,
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_sat: wp.array(dtype=wp.float32),
    flow: wp.array(dtype=wp.vec3),
    pore_cap: wp.array(dtype=wp.float32),
    k_a: float,
    s_max: float,
    h_pore: float,
    m_min: float,
    dt: float,
    abs_scale: wp.array(dtype=wp.float64),
    n_listed: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    blocks: int,
):
    """`absorb_liquid` with one block of lanes per particle (as attach_liquid_coop), over the
    particles near a pore only (neighbors.list_near; abs_scale is zeroed before, which is what
    absorb_liquid gives every other particle)."""
    b, lane = wp.tid()
    for k in range(b, n_listed[0], blocks):
        i = listed[k]
        m = liq_mass[i]
        if remove_flag[i] == 0 and m > 0.0:
            xi = liq_x[i]
            hij = 0.5 * (SUPPORT * liq_radius[i] + h_pore)
            c = grid_cell(xi, pore_grid.inv_cell_size)
            total = wp.float64(0.0)
            for nb in range(lane, 27, wp.block_dim()):
                total = _absorb_cell(xi, hij, neighbor_cell(c, nb), pore_grid, pore_x, pore_volume, pore_sat, flow,
                                     pore_cap, k_a, s_max, total)
            t = wp.tile_sum(wp.tile(total))
            if lane == 0:
                _absorb_finish(i, m, t[0], m_min, dt, remove_flag, liq_mass, abs_scale)



@wp.kernel
def absorb_liquid_laned(
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    pore_grid: GridView,
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_sat: wp.array(dtype=wp.float32),
    flow: wp.array(dtype=wp.vec3),
    pore_cap: wp.array(dtype=wp.float32),
    k_a: float,
    s_max: float,
    h_pore: float,
    m_min: float,
    dt: float,
    abs_scale: wp.array(dtype=wp.float64),
    n_listed: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    groups: int,
    lanes: int,
):
    """`absorb_liquid_coop` with `lanes` threads of a warp per listed particle (as
    added_mass.attach_liquid_laned)."""
    tid = wp.tid()
    g = tid // lanes
    lane = tid - g * lanes
    n = n_listed[0]
    for r in range((n + groups - 1) // groups):
        k = g + r * groups
        i = int(-1)
        m = float(0.0)
        total = wp.float64(0.0)
        if k < n:
            i = listed[k]
            m = liq_mass[i]
            if remove_flag[i] == 0 and m > 0.0:
                xi = liq_x[i]
                hij = 0.5 * (SUPPORT * liq_radius[i] + h_pore)
                c = grid_cell(xi, pore_grid.inv_cell_size)
                for nb in range(lane, 27, lanes):
                    total = _absorb_cell(xi, hij, neighbor_cell(c, nb), pore_grid, pore_x, pore_volume, pore_sat,
                                         flow, pore_cap, k_a, s_max, total)
            else:
                i = -1
        total = lane_sum_f64(total, lanes)
        if lane == 0 and i >= 0:
            _absorb_finish(i, m, total, m_min, dt, remove_flag, liq_mass, abs_scale)

@wp.func
def _pore_absorb_cell(xj: wp.vec3, h_pore: float, cc: wp.vec3i, liq_grid: GridView, n_liq: int,
                      liq_x: wp.array(dtype=wp.vec3), liq_radius: wp.array(dtype=wp.float32),
                      abs_scale: wp.array(dtype=wp.float64), s_j: float, vf: wp.vec3, cap: float, vol: float,
                      k_a: float, s_max: float, dm: wp.float64):
    """Seed 2.5 step 2 over the SPH particles of one grid cell cc: dm + sum_i weight_ij abs_scale_i."""
    b = grid_hash(cc, liq_grid.mask)
    for q in range(liq_grid.cell_start[b], liq_grid.cell_end[b]):
        i = liq_grid.sorted_index[q]
        if i >= n_liq:
            continue
        sc = abs_scale[i]
        if sc <= wp.float64(0.0):
            continue
        xi = liq_x[i]
        if not same_cell(xi, cc, liq_grid.inv_cell_size):
            continue
        hij = 0.5 * (SUPPORT * liq_radius[i] + h_pore)
        d = xi - xj
        r = wp.length(d)
        if r >= hij:
            continue
        wij = wp.float64(absorption_weight(d, r, hij, s_j, vf, cap, vol, k_a, s_max))
        if wij > wp.float64(0.0):
            dm += wij * sc
    return dm


@wp.func
def _pore_absorb_finish(j: int, dm: wp.float64, pore_nodes: wp.array(dtype=wp.vec3i), pore_wd: wp.array(dtype=wp.vec3d),
                        node_mass: wp.array(dtype=wp.float64), absorbed_partial: wp.array(dtype=wp.float64)):
    if dm <= wp.float64(0.0):
        return
    n = pore_nodes[j]
    w = pore_wd[j]
    for k in range(3):  # eq 5: dm_n = sum_j w_j dm_j
        wp.atomic_add(node_mass, n[k], w[k] * dm)
    wp.atomic_add(absorbed_partial, j & 63, dm)


@wp.kernel
def pore_absorb(
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_sat: wp.array(dtype=wp.float32),
    flow: wp.array(dtype=wp.vec3),
    pore_cap: wp.array(dtype=wp.float32),
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_wd: wp.array(dtype=wp.vec3d),
    h_pore: float,
    k_a: float,
    s_max: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_radius: wp.array(dtype=wp.float32),
    abs_scale: wp.array(dtype=wp.float64),
    node_mass: wp.array(dtype=wp.float64),
    absorbed_partial: wp.array(dtype=wp.float64),
):
    """Seed 2.5 and eq 5, per pore particle (step 2 of 3): dm_j = sum_i weight_ij abs_scale_i,
    pore j's share of what its neighbouring particles lost (the same absorption_weight as
    step 1, so sum_j dm_j = sum_i removed_i), gathered over the liquid grid; then eq 5 hands
    it to the face's nodes, dm_n = w_n dm_j (three atomic adds per pore instead of three per
    (particle, pore) pair). absorbed_partial[j mod 64] counts it for the running total (the
    lanes of a GPU warp on 32 different words).
    `pore_absorb_coop`: the same with a block of lanes per pore."""
    j = wp.tid()
    xj = pore_x[j]
    n_liq = liq_count[0]
    dm = wp.float64(0.0)
    c = grid_cell(xj, liq_grid.inv_cell_size)
    for nb in range(27):
        dm = _pore_absorb_cell(xj, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x, liq_radius, abs_scale,
                               pore_sat[j], flow[j], pore_cap[j], pore_volume[j], k_a, s_max, dm)
    _pore_absorb_finish(j, dm, pore_nodes, pore_wd, node_mass, absorbed_partial)


@wp.kernel
def pore_absorb_coop(
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_sat: wp.array(dtype=wp.float32),
    flow: wp.array(dtype=wp.vec3),
    pore_cap: wp.array(dtype=wp.float32),
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_wd: wp.array(dtype=wp.vec3d),
    h_pore: float,
    k_a: float,
    s_max: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_radius: wp.array(dtype=wp.float32),
    abs_scale: wp.array(dtype=wp.float64),
    node_mass: wp.array(dtype=wp.float64),
    absorbed_partial: wp.array(dtype=wp.float64),
):
    """`pore_absorb` with one block of lanes per pore (as pore_flow_coop)."""
    j, lane = wp.tid()
    xj = pore_x[j]
    n_liq = liq_count[0]
    dm = wp.float64(0.0)
    c = grid_cell(xj, liq_grid.inv_cell_size)
    for nb in range(lane, 27, wp.block_dim()):
        dm = _pore_absorb_cell(xj, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x, liq_radius, abs_scale,
                               pore_sat[j], flow[j], pore_cap[j], pore_volume[j], k_a, s_max, dm)
    t = wp.tile_sum(wp.tile(dm))
    if lane == 0:
        _pore_absorb_finish(j, t[0], pore_nodes, pore_wd, node_mass, absorbed_partial)


@wp.kernel
def pore_absorb_laned(
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_sat: wp.array(dtype=wp.float32),
    flow: wp.array(dtype=wp.vec3),
    pore_cap: wp.array(dtype=wp.float32),
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_wd: wp.array(dtype=wp.vec3d),
    h_pore: float,
    k_a: float,
    s_max: float,
    liq_grid: GridView,
    liq_count: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_radius: wp.array(dtype=wp.float32),
    abs_scale: wp.array(dtype=wp.float64),
    count: int,
    lanes: int,
    node_mass: wp.array(dtype=wp.float64),
    absorbed_partial: wp.array(dtype=wp.float64),
):
    """`pore_absorb` with `lanes` threads of a warp per pore (as pore_flow_laned)."""
    tid = wp.tid()
    j = tid // lanes
    lane = tid - j * lanes
    dm = wp.float64(0.0)
    if j < count:
        xj = pore_x[j]
        n_liq = liq_count[0]
        c = grid_cell(xj, liq_grid.inv_cell_size)
        for nb in range(lane, 27, lanes):
            dm = _pore_absorb_cell(xj, h_pore, neighbor_cell(c, nb), liq_grid, n_liq, liq_x, liq_radius, abs_scale,
                                   pore_sat[j], flow[j], pore_cap[j], pore_volume[j], k_a, s_max, dm)
    dm = lane_sum_f64(dm, lanes)
    if lane == 0 and j < count:
        _pore_absorb_finish(j, dm, pore_nodes, pore_wd, node_mass, absorbed_partial)


@wp.kernel
def resize_absorbed(
    liq_count: wp.array(dtype=wp.int32),
    liq_mass: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    abs_scale: wp.array(dtype=wp.float64),
    r0: float,
    m_nom: float,
    liq_radius: wp.array(dtype=wp.float32),
):
    """Seed 2.5 (step 3 of 3): a particle that lost mass but stays has r_i (and h_i = 4 r_i)
    scaled with (m_i / m_f,max)^(1/3) (NOTES decision: rest density kept)."""
    i = wp.tid()
    if i >= liq_count[0]:
        return
    if abs_scale[i] <= wp.float64(0.0) or remove_flag[i] != 0:
        return
    liq_radius[i] = r0 * wp.pow(liq_mass[i] / m_nom, 1.0 / 3.0)


@wp.kernel
def sum_partials(partial: wp.array(dtype=wp.float64), n: int, total: wp.array(dtype=wp.float64)):
    """total[0] += sum_k partial[k], partial cleared (one thread, n = 64 words)."""
    s = wp.float64(0.0)
    for k in range(n):
        s += partial[k]
        partial[k] = wp.float64(0.0)
    total[0] = total[0] + s


# --------------------------------------------------------------------------------------
# 2.6 Emission (eqs 6-7)
# --------------------------------------------------------------------------------------
@wp.kernel
def node_excess(
    node_mass: wp.array(dtype=wp.float64),
    node_max_mass: wp.array(dtype=wp.float64),
    excess: wp.array(dtype=wp.float64),
):
    """2.6: a node over saturation 1 must release dm_n = m_nf - m_nf,max."""
    n = wp.tid()
    e = node_mass[n] - node_max_mass[n]
    if node_max_mass[n] <= wp.float64(0.0) or e < wp.float64(0.0):
        e = wp.float64(0.0)
    excess[n] = e


# Emission tops particles up to m_f,max with the value an atomic add returns (a capped
# update), which Warp's deterministic mode cannot transform: this one kernel lives in its own
# module with deterministic atomics off, so `shot.deterministic` compiles every shot; drips
# (their slots, ids and top-ups) stay order dependent in that mode (docs/reliability.md).
@wp.kernel(module="unique", enable_backward=False,
           module_options={"enable_backward": False, "deterministic": wp.config.DeterministicMode.NOT_GUARANTEED})
def emit_liquid(
    pore_x: wp.array(dtype=wp.vec3),
    pore_v: wp.array(dtype=wp.vec3),
    flow: wp.array(dtype=wp.vec3),
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_wd: wp.array(dtype=wp.vec3d),
    pore_sat: wp.array(dtype=wp.float32),
    excess: wp.array(dtype=wp.float64),
    node_wsum: wp.array(dtype=wp.float64),
    pore_grid: GridView,
    h_pore: float,
    cos_cone: float,
    liq_grid: GridView,
    liq_count0: wp.array(dtype=wp.int32),
    liq_x: wp.array(dtype=wp.vec3),
    liq_v: wp.array(dtype=wp.vec3),
    liq_mass: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    liq_ids: wp.array(dtype=wp.int32),
    liq_density: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    drip_age: wp.array(dtype=wp.float32),
    touched: wp.array(dtype=wp.int32),
    liq_count: wp.array(dtype=wp.int32),
    next_id: wp.array(dtype=wp.int32),
    capacity: int,
    bnd_grid: GridView,
    bnd_count: wp.array(dtype=wp.int32),
    bnd_x: wp.array(dtype=wp.vec3),
    m_min: float,
    m_max: float,
    r0: float,
    m_nom: float,
    rho0: float,
    pending: wp.array(dtype=wp.float64),
    node_mass: wp.array(dtype=wp.float64),
    stats: wp.array(dtype=wp.float64),
):
    """Eqs 6-7: pore i receives dm_i = sum_k w_k dm_k / w'_k (w'_n = sum_j w_j over the pores
    around n). It first tops up neighbouring SPH particles j with (x_j - x_i) inside the cone
    theta around v_if and m_j < m_f,max (at most m_f,max - m_j each); if the remainder exceeds
    m_f,min a new SPH particle (mass <= m_f,max) is emitted along v_if, unless the nearest
    boundary particle inside the cone is a collider one (then nothing is emitted) or a pore
    particle (it receives the remainder, eq 5).

    wick's reading of the remainder below m_f,min (the seed is silent): it waits at the pore
    as a hanging drop (`pending`, still cloth liquid) and grows until it can be emitted; it
    is re-absorbed (eq 5) when the pore's saturation falls below 1. Without it no drip could
    form with the seed's s_max = 1.18, since (s_max - 1) times a pore's capacity is below
    m_f,min at the particle spacing. What the pore took from the nodes is charged to them in
    proportion to what each contributed (inverse of eq 7): mass is conserved exactly
    (float64) and no node is taken below saturation 1."""
    i = wp.tid()
    n = pore_nodes[i]
    w = pore_wd[i]
    share0 = wp.float64(0.0)
    share1 = wp.float64(0.0)
    share2 = wp.float64(0.0)
    if node_wsum[n[0]] > wp.float64(0.0):
        share0 = w[0] * excess[n[0]] / node_wsum[n[0]]
    if node_wsum[n[1]] > wp.float64(0.0):
        share1 = w[1] * excess[n[1]] / node_wsum[n[1]]
    if node_wsum[n[2]] > wp.float64(0.0):
        share2 = w[2] * excess[n[2]] / node_wsum[n[2]]
    dm = share0 + share1 + share2  # eq 7
    pend = pending[i]
    if dm <= wp.float64(0.0):
        if pend <= wp.float64(0.0):
            return
        if pore_sat[i] < 1.0:
            # the cloth around is no longer saturated: the hanging drop soaks back (eq 5)
            for k in range(3):
                wp.atomic_add(node_mass, n[k], w[k] * pend)
            pending[i] = wp.float64(0.0)
            return
    vf = flow[i]
    lv = wp.length(vf)
    if lv < 1.0e-6:
        return  # no pore flow, no emission (2.4): everything stays where it is
    dirf = vf / lv
    xi = pore_x[i]
    remaining = dm + pend
    given = wp.float64(0.0)
    n_liq = liq_count0[0]
    # (a) top up SPH particles inside the cone
    c = grid_cell(xi, liq_grid.inv_cell_size)
    for nb in range(27):
        cc = neighbor_cell(c, nb)
        b = grid_hash(cc, liq_grid.mask)
        for q in range(liq_grid.cell_start[b], liq_grid.cell_end[b]):
            if remaining <= wp.float64(0.0):
                continue
            j = liq_grid.sorted_index[q]
            if j >= n_liq:
                continue
            if remove_flag[j] != 0:
                continue
            xj = liq_x[j]
            if not same_cell(xj, cc, liq_grid.inv_cell_size):
                continue
            d = xj - xi
            r = wp.length(d)
            hij = 0.5 * (h_pore + SUPPORT * liq_radius[j])
            if r >= hij or r <= 1.0e-9:
                continue
            if wp.dot(d, dirf) < cos_cone * r:
                continue
            mj = liq_mass[j]
            room = m_max - mj
            if room <= 0.0:
                continue
            add = wp.float32(wp.min(wp.float64(room), remaining))
            add = (mj + add) - mj  # exactly representable increment (float32 bookkeeping)
            if add <= 0.0:
                continue
            old = wp.atomic_add(liq_mass, j, add)
            if old + add > m_max:  # another pore topped it up meanwhile
                back = wp.min(add, old + add - m_max)
                wp.atomic_sub(liq_mass, j, back)
                add = add - back
            if add > 0.0:
                touched[j] = 1
                given += wp.float64(add)
                remaining -= wp.float64(add)
    blocked = int(0)
    if remaining > wp.float64(m_min):
        # (b) nearest boundary particle inside the cone
        best = h_pore
        kind = int(0)
        target = int(-1)
        c = grid_cell(xi, pore_grid.inv_cell_size)
        for nb in range(27):
            cc = neighbor_cell(c, nb)
            b = grid_hash(cc, pore_grid.mask)
            for q in range(pore_grid.cell_start[b], pore_grid.cell_end[b]):
                k = pore_grid.sorted_index[q]
                if k == i:
                    continue
                xk = pore_x[k]
                if not same_cell(xk, cc, pore_grid.inv_cell_size):
                    continue
                d = xk - xi
                r = wp.length(d)
                if r < best and r > 1.0e-9 and wp.dot(d, dirf) >= cos_cone * r:
                    best = r
                    kind = 1
                    target = k
        n_b = bnd_count[0]
        if n_b > 0:
            c = grid_cell(xi, bnd_grid.inv_cell_size)
            for nb in range(27):
                cc = neighbor_cell(c, nb)
                b = grid_hash(cc, bnd_grid.mask)
                for q in range(bnd_grid.cell_start[b], bnd_grid.cell_end[b]):
                    k = bnd_grid.sorted_index[q]
                    if k >= n_b:
                        continue
                    xk = bnd_x[k]
                    if not same_cell(xk, cc, bnd_grid.inv_cell_size):
                        continue
                    d = xk - xi
                    r = wp.length(d)
                    if r < best and r > 1.0e-9 and wp.dot(d, dirf) >= cos_cone * r:
                        best = r
                        kind = 2
                        target = k
        if kind == 1:
            # a porous boundary particle inside the cone receives the remainder (eq 5)
            nk = pore_nodes[target]
            wk = pore_wd[target]
            for k in range(3):
                wp.atomic_add(node_mass, nk[k], wk[k] * remaining)
            wp.atomic_add(stats, 2, remaining)
            given += remaining
            remaining = wp.float64(0.0)
        elif kind == 2:
            blocked = 1  # a collider inside the cone: nothing is emitted
        else:
            # (c) emit a new SPH particle along v_if
            idx = wp.atomic_add(liq_count, 0, 1)
            if idx < capacity:
                m_new = wp.float32(wp.min(remaining, wp.float64(m_max)))
                r_new = r0 * wp.pow(m_new / m_nom, 1.0 / 3.0)
                liq_x[idx] = xi + dirf * (r0 + r_new)
                liq_v[idx] = pore_v[i]
                liq_mass[idx] = m_new
                liq_radius[idx] = r_new
                liq_density[idx] = rho0
                liq_ids[idx] = wp.atomic_add(next_id, 0, 1)
                remove_flag[idx] = 0
                drip_age[idx] = 0.0
                touched[idx] = 0
                given += wp.float64(m_new)
                remaining -= wp.float64(m_new)
                wp.atomic_add(stats, 0, wp.float64(m_new))
                wp.atomic_add(stats, 3, wp.float64(1.0))
            else:
                wp.atomic_sub(liq_count, 0, 1)  # capacity full: keep the mass in the cloth
                blocked = 1
    # bookkeeping: sources dm (nodes) + pend, sinks given + new pending
    new_pend = wp.max(remaining, wp.float64(0.0))  # float32 rounding of a drip can overdraw by an ulp
    taken = given + new_pend - pend  # what the nodes give up (= dm up to that ulp)
    if blocked != 0:
        # nothing more leaves the nodes than what was given out, drawn from the drop first
        from_pend = wp.min(pend, given)
        new_pend = pend - from_pend
        taken = given - from_pend
    pending[i] = new_pend
    if given != wp.float64(0.0):  # (adding 0 changes nothing; skipping it spares the contended slot)
        wp.atomic_add(stats, 1, given)
    if taken <= wp.float64(0.0) or dm <= wp.float64(0.0):
        return
    f = taken / dm
    wp.atomic_add(node_mass, n[0], -f * share0)
    wp.atomic_add(node_mass, n[1], -f * share1)
    wp.atomic_add(node_mass, n[2], -f * share2)


@wp.kernel
def resize_touched(
    liq_count: wp.array(dtype=wp.int32),
    liq_mass: wp.array(dtype=wp.float32),
    liq_radius: wp.array(dtype=wp.float32),
    touched: wp.array(dtype=wp.int32),
    r0: float,
    m_nom: float,
):
    """Topped-up particles grow: r = r0 (m / m_nominal)^(1/3) (h = 4 r)."""
    i = wp.tid()
    if i >= liq_count[0]:
        return
    if touched[i] != 0:
        liq_radius[i] = r0 * wp.pow(liq_mass[i] / m_nom, 1.0 / 3.0)
        touched[i] = 0


# --------------------------------------------------------------------------------------
# 2.7 Diffusion (eqs 8-9)
# --------------------------------------------------------------------------------------
@wp.func
def diffusion_rate(
    xa: wp.vec3, xb: wp.vec3, sa: float, sb: float, va: float, vb: float, h: float,
    k_d: float, eta: float, gdir: wp.vec3, dt: float,
):
    """G_ab: share of the donor's mass moving from b into a in one sub-step (sign = direction).

    Eqs 8-9 read with the NOTES decision: antisymmetric (G_ba = -G_ab), from high to low
    saturation, and the gravity term moves liquid downhill: th_ab is the angle between
    x_a - x_b and g, and +eta^d cos th_ab favours flow into a when a lies below b (the seed's
    sign, -eta^d cos th, would push liquid uphill)."""
    d = xa - xb
    r = wp.length(d)
    if r >= h or r <= 1.0e-9 * h:
        return 0.0
    cos_t = wp.dot(d, gdir) / r
    return dt * k_d * h * h * 0.5 * (va + vb) * viscosity_laplacian(r, h) * (sb - sa + eta * cos_t)


@wp.kernel
def diffusion_rate_bound(
    pore_x: wp.array(dtype=wp.vec3),
    pore_volume: wp.array(dtype=wp.float32),
    pore_grid: GridView,
    h: float,
    out: wp.array(dtype=wp.float32),
):
    """sum_j h^2 (V_p + V_j)/2 lapW(r_pj / 2): a bound of pore p's exchange rate per unit
    k^d and saturation difference, with neighbours twice as close as at rest (compression)."""
    p = wp.tid()
    xp = pore_x[p]
    acc = float(0.0)
    c = grid_cell(xp, pore_grid.inv_cell_size)
    for nb in range(27):
        cc = neighbor_cell(c, nb)
        b = grid_hash(cc, pore_grid.mask)
        for q in range(pore_grid.cell_start[b], pore_grid.cell_end[b]):
            j = pore_grid.sorted_index[q]
            if j == p:
                continue
            xj = pore_x[j]
            if not same_cell(xj, cc, pore_grid.inv_cell_size):
                continue
            r = wp.length(xp - xj)
            if r >= h:
                continue
            acc += h * h * 0.5 * (pore_volume[p] + pore_volume[j]) * viscosity_laplacian(0.5 * r, h)
    out[p] = acc


@wp.func
def _demand_pair(p: int, j: int, pore_x: wp.array(dtype=wp.vec3), pore_sat: wp.array(dtype=wp.float32),
                 pore_volume: wp.array(dtype=wp.float32), pore_mass: wp.array(dtype=wp.float64),
                 h: float, k_d: float, eta: float, gdir: wp.vec3, dt: float, out: wp.float64):
    """out + what pore p gives pore j in this sub-step (eq 8 on the pair (lo, hi))."""
    lo = wp.min(p, j)
    hi = wp.max(p, j)
    g = diffusion_rate(pore_x[lo], pore_x[hi], pore_sat[lo], pore_sat[hi],
                       pore_volume[lo], pore_volume[hi], h, k_d, eta, gdir, dt)
    donor = lo
    if g > 0.0:
        donor = hi
    if donor == p:
        out += wp.float64(wp.abs(g)) * pore_mass[p]
    return out


@wp.func
def _demand_cell(p: int, cc: wp.vec3i, pore_x: wp.array(dtype=wp.vec3), pore_sat: wp.array(dtype=wp.float32),
                 pore_volume: wp.array(dtype=wp.float32), pore_mass: wp.array(dtype=wp.float64), pore_grid: GridView,
                 h: float, k_d: float, eta: float, gdir: wp.vec3, dt: float, out: wp.float64):
    """`diffusion_demand` over the pores of one grid cell cc: out + what p gives them."""
    b = grid_hash(cc, pore_grid.mask)
    for q in range(pore_grid.cell_start[b], pore_grid.cell_end[b]):
        j = pore_grid.sorted_index[q]
        if j == p:
            continue
        xj = pore_x[j]
        if not same_cell(xj, cc, pore_grid.inv_cell_size):
            continue
        out = _demand_pair(p, j, pore_x, pore_sat, pore_volume, pore_mass, h, k_d, eta, gdir, dt, out)
    return out


@wp.func
def _demand_walk(p: int, pore_x: wp.array(dtype=wp.vec3), pore_sat: wp.array(dtype=wp.float32),
                 pore_volume: wp.array(dtype=wp.float32), pore_mass: wp.array(dtype=wp.float64), pore_grid: GridView,
                 h: float, k_d: float, eta: float, gdir: wp.vec3, dt: float):
    """What pore p gives away in this sub-step, over the 27 grid cells around it in order."""
    out = wp.float64(0.0)
    c = grid_cell(pore_x[p], pore_grid.inv_cell_size)
    for nb in range(27):
        out = _demand_cell(p, neighbor_cell(c, nb), pore_x, pore_sat, pore_volume, pore_mass, pore_grid, h, k_d,
                           eta, gdir, dt, out)
    return out


@wp.kernel
def diffusion_demand(
    pore_x: wp.array(dtype=wp.vec3),
    pore_sat: wp.array(dtype=wp.float32),
    pore_volume: wp.array(dtype=wp.float32),
    pore_mass: wp.array(dtype=wp.float64),
    pore_grid: GridView,
    h: float,
    k_d: float,
    eta: float,
    gdir: wp.vec3,
    dt: float,
    active: wp.array(dtype=wp.int32),
    demand: wp.array(dtype=wp.float64),
):
    """Total mass pore p would give away in this sub-step (for the no-negative limiter).
    `diffusion_demand_coop`: the same with a block of lanes per pore."""
    p = wp.tid()
    if active[0] == 0:  # (PorousParams.diffusion_interval: not this substep)
        return
    demand[p] = _demand_walk(p, pore_x, pore_sat, pore_volume, pore_mass, pore_grid, h, k_d, eta, gdir, dt)


@wp.kernel
def diffusion_demand_coop(
    pore_x: wp.array(dtype=wp.vec3),
    pore_sat: wp.array(dtype=wp.float32),
    pore_volume: wp.array(dtype=wp.float32),
    pore_mass: wp.array(dtype=wp.float64),
    pore_grid: GridView,
    h: float,
    k_d: float,
    eta: float,
    gdir: wp.vec3,
    dt: float,
    active: wp.array(dtype=wp.int32),
    demand: wp.array(dtype=wp.float64),
):
    """`diffusion_demand` with one block of lanes per pore (wp.launch_tiled): lane l walks
    cells l, l + B, ... of the 27 (B = block_dim: 32 on the GPU, 1 on the CPU, where the sum is
    diffusion_demand's bit for bit), then the block sums the lanes (wp.tile_sum, fixed order)."""
    p, lane = wp.tid()
    if active[0] == 0:  # (PorousParams.diffusion_interval: not this substep)
        return
    out = wp.float64(0.0)
    c = grid_cell(pore_x[p], pore_grid.inv_cell_size)
    for nb in range(lane, 27, wp.block_dim()):
        out = _demand_cell(p, neighbor_cell(c, nb), pore_x, pore_sat, pore_volume, pore_mass, pore_grid, h, k_d,
                           eta, gdir, dt, out)
    total = wp.tile_sum(wp.tile(out))
    if lane == 0:
        demand[p] = total[0]


@wp.kernel
def diffusion_demand_laned(
    pore_x: wp.array(dtype=wp.vec3),
    pore_sat: wp.array(dtype=wp.float32),
    pore_volume: wp.array(dtype=wp.float32),
    pore_mass: wp.array(dtype=wp.float64),
    pore_grid: GridView,
    h: float,
    k_d: float,
    eta: float,
    gdir: wp.vec3,
    dt: float,
    active: wp.array(dtype=wp.int32),
    count: int,
    lanes: int,
    demand: wp.array(dtype=wp.float64),
):
    """`diffusion_demand` with `lanes` threads of a warp per pore (as pore_flow_laned)."""
    if active[0] == 0:  # (PorousParams.diffusion_interval: not this substep; the same for every thread)
        return
    tid = wp.tid()
    p = tid // lanes
    lane = tid - p * lanes
    out = wp.float64(0.0)
    if p < count:
        c = grid_cell(pore_x[p], pore_grid.inv_cell_size)
        for nb in range(lane, 27, lanes):
            out = _demand_cell(p, neighbor_cell(c, nb), pore_x, pore_sat, pore_volume, pore_mass, pore_grid, h, k_d,
                               eta, gdir, dt, out)
    out = lane_sum_f64(out, lanes)
    if lane == 0 and p < count:
        demand[p] = out


@wp.kernel
def diffusion_tick(clock: wp.array(dtype=wp.int32), interval: int, active: wp.array(dtype=wp.int32)):
    """PorousParams.diffusion_interval (one thread): active[0] = 1 in every interval-th substep
    (the diffusion of eqs 8-9 then runs with interval x dt), else 0; clock[0] counts the
    substeps since the last diffusion."""
    c = clock[0] + 1
    if c >= interval:
        c = 0
        active[0] = 1
    else:
        active[0] = 0
    clock[0] = c


@wp.func
def _exchange_pair(p: int, j: int, pore_x: wp.array(dtype=wp.vec3), pore_sat: wp.array(dtype=wp.float32),
                   pore_volume: wp.array(dtype=wp.float32), pore_mass: wp.array(dtype=wp.float64),
                   demand: wp.array(dtype=wp.float64), h: float, k_d: float, eta: float, gdir: wp.vec3, dt: float,
                   delta: wp.float64):
    """delta + pore p's net inflow from pore j (eq 9: both pores evaluate the pair as (lo, hi),
    so the flux is the same number with opposite signs; the donor's flows scaled by
    min(1, m_donor / demand_donor))."""
    lo = wp.min(p, j)
    hi = wp.max(p, j)
    g = diffusion_rate(pore_x[lo], pore_x[hi], pore_sat[lo], pore_sat[hi],
                       pore_volume[lo], pore_volume[hi], h, k_d, eta, gdir, dt)
    if g == 0.0:
        return delta
    donor = lo
    sgn = wp.float64(-1.0)  # flow leaves lo
    if g > 0.0:
        donor = hi
        sgn = wp.float64(1.0)  # flow enters lo
    md = pore_mass[donor]
    lam = wp.float64(1.0)
    dd = demand[donor]
    if dd > md:
        lam = md / dd
    flux = wp.float64(wp.abs(g)) * md * lam  # eq 8, one direction of the pair
    if p == lo:
        delta += sgn * flux
    else:
        delta -= sgn * flux
    return delta


@wp.func
def _exchange_cell(p: int, cc: wp.vec3i, pore_x: wp.array(dtype=wp.vec3), pore_sat: wp.array(dtype=wp.float32),
                   pore_volume: wp.array(dtype=wp.float32), pore_mass: wp.array(dtype=wp.float64),
                   demand: wp.array(dtype=wp.float64), pore_grid: GridView, h: float, k_d: float, eta: float,
                   gdir: wp.vec3, dt: float, delta: wp.float64):
    """`diffusion_exchange` over the pores of one grid cell cc: delta + p's net inflow from them."""
    b = grid_hash(cc, pore_grid.mask)
    for q in range(pore_grid.cell_start[b], pore_grid.cell_end[b]):
        j = pore_grid.sorted_index[q]
        if j == p:
            continue
        xj = pore_x[j]
        if not same_cell(xj, cc, pore_grid.inv_cell_size):
            continue
        delta = _exchange_pair(p, j, pore_x, pore_sat, pore_volume, pore_mass, demand, h, k_d, eta, gdir, dt, delta)
    return delta


@wp.func
def _exchange_walk(p: int, pore_x: wp.array(dtype=wp.vec3), pore_sat: wp.array(dtype=wp.float32),
                   pore_volume: wp.array(dtype=wp.float32), pore_mass: wp.array(dtype=wp.float64),
                   demand: wp.array(dtype=wp.float64), pore_grid: GridView, h: float, k_d: float, eta: float,
                   gdir: wp.vec3, dt: float):
    """Pore p's net inflow in this sub-step, over the 27 grid cells around it in order."""
    delta = wp.float64(0.0)
    c = grid_cell(pore_x[p], pore_grid.inv_cell_size)
    for nb in range(27):
        delta = _exchange_cell(p, neighbor_cell(c, nb), pore_x, pore_sat, pore_volume, pore_mass, demand, pore_grid,
                               h, k_d, eta, gdir, dt, delta)
    return delta


@wp.func
def _exchange_to_nodes(p: int, delta: wp.float64, pore_mass: wp.array(dtype=wp.float64),
                       pore_nodes: wp.array(dtype=wp.vec3i), pore_wd: wp.array(dtype=wp.vec3d),
                       node_snap: wp.array(dtype=wp.float64), node_wsum: wp.array(dtype=wp.float64),
                       node_mass: wp.array(dtype=wp.float64)):
    """Gains to the nodes by w (eq 5); losses charged in proportion to what they lent (eq 7 split)."""
    if delta == wp.float64(0.0):
        return
    n = pore_nodes[p]
    w = pore_wd[p]
    mp = pore_mass[p]
    if delta > wp.float64(0.0) or mp <= wp.float64(0.0):
        for k in range(3):
            wp.atomic_add(node_mass, n[k], w[k] * delta)  # eq 5
    else:
        for k in range(3):
            ws = node_wsum[n[k]]
            if ws > wp.float64(0.0):
                wp.atomic_add(node_mass, n[k], delta * (w[k] * node_snap[n[k]] / ws) / mp)


@wp.kernel
def diffusion_exchange(
    pore_x: wp.array(dtype=wp.vec3),
    pore_sat: wp.array(dtype=wp.float32),
    pore_volume: wp.array(dtype=wp.float32),
    pore_mass: wp.array(dtype=wp.float64),
    demand: wp.array(dtype=wp.float64),
    pore_grid: GridView,
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_wd: wp.array(dtype=wp.vec3d),
    node_snap: wp.array(dtype=wp.float64),
    node_wsum: wp.array(dtype=wp.float64),
    h: float,
    k_d: float,
    eta: float,
    gdir: wp.vec3,
    dt: float,
    active: wp.array(dtype=wp.int32),
    node_mass: wp.array(dtype=wp.float64),
):
    """Eq 9: dm_p = sum_j (flow in from j - flow out to j), each pair evaluated in the same
    (lower index, higher index) order by both pores so dm_j = -dm_i bit for bit; the donor's
    flows are scaled by min(1, m_donor / demand_donor) so no pore (hence no node) goes
    negative. Gains go to the nodes by w (eq 5); losses are charged to the nodes in proportion
    to what they lent the pore (eq 7 split). `diffusion_exchange_coop`: the same with a block
    of lanes per pore."""
    p = wp.tid()
    if active[0] == 0:  # (PorousParams.diffusion_interval: not this substep)
        return
    delta = _exchange_walk(p, pore_x, pore_sat, pore_volume, pore_mass, demand, pore_grid, h, k_d, eta, gdir, dt)
    _exchange_to_nodes(p, delta, pore_mass, pore_nodes, pore_wd, node_snap, node_wsum, node_mass)


@wp.kernel
def diffusion_exchange_coop(
    pore_x: wp.array(dtype=wp.vec3),
    pore_sat: wp.array(dtype=wp.float32),
    pore_volume: wp.array(dtype=wp.float32),
    pore_mass: wp.array(dtype=wp.float64),
    demand: wp.array(dtype=wp.float64),
    pore_grid: GridView,
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_wd: wp.array(dtype=wp.vec3d),
    node_snap: wp.array(dtype=wp.float64),
    node_wsum: wp.array(dtype=wp.float64),
    h: float,
    k_d: float,
    eta: float,
    gdir: wp.vec3,
    dt: float,
    active: wp.array(dtype=wp.int32),
    node_mass: wp.array(dtype=wp.float64),
):
    """`diffusion_exchange` with one block of lanes per pore (as diffusion_demand_coop)."""
    p, lane = wp.tid()
    if active[0] == 0:  # (PorousParams.diffusion_interval: not this substep)
        return
    delta = wp.float64(0.0)
    c = grid_cell(pore_x[p], pore_grid.inv_cell_size)
    for nb in range(lane, 27, wp.block_dim()):
        delta = _exchange_cell(p, neighbor_cell(c, nb), pore_x, pore_sat, pore_volume, pore_mass, demand, pore_grid,
                               h, k_d, eta, gdir, dt, delta)
    total = wp.tile_sum(wp.tile(delta))
    if lane == 0:
        _exchange_to_nodes(p, total[0], pore_mass, pore_nodes, pore_wd, node_snap, node_wsum, node_mass)


@wp.kernel
def diffusion_exchange_laned(
    pore_x: wp.array(dtype=wp.vec3),
    pore_sat: wp.array(dtype=wp.float32),
    pore_volume: wp.array(dtype=wp.float32),
    pore_mass: wp.array(dtype=wp.float64),
    demand: wp.array(dtype=wp.float64),
    pore_grid: GridView,
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_wd: wp.array(dtype=wp.vec3d),
    node_snap: wp.array(dtype=wp.float64),
    node_wsum: wp.array(dtype=wp.float64),
    h: float,
    k_d: float,
    eta: float,
    gdir: wp.vec3,
    dt: float,
    active: wp.array(dtype=wp.int32),
    count: int,
    lanes: int,
    node_mass: wp.array(dtype=wp.float64),
):
    """`diffusion_exchange` with `lanes` threads of a warp per pore (as pore_flow_laned)."""
    if active[0] == 0:  # (the same for every thread)
        return
    tid = wp.tid()
    p = tid // lanes
    lane = tid - p * lanes
    delta = wp.float64(0.0)
    if p < count:
        c = grid_cell(pore_x[p], pore_grid.inv_cell_size)
        for nb in range(lane, 27, lanes):
            delta = _exchange_cell(p, neighbor_cell(c, nb), pore_x, pore_sat, pore_volume, pore_mass, demand,
                                   pore_grid, h, k_d, eta, gdir, dt, delta)
    delta = lane_sum_f64(delta, lanes)
    if lane == 0 and p < count:
        _exchange_to_nodes(p, delta, pore_mass, pore_nodes, pore_wd, node_snap, node_wsum, node_mass)


# --------------------------------------------------------------------------------------
# Pore pair lists for the diffusion (CouplingParams.pore_pair_lists): the pairs within
# h (1 + skin), kept while no pore has moved more than skin h / 2 since they were listed
# (Verlet lists), each pore's partners in ascending index order
# --------------------------------------------------------------------------------------
@wp.kernel
def pore_pairs_check(pore_x: wp.array(dtype=wp.vec3), x_ref: wp.array(dtype=wp.vec3), half_skin_sq: float,
                     need: wp.array(dtype=wp.int32)):
    """need[0] = 1 when some pore moved more than half the skin since the lists were built:
    two pores that were farther apart than h (1 + skin) may now be closer than h."""
    p = wp.tid()
    if wp.length_sq(pore_x[p] - x_ref[p]) > half_skin_sq:
        need[0] = 1


@wp.kernel
def build_pore_pairs(
    pore_x: wp.array(dtype=wp.vec3),
    pore_grid: GridView,
    radius: float,
    reach: int,
    cap: int,
    stride: int,
    need: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    pairs: wp.array(dtype=wp.int32),
    x_ref: wp.array(dtype=wp.vec3),
    overflow: wp.array(dtype=wp.int32),
):
    """Where need[0] != 0: the pores j != p with |x_p - x_j| < radius (= h (1 + skin)), over
    the (2 reach + 1)^3 grid cells around p (reach = ceil(radius / cell)), kept in ascending
    index order in pairs[k * stride + p], k < min(count, cap); count[p] is the uncapped
    number (a pore with more than cap partners is walked on the grid instead), x_ref[p]
    the position they were listed at. The ascending order makes the sums of a pore the same
    whenever its lists were built (a resumed shot repeats a continuous one bit for bit)."""
    p = wp.tid()
    if need[0] == 0:
        return
    xp = pore_x[p]
    c = grid_cell(xp, pore_grid.inv_cell_size)
    n = int(0)
    r2 = radius * radius
    for dz in range(-reach, reach + 1):
        for dy in range(-reach, reach + 1):
            for dx in range(-reach, reach + 1):
                cc = wp.vec3i(c[0] + dx, c[1] + dy, c[2] + dz)
                b = grid_hash(cc, pore_grid.mask)
                for q in range(pore_grid.cell_start[b], pore_grid.cell_end[b]):
                    j = pore_grid.sorted_index[q]
                    if j == p:
                        continue
                    xj = pore_x[j]
                    if not same_cell(xj, cc, pore_grid.inv_cell_size):
                        continue
                    if wp.length_sq(xp - xj) >= r2:
                        continue
                    if n < cap:  # insertion into the ascending list
                        k = n
                        while k > 0:
                            prev = pairs[(k - 1) * stride + p]
                            if prev < j:
                                break
                            pairs[k * stride + p] = prev
                            k -= 1
                        pairs[k * stride + p] = j
                    n += 1
    count[p] = n
    if n > cap:
        wp.atomic_max(overflow, 0, n)
    x_ref[p] = xp


@wp.kernel
def pore_pairs_built(need: wp.array(dtype=wp.int32), builds: wp.array(dtype=wp.int32)):
    """After a rebuild (one thread): clear the flag, count the build."""
    if need[0] != 0:
        builds[0] = builds[0] + 1
    need[0] = 0


@wp.kernel
def diffusion_demand_listed(
    pore_x: wp.array(dtype=wp.vec3),
    pore_sat: wp.array(dtype=wp.float32),
    pore_volume: wp.array(dtype=wp.float32),
    pore_mass: wp.array(dtype=wp.float64),
    pore_grid: GridView,
    pair_count: wp.array(dtype=wp.int32),
    pairs: wp.array(dtype=wp.int32),
    stride: int,
    cap: int,
    h: float,
    k_d: float,
    eta: float,
    gdir: wp.vec3,
    dt: float,
    active: wp.array(dtype=wp.int32),
    demand: wp.array(dtype=wp.float64),
):
    """`diffusion_demand` over pore p's listed partners (a superset of those within h: the
    others have G = 0 and add nothing), in ascending index order; a pore whose list
    overflowed walks the grid."""
    p = wp.tid()
    if active[0] == 0:  # (PorousParams.diffusion_interval: not this substep)
        return
    n = pair_count[p]
    if n > cap:
        demand[p] = _demand_walk(p, pore_x, pore_sat, pore_volume, pore_mass, pore_grid, h, k_d, eta, gdir, dt)
        return
    out = wp.float64(0.0)
    for k in range(n):
        out = _demand_pair(p, pairs[k * stride + p], pore_x, pore_sat, pore_volume, pore_mass, h, k_d, eta, gdir,
                           dt, out)
    demand[p] = out


@wp.kernel
def diffusion_exchange_listed(
    pore_x: wp.array(dtype=wp.vec3),
    pore_sat: wp.array(dtype=wp.float32),
    pore_volume: wp.array(dtype=wp.float32),
    pore_mass: wp.array(dtype=wp.float64),
    demand: wp.array(dtype=wp.float64),
    pore_grid: GridView,
    pair_count: wp.array(dtype=wp.int32),
    pairs: wp.array(dtype=wp.int32),
    stride: int,
    cap: int,
    pore_nodes: wp.array(dtype=wp.vec3i),
    pore_wd: wp.array(dtype=wp.vec3d),
    node_snap: wp.array(dtype=wp.float64),
    node_wsum: wp.array(dtype=wp.float64),
    h: float,
    k_d: float,
    eta: float,
    gdir: wp.vec3,
    dt: float,
    active: wp.array(dtype=wp.int32),
    node_mass: wp.array(dtype=wp.float64),
):
    """`diffusion_exchange` over pore p's listed partners (as diffusion_demand_listed)."""
    p = wp.tid()
    if active[0] == 0:  # (PorousParams.diffusion_interval: not this substep)
        return
    n = pair_count[p]
    if n > cap:
        delta = _exchange_walk(p, pore_x, pore_sat, pore_volume, pore_mass, demand, pore_grid, h, k_d, eta, gdir, dt)
    else:
        delta = wp.float64(0.0)
        for k in range(n):
            delta = _exchange_pair(p, pairs[k * stride + p], pore_x, pore_sat, pore_volume, pore_mass, demand, h,
                                   k_d, eta, gdir, dt, delta)
    _exchange_to_nodes(p, delta, pore_mass, pore_nodes, pore_wd, node_snap, node_wsum, node_mass)


# --------------------------------------------------------------------------------------
# Wet weight (issue 4, item 7)
# --------------------------------------------------------------------------------------
@wp.kernel
def write_cloth_wetness(
    node_mass: wp.array(dtype=wp.float64),
    node_max_mass: wp.array(dtype=wp.float64),
    pending: wp.array(dtype=wp.float64),
    pore_w: wp.array(dtype=wp.vec3),
    node_pore_start: wp.array(dtype=wp.int32),
    node_pore: wp.array(dtype=wp.int32),
    cloth_liquid_mass: wp.array(dtype=wp.float32),
    cloth_saturation: wp.array(dtype=wp.float32),
):
    """node_liquid_mass (PD uses solid + liquid every substep): the node's liquid, plus the
    hanging drops of its pore particles by w (wet weight; gathered in increasing pore order);
    node_saturation (eq 2)."""
    n = wp.tid()
    m = node_mass[n]
    wet = wp.float32(wp.max(m, wp.float64(0.0)))
    for q in range(node_pore_start[n], node_pore_start[n + 1]):
        code = node_pore[q]
        p = code // 3
        mp = pending[p]
        if mp > wp.float64(0.0):
            wet = wet + pore_w[p][code - 3 * p] * wp.float32(mp)
    cloth_liquid_mass[n] = wet
    mx = node_max_mass[n]
    if mx > wp.float64(0.0):
        cloth_saturation[n] = wp.float32(m / mx)
    else:
        cloth_saturation[n] = 0.0
