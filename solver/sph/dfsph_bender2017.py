"""Divergence-free SPH (DFSPH) of Bender & Koschier 2017, "Divergence-Free SPH for
Incompressible and Viscous Fluids" (IEEE TVCG 23(3)), with mixed particle masses / radii
(Adams et al. 2007: h_ij = (h_i + h_j) / 2) and Akinci 2012 boundaries.

Notation (per fluid particle i; j fluid neighbours, b boundary neighbours):
  V_j = m_j / rho0 (fluid volume at rest density), V_b = Akinci volume,
  grad W_ij = grad_i W(x_i - x_j, h_ij).
  Density ratio        rho^_i = V_i W(0, h_i) + sum_j V_j W_ij + sum_b V_b W_ib,  rho_i = rho0 rho^_i.
  Density-ratio rate   D_i = sum_j V_j (v_i - v_j) . grad W_ij + sum_b V_b (v_i - v_b) . grad W_ib
                       (continuity equation, SPH form) [1/s].
  Pressure update      v_i -= dt [ sum_j V_j (k_i + k_j) grad W_ij + sum_b V_b k_i grad W_ib ]
                       (the paper's symmetric pressure acceleration with k = p / rho^2 rho0,
                       boundary pressure mirrored into k_i; conserves momentum between fluid
                       particles of any masses because m_i V_j = m_j V_i).
  Factor (the paper's alpha_i, in volume form; exact Jacobi diagonal for mixed masses)
                       alpha_i = 1 / ( |sum_j V_j grad W_ij + sum_b V_b grad W_ib|^2
                                       + V_i sum_j V_j |grad W_ij|^2 ).
  Divergence-free solve (BK17 Alg. 2): per Jacobi iteration
                       dk^v_i = max(D_i, 0) alpha_i / dt   (0 where i has < 20 neighbours),
                       v updated with dk^v, k^v += dk^v, until
                       avg(max(D_i, 0)) dt <= divergence_tolerance.
  Constant-density solve (BK17 Alg. 3): rho*_i = rho^_i + dt D_i,
                       dk_i = (max(rho*_i, 1) - 1) alpha_i / dt^2, v updated, k += dk, until
                       avg(max(rho*_i - 1, 0)) <= density_tolerance.
  The constant-density loop also continues while a single particle's error exceeds 10x the
  tolerance (`LiquidParams.density_particle_bound`): the average over all particles would
  otherwise let the few particles of an impact stay compressed (10 000 particles hitting a
  sheet: the contact layer is < 5 % of them). The divergence-free loop stops on the average
  alone, as in BK17 (`LiquidParams.divergence_particle_bound`, default 0: until the fourteenth
  session it had the same bound: in fig3_full's jet 9.4 divergence iterations per substep
  against 2.1, which saved the density solve 3.2 of its 10.5; 5 % of the frame, H200).

This is term by term the reference implementation, SPlisHSPlasH's `TimeStepDFSPH`
(`computeDFSPHFactor`: the boundary enters the gradient sum of alpha but not the sum of
squares; `computeDensityAdv` / `computeDensityChange`: densityAdv clamped to >= 1 / >= 0;
`pressureSolveIteration` / `divergenceSolveIteration`: unrelaxed Jacobi increments that are
never negative, neighbour-deficient particles skipped in the divergence solve;
`computePressureAccel`: the boundary mirrors k_i with factor 1 and gets the reaction
-m_i a_ib). Warm start as there: each solve starts with `WARM_START_FACTOR` = 0.5 times the
previous step's accumulated k (k^v) of the particles whose predicted density (density rate)
is still above rest, 0 elsewhere; the solver then rebuilds the rest.

Why the increments are one-sided and unrelaxed (measured on the hydrostatic tank of
tests/test_sph_liquid.py): a two-sided projected Jacobi (k_i <- max(k_i + omega alpha_i r_i,
0)) is the exact LCP iteration but diverges for omega >= 0.8 (largest eigenvalue of D^-1 A
~2.5) and at omega = 0.7 the tank floor carried 1.56x the weight; omega = 0.5 converged but
left twice the density error (0.24 % vs 0.11 %) and twice the velocity noise of the
reference scheme at the same tolerance. The one-sided iteration is monotone (k only grows
within a step), so it cannot diverge; an over-push decays through the 0.5 warm start.

The constant-density k relates to pressure by p_i = rho0 k_i rho^_i^2 [Pa] (k has units
m^2/s^2; hydrostatics: k = g depth).

Reaction forces: every velocity change a boundary particle b causes on fluid particle i is
accumulated, with the opposite sign, into `boundary_force[b]` [N] (atomic adds); for pore
particles this is the coupling force the cloth receives.

The iteration loops live on the device: `begin_solve` and `check_convergence` keep the
iteration count, the residuals and the loop flag in device arrays, and the residual /
apply kernels do nothing once the flag is down, so the loop is `wp.capture_while` in a graph
(or a fixed number of passes) with the same result as a host loop that checks every
iteration.
"""

from __future__ import annotations

import warp as wp
from ..build_options import module_options

from ..lanes import lane_sum_float, lane_sum_vec3
from ..slots import SLOTS, slot
from .kernels import cubic_grad_w, cubic_w, cubic_w0
from .surface_tension_akinci2013 import adhesion_a, cohesion_c
from .viscosity_xsph import xsph_boundary_term, xsph_term

wp.set_module_options(module_options("sph"))  # forward-only kernels; fast math per WICK_FAST_MATH

WARM_START_FACTOR = 0.5
"""Fraction of the previous step's accumulated k (and k^v) used as the initial guess [-]."""

__all__ = ["WARM_START_FACTOR", "FluidView", "BoundaryView", "NeighborView", "compute_support",
           "compute_density_alpha_laned", "compute_divergence_residual", "compute_density_residual",
           "apply_pressure", "warm_start_divergence_laned", "warm_start_density_laned", "begin_solve",
           "check_convergence", "compute_normals_laned",
           "compute_non_pressure_accel_laned", "predict_velocity", "advect"]


