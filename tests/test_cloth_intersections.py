"""The device self-intersection counter (solver/cloth/intersections.py) against the float64
brute force of tests/cloth_helpers.py, on meshes that do and do not cross themselves."""

import numpy as np
import warp as wp

from wick.solver.cloth.intersections import SelfIntersectionCounter
from wick.solver.cloth.solver import unique_edges

from cloth_helpers import edge_triangle_intersections, grid


def _count(x, tri, device):
    edges = unique_edges(tri)
    c = SelfIntersectionCounter(tri, edges, len(x), device)
    xa = wp.array(np.asarray(x, np.float32), dtype=wp.vec3, device=device)
    return c, xa, edges


def test_counter_matches_the_brute_force_on_crossing_and_clean_meshes(device):
    n = 14
    g, tri = grid(n, 0.4)
    rng = np.random.default_rng(3)
    cases = []
    # a flat sheet (no crossing), the same sheet folded over itself in a Z with the layers 2 mm
    # apart (no crossing), the fold pushed through itself (crossings), a random crumple (many)
    flat = g.astype(np.float64)
    z = flat.copy()
    u = z[:, 0].copy()  # 0..0.4 along x
    z[:, 0] = np.where(u < 0.15, u, np.where(u < 0.3, 0.3 - u, u - 0.3)) - 0.2
    z[:, 1] = np.where(u < 0.15, 0.0, np.where(u < 0.3, 0.002, 0.004))
    through = z.copy()
    mid = (u >= 0.15) & (u < 0.3)
    through[mid, 1] = -0.003 + 0.05 * (u[mid] - 0.15)  # the middle layer tilted through the bottom one
    crumple = flat + rng.normal(0.0, 0.03, flat.shape)
    for x in (flat, z, through, crumple):
        cases.append(x)
    seen = []
    for x in cases:
        c, xa, edges = _count(x, tri, device)
        ref = edge_triangle_intersections(x.astype(np.float32), edges, tri)
        got = c.count(xa)
        assert got == ref, (got, ref)
        seen.append(ref)
        # the BVH is refit, not rebuilt, on a second count at other positions: still exact
        x2 = x + rng.normal(0.0, 0.01, x.shape)
        ref2 = edge_triangle_intersections(x2.astype(np.float32), edges, tri)
        xa.assign(x2.astype(np.float32))
        assert c.count(xa) == ref2
    assert seen[0] == 0 and seen[1] == 0  # clean meshes count nothing
    assert seen[2] > 0 and seen[3] > seen[2]  # and the crossings are found


def test_counter_of_a_cloth_solver_after_a_self_fold_is_zero(device):
    """A sheet that buckles onto itself (as in test_cloth_collisions) stays intersection-free,
    and a planted crossing in its state is counted."""
    from wick.solver.cloth.solver import ClothSolver
    from wick.solver.spec import ClothSpec, SceneSpec

    g, t = grid(10, 0.3)
    v = np.stack([g[:, 0] - 0.15, g[:, 2] + 0.01, 0.02 * np.sin(7.0 * g[:, 2])], 1).astype(np.float32)
    sc = SceneSpec(cloths=[ClothSpec("c", v, t)])
    s = ClothSolver(sc, device)
    c = SelfIntersectionCounter(s.tri_indices, s.edges, s.x.shape[0], device)
    assert c.count(s.x) == 0
    x = s.x.numpy()
    x[0] = x[len(x) // 2] + np.array([0.0, 0.0, 0.0], np.float32)  # a corner dragged into the middle
    x[0, 2] += 0.05
    x[1, 2] -= 0.05
    ref = edge_triangle_intersections(x, s.edges, t)
    s.x.assign(x)
    assert c.count(s.x) == ref
