"""liquid.solver_lanes (issue 7): the DFSPH pressure iterations with several threads per
particle (solver/lanes.py) solve the same system. On the CPU the laned kernels run one lane
per particle and must be the one-thread kernels bit for bit; on a GPU the lanes' partial sums
are added in another fixed order, so a splashing drop agrees to float rounding, and the
solves still meet their tolerance."""

import os

import numpy as np
import pytest

from wick.io.sampling import prepare_scene
from wick.solver.liquid import LiquidSolver
from wick.solver.spec import ColliderSpec, LiquidParams, SceneSpec, SphereSource

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")


def _drop(lanes: int, steps: int = 120):
    """A ball of water thrown into a box: impact, splash, pooling (every solve iterates)."""
    r0, dt = 0.01, 0.002
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=400, solver_lanes=lanes),
        sources=[SphereSource(center=(0.0, 0.2, 0.0), radius=0.06, velocity=(0.6, -0.5, 0.0))],
        colliders=[ColliderSpec("box", "box", center=(0.0, 0.15, 0.0), half_extents=(0.1, 0.15, 0.1))]))
    ls = LiquidSolver(scene, DEVICE)
    assert ls.laned is (lanes > 1) and ls.lanes == (1 if DEVICE == "cpu" else lanes)
    t, its, err = 0.0, [], []
    for _ in range(steps):
        ls.update_colliders(t + dt)
        ls.emit_sources(t, dt)
        ls.step(dt)
        ls.compact()
        st = ls.stats()
        its.append((st["divergence_iterations"], st["density_iterations"]))
        err.append(st["density_error"])
        t += dt
    n = ls.active_count()
    return ls.x.numpy()[:n], ls.v.numpy()[:n], np.array(its), np.array(err), ls


def test_laned_pressure_solves_are_the_one_thread_solves():
    x1, v1, it1, e1, _ = _drop(1)
    x4, v4, it4, e4, ls = _drop(4)
    assert it1[:, 1].max() >= 3  # the density solve did iterate (the impact)
    assert e4.max() <= ls.params.density_tolerance * 1.0001 or it4[:, 1].max() == ls.params.max_density_iterations
    if DEVICE == "cpu":
        np.testing.assert_array_equal(x4, x1)
        np.testing.assert_array_equal(v4, v1)
        np.testing.assert_array_equal(it4, it1)
    else:
        # 120 steps of a splash amplify the rounding of the sums' order; a lane's neighbours
        # left out would leave the drop compressed (its pressure a quarter short), centimetres off
        assert np.abs(x4 - x1).max() < 5e-3
        assert abs(it4.mean() - it1.mean()) < 0.5
