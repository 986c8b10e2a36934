"""DFSPH liquid: hydrostatics, mass conservation, sources, free fall, compaction (CPU, small)."""

import math
import os
import warnings

import numpy as np
import pytest
import warp as wp

from wick.io.sampling import prepare_scene
from wick.solver.liquid import LiquidSolver
from wick.solver.spec import (BoxSource, ColliderSpec, LiquidParams, NozzleSource, SceneSpec,
                              SphereSource)

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")
G = 9.81


def _run(ls, t0, dt, n, callback=None):
    t = t0
    for k in range(n):
        ls.update_colliders(t + dt)
        ls.emit_sources(t, dt)
        ls.step(dt)
        ls.compact()
        t += dt
        if callback is not None:
            callback(k, t)
    return t


GAP = 1.1
"""Rest distance of a fluid lattice from an Akinci boundary (gamma = 1) [spacings]: the
first layer of a half-space lattice has rest density at 1.1 x 2 r0 from a flat boundary
sampled at 2 r0 (docs/liquid.md); blocks are placed there so they start at rest."""


def _tank(W, H, r0):
    """Open-topped box collider (closed above the liquid) of inner size W x H x W from the origin."""
    Ht = H + 0.1
    return ColliderSpec("tank", "box", center=(W / 2, Ht / 2, W / 2), half_extents=(W / 2, Ht / 2, W / 2))


def test_hydrostatic_tank():
    """10 x 10 x 16 column at rest in a box for 2 s: every constant-density solve converges to
    the 0.1 % average density error tolerance, the measured density error stays < 0.3 %, the
    floor carries the weight, pressure follows rho g d, nothing leaves the tank."""
    r0 = 0.01
    s = 2 * r0
    nx, ny = 10, 16
    L, H = nx * s, ny * s
    g0 = GAP * s - r0  # source box corner: first lattice centres GAP spacings from the walls
    W = (nx - 1) * s + 2 * GAP * s
    dt = 0.0025
    tol = 0.001
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=nx * nx * ny, surface_tension=0.0, adhesion=0.0,
                            density_tolerance=tol),
        sources=[BoxSource(lower=(g0, g0, g0), upper=(g0 + L, g0 + H, g0 + L))],
        colliders=[_tank(W, H, r0)]))
    ls = LiquidSolver(scene, DEVICE)
    rec = {"floor": [], "p": [], "pd": [], "rho_err": [], "solver_err": [], "its": []}

    def cb(k, t):
        st = ls.stats()
        rec["solver_err"].append(st["density_error"])
        rec["its"].append(st["density_iterations"])
        x = ls.x.numpy()[:ls.active_count()]
        assert np.all(x >= 0.0) and np.all(x[:, [0, 2]] <= W)
        if t < 1.0:
            return
        n = ls.active_count()
        rho = ls.density.numpy()[:n].astype(np.float64)
        m = ls.mass.numpy()[:n].astype(np.float64)
        kap = (ls.kappa.numpy()[:n] + ls.kappa_v.numpy()[:n]).astype(np.float64)
        rec["floor"].append(-ls.boundary_force.numpy()[:, 1].astype(np.float64).sum() / (m.sum() * G))
        # pressure p = rho0 k (rho / rho0)^2 in the core (away from walls, floor, surface)
        top = np.percentile(x[:, 1], 99.0) + r0
        core = ((np.abs(x[:, 0] - W / 2) < L / 2 - 3 * r0) & (np.abs(x[:, 2] - W / 2) < L / 2 - 3 * r0)
                & (x[:, 1] > 4 * r0) & (x[:, 1] < top - 8 * r0))
        p = 1000.0 * kap * (rho / 1000.0) ** 2
        rec["p"].append(p[core].mean())
        rec["pd"].append(1000.0 * G * (top - x[core, 1]).mean())
        full = ls.n_neighbors.numpy()[:n] >= 24  # interior particles (full neighbourhoods)
        rec["rho_err"].append(np.abs(rho[full] / 1000.0 - 1.0).mean())

    _run(ls, 0.0, dt, int(round(2.0 / dt)), cb)
    n = ls.active_count()
    x = ls.x.numpy()[:n]
    assert n == nx * nx * ny and np.all(np.isfinite(x))
    assert np.all(x[:, 1] < H + 0.1)
    floor = float(np.mean(rec["floor"]))
    p, pd = float(np.mean(rec["p"])), float(np.mean(rec["pd"]))
    print(f"floor/weight={floor:.4f} p={p:.1f} rho*g*d={pd:.1f} rho_err={np.mean(rec['rho_err']):.5f} "
          f"solver_err max={np.max(rec['solver_err']):.2e} iterations max={np.max(rec['its'])}")
    # the constant-density solve converges every step (never stopped by the iteration cap)
    assert np.max(rec["solver_err"]) <= tol
    assert np.max(rec["its"]) < scene.liquid.max_density_iterations
    assert np.mean(rec["rho_err"]) < 0.003
    assert abs(floor - 1.0) < 0.05  # the boundary carries the weight (time-averaged)
    assert abs(p / pd - 1.0) < 0.05  # hydrostatic pressure at depth


