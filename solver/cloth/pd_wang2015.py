"""Projective dynamics (Bouaziz et al. 2014) solved by Chebyshev-accelerated Jacobi (Wang 2015).

One substep of length h, for nodes of mass m = m_solid + m_liquid and the 3x3 inertia
M' = (m + tau m_a) I + (1 - tau) m_a n n^T (m_a = `node_added_mass`, the free liquid attached
to the node, n = `node_added_normal`, both written by the coupler every substep, zero without
liquid contact; tau = `added_mass_tangential` in [0, 1], the part of the attached liquid that
also follows the node's tangential motion; see solver/coupling/added_mass.py):

    s = x_n + h v_n + h^2 M'^{-1} (m g + f_ext)                          (Bouaziz 2014, eq. 7)
    minimise  1/(2h^2) ||M'^{1/2}(x - s)||^2 + sum_i w_i/2 ||A_i S_i x - p_i||^2    (eq. 8)

Forces (gravity on the true mass m, the liquid's f_ext, the constraints) are unchanged, so
statics do not depend on m_a; only the node's response along its normal is that of the
compound "node + attached liquid" (the added-mass stabilisation of the liquid coupling).
M'^{-1} and the Jacobi block (M'/h^2 + d I)^{-1} are applied in closed form (Sherman-Morrison).

Each iteration k is one local step (projections p_i, constraints.py) and one Jacobi step of
the global system (M/h^2 + sum_i w_i S_i^T A_i^T A_i S_i) x = M/h^2 s + sum_i w_i S_i^T A_i^T p_i,
written in residual form with D the block diagonal of the matrix:

    x_hat = x^k + D^{-1} ( M/h^2 (s - x^k) - sum_i w_i S_i^T A_i^T (A_i S_i x^k - p_i) )

followed by Wang 2015's Chebyshev semi-iteration (eqs. 11-12), with under-relaxation gamma:

    x^{k+1} = omega_{k+1} (gamma (x_hat - x^k) + x^k - x^{k-1}) + x^{k-1}
    omega_k = 1 (k < S),  2 / (2 - rho^2) (k = S),  4 / (4 - rho^2 omega_{k-1}) (k > S)

Damping: the velocity is scaled by exp(-damping h) before the prediction. Pinned nodes
(infinite-weight attachment constraints) are set to their target every iteration.
"""

from __future__ import annotations

import numpy as np

import warp as wp
from ..build_options import module_options

from .device_loops import BLOCK_DIMS
from ..grid_barrier import BLOCK as PERSISTENT_BLOCK, GridBarrier, grid_sync
from ..lanes import device_lanes, lane_sum_vec3, laned_dim, use_laned
from .constraints import (constraint_gradient, hinge_residual, node_corner_csr, triangle_corner_gradient,
                          triangle_residual)

LAUNCH_BLOCK_DIMS = BLOCK_DIMS
"""Block sizes besides 256 of this module's node and constraint launches (device_loops.BLOCK_DIMS)."""

wp.set_module_options(module_options("cloth"))  # forward-only kernels; fast math per WICK_FAST_MATH


CHEBYSHEV_DELAY = 2
"""S of Wang 2015 eq. 12: plain (under-relaxed) Jacobi for the first S iterations [count]."""