@wp.struct
class FluidView:
    x: wp.array(dtype=wp.vec3)
    """Positions [m]."""
    v: wp.array(dtype=wp.vec3)
    """Velocities [m/s]."""
    mass: wp.array(dtype=wp.float32)
    """Masses [kg]."""
    h: wp.array(dtype=wp.float32)
    """Support radii h = 4 r [m]."""
    xh: wp.array(dtype=wp.vec4)
    """(x, h) of each particle in one 16-byte word [m], vec4[capacity], written by
    `compute_support` at the start of the step (x and h do not change until `advect`): the
    neighbour loops read a neighbour's position and support with one 128-bit load instead of
    four 32-bit ones."""
    vv: wp.array(dtype=wp.vec4)
    """(v_i, V_i = m_i / rho0) of each particle in one 16-byte word [m/s, m^3], vec4[capacity],
    written by `compute_support` at the start of the step and kept with v by every kernel that
    changes v until the last residual (the pressure increments, `predict_velocity`): the
    residuals read a neighbour's velocity and volume with one aligned 128-bit load instead of
    a 12-byte and a 4-byte one. The same values, so the same sums."""
    density: wp.array(dtype=wp.float32)
    """Densities [kg/m^3]."""
    alpha: wp.array(dtype=wp.float32)
    """DFSPH factor alpha [m^2]."""
    count: wp.array(dtype=wp.int32)
    """Active count, int32[1]."""


@wp.struct
class BoundaryView:
    x: wp.array(dtype=wp.vec3)
    v: wp.array(dtype=wp.vec3)
    volume: wp.array(dtype=wp.float32)
    xv: wp.array(dtype=wp.vec4)
    """(x, volume) of each boundary particle in one 16-byte word [m, m^3], vec4[B], packed by
    the liquid solver after the boundary is updated (`pack_boundary`): the fluid-boundary
    loops read both with one 128-bit load."""
    force: wp.array(dtype=wp.vec3)
    """Reaction force of the liquid on each boundary particle [N], vec3[B] (float atomics)."""
    force_fixed: wp.array(dtype=wp.int64)
    """The same in fixed point, FORCE_FIXED_SCALE units per newton, int64[3 B]; used instead
    of `force` when `fixed` != 0 (deterministic mode), else one element."""
    fixed: int
    """1: the reactions add up in `force_fixed` (integer atomics, exact in any order)."""
    h: float
    """Support of boundary particles h0 [m]."""


FORCE_FIXED_SCALE = wp.constant(4294967296.0)
"""2^32 fixed-point units per newton of `BoundaryView.force_fixed` [1/N]: a resolution of
2.3e-10 N (a cloth node of fig1_full weighs 2e-4 N) and a range of +-2.1e9 N per boundary
particle. A float32 force of 2^-8 N or more times 2^32 is an integer already, so the
conversion loses nothing beyond float32's own rounding there."""


@wp.func
def add_boundary_force(B: BoundaryView, b: int, f: wp.vec3):
    """B.force[b] += f: a float atomic add, or with B.fixed three int64 atomic adds.

    Warp's deterministic mode makes a float atomic add a record that is sorted and summed
    after the kernel, in a buffer of one record per liquid slot for a site in a loop over the
    boundary neighbours, which dense boundary contact overflows (dropped records, silently
    inside a CUDA graph; docs/reliability.md). Integer additions give the same sum in any
    order, so the liquid solver switches to them in that mode: exact, no buffers, no sort."""
    if B.fixed != 0:
        for k in range(3):
            wp.atomic_add(B.force_fixed, 3 * b + k, wp.int64(f[k] * FORCE_FIXED_SCALE))
    else:
        wp.atomic_add(B.force, b, f)


@wp.func
def fixed_boundary_force(force_fixed: wp.array(dtype=wp.int64), b: int):
    """force_fixed[3 b .. 3 b + 2] / FORCE_FIXED_SCALE: boundary particle b's reaction in
    newtons from its fixed-point sums [N]."""
    inv = wp.float64(1.0) / wp.float64(FORCE_FIXED_SCALE)
    return wp.vec3(wp.float32(wp.float64(force_fixed[3 * b]) * inv),
                   wp.float32(wp.float64(force_fixed[3 * b + 1]) * inv),
                   wp.float32(wp.float64(force_fixed[3 * b + 2]) * inv))


@wp.kernel
def boundary_force_from_fixed(force_fixed: wp.array(dtype=wp.int64), force: wp.array(dtype=wp.vec3)):
    """force[b] = force_fixed[3 b .. 3 b + 2] / FORCE_FIXED_SCALE, after the reactions of a
    step are in and before anything reads them (the liquid solver clears both at the start of
    the step)."""
    b = wp.tid()
    force[b] = fixed_boundary_force(force_fixed, b)


@wp.struct
class NeighborView:
    """Fluid-fluid (f) and fluid-boundary (b) lists of solver/neighbors.py: the k-th
    neighbour of particle i is list[k * stride + i] (column-major: coalesced across threads)."""

    f_count: wp.array(dtype=wp.int32)
    f_list: wp.array(dtype=wp.int32)
    f_stride: int
    b_count: wp.array(dtype=wp.int32)
    b_list: wp.array(dtype=wp.int32)
    b_stride: int


@wp.kernel
def compute_support(radius: wp.array(dtype=wp.float32), count: wp.array(dtype=wp.int32),
                    support_per_radius: float, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                    mass: wp.array(dtype=wp.float32), rho0: float, h: wp.array(dtype=wp.float32),
                    xh: wp.array(dtype=wp.vec4), vv: wp.array(dtype=wp.vec4)):
    """h_i = support_per_radius r_i, xh_i = (x_i, h_i) (FluidView.xh) and vv_i = (v_i,
    m_i / rho0) (FluidView.vv)."""
    i = wp.tid()
    if i >= count[0]:
        return
    hi = support_per_radius * radius[i]
    h[i] = hi
    xi = x[i]
    xh[i] = wp.vec4(xi[0], xi[1], xi[2], hi)
    vi = v[i]
    vv[i] = wp.vec4(vi[0], vi[1], vi[2], mass[i] / rho0)


@wp.func
def put_dk(F: FluidView, dk: wp.array(dtype=wp.vec2), i: int, value: float):
    """dk_i = value, stored as (dk_i, V_i) (V_i = FluidView.vv's volume): the pressure
    increment reads a neighbour's dk and volume with one 8-byte load."""
    dk[i] = wp.vec2(value, F.vv[i][3])


@wp.func
def set_velocity(F: FluidView, i: int, vi: wp.vec3):
    """v_i = vi, in F.v and in F.vv (its volume kept)."""
    F.v[i] = vi
    F.vv[i] = wp.vec4(vi[0], vi[1], vi[2], F.vv[i][3])


@wp.kernel
def pack_boundary(x: wp.array(dtype=wp.vec3), volume: wp.array(dtype=wp.float32), xv: wp.array(dtype=wp.vec4)):
    """xv_b = (x_b, V_b) (BoundaryView.xv)."""
    b = wp.tid()
    xb = x[b]
    xv[b] = wp.vec4(xb[0], xb[1], xb[2], volume[b])


@wp.func
def pos(q: wp.vec4):
    """The position part of an xh word [m]."""
    return wp.vec3(q[0], q[1], q[2])


