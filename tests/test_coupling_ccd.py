"""Liquid-cloth CCD (issue 4 item 8): no liquid particle crosses the cloth between substeps."""

from __future__ import annotations

import numpy as np
import warp as wp

from coupling_stubs import DEVICE, build, grid_cloth, make_scene
from wick.solver.spec import PorousParams

R0 = 0.005
DT = 1.0 / 192.0


@wp.kernel
def _advect(count: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), dt: float):
    i = wp.tid()
    if i < count[0]:
        x[i] = x[i] + dt * v[i]


def _step(c, liq, dt, cloth=None, cloth_dx=None):
    """One substep in Simulation's order, the liquid step replaced by x += v dt and the cloth
    step by an optional rigid displacement cloth_dx [m] (velocity cloth_dx / dt)."""
    c.update_pore_particles()  # remembers x_old
    wp.launch(_advect, dim=liq.x.shape[0], inputs=[liq.count, liq.x, liq.v, dt], device=DEVICE)
    c.liquid_cloth_ccd(dt)  # pass 1
    if cloth_dx is not None:
        xc = cloth.x.numpy()
        cloth.x.assign(xc + np.asarray(cloth_dx, np.float32))
        cloth.v.assign(np.tile(np.asarray(cloth_dx, np.float32) / dt, (len(xc), 1)))
    c.porous_step(dt)  # pass 2 (porous model itself disabled in these tests)


def test_10k_particles_at_10_m_per_s_never_cross_a_sheet():
    # coarse 1 m sheet at y = 0, absorption off; particles 1-50 mm above it at 10 m/s
    v, t = grid_cloth(10, 10, 0.1, origin=(-0.5, 0.0, -0.5))
    n = 10_000
    rng = np.random.default_rng(0)
    xz = rng.uniform(-0.45, 0.45, size=(n, 2))
    # a few hundred aimed exactly at nodes and edge midpoints (watertightness of the test)
    grid = np.stack(np.meshgrid(np.arange(-4, 5) * 0.1, np.arange(-4, 5) * 0.1), -1).reshape(-1, 2)
    xz[: len(grid)] = grid
    xz[len(grid): 2 * len(grid)] = grid + np.array([0.05, 0.0])
    xz[2 * len(grid): 3 * len(grid)] = grid + np.array([0.05, 0.05])
    y = rng.uniform(0.001, 0.05, size=n)
    pos = np.column_stack([xz[:, 0], y, xz[:, 1]])
    vel = np.column_stack([rng.normal(0, 1.0, n), np.full(n, -10.0), rng.normal(0, 1.0, n)])
    scene = make_scene(v, t, r0=R0, porous=PorousParams(enabled=False), capacity=n)
    c, liq, cloth = build(scene, positions=pos, velocities=vel)
    assert c.pore_count > 0
    for _ in range(4):
        _step(c, liq, DT)
        x = liq.active("x")
        assert (x[:, 1] > 0.0).sum() == n, "a particle crossed the sheet"
    x = liq.active("x")
    vv = liq.active("v")
    # every particle met the sheet: it sits on its side, at least the offset away, with its
    # approaching normal velocity removed and its tangential velocity kept
    assert int(c.ccd.hits.numpy()[0]) >= n
    assert (x[:, 1] >= c.ccd.offset - 1e-6).all()
    assert (x[:, 1] <= np.maximum(pos[:, 1], c.ccd.offset) + 1e-6).all()
    # (4 ulp of the 10 m/s approach speed, 3.8e-6 m/s: the normal part is removed from float32
    # velocities of that size; CUDA fast math leaves -1.5e-6 m/s, tenth session)
    assert (vv[:, 1] >= -4.0 * np.spacing(np.float32(10.0))).all()
    np.testing.assert_allclose(vv[:, 0], vel[:, 0], atol=1e-5)
    np.testing.assert_allclose(vv[:, 2], vel[:, 2], atol=1e-5)


def test_particles_from_both_sides_stay_on_their_side():
    v, t = grid_cloth(8, 8, 0.05, origin=(-0.2, 0.0, -0.2))
    n = 2000
    rng = np.random.default_rng(3)
    side = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    pos = np.column_stack([rng.uniform(-0.15, 0.15, n), side * rng.uniform(0.002, 0.03, n), rng.uniform(-0.15, 0.15, n)])
    vel = np.column_stack([rng.normal(0, 2, n), -side * rng.uniform(2, 12, n), rng.normal(0, 2, n)])
    scene = make_scene(v, t, r0=R0, porous=PorousParams(enabled=False), capacity=n)
    c, liq, cloth = build(scene, positions=pos, velocities=vel)
    for _ in range(3):
        _step(c, liq, DT)
        y = liq.active("x")[:, 1]
        assert (np.sign(y) == side).all()


def test_moving_cloth_does_not_sweep_past_resting_particles():
    # particles rest 10 mm above a sheet; the sheet then sweeps up through where they are
    v, t = grid_cloth(6, 6, 0.05, origin=(-0.15, 0.0, -0.15))
    n = 200
    rng = np.random.default_rng(5)
    pos = np.column_stack([rng.uniform(-0.1, 0.1, n), np.full(n, 0.01), rng.uniform(-0.1, 0.1, n)])
    scene = make_scene(v, t, r0=R0, porous=PorousParams(enabled=False), capacity=n)
    c, liq, cloth = build(scene, positions=pos)
    _step(c, liq, DT)  # nothing moves
    assert np.allclose(liq.active("x")[:, 1], 0.01)
    _step(c, liq, DT, cloth, (0.0, 0.03, 0.0))  # the sheet jumps 30 mm up in one substep
    y = liq.active("x")[:, 1]
    assert (y > 0.03).all()  # still above the sheet, pushed along with it
    vy = liq.active("v")[:, 1]
    np.testing.assert_allclose(vy, 0.03 / DT, rtol=1e-4)  # moves with the cloth (no approach)
    # and a sideways-and-down sweep of a tilted sheet (carry-along reach grows with the motion)
    for _ in range(3):
        _step(c, liq, DT, cloth, (0.004, 0.02, -0.003))
        cy = cloth.x.numpy()[0, 1]
        assert (liq.active("x")[:, 1] > cy).all()
