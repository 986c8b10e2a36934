"""DFSPH liquid validation (CPU, small): energy of a ball dropped on a floor, a puddle that
comes to rest, and a dam break against the experiment of Martin & Moyce 1952."""

import os
import warnings

import numpy as np
import pytest

from wick.io.sampling import prepare_scene
from wick.solver.liquid import LiquidSolver
from wick.solver.spec import BoxSource, ColliderSpec, LiquidParams, SceneSpec, SphereSource

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")
G = 9.81
GAP = 1.1  # rest distance of a fluid lattice from an Akinci boundary [spacings] (docs/liquid.md)


def _energy(ls):
    """Kinetic + potential energy relative to y = 0 [J] (float64)."""
    n = ls.active_count()
    m = ls.mass.numpy()[:n].astype(np.float64)
    x = ls.x.numpy()[:n].astype(np.float64)
    v = ls.v.numpy()[:n].astype(np.float64)
    return float((m * (0.5 * (v * v).sum(1) + G * x[:, 1])).sum())


def _ball_on_floor(r0, center, velocity, floor_size):
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=2000),
        sources=[SphereSource(center=center, radius=0.08, velocity=velocity)],
        colliders=[ColliderSpec("floor", "plane", center=(0, 0, 0), normal=(0, 1, 0), size=floor_size)]))
    return LiquidSolver(scene, DEVICE)


def _steps(ls, dt, n, callback=None):
    t = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # CFL note at the splash front
        for k in range(n):
            ls.emit_sources(t, dt)
            ls.step(dt)
            ls.compact()
            t += dt
            if callback is not None:
                callback(k, t)


def test_drop_on_floor_never_gains_energy():
    """The ball of issue 2 (r0 = 8 mm, R = 8 cm, 515 particles) falling from 0.42 m at 1 m/s
    onto a plane, 20 substeps at 24 fps: through impact and splash the mechanical energy
    (kinetic + potential above the floor) never exceeds its initial value by > 5 %, and the
    splash dissipates (as a liquid does) rather than rebounds."""
    ls = _ball_on_floor(0.008, (0.0, 0.5, 0.0), (0.0, -1.0, 0.0), 3.0)
    dt = 1.0 / 24.0 / 20.0
    ls.emit_sources(0.0, dt)
    assert ls.active_count() == 515
    e0 = _energy(ls)
    rec = []
    _steps(ls, dt, int(round(0.6 / dt)), lambda k, t: rec.append((t, _energy(ls), ls.stats()["max_speed"])))
    e = np.array([r[1] for r in rec])
    t = np.array([r[0] for r in rec])
    print(f"E max/E0 = {e.max() / e0:.4f}, E(0.6 s)/E0 = {e[-1] / e0:.3f}, "
          f"max speed {max(r[2] for r in rec):.2f} m/s")
    assert e.max() <= 1.05 * e0
    assert e[-1] < 0.8 * e0  # the impact dissipates energy (no elastic rebound)
    assert e[t < 0.15].min() > 0.99 * e0  # free fall before the impact keeps it


def test_puddle_comes_to_rest_on_the_floor():
    """The same ball released just above a 2 m floor (bottom 2 cm above it): after 2 s the
    puddle is at rest (mean speed < 2 cm/s), everything is still on the floor patch (nobody
    skated off), and its centre has not drifted."""
    ls = _ball_on_floor(0.008, (0.0, 0.1, 0.0), (0.0, 0.0, 0.0), 2.0)
    dt = 1.0 / 24.0 / 20.0
    ls.emit_sources(0.0, dt)
    n0 = ls.active_count()
    _steps(ls, dt, int(round(2.0 / dt)))
    n = ls.active_count()
    x = ls.x.numpy()[:n].astype(np.float64)
    v = ls.v.numpy()[:n].astype(np.float64)
    speed = np.linalg.norm(v, axis=1)
    print(f"mean speed {speed.mean() * 100:.2f} cm/s, max {speed.max() * 100:.2f} cm/s, "
          f"radius {np.hypot(x[:, 0], x[:, 2]).max():.3f} m, centre {x.mean(0)}")
    assert n == n0
    assert speed.mean() < 0.02
    assert np.all(np.abs(x[:, [0, 2]]) < 1.0) and np.all(x[:, 1] > 0.0) and np.all(x[:, 1] < 0.05)
    assert np.hypot(*x[:, [0, 2]].mean(0)) < 0.02


# Martin & Moyce 1952, Phil. Trans. R. Soc. A 244, 312-324, Fig. 3, n^2 = 2 (column height 2a),
# a = 2.25 in: surge front Z = z / a against T = t sqrt(2 g / a) (digitised as in PySPH's
# pysph/examples/db_exp_data.py).
MARTIN_MOYCE = np.array([[0.832, 1.217], [1.219, 1.474], [1.997, 2.292], [2.547, 2.995],
                         [3.345, 4.134], [4.034, 4.944]])


def test_dam_break_front_follows_martin_moyce():
    """A 3D water column a = 0.1 m wide, 2a high, 4 particles deep (r0 = 5 mm, 800 particles)
    between the walls of a tank collapses on the floor; its surge front Z(T) is within 15 % of
    Martin & Moyce at T = 1, 2, 2.5."""
    r0, a = 0.005, 0.1
    s = 2 * r0
    nz = 4
    g0 = GAP * s - r0  # the block's corner: first lattice centres GAP spacings from the walls
    depth = (nz - 1) * s + 2 * GAP * s
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=1000, surface_tension=0.0, adhesion=0.0),
        sources=[BoxSource(lower=(g0, g0, g0), upper=(g0 + a, g0 + 2 * a, g0 + nz * s))],
        colliders=[ColliderSpec("tank", "box", center=(2 * a, 1.5 * a, depth / 2),
                                half_extents=(2 * a, 1.5 * a, depth / 2))]))
    ls = LiquidSolver(scene, DEVICE)
    dt = 0.001
    ls.emit_sources(0.0, dt)
    n = ls.active_count()
    assert n == 10 * 20 * nz
    scale = np.sqrt(2 * G / a)
    t, out = 0.0, {}
    for T in (1.0, 2.0, 2.5):
        while t * scale < T - 1e-9:
            ls.step(dt)
            t += dt
        x = ls.x.numpy()[:n]
        connected = ls.n_neighbors.numpy()[:n] >= 4  # the front of the surge, not a lone droplet
        out[T] = (x[connected, 0].max() + r0 - g0) / a  # the block's face started at Z = 1
    ref = {T: float(np.interp(T, MARTIN_MOYCE[:, 0], MARTIN_MOYCE[:, 1])) for T in out}
    print("Z(T):", {T: f"{out[T]:.3f} (M&M {ref[T]:.3f})" for T in out})
    for T in out:
        assert out[T] == pytest.approx(ref[T], rel=0.15), T
    assert out[1.0] < out[2.0] < out[2.5]
