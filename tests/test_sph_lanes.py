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


def _drop(lanes, steps: int = 120, list_lanes=1):
    """A ball of water thrown into a box: impact, splash, pooling (every solve iterates)."""
    r0, dt = 0.01, 0.002
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=400, solver_lanes=lanes, list_lanes=list_lanes),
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
    order = np.argsort(ls.ids.numpy()[:n])  # (by particle id: a GPU source emits in any order)
    return ls.x.numpy()[:n][order], ls.v.numpy()[:n][order], np.array(its), np.array(err), ls


def test_auto_lanes_follow_the_measured_rule():
    """`auto` on an H100 (132 SMs): fig1_full's liquid (capacity 120,000) gets 4 lanes, fig3_full's
    (450,000) and the dam breaks' (>= 0.5 M) 1, where 4 lanes were measured slower; the cloths
    of both (14,641 and 18,225 nodes) get 8; the CPU always 1."""
    from wick.solver.lanes import auto_lanes, device_lanes

    assert auto_lanes(120_000, 132, 4) == 4
    assert auto_lanes(200_000, 132, 4) == 2
    assert auto_lanes(450_000, 132, 4) == 1 and auto_lanes(525_000, 132, 4) == 1
    assert auto_lanes(14_641, 132, 8) == 8 and auto_lanes(18_225, 132, 8) == 8
    assert auto_lanes(100_000, 132, 8) == 4
    assert device_lanes("auto", "cpu", count=10, most=8) == 1
    with pytest.raises(ValueError, match="liquid.solver_lanes"):
        device_lanes(3, "cpu", "liquid.solver_lanes")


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
        # a splash is chaotic: over 120 steps the rounding of the sums' order moves single
        # particles by centimetres (25 cm measured on an H100), so the GPU compares the
        # drop's whole: its centre of mass and the solver's work; a lane's neighbours left out
        # would leave the drop under-pressured, sinking into the floor and iterating more
        assert np.abs(x4.mean(0) - x1.mean(0)).max() < 2e-3
        assert x4[:, 1].min() > 0.0
        assert abs(it4[:, 1].mean() - it1[:, 1].mean()) < 0.5
        xs1, _, _, _, _ = _drop(1, steps=5)
        xs4, _, _, _, _ = _drop(4, steps=5)
        assert np.abs(xs4 - xs1).max() < 1e-5  # before the splash: the same to rounding


def test_laned_list_builds_give_the_one_thread_drop():
    """liquid.list_lanes: the neighbour lists built with lanes of a warp per particle are the
    same lists in the same order (test_neighbors.py), so the drop is the same: bit for bit on
    the CPU (one lane, the laned kernel), to rounding on a GPU (float atomics of the boundary
    reactions add in any order)."""
    x1, v1, it1, _, ls1 = _drop(1)
    x4, v4, it4, _, ls4 = _drop(1, list_lanes=4)
    assert ls1.list_lanes == 0 and ls4.list_lanes == (1 if DEVICE == "cpu" else 4)
    assert it1[:, 1].max() >= 3  # the density solve iterated (the impact)
    if DEVICE == "cpu":
        np.testing.assert_array_equal(x4, x1)
        np.testing.assert_array_equal(v4, v1)
        np.testing.assert_array_equal(it4, it1)
    else:
        assert np.abs(x4.mean(0) - x1.mean(0)).max() < 2e-3
        xs1, _, _, _, _ = _drop(1, steps=5)
        xs4, _, _, _, _ = _drop(1, steps=5, list_lanes=4)
        assert np.abs(xs4 - xs1).max() < 1e-5