def test_sphere_drop_mass_and_containment():
    r0 = 0.01
    dt = 0.002
    half = 0.1
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=400),
        sources=[SphereSource(center=(0.0, 0.2, 0.0), radius=0.06, velocity=(0.3, 0.0, 0.0))],
        colliders=[ColliderSpec("box", "box", center=(0.0, 0.15, 0.0), half_extents=(half, 0.15, half))]))
    ls = LiquidSolver(scene, DEVICE)
    ls.emit_sources(0.0, dt)
    n0 = ls.active_count()
    m0 = ls.mass.numpy()[:n0].astype(np.float64).sum()
    assert n0 > 100
    assert m0 == pytest.approx(ls.emitted_mass_total, rel=1e-12)
    ids0 = np.sort(ls.ids.numpy()[:n0])

    def cb(k, t):
        n = ls.active_count()
        x = ls.x.numpy()[:n]
        assert n == n0
        assert np.all(np.abs(x[:, [0, 2]]) <= half) and np.all(x[:, 1] >= 0.0) and np.all(x[:, 1] <= 0.3)

    _run(ls, dt, dt, 300, cb)
    n = ls.active_count()
    m = ls.mass.numpy()[:n].astype(np.float64).sum()
    assert m == m0  # no mass created or destroyed (same float32 masses, summed in float64)
    assert np.array_equal(np.sort(ls.ids.numpy()[:n]), ids0)
    x = ls.x.numpy()[:n]
    assert x[:, 1].mean() < 0.1  # it fell and settled on the floor


def test_nozzle_delivers_configured_mass():
    r0 = 0.005
    rho0 = 1000.0
    R, speed, t_on, t_off = 0.012, 1.5, 0.01, 0.11
    dt = 0.0017  # not commensurate with the layer period on purpose
    scene = SceneSpec(
        gravity=(0.0, 0.0, 0.0),
        liquid=LiquidParams(particle_radius=r0, rest_density=rho0, capacity=3000,
                            surface_tension=0.0, adhesion=0.0),
        sources=[NozzleSource(origin=(0.0, 0.0, 0.0), direction=(1.0, 0.0, 0.0), radius=R, speed=speed,
                              start_time=t_on, stop_time=t_off)])
    ls = LiquidSolver(scene, DEVICE)
    expected = rho0 * math.pi * R ** 2 * speed * (t_off - t_on)
    seen = []
    t = 0.0
    while t < t_off + 3 * dt:
        ls.emit_sources(t, dt)
        seen.append((t, ls.emitted_mass_total))
        ls.step(dt)
        ls.compact()
        t += dt
    n = ls.active_count()
    m = ls.mass.numpy()[:n].astype(np.float64)
    one = m.max()
    print(f"nozzle: delivered {ls.emitted_mass_total:.6e} kg, expected {expected:.6e} kg, particle {one:.2e} kg")
    assert abs(ls.emitted_mass_total - expected) <= one
    assert abs(m.sum() - ls.emitted_mass_total) <= 1e-6 * expected
    assert float(ls.emitted_mass.numpy()[0]) == pytest.approx(ls.emitted_mass_total, rel=1e-12)
    # nothing before start_time, nothing after stop_time
    assert all(mm == 0.0 for tt, mm in seen if tt + dt <= t_on)
    after = [mm for tt, mm in seen if tt >= t_off]
    assert after and all(mm == after[0] for mm in after)
    # the stream moves at the nozzle speed along +x, layers ~2 r0 apart
    x = ls.x.numpy()[:n]
    v = ls.v.numpy()[:n]
    assert np.allclose(v.mean(axis=0), (speed, 0.0, 0.0), atol=0.05 * speed)
    assert np.all(np.hypot(x[:, 1], x[:, 2]) <= R + 2 * r0)
    ids = ls.ids.numpy()[:n]
    assert len(np.unique(ids)) == n


