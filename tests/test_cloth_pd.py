"""Cloth dynamics: projective dynamics (Jacobi + Chebyshev) free fall, pinned sheet at rest,
wet (liquid) node mass, animated pins, checkpoints, zero-cloth no-op."""

import numpy as np
import pytest
import warp as wp

from wick.solver.cloth.solver import ClothSolver
from wick.solver.spec import ClothMaterial, ClothParams, ClothSpec, CollisionParams, SceneSpec

from cloth_helpers import grid

NO_COLLISIONS = CollisionParams(self_collision=False, ccd=False)


def _scene(cloth, **kw):
    kw.setdefault("collision", NO_COLLISIONS)
    return SceneSpec(cloths=[cloth], **kw)


def test_zero_cloths_is_a_no_op(device):
    s = ClothSolver(SceneSpec(), device)
    s.update_control(0.1)
    s.step(0.01)
    assert s.node_count == 0 and s.frame_state() == {} and s.state_dict() == {} and s.topology() == {}
    assert s.x.shape == (0,) and s.node_liquid_mass.shape == (0,)


def test_free_fall_matches_half_g_t2(device):
    v, t = grid(10, 0.5, y=1.0)
    sc = _scene(ClothSpec("sheet", v, t, material=ClothMaterial(damping=0.0)))
    s = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    n = 48
    for _ in range(n):
        s.step(dt)
    x = s.x.numpy()
    T = n * dt
    g = 9.81
    drop = v[:, 1] - x[:, 1]
    # implicit Euler of a free particle: y_n = -g dt^2 n (n + 1) / 2 exactly; it differs from the
    # analytic 1/2 g T^2 by the first-order term g T dt / 2
    np.testing.assert_allclose(drop, g * dt * dt * n * (n + 1) / 2, rtol=1e-4)
    assert np.all(np.abs(drop - 0.5 * g * T * T) <= 0.5 * g * T * dt * 1.01)
    np.testing.assert_allclose(x[:, [0, 2]], v[:, [0, 2]], atol=1e-5)  # no in-plane motion
    np.testing.assert_allclose(s.v.numpy()[:, 1], -g * T, rtol=1e-4)


def test_liquid_mass_is_honoured(device):
    """With m_liquid = m_solid and an upward external force m_solid g, the sheet falls at g / 2."""
    v, t = grid(8, 0.3, y=1.0)
    sc = _scene(ClothSpec("sheet", v, t, material=ClothMaterial(damping=0.0)))
    s = ClothSolver(sc, device)
    ms = s.node_solid_mass.numpy()
    s.node_liquid_mass.assign(ms)
    dt = sc.frame_dt / sc.substeps
    n = 24
    for _ in range(n):
        s.external_force.assign(np.stack([0 * ms, ms * 9.81, 0 * ms], 1).astype(np.float32))
        s.step(dt)
        assert np.all(s.external_force.numpy() == 0.0)  # cleared after every step
    drop = v[:, 1] - s.x.numpy()[:, 1]
    np.testing.assert_allclose(drop, 0.5 * 9.81 * dt * dt * n * (n + 1) / 2, rtol=5e-4)
    assert ms.sum() == pytest.approx(0.2 * 0.3 * 0.3, rel=1e-5)  # areal density x area


def test_sheet_pinned_at_two_corners_comes_to_rest_within_stretch_limit(device):
    n = 11
    v, t = grid(n, 0.5, y=1.0)
    mat = ClothMaterial(damping=2.0)
    sc = _scene(ClothSpec("sheet", v, t, material=mat, pin_indices=np.array([0, n - 1], np.int32)))
    s = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    m = s.node_solid_mass.numpy()
    e = s.edges
    L0 = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    ke, stretch = [], []
    for f in range(96):  # 4 s
        for _ in range(sc.substeps):
            s.step(dt)
        x, vel = s.x.numpy(), s.v.numpy()
        ke.append(0.5 * float((m * (vel ** 2).sum(1)).sum()))
        stretch.append(float((np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) / L0).max()))
        np.testing.assert_array_equal(x[[0, n - 1]], v[[0, n - 1]])  # pins hold
    ke = np.asarray(ke)
    peak = ke.max()
    assert ke[-12:].max() < 2e-3 * peak, (peak, ke[-12:])  # kinetic energy has decayed
    assert ke[-24:-12].mean() > ke[-12:].mean()
    # the sheet hangs: its far edge is well below the pins
    assert s.x.numpy()[:, 1].min() < 1.0 - 0.4
    # strain limiting keeps every edge within the configured limit: to 1 % at rest, to 2 %
    # while the sheet swings down (PD alone overshoots by 5-8 %, see docs/cloth.md)
    assert max(stretch[-24:]) <= mat.stretch_limit * 1.01, stretch[-24:]
    assert max(stretch) <= mat.stretch_limit * 1.02, max(stretch)
    assert min(stretch[-24:]) > 1.0


