"""The coupler's per-node gathers against float64 references of the scatters they replace
(issue 7: one launch per node instead of atomics over the pore particles and triangles).

`added_mass.node_coupling`: the liquid's forces on the pore particles to the nodes by the
weights w (two-way coupling), the attached mass (A2), the area-weighted unit node normals and
the effective added mass (A4) with its share ratio; `porous_moonkim.write_cloth_wetness`: the
wet weight of the nodes (their liquid plus the hanging drops of their pore particles by w) and
their saturation (eq 2). The pore particles are the coupler's own (sampled on a perturbed sheet),
the forces, masses and drops random."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from coupling_stubs import DEVICE, build, grid_cloth, make_scene
from wick.solver.cloth.constraints import node_corner_csr
from wick.solver.coupling import added_mass as am
from wick.solver.coupling import porous_moonkim as pm


def _coupler(seed=0):
    v, t = grid_cloth(6, 5, 0.02)
    rng = np.random.default_rng(seed)
    v = (v + rng.normal(0.0, 0.003, v.shape)).astype(np.float32)  # a crumpled sheet: normals vary
    c, liq, cloth = build(make_scene(v, t, r0=0.004))
    return c, cloth, v, t, rng


def _scatter_reference(P, N, nodes, w, values):
    out = np.zeros((N,) + values.shape[1:], np.float64)
    for p in range(P):
        for k in range(3):
            out[nodes[p, k]] += w[p, k] * values[p]
    return out


@pytest.mark.parametrize("tau", [0.0, 1.0])
def test_node_coupling_is_the_scatter_of_forces_masses_and_normals(tau):
    c, cloth, v, t, rng = _coupler()
    P, N = c.pore_count, c.node_count
    assert P > 3 * N  # several pore particles per node
    nodes, w = c.pore_nodes.numpy(), c.pore_bary.numpy().astype(np.float64)
    F = rng.normal(0.0, 3e-2, (P, 3)).astype(np.float32)  # the liquid's reaction on each pore [N]
    ma_p = np.where(rng.random(P) < 0.3, 0.0, rng.random(P) * 1e-4).astype(np.float32)  # (A1-A2) per pore [kg]
    f0 = rng.normal(0.0, 1e-3, (N, 3)).astype(np.float32)  # the CCD's impulses / dt already there [N]
    ms = np.full(N, 2e-5, np.float32)
    ml = (rng.random(N) * 1e-5).astype(np.float32)
    vmax = np.zeros(int(c.v_attached_max.shape[0]), np.float32)
    vmax[3] = 0.7  # the fastest attached particle [m/s] (spread over slot words)
    g_dt, dt = 9.81 * 1e-3, 1e-3
    ts, te = node_corner_csr(N, t)
    d = DEVICE
    f_ext = wp.array(f0, dtype=wp.vec3, device=d)
    m_added = wp.zeros(N, dtype=float, device=d)
    normal = wp.zeros(N, dtype=wp.vec3, device=d)
    ratio = wp.zeros(N, dtype=float, device=d)
    v_before = wp.zeros(N, dtype=wp.vec3, device=d)
    vel = rng.normal(0.0, 0.1, (N, 3)).astype(np.float32)
    wp.launch(am.node_coupling, dim=N, device=d,
              inputs=[wp.array(F, dtype=wp.vec3, device=d), wp.array(ma_p, dtype=wp.float32, device=d), c.pore_bary,
                      c.node_pore_start, c.node_pore, wp.array(v, dtype=wp.vec3, device=d),
                      wp.array(vel, dtype=wp.vec3, device=d), wp.array(t.reshape(-1), dtype=wp.int32, device=d),
                      wp.array(ts, dtype=wp.int32, device=d), wp.array(te, dtype=wp.int32, device=d),
                      wp.array(ms, dtype=float, device=d), wp.array(ml, dtype=float, device=d),
                      wp.array(vmax, dtype=wp.float32, device=d), g_dt, dt, tau],
              outputs=[f_ext, m_added, normal, ratio, v_before])
    # references in float64
    f_ref = f0.astype(np.float64) + _scatter_reference(P, N, nodes, w, F.astype(np.float64))
    ma_ref = _scatter_reference(P, N, nodes, w, ma_p.astype(np.float64))
    x = v.astype(np.float64)
    n_ref = np.zeros((N, 3))
    for a, b, cc in t:
        fn = np.cross(x[b] - x[a], x[cc] - x[a])
        n_ref[[a, b, cc]] += fn
    n_ref /= np.linalg.norm(n_ref, axis=1)[:, None]
    fn = np.linalg.norm(f_ref, axis=1) if tau > 0 else np.abs((n_ref * f_ref).sum(1))
    need = fn * dt / (0.7 + g_dt) - (ms + ml)
    raise_ = (ma_ref > 0) & (need > ma_ref)
    ratio_ref = np.where(raise_, need / np.where(ma_ref > 0, ma_ref, 1.0), 1.0)
    ma_final = np.where(raise_, need, ma_ref)
    assert raise_.any() and (~raise_ & (ma_ref > 0)).any()  # both branches of (A4) are exercised
    np.testing.assert_allclose(f_ext.numpy(), f_ref, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(normal.numpy(), n_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m_added.numpy(), ma_final, rtol=1e-4, atol=1e-12)
    np.testing.assert_allclose(ratio.numpy(), ratio_ref, rtol=1e-4)
    np.testing.assert_array_equal(v_before.numpy(), vel)
    # the gathered totals are the totals of the pore particles (nothing lost or counted twice)
    assert f_ext.numpy().astype(np.float64).sum(0) == pytest.approx(f0.sum(0) + F.astype(np.float64).sum(0), abs=1e-7)


def test_wet_weight_gathers_the_hanging_drops_of_each_node():
    c, cloth, v, t, rng = _coupler(1)
    P, N = c.pore_count, c.node_count
    nodes, w = c.pore_nodes.numpy(), c.pore_bary.numpy().astype(np.float64)
    m = rng.random(N) * 1e-4
    m[::7] = -1e-12  # round-off below zero weighs nothing
    pending = np.where(rng.random(P) < 0.5, 0.0, rng.random(P) * 1e-5)
    mx = np.where(np.arange(N) % 5 == 0, 0.0, 2e-4)
    d = DEVICE
    wet = wp.zeros(N, dtype=wp.float32, device=d)
    sat = wp.zeros(N, dtype=wp.float32, device=d)
    wp.launch(pm.write_cloth_wetness, dim=N, device=d,
              inputs=[wp.array(m, dtype=wp.float64, device=d), wp.array(mx, dtype=wp.float64, device=d),
                      wp.array(pending, dtype=wp.float64, device=d), c.pore_bary, c.node_pore_start, c.node_pore],
              outputs=[wet, sat])
    wet_ref = np.maximum(m, 0.0) + _scatter_reference(P, N, nodes, w, pending)
    np.testing.assert_allclose(wet.numpy(), wet_ref, rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(sat.numpy(), np.where(mx > 0, m / np.where(mx > 0, mx, 1.0), 0.0), rtol=1e-6, atol=1e-9)
    assert wet.numpy().astype(np.float64).sum() == pytest.approx(np.maximum(m, 0).sum() + pending.sum(), rel=1e-6)


@wp.kernel
def _node_yield(Y: am.YieldView, out: wp.array(dtype=wp.vec3)):
    k = wp.tid()
    out[k] = am.node_yield(k, Y)


@pytest.mark.parametrize("tau,fixed", [(1.0, 0), (0.3, 0), (1.0, 1)])
def test_pressure_yield_is_the_compound_response_of_each_node(tau, fixed):
    """(A6, coupling.compliant_pores): inside the DFSPH pressure iterations each node takes
    dv_k = M'_k^-1 F_k dt from the liquid's reactions on its pore particles (M'_k = m_k I +
    m_a,k (tau I + (1 - tau) n_k n_k^T), m_a,k the (A2) gather of the pores' attached mass); a
    pinned node does not yield (dv 0; its inertia, made once per substep by node_yield_inertia,
    is (0, 0)); each pore particle's boundary velocity becomes
    v_p + sum_k w_pk dv_k (one launch per pressure increment, each pore recomputing its nodes'
    dv). Against a float64 reference; the pores sit after `off` collider particles in the
    liquid's boundary arrays, which keep their velocities; with `fixed` the reactions are read
    from the fixed-point sums of deterministic mode (the float array is zero then)."""
    from wick.solver.sph.dfsph_bender2017 import FORCE_FIXED_SCALE

    c, cloth, v, t, rng = _coupler(1)
    P, N = c.pore_count, c.node_count
    nodes, w = c.pore_nodes.numpy(), c.pore_bary.numpy().astype(np.float64)
    off = 5
    F = rng.normal(0.0, 3e-2, (P, 3)).astype(np.float32)
    Fb = np.concatenate([rng.normal(0.0, 1.0, (off, 3)).astype(np.float32), F])
    fixed_words = np.round(Fb.astype(np.float64) * float(FORCE_FIXED_SCALE)).astype(np.int64).reshape(-1)
    ma_p = np.where(rng.random(P) < 0.3, 0.0, rng.random(P) * 1e-4).astype(np.float32)
    ms = np.full(N, 2e-5, np.float32)
    ml = (rng.random(N) * 1e-5).astype(np.float32)
    nrm = rng.normal(0.0, 1.0, (N, 3))
    nrm = (nrm / np.linalg.norm(nrm, axis=1)[:, None]).astype(np.float32)
    vp = rng.normal(0.0, 0.5, (P, 3)).astype(np.float32)
    vb0 = rng.normal(0.0, 0.5, (off + P, 3)).astype(np.float32)
    dt = 1.0e-3
    d = DEVICE
    Y = am.YieldView()
    Y.boundary_force = wp.array(Fb if not fixed else np.zeros_like(Fb), dtype=wp.vec3, device=d)
    Y.boundary_force_fixed = wp.array(fixed_words if fixed else np.zeros(1, np.int64), dtype=wp.int64, device=d)
    Y.fixed, Y.offset = fixed, off
    Y.pore_added, Y.pore_w = wp.array(ma_p, dtype=wp.float32, device=d), c.pore_bary
    Y.node_pore_start, Y.node_pore = c.node_pore_start, c.node_pore
    Y.m_solid, Y.m_liquid = wp.array(ms, dtype=float, device=d), wp.array(ml, dtype=float, device=d)
    Y.normal, Y.tau, Y.dt = wp.array(nrm, dtype=wp.vec3, device=d), tau, dt
    free = (rng.random(N) > 0.15).astype(np.float32)  # 0: pinned (follows its pin, not the liquid)
    assert 0 < free.sum() < N
    Y.inv_mass_scale = wp.array(free, dtype=float, device=d)
    Y.inertia = wp.zeros(N, dtype=wp.vec2, device=d)  # (once per substep, after the attachment)
    wp.launch(am.node_yield_inertia, dim=N, device=d, inputs=[Y], outputs=[Y.inertia])
    inertia = Y.inertia.numpy().astype(np.float64)
    dv = wp.zeros(N, dtype=wp.vec3, device=d)
    bv = wp.array(vb0, dtype=wp.vec3, device=d)
    wp.launch(_node_yield, dim=N, device=d, inputs=[Y], outputs=[dv])
    wp.launch(am.pore_pressure_yield, dim=P, device=d,
              inputs=[Y, c.pore_nodes, wp.array(vp, dtype=wp.vec3, device=d)], outputs=[bv])
    f_ref = _scatter_reference(P, N, nodes, w, F.astype(np.float64))
    ma_ref = _scatter_reference(P, N, nodes, w, ma_p.astype(np.float64))
    m = ms.astype(np.float64) + ml
    # the compounds' inertia: (m + m_a, m + tau m_a), (0, 0) for a pinned node
    np.testing.assert_allclose(inertia[:, 0], np.where(free > 0, m + ma_ref, 0.0), rtol=1e-5)
    np.testing.assert_allclose(inertia[:, 1], np.where(free > 0, m + tau * ma_ref, 0.0), rtol=1e-5)
    dv_ref = np.zeros((N, 3))
    for k in range(N):
        Mk = m[k] * np.eye(3) + ma_ref[k] * (tau * np.eye(3) + (1.0 - tau) * np.outer(nrm[k], nrm[k]))
        dv_ref[k] = np.linalg.solve(Mk, f_ref[k] * dt) if free[k] else 0.0
    np.testing.assert_allclose(dv.numpy(), dv_ref, rtol=2e-4, atol=1e-9)
    vb_ref = vp.astype(np.float64) + (w[:, :, None] * dv_ref[nodes]).sum(1)
    out = bv.numpy()
    np.testing.assert_array_equal(out[:off], vb0[:off])  # the collider particles keep theirs
    np.testing.assert_allclose(out[off:], vb_ref, rtol=2e-4, atol=1e-8)
    # momentum: each compound gains the impulse the liquid gave its pore particles
    gained = np.einsum("kij,kj->ki", m[:, None, None] * np.eye(3) + ma_ref[:, None, None] * (
        tau * np.eye(3) + (1.0 - tau) * np.einsum("ki,kj->kij", nrm, nrm)), dv.numpy().astype(np.float64))
    fk_free = (free[:, None] * f_ref).sum(0)  # (the pinned nodes' share goes to their pins)
    np.testing.assert_allclose(gained.sum(0), fk_free * dt, rtol=1e-4, atol=1e-10)