def test_capacity_error_is_clear():
    r0 = 0.01
    scene = SceneSpec(liquid=LiquidParams(particle_radius=r0, capacity=50),
                      sources=[BoxSource(lower=(0, 0, 0), upper=(0.1, 0.1, 0.1))])
    ls = LiquidSolver(scene, DEVICE)
    ls.emit_sources(0.0, 0.001)  # checked on the device: no host read while emitting
    assert ls.active_count() == 50  # what fits is stored
    with pytest.raises(RuntimeError, match=r"capacity is 50 particles.*requested 125 more.*at least 125"):
        ls.end_frame()  # the frame-end check names the capacity and what the sources need


def test_free_fall_single_particle():
    r0 = 0.01
    dt = 0.001
    y0 = 1.0
    scene = SceneSpec(liquid=LiquidParams(particle_radius=r0, capacity=4),
                      sources=[BoxSource(lower=(0.0, y0 - r0, 0.0), upper=(2 * r0, y0 + r0, 2 * r0))])
    ls = LiquidSolver(scene, DEVICE)
    n_steps = 500
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t = _run(ls, 0.0, dt, n_steps)
    assert ls.active_count() == 1
    y = float(ls.x.numpy()[0, 1])
    vy = float(ls.v.numpy()[0, 1])
    # symplectic Euler: y_n = y0 - g dt^2 n (n + 1) / 2 exactly; analytic 1/2 g t^2 within g t dt / 2
    y_discrete = y0 - 0.5 * G * dt * dt * n_steps * (n_steps + 1)
    assert abs(y - y_discrete) < 2e-5
    assert abs(y - (y0 - 0.5 * G * t * t)) <= 0.5 * G * t * dt + 2e-5
    assert vy == pytest.approx(-G * t, rel=1e-4)


def test_domain_kill_and_compaction_keep_ids():
    r0 = 0.01
    dt = 0.002
    scene = SceneSpec(gravity=(0.0, -9.81, 0.0),
                      liquid=LiquidParams(particle_radius=r0, capacity=64, domain_min=(-1.0, -0.05, -1.0),
                                          domain_max=(1.0, 1.0, 1.0), surface_tension=0.0, adhesion=0.0),
                      sources=[BoxSource(lower=(0.0, 0.0, 0.0), upper=(0.2, 0.02, 0.02))])
    ls = LiquidSolver(scene, DEVICE)
    ls.emit_sources(0.0, dt)
    n0 = ls.active_count()
    assert n0 == 10
    m_each = float(ls.mass.numpy()[0])
    # flag every other particle by hand (as the coupler does) and compact
    flags = np.zeros(ls.capacity, np.int32)
    flags[1:n0:2] = 1
    ls.remove_flag.assign(flags)
    ids_before = ls.ids.numpy()[:n0].copy()
    x_before = ls.x.numpy()[:n0].copy()
    ls.compact()
    n1 = ls.active_count()
    assert n1 == n0 // 2
    assert np.array_equal(ls.ids.numpy()[:n1], ids_before[0::2])  # stable, ids kept
    assert np.array_equal(ls.x.numpy()[:n1], x_before[0::2])
    assert not ls.remove_flag.numpy().any()
    assert int(ls.next_id.numpy()[0]) == n0  # ids are never reused
    # the rest falls out of the kill box: counted in killed_mass, then compacted away
    _run(ls, dt, dt, 60)
    assert ls.active_count() == 0
    assert float(ls.killed_mass.numpy()[0]) == pytest.approx(n1 * m_each, rel=1e-6)
    assert int(ls.killed_count.numpy()[0]) == n1


def test_state_dict_roundtrip_continues_identically():
    r0 = 0.01
    dt = 0.002
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=300),
        sources=[SphereSource(center=(0.0, 0.1, 0.0), radius=0.05)],
        colliders=[ColliderSpec("floor", "plane", center=(0.0, 0.0, 0.0), size=0.5)]))
    a = LiquidSolver(scene, DEVICE)
    t = _run(a, 0.0, dt, 10)
    state = a.state_dict()
    b = LiquidSolver(scene, DEVICE)
    b.load_state_dict(state)
    _run(a, t, dt, 5)
    _run(b, t, dt, 5)
    n = a.active_count()
    assert b.active_count() == n
    if wp.get_device(DEVICE).is_cuda:
        # on a GPU the grid's counting sort orders a bucket's particles as its atomics land
        # (solver/neighbors.py UniformGrid.counting; shot.deterministic keeps the radix sort), so
        # the neighbour sums of two runs may round differently: the same state to rounding
        np.testing.assert_allclose(a.x.numpy()[:n], b.x.numpy()[:n], rtol=0.0, atol=1e-7)
    else:
        np.testing.assert_array_equal(a.x.numpy()[:n], b.x.numpy()[:n])
    np.testing.assert_array_equal(a.ids.numpy()[:n], b.ids.numpy()[:n])


