"""Porous model of the seed paper (Moon & Kim, eqs 1-9) on tiny hand-made cloths.

The coupler runs against stand-in liquid/cloth objects (tests/coupling_stubs.py) that carry
only the documented arrays, so every number here is the coupler's own.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from coupling_stubs import DEVICE, build, grid_cloth, make_scene
from wick.solver.coupling import porous_moonkim as pm
from wick.solver.spec import PorousParams
from wick.solver.sph.boundary_akinci2012 import BOUNDARY_GAMMA
from wick.solver.sph.kernels import cubic_w_np

R0 = 0.005
DT = 1.0 / 192.0


def _pore_positions(c):
    return c.pore_x.numpy().astype(np.float64)


def _sweep(c, liq, dt, steps):
    for _ in range(steps):
        c.update_pore_particles()
        c.liquid_cloth_ccd(dt)
        c.liquid_to_cloth_forces()
        c.porous_step(dt)
        liq.compact()


# ---------------------------------------------------------------------------------------
def test_eq1_to_eq3_exact_on_2x2_cloth():
    v, t = grid_cloth(2, 2, 2 * R0)
    scene = make_scene(v, t, r0=R0, porosity=0.4)
    c, liq, cloth = build(scene)
    P = c.pore_count
    assert P == len(t)  # one pore particle per (small) triangle, at its centroid
    bary = c.pore_bary.numpy().astype(np.float64)
    np.testing.assert_allclose(bary, 1.0 / 3.0, atol=1e-6)
    # Akinci 2012 volume: V_p = 1 / sum_k W(x_p - x_k)
    x = _pore_positions(c)
    h = 4 * R0
    W = cubic_w_np(np.linalg.norm(x[:, None] - x[None], axis=2), h).sum(axis=1)
    np.testing.assert_allclose(c.pore_volume.numpy(), BOUNDARY_GAMMA / W, rtol=1e-5)
    W = W / BOUNDARY_GAMMA
    # eq 1: m_n,fmax = sum_i w_i (1 - Phi_i) V_i rho0
    face_nodes = t[c.pore_face.numpy()]
    ref = np.zeros(len(v))
    for p in range(P):
        for k in range(3):
            ref[face_nodes[p, k]] += bary[p, k] * 0.4 * (1.0 / W[p]) * 1000.0
    np.testing.assert_allclose(c.node_max_mass.numpy(), ref, rtol=1e-5)
    # eq 2 and eq 3 with hand-set node masses
    m = np.linspace(0.0, 1.0, len(v)) * ref
    c.node_mass.assign(m)
    wp.launch(pm.node_saturation, dim=len(v), inputs=[c.node_mass, c.node_max_mass],
              outputs=[c.node_sat, c.node_snap], device=DEVICE)
    wp.launch(pm.pore_saturation, dim=P, inputs=[c.pore_nodes, c.pore_wd, c.node_sat, c.node_snap, c.node_wsum],
              outputs=[c.pore_sat, c.pore_mass], device=DEVICE)
    s_n = m / ref
    np.testing.assert_allclose(c.node_sat.numpy(), s_n, rtol=1e-6, atol=1e-7)
    s_p = (bary * s_n[face_nodes]).sum(axis=1)
    np.testing.assert_allclose(c.pore_sat.numpy(), s_p, rtol=1e-6, atol=1e-7)
    # the eq 7 split of node masses onto pores sums back to the node masses exactly
    assert abs(c.pore_mass.numpy().sum() - m.sum()) <= 1e-15 * m.sum() + 1e-30


def test_initial_saturation_and_wet_weight():
    v, t = grid_cloth(3, 3, 2 * R0)
    scene = make_scene(v, t, r0=R0, initial_saturation=0.7)
    c, liq, cloth = build(scene)
    mmax = c.node_max_mass.numpy()
    np.testing.assert_allclose(cloth.node_liquid_mass.numpy(), 0.7 * mmax, rtol=1e-6)
    np.testing.assert_allclose(cloth.node_saturation.numpy(), 0.7, rtol=1e-6)
    led = c.ledger()
    assert led["injected"] == pytest.approx(0.7 * mmax.sum(), rel=1e-12)
    assert led["error"] < 1e-12


def _diffusion_scene(plane, eta, n=10, k_d=1.0, interval=1):
    v, t = grid_cloth(n, n, 2 * R0, plane=plane)
    por = PorousParams(k_a=0.0, k_d=k_d, eta_d=eta, diffusion_interval=interval)
    scene = make_scene(v, t, r0=R0, porous=por)
    return build(scene) + (v,)


def test_diffusion_spreads_symmetrically_and_conserves_mass():
    n = 10
    c, liq, cloth, v = _diffusion_scene("xz", 0.0, n)
    centre = (n // 2) * (n + 1) + n // 2
    m0 = np.zeros(len(v))
    m0[centre] = c.node_max_mass.numpy()[centre]  # s = 1 at the centre node
    c.node_mass.assign(m0)
    total0 = m0.sum()
    for _ in range(20):
        c.porous_step(0.05)
    m = c.node_mass.numpy()
    assert abs(m.sum() - total0) <= 1e-12 * total0  # eq 9 is antisymmetric: mass constant
    assert m.min() >= -1e-18
    assert m[centre] < 0.6 * total0  # it spread
    grid = m.reshape(n + 1, n + 1)  # [j, i]
    # symmetric under the cloth's own symmetries (half-turn and the diagonal mirror)
    np.testing.assert_allclose(grid, grid[::-1, ::-1], atol=1e-6 * grid.max())
    np.testing.assert_allclose(grid, grid.T, atol=1e-6 * grid.max())
    # no drift of the wet spot
    xz = v[:, [0, 2]].astype(np.float64)
    com = (m[:, None] * xz).sum(0) / m.sum()
    np.testing.assert_allclose(com, xz[centre], atol=1e-6)


def test_diffusion_interval_diffuses_the_time_since_the_last_step():
    """PorousParams.diffusion_interval = 4: the node masses stay exactly as they are for three
    substeps, then the fourth diffuses for 4 dt, bit for bit what one step of 4 dt with
    interval 1 gives (the same n sub-steps of the same length); mass is conserved, and the
    substep clock is saved with the state, so a resumed run diffuses in the same substeps."""
    n = 10
    centre = (n // 2) * (n + 1) + n // 2
    ref, _, _, v = _diffusion_scene("xz", 0.0, n)
    m0 = np.zeros(len(v))
    m0[centre] = ref.node_max_mass.numpy()[centre]
    c, _, _, _ = _diffusion_scene("xz", 0.0, n, interval=4)
    assert c.diffusion_interval == 4
    c.node_mass.assign(m0)
    want = [m0.copy()]
    for _ in range(3):
        r, _, _, _ = _diffusion_scene("xz", 0.0, n)
        r.node_mass.assign(want[-1])
        r.porous_step(0.2)
        want.append(r.node_mass.numpy())
    for k in range(12):
        before = c.node_mass.numpy()
        c.porous_step(0.05)
        after = c.node_mass.numpy()
        if k % 4 != 3:
            assert np.array_equal(after, before)  # no diffusion in this substep
            if k == 5:  # resume from a saved state in the middle of an interval
                st = c.state_dict()
                assert int(st["diffusion_clock"][0]) == 2
                c, _, _, _ = _diffusion_scene("xz", 0.0, n, interval=4)
                c.load_state_dict(st)
        else:
            # 4 dt at once, as one step of 4 dt (on a GPU the float64 atomics add in another order)
            if wp.get_device(DEVICE).is_cpu:
                assert np.array_equal(after, want[(k + 1) // 4])
            else:
                np.testing.assert_allclose(after, want[(k + 1) // 4], rtol=1e-12, atol=1e-30)
            assert abs(after.sum() - m0.sum()) <= 1e-12 * m0.sum()
    assert c.node_mass.numpy()[centre] < 0.6 * m0.sum()  # it did spread


def test_diffusion_moves_down_a_hanging_cloth_with_eta():
    n = 10
    shifts = {}
    for eta in (0.0, 0.5):
        c, liq, cloth, v = _diffusion_scene("xy", eta, n)
        mmax = c.node_max_mass.numpy()
        m0 = np.zeros(len(v))
        row = n // 2
        m0[row * (n + 1):(row + 1) * (n + 1)] = 0.8 * mmax[row * (n + 1):(row + 1) * (n + 1)]
        c.node_mass.assign(m0)
        y = v[:, 1].astype(np.float64)
        com0 = (m0 * y).sum() / m0.sum()
        for _ in range(20):
            c.porous_step(0.05)
        m = c.node_mass.numpy()
        assert abs(m.sum() - m0.sum()) <= 1e-12 * m0.sum()
        shifts[eta] = (m * y).sum() / m.sum() - com0
    spacing = 2 * R0
    assert abs(shifts[0.0]) < 0.02 * spacing  # no gravity bias: stays centred
    assert shifts[0.5] < -0.2 * spacing  # gravity bias: moves down
    assert shifts[0.5] < 10 * -abs(shifts[0.0])


def test_diffusion_substeps_keep_nodes_non_negative():
    c, liq, cloth, v = _diffusion_scene("xz", 0.0, 6, k_d=1.0)
    big_dt = 2.0
    assert c.diffusion_substeps(big_dt) > 1
    m0 = np.zeros(len(v))
    m0[0] = c.node_max_mass.numpy()[0]
    m0[-1] = 0.5 * c.node_max_mass.numpy()[-1]
    c.node_mass.assign(m0)
    for _ in range(5):
        c.porous_step(big_dt)
        m = c.node_mass.numpy()
        assert m.min() >= -1e-18
        assert abs(m.sum() - m0.sum()) <= 1e-12 * m0.sum()


# ---------------------------------------------------------------------------------------
def test_absorption_balances_ledger_and_shrinks_particle():
    n = 10
    v, t = grid_cloth(n, n, 2 * R0)
    scene = make_scene(v, t, r0=R0)
    centre = np.array([n * R0, 1.6 * R0, n * R0])
    c, liq, cloth = build(scene, positions=[centre])
    m_nom = scene.liquid.nominal_mass
    masses, sats = [], []
    for _ in range(15):
        _sweep(c, liq, DT, 1)
        masses.append(float(liq.active("mass").sum()) if int(liq.count.numpy()[0]) else 0.0)
        sats.append(cloth.node_saturation.numpy().max())
        led = c.ledger()
        assert led["error"] < 1e-9
    assert masses[0] < m_nom and all(b <= a for a, b in zip(masses, masses[1:]))
    # radius follows the mass: r = r0 (m / m_f,max)^(1/3) (rest density kept)
    if int(liq.count.numpy()[0]):
        m = liq.active("mass")[0]
        assert liq.active("radius")[0] == pytest.approx(R0 * (m / m_nom) ** (1 / 3), rel=1e-5)
    assert max(sats) <= scene.porous.s_max + 1e-6
    # saturation rises only near the contact
    s = cloth.node_saturation.numpy()
    dist = np.linalg.norm(v[:, [0, 2]] - centre[[0, 2]], axis=1)
    assert s[dist < 1.5 * 2 * R0].max() > 0.01
    assert s[dist > 3.0 * 2 * R0].max() < 0.1 * s.max()


def test_particle_below_min_mass_is_absorbed_whole_and_removed():
    n = 6
    v, t = grid_cloth(n, n, 2 * R0)
    scene = make_scene(v, t, r0=R0)
    m_nom = scene.liquid.nominal_mass
    pos = [(n * R0, 1.6 * R0, n * R0), (n * R0, 0.05, n * R0)]  # the second is far away
    c, liq, cloth = build(scene, positions=pos, masses=[0.11 * m_nom, m_nom])
    _sweep(c, liq, DT, 40)
    assert int(liq.count.numpy()[0]) == 1  # the small one was absorbed whole
    assert liq.active("mass")[0] == pytest.approx(m_nom)
    led = c.ledger()
    assert led["absorbed"] == pytest.approx(0.11 * m_nom, rel=1e-6)
    assert led["error"] < 1e-9


def test_s_max_at_most_one_never_emits():
    n = 6
    v, t = grid_cloth(n, n, 2 * R0)
    scene = make_scene(v, t, r0=R0, porous=PorousParams(k_a=1.0, s_max=1.0), capacity=128)
    xs = [(n * R0 + dx, 1.6 * R0 + dy, n * R0 + dz) for dx in (-R0, R0) for dz in (-R0, R0) for dy in (0.0, 2 * R0)]
    c, liq, cloth = build(scene, positions=xs)
    _sweep(c, liq, DT, 60)
    assert cloth.node_saturation.numpy().max() <= 1.0 + 1e-6
    assert int(liq.next_id.numpy()[0]) == len(xs)  # no particle was ever emitted
    assert c.ledger()["error"] < 1e-9


# ---------------------------------------------------------------------------------------
def test_presaturated_cloth_drips_below_and_node_mass_falls_by_what_drips_carry():
    n = 4
    v, t = grid_cloth(n, n, 2 * R0)
    scene = make_scene(v, t, r0=R0, initial_saturation=1.5, porous=PorousParams(k_d=0.0), capacity=256)
    c, liq, cloth = build(scene)
    m_before = c.node_mass.numpy().sum()
    c.porous_step(DT)
    count = int(liq.count.numpy()[0])
    assert count > 0
    drips_m = liq.active("mass").astype(np.float64)
    drips_x = liq.active("x")
    assert (drips_x[:, 1] < -R0).all()  # below the cloth (flow along gravity)
    assert (drips_m > scene.liquid.mass_min_ratio * scene.liquid.nominal_mass).all()
    assert (drips_m <= scene.liquid.nominal_mass * (1 + 1e-6)).all()
    m_after = c.node_mass.numpy().sum() + c.pore_pending.numpy().sum()  # nodes + hanging drops
    assert m_before - m_after == pytest.approx(drips_m.sum(), rel=1e-12)
    assert c.node_mass.numpy().sum() <= m_before - drips_m.sum() + 1e-15
    assert len(np.unique(liq.active("ids"))) == count
    assert (liq.active("drip_age") >= 0).all()
    led = c.ledger()
    assert led["in_flight"] == pytest.approx(drips_m.sum(), rel=1e-12)
    assert led["error"] < 1e-12
    # the excess above saturation 1 went out
    assert cloth.node_saturation.numpy().max() <= 1.0 + 1e-5


def test_emission_tops_up_particle_in_cone_first():
    """An over-saturated sheet with a half-mass particle 3 r0 below its centre: the pores'
    flow (eq 5) points down, the particle is inside their cones, and it is topped up before
    any drip is emitted. (Closer under the sheet, at 1.5 r0, the particle's own virtual
    pressure, eq 4, turns the flow of the pores above it sideways and up, away from it, and
    nothing is topped up: this test used to sit there and passed on the CPU only because
    float32(0.5 m) > 0.5 m in float64; the twelfth session's GPU run found it.)"""
    n = 4
    v, t = grid_cloth(n, n, 2 * R0)
    scene = make_scene(v, t, r0=R0, initial_saturation=1.1, porous=PorousParams(k_d=0.0, k_a=0.0), capacity=256)
    m_nom = scene.liquid.nominal_mass
    c, liq, cloth = build(scene, positions=[(n * R0, -3.0 * R0, n * R0)], masses=[0.5 * m_nom])
    c.porous_step(DT)
    assert int(liq.count.numpy()[0]) == 1  # no drip emitted beside it
    m0 = liq.active("mass")[0]
    assert m0 > 0.6 * m_nom  # topped up
    assert m0 <= m_nom * (1 + 1e-6)  # never above m_f,max
    assert liq.active("radius")[0] == pytest.approx(R0 * (m0 / m_nom) ** (1 / 3), rel=1e-5)
    assert c.ledger()["error"] < 1e-9


def test_pore_forces_go_to_nodes_by_weights():
    v, t = grid_cloth(3, 3, 2 * R0)
    scene = make_scene(v, t, r0=R0)
    c, liq, cloth = build(scene)
    rng = np.random.default_rng(1)
    f = rng.normal(size=(c.pore_count, 3)).astype(np.float32)
    liq.pore_force.assign(f)
    c.liquid_to_cloth_forces()
    ext = cloth.external_force.numpy().astype(np.float64)
    np.testing.assert_allclose(ext.sum(0), f.astype(np.float64).sum(0), atol=1e-5)
    ref = np.zeros_like(ext)
    nodes = c.pore_nodes.numpy()
    w = c.pore_bary.numpy()
    for k in range(3):
        np.add.at(ref, nodes[:, k], w[:, k:k + 1] * f)
    np.testing.assert_allclose(ext, ref, atol=1e-5)


def test_ledger_drift_raises():
    v, t = grid_cloth(2, 2, 2 * R0)
    scene = make_scene(v, t, r0=R0, initial_saturation=0.5)
    c, liq, cloth = build(scene)
    c.check_ledger()
    m = c.node_mass.numpy()
    c.node_mass.assign(m * 0.99)
    with pytest.raises(RuntimeError, match="mass ledger drifted"):
        c.check_ledger()


def test_state_dict_round_trip_continues_identically():
    n = 6
    v, t = grid_cloth(n, n, 2 * R0)
    scene = make_scene(v, t, r0=R0, initial_saturation=1.05, capacity=128)
    pos = [(n * R0, 1.6 * R0, n * R0), (n * R0 + R0, 1.6 * R0, n * R0)]
    c, liq, cloth = build(scene, positions=pos)
    _sweep(c, liq, DT, 5)
    state = c.state_dict()
    names = ("x", "v", "mass", "radius", "ids", "count", "next_id", "drip_age", "remove_flag", "density")
    liq_state = {k: getattr(liq, k).numpy().copy() for k in names}
    _sweep(c, liq, DT, 3)
    ref_nodes, ref_mass = c.node_mass.numpy().copy(), liq.active("mass").copy()
    c2, liq2, cloth2 = build(scene, positions=pos)
    for k, a in liq_state.items():
        getattr(liq2, k).assign(a)
    c2.load_state_dict(state)
    _sweep(c2, liq2, DT, 3)
    np.testing.assert_array_equal(c2.node_mass.numpy(), ref_nodes)
    np.testing.assert_array_equal(liq2.active("mass"), ref_mass)
    assert c2.ledger()["error"] < 1e-9


def test_fallback_pore_sampling_matches_prepare_scene():
    from wick.io.sampling import sample_surface
    from wick.solver.coupling.pore_particles import sample_pores

    v, t = grid_cloth(7, 5, 0.023)
    f1, b1 = sample_pores(v, t, 2 * R0)
    f2, b2 = sample_surface(v, t, 2 * R0)
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_allclose(b1, b2, atol=1e-7)
    area = 7 * 5 * 0.023 ** 2
    assert 0.5 < len(f1) / (area / (2 * R0) ** 2) < 2.0  # about one per spacing^2 (rounded order)


def test_absorption_per_node_matches_a_brute_force_reference():
    """Seed 2.5 + eq 5 against a float64 brute force over every (particle, pore) pair: each
    particle loses dm_i = dt sum_j k^a a_ij |v_jf| h_ij^2 V_j lapW_ij m_j,cap (capped at its
    mass), pore j receives sum_i weight_ij dm_i / sum_j weight_ij and node n its w_n share.
    The kernels split this into a per-particle step, a per-pore gather and a per-particle
    resize (no per-pair atomics); the node masses must agree with the reference."""
    from wick.solver.sph.kernels import viscosity_laplacian_np

    n = 8
    v, t = grid_cloth(n, n, 2 * R0)
    porous = PorousParams(k_d=0.0)
    scene = make_scene(v, t, r0=R0, porous=porous)
    rng = np.random.default_rng(7)
    pos = [(rng.uniform(0.02, 0.06), rng.uniform(-1.8, 1.8) * R0, rng.uniform(0.02, 0.06)) for _ in range(12)]
    c, liq, cloth = build(scene, positions=pos)
    c.update_pore_particles()
    x_before = liq.active("x").astype(np.float64)
    r_before = liq.active("radius").astype(np.float64)
    m_before = liq.active("mass").astype(np.float64)
    node0 = c.node_mass.numpy().copy()
    c.porous_step(DT)
    # the pore quantities this step used (eqs 2-5; k_d = 0 and no node above s = 1: nothing else moved them)
    xp = c.pore_x.numpy().astype(np.float64)
    sat = c.pore_sat.numpy().astype(np.float64)
    flow = c.pore_flow.numpy().astype(np.float64)
    cap = c.pore_cap.numpy().astype(np.float64)
    vol = c.pore_volume.numpy().astype(np.float64)
    nodes = c.pore_nodes.numpy()
    wd = c.pore_wd.numpy()
    p = scene.porous
    d = x_before[:, None, :] - xp[None, :, :]
    r = np.linalg.norm(d, axis=2)
    hij = 0.5 * (4.0 * r_before[:, None] + c.h_pore)
    lv = np.linalg.norm(flow, axis=1)[None, :]
    cos_t = -np.einsum("ijk,jk->ij", d, flow) / np.maximum(r * lv, 1e-30)
    a0 = p.s_max - sat[None, :]
    a = np.maximum(0.0, np.minimum(a0, a0 + (p.s_max - 1.0) * cos_t))
    w = p.k_a * a * lv * hij ** 2 * vol[None, :] * viscosity_laplacian_np(r, hij) * cap[None, :]
    w[(r >= hij) | (r <= 1e-12 * hij)] = 0.0
    total = w.sum(axis=1)
    assert (total > 0).sum() >= 6  # most particles touch the cloth
    removed = np.minimum(DT * total, m_before)
    share = np.where(total[:, None] > 0, w * (removed / np.where(total > 0, total, 1.0))[:, None], 0.0)
    dm_pore = share.sum(axis=0)
    ref = np.zeros_like(node0)
    for k in range(3):
        np.add.at(ref, nodes[:, k], wd[:, k] * dm_pore)
    gain = c.node_mass.numpy() - node0
    assert np.abs(gain - ref).max() <= 1e-5 * np.abs(ref).max()
    # mass leaves the particles exactly as it arrives at the nodes, and radii follow the mass
    lost = m_before.sum() - liq.active("mass").astype(np.float64).sum()
    assert gain.sum() == pytest.approx(lost, rel=1e-12)
    assert float(c._absorbed.numpy()[0]) == pytest.approx(lost, rel=1e-12)
    m = liq.active("mass").astype(np.float64)
    np.testing.assert_allclose(liq.active("radius"), R0 * (m / scene.liquid.nominal_mass) ** (1 / 3), rtol=1e-5)