@wp.func
def density_rate_part(i: int, lane: int, lanes: int, F: FluidView, B: BoundaryView, N: NeighborView, rho0: float):
    """Lane `lane`'s share of D_i (density_rate): neighbours lane, lane + lanes, ..."""
    qi = F.xh[i]
    xi = pos(qi)
    vi = F.v[i]
    hi = qi[3]
    s = float(0.0)
    for k in range(lane, N.f_count[i], lanes):
        j = N.f_list[k * N.f_stride + i]
        qj = F.xh[j]
        hij = 0.5 * (hi + qj[3])
        uj = F.vv[j]  # (v_j, V_j = m_j / rho0)
        s += uj[3] * wp.dot(vi - pos(uj), cubic_grad_w(xi - pos(qj), hij))
    for k in range(lane, N.b_count[i], lanes):
        b = N.b_list[k * N.b_stride + i]
        hib = 0.5 * (hi + B.h)
        qb = B.xv[b]
        s += qb[3] * wp.dot(vi - B.v[b], cubic_grad_w(xi - pos(qb), hib))
    return s


@wp.func
def density_rate(i: int, F: FluidView, B: BoundaryView, N: NeighborView, rho0: float):
    """D_i = sum_j V_j (v_i - v_j) . grad W_ij + sum_b V_b (v_i - v_b) . grad W_ib [1/s]."""
    return density_rate_part(i, 0, 1, F, B, N, rho0)


ERR_SLOTS = SLOTS
"""Words of the residual sums err_sum / err_max: particle i adds to word slot(i) = i mod
ERR_SLOTS (solver/slots.py: the 32 lanes of a warp to 32 words of one cache line);
`check_convergence` reduces them. With one word, every particle's atomic add went to the
same address, one after another."""


@wp.kernel
def compute_divergence_residual(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                                dt: float, min_neighbors: int,
                                n_neighbors: wp.array(dtype=wp.int32),
                                dk: wp.array(dtype=wp.vec2),
                                err_sum: wp.array(dtype=wp.float32),
                                err_max: wp.array(dtype=wp.float32),
                                active: wp.array(dtype=wp.int32)):
    """Divergence-free solve, one Jacobi step (BK17 Alg. 2, SPlisHSPlasH
    `divergenceSolveIteration`): dk_i = max(D_i, 0) alpha_i / dt. Only compression is
    corrected; particles with fewer than `min_neighbors` fluid + boundary neighbours
    (free surface) get no correction. err_sum += max(D_i, 0) [1/s].
    Does nothing when active[0] == 0 (the solve has stopped: see `check_convergence`)."""
    i = wp.tid()
    if i >= F.count[0] or active[0] == 0:
        return
    a = F.alpha[i]
    if n_neighbors[i] < min_neighbors or a <= 0.0:
        put_dk(F, dk, i, 0.0)
        return
    divergence_increment(F, i, density_rate(i, F, B, N, rho0), a, dt, dk, err_sum, err_max)


@wp.func
def density_ratio_after(i: int, F: FluidView, rho0: float, dt: float, rate: float,
                        drip_age: wp.array(dtype=wp.float32), drip_limit_age: float):
    """rho*_i / rho0 = rho^_i + dt D_i for a given D_i = `rate` (predicted_density_ratio)."""
    rho_hat = F.density[i] / rho0
    age = drip_age[i]
    if age >= 0.0 and age < drip_limit_age:
        rho_hat = wp.min(rho_hat, 1.0)
    return rho_hat + dt * rate


@wp.func
def divergence_increment(F: FluidView, i: int, rate: float, alpha: float, dt: float, dk: wp.array(dtype=wp.vec2),
                         err_sum: wp.array(dtype=wp.float32), err_max: wp.array(dtype=wp.float32)):
    """dk_i = max(D_i, 0) alpha_i / dt, and max(D_i, 0) into the residual sums (BK17 Alg. 2)."""
    r = wp.max(rate, 0.0)
    put_dk(F, dk, i, r * alpha / dt)
    if r > 0.0:  # spread over ERR_SLOTS words: one word for all particles serialised
        wp.atomic_add(err_sum, slot(i), r)
        wp.atomic_max(err_max, slot(i), r)


@wp.func
def density_increment(F: FluidView, i: int, ratio: float, alpha: float, dt: float, dk: wp.array(dtype=wp.vec2),
                      err_sum: wp.array(dtype=wp.float32), err_max: wp.array(dtype=wp.float32)):
    """dk_i = (max(rho*_i, 1) - 1) alpha_i / dt^2, and max(rho*_i - 1, 0) into the residual
    sums (BK17 Alg. 3)."""
    r = wp.max(ratio - 1.0, 0.0)
    put_dk(F, dk, i, r * alpha / (dt * dt))
    if r > 0.0:
        wp.atomic_add(err_sum, slot(i), r)
        wp.atomic_max(err_max, slot(i), r)


@wp.func
def predicted_density_ratio(i: int, F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                            dt: float, drip_age: wp.array(dtype=wp.float32), drip_limit_age: float):
    """rho*_i / rho0 = rho^_i + dt D_i (BK17 eq. 13). Young drips (0 <= drip_age <
    drip_limit_age) use min(rho^_i, 1): their birth overlap is not corrected at once."""
    return density_ratio_after(i, F, rho0, dt, density_rate(i, F, B, N, rho0), drip_age, drip_limit_age)


@wp.kernel
def compute_density_residual(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                             dt: float,
                             drip_age: wp.array(dtype=wp.float32), drip_limit_age: float,
                             dk: wp.array(dtype=wp.vec2),
                             err_sum: wp.array(dtype=wp.float32),
                             err_max: wp.array(dtype=wp.float32),
                             active: wp.array(dtype=wp.int32)):
    """Constant-density solve, one Jacobi step (BK17 Alg. 3, SPlisHSPlasH
    `pressureSolveIteration` with `densityAdv = max(densityAdv, 1)`):
    dk_i = (max(rho*_i, 1) - 1) alpha_i / dt^2. Only compression is corrected.
    err_sum += max(rho*_i - 1, 0) [-]. Does nothing when active[0] == 0."""
    i = wp.tid()
    if i >= F.count[0] or active[0] == 0:
        return
    a = F.alpha[i]
    if a <= 0.0:
        put_dk(F, dk, i, 0.0)
        return
    density_increment(F, i, predicted_density_ratio(i, F, B, N, rho0, dt, drip_age, drip_limit_age), a, dt, dk,
                      err_sum, err_max)