def test_pore_particles_carry_the_weight():
    """Pore particles (the coupler's hook) act as an Akinci boundary: liquid resting on a sheet
    of pore particles spanning a tank pushes on them with (time-averaged) its weight; the tank
    floor lies beyond the kernel support below the sheet, the walls only hold it laterally."""
    r0 = 0.01
    s = 2 * r0
    dt = 0.0025
    k = np.arange(-3, 4) * s
    gx, gz = np.meshgrid(k, k, indexing="ij")
    pore = np.column_stack([gx.ravel(), np.full(gx.size, -s), gz.ravel()]).astype(np.float32)
    P = pore.shape[0]
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=200, surface_tension=0.0, adhesion=0.0),
        # block centres GAP spacings above the sheet and from the walls: it starts at rest
        sources=[BoxSource(lower=(-0.06, -s + GAP * s - r0, -0.06), upper=(0.06, -s + GAP * s - r0 + 0.08, 0.06))],
        colliders=[ColliderSpec("tank", "box", center=(0.0, 0.02, 0.0),
                                half_extents=(0.05 + GAP * s, 0.08, 0.05 + GAP * s)),
                   # stand-in for the coupler's liquid-cloth CCD: a mesh at the sheet with no
                   # boundary samples of its own (the seed paper: SPH alone tunnels through cloth)
                   ColliderSpec("ccd", "plane", center=(0.0, -s, 0.0), size=0.14,
                                boundary_face=np.zeros(0, np.int32), boundary_bary=np.zeros((0, 3), np.float32))]))
    ls = LiquidSolver(scene, DEVICE)
    d = wp.get_device(DEVICE)
    pore_x = wp.array(pore, dtype=wp.vec3, device=d)
    pore_v = wp.zeros(P, dtype=wp.vec3, device=d)
    pore_volume = wp.zeros(P, dtype=wp.float32, device=d)
    ls.set_pore_particles(pore_x, pore_v, pore_volume)
    forces = []
    _run(ls, 0.0, dt, 320, lambda k_, t: forces.append(ls.pore_force.numpy().astype(np.float64).sum(0))
         if t > 0.4 else None)
    n = ls.active_count()
    weight = ls.mass.numpy()[:n].astype(np.float64).sum() * G
    f = np.mean(forces, axis=0)
    print(f"pore force {f} weight {weight:.4f}")
    assert ls.x.numpy()[:n, 1].min() > -s  # nobody went through the sheet
    assert abs(-f[1] / weight - 1.0) < 0.05
    assert abs(f[0]) < 0.02 * weight and abs(f[2]) < 0.02 * weight
    vol = pore_volume.numpy()
    assert np.all(vol > 0.0)  # Akinci volumes written back for the coupler
    np.testing.assert_allclose(vol, ls.boundary_volume.numpy()[ls.collider_boundary_count:])


def test_cfl_warning_once():
    scene = SceneSpec(gravity=(0.0, 0.0, 0.0), liquid=LiquidParams(particle_radius=0.01, capacity=4),
                      sources=[BoxSource(lower=(0, 0, 0), upper=(0.02, 0.02, 0.02), velocity=(50.0, 0.0, 0.0))])
    ls = LiquidSolver(scene, DEVICE)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        _run(ls, 0.0, 0.001, 3)
        steps_only = len(w)
        for k in range(3):  # the check runs once per frame (no host read inside a step)
            _run(ls, 0.001 * (3 + k), 0.001, 1)
            ls.end_frame()
    msgs = [str(x.message) for x in w if issubclass(x.category, RuntimeWarning) and "CFL" in str(x.message)]
    assert steps_only == 0
    assert len(msgs) == 1
    assert "v_max = 50" in msgs[0]


