"""Issue 4 scene tests with the real LiquidSolver / ClothSolver / Coupler (Simulation).

Every `step_frame` also runs `Coupler.check_ledger`, which raises when the mass ledger drifts
beyond 1e-5 relative, so each scene here checks the ledger every frame as well.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from coupling_stubs import DEVICE, grid_cloth
from wick.io.sampling import prepare_scene
from wick.solver.simulation import Simulation
from wick.solver.spec import BoxSource, ClothMaterial, ClothSpec, SceneSpec, SphereSource


@wp.kernel
def _ray_parity(mesh: wp.uint64, x: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.int32)):
    """Number of cloth crossings of the ray from x straight up (odd = below the cloth)."""
    i = wp.tid()
    p = x[i]
    d = wp.vec3(0.0, 1.0, 0.0)
    c = int(0)
    for _k in range(64):
        q = wp.mesh_query_ray(mesh, p, d, 100.0)
        if not q.result:
            break
        c += 1
        p = p + d * (q.t + 1.0e-6)
    out[i] = c


def _below_cloth(sim) -> int:
    n = int(sim.liquid.count.numpy()[0])
    if n == 0:
        return 0
    pts = wp.clone(sim.cloth.x)
    mesh = wp.Mesh(points=pts, indices=wp.clone(sim.cloth.tri_indices))
    out = wp.zeros(n, dtype=wp.int32, device=sim.device)
    wp.launch(_ray_parity, dim=n, inputs=[mesh.id, sim.liquid.x[:n]], outputs=[out], device=sim.device)
    return int((out.numpy() % 2 == 1).sum())


def _sheet(size, quads, pins="edges", y=0.0):
    v, t = grid_cloth(quads, quads, size / quads, origin=(-size / 2, y, -size / 2))
    h = size / 2
    if pins == "edges":
        pin = [i for i in range(len(v)) if abs(abs(v[i, 0]) - h) < 1e-6 or abs(abs(v[i, 2]) - h) < 1e-6]
    elif pins == "corners":
        pin = [i for i in range(len(v)) if abs(abs(v[i, 0]) - h) < 1e-6 and abs(abs(v[i, 2]) - h) < 1e-6]
    else:
        pin = []
    return v, t, np.asarray(pin, np.int32)


def _sim(scene):
    sim = Simulation(prepare_scene(scene), DEVICE)
    sim.prime()
    return sim


# ---------------------------------------------------------------------------------------
def test_droplet_on_horizontal_cloth_is_absorbed_near_the_contact():
    r0 = 0.004
    v, t, pins = _sheet(0.2, 20)
    scene = SceneSpec(substeps=8)
    scene.liquid.particle_radius = r0
    scene.liquid.capacity = 1000
    scene.sources = [SphereSource(center=(0.0, 0.02, 0.0), radius=0.012)]
    scene.cloths = [ClothSpec(name="sheet", vertices=v, triangles=t, pin_indices=pins)]
    sim = _sim(scene)
    n0 = int(sim.liquid.count.numpy()[0])
    assert n0 > 10
    r = np.linalg.norm(v[:, [0, 2]], axis=1)
    smax_seen = 0.0
    absorbed = []
    for f in range(30):
        sim.step_frame()  # raises if the ledger drifts
        s = sim.cloth.node_saturation.numpy()
        smax_seen = max(smax_seen, float(s.max()))
        absorbed.append(sim.ledger()["absorbed"])
        if f == 3:  # just after the contact: wet under the drop only
            assert s[r < 0.02].max() > 0.05
            assert s[r > 0.06].max() < 0.2 * s[r < 0.02].max()
    led = sim.ledger()
    assert int(sim.liquid.count.numpy()[0]) < n0  # particles absorbed whole and removed
    assert all(b >= a - 1e-12 for a, b in zip(absorbed, absorbed[1:]))  # never given back (to roundoff)
    assert led["absorbed"] > 0.3 * led["injected"]
    assert led["error"] < 1e-9
    assert smax_seen <= scene.porous.s_max + 1e-6
    s = sim.cloth.node_saturation.numpy()
    # the wet spot is where the drop is: a few particles skid to the pinned edge and wet a few
    # nodes there (which ones depends on round-off), so the far field is judged by its 95th
    # percentile and its mean
    outer = s[r > 0.06]
    assert s[r < 0.02].mean() > 1.5 * np.percentile(outer, 95)
    assert s[r < 0.02].mean() > 5.0 * outer.mean()
    # wet weight goes to the cloth
    np.testing.assert_allclose(sim.cloth.node_liquid_mass.numpy().sum(), led["absorbed"], rtol=1e-5)


def test_presaturated_cloth_drips_and_loses_what_the_drips_carry():
    v, t, pins = _sheet(0.1, 10)
    scene = SceneSpec(substeps=8)
    scene.liquid.particle_radius = 0.004
    scene.liquid.capacity = 2000
    scene.cloths = [ClothSpec(name="sheet", vertices=v, triangles=t, pin_indices=pins, initial_saturation=1.5)]
    sim = _sim(scene)
    absorbed0 = sim.ledger()["absorbed"]
    assert sim.ledger()["injected"] == pytest.approx(absorbed0, rel=1e-12)
    sim.step_frame()
    n = int(sim.liquid.count.numpy()[0])
    assert n > 0
    led = sim.ledger()
    x = sim.liquid.x.numpy()[:n].copy()
    cloth_y = sim.cloth.x.numpy()[:, 1].copy()
    assert (x[:, 1] < cloth_y.max()).all()  # the drips appear below the cloth
    assert _below_cloth(sim) == n
    assert (sim.liquid.drip_age.numpy()[:n] >= 0).all()
    # node liquid mass fell by what the drips carry
    assert absorbed0 - led["absorbed"] == pytest.approx(led["in_flight"] + led["free"], rel=1e-9)
    assert led["in_flight"] > 0.1 * absorbed0
    for _ in range(3):
        sim.step_frame()
    n2 = int(sim.liquid.count.numpy()[0])
    x2 = sim.liquid.x.numpy()[:n2].copy()
    assert x2[:, 1].mean() < x[:, 1].mean()  # they fall


def test_wet_cloth_sags_more_than_dry():
    """Wet weight: node mass = solid + liquid. The default material is free up to its stretch
    limit (a corner-pinned sheet hangs at that limit whatever it weighs), so this uses an
    elastic one (stretch_limit 1, no strain-limiting passes) whose sag depends on the load."""
    sag = {}
    for s0 in (0.0, 1.0):
        v, t, pins = _sheet(0.2, 10, pins="corners")
        scene = SceneSpec(substeps=8)
        scene.liquid.particle_radius = 0.004
        scene.liquid.capacity = 1000
        scene.porous.k_d = 0.0
        scene.cloth.strain_limit_iterations = 0
        mat = ClothMaterial(stretch_limit=1.0, stretch_stiffness=50.0, damping=5.0)
        scene.cloths = [ClothSpec(name="sheet", vertices=v, triangles=t, pin_indices=pins, initial_saturation=s0,
                                  material=mat)]
        sim = _sim(scene)
        for _ in range(24):
            sim.step_frame()
        centre = int(np.argmin(np.linalg.norm(v[:, [0, 2]], axis=1)))
        sag[s0] = -float(sim.cloth.x.numpy()[centre, 1])
        if s0 > 0:
            assert int(sim.liquid.count.numpy()[0]) == 0  # s = 1: nothing to drip
            assert sim.cloth.node_liquid_mass.numpy().sum() > 5 * sim.cloth.node_solid_mass.numpy().sum()
    assert sag[0.0] > 0.0
    assert sag[1.0] > sag[0.0] + 0.003


@pytest.mark.parametrize("compliant, concurrent", [(False, False), (True, False), (True, True)],
                         ids=["rigid-pores", "compliant-pores", "compliant-pores-concurrent-cloth"])
def test_liquid_pushes_a_free_cloth_and_momentum_is_shared(compliant, concurrent):
    """Two-way coupling: a liquid slab at 1 m/s hits a free cloth (no gravity, no absorption);
    the cloth is pushed along and the total momentum is conserved (to 1 %: the added-mass
    sharing is exact and the PD result of a pin-free cloth is projected onto its momentum).
    The elastic sheet struck in its middle whips its edges forward, so it moves at least as
    fast as the common velocity, but not twice as fast. With the compliant pores (A6: the
    cloth yields inside the pressure solve) it overshoots the common velocity less: 1.29x
    against 1.55x with the pores a rigid wall within the liquid step (CPU), held to 1.4x; with
    the concurrent cloth (the liquid's forces a substep late) 1.35x against 1.50x with rigid pores."""
    r0 = 0.004
    v, t, _ = _sheet(0.16, 8, pins=None)
    scene = SceneSpec(substeps=8, gravity=(0.0, 0.0, 0.0))
    scene.liquid.particle_radius = r0
    scene.liquid.capacity = 1000
    scene.porous.enabled = False
    scene.coupling.compliant_pores = compliant
    scene.coupling.concurrent_cloth = concurrent
    scene.sources = [BoxSource(lower=(-0.04, 0.012, -0.04), upper=(0.04, 0.052, 0.04), velocity=(0.0, -1.0, 0.0))]
    scene.cloths = [ClothSpec(name="sheet", vertices=v, triangles=t, material=ClothMaterial(areal_density=0.5))]
    sim = _sim(scene)
    assert sim.coupler.compliant_pores is compliant and sim.concurrent_cloth is concurrent
    n = int(sim.liquid.count.numpy()[0])
    ml = sim.liquid.mass.numpy()[:n].astype(np.float64)
    mc = sim.cloth.node_solid_mass.numpy().astype(np.float64)
    p0 = (ml[:, None] * sim.liquid.v.numpy()[:n]).sum(0)
    com0 = (mc * sim.cloth.x.numpy()[:, 1]).sum() / mc.sum()
    for _ in range(4):
        sim.step_frame()
    pl = (ml[:, None] * sim.liquid.v.numpy()[:n]).sum(0)
    pc = (mc[:, None] * sim.cloth.v.numpy()).sum(0)
    assert pc[1] < 0.0
    v_common = p0[1] / (ml.sum() + mc.sum())
    assert 0.75 * v_common > pc[1] / mc.sum() > 2.0 * v_common  # the cloth moves with the liquid
    if compliant:
        assert pc[1] / mc.sum() > 1.4 * v_common, pc[1] / mc.sum() / v_common
    assert (pl + pc)[1] == pytest.approx(p0[1], rel=0.01)  # momentum goes to the cloth, not lost
    assert float(np.abs((pl + pc)[[0, 2]]).max()) < 0.01 * abs(p0[1])
    com = (mc * sim.cloth.x.numpy()[:, 1]).sum() / mc.sum()
    assert com - com0 < -0.1
    assert _below_cloth(sim) == 0


@pytest.mark.slow
def test_10k_particles_at_10_m_per_s_do_not_cross_the_sheet():
    """10,000 particles shot at 10 m/s (about 10 particle spacings per substep) at a sheet
    pinned at its edges, absorption off: no particle ends a substep below the sheet."""
    r0 = 0.0025
    v, t, pins = _sheet(0.4, 8)
    scene = SceneSpec(substeps=8)
    scene.liquid.particle_radius = r0
    scene.liquid.capacity = 11000
    scene.porous.enabled = False
    a = 0.055
    scene.sources = [BoxSource(lower=(-a, 0.006, -a), upper=(a, 0.006 + 0.109, a), velocity=(0.0, -10.0, 0.0))]
    scene.cloths = [ClothSpec(name="sheet", vertices=v, triangles=t, pin_indices=pins)]
    sim = _sim(scene)
    n = int(sim.liquid.count.numpy()[0])
    assert n >= 10_000
    for _ in range(10):
        sim.substep()
        assert _below_cloth(sim) == 0
    assert int(sim.coupler.ccd.hits.numpy()[0]) > n  # the CCD did the work
    assert float(sim.cloth.x.numpy()[:, 1].min()) < -0.05  # the sheet was hit hard