@wp.func
def pressure_dv_part(i: int, lane: int, lanes: int, F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                     dk: wp.array(dtype=wp.vec2)):
    """Lane `lane` of `lanes`'s share of -[sum_j V_j (dk_i + dk_j) grad W_ij + sum_b V_b dk_i grad W_ib]
    over the neighbours lane, lane + lanes, ... of each list (all of them in order when lanes =
    1), adding each boundary neighbour's reaction m_i dk_i V_b grad W_ib to B.force."""
    ki = dk[i][0]
    qi = F.xh[i]
    xi = pos(qi)
    hi = qi[3]
    dv = wp.vec3(0.0)
    for k in range(lane, N.f_count[i], lanes):
        j = N.f_list[k * N.f_stride + i]
        uj = dk[j]  # (dk_j, V_j = m_j / rho0)
        kj = uj[0]
        if ki != 0.0 or kj != 0.0:
            qj = F.xh[j]
            hij = 0.5 * (hi + qj[3])
            dv -= uj[1] * (ki + kj) * cubic_grad_w(xi - pos(qj), hij)
    if ki != 0.0:
        mi = F.mass[i]
        for k in range(lane, N.b_count[i], lanes):
            b = N.b_list[k * N.b_stride + i]
            hib = 0.5 * (hi + B.h)
            qb = B.xv[b]
            g = qb[3] * ki * cubic_grad_w(xi - pos(qb), hib)
            dv -= g
            add_boundary_force(B, b, mi * g)
    return dv


@wp.kernel
def apply_pressure(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float, dt: float,
                   dk: wp.array(dtype=wp.vec2), kappa: wp.array(dtype=wp.float32),
                   live: wp.array(dtype=wp.int32)):
    """v_i -= dt [sum_j V_j (dk_i + dk_j) grad W_ij + sum_b V_b dk_i grad W_ib]; kappa += dk;
    boundary reaction F_b += m_i dk_i V_b grad W_ib (the negated force on i).
    Does nothing when live[0] == 0 (an iteration after the solve stopped)."""
    i = wp.tid()
    if i >= F.count[0] or live[0] == 0:
        return
    dv = pressure_dv_part(i, 0, 1, F, B, N, rho0, dk)
    set_velocity(F, i, F.v[i] + dt * dv)
    kappa[i] = kappa[i] + dk[i][0]


# ---- laned pressure iterations (LiquidParams.solver_lanes): `lanes` threads per particle,
# lane l gathers the neighbours l, l + lanes, ... of each list (the order of the one-thread
# kernels when lanes = 1, which is what the CPU runs: bit for bit), the lanes' partial sums
# are added by warp shuffles (solver/lanes.py), and the particle's first lane writes. Every
# lane of a warp must reach the shuffle, so nothing returns early but on a flag that is the
# same for the whole launch.

@wp.func
def divergence_residual_lane(tid: int, lanes: int, F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                             dt: float, min_neighbors: int, n_neighbors: wp.array(dtype=wp.int32),
                             dk: wp.array(dtype=wp.vec2), err_sum: wp.array(dtype=wp.float32),
                             err_max: wp.array(dtype=wp.float32)):
    """Thread `tid`'s part of a laned divergence residual (compute_divergence_residual_laned and
    its gated form): its lane's share of D_i, the lane sum, and lane 0's increment."""
    i = tid // lanes
    lane = tid - i * lanes
    ok = int(0)
    part = float(0.0)
    if i < F.count[0]:
        if n_neighbors[i] >= min_neighbors and F.alpha[i] > 0.0:
            ok = 1
            part = density_rate_part(i, lane, lanes, F, B, N, rho0)
    rate = lane_sum_float(part, lanes)
    if lane != 0 or i >= F.count[0]:
        return
    if ok == 0:
        put_dk(F, dk, i, 0.0)
        return
    divergence_increment(F, i, rate, F.alpha[i], dt, dk, err_sum, err_max)


@wp.kernel
def compute_divergence_residual_laned(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                                      dt: float, min_neighbors: int,
                                      n_neighbors: wp.array(dtype=wp.int32),
                                      dk: wp.array(dtype=wp.vec2),
                                      err_sum: wp.array(dtype=wp.float32),
                                      err_max: wp.array(dtype=wp.float32),
                                      active: wp.array(dtype=wp.int32), lanes: int):
    """compute_divergence_residual with `lanes` threads per particle (above)."""
    if active[0] == 0:
        return
    divergence_residual_lane(wp.tid(), lanes, F, B, N, rho0, dt, min_neighbors, n_neighbors, dk, err_sum, err_max)


@wp.func
def density_residual_lane(tid: int, lanes: int, F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                          dt: float, drip_age: wp.array(dtype=wp.float32), drip_limit_age: float,
                          dk: wp.array(dtype=wp.vec2), err_sum: wp.array(dtype=wp.float32),
                          err_max: wp.array(dtype=wp.float32)):
    """Thread `tid`'s part of a laned density residual (compute_density_residual_laned and its
    gated form): its lane's share of D_i, the lane sum, and lane 0's increment."""
    i = tid // lanes
    lane = tid - i * lanes
    ok = int(0)
    part = float(0.0)
    if i < F.count[0]:
        if F.alpha[i] > 0.0:
            ok = 1
            part = density_rate_part(i, lane, lanes, F, B, N, rho0)
    rate = lane_sum_float(part, lanes)
    if lane != 0 or i >= F.count[0]:
        return
    if ok == 0:
        put_dk(F, dk, i, 0.0)
        return
    density_increment(F, i, density_ratio_after(i, F, rho0, dt, rate, drip_age, drip_limit_age), F.alpha[i], dt, dk,
                      err_sum, err_max)


@wp.kernel
def compute_density_residual_laned(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                                   dt: float,
                                   drip_age: wp.array(dtype=wp.float32), drip_limit_age: float,
                                   dk: wp.array(dtype=wp.vec2),
                                   err_sum: wp.array(dtype=wp.float32),
                                   err_max: wp.array(dtype=wp.float32),
                                   active: wp.array(dtype=wp.int32), lanes: int):
    """compute_density_residual with `lanes` threads per particle (above)."""
    if active[0] == 0:
        return
    density_residual_lane(wp.tid(), lanes, F, B, N, rho0, dt, drip_age, drip_limit_age, dk, err_sum, err_max)


@wp.kernel
def apply_pressure_laned(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float, dt: float,
                         dk: wp.array(dtype=wp.vec2), kappa: wp.array(dtype=wp.float32),
                         live: wp.array(dtype=wp.int32), lanes: int):
    """apply_pressure with `lanes` threads per particle (above): each lane applies the
    boundary reactions of its own boundary neighbours."""
    if live[0] == 0:
        return
    pressure_increment_laned(wp.tid(), lanes, F, B, N, rho0, dt, dk, kappa)