def test_neighbour_list_overflow_is_reported_with_the_key_to_raise():
    """A block at rest has ~30 neighbours within h = 4 r0: with lists 8 wide the frame-end
    check warns once, naming the count seen and the config key; with the default width none
    are dropped (the largest count fits)."""
    import warnings

    r0 = 0.01

    def block(width):
        scene = SceneSpec(liquid=LiquidParams(particle_radius=r0, capacity=200, max_fluid_neighbors=width),
                          sources=[BoxSource(lower=(0, 0, 0), upper=(0.1, 0.1, 0.1))])
        ls = LiquidSolver(scene, DEVICE)
        ls.emit_sources(0.0, 0.001)
        ls.step(0.001)
        return ls

    ls = block(8)
    with pytest.warns(RuntimeWarning, match=r"had (\d+) neighbours but the lists keep 8.*liquid.max_fluid_neighbors"):
        ls.end_frame(0.001)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        ls.end_frame(0.002)  # once only
        ok = block(64)
        ok.end_frame(0.001)
    n = ok.fluid_neighbors.count.numpy()[:ok.active_count()]
    assert 20 <= n.max() < 64 and int(ok.fluid_neighbors.overflow.numpy()[0]) == 0


def test_step_max_speed_is_the_largest_particle_speed():
    """The advection's speed maximum (spread over solver/slots.py's SLOTS words, so the
    particles do not queue on one word) is exactly the largest |v| of the step: a block of
    200 particles thrown with a spread of speeds, checked against numpy every step."""
    scene = SceneSpec(gravity=(0.0, -9.81, 0.0), liquid=LiquidParams(particle_radius=0.01, capacity=400),
                      sources=[BoxSource(lower=(0, 0, 0), upper=(0.1, 0.04, 0.1), velocity=(0.0, 0.0, 0.0))])
    ls = LiquidSolver(scene, DEVICE)
    _run(ls, 0.0, 0.001, 1)
    n = int(ls.count.numpy()[0])
    v = np.zeros((ls.capacity, 3), np.float32)
    v[:n, 0] = np.random.default_rng(3).permutation(np.linspace(0.1, 2.0, n))  # the fastest anywhere
    assert int(np.argmax(v[:n, 0])) % 32 != 0
    ls.v.assign(v)
    for k in range(5):
        _run(ls, 0.001 * (1 + k), 0.001, 1)
        vv = ls.v.numpy()[:n]
        assert ls.stats()["max_speed"] == pytest.approx(float(np.linalg.norm(vv, axis=1).max()), rel=1e-6)


def _jet_onto_floor(div_bound: float, den_bound: float, steps: int = 90):
    """A 3 m/s jet (r0 = 1 cm) straight down onto a floor, dt = 1/600 s (fig3_full's speed and
    substep): each step's solver statistics (iterations, average and largest residuals)."""
    r0 = 0.01
    dt = 1.0 / 600.0
    tol = 0.001
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=4000, surface_tension=0.0, adhesion=0.0,
                            density_tolerance=tol, divergence_tolerance=tol,
                            density_particle_bound=den_bound, divergence_particle_bound=div_bound),
        sources=[NozzleSource(origin=(0.0, 0.12, 0.0), direction=(0.0, -1.0, 0.0), radius=0.05, speed=3.0,
                              start_time=0.0, stop_time=1.0)],
        colliders=[ColliderSpec("floor", "box", center=(0.0, -0.05, 0.0), half_extents=(0.4, 0.05, 0.4))]))
    ls = LiquidSolver(scene, DEVICE)
    rec = []
    _run(ls, 0.0, dt, steps, lambda k, t: rec.append(ls.stats()))
    return rec, scene.liquid, tol


