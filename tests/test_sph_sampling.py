"""Boundary / pore sampling of io.sampling (triangulation + per-triangle lattice)."""

import numpy as np

from wick.io.sampling import (lattice_sample_count, prepare_scene, sample_points, sample_surface,
                              sample_surface_lattice, triangulate_collider)
from wick.solver.spec import ClothSpec, ColliderSpec, LiquidParams, SceneSpec


def _area(v, t):
    v = np.asarray(v, np.float64)
    return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)


def test_prepare_scene_colliders_and_pores():
    r0 = 0.01
    s = 2 * r0
    cloth_v = np.array([[0, 0, 0], [0.3, 0, 0], [0, 0, 0.3], [0.3, 0, 0.3], [0.15, 0, 0.001]], np.float32)
    cloth_t = np.array([[0, 1, 2], [1, 3, 2], [0, 4, 1]], np.int32)  # the last one is tiny
    scene = SceneSpec(liquid=LiquidParams(particle_radius=r0),
                      colliders=[ColliderSpec("floor", "plane", center=(0, -0.5, 0), normal=(0, 1, 0), size=1.0),
                                 ColliderSpec("box", "box", center=(0.5, 0.2, 0), half_extents=(0.2, 0.3, 0.1)),
                                 ColliderSpec("ball", "sphere", center=(0, 0.4, 0), radius=0.25)],
                      cloths=[ClothSpec("sheet", vertices=cloth_v, triangles=cloth_t)])
    out = prepare_scene(scene)
    assert scene.colliders[0].vertices is None  # input untouched
    floor, box, ball = out.colliders
    # plane: a square of `size` through `center`, winding facing the normal
    assert np.allclose(floor.vertices[:, 1], -0.5) and np.isclose(np.ptp(floor.vertices[:, 0]), 1.0)
    v, t = floor.vertices, floor.triangles
    nrm = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    assert np.all(nrm[:, 1] > 0)
    # box extents, sphere radius and edge length <= 2 r0
    assert np.allclose(box.vertices.min(0), (0.3, -0.1, -0.1)) and np.allclose(box.vertices.max(0), (0.7, 0.5, 0.1))
    assert np.allclose(np.linalg.norm(ball.vertices - (0, 0.4, 0), axis=1), 0.25, atol=1e-6)
    e = ball.vertices[ball.triangles[:, 0]] - ball.vertices[ball.triangles[:, 1]]
    assert np.linalg.norm(e, axis=1).max() <= s
    for c in out.colliders:
        assert c.vertices.dtype == np.float32 and c.triangles.dtype == np.int32
        assert c.boundary_face.dtype == np.int32 and c.boundary_bary.dtype == np.float32
        assert np.allclose(c.boundary_bary.sum(1), 1.0, atol=1e-6) and c.boundary_bary.min() >= 0
    # about one sample per s^2 on the flat shapes
    for c in (floor, box):
        A = _area(c.vertices, c.triangles).sum()
        assert abs(len(c.boundary_face) / (A / s ** 2) - 1.0) < 0.1
    # samples lie on the surface
    p = sample_points(ball.vertices, ball.triangles, ball.boundary_face, ball.boundary_bary)
    assert np.allclose(np.linalg.norm(p - (0, 0.4, 0), axis=1), 0.25, atol=0.01 * 0.25)
    # pores: at least one per triangle, ~1 per s^2
    cl = out.cloths[0]
    assert np.bincount(cl.pore_face, minlength=3).min() >= 1
    A = _area(cloth_v, cloth_t).sum()
    assert abs(len(cl.pore_face) / (A / s ** 2) - 1.0) < 0.1