@wp.func
def pressure_increment_laned(tid: int, lanes: int, F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                             dt: float, dk: wp.array(dtype=wp.vec2), kappa: wp.array(dtype=wp.float32)):
    """Thread `tid`'s part of a laned pressure increment (apply_pressure_laned and its checked
    form): its lane's share of the particle's dv, the lane sum, and lane 0's update."""
    i = tid // lanes
    lane = tid - i * lanes
    dv = wp.vec3(0.0)
    if i < F.count[0]:
        dv = pressure_dv_part(i, lane, lanes, F, B, N, rho0, dk)
    dv = lane_sum_vec3(dv, lanes)
    if lane == 0 and i < F.count[0]:
        set_velocity(F, i, F.v[i] + dt * dv)
        kappa[i] = kappa[i] + dk[i][0]


@wp.kernel
def apply_pressure_normals_laned(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float, dt: float,
                                 dk: wp.array(dtype=wp.vec2), kappa: wp.array(dtype=wp.float32),
                                 live: wp.array(dtype=wp.int32), lanes: int, normal: wp.array(dtype=wp.vec3)):
    """apply_pressure_laned and compute_normals_laned in one pass over the lists
    (LiquidParams.fused_normals), for the divergence solve's warm-start increment: the normals
    read only positions and the densities of step 3, which the solves do not change, so they
    are the ones compute_normals_laned would sum after the solve (the same terms in the same
    order per lane). Does nothing when live[0] == 0 (never, for the warm start)."""
    if live[0] == 0:
        return
    tid = wp.tid()
    i = tid // lanes
    lane = tid - i * lanes
    dv = wp.vec3(0.0)
    n = wp.vec3(0.0)
    hi = float(0.0)
    if i < F.count[0]:
        dv = pressure_dv_part(i, lane, lanes, F, B, N, rho0, dk)
        qi = F.xh[i]
        xi = pos(qi)
        hi = qi[3]
        for k in range(lane, N.f_count[i], lanes):
            j = N.f_list[k * N.f_stride + i]
            qj = F.xh[j]
            hij = 0.5 * (hi + qj[3])
            n += (F.mass[j] / F.density[j]) * cubic_grad_w(xi - pos(qj), hij)
    dv = lane_sum_vec3(dv, lanes)
    n = lane_sum_vec3(n, lanes)
    if lane == 0 and i < F.count[0]:
        set_velocity(F, i, F.v[i] + dt * dv)
        kappa[i] = kappa[i] + dk[i][0]
        normal[i] = hi * n


@wp.kernel
def apply_pressure_laned_checked(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float, dt: float,
                                 dk: wp.array(dtype=wp.vec2), kappa: wp.array(dtype=wp.float32),
                                 err_sum: wp.array(dtype=wp.float32), err_max: wp.array(dtype=wp.float32),
                                 scale: float, tol: float, max_tol: float, it_min: int, it_max: int, slot: int,
                                 iterations: wp.array(dtype=wp.int32), residual: wp.array(dtype=wp.float32),
                                 active: wp.array(dtype=wp.int32), lanes: int):
    """One launch for check_convergence and apply_pressure_laned (any `lanes`, 1 included: the
    one-thread increment's arithmetic), inside a device loop that runs its body only while
    `active` (wp.capture_while: the iteration is live, so the increment is applied): thread 0
    also updates the residuals, the count and the loop flag (convergence_step), which no other
    thread reads."""
    tid = wp.tid()
    pressure_increment_laned(tid, lanes, F, B, N, rho0, dt, dk, kappa)
    if tid == 0:
        convergence_step(err_sum, err_max, F.count, scale, tol, max_tol, it_min, it_max, slot, iterations,
                         residual, active)


# ---- unrolled device loops (LiquidParams.solve_unroll): the later iterations of a loop pass
# run gated. The residual reads the loop flag `active` as the ungated one does (nothing in its
# launch writes it) and its first thread copies it to `live`; the increment and (A6)'s yield
# read `live`, which nothing in their launches writes (the increment's first thread writes
# `active`). So a gated iteration after the solve stopped writes nothing, and one before is
# the ungated iteration, bit for bit.

@wp.kernel
def compute_divergence_residual_gated(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                                      dt: float, min_neighbors: int,
                                      n_neighbors: wp.array(dtype=wp.int32),
                                      dk: wp.array(dtype=wp.vec2),
                                      err_sum: wp.array(dtype=wp.float32),
                                      err_max: wp.array(dtype=wp.float32),
                                      active: wp.array(dtype=wp.int32), lanes: int,
                                      live: wp.array(dtype=wp.int32)):
    """compute_divergence_residual_laned that also copies the loop flag to live[0] (thread 0)."""
    tid = wp.tid()
    if tid == 0:
        live[0] = active[0]
    if active[0] == 0:
        return
    divergence_residual_lane(tid, lanes, F, B, N, rho0, dt, min_neighbors, n_neighbors, dk, err_sum, err_max)


@wp.kernel
def compute_density_residual_gated(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                                   dt: float,
                                   drip_age: wp.array(dtype=wp.float32), drip_limit_age: float,
                                   dk: wp.array(dtype=wp.vec2),
                                   err_sum: wp.array(dtype=wp.float32),
                                   err_max: wp.array(dtype=wp.float32),
                                   active: wp.array(dtype=wp.int32), lanes: int,
                                   live: wp.array(dtype=wp.int32)):
    """compute_density_residual_laned that also copies the loop flag to live[0] (thread 0)."""
    tid = wp.tid()
    if tid == 0:
        live[0] = active[0]
    if active[0] == 0:
        return
    density_residual_lane(tid, lanes, F, B, N, rho0, dt, drip_age, drip_limit_age, dk, err_sum, err_max)


@wp.kernel
def apply_pressure_laned_gated(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float, dt: float,
                               dk: wp.array(dtype=wp.vec2), kappa: wp.array(dtype=wp.float32),
                               err_sum: wp.array(dtype=wp.float32), err_max: wp.array(dtype=wp.float32),
                               scale: float, tol: float, max_tol: float, it_min: int, it_max: int, slot: int,
                               iterations: wp.array(dtype=wp.int32), residual: wp.array(dtype=wp.float32),
                               active: wp.array(dtype=wp.int32), lanes: int, live: wp.array(dtype=wp.int32)):
    """apply_pressure_laned_checked of a gated iteration: nothing when live[0] == 0 (the
    residual before it found the solve stopped)."""
    if live[0] == 0:
        return
    tid = wp.tid()
    pressure_increment_laned(tid, lanes, F, B, N, rho0, dt, dk, kappa)
    if tid == 0:
        convergence_step(err_sum, err_max, F.count, scale, tol, max_tol, it_min, it_max, slot, iterations,
                         residual, active)