def test_animated_pins_follow_their_targets(device):
    n = 6
    v, t = grid(n, 0.2, y=1.0)
    pins = np.array([0, n - 1], np.int32)
    times = np.array([0.0, 1.0])
    targets = np.stack([v[pins], v[pins] + np.array([0.0, 0.5, 0.0], np.float32)]).astype(np.float32)
    sc = _scene(ClothSpec("sheet", v, t, pin_indices=pins, pin_sample_times=times, pin_targets=targets))
    s = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    tt = 0.0
    for _ in range(48):  # 0.25 s
        tt += dt
        s.update_control(tt)
        s.step(dt)
    np.testing.assert_allclose(s.x.numpy()[pins], v[pins] + np.array([0, 0.5 * tt, 0]), atol=1e-5)
    np.testing.assert_allclose(s.v.numpy()[pins], [[0, 0.5, 0]] * 2, atol=1e-3)


def test_state_dict_continuation_is_identical(device):
    v, t = grid(8, 0.3, y=1.0)
    sc = _scene(ClothSpec("sheet", v, t, pin_indices=np.array([0], np.int32)),
                collision=CollisionParams(self_collision=True, ccd=True))
    a = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    for _ in range(10):
        a.step(dt)
    saved = a.state_dict()
    for _ in range(10):
        a.step(dt)
    b = ClothSolver(sc, device)
    b.load_state_dict(saved)
    for _ in range(10):
        b.step(dt)
    np.testing.assert_array_equal(a.x.numpy(), b.x.numpy())
    np.testing.assert_array_equal(a.v.numpy(), b.v.numpy())
    fs = a.frame_state()
    assert set(fs) == {f"cloth_sheet_{k}" for k in ("points", "velocities", "normals", "wetness", "contact_adhesion")}
    np.testing.assert_allclose(np.linalg.norm(fs["cloth_sheet_normals"], axis=1), 1.0, atol=1e-5)
    counts, idx = a.topology()["sheet"]
    assert counts.tolist() == [3] * len(t) and idx.tolist() == t.reshape(-1).tolist()


def _area_weighted_normals(x, tri):
    """Reference: per node, the float64 sum of (x1 - x0) x (x2 - x0) over its triangles, unit length."""
    x = np.asarray(x, np.float64)
    fn = np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]])
    n = np.zeros_like(x)
    for k in range(3):
        np.add.at(n, tri[:, k], fn)
    return n / np.linalg.norm(n, axis=1)[:, None]


def test_frame_state_normals_are_area_weighted_per_cloth(device):
    """The output normals (computed on the device) are each cloth's area-weighted vertex
    normals, and the output arrays are the solver's own, cloth by cloth."""
    rng = np.random.default_rng(7)
    va, ta = grid(7, 0.3, y=1.0)
    vb, tb = grid(5, 0.2, origin=(1.0, 0.0), y=0.5)
    # crumpled, with triangles of unequal area: a plain average of unit face normals differs
    va = (va + rng.normal(0.0, 0.02, va.shape)).astype(np.float32)
    vb = (vb + rng.normal(0.0, 0.02, vb.shape)).astype(np.float32)
    sc = SceneSpec(cloths=[ClothSpec("a", va, ta), ClothSpec("b", vb, tb)], collision=NO_COLLISIONS)
    s = ClothSolver(sc, device)
    fs = s.frame_state()
    for name, v, t in (("a", va, ta), ("b", vb, tb)):
        np.testing.assert_array_equal(fs[f"cloth_{name}_points"], v)
        np.testing.assert_allclose(fs[f"cloth_{name}_normals"], _area_weighted_normals(v, t), atol=2e-5)
    unweighted = np.zeros((len(va), 3))
    fa = np.cross(va[ta[:, 1]] - va[ta[:, 0]], va[ta[:, 2]] - va[ta[:, 0]]).astype(np.float64)
    fa /= np.linalg.norm(fa, axis=1)[:, None]
    for k in range(3):
        np.add.at(unweighted, ta[:, k], fa)
    unweighted /= np.linalg.norm(unweighted, axis=1)[:, None]
    assert np.abs(unweighted - fs["cloth_a_normals"]).max() > 1e-3  # the test tells the two apart
    x = s.x.numpy()
    x[3] += 0.01  # a second output reads the moved nodes, not the first output's buffers
    s.x.assign(x)
    np.testing.assert_array_equal(s.frame_state()["cloth_a_points"], x[: len(va)])
    assert fs["cloth_a_points"][3].tolist() == va[3].tolist()


def test_split_iteration_is_the_fused_one(device):
    """cloth_solver.pd_split (each constraint projected once by pd_local, gathered per node by pd_global)
    does the arithmetic of the fused pd_iteration in the same order: the same folding wet
    sheet (contacts, reverts, bonds) ends bitwise the same on the CPU after 40 substeps. On a
    GPU, whose compiler may contract the two kernels differently, the folding's contacts
    amplify that rounding to millimetres over 40 substeps (1.9 mm on an H200), so there the
    bound is 1 cm: a node that dropped one of its triangles (the split gather's last) ends
    7 cm off (measured on the CPU)."""
    from test_cloth_nosync import _buckling_sheet

    out = {}
    for split in (False, True):
        s, _, dt = _buckling_sheet(device, pd_split=split)
        assert s.pd.split is split
        for _ in range(40):
            s.step(dt)
        out[split] = s.x.numpy()
    moved = np.abs(out[False] - _buckling_sheet(device)[0].x.numpy()).max()
    assert moved > 0.01  # the sheet did deform
    if device == "cpu":
        assert np.array_equal(out[True], out[False])
    else:
        assert np.abs(out[True] - out[False]).max() < 1e-2