@wp.kernel
def predict(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    m_added: wp.array(dtype=float),
    n_added: wp.array(dtype=wp.vec3),
    f_ext: wp.array(dtype=wp.vec3),
    gravity: wp.vec3,
    damp: wp.array(dtype=float),
    pinned: wp.array(dtype=wp.int32),
    pin_target: wp.array(dtype=wp.vec3),
    h: float,
    tau: float,
    x0: wp.array(dtype=wp.vec3),
    s: wp.array(dtype=wp.vec3),
    xk: wp.array(dtype=wp.vec3),
    xkm1: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    m = m_solid[i] + m_liquid[i]
    m = wp.max(m, 1.0e-12)
    ma = m_added[i]
    f = gravity * m + f_ext[i]
    mt = m + tau * ma  # M' = mt I + (1 - tau) m_a n n^T
    if ma > 0.0:  # M'^{-1} f: the compound node + attached liquid
        nrm = n_added[i]
        b = (1.0 - tau) * ma
        f = f - nrm * (wp.dot(nrm, f) * b / (mt + b))
    vi = v[i] * wp.exp(-damp[i] * h)
    si = x[i] + h * vi + h * h * f / mt  # eq. 7
    if pinned[i] >= 0:
        si = pin_target[pinned[i]]
    x0[i] = x[i]
    s[i] = si
    xk[i] = si  # initial guess: the inertial prediction
    xkm1[i] = si


@wp.func
def jacobi_chebyshev_step(
    i: int,
    grad: wp.vec3,
    x: wp.array(dtype=wp.vec3),
    s: wp.array(dtype=wp.vec3),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    m_added: wp.array(dtype=float),
    n_added: wp.array(dtype=wp.vec3),
    diag_static: wp.array(dtype=float),
    inv_h2: float,
    tau: float,
    gamma: float,
    omega: float,
    x_prev: wp.array(dtype=wp.vec3),
):
    """The Jacobi step of node i in residual form from its constraint gradient `grad`, then
    the Chebyshev blend (Wang 2015 eq. 11): x_prev[i] (x^{k-1} on entry) becomes x^{k+1}."""
    mh = (m_solid[i] + m_liquid[i] + tau * m_added[i]) * inv_h2
    bh = (1.0 - tau) * m_added[i] * inv_h2
    xi = x[i]
    ds = s[i] - xi
    a = mh + diag_static[i]
    x_hat = wp.vec3(0.0)
    if bh > 0.0:  # D = a I + bh n n^T (anisotropic inertia M' / h^2), D^{-1} by Sherman-Morrison
        nrm = n_added[i]
        r = mh * ds + nrm * (bh * wp.dot(nrm, ds)) - grad
        x_hat = xi + (r - nrm * (wp.dot(nrm, r) * bh / (a + bh))) / a
    else:
        x_hat = xi + (mh * ds - grad) / a
    xp = x_prev[i]
    x_prev[i] = omega * (gamma * (x_hat - xi) + xi - xp) + xp


@wp.kernel
def pd_iteration(
    x: wp.array(dtype=wp.vec3),
    s: wp.array(dtype=wp.vec3),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    m_added: wp.array(dtype=float),
    n_added: wp.array(dtype=wp.vec3),
    diag_static: wp.array(dtype=float),
    pinned: wp.array(dtype=wp.int32),
    pin_target: wp.array(dtype=wp.vec3),
    inv_h2: float,
    tau: float,
    gamma: float,
    omega: float,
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
    x_prev: wp.array(dtype=wp.vec3),
):
    """One whole PD iteration of node i in one launch: the local step gathered over its own
    triangles and hinges (constraints.constraint_gradient, from x = x^k), the Jacobi step in
    residual form and the Chebyshev blend (Wang 2015 eq. 11). x_prev holds x^{k-1} on entry and
    x^{k+1} on exit: node i reads only its own x^{k-1}, so it may overwrite it, and the two
    position buffers swap roles every iteration (no gradient buffer, no copy)."""
    i = wp.tid()
    if pinned[i] >= 0:
        x_prev[i] = pin_target[pinned[i]]
        return
    grad = constraint_gradient(i, x, tri, dm_inv, tri_w_strain, tri_w_shear, lo, hi, hinge, K, rest_len, w_bend,
                               node_tri_start, node_tri, node_hinge_start, node_hinge)
    jacobi_chebyshev_step(i, grad, x, s, m_solid, m_liquid, m_added, n_added, diag_static, inv_h2, tau, gamma, omega,
                          x_prev)


@wp.func
def pd_local_item(
    k: int,
    x: wp.array(dtype=wp.vec3),
    tri_count: int,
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
    tri_r0: wp.array(dtype=wp.vec3),
    tri_r1: wp.array(dtype=wp.vec3),
    hinge_r: wp.array(dtype=wp.vec3),
):
    """The local step of constraint k (k < T: triangle k, strain + shear, one SVD; else hinge
    k - T, bending): its weighted residual w (A S x - p), gathered per node by pd_global_node."""
    if k < tri_count:
        r0, r1 = triangle_residual(k, x, tri, dm_inv, tri_w_strain, tri_w_shear, lo, hi)
        tri_r0[k] = r0
        tri_r1[k] = r1
    else:
        e = k - tri_count
        hinge_r[e] = hinge_residual(e, x, hinge, K, rest_len, w_bend)


@wp.kernel
def pd_local(
    x: wp.array(dtype=wp.vec3),
    tri_count: int,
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
    tri_r0: wp.array(dtype=wp.vec3),
    tri_r1: wp.array(dtype=wp.vec3),
    hinge_r: wp.array(dtype=wp.vec3),
):
    """The local step of one PD iteration, once per constraint (`split`): thread t < T
    projects triangle t (strain + shear, one SVD), thread T + e hinge e (bending); each
    writes its weighted residual w (A S x - p), which pd_global gathers per node."""
    pd_local_item(wp.tid(), x, tri_count, tri, dm_inv, tri_w_strain, tri_w_shear, lo, hi, hinge, K, rest_len,
                  w_bend, tri_r0, tri_r1, hinge_r)


@wp.func
def pd_gather(
    i: int,
    lane: int,
    lanes: int,
    dm_inv: wp.array(dtype=wp.mat22),
    K: wp.array(dtype=wp.vec4),
    tri_r0: wp.array(dtype=wp.vec3),
    tri_r1: wp.array(dtype=wp.vec3),
    hinge_r: wp.array(dtype=wp.vec3),
    node_tri_start: wp.array(dtype=wp.int32),
    node_tri: wp.array(dtype=wp.int32),
    node_hinge_start: wp.array(dtype=wp.int32),
    node_hinge: wp.array(dtype=wp.int32),
):
    """Lane `lane` of `lanes`'s share of node i's gradient sum_i w_i S^T A^T (A S x - p),
    gathered from the local step's residuals: the node's incident items lane, lane + lanes, ...
    (its triangles, then its hinges, increasing: with lanes = 1 the fixed order of
    constraints.constraint_gradient)."""
    t0 = node_tri_start[i]
    nt = node_tri_start[i + 1] - t0
    h0 = node_hinge_start[i]
    total = nt + node_hinge_start[i + 1] - h0
    grad = wp.vec3(0.0)
    q = lane
    while q < total:
        if q < nt:
            code = node_tri[t0 + q]
            t = code // 3
            grad = grad + triangle_corner_gradient(tri_r0[t], tri_r1[t], dm_inv[t], code - 3 * t)
        else:
            code = node_hinge[h0 + q - nt]
            e = code // 4
            grad = grad + hinge_r[e] * K[e][code - 4 * e]
        q += lanes
    return grad


@wp.func
def pd_global_node(
    i: int,
    x: wp.array(dtype=wp.vec3),
    s: wp.array(dtype=wp.vec3),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    m_added: wp.array(dtype=float),
    n_added: wp.array(dtype=wp.vec3),
    diag_static: wp.array(dtype=float),
    pinned: wp.array(dtype=wp.int32),
    pin_target: wp.array(dtype=wp.vec3),
    inv_h2: float,
    tau: float,
    gamma: float,
    omega: float,
    dm_inv: wp.array(dtype=wp.mat22),
    K: wp.array(dtype=wp.vec4),
    tri_r0: wp.array(dtype=wp.vec3),
    tri_r1: wp.array(dtype=wp.vec3),
    hinge_r: wp.array(dtype=wp.vec3),
    node_tri_start: wp.array(dtype=wp.int32),
    node_tri: wp.array(dtype=wp.int32),
    node_hinge_start: wp.array(dtype=wp.int32),
    node_hinge: wp.array(dtype=wp.int32),
    x_prev: wp.array(dtype=wp.vec3),
):
    """The global (Jacobi) step and the Chebyshev blend of node i: its gradient
    sum_i w_i S^T A^T (A S x - p) gathered from the local step's residuals in the fixed order
    of constraints.constraint_gradient (triangles, then hinges, increasing), then the same
    update as pd_iteration."""
    if pinned[i] >= 0:
        x_prev[i] = pin_target[pinned[i]]
        return
    grad = pd_gather(i, 0, 1, dm_inv, K, tri_r0, tri_r1, hinge_r, node_tri_start, node_tri, node_hinge_start,
                     node_hinge)
    jacobi_chebyshev_step(i, grad, x, s, m_solid, m_liquid, m_added, n_added, diag_static, inv_h2, tau, gamma, omega,
                          x_prev)


@wp.kernel
def pd_global(
    x: wp.array(dtype=wp.vec3),
    s: wp.array(dtype=wp.vec3),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    m_added: wp.array(dtype=float),
    n_added: wp.array(dtype=wp.vec3),
    diag_static: wp.array(dtype=float),
    pinned: wp.array(dtype=wp.int32),
    pin_target: wp.array(dtype=wp.vec3),
    inv_h2: float,
    tau: float,
    gamma: float,
    omega: float,
    dm_inv: wp.array(dtype=wp.mat22),
    K: wp.array(dtype=wp.vec4),
    tri_r0: wp.array(dtype=wp.vec3),
    tri_r1: wp.array(dtype=wp.vec3),
    hinge_r: wp.array(dtype=wp.vec3),
    node_tri_start: wp.array(dtype=wp.int32),
    node_tri: wp.array(dtype=wp.int32),
    node_hinge_start: wp.array(dtype=wp.int32),
    node_hinge: wp.array(dtype=wp.int32),
    x_prev: wp.array(dtype=wp.vec3),
):
    """The global (Jacobi) step and the Chebyshev blend of every node (`split`), one thread
    per node (pd_global_node)."""
    pd_global_node(wp.tid(), x, s, m_solid, m_liquid, m_added, n_added, diag_static, pinned, pin_target, inv_h2, tau,
                   gamma, omega, dm_inv, K, tri_r0, tri_r1, hinge_r, node_tri_start, node_tri, node_hinge_start,
                   node_hinge, x_prev)


@wp.kernel
def pd_global_laned(
    x: wp.array(dtype=wp.vec3),
    s: wp.array(dtype=wp.vec3),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    m_added: wp.array(dtype=float),
    n_added: wp.array(dtype=wp.vec3),
    diag_static: wp.array(dtype=float),
    pinned: wp.array(dtype=wp.int32),
    pin_target: wp.array(dtype=wp.vec3),
    inv_h2: float,
    tau: float,
    gamma: float,
    omega: float,
    dm_inv: wp.array(dtype=wp.mat22),
    K: wp.array(dtype=wp.vec4),
    tri_r0: wp.array(dtype=wp.vec3),
    tri_r1: wp.array(dtype=wp.vec3),
    hinge_r: wp.array(dtype=wp.vec3),
    node_tri_start: wp.array(dtype=wp.int32),
    node_tri: wp.array(dtype=wp.int32),
    node_hinge_start: wp.array(dtype=wp.int32),
    node_hinge: wp.array(dtype=wp.int32),
    node_count: int,
    lanes: int,
    x_prev: wp.array(dtype=wp.vec3),
):
    """pd_global with `lanes` threads per node (solver/lanes.py; cloth_solver.gather_lanes):
    lane l gathers the node's incident items l, l + lanes, ... (its triangles, then its
    hinges: the order of pd_global_node when lanes = 1), the lanes' partial gradients are
    summed by warp shuffles, and the node's first lane does the Jacobi step and the blend."""
    tid = wp.tid()
    i = tid // lanes
    lane = tid - i * lanes
    grad = wp.vec3(0.0)
    if i < node_count:
        grad = pd_gather(i, lane, lanes, dm_inv, K, tri_r0, tri_r1, hinge_r, node_tri_start, node_tri,
                         node_hinge_start, node_hinge)
    grad = lane_sum_vec3(grad, lanes)  # (every lane of the warp, also those past the last node)
    if lane == 0 and i < node_count:
        if pinned[i] >= 0:
            x_prev[i] = pin_target[pinned[i]]
        else:
            jacobi_chebyshev_step(i, grad, x, s, m_solid, m_liquid, m_added, n_added, diag_static, inv_h2, tau,
                                  gamma, omega, x_prev)


@wp.kernel
def pd_persistent(
    buf0: wp.array(dtype=wp.vec3),
    buf1: wp.array(dtype=wp.vec3),
    off: int,
    iterations: int,
    omegas: wp.array(dtype=float),
    node_count: int,
    tri_count: int,
    item_count: int,
    threads: int,
    blocks: int,
    s: wp.array(dtype=wp.vec3),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    m_added: wp.array(dtype=float),
    n_added: wp.array(dtype=wp.vec3),
    diag_static: wp.array(dtype=float),
    pinned: wp.array(dtype=wp.int32),
    pin_target: wp.array(dtype=wp.vec3),
    inv_h2: float,
    tau: float,
    gamma: float,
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
    tri_r0: wp.array(dtype=wp.vec3),
    tri_r1: wp.array(dtype=wp.vec3),
    hinge_r: wp.array(dtype=wp.vec3),
    counter: wp.array(dtype=wp.int32),
    fail: wp.array(dtype=wp.int32),
):
    """Every iteration of the split solve in one persistent launch (solver/grid_barrier.py): `threads` threads in `blocks` resident blocks stride over the
    constraints (pd_local_item), meet at a grid barrier, stride over the nodes
    (pd_global_node), meet again. Iteration k reads x^k from buffer (k + off) % 2 and writes
    x^{k+1} into the other, as the split launches do: the same arithmetic in the same order."""
    tid = wp.tid()
    passed = int(0)
    for k in range(iterations):
        par = (k + off) % 2
        j = tid
        while j < item_count:
            if par == 0:
                pd_local_item(j, buf0, tri_count, tri, dm_inv, tri_w_strain, tri_w_shear, lo, hi, hinge, K, rest_len,
                              w_bend, tri_r0, tri_r1, hinge_r)
            else:
                pd_local_item(j, buf1, tri_count, tri, dm_inv, tri_w_strain, tri_w_shear, lo, hi, hinge, K, rest_len,
                              w_bend, tri_r0, tri_r1, hinge_r)
            j += threads
        passed += 1
        grid_sync(counter, fail, passed * blocks)
        om = omegas[k]
        i = tid
        while i < node_count:
            if par == 0:
                pd_global_node(i, buf0, s, m_solid, m_liquid, m_added, n_added, diag_static, pinned, pin_target,
                               inv_h2, tau, gamma, om, dm_inv, K, tri_r0, tri_r1, hinge_r, node_tri_start, node_tri,
                               node_hinge_start, node_hinge, buf1)
            else:
                pd_global_node(i, buf1, s, m_solid, m_liquid, m_added, n_added, diag_static, pinned, pin_target,
                               inv_h2, tau, gamma, om, dm_inv, K, tri_r0, tri_r1, hinge_r, node_tri_start, node_tri,
                               node_hinge_start, node_hinge, buf0)
            i += threads
        if k + 1 < iterations:
            passed += 1
            grid_sync(counter, fail, passed * blocks)


@wp.kernel
def momentum_defect(
    x: wp.array(dtype=wp.vec3),
    s: wp.array(dtype=wp.vec3),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    m_added: wp.array(dtype=float),
    n_added: wp.array(dtype=wp.vec3),
    node_cloth: wp.array(dtype=wp.int32),
    cloth_free: wp.array(dtype=wp.int32),
    tau: float,
    defect: wp.array(dtype=wp.vec3),
    inertia: wp.array(dtype=wp.mat33),
):
    """Per cloth without pins: sum_k M'_k (x_k - s_k) (zero when the PD solve conserves the
    momentum, as the converged solve does: the elastic forces sum to zero) and sum_k M'_k."""
    i = wp.tid()
    c = node_cloth[i]
    if cloth_free[c] == 0:
        return
    nrm = n_added[i]
    mm = wp.identity(n=3, dtype=float) * (m_solid[i] + m_liquid[i] + tau * m_added[i]) + wp.outer(nrm, nrm) * (
        (1.0 - tau) * m_added[i])
    wp.atomic_add(defect, c, mm * (x[i] - s[i]))
    wp.atomic_add(inertia, c, mm)


@wp.kernel
def remove_momentum_defect(
    x: wp.array(dtype=wp.vec3),
    node_cloth: wp.array(dtype=wp.int32),
    cloth_free: wp.array(dtype=wp.int32),
    defect: wp.array(dtype=wp.vec3),
    inertia: wp.array(dtype=wp.mat33),
):
    """x_k -= (sum M')^{-1} sum M' (x - s): the uniform shift (no change of shape) that gives
    a free cloth exactly the momentum of its forces."""
    i = wp.tid()
    c = node_cloth[i]
    if cloth_free[c] == 0:
        return
    m = inertia[c]
    if wp.determinant(m) <= 0.0:
        return
    x[i] = x[i] - wp.inverse(m) * defect[c]


def chebyshev_omegas(iterations: int, rho: float, delay: int = CHEBYSHEV_DELAY):
    """omega_1..omega_K of Wang 2015 eq. 12 (host floats, computed once)."""
    out = []
    om = 1.0
    for k in range(iterations):
        if k < delay or rho <= 0.0:
            om = 1.0
        elif k == delay:
            om = 2.0 / (2.0 - rho * rho)
        else:
            om = 4.0 / (4.0 - rho * rho * om)
        out.append(float(om))
    return out


class JacobiPD:
    """Preallocated buffers and the iteration loop of one PD solve (no allocation per substep)."""

    def __init__(self, n_nodes: int, n_tris: int, n_hinges: int, iterations: int, rho: float, gamma: float, device,
                 tri, hinge, split: bool = False, persistent: bool = False, barrier=None, lanes: int = 1):
        self.n = n_nodes
        self.t = n_tris
        self.e = n_hinges
        self.iterations = int(iterations)
        self.gamma = float(gamma)
        self.omegas = chebyshev_omegas(self.iterations, float(rho))
        d = device
        self.x0 = wp.zeros(n_nodes, dtype=wp.vec3, device=d)
        """Positions at the start of the substep [m], shape [N], vec3."""
        self.s = wp.zeros(n_nodes, dtype=wp.vec3, device=d)
        """Inertial prediction s (eq. 7) [m], shape [N], vec3."""
        self.xk = wp.zeros(n_nodes, dtype=wp.vec3, device=d)
        """Iterate x^k [m], shape [N], vec3 (the PD result after solve)."""
        self.xkm1 = wp.zeros(n_nodes, dtype=wp.vec3, device=d)
        """Iterate x^{k-1} [m], shape [N], vec3 (the iterations alternate it with xk)."""
        # The local step is gathered inside the iteration's launch (constraints.constraint_gradient):
        # each node sums the strain/shear/bending gradients of its own triangles and hinges.
        ts, te = node_corner_csr(n_nodes, np.asarray(tri).reshape(-1, 3))
        hs, he = node_corner_csr(n_nodes, np.asarray(hinge).reshape(-1, 4))
        self.node_tri_start = wp.array(ts, dtype=wp.int32, device=d)
        """CSR offsets of the triangles of each node (host `tri` int32[T, 3]), shape [N + 1], int32."""
        self.node_tri = wp.array(te, dtype=wp.int32, device=d)
        """Triangle corners of each node, triangle * 3 + corner, shape [3T], int32."""
        self.node_hinge_start = wp.array(hs, dtype=wp.int32, device=d)
        """CSR offsets of the hinges of each node (host `hinge` int32[H, 4]), shape [N + 1], int32."""
        self.node_hinge = wp.array(he, dtype=wp.int32, device=d)
        """Hinge slots of each node, hinge * 4 + slot, shape [4H], int32."""
        self.split = bool(split)
        """Each iteration as two launches (pd_local projects every constraint once into a
        residual buffer, pd_global gathers per node) instead of one (pd_iteration: every node
        projects its own triangles and hinges, so each triangle 3 times, each hinge 4). The
        same arithmetic in the same order either way (cloth_solver.pd_split)."""
        self.laned = use_laned(lanes)
        """The split's global step as pd_global_laned (cloth_solver.gather_lanes auto or > 1), else pd_global."""
        self.lanes = device_lanes(lanes, d, count=n_nodes)
        """Threads per node of pd_global_laned (cloth_solver.gather_lanes on a GPU; 1 on the
        CPU, where the laned kernel is the one-thread gather bit for bit)."""
        self.persistent = bool(persistent)
        """All iterations in one persistent launch (pd_persistent: the split arithmetic with
        grid barriers between the local and global steps instead of kernel boundaries;
        cloth_solver.persistent_loops; on the CPU one thread does every step in turn)."""
        if self.persistent:
            self.split = True  # the same residual buffers and order
            self.barrier = barrier if barrier is not None else GridBarrier(d)
            """Counter and failure word of the persistent launch (solver/grid_barrier.py)."""
            self.omega_array = wp.array(np.asarray(self.omegas, np.float32), dtype=float, device=d)
            """omega_1..omega_K of eq. 12 for the persistent launch [-], shape [K], float32."""
        if self.split:
            self.tri_r0 = wp.zeros(max(n_tris, 1), dtype=wp.vec3, device=d)
            """Weighted strain/shear residual of each triangle, column 0 of w (F - p) [N m], shape [T], vec3."""
            self.tri_r1 = wp.zeros(max(n_tris, 1), dtype=wp.vec3, device=d)
            """Weighted strain/shear residual of each triangle, column 1 of w (F - p) [N m], shape [T], vec3."""
            self.hinge_r = wp.zeros(max(n_hinges, 1), dtype=wp.vec3, device=d)
            """Weighted bending residual of each hinge, w (A S x - p) [N], shape [H], vec3."""

    def solve(self, cs, h: float, pre=None):
        """Run the PD solve for ClothSolver `cs`; the result is left in self.xk.

        pre: optional callable `pre(pd, h)` run between the prediction (eq. 7) and the
        iterations; it may move the inertial targets `s` (and must then set `xk`, `xkm1` to
        them): the wet adhesion of adhesion_lin2014.py does."""
        self.predict(cs, h)
        if pre is not None:
            pre(self, h)
        self.iterate(cs, h)

    def predict(self, cs, h: float):
        """x0 = x_n, s = x_n + h v + h^2 (m g + f_ext) / M' (eq. 7), xk = xkm1 = s."""
        dev = cs.device
        wp.launch(
            predict, dim=self.n, device=dev,
            inputs=[cs.x, cs.v, cs.node_solid_mass, cs.node_liquid_mass, cs.node_added_mass, cs.node_added_normal,
                    cs.external_force,
                    wp.vec3(*cs.scene.gravity), cs.node_damping, cs.node_pin_slot, cs.pin_target, h,
                    float(cs.added_mass_tangential)],
            outputs=[self.x0, self.s, self.xk, self.xkm1],
        )

    def iterate(self, cs, h: float):
        """The local/global Jacobi iterations with Chebyshev blending from xk = xkm1 = s: one
        launch per iteration (pd_iteration). The two position buffers alternate; both start at
        s, so the first iteration reads whichever one makes the last write land in xk."""
        dev = cs.device
        inv_h2 = 1.0 / (h * h)
        bufs = (self.xk, self.xkm1)
        off = self.iterations % 2
        if self.persistent:
            if self.iterations <= 0:
                return
            b = self.barrier
            b.arm()
            wp.launch(pd_persistent, dim=b.threads, device=dev, block_dim=PERSISTENT_BLOCK,
                      inputs=[self.xk, self.xkm1, off, self.iterations, self.omega_array, self.n, self.t,
                              self.t + self.e, b.threads, b.blocks, self.s, cs.node_solid_mass, cs.node_liquid_mass,
                              cs.node_added_mass, cs.node_added_normal, cs.node_diag, cs.node_pin_slot, cs.pin_target,
                              inv_h2, float(cs.added_mass_tangential), self.gamma, cs.tri_indices, cs.tri_dm_inv,
                              cs.tri_w_strain, cs.tri_w_shear, cs.tri_compress, cs.tri_stretch, cs.hinge, cs.hinge_K,
                              cs.hinge_rest, cs.hinge_w, self.node_tri_start, self.node_tri, self.node_hinge_start,
                              self.node_hinge, self.tri_r0, self.tri_r1, self.hinge_r, b.counter, b.fail])
            return
        if self.split:
            for k in range(self.iterations):
                xk = bufs[(k + off) % 2]
                if self.t + self.e:
                    wp.launch(pd_local, dim=self.t + self.e, device=dev, block_dim=cs.node_block_dim,
                              inputs=[xk, self.t, cs.tri_indices, cs.tri_dm_inv, cs.tri_w_strain, cs.tri_w_shear,
                                      cs.tri_compress, cs.tri_stretch, cs.hinge, cs.hinge_K, cs.hinge_rest, cs.hinge_w],
                              outputs=[self.tri_r0, self.tri_r1, self.hinge_r])
                gin = [xk, self.s, cs.node_solid_mass, cs.node_liquid_mass, cs.node_added_mass,
                       cs.node_added_normal, cs.node_diag, cs.node_pin_slot, cs.pin_target, inv_h2,
                       float(cs.added_mass_tangential), self.gamma, self.omegas[k], cs.tri_dm_inv,
                       cs.hinge_K, self.tri_r0, self.tri_r1, self.hinge_r, self.node_tri_start,
                       self.node_tri, self.node_hinge_start, self.node_hinge]
                if self.laned:
                    wp.launch(pd_global_laned, dim=laned_dim(self.n, self.lanes), device=dev,
                              block_dim=cs.node_block_dim, inputs=gin + [self.n, self.lanes],
                              outputs=[bufs[(k + off + 1) % 2]])
                else:
                    wp.launch(pd_global, dim=self.n, device=dev, block_dim=cs.node_block_dim, inputs=gin,
                              outputs=[bufs[(k + off + 1) % 2]])
            return
        for k in range(self.iterations):
            wp.launch(pd_iteration, dim=self.n, device=dev, block_dim=cs.node_block_dim,
                      inputs=[bufs[(k + off) % 2], self.s, cs.node_solid_mass, cs.node_liquid_mass, cs.node_added_mass,
                              cs.node_added_normal, cs.node_diag, cs.node_pin_slot, cs.pin_target, inv_h2,
                              float(cs.added_mass_tangential), self.gamma, self.omegas[k],
                              cs.tri_indices, cs.tri_dm_inv, cs.tri_w_strain, cs.tri_w_shear,
                              cs.tri_compress, cs.tri_stretch, cs.hinge, cs.hinge_K, cs.hinge_rest, cs.hinge_w,
                              self.node_tri_start, self.node_tri, self.node_hinge_start, self.node_hinge],
                      outputs=[bufs[(k + off + 1) % 2]])