@wp.kernel
def warm_start_divergence_laned(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                                factor: float, min_neighbors: int,
                                n_neighbors: wp.array(dtype=wp.int32),
                                kappa_v: wp.array(dtype=wp.float32),
                                dk: wp.array(dtype=wp.vec2), lanes: int):
    """Warm start of the divergence solve: dk = factor * previous k^v where the fluid is
    still compressing (D_i > 0, enough neighbours), else 0; kappa_v = 0 (re-accumulated).
    `lanes` threads per particle (the residuals' lanes; one lane: the one-thread sum)."""
    tid = wp.tid()
    i = tid // lanes
    lane = tid - i * lanes
    ok = int(0)
    part = float(0.0)
    if i < F.count[0]:
        if n_neighbors[i] >= min_neighbors and F.alpha[i] > 0.0:
            ok = 1
            part = density_rate_part(i, lane, lanes, F, B, N, rho0)
    rate = lane_sum_float(part, lanes)
    if lane != 0 or i >= F.count[0]:
        return
    w = float(0.0)
    if ok != 0 and rate > 0.0:
        w = factor * wp.max(kappa_v[i], 0.0)
    put_dk(F, dk, i, w)
    kappa_v[i] = 0.0


@wp.kernel
def warm_start_density_laned(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float, dt: float,
                             factor: float,
                             drip_age: wp.array(dtype=wp.float32), drip_limit_age: float,
                             kappa: wp.array(dtype=wp.float32),
                             dk: wp.array(dtype=wp.vec2), lanes: int):
    """Warm start of the constant-density solve: dk = factor * previous k where the
    predicted density is above rest (rho*_i > 1), else 0; kappa = 0 (re-accumulated).
    `lanes` threads per particle (the residuals' lanes; one lane: the one-thread sum)."""
    tid = wp.tid()
    i = tid // lanes
    lane = tid - i * lanes
    ok = int(0)
    part = float(0.0)
    if i < F.count[0]:
        if F.alpha[i] > 0.0:
            ok = 1
            part = density_rate_part(i, lane, lanes, F, B, N, rho0)
    rate = lane_sum_float(part, lanes)
    if lane != 0 or i >= F.count[0]:
        return
    w = float(0.0)
    if ok != 0:
        if density_ratio_after(i, F, rho0, dt, rate, drip_age, drip_limit_age) > 1.0:
            w = factor * wp.max(kappa[i], 0.0)
    put_dk(F, dk, i, w)
    kappa[i] = 0.0


@wp.kernel
def compute_density_alpha_laned(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                                n_neighbors: wp.array(dtype=wp.int32), lanes: int):
    """rho_i (SPH density with Akinci boundary) and the DFSPH factor alpha_i, with `lanes`
    threads per particle: lane l sums the neighbours l, l + lanes, ... of each list (lane 0
    starting from the particle's own term), the lanes' sums are added by warp shuffles; one
    lane: the sums in list order."""
    tid = wp.tid()
    i = tid // lanes
    lane = tid - i * lanes
    rho_hat = float(0.0)
    grad_sum = wp.vec3(0.0)
    sq_sum = float(0.0)
    nf = int(0)
    nb = int(0)
    if i < F.count[0]:
        qi = F.xh[i]
        xi = pos(qi)
        hi = qi[3]
        Vi = F.mass[i] / rho0
        if lane == 0:
            rho_hat = Vi * cubic_w0(hi)
        nf = N.f_count[i]
        for k in range(lane, nf, lanes):
            j = N.f_list[k * N.f_stride + i]
            qj = F.xh[j]
            d = xi - pos(qj)
            hij = 0.5 * (hi + qj[3])
            Vj = F.mass[j] / rho0
            rho_hat += Vj * cubic_w(wp.length(d), hij)
            g = cubic_grad_w(d, hij)
            grad_sum += Vj * g
            sq_sum += Vi * Vj * wp.dot(g, g)
        nb = N.b_count[i]
        for k in range(lane, nb, lanes):
            b = N.b_list[k * N.b_stride + i]
            qb = B.xv[b]
            d = xi - pos(qb)
            hib = 0.5 * (hi + B.h)
            Vb = qb[3]
            rho_hat += Vb * cubic_w(wp.length(d), hib)
            grad_sum += Vb * cubic_grad_w(d, hib)
    rho_hat = lane_sum_float(rho_hat, lanes)
    grad_sum = lane_sum_vec3(grad_sum, lanes)
    sq_sum = lane_sum_float(sq_sum, lanes)
    if lane != 0 or i >= F.count[0]:
        return
    F.density[i] = rho0 * rho_hat
    den = wp.dot(grad_sum, grad_sum) + sq_sum
    if den > 1.0e-6:
        F.alpha[i] = 1.0 / den
    else:
        F.alpha[i] = 0.0
    n_neighbors[i] = nf + nb


@wp.kernel
def compute_density_alpha_warm_laned(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                                     n_neighbors: wp.array(dtype=wp.int32), lanes: int, factor: float,
                                     min_neighbors: int, kappa_v: wp.array(dtype=wp.float32),
                                     dk: wp.array(dtype=wp.vec2)):
    """compute_density_alpha_laned and warm_start_divergence_laned in one pass over the lists
    (LiquidParams.fused_warm_start): nothing moves between the two (the divergence solve
    starts from the velocities the densities were summed at), and the kernel gradient of each
    pair serves both sums. rho_i, alpha_i and n_neighbors as compute_density_alpha_laned;
    D_i (density_rate_part's sum, the same terms in the same order per lane) for the warm
    start: dk_i = factor * max(k^v_i, 0) where the fluid is compressing (D_i > 0, enough
    neighbours, alpha_i > 0), else 0; kappa_v = 0."""
    tid = wp.tid()
    i = tid // lanes
    lane = tid - i * lanes
    rho_hat = float(0.0)
    grad_sum = wp.vec3(0.0)
    sq_sum = float(0.0)
    rate = float(0.0)
    nf = int(0)
    nb = int(0)
    if i < F.count[0]:
        qi = F.xh[i]
        xi = pos(qi)
        hi = qi[3]
        vi = F.v[i]
        Vi = F.mass[i] / rho0
        if lane == 0:
            rho_hat = Vi * cubic_w0(hi)
        nf = N.f_count[i]
        for k in range(lane, nf, lanes):
            j = N.f_list[k * N.f_stride + i]
            qj = F.xh[j]
            d = xi - pos(qj)
            hij = 0.5 * (hi + qj[3])
            Vj = F.mass[j] / rho0
            rho_hat += Vj * cubic_w(wp.length(d), hij)
            g = cubic_grad_w(d, hij)
            grad_sum += Vj * g
            sq_sum += Vi * Vj * wp.dot(g, g)
            uj = F.vv[j]  # (v_j, V_j = m_j / rho0)
            rate += uj[3] * wp.dot(vi - pos(uj), g)
        nb = N.b_count[i]
        for k in range(lane, nb, lanes):
            b = N.b_list[k * N.b_stride + i]
            qb = B.xv[b]
            d = xi - pos(qb)
            hib = 0.5 * (hi + B.h)
            Vb = qb[3]
            rho_hat += Vb * cubic_w(wp.length(d), hib)
            g = cubic_grad_w(d, hib)
            grad_sum += Vb * g
            rate += Vb * wp.dot(vi - B.v[b], g)
    rho_hat = lane_sum_float(rho_hat, lanes)
    grad_sum = lane_sum_vec3(grad_sum, lanes)
    sq_sum = lane_sum_float(sq_sum, lanes)
    rate = lane_sum_float(rate, lanes)
    if lane != 0 or i >= F.count[0]:
        return
    F.density[i] = rho0 * rho_hat
    den = wp.dot(grad_sum, grad_sum) + sq_sum
    alpha = float(0.0)
    if den > 1.0e-6:
        alpha = 1.0 / den
    F.alpha[i] = alpha
    n_neighbors[i] = nf + nb
    w = float(0.0)
    if nf + nb >= min_neighbors and alpha > 0.0 and rate > 0.0:
        w = factor * wp.max(kappa_v[i], 0.0)
    put_dk(F, dk, i, w)
    kappa_v[i] = 0.0