def test_sampling_deterministic_and_spacing():
    rng = np.random.default_rng(5)
    v = rng.uniform(-1, 1, (30, 3)).astype(np.float32)
    t = rng.integers(0, 30, (20, 3)).astype(np.int32)
    t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])]
    f1, b1 = sample_surface(v, t, 0.05, seed=3)
    f2, b2 = sample_surface(v, t, 0.05, seed=3)
    assert np.array_equal(f1, f2) and np.array_equal(b1, b2)
    f3, b3 = sample_surface(v, t, 0.05, seed=3, jitter=0.5)
    f4, b4 = sample_surface(v, t, 0.05, seed=3, jitter=0.5)
    assert np.array_equal(b3, b4) and not np.array_equal(b1, b3)
    # a flat square: nearest-neighbour distances close to the spacing
    sq_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    sq_t = np.array([[0, 1, 2], [1, 3, 2]], np.int32)
    f, b = sample_surface(sq_v, sq_t, 0.05)
    p = sample_points(sq_v, sq_t, f, b).astype(np.float64)
    d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    nn = d.min(1)
    assert 0.6 * 0.05 < nn.min() and nn.max() < 1.2 * 0.05


def _nn(p):
    p = np.asarray(p, np.float64)
    d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    return d.min(1)


def test_collider_lattice_has_no_gaps_on_thin_faces():
    """Boundary samples of colliders: a plane patch and every face of a thin box (0.4 x 0.3 x
    0.05 m, the dam-break tank) get the exact square lattice of their sides at <= 2 r0, with no
    doubled row at the triangle diagonals; the area-sized subdivision (pores) leaves rows
    2.7 spacings apart along the 0.05 m faces. Counts match lattice_sample_count."""
    r0 = 0.005
    s = 2 * r0
    box = ColliderSpec("tank", "box", center=(0.2, 0.15, 0.025), half_extents=(0.2, 0.15, 0.025))
    plane = ColliderSpec("floor", "plane", center=(0, 0, 0), normal=(0, 1, 0), size=1.0)
    for c, expected in ((box, 2 * (40 * 30 + 40 * 5 + 30 * 5)), (plane, 100 * 100)):
        v, t = triangulate_collider(c, r0)
        f, b = sample_surface_lattice(v, t, s)
        assert len(f) == expected == lattice_sample_count(v, t, s)
        assert np.allclose(b.sum(1), 1.0, atol=1e-6) and b.min() >= 0.0
        p = sample_points(v, t, f, b).astype(np.float64)
        assert len(np.unique(np.round(p, 6), axis=0)) == len(p)
        nn = _nn(p) if len(p) < 4000 else _nn(p[np.linalg.norm(p[:, [0, 2]], axis=1) < 0.1])
        assert nn.max() < 1.0001 * s  # no gaps
        assert nn.min() > 0.7 * s  # no doubled samples (0.707 s at box edges)
    # the floor of the thin box: rows 2 r0 apart in both directions
    v, t = triangulate_collider(box, r0)
    f, b = sample_surface_lattice(v, t, s)
    p = sample_points(v, t, f, b)
    fl = p[np.abs(p[:, 1] - 0.0) < 1e-6]
    assert len(fl) == 40 * 5
    assert np.allclose(np.diff(np.unique(np.round(fl[:, 0], 5))), s, atol=1e-5)
    assert np.allclose(np.diff(np.unique(np.round(fl[:, 2], 5))), s, atol=1e-5)
    fo, bo = sample_surface(v, t, s)  # the pore sampler on the same face, for comparison
    po = sample_points(v, t, fo, bo)
    old = po[np.abs(po[:, 1]) < 1e-6]
    assert np.diff(np.unique(np.round(old[:, 0], 5))).max() > 2.5 * s
    # small triangles (icosphere edges <= 2 r0): one sample each, at the centroid
    ball = ColliderSpec("ball", "sphere", center=(0, 0, 0), radius=0.05)
    v, t = triangulate_collider(ball, r0)
    f, b = sample_surface_lattice(v, t, s)
    assert np.array_equal(f, np.arange(len(t))) and np.allclose(b, 1.0 / 3.0)
