"""Cost of the collision loops under heavy contact (issue 7): a floor-sheet-sheet stack at rest
and pressed by 50x its weight settles in a bounded number of collision iterations (no longer
every pass up to the cap), with zero crossings, and the pass counts are device counters that
`ClothSolver.stats()` reads once per window."""

import numpy as np
import pytest

import wick.solver.cloth.collisions_bridson2002 as bridson
from wick.io.sampling import triangulate_collider
from wick.solver.cloth.solver import ClothSolver
from wick.solver.spec import ClothMaterial, ClothSpec, CollisionParams, ColliderSpec, SceneSpec

from cloth_helpers import edge_triangle_intersections, grid

N = 12
CAP = 16


def _stack(device, load):
    """Two 12 x 12 sheets (4 mm thick) lying on a floor, the upper one pushed down by `load` x
    its weight every substep (the liquid's pressure on a curtain pressed into contact)."""
    mat = ClothMaterial(thickness=0.004)
    lo, _ = grid(N, 0.4, origin=(-0.2, -0.2), y=0.0041)
    t = grid(N, 0.4)[1]
    up, _ = grid(N, 0.4, origin=(-0.19, -0.21), y=0.0083)
    floor = ColliderSpec(name="floor", kind="plane", center=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0), size=2.0)
    floor.vertices, floor.triangles = triangulate_collider(floor, 0.01)
    sc = SceneSpec(cloths=[ClothSpec("lower", lo, t, material=mat), ClothSpec("upper", up, t, material=mat)],
                   colliders=[floor], collision=CollisionParams(iterations=CAP))
    s = ClothSolver(sc, device)
    m = s.node_solid_mass.numpy()
    f = np.zeros((s.node_count, 3), np.float32)
    f[N * N:, 1] = -load * 9.81 * m[N * N:]
    return s, f, sc.frame_dt / sc.substeps


def _run(device, load, steps=48):
    s, f, dt = _stack(device, load)
    tri = s.tri_indices.numpy().reshape(-1, 3)
    its, crossings = [], 0
    s.stats()  # start the window
    for _ in range(steps):
        s.external_force.assign(f)
        s.step(dt)
        its.append(int(s.collisions.pass_last.numpy()[0]))
        crossings += edge_triangle_intersections(s.x.numpy(), s.edges, tri)
    return s, np.array(its), crossings


@pytest.mark.parametrize("load", [0.0, 50.0])
def test_pressed_stack_settles_in_bounded_iterations_without_crossings(device, load):
    s, its, crossings = _run(device, load)
    x = s.x.numpy()
    assert crossings == 0
    assert x[:, 1].min() >= 0.004 - 1e-5  # on top of the floor (thickness 4 mm)
    gap = x[N * N:, 1] - x[:N * N, 1]
    assert gap.min() > 0.5 * 0.004  # the layers stay apart by most of the thickness
    st = s.stats()
    assert st["failsafe_full_reverts"] == 0
    # bounded: measured 5-6 iterations at rest, 9-11 under 50x load (before: 16 = the cap,
    # every substep, in both cases: exact-equality convergence and equal weights in the stack)
    bound = 7 if load == 0.0 else 12
    assert its[4:].max() <= bound
    assert st["collision_iterations_at_cap"] == 0
    # the device counters: one window of 48 substeps, last value = the last substep's
    assert st["collision_substeps"] == 48
    assert st["collision_iterations"] == its[-1] and st["collision_iterations_max"] == its.max()
    assert st["collision_iterations_mean"] == pytest.approx(its.mean())
    assert st["pd_iterations"] == s.pd.iterations and st["failsafe_passes"] >= 1
    assert s.stats()["collision_substeps"] == 0  # the read started a new window


def test_without_support_scaling_the_stack_runs_to_the_cap(device, monkeypatch):
    """What the shock propagation (SUPPORT_SCALE) buys: equal weights in the floor-sheet-sheet
    stack under load need more than the 16 iterations allowed, every substep."""
    monkeypatch.setattr(bridson, "SUPPORT_SCALE", 1.0)
    s, its, crossings = _run(device, 50.0, steps=24)
    assert crossings == 0
    assert (its[4:] == CAP).all()