@wp.kernel
def begin_solve(slot: int, iterations: wp.array(dtype=wp.int32), active: wp.array(dtype=wp.int32),
                live: wp.array(dtype=wp.int32), err_sum: wp.array(dtype=wp.float32),
                err_max: wp.array(dtype=wp.float32)):
    """Start of a solve loop: iterations[slot] = 0, active = live = 1 (a solve runs at least
    one iteration), error sums cleared."""
    iterations[slot] = 0
    active[0] = 1
    live[0] = 1
    for k in range(ERR_SLOTS):
        err_sum[k] = 0.0
        err_max[k] = 0.0


@wp.func
def convergence_step(err_sum: wp.array(dtype=wp.float32), err_max: wp.array(dtype=wp.float32),
                     count: wp.array(dtype=wp.int32), scale: float, tol: float, max_tol: float,
                     it_min: int, it_max: int, slot: int,
                     iterations: wp.array(dtype=wp.int32), residual: wp.array(dtype=wp.float32),
                     active: wp.array(dtype=wp.int32)):
    """check_convergence of an active iteration (the residuals, the count, the loop flag, the
    error sums cleared), for one thread: check_convergence's, or the first thread of the
    checked pressure increment (apply_pressure_laned_checked)."""
    n = wp.max(count[0], 1)
    es = float(0.0)
    em = float(0.0)
    for k in range(ERR_SLOTS):
        es += err_sum[k]
        em = wp.max(em, err_max[k])
        err_sum[k] = 0.0
        err_max[k] = 0.0
    r = scale * es / float(n)
    rm = scale * em
    residual[2 * slot] = r
    residual[2 * slot + 1] = rm
    it = iterations[slot] + 1
    iterations[slot] = it
    cont = int(0)
    if it < it_max and (it < it_min or r > tol or rm > max_tol):
        cont = 1
    active[0] = cont


@wp.kernel
def check_convergence(err_sum: wp.array(dtype=wp.float32), err_max: wp.array(dtype=wp.float32),
                      count: wp.array(dtype=wp.int32), scale: float, tol: float, max_tol: float,
                      it_min: int, it_max: int, slot: int,
                      iterations: wp.array(dtype=wp.int32), residual: wp.array(dtype=wp.float32),
                      active: wp.array(dtype=wp.int32), live: wp.array(dtype=wp.int32)):
    """The loop condition of a solve, on the device (one thread).

    live = active (this iteration's pressure increment is applied iff it was computed);
    when active: residual[2 slot] = scale * err_sum / count (average),
    residual[2 slot + 1] = scale * err_max (largest), iterations[slot] += 1 and
    active = (it < it_max) and (it < it_min or residual > tol or residual_max > max_tol);
    err_sum = err_max = 0 (the ERR_SLOTS words of each). `active` is the `wp.capture_while` condition; with a fixed number
    of passes the residual / apply kernels of the passes after the stop do nothing."""
    a = active[0]
    live[0] = a
    if a == 0:
        return
    convergence_step(err_sum, err_max, count, scale, tol, max_tol, it_min, it_max, slot, iterations, residual, active)


@wp.kernel
def compute_normals_laned(F: FluidView, N: NeighborView, normal: wp.array(dtype=wp.vec3), lanes: int):
    """Akinci 2013 surface normal n_i = h_i sum_j (m_j / rho_j) grad W_ij, with `lanes` threads
    per particle (the pressure iterations' lanes; one lane: the sum in list order)."""
    tid = wp.tid()
    i = tid // lanes
    lane = tid - i * lanes
    n = wp.vec3(0.0)
    hi = float(0.0)
    if i < F.count[0]:
        qi = F.xh[i]
        xi = pos(qi)
        hi = qi[3]
        for k in range(lane, N.f_count[i], lanes):
            j = N.f_list[k * N.f_stride + i]
            qj = F.xh[j]
            hij = 0.5 * (hi + qj[3])
            n += (F.mass[j] / F.density[j]) * cubic_grad_w(xi - pos(qj), hij)
    n = lane_sum_vec3(n, lanes)
    if lane == 0 and i < F.count[0]:
        normal[i] = hi * n