def test_particle_bounds_of_the_solves():
    """The solves' stopping rules (BK17 Alg. 2/3 plus the per-particle bound): each solve ends at
    the iteration cap or with its average residual at most the tolerance and, where a bound b is
    set, no particle's residual above b x tolerance. In a jet's impact the divergence bound is what
    drives that solve (largest particle residuals far above 10 x tol without it), and leaving it
    off, the default, saves divergence iterations (here 1.4-1.5 against 2.1 per step on the CPU
    and on an H200; in fig3_full 2.1 against 9.4, with 10.5 density iterations against 7.3).
    The density solve's own bound holds either way (checked every step above)."""
    free, p, tol = _jet_onto_floor(div_bound=0.0, den_bound=10.0)
    bound, _, _ = _jet_onto_floor(div_bound=10.0, den_bound=10.0)
    for rec, b in ((free, 0.0), (bound, 10.0)):
        hit = [s for s in rec if s["count"] > 0 and s["divergence_error_max"] > 0.0]
        assert len(hit) > 30
        for s in hit:
            assert s["density_iterations"] == p.max_density_iterations or (
                s["density_error"] <= tol and s["density_error_max"] <= 10.0 * tol)
            assert s["divergence_iterations"] == p.max_divergence_iterations or s["divergence_error"] <= tol
            if b > 0.0:
                assert s["divergence_iterations"] == p.max_divergence_iterations or \
                    s["divergence_error_max"] <= b * tol
    # the impact makes the bound matter: without it, single particles end far above 10 x tol
    assert max(s["divergence_error_max"] for s in free) > 30.0 * tol
    it_free = np.mean([s["divergence_iterations"] for s in free[30:]])
    it_bound = np.mean([s["divergence_iterations"] for s in bound[30:]])
    den_free = np.mean([s["density_iterations"] for s in free[30:]])
    den_bound = np.mean([s["density_iterations"] for s in bound[30:]])
    print(f"divergence iterations {it_free:.2f} (no bound) vs {it_bound:.2f} (bound 10); density {den_free:.2f} vs "
          f"{den_bound:.2f}; density error max {max(s['density_error'] for s in free):.2e} vs "
          f"{max(s['density_error'] for s in bound):.2e}")
    assert it_free < 0.8 * it_bound
    # no bound on the density solve: only its average is held
    loose, _, _ = _jet_onto_floor(div_bound=0.0, den_bound=0.0, steps=60)
    assert max(s["density_error_max"] for s in loose) > 10.0 * tol
    assert all(s["density_error"] <= tol or s["density_iterations"] == p.max_density_iterations for s in loose)


def _free_jet(barrel_length=None, steps: int = 120, surface_tension: float = 0.0):
    """A 3 m/s nozzle jet (R = 8 cm, r0 = 1 cm) in zero gravity for 0.2 s. Returns (speeds [m/s], radial speeds [m/s], density / rho0, solver)."""
    r0 = 0.01
    dt = 1.0 / 600.0
    speed = 3.0
    scene = SceneSpec(
        gravity=(0.0, 0.0, 0.0),
        liquid=LiquidParams(particle_radius=r0, capacity=4000, surface_tension=surface_tension),
        sources=[NozzleSource(origin=(0.0, 0.0, 0.0), direction=(0.0, 0.0, 1.0), radius=0.08, speed=speed,
                              barrel_length=barrel_length)])
    ls = LiquidSolver(scene, DEVICE)
    _run(ls, 0.0, dt, steps)
    n = ls.active_count()
    v = ls.v.numpy()[:n].astype(np.float64)
    return np.linalg.norm(v, axis=1), np.hypot(v[:, 0], v[:, 1]), ls.density.numpy()[:n] / 1000.0, ls


def test_nozzle_stream_keeps_the_nozzle_speed():
    """A free jet leaves at the nozzle speed and stays a coherent stream. Without surface
    tension nothing should change its velocity at all: the square lattice is at the SPH rest
    density (no pressure), and the barrel (the liquid behind the nozzle, 4 r0 by default) holds
    the newest layers: every particle at 3 m/s to 0.1 %. With Akinci cohesion (0.05, the default)
    the stream's surface pulls at it: within 3 % of the nozzle speed, sideways speeds below 5 %
    of it. Without the barrel that pull is enough: the layers near the nozzle are pushed back
    onto the next ones, pile up and burst into spray at twice the nozzle speed."""
    s, vr, rho, ls = _free_jet()
    print(f"barrel, no tension: speed {s.min():.4f}..{s.max():.4f} m/s, radial max {vr.max():.4f}, "
          f"density max {rho.max():.4f}")
    assert ls.active_count() > 1000
    assert np.all(np.abs(s - 3.0) < 0.001 * 3.0) and vr.max() < 0.001 * 3.0
    assert 0.995 < rho.max() < 1.001  # the stream's core at the rest density, no more
    s, vr, rho, _ = _free_jet(surface_tension=0.05)
    print(f"barrel, tension 0.05: speed {s.min():.3f}..{s.max():.3f} m/s, radial max {vr.max():.3f}")
    assert np.all(np.abs(s - 3.0) < 0.03 * 3.0) and vr.max() < 0.05 * 3.0
    s0, vr0, _, _ = _free_jet(barrel_length=0.0, surface_tension=0.05)
    print(f"no barrel, tension 0.05: speed {s0.min():.3f}..{s0.max():.3f} m/s, radial max {vr0.max():.3f}")
    assert s0.max() > 1.5 * 3.0 and vr0.max() > 0.5 * 3.0