@wp.kernel
def compute_non_pressure_accel_laned(F: FluidView, B: BoundaryView, N: NeighborView, rho0: float,
                                     dt: float, gravity: wp.vec3, xsph: float, gamma: float,
                                     beta: float, normal: wp.array(dtype=wp.vec3),
                                     accel: wp.array(dtype=wp.vec3), lanes: int):
    """a_i = g + XSPH viscosity + Akinci 2013 cohesion/curvature + adhesion to boundary
    (adhesion reactions to boundary_force), with `lanes` threads per particle: lane l takes the
    fluid and boundary neighbours l, l + lanes, ... (lane 0 starting from gravity, and after
    the lanes' fluid sums and the viscosity are added, from their total), each lane applies
    the adhesion reactions of its own boundary neighbours; one lane: the sums in list order."""
    tid = wp.tid()
    i = tid // lanes
    lane = tid - i * lanes
    live = i < F.count[0]
    a = wp.vec3(0.0)
    visc = wp.vec3(0.0)
    xi = wp.vec3(0.0)
    vi = wp.vec3(0.0)
    hi = float(0.0)
    mi = float(0.0)
    if live:
        qi = F.xh[i]
        xi = pos(qi)
        vi = F.v[i]
        hi = qi[3]
        mi = F.mass[i]
        rho_i = F.density[i]
        ni = normal[i]
        if lane == 0:
            a = gravity
        for k in range(lane, N.f_count[i], lanes):
            j = N.f_list[k * N.f_stride + i]
            qj = F.xh[j]
            d = xi - pos(qj)
            r = wp.length(d)
            hij = 0.5 * (hi + qj[3])
            mj = F.mass[j]
            rho_j = F.density[j]
            visc += xsph_term(vi, F.v[j], mj, rho_i, rho_j, r, hij)
            if gamma != 0.0:
                kij = 2.0 * rho0 / (rho_i + rho_j)
                st = -gamma * (ni - normal[j])  # curvature term / m_i
                if r > 1.0e-9:
                    st -= gamma * mj * cohesion_c(r, hij) * (d / r)  # cohesion / m_i
                a += kij * st
    a = lane_sum_vec3(a, lanes)
    visc = lane_sum_vec3(visc, lanes)
    a += (xsph / dt) * visc
    if lane != 0:
        a = wp.vec3(0.0)  # (the total stays with lane 0; the others sum their boundary terms)
    if live and (beta != 0.0 or xsph != 0.0):
        for k in range(lane, N.b_count[i], lanes):
            b = N.b_list[k * N.b_stride + i]
            qb = B.xv[b]
            d = xi - pos(qb)
            r = wp.length(d)
            hib = 0.5 * (hi + B.h)
            f = wp.vec3(0.0)
            if beta != 0.0 and r > 1.0e-9:
                f = -beta * mi * (rho0 * qb[3]) * adhesion_a(r, hib) * (d / r)  # [N]
            if xsph != 0.0:
                # wall friction (Akinci 2012 Sec. 4.2 in XSPH form)
                f += (xsph / dt) * mi * xsph_boundary_term(vi, B.v[b], qb[3], r, hib)
            a += f / mi
            add_boundary_force(B, b, -f)
    a = lane_sum_vec3(a, lanes)
    if lane == 0 and live:
        accel[i] = a


@wp.kernel
def predict_velocity(count: wp.array(dtype=wp.int32), dt: float,
                     accel: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), vv: wp.array(dtype=wp.vec4)):
    """v_i += dt a_i (and vv_i's velocity with it: FluidView.vv)."""
    i = wp.tid()
    if i >= count[0]:
        return
    vi = v[i] + dt * accel[i]
    v[i] = vi
    vv[i] = wp.vec4(vi[0], vi[1], vi[2], vv[i][3])


@wp.kernel
def advect(count: wp.array(dtype=wp.int32), dt: float,
           x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
           radius: wp.array(dtype=wp.float32), mass: wp.array(dtype=wp.float32),
           drip_age: wp.array(dtype=wp.float32), drip_limit_age: float, drip_max_speed: float,
           mesh: wp.uint64, use_domain: int, domain_min: wp.vec3, domain_max: wp.vec3,
           remove_flag: wp.array(dtype=wp.int32), killed_mass: wp.array(dtype=wp.float64),
           killed_count: wp.array(dtype=wp.int32), x_old: wp.array(dtype=wp.vec3),
           v_max: wp.array(dtype=wp.float32)):
    """x += dt v, with: speed cap on young drips; collider contact (no tunnelling and a
    minimum distance r_i / 2 to every collider surface, below which the Akinci boundary loses its
    repulsion: (a) the swept segment is ray-cast against the collider mesh, a hit stops the
    particle before the surface; (b) a particle closer than r_i / 2 to the surface is moved out
    to that distance on the side it came from; both remove the approaching normal velocity
    relative to the surface); removal (flag + killed mass) outside the domain box."""
    i = wp.tid()
    if i >= count[0]:
        return
    vi = v[i]
    age = drip_age[i]
    if age >= 0.0:
        if age < drip_limit_age:
            s = wp.length(vi)
            if s > drip_max_speed:
                vi = vi * (drip_max_speed / s)
        drip_age[i] = age + dt
    xi = x[i]
    x_old[i] = xi
    disp = dt * vi
    xn = xi + disp
    if mesh != wp.uint64(0):
        ri = radius[i]
        L = wp.length(disp)
        if L > 0.0:
            dirn = disp / L
            q = wp.mesh_query_ray(mesh, xi, dirn, L)
            if q.result:
                n = q.normal
                if wp.dot(n, dirn) > 0.0:
                    n = -n
                back = wp.min(0.5 * ri, q.t)
                xn = xi + dirn * (q.t - back)
                vm = wp.mesh_eval_velocity(mesh, q.face, q.u, q.v)
                vr = vi - vm
                vn = wp.dot(vr, n)
                if vn < 0.0:
                    vi = vm + vr - vn * n
        dmin = 0.5 * ri
        cq = wp.mesh_query_point_no_sign(mesh, xn, dmin)
        if cq.result:
            cp = wp.mesh_eval_position(mesh, cq.face, cq.u, cq.v)
            fn = wp.mesh_eval_face_normal(mesh, cq.face)
            side = wp.dot(xi - cp, fn)
            if side < 0.0:
                fn = -fn  # fn now points to the side the particle came from
            dvec = xn - cp
            dist = wp.length(dvec)
            n = fn
            if dist > 1.0e-6 * ri and wp.dot(dvec, fn) > 0.0:
                n = dvec / dist  # edges / corners: push away from the closest point
            if dist < dmin or wp.dot(dvec, fn) <= 0.0:
                xn = cp + dmin * n
                vm = wp.mesh_eval_velocity(mesh, cq.face, cq.u, cq.v)
                vr = vi - vm
                vn = wp.dot(vr, n)
                if vn < 0.0:
                    vi = vm + vr - vn * n
    x[i] = xn
    v[i] = vi
    if use_domain != 0 and remove_flag[i] == 0:
        if (xn[0] < domain_min[0] or xn[1] < domain_min[1] or xn[2] < domain_min[2]
                or xn[0] > domain_max[0] or xn[1] > domain_max[1] or xn[2] > domain_max[2]):
            remove_flag[i] = 1
            wp.atomic_add(killed_mass, 0, wp.float64(mass[i]))
            wp.atomic_add(killed_count, 0, 1)
    wp.atomic_max(v_max, 1 + slot(i), wp.length(vi))  # spread over SLOTS words (solver/slots.py)
